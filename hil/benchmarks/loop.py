"""Lockstep throughput at 1 kHz, in simulated seconds per wall second: direct, over ``virtual``, over ``udp_multicast``.

The same run three ways (the paper's step (24), the I-SDOB, 0.3 kg payload, no friction, as ``hil demo`` runs it):

- ``direct``: the same physics, frames and law in one loop, no bus. :class:`DirectLoop` is the real
  :class:`hil.loop.ControlLoop` (its session, limits, law, drive link, counters and recording) whose receive loop
  hands every frame straight to the emulator's own :class:`plant_emulator.node.DriveNode` parts (serve a sample,
  judge a command, switch the torque, record the truth), exactly the calls its lockstep loop makes; what the
  controller sends lands in a list. It is the floor the two others are measured against, and it gives the same
  recordings, byte for byte, as the run over a bus (tests/test_bench.py). Its drive node is the default
  ``--drive-core auto`` (``lockstep_drive_core`` says which ran: ``native`` where it can be built); the extra key
  ``direct_python_core`` is the same run on the Python core, so the report shows what the native node buys.
- ``virtual``: python-can's virtual bus in one process, the drive node in a thread (:class:`NodeThread`).
- ``udp_multicast``: two processes, the emulator child of :mod:`hil.lab` on a private port; and (an extra key)
  ``udp_multicast_one_core``: the same with both processes pinned to one core, as ``hil experiment paper`` runs
  each of its pairs.

Throughput is timed from the first answered sample to the last (start-up and shut-down are not samples); each
way runs ``repeats`` times, alternating, and the median counts. The ratios say what the bus and the process split
cost. Targets (issue 14): direct >= 30x real time, virtual >= 10x.
"""

from __future__ import annotations

import statistics
import tempfile
import time
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can

from firmware_proto.calibration import RigCalibration, load_calibration
from hil.benchmarks import Report
from hil.controllers import load_law
from hil.drive_link import Feedback
from hil.lab import BusSpec, EmulatorSpec, run_against_emulator
from hil.law import RigContext
from hil.loop import ControlLoop, LoopConfig, PauseClock, RunResult, SampleCounts
from hil.recording import Recorder
from hil.references import StepReference
from hil.rig.buses import free_udp_port
from hil.rig.process import Mode
from hil.rig.realtime import pinned, quietest_cpu

if TYPE_CHECKING:
    from plant_emulator.node import DriveNode

NAME = "loop"
DESCRIPTION = "lockstep throughput at 1 kHz (simulated s per wall s): direct (no bus), virtual (one process), udp_multicast"
WAYS: tuple[str, ...] = ("direct", "virtual", "udp_multicast", "udp_multicast_one_core", "direct_python_core")
TARGETS_RTF = {"direct": 30.0, "virtual": 10.0}
PAYLOAD_KG = 0.3
CONTROLLER = "isdob"


class _Outbox:
    """Where the direct loop's controller sends: a list the loop takes the commands from (no bus)."""

    channel_info = "direct (no bus)"

    def __init__(self) -> None:
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)


class DirectLoop(ControlLoop):
    """:class:`ControlLoop` with its receive loop replaced by direct calls into ``node`` (lockstep only).

    The node's drive core is fed as its own bus loop feeds it (``DriveNode._serve_until``): its first ``poll``
    serves sample 0, and every COMMAND the controller sends goes through the node's ``_command_data`` to the
    core's ``on_command``, which serves the next sample at once when it answers the awaited one. The frames the
    core sends through its HAL land in an outbox the controller reads with its own dispatch (``_feed`` ->
    ``_on_feedback`` / the session's ``on_status``). No wall-clock repeats: nothing is ever lost.
    """

    def __init__(self, node: DriveNode, config: LoopConfig, law: Any, **kwargs: Any) -> None:
        if config.mode is not Mode.LOCKSTEP or node.config.mode is not Mode.LOCKSTEP:
            raise ValueError("DirectLoop: lockstep only (both the loop config and the node)")
        self._outbox = _Outbox()
        super().__init__(self._outbox, config, law, **kwargs)  # type: ignore[arg-type]
        self.node = node
        self._node_out = _Outbox()
        node.bus = self._node_out  # type: ignore[assignment]  # what the core sends through its HAL

    def _run(self) -> None:
        node = self.node
        core = node.drive
        feed = self._feed
        on_feedback = self._on_feedback
        on_status = self.session.on_status
        clock = self.clock
        outbox = self._outbox.sent
        node_out = self._node_out.sent
        self._pauses = PauseClock(clock())
        node._note(core.poll())  # sample 0
        while True:
            frames = node_out[:]
            node_out.clear()
            ended = False
            for msg in frames:
                item = feed(msg, clock())
                if item is None:
                    continue
                if type(item) is Feedback:
                    ended = on_feedback(item) or ended
                else:
                    on_status(item, self._commands_sent)  # type: ignore[arg-type]
            commands = outbox[:]
            outbox.clear()
            for cmd in commands:
                data = node._command_data(cmd)
                if data is not None:
                    node._note(core.on_command(data))
            if ended:
                pending = node._take_pending()  # the last served sample's row, as DriveNode.run writes it
                if pending is not None:
                    node._record(*pending)
                return
            if not frames and not commands:
                raise RuntimeError(f"direct lockstep stalled at sample {core.sample}: nothing sent either way")


class _Span:
    """Sample callback: wall clock of the first and the last answered sample."""

    def __init__(self) -> None:
        self.first_ns = 0
        self.last_ns = 0
        self.n = 0

    def __call__(self, row: tuple[float, ...], latency_us: float, compute_us: float, counts: SampleCounts) -> None:
        now = time.perf_counter_ns()
        if not self.n:
            self.first_ns = now
        self.last_ns = now
        self.n += 1

    def rtf(self, period_s: float) -> float:
        wall_s = (self.last_ns - self.first_ns) * 1e-9
        return (self.n - 1) * period_s / wall_s if self.n > 1 and wall_s > 0 else float("nan")


def _config(cal: RigCalibration, duration_s: float) -> LoopConfig:
    return LoopConfig(cal, StepReference(), mode=Mode.LOCKSTEP, duration_s=duration_s)


def _node(bus: Any, cal: RigCalibration, duration_s: float, truth: Any = None, drive_core: str = "auto") -> DriveNode:
    from plant_emulator.node import CoreKind, DriveNode, NodeConfig
    from plant_emulator.physics import NO_FRICTION, PlantConfig

    plant = PlantConfig(payload_kg=PAYLOAD_KG, friction=NO_FRICTION)
    return DriveNode(bus, NodeConfig(calibration=cal, mode=Mode.LOCKSTEP, plant=plant, duration_s=duration_s,
                                     drive_core=CoreKind(drive_core)), recorder=truth)  # fmt: skip


def _law(cal: RigCalibration) -> Any:
    return load_law(CONTROLLER, RigContext.for_rig(cal)).law


def run_direct(duration_s: float, *, record: Path | None = None, truth: Path | None = None,
               callbacks: Sequence[Callable[..., None]] = (), drive_core: str = "auto") -> RunResult:  # fmt: skip
    """One direct run (no bus); ``record`` / ``truth``: the controller's and the emulator's recordings."""
    from plant_emulator.truth import TruthRecorder

    cal = load_calibration()
    sink = TruthRecorder(truth) if truth is not None else None
    try:
        node = _node(None, cal, duration_s, sink, drive_core)
        loop = DirectLoop(node, _config(cal, duration_s), _law(cal),
                          recorder=Recorder(record) if record is not None else None, callbacks=callbacks)  # fmt: skip
        return loop.run()
    finally:
        if sink is not None:
            sink.close()


def run_virtual(duration_s: float, *, record: Path | None = None, truth: Path | None = None,
                callbacks: Sequence[Callable[..., None]] = ()) -> RunResult:  # fmt: skip
    """One run over python-can's virtual bus, the drive node in a thread of this process."""
    from plant_emulator.node import NodeThread
    from plant_emulator.truth import TruthRecorder

    cal = load_calibration()
    channel = f"bench-loop-{uuid.uuid4().hex}"
    ctl_bus = can.Bus(interface="virtual", channel=channel)
    drive_bus = can.Bus(interface="virtual", channel=channel)
    sink = TruthRecorder(truth) if truth is not None else None
    try:
        node = _node(drive_bus, cal, duration_s, sink)
        loop = ControlLoop(ctl_bus, _config(cal, duration_s), _law(cal),
                           recorder=Recorder(record) if record is not None else None, callbacks=callbacks)  # fmt: skip
        with pinned(), NodeThread(node, "bench-emulator"):  # one core: the hand-over is a context switch
            return loop.run()
    finally:
        if sink is not None:
            sink.close()
        ctl_bus.shutdown()
        drive_bus.shutdown()


def run_udp(duration_s: float, tmp: Path, *, callbacks: Sequence[Callable[..., None]] = (),
            cpus: set[int] | None = None) -> RunResult:  # fmt: skip
    """One run over udp_multicast: the emulator child of :mod:`hil.lab` on a private port (both on ``cpus``)."""
    cal = load_calibration()
    emulator = EmulatorSpec(mode=Mode.LOCKSTEP, payload_kg=PAYLOAD_KG, friction="none", duration_s=duration_s)
    outcome = run_against_emulator(BusSpec.private_udp(free_udp_port()), emulator, _config(cal, duration_s),
                                   _law(cal), log_path=tmp / f"emulator-{uuid.uuid4().hex[:8]}.log",
                                   callbacks=callbacks, cpus=cpus, preload=cpus is not None)  # fmt: skip
    if not outcome.emulator_ok:
        raise RuntimeError(f"emulator child ended badly (exit {outcome.emulator_exit}): {outcome.emulator_log}")
    return outcome.result


def run(report: Report, quick: bool) -> None:
    from plant_emulator.node import CoreKind, resolve_core

    cal = load_calibration()
    duration_s = 0.5 if quick else 2.0
    repeats = 1 if quick else 3
    rtf: dict[str, list[float]] = {w: [] for w in WAYS}
    with tempfile.TemporaryDirectory(prefix="hil-bench-loop-") as tmp_dir:
        tmp = Path(tmp_dir)
        for _ in range(repeats):
            for way in WAYS:
                span = _Span()
                if way == "direct":
                    result = run_direct(duration_s, callbacks=[span])
                elif way == "direct_python_core":
                    result = run_direct(duration_s, callbacks=[span], drive_core="python")
                elif way == "virtual":
                    result = run_virtual(duration_s, callbacks=[span])
                elif way == "udp_multicast":
                    result = run_udp(duration_s, tmp, callbacks=[span])
                else:
                    result = run_udp(duration_s, tmp, callbacks=[span], cpus={quietest_cpu()})
                if not result.ok:
                    report.add(NAME, f"{way}: run failed", f"{result.reason}: {result.message}")
                    continue
                rtf[way].append(span.rtf(cal.period_s))
    med = {w: statistics.median(v) if v else float("nan") for w, v in rtf.items()}
    report.put("lockstep_rtf", med)
    report.put("lockstep_drive_core", str(resolve_core(CoreKind.AUTO)))
    report.put("lockstep_us_per_sample", {w: 1e6 * cal.period_s / x for w, x in med.items()})
    for way in WAYS:
        target = TARGETS_RTF.get(way)
        verdict = "" if target is None else f" (target >= {target:g}x: {'meets' if med[way] >= target else 'MISSES'})"
        report.add(NAME, f"{way}: simulated s per wall s{verdict}", med[way], "x")
        report.add(NAME, f"{way}: wall time per sample", 1e6 * cal.period_s / med[way], "us")
    report.add(NAME, f"drive node of the default --drive-core auto: {resolve_core(CoreKind.AUTO)}", "")
    report.add(NAME, "direct / direct_python_core (what the native node buys)", med["direct"] / med["direct_python_core"],
               "x")
    report.add(NAME, "direct / virtual (what the bus in one process costs)", med["direct"] / med["virtual"], "x")
    report.add(NAME, "virtual / udp_multicast (what the process split costs)", med["virtual"] / med["udp_multicast"],
               "x")
