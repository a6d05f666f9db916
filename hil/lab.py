"""The lab around the controller: one owner for "the controller loop against a ``plant-emulator`` child".

``hil demo``, ``hil experiment`` and ``hil bench`` use it. The emulator runs as a separate process, as a real drive
node would, so every run goes through the real CAN path (python-can bus, frames, E2E), never a shortcut.

- :class:`BusSpec`: where both processes meet (python-can options), as a bus for this process and as argv for
  the child.
- :class:`EmulatorSpec`: the emulator's options, typed; :meth:`EmulatorSpec.argv` is the one place that spells
  ``plant-emulator``'s command line.
- :class:`EmulatorProcess`: the owned child (started on enter, ended with SIGTERM on exit); ``preload=True``
  forks it from a server process that has the emulator imported already: an interpreter start and ~0.8 s of imports
  less per child (0.2 s against 2.7 s to start one on the loaded VM this was measured on; the first child of a
  process also starts the server), what the 18 runs of ``hil experiment paper`` spent much of their start-up on.
- :func:`run_against_emulator`: one run; returns a :class:`LabOutcome` whose typed stop reason
  (:attr:`hil.loop.RunResult.timing_fault`) is what a caller's retry decision reads. ``cpus`` pins the run (the
  controller's thread and the child) to those CPUs.
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing
import multiprocessing.context
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import can

from hil.cia402 import Cia402Settings
from hil.drive_link import DriveLink
from hil.law import Law
from hil.loop import ControlLoop, LoopConfig, RunResult, SampleCallback
from hil.recording import Recorder
from hil.rig.buses import DEFAULT_CHANNEL, DEFAULT_INTERFACE, BusOpenError, receive_only, tune_bus
from hil.rig.process import ExitCode, Mode
from hil.rig.realtime import pinned

log = logging.getLogger(__name__)


class LabError(RuntimeError):
    """A child process of the lab could not be started or ended badly, or a bus option cannot be passed on."""


@dataclass(frozen=True)
class BusSpec:
    """A python-can bus both processes open: interface, channel, bit rates and keyword arguments."""

    interface: str = DEFAULT_INTERFACE
    channel: str = DEFAULT_CHANNEL
    bitrate: int | None = None
    fd: bool = False
    data_bitrate: int | None = None
    kwargs: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def from_namespace(cls, ns: argparse.Namespace) -> BusSpec:
        """The bus of ``can.cli.add_bus_arguments`` options (the embedded default when no -i/-c is given).

        ``--timing`` (bit-timing objects) cannot be passed on to a child: :class:`LabError`.
        """
        if getattr(ns, "timing", None) is not None:
            raise LabError("--timing: bit-timing options cannot be passed on to the emulator; use -b/--data-bitrate")
        interface = getattr(ns, "interface", None)
        channel = getattr(ns, "channel", None)
        if interface is None and channel is None:
            interface, channel = DEFAULT_INTERFACE, DEFAULT_CHANNEL
        return cls(
            interface=str(interface),
            channel=str(channel),
            bitrate=getattr(ns, "bitrate", None),
            fd=bool(getattr(ns, "fd", False)),
            data_bitrate=getattr(ns, "data_bitrate", None),
            kwargs=dict(getattr(ns, "bus_kwargs", None) or {}),
        )

    @classmethod
    def private_udp(cls, port: int) -> BusSpec:
        """udp_multicast on the default group and a port of its own: a bus no other run hears."""
        return cls(kwargs={"port": port})

    def argv(self) -> list[str]:
        """The same bus as command-line words for a child process (python-can's option spelling)."""
        words = ["-i", self.interface, "-c", self.channel]
        if self.bitrate is not None:
            words += ["-b", str(self.bitrate)]
        if self.fd:
            words.append("--fd")
        if self.data_bitrate is not None:
            words += ["--data-bitrate", str(self.data_bitrate)]
        if self.kwargs:
            words += ["--bus-kwargs", *(f"{k}={v}" for k, v in self.kwargs.items())]
        return words

    def open(self) -> can.BusABC:
        """This process's end of the bus, tuned like the CLIs' (:func:`hil.rig.buses.tune_bus`)."""
        options: dict[str, Any] = {"interface": self.interface, "channel": self.channel, **self.kwargs}
        if self.bitrate is not None:
            options["bitrate"] = self.bitrate
        if self.fd:
            options["fd"] = True
        if self.data_bitrate is not None:
            options["data_bitrate"] = self.data_bitrate
        try:
            bus = can.Bus(**options)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise BusOpenError(
                f"cannot open CAN bus interface={self.interface!r} channel={self.channel!r}: {type(exc).__name__}: {exc}"
            ) from exc
        tune_bus(bus)
        return bus

    def describe(self) -> dict[str, Any]:
        return {"interface": self.interface, "channel": self.channel, "bitrate": self.bitrate, "fd": self.fd,
                "kwargs": dict(self.kwargs)}  # fmt: skip


@dataclass(frozen=True)
class EmulatorSpec:
    """``plant-emulator``'s options for one run; None leaves an option at the emulator's (rig file's) default.

    ``protocol``: "v1" (the rig's drive node) or "cia402" (two CANopen drives, ``node_ids`` or 1,2); the CiA 402
    drives take no ``watchdog_ms`` / ``delay_s`` (their watchdog is the RPDO event timer the controller writes).
    """

    mode: Mode = Mode.FREE_RUN
    payload_kg: float = 0.2
    nominal_payload_kg: float | None = None
    friction: str = "default"
    disturbances: tuple[str, ...] = ()
    rate_hz: float | None = None
    duration_s: float | None = None
    watchdog_ms: float | None = None
    lockstep_timeout_s: float | None = None
    delay_s: float | None = None
    config: str | None = None
    record: Path | None = None
    inject: tuple[str, ...] = ()  # --inject specs for the emulator's bus (hil.rig.faultbus)
    inject_seed: int = 0
    drive_core: str = "auto"  # plant-emulator --drive-core: auto, python, c or native (plant_emulator.node.CoreKind)
    extra: tuple[str, ...] = ()  # further options, already spelled (Rerun's, a protocol's)
    protocol: str = "v1"
    node_ids: tuple[int, int] | None = None

    def argv(self) -> list[str]:
        words = ["--mode", str(self.mode), "--payload", f"{self.payload_kg:g}", "--friction", self.friction]
        if self.protocol == "cia402":
            for name, value in (("watchdog_ms", self.watchdog_ms), ("delay_s", self.delay_s)):
                if value is not None:
                    raise LabError(f"{name}: only for protocol v1 (a CiA 402 drive's watchdog is the RPDO event "
                                   "timer the controller writes; its delay is the synchronous RPDO's period)")
            if self.drive_core not in ("auto", "python"):
                raise LabError(f"drive_core: {self.drive_core!r} only for protocol v1 (the C core is the v1 drive "
                               "node's)")
            words += ["--protocol", "cia402"]
            if self.node_ids is not None:
                words += ["--node-ids", f"{self.node_ids[0]},{self.node_ids[1]}"]
        elif self.protocol != "v1":
            raise LabError(f"protocol: {self.protocol!r}; allowed: v1, cia402")
        elif self.node_ids is not None:
            raise LabError("node_ids: only for protocol cia402 (v1's node id comes from the rig file)")
        else:
            words += ["--drive-core", self.drive_core]
        for flag, value in (
            ("--nominal-payload", self.nominal_payload_kg),
            ("--rate", self.rate_hz),
            ("--duration", self.duration_s),
            ("--watchdog-ms", self.watchdog_ms),
            ("--lockstep-timeout", self.lockstep_timeout_s),
            ("--delay", self.delay_s),
        ):
            if value is not None:
                words += [flag, f"{value:g}"]
        for spec in self.disturbances:
            words += ["--disturbance", spec]
        if self.config is not None:
            words += ["--config", self.config]
        if self.record is not None:
            words += ["--record", str(self.record)]
        if self.inject:
            for spec in self.inject:
                words += ["--inject", spec]
            words += ["--inject-seed", str(self.inject_seed)]
        return [*words, *self.extra]


_PRELOAD = ("plant_emulator.cli", "can.interfaces.udp_multicast", "hil.rig.udpframing", "hil.lab", "hil.cli.main")
"""What the fork server imports once, so that a preloaded child starts with it imported: the emulator, its bus,
and what every child imports before it runs a line of it (this module, which holds its target, and the ``hil``
script's module, which multiprocessing runs again as the child's ``__mp_main__``): ~60 ms a child otherwise,
several times that where no bytecode is cached (``PYTHONDONTWRITEBYTECODE``)."""


def _forkserver() -> multiprocessing.context.BaseContext:
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(list(_PRELOAD))  # takes effect when the server starts (first child of this process)
    return ctx


def _preloaded_main(args: Sequence[str], log_path: str, env: Mapping[str, str] | None) -> None:
    """A preloaded child: ``plant_emulator``'s ``main(args)`` with stdout and stderr to the log, as the exec'd
    child has them; its return value is the exit status."""
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    if env is not None:
        os.environ.clear()
        os.environ.update(env)
    sys.argv = ["plant-emulator", *args]
    sys.stdout.reconfigure(line_buffering=True)  # type: ignore[union-attr]  # as PYTHONUNBUFFERED for the exec'd one
    from plant_emulator.cli import main

    code = main(list(args))
    sys.stdout.flush()
    sys.stderr.flush()
    sys.exit(code)


class EmulatorProcess:
    """``python -m plant_emulator ARGS`` as an owned child: started on enter, ended (SIGTERM) on exit.

    Its log goes to ``log_path``; :meth:`finish` waits for a child that ends by itself (lockstep with a
    duration), :meth:`terminate` ends a free-running one the way a user's Ctrl-C would, recording complete.
    ``preload``: fork the child from this process's fork server (module docstring) instead of starting an
    interpreter; it runs the same ``main`` with the same arguments, signals and exit statuses.
    """

    def __init__(
        self, args: Sequence[str], log_path: Path, *, env: dict[str, str] | None = None, preload: bool = False
    ) -> None:
        self.args = list(args)
        self.argv = [sys.executable, "-m", "plant_emulator", *args]
        self.log_path = log_path
        self.preload = preload
        self._env = env
        self._proc: subprocess.Popen[bytes] | _PreloadedChild | None = None
        self._log_file: IO[bytes] | None = None
        self.returncode: int | None = None

    def __enter__(self) -> EmulatorProcess:
        self.start()
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.terminate()

    def start(self) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        if self.preload:
            self.log_path.write_bytes(b"")
            try:
                self._proc = _PreloadedChild(self.args, self.log_path, self._env)
            except OSError as exc:
                raise LabError(f"cannot start the emulator from the fork server ({' '.join(self.args)}): {exc}") from exc
            log.debug("emulator forked, pid %d: %s", self._proc.pid, " ".join(self.args))
            return
        self._log_file = open(self.log_path, "wb")  # noqa: SIM115 - closed in _reap()
        env = dict(os.environ if self._env is None else self._env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        try:
            self._proc = subprocess.Popen(
                self.argv, stdin=subprocess.DEVNULL, stdout=self._log_file, stderr=subprocess.STDOUT, env=env
            )
        except OSError as exc:
            self._log_file.close()
            raise LabError(f"cannot start the emulator ({' '.join(self.argv)}): {exc}") from exc
        log.debug("emulator started, pid %d: %s", self._proc.pid, " ".join(self.argv))

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def finish(self, timeout_s: float) -> int:
        """Wait for the child to end by itself; terminate it after ``timeout_s``. Returns its exit status."""
        if self._proc is None:
            return self.returncode if self.returncode is not None else 0
        try:
            self._proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            log.warning("emulator did not end within %.1f s; terminating it", timeout_s)
            return self.terminate()
        return self._reap()

    def terminate(self, grace_s: float = 10.0) -> int:
        """SIGTERM (the emulator closes its recording and exits), SIGKILL after ``grace_s``. Idempotent."""
        if self._proc is None:
            return self.returncode if self.returncode is not None else 0
        if self._proc.poll() is None:
            self._proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + grace_s
            while self._proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.01)
            if self._proc.poll() is None:
                log.error("emulator ignored SIGTERM for %.0f s; killing it", grace_s)
                self._proc.kill()
                self._proc.wait()
        return self._reap()

    def _reap(self) -> int:
        if self._proc is None:
            return self.returncode if self.returncode is not None else 0
        self.returncode = self._proc.wait()
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None
        self._proc = None
        return self.returncode

    def log_tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])


class _PreloadedChild:
    """A fork-server child with the part of :class:`subprocess.Popen`'s interface the lab uses."""

    def __init__(self, args: Sequence[str], log_path: Path, env: Mapping[str, str] | None) -> None:
        self._p: Any = _forkserver().Process(  # type: ignore[attr-defined]
            target=_preloaded_main, args=(list(args), str(log_path), env), name="plant-emulator", daemon=False
        )
        self._p.start()
        self.pid: int = self._p.pid

    def poll(self) -> int | None:
        return None if self._p.is_alive() else self._p.exitcode

    def wait(self, timeout: float | None = None) -> int:
        self._p.join(timeout)
        if self._p.exitcode is None:
            raise subprocess.TimeoutExpired("plant-emulator", timeout or 0.0)
        code = int(self._p.exitcode)
        self._p.close()
        self._p = _Ended(code)
        return code

    def send_signal(self, sig: int) -> None:
        if self._p.is_alive():
            os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class _Ended:
    """What is left of a joined and closed :class:`multiprocessing.Process`: its exit code."""

    def __init__(self, code: int) -> None:
        self.exitcode = code

    def is_alive(self) -> bool:
        return False

    def join(self, timeout: float | None = None) -> None:
        return None

    def close(self) -> None:
        return None


@dataclass(frozen=True)
class LabOutcome:
    """One run against an emulator child: the controller's result and how the child ended."""

    result: RunResult
    emulator_exit: int  # its exit status (143 for a free-run child this lab ended with SIGTERM, as planned)
    emulator_ok: bool  # it ended as planned: 0 by itself (lockstep), or by our SIGTERM (free-run)
    emulator_log: str  # the tail of its log when something went wrong, else ""

    @property
    def ok(self) -> bool:
        return self.result.ok and self.emulator_ok

    @property
    def timing_fault(self) -> bool:
        """The run stopped only because the machine was not real-time enough (worth a retry with a fresh child)."""
        return self.result.timing_fault


def run_against_emulator(
    bus: BusSpec,
    emulator: EmulatorSpec,
    config: LoopConfig,
    law: Law,
    *,
    log_path: Path,
    record: Path | None = None,
    callbacks: Sequence[SampleCallback] = (),
    stop: threading.Event | None = None,
    finish_timeout_s: float = 30.0,
    enter: Sequence[Any] = (),
    link: DriveLink | None = None,
    cpus: set[int] | None = None,
    emulator_cpus: set[int] | None = None,
    preload: bool = False,
    drive: Cia402Settings | None = None,
) -> LabOutcome:
    """Open the bus, start the emulator child on it, run the controller loop, and end the child.

    ``drive``: the controller's CiA 402 settings (the emulator must be ``protocol="cia402"`` with the same node
    ids); None: wire contract v1.

    A lockstep child with a duration ends by itself once the disable answering its last sample was applied
    (:meth:`EmulatorProcess.finish`); a free-run one is ended with SIGTERM, as a user's Ctrl-C would.
    ``enter``: context managers entered first and left last (the controller's Rerun logger, which must be up
    before the bus opens so that no feedback queues up unanswered). ``link``: the controller's drive link (default:
    ``drive``'s link, else wire contract v1 for the calibration's node, :class:`hil.loop.ControlLoop`'s; ``drive``
    still names the protocol the emulator must speak when ``link`` wraps a CiA 402 link). ``cpus``: run the controller's thread and
    the child on these CPUs (:func:`hil.rig.realtime.pinned`; a child inherits the affinity of its parent; with
    ``preload`` it is pinned after the fork); ``emulator_cpus``: the child's own, when it differs (free-run: both
    sides on a core of their own). ``preload``: :class:`EmulatorProcess` ``preload``.
    """
    if (drive is not None) != (emulator.protocol == "cia402") or (
        drive is not None and drive.node_ids != (emulator.node_ids or (1, 2))
    ):
        raise LabError(f"the controller's drive link ({'cia402 ' + str(drive.node_ids) if drive else 'v1'}) does not "
                       f"match the emulator's protocol ({emulator.protocol} {emulator.node_ids or ''})")
    with ExitStack() as stack:
        for cm in enter:
            stack.enter_context(cm)
        if cpus is not None:  # after ``enter``: the Rerun logger processes it starts stay off the pinned core
            stack.enter_context(pinned(cpus))
        can_bus = bus.open()
        stack.callback(can_bus.shutdown)
        if link is None and drive is not None:
            link = drive.link(config, stop=stop)
        loop = ControlLoop(can_bus, config, law, link=link, recorder=Recorder(record) if record is not None else None,
                           callbacks=callbacks, stop=stop)  # fmt: skip
        receive_only(can_bus, loop.link.receive_ids)
        child = stack.enter_context(EmulatorProcess(emulator.argv() + bus.argv(), log_path, preload=preload))
        if (preload or emulator_cpus is not None) and child.pid is not None and hasattr(os, "sched_setaffinity"):
            # a fork server's children inherit the server's affinity, not ours: give the child this thread's
            want = emulator_cpus if emulator_cpus is not None else os.sched_getaffinity(0)
            try:
                os.sched_setaffinity(child.pid, want)
            except OSError as exc:
                log.warning("could not pin the emulator child to CPUs %s: %s", sorted(want), exc)
        result = loop.run()
        if emulator.mode is Mode.LOCKSTEP:
            code = child.finish(finish_timeout_s)
            planned = code == ExitCode.OK
        else:
            code = child.terminate()
            planned = code in (ExitCode.OK, ExitCode.SIGTERM)
        tail = child.log_tail() if not (planned and result.ok) else ""
    return LabOutcome(result, code, planned, tail)
