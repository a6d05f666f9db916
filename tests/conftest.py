"""Shared fixtures: buses that never read the user's python-can config, one pair per interface."""

from __future__ import annotations

import itertools
import os
import random
import socket
from collections.abc import Iterator

import can
import can.util
import pytest
from can.interfaces.udp_multicast import UdpMulticastBus
from hypothesis import settings

from hil.rig.buses import tune_bus

# Every property test draws the same examples on every run and machine (CI must never flake on a new draw; a seed
# that found something is a test of its own), and no example is timed: this is a shared 2-core VM.
settings.register_profile("rig", derandomize=True, deadline=None, database=None)
settings.load_profile("rig")

# Tests must not depend on ~/.canrc or CAN_* variables of whoever runs them.
can.util.CONFIG_FILES[:] = []
for _var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
    os.environ.pop(_var, None)

# Every udp_multicast bus a test opens stays on the loopback interface (hil.rig.buses.tune_bus), as the project's
# own buses do: test traffic never leaves this host, and large receive buffers keep bursts.
_udp_init = UdpMulticastBus.__init__


def _udp_init_on_loopback(self: UdpMulticastBus, *args: object, **kwargs: object) -> None:
    _udp_init(self, *args, **kwargs)  # type: ignore[arg-type]
    tune_bus(self)


UdpMulticastBus.__init__ = _udp_init_on_loopback  # type: ignore[method-assign]

_ports = itertools.count(random.Random(os.getpid()).randrange(20000, 40000, 16))


def free_udp_port() -> int:
    """A UDP port no other test (or a running demo) uses, so multicast tests do not hear each other."""
    while True:
        port = next(_ports)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind(("", port))
            except OSError:
                continue
        return port


_virtual_channels = itertools.count()


def bus_kwargs(interface: str) -> dict[str, object]:
    """Keyword arguments for ``can.Bus`` that give a private channel on ``interface``."""
    if interface == "virtual":
        return {"interface": "virtual", "channel": f"test-{os.getpid()}-{next(_virtual_channels)}"}
    if interface == "udp_multicast":
        return {"interface": "udp_multicast", "channel": "239.74.163.2", "port": free_udp_port()}
    if interface == "socketcan":
        return {"interface": "socketcan", "channel": "vcan0"}
    raise ValueError(f"unknown interface {interface!r}")


def vcan0_present() -> bool:
    return os.path.exists("/sys/class/net/vcan0")


SOCKETCAN_SKIP_REASON = (
    "no vcan0 on this host (kernel without SocketCAN?): run `.ci/vcan-vm -- uv run pytest -m socketcan` "
    "to run these tests in a throwaway VM"
)


@pytest.fixture(params=["virtual", "udp_multicast"])
def bus_pair(request: pytest.FixtureRequest) -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """Two ends of one private bus, re-run on each interface this host has (python-can back2back style)."""
    kwargs = bus_kwargs(request.param)
    a = can.Bus(**kwargs)
    b = can.Bus(**kwargs)
    try:
        yield a, b
    finally:
        a.shutdown()
        b.shutdown()


def c_core_or_skip() -> None:
    """Build (once) and load the C drive core, or skip the test with the reason (no C compiler, build error)."""
    from plant_emulator.ccore import CCoreUnavailable, load_library

    try:
        load_library()
    except CCoreUnavailable as exc:
        pytest.skip(str(exc))


def native_engine_or_skip() -> None:
    """Skip (with the reason) where the native drive node cannot be built: no compiler, or no Python headers."""
    from plant_emulator.ccore import CCoreUnavailable
    from plant_emulator.engine import load_engine

    try:
        load_engine()
    except CCoreUnavailable as exc:
        pytest.skip(str(exc))


@pytest.fixture(params=["python", "c", "native"])
def drive_core(request: pytest.FixtureRequest) -> str:
    """Each drive-node core in turn: the Python one, the C one and the native node (C core, plant and sensors);
    the compiled ones are skipped, with the reason, where they cannot be built."""
    if request.param == "c":
        c_core_or_skip()
    elif request.param == "native":
        native_engine_or_skip()
    return str(request.param)
