"""Fault-injecting fakes and a scripted controller for the plant_emulator tests (no mocks of our own code).

- :class:`FakeClock` + :class:`ScriptedBus`: a bus whose ``recv(timeout)`` advances a fake monotonic clock instead
  of blocking, so a free-run node runs deterministically and fast, and a test can pause "the machine" at will.
- :class:`FakeHal`: the drive core's hardware as a test bench (time base, captures, DACs, CAN, tokens).
- :class:`Controller`: encodes COMMAND frames with a correct E2E sequence (and lets tests break it on purpose); it
  learns the drive's session token from the STATUS frames it is shown (:meth:`Controller.observe`).
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable

import can

from firmware_proto.frames import CommandFlags, decode_feedback, decode_status, encode_command, frame_ids
from plant_emulator.drive import Capture, JointCapture

ENABLE = int(CommandFlags.ENABLE)
RESET = int(CommandFlags.FAULT_RESET)


class FakeClock:
    def __init__(self) -> None:
        self.now_ns = 1_000_000_000

    def __call__(self) -> int:
        return self.now_ns

    def advance_ns(self, ns: int) -> None:
        self.now_ns += ns


class ScriptedBus(can.BusABC):
    """A bus on a fake clock. ``responder(msg, now_ns)`` sees every frame the node sends and may ``schedule``
    frames to arrive later; ``hooks`` run when the clock passes their time (e.g. to simulate a pause)."""

    def __init__(self, clock: FakeClock, responder: Callable[[can.Message, int], None] | None = None) -> None:
        super().__init__(channel="scripted")
        self.clock = clock
        self.responder = responder
        self.sent: list[tuple[int, can.Message]] = []
        self._queue: list[tuple[int, int, can.Message]] = []
        self._order = itertools.count()
        self.recv_cost_ns = 2_000  # each recv call costs a little time, like a real one

    def schedule(self, at_ns: int, msg: can.Message) -> None:
        heapq.heappush(self._queue, (at_ns, next(self._order), msg))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append((self.clock.now_ns, msg))
        if self.responder is not None:
            self.responder(msg, self.clock.now_ns)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        # BusABC.recv would re-poll on the real clock; one poll on the fake clock is what we mean.
        return self._recv_internal(timeout)[0]

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self.clock.advance_ns(self.recv_cost_ns)
        limit = self.clock.now_ns + (0 if timeout is None else round(timeout * 1e9))
        if self._queue and self._queue[0][0] <= limit:
            at, _, msg = heapq.heappop(self._queue)
            self.clock.now_ns = max(self.clock.now_ns, at)
            return msg, False
        self.clock.now_ns = max(self.clock.now_ns, limit)
        return None, False

    def shutdown(self) -> None:
        super().shutdown()


class Controller:
    """Builds COMMAND frames for node ``node_id`` with a running alive counter, in the session it was told of.

    ``session`` is the drive's token: given, or learnt from STATUS frames passed to :meth:`observe`.
    """

    def __init__(self, node_id: int = 1, session: int | None = None) -> None:
        self.ids = frame_ids(node_id)
        self.alive = 0
        self.session = session

    def observe(self, msg: can.Message) -> None:
        """Take the session token from the drive's STATUS, as a controller must before its first command."""
        if msg.arbitration_id == self.ids.status and not msg.is_extended_id and len(msg.data) == 8:
            self.session = decode_status(msg.data).session

    def data(self, dac1: int, dac2: int, seq: int, flags: int, *, alive: int | None = None,
             session: int | None = None) -> bytes:
        if alive is None:
            self.alive = (self.alive + 1) & 0xFF
            alive = self.alive
        token = self.session if session is None else session
        if token is None:
            raise AssertionError("test controller: no STATUS seen yet, the drive's session token is unknown")
        return encode_command(self.ids.command, dac1, dac2, seq & 0xFF, flags, alive, token)

    def msg(self, dac1: int, dac2: int, seq: int, flags: int, **kw: int | None) -> can.Message:
        return can.Message(arbitration_id=self.ids.command, data=self.data(dac1, dac2, seq, flags, **kw),
                           is_extended_id=False)


def on_each_sample(bus: ScriptedBus, ctl: Controller, handle: Callable[[int, can.Message, int], None]) -> None:
    """Make ``bus``'s responder a controller: it learns the session from STATUS and calls ``handle(n, j2, now)`` at
    the n-th FEEDBACK_J2 (the end of a served sample), which may schedule an answer or move the clock."""
    n = [0]

    def respond(msg: can.Message, now: int) -> None:
        ctl.observe(msg)
        if msg.arbitration_id != ctl.ids.feedback_j2:
            return
        n[0] += 1
        handle(n[0], msg, now)

    bus.responder = respond


def feedback_of(msg: can.Message) -> tuple[int, int, int]:
    return tuple(decode_feedback(msg.data))  # type: ignore[return-value]


class FakeHal:
    """The drive core's HAL as a test bench: a settable time base, scripted captures, a recorded DAC and CAN.

    ``now_ticks`` is the time base; ``captures(sample)`` gives the joints' captures (at rest by default);
    ``tokens`` are the session tokens drawn in order (then 0x1000, 0x1001, ...). Everything the core does is kept:
    ``sent`` (can_id, data), ``dacs`` (code1, code2, sample, offset), ``captured`` (sample, offset).
    """

    def __init__(self, tokens: tuple[int, ...] = (0x1111, 0x2222, 0x3333, 0x4444),
                 captures: Callable[[int], Capture] | None = None) -> None:
        self.now_ticks = 0
        self.tokens = list(tokens)
        self._next_token = 0x1000
        self.captures = captures or (lambda sample: Capture(0, REST, REST))
        self.sent: list[tuple[int, bytes]] = []
        self.dacs: list[tuple[int, int, int, int]] = []
        self.captured: list[tuple[int, int]] = []

    def now(self) -> int:
        return self.now_ticks & 0xFFFFFFFF

    def capture(self, sample: int, offset: int) -> Capture:
        self.captured.append((sample, offset))
        return self.captures(sample)

    def dac(self, code1: int, code2: int, sample: int, offset: int) -> None:
        self.dacs.append((code1, code2, sample, offset))

    def send(self, can_id: int, data: bytes) -> None:
        self.sent.append((can_id, bytes(data)))

    def random16(self) -> int:
        if self.tokens:
            return self.tokens.pop(0)
        self._next_token += 1
        return self._next_token

    def frames(self, can_id: int) -> list[bytes]:
        return [d for i, d in self.sent if i == can_id]


REST = JointCapture(0, 0, 0, 0, 0, 0)
