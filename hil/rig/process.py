"""What both loop processes (``hil run`` and ``plant-emulator``) share about being a process: modes, exit codes,
the usage error, and signal handling. One definition each; both CLIs and the lab import them from here.
"""

from __future__ import annotations

import enum
import functools
import signal
import threading
from types import FrameType


class Mode(enum.StrEnum):
    """Timing mode of a run (PROTOCOL.md, Timing); both sides of one run use the same."""

    FREE_RUN = "free-run"  # the drive is the clock master (real rigs, real time)
    LOCKSTEP = "lockstep"  # the emulator waits for each command (deterministic, faster than real time)


class ExitCode(enum.IntEnum):
    """The exit status of ``hil run``, ``plant-emulator`` and ``hil demo``: one table for every command."""

    OK = 0  # done: the duration was served / controlled
    STOPPED = 1  # stopped for cause: no or stale feedback, drive fault, limit, version, bus, recording, timeout
    USAGE = 2  # bad input: the message names the option, the value and what is allowed
    SIGINT = 130  # 128 + SIGINT: disable sent, recordings complete
    SIGTERM = 143  # 128 + SIGTERM: likewise

    @classmethod
    def for_signal(cls, signum: int) -> ExitCode:
        return cls.SIGTERM if signum == signal.SIGTERM else cls.SIGINT

    @classmethod
    def table(cls) -> str:
        """The table in words, for ``--help`` epilogues."""
        return (
            "exit codes: 0 done, 1 stopped for cause (the message says which), 2 bad input, "
            "130 SIGINT, 143 SIGTERM"
        )


class UsageError(ValueError):
    """Bad command-line input: the message names the option, the value and what is allowed (exit code 2)."""


class StopSignals:
    """SIGINT/SIGTERM set ``stop`` and remember the first signal; the previous handlers come back on exit.

    The loop that polls ``stop`` ends cleanly (disable sent, recordings closed); :attr:`exit_code` says why it
    ended. Outside the main thread (tests, in-process use) no handler can be installed and this does nothing.
    """

    def __init__(self, stop: threading.Event | None = None) -> None:
        self.stop = stop if stop is not None else threading.Event()
        self.received: int | None = None
        self._old: dict[int, object] = {}

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        if self.received is None:
            self.received = signum
        self.stop.set()

    @property
    def exit_code(self) -> ExitCode:
        return ExitCode.for_signal(self.received if self.received is not None else signal.SIGINT)

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)  # type: ignore[arg-type]
        self._old.clear()


def software_versions() -> dict[str, str]:
    """The versions a recording's metadata names: this project, the wire protocol, Python and the libraries."""
    return dict(_versions())


@functools.lru_cache(maxsize=1)
def _versions() -> tuple[tuple[str, str], ...]:  # once per process: ~3 ms of metadata reads, every run's metadata
    import importlib.metadata
    import platform

    import firmware_proto

    def version(dist: str) -> str:
        try:
            return importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            return "not installed"

    return (
        ("can-hil-rig", version("can-hil-rig")),
        ("protocol", str(firmware_proto.PROTOCOL_VERSION)),
        ("python", platform.python_version()),
        ("python-can", version("python-can")),
        ("pyarrow", version("pyarrow")),
    )
