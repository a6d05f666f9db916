"""End-to-end protection of COMMAND (wire contract v2): CRC with the session token, sample freshness, alive window.

The receiver's verdict comes with its reason, one :class:`~firmware_proto.frames.Fault` bit per rejected frame.
"""

from __future__ import annotations

from typing import NamedTuple

from .crc import TABLE, XOROUT
from .errors import FieldRangeError
from .frames import (
    _COMMAND,
    DAC_MAX,
    DAC_MIN,
    DLC,
    FLAGS_KNOWN,
    SESSION_MAX,
    Command,
    CommandFlags,
    Fault,
    command_crc_seed,
)

FAULT_RESET = int(CommandFlags.FAULT_RESET)
ALIVE_MAX_STEP = 15
"""A receiver accepts an alive counter that advanced by 1..15 (mod 256): a few lost frames, no repeat, no jump."""
FRESH_SAMPLES = 4
"""Free-run: a command must answer one of the last 4 samples sent, ``(latest_seq - seq_echo) mod 256`` in 0..3."""


def alive_ok(last_alive: int | None, alive: int) -> bool:
    """The alive-counter rule; ``last_alive`` None means "first command after power-up or fault reset"."""
    if last_alive is None:
        return True
    step = (alive - last_alive) & 0xFF
    return 1 <= step <= ALIVE_MAX_STEP


def fresh_ok(latest_seq: int | None, seq_echo: int) -> bool:
    """The freshness rule; ``latest_seq`` None means "no sample sent yet", so nothing can answer one."""
    if latest_seq is None:
        return False
    return (latest_seq - seq_echo) & 0xFF < FRESH_SAMPLES


def next_alive(alive: int) -> int:
    return (alive + 1) & 0xFF


class CommandCheck(NamedTuple):
    """The receiver's verdict: ``command`` is set only when ``reason`` is :attr:`Fault.NONE`."""

    command: Command | None
    reason: Fault

    @property
    def ok(self) -> bool:
        return not self.reason


_new_tuple = tuple.__new__  # a named tuple without its keyword-handling __new__ (one verdict per received command)
_LENGTH = CommandCheck(None, Fault.LENGTH)
_CRC = CommandCheck(None, Fault.CRC)
_RANGE = CommandCheck(None, Fault.RANGE)
_STALE = CommandCheck(None, Fault.STALE)
_ALIVE = CommandCheck(None, Fault.ALIVE)


class CommandChecker:
    """Judges COMMAND frames for one node id and session, in the order length, crc, layout, range, stale, alive.

    The first failing check is the reason (one cause per frame, so the fault latch tells what really broke).

    - crc: CRC-8/SAE-J1850 over the id, the current ``session`` token and data bytes 0-6. A command of another
      session (a capture replayed into a drive that has since picked a new token) fails here.
    - The crc comes before the layout on purpose: in a corrupted frame the flags byte is noise, and calling that
      "unknown layout" would hide the real cause. ``firmware_proto/c/e2e.c`` keeps the same order.
    - stale (``freshness`` on, the free-run rule): a command with a flag set (enable, fault reset) must echo one of
      the last :data:`FRESH_SAMPLES` samples sent (:meth:`sample_sent` tells the checker). A plain disable (no flag)
      is exempt: it can only take torque away, and a controller that lost its feedback must still be able to
      disable. A stale command's alive counter still advances the window (when it is a step of 1..15 ahead): it
      is authentic, only late, and a controller that fell more than 15 commands behind would otherwise be locked
      out by the alive rule once on time again. Lockstep has its own rule (seq_echo must be the
      sample it waits for; another is ignored, not rejected), so a lockstep drive turns freshness off.
    - alive: advanced by 1..15 over the last command taken. The alive state moves only when ``advance`` and the
      frame passes (PROTOCOL.md: "over the last applied command"; a lockstep drive also takes the counter of a
      valid command it ignores, which is what keeps a slow controller's repeated answers from faulting it).

    A command carrying FAULT_RESET is exempt from the alive check and restarts the window, so the command after it
    is free; a controller that starts after another one could otherwise never prove its first alive counter. It
    cannot make torque on its own (a reset with enable = 0 only disables, FAULT never goes straight to ENABLED),
    and the session token now keeps a replayed reset from opening anything: it fails the crc once the drive has
    left the session it belonged to, and the freshness rule within that session.
    """

    __slots__ = ("can_id", "_session", "_seed", "freshness", "latest_seq", "last_alive")

    def __init__(self, can_id: int, session: int, *, freshness: bool = True) -> None:
        self.can_id = can_id
        self._session = 0
        self._seed = 0
        self.session = session
        self.freshness = freshness
        self.latest_seq: int | None = None
        self.last_alive: int | None = None

    @property
    def session(self) -> int:
        return self._session

    @session.setter
    def session(self, token: int) -> None:
        if not 0 <= token <= SESSION_MAX:
            raise FieldRangeError("COMMAND", "session", token, 0, SESSION_MAX)
        self._session = token
        self._seed = command_crc_seed(self.can_id, token)

    def reset(self) -> None:
        """Forget the alive counter: the next command is free (power-up, fault reset)."""
        self.last_alive = None

    def sample_sent(self, seq: int) -> None:
        """The drive sent the sample with this seq: it is now the newest a command may answer."""
        self.latest_seq = seq & 0xFF

    def check(self, data: bytes | bytearray | memoryview, *, advance: bool = True) -> CommandCheck:
        if len(data) != DLC:
            return _LENGTH
        fields = _COMMAND.unpack(data)
        dac1, dac2, seq_echo, flags, alive, crc = fields
        state = self._seed
        table = TABLE
        for byte in data[:7]:
            state = table[state ^ byte]
        if state ^ XOROUT != crc:
            return _CRC
        if flags & ~FLAGS_KNOWN:
            return _LENGTH
        if not (DAC_MIN <= dac1 <= DAC_MAX and DAC_MIN <= dac2 <= DAC_MAX):
            return _RANGE
        if self.freshness and flags and not fresh_ok(self.latest_seq, seq_echo):
            # a plain disable (no flag) is fresh-exempt: it only takes torque away. A late command is authentic (its
            # crc covers the session): its alive counter still moves the window forward, so that a controller that
            # fell behind is not locked out by the alive rule once it is on time again
            if advance and not flags & FAULT_RESET and alive_ok(self.last_alive, alive):
                self.last_alive = alive
            return _STALE
        if flags & FAULT_RESET:
            if advance:
                self.last_alive = None
        else:
            last = self.last_alive
            if last is not None and not 1 <= (alive - last) & 0xFF <= ALIVE_MAX_STEP:  # alive_ok, inlined (per frame)
                return _ALIVE
            if advance:
                self.last_alive = alive
        return _new_tuple(CommandCheck, (_new_tuple(Command, fields), Fault.NONE))


def check_command(
    can_id: int,
    data: bytes | bytearray,
    last_alive: int | None,
    session: int,
    latest_seq: int | None = None,
    *,
    freshness: bool = True,
) -> CommandCheck:
    """One-shot form of :meth:`CommandChecker.check` (does not keep state)."""
    checker = CommandChecker(can_id, session, freshness=freshness)
    checker.last_alive = last_alive
    checker.latest_seq = latest_seq
    return checker.check(data, advance=False)
