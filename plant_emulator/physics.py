"""The true arm: eq. (23) with the real payload, joint friction, external torques, actuators, and an RK4 integrator.

Pure: no bus, no clock. Time is simulated time in seconds, passed in. The rigid body comes from :mod:`hil.rig.arm`
(the same equations the controller uses, with the *true* payload here); what only the truth has lives in this
module: friction, external disturbances, the DAC/current-loop actuator, and the integration itself.

Integrator: classic RK4. :meth:`Plant.advance` ends a substep exactly at every discontinuity it knows of (torque
switch = the caller's ``advance`` boundary, disturbance step times), so RK4 never integrates across a jump, and
splits every smooth segment into equal substeps. The finest split is the fixed one: substeps no longer than
``max_step_s`` (default 100 us, 10 per 1 kHz sample). Where the motion is smooth the segment is split into fewer,
longer substeps (step-size control, issue 14): RK4 with the first stage of the next substep (FSAL) carries an
embedded third-order solution, and the difference of the two, ``h/6 (k4 - k5)``, estimates the third-order
solution's error, which for small steps exceeds RK4's own: a conservative estimate. A coarser split is used only
while every substep's estimate stays under ``adaptive_tol_rad``; otherwise the segment is redone finer, at most
down to the fixed split. A segment at the fixed split performs exactly the floating-point operations of the
fixed-step integrator that came before issue 14 (``adaptive_tol_rad = 0``: that integrator everywhere, bit for
bit). With a current-loop lag the torque is part of the state and the fixed split is always used.

``plant_emulator/c/engine.c`` is this integrator in C for the native drive node (:mod:`plant_emulator.engine`),
operation for operation: keep the two in step (tests/test_native_engine.py holds them equal to the bit).

``tests/test_physics.py`` shows fourth-order convergence (halving the step divides the error by ~16: the tolerance
scales with ``max_step_s ** 4``, so ``max_step_s`` remains the accuracy knob) and energy conservation;
``tests/test_physics_accuracy.py`` the error against an independent reference (scipy's DOP853 at rtol 1e-12) on
open-loop motions: far below a count, no larger than the fixed-step integrator's, the same encoder counts at every
sample.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from hil.rig.arm import HOME_Q_RAD, NOMINAL_PAYLOAD_KG, PAPER_ARM, ArmModel, ArmParams

DEFAULT_MAX_STEP_S = 100e-6
"""The fixed (finest) RK4 substep. At 20 rad/s the arm moves 2 mrad (2.6 counts) per substep; the truncation error
of RK4 there is below 1e-12 rad, far under a count (0.77 mrad), so encoder edge instants come out right to well
under a tach tick."""

ADAPTIVE_TOL_RAD = 1e-11
"""Bound on the estimated local error of one coarse substep (joint angle, rad) at the default ``max_step_s``.

Chosen by measurement (tests/test_physics_accuracy.py, ``hil bench --only physics``). At 1e-11, on seconds of
open-loop motion (free swing, torque steps, the paper's step with 0.3 kg replayed, a spin), the truth's error against
scipy's DOP853 stays at the fixed-step integrator's own (2e-8 rad in a free swing, 3e-6 rad under hard torque steps:
set by the friction reversals, where the split stays fixed, not by the coarse substeps), the encoder counts are
identical at every sample, and a tach reading differs from the fixed-step one by one tick at 0.03-1.1 % of the
samples (an edge instant moved across a 0.1 us tick boundary). The paper's step then takes 1.5-1.8 substeps per
sample instead of 10, a free swing 3.2. At 1e-10 the swing's error grows by a third and tach readings differ by up
to 3 ticks. For another ``max_step_s`` the bound scales with ``(max_step_s / DEFAULT_MAX_STEP_S) ** 4``, as RK4's
error does, so that halving ``max_step_s`` still divides the error by ~16."""

ADAPTIVE_TOL_MAX_RAD = 1e-6  # a thousandth of a count: beyond this the truth could drift by counts
_VELOCITY_WEIGHT_S = 1e-3
"""A velocity error enters the step-size control as the position error it makes over one 1 kHz sample."""
_VELOCITY_WEIGHT2 = _VELOCITY_WEIGHT_S * _VELOCITY_WEIGHT_S
_SAFETY = 0.8
"""The predicted coarse substep is this fraction of the one the latest segment's roughness allows: a margin that
keeps segments from being redone (each redo costs the evaluations done so far)."""

PAYLOAD_MIN_KG = 0.0
PAYLOAD_MAX_KG = 5.0  # beyond this the paper's 1.4 N*m cannot even hold the arm; almost surely a typo


class PlantConfigError(ValueError):
    """An impossible plant setting; the message names the setting, the value and what is allowed."""


# --- friction --------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class JointFriction:
    """Viscous + smoothed Coulomb friction of one joint: tau_f = -(viscous * w + coulomb * tanh(w / v_eps)).

    The tanh smoothing keeps the friction torque a smooth function of velocity, so the lumped disturbance has a
    bounded time derivative, as the paper's stability argument assumes (it would jump by 2*coulomb at every
    reversal with a sign function).
    """

    viscous_nms_per_rad: float
    coulomb_nm: float
    v_eps_rad_s: float = 0.02

    def torque_nm(self, w_rad_s: float) -> float:
        return -(self.viscous_nms_per_rad * w_rad_s + self.coulomb_nm * math.tanh(w_rad_s / self.v_eps_rad_s))


# Defaults. No friction data of the paper's rig is published; these are plausible values for direct-drive
# SGMAH motors without gearing, where friction comes from the motor bearings and seals only: the datasheets give
# rated torques of 1.27 N*m (400 W) and 0.318 N*m (100 W), and bearing/seal drag of such motors is a few percent of
# rated torque (Coulomb ~3 % and ~6 %), with viscous drag of the order of 1e-3 N*m*s/rad. That is also the order
# the paper calls "the main uncertainty" next to the payload: visible against the 0.3 N*m elbow limit, far from
# saturating it. v_eps = 0.02 rad/s is about 26 counts/s: smoothing only where the tach can barely see motion.
DEFAULT_FRICTION: tuple[JointFriction, JointFriction] = (
    JointFriction(viscous_nms_per_rad=3e-3, coulomb_nm=0.04),
    JointFriction(viscous_nms_per_rad=1e-3, coulomb_nm=0.02),
)
NO_FRICTION: tuple[JointFriction, JointFriction] = (JointFriction(0.0, 0.0), JointFriction(0.0, 0.0))


# --- external disturbances -------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Disturbance:
    """An external torque on one joint (1 or 2): ``const``, ``step`` (value from ``at_s`` on) or ``sine``."""

    joint: int
    kind: str
    value_nm: float
    at_s: float = 0.0  # step time
    freq_hz: float = 0.0  # sine frequency

    @property
    def omega_rad_s(self) -> float:
        """A sine's angular frequency 2 pi f: ``torque_nm`` is ``value * sin(omega * t)`` in this order."""
        return 2.0 * math.pi * self.freq_hz

    def torque_nm(self, t_s: float) -> float:
        if self.kind == "const":
            return self.value_nm
        if self.kind == "step":
            return self.value_nm if t_s >= self.at_s else 0.0
        return self.value_nm * math.sin(self.omega_rad_s * t_s)

    def spec(self) -> str:
        if self.kind == "const":
            return f"{self.joint}:const:{self.value_nm:g}"
        if self.kind == "step":
            return f"{self.joint}:step:{self.value_nm:g}@{self.at_s:g}"
        return f"{self.joint}:sine:{self.value_nm:g}@{self.freq_hz:g}hz"


_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_SPEC = re.compile(
    rf"^(?P<joint>[12]):(?:(?P<const>const):(?P<cv>{_NUM})"
    rf"|(?P<step>step):(?P<sv>{_NUM})@(?P<st>{_NUM})s?"
    rf"|(?P<sine>sine):(?P<av>{_NUM})@(?P<f>{_NUM})hz)$",
    re.IGNORECASE,
)
DISTURBANCE_FORMS = "J:const:NM, J:step:NM@SECONDS, J:sine:AMPLITUDE_NM@FREQhz (J = 1 or 2), e.g. 2:step:0.1@1.5"


def parse_disturbance(spec: str) -> Disturbance:
    """``'1:const:0.05'``, ``'2:step:0.1@1.5'``, ``'1:sine:0.05@2hz'`` -> :class:`Disturbance`; ValueError otherwise."""
    m = _SPEC.match(spec.strip())
    if not m:
        raise PlantConfigError(f"disturbance {spec!r}: expected one of {DISTURBANCE_FORMS}")
    joint = int(m["joint"])
    if m["const"]:
        d = Disturbance(joint, "const", float(m["cv"]))
    elif m["step"]:
        d = Disturbance(joint, "step", float(m["sv"]), at_s=float(m["st"]))
        if d.at_s < 0.0:
            raise PlantConfigError(f"disturbance {spec!r}: step time must be >= 0 s, got {d.at_s:g}")
    else:
        d = Disturbance(joint, "sine", float(m["av"]), freq_hz=float(m["f"]))
        if not d.freq_hz > 0.0:
            raise PlantConfigError(f"disturbance {spec!r}: sine frequency must be > 0 Hz, got {d.freq_hz:g}")
    if not math.isfinite(d.value_nm):
        raise PlantConfigError(f"disturbance {spec!r}: torque must be finite")
    return d


# --- configuration ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlantConfig:
    """Everything that makes the emulated arm the true one. Validated on construction."""

    payload_kg: float = NOMINAL_PAYLOAD_KG
    friction: tuple[JointFriction, JointFriction] = DEFAULT_FRICTION
    disturbances: tuple[Disturbance, ...] = ()
    current_lag_s: float = 0.0  # first-order current loop time constant; 0 = ideal (torque follows the DAC)
    max_step_s: float = DEFAULT_MAX_STEP_S
    q0: tuple[float, float] = HOME_Q_RAD
    qd0: tuple[float, float] = (0.0, 0.0)
    params: ArmParams = field(default=PAPER_ARM)
    adaptive_tol_rad: float = ADAPTIVE_TOL_RAD  # step-size control (module docstring); 0 = fixed substeps only

    def __post_init__(self) -> None:
        if not (math.isfinite(self.payload_kg) and PAYLOAD_MIN_KG <= self.payload_kg <= PAYLOAD_MAX_KG):
            raise PlantConfigError(
                f"payload: {self.payload_kg!r} kg is impossible; allowed: {PAYLOAD_MIN_KG:g}..{PAYLOAD_MAX_KG:g} kg"
            )
        if not (math.isfinite(self.current_lag_s) and self.current_lag_s >= 0.0):
            raise PlantConfigError(f"current lag: {self.current_lag_s!r} s is impossible; allowed: >= 0 s (0 = off)")
        if not (math.isfinite(self.max_step_s) and 0.0 < self.max_step_s <= 1e-2):
            raise PlantConfigError(f"max step: {self.max_step_s!r} s is impossible; allowed: 0 < step <= 0.01 s")
        if not (math.isfinite(self.adaptive_tol_rad) and 0.0 <= self.adaptive_tol_rad <= ADAPTIVE_TOL_MAX_RAD):
            raise PlantConfigError(
                f"adaptive tolerance: {self.adaptive_tol_rad!r} rad is impossible; "
                f"allowed: 0..{ADAPTIVE_TOL_MAX_RAD:g} rad (0 = fixed substeps)"
            )
        for k, f in enumerate(self.friction, start=1):
            if not (f.viscous_nms_per_rad >= 0.0 and f.coulomb_nm >= 0.0 and f.v_eps_rad_s > 0.0):
                raise PlantConfigError(f"friction of joint {k}: coefficients must be >= 0 and v_eps > 0, got {f}")


SubstepObserver = Callable[[float, float, float, float, float, float, float, float, float, float], None]
"""Called after every substep with (t0, h, q1a, q2a, w1a, w2a, q1b, q2b, w1b, w2b): the sensors' hook."""

AccelFn = Callable[[float, float, float, float, float, float, float, float, float], tuple[float, float]]
"""(t, q1, q2, w1, w2, ta1, ta2, x1, x2) -> true (q1'', q2'') under applied torque ta and segment-constant external
torque x: see :func:`make_accel`."""


def make_accel(
    arm: ArmModel, friction: tuple[JointFriction, JointFriction], sines: tuple[tuple[Disturbance, ...], ...] = ((), ())
) -> AccelFn:
    """The integrator's right-hand side in one closure: friction, sine disturbances, eq. (23)'s forward dynamics.

    The constants are bound once and nothing is allocated but the result, because RK4 calls this 4-5 times per
    substep. It evaluates exactly the expression trees of :meth:`JointFriction.torque_nm` (in the order
    ``ta - viscous*w - coulomb*tanh(w/v_eps) + x + sines``) and :meth:`ArmModel.forward_dynamics`, so its results
    are bit-identical to composing those (tests/test_physics_accuracy.py checks it): one definition of the
    dynamics, inlined. Variants without Coulomb friction or with sine disturbances keep the same trees.
    """
    hk, m11c, m22, g1c, g2c = arm.coefficients
    f1, f2 = friction
    v1, v2 = f1.viscous_nms_per_rad, f2.viscous_nms_per_rad
    c1, c2 = f1.coulomb_nm, f2.coulomb_nm
    e1, e2 = f1.v_eps_rad_s, f2.v_eps_rad_s
    # value * sin((2 pi f) t), multiplied in the order Disturbance.torque_nm multiplies
    s1 = tuple((d.value_nm, d.omega_rad_s) for d in sines[0])
    s2 = tuple((d.value_nm, d.omega_rad_s) for d in sines[1])
    cos, sin, tanh = math.cos, math.sin, math.tanh

    def accel(t: float, q1: float, q2: float, w1: float, w2: float,
              ta1: float, ta2: float, x1: float, x2: float) -> tuple[float, float]:
        u1 = ta1 - v1 * w1 - c1 * tanh(w1 / e1) + x1
        u2 = ta2 - v2 * w2 - c2 * tanh(w2 / e2) + x2
        hc = hk * cos(q2)
        hs = hk * sin(q2)
        m11 = m11c + 2.0 * hc
        m12 = m22 + hc
        g2 = g2c * cos(q1 + q2)
        r1 = u1 + hs * w2 * (2.0 * w1 + w2) - g1c * cos(q1) - g2
        r2 = u2 - hs * w1 * w1 - g2
        det = m11 * m22 - m12 * m12
        return (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det

    def accel_rigid(t: float, q1: float, q2: float, w1: float, w2: float,
                    ta1: float, ta2: float, x1: float, x2: float) -> tuple[float, float]:
        # no Coulomb term: ``- 0.0 * tanh(...)`` changes no value once x (never -0.0) is added
        u1 = ta1 - v1 * w1 + x1
        u2 = ta2 - v2 * w2 + x2
        hc = hk * cos(q2)
        hs = hk * sin(q2)
        m11 = m11c + 2.0 * hc
        m12 = m22 + hc
        g2 = g2c * cos(q1 + q2)
        r1 = u1 + hs * w2 * (2.0 * w1 + w2) - g1c * cos(q1) - g2
        r2 = u2 - hs * w1 * w1 - g2
        det = m11 * m22 - m12 * m12
        return (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det

    def accel_sines(t: float, q1: float, q2: float, w1: float, w2: float,
                    ta1: float, ta2: float, x1: float, x2: float) -> tuple[float, float]:
        u1 = ta1 - v1 * w1 - c1 * tanh(w1 / e1) + x1
        u2 = ta2 - v2 * w2 - c2 * tanh(w2 / e2) + x2
        for amp, omega in s1:
            u1 += amp * sin(omega * t)
        for amp, omega in s2:
            u2 += amp * sin(omega * t)
        hc = hk * cos(q2)
        hs = hk * sin(q2)
        m11 = m11c + 2.0 * hc
        m12 = m22 + hc
        g2 = g2c * cos(q1 + q2)
        r1 = u1 + hs * w2 * (2.0 * w1 + w2) - g1c * cos(q1) - g2
        r2 = u2 - hs * w1 * w1 - g2
        det = m11 * m22 - m12 * m12
        return (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det

    if s1 or s2:
        return accel_sines
    return accel if c1 or c2 else accel_rigid


class Plant:
    """The true arm with its actuators, integrated in simulated time.

    ``set_torque_command`` sets the current reference (the DAC output, N*m); it acts from the plant's current
    time on. ``advance(t_end)`` integrates up to ``t_end`` with the reference held, calling ``on_substep`` (the
    sensors) after every substep with the Hermite data of that substep. ``substeps`` counts the substeps taken
    (diagnostics: the step-size control's effect).
    """

    def __init__(self, config: PlantConfig | None = None, on_substep: SubstepObserver | None = None) -> None:
        self.config = cfg = config or PlantConfig()
        self.arm = ArmModel(cfg.payload_kg, cfg.params)
        self.on_substep = on_substep
        self.t_s = 0.0
        self.q1, self.q2 = cfg.q0
        self.qd1, self.qd2 = cfg.qd0
        self.tau_cmd1 = self.tau_cmd2 = 0.0
        self.tau1 = self.tau2 = 0.0  # torque actually applied (after the current loop)
        self.substeps = 0
        self._f1, self._f2 = cfg.friction
        self._lag = cfg.current_lag_s
        self._ext1 = tuple(d for d in cfg.disturbances if d.joint == 1)
        self._ext2 = tuple(d for d in cfg.disturbances if d.joint == 2)
        self._sine1 = tuple(d for d in self._ext1 if d.kind == "sine")
        self._sine2 = tuple(d for d in self._ext2 if d.kind == "sine")
        # Constant and step torques are constant over a smooth segment (segments end at every step time), so
        # they are evaluated once at the segment's start: a step at t_s acts on [t_s, ...) exactly.
        self._held1 = tuple(d for d in self._ext1 if d.kind != "sine")
        self._held2 = tuple(d for d in self._ext2 if d.kind != "sine")
        self._seg_ext1 = self._seg_ext2 = 0.0
        self._breaks = sorted({d.at_s for d in cfg.disturbances if d.kind == "step" and d.at_s > 0.0})
        self._max_step = cfg.max_step_s
        self._accel = make_accel(self.arm, cfg.friction, (self._sine1, self._sine2))
        # Step-size control (module docstring). Squared, so that the error norm needs no sqrt or abs.
        tol = cfg.adaptive_tol_rad * (cfg.max_step_s / DEFAULT_MAX_STEP_S) ** 4
        self._tol2 = tol * tol
        self._rough2 = -1.0  # latest segment's max (estimate / h^4)^2; < 0: unknown (start at the fixed split)

    # --- torques -----------------------------------------------------------------------------------------
    def set_torque_command(self, tau1_nm: float, tau2_nm: float) -> None:
        self.tau_cmd1 = tau1_nm
        self.tau_cmd2 = tau2_nm
        if self._lag == 0.0:
            self.tau1 = tau1_nm
            self.tau2 = tau2_nm

    def external_nm(self, t_s: float) -> tuple[float, float]:
        e1 = 0.0
        for d in self._ext1:
            e1 += d.torque_nm(t_s)
        e2 = 0.0
        for d in self._ext2:
            e2 += d.torque_nm(t_s)
        return e1, e2

    def friction_nm(self, qd1: float, qd2: float) -> tuple[float, float]:
        return self._f1.torque_nm(qd1), self._f2.torque_nm(qd2)

    def acceleration(self) -> tuple[float, float]:
        """True q'' at the current state (right after the current time: the torque now applied acts)."""
        f1, f2 = self.friction_nm(self.qd1, self.qd2)
        e1, e2 = self.external_nm(self.t_s)
        return self.arm.forward_dynamics(
            self.q1, self.q2, self.qd1, self.qd2, self.tau1 + f1 + e1, self.tau2 + f2 + e2
        )

    def energy_j(self) -> float:
        return self.arm.energy(self.q1, self.q2, self.qd1, self.qd2)

    # --- integration -------------------------------------------------------------------------------------
    def advance(self, t_end_s: float) -> None:
        """Integrate from the current time to ``t_end_s`` (no-op if not later), the torque reference held."""
        t = self.t_s
        if t_end_s <= t:
            return
        for brk in self._breaks:
            if t < brk < t_end_s:
                self._advance_smooth(brk)
        self._advance_smooth(t_end_s)

    def _advance_smooth(self, t_end_s: float) -> None:
        span = t_end_s - self.t_s
        if span <= 0.0:
            return
        if self._held1 or self._held2:
            t0 = self.t_s
            self._seg_ext1 = _held_sum(self._held1, t0)
            self._seg_ext2 = _held_sum(self._held2, t0)
        n_fine = max(1, math.ceil(span / self._max_step - 1e-9))
        if self._lag:
            self._advance_lagged(t_end_s, span, n_fine)
        else:
            n = self._segment(t_end_s, span, self._coarse_split(span, n_fine), n_fine)
            if n:  # redone once at the split the miss asks for; a second miss takes the fixed split (never missed)
                n = self._segment(t_end_s, span, n, n_fine)
                if n:
                    self._segment(t_end_s, span, n_fine, n_fine)
        self.t_s = t_end_s

    def _coarse_split(self, span: float, n_fine: int) -> int:
        """The substeps predicted for ``span`` from the latest segment's roughness (1 .. n_fine)."""
        rough2 = self._rough2
        if n_fine == 1 or not self._tol2 or rough2 < 0.0:
            return n_fine
        # estimate ~ K h^4 must stay under tol: h = (tol / K)^(1/4), in squares (tol^2 / K^2)^(1/8)
        n = span / _SAFETY * math.pow(rough2 / self._tol2, 0.125)
        if not n < n_fine:  # also NaN: the fixed split
            return n_fine
        return max(1, math.ceil(n))

    def _segment(self, t_end_s: float, span: float, n: int, n_fine: int) -> int:
        """``n`` equal RK4 substeps from the current state to ``t_end_s`` with the torque held.

        Commits the state and returns 0; or, when a coarse substep's error estimate exceeds the tolerance, leaves
        the state untouched and returns the larger ``n`` to redo the segment with. The fixed split (``n_fine``)
        is always accepted, and performs exactly the operations of the fixed-step integrator.
        """
        accel = self._accel
        ta1, ta2, x1, x2 = self.tau1, self.tau2, self._seg_ext1, self._seg_ext2
        q1, q2, w1, w2 = self.q1, self.q2, self.qd1, self.qd2
        t = self.t_s
        h = span / n
        coarse = n < n_fine
        tol2 = self._tol2
        observer = self.on_substep
        # A coarse segment can still be redone until its last substep passes: its substeps reach the observer then.
        last = n - 1 if coarse and observer is not None else 0
        pending: list[tuple[float, ...]] = []
        worst = 0.0
        vw2 = _VELOCITY_WEIGHT2
        final = n - 1
        a1, b1 = accel(t, q1, q2, w1, w2, ta1, ta2, x1, x2)
        for i in range(n):
            hh = h if i < final else t_end_s - t  # land exactly on t_end (no drift from summing h)
            h2 = 0.5 * hh
            # k_i = (velocity, acceleration) at stage i's state; k1 = (w, a1|b1); w?b, w?c, w?d: stages 2-4
            w1b = w1 + h2 * a1
            w2b = w2 + h2 * b1
            a2, b2 = accel(t + h2, q1 + h2 * w1, q2 + h2 * w2, w1b, w2b, ta1, ta2, x1, x2)
            w1c = w1 + h2 * a2
            w2c = w2 + h2 * b2
            a3, b3 = accel(t + h2, q1 + h2 * w1b, q2 + h2 * w2b, w1c, w2c, ta1, ta2, x1, x2)
            w1d = w1 + hh * a3
            w2d = w2 + hh * b3
            a4, b4 = accel(t + hh, q1 + hh * w1c, q2 + hh * w2c, w1d, w2d, ta1, ta2, x1, x2)
            h6 = hh / 6.0
            nq1 = q1 + h6 * (w1 + 2.0 * w1b + 2.0 * w1c + w1d)
            nq2 = q2 + h6 * (w2 + 2.0 * w2b + 2.0 * w2c + w2d)
            nw1 = w1 + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            nw2 = w2 + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
            # k5 = f(end state): the next substep's k1 (FSAL) and the embedded 3rd-order estimate h/6 (k4 - k5)
            a5, b5 = accel(t + hh, nq1, nq2, nw1, nw2, ta1, ta2, x1, x2)
            d1, d2, d3, d4 = w1d - nw1, w2d - nw2, a4 - a5, b4 - b5
            err2 = h6 * h6 * (d1 * d1 + d2 * d2 + vw2 * (d3 * d3 + d4 * d4))
            if err2 > worst:
                worst = err2
                if coarse and err2 > tol2:
                    self._rough2 = worst / h**8
                    return max(n + 1, self._coarse_split(span, n_fine))
            if i < last:
                pending.append((t, hh, q1, q2, w1, w2, nq1, nq2, nw1, nw2))
            elif observer is not None:
                for args in pending:
                    observer(*args)
                pending.clear()
                observer(t, hh, q1, q2, w1, w2, nq1, nq2, nw1, nw2)
            t = t + hh
            q1, q2, w1, w2, a1, b1 = nq1, nq2, nw1, nw2, a5, b5
        self.q1, self.q2, self.qd1, self.qd2 = q1, q2, w1, w2
        self.t_s = t
        self.substeps += n
        if n_fine > 1:  # a segment shorter than one fixed substep says nothing about the roughness
            self._rough2 = worst / h**8
        return 0

    # --- the current-loop path (torque as state): fixed-step RK4 ------------------------------------------
    def _advance_lagged(self, t_end_s: float, span: float, n: int) -> None:
        h = span / n
        for _ in range(n - 1):
            self._rk4_lagged(h)
        self._rk4_lagged(t_end_s - self.t_s)
        self.substeps += n

    def _deriv(
        self, t: float, q1: float, q2: float, w1: float, w2: float, ta1: float, ta2: float
    ) -> tuple[float, float, float, float]:
        a1, a2 = self._accel(t, q1, q2, w1, w2, ta1, ta2, self._seg_ext1, self._seg_ext2)
        return w1, w2, a1, a2

    def _rk4_lagged(self, h: float) -> None:
        # The current loop is part of the state (torque lags the reference exponentially).
        t = self.t_s
        q1, q2, w1, w2 = self.q1, self.q2, self.qd1, self.qd2
        c1, c2 = self.tau_cmd1, self.tau_cmd2
        ta1, ta2 = self.tau1, self.tau2
        i = 1.0 / self._lag
        h2 = 0.5 * h
        k1 = self._deriv(t, q1, q2, w1, w2, ta1, ta2)
        l1a, l1b = (c1 - ta1) * i, (c2 - ta2) * i
        ta1b, ta2b = ta1 + h2 * l1a, ta2 + h2 * l1b
        k2 = self._deriv(t + h2, q1 + h2 * k1[0], q2 + h2 * k1[1], w1 + h2 * k1[2], w2 + h2 * k1[3], ta1b, ta2b)
        l2a, l2b = (c1 - ta1b) * i, (c2 - ta2b) * i
        ta1c, ta2c = ta1 + h2 * l2a, ta2 + h2 * l2b
        k3 = self._deriv(t + h2, q1 + h2 * k2[0], q2 + h2 * k2[1], w1 + h2 * k2[2], w2 + h2 * k2[3], ta1c, ta2c)
        l3a, l3b = (c1 - ta1c) * i, (c2 - ta2c) * i
        ta1d, ta2d = ta1 + h * l3a, ta2 + h * l3b
        k4 = self._deriv(t + h, q1 + h * k3[0], q2 + h * k3[1], w1 + h * k3[2], w2 + h * k3[3], ta1d, ta2d)
        l4a, l4b = (c1 - ta1d) * i, (c2 - ta2d) * i
        h6 = h / 6.0
        self.tau1 = ta1 + h6 * (l1a + 2.0 * l2a + 2.0 * l3a + l4a)
        self.tau2 = ta2 + h6 * (l1b + 2.0 * l2b + 2.0 * l3b + l4b)
        nq1 = q1 + h6 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
        nq2 = q2 + h6 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
        nw1 = w1 + h6 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
        nw2 = w2 + h6 * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3])
        self.q1, self.q2, self.qd1, self.qd2 = nq1, nq2, nw1, nw2
        self.t_s = t + h
        if self.on_substep is not None:
            self.on_substep(t, h, q1, q2, w1, w2, nq1, nq2, nw1, nw2)


def _held_sum(held: tuple[Disturbance, ...], t_s: float) -> float:
    """The constant and step torques at ``t_s``, added left to right from 0.0: not ``sum()``, which compensates
    its rounding from Python 3.12 on; this order is the native engine's (plant_emulator/c/engine.c) on every Python."""
    total = 0.0
    for d in held:
        total += d.torque_nm(t_s)
    return total


def substeps_per_sample(period_s: float, max_step_s: float = DEFAULT_MAX_STEP_S) -> int:
    return max(1, math.ceil(period_s / max_step_s - 1e-9))


def lumped_disturbance(
    nominal: ArmModel, q: Sequence[float], qd: Sequence[float], qdd: Sequence[float], tau: Sequence[float]
) -> tuple[float, float]:
    """d = M_hat q'' + B_hat q' + g_hat - tau_applied (the disturbance the controller's observer should find)."""
    n1, n2 = nominal.inverse_dynamics(q[0], q[1], qd[0], qd[1], qdd[0], qdd[1])
    return n1 - tau[0], n2 - tau[1]
