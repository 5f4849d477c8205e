/* protection.c - see protection.h. The order of every operation follows fmu_src/mpc/protection.py. */
#include "protection.h"

#include <math.h>
#include <string.h>

static double py_max(double a, double b) { return b > a ? b : a; }
static double py_min(double a, double b) { return b < a ? b : a; }

const char *protection_name(int code)
{
    switch (code) {
    case PROT_AIRSPEED: return "airspeed";
    case PROT_VS: return "vs";
    case PROT_BANK: return "bank";
    case PROT_PITCH: return "pitch";
    default: return "?";
    }
}

void envelope_bounds(const EnvelopeLimits *lim, int n, const double *wind_b_x, double *lo, double *hi)
{
    const double l[4] = {lim->speed_min + PROT_PLAN_MARGIN_AIRSPEED, -lim->bank_max + PROT_PLAN_MARGIN_BANK,
                         -lim->pitch_max + PROT_PLAN_MARGIN_PITCH, -lim->vs_climb_max + PROT_PLAN_MARGIN_VS};
    const double h[4] = {lim->speed_max - PROT_PLAN_MARGIN_AIRSPEED, lim->bank_max - PROT_PLAN_MARGIN_BANK,
                         lim->pitch_max - PROT_PLAN_MARGIN_PITCH, lim->vs_descent_max - PROT_PLAN_MARGIN_VS};
    for (int i = 0; i < n; ++i) {
        for (int j = 0; j < 4; ++j) {
            lo[4 * i + j] = l[j];
            hi[4 * i + j] = h[j];
        }
        if (wind_b_x != NULL) {
            lo[4 * i] += wind_b_x[i];
            hi[4 * i] += wind_b_x[i];
        }
    }
}

void recovery_funnel(int n, const double y0[4], const double *tau, double *lo, double *hi)
{
    const double band[4] = {PROT_RECOVER_BAND_AIRSPEED + PROT_PLAN_MARGIN_AIRSPEED,
                            PROT_RECOVER_BAND_BANK + PROT_PLAN_MARGIN_BANK,
                            PROT_RECOVER_BAND_PITCH + PROT_PLAN_MARGIN_PITCH, PROT_RECOVER_BAND_VS + PROT_PLAN_MARGIN_VS};
    const double rate[4] = {PROT_FUNNEL_RATE_AIRSPEED, PROT_FUNNEL_RATE_BANK, PROT_FUNNEL_RATE_PITCH,
                            PROT_FUNNEL_RATE_VS};
    for (int i = 0; i < n; ++i) {
        for (int k = 0; k < 4; ++k) {
            double ramp = rate[k] * tau[i];
            double f_lo = (y0[k] + band[k]) + ramp, f_hi = (y0[k] - band[k]) - ramp;
            if (f_lo < lo[4 * i + k]) lo[4 * i + k] = f_lo; /* np.minimum */
            if (f_hi > hi[4 * i + k]) hi[4 * i + k] = f_hi; /* np.maximum */
        }
    }
}

void protection_init(EnvelopeProtection *p, const Airframe *af, const EnvelopeLimits *lim, double Ts)
{
    memset(p, 0, sizeof *p);
    p->af = *af;
    p->lim = *lim;
    p->Ts = Ts;
    p->J[0] = af->J_xx;
    p->J[1] = af->J_yy;
    p->J[2] = af->J_zz;
    p->full_brake[0] = af->u_max[3] / af->J_xx; /* M_x_max / J_xx */
    p->full_brake[1] = af->u_max[4] / af->J_yy; /* M_y_max / J_yy */
    p->brake[0] = PROT_BRAKING_FRACTION * p->full_brake[0];
    p->brake[1] = PROT_BRAKING_FRACTION * p->full_brake[1];
}

/* The active list: the codes in the order of their first activation (dict.fromkeys). */
typedef struct {
    int code[PROT_N];
    int n;
} Active;

static void activate(Active *a, int code)
{
    for (int i = 0; i < a->n; ++i)
        if (a->code[i] == code) return;
    a->code[a->n++] = code;
}

/* _second_order_bound: the largest acceleration of y over the next Ts after which y can still stop
 * at `limit` with the deceleration `braking`. */
static double second_order_bound(double y, double y_dot, double limit, double braking, double Ts)
{
    double c0 = limit - y - 0.5 * Ts * y_dot;
    double w_max;
    if (c0 >= 0.0)
        w_max = braking * (-0.5 * Ts + sqrt(0.25 * Ts * Ts + 2.0 * c0 / braking));
    else
        w_max = 2.0 * c0 / Ts;
    return (w_max - y_dot) / Ts;
}

/* _first_order_bound: the largest rate of y after which y is at most `limit` (inf beyond hold_limit). */
static double first_order_bound(double y, double limit, double Ts, double hold_limit)
{
    if (y > hold_limit) return INFINITY;
    return (limit - y) / Ts;
}

/* _stoppable: y can still stop at or before `limit` with the full deceleration. */
static int stoppable(double y, double y_dot, double limit, double full_braking)
{
    return y + pow(py_max(y_dot, 0.0), 2.0) / (2.0 * full_braking) <= limit;
}

static void cross(const double a[3], const double b[3], double out[3])
{
    out[0] = a[1] * b[2] - a[2] * b[1];
    out[1] = a[2] * b[0] - a[0] * b[2];
    out[2] = a[0] * b[1] - a[1] * b[0];
}

/* _limit: out[i] limited so that the rate it drives lies in [lo, hi] (the upper bound wins), within
 * the airframe's limits; returns the change. */
static double limit_input(const EnvelopeProtection *p, double out[6], int i, double rate, double gain, double lo,
                          double hi, int code, Active *active)
{
    double u_i = out[i], nu = u_i;
    if (rate > hi)
        nu = u_i + (hi - rate) / gain;
    else if (rate < lo)
        nu = u_i + (lo - rate) / gain;
    nu = py_min(py_max(nu, p->af.u_min[i]), p->af.u_max[i]);
    if (nu != u_i) {
        activate(active, code);
        out[i] = nu;
    }
    return nu - u_i;
}

/* Bank and pitch by the roll and pitching moments (_attitude); the Euler rates and accelerations. */
static void attitude(const EnvelopeProtection *p, const double x[12], double out[6], const double d_hat[6],
                     Active *active, double *phi_dot_o, double *theta_dot_o, double *phi_ddot_o,
                     double *theta_ddot_o)
{
    const EnvelopeLimits *lim = &p->lim;
    double Ts = p->Ts;
    double phi = x[6], theta = x[7];
    const double *omega = x + 9;
    double pr = omega[0], qr = omega[1], rr = omega[2];
    double sf = sin(phi), cf = cos(phi);
    double tt = tan(theta), ct = cos(theta);
    const double *J = p->J;
    double Jw[3] = {J[0] * omega[0], J[1] * omega[1], J[2] * omega[2]}, gyro[3], om_dot[3];
    cross(omega, Jw, gyro);
    for (int k = 0; k < 3; ++k) om_dot[k] = (out[3 + k] + d_hat[3 + k] - gyro[k]) / J[k];
    double phi_dot = pr + (qr * sf + rr * cf) * tt;
    double theta_dot = qr * cf - rr * sf;
    double phi_ddot = om_dot[0] + (om_dot[1] * sf + om_dot[2] * cf) * tt + (qr * cf - rr * sf) * phi_dot * tt
                      + (qr * sf + rr * cf) * theta_dot / (ct * ct);
    double theta_ddot = om_dot[1] * cf - om_dot[2] * sf - (qr * sf + rr * cf) * phi_dot;
    double lim_b = lim->bank_max - PROT_COMMAND_MARGIN_BANK;
    double hi = INFINITY, lo = INFINITY;
    double band = lim->bank_max + PROT_RECOVER_BAND_BANK;
    if (stoppable(phi, phi_dot, band, p->full_brake[0]))
        hi = second_order_bound(phi, phi_dot, lim_b, p->brake[0], Ts);
    if (stoppable(-phi, -phi_dot, band, p->full_brake[0]))
        lo = second_order_bound(-phi, -phi_dot, lim_b, p->brake[0], Ts);
    phi_ddot += limit_input(p, out, 3, phi_ddot, 1.0 / J[0], -lo, hi, PROT_BANK, active) / J[0];
    if (fabs(cf) >= PROT_MIN_PITCH_AUTHORITY) {
        double lim_p = lim->pitch_max - PROT_COMMAND_MARGIN_PITCH;
        double brake = p->full_brake[1] * fabs(cf);
        hi = lo = INFINITY;
        band = lim->pitch_max + PROT_RECOVER_BAND_PITCH;
        if (stoppable(theta, theta_dot, band, brake))
            hi = second_order_bound(theta, theta_dot, lim_p, p->brake[1], Ts);
        if (stoppable(-theta, -theta_dot, band, brake))
            lo = second_order_bound(-theta, -theta_dot, lim_p, p->brake[1], Ts);
        theta_ddot += limit_input(p, out, 4, theta_ddot, cf / J[1], -lo, hi, PROT_PITCH, active) * cf / J[1];
    }
    *phi_dot_o = phi_dot;
    *theta_dot_o = theta_dot;
    *phi_ddot_o = phi_ddot;
    *theta_ddot_o = theta_ddot;
}

/* plant/dynamics.py drag_force_b: quadratic drag on the air-relative velocity, body axes, N. The same
 * terms as rigid_body.c's drag, which is static there (no gust here). */
static void drag_force_b(const double v_b[3], double R[3][3], const Airframe *af, const double *wind_n, double d[3])
{
    double u = v_b[0], v = v_b[1], w = v_b[2];
    if (wind_n != NULL) { /* air-relative velocity v_b - R_nb^T wind_n */
        double wn = wind_n[0], we = wind_n[1], wd = wind_n[2];
        u -= R[0][0] * wn + R[1][0] * we + R[2][0] * wd;
        v -= R[0][1] * wn + R[1][1] * we + R[2][1] * wd;
        w -= R[0][2] * wn + R[1][2] * we + R[2][2] * wd;
    }
    double k = -0.5 * af->rho * sqrt(u * u + v * v + w * w);
    d[0] = k * af->CdA_x * u;
    d[1] = k * af->CdA_y * v;
    d[2] = k * af->CdA_z * w;
}

static double dot3(const double *a, const double *b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }

/* Airspeed by the thrust (out[0]) and vertical speed by the normal force (out[2]), in place (_forces). */
static void forces(const EnvelopeProtection *p, const double x[12], const double euler[3], double out[6],
                   const double *wind_n, const double d_hat[6], Active *active)
{
    const Airframe *af = &p->af;
    const EnvelopeLimits *lim = &p->lim;
    double Ts = p->Ts;
    const double *v_b = x + 3;
    double R[3][3], R_now[3][3];
    rotation_nb(euler[0], euler[1], euler[2], R);
    rotation_nb(x[6], x[7], x[8], R_now);
    double g_b[3] = {af->g * R[2][0], af->g * R[2][1], af->g * R[2][2]}; /* gravity in body axes, m/s^2 */
    /* The measured airspeed (against the wind given) and vertical speed over ground. */
    double v_a[3] = {v_b[0], v_b[1], v_b[2]};
    if (wind_n != NULL) /* R_now^T wind_n, as numpy's transposed matrix-vector product (in order) */
        for (int i = 0; i < 3; ++i)
            v_a[i] = v_b[i] - (R_now[0][i] * wind_n[0] + R_now[1][i] * wind_n[1] + R_now[2][i] * wind_n[2]);
    double V = sqrt(dot3(v_a, v_a));
    double vz = dot3(R_now[2], v_b);
    int guard_v = V > 1.0 && v_a[0] > 0.0;
    int guard_z = R[2][2] > 1e-3;
    double m_v = PROT_COMMAND_MARGIN_AIRSPEED, m_z = PROT_COMMAND_MARGIN_VS;
    double hi_v = first_order_bound(V, lim->speed_max - m_v, Ts, lim->speed_max + PROT_RECOVER_BAND_AIRSPEED);
    double lo_v = -first_order_bound(-V, -(lim->speed_min + m_v), Ts, -lim->speed_min + PROT_RECOVER_BAND_AIRSPEED);
    double hi_z = first_order_bound(vz, lim->vs_descent_max - m_z, Ts, lim->vs_descent_max + PROT_RECOVER_BAND_VS);
    double lo_z = -first_order_bound(-vz, lim->vs_climb_max - m_z, Ts, lim->vs_climb_max + PROT_RECOVER_BAND_VS);
    double cross_wv[3];
    cross(x + 9, v_b, cross_wv);
    double v_mid[3] = {v_b[0], v_b[1], v_b[2]};
    for (int pass = 0; pass < 2; ++pass) {
        double drag[3], f[3];
        drag_force_b(v_mid, R, af, wind_n, drag);
        if (guard_v) { /* d|v_a|/dt = v_a . ((F + D) / m + R^T g) / |v_a| */
            for (int k = 0; k < 3; ++k) f[k] = (out[k] + d_hat[k] + drag[k]) / af->mass + g_b[k];
            double V_dot = dot3(v_a, f) / V;
            double gain = v_a[0] / (af->mass * V); /* per N of F_x */
            limit_input(p, out, 0, V_dot, gain, lo_v, hi_v, PROT_AIRSPEED, active);
        }
        if (guard_z) { /* dv_n_z/dt = g + (R (F + D))_z / m */
            for (int k = 0; k < 3; ++k) f[k] = out[k] + d_hat[k] + drag[k];
            double vz_dot = af->g + dot3(R[2], f) / af->mass;
            double gain_z = R[2][2] / af->mass;
            limit_input(p, out, 2, vz_dot, gain_z, lo_z, hi_z, PROT_VS, active);
        }
        for (int k = 0; k < 3; ++k) {
            double v_dot = (out[k] + d_hat[k] + drag[k]) / af->mass + g_b[k] - cross_wv[k];
            v_mid[k] = v_b[k] + 0.5 * Ts * v_dot;
        }
    }
}

int protection_command(const EnvelopeProtection *p, const double x[12], const double u[6], const double *wind_n,
                       const double d_hat[6], double u_out[6], int active_out[PROT_N])
{
    double out[6];
    for (int i = 0; i < 6; ++i) { /* numpy clip: the lower bound, then the upper (a NaN stays) */
        out[i] = u[i] < p->af.u_min[i] ? p->af.u_min[i] : u[i];
        out[i] = out[i] > p->af.u_max[i] ? p->af.u_max[i] : out[i];
    }
    Active active = {{0, 0, 0, 0}, 0};
    double phi_dot, theta_dot, phi_ddot, theta_ddot;
    attitude(p, x, out, d_hat, &active, &phi_dot, &theta_dot, &phi_ddot, &theta_ddot);
    /* The forces act over the sample at the attitude it turns through: the rotation at its middle. */
    double euler[3] = {x[6], x[7], x[8]};
    double dt2 = 0.5 * p->Ts;
    euler[0] += dt2 * phi_dot + 0.5 * dt2 * dt2 * phi_ddot;
    euler[1] += dt2 * theta_dot + 0.5 * dt2 * dt2 * theta_ddot;
    forces(p, x, euler, out, wind_n, d_hat, &active);
    for (int i = 0; i < 6; ++i) u_out[i] = out[i];
    for (int i = 0; i < PROT_N; ++i) active_out[i] = i < active.n ? active.code[i] : -1;
    return active.n;
}
