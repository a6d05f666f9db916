"""Opening the bus: python-can's CLI options with the project's embedded default, and socket tuning.

The embedded default is ``udp_multicast`` on group 239.74.163.2: it works across processes with no vcan and no
root. Any python-can interface is one ``-i/-c`` away (``-i socketcan -c vcan0``, ``-i pcan -c PCAN_USBBUS1``, ...).
"""

from __future__ import annotations

import argparse
import ctypes
import errno
import logging
import os
import socket
import struct
import sys
from typing import Any

import can
import can.cli

log = logging.getLogger(__name__)

DEFAULT_INTERFACE = "udp_multicast"
DEFAULT_CHANNEL = "239.74.163.2"
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33 if sys.platform.startswith("linux") else None)
"""Python does not export it; 33 is its value in Linux's asm-generic/socket.h."""
RCVBUF_BYTES = 4 * 1024 * 1024
"""udp_multicast's default receive buffer (~208 KiB) drops bursts read late; 4 MiB kept a 5,000-frame burst."""


class BusOpenError(RuntimeError):
    """The bus named by the options cannot be opened."""


def bus_options(namespace: argparse.Namespace) -> tuple[str, str]:
    """(interface, channel) the namespace will open, after the embedded default is applied."""
    interface = getattr(namespace, "interface", None)
    channel = getattr(namespace, "channel", None)
    if interface is None and channel is None:
        return DEFAULT_INTERFACE, DEFAULT_CHANNEL
    return str(interface), str(channel)


def open_bus(namespace: argparse.Namespace, **kwargs: Any) -> can.BusABC:
    """Open the bus of ``can.cli.add_bus_arguments`` options; udp_multicast on 239.74.163.2 when no -i/-c given.

    Raises :class:`BusOpenError` with the interface and channel in its message (the cause chained).
    """
    ns = argparse.Namespace(**vars(namespace))
    if getattr(ns, "interface", None) is None and getattr(ns, "channel", None) is None:
        ns.interface = DEFAULT_INTERFACE
        ns.channel = DEFAULT_CHANNEL
    try:
        bus = can.cli.create_bus_from_namespace(ns, **kwargs)
    except (argparse.ArgumentError, can.CanError, OSError, ValueError, ImportError) as exc:
        cause = exc.__cause__ if isinstance(exc, argparse.ArgumentError) and exc.__cause__ else exc
        raise BusOpenError(
            f"cannot open CAN bus interface={ns.interface!r} channel={ns.channel!r}: "
            f"{type(cause).__name__}: {cause}{_hint(str(ns.interface), cause)}"
        ) from exc
    tune_bus(bus)
    return bus


def _hint(interface: str, cause: BaseException) -> str:
    """What the user can do about a bus that would not open, where the cause is known."""
    errno_ = getattr(cause, "errno", None) or getattr(getattr(cause, "__cause__", None), "errno", None)
    if interface == "socketcan" and (errno_ == errno.EAFNOSUPPORT or "Address family not supported" in str(cause)):
        return (
            "; this kernel has no SocketCAN (AF_CAN). Run the socketcan tests in a throwaway VM with "
            "`.ci/vcan-vm -- uv run pytest -m socketcan`, or use udp_multicast (the default bus: no -i/-c) "
            "for processes on one machine"
        )
    if interface == "socketcan" and (errno_ == errno.ENODEV or "No such device" in str(cause)):
        return "; no such CAN interface: `ip link` lists them (vcan0 needs `ip link add dev vcan0 type vcan`)"
    return ""


def _pin_to_loopback(sock: socket.socket, group: str | None) -> None:
    """Keep udp_multicast frames on this machine: send on the loopback interface and listen there.

    Why: python-can joins and sends through the interface of the default route, so every frame also leaves the
    host (on the VM this was written on: one packet on eth0 per CAN frame, and a throttled virtual NIC made
    ``sendto`` block for up to ~100 ms, which stalled both loops). The loopback copy is all that processes on one
    machine need. ``HIL_MULTICAST_LOOPBACK=0`` in the environment keeps python-can's behaviour (processes on
    several hosts of one LAN). Best effort: a kernel that refuses leaves the socket as python-can made it.
    Idempotent: a socket already pinned stays as it is.
    """
    if group is None or os.environ.get("HIL_MULTICAST_LOOPBACK", "1") == "0":
        return
    try:
        if ":" in group:
            lo = socket.if_nametoindex("lo")
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_IF, lo)
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_JOIN_GROUP,
                            socket.inet_pton(socket.AF_INET6, group) + struct.pack("@I", lo))
            any_if = socket.inet_pton(socket.AF_INET6, group) + struct.pack("@I", 0)
            drop = (socket.IPPROTO_IPV6, socket.IPV6_LEAVE_GROUP, any_if)
        else:
            grp = socket.inet_aton(group)
            lo4 = socket.inet_aton("127.0.0.1")
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, lo4)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, grp + lo4)
            drop = (socket.IPPROTO_IP, socket.IP_DROP_MEMBERSHIP, grp + struct.pack("@I", socket.INADDR_ANY))
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:  # a member on the loopback already: this socket was pinned before
            return
        log.warning("udp_multicast: could not pin group %s to the loopback interface (%s); frames also leave "
                    "this host", group, exc)
        return
    try:
        sock.setsockopt(*drop)  # the default-route membership python-can made
    except OSError:
        pass  # already gone, or the kernel picked the loopback itself
    log.info("udp_multicast group %s pinned to the loopback interface", group)


def is_udp_multicast(bus: can.BusABC) -> bool:
    """python-can's udp_multicast bus (or :class:`hil.rig.udpframing.FastUdpMulticastBus`, which is one)."""
    return type(bus).__name__ in ("UdpMulticastBus", "FastUdpMulticastBus")  # no import of the interface for others


def tune_bus(bus: can.BusABC, rcvbuf_bytes: int = RCVBUF_BYTES) -> int | None:
    """Raise a udp_multicast bus's socket receive buffer; returns the size the kernel reports (None: not a socket bus).

    It also gives the bus :mod:`hil.rig.udpframing`'s codec of python-can's framing (the same bytes on the wire;
    ``HIL_UDP_FRAMING=msgpack`` in the environment keeps python-can's own).

    SO_RCVBUFFORCE (root only) ignores net.core.rmem_max; without root SO_RCVBUF is capped by it, so the size
    actually obtained is logged.
    """
    if not is_udp_multicast(bus):
        return None
    if os.environ.get("HIL_UDP_FRAMING", "fast").lower() != "msgpack":
        from hil.rig.udpframing import adopt

        adopt(bus)  # python-can's framing, byte for byte, at a third of the cost per frame
    try:
        fd = bus.fileno()
    except (NotImplementedError, OSError):
        return None
    if fd < 0:
        return None
    # A dup of the descriptor names the same socket: setting options on it tunes the bus's own socket.
    sock = socket.socket(fileno=os.dup(fd))
    try:
        how = "SO_RCVBUF"
        forced = False
        if _SO_RCVBUFFORCE is not None:
            try:
                sock.setsockopt(socket.SOL_SOCKET, _SO_RCVBUFFORCE, rcvbuf_bytes)
                forced = True
                how = "SO_RCVBUFFORCE"
            except OSError:  # EPERM without CAP_NET_ADMIN
                pass
        if not forced:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
        got = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        group = getattr(bus, "channel", None) or getattr(getattr(bus, "_multicast", None), "group", None)
        _pin_to_loopback(sock, str(group) if group else None)
    finally:
        sock.close()
    # Linux reports twice the requested size (bookkeeping overhead); below the request means rmem_max capped it.
    level = logging.INFO if got >= rcvbuf_bytes else logging.WARNING
    log.log(level, "udp_multicast receive buffer: asked %d bytes via %s, kernel reports %d", rcvbuf_bytes, how, got)
    return got


def receive_only(bus: can.BusABC, can_ids: tuple[int, ...]) -> None:
    """Let ``bus`` deliver only these 11-bit ids: in the kernel on SocketCAN (a busy real bus costs the loop
    nothing) and on udp_multicast (:func:`udp_kernel_filter`: our own looped-back frames never wake the loop),
    in python-can elsewhere (and on udp_multicast too, behind the kernel's). Error frames are not affected
    (SocketCAN has a separate error mask)."""
    bus.set_filters([{"can_id": can_id, "can_mask": 0x7FF, "extended": False} for can_id in can_ids])
    udp_kernel_filter(bus, accept=can_ids)


def ignore_looped_back(bus: can.BusABC, own_ids: tuple[int, ...]) -> None:
    """On udp_multicast, drop in the kernel the frames with these 11-bit ids: a node's own frames, which multicast
    loops back to its own socket (every process on the group receives every frame, the sender included)."""
    udp_kernel_filter(bus, drop=own_ids)


# python-can's udp_multicast framing (can.interfaces.udp_multicast.utils.pack_message): a msgpack map of 11 entries
# in a fixed order. Byte offsets in the UDP datagram as a socket filter sees it (the 8-byte UDP header first).
_UDP = 8
_LAYOUT_CHECKS: tuple[tuple[int, int], ...] = (
    (_UDP + 0, 0x8B),  # fixmap, 11 entries
    (_UDP + 1, 0xA9),  # fixstr "timestamp"
    (_UDP + 11, 0xCB),  # float64
    (_UDP + 20, 0xAE),  # fixstr "arbitration_id"
    (_UDP + 35, 0xCD),  # uint16: an id in 256..65535 (every id of the wire contract; smaller ones: kept)
    (_UDP + 38, 0xAE),  # fixstr "is_extended_id"
    (_UDP + 53, 0xC2),  # False: an 11-bit id
    (_UDP + 54, 0xAF),  # fixstr "is_remote_frame"
    (_UDP + 71, 0xAE),  # fixstr "is_error_frame"
    (_UDP + 86, 0xC2),  # False: a data or remote frame, not an error frame
)
_ID_OFFSET = _UDP + 36  # big-endian uint16
_SO_ATTACH_FILTER = 26  # Linux asm-generic/socket.h; Python does not export it
_BPF_LD_B_ABS, _BPF_LD_H_ABS, _BPF_JEQ_K, _BPF_RET_K = 0x30, 0x28, 0x15, 0x06
_KEEP = 0x40000  # "keep up to this many bytes": the whole datagram


def udp_filter_program(*, accept: tuple[int, ...] | None = None, drop: tuple[int, ...] = ()) -> list[tuple[int, int, int, int]]:
    """A classic BPF program (code, jt, jf, k) for a udp_multicast socket: a datagram in python-can's framing of an
    11-bit frame that is not an error frame is kept iff its id is in ``accept`` (when given) and not in ``drop``;
    anything else is kept (python-can's software filter still judges it), so the filter never hides a frame it
    cannot read."""
    ids = tuple(accept) if accept is not None else tuple(drop)
    n_checks = len(_LAYOUT_CHECKS)
    keep_all = 2 * n_checks + 1 + len(ids) + 2  # index of the final "keep"
    match = keep_all - 1
    prog: list[tuple[int, int, int, int]] = []
    for offset, value in _LAYOUT_CHECKS:
        prog.append((_BPF_LD_B_ABS, 0, 0, offset))
        prog.append((_BPF_JEQ_K, 0, keep_all - len(prog) - 1, value))
    prog.append((_BPF_LD_H_ABS, 0, 0, _ID_OFFSET))
    for can_id in ids:
        prog.append((_BPF_JEQ_K, match - len(prog) - 1, 0, can_id))
    on_match, otherwise = (_KEEP, 0) if accept is not None else (0, _KEEP)
    prog.append((_BPF_RET_K, 0, 0, otherwise))
    prog.append((_BPF_RET_K, 0, 0, on_match))
    prog.append((_BPF_RET_K, 0, 0, _KEEP))
    if any(jt > 255 or jf > 255 for _, jt, jf, _ in prog):
        raise ValueError(f"too many ids for one socket filter: {len(ids)}")
    return prog


def udp_kernel_filter(bus: can.BusABC, *, accept: tuple[int, ...] | None = None, drop: tuple[int, ...] = ()) -> bool:
    """Attach :func:`udp_filter_program` to a udp_multicast bus's socket (Linux); True if attached.

    Why: every process on the group receives every frame, its own included, and python-can unpacks each one
    (msgpack + a Message, ~8 us with the receive) before its software filter drops it; in a lockstep sample the
    emulator reads back its own J1 and J2, the controller its own COMMAND. In the kernel they cost nothing. Other
    buses, other OSes: nothing happens (False); the software filter stays the rule either way.
    """
    if not is_udp_multicast(bus) or not sys.platform.startswith("linux") or not (accept or drop):
        return False
    try:
        fd = bus.fileno()
    except (NotImplementedError, OSError):
        return False
    if fd < 0:
        return False
    prog = udp_filter_program(accept=accept, drop=drop)
    code = ctypes.create_string_buffer(b"".join(struct.pack("HBBI", *ins) for ins in prog))
    fprog = struct.pack("HL", len(prog), ctypes.addressof(code))  # struct sock_fprog; the kernel copies the code
    sock = socket.socket(fileno=os.dup(fd))
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_FILTER, fprog)
    except OSError as exc:
        log.info("udp_multicast: no kernel filter (%s); python-can filters in user space", exc)
        return False
    finally:
        sock.close()
    return True


def free_udp_port() -> int:
    """A UDP port the kernel has free now: a private udp_multicast "bus" for one run (no other run hears it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("", 0))
        return int(probe.getsockname()[1])
