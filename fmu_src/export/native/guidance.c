/* guidance.c - see guidance.h. The order of every operation follows fmu_src/mpc/guidance.py. */
#include "guidance.h"

#include <math.h>
#include <stdio.h>
#include <string.h>

#define PI 3.141592653589793

/* Python's max(a, b) and min(a, b) on floats: the first argument unless the second is larger
 * (smaller). */
static double py_max(double a, double b) { return b > a ? b : a; }
static double py_min(double a, double b) { return b < a ? b : a; }

/* Add x to the running sum *sum, keeping the rounding error in *err (|*sum| >= |x|). */
static void add_exact(double *sum, double *err, double x)
{
    double old = *sum;
    *sum += x;
    *err += (old - *sum) + x;
}

/* Python's math.hypot(x, y): CPython 3.11's vector_norm for two coordinates, which is correctly
 * rounded where libm's hypot may differ in the last bit. The coordinates are scaled by a power of
 * two to below 1, split in halves of 26 bits (Veltkamp), and their squares' parts summed exactly,
 * each part with its own compensation, starting from 1.0 (the largest square) so that every
 * addend is smaller than the sum; the square root of the sum is then corrected once. With a
 * largest coordinate below 2^-1023 the scaling would overflow: a plain compensated sum of
 * (x / max)^2 is used there, as in CPython. */
double py_hypot(double x, double y)
{
    const double split = 134217729.0; /* 2^27 + 1 */
    double v[2] = {fabs(x), fabs(y)};
    if (isinf(v[0]) || isinf(v[1])) return INFINITY;
    if (isnan(v[0]) || isnan(v[1])) return NAN;
    double big = v[0] > v[1] ? v[0] : v[1];
    if (big == 0.0) return big;
    int e;
    frexp(big, &e);
    double sum = 1.0, err1 = 0.0, err2 = 0.0, err3 = 0.0;
    if (e < -1023) {
        for (int i = 0; i < 2; ++i) {
            double q = v[i] / big;
            add_exact(&sum, &err1, q * q);
        }
        return big * sqrt(sum - 1.0 + err1);
    }
    double scale = ldexp(1.0, -e);
    for (int i = 0; i < 2; ++i) {
        double s = v[i] * scale, t = s * split;
        double hi = t - (t - s), lo = s - hi;
        add_exact(&sum, &err1, hi * hi);
        add_exact(&sum, &err2, 2.0 * hi * lo);
        err3 += lo * lo;
    }
    double h = sqrt(sum - 1.0 + (err1 + err2 + err3));
    double t = h * split;
    double hi = t - (t - h), lo = h - hi;
    add_exact(&sum, &err1, -hi * hi);
    add_exact(&sum, &err2, -2.0 * hi * lo);
    add_exact(&sum, &err3, -lo * lo);
    double r = sum - 1.0 + (err1 + err2 + err3);
    return (h + r / (2.0 * h)) / scale;
}

/* Python's float modulo a % b (the sign of b). */
static double py_mod(double a, double b)
{
    double m = fmod(a, b);
    if (m != 0.0) {
        if ((b < 0) != (m < 0)) m += b;
    } else {
        m = copysign(0.0, b);
    }
    return m;
}

double wrap_angle(double a)
{
    double w = PI - py_mod(PI - a, 2.0 * PI);
    return w <= -PI ? w + 2.0 * PI : w; /* the modulo can round up to exactly 2 pi */
}

double turn_radius(double airspeed, double wind_speed, double bank, double g)
{
    return airspeed * (airspeed + fabs(wind_speed)) / (g * tan(bank));
}

void turn_geometry(const double p_prev[2], const double p_wp[2], const double p_next[2], int fly_over,
                   double radius, GuidTurn *out)
{
    double ax = p_wp[0] - p_prev[0], ay = p_wp[1] - p_prev[1];
    double bx = p_next[0] - p_wp[0], by = p_next[1] - p_wp[1];
    double angle = wrap_angle(atan2(by, bx) - atan2(ay, ax));
    out->angle = angle;
    if (fly_over || fabs(angle) > GUID_FLYBY_MAX_TURN) {
        out->radius = radius;
        out->anticipation = 0.0;
        out->fly_by = 0;
        out->passing_distance = 0.0;
        return;
    }
    double half = 0.5 * fabs(angle);
    double d = radius * tan(half);
    double d_max = 0.5 * py_min(py_hypot(ax, ay), py_hypot(bx, by));
    if (d > d_max) { /* legs too short for the turn at the reference bank: a tighter one */
        d = d_max;
        radius = d / tan(half);
    }
    out->radius = radius;
    out->anticipation = d;
    out->fly_by = 1;
    out->passing_distance = radius * (1.0 / cos(half) - 1.0);
}

int mission_turns(const double start_n[2], const double (*waypoints_n)[3], const int *fly_over, int n_wp,
                  double radius, GuidTurn *out)
{
    for (int i = 0; i + 1 < n_wp; ++i) {
        const double *prev = i == 0 ? start_n : waypoints_n[i - 1];
        turn_geometry(prev, waypoints_n[i], waypoints_n[i + 1], fly_over ? fly_over[i] : 0, radius, &out[i]);
    }
    return n_wp > 1 ? n_wp - 1 : 0;
}

void rate_limited_response(double delta, const double *tau, int k, double gain, double rate_max, double *y,
                           double *y_dot)
{
    double mag = fabs(delta);
    double sign = copysign(1.0, delta);
    double knee = rate_max / gain; /* error below which the response is linear */
    double t_sw = (mag - knee) / rate_max;
    t_sw = t_sw > 0.0 ? t_sw : 0.0;
    for (int i = 0; i < k; ++i) {
        /* At the rate limit while the error exceeds the knee, exponential below it. */
        double err = tau[i] < t_sw ? mag - rate_max * tau[i] : (mag < knee ? mag : knee) * exp(gain * (t_sw - tau[i]));
        double g_err = gain * err;
        double rate = g_err < rate_max ? g_err : rate_max;
        y[i] = sign * (mag - err);
        y_dot[i] = sign * rate;
    }
}

/* --- the guidance ----------------------------------------------------------------------------- */

static void set_final_from_last_leg(WaypointGuidance *g)
{
    const double *a = g->n_wp > 1 ? g->wp[g->n_wp - 2] : g->leg_start;
    const double *b = g->wp[g->n_wp - 1];
    g->final_course = atan2(b[1] - a[1], b[0] - a[0]);
    g->final_z = b[2];
}

int guidance_init(WaypointGuidance *g, const double (*waypoints_n)[3], int n_wp, const GuidanceConfig *cfg,
                  const double start_n[3], double heading0, const int *fly_over, char *msg, size_t msg_size)
{
    if (msg_size) msg[0] = '\0';
    if (n_wp < 0 || n_wp > GUID_MAX_WAYPOINTS || (n_wp > 0 && waypoints_n == NULL)) {
        if (msg_size)
            snprintf(msg, msg_size, "guidance: %d waypoints%s; allowed 0 .. %d", n_wp,
                     n_wp > 0 && waypoints_n == NULL ? " without their coordinates" : "", GUID_MAX_WAYPOINTS);
        return -1;
    }
    memset(g, 0, sizeof *g);
    g->cfg = *cfg;
    g->n_wp = n_wp;
    for (int i = 0; i < n_wp; ++i) {
        for (int j = 0; j < 3; ++j) g->wp[i][j] = waypoints_n[i][j];
        g->fly_over[i] = fly_over ? (fly_over[i] != 0) : 0;
    }
    for (int j = 0; j < 3; ++j) g->start[j] = g->leg_start[j] = start_n[j];
    g->index = 0;
    g->complete = n_wp == 0;
    g->final_course = heading0;
    g->final_z = start_n[2];
    g->has_arc = 0;
    g->wind_speed = 0.0;
    /* Bandwidths and rate limits of the heading and altitude reference responses. */
    g->resp_gain[0] = cfg->heading_gain;
    g->resp_gain[1] = cfg->altitude_gain;
    g->resp_rate[0] = cfg->g * tan(cfg->bank_turn) / cfg->speed_cmd;
    g->resp_rate[1] = cfg->speed_cmd * sin(cfg->climb_angle_max);
    g->rate_max = cfg->g * tan(cfg->bank_ref_max) / cfg->speed_cmd;
    if (n_wp) set_final_from_last_leg(g);
    return 0;
}

/* The turn at waypoint i for the current wind (WaypointGuidance.turn); 0 for the last waypoint. */
static int turn_at(const WaypointGuidance *g, int i, GuidTurn *t)
{
    if (i + 1 >= g->n_wp) return 0;
    const double *prev = i == 0 ? g->start : g->wp[i - 1];
    const GuidanceConfig *c = &g->cfg;
    double radius = turn_radius(c->speed_cmd, g->wind_speed, c->bank_turn, c->g);
    turn_geometry(prev, g->wp[i], g->wp[i + 1], g->fly_over[i], radius, t);
    return 1;
}

/* Unit direction (north, east) and length (m) of leg i, ending at waypoint i. */
static void leg(const WaypointGuidance *g, int i, double *tx, double *ty, double *len)
{
    const double *a = i == 0 ? g->start : g->wp[i - 1];
    double lx = g->wp[i][0] - a[0], ly = g->wp[i][1] - a[1];
    double ln = py_max(py_hypot(lx, ly), 1e-9);
    *tx = lx / ln;
    *ty = ly / ln;
    if (len) *len = ln;
}

/* Enter the fly-by arc of waypoint i (unless the aircraft is far off its leg). */
static void start_arc(WaypointGuidance *g, int i, const GuidTurn *t, double e_line)
{
    if (t->angle == 0.0 || fabs(e_line) > 0.5 * t->radius) {
        g->has_arc = 0;
        return;
    }
    double tx, ty, ux, uy;
    leg(g, i, &tx, &ty, NULL);
    leg(g, i + 1, &ux, &uy, NULL);
    double sgn = t->angle > 0 ? 1.0 : -1.0;
    double wx = g->wp[i][0], wy = g->wp[i][1];
    double ex = wx - t->anticipation * tx, ey = wy - t->anticipation * ty; /* the arc's entry point */
    g->has_arc = 1;
    g->arc.centre[0] = ex - sgn * t->radius * ty; /* right normal is (-ty, tx) */
    g->arc.centre[1] = ey + sgn * t->radius * tx;
    g->arc.radius = t->radius;
    g->arc.direction = sgn;
    g->arc.exit[0] = wx + t->anticipation * ux;
    g->arc.exit[1] = wy + t->anticipation * uy;
    g->arc.course_out = atan2(uy, ux);
}

/* Course of the active path (leg or arc) at the position (rad) and the cross-track error (m). */
static void path_here(const WaypointGuidance *g, const double p_n[3], double *chi, double *e)
{
    double px = p_n[0], py = p_n[1];
    if (g->complete) {
        *chi = g->final_course;
        *e = 0.0;
        return;
    }
    if (g->has_arc) {
        double rx = px - g->arc.centre[0], ry = py - g->arc.centre[1];
        double sgn = g->arc.direction;
        /* Tangent of the arc through the position's radial; inside the arc is right of a right turn. */
        *chi = atan2(ry, rx) + sgn * 0.5 * PI;
        *e = sgn * (g->arc.radius - py_hypot(rx, ry));
        return;
    }
    double tx, ty;
    leg(g, g->index, &tx, &ty, NULL);
    *chi = atan2(ty, tx);
    *e = (px - g->leg_start[0]) * -ty + (py - g->leg_start[1]) * tx;
}

/* WaypointGuidance._far_off: farther than this from its leg (m), the aircraft does not pass the
 * active waypoint (half the radius of the reference turn in the present wind). */
static double far_off(const WaypointGuidance *g)
{
    const GuidanceConfig *c = &g->cfg;
    return 0.5 * turn_radius(c->speed_cmd, g->wind_speed, c->bank_turn, c->g);
}

int guidance_direct_to(const WaypointGuidance *g, const double p_n[3])
{
    if (g->complete || g->has_arc) return 0;
    int i = g->index;
    double tx, ty;
    leg(g, i, &tx, &ty, NULL);
    double px = p_n[0], py = p_n[1];
    double to_go = (g->wp[i][0] - px) * tx + (g->wp[i][1] - py) * ty;
    GuidTurn t;
    int has_turn = turn_at(g, i, &t);
    int at = to_go <= (has_turn && t.fly_by ? t.anticipation : 0.0);
    double chi, e;
    path_here(g, p_n, &chi, &e);
    return at && fabs(e) > far_off(g);
}

void guidance_update(WaypointGuidance *g, const double p_n[3], const double *wind_n)
{
    g->wind_speed = wind_n == NULL ? 0.0 : py_hypot(wind_n[0], wind_n[1]);
    double px = p_n[0], py = p_n[1];
    while (!g->complete) {
        if (g->has_arc) {
            const GuidArc *arc = &g->arc;
            double cx = arc->centre[0], cy = arc->centre[1];
            double ux = cos(arc->course_out), uy = sin(arc->course_out);
            int past_exit = (px - arc->exit[0]) * ux + (py - arc->exit[1]) * uy >= 0.0;
            int lost = fabs(py_hypot(px - cx, py - cy) - arc->radius) > arc->radius;
            if (!(past_exit || lost)) break;
            g->has_arc = 0;
            continue;
        }
        int i = g->index;
        double wx = g->wp[i][0], wy = g->wp[i][1], tx, ty;
        leg(g, i, &tx, &ty, NULL);
        double to_go = (wx - px) * tx + (wy - py) * ty;
        GuidTurn t;
        int has_turn = turn_at(g, i, &t);
        double chi, e;
        path_here(g, p_n, &chi, &e); /* no arc yet: the leg's cross-track */
        if (has_turn && t.fly_by) {
            if (to_go > t.anticipation || fabs(e) > far_off(g)) break;
            start_arc(g, i, &t, e);
        } else {
            int arrived = py_hypot(px - wx, py - wy) <= g->cfg.acceptance_radius;
            if (!(arrived || (to_go <= 0.0 && fabs(e) <= far_off(g)))) break;
        }
        for (int j = 0; j < 3; ++j) g->leg_start[j] = g->wp[i][j];
        g->index += 1;
        if (g->index >= g->n_wp) g->complete = 1;
    }
}

void guidance_commands(const WaypointGuidance *g, const double p_n[3], const double v_n[3], double psi,
                       double *psi_cmd, double *z_target, double *cross_track)
{
    double chi_path, e;
    path_here(g, p_n, &chi_path, &e);
    double chi_cmd;
    if (guidance_direct_to(g, p_n)) /* straight to the waypoint; the cross-track is still the leg's */
        chi_cmd = atan2(g->wp[g->index][1] - p_n[1], g->wp[g->index][0] - p_n[0]);
    else
        chi_cmd = !g->complete ? chi_path - atan(e / g->cfg.los_distance) : chi_path;
    double z_t = g->complete ? g->final_z : g->wp[g->index][2];
    double ground = py_hypot(v_n[0], v_n[1]);
    double crab = ground > 1.0 ? wrap_angle(atan2(v_n[1], v_n[0]) - psi) : 0.0;
    crab = py_min(py_max(crab, -GUID_CRAB_MAX), GUID_CRAB_MAX);
    if (psi_cmd) *psi_cmd = wrap_angle(chi_cmd - crab);
    if (z_target) *z_target = z_t;
    if (cross_track) *cross_track = e;
}

/* The path ahead of the position as segments: lengths (m) and curvatures (1/m, + right); returns
 * their number (at most 2 n_wp + 2). */
static int segments(const WaypointGuidance *g, const double p_n[3], double length, double *lengths, double *curv)
{
    int n = 0;
    if (g->complete) {
        lengths[0] = INFINITY;
        curv[0] = 0.0;
        return 1;
    }
    double px = p_n[0], py = p_n[1], to_wp;
    int k = g->index;
    double total = 0.0; /* Python's sum(lengths), in the same order */
    if (g->has_arc) {
        const GuidArc *arc = &g->arc;
        double chi, e;
        path_here(g, p_n, &chi, &e);
        double rest = py_max(0.0, arc->direction * wrap_angle(arc->course_out - chi));
        lengths[n] = arc->radius * rest;
        curv[n++] = arc->direction / arc->radius;
        total = lengths[0];
        to_wp = py_hypot(g->wp[k][0] - arc->exit[0], g->wp[k][1] - arc->exit[1]);
    } else {
        double tx, ty;
        leg(g, k, &tx, &ty, NULL);
        to_wp = (g->wp[k][0] - px) * tx + (g->wp[k][1] - py) * ty;
    }
    while (total < length) {
        GuidTurn t;
        if (!turn_at(g, k, &t)) break; /* the last waypoint: its leg's course is held beyond it */
        lengths[n] = py_max(to_wp - t.anticipation, 0.0);
        curv[n] = 0.0;
        total += lengths[n++];
        if (t.angle != 0.0) {
            lengths[n] = t.radius * fabs(t.angle);
            curv[n] = copysign(1.0 / t.radius, t.angle);
            total += lengths[n++];
        }
        k += 1;
        double tx, ty, len;
        leg(g, k, &tx, &ty, &len);
        to_wp = len - t.anticipation;
    }
    lengths[n] = INFINITY;
    curv[n++] = 0.0;
    return n;
}

/* Ground speed (m/s) and crab angle (rad, heading minus course) on course chi in the wind (wn, we). */
static void wind_triangle(double chi, double airspeed, double wn, double we, double *v_g, double *crab)
{
    const double sin_crab_max = sin(GUID_CRAB_MAX);
    double c = cos(chi), s = sin(chi);
    double along = wn * c + we * s, cross = -wn * s + we * c;
    double ratio = cross * (1.0 / airspeed);
    ratio = ratio > -sin_crab_max ? ratio : -sin_crab_max;
    ratio = ratio < sin_crab_max ? ratio : sin_crab_max;
    /* The heading points into the cross wind; the progress along the path is at least 1 m/s. */
    double vg = along + airspeed * sqrt(1.0 - ratio * ratio);
    *v_g = vg > 1.0 ? vg : 1.0;
    *crab = -asin(ratio);
}

/* The course of the segmented path at distance s (m) and its curvature (1/m); the segment is the
 * last one that starts at or before s (numpy searchsorted, side "right"). */
static double course_at(int n, const double *s_start, const double *chi_start, const double *kap, double s,
                        double *k_out)
{
    int j = 0;
    for (int i = 1; i < n; ++i)
        if (s_start[i] <= s) j = i;
    *k_out = kap[j];
    return chi_start[j] + kap[j] * (s - s_start[j]);
}

int guidance_path_ahead(const WaypointGuidance *g, const double p_n[3], const double v_n[3], const double *tau,
                        int k, const double *wind_n, double *heading_change, double *turn_rate)
{
    if (k < 1) return 1; /* no nodes (the Python needs one: tau[-1]) */
    double V = g->cfg.speed_cmd;
    double chi0, e0, v_g0, crab0;
    path_here(g, p_n, &chi0, &e0);
    if (wind_n == NULL) {
        v_g0 = py_max(py_hypot(v_n[0], v_n[1]), 1.0);
        crab0 = 0.0;
    } else {
        wind_triangle(chi0, V, wind_n[0], wind_n[1], &v_g0, &crab0);
    }
    if (guidance_direct_to(g, p_n)) { /* straight to the waypoint */
        for (int i = 0; i < k; ++i) heading_change[i] = turn_rate[i] = 0.0;
        return 1;
    }
    /* Far enough for the fastest ground speed of the horizon (a tail wind after a turn). */
    double reach = (v_g0 + (wind_n == NULL ? 0.0 : 2.0 * py_hypot(wind_n[0], wind_n[1]))) * tau[k - 1] + 1.0;
    double lens[GUID_MAX_SEGMENTS], kap[GUID_MAX_SEGMENTS], s_start[GUID_MAX_SEGMENTS], chi_start[GUID_MAX_SEGMENTS];
    int n = segments(g, p_n, reach, lens, kap);
    if (lens[0] >= reach) { /* straight beyond the horizon (most samples): nothing changes */
        for (int i = 0; i < k; ++i) heading_change[i] = turn_rate[i] = 0.0;
        return 1;
    }
    double s_sum = 0.0, chi_sum = 0.0;
    s_start[0] = 0.0;
    chi_start[0] = chi0 + 0.0;
    for (int j = 1; j < n; ++j) {
        s_sum += lens[j - 1];
        chi_sum += kap[j - 1] * lens[j - 1];
        s_start[j] = s_sum;
        chi_start[j] = chi0 + chi_sum;
    }
    double kk;
    if (wind_n == NULL) {
        for (int i = 0; i < k; ++i) {
            double chi = course_at(n, s_start, chi_start, kap, v_g0 * tau[i], &kk);
            heading_change[i] = chi - chi0;
            turn_rate[i] = kk * v_g0;
        }
        return 0;
    }
    /* Distance at the ground speed of the course at the start of each step, from a first guess at the
     * present ground speed (one refinement: the course is piecewise smooth). */
    double wn = wind_n[0], we = wind_n[1], s = 0.0;
    for (int i = 0; i < k; ++i) {
        double chi_begin = i == 0 ? chi0 : course_at(n, s_start, chi_start, kap, v_g0 * tau[i - 1], &kk);
        double v_g, crab;
        wind_triangle(chi_begin, V, wn, we, &v_g, &crab);
        double dt = tau[i] - (i == 0 ? 0.0 : tau[i - 1]);
        s += v_g * dt;
        double chi = course_at(n, s_start, chi_start, kap, s, &kk);
        wind_triangle(chi, V, wn, we, &v_g, &crab);
        heading_change[i] = (chi - chi0) + (crab - crab0);
        turn_rate[i] = kk * v_g;
    }
    return 0;
}

void guidance_references(const WaypointGuidance *g, const double x0[12], double psi_cmd, double z_target,
                         const double *tau, int k, const double *heading_change, const double *turn_rate,
                         const double *speed, double *ref)
{
    const GuidanceConfig *c = &g->cfg;
    double V = speed == NULL ? c->speed_cmd : *speed;
    double d_psi_cmd = wrap_angle(psi_cmd - x0[8]);
    double d_z = z_target - x0[2];
    double rate_max = g->rate_max;
    for (int i = 0; i < k; ++i) {
        double dpsi, psi_dot, dz, z_dot;
        rate_limited_response(d_psi_cmd, tau + i, 1, g->resp_gain[0], g->resp_rate[0], &dpsi, &psi_dot);
        rate_limited_response(d_z, tau + i, 1, g->resp_gain[1], g->resp_rate[1], &dz, &z_dot);
        if (heading_change != NULL && turn_rate != NULL) {
            dpsi = dpsi + heading_change[i];
            psi_dot = psi_dot + turn_rate[i];
            psi_dot = psi_dot > -rate_max ? psi_dot : -rate_max; /* numpy clip: max, then min */
            psi_dot = psi_dot < rate_max ? psi_dot : rate_max;
        }
        double *r = ref + 12 * i;
        for (int j = 0; j < 12; ++j) r[j] = 0.0;
        r[2] = x0[2] + dz;
        r[3] = V;
        double phi = atan(psi_dot * (V / c->g));
        double sz = z_dot * (-1.0 / V);
        sz = sz > -1.0 ? sz : -1.0;
        sz = sz < 1.0 ? sz : 1.0;
        double theta = asin(sz);
        r[6] = phi;
        r[7] = theta;
        r[8] = x0[8] + dpsi;
        /* Body rates of a coordinated turn at the reference turn rate. */
        double r_turn = psi_dot * cos(theta);
        r[10] = r_turn * sin(phi);
        r[11] = r_turn * cos(phi);
    }
}

/* --- state ------------------------------------------------------------------------------------ */

void guidance_get_state(const WaypointGuidance *g, double s[GUID_STATE_LEN])
{
    for (int i = 0; i < GUID_STATE_LEN; ++i) s[i] = 0.0;
    s[GUID_S_INDEX] = g->index;
    for (int j = 0; j < 3; ++j) {
        s[GUID_S_START + j] = g->start[j];
        s[GUID_S_LEG_START + j] = g->leg_start[j];
    }
    s[GUID_S_COMPLETE] = g->complete ? 1.0 : 0.0;
    s[GUID_S_FINAL_COURSE] = g->final_course;
    s[GUID_S_FINAL_Z] = g->final_z;
    s[GUID_S_HAS_ARC] = g->has_arc ? 1.0 : 0.0;
    if (g->has_arc) {
        s[GUID_S_ARC_CENTRE] = g->arc.centre[0];
        s[GUID_S_ARC_CENTRE + 1] = g->arc.centre[1];
        s[GUID_S_ARC_RADIUS] = g->arc.radius;
        s[GUID_S_ARC_DIRECTION] = g->arc.direction;
        s[GUID_S_ARC_EXIT] = g->arc.exit[0];
        s[GUID_S_ARC_EXIT + 1] = g->arc.exit[1];
        s[GUID_S_ARC_COURSE_OUT] = g->arc.course_out;
    }
    s[GUID_S_WIND_SPEED] = g->wind_speed;
    s[GUID_S_N_WP] = g->n_wp;
}

static const char *const state_field[GUID_STATE_LEN] = {
    "index", "start[0]", "start[1]", "start[2]", "leg_start[0]", "leg_start[1]", "leg_start[2]", "complete",
    "final_course", "final_z", "arc", "arc.centre[0]", "arc.centre[1]", "arc.radius", "arc.direction",
    "arc.exit[0]", "arc.exit[1]", "arc.course_out", "wind_speed", "waypoint count"};

int guidance_set_state(WaypointGuidance *g, const double s[GUID_STATE_LEN], char *msg, size_t msg_size)
{
    const char *why = NULL;
    int bad = -1;
    for (int i = 0; i < GUID_STATE_LEN && bad < 0; ++i)
        if (!isfinite(s[i])) bad = i, why = "a finite number";
    if (bad < 0 && s[GUID_S_N_WP] != g->n_wp) bad = GUID_S_N_WP, why = "the guidance's own waypoint count";
    if (bad < 0 && (s[GUID_S_INDEX] != floor(s[GUID_S_INDEX]) || s[GUID_S_INDEX] < 0 || s[GUID_S_INDEX] > g->n_wp))
        bad = GUID_S_INDEX, why = "an integer from 0 to the number of waypoints";
    if (bad < 0 && s[GUID_S_COMPLETE] != 0.0 && s[GUID_S_COMPLETE] != 1.0) bad = GUID_S_COMPLETE, why = "0 or 1";
    if (bad < 0 && s[GUID_S_COMPLETE] == 0.0 && s[GUID_S_INDEX] >= g->n_wp)
        bad = GUID_S_INDEX, why = "below the number of waypoints while the mission is not complete";
    if (bad < 0 && s[GUID_S_HAS_ARC] != 0.0 && s[GUID_S_HAS_ARC] != 1.0) bad = GUID_S_HAS_ARC, why = "0 or 1";
    if (bad < 0 && s[GUID_S_HAS_ARC] == 1.0 && !(s[GUID_S_ARC_RADIUS] > 0.0)) bad = GUID_S_ARC_RADIUS, why = "> 0";
    if (bad < 0 && s[GUID_S_HAS_ARC] == 1.0 && fabs(s[GUID_S_ARC_DIRECTION]) != 1.0)
        bad = GUID_S_ARC_DIRECTION, why = "+1 or -1";
    if (bad < 0 && s[GUID_S_WIND_SPEED] < 0.0) bad = GUID_S_WIND_SPEED, why = ">= 0";
    if (bad >= 0) {
        if (msg_size)
            snprintf(msg, msg_size, "guidance state: %s = %.17g; allowed: %s", state_field[bad], s[bad], why);
        return -1;
    }
    if (msg_size) msg[0] = '\0';
    g->index = (int)s[GUID_S_INDEX];
    for (int j = 0; j < 3; ++j) {
        g->start[j] = s[GUID_S_START + j];
        g->leg_start[j] = s[GUID_S_LEG_START + j];
    }
    g->complete = s[GUID_S_COMPLETE] == 1.0;
    g->final_course = s[GUID_S_FINAL_COURSE];
    g->final_z = s[GUID_S_FINAL_Z];
    g->has_arc = s[GUID_S_HAS_ARC] == 1.0;
    memset(&g->arc, 0, sizeof g->arc);
    if (g->has_arc) {
        g->arc.centre[0] = s[GUID_S_ARC_CENTRE];
        g->arc.centre[1] = s[GUID_S_ARC_CENTRE + 1];
        g->arc.radius = s[GUID_S_ARC_RADIUS];
        g->arc.direction = s[GUID_S_ARC_DIRECTION];
        g->arc.exit[0] = s[GUID_S_ARC_EXIT];
        g->arc.exit[1] = s[GUID_S_ARC_EXIT + 1];
        g->arc.course_out = s[GUID_S_ARC_COURSE_OUT];
    }
    g->wind_speed = s[GUID_S_WIND_SPEED];
    return 0;
}
