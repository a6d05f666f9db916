/*
 * The native drive node (`--drive-core native`): the C drive core of firmware_proto/c with the plant and the sensors
 * compiled beside it, as one CPython extension, so that a served sample makes no call back into Python but the
 * node's own edges (its clock, the frames it sends, a truth row, a session token).
 *
 * The plant (plant_emulator/physics.py) and the sensors (plant_emulator/sensors.py) are the same computations, in the
 * same floating-point operations and the same order, as the Python modules: IEEE double, no contraction into fused
 * multiply-adds (-ffp-contract=off), the C library's cos/sin/tanh/pow/floor/ceil that Python's math module calls. So
 * the frames and the truth are the Python node's, byte for byte (tests/test_native_engine.py holds them equal on
 * seeded random runs). Where the Python integrator buffers a coarse segment's substeps until the segment is
 * accepted, this one observes them at once and restores the sensors if the segment is redone: the same calls
 * reach the sensors, in the same order.
 *
 * The board (the HAL of drive_core.h) is plant_emulator/node.py's DriveNode HAL: drive time from (sample, offset),
 * the pending truth row written just before the plant leaves its instant, DAC codes to torque.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <string.h>

#include "drive_core.h"

#define MAX_DIST 8 /* disturbances of one kind on one joint (node.py refuses more) */
#define MAX_BREAKS 16

/* ---------------------------------------------------------------------------------------------------------- */
/* plant                                                                                                        */

typedef struct {
    int step; /* 0: const, 1: step */
    double value, at_s;
} held_dist;

typedef struct {
    /* constants */
    double hk, m11c, m22, g1c, g2c;
    double v1, v2, c1, c2, e1, e2;
    int accel_kind; /* 0 rigid, 1 Coulomb, 2 Coulomb + sines (physics.make_accel's three closures) */
    int n_sine1, n_sine2;
    double sine1[MAX_DIST][2], sine2[MAX_DIST][2]; /* (amp, omega) */
    int n_held1, n_held2;
    held_dist held1[MAX_DIST], held2[MAX_DIST];
    int n_breaks;
    double breaks[MAX_BREAKS];
    double max_step, tol2, lag;
    /* state */
    double t_s, q1, q2, qd1, qd2, tau_cmd1, tau_cmd2, tau1, tau2, seg_ext1, seg_ext2, rough2;
    long long substeps;
} plant;

/* ---------------------------------------------------------------------------------------------------------- */
/* sensors                                                                                                      */

typedef struct {
    double p0, m0, c2, c3, x, y, level, lo, hi;
    int rising;
    double t0, h;
} unlocated;

typedef struct {
    long long count, n_edges, last_tick, prev_tick, last_dir, prev_dir, edges;
} joint_sensor;

typedef struct {
    double tach_hz, k[2], r[2], off[2];
    joint_sensor joint[2];
    int has[4]; /* prev_tick j1, last_tick j1, prev_tick j2, last_tick j2: still to locate */
    unlocated pending[4];
    int any;
} sensors;

static const double BULGE = 4.0 / 27.0;
static const double TICK_GUARD = 1e-6;
static const double VELOCITY_WEIGHT2 = 1e-3 * 1e-3;
static const double SAFETY = 0.8;

static void plant_observe(sensors *s, double t0, double h, double q1a, double q2a, double w1a, double w2a,
                          double q1b, double q2b, double w1b, double w2b);

static inline void accel(const plant *p, double t, double q1, double q2, double w1, double w2, double ta1,
                         double ta2, double x1, double x2, double *o1, double *o2) {
    double u1, u2;
    if (p->accel_kind == 0) {
        u1 = ta1 - p->v1 * w1 + x1;
        u2 = ta2 - p->v2 * w2 + x2;
    } else {
        u1 = ta1 - p->v1 * w1 - p->c1 * tanh(w1 / p->e1) + x1;
        u2 = ta2 - p->v2 * w2 - p->c2 * tanh(w2 / p->e2) + x2;
        if (p->accel_kind == 2) {
            for (int i = 0; i < p->n_sine1; i++) u1 += p->sine1[i][0] * sin(p->sine1[i][1] * t);
            for (int i = 0; i < p->n_sine2; i++) u2 += p->sine2[i][0] * sin(p->sine2[i][1] * t);
        }
    }
    double hc = p->hk * cos(q2);
    double hs = p->hk * sin(q2);
    double m11 = p->m11c + 2.0 * hc;
    double m12 = p->m22 + hc;
    double g2 = p->g2c * cos(q1 + q2);
    double r1 = u1 + hs * w2 * (2.0 * w1 + w2) - p->g1c * cos(q1) - g2;
    double r2 = u2 - hs * w1 * w1 - g2;
    double det = m11 * p->m22 - m12 * m12;
    *o1 = (p->m22 * r1 - m12 * r2) / det;
    *o2 = (m11 * r2 - m12 * r1) / det;
}

static long long coarse_split(const plant *p, double span, long long n_fine) {
    double rough2 = p->rough2;
    if (n_fine == 1 || p->tol2 == 0.0 || rough2 < 0.0) return n_fine;
    double n = span / SAFETY * pow(rough2 / p->tol2, 0.125);
    if (!(n < (double)n_fine)) return n_fine;
    long long c = (long long)ceil(n);
    return c > 1 ? c : 1;
}

/* physics.Plant._segment: 0 when committed, else the larger split to redo it with. */
static long long segment(plant *p, sensors *s, double t_end, double span, long long n, long long n_fine) {
    double ta1 = p->tau1, ta2 = p->tau2, x1 = p->seg_ext1, x2 = p->seg_ext2;
    double q1 = p->q1, q2 = p->q2, w1 = p->qd1, w2 = p->qd2;
    double t = p->t_s;
    double h = span / (double)n;
    int coarse = n < n_fine;
    double tol2 = p->tol2;
    double worst = 0.0;
    long long final = n - 1;
    sensors saved;
    if (coarse && s != NULL) saved = *s; /* restored if the segment is redone (observed at once meanwhile) */
    double a1, b1;
    accel(p, t, q1, q2, w1, w2, ta1, ta2, x1, x2, &a1, &b1);
    for (long long i = 0; i < n; i++) {
        double hh = i < final ? h : t_end - t;
        double h2 = 0.5 * hh;
        double w1b = w1 + h2 * a1, w2b = w2 + h2 * b1, a2, b2, a3, b3, a4, b4, a5, b5;
        accel(p, t + h2, q1 + h2 * w1, q2 + h2 * w2, w1b, w2b, ta1, ta2, x1, x2, &a2, &b2);
        double w1c = w1 + h2 * a2, w2c = w2 + h2 * b2;
        accel(p, t + h2, q1 + h2 * w1b, q2 + h2 * w2b, w1c, w2c, ta1, ta2, x1, x2, &a3, &b3);
        double w1d = w1 + hh * a3, w2d = w2 + hh * b3;
        accel(p, t + hh, q1 + hh * w1c, q2 + hh * w2c, w1d, w2d, ta1, ta2, x1, x2, &a4, &b4);
        double h6 = hh / 6.0;
        double nq1 = q1 + h6 * (w1 + 2.0 * w1b + 2.0 * w1c + w1d);
        double nq2 = q2 + h6 * (w2 + 2.0 * w2b + 2.0 * w2c + w2d);
        double nw1 = w1 + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4);
        double nw2 = w2 + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4);
        accel(p, t + hh, nq1, nq2, nw1, nw2, ta1, ta2, x1, x2, &a5, &b5);
        double d1 = w1d - nw1, d2 = w2d - nw2, d3 = a4 - a5, d4 = b4 - b5;
        double err2 = h6 * h6 * (d1 * d1 + d2 * d2 + VELOCITY_WEIGHT2 * (d3 * d3 + d4 * d4));
        if (err2 > worst) {
            worst = err2;
            if (coarse && err2 > tol2) {
                p->rough2 = worst / pow(h, 8.0);
                if (s != NULL) *s = saved;
                long long redo = coarse_split(p, span, n_fine);
                return n + 1 > redo ? n + 1 : redo;
            }
        }
        if (s != NULL) plant_observe(s, t, hh, q1, q2, w1, w2, nq1, nq2, nw1, nw2);
        t = t + hh;
        q1 = nq1; q2 = nq2; w1 = nw1; w2 = nw2; a1 = a5; b1 = b5;
    }
    p->q1 = q1; p->q2 = q2; p->qd1 = w1; p->qd2 = w2;
    p->t_s = t;
    p->substeps += n;
    if (n_fine > 1) p->rough2 = worst / pow(h, 8.0);
    return 0;
}

static void deriv(const plant *p, double t, double q1, double q2, double w1, double w2, double ta1, double ta2,
                  double k[4]) {
    k[0] = w1;
    k[1] = w2;
    accel(p, t, q1, q2, w1, w2, ta1, ta2, p->seg_ext1, p->seg_ext2, &k[2], &k[3]);
}

static void rk4_lagged(plant *p, sensors *s, double h) {
    double t = p->t_s, q1 = p->q1, q2 = p->q2, w1 = p->qd1, w2 = p->qd2;
    double c1 = p->tau_cmd1, c2 = p->tau_cmd2, ta1 = p->tau1, ta2 = p->tau2;
    double i = 1.0 / p->lag, h2 = 0.5 * h, k1[4], k2[4], k3[4], k4[4];
    deriv(p, t, q1, q2, w1, w2, ta1, ta2, k1);
    double l1a = (c1 - ta1) * i, l1b = (c2 - ta2) * i;
    double ta1b = ta1 + h2 * l1a, ta2b = ta2 + h2 * l1b;
    deriv(p, t + h2, q1 + h2 * k1[0], q2 + h2 * k1[1], w1 + h2 * k1[2], w2 + h2 * k1[3], ta1b, ta2b, k2);
    double l2a = (c1 - ta1b) * i, l2b = (c2 - ta2b) * i;
    double ta1c = ta1 + h2 * l2a, ta2c = ta2 + h2 * l2b;
    deriv(p, t + h2, q1 + h2 * k2[0], q2 + h2 * k2[1], w1 + h2 * k2[2], w2 + h2 * k2[3], ta1c, ta2c, k3);
    double l3a = (c1 - ta1c) * i, l3b = (c2 - ta2c) * i;
    double ta1d = ta1 + h * l3a, ta2d = ta2 + h * l3b;
    deriv(p, t + h, q1 + h * k3[0], q2 + h * k3[1], w1 + h * k3[2], w2 + h * k3[3], ta1d, ta2d, k4);
    double l4a = (c1 - ta1d) * i, l4b = (c2 - ta2d) * i;
    double h6 = h / 6.0;
    p->tau1 = ta1 + h6 * (l1a + 2.0 * l2a + 2.0 * l3a + l4a);
    p->tau2 = ta2 + h6 * (l1b + 2.0 * l2b + 2.0 * l3b + l4b);
    double nq1 = q1 + h6 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]);
    double nq2 = q2 + h6 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]);
    double nw1 = w1 + h6 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2]);
    double nw2 = w2 + h6 * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3]);
    p->q1 = nq1; p->q2 = nq2; p->qd1 = nw1; p->qd2 = nw2;
    p->t_s = t + h;
    if (s != NULL) plant_observe(s, t, h, q1, q2, w1, w2, nq1, nq2, nw1, nw2);
}

static double held_sum(const held_dist *d, int n, double t0) {
    double sum = 0.0; /* physics.Plant._advance_smooth: a left-to-right sum from 0.0 */
    for (int i = 0; i < n; i++) sum += d[i].step ? (t0 >= d[i].at_s ? d[i].value : 0.0) : d[i].value;
    return sum;
}

static void advance_smooth(plant *p, sensors *s, double t_end) {
    double span = t_end - p->t_s;
    if (span <= 0.0) return;
    if (p->n_held1 || p->n_held2) {
        double t0 = p->t_s;
        p->seg_ext1 = held_sum(p->held1, p->n_held1, t0);
        p->seg_ext2 = held_sum(p->held2, p->n_held2, t0);
    }
    long long n_fine = (long long)ceil(span / p->max_step - 1e-9);
    if (n_fine < 1) n_fine = 1;
    if (p->lag != 0.0) {
        double h = span / (double)n_fine;
        for (long long k = 0; k < n_fine - 1; k++) rk4_lagged(p, s, h);
        rk4_lagged(p, s, t_end - p->t_s);
        p->substeps += n_fine;
    } else {
        long long n = segment(p, s, t_end, span, coarse_split(p, span, n_fine), n_fine);
        if (n) {
            n = segment(p, s, t_end, span, n, n_fine);
            if (n) segment(p, s, t_end, span, n_fine, n_fine);
        }
    }
    p->t_s = t_end;
}

static void plant_advance(plant *p, sensors *s, double t_end) {
    double t = p->t_s;
    if (t_end <= t) return;
    for (int i = 0; i < p->n_breaks; i++) {
        double brk = p->breaks[i];
        if (t < brk && brk < t_end) advance_smooth(p, s, brk);
    }
    advance_smooth(p, s, t_end);
}

static void plant_set_torque(plant *p, double tau1, double tau2) {
    p->tau_cmd1 = tau1;
    p->tau_cmd2 = tau2;
    if (p->lag == 0.0) {
        p->tau1 = tau1;
        p->tau2 = tau2;
    }
}

/* ---------------------------------------------------------------------------------------------------------- */
/* sensors (plant_emulator/sensors.py)                                                                          */

static double root(const unlocated *a) {
    double p0 = a->p0, m0 = a->m0, c2 = a->c2, c3 = a->c3, level = a->level, lo = a->lo, hi = a->hi;
    int rising = a->rising;
    double d2 = 2.0 * c2, d3 = 3.0 * c3;
    double s = lo + (hi - lo) * (level - a->x) / (a->y - a->x);
    for (int it = 0; it < 80; it++) {
        double f = p0 + s * (m0 + s * (c2 + s * c3)) - level;
        if ((f >= 0.0) == rising)
            hi = s;
        else
            lo = s;
        double df = m0 + s * (d2 + d3 * s), nxt;
        if (df != 0.0) {
            nxt = s - f / df;
            double step = nxt - s;
            if (-1e-10 < step && step < 1e-10) {
                if (nxt < lo) nxt = lo;
                return hi < nxt ? hi : nxt;
            }
            if (!(lo < nxt && nxt < hi)) nxt = 0.5 * (lo + hi);
        } else {
            nxt = 0.5 * (lo + hi);
        }
        if (hi - lo < 1e-12) return hi;
        s = nxt;
    }
    return hi;
}

static void set_args(unlocated *u, double p0, double m0, double c2, double c3, double x, double y, double level,
                     double lo, double hi, int rising, double t0, double h) {
    u->p0 = p0; u->m0 = m0; u->c2 = c2; u->c3 = c3; u->x = x; u->y = y; u->level = level;
    u->lo = lo; u->hi = hi; u->rising = rising; u->t0 = t0; u->h = h;
}

/* Sensors._edge: one edge, latched as JointSensor.edge latches it, its tick to be located. */
static void one_edge(sensors *s, int j, const unlocated *args, long long direction, long long new_floor) {
    joint_sensor *js = &s->joint[j];
    js->prev_tick = js->last_tick; js->prev_dir = js->last_dir;
    js->last_tick = 0; js->last_dir = direction;
    js->count = new_floor;
    if (js->n_edges < 2) js->n_edges++;
    js->edges++;
    s->pending[2 * j] = s->pending[2 * j + 1];
    s->has[2 * j] = s->has[2 * j + 1];
    s->pending[2 * j + 1] = *args;
    s->has[2 * j + 1] = 1;
    s->any = 1;
}

/* Sensors._two_edges: the latest two of `total` edges in one substep. */
static void two_edges(sensors *s, int j, const unlocated *a, long long dir_a, const unlocated *b, long long dir_b,
                      long long floor_b, long long total) {
    joint_sensor *js = &s->joint[j];
    js->prev_dir = dir_a;
    js->last_dir = dir_b;
    js->count = floor_b;
    js->n_edges = 2;
    js->edges += total;
    s->pending[2 * j] = *a;
    s->pending[2 * j + 1] = *b;
    s->has[2 * j] = s->has[2 * j + 1] = 1;
    s->any = 1;
}

/* sensors._monotone_pieces: cuts (0, extrema inside (0, 1), 1) and the values there; returns the cut count. */
static int monotone_pieces(double p0, double p1, double m0, double m1, double *c2o, double *c3o, double cuts[4],
                           double values[4]) {
    double dp = p1 - p0;
    double c2 = 3.0 * dp - 2.0 * m0 - m1;
    double c3 = -2.0 * dp + m0 + m1;
    int n = 0;
    cuts[n++] = 0.0;
    if (!(dp != 0.0 && 0.0 <= m0 / dp && m0 / dp <= 3.0 && 0.0 <= m1 / dp && m1 / dp <= 3.0)) {
        double a = 3.0 * c3, b = 2.0 * c2;
        if (a != 0.0) {
            double disc = b * b - 4.0 * a * m0;
            if (disc > 0.0) {
                double r = sqrt(disc);
                double qq = -0.5 * (b + copysign(r, b));
                double roots[2];
                int nr;
                if (qq != 0.0) {
                    roots[0] = qq / a;
                    roots[1] = m0 / qq;
                    nr = 2;
                    if (roots[1] < roots[0]) { /* sorted() */
                        double tmp = roots[0];
                        roots[0] = roots[1];
                        roots[1] = tmp;
                    }
                } else {
                    roots[0] = 0.0;
                    nr = 1;
                }
                for (int i = 0; i < nr; i++)
                    if (0.0 < roots[i] && roots[i] < 1.0) cuts[n++] = roots[i];
            }
        } else if (b != 0.0) {
            double sr = -m0 / b;
            if (0.0 < sr && sr < 1.0) cuts[n++] = sr;
        }
    }
    cuts[n++] = 1.0;
    values[0] = p0;
    for (int i = 1; i < n - 1; i++) {
        double sr = cuts[i];
        values[i] = p0 + sr * (m0 + sr * (c2 + sr * c3));
    }
    values[n - 1] = p1;
    *c2o = c2;
    *c3o = c3;
    return n;
}

/* Sensors._latch: count the substep's edges; the latest two become the joint's latest edges (located later). */
static void latch(sensors *s, int j, double t0, double h, double p0, double p1, double m0, double m1) {
    double dp = p1 - p0;
    unlocated a, b;
    if (dp != 0.0 && 0.0 <= m0 / dp && m0 / dp <= 3.0 && 0.0 <= m1 / dp && m1 / dp <= 3.0) {
        double c2 = 3.0 * dp - 2.0 * m0 - m1;
        double c3 = -2.0 * dp + m0 + m1;
        long long fx = (long long)floor(p0), fy = (long long)floor(p1);
        if (fy - fx > 1) {
            set_args(&a, p0, m0, c2, c3, p0, p1, (double)(fy - 1), 0.0, 1.0, 1, t0, h);
            set_args(&b, p0, m0, c2, c3, p0, p1, (double)fy, 0.0, 1.0, 1, t0, h);
            two_edges(s, j, &a, +1, &b, +1, fy, fy - fx);
        } else if (fy > fx) {
            set_args(&a, p0, m0, c2, c3, p0, p1, (double)fy, 0.0, 1.0, 1, t0, h);
            one_edge(s, j, &a, +1, fy);
        } else if (fx - fy > 1) {
            set_args(&a, p0, m0, c2, c3, p0, p1, (double)(fy + 2), 0.0, 1.0, 0, t0, h);
            set_args(&b, p0, m0, c2, c3, p0, p1, (double)(fy + 1), 0.0, 1.0, 0, t0, h);
            two_edges(s, j, &a, -1, &b, -1, fy, fx - fy);
        } else if (fy < fx) {
            set_args(&a, p0, m0, c2, c3, p0, p1, (double)(fy + 1), 0.0, 1.0, 0, t0, h);
            one_edge(s, j, &a, -1, fy);
        }
        return;
    }
    /* sensors._latest_two_crossings: pieces newest first, the latest two crossings collected */
    double c2, c3, cuts[4], values[4];
    int nc = monotone_pieces(p0, p1, m0, m1, &c2, &c3, cuts, values);
    long long total = 0;
    unlocated latest[2];
    long long dirs[2], floors[2];
    int nl = 0;
    for (int i = nc - 2; i >= 0; i--) {
        double x = values[i], y = values[i + 1];
        long long fx = (long long)floor(x), fy = (long long)floor(y);
        if (fy > fx) {
            total += fy - fx;
            for (long long n = fy; n > fx && nl < 2; n--) {
                set_args(&latest[nl], p0, m0, c2, c3, x, y, (double)n, cuts[i], cuts[i + 1], 1, t0, h);
                dirs[nl] = +1;
                floors[nl] = n;
                nl++;
            }
        } else if (fy < fx) {
            total += fx - fy;
            for (long long n = fy + 1; n <= fx && nl < 2; n++) {
                set_args(&latest[nl], p0, m0, c2, c3, x, y, (double)n, cuts[i], cuts[i + 1], 0, t0, h);
                dirs[nl] = -1;
                floors[nl] = n - 1;
                nl++;
            }
        }
    }
    /* collected newest first: the time order is reversed */
    if (total > 1)
        two_edges(s, j, &latest[1], dirs[1], &latest[0], dirs[0], floors[0], total);
    else if (total)
        one_edge(s, j, &latest[0], dirs[0], floors[0]);
}

static inline void observe_joint(sensors *s, int j, double t0, double h, double qa, double wa, double qb,
                                 double wb) {
    double k = s->k[j], r = s->r[j], o = s->off[j];
    double p0 = (qa - r) * k + o;
    double p1 = (qb - r) * k + o;
    double m0 = wa * k * h;
    double m1 = wb * k * h;
    double f0 = floor(p0);
    double dp = p1 - p0;
    if (f0 != floor(p1)) {
        latch(s, j, t0, h, p0, p1, m0, m1);
        return;
    }
    double bulge = (fabs(m0 - dp) + fabs(m1 - dp)) * BULGE;
    int inside = dp >= 0.0 ? (p0 - f0 > bulge && f0 + 1.0 - p1 > bulge) : (p1 - f0 > bulge && f0 + 1.0 - p0 > bulge);
    if (!inside) latch(s, j, t0, h, p0, p1, m0, m1);
}

static void plant_observe(sensors *s, double t0, double h, double q1a, double q2a, double w1a, double w2a,
                          double q1b, double q2b, double w1b, double w2b) {
    observe_joint(s, 0, t0, h, q1a, w1a, q1b, w1b);
    observe_joint(s, 1, t0, h, q2a, w2a, q2b, w2b);
}

static void sensors_locate(sensors *s) {
    for (int i = 0; i < 4; i++) {
        if (!s->has[i]) continue;
        const unlocated *u = &s->pending[i];
        long long tick = (long long)floor((u->t0 + root(u) * u->h) * s->tach_hz);
        joint_sensor *js = &s->joint[i >> 1];
        if (i & 1)
            js->last_tick = tick;
        else
            js->prev_tick = tick;
        s->has[i] = 0;
    }
    s->any = 0;
}

/* ---------------------------------------------------------------------------------------------------------- */
/* the board: node.py's DriveNode HAL                                                                           */

typedef struct {
    PyObject_HEAD
    dn_core core;
    plant plant;
    sensors sensors;
    double period_s, tick_hz, nm_per_code1, nm_per_code2;
    long long pending_k, pending_state, pending_rejected;
    int has_pending;
    PyObject *now, *send, *random16, *write_row; /* the node's bound methods */
    PyObject *error_type, *error_value, *error_tb; /* the first exception a callback raised in this call */
    int failed;
    int ready; /* dn_init succeeded: the entry points may run */
} Engine;

static void keep_error(Engine *e) {
    if (!e->failed) {
        e->failed = 1;
        PyErr_Fetch(&e->error_type, &e->error_value, &e->error_tb);
    } else {
        PyErr_Clear();
    }
}

static double drive_time_s(const Engine *e, uint32_t sample, uint32_t offset) {
    double t = (double)sample * e->period_s;
    if (offset) {
        double a = t + (double)offset / e->tick_hz, b = (double)(sample + 1ull) * e->period_s;
        t = b < a ? b : a; /* never past the next sample */
    }
    return t;
}

static void write_pending(Engine *e) {
    e->has_pending = 0;
    if (e->failed) return; /* node._record returns at once when nobody records or listens (both may come later) */
    PyObject *r = PyObject_CallFunction(e->write_row, "LLL", e->pending_k, e->pending_state, e->pending_rejected);
    if (r == NULL)
        keep_error(e);
    else
        Py_DECREF(r);
}

static void board_advance(Engine *e, double t_s) {
    if (e->has_pending && t_s > (double)e->pending_k * e->period_s) write_pending(e);
    plant_advance(&e->plant, &e->sensors, t_s);
}

/* node.now() / node.random16(): an int, masked to 64 bits; 0 once a callback of this call has failed. */
static unsigned long long call_for_int(Engine *e, PyObject *fn) {
    if (e->failed) return 0;
    PyObject *r = PyObject_CallNoArgs(fn);
    if (r == NULL) {
        keep_error(e);
        return 0;
    }
    unsigned long long v = PyLong_AsUnsignedLongLongMask(r);
    Py_DECREF(r);
    if (PyErr_Occurred()) keep_error(e);
    return v;
}

static uint32_t hal_now(void *ctx) {
    Engine *e = ctx;
    return (uint32_t)call_for_int(e, e->now);
}

static void hal_capture(void *ctx, uint32_t sample, uint32_t offset, dn_capture *out) {
    Engine *e = ctx;
    double t = drive_time_s(e, sample, offset);
    board_advance(e, t);
    if (offset == 0) {
        e->pending_k = sample;
        e->pending_state = e->core.state; /* the drive state the sample is served with (the watchdog has run) */
        e->pending_rejected = e->core.rejected;
        e->has_pending = 1;
    }
    sensors *s = &e->sensors;
    if (s->any) sensors_locate(s);
    out->tick = (uint32_t)(long long)floor(t * s->tach_hz + TICK_GUARD);
    for (int j = 0; j < 2; j++) {
        const joint_sensor *js = &s->joint[j];
        out->joint[j].count = (int32_t)(uint32_t)js->count;
        out->joint[j].edges = (uint32_t)js->edges;
        out->joint[j].last_tick = (uint32_t)js->last_tick;
        out->joint[j].prev_tick = (uint32_t)js->prev_tick;
        out->joint[j].last_dir = (int8_t)js->last_dir;
        out->joint[j].prev_dir = (int8_t)js->prev_dir;
    }
}

static void hal_dac(void *ctx, int16_t code1, int16_t code2, uint32_t sample, uint32_t offset) {
    Engine *e = ctx;
    board_advance(e, drive_time_s(e, sample, offset));
    plant_set_torque(&e->plant, (double)code1 * e->nm_per_code1, (double)code2 * e->nm_per_code2);
}

static void hal_send(void *ctx, uint16_t can_id, const uint8_t data[8]) {
    Engine *e = ctx;
    if (e->failed) return;
    PyObject *r = PyObject_CallFunction(e->send, "Iy#", (unsigned int)can_id, (const char *)data, (Py_ssize_t)8);
    if (r == NULL)
        keep_error(e);
    else
        Py_DECREF(r);
}

static uint16_t hal_random16(void *ctx) {
    Engine *e = ctx;
    return (uint16_t)call_for_int(e, e->random16);
}

/* The end of an entry point: the first exception a callback raised, or the events. */
static PyObject *finish(Engine *e, long events) {
    if (e->failed) {
        e->failed = 0;
        PyErr_Restore(e->error_type, e->error_value, e->error_tb);
        e->error_type = e->error_value = e->error_tb = NULL;
        return NULL;
    }
    return PyLong_FromLong(events);
}

/* ---------------------------------------------------------------------------------------------------------- */
/* the Python type                                                                                              */

/* `seq` as a fast sequence of at most `max` items, or NULL with the error set (naming `what`). */
static PyObject *bounded_items(PyObject *seq, Py_ssize_t max, const char *what) {
    PyObject *fast = PySequence_Fast(seq, what);
    if (fast != NULL && PySequence_Fast_GET_SIZE(fast) > max) {
        PyErr_Format(PyExc_ValueError, "%s: at most %zd, got %zd", what, max, PySequence_Fast_GET_SIZE(fast));
        Py_CLEAR(fast);
    }
    return fast;
}

static int read_pairs(PyObject *seq, double out[][2], int *n, const char *what) {
    PyObject *fast = bounded_items(seq, MAX_DIST, what);
    if (fast == NULL) return -1;
    Py_ssize_t len = PySequence_Fast_GET_SIZE(fast), i = 0;
    while (i < len && PyArg_ParseTuple(PySequence_Fast_GET_ITEM(fast, i), "dd", &out[i][0], &out[i][1])) i++;
    Py_DECREF(fast);
    *n = (int)len;
    return i == len ? 0 : -1;
}

static int read_held(PyObject *seq, held_dist *out, int *n, const char *what) {
    PyObject *fast = bounded_items(seq, MAX_DIST, what);
    if (fast == NULL) return -1;
    Py_ssize_t len = PySequence_Fast_GET_SIZE(fast), i = 0;
    while (i < len && PyArg_ParseTuple(PySequence_Fast_GET_ITEM(fast, i), "pdd", &out[i].step, &out[i].value,
                                       &out[i].at_s))
        i++;
    Py_DECREF(fast);
    *n = (int)len;
    return i == len ? 0 : -1;
}

static int read_breaks(PyObject *seq, plant *p) {
    PyObject *fast = bounded_items(seq, MAX_BREAKS, "step times of the step disturbances");
    if (fast == NULL) return -1;
    Py_ssize_t len = PySequence_Fast_GET_SIZE(fast), i = 0;
    while (i < len && !((p->breaks[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(fast, i))) == -1.0 &&
                        PyErr_Occurred()))
        i++;
    Py_DECREF(fast);
    p->n_breaks = (int)len;
    return i == len ? 0 : -1;
}

/*
 * Engine(node, core_config, arm, friction, sines, held, breaks, integration, start, sensor, board)
 *   node: has now(), send(can_id, data), random16(), _record(k, state, rejected)
 *   core_config: (node_id, mode, period, watchdog, status, slip, delay, repeat, timeout, last_sample) in ticks
 *   arm: (hk, m11c, m22, g1c, g2c); friction: (v1, v2, c1, c2, e1, e2)
 *   sines: ((amp, omega), ...) per joint, as a pair; held: ((is_step, value, at_s), ...) per joint, as a pair
 *   breaks: sorted step times; integration: (accel_kind, max_step, tol2, lag)
 *   start: (q1, q2, qd1, qd2); sensor: (tach_hz, k1, k2, r1, r2, off1, off2)
 *   board: (period_s, tick_hz, nm_per_code1, nm_per_code2)
 */
static int Engine_init(Engine *self, PyObject *args, PyObject *kwds) {
    PyObject *node, *sines, *held, *breaks;
    unsigned int cfgv[10];
    plant *p = &self->plant;
    sensors *s = &self->sensors;
    memset(p, 0, sizeof *p);
    memset(s, 0, sizeof *s);
    if (kwds != NULL && PyDict_Size(kwds)) {
        PyErr_SetString(PyExc_TypeError, "Engine takes positional arguments only");
        return -1;
    }
    if (!PyArg_ParseTuple(args, "O(IIIIIIIIII)(ddddd)(dddddd)OOO(iddd)(dddd)(ddddddd)(dddd):Engine", &node,
                          &cfgv[0], &cfgv[1], &cfgv[2], &cfgv[3], &cfgv[4], &cfgv[5], &cfgv[6], &cfgv[7], &cfgv[8],
                          &cfgv[9], &p->hk, &p->m11c, &p->m22, &p->g1c, &p->g2c, &p->v1, &p->v2, &p->c1, &p->c2,
                          &p->e1, &p->e2, &sines, &held, &breaks, &p->accel_kind, &p->max_step, &p->tol2, &p->lag,
                          &p->q1, &p->q2, &p->qd1, &p->qd2, &s->tach_hz, &s->k[0], &s->k[1], &s->r[0], &s->r[1],
                          &s->off[0], &s->off[1], &self->period_s, &self->tick_hz, &self->nm_per_code1,
                          &self->nm_per_code2))
        return -1;
    PyObject *s1, *s2, *h1, *h2;
    if (!PyArg_ParseTuple(sines, "OO", &s1, &s2) || !PyArg_ParseTuple(held, "OO", &h1, &h2)) return -1;
    if (read_pairs(s1, p->sine1, &p->n_sine1, "sine disturbances of joint 1") ||
        read_pairs(s2, p->sine2, &p->n_sine2, "sine disturbances of joint 2") ||
        read_held(h1, p->held1, &p->n_held1, "constant and step disturbances of joint 1") ||
        read_held(h2, p->held2, &p->n_held2, "constant and step disturbances of joint 2") || read_breaks(breaks, p))
        return -1;
    p->rough2 = -1.0;
    Py_CLEAR(self->now);
    Py_CLEAR(self->send);
    Py_CLEAR(self->random16);
    Py_CLEAR(self->write_row);
    self->now = PyObject_GetAttrString(node, "now");
    self->send = PyObject_GetAttrString(node, "send");
    self->random16 = PyObject_GetAttrString(node, "random16");
    self->write_row = PyObject_GetAttrString(node, "_record");
    if (!self->now || !self->send || !self->random16 || !self->write_row) return -1;
    dn_config cfg = {(uint8_t)cfgv[0], (uint8_t)cfgv[1], cfgv[2], cfgv[3], cfgv[4],
                     cfgv[5], cfgv[6], cfgv[7], cfgv[8], cfgv[9]};
    dn_hal hal = {self, hal_now, hal_capture, hal_dac, hal_send, hal_random16};
    self->failed = 0;
    self->ready = 0;
    int rc = dn_init(&self->core, &cfg, &hal);
    if (self->failed) {
        finish(self, 0);
        return -1;
    }
    if (rc != DN_OK) {
        PyErr_Format(PyExc_ValueError, "dn_init refused the configuration: error %d", rc);
        return -1;
    }
    self->ready = 1;
    return 0;
}

/* An Engine made without a successful __init__ has no HAL: refuse rather than call through NULL. */
static int not_ready(const Engine *e) {
    if (e->ready) return 0;
    PyErr_SetString(PyExc_RuntimeError, "Engine: not initialised (construct it with its configuration)");
    return 1;
}

static int Engine_traverse(Engine *self, visitproc visit, void *arg) {
    Py_VISIT(self->now);
    Py_VISIT(self->send);
    Py_VISIT(self->random16);
    Py_VISIT(self->write_row);
    return 0;
}

static int Engine_clear(Engine *self) {
    Py_CLEAR(self->now);
    Py_CLEAR(self->send);
    Py_CLEAR(self->random16);
    Py_CLEAR(self->write_row);
    return 0;
}

static void Engine_dealloc(Engine *self) {
    PyObject_GC_UnTrack(self);
    Engine_clear(self);
    Py_XDECREF(self->error_type);
    Py_XDECREF(self->error_value);
    Py_XDECREF(self->error_tb);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *Engine_poll(Engine *self, PyObject *Py_UNUSED(ignored)) {
    if (not_ready(self)) return NULL;
    return finish(self, dn_poll(&self->core));
}

static PyObject *Engine_on_command(Engine *self, PyObject *arg) {
    Py_buffer view;
    if (not_ready(self) || PyObject_GetBuffer(arg, &view, PyBUF_SIMPLE) < 0) return NULL;
    uint16_t events = dn_on_command(&self->core, view.buf, (size_t)view.len);
    PyBuffer_Release(&view);
    return finish(self, events);
}

static PyObject *Engine_wake_in(Engine *self, PyObject *arg) {
    unsigned long long now = PyLong_AsUnsignedLongLongMask(arg);
    if (PyErr_Occurred()) return NULL;
    return PyLong_FromUnsignedLong(dn_wake_in(&self->core, (uint32_t)now));
}

static PyObject *Engine_status_data(Engine *self, PyObject *Py_UNUSED(ignored)) {
    uint8_t out[8];
    dn_status(&self->core, out);
    return PyBytes_FromStringAndSize((const char *)out, 8);
}

static PyObject *Engine_snapshot(Engine *self, PyObject *Py_UNUSED(ignored)) {
    uint32_t words[DN_SNAPSHOT_WORDS];
    dn_snapshot(&self->core, words);
    PyObject *t = PyTuple_New(DN_SNAPSHOT_WORDS);
    if (t == NULL) return NULL;
    for (unsigned i = 0; i < DN_SNAPSHOT_WORDS; i++) {
        PyObject *v = PyLong_FromUnsignedLong(words[i]);
        if (v == NULL) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, i, v);
    }
    return t;
}

static PyObject *Engine_plant_state(Engine *self, PyObject *Py_UNUSED(ignored)) {
    const plant *p = &self->plant;
    return Py_BuildValue("(dddddddddL)", p->t_s, p->q1, p->q2, p->qd1, p->qd2, p->tau_cmd1, p->tau_cmd2, p->tau1,
                         p->tau2, p->substeps);
}

static PyObject *Engine_sensor_state(Engine *self, PyObject *Py_UNUSED(ignored)) {
    sensors *s = &self->sensors;
    if (s->any) sensors_locate(s);
    const joint_sensor *a = &s->joint[0], *b = &s->joint[1];
    return Py_BuildValue("((LLLLLLL)(LLLLLLL))", a->count, a->n_edges, a->last_tick, a->prev_tick, a->last_dir,
                         a->prev_dir, a->edges, b->count, b->n_edges, b->last_tick, b->prev_tick, b->last_dir,
                         b->prev_dir, b->edges);
}

static PyObject *Engine_observe(Engine *self, PyObject *args) {
    double v[10];
    if (!PyArg_ParseTuple(args, "dddddddddd", &v[0], &v[1], &v[2], &v[3], &v[4], &v[5], &v[6], &v[7], &v[8], &v[9]))
        return NULL;
    plant_observe(&self->sensors, v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8], v[9]);
    Py_RETURN_NONE;
}

static PyObject *Engine_take_pending(Engine *self, PyObject *Py_UNUSED(ignored)) {
    if (!self->has_pending) Py_RETURN_NONE;
    self->has_pending = 0;
    return Py_BuildValue("(LLL)", self->pending_k, self->pending_state, self->pending_rejected);
}

static PyMethodDef Engine_methods[] = {
    {"observe", (PyCFunction)Engine_observe, METH_VARARGS,
     "(t0, h, q1a, q2a, w1a, w2a, q1b, q2b, w1b, w2b): one substep into the sensors alone (Sensors.on_substep; "
     "for the differential tests)"},
    {"take_pending", (PyCFunction)Engine_take_pending, METH_NOARGS,
     "the (sample, state, rejected) of the truth row not written yet, or None; clears it"},
    {"poll", (PyCFunction)Engine_poll, METH_NOARGS, "dn_poll: the events (DN_EV_* bits)"},
    {"on_command", (PyCFunction)Engine_on_command, METH_O, "dn_on_command(data): the events"},
    {"wake_in", (PyCFunction)Engine_wake_in, METH_O, "dn_wake_in(now): ticks until poll has work"},
    {"status_data", (PyCFunction)Engine_status_data, METH_NOARGS, "the STATUS payload of the current state"},
    {"snapshot", (PyCFunction)Engine_snapshot, METH_NOARGS, "dn_snapshot: the core's 37 words"},
    {"plant_state", (PyCFunction)Engine_plant_state, METH_NOARGS,
     "(t_s, q1, q2, qd1, qd2, tau_cmd1, tau_cmd2, tau1, tau2, substeps)"},
    {"sensor_state", (PyCFunction)Engine_sensor_state, METH_NOARGS,
     "per joint (count, n_edges, last_tick, prev_tick, last_dir, prev_dir, edges), every tick located"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject EngineType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "_hil_engine.Engine",
    .tp_basicsize = sizeof(Engine),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "The native drive node: C drive core, plant and sensors (plant_emulator/engine.py).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Engine_init,
    .tp_dealloc = (destructor)Engine_dealloc,
    .tp_traverse = (traverseproc)Engine_traverse,
    .tp_clear = (inquiry)Engine_clear,
    .tp_methods = Engine_methods,
};

static struct PyModuleDef engine_module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "_hil_engine",
    .m_doc = "The native drive node (plant_emulator/engine.py).",
    .m_size = -1,
};

PyMODINIT_FUNC PyInit__hil_engine(void) {
    if (PyType_Ready(&EngineType) < 0) return NULL;
    PyObject *m = PyModule_Create(&engine_module);
    if (m == NULL) return NULL;
    Py_INCREF(&EngineType);
    if (PyModule_AddObject(m, "Engine", (PyObject *)&EngineType) < 0) {
        Py_DECREF(&EngineType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
