"""python-can's udp_multicast framing, byte for byte, without msgpack's generic path on every frame.

python-can's :class:`~can.interfaces.udp_multicast.UdpMulticastBus` sends each frame as a msgpack map of 11
entries (``can.interfaces.udp_multicast.utils.pack_message``) and builds every received one with
``Message(check=True, **msgpack.unpackb(...))``: 1.2 us to pack and 2.5 us to unpack a frame on the VM this was
written on, three frames per lockstep sample on each side. A classic data frame with an 11-bit id and no channel
(every frame of wire contract v1) is one fixed layout in that framing, so :func:`pack` writes it with one
``struct`` call and :func:`unpack` reads it with one (0.23 us and 0.62 us); other classic data frames take a
short parser, and anything else (CAN FD, remote and error frames, a channel that is not a short string, a
datagram laid out otherwise) goes through python-can's own functions, errors included. The bytes on the wire are
the same either way (``tests/test_udpframing.py`` holds both directions to python-can's with Hypothesis and a
golden vector), so a node with plain python-can on the same group reads us and we read it.

:class:`FastUdpMulticastBus` is python-can's bus with these two in its send and receive path;
:func:`hil.rig.buses.tune_bus` makes every udp_multicast bus this project opens one (``HIL_UDP_FRAMING=msgpack``
in the environment keeps python-can's path, to compare). A lockstep run of ``hil experiment paper`` (two
processes on one core) took 0.68 s with python-can's codec and 0.60 s with this one (medians of 10 runs).
"""

from __future__ import annotations

import select
import socket
import struct
from typing import Any

import can
from can.interfaces.udp_multicast import UdpMulticastBus
from can.interfaces.udp_multicast.bus import SO_TIMESTAMPNS
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

from hil.rig.canframe import data_frame

# The map's fixed text: fixmap(11), then each key as a fixstr. Values: float64 timestamp, the id as uint32
# (0xCE) or as msgpack's shortest form, bools as 0xC2/0xC3, channel nil (0xC0) or a fixstr, dlc as a positive
# fixint, data as bin8 (0xC4).
_K_TIMESTAMP = b"\x8b\xa9timestamp"
_K_ID = b"\xaearbitration_id"
_K_EXT = b"\xaeis_extended_id"
_K_RTR = b"\xafis_remote_frame"
_K_ERR = b"\xaeis_error_frame"
_K_CHANNEL = b"\xa7channel"
_K_DLC = b"\xa3dlc"
_K_DATA = b"\xa4data"
_TAIL_FALSE = b"\xa5is_fd\xc2\xaebitrate_switch\xc2\xb5error_state_indicator\xc2"
_NOT_RTR_NOT_ERR = _K_RTR + b"\xc2" + _K_ERR + b"\xc2"
_F64 = struct.Struct(">d")
_U16 = struct.Struct(">H")
_U32 = struct.Struct(">I")
_FALSE, _TRUE, _NIL = 0xC2, 0xC3, 0xC0
_INF = float("inf")


# The rig's own frames (and most of CAN): an 11-bit id of 256..2047 (msgpack's uint16), no channel, 0-8 data
# bytes. Per data length, one Struct of the whole datagram: the constant runs as "s" fields.
_A = _K_TIMESTAMP + b"\xcb"
_B = _K_ID + b"\xcd"


def _c(n: int) -> bytes:
    return b"".join((_K_EXT, b"\xc2", _NOT_RTR_NOT_ERR, _K_CHANNEL, b"\xc0", _K_DLC, bytes((n,)), _K_DATA,
                     bytes((0xC4, n))))  # fmt: skip


_STD = tuple(struct.Struct(f">{len(_A)}sd{len(_B)}sH{len(_c(n))}s{n}s{len(_TAIL_FALSE)}s") for n in range(9))
_STD_C = tuple(_c(n) for n in range(9))
_STD_BY_SIZE = {st.size: (st, _STD_C[n]) for n, st in enumerate(_STD)}


def _id_bytes(arbitration_id: int) -> bytes:
    """msgpack's shortest encoding of a non-negative int below 2^32."""
    if arbitration_id < 0x80:
        return bytes((arbitration_id,))
    if arbitration_id < 0x100:
        return bytes((0xCC, arbitration_id))
    if arbitration_id < 0x10000:
        return b"\xcd" + _U16.pack(arbitration_id)
    return b"\xce" + _U32.pack(arbitration_id)


def _fast_layout(msg: can.Message) -> bool:
    """True when ``msg`` is a frame :func:`pack` writes itself (a classic data frame, channel None or a short str)."""
    channel = msg.channel
    return (
        not msg.is_fd
        and not msg.is_remote_frame
        and not msg.is_error_frame
        and not msg.bitrate_switch
        and not msg.error_state_indicator
        and type(msg.timestamp) is float
        and type(msg.arbitration_id) is int
        and 0 <= msg.arbitration_id < 1 << 32
        and type(msg.dlc) is int
        and 0 <= msg.dlc < 0x80
        and (channel is None or (type(channel) is str and len(channel.encode()) < 32))
        and type(msg.data) in (bytearray, bytes)
        and len(msg.data) < 0x100
    )


def pack(msg: can.Message) -> bytes:
    """``pack_message(msg)``, byte for byte."""
    data = msg.data
    n = msg.dlc
    if (
        msg.channel is None and not msg.is_extended_id and 0x100 <= msg.arbitration_id < 0x800 and n == len(data) <= 8
        and type(msg.timestamp) is float and type(data) is bytearray and not msg.is_fd and not msg.is_remote_frame
        and not msg.is_error_frame and not msg.bitrate_switch and not msg.error_state_indicator
    ):  # fmt: skip
        return _STD[n].pack(_A, msg.timestamp, _B, msg.arbitration_id, _STD_C[n], data, _TAIL_FALSE)
    if not _fast_layout(msg):
        return pack_message(msg)
    channel = msg.channel
    if isinstance(channel, str):  # a short one (_fast_layout)
        raw = channel.encode()
        ch = bytes((0xA0 | len(raw),)) + raw
    else:
        ch = b"\xc0"
    return b"".join((
        _K_TIMESTAMP, b"\xcb", _F64.pack(msg.timestamp),
        _K_ID, _id_bytes(msg.arbitration_id),
        _K_EXT, b"\xc3" if msg.is_extended_id else b"\xc2",
        _K_RTR, b"\xc2", _K_ERR, b"\xc2",
        _K_CHANNEL, ch,
        _K_DLC, bytes((msg.dlc,)),
        _K_DATA, bytes((0xC4, len(data))), data,
        _TAIL_FALSE,
    ))  # fmt: skip


def _read_id(raw: bytes, at: int) -> tuple[int, int] | None:
    tag = raw[at]
    if tag < 0x80:
        return tag, at + 1
    if tag == 0xCC:
        return raw[at + 1], at + 2
    if tag == 0xCD:
        return _U16.unpack_from(raw, at + 1)[0], at + 3
    if tag == 0xCE:
        return _U32.unpack_from(raw, at + 1)[0], at + 5
    return None


def _fast_unpack(raw: bytes, timestamp: float) -> can.Message | None:
    """The frame :func:`pack` writes, or None when ``raw`` is laid out otherwise (python-can then judges it)."""
    if not raw.startswith(_K_TIMESTAMP) or raw[11] != 0xCB or raw[20:35] != _K_ID:
        return None
    got = _read_id(raw, 35)
    if got is None:
        return None
    can_id, at = got
    if raw[at:at + 15] != _K_EXT:
        return None
    ext = raw[at + 15]
    at += 16
    if ext not in (_FALSE, _TRUE) or raw[at:at + len(_NOT_RTR_NOT_ERR)] != _NOT_RTR_NOT_ERR:
        return None
    at += len(_NOT_RTR_NOT_ERR)
    if raw[at:at + 8] != _K_CHANNEL:
        return None
    at += 8
    tag = raw[at]
    if tag == _NIL:
        channel: str | None = None
        at += 1
    elif 0xA0 <= tag <= 0xBF:
        end = at + 1 + (tag & 0x1F)
        try:
            channel = raw[at + 1:end].decode()
        except UnicodeDecodeError:
            return None
        at = end
    else:
        return None
    if raw[at:at + 4] != _K_DLC:
        return None
    dlc = raw[at + 4]
    if raw[at + 5:at + 10] != _K_DATA or raw[at + 10] != 0xC4:
        return None
    size = raw[at + 11]
    start = at + 12
    end = start + size
    if raw[end:] != _TAIL_FALSE:
        return None
    extended = ext == _TRUE
    # Message(check=True)'s rules for a classic data frame: dlc = len(data) <= 8, the id within 11 or 29 bits
    if dlc != size or size > 8 or can_id >= (0x20000000 if extended else 0x800) or not 0.0 <= timestamp < _INF:
        return None
    return data_frame(can_id, raw[start:end], timestamp, extended, channel)


def unpack(raw: bytes, timestamp: float) -> can.Message:
    """``unpack_message(raw, replace={"timestamp": timestamp}, check=True)``: the same message, the same errors."""
    std = _STD_BY_SIZE.get(len(raw))
    if std is not None and 0.0 <= timestamp < _INF:
        layout, c = std
        a, _, b, can_id, got_c, data, tail = layout.unpack(raw)
        if a == _A and b == _B and got_c == c and tail == _TAIL_FALSE and can_id < 0x800:
            return data_frame(can_id, data, timestamp)
    msg = _fast_unpack(raw, timestamp) if len(raw) > 40 else None
    if msg is None:
        return unpack_message(raw, replace={"timestamp": timestamp}, check=True)
    return msg


class FastUdpMulticastBus(UdpMulticastBus):
    """python-can's udp_multicast bus with :func:`pack` / :func:`unpack` and a direct receive from its socket.

    Same socket, options, timestamps and errors as the base class (its ``GeneralPurposeUdpMulticastBus`` still
    owns the socket); only the per-frame work is shorter. Made by :func:`adopt` from a bus python-can opened.
    """

    _multicast: Any

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.is_fd and self._can_protocol is not can.CanProtocol.CAN_FD:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        self._multicast.send(pack(msg), timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        mc = self._multicast
        if not mc.timestamp_nanosecond:  # no SO_TIMESTAMPNS here: python-can's own path
            return super()._recv_internal(timeout)
        sock = mc._socket
        try:
            ready, _, _ = select.select((sock,), (), (), timeout)
        except OSError as exc:
            raise can.CanOperationError(f"Failed to wait for IP/UDP socket: {exc}") from exc
        if not ready:
            return None, False
        try:
            raw, ancillary, _, _ = sock.recvmsg(mc.max_buffer, mc.received_ancillary_buffer_size)
        except OSError as exc:
            raise can.CanOperationError(f"Failed to receive from IP/UDP socket: {exc}") from exc
        if len(ancillary) != 1:
            raise can.CanOperationError("Only requested a single extra field but got a different amount")
        level, kind, stamp = ancillary[0]
        if level != socket.SOL_SOCKET or kind != SO_TIMESTAMPNS:
            raise can.CanOperationError("received control message type that was not requested")
        seconds, nanoseconds = struct.unpack(mc.received_timestamp_struct, stamp)
        if nanoseconds >= 1_000_000_000:
            raise can.CanOperationError(f"Timestamp nanoseconds field was out of range: {nanoseconds} not less than 1e9")
        try:
            msg = unpack(raw, seconds + nanoseconds * 1.0e-9)
        except Exception as exc:  # python-can's own wording and type for a datagram that is not a frame
            raise can.CanOperationError("could not unpack received message") from exc
        if msg.is_fd and self._can_protocol is not can.CanProtocol.CAN_FD:
            return None, False
        return msg, False


def adopt(bus: can.BusABC) -> bool:
    """Give a python-can :class:`UdpMulticastBus` this module's framing (its class becomes
    :class:`FastUdpMulticastBus`; nothing else of it changes); True if it was one."""
    if type(bus) is not UdpMulticastBus:
        return type(bus) is FastUdpMulticastBus
    bus.__class__ = FastUdpMulticastBus
    return True
