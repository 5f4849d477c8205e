/* gate.c - see gate.h. The order of every operation follows fmu_src/mpc/gate.py. */
#include "gate.h"

#include <math.h>
#include <stdio.h>
#include <string.h>

#include "pyrepr.h"

#define PI 3.141592653589793

const char *const gate_state_names[GATE_N_X] = {"p_n_x", "p_n_y", "p_n_z", "v_b_x", "v_b_y", "v_b_z",
                                                "phi", "theta", "psi", "omega_b_x", "omega_b_y", "omega_b_z"};
const char *const gate_state_units[GATE_N_X] = {"m", "m", "m", "m/s", "m/s", "m/s",
                                                "rad", "rad", "rad", "rad/s", "rad/s", "rad/s"};
const double gate_state_min[GATE_N_X] = {-1e7, -1e7, -1e7, -1e3, -1e3, -1e3,
                                         -PI, -PI / 2, -2 * PI, -100.0, -100.0, -100.0};
const double gate_state_max[GATE_N_X] = {1e7, 1e7, 1e7, 1e3, 1e3, 1e3, PI, PI / 2, 2 * PI, 100.0, 100.0, 100.0};

static double py_max(double a, double b) { return b > a ? b : a; }
static double py_min(double a, double b) { return b < a ? b : a; }

/* Append printf text at *used of buf (size bytes), truncating. */
static void put(char *buf, size_t size, size_t *used, const char *text)
{
    if (*used + 1 >= size) return;
    int w = snprintf(buf + *used, size - *used, "%s", text);
    if (w > 0) *used += (size_t)w < size - *used ? (size_t)w : size - *used - 1;
}

int measurement_problem(const double x[GATE_N_X], char *msg, size_t msg_size)
{
    char r[32];
    if (msg_size) msg[0] = '\0';
    int n_bad = 0;
    for (int i = 0; i < GATE_N_X; ++i) n_bad += !isfinite(x[i]);
    if (n_bad) {
        size_t used = 0;
        put(msg, msg_size, &used, "non-finite input(s) [");
        for (int i = 0, first = 1; i < GATE_N_X; ++i) {
            if (isfinite(x[i])) continue;
            put(msg, msg_size, &used, first ? "'" : ", '");
            put(msg, msg_size, &used, gate_state_names[i]);
            put(msg, msg_size, &used, "'");
            first = 0;
        }
        put(msg, msg_size, &used, "]");
        return 1;
    }
    for (int i = 0; i < GATE_N_X; ++i) {
        if (x[i] < gate_state_min[i] || x[i] > gate_state_max[i]) {
            if (msg_size)
                snprintf(msg, msg_size, "out-of-envelope input %s = %s %s (allowed [%g, %g])", gate_state_names[i],
                         py_float_repr(x[i], r), gate_state_units[i], gate_state_min[i], gate_state_max[i]);
            return 1;
        }
    }
    if (fabs(cos(x[7])) < GATE_COS_THETA_MIN) {
        char c[32];
        if (msg_size)
            snprintf(msg, msg_size,
                     "out-of-envelope input theta = %s rad: the Euler kinematics are singular there "
                     "(|cos(theta)| must be at least %s)",
                     py_float_repr(x[7], r), py_float_repr(GATE_COS_THETA_MIN, c));
        return 1;
    }
    return 0;
}

void gate_reset(MeasurementGate *gate)
{
    gate->has_ref = 0;
    memset(gate->ref_x, 0, sizeof gate->ref_x);
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) gate->ref_R[i][j] = i == j ? 1.0 : 0.0;
    memset(gate->ref_v_n, 0, sizeof gate->ref_v_n);
    gate->ref_t = 0.0;
    gate->trusted = 0;
    gate->held = 0;
    gate->turn = gate->last_w = gate->last_t = 0.0;
    gate->has_prev = 0;
    memset(gate->prev_x, 0, sizeof gate->prev_x);
    gate->prev_t = 0.0;
}

void gate_init(MeasurementGate *gate, const Airframe *af, int max_hold)
{
    memset(gate, 0, sizeof *gate);
    gate->mass = af->mass;
    double f_max = fabs(af->u_min[0]);
    for (int i = 1; i < 6; ++i) { /* np.max over |u_min[:3]| then |u_max[:3]| */
        double v = fabs(i < 3 ? af->u_min[i] : af->u_max[i - 3]);
        if (v > f_max) f_max = v;
    }
    gate->f_max = f_max;
    gate->g = af->g;
    gate->half_rho_cda = 0.5 * af->rho * py_max(py_max(af->CdA_x, af->CdA_y), af->CdA_z);
    const double J[3] = {af->J_xx, af->J_yy, af->J_zz};
    double alpha0 = 0.0;
    for (int i = 0; i < 3; ++i) {
        double lo = fabs(af->u_min[3 + i]), hi = fabs(af->u_max[3 + i]);
        double m_max = hi > lo ? hi : lo;
        gate->axes[i][0] = m_max;
        gate->axes[i][1] = fabs(J[(i + 1) % 3] - J[(i + 2) % 3]); /* |J_yy - J_zz|, |J_zz - J_xx|, |J_xx - J_yy| */
        gate->axes[i][2] = J[i];
        double a = m_max / J[i];
        if (i == 0 || a > alpha0) alpha0 = a;
    }
    gate->alpha0 = alpha0;
    double j_min = J[0];
    for (int i = 0; i < 3; ++i) {
        double J_other = sqrt(J[(i + 1) % 3] * J[(i + 2) % 3]);
        gate->gyro[i] = gate->axes[i][1] / (J[i] * J_other);
        if (J[i] < j_min) j_min = J[i];
    }
    const double mx = gate->axes[0][0], my = gate->axes[1][0], mz = gate->axes[2][0];
    gate->spin = 2.0 * sqrt(mx * mx + my * my + mz * mz) / sqrt(2.0 * j_min);
    gate->max_hold = max_hold > 0 ? max_hold : 0;
    for (int i = 0; i < 3; ++i) {
        gate->floor[i] = GATE_FLOOR_POSITION;
        gate->floor[3 + i] = GATE_FLOOR_VELOCITY;
        gate->floor[6 + i] = GATE_FLOOR_ATTITUDE;
        gate->floor[9 + i] = GATE_FLOOR_RATE;
    }
    gate_reset(gate);
}

static double norm3(const double *v) { return sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]); }

void matvec3_numpy(double R[3][3], const double v[3], double out[3])
{
    for (int i = 0; i < 3; ++i) out[i] = fma(R[i][2], v[2], fma(R[i][0], v[0], R[i][1] * v[1]));
}

static void take(MeasurementGate *gate, double t, const double *x, double R[3][3], const double *v_n, int trusted)
{
    memcpy(gate->ref_x, x, sizeof gate->ref_x);
    for (int i = 0; i < 3; ++i) /* (a memcpy of the decayed R[3][3] is a false -Wstringop-overflow at -O3) */
        for (int j = 0; j < 3; ++j) gate->ref_R[i][j] = R[i][j];
    memcpy(gate->ref_v_n, v_n, sizeof gate->ref_v_n);
    gate->has_ref = 1;
    gate->ref_t = t;
    gate->trusted = trusted;
    gate->held = 0;
    gate->turn = 0.0;
    gate->last_w = norm3(x + 9);
    gate->last_t = t;
    if (!trusted) gate->has_prev = 0; /* a believed jump or a first measurement: no hypothesis before it */
}

/* MeasurementGate._inconsistency: 1 with `why` when a quantity is beyond its bound; *rates_ok and
 * *turn as the Python's second and third results. With has_bound the bounds are those of t_bound (the
 * turn from the reference's own rates), the prediction that of t_now. */
static int inconsistency(const MeasurementGate *gate, const double *xs, double R[3][3], const double *vn,
                         double t_now, int has_bound, double t_bound, int *rates_ok, double *turn_out, char *why,
                         size_t why_size)
{
    const double *ref = gate->ref_x, *vr = gate->ref_v_n;
    double t = t_now - gate->ref_t;
    double tb = has_bound ? t_bound - gate->ref_t : t;
    *rates_ok = 0;
    *turn_out = 0.0;
    /* Velocity: twice the largest force, gravity, and the largest drag at the speeds reachable. */
    double a_f = 2.0 * gate->f_max / gate->mass + gate->g;
    double speed = sqrt(pow(vr[0], 2.0) + pow(vr[1], 2.0) + pow(vr[2], 2.0)) + GATE_FLOOR_VELOCITY + a_f * tb;
    double a_max = a_f + gate->half_rho_cda * speed * speed / gate->mass;
    double tol_v = GATE_FLOOR_VELOCITY + a_max * tb;
    double tol_p = GATE_FLOOR_POSITION + GATE_FLOOR_VELOCITY * tb + 0.5 * a_max * tb * tb;
    /* Body rates from Euler's equations and the bound of the rotational energy (see gate.py). */
    double jx = gate->axes[0][2], jy = gate->axes[1][2], jz = gate->axes[2][2];
    double e0 = 0.5 * (jx * ref[9] * ref[9] + jy * ref[10] * ref[10] + jz * ref[11] * ref[11]);
    double c = gate->spin;
    double e_int = tb * (e0 + tb * (sqrt(e0) * c + c * c * tb / 3.0));
    int rate_bad = 0;
    for (int k = 0; k < 3; ++k) {
        double m = gate->axes[k][0], j = gate->axes[k][2];
        double err = xs[9 + k] - ref[9 + k], tol_w = GATE_FLOOR_RATE + (2.0 * m * tb / j + gate->gyro[k] * e_int);
        if (fabs(err) > tol_w && !rate_bad) {
            rate_bad = 1;
            snprintf(why, why_size, "%s = %.4g rad/s, %+.4g in %.3g s (allowed +-%.3g)", gate_state_names[9 + k],
                     xs[9 + k], err, t, tol_w);
        }
    }
    for (int k = 0; k < 3; ++k) {
        double err = vn[k] - vr[k];
        if (fabs(err) > tol_v) {
            snprintf(why, why_size, "NED velocity %c changed by %.4g m/s in %.3g s (allowed +-%.3g)", "NED"[k], err,
                     t, tol_v);
            return 1;
        }
    }
    for (int k = 0; k < 3; ++k) {
        double err = xs[k] - (ref[k] + vr[k] * t);
        if (fabs(err) > tol_p) {
            snprintf(why, why_size, "position %c changed by %.4g m in %.3g s (allowed +-%.3g)", "NED"[k], err, t,
                     tol_p);
            return 1;
        }
    }
    if (rate_bad) return 1;
    /* The attitude as one rotation angle, at most the integral of the angular speed (see gate.py). */
    double dt, turn0, last_w;
    if (!has_bound) {
        dt = t_now - gate->last_t;
        turn0 = gate->turn;
        last_w = gate->last_w;
    } else { /* one interval from the reference */
        dt = tb;
        turn0 = 0.0;
        last_w = sqrt(pow(ref[9], 2.0) + pow(ref[10], 2.0) + pow(ref[11], 2.0));
    }
    double w_ends = py_max(last_w, sqrt(pow(xs[9], 2.0) + pow(xs[10], 2.0) + pow(xs[11], 2.0)));
    double w_mid = w_ends + 0.5 * gate->alpha0 * dt; /* the largest rate within the interval */
    double sum = 0.0;
    for (int k = 0; k < 3; ++k)
        sum += pow((gate->axes[k][0] + gate->axes[k][1] * w_mid * w_mid) / gate->axes[k][2], 2.0);
    double alpha_turn = 2.0 * sqrt(sum);
    double turn = turn0 + w_ends * dt + 0.25 * alpha_turn * dt * dt;
    double tol_r = GATE_FLOOR_ATTITUDE + turn;
    /* trace(R_ref' R) as numpy sums the elementwise product of 9: eight in pairs, then the ninth. */
    double p[9];
    for (int i = 0; i < 9; ++i) p[i] = gate->ref_R[i / 3][i % 3] * R[i / 3][i % 3];
    double tr = ((p[0] + p[1]) + (p[2] + p[3])) + ((p[4] + p[5]) + (p[6] + p[7]));
    tr += p[8];
    double angle = acos(py_min(1.0, py_max(-1.0, 0.5 * (tr - 1.0))));
    *rates_ok = 1;
    *turn_out = turn;
    if (angle > tol_r) {
        snprintf(why, why_size,
                 "attitude (phi, theta, psi) = (%.3g, %.3g, %.3g) rad turned %.3g rad in %.3g s (allowed %.3g)", xs[6],
                 xs[7], xs[8], angle, t, tol_r);
        return 1;
    }
    return 0;
}

/* MeasurementGate._reaches_previous: whether x at t is reachable from the previous reference (while
 * it is kept), as from a fresh reference. R and v_n are those of x. */
static int reaches_previous(const MeasurementGate *gate, double t, const double *x, double R[3][3], const double *v_n)
{
    if (!gate->has_prev || !(gate->prev_t < t && t <= gate->prev_t + GATE_PREVIOUS_TIME)) return 0;
    MeasurementGate g = *gate;
    memcpy(g.ref_x, gate->prev_x, sizeof g.ref_x);
    rotation_nb(g.ref_x[6], g.ref_x[7], g.ref_x[8], g.ref_R);
    matvec3_numpy(g.ref_R, g.ref_x + 3, g.ref_v_n);
    g.ref_t = gate->prev_t;
    g.turn = 0.0;
    g.last_w = norm3(g.ref_x + 9);
    g.last_t = gate->prev_t;
    char why[8];
    int rates_ok;
    double turn;
    return !inconsistency(&g, x, R, v_n, t, 0, 0.0, &rates_ok, &turn, why, sizeof why);
}

/* Keep ref_x / ref_t (before a take) as the previous reference. */
static void keep_previous(MeasurementGate *gate, const double prev_x[GATE_N_X], double prev_t)
{
    gate->has_prev = 1;
    memcpy(gate->prev_x, prev_x, sizeof gate->prev_x);
    gate->prev_t = prev_t;
}

int gate_check(MeasurementGate *gate, double t, const double x[GATE_N_X], char *why, size_t why_size)
{
    char local[8];
    if (why_size == 0) { /* the verdict does not depend on the text */
        why = local;
        why_size = sizeof local;
    }
    why[0] = '\0';
    double R[3][3], v_n[3];
    rotation_nb(x[6], x[7], x[8], R);
    matvec3_numpy(R, x + 3, v_n);
    double dt = t - gate->ref_t;
    int bad = 0, rates_ok = 0;
    double turn = 0.0;
    if (gate->has_ref && dt > 0.0)
        bad = inconsistency(gate, x, R, v_n, t, 0, 0.0, &rates_ok, &turn, why, why_size);
    if (gate->has_ref && dt > 0.0 && !bad) {
        int held = gate->held;
        double prev_x[GATE_N_X], prev_t = gate->ref_t;
        memcpy(prev_x, gate->ref_x, sizeof prev_x);
        /* Believed after a hold only thanks to the bounds' growth over it: the reference replaced may have
         * been the truth. */
        int needed = 0;
        if (held > 0) {
            char w2[8];
            int r2;
            double t2;
            needed = inconsistency(gate, x, R, v_n, t, 1, gate->ref_t + dt / (double)(held + 1), &r2, &t2, w2,
                                   sizeof w2);
        }
        take(gate, t, x, R, v_n, 1);
        if (needed) keep_previous(gate, prev_x, prev_t);
        return GATE_ACCEPT;
    }
    if (bad && gate->trusted && reaches_previous(gate, t, x, R, v_n)) {
        double prev_x[GATE_N_X], prev_t = gate->ref_t;
        memcpy(prev_x, gate->ref_x, sizeof prev_x);
        take(gate, t, x, R, v_n, 1);
        keep_previous(gate, prev_x, prev_t);
        size_t used = strlen(why);
        put(why, why_size, &used, "; reachable from the reference before the last hold");
        return GATE_JUMP;
    }
    if (bad && gate->trusted && gate->held < gate->max_hold) {
        gate->held += 1;
        if (rates_ok) { /* its rates bound the turn up to now: the next check starts from here */
            gate->turn = turn;
            gate->last_w = norm3(x + 9);
            gate->last_t = t;
        }
        return GATE_REJECT;
    }
    take(gate, t, x, R, v_n, 0);
    return bad ? GATE_JUMP : GATE_ACCEPT;
}

int gate_plan_violation(const MeasurementGate *gate, const double *Ad, const double *Bd, const double *e,
                        const double *X, const double *U, int m, char *msg, size_t msg_size)
{
    double err[GATE_N_X];
    for (int i = 0; i < GATE_N_X; ++i) err[i] = 0.0;
    for (int s = 0; s < m; ++s) {
        const double *A = Ad + (size_t)s * 144, *B = Bd + (size_t)s * 72, *x = X + (size_t)s * 12;
        const double *u = U + (size_t)s * 6, *x1 = X + (size_t)(s + 1) * 12;
        for (int i = 0; i < GATE_N_X; ++i) {
            double ax = 0.0, bu = 0.0;
            for (int j = 0; j < 12; ++j) ax += A[i * 12 + j] * x[j];
            for (int j = 0; j < 6; ++j) bu += B[i * 6 + j] * u[j];
            double d = fabs(x1[i] - ((ax + bu) + e[s * 12 + i]));
            if (s == 0 || isnan(d) || d > err[i]) err[i] = d; /* np.max: a NaN sticks */
        }
    }
    if (msg_size) msg[0] = '\0';
    for (int i = 0; i < GATE_N_X; ++i) {
        double allowed = 0.1 * gate->floor[i];
        if (err[i] > allowed) { /* a NaN is not over, as in numpy */
            if (msg_size)
                snprintf(msg, msg_size, "the QP plan breaks the model by %.3g %s in %s (allowed %g)", err[i],
                         gate_state_units[i], gate_state_names[i], allowed);
            return 1;
        }
    }
    return 0;
}

void gate_get_state(const MeasurementGate *gate, double s[GATE_STATE_LEN])
{
    s[GATE_S_HAS_REF] = gate->has_ref ? 1.0 : 0.0;
    for (int i = 0; i < GATE_N_X; ++i) s[GATE_S_REF_X + i] = gate->has_ref ? gate->ref_x[i] : 0.0;
    for (int i = 0; i < 3; ++i) s[GATE_S_REF_V_N + i] = gate->ref_v_n[i];
    s[GATE_S_REF_T] = gate->ref_t;
    s[GATE_S_TRUSTED] = gate->trusted ? 1.0 : 0.0;
    s[GATE_S_HELD] = gate->held;
    s[GATE_S_TURN] = gate->turn;
    s[GATE_S_LAST_W] = gate->last_w;
    s[GATE_S_LAST_T] = gate->last_t;
    s[GATE_S_HAS_PREV] = gate->has_prev ? 1.0 : 0.0;
    for (int i = 0; i < GATE_N_X; ++i) s[GATE_S_PREV_X + i] = gate->has_prev ? gate->prev_x[i] : 0.0;
    s[GATE_S_PREV_T] = gate->prev_t;
}

int gate_set_state(MeasurementGate *gate, const double s[GATE_STATE_LEN], char *msg, size_t msg_size)
{
    static const char *const field[GATE_STATE_LEN] = {
        "ref_x is set", "ref_x[0]", "ref_x[1]", "ref_x[2]", "ref_x[3]", "ref_x[4]", "ref_x[5]", "ref_x[6]",
        "ref_x[7]", "ref_x[8]", "ref_x[9]", "ref_x[10]", "ref_x[11]", "ref_v_n[0]", "ref_v_n[1]", "ref_v_n[2]",
        "ref_t", "trusted", "held", "turn", "last_w", "last_t", "prev_x is set", "prev_x[0]", "prev_x[1]",
        "prev_x[2]", "prev_x[3]", "prev_x[4]", "prev_x[5]", "prev_x[6]", "prev_x[7]", "prev_x[8]", "prev_x[9]",
        "prev_x[10]", "prev_x[11]", "prev_t"};
    const char *allowed = NULL;
    int bad = -1;
    for (int i = 0; i < GATE_STATE_LEN && bad < 0; ++i)
        if (!isfinite(s[i])) bad = i, allowed = "a finite number";
    if (bad < 0 && s[GATE_S_HAS_REF] != 0.0 && s[GATE_S_HAS_REF] != 1.0) bad = GATE_S_HAS_REF, allowed = "0 or 1";
    if (bad < 0 && s[GATE_S_TRUSTED] != 0.0 && s[GATE_S_TRUSTED] != 1.0) bad = GATE_S_TRUSTED, allowed = "0 or 1";
    if (bad < 0 && s[GATE_S_HAS_PREV] != 0.0 && s[GATE_S_HAS_PREV] != 1.0) bad = GATE_S_HAS_PREV, allowed = "0 or 1";
    if (bad < 0 && (s[GATE_S_HELD] != floor(s[GATE_S_HELD]) || s[GATE_S_HELD] < 0 || s[GATE_S_HELD] > gate->max_hold))
        bad = GATE_S_HELD, allowed = "an integer from 0 to the gate's max_hold";
    if (bad < 0 && s[GATE_S_TURN] < 0.0) bad = GATE_S_TURN, allowed = ">= 0";
    if (bad < 0 && s[GATE_S_LAST_W] < 0.0) bad = GATE_S_LAST_W, allowed = ">= 0";
    if (bad >= 0) {
        if (msg_size) snprintf(msg, msg_size, "gate state: %s = %.17g; allowed: %s", field[bad], s[bad], allowed);
        return -1;
    }
    if (msg_size) msg[0] = '\0';
    gate->has_ref = s[GATE_S_HAS_REF] == 1.0;
    for (int i = 0; i < GATE_N_X; ++i) gate->ref_x[i] = gate->has_ref ? s[GATE_S_REF_X + i] : 0.0;
    if (gate->has_ref) {
        rotation_nb(gate->ref_x[6], gate->ref_x[7], gate->ref_x[8], gate->ref_R);
    } else {
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) gate->ref_R[i][j] = i == j ? 1.0 : 0.0;
    }
    for (int i = 0; i < 3; ++i) gate->ref_v_n[i] = s[GATE_S_REF_V_N + i];
    gate->ref_t = s[GATE_S_REF_T];
    gate->trusted = s[GATE_S_TRUSTED] == 1.0;
    gate->held = (int)s[GATE_S_HELD];
    gate->turn = s[GATE_S_TURN];
    gate->last_w = s[GATE_S_LAST_W];
    gate->last_t = s[GATE_S_LAST_T];
    gate->has_prev = s[GATE_S_HAS_PREV] == 1.0;
    for (int i = 0; i < GATE_N_X; ++i) gate->prev_x[i] = gate->has_prev ? s[GATE_S_PREV_X + i] : 0.0;
    gate->prev_t = s[GATE_S_PREV_T];
    return 0;
}
