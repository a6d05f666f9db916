"""The drive node as I/O around its core: the bus, the clock, the plant and the sensors feed the core's HAL.

The core (:class:`plant_emulator.drive.DriveCore`, or the C core of ``firmware_proto/c/drive_core.c`` through
:mod:`plant_emulator.ccore` with ``drive_core=CoreKind.C``) does everything a board would: state machine, watchdog,
E2E, STATUS, FEEDBACK packing, free-run pacing with slip, lockstep repeats and timeout (PROTOCOL.md, "Timing").
This module is the board around it, in software:

- time base: the monotonic clock (``time.perf_counter_ns``, injectable) in ticks of the tach clock, 32 bits;
- captures: the plant is integrated up to the sample's drive time, then the encoder counters and period latches of
  :mod:`plant_emulator.sensors` are read, as a board's capture registers would be;
- DACs: the plant is integrated up to the instant the codes act from, then the torque reference switches;
- CAN: frames the core sends go to the bus; received frames are sorted (error, remote, foreign, our own looped
  back: counted for the summary) and this node's COMMAND data frames are fed to the core.

Drive time, what the plant and the truth recording see, is the core's (sample, offset): sample k*T plus offset
ticks; in free-run it stands still while the emulator is paused (the core slips), in lockstep it is k*T.

Truth rows: one per served sample at t = k*T with the torque acting right after it, written just before the plant
leaves k*T (or at the end of the run): a command that acts at k*T exactly (lockstep, no delay) is in the row, one
that acts later (free-run arrival, lockstep delay) is not. In lockstep a sample nobody answered (timeout, stop)
has no row: the torque after it was never decided. Deterministic in lockstep: the same commands give the
same frames and the same truth file, byte for byte.
"""

from __future__ import annotations

import enum
import functools
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple, Protocol

import can

from firmware_proto.calibration import RigCalibration, load_calibration
from firmware_proto.frames import DriveState, Fault
from hil.rig.arm import ArmModel
from hil.rig.buses import ignore_looped_back
from hil.rig.canframe import data_frame
from hil.rig.process import ExitCode, Mode
from hil.rig.realtime import quiet_gc

from .drive import (
    HALF,
    NO_LAST_SAMPLE,
    U32,
    Capture,
    CoreConfig,
    CoreMode,
    DriveCore,
    Event,
    JointCapture,
    session_source,
)
from .physics import Plant, PlantConfig, lumped_disturbance
from .sensors import JointSensor, Sensors, wrap_int32

if TYPE_CHECKING:
    from .engine import EngineCore

log = logging.getLogger(__name__)
_new_tuple = tuple.__new__  # a named tuple without its keyword-handling __new__ (three per served sample)
_NOTED = int(Event.REJECTED | Event.WATCHDOG | Event.SLIP | Event.TIMEOUT | Event.DONE)
"""The core's events :meth:`DriveNode._note` acts on."""

QUEUED_PER_PASS = 8
"""Frames taken without waiting between two polls of a core that has work due (:meth:`DriveNode._serve_until`):
enough for a controller's backlog, bounded so that a flood of frames cannot keep the drive from serving samples."""


class CoreKind(enum.StrEnum):
    """Which implementation of the drive-node core runs (``plant-emulator --drive-core``).

    All give the same frames and truth, byte for byte (the differential tests); they differ in speed and in what
    they need. ``native`` (:mod:`plant_emulator.engine`) compiles the plant and the sensors beside the C core and
    is ~2.5x faster per lockstep sample than ``python``; ``auto``, the default, is ``native`` where it can be built
    (a C compiler and this Python's headers) and ``python`` elsewhere. ``c`` is the board's core alone, its HAL in
    Python (the firmware's own code in the emulator; about as fast as ``python``: ctypes calls back for the physics).
    """

    AUTO = "auto"
    PYTHON = "python"
    C = "c"
    NATIVE = "native"


DRIVE_CORE_HELP = (
    "the drive-node implementation, all with the same frames and truth byte for byte: python; c, the portable C core "
    "a board runs (firmware_proto/c/drive_core.c) with the physics in Python; native, that core with the plant and "
    "sensors compiled beside it (~2.5x faster lockstep); c and native are built with the system C compiler at "
    "first use; auto: native where it can be built, else python (default: auto)"
)


def resolve_core(kind: CoreKind) -> CoreKind:
    """``auto`` -> ``native`` if the native node can be built and loaded here, else ``python``; others as given."""
    if kind is not CoreKind.AUTO:
        return kind
    from .ccore import CCoreUnavailable
    from .engine import load_engine

    try:
        load_engine()
    except CCoreUnavailable as exc:
        _log_fallback(str(exc))
        return CoreKind.PYTHON
    return CoreKind.NATIVE


@functools.cache
def _log_fallback(why: str) -> None:
    log.info("--drive-core auto: the Python core runs (the native node is not available here: %s)", why)


class NodeConfigError(ValueError):
    """An impossible node setting; the message names the option, the value and what is allowed."""


@dataclass(frozen=True)
class NodeConfig:
    """Everything the node needs besides the bus. Validated on construction (:class:`NodeConfigError`)."""

    calibration: RigCalibration = field(default_factory=load_calibration)
    mode: Mode = Mode.FREE_RUN
    plant: PlantConfig = field(default_factory=PlantConfig)
    delay_s: float = 0.0
    watchdog_s: float = 0.020
    lockstep_timeout_s: float = 10.0
    repeat_interval_s: float = 0.100
    duration_s: float | None = None
    slip_after_periods: int = 3
    status_period_s: float = 0.010
    session_seed: int | None = None  # None: session tokens from os.urandom; else a seeded PRNG (reproducible)
    drive_core: CoreKind = CoreKind.AUTO

    def __post_init__(self) -> None:
        period = self.calibration.period_s
        if not (math.isfinite(self.delay_s) and 0.0 <= self.delay_s < period):
            raise NodeConfigError(
                f"--delay: {self.delay_s!r} s is impossible; allowed: 0 <= delay < one sample period ({period:g} s)"
            )
        if not (math.isfinite(self.watchdog_s) and self.watchdog_s > period):
            raise NodeConfigError(
                f"--watchdog-ms: {self.watchdog_s * 1e3:g} ms is impossible; allowed: more than one sample period "
                f"({period * 1e3:g} ms), else a controller that answers every sample still trips it"
            )
        if not (math.isfinite(self.lockstep_timeout_s) and self.lockstep_timeout_s > 0.0):
            raise NodeConfigError(f"--lockstep-timeout: {self.lockstep_timeout_s!r} s is impossible; allowed: > 0 s")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0.0):
            raise NodeConfigError(f"--duration: {self.duration_s!r} s is impossible; allowed: a time > 0 s")
        if not self.repeat_interval_s > 0.0:
            raise NodeConfigError(f"repeat interval: {self.repeat_interval_s!r} s is impossible; allowed: > 0 s")
        if self.slip_after_periods < 1:
            raise NodeConfigError(f"slip_after_periods: {self.slip_after_periods!r}; allowed: >= 1")
        tick_hz = self.calibration.tach_clock_hz
        if tick_hz != int(tick_hz):
            raise NodeConfigError(
                f"--config: rig.tach_clock_hz = {tick_hz!r} is not a whole number of Hz; the drive core counts "
                "whole ticks of it (its time base)"
            )
        # The core's 32-bit time base compares intervals modulo 2^32: each must stay below 2^31 ticks.
        longest = (HALF - 1) / tick_hz
        for option, seconds in (("--watchdog-ms", self.watchdog_s), ("--lockstep-timeout", self.lockstep_timeout_s),
                                ("repeat interval", self.repeat_interval_s)):
            if seconds > longest:
                shown = f"{seconds * 1e3:g} ms" if option == "--watchdog-ms" else f"{seconds:g} s"
                raise NodeConfigError(
                    f"{option}: {shown} is too long; allowed: at most {longest:.0f} s (2^31 ticks of the "
                    f"{tick_hz / 1e6:g} MHz tach clock, the drive core's 32-bit time base)"
                )
        last = self.last_sample
        if last is not None and last >= NO_LAST_SAMPLE:
            raise NodeConfigError(f"--duration: {self.duration_s!r} s is too long; allowed: fewer than 2^32 samples")
        try:
            self.core_config()
        except ValueError as exc:
            raise NodeConfigError(f"drive core: {exc}") from exc

    @property
    def last_sample(self) -> int | None:
        """Lockstep: the index N of the last sample served (None = run until stopped)."""
        if self.duration_s is None:
            return None
        return round(self.duration_s * self.calibration.sample_rate_hz)

    @property
    def tick_hz(self) -> int:
        """The core's time base: ticks of the tach clock."""
        return int(self.calibration.tach_clock_hz)

    def core_config(self) -> CoreConfig:
        """This node's settings in the core's terms (whole ticks of the tach clock)."""
        hz = self.tick_hz
        last = self.last_sample
        return CoreConfig(
            node_id=self.calibration.node_id,
            mode=CoreMode.LOCKSTEP if self.mode is Mode.LOCKSTEP else CoreMode.FREE_RUN,
            period_ticks=max(1, round(self.calibration.period_s * hz)),
            watchdog_ticks=round(self.watchdog_s * hz),
            status_ticks=max(1, round(self.status_period_s * hz)),
            slip_periods=self.slip_after_periods,
            delay_ticks=round(self.delay_s * hz),
            repeat_ticks=max(1, round(self.repeat_interval_s * hz)),
            timeout_ticks=max(1, round(self.lockstep_timeout_s * hz)),
            last_sample=NO_LAST_SAMPLE if last is None or self.mode is not Mode.LOCKSTEP else last,
        )


class TelemetrySample(NamedTuple):
    """One served sample, for a live view (Rerun) beside the loop; built only when someone listens.

    ``truth`` is the sample's truth row in :data:`hil.rig.fields.TRUTH_FIELDS` order (what the recording holds)."""

    k: int
    truth: tuple[float, ...]
    state: int
    rejected: int

    @property
    def t_s(self) -> float:
        return self.truth[0]


class TruthSink(Protocol):
    def add(self, row: tuple[float, ...]) -> None: ...


class EndReason(enum.StrEnum):
    DONE = "done"
    TIMEOUT = "lockstep timeout"
    STOPPED = "stopped"


@dataclass
class RunResult:
    reason: EndReason
    samples: int
    overruns: int
    slips: int
    rejected: int
    rejected_by_cause: dict[Fault, int]
    ignored_seq: int
    ignored_frames: dict[str, int]
    state: DriveState
    faults: Fault
    t_end_s: float

    @property
    def exit_code(self) -> int:
        return ExitCode.STOPPED if self.reason is EndReason.TIMEOUT else ExitCode.OK

    def summary(self) -> str:
        causes = ", ".join(f"{c.describe()} {n}" for c, n in sorted(self.rejected_by_cause.items())) or "none"
        frames = ", ".join(f"{k} {n}" for k, n in sorted(self.ignored_frames.items())) or "none"
        return (
            f"{self.samples} samples to t = {self.t_end_s:.3f} s, {self.overruns} overruns ({self.slips} slips), "
            f"rejected {self.rejected} ({causes}), ignored commands for another sample {self.ignored_seq}, "
            f"ignored frames: {frames}; state {self.state.name}, faults {self.faults.describe()}; "
            f"ended: {self.reason}"
        )


ClockNs = Callable[[], int]


class NodeCore(Protocol):
    """What the node uses of a drive-node core (:class:`DriveCore` and :class:`plant_emulator.ccore.CDriveCore`)."""

    @property
    def state(self) -> DriveState: ...
    @property
    def faults(self) -> Fault: ...
    @property
    def last_reason(self) -> Fault: ...
    @property
    def session(self) -> int: ...
    @property
    def dac1(self) -> int: ...
    @property
    def dac2(self) -> int: ...
    @property
    def last_valid(self) -> int: ...
    @property
    def rejected(self) -> int: ...
    @property
    def rejected_by_cause(self) -> dict[Fault, int]: ...
    @property
    def ignored(self) -> int: ...
    @property
    def overruns(self) -> int: ...
    @property
    def slips(self) -> int: ...
    @property
    def served(self) -> int: ...
    @property
    def sample(self) -> int: ...

    def poll(self) -> int: ...  # Event bits
    def on_command(self, data: bytes | bytearray) -> int: ...
    def wake_in(self, now: int) -> int: ...
    def status_data(self) -> bytes: ...
    def snapshot(self) -> tuple[int, ...]: ...


def make_core(kind: CoreKind, config: CoreConfig, hal: DriveNode) -> NodeCore:
    """The drive-node core of ``kind`` (not ``auto``: :func:`resolve_core`) on ``hal``; the compiled ones are built
    at first use (:mod:`plant_emulator.ccore`)."""
    if kind is CoreKind.C:
        from .ccore import CDriveCore  # ctypes and the build only when asked for

        return CDriveCore(config, hal)
    if kind is CoreKind.NATIVE:
        from .engine import EngineCore

        try:
            return EngineCore(config, hal)
        except ValueError as exc:  # a plant the engine cannot hold (e.g. more disturbances than it has room for)
            raise NodeConfigError(f"--drive-core native: {exc}") from exc
    return DriveCore(config, hal)


def joint_capture(sensor: JointSensor) -> JointCapture:
    """What a board's capture registers hold for one joint: the sensors' counter and edge latches, in 32 bits."""
    return _new_tuple(JointCapture, (wrap_int32(sensor.count), sensor.edges & U32, sensor.last_tick & U32,
                                     sensor.prev_tick & U32, sensor.last_dir, sensor.prev_dir))


class DriveNode:
    """One emulated drive node on ``bus``. ``run(stop)`` serves samples until done, timed out or stopped.

    ``recorder`` takes the truth rows (:class:`plant_emulator.truth.TruthRecorder`); ``on_sample`` gets a
    :class:`TelemetrySample` per served sample (keep it cheap: it runs in the loop). ``clock_ns`` is the
    monotonic clock (tests inject a fake one together with a fake bus). The node is the core's :class:`Hal`.
    Raises :class:`plant_emulator.ccore.CCoreUnavailable` for ``drive_core=CoreKind.C`` without a C compiler.
    """

    def __init__(
        self,
        bus: can.BusABC,
        config: NodeConfig | None = None,
        *,
        recorder: TruthSink | None = None,
        on_sample: Callable[[TelemetrySample], None] | None = None,
        clock_ns: ClockNs = time.perf_counter_ns,
    ) -> None:
        self.bus = bus
        self.config = cfg = config or NodeConfig()
        self.cal = cal = cfg.calibration
        self.ids = cal.ids
        self.period_s = cal.period_s
        self.tick_hz = cfg.tick_hz
        self.sensors = Sensors(cal, cfg.plant.q0)
        self.plant = Plant(cfg.plant, on_substep=self.sensors.on_substep)
        self.nominal = ArmModel(cal.nominal_payload_kg, cfg.plant.params)  # the controller's model: d refers to it
        self.recorder = recorder
        self.on_sample = on_sample
        self.clock_ns = clock_ns
        self.ignored_frames: dict[str, int] = {}
        self._logged: set[str] = set()
        self._own_ids = {self.ids.feedback_j1, self.ids.feedback_j2, self.ids.status}
        self._joints = cal.joints
        self._sessions = session_source(cfg.session_seed)
        self._pending: tuple[int, int, int] | None = None  # (sample, state, rejected) of the row not written yet
        self.core_kind = resolve_core(cfg.drive_core)
        self.drive: NodeCore = make_core(self.core_kind, cfg.core_config(), self)
        # The native node integrates the plant and keeps the pending row itself (plant_emulator.engine).
        self._engine: EngineCore | None = self.drive if self.core_kind is CoreKind.NATIVE else None  # type: ignore[assignment]

    # --- the core's HAL ----------------------------------------------------------------------------------------
    def now(self) -> int:
        return (self.clock_ns() * self.tick_hz // 1_000_000_000) & U32

    def capture(self, sample: int, offset: int) -> Capture:
        t = self._drive_time_s(sample, offset)
        self._advance(t)
        if offset == 0:
            # the row's drive state is the one the sample is served with (the watchdog has run): read it now
            d = self.drive
            self._pending = (sample, int(d.state), d.rejected) if self.on_sample is not None else (sample, 0, 0)
        a, b = self.sensors.joints
        return _new_tuple(Capture, (self.sensors.tick(t) & U32, joint_capture(a), joint_capture(b)))

    def dac(self, code1: int, code2: int, sample: int, offset: int) -> None:
        self._advance(self._drive_time_s(sample, offset))
        j1, j2 = self._joints
        self.plant.set_torque_command(j1.dac_to_torque(code1), j2.dac_to_torque(code2))

    def send(self, can_id: int, data: bytes) -> None:
        self._send(data_frame(can_id, data))

    def random16(self) -> int:
        return self._sessions() & 0xFFFF

    # --- small pieces ----------------------------------------------------------------------------------------
    def _drive_time_s(self, sample: int, offset: int) -> float:
        t = sample * self.period_s
        if offset:
            t = min(t + offset / self.tick_hz, (sample + 1) * self.period_s)  # never past the next sample
        return t

    def _advance(self, t_s: float) -> None:
        """Integrate the plant to ``t_s``; the pending truth row is written first when the plant leaves its instant."""
        if self._pending is not None and t_s > self._pending[0] * self.period_s:
            self._record(*self._pending)
            self._pending = None
        self.plant.advance(t_s)

    def _once(self, key: str, level: int, msg: str, *args: object) -> None:
        if key not in self._logged:
            self._logged.add(key)
            log.log(level, msg + " (logged once; counted in the summary)", *args)

    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except can.CanError as exc:
            self.ignored_frames["send errors"] = self.ignored_frames.get("send errors", 0) + 1
            self._once("send", logging.WARNING, "bus send failed: %s", exc)

    def _command_data(self, msg: can.Message) -> bytes | None:
        """Our COMMAND's data, or None (counted) for everything else on the bus."""
        if msg.is_error_frame:
            self._count("error frames")
            self._once("error", logging.WARNING, "error frame on the bus ignored")
            return None
        if msg.arbitration_id != self.ids.command or msg.is_extended_id:
            if not msg.is_extended_id and msg.arbitration_id in self._own_ids:
                return None  # our own frames looped back (udp_multicast)
            self._count("other ids")
            self._once("id", logging.INFO, "frames with other ids ignored (first: 0x%X)", msg.arbitration_id)
            return None
        if msg.is_remote_frame:
            self._count("remote frames")
            self._once("remote", logging.WARNING, "remote frame with the COMMAND id 0x%X ignored", msg.arbitration_id)
            return None
        return bytes(msg.data)

    def _count(self, kind: str) -> None:
        self.ignored_frames[kind] = self.ignored_frames.get(kind, 0) + 1

    def _recv(self, timeout_s: float) -> can.Message | None:
        try:
            return self.bus.recv(max(0.0, timeout_s))
        except can.CanError as exc:
            self._count("undecodable frames")
            self._once("recv", logging.WARNING, "bus receive error: %s", exc)
            return None

    def _take_pending(self) -> tuple[int, int, int] | None:
        """The (sample, state, rejected) of the truth row not written yet, or None; it is no longer pending."""
        if self._engine is not None:
            return self._engine.take_pending()  # type: ignore[no-any-return]
        pending, self._pending = self._pending, None
        return pending

    def _record(self, k: int, state: int, rejected: int) -> None:
        if self.recorder is None and self.on_sample is None:
            return
        p = self.plant
        if self._engine is not None:
            self._engine.sync_plant(p)
        t = k * self.period_s
        q1, q2, w1, w2 = p.q1, p.q2, p.qd1, p.qd2
        a1, a2 = p.acceleration()
        d1, d2 = lumped_disturbance(self.nominal, (q1, q2), (w1, w2), (a1, a2), (p.tau1, p.tau2))
        f1, f2 = p.friction_nm(w1, w2)
        e1, e2 = p.external_nm(t)
        row = (t, q1, q2, w1, w2, p.tau1, p.tau2, d1, d2, f1, f2, e1, e2)
        if self.recorder is not None:
            self.recorder.add(row)
        if self.on_sample is not None:
            self.on_sample(TelemetrySample(k, row, state, rejected))

    def _note(self, events: int) -> EndReason | None:
        """Log what the core did (each kind once; the summary counts them); the end of the run, if it ended."""
        if not events & _NOTED:  # the common case: served, applied, repeated, ignored
            return None
        if events & Event.REJECTED:
            reason = self.drive.last_reason
            self._once(f"reject-{int(reason)}", logging.WARNING, "command rejected: %s", reason.describe())
        if events & Event.WATCHDOG:
            self._once("watchdog", logging.WARNING, "watchdog: no valid command for %.1f ms; FAULT, torque off",
                       self.config.watchdog_s * 1e3)
        if events & Event.SLIP:
            self._once("slip", logging.INFO, "emulator paused (%d samples not served on time so far): slipping "
                       "drive time", self.drive.overruns)
        if events & Event.TIMEOUT:
            log.error("lockstep: no valid command answering sample %d for %.1f s of wall time; FAULT, giving up",
                      self.drive.sample, self.config.lockstep_timeout_s)
            return EndReason.TIMEOUT
        if events & Event.DONE:
            return EndReason.DONE
        return None

    # --- the loop --------------------------------------------------------------------------------------------
    def run(self, stop: threading.Event | None = None) -> RunResult:
        """Serve until done (duration), lockstep timeout, or ``stop`` is set. Never raises for bus traffic."""
        stop = stop or threading.Event()
        log.info(
            "drive node %d (%s, %g Hz, payload %g kg, %s core) on %s",
            self.ids.node_id, self.config.mode, self.cal.sample_rate_hz, self.config.plant.payload_kg,
            self.core_kind, self.bus.channel_info,
        )
        ignore_looped_back(self.bus, tuple(sorted(self._own_ids)))  # udp_multicast: our own frames, in the kernel
        with quiet_gc():
            reason = self._serve_until(stop)
        # The last served sample's row; in lockstep only if it was answered (else its torque was never decided).
        pending = self._take_pending()
        if pending is not None and (self.config.mode is Mode.FREE_RUN or reason is EndReason.DONE):
            self._record(*pending)
        return self.result(reason)

    def result(self, reason: EndReason) -> RunResult:
        d = self.drive
        if self._engine is not None:
            self._engine.sync_plant(self.plant)
        return RunResult(
            reason, d.served, d.overruns, d.slips, d.rejected, d.rejected_by_cause, d.ignored,
            dict(self.ignored_frames), d.state, d.faults, self.plant.t_s,
        )

    def _serve_until(self, stop: threading.Event) -> EndReason:
        """Poll the core when it has work, feed it our COMMANDs meanwhile; the same loop in both modes."""
        core = self.drive
        clock = self.clock_ns
        cfg = self.config
        end_ns = None
        if cfg.mode is Mode.FREE_RUN and cfg.duration_s is not None:
            end_ns = clock() + round(cfg.duration_s * 1e9)  # free-run: wall time to run
        tick_s = 1.0 / self.tick_hz
        while not stop.is_set():
            if end_ns is not None and clock() >= end_ns:
                return EndReason.DONE
            events = core.poll()
            if events:
                end = self._note(events)
                if end is not None:
                    return end
            wait = core.wake_in(self.now())
            if wait == 0:
                # Work is due (usually: we are behind). Still take what is queued, without waiting: a board's CAN
                # interrupt runs whatever its sample loop does, and a drive that read the bus only when it had time
                # to spare would read nothing for as long as it overruns (seen under the VM's CPU emulation: the
                # controller's commands stayed queued for seconds and were judged stale when finally read).
                for _ in range(QUEUED_PER_PASS):
                    msg = self._recv(0.0)
                    if msg is None:
                        break
                    end = self._take(msg)
                    if end is not None:
                        return end
                continue
            timeout_s = wait * tick_s
            if end_ns is not None:
                timeout_s = min(timeout_s, (end_ns - clock()) / 1e9)
            msg = self._recv(timeout_s)
            if msg is None:
                continue
            end = self._take(msg)
            if end is not None:
                return end
        return EndReason.STOPPED

    def _take(self, msg: can.Message) -> EndReason | None:
        """One received frame: our COMMAND goes to the core, the rest is counted; the end of the run, if it ended."""
        data = self._command_data(msg)
        if data is None:
            return None
        return self._note(self.drive.on_command(data))


class NodeThread:
    """A :class:`DriveNode` served from a thread of this process (tests, benchmarks), and the owner of that thread.

    On a normal exit it waits up to ``finish_timeout_s`` for the node to end by itself (a lockstep node with a
    duration ends once the disable answering its last sample is applied), then stops and joins it; on an
    exception it stops it at once. :attr:`result` is the node's :class:`RunResult` once it has ended.
    """

    def __init__(self, node: DriveNode, name: str = "drive-node", finish_timeout_s: float = 10.0) -> None:
        self.node = node
        self.finish_timeout_s = finish_timeout_s
        self.result: RunResult | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name=name)

    def _serve(self) -> None:
        self.result = self.node.run(self._stop)

    def __enter__(self) -> NodeThread:
        self._thread.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if exc_type is None:
            self._thread.join(self.finish_timeout_s)
        self._stop.set()
        self._thread.join()
