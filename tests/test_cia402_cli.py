"""``hil run --drive cia402`` as a user runs it: usage errors, a refusal through the CLI, the closed loop with
``plant-emulator --protocol cia402`` as two processes over udp_multicast (lockstep) and through the lab in free-run,
and the stop sequence on SIGINT / SIGTERM as a third listener on the bus sees it."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import bus_kwargs
from rig_helpers import builtin_law, run_pair

from firmware_proto.calibration import load_calibration
from firmware_proto.cia402 import state_machine as sm
from hil.cia402 import Cia402Settings
from hil.cli.main import main as hil_main
from hil.lab import BusSpec, EmulatorSpec, run_against_emulator
from hil.loop import LoopConfig
from hil.references import StepReference
from hil.rig.process import ExitCode, Mode
from plant_emulator.cia402.config import Cia402Config
from plant_emulator.cia402.node import Cia402Node, Cia402Thread

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
CAL = load_calibration()
RAD_PER_COUNT = 2 * 3.141592653589793 / 8192


def udp_bus() -> tuple[dict[str, object], list[str]]:
    kwargs = bus_kwargs("udp_multicast")
    return kwargs, ["-i", "udp_multicast", "-c", str(kwargs["channel"]), "--bus-kwargs", f"port={kwargs['port']}"]


@pytest.mark.parametrize(("argv", "words"), [
    (["--drive", "v1", "--node-ids", "1,2"], "--node-ids: only for --drive cia402"),
    (["--rpdo", "event"], "--rpdo: only for --drive cia402"),
    (["--drive", "cia402", "--node-id", "3"], "--node-id: only for --drive v1"),
    (["--drive", "cia402", "--eds", "/nonexistent/drive.eds"], "--eds: cannot read /nonexistent/drive.eds"),
    (["--drive", "cia402", "--rate", "2000"], "--rate: 2000 Hz does NOT fit: 2,000 Hz x (SYNC + 4 TPDOs + 2 RPDOs"),
])  # fmt: skip
def test_usage_errors_name_the_option(argv: list[str], words: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert hil_main(["run", "-i", "virtual", "-c", "unused", *argv]) == ExitCode.USAGE
    assert words in capsys.readouterr().err


def test_node_ids_are_checked_by_argparse(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        hil_main(["run", "--drive", "cia402", "--node-ids", "2,2"])
    assert info.value.code == ExitCode.USAGE
    assert "two different node ids 1..127" in capsys.readouterr().err


def test_a_refusal_through_the_cli_is_a_message_and_exit_1(capsys: pytest.CaptureFixture[str]) -> None:
    kwargs = bus_kwargs("virtual")
    bus = can.Bus(**kwargs)  # type: ignore[arg-type]
    config = Cia402Config(mode=Mode.LOCKSTEP, device_type=0x0002_0191, lockstep_timeout_s=5.0)
    try:
        with Cia402Thread(Cia402Node(bus, config), finish_timeout_s=0.0):
            code = hil_main(["run", "-i", "virtual", "-c", str(kwargs["channel"]), "--drive", "cia402", "--mode",
                             "lockstep", "--duration", "0.1", "--start-timeout", "3"])  # fmt: skip
    finally:
        bus.shutdown()
    out = capsys.readouterr()
    assert code == ExitCode.STOPPED
    assert "hil run: drive start-up: node 1 is not a CiA 402 drive: 0x1000 device type = 0x00020191" in out.out
    assert "Traceback" not in out.out + out.err


def test_lockstep_closed_loop_as_two_processes_over_udp_multicast(tmp_path: Path) -> None:
    _, bus = udp_bus()
    pair = run_pair(
        [*bus, "--protocol", "cia402", "--mode", "lockstep", "--duration", "2", "--payload", "0.2", "--friction", "none",
         "--record", str(tmp_path / "truth.parquet")],
        [*bus, "--drive", "cia402", "--mode", "lockstep", "--duration", "2", "--record", str(tmp_path / "run.parquet")],
        cwd=ROOT, env=ENV,
    )  # fmt: skip
    pair.assert_ok()
    ctl = pair.controller
    assert "CiA 402 nodes 1,2 (RPDO sync)" in ctl.stdout
    assert "complete: answered 2000 of 2000 samples reached (skipped 0, missed 0)" in ctl.stdout
    assert "drive: ENABLED" in ctl.stdout
    table = pq.read_table(tmp_path / "run.parquet").to_pydict()
    for j in (1, 2):
        tail = np.abs(np.array(table[f"q{j}"][-300:]) - np.array(table[f"q{j}_ref"][-300:])).mean()
        assert tail / RAD_PER_COUNT < 5
    assert pq.read_table(tmp_path / "truth.parquet").num_rows == 2001


ATTEMPTS = 3  # a free-run stop for timing only (stale feedback, the drives' RPDO timer) is retried, as hil demo does


def test_free_run_closed_loop_over_udp_multicast_through_the_lab(tmp_path: Path) -> None:
    """The emulator child free-runs on wall time; SYNC comes from python-can's send_periodic (a thread on
    udp_multicast). The allowances are the demo's: this VM pauses processes for 20-75 ms now and then. ``settle``:
    the drives stay switched on (no RPDO timer runs) until the loop's first answer enables them."""
    drive = Cia402Settings(rpdo_timeout_ms=100)
    config = LoopConfig(CAL, StepReference(), mode=Mode.FREE_RUN, duration_s=2.0, stale_periods=100.0, settle_s=0.3)
    for attempt in range(ATTEMPTS):
        outcome = run_against_emulator(
            BusSpec.private_udp(int(bus_kwargs("udp_multicast")["port"])),  # type: ignore[call-overload]
            EmulatorSpec(mode=Mode.FREE_RUN, payload_kg=0.2, friction="none", protocol="cia402"),
            config, builtin_law("isdob", actuation_delay_periods=1), log_path=tmp_path / f"emulator-{attempt}.log",
            record=tmp_path / f"run-{attempt}.parquet", drive=drive,
        )  # fmt: skip
        if outcome.ok or not outcome.timing_fault:
            break
    assert outcome.ok, (outcome.result.message, outcome.emulator_log)
    c = outcome.result.summary.counts
    assert c.answered + c.skipped + c.missed == c.reached == 2000 and c.answered > c.reached // 2  # a loaded VM skips some
    table = pq.read_table(tmp_path / f"run-{attempt}.parquet").to_pydict()
    for j in (1, 2):
        tail = np.abs(np.array(table[f"q{j}"][-300:]) - np.array(table[f"q{j}_ref"][-300:])).mean()
        assert tail / RAD_PER_COUNT < 10, (j, tail / RAD_PER_COUNT)


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, ExitCode.SIGINT), (signal.SIGTERM, ExitCode.SIGTERM)])
def test_the_stop_sequence_on_a_signal(sig: signal.Signals, code: int) -> None:
    """A long lockstep run, the controller signalled while it runs: its last frames are RPDO1 with torque 0 and
    controlword 0x06 to both drives, one SYNC, NMT stop to both; the drives answer that SYNC ready to switch on."""
    kwargs, bus = udp_bus()
    listener = can.Bus(**kwargs)  # type: ignore[arg-type]
    emulator = subprocess.Popen(
        [sys.executable, "-m", "plant_emulator", *bus, "--protocol", "cia402", "--mode", "lockstep",
         "--lockstep-timeout", "60"], cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    controller = subprocess.Popen(
        [sys.executable, "-m", "hil", "run", *bus, "--drive", "cia402", "--mode", "lockstep", "--duration", "600"],
        cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    frames: list[can.Message] = []
    try:
        deadline = time.monotonic() + 60.0
        enabled = 0
        while enabled < 200 and time.monotonic() < deadline:  # the run is under way: 200 enabled samples seen
            msg = listener.recv(0.5)
            if msg is not None and msg.arbitration_id == 0x181 and sm.state_of(msg.data[0]) is sm.State.OPERATION_ENABLED:
                enabled += 1
        assert enabled == 200, "the controller never got the drives to operation enabled"
        controller.send_signal(sig)
        out, err = controller.communicate(timeout=60)
        until = time.monotonic() + 30.0
        while time.monotonic() < until and (msg := listener.recv(1.0)) is not None:
            frames.append(msg)
            if msg.arbitration_id == 0 and bytes(msg.data) == b"\x02\x02":
                break
        until = time.monotonic() + 1.0
        while time.monotonic() < until and (msg := listener.recv(0.1)) is not None:
            frames.append(msg)  # the drives' last TPDOs (their heartbeats go on until the emulator ends)
    finally:
        for proc in (controller, emulator):
            if proc.poll() is None:
                proc.terminate()
                proc.wait(10)
        listener.shutdown()
    assert controller.returncode == code, out + err
    assert "interrupted: stop requested (signal)" in out
    ours = [(m.arbitration_id, bytes(m.data)) for m in frames if m.arbitration_id in (0x000, 0x080, 0x201, 0x202)]
    assert ours[-5:] == [(0x201, struct.pack("<Hh", 0x06, 0)), (0x202, struct.pack("<Hh", 0x06, 0)), (0x080, b""),
                         (0x000, b"\x02\x01"), (0x000, b"\x02\x02")]
    last_sync = max(i for i, m in enumerate(frames) if m.arbitration_id == 0x080)
    after = {m.arbitration_id: m.data for m in frames[last_sync:] if m.arbitration_id in (0x181, 0x182)}
    assert {node: sm.state_of(struct.unpack_from("<H", data)[0]) for node, data in after.items()} == {
        0x181: sm.State.READY_TO_SWITCH_ON, 0x182: sm.State.READY_TO_SWITCH_ON}


def test_a_signal_during_the_start_up_ends_it_at_once() -> None:
    """No drive answers (the start-up waits for boot-ups up to --start-timeout): SIGINT ends the wait within a poll,
    exit 130, and the drives that might be there get NMT stop."""
    kwargs, bus = udp_bus()
    listener = can.Bus(**kwargs)  # type: ignore[arg-type]
    controller = subprocess.Popen(
        [sys.executable, "-m", "hil", "run", *bus, "--drive", "cia402", "--start-timeout", "60"],
        cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:  # the start-up is under way once its reset communication is on the bus
            msg = listener.recv(0.5)
            if msg is not None and msg.arbitration_id == 0 and bytes(msg.data) == b"\x82\x01":
                break
        time.sleep(0.5)
        signalled = time.monotonic()
        controller.send_signal(signal.SIGINT)
        out, err = controller.communicate(timeout=30)
        took = time.monotonic() - signalled
        stops = []
        until = time.monotonic() + 5.0
        while time.monotonic() < until and (msg := listener.recv(0.5)) is not None:
            if msg.arbitration_id == 0:
                stops.append(bytes(msg.data))
    finally:
        if controller.poll() is None:
            controller.kill()
            controller.wait()
        listener.shutdown()
    assert controller.returncode == ExitCode.SIGINT, out + err
    assert "interrupted: stop requested (signal) during the drive's start-up" in out
    assert took < 20.0  # not the 60 s of --start-timeout
    assert stops[-2:] == [b"\x02\x01", b"\x02\x02"]
