"""The drive-node core: everything the board beside the amplifiers runs, in Python, behind the C core's interface.

``firmware_proto/c/drive_core.c`` is the same logic in portable C99 for the board; :mod:`plant_emulator.ccore`
binds it here with the same interface (``plant-emulator --drive-core c``). The differential tests feed both the
same seeded random streams and hold them identical, frame by frame and state by state. Keep the two in step: a
change here is a change there (and a protocol change is a new version, docs/PROTOCOL.md).

Pure: the hardware is a :class:`Hal` (time base, captures, DACs, CAN send, a random source); CAN receive is fed in
by :meth:`DriveCore.on_frame` / :meth:`DriveCore.on_command`. Every entry point returns the :class:`Event` bits it
caused, as a plain int. All arithmetic is the C core's: 32-bit ticks of the tach clock, wrapping, compared modulo 2^32.

Rules (wire contract v2, PROTOCOL.md):

- Session token: a fresh 16-bit value at power-up and every time the drive leaves ENABLED (to DISABLED or FAULT),
  constant while ENABLED, never equal to the one it replaces, carried in STATUS; the COMMAND crc covers it.
- A command is applied only if it passes :class:`firmware_proto.e2e.CommandChecker` (length, CRC with the token,
  layout, DAC range, in free-run freshness -- seq_echo one of the last 4 samples sent --, alive counter advanced by
  1..15; FAULT_RESET is alive-free and restarts the window). Otherwise it is rejected: ``rejected`` +1
  (saturating at 65,535), the cause latched in ``faults`` until a fault reset, state and torque unchanged.
- Lockstep: a command that passes every check but answers another sample than the awaited one is ignored
  (counted, no fault) and its alive counter is taken.
- Watchdog: ENABLED with no valid command for longer than ``watchdog_ticks`` of drive time -> zero torque, FAULT.
- FAULT holds zero torque; a valid command with fault reset -> DISABLED (also with enable = 1), faults cleared.
  DISABLED/ENABLED: fault reset clears the latched faults; then enable = 1 -> ENABLED with the command's codes,
  enable = 0 -> zero torque, DISABLED.
- Free-run: sample k is due at its deadline on the time base; a node later than ``slip_periods`` periods counts
  the samples it could not serve as overruns and serves the due one now: drive time stood still, and so did the
  watchdog, which counts drive time (the pause is not the controller's silence). It gets no fresh window: a node
  that keeps falling behind slips every few periods, and a fresh window at each slip would never let it trip on a
  controller that is gone. A command acts from its arrival, kept inside the current sample interval.
- Lockstep: sample k is repeated (STATUS, J1, J2) every ``repeat_ticks`` until answered; the answer acts from
  k*T + delay; no answer for ``timeout_ticks`` of the node's own running time -> FAULT, STATUS, finished (a gap
  between calls longer than ``repeat_ticks`` is a pause of the node and is not counted).
"""

from __future__ import annotations

import enum
import os
import random
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple, Protocol

from firmware_proto import PROTOCOL_VERSION
from firmware_proto.e2e import CommandChecker
from firmware_proto.frames import (
    COMMAND_BASE,
    FEEDBACK_J1_BASE,
    FEEDBACK_J2_BASE,
    NODE_ID_MAX,
    NODE_ID_MIN,
    OVERRUNS_MAX,
    PERIOD_MAX,
    SESSION_MAX,
    STATUS_BASE,
    CommandFlags,
    DriveState,
    Fault,
    encode_feedback,
    encode_status,
)

U32 = 0xFFFFFFFF
HALF = 0x80000000
UINT16_MAX = 0xFFFF
NO_LAST_SAMPLE = U32
"""``CoreConfig.last_sample`` for "serve until stopped" (the C core's DN_NO_LAST_SAMPLE)."""
FAULT_CAUSES = 6
SNAPSHOT_WORDS = 37
_ENABLE = int(CommandFlags.ENABLE)
_RESET = int(CommandFlags.FAULT_RESET)

SessionSource = Callable[[], int]
"""Draws a 16-bit session token."""


def session_source(seed: int | None = None) -> SessionSource:
    """os.urandom by default; with ``seed``, a seeded PRNG (reproducible tokens for tests, ``--session-seed``)."""
    if seed is None:
        return lambda: int.from_bytes(os.urandom(2), "little")
    rng = random.Random(seed)
    return lambda: rng.getrandbits(16)


class CoreMode(enum.IntEnum):
    FREE_RUN = 0
    LOCKSTEP = 1


class Event(enum.IntFlag):
    """What one call of the core did (the C core's DN_EV_* bits)."""

    NONE = 0
    SERVED = 0x0001  # a new sample was served (STATUS if due, FEEDBACK_J1, FEEDBACK_J2)
    REPEATED = 0x0002  # lockstep: the unanswered sample was sent again
    APPLIED = 0x0004  # a command passed every check and went through the state machine
    REJECTED = 0x0008  # a command failed a check: counted, cause latched (``last_reason``)
    IGNORED = 0x0010  # lockstep: a valid command for another sample (no fault, alive taken)
    STATE = 0x0020  # the state changed (a STATUS went out with it)
    SLIP = 0x0040  # the node was paused: free-run slips drive time (overruns); lockstep moves its timeout window
    DONE = 0x0080  # lockstep: the command answering the last sample was applied
    TIMEOUT = 0x0100  # lockstep: no answer for timeout_ticks: FAULT; the run is over
    WATCHDOG = 0x0200  # the watchdog tripped
    NOT_OURS = 0x0400  # on_frame: not this node's COMMAND data frame


# The cores return plain ints of these bits: IntFlag's | and & build enum members (~1 us each on the emulator's
# per-sample path); an int compares equal to its Event and tests with ``&`` alike.
_EV_NONE = int(Event.NONE)
_EV_SERVED = int(Event.SERVED)
_EV_REPEATED = int(Event.REPEATED)
_EV_APPLIED = int(Event.APPLIED)
_EV_REJECTED = int(Event.REJECTED)
_EV_IGNORED = int(Event.IGNORED)
_EV_STATE = int(Event.STATE)
_EV_SLIP = int(Event.SLIP)
_EV_DONE = int(Event.DONE)
_EV_TIMEOUT = int(Event.TIMEOUT)
_EV_WATCHDOG = int(Event.WATCHDOG)
_EV_NOT_OURS = int(Event.NOT_OURS)


class CoreConfigError(ValueError):
    """An impossible core setting (the C core's DN_ERR_*): names the field, the value and what is allowed."""

    def __init__(self, field: str, value: int, allowed: str, code: int) -> None:
        super().__init__(f"drive core {field}: {value} is impossible; allowed: {allowed}")
        self.field = field
        self.value = value
        self.code = code


@dataclass(frozen=True, slots=True)
class CoreConfig:
    """The C core's dn_config: times in ticks of the time base (the tach clock). Validated as dn_init does."""

    node_id: int
    mode: CoreMode
    period_ticks: int
    watchdog_ticks: int
    status_ticks: int
    slip_periods: int
    delay_ticks: int
    repeat_ticks: int
    timeout_ticks: int
    last_sample: int = NO_LAST_SAMPLE

    def __post_init__(self) -> None:
        for field, ok, allowed, code in (
            ("node_id", NODE_ID_MIN <= self.node_id <= NODE_ID_MAX, f"{NODE_ID_MIN}..{NODE_ID_MAX}", -1),
            ("mode", self.mode in (CoreMode.FREE_RUN, CoreMode.LOCKSTEP), "0 (free-run) or 1 (lockstep)", -2),
            ("period_ticks", 1 <= self.period_ticks <= PERIOD_MAX, f"1..{PERIOD_MAX}", -3),
            ("watchdog_ticks", self.period_ticks < self.watchdog_ticks < HALF,
             f"more than period_ticks ({self.period_ticks}), below 2^31", -4),
            ("status_ticks", 0 < self.status_ticks < HALF, "1..2^31-1", -5),
            ("slip_periods", 0 < self.slip_periods < HALF // max(1, self.period_ticks),
             "at least 1, and slip_periods * period_ticks below 2^31", -6),
            ("delay_ticks", 0 <= self.delay_ticks < self.period_ticks, f"0..{self.period_ticks - 1}", -7),
            ("repeat_ticks", 0 < self.repeat_ticks < HALF, "1..2^31-1", -8),
            ("timeout_ticks", 0 < self.timeout_ticks < HALF, "1..2^31-1", -9),
            ("last_sample", 0 <= self.last_sample <= U32, "0..2^32-1", -11),
        ):
            if not ok:
                raise CoreConfigError(field, getattr(self, field), allowed, code)


class JointCapture(NamedTuple):
    """One joint's counter and period-timer captures at a sample instant (the C core's dn_joint_capture)."""

    count: int  # type: ignore[assignment]  # int32 quadrature counter (shadows tuple.count, as frames.Feedback)
    edges: int  # uint32 edges seen since power-up (wraps)
    last_tick: int  # uint32 period timer at the latest edge
    prev_tick: int  # uint32 at the edge before it
    last_dir: int  # +1 / -1, 0 before any edge
    prev_dir: int


class Capture(NamedTuple):
    tick: int  # uint32 period timer at the sample instant
    joint1: JointCapture
    joint2: JointCapture


class Hal(Protocol):
    """The board behind the core (firmware_proto/c/HAL.md); the emulator's node is one."""

    def now(self) -> int:
        """Free-running time base, uint32 ticks (wrapping)."""
        ...

    def capture(self, sample: int, offset: int) -> Capture:
        """Both joints' captures for sample ``sample`` (drive time sample*T + offset ticks)."""
        ...

    def dac(self, code1: int, code2: int, sample: int, offset: int) -> None:
        """Write the DAC codes, acting from drive time sample*T + offset ticks."""
        ...

    def send(self, can_id: int, data: bytes) -> None:
        """Queue a classic 8-byte data frame, in call order."""
        ...

    def random16(self) -> int:
        """16 unpredictable bits (a session token)."""
        ...


class TachState:
    """Per-joint memory of the tach rule (the C core's dn_tach)."""

    __slots__ = ("edges", "seen", "stalled", "long_interval")

    def __init__(self) -> None:
        self.edges = 0
        self.seen = 0
        self.stalled = False
        self.long_interval = False


def tach_period(tach: TachState, cap: JointCapture, tick: int) -> int:
    """PROTOCOL.md's tach reading from 32-bit captures (the C core's dn_tach_period).

    max(interval between the two latest edges, ticks since the latest), signed with the latest edge's direction;
    0 with fewer than two edges, after a reversal, or beyond 2^23 - 1 ticks. The 32-bit latches wrap every 429 s
    at 10 MHz, so "stalled" is latched when first seen (the time since the latest edge only grows until the next
    one), and an edge out of a stall is known to end an interval too long to report, whatever the latches say.
    That needs consecutive samples less than 2^32 - 2^23 ticks apart (7 minutes at 10 MHz): any sample rate does.
    """
    new_edges = (cap.edges - tach.edges) & U32
    if new_edges:
        tach.long_interval = tach.stalled and new_edges == 1
        tach.stalled = False
        tach.edges = cap.edges
        tach.seen = 2 if (new_edges >= 2 or tach.seen >= 1) else 1
    if tach.seen == 0:
        return 0
    since = (tick - cap.last_tick) & U32
    if since > PERIOD_MAX:
        tach.stalled = True
    if tach.seen < 2 or cap.last_dir != cap.prev_dir or tach.stalled or tach.long_interval:
        return 0
    interval = (cap.last_tick - cap.prev_tick) & U32
    period = interval if interval > since else since
    if period > PERIOD_MAX:
        return 0
    return period if cap.last_dir > 0 else -period


def _reached(now: int, at: int) -> bool:
    """now >= at, modulo 2^32."""
    return (now - at) & U32 < HALF


def _int16(lo: int, hi: int) -> int:
    raw = lo | (hi << 8)
    return raw - 0x10000 if raw & 0x8000 else raw


class DriveCore:
    """One drive node's core (the C core's dn_core), driven by :meth:`poll` and the frames fed in."""

    def __init__(self, config: CoreConfig, hal: Hal) -> None:
        self.config = cfg = config
        self.hal = hal
        n = cfg.node_id
        self.id_j1, self.id_j2 = FEEDBACK_J1_BASE + n, FEEDBACK_J2_BASE + n
        self.id_command, self.id_status = COMMAND_BASE + n, STATUS_BASE + n
        self.slip_ticks = cfg.slip_periods * cfg.period_ticks
        self.lockstep = cfg.mode is CoreMode.LOCKSTEP
        self._state = DriveState.DISABLED
        self.faults_bits = 0
        self.last_reason_bits = 0
        self.session = hal.random16() & SESSION_MAX
        self.checker = CommandChecker(self.id_command, self.session, freshness=not self.lockstep)
        self.dac1 = 0
        self.dac2 = 0
        self.last_valid = 0
        self.rejected = 0
        self.rejected_by = [0] * FAULT_CAUSES
        self.ignored = 0
        self.overruns = 0
        self.slips = 0
        self.served = 0
        self.started = False
        self.finished = False
        self.sample = 0
        self.offset = 0
        self.deadline = 0
        self.next_status = 0
        self.sent = 0
        self.progress = 0
        self.last_call = 0
        self.feedback = (b"\0" * 8, b"\0" * 8)
        self.tach = (TachState(), TachState())

    # --- views ------------------------------------------------------------------------------------------------
    @property
    def state(self) -> DriveState:
        return self._state

    @property
    def faults(self) -> Fault:
        return Fault(self.faults_bits)

    @property
    def last_reason(self) -> Fault:
        return Fault(self.last_reason_bits)

    @property
    def rejected_by_cause(self) -> dict[Fault, int]:
        return {Fault(1 << bit): n for bit, n in enumerate(self.rejected_by) if n}

    def status_data(self) -> bytes:
        return encode_status(int(self._state), self.faults_bits, self.rejected, self.session,
                             min(self.overruns, OVERRUNS_MAX), PROTOCOL_VERSION)

    def snapshot(self) -> tuple[int, ...]:
        """Everything observable, in the C core's dn_snapshot order (32-bit words)."""
        checker = self.checker
        words = [
            int(self._state), self.faults_bits, self.last_reason_bits, self.session, self.dac1 & U32,
            self.dac2 & U32, self.last_valid, self.rejected, *self.rejected_by, self.ignored, self.overruns,
            self.slips, self.served, int(self.started), int(self.finished), self.sample, self.offset, self.deadline,
            self.next_status, self.sent, self.progress, self.last_call,
        ]
        for t in self.tach:
            words += [t.edges, t.seen, int(t.stalled), int(t.long_interval)]
        words.append(0x100 if checker.latest_seq is None else checker.latest_seq)
        words.append(0x100 if checker.last_alive is None else checker.last_alive)
        return tuple(words)

    # --- small pieces -----------------------------------------------------------------------------------------
    def _drive_time(self, sample: int, offset: int) -> int:
        return (sample * self.config.period_ticks + offset) & U32

    def _send_status(self) -> None:
        self.hal.send(self.id_status, self.status_data())

    def _write_dac(self, sample: int, offset: int) -> None:
        self.hal.dac(self.dac1, self.dac2, sample, offset)

    def _new_session(self) -> None:
        token = self.hal.random16() & SESSION_MAX
        if token == self.session:
            token = (token + 1) & SESSION_MAX
        self.session = token
        self.checker.session = token

    def _force_fault(self, cause: int) -> None:
        if self._state is DriveState.ENABLED:
            self._new_session()
        self._state = DriveState.FAULT
        self.faults_bits |= cause
        self.dac1 = self.dac2 = 0

    def _reject(self, reason: int) -> None:
        if self.rejected < UINT16_MAX:
            self.rejected += 1
        for bit in range(FAULT_CAUSES):
            if reason >> bit & 1 and self.rejected_by[bit] < U32:
                self.rejected_by[bit] += 1
        self.faults_bits |= reason
        self.last_reason_bits = reason

    def _apply(self, data: bytes, sample: int, offset: int) -> bool:
        before = self._state
        flags = data[5]
        self.last_valid = self._drive_time(sample, offset)
        if before is DriveState.FAULT:
            if flags & _RESET:
                self.faults_bits = 0
                self._state = DriveState.DISABLED
            self.dac1 = self.dac2 = 0
        else:
            if flags & _RESET:
                self.faults_bits = 0
            if flags & _ENABLE:
                self._state = DriveState.ENABLED
                self.dac1, self.dac2 = _int16(data[0], data[1]), _int16(data[2], data[3])
            else:
                self._state = DriveState.DISABLED
                self.dac1 = self.dac2 = 0
                if before is DriveState.ENABLED:
                    self._new_session()
        self._write_dac(sample, offset)
        return self._state is not before

    # --- one sample -------------------------------------------------------------------------------------------
    def _serve(self, k: int) -> int:
        """Drive time k*T: watchdog, captures, STATUS when due, FEEDBACK_J1, J2."""
        cfg = self.config
        events = _EV_SERVED
        k &= U32
        t = self._drive_time(k, 0)
        changed = False
        if self._state is DriveState.ENABLED and (t - self.last_valid) & U32 > cfg.watchdog_ticks:
            self._force_fault(int(Fault.WATCHDOG))
            self._write_dac(k, 0)
            changed = True
            events |= _EV_WATCHDOG | _EV_STATE
        cap = self.hal.capture(k, 0)
        status_due = changed
        if _reached(t, self.next_status):
            status_due = True
            self.next_status = (self.next_status + cfg.status_ticks) & U32
            if _reached(t, self.next_status):
                self.next_status = (t + cfg.status_ticks) & U32
        if status_due:
            self._send_status()  # before the feedback: a controller that just started knows the token in time
        seq = k & 0xFF
        self.feedback = (
            encode_feedback(cap.joint1.count, tach_period(self.tach[0], cap.joint1, cap.tick), seq),
            encode_feedback(cap.joint2.count, tach_period(self.tach[1], cap.joint2, cap.tick), seq),
        )
        self.hal.send(self.id_j1, self.feedback[0])
        self.hal.send(self.id_j2, self.feedback[1])
        self.checker.sample_sent(seq)
        self.sample = k
        self.offset = 0
        self.served = (self.served + 1) & U32
        return events

    # --- entry points -----------------------------------------------------------------------------------------
    def poll(self) -> int:
        """Serve a due sample (free-run) or sample 0 / a repeat / the timeout (lockstep)."""
        now = self.hal.now() & U32
        return self._poll_lockstep(now) if self.lockstep else self._poll_free_run(now)

    def _poll_free_run(self, now: int) -> int:
        if not self.started:
            self.started = True
            self.deadline = now
        if not _reached(now, self.deadline):
            return _EV_NONE
        events = _EV_NONE
        k = 0 if self.served == 0 else (self.sample + 1) & U32
        late = (now - self.deadline) & U32
        if late > self.slip_ticks:
            # We were not running: drive time stood still with us (see the module docstring).
            self.overruns = min(U32, self.overruns + late // self.config.period_ticks)
            self.slips += 1
            self.deadline = now
            events |= _EV_SLIP
        events |= self._serve(k)
        self.deadline = (self.deadline + self.config.period_ticks) & U32
        return events

    def _poll_lockstep(self, now: int) -> int:
        cfg = self.config
        if not self.started:
            self.started = True
            events = self._serve(0)
            self.sent = self.progress = self.last_call = now
            return events
        if self.finished:
            return _EV_NONE
        events = _EV_NONE
        gap = (now - self.last_call) & U32
        self.last_call = now
        if gap > cfg.repeat_ticks:
            # Called at least every repeat_ticks while running (wake_in never asks for more): a longer gap is a
            # pause of this node, not the controller's silence; it does not count toward the timeout.
            self.progress = (self.progress + gap - cfg.repeat_ticks) & U32
            self.slips += 1
            events |= _EV_SLIP
        if (now - self.progress) & U32 >= cfg.timeout_ticks:
            events |= _EV_TIMEOUT
            if self._state is not DriveState.FAULT:
                events |= _EV_STATE
            self._force_fault(int(Fault.WATCHDOG))
            self._write_dac(self.sample, 0)
            self._send_status()
            self.finished = True
            return events
        if (now - self.sent) & U32 >= cfg.repeat_ticks:
            self._send_status()
            self.hal.send(self.id_j1, self.feedback[0])
            self.hal.send(self.id_j2, self.feedback[1])
            self.sent = now
            events |= _EV_REPEATED
        return events

    def wake_in(self, now: int) -> int:
        """Ticks from ``now`` until :meth:`poll` has work (0: at once; 2^32 - 1: never, the run is over)."""
        now &= U32
        if not self.started:
            return 0
        if not self.lockstep:
            return 0 if _reached(now, self.deadline) else (self.deadline - now) & U32
        if self.finished:
            return U32
        cfg = self.config
        at_repeat = (self.sent + cfg.repeat_ticks) & U32
        at_timeout = (self.progress + cfg.timeout_ticks) & U32
        to_repeat = 0 if _reached(now, at_repeat) else (at_repeat - now) & U32
        to_timeout = 0 if _reached(now, at_timeout) else (at_timeout - now) & U32
        return min(to_repeat, to_timeout)

    def on_frame(self, can_id: int, extended: bool, remote: bool, data: bytes | bytearray) -> int:
        """Any received frame: judged if it is this node's COMMAND data frame, else NOT_OURS."""
        if extended or remote or can_id != self.id_command:
            return _EV_NOT_OURS
        return self.on_command(data)

    def on_command(self, data: bytes | bytearray) -> int:
        """A received data frame with this node's COMMAND id (any length)."""
        if self.finished:
            return _EV_NONE
        now = self.hal.now() & U32
        if self.lockstep and self.started:
            self.last_call = now  # the node is running (see _poll_lockstep)
        check = self.checker.check(data)
        if check.command is None:
            self._reject(int(check.reason))
            return _EV_REJECTED
        data = bytes(data)
        return self._command_lockstep(data, now) if self.lockstep else self._command_free_run(data, now)

    def _command_free_run(self, data: bytes, now: int) -> int:
        # The command acts from the instant it was read, inside the current sample interval, never before a time
        # already handed out (drive time only moves forward).
        period = self.config.period_ticks
        offset = 0
        if self.served:
            since = (now - (self.deadline - period)) & U32
            offset = 0 if since >= HALF else since
            offset = min(offset, period)
            offset = max(offset, self.offset)
            self.offset = offset
        events = _EV_APPLIED
        if self._apply(data, self.sample, offset):
            self._send_status()
            events |= _EV_STATE
        return events

    def _command_lockstep(self, data: bytes, now: int) -> int:
        cfg = self.config
        if data[4] != self.sample & 0xFF or self.served == 0:
            self.ignored += 1  # valid, but not the sample awaited: no effect, no fault; its alive counter was taken
            return _EV_IGNORED
        events = _EV_APPLIED
        if self._apply(data, self.sample, cfg.delay_ticks):
            self._send_status()
            events |= _EV_STATE
        if cfg.last_sample != NO_LAST_SAMPLE and self.sample >= cfg.last_sample:
            self.finished = True
            return events | _EV_DONE
        events |= self._serve(self.sample + 1)
        self.sent = self.progress = now
        return events
