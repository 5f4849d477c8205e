/*
 * daa.c - the remain-well-clear stage (see daa.h).
 *
 * Each function names the Python it follows. numpy's element-wise arithmetic is done here one element
 * at a time in the same order; np.maximum / np.minimum are np_max / np_min (the first argument on a
 * tie), Python's max / min are py_max / py_min (the first unless the second is strictly beyond);
 * np.hypot is libm's hypot, math.hypot is py_hypot (guidance.c); np.mod is Python's float modulo
 * (wrap_angle, guidance.c).
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "daa.h"
#include "guidance.h"
#include "pyrepr.h"
#include "wind.h"

#define PI 3.141592653589793

static double np_max(double a, double b) { return (a >= b || isnan(a)) ? a : b; }
static double np_min(double a, double b) { return (a <= b || isnan(a)) ? a : b; }
static double py_max(double a, double b) { return b > a ? b : a; }
static double py_min(double a, double b) { return b < a ? b : a; }
static double np_sign(double x) { return x > 0.0 ? 1.0 : (x < 0.0 ? -1.0 : x); }

/* --- the well-clear windows of straight relative lines (bands.py) ----------------------------------- */

/* _quadratic_interval for one element */
static void quadratic_interval(double a, double b, double c, double *lo, double *hi)
{
    double disc = b * b - 4.0 * a * c;
    int moving = a > DAA_A_MIN;
    double sq = sqrt(np_max(disc, 0.0));
    double inv = 0.5 / (moving ? a : 1.0);
    double l = (-b - sq) * inv;
    double h = disc >= 0.0 ? (sq - b) * inv : -INFINITY;
    if (!moving) {
        if (c <= 0.0) l = -INFINITY, h = INFINITY;
        else h = -INFINITY;
    }
    *lo = l, *hi = h;
}

/* _vertical_interval for one element */
static void vertical_interval(double sz, double vz, double z_thr, double t_coa, double *lo, double *hi)
{
    int moving = fabs(vz) > DAA_VZ_MIN;
    double inv = 1.0 / (moving ? vz : 1.0);
    double t1 = (-z_thr - sz) * inv, t2 = (z_thr - sz) * inv;
    double l = np_min(t1, t2), h = np_max(t1, t2);
    if (t_coa > 0.0) l = np_min(l, -sz * inv - t_coa);
    if (!moving) {
        int level_in = fabs(sz) <= z_thr;
        l = level_in ? -INFINITY : INFINITY;
        h = level_in ? INFINITY : -INFINITY;
    }
    *lo = l, *hi = h;
}

/* _windows: when well clear is lost on the line s + v t, t in [0, duration] */
static void lowc_window(const DaaConfig *c, const double s[3], const double v[3], double duration, double *lo,
                        double *hi)
{
    double sx = s[0], sy = s[1], sz = s[2], vx = v[0], vy = v[1], vz = v[2];
    double a = vx * vx + vy * vy;
    double sv = sx * vx + sy * vy;
    double r2 = sx * sx + sy * sy;
    double d2 = c->dmod * c->dmod;
    double T = c->tau_mod;
    double lo0, hi0, lo1, hi1, lo_z, hi_z;
    quadratic_interval(a, 2.0 * sv, r2 - d2, &lo0, &hi0);
    quadratic_interval(a, 2.0 * sv + T * a, r2 + T * sv - d2, &lo1, &hi1);
    int tau_ok = r2 * a - sv * sv <= (c->hmd * c->hmd) * a;
    double lo_h = tau_ok ? np_min(lo0, lo1) : lo0;
    double hi_h = tau_ok ? np_max(hi0, hi1) : hi0;
    vertical_interval(sz, vz, c->z_thr, c->t_coa, &lo_z, &hi_z);
    *lo = np_max(np_max(lo_h, lo_z), 0.0);
    *hi = np_min(np_min(hi_h, hi_z), duration);
}

/* _nmac_windows */
static void nmac_window(const DaaConfig *c, const double s[3], const double v[3], double duration, double *lo,
                        double *hi)
{
    double sx = s[0], sy = s[1], vx = v[0], vy = v[1];
    double a = vx * vx + vy * vy;
    double lo_h, hi_h, lo_z, hi_z;
    quadratic_interval(a, 2.0 * (sx * vx + sy * vy), sx * sx + sy * sy - pow(c->nmac_horizontal, 2.0), &lo_h, &hi_h);
    vertical_interval(s[2], v[2], c->nmac_vertical, 0.0, &lo_z, &hi_z);
    *lo = np_max(np_max(lo_h, lo_z), 0.0);
    *hi = np_min(np_min(hi_h, hi_z), duration);
}

/* --- the ownship's manoeuvres (bands.py OwnshipNow, _positions, the candidates) --------------------- */

typedef struct {
    double vn, ve, vd, wn, we, airspeed, heading, track, ground_speed;
    int calm; /* wind_ne == (0, 0): the wind triangle's calm-air branch */
} Own;

/* OwnshipNow.from_velocity */
static void own_from(const double v[3], const double *wind_n, Own *o)
{
    o->vn = v[0], o->ve = v[1], o->vd = v[2];
    o->wn = wind_n == NULL ? 0.0 : wind_n[0];
    o->we = wind_n == NULL ? 0.0 : wind_n[1];
    o->airspeed = py_hypot(o->vn - o->wn, o->ve - o->we);
    o->heading = atan2(o->ve - o->we, o->vn - o->wn);
    o->track = atan2(o->ve, o->vn);
    o->ground_speed = py_hypot(o->vn, o->ve);
    o->calm = o->wn == 0.0 && o->we == 0.0;
}

/* OwnshipPerformance.turn_rate */
static double turn_rate(const DaaConfig *c, double airspeed) { return c->g * tan(c->bank) / py_max(airspeed, 1.0); }

/* OwnshipNow.speed_limits */
static void speed_limits(const Own *o, const DaaConfig *c, double *gs_lo, double *gs_hi)
{
    double cs = cos(o->track), sn = sin(o->track);
    double along = o->wn * cs + o->we * sn, cross = o->we * cs - o->wn * sn;
    double va[2] = {c->speed_min, c->speed_max}, out[2];
    for (int k = 0; k < 2; ++k) out[k] = py_max(along + sqrt(py_max(va[k] * va[k] - cross * cross, 0.0)), 0.0);
    *gs_lo = out[0], *gs_hi = out[1];
}

/* _ramp for one element */
static double ramp(double t, double latency, double x0, double x_lim, double rate)
{
    double tau = np_max(t - latency, 0.0);
    double dx = x_lim - x0;
    double tm = np_min(tau, fabs(dx) * (1.0 / rate));
    double acc = copysign(rate, dx);
    return x0 * t + tm * (0.5 * acc * tm + acc * (tau - tm));
}

enum { TURN = 0, VERTICAL = 1, SPEED = 2 };
/* _DIRECTIONS: the directions of the two paths of each kind */
static const double directions[3][2] = {{1.0, -1.0}, {-1.0, 1.0}, {1.0, -1.0}};

typedef struct {
    double omega, gs_lo, gs_hi; /* the turn rate, rad/s; the ground speeds of the airspeed band, m/s */
} Reach;

/* _positions for one time t and direction d */
static void position(const Own *o, const DaaConfig *c, const Reach *r, int kind, double t, double d, double out[3])
{
    double lat = c->latency;
    if (kind == TURN) {
        double tau = np_max(t - lat, 0.0);
        double rate = (d == 0.0 ? 1.0 : d) * r->omega;
        double psi0 = o->heading;
        double psi = psi0 + rate * tau;
        double k = o->airspeed / rate;
        double straight = t - tau;
        out[0] = o->vn * straight + o->wn * tau + k * (sin(psi) - sin(psi0));
        out[1] = o->ve * straight + o->we * tau + k * (cos(psi0) - cos(psi));
        out[2] = o->vd * t;
    } else if (kind == VERTICAL) {
        double lim = d > 0.0 ? c->descent_rate_max : -c->climb_rate_max;
        out[0] = o->vn * t, out[1] = o->ve * t;
        out[2] = ramp(t, lat, o->vd, lim, c->vertical_accel);
    } else {
        double gs0 = o->ground_speed;
        double lim = d > 0.0 ? py_max(r->gs_hi, gs0) : py_min(r->gs_lo, gs0);
        double dist = ramp(t, lat, gs0, lim, c->accel);
        out[0] = cos(o->track) * dist, out[1] = sin(o->track) * dist, out[2] = o->vd * t;
    }
}

/* _direction */
static double direction(double delta) { return fabs(delta) < 1e-9 ? 0.0 : np_sign(delta); }

/* --- the bands (compute_bands) ------------------------------------------------------------------------ */

typedef struct {
    int n_all, n_near;    /* intruders, and those within reach */
    int near[DAA_MAX_INTRUDERS];
    int start[3], count[3], C; /* the candidates of the three kinds, one after the other */
    int n_k[3], offsets[6], M; /* chords per path of each kind; the six paths' first chords */
    /* per candidate */
    double *values, *d, *t_leave, *v_after, *p_leave, *t_lowc, *t_regain, *t_each;
    int *feasible, *path, *nmac;
    /* per chord */
    double *t0, *P0, *V0, *dur;
    /* per line (chords, then candidates) and near intruder */
    double *s_all, *v_all, *lo, *hi;
    double rel[DAA_MAX_INTRUDERS][3], v_i[DAA_MAX_INTRUDERS][3]; /* the near ones */
} Bands;

/* _chord_counts */
static void chord_counts(const Own *o, const DaaConfig *c, const Reach *r, int n_k[3])
{
    double vd = o->vd, gs0 = o->ground_speed;
    double spans[3] = {
        PI / r->omega,
        py_max(py_max(vd + c->climb_rate_max, c->descent_rate_max - vd), 0.0) / c->vertical_accel,
        py_max(py_max(r->gs_hi - gs0, gs0 - r->gs_lo), 0.0) / c->accel,
    };
    double span_max = py_max(c->look_ahead - c->latency, 0.0);
    for (int k = 0; k < 3; ++k) {
        double m = ceil(py_min(spans[k], span_max) / c->piece_dt - 1e-9);
        n_k[k] = 1 + (m > 0.0 ? (int)m : 0);
    }
}

/* candidate_grids: the number of candidates of each kind */
static void grid_counts(const DaaConfig *c, const Reach *r, int count[3], int *n_up, int *n_gs)
{
    *n_up = (int)floor(c->climb_rate_max / c->vs_step + 1e-9);
    int n_down = (int)floor(c->descent_rate_max / c->vs_step + 1e-9);
    double m = floor((r->gs_hi - r->gs_lo) / c->gs_step + 1e-9);
    *n_gs = m > 0.0 ? (int)m : 0;
    count[0] = c->n_tracks + 1;
    count[1] = n_down + 1 + *n_up + 1;
    count[2] = *n_gs + 3;
}

/* The scratch of one sample, in one block; 0, or -1 when malloc fails. */
static int bands_alloc(Bands *b, void **block)
{
    size_t C = (size_t)b->C, M = (size_t)b->M, L = (size_t)(b->M + b->C), I = (size_t)b->n_near;
    size_t n_all = (size_t)b->n_all;
    size_t doubles = C * (2 + 1 + 3 + 3 + 3 + n_all) + M * (1 + 3 + 3 + 1) + L * I * 8;
    size_t ints = C * 3;
    char *p = malloc(doubles * sizeof(double) + ints * sizeof(int) + 16);
    *block = p;
    if (p == NULL) return -1;
    double *q = (double *)p;
    b->values = q, q += C;
    b->d = q, q += C;
    b->t_leave = q, q += C;
    b->v_after = q, q += 3 * C;
    b->p_leave = q, q += 3 * C;
    b->t_lowc = q, q += C;
    b->t_regain = q, q += C;
    b->t_each = q, q += C * n_all;
    b->t0 = q, q += M;
    b->P0 = q, q += 3 * M;
    b->V0 = q, q += 3 * M;
    b->dur = q, q += M;
    b->s_all = q, q += 3 * L * I;
    b->v_all = q, q += 3 * L * I;
    b->lo = q, q += L * I;
    b->hi = q, q += L * I;
    int *z = (int *)q;
    b->feasible = z, z += C;
    b->path = z, z += C;
    b->nmac = z;
    return 0;
}

/* The candidates of the three kinds (candidate_grids, _track/_vertical/_speed_candidates). */
static void candidates(Bands *b, const Own *o, const DaaConfig *c, const Reach *r, double track_ref, int n_up,
                       int n_gs)
{
    double vz_ref = o->vd, gs_ref = o->ground_speed, lat = c->latency;
    /* tracks */
    int n = c->n_tracks, s0 = b->start[0];
    double step = 2.0 * PI / n;
    double air = py_max(o->airspeed, 1.0), omega = r->omega;
    for (int j = 0; j < b->count[0]; ++j) {
        int i = s0 + j;
        double trk = j == 0 ? track_ref : track_ref + step * (double)(j - n / 2);
        double psi = trk, gs = air;
        int ok = air > 0.0;
        if (!o->calm) {
            double cs = cos(trk), sn = sin(trk);
            double ratio = (o->we * cs - o->wn * sn) * (1.0 / air);
            ok = fabs(ratio) < 1.0;
            double crab = -asin(np_min(np_max(ratio, -1.0), 1.0));
            gs = o->wn * cs + o->we * sn + air * cos(crab);
            psi = trk + crab;
            ok = ok && gs > 0.0;
        }
        double dpsi = wrap_angle(psi - o->heading);
        b->values[i] = trk;
        b->d[i] = direction(dpsi);
        b->t_leave[i] = b->d[i] == 0.0 ? 0.0 : lat + fabs(dpsi) * (1.0 / omega);
        b->v_after[3 * i] = gs * cos(trk), b->v_after[3 * i + 1] = gs * sin(trk), b->v_after[3 * i + 2] = o->vd;
        b->feasible[i] = ok;
    }
    /* vertical speeds */
    for (int j = 0, s1 = b->start[1]; j < b->count[1]; ++j) {
        int i = s1 + j;
        double vz = j == 0 ? vz_ref : c->vs_step * (double)(j - n_up - 1);
        double d = direction(vz - o->vd);
        b->values[i] = vz;
        b->d[i] = d;
        b->t_leave[i] = d == 0.0 ? 0.0 : lat + fabs(vz - o->vd) * (1.0 / c->vertical_accel);
        b->feasible[i] = vz >= -c->climb_rate_max - 1e-9 && vz <= c->descent_rate_max + 1e-9;
        b->v_after[3 * i] = o->vn, b->v_after[3 * i + 1] = o->ve, b->v_after[3 * i + 2] = vz;
    }
    /* ground speeds */
    double cs = cos(o->track), sn = sin(o->track);
    for (int j = 0, s2 = b->start[2]; j < b->count[2]; ++j) {
        int i = s2 + j;
        double gs = j == 0 ? gs_ref : (j == b->count[2] - 1 ? r->gs_hi : r->gs_lo + c->gs_step * (double)(j - 1));
        double d = direction(gs - o->ground_speed);
        b->values[i] = gs;
        b->d[i] = d;
        b->t_leave[i] = d == 0.0 ? 0.0 : lat + fabs(gs - o->ground_speed) * (1.0 / c->accel);
        b->v_after[3 * i] = gs * cs, b->v_after[3 * i + 1] = gs * sn, b->v_after[3 * i + 2] = o->vd;
        b->feasible[i] = gs >= r->gs_lo - 1e-9 && gs <= r->gs_hi + 1e-9;
    }
    (void)n_gs;
}

/* _within_reach */
static int within_reach(const Own *o, const DaaConfig *c, const double rel[3], const double v[3])
{
    double T = c->look_ahead;
    double wind = py_hypot(o->wn, o->we);
    double own_h = py_max(c->speed_max, o->airspeed) + wind;
    double own_v = py_max(py_max(c->climb_rate_max, c->descent_rate_max), fabs(o->vd));
    double reach_h = (hypot(v[0], v[1]) + own_h) * T + py_max(c->dmod, c->hmd);
    double reach_v = (fabs(v[2]) + own_v) * T + c->z_thr;
    return hypot(rel[0], rel[1]) <= reach_h && fabs(rel[2]) <= reach_v;
}

/* compute_bands(..., recovery=False) and _evaluate: every candidate against every intruder. rel and v
 * are the n_all intruders' positions relative to the ownship and their velocities; 0, or -1 when the
 * scratch cannot be allocated. */
static int compute_bands(Bands *b, void **block, const Own *o, const DaaConfig *c, double z_n, double track_ref,
                         int n_all, const double (*rel)[3], const double (*v)[3])
{
    Reach r;
    r.omega = turn_rate(c, o->airspeed);
    speed_limits(o, c, &r.gs_lo, &r.gs_hi);
    int n_up, n_gs;
    grid_counts(c, &r, b->count, &n_up, &n_gs);
    b->start[0] = 0, b->start[1] = b->count[0], b->start[2] = b->count[0] + b->count[1];
    b->C = b->count[0] + b->count[1] + b->count[2];
    chord_counts(o, c, &r, b->n_k);
    b->M = 0;
    for (int k = 0; k < 3; ++k) {
        b->offsets[2 * k] = b->M;
        b->offsets[2 * k + 1] = b->M + b->n_k[k];
        b->M += 2 * b->n_k[k];
    }
    b->n_all = n_all;
    b->n_near = 0;
    for (int i = 0; i < n_all; ++i)
        if (within_reach(o, c, rel[i], v[i])) {
            int k = b->n_near++;
            b->near[k] = i;
            memcpy(b->rel[k], rel[i], sizeof b->rel[k]);
            memcpy(b->v_i[k], v[i], sizeof b->v_i[k]);
        }
    if (bands_alloc(b, block) != 0) return -1;
    candidates(b, o, c, &r, track_ref, n_up, n_gs);
    double T = c->look_ahead, lat = c->latency, dt = c->piece_dt;
    /* the chords of the six paths (_layout), their start points and velocities, and where each
     * candidate leaves its path */
    for (int k = 0; k < 3; ++k) {
        int n = b->n_k[k];
        for (int w = 0; w < 2; ++w)
            for (int j = 0; j < n; ++j) {
                int m = b->offsets[2 * k + w] + j;
                double t1 = lat + dt * (double)j;
                double t0 = j == 0 ? 0.0 : lat + dt * (double)(j - 1);
                double dd = directions[k][w];
                double pa[3], pb[3];
                position(o, c, &r, k, t0, dd, pa);
                position(o, c, &r, k, t1, dd, pb);
                double inv = 1.0 / (t1 - t0);
                b->t0[m] = t0;
                b->dur[m] = t1 - t0;
                for (int e = 0; e < 3; ++e) b->P0[3 * m + e] = pa[e], b->V0[3 * m + e] = (pb[e] - pa[e]) * inv;
            }
        for (int j = 0; j < b->count[k]; ++j) {
            int i = b->start[k] + j;
            position(o, c, &r, k, b->t_leave[i], b->d[i], b->p_leave + 3 * i);
            b->path[i] = 2 * k + (b->d[i] == directions[k][1]);
        }
    }
    /* the vertical candidates that end the look-ahead beyond an altitude limit, moving away from it */
    for (int j = 0; j < b->count[1]; ++j) {
        int i = b->start[1] + j;
        double vz = b->values[i];
        double alt_end = -(z_n + b->p_leave[3 * i + 2] + vz * np_max(T - b->t_leave[i], 0.0));
        b->feasible[i] = b->feasible[i] && (alt_end >= c->altitude_min || vz <= 0.0);
        b->feasible[i] = b->feasible[i] && (alt_end <= c->altitude_max || vz >= 0.0);
    }
    /* every line against every near intruder */
    int I = b->n_near, M = b->M, C = b->C;
    for (int l = 0; l < M + C; ++l) {
        double t = l < M ? b->t0[l] : b->t_leave[l - M];
        const double *P = l < M ? b->P0 + 3 * l : b->p_leave + 3 * (l - M);
        const double *V = l < M ? b->V0 + 3 * l : b->v_after + 3 * (l - M);
        double duration = l < M ? b->dur[l] : np_max(T - b->t_leave[l - M], 0.0);
        for (int i = 0; i < I; ++i) {
            double *s = b->s_all + 3 * (l * I + i), *vv = b->v_all + 3 * (l * I + i);
            for (int e = 0; e < 3; ++e) {
                s[e] = b->rel[i][e] + b->v_i[i][e] * t - P[e];
                vv[e] = b->v_i[i][e] - V[e];
            }
            lowc_window(c, s, vv, duration, b->lo + l * I + i, b->hi + l * I + i);
        }
    }
    /* the first violation: on the common path up to t_leave, else on the candidate's line */
    for (int ci = 0; ci < C; ++ci) {
        double tc = b->t_leave[ci], t_min = INFINITY;
        int p = b->path[ci], m0 = b->offsets[p], m1 = p < 5 ? b->offsets[p + 1] : M;
        for (int k = 0; k < b->n_all; ++k) b->t_each[ci * b->n_all + k] = INFINITY;
        for (int i = 0; i < I; ++i) {
            double f = INFINITY;
            for (int m = m0; m < m1; ++m) {
                double lo1 = b->lo[m * I + i], hi1 = b->hi[m * I + i];
                double a_k = lo1 <= hi1 ? b->t0[m] + lo1 : INFINITY;
                f = np_min(f, a_k);
            }
            double lo2 = b->lo[(M + ci) * I + i], hi2 = b->hi[(M + ci) * I + i];
            double first = f <= tc ? f : (lo2 <= hi2 ? tc + lo2 : INFINITY);
            b->t_each[ci * b->n_all + b->near[i]] = first;
            t_min = np_min(t_min, first);
        }
        b->t_lowc[ci] = t_min;
    }
    return 0;
}

/* Bands.with_recovery (_recovery_terms with the NMAC windows of the same lines): t_regain and nmac. */
static void recovery_terms(Bands *b, const DaaConfig *c)
{
    int I = b->n_near, M = b->M, C = b->C;
    double lat = c->latency, dt = c->piece_dt;
    for (int ci = 0; ci < C; ++ci) {
        double tc = b->t_leave[ci];
        int p = b->path[ci], off = b->offsets[p], m1 = p < 5 ? b->offsets[p + 1] : M;
        int n_path = b->n_k[p / 2];
        int j_local = tc < lat ? 0 : (int)(1.0 + floor((tc - lat) / dt));
        int j = off + (j_local < n_path - 1 ? j_local : n_path - 1);
        double regain = 0.0;
        int nmac = 0;
        for (int i = 0; i < I; ++i) {
#define VIOL(m) (b->lo[(m) * I + i] <= b->hi[(m) * I + i])
            /* the last violated chord before j (np.maximum.accumulate over all chords) */
            int before = -1;
            for (int m = 0; m <= (j - 1 > 0 ? j - 1 : 0); ++m)
                if (VIOL(m)) before = m;
            int ok_before = j > off && before >= off;
            int bm = before > 0 ? before : 0;
            double cum_before = ok_before ? (VIOL(bm) ? b->t0[bm] + b->hi[bm * I + i] : -INFINITY) : -INFINITY;
            double a_j = VIOL(j) ? b->t0[j] + b->lo[j * I + i] : INFINITY;
            double b_j = VIOL(j) ? b->t0[j] + b->hi[j * I + i] : -INFINITY;
            double in_j = a_j <= tc ? np_min(b_j, tc) : -INFINITY;
            int l2 = M + ci;
            double lo2 = b->lo[l2 * I + i], hi2 = b->hi[l2 * I + i];
            double last = np_max(np_max(cum_before, in_j), lo2 <= hi2 ? tc + hi2 : -INFINITY);
            regain = np_max(regain, last);
#undef VIOL
            /* the NMAC cylinder on the path up to t_leave, or on the line after it */
            double n_path_first = INFINITY;
            for (int m = off; m < m1; ++m) {
                double nlo, nhi;
                nmac_window(c, b->s_all + 3 * (m * I + i), b->v_all + 3 * (m * I + i), b->dur[m], &nlo, &nhi);
                n_path_first = np_min(n_path_first, nlo <= nhi ? b->t0[m] + nlo : INFINITY);
            }
            double nlo2, nhi2;
            nmac_window(c, b->s_all + 3 * (l2 * I + i), b->v_all + 3 * (l2 * I + i), np_max(c->look_ahead - tc, 0.0),
                        &nlo2, &nhi2);
            if (n_path_first <= tc || nlo2 <= nhi2) nmac = 1;
        }
        b->t_regain[ci] = np_max(regain, 0.0);
        b->nmac[ci] = nmac;
    }
}

/* crosses_ahead for the track band's candidate ci and the intruder at rel (relative now), v */
static int crosses_ahead(const Bands *b, int ci, const double rel[3], const double v[3], double look_ahead)
{
    double tc = b->t_leave[ci];
    double s2[3], v2[3];
    const double *vc = b->v_after + 3 * ci;
    for (int e = 0; e < 3; ++e) s2[e] = rel[e] + v[e] * tc - b->p_leave[3 * ci + e], v2[e] = v[e] - vc[e];
    double rest = np_max(look_ahead - tc, 0.0);
    double vi_h = hypot(v[0], v[1]);
    double inv = 1.0 / (vi_h > 0.0 ? vi_h : 1.0);
    double ux = v[0] * inv, uy = v[1] * inv;
    double sn = -s2[0] * uy + s2[1] * ux;
    double vn = -vc[0] * uy + vc[1] * ux;
    int moving = fabs(vn) > 1e-9;
    double tau_x = sn / (moving ? vn : 1.0);
    double along = (s2[0] + v2[0] * tau_x) * ux + (s2[1] + v2[1] * tau_x) * uy;
    return moving && vi_h > 0.0 && tau_x >= 0.0 && tau_x <= rest && along < 0.0;
}

/* --- the classification (encounter.py) ---------------------------------------------------------------- */

static const int class_role[6] = {DAA_ROLE_NONE,     DAA_ROLE_TURN_RIGHT, DAA_ROLE_GIVE_WAY,
                                  DAA_ROLE_STAND_ON, DAA_ROLE_GIVE_WAY,   DAA_ROLE_STAND_ON};

/* geometry_class for one intruder, with the ownship's ground velocity v_own */
static int geometry_class(const DaaConfig *c, const double v_own[3], const double v_intr[3])
{
    double chi_o = atan2(v_own[1], v_own[0]);
    double chi_i = atan2(v_intr[1], v_intr[0]);
    int head_on = fabs(wrap_angle(chi_i - chi_o - PI)) <= c->head_on_band;
    double rear = PI - c->overtaking_sector;
    double ux = v_own[0] - v_intr[0], uy = v_own[1] - v_intr[1];
    double phi = atan2(uy, ux);
    double seen_by_own = wrap_angle(phi - chi_o);
    double seen_by_intr = wrap_angle(phi + PI - chi_i);
    int out = seen_by_own > 0.0 ? DAA_CLASS_CONVERGING_RIGHT : DAA_CLASS_CONVERGING_LEFT;
    if (fabs(seen_by_intr) > rear) out = DAA_CLASS_OVERTAKING;
    if (fabs(seen_by_own) > rear) out = DAA_CLASS_OVERTAKEN;
    return head_on ? DAA_CLASS_HEAD_ON : out;
}

/* --- the stand-on judgement of a manoeuvring intruder (bands.py lowc_turning, resolution.py) -------------- */

/* lowc_turning for one intruder: rel (p_intr - p_own, m), v (its ground velocity, m/s), w (its track rate,
   rad/s, non-zero), vo (our held ground velocity, m/s); the first loss of well clear, s, or INFINITY */
static double lowc_turning(const DaaConfig *c, const double rel[3], const double v[3], double w, const double vo[3])
{
    double T = c->look_ahead, dt = c->piece_dt;
    int n = (int)ceil(T / dt - 1e-9);
    if (n < 1) n = 1;
    double chi = atan2(v[1], v[0]);
    double k = hypot(v[0], v[1]) / w;
    double sin_chi = sin(chi), cos_chi = cos(chi);
    double first = INFINITY, t0 = 0.0, s0[3];
    for (int j = 0; j <= n; ++j) {
        double t = np_min(dt * (double)j, T);
        double psi = chi + w * t;
        double s1[3] = {rel[0] + k * (sin(psi) - sin_chi) - vo[0] * t, rel[1] + k * (cos_chi - cos(psi)) - vo[1] * t,
                        rel[2] + (v[2] - vo[2]) * t};
        if (j > 0) {
            double dur = t - t0, inv = 1.0 / dur, vel[3], lo, hi;
            for (int e = 0; e < 3; ++e) vel[e] = (s1[e] - s0[e]) * inv;
            lowc_window(c, s0, vel, dur, &lo, &hi);
            if (lo <= hi && t0 + lo < first) first = t0 + lo;
        }
        memcpy(s0, s1, sizeof s0);
        t0 = t;
    }
    return first;
}

/* resolution.py _others_give_way over the intruders flagged in late (rel = p_intr - p_own, v their velocities,
   v_mission ours, their classes, track rates and course changes) */
static int others_give_way(const DaaConfig *c, int n, const int *late, const double (*rel)[3], const double (*v)[3],
                           const double v_mission[3], const int *classes, const double *rate, const double *change)
{
    double chi = atan2(v_mission[1], v_mission[0]);
    for (int i = 0; i < n; ++i) {
        if (!late[i]) continue;
        if (rate[i] != 0.0) {
            if (!(lowc_turning(c, rel[i], v[i], rate[i], v_mission) > c->stand_on_time)) return 0;
            continue;
        }
        if (!(fabs(change[i]) >= DAA_GAVE_WAY_COURSE_CHANGE)) return 0;
        /* horizontal_cpa of the straight relative line */
        double w0 = v[i][0] - v_mission[0], w1 = v[i][1] - v_mission[1];
        double a = pow(w0, 2.0) + pow(w1, 2.0);
        double sv = rel[i][0] * w0 + rel[i][1] * w1;
        double tc = a > DAA_A_MIN ? -sv / a * 1.0 : -sv / 1.0 * 0.0;
        tc = np_min(np_max(tc, 0.0), INFINITY);
        double qn = rel[i][0] + w0 * tc, qe = rel[i][1] + w1 * tc;
        double along = qn * cos(chi) + qe * sin(chi), right = -qn * sin(chi) + qe * cos(chi);
        int side_ok = classes[i] == DAA_CLASS_CONVERGING_LEFT ? along < 0.0 : right > 0.0;
        if (!(side_ok && py_hypot(qn, qe) >= c->nmac_horizontal)) return 0;
    }
    return 1;
}

/* --- the resolution (resolution.py resolve) ------------------------------------------------------------ */

typedef struct {
    int conflict;
    double time_to_lowc;
    int kind, recovery;
    double track_ref, heading_ref, vz_ref, altitude_ref, gs_ref, airspeed_ref;
    int side, encounter_class, ownship_role, standing_on, critical;
} Resolution;

typedef struct {
    int active, kind, sense, clearing;
    double value, clear_since;
} ResState;

/* What resolve needs besides the bands, for its helpers. */
typedef struct {
    const DaaConfig *c;
    const Own *o;
    Bands *b;
    double chi_ref, vz_m, gs_m, altitude;
    int conflict, enc_class, own_role, critical;
    double t_lowc;
    /* the candidates' changes from the mission (d_trk, -d_vs for the vertical, d_gs) */
    double *delta;
    int *ok; /* scratch: the candidates allowed for the kind being tried */
} Ctx;

/* answer */
static void answer(const Ctx *x, int kind, double chi, double vz, double gs, int side, int recovery, int standing_on,
                   Resolution *res)
{
    const Own *o = x->o;
    double ratio = py_min(py_max((o->we * cos(chi) - o->wn * sin(chi)) / py_max(o->airspeed, 1.0), -1.0), 1.0);
    double heading = chi - asin(ratio);
    double air = py_hypot(gs * cos(chi) - o->wn, gs * sin(chi) - o->we); /* _airspeed_for */
    double alt = x->altitude;
    if (kind == DAA_KIND_VERTICAL) alt = py_min(py_max(x->altitude - vz * x->c->look_ahead, x->c->altitude_min),
                                                x->c->altitude_max);
    res->conflict = x->conflict;
    res->time_to_lowc = x->t_lowc;
    res->kind = kind;
    res->recovery = recovery;
    res->track_ref = wrap_angle(chi);
    res->heading_ref = wrap_angle(heading);
    res->vz_ref = vz;
    res->altitude_ref = alt;
    res->gs_ref = gs;
    res->airspeed_ref = air;
    res->side = side;
    res->encounter_class = x->enc_class;
    res->ownship_role = x->own_role;
    res->standing_on = standing_on;
    res->critical = x->critical;
}

/* _apply: the answer for candidate i of kind on side or sense s, and the state that holds it */
static void apply_candidate(const Ctx *x, ResState *st, int kind, int i, int s, int recovery, Resolution *res)
{
    double chi = x->chi_ref, vz = x->vz_m, gs = x->gs_m;
    double value = x->b->values[x->b->start[kind - 1] + i];
    if (kind == DAA_KIND_HEADING) chi = value;
    else if (kind == DAA_KIND_VERTICAL) vz = value;
    else gs = value;
    st->value = value;
    st->kind = kind, st->sense = s;
    answer(x, kind, chi, vz, gs, kind == DAA_KIND_HEADING ? s : 0, recovery, 0, res);
}

static int is_free(const Bands *b, int i) { return b->feasible[i] && b->t_lowc[i] == INFINITY; }

/* _free_around for band kind (0, 1, 2) */
static int free_around(const Bands *b, int kind, double ref, double width, int wrap)
{
    for (int j = 0; j < b->count[kind]; ++j) {
        int i = b->start[kind] + j;
        double d = wrap ? fabs(wrap_angle(b->values[i] - ref)) : fabs(b->values[i] - ref);
        if (d <= width + 1e-9 && !(is_free(b, i) || !b->feasible[i])) return 0;
    }
    return 1;
}

/* _best_cost */
static double best_cost(const double *delta, const int *ok, int n, int sign)
{
    double best = INFINITY;
    int any = 0;
    for (int i = 0; i < n; ++i)
        if (ok[i] && delta[i] * sign > 0.0) {
            double a = fabs(delta[i]);
            if (!any || a < best) best = a; /* np.min */
            any = 1;
        }
    return best;
}

typedef struct {
    double key;
    int index;
} Keyed;

static int keyed_cmp(const void *pa, const void *pb)
{
    const Keyed *a = pa, *b = pb;
    if (a->key < b->key) return -1;
    if (a->key > b->key) return 1;
    return (a->index > b->index) - (a->index < b->index); /* stable */
}

/* _pick: -1 for None; order is scratch of n */
static int pick(const double *delta, const int *ok, int n, int sign, int margin, Keyed *order)
{
    int any = 0, m = 0;
    for (int i = 0; i < n; ++i) {
        if (delta[i] * sign > 0.0) {
            order[m].key = delta[i] * sign, order[m].index = i, ++m;
            if (ok[i]) any = 1;
        }
    }
    if (!any) return -1;
    qsort(order, (size_t)m, sizeof *order, keyed_cmp);
    int start = 0;
    while (!ok[order[start].index]) ++start;
    int end = start;
    while (end < m && ok[order[end].index]) ++end;
    int half = (end - start - 1) / 2;
    return order[start + (margin < half ? margin : half)].index;
}

/* _order for the senses (n of them, in order) with their costs: writes the sides to try, returns how many */
static int sides_order(int held, const int *senses, const double *cost, int n, int dflt, int *out)
{
    int idx[2] = {0, 1};
    if (n == 2) {
        /* key (s != held, cost, s != default), stable */
        int k0[2] = {senses[0] != held, senses[1] != held};
        int k2[2] = {senses[0] != dflt, senses[1] != dflt};
        int second_first = k0[1] < k0[0] || (k0[1] == k0[0] && (cost[1] < cost[0] || (cost[1] == cost[0] && k2[1] < k2[0])));
        if (second_first) idx[0] = 1, idx[1] = 0;
    }
    int m = 0;
    for (int k = 0; k < n; ++k)
        if (isfinite(cost[idx[k]]) || senses[idx[k]] == held) out[m++] = senses[idx[k]];
    return m;
}

/* try_kind: the candidate of kind (index within its band, and sense), or 0 */
static int try_kind(const Ctx *x, const ResState *st, int kind, int rules_apply, int held_only, const int *behind_ok,
                    int must_right, int overtaken, int away, Keyed *scratch, int *i_out, int *s_out)
{
    const DaaConfig *c = x->c;
    Bands *b = x->b;
    int k = kind - 1, n = b->count[k], s0 = b->start[k];
    const double *delta = x->delta + s0;
    int *ok = x->ok;
    int senses[2] = {1, -1}, n_s = 2, dflt;
    for (int j = 0; j < n; ++j) ok[j] = is_free(b, s0 + j);
    if (kind == DAA_KIND_HEADING) {
        for (int j = 0; j < n; ++j) {
            ok[j] = ok[j] && fabs(delta[j]) <= c->max_track_change + 1e-9;
            if (rules_apply && behind_ok != NULL) ok[j] = ok[j] && behind_ok[j];
        }
        if (rules_apply && must_right) n_s = 1;
        dflt = 1;
    } else if (kind == DAA_KIND_VERTICAL) {
        dflt = away;
        if (rules_apply && overtaken) n_s = 1;
    } else {
        dflt = -1;
    }
    int any = 0;
    for (int j = 0; j < n; ++j) any |= ok[j];
    if (!any) return 0;
    int held = st->active && st->kind == kind ? st->sense : 0;
    if (held_only) senses[0] = held, n_s = 1;
    int held_in = 0;
    for (int j = 0; j < n_s; ++j) held_in |= senses[j] == held;
    double step = kind == DAA_KIND_HEADING ? 2.0 * PI / c->n_tracks : (kind == DAA_KIND_VERTICAL ? c->vs_step : c->gs_step);
    if (held_in) {
        /* the reference being flown, while it is still free and on its side */
        int i = 0;
        double g_min = INFINITY;
        for (int j = 0; j < n; ++j) {
            double v = b->values[s0 + j];
            double gap = kind == DAA_KIND_HEADING ? fabs(wrap_angle(v - st->value)) : fabs(v - st->value);
            if (j == 0 || gap < g_min) g_min = gap, i = j;
        }
        if (ok[i] && delta[i] * held > 0.0 && g_min <= 0.5 * step + 1e-9) {
            *i_out = i, *s_out = held;
            return 1;
        }
    }
    double cost[2];
    for (int j = 0; j < n_s; ++j) cost[j] = best_cost(delta, ok, n, senses[j]);
    int sides[2];
    int m = sides_order(held != 0 ? held : dflt, senses, cost, n_s, dflt, sides);
    for (int j = 0; j < m; ++j) {
        int i = pick(delta, ok, n, sides[j], c->edge_margin, scratch);
        if (i >= 0) {
            *i_out = i, *s_out = sides[j];
            return 1;
        }
    }
    return 0;
}

/* _recovery_choice's key of candidate j of the kind of priority rank `rank` (nmac, regain time with the
   hysteresis charges, change in grid steps); 0 when it is no candidate (infeasible, or a track change beyond
   the limit). A candidate that breaks a rule of the air (a left turn with must_right, a track ahead of a
   converging intruder on our right (bo[j] == 0), a descent when overtaken) costs recovery_hysteresis seconds,
   like leaving the held kind and sense. */
static int recovery_key(const Ctx *x, int rank, int j, int held_kind, int held_sense, int must_right, int overtaken,
                        const int *bo, double key[3])
{
    const DaaConfig *c = x->c;
    const Bands *b = x->b;
    int kind = c->priority[rank], i = b->start[kind - 1] + j;
    double step = kind == DAA_KIND_HEADING ? 2.0 * PI / c->n_tracks : (kind == DAA_KIND_VERTICAL ? c->vs_step : c->gs_step);
    /* d_trk, d_vs, d_gs: the vertical's delta here is d_vs (the stored one is -d_vs) */
    double dlt = kind == DAA_KIND_VERTICAL ? -x->delta[i] : x->delta[i];
    int ok = b->feasible[i];
    if (kind == DAA_KIND_HEADING) ok = ok && fabs(dlt) <= c->max_track_change + 1e-9;
    if (!ok) return 0;
    double sense = np_sign(kind == DAA_KIND_VERTICAL ? -dlt : dlt);
    int sw = held_kind ? (kind != held_kind || sense != (double)held_sense) : 0;
    int bad = kind == DAA_KIND_HEADING ? ((must_right && dlt < 0.0) || (bo && !bo[j]))
                                       : (kind == DAA_KIND_VERTICAL ? (overtaken && dlt > 0.0) : 0);
    key[0] = (double)b->nmac[i];
    key[1] = b->t_regain[i] + c->recovery_hysteresis * ((double)sw + (double)bad);
    key[2] = fabs(dlt) / step;
    return 1;
}

/* _recovery_choice: (kind, index within its band). The fewest NMACs, then the soonest regain and then the
   smallest change, each within DAA_RECOVERY_TIE of the best; the first of the ties in the priority's order,
   then the band's. Four passes over the candidates: the best NMAC flag, the best time, the best change,
   the first one within all three. */
static void recovery_choice(const Ctx *x, int held_kind, int held_sense, int must_right, int overtaken,
                            const int *bo, int *kind_out, int *i_out)
{
    const DaaConfig *c = x->c;
    const Bands *b = x->b;
    double best[3] = {INFINITY, INFINITY, INFINITY}, key[3];
    *kind_out = DAA_KIND_HEADING, *i_out = 0;
    for (int pass = 0; pass < 4; ++pass) {
        for (int rank = 0; rank < c->n_priority; ++rank) {
            int kind = c->priority[rank];
            for (int j = 0; j < b->count[kind - 1]; ++j) {
                if (!recovery_key(x, rank, j, held_kind, held_sense, must_right, overtaken, bo, key)) continue;
                if (key[0] != best[0] && pass > 0) continue;
                if (pass > 1 && !(key[1] <= best[1] + DAA_RECOVERY_TIE)) continue;
                if (pass > 2 && !(key[2] <= best[2] + DAA_RECOVERY_TIE)) continue;
                if (pass < 3) {
                    if (key[pass] < best[pass]) best[pass] = key[pass]; /* np.min */
                } else {
                    *kind_out = kind, *i_out = j;
                    return;
                }
            }
        }
    }
}

/* The `broken` of resolve for candidate j of the kind of priority rank `rank`: a left turn with must_right, a
   track ahead of a converging intruder on our right (bo[j] == 0), a descent when overtaken. */
static int breaks_rule(const Ctx *x, int rank, int j, int must_right, int overtaken, const int *bo)
{
    int kind = x->c->priority[rank];
    double dlt = x->delta[x->b->start[kind - 1] + j]; /* d_trk, -d_vs, d_gs */
    if (kind == DAA_KIND_HEADING) return (must_right && dlt < 0.0) || (bo && !bo[j]);
    return kind == DAA_KIND_VERTICAL ? (overtaken && -dlt > 0.0) : 0;
}

/* _rule_keeping_recovery: recovery_choice over the candidates that keep every rule of the air, when one of them
   is without an NMAC (1, and the choice); else 0. The recovery terms must be computed. */
static int rule_keeping_recovery(const Ctx *x, const ResState *st, int must_right, int overtaken, const int *bo,
                                 int *kind_out, int *i_out)
{
    const DaaConfig *c = x->c;
    const Bands *b = x->b;
    double best[3] = {INFINITY, INFINITY, INFINITY}, key[3];
    int held_kind = st->active ? st->kind : 0, held_sense = st->active ? st->sense : 0;
    int any = 0, found = 0;
    for (int rank = 0; rank < c->n_priority && !any; ++rank)
        for (int j = 0; j < b->count[c->priority[rank] - 1] && !any; ++j)
            any = !breaks_rule(x, rank, j, must_right, overtaken, bo) &&
                  recovery_key(x, rank, j, held_kind, held_sense, must_right, overtaken, bo, key) && key[0] == 0.0;
    if (!any) return 0;
    for (int pass = 0; pass < 4; ++pass) {
        for (int rank = 0; rank < c->n_priority; ++rank) {
            int kind = c->priority[rank];
            for (int j = 0; j < b->count[kind - 1]; ++j) {
                if (breaks_rule(x, rank, j, must_right, overtaken, bo)) continue;
                if (!recovery_key(x, rank, j, held_kind, held_sense, must_right, overtaken, bo, key)) continue;
                if (key[0] != best[0] && pass > 0) continue;
                if (pass > 1 && !(key[1] <= best[1] + DAA_RECOVERY_TIE)) continue;
                if (pass > 2 && !(key[2] <= best[2] + DAA_RECOVERY_TIE)) continue;
                if (pass < 3) {
                    if (key[pass] < best[pass]) best[pass] = key[pass];
                } else if (!found) {
                    *kind_out = kind, *i_out = j, found = 1;
                }
            }
        }
    }
    /* the reference being flown, while it keeps the rules, has no NMAC and regains within the hysteresis */
    int rank_held = -1;
    for (int rank = 0; rank < c->n_priority; ++rank)
        if (c->priority[rank] == held_kind) rank_held = rank;
    if (!held_kind || rank_held < 0) return 1;
    int k = held_kind - 1, n = b->count[k], s0 = b->start[k], j = 0;
    double step = held_kind == DAA_KIND_HEADING ? 2.0 * PI / c->n_tracks
                                                : (held_kind == DAA_KIND_VERTICAL ? c->vs_step : c->gs_step);
    double g_min = INFINITY;
    for (int m = 0; m < n; ++m) {
        double v = b->values[s0 + m];
        double gap = held_kind == DAA_KIND_HEADING ? fabs(wrap_angle(v - st->value)) : fabs(v - st->value);
        if (m == 0 || gap < g_min) g_min = gap, j = m;
    }
    double t_best = b->t_regain[b->start[*kind_out - 1] + *i_out];
    int ok = b->feasible[s0 + j] && !breaks_rule(x, rank_held, j, must_right, overtaken, bo);
    if (held_kind == DAA_KIND_HEADING) ok = ok && fabs(x->delta[s0 + j]) <= c->max_track_change + 1e-9;
    if (ok && !b->nmac[s0 + j] && x->delta[s0 + j] * held_sense > 0.0 && g_min <= 0.5 * step + 1e-9 &&
        b->t_regain[s0 + j] <= t_best + c->recovery_hysteresis)
        *kind_out = held_kind, *i_out = j;
    return 1;
}

/* _near_pass_ahead over all n intruders */
static int near_pass_ahead(const DaaConfig *c, const double v_own[3], int n, const double (*rel)[3],
                           const double (*v)[3])
{
    for (int i = 0; i < n; ++i) {
        double s[3], w[3];
        for (int e = 0; e < 3; ++e) s[e] = rel[i][e], w[e] = v[i][e] - v_own[e];
        double v2 = w[0] * w[0] + w[1] * w[1];
        double t = v2 > 0.0 ? -(s[0] * w[0] + s[1] * w[1]) / v2 : 0.0;
        t = np_max(t, 0.0);
        int closing = s[0] * w[0] + s[1] * w[1] < 0.0;
        double hmd = hypot(s[0] + t * w[0], s[1] + t * w[1]);
        int near = hmd < c->clear_miss_factor * c->hmd && fabs(s[2] + t * w[2]) < c->clear_miss_factor * c->z_thr;
        if (closing && near && t <= c->look_ahead) return 1;
    }
    return 0;
}

/* resolve: rel (n x 3) are p_intr - p_own as the Python forms them, v (n x 3) the intruders' velocities.
 * 0, or -1 when the scratch cannot be allocated (state unchanged then). */
static int resolve(const DaaConfig *c, double t, double p_own_z, const double v_own[3], int n, const double (*rel)[3],
                   const double (*v)[3], const double *wind_n, double track_ref, const double *turn_rate,
                   const double *course_change, ResState *state, Resolution *res)
{
    Own o;
    own_from(v_own, wind_n, &o);
    Bands b;
    void *block = NULL;
    if (compute_bands(&b, &block, &o, c, p_own_z, track_ref, n, rel, v) != 0) {
        free(block);
        return -1;
    }
    size_t C = (size_t)b.C;
    char *extra = malloc(C * (sizeof(double) + sizeof(int) + sizeof(Keyed) + sizeof(int)));
    if (extra == NULL) {
        free(block);
        return -1;
    }
    Ctx x;
    x.c = c, x.o = &o, x.b = &b;
    x.delta = (double *)extra;
    Keyed *scratch = (Keyed *)(x.delta + C);
    x.ok = (int *)(scratch + C);
    int *behind_ok = x.ok + C;
    x.chi_ref = b.values[b.start[0]], x.vz_m = b.values[b.start[1]], x.gs_m = b.values[b.start[2]];
    x.altitude = -p_own_z;
    /* 2. conflict on the mission's trajectory, per intruder */
    double t_each[DAA_MAX_INTRUDERS];
    int in_conflict[DAA_MAX_INTRUDERS], classes[DAA_MAX_INTRUDERS], roles[DAA_MAX_INTRUDERS];
    x.conflict = 0;
    x.t_lowc = INFINITY;
    x.critical = -1;
    for (int i = 0; i < n; ++i) {
        double a0 = b.t_each[b.start[0] * n + i], a1 = b.t_each[b.start[1] * n + i], a2 = b.t_each[b.start[2] * n + i];
        t_each[i] = np_min(np_min(a0, a1), a2);
        in_conflict[i] = isfinite(t_each[i]);
        if (in_conflict[i]) {
            if (!x.conflict || t_each[i] < x.t_lowc) x.t_lowc = t_each[i], x.critical = i;
            x.conflict = 1;
        }
    }
    double v_mission[3] = {x.gs_m * cos(x.chi_ref), x.gs_m * sin(x.chi_ref), x.vz_m};
    for (int i = 0; i < n; ++i) {
        classes[i] = x.conflict ? geometry_class(c, v_mission, v[i]) : 0;
        roles[i] = class_role[classes[i]];
    }
    x.enc_class = x.conflict ? classes[x.critical] : DAA_CLASS_NO_CONFLICT;
    x.own_role = x.conflict ? roles[x.critical] : DAA_ROLE_NONE;

    ResState nw = *state;
    int done = 0;
    if (nw.active) {
        double m = c->edge_margin + 0.5;
        int clear = !x.conflict && free_around(&b, 0, x.chi_ref, m * 2.0 * PI / c->n_tracks, 1) &&
                    free_around(&b, 1, x.vz_m, m * c->vs_step, 0) && free_around(&b, 2, x.gs_m, m * c->gs_step, 0) &&
                    !near_pass_ahead(c, v_own, n, rel, v);
        if (clear) {
            if (!nw.clearing) nw.clearing = 1, nw.clear_since = t;
            if (t - nw.clear_since >= c->clear_hold - 1e-9) {
                memset(&nw, 0, sizeof nw);
                answer(&x, DAA_KIND_NONE, x.chi_ref, x.vz_m, x.gs_m, 0, 0, 0, res);
                done = 1;
            }
        } else {
            nw.clearing = 0;
        }
    } else if (!x.conflict) {
        answer(&x, DAA_KIND_NONE, x.chi_ref, x.vz_m, x.gs_m, 0, 0, 0, res);
        done = 1;
    }
    /* 3. stand on while we have the right of way and the other still has time to give way */
    int must_right = 0, overtaken = 0, any_behind = 0, only_stand_on = 1, any_role = 0, n_conflict = 0;
    for (int i = 0; i < n; ++i) {
        if (!in_conflict[i]) continue;
        any_role = 1, ++n_conflict;
        if (roles[i] != DAA_ROLE_STAND_ON) only_stand_on = 0;
        if (classes[i] == DAA_CLASS_HEAD_ON || classes[i] == DAA_CLASS_OVERTAKING) must_right = 1;
        if (classes[i] == DAA_CLASS_OVERTAKEN) overtaken = 1;
        if (classes[i] == DAA_CLASS_CONVERGING_RIGHT) any_behind = 1;
    }
    if (!done && x.conflict && !nw.active && any_role && only_stand_on) {
        int late[DAA_MAX_INTRUDERS], any_late = 0;
        for (int i = 0; i < n; ++i) {
            late[i] = in_conflict[i] && t_each[i] <= c->stand_on_time;
            any_late |= late[i];
        }
        if (!any_late || others_give_way(c, n, late, rel, v, v_mission, classes, turn_rate, course_change)) {
            answer(&x, DAA_KIND_NONE, x.chi_ref, x.vz_m, x.gs_m, 0, 0, 1, res);
            done = 1;
        }
    }
    if (!done) {
        /* pass behind the intruders converging from the right */
        if (any_behind)
            for (int j = 0; j < b.count[0]; ++j) {
                behind_ok[j] = 1;
                for (int i = 0; i < n && behind_ok[j]; ++i)
                    if (in_conflict[i] && classes[i] == DAA_CLASS_CONVERGING_RIGHT &&
                        crosses_ahead(&b, b.start[0] + j, rel[i], v[i], c->look_ahead))
                        behind_ok[j] = 0;
            }
        /* 4. the choice */
        for (int j = 0; j < b.C; ++j) {
            int k = j < b.start[1] ? 0 : (j < b.start[2] ? 1 : 2);
            double ref = k == 0 ? x.chi_ref : (k == 1 ? x.vz_m : x.gs_m);
            x.delta[j] = k == 0 ? wrap_angle(b.values[j] - ref) : (k == 1 ? -(b.values[j] - ref) : b.values[j] - ref);
        }
        int vertical_first = 0, away = 1;
        if (x.critical >= 0) {
            const double *pc = rel[x.critical], *vc = v[x.critical];
            double dz = pc[2], dvz = vc[2] - v_own[2];
            if (!(fabs(dvz) <= c->crossing_rate)) {
                double t_co = -dz / dvz;
                vertical_first = 0.0 <= t_co && t_co <= c->look_ahead;
            }
            if (fabs(dz) > 1.0) away = dz > 0.0 ? 1 : -1;
            else away = vc[2] < 0.0 ? -1 : 1;
        }
        int order[3], n_order = c->n_priority;
        memcpy(order, c->priority, sizeof order);
        int has_vertical = 0;
        for (int k = 0; k < n_order; ++k) has_vertical |= order[k] == DAA_KIND_VERTICAL;
        if (vertical_first && has_vertical) {
            int m = 0, tmp[3];
            tmp[m++] = DAA_KIND_VERTICAL;
            for (int k = 0; k < n_order; ++k)
                if (order[k] != DAA_KIND_VERTICAL) tmp[m++] = order[k];
            memcpy(order, tmp, sizeof order);
        }
        const int *bo = any_behind ? behind_ok : NULL;
        int i_found, s_found;
        int kind_in_order = 0;
        for (int k = 0; k < n_order; ++k) kind_in_order |= order[k] == nw.kind;
        if (nw.active && kind_in_order &&
            try_kind(&x, &nw, nw.kind, 0, 1, bo, must_right, overtaken, away, scratch, &i_found, &s_found)) {
            apply_candidate(&x, &nw, nw.kind, i_found, s_found, 0, res);
            done = 1;
        }
        if (!done && !x.conflict) {
            answer(&x, DAA_KIND_NONE, x.chi_ref, x.vz_m, x.gs_m, 0, 0, 0, res);
            done = 1;
        }
        int held_kind = state->active ? nw.kind : 0, held_sense = state->active ? nw.sense : 0;
        for (int rules_apply = 1; rules_apply >= 0 && !done; --rules_apply) {
            if (!rules_apply && n_conflict >= 2) { /* several at once: the rules before well clear */
                int kind, i;
                recovery_terms(&b, c);
                if (rule_keeping_recovery(&x, state, must_right, overtaken, bo, &kind, &i)) {
                    nw.active = 1;
                    apply_candidate(&x, &nw, kind, i, (int)np_sign(x.delta[b.start[kind - 1] + i]), 1, res);
                    done = 1;
                    break;
                }
            }
            for (int k = 0; k < n_order && !done; ++k) {
                int kind = order[k];
                int relaxed = kind == DAA_KIND_HEADING ? (must_right || any_behind)
                                                       : (kind == DAA_KIND_VERTICAL ? overtaken : 0);
                if (!rules_apply && !relaxed) continue;
                if (try_kind(&x, &nw, kind, rules_apply, 0, bo, must_right, overtaken, away, scratch, &i_found,
                             &s_found)) {
                    nw.active = 1;
                    apply_candidate(&x, &nw, kind, i_found, s_found, 0, res);
                    done = 1;
                }
            }
        }
        if (!done) {
            nw.active = 1;
            recovery_terms(&b, c);
            int kind, i;
            recovery_choice(&x, held_kind, held_sense, must_right, overtaken, bo, &kind, &i);
            double dlt = x.delta[b.start[kind - 1] + i]; /* d_trk, -d_vs, d_gs */
            int s = (int)np_sign(dlt);
            apply_candidate(&x, &nw, kind, i, s, 1, res);
        }
    }
    *state = nw;
    free(extra);
    free(block);
    return 0;
}

/* --- the traffic tracks (tracks.py) -------------------------------------------------------------------- */

/* associate: match[j] is the track of tr that slot j continues, -1 for none */
static void trk_associate(const DaaTracks *tr, int m, const double (*rel)[3], const double v_own[3], double dt,
                          int *match)
{
    double d2[DAA_MAX_INTRUDERS][DAA_MAX_INTRUDERS];
    int n_t = tr->n;
    for (int j = 0; j < m; ++j) match[j] = -1;
    if (!n_t || !m) return;
    double gate = DAA_TRK_GATE_MIN + 0.5 * DAA_TRK_GATE_ACCEL * dt * dt;
    for (int i = 0; i < n_t; ++i) {
        const DaaTrack *k = &tr->trk[i];
        double q[3];
        for (int e = 0; e < 3; ++e) q[e] = k->s[e] + (k->v[e] - v_own[e]) * dt;
        for (int j = 0; j < m; ++j) {
            double dx = rel[j][0] - q[0], dy = rel[j][1] - q[1], dz = rel[j][2] - q[2];
            double d = dx * dx + dy * dy + dz * dz;
            d2[i][j] = d <= gate * gate ? d : INFINITY;
        }
    }
    int rounds = n_t < m ? n_t : m;
    for (int r = 0; r < rounds; ++r) {
        int bi = -1, bj = -1;
        double best = INFINITY;
        for (int i = 0; i < n_t; ++i)
            for (int j = 0; j < m; ++j)
                if (d2[i][j] < best) best = d2[i][j], bi = i, bj = j;
        if (bi < 0) break;
        match[bj] = bi;
        for (int j = 0; j < m; ++j) d2[bi][j] = INFINITY;
        for (int i = 0; i < n_t; ++i) d2[i][bj] = INFINITY;
    }
}

/* TrafficTracks.update: the tracks after this sample's m traffic (rel, v) into out; tr unchanged */
static void trk_update(const DaaTracks *tr, double t, int m, const double (*rel)[3], const double (*v)[3],
                       const double v_own[3], DaaTracks *out)
{
    double dt = t - tr->t;
    int fresh = !(0.0 < dt && dt <= DAA_TRK_MAX_GAP);
    int match[DAA_MAX_INTRUDERS];
    if (fresh)
        for (int j = 0; j < m; ++j) match[j] = -1;
    else
        trk_associate(tr, m, rel, v_own, dt, match);
    memset(out, 0, sizeof *out);
    out->n = m, out->t = t;
    double a = fresh ? 0.0 : dt / (DAA_TRK_RATE_TAU + dt);
    double v2_min = DAA_TRK_SPEED_MIN * DAA_TRK_SPEED_MIN;
    for (int j = 0; j < m; ++j) {
        DaaTrack *o = &out->trk[j];
        memcpy(o->s, rel[j], sizeof o->s);
        memcpy(o->v, v[j], sizeof o->v);
        int i = match[j];
        double vx1 = v[j][0], vy1 = v[j][1];
        int moving = vx1 * vx1 + vy1 * vy1 > v2_min;
        double chi1 = atan2(vy1, vx1);
        if (i >= 0 && tr->trk[i].has_course0) o->course0 = tr->trk[i].course0, o->has_course0 = 1;
        else if (moving) o->course0 = chi1, o->has_course0 = 1;
        if (i < 0) continue;
        const DaaTrack *k = &tr->trk[i];
        double vx0 = k->v[0], vy0 = k->v[1];
        if (!(vx0 * vx0 + vy0 * vy0 > v2_min && moving)) continue;
        double raw = wrap_angle(chi1 - atan2(vy0, vx0)) / dt;
        o->rate = k->has_rate ? k->rate + a * (raw - k->rate) : raw;
        o->has_rate = 1;
    }
}

/* TrafficTracks.turn_rates and course_changes */
static void trk_motion(const DaaTracks *tr, double *rate, double *change)
{
    double v2_min = DAA_TRK_SPEED_MIN * DAA_TRK_SPEED_MIN;
    for (int j = 0; j < tr->n; ++j) {
        const DaaTrack *k = &tr->trk[j];
        rate[j] = k->has_rate && fabs(k->rate) >= DAA_TRK_TURN_RATE_MIN ? k->rate : 0.0;
        double vx = k->v[0], vy = k->v[1];
        change[j] = k->has_course0 && vx * vx + vy * vy > v2_min ? wrap_angle(atan2(vy, vx) - k->course0) : 0.0;
    }
}

/* --- the stage (daa.py DaaStage) --------------------------------------------------------------------- */

void daa_reset(DaaStage *s)
{
    s->active = s->kind = s->sense = s->clearing = 0;
    s->value = s->clear_since = 0.0;
    s->has_held = s->held_class = s->held_role = 0;
    memset(&s->tracks, 0, sizeof s->tracks);
}

void daa_init(DaaStage *s, const DaaConfig *cfg, int enabled, int speed_air)
{
    memset(s, 0, sizeof *s);
    s->cfg = *cfg;
    s->enabled = enabled != 0;
    s->speed_air = speed_air != 0;
    daa_reset(s);
}

/* Python's repr of a list of floats, or of a list of n_rows lists of 3 (nested), into buf. */
static void list_repr(const double *v, int n_rows, int nested, char *buf, size_t size)
{
    size_t used = 0;
    char r[40];
#define PUT(...)                                                            \
    do {                                                                    \
        int w_ = snprintf(buf + used, used < size ? size - used : 0, __VA_ARGS__); \
        if (w_ > 0) used += (size_t)w_;                                     \
        if (used >= size) used = size - 1;                                  \
    } while (0)
    buf[0] = '\0';
    if (nested) PUT("[");
    int rows = nested ? n_rows : 1;
    for (int i = 0; i < rows; ++i) {
        PUT("%s[", i ? ", " : "");
        for (int e = 0; e < 3; ++e) PUT("%s%s", e ? ", " : "", py_float_repr(v[3 * i + e], r));
        PUT("]");
    }
    if (nested) PUT("]");
#undef PUT
}

static int all_finite(const double *v, int n)
{
    for (int i = 0; i < n; ++i)
        if (!isfinite(v[i])) return 0;
    return 1;
}

void daa_step(DaaStage *s, double t, const double v_n[3], double psi, double psi_cmd, double z_target, double p_n_z,
              int n, const double *obs_p, const double *obs_v, const int *cylinder, const double *wind_n,
              DaaCommands *out)
{
    const DaaConfig *c = &s->cfg;
    memset(out, 0, sizeof *out);
    out->psi_cmd = psi_cmd, out->z_target = z_target, out->time_to_lowc = c->look_ahead;
    if (!s->enabled) return;
    /* traffic: the sphere slots faster than DAA_TRAFFIC_SPEED_MIN */
    double p_intr[DAA_MAX_INTRUDERS][3], v_intr[DAA_MAX_INTRUDERS][3], rel[DAA_MAX_INTRUDERS][3];
    double p_slot[DAA_MAX_INTRUDERS][3]; /* the slots' own relative positions, for the tracks */
    int m = 0;
    for (int k = 0; k < n && m < DAA_MAX_INTRUDERS; ++k) {
        const double *w = obs_v + 3 * k;
        double speed = sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
        if (cylinder[k] || !(speed > DAA_TRAFFIC_SPEED_MIN)) continue;
        const double *p = obs_p + 3 * k;
        p_intr[m][0] = p[0] + 0.0, p_intr[m][1] = p[1] + 0.0, p_intr[m][2] = p[2] + p_n_z;
        for (int e = 0; e < 3; ++e) p_slot[m][e] = p[e];
        for (int e = 0; e < 3; ++e) v_intr[m][e] = w[e];
        ++m;
    }
    if (m == 0) { /* no traffic: no resolution, no conflict whose class is held, no tracks */
        daa_reset(s);
        return;
    }
    double chi = atan2(v_n[1], v_n[0]);
    double track_ref = psi_cmd - (psi - chi);
    double p_own[3] = {0.0, 0.0, p_n_z};
    /* _check_inputs: a non-finite input skips the sample (ValueError in the Python) */
    char list[DAA_MSG - 300], why[DAA_MSG - 200];
    why[0] = '\0';
    if (!all_finite(p_own, 3)) {
        list_repr(p_own, 1, 0, list, sizeof list);
        snprintf(why, sizeof why, "p_own_n = %s: must be finite", list);
    } else if (!all_finite(v_n, 3)) {
        list_repr(v_n, 1, 0, list, sizeof list);
        snprintf(why, sizeof why, "v_own_n = %s: must be finite", list);
    } else if (!all_finite(&p_intr[0][0], 3 * m)) {
        list_repr(&p_intr[0][0], m, 1, list, sizeof list);
        snprintf(why, sizeof why, "p_intr_n = %s: must be finite", list);
    } else if (!all_finite(&v_intr[0][0], 3 * m)) {
        list_repr(&v_intr[0][0], m, 1, list, sizeof list);
        snprintf(why, sizeof why, "v_intr_n = %s: must be finite", list);
    } else if (wind_n != NULL && !all_finite(wind_n, 3)) {
        list_repr(wind_n, 1, 0, list, sizeof list);
        snprintf(why, sizeof why, "wind_n = %s: expected 3 finite numbers (NED, m/s)", list);
    }
    ResState st = {s->active, s->kind, s->sense, s->clearing, s->value, s->clear_since};
    Resolution res;
    DaaTracks tracks; /* kept only when the layer takes the sample */
    if (!why[0]) {
        for (int i = 0; i < m; ++i)
            for (int e = 0; e < 3; ++e) rel[i][e] = p_intr[i][e] - p_own[e];
        double rate[DAA_MAX_INTRUDERS], change[DAA_MAX_INTRUDERS];
        trk_update(&s->tracks, t, m, (const double (*)[3])p_slot, (const double (*)[3])v_intr, v_n, &tracks);
        trk_motion(&tracks, rate, change);
        if (resolve(c, t, p_n_z, v_n, m, (const double (*)[3])rel, (const double (*)[3])v_intr, wind_n, track_ref, rate,
                    change, &st, &res) != 0)
            snprintf(why, sizeof why, "out of memory for the manoeuvre bands");
    }
    if (why[0]) {
        out->has_message = 1;
        snprintf(out->message, sizeof out->message, "t = %.3f s: detect and avoid skipped this sample: %s", t, why);
        return;
    }
    s->active = st.active, s->kind = st.kind, s->sense = st.sense, s->clearing = st.clearing;
    s->value = st.value, s->clear_since = st.clear_since;
    s->tracks = tracks;
    /* _apply */
    out->conflict = res.conflict;
    out->time_to_lowc = py_min(res.time_to_lowc, c->look_ahead);
    out->kind = res.kind;
    if (!res.conflict) s->has_held = 0;
    else if (!s->has_held) s->has_held = 1, s->held_class = res.encounter_class, s->held_role = res.ownship_role;
    if (s->has_held) out->encounter_class = s->held_class, out->ownship_role = s->held_role;
    if (res.kind == DAA_KIND_HEADING) {
        out->psi_cmd = res.heading_ref, out->straight = 1;
    } else if (res.kind == DAA_KIND_VERTICAL) {
        out->z_target = -res.altitude_ref;
    } else if (res.kind == DAA_KIND_SPEED) {
        out->has_speed = 1;
        out->speed = s->speed_air ? res.airspeed_ref : res.gs_ref;
    }
}

/* --- hidden state -------------------------------------------------------------------------------------- */

void daa_get_state(const DaaStage *s, double st[DAA_STATE_LEN])
{
    st[DAA_S_ACTIVE] = s->active;
    st[DAA_S_KIND] = s->kind;
    st[DAA_S_SENSE] = s->sense;
    st[DAA_S_VALUE] = s->value;
    st[DAA_S_CLEARING] = s->clearing;
    st[DAA_S_CLEAR_SINCE] = s->clear_since;
    st[DAA_S_HELD_HAS] = s->has_held;
    st[DAA_S_HELD_CLASS] = s->has_held ? s->held_class : 0;
    st[DAA_S_HELD_ROLE] = s->has_held ? s->held_role : 0;
    st[DAA_S_TRK_COUNT] = s->tracks.n;
    st[DAA_S_TRK_T] = s->tracks.t;
    for (int j = 0; j < DAA_MAX_INTRUDERS; ++j) {
        double *row = st + DAA_S_TRK + j * DAA_TRK_FIELDS;
        const DaaTrack *k = &s->tracks.trk[j];
        int used = j < s->tracks.n;
        for (int e = 0; e < 3; ++e) row[e] = used ? k->s[e] : 0.0, row[3 + e] = used ? k->v[e] : 0.0;
        row[6] = used ? k->rate : 0.0;
        row[7] = used ? k->has_rate : 0;
        row[8] = used ? k->course0 : 0.0;
        row[9] = used ? k->has_course0 : 0;
    }
}

static int integer_problem(double v, const char *name, int lo, int hi, char *why, size_t size)
{
    if (v >= lo && v <= hi && v == floor(v)) return 0;
    char a[40];
    snprintf(why, size, "controller state: detect and avoid %s = %s: allowed the integers %d .. %d", name,
             py_float_repr(v, a), lo, hi);
    return 1;
}

int daa_set_state(DaaStage *s, const double st[DAA_STATE_LEN], char *why, size_t why_size)
{
    static const char *const names[DAA_S_TRK_COUNT] = {"active", "kind",     "sense",       "value",     "clearing",
                                                       "clear_since", "held", "held class", "held role"};
    char a[40];
    for (int k = 0; k < DAA_STATE_LEN; ++k)
        if (!isfinite(st[k])) {
            if (k < DAA_S_TRK_COUNT)
                snprintf(why, why_size, "controller state: detect and avoid %s = %s: must be finite", names[k],
                         py_float_repr(st[k], a));
            else
                snprintf(why, why_size, "controller state: detect and avoid traffic tracks entry %d = %s: must be finite",
                         k - DAA_S_TRK_COUNT, py_float_repr(st[k], a));
            return -1;
        }
    if (integer_problem(st[DAA_S_ACTIVE], "active", 0, 1, why, why_size) ||
        integer_problem(st[DAA_S_KIND], "kind", DAA_KIND_NONE, DAA_KIND_SPEED, why, why_size) ||
        integer_problem(st[DAA_S_SENSE], "sense", -1, 1, why, why_size) ||
        integer_problem(st[DAA_S_CLEARING], "clearing", 0, 1, why, why_size) ||
        integer_problem(st[DAA_S_HELD_HAS], "held", 0, 1, why, why_size) ||
        integer_problem(st[DAA_S_HELD_CLASS], "held class", DAA_CLASS_NO_CONFLICT, DAA_CLASS_OVERTAKEN, why,
                        why_size) ||
        integer_problem(st[DAA_S_HELD_ROLE], "held role", DAA_ROLE_NONE, DAA_ROLE_TURN_RIGHT, why, why_size) ||
        integer_problem(st[DAA_S_TRK_COUNT], "traffic tracks count", 0, DAA_MAX_INTRUDERS, why, why_size))
        return -1;
    int n_trk = (int)st[DAA_S_TRK_COUNT];
    for (int j = 0; j < n_trk; ++j) {
        const double *row = st + DAA_S_TRK + j * DAA_TRK_FIELDS;
        char name[48];
        snprintf(name, sizeof name, "traffic track %d has-rate flag", j);
        if (integer_problem(row[7], name, 0, 1, why, why_size)) return -1;
        snprintf(name, sizeof name, "traffic track %d has-first-course flag", j);
        if (integer_problem(row[9], name, 0, 1, why, why_size)) return -1;
    }
    s->active = (int)st[DAA_S_ACTIVE];
    s->kind = (int)st[DAA_S_KIND];
    s->sense = (int)st[DAA_S_SENSE];
    s->value = st[DAA_S_VALUE];
    s->clearing = (int)st[DAA_S_CLEARING];
    s->clear_since = st[DAA_S_CLEAR_SINCE];
    s->has_held = (int)st[DAA_S_HELD_HAS];
    s->held_class = s->has_held ? (int)st[DAA_S_HELD_CLASS] : 0;
    s->held_role = s->has_held ? (int)st[DAA_S_HELD_ROLE] : 0;
    memset(&s->tracks, 0, sizeof s->tracks);
    s->tracks.n = n_trk;
    s->tracks.t = st[DAA_S_TRK_T];
    for (int j = 0; j < n_trk; ++j) {
        const double *row = st + DAA_S_TRK + j * DAA_TRK_FIELDS;
        DaaTrack *k = &s->tracks.trk[j];
        for (int e = 0; e < 3; ++e) k->s[e] = row[e], k->v[e] = row[3 + e];
        k->rate = row[6], k->has_rate = (int)row[7], k->course0 = row[8], k->has_course0 = (int)row[9];
    }
    return 0;
}
