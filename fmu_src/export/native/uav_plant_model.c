/*
 * uav_plant_model.c - the plant FMU's model (see uav_plant_model.h): parameters to plant
 * (plant/integrators.py plant_from_parameters, with the airframe checks of plant/params.py and
 * the turbulence's of plant/turbulence.py, with the same messages), the sub-stepped RK4 step
 * with the inputs held and saturated, non-finite inputs held at their last finite value
 * (fmu_src/fmi/uav_plant_fmu.py _finite_inputs), and the outputs (plant/integrators.py plant_outputs).
 */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "fmi2_model.h"
#include "plant_constants.h"

static const int input_r[6] = {R_F_b_x, R_F_b_y, R_F_b_z, R_M_b_x, R_M_b_y, R_M_b_z};
static const char *const input_names[6] = {"F_b_x", "F_b_y", "F_b_z", "M_b_x", "M_b_y", "M_b_z"};
static const int state0_r[12] = {R_p_n_x_0, R_p_n_y_0, R_p_n_z_0, R_v_b_x_0, R_v_b_y_0, R_v_b_z_0,
                                 R_phi_0,   R_theta_0, R_psi_0,   R_omega_b_x_0, R_omega_b_y_0, R_omega_b_z_0};
static const int output_r[16] = {R_p_n_x, R_p_n_y, R_p_n_z, R_v_b_x, R_v_b_y, R_v_b_z, R_phi, R_theta,
                                 R_psi,   R_omega_b_x, R_omega_b_y, R_omega_b_z, R_v_n_x, R_v_n_y, R_v_n_z,
                                 R_airspeed};

/* The model from the parameter values; MODEL_OK, or MODEL_ERROR with the reason in `why`. */
static int build(Model *m, const ModelValues *v, char *why, size_t size)
{
    const double *r = v->r;
    char a[32], b[32];
    memset(m, 0, sizeof *m);
    Airframe *af = &m->af;
    af->mass = r[R_mass], af->J_xx = r[R_J_xx], af->J_yy = r[R_J_yy], af->J_zz = r[R_J_zz], af->g = r[R_g];
    af->rho = r[R_rho], af->CdA_x = r[R_CdA_x], af->CdA_y = r[R_CdA_y], af->CdA_z = r[R_CdA_z];
    /* plant/params.py AirframeParams.__post_init__: what the table's ranges leave open */
    if (!(r[R_F_x_min] < r[R_F_x_max])) {
        snprintf(why, size, "invalid airframe parameters: AirframeParams: F_x_min = %s must be < F_x_max = %s",
                 py_float_repr(r[R_F_x_min], a), py_float_repr(r[R_F_x_max], b));
        return MODEL_ERROR;
    }
    double weight = -af->mass * af->g;
    if (!(r[R_F_z_min] < weight && weight < r[R_F_z_max])) {
        snprintf(why, size,
                 "invalid airframe parameters: AirframeParams: F_z range [%s, %s] N must contain the weight balance "
                 "-m g = %.1f N",
                 py_float_repr(r[R_F_z_min], a), py_float_repr(r[R_F_z_max], b), weight);
        return MODEL_ERROR;
    }
    double lo[6] = {r[R_F_x_min], -r[R_F_y_max], r[R_F_z_min], -r[R_M_x_max], -r[R_M_y_max], -r[R_M_z_max]};
    double hi[6] = {r[R_F_x_max], r[R_F_y_max], r[R_F_z_max], r[R_M_x_max], r[R_M_y_max], r[R_M_z_max]};
    memcpy(af->u_min, lo, sizeof lo);
    memcpy(af->u_max, hi, sizeof hi);
    m->wind_n[0] = r[R_wind_n_x], m->wind_n[1] = r[R_wind_n_y], m->wind_n[2] = r[R_wind_n_z];
    m->has_wind = m->wind_n[0] != 0.0 || m->wind_n[1] != 0.0 || m->wind_n[2] != 0.0;
    m->max_substep = r[R_max_substep];
    double x0[12];
    for (int i = 0; i < 12; ++i) x0[i] = r[state0_r[i]];
    m->s[0] = x0[0], m->s[1] = x0[1], m->s[2] = x0[2], m->s[3] = x0[3], m->s[4] = x0[4], m->s[5] = x0[5];
    quat_from_euler(x0[6], x0[7], x0[8], m->s + 6);
    m->s[10] = x0[9], m->s[11] = x0[10], m->s[12] = x0[11];
    int level = v->i[I_turbulence];
    if (level != 0) {
        double va[3] = {x0[3], x0[4], x0[5]};
        if (m->has_wind) {
            double R[3][3];
            rotation_nb(x0[6], x0[7], x0[8], R);
            for (int i = 0; i < 3; ++i) va[i] -= R[0][i] * m->wind_n[0] + R[1][i] * m->wind_n[1] + R[2][i] * m->wind_n[2];
        }
        double airspeed = sqrt(va[0] * va[0] + va[1] * va[1] + va[2] * va[2]);
        if (!(isfinite(airspeed) && airspeed >= TURB_MIN_AIRSPEED)) {
            snprintf(why, size,
                     "invalid turbulence parameters: turbulence needs an airspeed of at least %g m/s (its time scale "
                     "is L / V); the initial airspeed is %s m/s",
                     TURB_MIN_AIRSPEED, py_float_repr(airspeed, a));
            return MODEL_ERROR;
        }
        DrydenScales sc = dryden_scales(level, -x0[2]);
        m->turbulent = 1;
        dryden_init(&m->turbulence, &sc, airspeed, (uint32_t)v->i[I_turbulence_seed]);
    }
    return MODEL_OK;
}

static void outputs(const Model *m, ModelValues *v)
{
    double e[3], R[3][3], vb[3] = {m->s[3], m->s[4], m->s[5]};
    euler_from_quat(m->s + 6, e);
    rotation_of_quat(m->s[6], m->s[7], m->s[8], m->s[9], R);
    double out[16] = {m->s[0], m->s[1], m->s[2], m->s[3], m->s[4], m->s[5], e[0], e[1], e[2],
                      m->s[10], m->s[11], m->s[12]};
    for (int i = 0; i < 3; ++i) out[12 + i] = R[i][0] * vb[0] + R[i][1] * vb[1] + R[i][2] * vb[2];
    double va[3] = {vb[0], vb[1], vb[2]};
    if (m->has_wind)
        for (int i = 0; i < 3; ++i) va[i] -= R[0][i] * m->wind_n[0] + R[1][i] * m->wind_n[1] + R[2][i] * m->wind_n[2];
    if (m->turbulent)
        for (int i = 0; i < 3; ++i) va[i] -= m->turbulence.gust[i];
    out[15] = sqrt(va[0] * va[0] + va[1] * va[1] + va[2] * va[2]);
    for (int i = 0; i < 16; ++i) v->r[output_r[i]] = out[i];
}

int model_initialise(Model *m, ModelValues *v, const ModelLog *log)
{
    char why[400];
    if (build(m, v, why, sizeof why) != MODEL_OK) {
        model_log(log, MODEL_ERROR, "%s", why);
        return MODEL_ERROR;
    }
    for (int i = 0; i < 6; ++i) {
        double u = v->r[input_r[i]];
        m->u_held[i] = isfinite(u) ? u : 0.0;
    }
    outputs(m, v);
    return MODEL_OK;
}

/* The inputs, each non-finite one replaced by its last finite value, with a message when that starts or ends. */
static void finite_inputs(Model *m, const ModelValues *v, double t, const ModelLog *log, double u[6])
{
    unsigned bad = 0;
    for (int i = 0; i < 6; ++i)
        if (!isfinite(v->r[input_r[i]])) bad |= 1u << i;
    unsigned fresh = bad & ~m->bad_inputs, healed = m->bad_inputs & ~bad;
    if (fresh) {
        char detail[400] = "", held[400] = "", num[32];
        for (int i = 0; i < 6; ++i) {
            if (!(fresh & (1u << i))) continue;
            size_t nd = strlen(detail), nh = strlen(held);
            snprintf(detail + nd, sizeof detail - nd, "%s%s = %s", nd ? ", " : "", input_names[i],
                     py_float_repr(v->r[input_r[i]], num));
            snprintf(held + nh, sizeof held - nh, "%s%s = %g", nh ? ", " : "", input_names[i], m->u_held[i]);
        }
        model_log(log, MODEL_WARNING, "t = %.6g s: non-finite input %s; holding the last finite value (%s)", t, detail,
                  held);
    }
    if (healed) {
        char list[200] = "["; /* Python prints sorted(names): input_names is in that order */
        for (int i = 0; i < 6; ++i) {
            if (!(healed & (1u << i))) continue;
            size_t n = strlen(list);
            snprintf(list + n, sizeof list - n, "%s'%s'", n > 1 ? ", " : "", input_names[i]);
        }
        size_t n = strlen(list);
        snprintf(list + n, sizeof list - n, "]");
        model_log(log, MODEL_OK, "t = %.6g s: input(s) %s finite again", t, list);
    }
    m->bad_inputs = bad;
    for (int i = 0; i < 6; ++i) {
        u[i] = (bad & (1u << i)) ? m->u_held[i] : v->r[input_r[i]];
        m->u_held[i] = u[i];
    }
}

int model_step(Model *m, ModelValues *v, double t, double h, const ModelLog *log)
{
    double u[6], u_sat[6];
    finite_inputs(m, v, t, log, u);
    if (h > 0.0) {
        saturate(u, &m->af, u_sat);
        double nf = ceil(h / m->max_substep - 1e-9); /* plant/integrators.py RigidBodyPlant.step */
        long n = nf < 1.0 ? 1 : (long)nf;
        double dt = h / (double)n;
        Forcing f = {&m->af, m->has_wind ? m->wind_n : NULL, NULL};
        for (long k = 0; k < n; ++k) {
            if (m->turbulent) f.gust_b = m->turbulence.gust; /* held over the sub-step */
            rk4_substep(m->s, u_sat, &f, dt);
            if (m->turbulent) dryden_advance(&m->turbulence, dt);
        }
        for (int i = 0; i < 13; ++i)
            if (!isfinite(m->s[i])) {
                model_log(log, MODEL_ERROR, "do_step at t = %.17g s: the state is not finite after the step", t);
                return MODEL_ERROR;
            }
    }
    outputs(m, v);
    return MODEL_OK;
}

void model_get_hidden(const Model *m, double *reals, uint64_t *words)
{
    memcpy(reals, m->s, 13 * sizeof(double));
    memcpy(reals + 13, m->u_held, 6 * sizeof(double));
    words[0] = m->bad_inputs;
    if (!m->turbulent) return;
    memcpy(reals + 19, m->turbulence.x, 5 * sizeof(double));
    const Pcg64 *g = &m->turbulence.rng;
    words[1] = g->state_hi, words[2] = g->state_lo, words[3] = g->inc_hi, words[4] = g->inc_lo;
    words[5] = g->has_uint32, words[6] = g->uinteger;
}

int model_set_hidden(Model *out, const ModelValues *values, const double *reals, const uint64_t *words, char *why,
                     size_t why_size)
{
    if (build(out, values, why, why_size) != MODEL_OK) return MODEL_ERROR;
    double norm = sqrt(reals[6] * reals[6] + reals[7] * reals[7] + reals[8] * reals[8] + reals[9] * reals[9]);
    if (!(fabs(norm - 1.0) <= PLANT_QUATERNION_TOLERANCE)) {
        snprintf(why, why_size, "plant_s: the attitude quaternion [%.17g, %.17g, %.17g, %.17g] is not a unit quaternion",
                 reals[6], reals[7], reals[8], reals[9]);
        return MODEL_ERROR;
    }
    if (words[0] >> 6) {
        snprintf(why, why_size, "bad_inputs = %llu: expected a set of the 6 inputs", (unsigned long long)words[0]);
        return MODEL_ERROR;
    }
    if (!out->turbulent) {
        int any = 0;
        for (int k = 19; k < 24; ++k) any |= reals[k] != 0.0;
        for (int k = 1; k < 7; ++k) any |= words[k] != 0;
        if (any) {
            snprintf(why, why_size, "turbulence: a turbulence state, but the plant has no turbulence");
            return MODEL_ERROR;
        }
    } else {
        if (!(words[4] & 1u)) {
            snprintf(why, why_size, "turbulence: rng.inc is even: a PCG64 increment is odd");
            return MODEL_ERROR;
        }
        if (words[5] > 1 || words[6] >> 32) {
            snprintf(why, why_size, "turbulence: rng.has_uint32 must be 0 or 1 and rng.uinteger a 32-bit word");
            return MODEL_ERROR;
        }
        memcpy(out->turbulence.x, reals + 19, 5 * sizeof(double));
        Pcg64 *g = &out->turbulence.rng;
        g->state_hi = words[1], g->state_lo = words[2], g->inc_hi = words[3], g->inc_lo = words[4];
        g->has_uint32 = words[5], g->uinteger = words[6];
        dryden_output(&out->turbulence);
    }
    memcpy(out->s, reals, 13 * sizeof(double));
    memcpy(out->u_held, reals + 13, 6 * sizeof(double));
    out->bad_inputs = (unsigned)words[0];
    return MODEL_OK;
}
