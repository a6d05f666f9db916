"""The native drive node (``--drive-core native``: C core, plant and sensors) against the Python node, byte for byte.

Each case drives both nodes with the same seeded command stream on a fake clock and bus and compares everything a
user or a controller could see: every frame sent (id, data, instant), every truth row, the telemetry, the run's
result, the substep count and the sensors' latched state. The plants are chosen to reach every branch of the
integrator and the sensor model: rigid, Coulomb friction, const / step / sine disturbances (a step between two
samples), a current-loop lag, the fixed split (no step-size control) with an odd substep, a fast spin (tens of
edges per substep), saturated torque reversals; lockstep with and without an actuation delay, and free-run with
pauses of the node and late commands.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import pytest
from conftest import native_engine_or_skip
from emulator_fakes import ENABLE, RESET, Controller, FakeClock, ScriptedBus, on_each_sample
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_proto.calibration import load_calibration
from hil.rig.process import Mode
from plant_emulator.node import CoreKind, DriveNode, NodeConfig, TelemetrySample
from plant_emulator.physics import NO_FRICTION, Disturbance, JointFriction, PlantConfig

CAL = load_calibration()
T = CAL.period_s
IDS = CAL.ids
SEED = 1414

PLANTS: dict[str, PlantConfig] = {
    "coulomb": PlantConfig(),
    "rigid": PlantConfig(friction=NO_FRICTION, payload_kg=0.3),
    "disturbances": PlantConfig(disturbances=(
        Disturbance(1, "const", 0.05), Disturbance(2, "step", -0.08, at_s=0.01234),
        Disturbance(1, "sine", 0.1, freq_hz=7.0), Disturbance(2, "sine", 0.03, freq_hz=31.0),
        Disturbance(1, "step", 0.2, at_s=0.09))),
    "lag": PlantConfig(current_lag_s=0.0005, friction=(JointFriction(1e-3, 0.1, 0.05), JointFriction(0.0, 0.0))),
    "fixed-split": PlantConfig(adaptive_tol_rad=0.0, max_step_s=37e-6),
    "spin": PlantConfig(friction=NO_FRICTION, qd0=(45.0, -70.0), q0=(0.3, -1.2)),
}


class Rows:
    def __init__(self, fail_at: int | None = None) -> None:
        self.rows: list[tuple[float, ...]] = []
        self.fail_at = fail_at

    def add(self, row: tuple[float, ...]) -> None:
        if self.fail_at is not None and len(self.rows) == self.fail_at:
            raise RuntimeError("disk full")
        self.rows.append(row)


def _codes(rng: random.Random) -> Callable[[], tuple[int, int]]:
    """Piecewise-constant random DAC codes, saturated now and then (hard reversals)."""
    held = [0, 0, 0]

    def next_codes() -> tuple[int, int]:
        if held[2] <= 0:
            pick = rng.random()
            if pick < 0.2:
                held[0], held[1] = rng.choice((-2048, 2047)), rng.choice((-2048, 2047))
            else:
                held[0], held[1] = rng.randint(-1500, 1500), rng.randint(-600, 600)
            held[2] = rng.randint(1, 12)
        held[2] -= 1
        return held[0], held[1]

    return next_codes


Answer = Callable[[int, int, FakeClock], "tuple[int, int, int] | None"]
"""The scripted controller's decision at the n-th FEEDBACK_J2 seen at ``now``: (arrival ns, dac1, dac2), or None
to leave that sample unanswered; it may move the clock (a pause of the whole machine)."""


def _scripted(config: NodeConfig, answer: Answer, rows: Rows | None = None) -> dict[str, Any]:
    """A node on a fake clock and bus, every sample answered as ``answer`` says (a fault reset at sequence 0)."""
    clock = FakeClock()
    ctl = Controller()
    bus = ScriptedBus(clock)

    def handle(n: int, msg: can.Message, now: int) -> None:
        plan = answer(n, now, clock)
        if plan is not None:
            at, c1, c2 = plan
            seq = msg.data[7]
            bus.schedule(at, ctl.msg(c1, c2, seq, ENABLE | (RESET if seq == 0 else 0)))

    on_each_sample(bus, ctl, handle)
    return _run(bus, clock, config, rows)


def _lockstep(core: str, plant: PlantConfig, delay_s: float, samples: int, seed: int,
              rows: Rows | None = None) -> dict[str, Any]:  # fmt: skip
    rng = random.Random(seed)
    codes = _codes(rng)

    def answer(n: int, now: int, clock: FakeClock) -> tuple[int, int, int]:
        c1, c2 = (0, 0) if n > samples else codes()  # samples 0..samples: the last one is answered with a disable
        return now + rng.randint(5_000, 400_000), c1, c2

    return _scripted(NodeConfig(mode=Mode.LOCKSTEP, delay_s=delay_s, duration_s=samples * T, plant=plant,
                                drive_core=CoreKind(core), session_seed=seed), answer, rows)  # fmt: skip


def _free_run(core: str, plant: PlantConfig, duration_s: float, seed: int) -> dict[str, Any]:
    rng = random.Random(seed)
    codes = _codes(rng)

    def answer(n: int, now: int, clock: FakeClock) -> tuple[int, int, int] | None:
        if n % 97 == 0:
            clock.advance_ns(rng.randint(20_000_000, 75_000_000))  # the whole machine stops (the VM's pauses)
            now = clock.now_ns
        if n % 41 == 0:
            return None  # a sample left unanswered
        c1, c2 = codes()
        late = rng.random() < 0.1
        return now + (rng.randint(600_000, 3_000_000) if late else rng.randint(50_000, 400_000)), c1, c2

    return _scripted(NodeConfig(duration_s=duration_s, plant=plant, drive_core=CoreKind(core), session_seed=seed),
                     answer)


def _run(bus: ScriptedBus, clock: FakeClock, config: NodeConfig, rows: Rows | None) -> dict[str, Any]:
    rows = rows if rows is not None else Rows()
    telemetry: list[TelemetrySample] = []
    node = DriveNode(bus, config, recorder=rows, on_sample=telemetry.append, clock_ns=clock)
    try:
        result = node.run()
    finally:
        bus.shutdown()
    engine = node._engine
    joints = engine.sensor_state() if engine is not None else tuple(
        (j.count, j.n_edges, j.last_tick, j.prev_tick, j.last_dir, j.prev_dir, j.edges) for j in node.sensors.joints)
    return {
        "frames": [(at, m.arbitration_id, bytes(m.data)) for at, m in bus.sent],
        "rows": rows.rows,
        "telemetry": telemetry,
        "result": result,
        "substeps": node.plant.substeps,
        "core": (node.drive.snapshot(), node.drive.status_data()),  # the core's 37 words and its STATUS
        "sensors": joints,
        "state": (node.plant.t_s, node.plant.q1, node.plant.q2, node.plant.qd1, node.plant.qd2, node.plant.tau1,
                  node.plant.tau2),
    }


def _assert_same(native: dict[str, Any], python: dict[str, Any]) -> None:
    assert len(native["frames"]) == len(python["frames"])
    for i, (a, b) in enumerate(zip(native["frames"], python["frames"], strict=True)):
        assert a == b, f"frame {i}: native {a} != python {b}"
    assert len(native["rows"]) == len(python["rows"]) > 0
    for i, (a, b) in enumerate(zip(native["rows"], python["rows"], strict=True)):
        assert a == b, f"truth row {i}: native {a} != python {b}"
    assert native["telemetry"] == python["telemetry"]
    assert native["result"] == python["result"]
    assert native["substeps"] == python["substeps"]
    assert native["core"] == python["core"]
    assert native["sensors"] == python["sensors"]
    assert native["state"] == python["state"]


@pytest.mark.parametrize("name", sorted(PLANTS))
@pytest.mark.parametrize("delay_s", [0.0, 0.00037])
def test_lockstep_frames_and_truth_equal_the_python_nodes(name: str, delay_s: float) -> None:
    native_engine_or_skip()
    seed = SEED + sorted(PLANTS).index(name)
    native = _lockstep("native", PLANTS[name], delay_s, 2000, seed)
    python = _lockstep("python", PLANTS[name], delay_s, 2000, seed)
    _assert_same(native, python)
    edges = native["sensors"][0][6] + native["sensors"][1][6]
    assert edges > 100, f"{name}: the arm hardly moved ({edges} encoder edges): the comparison would prove little"


@pytest.mark.parametrize("name", ["coulomb", "disturbances", "spin"])
def test_free_run_with_pauses_and_late_commands_equals_the_python_node(name: str) -> None:
    native_engine_or_skip()
    native = _free_run("native", PLANTS[name], 0.4, SEED)
    python = _free_run("python", PLANTS[name], 0.4, SEED)
    _assert_same(native, python)
    assert native["result"].overruns > 0 and native["result"].rejected > 0 and native["result"].samples > 250


def test_an_error_in_the_truth_sink_reaches_the_caller_as_with_the_python_node() -> None:
    """A recorder that fails mid-run (its exception raised inside a HAL call of the C core) stops the run with that
    exception, after the same rows, and nothing after it is written."""
    native_engine_or_skip()
    seen = {}
    for core in ("native", "python"):
        rows = Rows(fail_at=20)
        with pytest.raises(RuntimeError, match="disk full"):
            _lockstep(core, PLANTS["coulomb"], 0.0, 60, SEED, rows)
        seen[core] = rows.rows
    assert len(seen["native"]) == 20 and seen["native"] == seen["python"]


def test_a_plant_the_engine_cannot_hold_is_refused_with_the_option_named() -> None:
    from plant_emulator.node import NodeConfigError

    native_engine_or_skip()
    many = tuple(Disturbance(1, "sine", 0.01, freq_hz=float(f)) for f in range(1, 12))
    bus = ScriptedBus(FakeClock())
    try:
        with pytest.raises(NodeConfigError, match="--drive-core native: sine disturbances of joint 1: at most 8, got 11"):
            DriveNode(bus, NodeConfig(plant=PlantConfig(disturbances=many), drive_core=CoreKind.NATIVE))
    finally:
        bus.shutdown()


# --- the sensor model alone: substeps drawn to reach every branch of the edge search ----------------------------
def _sensor_pair() -> tuple[Any, Any]:
    from plant_emulator.sensors import Sensors

    bus = ScriptedBus(FakeClock())
    node = DriveNode(bus, NodeConfig(drive_core=CoreKind.NATIVE))
    bus.shutdown()  # the sensors alone: no frame is sent
    assert node._engine is not None
    return node._engine, Sensors(CAL, node.config.plant.q0)


def _python_state(sensors: Any) -> tuple[tuple[int, ...], ...]:
    return tuple((j.count, j.n_edges, j.last_tick, j.prev_tick, j.last_dir, j.prev_dir, j.edges)
                 for j in sensors.joints)  # fmt: skip


_cell = st.integers(-3, 3)
_frac = st.one_of(st.floats(0.0, 1.0, exclude_max=True), st.sampled_from([0.0, 1e-12, 0.5, 1.0 - 1e-12]))
_slope = st.one_of(st.floats(-6.0, 6.0), st.sampled_from([0.0, 3.0, -3.0, 1e-9]))  # counts per substep
_substep = st.tuples(_cell, _frac, _slope, _cell, _frac, _slope)


@settings(max_examples=400, deadline=None, derandomize=True)
@given(st.lists(st.tuples(_substep, _substep), min_size=1, max_size=12), st.floats(1e-6, 1e-3))
def test_the_sensor_model_latches_what_the_python_one_latches(steps: list[Any], h: float) -> None:
    """Reversals inside a substep next to a cell boundary, slopes outside the monotone box, endpoints on a
    boundary, many edges in one substep: every path of the edge search, compared after each substep."""
    native_engine_or_skip()
    engine, python = _sensor_pair()
    k, r, o = python.counts_per_rad, python.q_ref, python._off
    t = 0.0
    ends = [(0.0, 0.0), (0.0, 0.0)]  # each joint's (count units, slope) where the previous substep ended
    for i, pair in enumerate(steps):
        args: list[float] = []
        for j, (c0, f0, m0, c1, f1, m1) in enumerate(pair):
            p0, s0 = ends[j] if i else (c0 + f0, m0)
            p1 = p0 + (c1 - c0) + (f1 - f0)
            ends[j] = (p1, m1)
            args += [(p0 - o[j]) / k[j] + r[j], s0 / (k[j] * h), (p1 - o[j]) / k[j] + r[j], m1 / (k[j] * h)]
        q1a, w1a, q1b, w1b, q2a, w2a, q2b, w2b = args
        substep = (t, h, q1a, q2a, w1a, w2a, q1b, q2b, w1b, w2b)
        engine.observe_substep(*substep)
        python.on_substep(*substep)
        assert engine.sensor_state() == _python_state(python), f"after substep {i}: {substep}"
        t += h


def test_the_engine_source_builds_without_a_warning(tmp_path: Path) -> None:
    """The extension is built without -Werror on users' machines (Python's headers are not ours); our own source
    must still be clean under it, here."""
    from plant_emulator import engine

    native_engine_or_skip()
    path = engine.build("engine-strict", engine.SOURCES, (*engine.FLAGS, "-Werror"), ".so", "test", tmp_path)
    assert path.exists()


def test_an_engine_made_without_its_configuration_refuses_to_run() -> None:
    from plant_emulator.engine import load_engine

    native_engine_or_skip()
    bare = load_engine().Engine.__new__(load_engine().Engine)
    with pytest.raises(RuntimeError, match="not initialised"):
        bare.poll()
    with pytest.raises(RuntimeError, match="not initialised"):
        bare.on_command(bytes(8))
