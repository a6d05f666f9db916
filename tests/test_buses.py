"""The embedded default bus stays on this machine and has room for bursts."""

from __future__ import annotations

import argparse
import logging
import os
import socket

import can
import pytest
from can.interfaces.udp_multicast import UdpMulticastBus
from conftest import free_udp_port

from hil.rig.buses import RCVBUF_BYTES, open_bus, receive_only, tune_bus
from hil.rig.udpframing import FastUdpMulticastBus


def _multicast_if(bus: can.BusABC) -> str:
    sock = socket.socket(fileno=os.dup(bus.fileno()))
    try:
        return socket.inet_ntoa(sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4))
    finally:
        sock.close()


def test_open_bus_pins_udp_multicast_to_loopback_and_enlarges_the_receive_buffer() -> None:
    ns = argparse.Namespace(bus_kwargs={"port": free_udp_port()})
    bus = open_bus(ns)
    try:
        assert isinstance(bus, UdpMulticastBus)
        assert type(bus) is FastUdpMulticastBus  # python-can's framing through hil.rig.udpframing's codec
        assert _multicast_if(bus) == "127.0.0.1"  # frames never leave the host through the default route
        sock = socket.socket(fileno=os.dup(bus.fileno()))
        try:
            assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= RCVBUF_BYTES
        finally:
            sock.close()
    finally:
        bus.shutdown()


def test_pinned_buses_still_hear_each_other_without_loss_or_duplicates() -> None:
    port = free_udp_port()
    a = open_bus(argparse.Namespace(bus_kwargs={"port": port}))
    b = open_bus(argparse.Namespace(bus_kwargs={"port": port}))
    try:
        for i in range(500):
            a.send(can.Message(arbitration_id=0x181, data=i.to_bytes(8, "little"), is_extended_id=False))
        got = []
        while (msg := b.recv(0.5)) is not None:
            got.append(int.from_bytes(msg.data, "little"))
        assert got == list(range(500))
    finally:
        a.shutdown()
        b.shutdown()


def test_tuning_a_bus_again_changes_nothing_and_warns_nothing(caplog: pytest.LogCaptureFixture) -> None:
    port = free_udp_port()
    a = open_bus(argparse.Namespace(bus_kwargs={"port": port}))  # tuned (this suite's conftest tunes it first too)
    b = open_bus(argparse.Namespace(bus_kwargs={"port": port}))
    try:
        with caplog.at_level(logging.INFO, logger="hil.rig.buses"):
            tune_bus(a)
        assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
        assert _multicast_if(a) == "127.0.0.1"
        a.send(can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False))
        msg = b.recv(2.0)
        assert msg is not None and msg.arbitration_id == 0x181
    finally:
        a.shutdown()
        b.shutdown()


def test_receive_only_delivers_just_the_named_ids() -> None:
    port = free_udp_port()
    sender = open_bus(argparse.Namespace(bus_kwargs={"port": port}))
    listener = open_bus(argparse.Namespace(bus_kwargs={"port": port}))
    receive_only(listener, (0x181, 0x381))
    try:
        for arbitration_id in (0x123, 0x181, 0x201, 0x381, 0x181 | 0x400):
            sender.send(can.Message(arbitration_id=arbitration_id, data=bytes(8), is_extended_id=False))
        got = []
        while (msg := listener.recv(0.3)) is not None:
            got.append(msg.arbitration_id)
        assert got == [0x181, 0x381]
    finally:
        sender.shutdown()
        listener.shutdown()
