"""Small helpers the tests share: a built-in law by name, through the public API exactly as ``hil run`` makes it;
an emulator and a controller as two real processes, owned to their end."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_proto.calibration import RigCalibration, load_calibration
from hil.controllers import load_law
from hil.law import Law, RigContext

CAL = load_calibration()


def builtin_law(name: str = "isdob", cal: RigCalibration = CAL, config: Mapping[str, Any] | None = None,
                *, actuation_delay_periods: int = 0) -> Law:
    """``--controller NAME`` with ``--law-config`` ``config`` for the rig ``cal``."""
    ctx = RigContext.for_rig(cal, config, name=name, actuation_delay_periods=actuation_delay_periods)
    return load_law(name, ctx).law


@dataclass(frozen=True)
class PairRun:
    """What :func:`run_pair` saw: the controller's completed process, the emulator's exit status and output."""

    controller: subprocess.CompletedProcess[str]
    emulator_code: int
    emulator_out: str  # its stdout and stderr, interleaved

    def assert_ok(self) -> None:
        """Both processes exited 0; a failure shows what each printed."""
        ctl = self.controller
        assert ctl.returncode == 0, f"{ctl.stdout}{ctl.stderr}\nemulator:\n{self.emulator_out}"
        assert self.emulator_code == 0, self.emulator_out


def run_pair(emulator: Sequence[str], controller: Sequence[str], *, cwd: Path, env: Mapping[str, str],
             emulator_env: Mapping[str, str] | None = None, timeout_s: float = 120.0) -> PairRun:
    """``python -m plant_emulator EMULATOR`` started first, then ``python -m hil run CONTROLLER`` run to its end
    (``timeout_s``); the emulator then gets 60 s to end by itself and is killed if it outlives that or anything fails
    meanwhile, so no test leaves a process behind."""
    proc = subprocess.Popen([sys.executable, "-m", "plant_emulator", *emulator], cwd=cwd,
                            env=dict(emulator_env if emulator_env is not None else env), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)  # fmt: skip
    try:
        ctl = subprocess.run([sys.executable, "-m", "hil", "run", *controller], cwd=cwd, env=dict(env),
                             capture_output=True, text=True, timeout=timeout_s)  # fmt: skip
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return PairRun(ctl, proc.returncode, out)
