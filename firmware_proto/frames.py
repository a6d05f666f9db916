"""Frame layouts of wire contract v2 and a fast codec for them.

The layouts here are the hot-path form of ``hil.dbc`` (one precompiled :class:`struct.Struct` per frame);
``tests/test_frames_dbc.py`` proves that they and cantools' reading of the DBC agree on random values.
Decoded frames are :class:`typing.NamedTuple` s: as cheap to build as a tuple, readable as a record.
"""

from __future__ import annotations

import enum
import functools
import struct
from typing import NamedTuple

from .crc import INIT, TABLE, XOROUT
from .errors import FieldRangeError, FrameLengthError

FEEDBACK_J1_BASE = 0x180
COMMAND_BASE = 0x200
FEEDBACK_J2_BASE = 0x280
STATUS_BASE = 0x380
DLC = 8
NODE_ID_MIN = 1
NODE_ID_MAX = 127

DAC_MIN = -2048
DAC_MAX = 2047
PERIOD_MAX = (1 << 23) - 1
"""Largest tach period magnitude in ticks; beyond it the drive reports 0 (stalled)."""
SESSION_MAX = 0xFFFF
"""Session tokens are 16 bits (STATUS bytes 4-5; covered by the COMMAND crc, never sent in a COMMAND)."""
OVERRUNS_MAX = 0xFF
"""STATUS.overruns is a uint8 that saturates here."""


class DriveState(enum.IntEnum):
    DISABLED = 0
    ENABLED = 1
    FAULT = 2


class Fault(enum.IntFlag):
    """STATUS.faults bits, also the reasons a command is rejected."""

    NONE = 0
    WATCHDOG = 0x01
    CRC = 0x02
    ALIVE = 0x04
    RANGE = 0x08
    LENGTH = 0x10  # bad length or unknown layout (reserved flag bits set)
    STALE = 0x20  # free-run: seq_echo is not one of the last samples the drive sent (v2)

    def describe(self) -> str:
        """Words for people: ``'crc, alive counter'``; ``'none'`` when no bit is set."""
        if not self:
            return "none"
        return ", ".join(_FAULT_WORDS[bit] for bit in Fault if bit and bit in self)


_FAULT_WORDS = {
    Fault.WATCHDOG: "watchdog (no valid command in time)",
    Fault.CRC: "crc mismatch or another session's command",
    Fault.ALIVE: "alive counter (repeat or jump)",
    Fault.RANGE: "dac code out of range",
    Fault.LENGTH: "bad length / unknown layout",
    Fault.STALE: "stale (seq_echo not a recent sample)",
}
FAULTS_KNOWN = int(Fault.WATCHDOG | Fault.CRC | Fault.ALIVE | Fault.RANGE | Fault.LENGTH | Fault.STALE)


class CommandFlags(enum.IntFlag):
    NONE = 0
    ENABLE = 0x01
    FAULT_RESET = 0x02


FLAGS_KNOWN = int(CommandFlags.ENABLE | CommandFlags.FAULT_RESET)


class FrameIds(NamedTuple):
    """The four CAN ids of one drive node."""

    node_id: int
    feedback_j1: int
    command: int
    feedback_j2: int
    status: int


def frame_ids(node_id: int) -> FrameIds:
    if not NODE_ID_MIN <= node_id <= NODE_ID_MAX:
        raise FieldRangeError("node", "node_id", node_id, NODE_ID_MIN, NODE_ID_MAX)
    return FrameIds(
        node_id,
        FEEDBACK_J1_BASE + node_id,
        COMMAND_BASE + node_id,
        FEEDBACK_J2_BASE + node_id,
        STATUS_BASE + node_id,
    )


class Feedback(NamedTuple):
    count: int  # type: ignore[assignment]  # int32 encoder counter (the wire's name; shadows tuple.count)
    period: int  # int24 tach period, ticks; 0 = no period
    seq: int  # uint8 sample counter


class Command(NamedTuple):
    dac1: int
    dac2: int
    seq_echo: int
    flags: int
    alive: int
    crc: int


class Status(NamedTuple):
    state: int
    faults: int
    rejected: int  # uint16, saturating
    session: int  # uint16: the drive's current session token (COMMAND crcs must cover it)
    overruns: int  # uint8, saturating
    version: int


_new_tuple = tuple.__new__
_FEEDBACK = struct.Struct("<iI")  # count; period (low 24 bits) | seq << 24
_COMMAND = struct.Struct("<hhBBBB")
_COMMAND_BODY = struct.Struct("<hhBBB")
_STATUS = struct.Struct("<BBHHBB")


def encode_feedback(count: int, period: int, seq: int) -> bytes:
    if not -PERIOD_MAX <= period <= PERIOD_MAX:
        raise FieldRangeError("FEEDBACK", "period", period, -PERIOD_MAX, PERIOD_MAX)
    if not 0 <= seq <= 0xFF:
        raise FieldRangeError("FEEDBACK", "seq", seq, 0, 0xFF)
    try:
        return _FEEDBACK.pack(count, (period & 0xFFFFFF) | (seq << 24))
    except struct.error:
        raise FieldRangeError("FEEDBACK", "count", count, -(1 << 31), (1 << 31) - 1) from None


def decode_feedback(data: bytes | bytearray) -> Feedback:
    if len(data) != DLC:
        raise FrameLengthError("FEEDBACK", DLC, len(data))
    count, rest = _FEEDBACK.unpack(data)
    period = rest & 0xFFFFFF
    if period & 0x800000:
        period -= 0x1000000
    return _new_tuple(Feedback, (count, period, rest >> 24))  # Feedback(...) without its keyword handling


@functools.lru_cache(maxsize=256)
def command_crc_seed(can_id: int, session: int) -> int:
    """The running CRC state after the id's two bytes (low first) and the session token's two bytes (low first).

    Constant per (node, session), so computed once: a COMMAND then costs only its seven data bytes. The token is
    covered, never transmitted (as AUTOSAR E2E's data ID): a command built for another session fails the crc.
    """
    if not 0 <= session <= SESSION_MAX:
        raise FieldRangeError("COMMAND", "session", session, 0, SESSION_MAX)
    state = TABLE[TABLE[INIT ^ (can_id & 0xFF)] ^ ((can_id >> 8) & 0xFF)]
    return TABLE[TABLE[state ^ (session & 0xFF)] ^ (session >> 8)]


def command_crc(can_id: int, body: bytes | bytearray, session: int) -> int:
    """CRC of a COMMAND: over the id's two bytes, the session token's two bytes (low first each) and data bytes 0-6."""
    state = command_crc_seed(can_id, session)
    table = TABLE
    for byte in body[:7]:
        state = table[state ^ byte]
    return state ^ XOROUT


def encode_command(can_id: int, dac1: int, dac2: int, seq_echo: int, flags: int, alive: int, session: int) -> bytes:
    """A protected COMMAND frame for ``can_id`` (0x200 + node id) in the drive's ``session``, CRC computed here.

    Raises :class:`FieldRangeError` for values that do not fit their field; DAC codes outside the 12-bit range
    but inside int16 are encodable on purpose (a drive must reject them, and tests need to send them).
    """
    try:
        body = _COMMAND_BODY.pack(dac1, dac2, seq_echo, flags, alive)
    except struct.error:
        for name, value, low, high in (
            ("dac1", dac1, -32768, 32767),
            ("dac2", dac2, -32768, 32767),
            ("seq_echo", seq_echo, 0, 255),
            ("flags", flags, 0, 255),
            ("alive", alive, 0, 255),
        ):
            if not low <= value <= high:
                raise FieldRangeError("COMMAND", name, value, low, high) from None
        raise
    state = command_crc_seed(can_id, session)
    table = TABLE
    for byte in body:
        state = table[state ^ byte]
    return body + bytes((state ^ XOROUT,))


def decode_command(data: bytes | bytearray) -> Command:
    """Unpack a COMMAND without judging it; :func:`firmware_proto.e2e.check_command` judges."""
    if len(data) != DLC:
        raise FrameLengthError("COMMAND", DLC, len(data))
    return Command._make(_COMMAND.unpack(data))


def encode_status(state: int, faults: int, rejected: int, session: int, overruns: int, version: int) -> bytes:
    for name, value, high in (
        ("state", state, 0xFF),
        ("faults", faults, 0xFF),
        ("rejected", rejected, 0xFFFF),
        ("session", session, SESSION_MAX),
        ("overruns", overruns, OVERRUNS_MAX),
        ("version", version, 0xFF),
    ):
        if not 0 <= value <= high:
            raise FieldRangeError("STATUS", name, value, 0, high)
    return _STATUS.pack(state, faults, rejected, session, overruns, version)


def decode_status(data: bytes | bytearray) -> Status:
    if len(data) != DLC:
        raise FrameLengthError("STATUS", DLC, len(data))
    return Status._make(_STATUS.unpack(data))
