"""What Rerun costs the loop: the ring write, the logger's throughput, and a paced 1 kHz loop with and without it.

The latency part runs one paced 1 kHz loop doing ~20 us of fake work (arm dynamics) per iteration, with the logger
process alive (saving to a temporary .rrd), and alternates short blocks that write every sample into the ring
with blocks that do not, so both conditions see the same VM weather. Per iteration: lateness (wake-up - deadline)
and latency (end of the iteration's work - deadline). A block with no logger process at all runs first, for
reference. Target: p99 latency with logging within 10 % of without.

The schema's ``rerun_p99_ratio`` comes from the real loop: the real :class:`hil.loop.ControlLoop` and
:class:`plant_emulator.node.DriveNode` in lockstep over the virtual bus (one core, as ``hil bench --only loop``
runs it), with the RerunLogger process as its observer and without, in :data:`RERUN_PAIRS` alternating pairs
(the order flips every pair); ``median`` is the median over the pairs of p99 with / p99 without, ``runs`` the
number of pairs, ``ratios`` each pair's.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.benchmarks import Report, time_per_call_ns
from hil.rig.arm import ArmModel
from hil.rig.process import Mode
from hil.rig.realtime import pinned
from hil.viz.ring import ShmRing
from hil.viz.synthetic import SYNTHETIC_CONTROLLER as CONTROLLER
from hil.viz.synthetic import controller_records

NAME = "viz"
DESCRIPTION = "Rerun off the hot path: ring write ns, logger samples/s, 1 kHz loop p99 with vs without logging"

PERIOD_NS = 1_000_000
WORK_US = 20.0
_SPIN_NS = 300_000  # sleep until this close to the deadline, then spin: sleep alone overshoots by ~100 us


def _fake_work_calls(arm: ArmModel) -> int:
    """How many forward_dynamics calls take ~WORK_US on this machine (the loop's stand-in for the control law)."""
    per_call_ns = time_per_call_ns(lambda: arm.forward_dynamics(0.3, 1.2, 0.5, -0.4, 0.2, 0.1), repeat=5, number=2000)
    return max(1, round(WORK_US * 1000.0 / per_call_ns))


def _paced_loop(
    iterations: int, writer_write: object | None, log_mask: list[bool], calls: int, arm: ArmModel
) -> tuple[np.ndarray, np.ndarray]:
    """Run the 1 kHz loop; returns (lateness_ns, latency_ns, logged_flags) per iteration as numpy arrays."""
    lateness = np.empty(iterations, dtype=np.int64)
    latency = np.empty(iterations, dtype=np.int64)
    perf = time.perf_counter_ns
    sleep = time.sleep
    fd = arm.forward_dynamics
    write = writer_write
    wall0 = time.time()
    tail = controller_records(1)[0][12:-1]  # a record's law signals and telemetry (the ring's layout, whole)
    deadline = perf() + PERIOD_NS
    for k in range(iterations):
        remaining = deadline - perf()
        if remaining > _SPIN_NS:
            sleep((remaining - _SPIN_NS) / 1e9)
        while perf() < deadline:
            pass
        woke = perf()
        q1 = 0.3 + 1e-4 * k
        acc = (0.0, 0.0)
        for _ in range(calls):
            acc = fd(q1, 1.2, 0.5, -0.4, 0.2, 0.1)
        if write is not None and log_mask[k]:
            t = k * 1e-3
            write(t, float(k), q1, 1.2, 0.5, -0.4, q1, 1.2, 0.2, 0.1, acc[0] * 1e-3, acc[1] * 1e-3,  # type: ignore[operator]
                  *tail, wall0 + t)  # fmt: skip
        done = perf()
        lateness[k] = woke - deadline
        latency[k] = done - deadline
        deadline += PERIOD_NS
        if done > deadline:  # overran (or the VM stopped): skip the missed slots instead of bursting to catch up
            deadline += ((done - deadline) // PERIOD_NS + 1) * PERIOD_NS
    return lateness, latency


def _stats(report: Report, label: str, lateness: np.ndarray, latency: np.ndarray) -> float:
    p99 = float(np.percentile(latency, 99)) / 1e3
    report.add(NAME, f"{label}: latency p50", float(np.percentile(latency, 50)) / 1e3, "us")
    report.add(NAME, f"{label}: latency p99", p99, "us")
    report.add(NAME, f"{label}: latency max", float(latency.max()) / 1e3, "us")
    report.add(NAME, f"{label}: wake-up lateness p99", float(np.percentile(lateness, 99)) / 1e3, "us")
    report.add(NAME, f"{label}: iterations over 1 ms", int((latency > PERIOD_NS).sum()), f"of {len(latency)}")
    return p99


def _ring_cost(report: Report, quick: bool) -> None:
    kwargs = {"repeat": 3, "number": 1000} if quick else {"repeat": 7, "number": 5000}
    record = tuple(float(i) for i in range(CONTROLLER.n_fields))
    with ShmRing.create(CONTROLLER, capacity=1 << 16) as ring:
        writer, reader = ring.writer(), ring.reader()
        write = writer.write

        def one() -> None:
            write(*record)

        def noop(*values: float) -> bool:
            return True

        def baseline() -> None:
            noop(*record)

        cost = []
        for _ in range(kwargs["repeat"]):
            cost.append(time_per_call_ns(one, repeat=1, number=kwargs["number"]))
            reader.read()  # keep the ring from filling: this measures the publishing path
        ns = statistics.median(cost)
        report.add(NAME, "ring write (18 float64 fields) ns/call", ns, "ns")
        report.add(NAME, "  a no-op call with the same 18 args ns/call", time_per_call_ns(baseline, **kwargs), "ns")
        while write(*record):
            pass
        report.add(NAME, "ring write when full (dropped) ns/call", time_per_call_ns(one, **kwargs), "ns")
        reader.read()
        # In a paced loop every call runs with caches gone cold during the sleep: compare with a no-op call there.
        cold_write, cold_noop = [], []
        perf = time.perf_counter_ns
        for _ in range(300 if quick else 1500):
            time.sleep(0.0007)
            t0 = perf()
            write(*record)
            cold_write.append(perf() - t0)
            time.sleep(0.0007)
            t0 = perf()
            noop(*record)
            cold_noop.append(perf() - t0)
        reader.read()
        report.add(NAME, "ring write right after a 0.7 ms sleep, p50 ns", float(np.percentile(cold_write, 50)), "ns")
        report.add(NAME, "  no-op call right after a 0.7 ms sleep, p50 ns", float(np.percentile(cold_noop, 50)), "ns")
        big = np.vstack([np.array(record)] * 1000)
        reader.read()
        for row in big:
            write(*row)
        start = time.perf_counter_ns()
        reader.read()
        report.add(NAME, "ring read (consumer) ns/record", (time.perf_counter_ns() - start) / 1000, "ns")


def _logger_throughput(report: Report, quick: bool, tmp: Path) -> None:
    import rerun as rr

    from hil.viz.entities import BatchLogger
    from hil.viz.scene import Scene

    n = 20_000 if quick else 100_000
    records = np.asarray(controller_records(n), dtype=np.float64)
    rec = rr.RecordingStream("hil_bench_viz")
    rec.save(tmp / "throughput.rrd")
    sink = BatchLogger(CONTROLLER, Scene(torque_limits_nm=((-1.5, 1.5), (-0.5, 0.5))), rec)
    sink.log_static()
    batch = 1000  # what the logger sees at 1 kHz when it wakes every 20 ms with some slack
    start = time.perf_counter()
    for i in range(0, n, batch):
        sink.log(records[i : i + batch], 0)
    rec.flush()
    elapsed = time.perf_counter() - start
    rec.disconnect()
    report.add(NAME, f"logger send_columns, batches of {batch}: samples/s", n / elapsed, "samples/s")
    report.add(NAME, "  = 1 kHz controllers one logger keeps up with", n / elapsed / 1000.0, "x")


def _end_to_end(report: Report, quick: bool, tmp: Path) -> None:
    from hil.viz import RerunLogger, RerunOptions, new_recording_id

    n = 20_000 if quick else 100_000
    records = controller_records(n)
    with RerunLogger(RerunOptions(new_recording_id(), save=str(tmp / "e2e.rrd")), CONTROLLER) as viz:
        assert viz.writer is not None
        write = viz.writer.write
        start = time.perf_counter()
        waits = 0
        for rec in records:
            while not write(*rec):
                waits += 1
                time.sleep(0.0005)
    elapsed = time.perf_counter() - start
    report.add(NAME, "ring -> logger process -> .rrd, end to end: samples/s", n / elapsed, "samples/s")


def _real_loop_once(duration_s: float, with_rerun: bool, tmp: Path) -> tuple[float, float, int]:
    """The real ControlLoop against an in-process DriveNode (lockstep, virtual bus), with or without the Rerun
    logger as its observer; returns (latency p50 us, p99 us, samples)."""
    import uuid

    import can

    from firmware_proto.calibration import load_calibration
    from hil.controllers import load_law
    from hil.law import RigContext
    from hil.loop import ControlLoop, LoopConfig
    from hil.references import StepReference
    from hil.viz import ControllerFeed, RerunLogger, RerunOptions, controller_layout, new_recording_id
    from plant_emulator.node import DriveNode, NodeConfig, NodeThread

    cal = load_calibration()
    channel = f"bench-viz-{uuid.uuid4().hex}"
    ctl_bus, drive_bus = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    options = RerunOptions(new_recording_id(), save=str(tmp / f"{channel}.rrd") if with_rerun else None)
    try:
        law = load_law("isdob", RigContext.for_rig(cal)).law
        loop = ControlLoop(ctl_bus, LoopConfig(cal, StepReference(), mode=Mode.LOCKSTEP, duration_s=duration_s), law)
        with RerunLogger(options, controller_layout(loop.fields())) as viz:
            node = DriveNode(drive_bus, NodeConfig(calibration=cal, mode=Mode.LOCKSTEP, duration_s=duration_s))
            if viz.writer is not None:
                loop.callbacks = (ControllerFeed(viz.writer, cal.period_s),)
            with pinned(), NodeThread(node, "bench-viz-drive"):  # the loop's pair on one core (hil.benchmarks.loop)
                result = loop.run()
    finally:
        ctl_bus.shutdown()
        drive_bus.shutdown()
    s = result.summary
    return s.latency_median_us, s.latency_p99_us, s.samples


RERUN_PAIRS = 15
"""Alternating (without, with) pairs: the schema's ``rerun_p99_ratio`` is the median of their p99 ratios. A pair's
ratio on this VM ranges 0.3-2.8 (the p99 of a 3 s lockstep run is a handful of samples); the median of 5 pairs still
moved 0.7-1.7 between runs (18 runs, 2026-12-16), so the figure takes 15 (``--quick``: 5)."""


def _real_loop(report: Report, quick: bool, tmp: Path) -> None:
    """Alternating runs with and without the logger, so both conditions see the same machine load; the figure is
    the median over the pairs of (p99 with / p99 without), ``rerun_p99_ratio`` in the schema."""
    duration_s = 1.0 if quick else 3.0
    pairs = 5 if quick else RERUN_PAIRS
    p50 = {False: [], True: []}  # type: dict[bool, list[float]]
    p99 = {False: [], True: []}  # type: dict[bool, list[float]]
    ratios: list[float] = []
    for i in range(pairs):
        order = (False, True) if i % 2 == 0 else (True, False)  # neither side always runs first
        for with_rerun in order:
            a, b, _n = _real_loop_once(duration_s, with_rerun, tmp)
            p50[with_rerun].append(a)
            p99[with_rerun].append(b)
        ratios.append(p99[True][-1] / p99[False][-1])
    report.put("rerun_p99_ratio", {"median": statistics.median(ratios), "runs": pairs, "ratios": ratios})
    for with_rerun, label in ((False, "without Rerun"), (True, "with the RerunLogger observer")):
        report.add(NAME, f"real ControlLoop + DriveNode (lockstep, virtual): {label}: latency p50",
                   statistics.median(p50[with_rerun]), "us")
        report.add(NAME, f"real ControlLoop + DriveNode (lockstep, virtual): {label}: latency p99",
                   statistics.median(p99[with_rerun]), "us")
    ratio = statistics.median(ratios)
    verdict = "meets" if ratio <= 1.10 else "MISSES"
    report.add(NAME, f"real loop p99 latency: with / without Rerun, median of {pairs} pairs (target <= 1.10: "
               f"{verdict})", ratio, "x")


def run(report: Report, quick: bool) -> None:
    from hil.viz import RerunLogger, RerunOptions, new_recording_id

    _ring_cost(report, quick)
    with tempfile.TemporaryDirectory(prefix="hil-bench-viz-") as tmp_dir:
        tmp = Path(tmp_dir)
        _real_loop(report, quick, tmp)
        _logger_throughput(report, quick, tmp)
        _end_to_end(report, quick, tmp)

        arm = ArmModel()
        calls = _fake_work_calls(arm)
        report.add(NAME, "fake work per iteration (forward_dynamics calls)", calls, f"~{WORK_US:.0f} us")
        block = 500  # iterations per on/off block
        blocks = 8 if quick else 40
        base_lateness, base_latency = _paced_loop(block * (2 if quick else 6), None, [], calls, arm)
        _stats(report, "no logger process", base_lateness, base_latency)

        mask = [(k // block) % 2 == 1 for k in range(block * blocks)]
        with RerunLogger(RerunOptions(new_recording_id(), save=str(tmp / "latency.rrd")), CONTROLLER) as viz:
            assert viz.writer is not None
            lateness, latency = _paced_loop(len(mask), viz.writer.write, mask, calls, arm)
            dropped = viz.writer.dropped
        on = np.asarray(mask)
        p99_off = _stats(report, "logger alive, not writing", lateness[~on], latency[~on])
        p99_on = _stats(report, "writing every sample", lateness[on], latency[on])
        report.add(NAME, "p99 latency: writing / not writing (target <= 1.10)", p99_on / p99_off, "x")
        report.add(NAME, "samples dropped by the ring (logger behind)", dropped, f"of {int(on.sum())}")
