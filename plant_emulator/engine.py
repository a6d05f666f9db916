"""The native drive node: the C drive core with the plant and the sensors compiled beside it (``--drive-core native``).

``--drive-core c`` runs the board's C core (:mod:`plant_emulator.ccore`) but keeps the physics and the sensors in
Python, behind ctypes callbacks: a served sample crosses into Python and back half a dozen times, so it is no
faster than the Python core. Here the core's HAL is C as well (``plant_emulator/c/engine.c``): the plant of
:mod:`plant_emulator.physics` and the encoders and tachometers of :mod:`plant_emulator.sensors`, ported operation for
operation. A served sample calls back into Python only for what the node owns: its clock, the frames it sends, a
truth row, a session token. Frames and truth rows are the Python node's, byte for byte
(tests/test_native_engine.py), so a run's recordings do not say which ran, only its metadata does.

The Python :class:`plant_emulator.physics.Plant` and :class:`plant_emulator.sensors.Sensors` stay the owners of every
constant (the engine is configured from them) and of the truth row's formulas (the plant's state is copied into the
Python plant before a row is written). The extension is built at first use with the system C compiler against this
Python's headers, cached like the C core (:func:`plant_emulator.ccore.build`), and needs no compiler once built.
"""

from __future__ import annotations

import functools
import importlib.machinery
import importlib.util
import logging
import sys
import sysconfig
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

from .ccore import C_DIR as CORE_DIR
from .ccore import SOURCES as CORE_SOURCES
from .ccore import CCoreUnavailable, SnapshotViews, build
from .drive import CoreConfig

if TYPE_CHECKING:
    from .node import DriveNode
    from .physics import Plant

log = logging.getLogger(__name__)

OPTION = "--drive-core native"
MODULE = "_hil_engine"
ENGINE_SOURCE = Path(__file__).resolve().parent / "c" / "engine.c"
SOURCES = (*(CORE_DIR / s for s in CORE_SOURCES), ENGINE_SOURCE)
# -ffp-contract=off: no fused multiply-adds (clang contracts by default, and aarch64 has them): the doubles must be
# Python's, operation for operation. No -Werror here: Python's headers are not ours, and a new compiler's new warning
# in them must not cost a user the native node (tests/test_native_engine.py builds our source with -Werror).
FLAGS = ("-std=c11", "-O2", "-fPIC", "-shared", "-Wall", "-Wextra", "-ffp-contract=off",
         "-fno-strict-aliasing", f"-I{sysconfig.get_paths()['include']}",
         *(("-undefined", "dynamic_lookup") if sys.platform == "darwin" else ()))  # fmt: skip


def build_engine(directory: Path | None = None) -> Path:
    """The path of the built extension, compiling it first if this exact build is not cached yet."""
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    return build("engine", SOURCES, FLAGS, suffix, OPTION, directory)


@functools.cache
def load_engine() -> ModuleType:
    """The extension module, built if needed and loaded once per process."""
    path = build_engine()
    loader = importlib.machinery.ExtensionFileLoader(MODULE, str(path))
    spec = importlib.util.spec_from_file_location(MODULE, path, loader=loader)
    if spec is None:
        raise CCoreUnavailable(f"{OPTION}: cannot load {path}")
    try:
        module = importlib.util.module_from_spec(spec)
        loader.exec_module(module)
    except ImportError as exc:
        raise CCoreUnavailable(f"{OPTION}: cannot load {path}: {exc}") from exc
    return module


def _disturbance_terms(plant: Plant) -> tuple[Any, Any, list[float]]:
    """(sines per joint as (amp, omega), held ones per joint as (is_step, value, at_s), the step times)."""
    sines = tuple(tuple((d.value_nm, d.omega_rad_s) for d in joint) for joint in (plant._sine1, plant._sine2))
    held = tuple(tuple((d.kind == "step", d.value_nm, d.at_s) for d in joint) for joint in (plant._held1, plant._held2))
    return sines, held, list(plant._breaks)


class EngineCore(SnapshotViews):
    """:class:`plant_emulator.drive.DriveCore`'s interface on the native node; it also owns the plant's motion.

    ``node`` is the :class:`plant_emulator.node.DriveNode` around it: its Python plant and sensors give the
    constants, its ``now``, ``send``, ``random16`` and ``_record`` are the edges the engine calls.
    """

    def __init__(self, config: CoreConfig, node: DriveNode) -> None:
        self.config = config
        engine_type = load_engine().Engine
        plant, sensors = node.plant, node.sensors
        cfg = plant.config
        f1, f2 = cfg.friction
        sines, held, breaks = _disturbance_terms(plant)
        accel_kind = 2 if (sines[0] or sines[1]) else (1 if (f1.coulomb_nm or f2.coulomb_nm) else 0)
        (k1, k2), (r1, r2), (o1, o2) = sensors.counts_per_rad, sensors.q_ref, sensors._off
        j1, j2 = node.cal.joints
        self._engine = engine_type(
            node,
            (config.node_id, int(config.mode), config.period_ticks, config.watchdog_ticks, config.status_ticks,
             config.slip_periods, config.delay_ticks, config.repeat_ticks, config.timeout_ticks, config.last_sample),
            plant.arm.coefficients,
            (f1.viscous_nms_per_rad, f2.viscous_nms_per_rad, f1.coulomb_nm, f2.coulomb_nm, f1.v_eps_rad_s,
             f2.v_eps_rad_s),
            sines, held, breaks,
            (accel_kind, plant._max_step, plant._tol2, plant._lag),
            (plant.q1, plant.q2, plant.qd1, plant.qd2),
            (float(sensors.tach_hz), k1, k2, r1, r2, o1, o2),
            (node.period_s, float(node.tick_hz), j1.nm_per_code, j2.nm_per_code),
        )  # fmt: skip
        e = self._engine
        self.poll = e.poll
        self.on_command = e.on_command
        self.wake_in = e.wake_in
        self.status_data = e.status_data
        self.snapshot = e.snapshot  # type: ignore[method-assign]
        self.take_pending = e.take_pending

    def sync_plant(self, plant: Plant) -> None:
        """Copy the engine's plant state into ``plant`` (what a truth row and the run's result read)."""
        (plant.t_s, plant.q1, plant.q2, plant.qd1, plant.qd2, plant.tau_cmd1, plant.tau_cmd2, plant.tau1,
         plant.tau2, plant.substeps) = self._engine.plant_state()  # fmt: skip

    def observe_substep(self, *substep: float) -> None:
        """One substep (:data:`plant_emulator.physics.SubstepObserver`'s arguments) into the sensors alone, as
        :meth:`plant_emulator.sensors.Sensors.on_substep` takes it: for the differential tests."""
        self._engine.observe(*substep)

    def sensor_state(self) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """Per joint (count, n_edges, last_tick, prev_tick, last_dir, prev_dir, edges), every tick located."""
        return self._engine.sensor_state()  # type: ignore[no-any-return]
