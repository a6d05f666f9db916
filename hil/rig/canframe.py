"""Frames for the hot path: a :class:`can.Message` that is cheap to build and cheap to copy.

Why: python-can's virtual bus deep-copies every frame once per receiver (``VirtualBus.send``), and
``Message.__deepcopy__`` runs ``copy.deepcopy`` on the data bytearray and the channel: ~9 us a frame on the VM this
was written on, four frames a lockstep sample. :class:`Frame` copies itself attribute by attribute (~2 us), and
:func:`data_frame` builds the classic 11-bit data frame both sides send without ``Message.__init__``'s keyword
handling (~0.5 us instead of ~1 us; ``hil bench --only loop``). A :class:`Frame` is a :class:`can.Message` in
every other respect (every bus sends it as one), and its copies are plain :class:`can.Message` objects, as
python-can's own copies are.
"""

from __future__ import annotations

import copy
from typing import Any

import can

_new = can.Message.__new__


class Frame(can.Message):
    """A :class:`can.Message` whose ``copy`` / ``deepcopy`` are attribute copies (the data copied, as deepcopy does)."""

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any] | None) -> can.Message:
        m = _new(can.Message)
        m.timestamp = self.timestamp
        m.arbitration_id = self.arbitration_id
        m.is_extended_id = self.is_extended_id
        m.is_remote_frame = self.is_remote_frame
        m.is_error_frame = self.is_error_frame
        channel = self.channel
        # immutable channels are their own deep copy; anything else goes through deepcopy as python-can's does
        m.channel = channel if channel is None or type(channel) in (str, int) else copy.deepcopy(channel, memo)
        m.dlc = self.dlc
        m.data = bytearray(self.data)
        m.is_fd = self.is_fd
        m.is_rx = self.is_rx
        m.bitrate_switch = self.bitrate_switch
        m.error_state_indicator = self.error_state_indicator
        return m

    def __copy__(self) -> can.Message:
        return self.__deepcopy__(None)


def data_frame(arbitration_id: int, data: bytes | bytearray, timestamp: float = 0.0, is_extended_id: bool = False,
               channel: str | None = None) -> Frame:
    """The frame ``can.Message(arbitration_id=..., data=..., is_extended_id=..., timestamp=..., channel=...)``
    makes: a classic data frame, dlc = len(data); by default 11-bit and not yet sent (timestamp 0, no channel).
    Arguments are not checked: callers build frames they know to be valid (the wire codecs, a receive path that
    has checked them as ``Message(check=True)`` would)."""
    m = _new(Frame)
    m.timestamp = timestamp
    m.arbitration_id = arbitration_id
    m.is_extended_id = is_extended_id
    m.is_remote_frame = False
    m.is_error_frame = False
    m.channel = channel
    m.dlc = len(data)
    m.data = bytearray(data)
    m.is_fd = False
    m.is_rx = True
    m.bitrate_switch = False
    m.error_state_indicator = False
    return m
