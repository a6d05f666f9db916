"""Seeded random input streams for the drive-node core, the Python core's log of them, and the stream file format.

A stream is a list of segments; a segment is a core configuration and a sequence of steps, each step one call into
the core (``poll`` or ``on_frame``) with everything the HAL will answer during it (the time base value, the joints'
captures, up to two random draws). The generator plays a world around the core: a controller that reads the
session token and the latest seq from what the core sends and answers with valid commands, and, mixed in,
corrupted, truncated, replayed, stale, future, wrong-session, out-of-range, reserved-flag and alive-breaking ones,
resets and disables, foreign, extended and remote frames, pauses of the node (slips), long silences (watchdog,
lockstep repeats and timeouts), encoder stalls longer than the 32-bit latches' wrap, and a time base that wraps.

The log records everything the core does, in order (``firmware_proto/c/tests/replay.h`` defines the bytes): every
HAL call with its arguments, the events returned, ``wake_in`` and the full state snapshot after each step. The C
replay harness writes the same log from the same stream; the differential tests compare the two byte for byte.

    uv run python tests/drive_streams.py OUT.bin [--steps N] [--seed S]   # the stream file the ARM binary reads
"""

from __future__ import annotations

import argparse
import random
import struct
import sys
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from firmware_proto.frames import (
    COMMAND_BASE,
    FEEDBACK_J1_BASE,
    PERIOD_MAX,
    STATUS_BASE,
    CommandFlags,
    decode_feedback,
    decode_status,
    encode_command,
)
from plant_emulator.drive import (
    HALF,
    NO_LAST_SAMPLE,
    SNAPSHOT_WORDS,
    U32,
    Capture,
    CoreConfig,
    CoreMode,
    DriveCore,
    Event,
    JointCapture,
)

OP_POLL = 1
OP_FRAME = 2
CHECKPOINT = 1000
MAGIC = b"DNST"
HEADER = struct.Struct("<IBBH8IHHII")  # n_steps, config, init_random, expected crc, n_checkpoints
STEP = struct.Struct("<BBBBIIHHIiIIIbbHiIIIbbH16s")
assert HEADER.size == 52 and STEP.size == 76
ENABLE = int(CommandFlags.ENABLE)
RESET = int(CommandFlags.FAULT_RESET)
_SNAP = struct.Struct(f"<{SNAPSHOT_WORDS}I")


@dataclass(frozen=True, slots=True)
class Step:
    op: int
    now: int
    randoms: tuple[int, int]
    capture: Capture
    can_id: int = 0
    extended: bool = False
    remote: bool = False
    data: bytes = b""

    def pack(self) -> bytes:
        a, b = self.capture.joint1, self.capture.joint2
        return STEP.pack(self.op, len(self.data), int(self.extended) | (int(self.remote) << 1), 0, self.now,
                         self.can_id, *self.randoms, self.capture.tick, *a, 0, *b, 0, self.data.ljust(16, b"\0"))

    @classmethod
    def unpack(cls, raw: bytes) -> Step:
        f = STEP.unpack(raw)
        cap = Capture(f[8], JointCapture(*f[9:15]), JointCapture(*f[16:22]))
        return cls(f[0], f[4], (f[6], f[7]), cap, f[5], bool(f[2] & 1), bool(f[2] & 2), f[23][: f[1]])


class ScriptedHal:
    """The HAL answering from the current step and logging every call, as replay.c's scripted HAL does."""

    def __init__(self) -> None:
        self.step: Step | None = None
        self.randoms = 0
        self.stage = bytearray()
        self.sent: list[tuple[int, bytes]] = []

    def begin(self, step: Step) -> None:
        self.step = step
        self.randoms = 0
        self.stage.clear()
        self.sent.clear()

    def now(self) -> int:
        self.stage += b"N"
        return self.step.now  # type: ignore[union-attr]

    def capture(self, sample: int, offset: int) -> Capture:
        self.stage += b"C" + struct.pack("<II", sample, offset)
        return self.step.capture  # type: ignore[union-attr]

    def dac(self, code1: int, code2: int, sample: int, offset: int) -> None:
        self.stage += b"D" + struct.pack("<hhII", code1, code2, sample, offset)

    def send(self, can_id: int, data: bytes) -> None:
        self.stage += b"S" + struct.pack("<H", can_id) + data
        self.sent.append((can_id, data))

    def random16(self) -> int:
        value = self.step.randoms[min(self.randoms, 1)]  # type: ignore[union-attr]
        self.randoms += 1
        self.stage += b"R" + struct.pack("<H", value)
        return value


def _tail(core: DriveCore) -> bytes:
    return b"Z" + _SNAP.pack(*core.snapshot())


def start(config: CoreConfig, init_random: int) -> tuple[DriveCore, ScriptedHal, bytearray]:
    """Power up a Python core on a scripted HAL; the log so far."""
    hal = ScriptedHal()
    hal.begin(Step(OP_POLL, 0, (init_random, init_random), Capture(0, *(JointCapture(0, 0, 0, 0, 0, 0),) * 2)))
    core = DriveCore(config, hal)
    log = bytearray(hal.stage) + b"I" + struct.pack("<i", 0) + _tail(core)
    return core, hal, log


def run_step(core: DriveCore, hal: ScriptedHal, step: Step, log: bytearray) -> int:
    hal.begin(step)
    if step.op == OP_POLL:
        events = core.poll()
    else:
        events = core.on_frame(step.can_id, step.extended, step.remote, step.data)
    log += hal.stage
    log += b"E" + struct.pack("<H", int(events)) + b"W" + struct.pack("<I", core.wake_in(step.now)) + _tail(core)
    return events


@dataclass
class Segment:
    config: CoreConfig
    init_random: int
    steps: list[Step] = field(default_factory=list)
    log: bytes = b""
    offsets: list[int] = field(default_factory=list)  # log offset at the end of the init, then of each step
    checkpoints: list[int] = field(default_factory=list)
    events: Counter[str] = field(default_factory=Counter)  # what the steps made the core do (coverage)

    def pack(self) -> bytes:
        c = self.config
        header = HEADER.pack(len(self.steps), c.node_id, int(c.mode), 0, c.period_ticks, c.watchdog_ticks,
                             c.status_ticks, c.slip_periods, c.delay_ticks, c.repeat_ticks, c.timeout_ticks,
                             c.last_sample, self.init_random, 0, zlib.crc32(self.log), len(self.checkpoints))
        return (header + struct.pack(f"<{len(self.checkpoints)}I", *self.checkpoints)
                + b"".join(s.pack() for s in self.steps))

    @classmethod
    def unpack(cls, raw: bytes) -> tuple[Segment, int]:
        f = HEADER.unpack_from(raw)
        n_steps, n_check = f[0], f[-1]
        config = CoreConfig(f[1], CoreMode(f[2]), *f[4:12])
        at = HEADER.size + 4 * n_check
        checkpoints = list(struct.unpack_from(f"<{n_check}I", raw, HEADER.size))
        steps = [Step.unpack(raw[at + i * STEP.size: at + (i + 1) * STEP.size]) for i in range(n_steps)]
        return cls(config, f[12], steps, checkpoints=checkpoints), at + n_steps * STEP.size


def replay(segment: Segment) -> tuple[bytes, list[int]]:
    """The Python core's log of a segment's steps, and the log offset after the init and after each step."""
    core, hal, log = start(segment.config, segment.init_random)
    offsets = [len(log)]
    for step in segment.steps:
        run_step(core, hal, step, log)
        offsets.append(len(log))
    return bytes(log), offsets


# --- the world around the core ------------------------------------------------------------------------------------
class Joint:
    """An encoder and its period latches that move now and then, stall now and then (some past 2^32 ticks)."""

    def __init__(self, rng: random.Random) -> None:
        self.rng = rng
        self.count = rng.randrange(-(1 << 31), 1 << 31)
        self.edges = rng.choice([0, 0, (1 << 32) - 3])  # sometimes about to wrap
        self.last = self.prev = 0
        self.last_dir = self.prev_dir = 0
        self.direction = 1
        self.rate = 0.0  # edges per tick

    def advance(self, t0: int, t1: int, held: bool = False) -> None:
        rng = self.rng
        if held:
            return  # a long stall in progress
        if rng.random() < 0.02:
            self.rate = rng.choice([0.0, 0.0, 1e-5, 1e-4, 1e-3, 3e-7])
            self.direction = rng.choice([1, 1, -1])
        span = t1 - t0
        if span <= 0 or self.rate == 0.0:
            return
        n = min(40, int(span * self.rate + rng.random()))
        for t in sorted(rng.randrange(t0 + 1, t1 + 1) for _ in range(n)):
            if rng.random() < 0.05:
                self.direction = -self.direction
            self.prev, self.prev_dir = self.last, self.last_dir
            self.last, self.last_dir = t, self.direction
            self.count = ((self.count + self.direction + (1 << 31)) & U32) - (1 << 31)
            self.edges = (self.edges + 1) & U32

    def capture(self) -> JointCapture:
        return JointCapture(self.count, self.edges, self.last & U32, self.prev & U32, self.last_dir, self.prev_dir)


class World:
    """Chooses each step from what the core has sent so far, like a controller (and a bad bus) would."""

    def __init__(self, rng: random.Random, config: CoreConfig, session: int) -> None:
        self.rng = rng
        self.cfg = config
        self.t = rng.choice([0, rng.randrange(1 << 32), (1 << 32) - 50 * config.period_ticks])  # unbounded time
        self.joints = (Joint(rng), Joint(rng))
        self.session = session  # the controller's idea of the token (from the latest STATUS)
        self.old_sessions = [session]
        self.alive = rng.randrange(256)
        self.latest_seq: int | None = None
        self.history: list[bytes] = []
        self.command_id = COMMAND_BASE + config.node_id
        self.long_stall = 0  # free-run: polls left in a stall longer than the latches' 2^32-tick wrap

    def observe(self, sent: list[tuple[int, bytes]]) -> None:
        for can_id, data in sent:
            if can_id == STATUS_BASE + self.cfg.node_id:
                token = decode_status(data).session
                if token != self.session:
                    self.old_sessions.append(token)
                self.session = token
            elif can_id == FEEDBACK_J1_BASE + self.cfg.node_id:
                self.latest_seq = decode_feedback(data).seq

    def _randoms(self) -> tuple[int, int]:
        rng = self.rng
        pick = lambda: self.session if rng.random() < 0.1 else rng.randrange(1 << 16)  # noqa: E731
        return pick(), pick()

    def _capture(self, t_new: int) -> Capture:
        for j in self.joints:
            j.advance(self.t, t_new, held=self.long_stall > 0)
        self.t = t_new
        return Capture(t_new & U32, self.joints[0].capture(), self.joints[1].capture())

    def _stall(self) -> None:
        """Let the joints stand still across a long stretch of time base (in steps a sample could be apart)."""
        for j in self.joints:
            j.rate = 0.0

    def next_step(self, core: DriveCore) -> Step:
        rng = self.rng
        cfg = self.cfg
        r = rng.random()
        lockstep = cfg.mode is CoreMode.LOCKSTEP
        poll_share = 0.25 if lockstep else 0.5
        if self.long_stall or (not lockstep and r < 0.002):
            return self._long_stall_step(core)
        if r < poll_share:
            wait = core.wake_in(self.t & U32)
            if wait == U32:
                wait = cfg.period_ticks
            t = self.t + wait
            x = rng.random()
            if x < 0.03:
                pauses = [cfg.slip_periods + 1, 10] + ([] if lockstep else [200])  # 200: a lockstep timeout
                t += rng.choice(pauses) * cfg.period_ticks  # a pause of the node
            elif x < 0.05:
                self._stall()
            elif x < 0.15:
                t += rng.randrange(cfg.period_ticks)
            elif x < 0.2 and not lockstep and wait:
                t = self.t + rng.randrange(wait)  # polled early: nothing due yet
            elif x < 0.26:
                # boundaries, where an off-by-one would show: late by exactly the slip threshold or one more,
                # a tick before a lockstep repeat, a tach reading of exactly 2^23 - 1 ticks or one more
                edge = self.joints[0].last + PERIOD_MAX + rng.randrange(2)  # (a lockstep timeout: free-run only)
                t = rng.choice([self.t + wait + cfg.slip_periods * cfg.period_ticks + rng.randrange(2),
                                self.t + max(0, wait - 1), edge if edge >= self.t and not lockstep else t])
            return Step(OP_POLL, t & U32, self._randoms(), self._capture(t))
        t = self.t + rng.choice([0, 1, rng.randrange(cfg.period_ticks), rng.randrange(6 * cfg.period_ticks)])
        if not lockstep and core.served and rng.random() < 0.1:
            # boundaries: arriving exactly at the next deadline (the latest instant of this sample), or at the
            # offset after which the watchdog's window ends exactly on a sample instant
            last_deadline = (core.deadline - cfg.period_ticks) & U32
            offset = rng.choice([cfg.period_ticks, cfg.period_ticks - cfg.watchdog_ticks % cfg.period_ticks])
            delta = (last_deadline + offset - (self.t & U32)) & U32
            if delta < HALF:
                t = self.t + delta
        if rng.random() < (0.0003 if lockstep else 0.005):
            t += rng.randrange(1 << 31)  # a long silence of the controller (in lockstep: the timeout)
        capture = self._capture(t)
        if r > 0.93:
            return self._foreign(t, capture)
        return Step(OP_FRAME, t & U32, self._randoms(), capture, self.command_id, data=self._command())

    def _long_stall_step(self, core: DriveCore) -> Step:
        """Polls 2^30 ticks apart with both joints still, four of them (2^32 in all), then one edge a few ticks
        before the last: the wrapped latches then say "a short interval", and the tach must not trust them."""
        if self.long_stall == 0:
            self.long_stall = 4
        self.long_stall -= 1
        t = self.t + (1 << 30)
        if self.long_stall == 0:
            j = self.joints[0]
            j.prev, j.prev_dir, j.last, j.last_dir = j.last, j.last_dir, t - 5, j.last_dir or 1
            j.edges = (j.edges + 1) & U32
        return Step(OP_POLL, t & U32, self._randoms(), self._capture(t))

    def _foreign(self, t: int, capture: Capture) -> Step:
        rng = self.rng
        kind = rng.randrange(3)
        data = bytes(rng.randrange(256) for _ in range(rng.choice([0, 8])))
        if kind == 0:
            can_id = rng.choice([i for i in (rng.randrange(0x800), self.command_id + 1) if i != self.command_id])
            return Step(OP_FRAME, t & U32, self._randoms(), capture, can_id, data=data)
        if kind == 1:
            return Step(OP_FRAME, t & U32, self._randoms(), capture, self.command_id, extended=True, data=data)
        return Step(OP_FRAME, t & U32, self._randoms(), capture, self.command_id, remote=True, data=b"")

    def _command(self) -> bytes:
        rng = self.rng
        latest = self.latest_seq if self.latest_seq is not None else rng.randrange(256)
        seq = latest if rng.random() < 0.8 else (latest - rng.randrange(1, 4)) & 0xFF
        dac = lambda: rng.randrange(-2048, 2048)  # noqa: E731
        flags = ENABLE if rng.random() < 0.9 else rng.choice([0, RESET, RESET | ENABLE])
        kind = rng.random()
        session = self.session
        self.alive = (self.alive + 1) & 0xFF
        alive = self.alive
        if kind < 0.03:
            self.alive = (self.alive + rng.randrange(1, 10)) & 0xFF  # frames lost on the way
            alive = self.alive
        elif kind < 0.07:
            seq = (latest - rng.randrange(4, 200)) & 0xFF  # stale
        elif kind < 0.09:
            seq = (latest + rng.randrange(1, 10)) & 0xFF  # a sample not sent yet
        elif kind < 0.14:
            session = rng.choice([rng.randrange(1 << 16), *self.old_sessions])  # another session
        elif kind < 0.18:
            alive = (alive - 1 + rng.choice([0, 16, 17, 100, 255])) & 0xFF  # repeat, jump, backwards
            self.alive = (self.alive - 1) & 0xFF
        elif kind < 0.21:
            data = encode_command(self.command_id, rng.choice([2048, -2049, 32767, -32768]), dac(), seq, flags, alive,
                                  session)
            return data
        elif kind < 0.23:
            flags |= rng.choice([0x04, 0x08, 0x40, 0x80])  # reserved bits, with a right crc
            return encode_command(self.command_id, dac(), dac(), seq, flags, alive, session)
        elif kind < 0.31 and self.history:
            return rng.choice(self.history)  # a replay
        data = encode_command(self.command_id, dac(), dac(), seq, flags, alive, session)
        if kind > 0.94:
            corrupt = bytearray(data)
            corrupt[rng.randrange(8)] ^= 1 << rng.randrange(8)
            data = bytes(corrupt)
        elif kind > 0.90:
            n = rng.choice([0, 1, 7, 9, 12])
            data = data[:n] if n < 8 else data + bytes(n - 8)
        self.history.append(data)
        if len(self.history) > 64:
            self.history.pop(0)
        return data


def random_config(rng: random.Random, mode: CoreMode) -> CoreConfig:
    period = rng.choice([10_000, 10_000, 820, 1_000, 12_345])
    repeat = period * rng.randrange(3, 40)
    return CoreConfig(
        node_id=rng.randrange(1, 128),
        mode=mode,
        period_ticks=period,
        watchdog_ticks=period * rng.randrange(2, 30) + rng.randrange(period),
        status_ticks=period * rng.randrange(1, 20),
        slip_periods=rng.randrange(1, 6),
        delay_ticks=rng.randrange(period) if mode is CoreMode.LOCKSTEP and rng.random() < 0.5 else 0,
        repeat_ticks=repeat,
        timeout_ticks=repeat * rng.randrange(8, 40),
        last_sample=rng.choice([NO_LAST_SAMPLE, rng.randrange(20, 600)]) if mode is CoreMode.LOCKSTEP
        else NO_LAST_SAMPLE,
    )


def generate_segment(rng: random.Random, mode: CoreMode, max_steps: int) -> Segment:
    """One segment of at most ``max_steps`` (shorter when a lockstep run ends), with the Python core's log."""
    config = random_config(rng, mode)
    init_random = rng.randrange(1 << 16)
    core, hal, log = start(config, init_random)
    segment = Segment(config, init_random)
    segment.offsets.append(len(log))
    world = World(rng, config, core.session)
    for i in range(max_steps):
        step = world.next_step(core)
        events = run_step(core, hal, step, log)
        world.observe(hal.sent)
        for event in Event:
            if event and events & event:
                segment.events[event.name or ""] += 1
        if events & Event.REJECTED:
            segment.events[f"rejected: {core.last_reason.name}"] += 1
        segment.events[f"state {core.state.name}"] += 1
        segment.steps.append(step)
        segment.offsets.append(len(log))
        if (i + 1) % CHECKPOINT == 0:
            segment.checkpoints.append(zlib.crc32(log))
        if core.finished:
            break
    segment.log = bytes(log)
    return segment


def generate(total_steps: int, seed: int, segment_steps: int = 5000) -> list[Segment]:
    """Segments alternating free-run and lockstep until ``total_steps`` steps in all."""
    rng = random.Random(seed)
    segments: list[Segment] = []
    done = 0
    while done < total_steps:
        mode = CoreMode.FREE_RUN if len(segments) % 2 == 0 else CoreMode.LOCKSTEP
        seg = generate_segment(rng, mode, min(segment_steps, total_steps - done))
        segments.append(seg)
        done += len(seg.steps)
    return segments


def pack_stream(segments: list[Segment]) -> bytes:
    return MAGIC + struct.pack("<I", len(segments)) + b"".join(s.pack() for s in segments)


def unpack_stream(raw: bytes) -> list[Segment]:
    if raw[:4] != MAGIC:
        raise ValueError(f"not a drive-core stream (magic {raw[:4]!r}, expected {MAGIC!r})")
    (n,) = struct.unpack_from("<I", raw, 4)
    at = 8
    segments = []
    for _ in range(n):
        seg, size = Segment.unpack(raw[at:])
        segments.append(seg)
        at += size
    return segments


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Write a seeded random drive-core stream (for the ARM test binary).")
    parser.add_argument("out", type=Path, help="stream file to write")
    parser.add_argument("--steps", type=int, default=100_000, help="steps in all (default 100,000)")
    parser.add_argument("--seed", type=int, default=2024, help="generator seed (default 2024)")
    args = parser.parse_args(argv)
    segments = generate(args.steps, args.seed)
    args.out.write_bytes(pack_stream(segments))
    steps = sum(len(s.steps) for s in segments)
    print(f"wrote {args.out}: {len(segments)} segments, {steps} steps, "
          f"{sum(len(s.log) for s in segments)} log bytes expected")
    return 0


if __name__ == "__main__":
    sys.exit(main())
