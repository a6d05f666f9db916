"""Encoder counters and period tachometers, as the drive's FPGA implements them (PROTOCOL.md, FEEDBACK_Jk).

Pure: fed with the integrated motion substep by substep (:meth:`Sensors.on_substep`, the hook of
:class:`plant_emulator.physics.Plant`), read at the sample instants (:meth:`Sensors.read`).

Encoder: edges (count changes) sit at fixed positions of the shaft; at power-up the shaft is in the middle of a
count cell (count 0 for q0 - res/2 <= q < q0 + res/2, res = 2*pi/8192), so the counter is 0 at power-up and the
quantisation of ``q0 + count*res`` is centred. The counter wraps like an int32.

Edge instants are located *inside* each integration substep: q over the substep is the cubic Hermite interpolant
of q and q' at both ends (exact to the RK4's own order), split at its extrema into monotone pieces, and every
count boundary crossed is root-found on its piece. Several edges per substep are normal at speed. The counter and
the tach keep only the latest two edges, so every edge is counted when its substep arrives, and an edge's instant
is root-found only if it is still one of the latest two when something looks (:meth:`Sensors.read`,
:attr:`Sensors.joints`): the latched state is the one that locating every edge would give, at a fraction of the
cost at speed.

Tachometer: a free-running tick counter at the tach clock (10 MHz) starting at 0 at power-up; each edge latches it
(``tick(t) = floor(t * f_tach)``, the latch rounds down like any counter sampled by an edge). The reading at a
sample is ``max(latest edge interval, ticks since the latest edge)`` in whole ticks, signed with the latest edge's
direction; 0 with fewer than two edges, after a reversal, or beyond 2^23 - 1 ticks. Because both ends of an
interval are rounded down, a reading differs from the exact interval ``dt * f_tach`` by less than one tick.

``plant_emulator/c/engine.c`` is this model in C for the native drive node, operation for operation: keep the two
in step (tests/test_native_engine.py compares them substep by substep, and whole runs).
"""

from __future__ import annotations

import math

from firmware_proto.calibration import RigCalibration
from firmware_proto.frames import PERIOD_MAX

_TICK_GUARD = 1e-6
"""Ticks added before flooring a *sample* instant, so that k*T computed in binary floating point (e.g.
0.003 * 1e7 = 29999.999999999996) latches the tick it means. Edge instants are continuous and need no guard."""


def wrap_int32(count: int) -> int:
    return ((count + 0x80000000) & 0xFFFFFFFF) - 0x80000000


_BULGE = 4.0 / 27.0
"""The Hermite basis functions h10, h11 peak at 4/27: H differs from the straight line p0 + dp*s by at most
(|m0 - dp| + |m1 - dp|) * 4/27 (the cheap exclusion of a substep without edges)."""


def hermite_crossings(p0: float, p1: float, m0: float, m1: float) -> list[tuple[float, int, int]]:
    """Integer level crossings of the cubic Hermite curve from p0 (slope m0) to p1 (slope m1) over s in [0, 1].

    Slopes are per unit s (i.e. velocity * step). Returns ``(s, direction, new_floor)`` in time order: the count
    ``floor(H(s))`` after the crossing and the direction (+1 up, -1 down). A boundary is counted when ``floor``
    changes, so a curve ending exactly on an integer has crossed it going up and not yet going down.
    """
    if _no_crossing(p0, p1, m0, m1):
        return []
    c2, c3, cuts, values = _monotone_pieces(p0, p1, m0, m1)
    out: list[tuple[float, int, int]] = []
    for i in range(len(cuts) - 1):
        s_lo, s_hi = cuts[i], cuts[i + 1]
        x, y = values[i], values[i + 1]
        fx, fy = math.floor(x), math.floor(y)
        if fy > fx:
            for n in range(fx + 1, fy + 1):
                out.append((_root(p0, m0, c2, c3, x, y, n, s_lo, s_hi, True), +1, n))
        elif fy < fx:
            for n in range(fx, fy, -1):
                out.append((_root(p0, m0, c2, c3, x, y, n, s_lo, s_hi, False), -1, n - 1))
    return out


def _no_crossing(p0: float, p1: float, m0: float, m1: float) -> bool:
    """True when the curve surely stays inside one count cell (the common case); False means: look closer."""
    f0 = math.floor(p0)
    if f0 != math.floor(p1):
        return False
    dp = p1 - p0
    bulge = (abs(m0 - dp) + abs(m1 - dp)) * _BULGE
    if dp >= 0.0:
        return p0 - f0 > bulge and f0 + 1.0 - p1 > bulge
    return p1 - f0 > bulge and f0 + 1.0 - p0 > bulge


def _monotone_pieces(p0: float, p1: float, m0: float, m1: float) -> tuple[float, float, list[float], list[float]]:
    """(c2, c3, cuts, values): H(s) = p0 + s (m0 + s (c2 + s c3)) is monotone between consecutive ``cuts``
    (0, the extrema inside (0, 1), 1), where it takes ``values``."""
    dp = p1 - p0
    c2 = 3.0 * dp - 2.0 * m0 - m1
    c3 = -2.0 * dp + m0 + m1
    cuts = [0.0]
    # Monotone for sure when both end slopes have the sign of dp and are at most 3*dp (Fritsch-Carlson box);
    # otherwise split at the extrema, the roots of H'(s) = m0 + 2 c2 s + 3 c3 s^2 inside (0, 1).
    if not (dp != 0.0 and 0.0 <= m0 / dp <= 3.0 and 0.0 <= m1 / dp <= 3.0):
        a = 3.0 * c3
        b = 2.0 * c2
        if a != 0.0:
            disc = b * b - 4.0 * a * m0
            if disc > 0.0:
                r = math.sqrt(disc)
                qq = -0.5 * (b + math.copysign(r, b))  # numerically stable quadratic roots
                roots = (qq / a, m0 / qq) if qq != 0.0 else (0.0,)
                for sr in sorted(roots):
                    if 0.0 < sr < 1.0:
                        cuts.append(sr)
        elif b != 0.0:
            sr = -m0 / b
            if 0.0 < sr < 1.0:
                cuts.append(sr)
    cuts.append(1.0)
    values = [p0]
    for sr in cuts[1:-1]:
        values.append(p0 + sr * (m0 + sr * (c2 + sr * c3)))
    values.append(p1)
    return c2, c3, cuts, values


RootArgs = tuple[float, float, float, float, float, float, int, float, float, bool]
"""The arguments of :func:`_root` that locate one crossing: (p0, m0, c2, c3, x, y, level, lo, hi, rising)."""


def _latest_two_crossings(p0: float, p1: float, m0: float, m1: float) -> tuple[int, list[tuple[RootArgs, int, int]]]:
    """(number of crossings, the latest two of :func:`hermite_crossings` in time order, not yet located).

    A counter and a tachometer remember only the latest two edges (count, the two latched ticks, their
    directions), so at speed, with tens of edges in one substep, the earlier ones need counting, not locating.
    Each of the two comes as ``(root_args, direction, new_floor)``: ``_root(*root_args)`` is exactly the instant
    :func:`hermite_crossings` computes for it (same pieces, same root finder and bracket).
    """
    c2, c3, cuts, values = _monotone_pieces(p0, p1, m0, m1)
    total = 0
    latest: list[tuple[RootArgs, int, int]] = []  # newest first while collecting
    for i in range(len(cuts) - 2, -1, -1):
        x, y = values[i], values[i + 1]
        fx, fy = math.floor(x), math.floor(y)
        if fy > fx:
            total += fy - fx
            n = fy
            while n > fx and len(latest) < 2:
                latest.append(((p0, m0, c2, c3, x, y, n, cuts[i], cuts[i + 1], True), +1, n))
                n -= 1
        elif fy < fx:
            total += fx - fy
            n = fy + 1
            while n <= fx and len(latest) < 2:
                latest.append(((p0, m0, c2, c3, x, y, n, cuts[i], cuts[i + 1], False), -1, n - 1))
                n += 1
    latest.reverse()
    return total, latest


def _root(p0: float, m0: float, c2: float, c3: float, x: float, y: float, level: float,
          lo: float, hi: float, rising: bool) -> float:
    """Safeguarded Newton for H(s) = level on the monotone piece [lo, hi] from H = x to H = y.

    Starts from the chord, keeps a bracket, bisects when Newton leaves it; stops when the Newton step is below
    1e-10 (1e-14 s of a 100 us substep, a millionth of a tach tick): 1-3 iterations in practice.
    """
    d2 = 2.0 * c2
    d3 = 3.0 * c3  # H'(s) = m0 + s (2 c2 + 3 c3 s)
    s = lo + (hi - lo) * (level - x) / (y - x)
    for _ in range(80):
        f = p0 + s * (m0 + s * (c2 + s * c3)) - level
        if (f >= 0.0) == rising:
            hi = s
        else:
            lo = s
        df = m0 + s * (d2 + d3 * s)
        if df != 0.0:
            nxt = s - f / df
            if -1e-10 < nxt - s < 1e-10:
                if nxt < lo:
                    nxt = lo
                return hi if hi < nxt else nxt
            if not lo < nxt < hi:
                nxt = 0.5 * (lo + hi)
        else:
            nxt = 0.5 * (lo + hi)
        if hi - lo < 1e-12:
            return hi
        s = nxt
    return hi


class JointSensor:
    """Counter + tachometer of one joint. ``count`` is unbounded internally and wrapped on read."""

    __slots__ = ("count", "n_edges", "last_tick", "prev_tick", "last_dir", "prev_dir", "edges")

    def __init__(self, count: int = 0) -> None:
        self.count = count
        self.n_edges = 0
        self.last_tick = 0
        self.prev_tick = 0
        self.last_dir = 0
        self.prev_dir = 0
        self.edges = 0  # total edges seen (diagnostics)

    def edge(self, tick: int, direction: int, new_count: int) -> None:
        self.prev_tick, self.prev_dir = self.last_tick, self.last_dir
        self.last_tick, self.last_dir = tick, direction
        self.count = new_count
        if self.n_edges < 2:
            self.n_edges += 1
        self.edges += 1

    def period(self, tick_now: int) -> int:
        if self.n_edges < 2 or self.last_dir != self.prev_dir:
            return 0
        interval = self.last_tick - self.prev_tick
        since = tick_now - self.last_tick
        p = interval if interval > since else since
        if p > PERIOD_MAX:
            return 0
        return p if self.last_dir > 0 else -p


class Sensors:
    """Both joints' encoders and tachometers, driven by the plant's substeps.

    ``count0`` presets the internal counters (only to test the int32 wrap without turning 262,144 revolutions).

    Edge instants are located lazily: an edge is counted (count, direction) when its substep arrives, and its
    latched tick is root-found when something looks at it (:meth:`read`, or :attr:`joints`), by which time a
    later edge has often displaced it from the two that the tach keeps, so it never needs locating. The ticks
    are the same as if every edge had been located on arrival.
    """

    def __init__(self, cal: RigCalibration, q0: tuple[float, float], count0: tuple[int, int] = (0, 0)) -> None:
        self.tach_hz = cal.tach_clock_hz
        self.counts_per_rad = tuple(1.0 / j.rad_per_count for j in cal.joints)
        self.q_ref = q0
        self._joints = (JointSensor(count0[0]), JointSensor(count0[1]))
        # Offset so that the cell boundaries do not move with count0: floor(u) == count.
        self._off = (count0[0] + 0.5, count0[1] + 0.5)
        # Edges counted but not yet located, as (root args, t0, h), or None once their tick is in the JointSensor:
        # [prev_tick of joint 1, last_tick of joint 1, prev_tick of joint 2, last_tick of joint 2].
        self._unlocated: list[tuple[RootArgs, float, float] | None] = [None, None, None, None]
        self._any_unlocated = False

    @property
    def joints(self) -> tuple[JointSensor, JointSensor]:
        """Both joints' counter and tach state, every latched tick located."""
        if self._any_unlocated:
            self._locate()
        return self._joints

    def _u(self, j: int, q: float) -> float:
        return (q - self.q_ref[j]) * self.counts_per_rad[j] + self._off[j]

    def on_substep(
        self, t0: float, h: float, q1a: float, q2a: float, w1a: float, w2a: float,
        q1b: float, q2b: float, w1b: float, w2b: float,
    ) -> None:
        """The plant's substep hook: find and latch every encoder edge inside [t0, t0 + h]."""
        k1, k2 = self.counts_per_rad
        r1, r2 = self.q_ref
        o1, o2 = self._off
        floor = math.floor
        # Per joint: Hermite data in count units, then the cheap exclusion of _no_crossing, inlined (the common
        # case: no edge in this substep), and _latch only when the curve may leave its cell.
        p0 = (q1a - r1) * k1 + o1
        p1 = (q1b - r1) * k1 + o1
        m0 = w1a * k1 * h
        m1 = w1b * k1 * h
        f0 = floor(p0)
        dp = p1 - p0
        if f0 != floor(p1):
            self._latch(0, t0, h, p0, p1, m0, m1)
        else:
            bulge = (abs(m0 - dp) + abs(m1 - dp)) * _BULGE
            if not ((p0 - f0 > bulge and f0 + 1.0 - p1 > bulge) if dp >= 0.0 else
                    (p1 - f0 > bulge and f0 + 1.0 - p0 > bulge)):
                self._latch(0, t0, h, p0, p1, m0, m1)
        p0 = (q2a - r2) * k2 + o2
        p1 = (q2b - r2) * k2 + o2
        m0 = w2a * k2 * h
        m1 = w2b * k2 * h
        f0 = floor(p0)
        dp = p1 - p0
        if f0 != floor(p1):
            self._latch(1, t0, h, p0, p1, m0, m1)
        else:
            bulge = (abs(m0 - dp) + abs(m1 - dp)) * _BULGE
            if not ((p0 - f0 > bulge and f0 + 1.0 - p1 > bulge) if dp >= 0.0 else
                    (p1 - f0 > bulge and f0 + 1.0 - p0 > bulge)):
                self._latch(1, t0, h, p0, p1, m0, m1)

    def _latch(self, j: int, t0: float, h: float, p0: float, p1: float, m0: float, m1: float) -> None:
        """Count the substep's edges; the latest two become the joint's latest edges (located later)."""
        sensor = self._joints[j]
        dp = p1 - p0
        if dp != 0.0 and 0.0 <= m0 / dp <= 3.0 and 0.0 <= m1 / dp <= 3.0:
            # One monotone piece from p0 to p1 (the common case): what _latest_two_crossings finds, unrolled.
            c2 = 3.0 * dp - 2.0 * m0 - m1
            c3 = -2.0 * dp + m0 + m1
            fx, fy = math.floor(p0), math.floor(p1)
            if fy - fx > 1:
                self._two_edges(j, sensor, (p0, m0, c2, c3, p0, p1, fy - 1, 0.0, 1.0, True), +1, fy - 1,
                                (p0, m0, c2, c3, p0, p1, fy, 0.0, 1.0, True), +1, fy, t0, h, fy - fx)
            elif fy > fx:
                self._edge(j, sensor, (p0, m0, c2, c3, p0, p1, fy, 0.0, 1.0, True), t0, h, +1, fy)
            elif fx - fy > 1:
                self._two_edges(j, sensor, (p0, m0, c2, c3, p0, p1, fy + 2, 0.0, 1.0, False), -1, fy + 1,
                                (p0, m0, c2, c3, p0, p1, fy + 1, 0.0, 1.0, False), -1, fy, t0, h, fx - fy)
            elif fy < fx:
                self._edge(j, sensor, (p0, m0, c2, c3, p0, p1, fy + 1, 0.0, 1.0, False), t0, h, -1, fy)
            return
        total, latest = _latest_two_crossings(p0, p1, m0, m1)
        if total > 1:
            (args_a, dir_a, floor_a), (args_b, dir_b, floor_b) = latest
            self._two_edges(j, sensor, args_a, dir_a, floor_a, args_b, dir_b, floor_b, t0, h, total)
        elif total:
            args, direction, new_floor = latest[0]
            self._edge(j, sensor, args, t0, h, direction, new_floor)

    def _edge(self, j: int, sensor: JointSensor, args: RootArgs, t0: float, h: float,
              direction: int, new_floor: int) -> None:
        """One edge: latched like JointSensor.edge latches it, its tick to be located."""
        sensor.edge(0, direction, new_floor)  # the tick comes when located; edge() shifts last -> prev
        pending = self._unlocated
        pending[2 * j] = pending[2 * j + 1]
        pending[2 * j + 1] = (args, t0, h)
        self._any_unlocated = True

    def _two_edges(self, j: int, sensor: JointSensor, args_a: RootArgs, dir_a: int, floor_a: int,
                   args_b: RootArgs, dir_b: int, floor_b: int, t0: float, h: float, total: int) -> None:
        """The latest two of ``total`` edges in one substep, a then b: the state ``total`` JointSensor.edge calls
        leave (the earlier edges shift out of the two the sensor keeps), ticks to be located."""
        sensor.prev_dir = dir_a
        sensor.last_dir = dir_b
        sensor.count = floor_b
        sensor.n_edges = 2
        sensor.edges += total
        pending = self._unlocated
        pending[2 * j] = (args_a, t0, h)
        pending[2 * j + 1] = (args_b, t0, h)
        self._any_unlocated = True

    def _locate(self) -> None:
        """Root-find the latched ticks still pending: the instant each edge's substep puts it at, floored."""
        for i, pending in enumerate(self._unlocated):
            if pending is not None:
                args, t0, h = pending
                tick = math.floor((t0 + _root(*args) * h) * self.tach_hz)
                sensor = self._joints[i >> 1]
                if i & 1:
                    sensor.last_tick = tick
                else:
                    sensor.prev_tick = tick
                self._unlocated[i] = None
        self._any_unlocated = False

    def tick(self, t_s: float) -> int:
        return math.floor(t_s * self.tach_hz + _TICK_GUARD)

    def read(self, t_s: float) -> tuple[int, int, int, int]:
        """(count1, period1, count2, period2) at the sample instant ``t_s``: what FEEDBACK_J1/J2 carry."""
        if self._any_unlocated:
            self._locate()
        tick = self.tick(t_s)
        a, b = self._joints
        return wrap_int32(a.count), a.period(tick), wrap_int32(b.count), b.period(tick)
