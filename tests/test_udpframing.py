"""hil.rig.udpframing writes and reads python-can's udp_multicast framing exactly as python-can does."""

from __future__ import annotations

import argparse
from typing import Any

import can
import pytest
from can.interfaces.udp_multicast import UdpMulticastBus
from can.interfaces.udp_multicast.utils import pack_message, unpack_message
from conftest import free_udp_port
from hypothesis import example, given
from hypothesis import strategies as st

from hil.rig.buses import open_bus
from hil.rig.canframe import data_frame
from hil.rig.udpframing import FastUdpMulticastBus, adopt, pack, unpack

FIELDS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel", "dlc",
          "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator")  # fmt: skip

# One of this rig's FEEDBACK_J1 frames as python-can 4.6 puts it on the wire (golden vector).
GOLDEN = bytes.fromhex(
    "8ba974696d657374616d70cb3ff8000000000000ae6172626974726174696f6e5f6964cd0181ae69735f657874656e6465645f6964c2"
    "af69735f72656d6f74655f6672616d65c2ae69735f6572726f725f6672616d65c2a76368616e6e656cc0a3646c6308a464617461c408"
    "0102030405060708a569735f6664c2ae626974726174655f737769746368c2b56572726f725f73746174655f696e64696361746f72c2"
)


def _attrs(msg: can.Message) -> dict[str, Any]:
    return {name: getattr(msg, name) for name in FIELDS}


def _outcome(fn: Any, *args: Any) -> tuple[str, Any]:
    try:
        return "ok", _attrs(fn(*args))
    except Exception as exc:  # the comparison is of which error, not of handling it
        return "error", type(exc)


messages = st.builds(
    lambda ts, arb, ext, rtr, err, channel, dlc, data, fd, brs, esi: can.Message(
        timestamp=ts, arbitration_id=arb, is_extended_id=ext, is_remote_frame=rtr, is_error_frame=err,
        channel=channel, dlc=dlc, data=data, is_fd=fd, bitrate_switch=brs, error_state_indicator=esi, check=False),
    st.floats(allow_nan=False) | st.sampled_from([0.0, 1.5, 1e9]),
    st.integers(0, 0x7FF) | st.integers(0, (1 << 32) - 1) | st.integers(1 << 32, 1 << 40),
    st.booleans(), st.booleans(), st.booleans(),
    st.none() | st.text(max_size=40) | st.integers(-5, 5),
    st.integers(0, 70),
    st.binary(max_size=70),
    st.booleans(), st.booleans(), st.booleans(),
)  # fmt: skip


@pytest.mark.parametrize("arbitration_id", [0, 0x7F, 0x80, 0xFF, 0x100, 0x7FF, 0xFFFF, 0x10000, 0x1FFFFFFF, 0xFFFFFFFF])
def test_every_id_width_of_msgpack_both_ways(arbitration_id: int) -> None:
    msg = can.Message(arbitration_id=arbitration_id, is_extended_id=arbitration_id > 0x7FF, data=b"\x01\x02", check=False)
    raw = pack_message(msg)
    assert pack(msg) == raw
    assert _outcome(unpack, raw, 1.0) == _outcome(lambda r, t: unpack_message(r, replace={"timestamp": t}, check=True),
                                                  raw, 1.0)


def test_golden_vector_both_ways() -> None:
    msg = data_frame(0x181, bytes(range(1, 9)))
    msg.timestamp = 1.5
    assert pack(msg) == pack_message(msg) == GOLDEN
    got = unpack(pack(msg), 2.25)
    assert _attrs(got) == _attrs(unpack_message(pack(msg), replace={"timestamp": 2.25}, check=True))
    assert got.arbitration_id == 0x181 and bytes(got.data) == bytes(range(1, 9)) and got.timestamp == 2.25


@given(messages)
@example(data_frame(0x7FF, b"\xff" * 8))
@example(data_frame(0x80, b""))
def test_pack_is_pack_message_byte_for_byte(msg: can.Message) -> None:
    assert pack(msg) == pack_message(msg)


@given(messages, st.floats(0.0, 1e10))
def test_unpack_reads_what_python_can_reads_and_refuses_what_it_refuses(msg: can.Message, stamp: float) -> None:
    raw = pack_message(msg)
    assert _outcome(unpack, raw, stamp) == _outcome(
        lambda r, t: unpack_message(r, replace={"timestamp": t}, check=True), raw, stamp)


@given(st.integers(0, len(GOLDEN) - 1), st.integers(0, 255), st.integers(-3, 3), st.floats(allow_infinity=True))
@example(0, 0x8B, -1, 1.0)  # truncated by one byte
@example(107, 0x07, 0, 1.0)  # dlc 7 with 8 data bytes
@example(0, 0x8B, 0, -1.0)  # a negative timestamp
def test_damaged_datagrams_get_python_cans_verdict(at: int, value: int, resize: int, stamp: float) -> None:
    raw = bytearray(GOLDEN)
    if at < len(raw):
        raw[at] = value
    raw = raw[: len(raw) + resize] if resize < 0 else raw + bytes(resize)
    assert _outcome(unpack, bytes(raw), stamp) == _outcome(
        lambda r, t: unpack_message(r, replace={"timestamp": t}, check=True), bytes(raw), stamp)


def test_a_fast_bus_and_a_plain_python_can_bus_hear_each_other(monkeypatch: pytest.MonkeyPatch) -> None:
    port = free_udp_port()
    fast = open_bus(argparse.Namespace(bus_kwargs={"port": port}))
    monkeypatch.setenv("HIL_UDP_FRAMING", "msgpack")  # python-can's own codec for the other end
    plain = can.Bus(interface="udp_multicast", channel="239.74.163.2", port=port)
    try:
        assert type(fast) is FastUdpMulticastBus and type(plain) is UdpMulticastBus
        sent = [data_frame(0x181, i.to_bytes(8, "little")) for i in range(50)]
        sent.append(can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=b"\x01"))
        sent.append(can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=4))
        for msg in sent:
            plain.send(msg)
        heard = [fast.recv(2.0) for _ in sent]
        for msg in sent:
            fast.send(msg)
        echoed = [plain.recv(2.0) for _ in sent]
        for got in (heard, echoed):
            assert [m is not None and (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.dlc, bytes(m.data))
                    for m in got] == [(m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.dlc, bytes(m.data))
                                      for m in sent]  # fmt: skip
            assert all(m is not None and m.timestamp > 0 for m in got)  # the kernel's receive time, as python-can's
    finally:
        fast.shutdown()
        plain.shutdown()


def test_adopt_takes_only_python_cans_udp_bus() -> None:
    bus = can.Bus(interface="virtual", channel="udpframing-adopt")
    try:
        assert adopt(bus) is False and type(bus) is not FastUdpMulticastBus
    finally:
        bus.shutdown()


def test_fd_frames_on_a_classic_bus_are_refused_as_python_can_refuses_them() -> None:
    port = free_udp_port()
    bus = open_bus(argparse.Namespace(bus_kwargs={"port": port, "fd": False}))
    try:
        with pytest.raises(can.CanOperationError, match="FD"):
            bus.send(can.Message(arbitration_id=1, is_fd=True, data=bytes(12)))
    finally:
        bus.shutdown()
