"""SocketCAN on a real kernel CAN stack (vcan0): the closed loop as two processes, and what only a kernel does.

Marked ``socketcan`` and skipped where vcan0 is absent (this VM's kernel has no CAN); ``.ci/run`` runs them in
``.ci/vcan-vm``. No timing assertions: under software emulation a frame round trip takes about 0.6 ms.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pyarrow.parquet as pq
import pytest
from conftest import SOCKETCAN_SKIP_REASON, vcan0_present
from rig_helpers import builtin_law, run_pair

from firmware_proto.calibration import load_calibration
from firmware_proto.frames import DriveState, Fault, encode_command, frame_ids
from hil.loop import ControlLoop, LoopConfig
from hil.references import StepReference
from hil.rig.buses import receive_only
from hil.rig.process import ExitCode, Mode
from plant_emulator.node import CoreKind, DriveNode, NodeConfig, NodeThread
from plant_emulator.physics import NO_FRICTION, PlantConfig

pytestmark = [pytest.mark.socketcan, pytest.mark.skipif(not vcan0_present(), reason=SOCKETCAN_SKIP_REASON)]

ROOT = Path(__file__).resolve().parents[1]
COUNT_RAD = 2 * math.pi / 8192
BUS = ["-i", "socketcan", "-c", "vcan0"]


def vcan(**kwargs: object) -> can.BusABC:
    return can.Bus(interface="socketcan", channel="vcan0", **kwargs)


def test_lockstep_closed_loop_as_two_processes_on_vcan0(tmp_path: Path, drive_core: str) -> None:
    """plant-emulator and hil run as separate processes on vcan0: step (24), I-SDOB, 0.3 kg vs the 0.2 kg model."""
    node = "41"  # a node id no other test uses, so a leftover process cannot answer for this one
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    run_pair(
        [*BUS, "--node-id", node, "--mode", "lockstep", "--duration", "2", "--payload", "0.3", "--friction", "none",
         "--record", str(tmp_path / "truth.parquet"), "--drive-core", drive_core,
         # the controller may still be importing when the drive's sample 0 goes out (over 10 s seen in CI)
         "--lockstep-timeout", "120"],
        [*BUS, "--node-id", node, "--mode", "lockstep", "--duration", "2", "--reference", "step", "--controller",
         "isdob", "--record", str(tmp_path / "run.parquet"),
         # both processes import for seconds under the VM's software emulation; this test is not about start-up
         "--start-timeout", "60"],
        cwd=ROOT, env=env, timeout_s=300,
    ).assert_ok()
    run = pq.read_table(tmp_path / "run.parquet").to_pydict()
    assert len(run["t"]) == 2000
    for j in (1, 2):
        tail = [abs(q - r) for q, r in zip(run[f"q{j}"][-300:], run[f"q{j}_ref"][-300:], strict=True)]
        assert sum(tail) / len(tail) < 5 * COUNT_RAD, (j, sum(tail) / len(tail) / COUNT_RAD)
    assert pq.read_table(tmp_path / "truth.parquet").num_rows == 2001


def test_kernel_filters_drop_foreign_frames_before_python_sees_them() -> None:
    """hil.rig.buses.receive_only (what hil run and hil demo install) makes the kernel, not python-can, drop other
    ids: the bus's raw receive path never returns them."""
    ids = frame_ids(42)
    listener = vcan()
    receive_only(listener, (ids.feedback_j1,))
    sender = vcan()
    try:
        for arbitration_id in (0x123, ids.feedback_j2, ids.feedback_j1, 0x7FF):
            sender.send(can.Message(arbitration_id=arbitration_id, data=bytes(8), is_extended_id=False))
        got = []
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            msg, already_filtered = listener._recv_internal(timeout=0.2)  # the bus's own (kernel) receive path
            if msg is None:
                break
            got.append(msg.arbitration_id)
            assert already_filtered, "python-can says these filters were not applied in the kernel"
        assert got == [ids.feedback_j1]
    finally:
        listener.shutdown()
        sender.shutdown()


def test_drive_ignores_error_and_remote_frames_and_rejects_bad_lengths_on_a_kernel_bus(drive_core: str) -> None:
    """Error frames (delivered by the kernel's error filter), remote frames and a short COMMAND reach the drive;
    it counts them and a controller run next to them still completes."""
    cal = load_calibration().replace(node_id=43)
    ids = cal.ids
    drive_bus, ctl_bus, injector = vcan(), vcan(), vcan()
    node = DriveNode(drive_bus, NodeConfig(calibration=cal, mode=Mode.LOCKSTEP, duration_s=0.3,
                                           plant=PlantConfig(friction=NO_FRICTION), drive_core=CoreKind(drive_core)))
    try:
        with NodeThread(node, "drive-on-vcan0", finish_timeout_s=30.0) as served:
            injector.send(can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes(8), is_extended_id=False))
            injector.send(can.Message(arbitration_id=ids.command, is_remote_frame=True, dlc=8, is_extended_id=False))
            short = encode_command(ids.command, 0, 0, 0, 1, 1, 0)[:4]  # too short: the token does not matter
            injector.send(can.Message(arbitration_id=ids.command, data=short, is_extended_id=False))
            result = ControlLoop(ctl_bus, LoopConfig(cal, StepReference(), mode=Mode.LOCKSTEP, duration_s=0.3),
                                 builtin_law("isdob", cal)).run()
    finally:
        for b in (drive_bus, ctl_bus, injector):
            b.shutdown()
    assert result.exit_code == ExitCode.OK, result.message
    node_result = served.result
    assert node_result is not None
    assert node_result.exit_code == 0
    assert node_result.ignored_frames.get("error frames", 0) >= 1
    assert node_result.ignored_frames.get("remote frames", 0) >= 1
    assert node_result.rejected_by_cause.get(Fault.LENGTH, 0) == 1


def test_closed_loop_beside_broadcast_manager_traffic(drive_core: str) -> None:
    """A kernel broadcast-manager task (send_periodic over CAN_BCM) puts another node's frames on the bus while a
    lockstep loop runs: the drive, which takes every frame, counts and ignores them; the controller's kernel filter
    (as ``hil run`` sets it) keeps them from Python; the run completes.

    100 Hz, not a real bus's 1 kHz: under the VM's software emulation Python takes about a millisecond per frame,
    so two sockets of one process fed at 1 kHz fall behind for good, the kernel drops frames from their full
    receive queues (our own among them), and the run times out (seen in CI). That is the emulation's speed, not
    what this test is about."""
    cal = load_calibration().replace(node_id=44)
    drive_bus, ctl_bus, traffic = vcan(), vcan(), vcan()
    receive_only(ctl_bus, (cal.ids.feedback_j1, cal.ids.feedback_j2, cal.ids.status))
    foreign = can.Message(arbitration_id=frame_ids(45).feedback_j1, data=bytes(range(8)), is_extended_id=False)
    task = traffic.send_periodic(foreign, 0.010)
    assert type(task).__name__ == "CyclicSendTask"  # socketcan's BCM task, not python-can's thread fallback
    node = DriveNode(drive_bus, NodeConfig(calibration=cal, mode=Mode.LOCKSTEP, duration_s=0.5,
                                           plant=PlantConfig(friction=NO_FRICTION), drive_core=CoreKind(drive_core)))
    try:
        with NodeThread(node, "drive-on-vcan0", finish_timeout_s=30.0) as served:
            result = ControlLoop(ctl_bus, LoopConfig(cal, StepReference(), mode=Mode.LOCKSTEP, duration_s=0.5),
                                 builtin_law("isdob", cal)).run()
    finally:
        task.stop()
        for b in (drive_bus, ctl_bus, traffic):
            b.shutdown()
    assert result.exit_code == ExitCode.OK, result.message
    assert result.summary.samples == 500 and result.summary.missed_samples == 0
    node_result = served.result
    assert node_result is not None
    assert node_result.exit_code == 0 and node_result.ignored_frames.get("other ids", 0) > 0


def test_interface_down_and_up_mid_run_stops_the_controller_and_no_torque_follows() -> None:
    """``ip link set vcan0 down`` mid-run, then ``up`` (what a bus-off and its restart look like to a process):
    the controller stops for cause without hanging, its loop has ended before the interface is back, so no
    command of it follows; the free-running drive has zeroed the torque within its watchdog time of that end.

    The drive's own reason may be its watchdog or a stale answer: under the VM's software emulation the drive
    thread can still be reading commands the kernel queued for it before the outage, for samples it has since
    left behind, and the first of those latches FAULT (stale) before the watchdog would. Either way it is FAULT
    and the torque is zero."""
    cal = load_calibration().replace(node_id=47)
    watchdog_s = 1.0

    class Rows:
        def __init__(self) -> None:
            self.rows: list[tuple[float, ...]] = []

        def add(self, row: tuple[float, ...]) -> None:
            self.rows.append(row)

    truth = Rows()
    drive_bus, ctl_bus = vcan(), vcan()
    receive_only(ctl_bus, (cal.ids.feedback_j1, cal.ids.feedback_j2, cal.ids.status))
    # The watchdog at 1 s, not a real drive's 20 ms: under CPU emulation the drive thread falls behind for good and
    # shares the GIL with the controller's, which then answered no sample for 200 samples before the outage (CI).
    node = DriveNode(drive_bus, NodeConfig(calibration=cal, mode=Mode.FREE_RUN, watchdog_s=watchdog_s,
                                           plant=PlantConfig(friction=NO_FRICTION)), recorder=truth)  # fmt: skip
    loop = ControlLoop(ctl_bus, LoopConfig(cal, StepReference(), mode=Mode.FREE_RUN, duration_s=60.0,
                                           stale_periods=100.0, settle_s=0.2), builtin_law("isdob", cal))
    pulled_enabled: list[bool] = []
    try:
        with NodeThread(node, "drive-on-vcan0", finish_timeout_s=0.0):
            def cable() -> None:
                # Pulled once the controller has enabled the drive, not after a fixed delay: under CPU emulation the
                # settling took longer than the 2 s this waited once, and a drive never enabled trips no watchdog.
                deadline = time.monotonic() + 120.0
                while node.drive.state is not DriveState.ENABLED and time.monotonic() < deadline:
                    time.sleep(0.05)
                time.sleep(0.5)
                pulled_enabled.append(node.drive.state is DriveState.ENABLED)
                subprocess.run(["ip", "link", "set", "vcan0", "down"], check=True)
                time.sleep(3.0)
                subprocess.run(["ip", "link", "set", "vcan0", "up"], check=True)

            unplug = threading.Thread(target=cable, name="unplug")
            unplug.start()
            result = loop.run()
            rows_at_end = len(truth.rows)  # the drive thread appends a row per sample
            zero_from = rows_at_end + round(watchdog_s * cal.sample_rate_hz) + 2  # the watchdog, a sample either side
            unplug.join()
            sent_before = node.drive.rejected
            # The interface is back: nothing of the stopped controller may arrive. Wait for the drive to serve past
            # its watchdog time and a second more (the emulated CPU serves far fewer samples than real time).
            deadline = time.monotonic() + 150.0
            while len(truth.rows) < zero_from + round(cal.sample_rate_hz) and time.monotonic() < deadline:
                time.sleep(0.1)
    finally:
        for b in (drive_bus, ctl_bus):
            b.shutdown()
        subprocess.run(["ip", "link", "set", "vcan0", "up"], check=False)
    served = f"the drive served {len(truth.rows)} samples, {rows_at_end} of them before the stop"
    assert pulled_enabled == [True], f"the drive was not ENABLED when the interface went down ({served})"
    assert result.exit_code == ExitCode.STOPPED and result.reason.value in ("bus error", "stale feedback")
    assert any((r[5], r[6]) != (0.0, 0.0) for r in truth.rows[:rows_at_end]), "the drive was enabled before"
    after = truth.rows[zero_from:]
    assert after, served
    assert node.drive.faults & (Fault.WATCHDOG | Fault.STALE), f"{node.drive.state.name}, {node.drive.faults!r}; {served}"
    assert node.drive.rejected == sent_before
    assert all((r[5], r[6]) == (0.0, 0.0) for r in after)


def test_cia402_closed_loop_on_vcan0_with_the_kernel_sync_producer() -> None:
    """plant-emulator --protocol cia402 as another process and the controller's CiA 402 link on vcan0, free-run:
    SYNC comes from the kernel's broadcast manager (send_periodic gives socketcan's CyclicSendTask, not python-can's
    thread). The VM emulates its CPU (the emulated drives serve some 20-30 samples per second there and stall for
    half a second at times, in CI for seconds), hence 20 Hz and allowances far beyond a real drive's: RPDO timer
    10 s, heartbeat 2 s (late after 8 s), 30 s to enable, 400 periods (20 s) of staleness; no retry. The law is a soft PD about the home pose: the
    paper's gains are for 1 kHz, and at 20 Hz one period of actuation delay is 50 ms."""
    from hil.cia402 import Cia402Link, Cia402Settings
    from hil.law import Ref, Sample

    class HoldHome:
        def start(self, sample: Sample) -> None:
            self.first = sample

        def step(self, s: Sample, ref: Ref) -> tuple[float, float]:
            return -0.5 * (s.q1 + math.pi / 2) - 0.05 * s.qd1, -0.05 * s.q2 - 0.005 * s.qd2

    tasks: list[str] = []

    class Watched(Cia402Link):
        def open(self, bus: can.BusABC, timeout_s: float) -> None:
            super().open(bus, timeout_s)
            tasks.append(type(self._sync_task).__name__)

    cal = load_calibration().replace(sample_rate_hz=20.0)
    settings = Cia402Settings(node_ids=(51, 52), rpdo_timeout_ms=10000, heartbeat_ms=2000, enable_timeout_s=30.0)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    emulator = subprocess.Popen(
        [sys.executable, "-m", "plant_emulator", *BUS, "--protocol", "cia402", "--node-ids", "51,52",
         "--mode", "free-run", "--rate", "20", "--duration", "300", "--payload", "0.2", "--friction", "none"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    ctl = vcan()
    config = LoopConfig(cal, StepReference(), mode=Mode.FREE_RUN, duration_s=3.0, stale_periods=400.0,
                        start_timeout_s=120.0)  # fmt: skip
    link = Watched(cal, Mode.FREE_RUN, settings)
    try:
        receive_only(ctl, link.receive_ids)
        result = ControlLoop(ctl, config, HoldHome(), link=link).run()
    finally:
        ctl.shutdown()
        emulator.terminate()
        emulator_out, _ = emulator.communicate(timeout=120)
    assert result.exit_code == ExitCode.OK, result.message + "\nemulator:\n" + emulator_out
    assert tasks and tasks[-1] == "CyclicSendTask"  # the kernel's broadcast manager, not the thread fallback
    c = result.summary.counts
    assert c.answered + c.skipped + c.missed == c.reached == 60 and c.answered > 0
