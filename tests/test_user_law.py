"""Your own controller, through the CLI as a user runs it: a law in a file outside the package and a CSV reference,
``hil run`` against ``plant-emulator`` in lockstep, two processes over udp_multicast. Every recorded command is
what that law computed from the recorded sample, quantised; and the emulator's true disturbance refers to the
controller's nominal model when both are given ``--nominal-payload``."""

from __future__ import annotations

import importlib.util
import math
import os
import textwrap
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import rig_helpers
from conftest import free_udp_port

from firmware_proto.calibration import load_calibration
from hil.law import Ref, RigContext, Sample
from hil.recording import read_metadata
from hil.references import load_reference

ROOT = Path(__file__).resolve().parents[1]
CAL = load_calibration()

# Written against the README's "Your own controller" section only: the public names of hil.law, nothing else.
MYLAW = textwrap.dedent(
    '''
    """A PD law with a feed-forward of the last applied torque, as a user would write it."""
    from hil.law import Ref, RigContext, Sample, Signal


    class MyLaw:
        signals = (Signal("effort", "N*m", "|u1| + |u2|"), "k")

        def __init__(self, ctx: RigContext) -> None:
            self.kp = float(ctx.config.get("kp", 3.0))
            self.kd = float(ctx.config.get("kd", 0.1))
            self.model = ctx.model
            self.k = 0

        def start(self, sample: Sample) -> None:
            self.k = 0

        def step(self, sample: Sample, ref: Ref):
            g1, g2 = self.model.gravity(sample.q1, sample.q2)
            u1 = g1 + self.kp * (ref.q1 - sample.q1) + self.kd * (ref.qd1 - sample.qd1) + 0.01 * sample.applied1
            u2 = g2 + 0.3 * self.kp * (ref.q2 - sample.q2) + 0.3 * self.kd * (ref.qd2 - sample.qd2)
            self.k += 1
            return u1, u2, abs(u1) + abs(u2), float(self.k)


    def make(ctx: RigContext) -> MyLaw:
        return MyLaw(ctx)
    '''
)


def _csv(path: Path) -> Path:
    rows = ["t,q1,q2"]
    for k in range(201):
        t = k * 0.01
        s = 0.5 * (1.0 - math.cos(math.pi * min(t, 1.5) / 1.5))
        rows.append(f"{t:.2f},{-math.pi / 2 + 0.6 * s:.9f},{0.4 * s:.9f}")
    path.write_text("\n".join(rows) + "\n", encoding="utf-8")
    return path


def run_pair(tmp: Path, emulator: list[str], controller: list[str], duration: str = "3") -> tuple[Path, Path, str]:
    """``plant-emulator`` and ``hil run`` in lockstep on a private udp_multicast port; their recordings."""
    bus = ["-i", "udp_multicast", "-c", "239.74.163.2", "--bus-kwargs", f"port={free_udp_port()}"]
    truth, record = tmp / "truth.parquet", tmp / "run.parquet"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    pair = rig_helpers.run_pair(
        [*bus, "--mode", "lockstep", "--duration", duration, "--record", str(truth), *emulator],
        [*bus, "--mode", "lockstep", "--duration", duration, "--record", str(record), *controller],
        cwd=tmp, env=env, timeout_s=180,
    )  # fmt: skip
    pair.assert_ok()
    assert "Traceback" not in pair.controller.stderr + pair.emulator_out
    return record, truth, pair.controller.stdout


def _import(path: Path):  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("mylaw_replay", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_law_from_a_file_with_a_csv_reference_runs_and_every_u_is_that_law_quantised(tmp_path: Path) -> None:
    lawdir = tmp_path / "somewhere" / "else"
    lawdir.mkdir(parents=True)
    law_file = lawdir / "mylaw.py"
    law_file.write_text(MYLAW, encoding="utf-8")
    (lawdir / "gains.toml").write_text("kp = 4.0\nkd = 0.12\n", encoding="utf-8")
    ref_file = _csv(lawdir / "raise.csv")
    record, _, out = run_pair(
        tmp_path, ["--payload", "0.2"],
        ["--controller", f"{law_file}:make", "--law-config", str(lawdir / "gains.toml"), "--reference", str(ref_file)],
    )  # fmt: skip
    assert "answered 3000 of 3000 samples reached" in out
    table = pq.read_table(record).to_pydict()
    assert len(table["t"]) == 3000
    assert list(table)[-2:] == ["effort", "k"]  # the law's signals are columns

    # replay: the same law, the same samples, the same reference -> the same commands, quantised by the DAC
    ctx = RigContext.for_rig(CAL, {"kp": 4.0, "kd": 0.12}, name="replay")
    law = _import(law_file).make(ctx)
    reference, _ = load_reference(str(ref_file), ctx)
    j1, j2 = CAL.joints
    first = True
    for i in range(len(table["t"])):
        sample = Sample(table["t"][i], table["q1"][i], table["q2"][i], table["qd1"][i], table["qd2"][i],
                        table["applied1"][i], table["applied2"][i])  # fmt: skip
        if first:
            law.start(sample)
            first = False
        ref = reference.sample(sample.t)
        assert isinstance(ref, Ref) and (ref.q1, ref.q2) == (table["q1_ref"][i], table["q2_ref"][i])
        u1, u2, effort, k = law.step(sample, ref)
        assert table["u1"][i] == j1.dac_to_torque(j1.torque_to_dac(u1)), i
        assert table["u2"][i] == j2.dac_to_torque(j2.torque_to_dac(u2)), i
        assert (table["effort"][i], table["k"][i]) == (effort, k)
        if i:  # what the law was told the drive held is the previous command (v1: no actuation delay)
            assert (table["applied1"][i], table["applied2"][i]) == (table["u1"][i - 1], table["u2"][i - 1])
    # it tracked: the end of the raise within a few counts on joint 1 (joint 2's PD is soft)
    assert abs(table["q1"][-1] - table["q1_ref"][-1]) < 0.05

    meta = read_metadata(record)
    assert meta["law"]["spec"] == f"{law_file}:make" and meta["law"]["config"] == {"kp": 4.0, "kd": 0.12}
    assert meta["law"]["origin"].startswith("file ") and meta["reference"]["origin"].startswith("file ")
    assert meta["reference"]["origin"].endswith("(derived: qd1, qd2, qdd1, qdd2)")
    assert meta["calibration"]["node_id"] == 1 and meta["mode"] == "lockstep" and meta["bus"]["interface"]
    assert meta["versions"]["protocol"] and meta["counts"]["answered"] == 3000


@pytest.mark.parametrize(("emulator_nominal", "close"), [("0.25", True), (None, False)])
def test_the_true_disturbance_refers_to_the_controllers_nominal_payload(tmp_path: Path, emulator_nominal, close) -> None:
    """Both sides with --nominal-payload 0.25: after the transient d_hat follows the emulator's d. With the
    emulator left at the rig file's 0.2 kg its d is against another model: off by the payload's gravity term."""
    emulator = ["--payload", "0.3", "--friction", "none"]
    if emulator_nominal is not None:
        emulator += ["--nominal-payload", emulator_nominal]
    record, truth, _ = run_pair(tmp_path, emulator, ["--nominal-payload", "0.25", "--controller", "isdob"])
    ctl, tru = pq.read_table(record).to_pydict(), pq.read_table(truth).to_pydict()
    t = np.asarray(ctl["t"])
    k = (t >= 1.5)  # the step (24) has settled by then
    # the truth row of sample k is at index k (lockstep serves 0..N)
    err2 = np.asarray(ctl["d2_hat"])[k] - np.asarray(tru["d2"])[: len(t)][k]
    rms = float(np.sqrt(np.mean(err2**2)))
    if close:
        assert rms < 0.005
        assert read_metadata(truth)["nominal_payload_kg"] == 0.25
    else:
        assert rms > 0.01  # 0.05 kg * g * l2 * cos(q1 + q2) at the step's pose: about 0.028 N*m
