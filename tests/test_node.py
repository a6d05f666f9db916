"""The drive node's loops: free-run on a fake clock (deterministic), lockstep on real buses."""

from __future__ import annotations

import math
import threading
from pathlib import Path

import can
import pytest
from conftest import bus_kwargs
from emulator_fakes import ENABLE, RESET, Controller, FakeClock, ScriptedBus, on_each_sample

from firmware_proto.calibration import load_calibration
from firmware_proto.frames import DriveState, Fault, decode_feedback, decode_status
from hil.rig.process import Mode
from plant_emulator.drive import session_source
from plant_emulator.node import CoreKind, DriveNode, EndReason, NodeConfig, NodeConfigError, TelemetrySample
from plant_emulator.physics import Plant, PlantConfig
from plant_emulator.truth import COLUMNS, TruthRecorder

CAL = load_calibration()
T = CAL.period_s
IDS = CAL.ids
TICK_HZ = CAL.tach_clock_hz  # the drive core's time base


class Rows:
    def __init__(self) -> None:
        self.rows: list[tuple[float, ...]] = []

    def add(self, row: tuple[float, ...]) -> None:
        self.rows.append(row)


def free_run(responder_factory, duration_s: float, core: str, **cfg):  # type: ignore[no-untyped-def]
    clock = FakeClock()
    bus = ScriptedBus(clock)
    bus.responder = responder_factory(bus)
    rows = Rows()
    telemetry: list[TelemetrySample] = []
    node = DriveNode(bus, NodeConfig(duration_s=duration_s, drive_core=CoreKind(core), **cfg), recorder=rows,
                     on_sample=telemetry.append,
                     clock_ns=clock)
    result = node.run()
    bus.shutdown()
    return node, bus, rows.rows, telemetry, result


def answering(until_seq_count: int, dac=(200, 20), latency_ns: int = 200_000, pause_at: int | None = None,
              pause_ns: int = 0):  # type: ignore[no-untyped-def]
    """A controller that answers every sample (after J2) for a while, then falls silent."""
    ctl = Controller()

    def factory(bus: ScriptedBus):  # type: ignore[no-untyped-def]
        def handle(n: int, msg: can.Message, now: int) -> None:
            if pause_at is not None and n == pause_at:
                bus.clock.advance_ns(pause_ns)  # the whole machine stops: both sides resume later
                now = bus.clock.now_ns
            if n <= until_seq_count:
                flags = ENABLE | (RESET if n == 1 else 0)
                bus.schedule(now + latency_ns, ctl.msg(dac[0], dac[1], msg.data[7], flags))

        on_each_sample(bus, ctl, handle)
        return bus.responder

    return factory


def test_free_run_watchdog_trips_within_its_window_plus_one_sample(drive_core: str) -> None:
    node, bus, rows, tele, result = free_run(answering(300), 0.5, drive_core)
    last_cmd_s = node.drive.last_valid / TICK_HZ
    trip = next(s for s in tele if s.state == DriveState.FAULT)
    assert 0.020 < trip.t_s - last_cmd_s <= 0.020 + T
    assert trip.truth[5] == 0.0 and trip.truth[6] == 0.0  # tau1, tau2
    assert result.state is DriveState.FAULT and result.faults == Fault.WATCHDOG
    statuses = [decode_status(m.data) for _, m in bus.sent if m.arbitration_id == IDS.status]
    assert statuses[-1].state == DriveState.FAULT and statuses[-1].faults == Fault.WATCHDOG


def test_free_run_paces_samples_and_sends_status_at_100_hz(drive_core: str) -> None:
    node, bus, rows, tele, result = free_run(answering(10_000), 0.2, drive_core)
    j1 = [(t, m) for t, m in bus.sent if m.arbitration_id == IDS.feedback_j1]
    assert len(j1) == 200 == result.samples and result.overruns == 0
    gaps = {b[0] - a[0] for a, b in zip(j1, j1[1:])}
    assert max(gaps) - min(gaps) < 10_000  # every 1 ms on the fake clock (recv granularity only)
    seqs = [decode_feedback(m.data).seq for _, m in j1]
    assert seqs == [k & 0xFF for k in range(200)]
    st = [m for _, m in bus.sent if m.arbitration_id == IDS.status]
    assert 20 <= len(st) <= 22  # 100 Hz plus the state change to ENABLED
    assert [r[0] for r in rows] == pytest.approx([k * T for k in range(200)])
    assert result.state is DriveState.ENABLED


def test_free_run_applies_a_command_at_its_arrival_instant(drive_core: str) -> None:
    node, bus, rows, tele, result = free_run(answering(2, dac=(1000, 100), latency_ns=300_000), 0.0025, drive_core)
    # Reference: the same plant, torque switched 0.3 ms after sample 0.
    ref = Plant(PlantConfig())
    ref.advance(0.0003)
    j1, j2 = CAL.joints
    ref.set_torque_command(j1.dac_to_torque(1000), j2.dac_to_torque(100))
    ref.advance(T)
    assert rows[1][1:5] == pytest.approx((ref.q1, ref.q2, ref.qd1, ref.qd2), abs=1e-12)
    assert rows[0][5] == 0.0 and rows[1][5] == pytest.approx(1000 * 1.4 / 2048)


def test_a_pause_of_the_emulator_slips_time_counts_overruns_and_is_not_the_controllers_silence(drive_core: str) -> None:
    node, bus, rows, tele, result = free_run(answering(10_000, pause_at=300, pause_ns=60_000_000), 0.6, drive_core)
    assert result.slips == 1 and 55 <= result.overruns <= 61
    assert result.state is DriveState.ENABLED and result.faults == Fault.NONE  # no watchdog trip
    # Drive time is continuous: sample instants k*T with no jump; the plant never jumped forward.
    assert [r[0] for r in rows] == pytest.approx([k * T for k in range(len(rows))])
    assert len(rows) == result.samples == pytest.approx(600 - 60, abs=3)
    # No burst of stale samples after the pause: at most one sample within any 0.5 ms.
    j1 = [t for t, m in bus.sent if m.arbitration_id == IDS.feedback_j1]
    assert min(b - a for a, b in zip(j1, j1[1:])) > 500_000
    st = decode_status([m for _, m in bus.sent if m.arbitration_id == IDS.status][-1].data)
    assert st.overruns == result.overruns


def test_a_drive_that_overruns_every_sample_still_takes_its_controllers_commands(drive_core: str) -> None:
    """Each sample costs the drive 1.2 periods (a slow machine: the VM's CPU emulation): it always has work due,
    and must still read the commands queued meanwhile, as a board's CAN interrupt would. Before this was so, it
    read three in the whole run (its slips kept restarting the watchdog, so nothing said so); under CI's VM the
    commands it finally read were for samples long gone, and it latched FAULT (stale)."""
    clock = FakeClock()
    bus = ScriptedBus(clock)
    ctl = Controller()
    answered: list[int] = []

    def respond(msg: can.Message, now: int) -> None:  # every sample, with DAC code 1 + the number answered
        ctl.observe(msg)
        if msg.arbitration_id == IDS.feedback_j2 and ctl.session is not None:
            answered.append(len(answered) + 1)
            flags = ENABLE | (RESET if len(answered) == 1 else 0)
            bus.schedule(now + 200_000, ctl.msg(answered[-1], 0, msg.data[7], flags))

    bus.responder = respond
    node = DriveNode(bus, NodeConfig(duration_s=0.3, drive_core=CoreKind(drive_core)),
                     on_sample=lambda _s: clock.advance_ns(round(1.2 * T * 1e9)), clock_ns=clock)
    result = node.run()
    assert result.overruns > 0  # it was behind for the whole run ...
    assert result.state is DriveState.ENABLED and result.faults == Fault.NONE and result.rejected == 0
    assert node.drive.dac1 >= answered[-1] - 1 > 100  # ... and took every command but one still in flight


def test_a_silent_controller_after_a_pause_still_trips_the_watchdog(drive_core: str) -> None:
    node, bus, rows, tele, result = free_run(answering(300, pause_at=300, pause_ns=60_000_000), 0.5, drive_core)
    assert result.slips == 1 and result.state is DriveState.FAULT
    trip = next(s for s in tele if s.state == DriveState.FAULT)
    # 20 ms + 1 sample of drive time after the last valid command: the pause itself was not counted.
    assert 0.020 < trip.t_s - node.drive.last_valid / TICK_HZ <= 0.020 + T + 1e-9


def test_a_drive_that_keeps_falling_behind_still_trips_on_a_controller_that_is_gone(drive_core: str) -> None:
    """1.2 periods per sample: the drive slips every few periods. A fresh watchdog window at each slip (the first
    text of the contract) never let it trip; the window counts drive time, so it trips 20 ms + 1 sample after
    the last command, as a drive on time does (seen in CI's VM: a dead controller's torque held for seconds)."""
    clock = FakeClock()
    bus = ScriptedBus(clock)
    bus.responder = answering(50)(bus)
    tele: list[TelemetrySample] = []

    def slow(sample: TelemetrySample) -> None:
        tele.append(sample)
        clock.advance_ns(round(1.2 * T * 1e9))

    node = DriveNode(bus, NodeConfig(duration_s=0.3, drive_core=CoreKind(drive_core)), on_sample=slow,
                     clock_ns=clock)
    result = node.run()
    assert result.slips > 3 and result.state is DriveState.FAULT and result.faults == Fault.WATCHDOG
    trip = next(s for s in tele if s.state == DriveState.FAULT)
    assert 0.020 < trip.t_s - node.drive.last_valid / TICK_HZ <= 0.020 + T + 1e-9


def junk_then_silence(frames):  # type: ignore[no-untyped-def]
    def factory(bus: ScriptedBus):  # type: ignore[no-untyped-def]
        sent = [False]

        def respond(msg: can.Message, now: int) -> None:
            if not sent[0]:
                sent[0] = True
                for i, f in enumerate(frames):
                    bus.schedule(now + 100_000 + 1000 * i, f)

        return respond

    return factory


SEED = 11
FIRST_SESSION = session_source(SEED)()  # the token a node with session_seed=SEED starts with


def test_rejected_commands_never_move_the_arm_and_are_counted_in_status(drive_core: str) -> None:
    ctl = Controller(session=FIRST_SESSION)
    good = ctl.data(2000, 200, 0, ENABLE)
    crc = bytearray(good)
    crc[7] ^= 0xFF
    frames = [
        can.Message(arbitration_id=IDS.command, data=good[:6], is_extended_id=False),  # wrong dlc
        can.Message(arbitration_id=IDS.command, data=bytes(crc), is_extended_id=False),
        ctl.msg(2048, 0, 0, ENABLE),  # out of range
        ctl.msg(100, 0, 0, ENABLE | 0x80),  # unknown flag bit
        can.Message(arbitration_id=IDS.command, data=good + bytes(4), is_fd=True, is_extended_id=False),  # FD, 12
        ctl.msg(2000, 200, 0, ENABLE | RESET, session=FIRST_SESSION ^ 0x0101),  # another session's (a replay)
        ctl.msg(2000, 200, 200, ENABLE | RESET),  # this session, but not a sample the drive sent lately
    ]
    node, bus, rows, tele, result = free_run(junk_then_silence(frames), 0.05, drive_core, session_seed=SEED)
    assert result.rejected == 7
    assert result.rejected_by_cause == {Fault.LENGTH: 3, Fault.CRC: 2, Fault.RANGE: 1, Fault.STALE: 1}
    assert result.faults == Fault.LENGTH | Fault.CRC | Fault.RANGE | Fault.STALE
    assert result.state is DriveState.DISABLED
    assert all(r[5] == 0.0 and r[6] == 0.0 for r in rows)
    assert all(abs(r[1] + math.pi / 2) < 1e-9 and abs(r[2]) < 1e-9 for r in rows)  # hanging at rest, untouched
    st = decode_status([m for _, m in bus.sent if m.arbitration_id == IDS.status][-1].data)
    assert st.rejected == 7 and st.faults == int(result.faults) and st.session == FIRST_SESSION


def test_a_rejected_command_holds_the_torque_until_the_watchdog(drive_core: str) -> None:
    ctl = Controller()

    def factory(bus: ScriptedBus):  # type: ignore[no-untyped-def]
        n = [0]

        def respond(msg: can.Message, now: int) -> None:
            ctl.observe(msg)
            if msg.arbitration_id == IDS.feedback_j2:
                n[0] += 1
                if n[0] == 1:
                    bus.schedule(now + 100_000, ctl.msg(500, 50, 0, ENABLE))
                elif n[0] == 2:  # a repeat of the alive counter: rejected
                    bus.schedule(now + 100_000, ctl.msg(-500, -50, 1, ENABLE, alive=ctl.alive))

        return respond

    node, bus, rows, tele, result = free_run(factory, 0.05, drive_core)
    assert result.rejected == 1 and result.rejected_by_cause == {Fault.ALIVE: 1}
    held = [r[5] for r in rows[1:20]]
    assert held == [pytest.approx(500 * 1.4 / 2048)] * len(held)
    assert result.state is DriveState.FAULT and rows[-1][5] == 0.0


def test_other_ids_error_remote_frames_and_floods_are_ignored_without_a_crash(drive_core: str) -> None:
    flood = [can.Message(arbitration_id=0x123, data=b"\x01\x02") for _ in range(3000)]
    others = [
        can.Message(is_error_frame=True),
        can.Message(arbitration_id=IDS.command, is_remote_frame=True, dlc=8, is_extended_id=False),
        can.Message(arbitration_id=IDS.command, data=bytes(8), is_extended_id=True),  # 29-bit: not ours
        can.Message(arbitration_id=IDS.feedback_j1, data=bytes(8), is_extended_id=False),  # our own, looped back
    ]
    node, bus, rows, tele, result = free_run(junk_then_silence(others + flood), 0.05, drive_core)
    assert result.rejected == 0 and result.faults == Fault.NONE
    assert result.ignored_frames == {"error frames": 1, "remote frames": 1, "other ids": 3001}
    assert result.samples == 50  # the flood did not stop the sampling


# --- lockstep ----------------------------------------------------------------------------------------------
def test_lockstep_repeats_every_100_ms_and_times_out_with_fault(drive_core: str) -> None:
    clock = FakeClock()
    bus = ScriptedBus(clock)
    node = DriveNode(bus, NodeConfig(mode=Mode.LOCKSTEP, lockstep_timeout_s=0.55, drive_core=CoreKind(drive_core)),
                     clock_ns=clock)
    result = node.run()
    bus.shutdown()
    assert result.reason is EndReason.TIMEOUT and result.exit_code == 1
    assert result.state is DriveState.FAULT
    j1 = [(t, m) for t, m in bus.sent if m.arbitration_id == IDS.feedback_j1]
    assert len(j1) == 6  # sample 0 and five repeats in 0.55 s
    assert {bytes(m.data) for _, m in j1} == {bytes(j1[0][1].data)}  # same seq, same contents
    gaps = [b[0] - a[0] for a, b in zip(j1, j1[1:])]
    assert all(100_000_000 <= g < 100_100_000 for g in gaps)
    last_status = decode_status([m for _, m in bus.sent if m.arbitration_id == IDS.status][-1].data)
    assert last_status.state == DriveState.FAULT


def lockstep_scripted(delay_s: float, core: str, dac=(800, 80), samples: int = 3, wrong_first: bool = False):  # type: ignore[no-untyped-def]
    clock = FakeClock()
    ctl = Controller()
    bus = ScriptedBus(clock)

    def respond(msg: can.Message, now: int) -> None:
        ctl.observe(msg)
        if msg.arbitration_id != IDS.feedback_j2:
            return
        seq = msg.data[7]
        if wrong_first:
            bus.schedule(now + 10_000, ctl.msg(1, 1, (seq + 1) & 0xFF, ENABLE))
        last = seq >= samples
        bus.schedule(now + 20_000, ctl.msg(0 if last else dac[0], 0 if last else dac[1], seq,
                                           0 if last else ENABLE | (RESET if seq == 0 else 0)))

    bus.responder = respond
    rows = Rows()
    node = DriveNode(bus, NodeConfig(mode=Mode.LOCKSTEP, delay_s=delay_s, duration_s=samples * T,
                                     drive_core=CoreKind(core)), recorder=rows,
                     clock_ns=clock)
    result = node.run()
    bus.shutdown()
    return result, rows.rows, bus


@pytest.mark.parametrize("delay_s", [0.0, 0.0004])
def test_lockstep_delay_semantics(delay_s: float, drive_core: str) -> None:
    result, rows, _ = lockstep_scripted(delay_s, drive_core)
    assert result.reason is EndReason.DONE and result.exit_code == 0
    assert len(rows) == 4  # samples 0..3, the answer to 3 disables
    tau = CAL.joints[0].dac_to_torque(800), CAL.joints[1].dac_to_torque(80)
    ref = Plant(PlantConfig())
    ref.advance(delay_s)
    ref.set_torque_command(*tau)
    ref.advance(T)
    assert rows[1][1:5] == pytest.approx((ref.q1, ref.q2, ref.qd1, ref.qd2), abs=1e-13)
    # Row k holds the torque acting right after k*T: the new command with no delay, the previous one with delay.
    assert rows[0][5] == (tau[0] if delay_s == 0 else 0.0)
    assert rows[3][5] == (0.0 if delay_s == 0 else tau[0]) and rows[3][0] == pytest.approx(3 * T)
    assert result.t_end_s == pytest.approx(3 * T + delay_s)  # no integration after the last answer


def test_lockstep_ignores_commands_for_another_sample(drive_core: str) -> None:
    result, rows, _ = lockstep_scripted(0.0, drive_core, wrong_first=True)
    assert result.reason is EndReason.DONE and result.ignored_seq == 4 and result.rejected == 0
    assert result.faults == Fault.NONE


def _lockstep_run(interface: str, record: Path, core: str) -> list[tuple[int, bytes]]:
    """A lockstep run against a small PD controller in a thread; returns the frames the controller received."""
    kw = bus_kwargs(interface)
    node_bus, ctl_bus = can.Bus(**kw), can.Bus(**kw)
    received: list[tuple[int, bytes]] = []
    ctl = Controller()
    target = (-math.pi / 2 + 0.4, 0.3)
    n_samples = 300

    def control() -> None:
        fb: dict[int, tuple[int, int, int]] = {}
        while True:
            msg = ctl_bus.recv(2.0)
            if msg is None:
                return
            ctl.observe(msg)
            if msg.arbitration_id in (IDS.feedback_j1, IDS.feedback_j2, IDS.status):
                received.append((msg.arbitration_id, bytes(msg.data)))
            if msg.arbitration_id == IDS.feedback_j1:
                fb[1] = tuple(decode_feedback(msg.data))  # type: ignore[assignment]
            elif msg.arbitration_id == IDS.feedback_j2:
                c2, p2, seq = decode_feedback(msg.data)
                c1, p1, _ = fb[1]
                q1 = -math.pi / 2 + c1 * CAL.joints[0].rad_per_count
                q2 = c2 * CAL.joints[1].rad_per_count
                w1, w2 = CAL.velocity_from_period(0, p1), CAL.velocity_from_period(1, p2)
                u1 = 3.0 * (target[0] - q1) - 0.1 * w1 + 0.75 * math.cos(q1)
                u2 = 0.5 * (target[1] - q2) - 0.02 * w2
                last = seq == n_samples & 0xFF and len([r for r in received if r[0] == IDS.feedback_j2]) > n_samples
                flags = 0 if last else ENABLE | (RESET if seq == 0 else 0)
                ctl_bus.send(ctl.msg(CAL.joints[0].torque_to_dac(u1), CAL.joints[1].torque_to_dac(u2), seq, flags))
                if last:
                    return

    thread = threading.Thread(target=control, name="test-controller")
    thread.start()
    try:
        with TruthRecorder(record) as rec:
            node = DriveNode(node_bus, NodeConfig(mode=Mode.LOCKSTEP, duration_s=n_samples * T,
                                                  lockstep_timeout_s=5.0, session_seed=SEED,
                                                  drive_core=CoreKind(core)), recorder=rec)
            result = node.run()
    finally:
        thread.join(5.0)
        node_bus.shutdown()
        ctl_bus.shutdown()
    assert result.reason is EndReason.DONE
    return received


def test_lockstep_runs_are_byte_identical(tmp_path: Path, drive_core: str) -> None:
    import pyarrow.parquet as pq

    a = _lockstep_run("virtual", tmp_path / "a.parquet", drive_core)
    b = _lockstep_run("virtual", tmp_path / "b.parquet", drive_core)
    assert (tmp_path / "a.parquet").read_bytes() == (tmp_path / "b.parquet").read_bytes()
    assert a == b
    table = pq.read_table(tmp_path / "a.parquet")
    assert tuple(table.column_names) == COLUMNS and table.num_rows == 301
    assert table.column("q1")[-1].as_py() > -math.pi / 2 + 0.25  # the PD moved it towards its target


@pytest.mark.parametrize("kw", [{"delay_s": 0.001}, {"delay_s": -0.0001}, {"watchdog_s": 0.0005},
                                {"lockstep_timeout_s": 0.0}, {"duration_s": -1.0}])
def test_impossible_node_settings_are_refused(kw: dict[str, float]) -> None:
    with pytest.raises(NodeConfigError, match="impossible"):
        NodeConfig(**kw)
