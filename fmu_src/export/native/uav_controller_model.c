/*
 * uav_controller_model.c - the controller FMU's model (see uav_controller_model.h).
 *
 * Parameters are range-checked by the wrapper with the table's messages; here the checks that
 * span several parameters (fmu_src/fmi/config.py controller_config: the airframe, the waypoints,
 * the speed band, the stall margin; prediction.py checked_network; the horizon the solver was
 * generated for), each logged as the pythonfmu FMU logs a ConfigError: "invalid parameter: ...".
 */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "controller_io.h"
#include "fmi2_model.h"

/* fmu_src/fmi/config.py controller_config (the ranges are the wrapper's): the configuration of
 * the values, with speed_cmd = speed (the applied one); 0, or -1 with the ConfigError's text. */
static int config_of(const ModelValues *v, double speed, CtrlConfig *c, char *why, size_t size)
{
    const double *r = v->r;
    const int *iv = v->i;
    char a[32], b[32], d[32];
    memset(c, 0, sizeof *c);
    Airframe *af = &c->af;
    af->mass = r[R_mass], af->J_xx = r[R_J_xx], af->J_yy = r[R_J_yy], af->J_zz = r[R_J_zz], af->g = r[R_g];
    af->rho = r[R_rho], af->CdA_x = r[R_CdA_x], af->CdA_y = r[R_CdA_y], af->CdA_z = r[R_CdA_z];
    /* plant/params.py AirframeParams.__post_init__ */
    const char *pos_names[9] = {"mass", "J_xx", "J_yy", "J_zz", "g", "F_y_max", "M_x_max", "M_y_max", "M_z_max"};
    const double pos_vals[9] = {r[R_mass], r[R_J_xx], r[R_J_yy], r[R_J_zz], r[R_g],
                                r[R_F_y_max], r[R_M_x_max], r[R_M_y_max], r[R_M_z_max]};
    for (int k = 0; k < 9; ++k)
        if (pos_vals[k] <= 0.0) {
            snprintf(why, size, "airframe parameters: AirframeParams.%s = %s: must be > 0", pos_names[k],
                     py_float_repr(pos_vals[k], a));
            return -1;
        }
    const char *nn_names[4] = {"rho", "CdA_x", "CdA_y", "CdA_z"};
    const double nn_vals[4] = {r[R_rho], r[R_CdA_x], r[R_CdA_y], r[R_CdA_z]};
    for (int k = 0; k < 4; ++k)
        if (nn_vals[k] < 0.0) {
            snprintf(why, size, "airframe parameters: AirframeParams.%s = %s: must be >= 0", nn_names[k],
                     py_float_repr(nn_vals[k], a));
            return -1;
        }
    if (!(r[R_F_x_min] < r[R_F_x_max])) {
        snprintf(why, size, "airframe parameters: AirframeParams: F_x_min = %s must be < F_x_max = %s",
                 py_float_repr(r[R_F_x_min], a), py_float_repr(r[R_F_x_max], b));
        return -1;
    }
    double weight = -af->mass * af->g;
    if (!(r[R_F_z_min] < weight && weight < r[R_F_z_max])) {
        snprintf(why, size,
                 "airframe parameters: AirframeParams: F_z range [%s, %s] N must contain the weight balance -m g = "
                 "%.1f N",
                 py_float_repr(r[R_F_z_min], a), py_float_repr(r[R_F_z_max], b), weight);
        return -1;
    }
    double lo[6] = {r[R_F_x_min], -r[R_F_y_max], r[R_F_z_min], -r[R_M_x_max], -r[R_M_y_max], -r[R_M_z_max]};
    double hi[6] = {r[R_F_x_max], r[R_F_y_max], r[R_F_z_max], r[R_M_x_max], r[R_M_y_max], r[R_M_z_max]};
    memcpy(af->u_min, lo, sizeof lo);
    memcpy(af->u_max, hi, sizeof hi);
    int n_wp = iv[I_wp_count];
    if (n_wp > MAX_WAYPOINTS) {
        snprintf(why, size, "wp_count = %d: at most %d waypoints", n_wp, MAX_WAYPOINTS);
        return -1;
    }
    c->n_wp = n_wp;
    for (int j = 0; j < n_wp; ++j) {
        for (int k = 0; k < 3; ++k) c->wp[j][k] = r[io_wp_r[3 * j + k]];
        c->fly_over[j] = iv[io_wp_fly_over_i[j]] != 0;
    }
    for (int j = 1; j < n_wp; ++j)
        if (hypot(c->wp[j][0] - c->wp[j - 1][0], c->wp[j][1] - c->wp[j - 1][1]) < 1.0) {
            snprintf(why, size,
                     "wp%02d_n_x/wp%02d_n_y: waypoint %d is [%s, %s] m, less than 1 m horizontally from waypoint %d; "
                     "consecutive waypoints must differ",
                     j, j, j, py_float_repr(c->wp[j][0], a), py_float_repr(c->wp[j][1], b), j - 1);
            return -1;
        }
    if (!(r[R_speed_min] < speed && speed < r[R_speed_max])) {
        snprintf(why, size, "speed_cmd = %s m/s must lie strictly between speed_min = %s and speed_max = %s m/s",
                 py_float_repr(speed, a), py_float_repr(r[R_speed_min], b), py_float_repr(r[R_speed_max], d));
        return -1;
    }
    EnvelopeLimits *L = &c->limits;
    L->speed_min = r[R_speed_min], L->speed_max = r[R_speed_max], L->bank_max = r[R_bank_max];
    L->pitch_max = r[R_pitch_max], L->climb_angle_max = r[R_climb_angle_max], L->stall_speed = r[R_stall_speed];
    L->stall_margin = r[R_stall_margin], L->vs_climb_max = r[R_vs_climb_max], L->vs_descent_max = r[R_vs_descent_max];
    double floor_speed = L->stall_margin * L->stall_speed / sqrt(cos(L->bank_max)); /* settings.min_airspeed_floor */
    if (L->speed_min < floor_speed) {
        char e[32];
        snprintf(why, size,
                 "speed_min = %s m/s is below stall_margin x the stall speed at the bank limit, stall_margin * "
                 "stall_speed / sqrt(cos bank_max) = %s * %s / sqrt(cos %s) = %.2f m/s: raise speed_min, or lower "
                 "bank_max, stall_margin or stall_speed",
                 py_float_repr(L->speed_min, a), py_float_repr(L->stall_margin, b), py_float_repr(L->stall_speed, d),
                 py_float_repr(L->bank_max, e), floor_speed);
        return -1;
    }
    c->Ts = r[R_sample_period], c->lookahead = r[R_lookahead];
    c->horizon = iv[I_horizon_steps], c->mode = iv[I_prediction_mode], c->model = iv[I_prediction_model];
    c->coupling = iv[I_attitude_coupling] != 0, c->drag = iv[I_model_drag] != 0, c->max_iter = iv[I_qp_max_iter];
    c->disturbance_gain = r[R_disturbance_gain];
    c->w_altitude = r[R_w_altitude], c->w_speed = r[R_w_speed], c->w_sideslip = r[R_w_sideslip];
    c->w_heave = r[R_w_heave], c->w_attitude = r[R_w_attitude], c->w_heading = r[R_w_heading];
    c->w_rate = r[R_w_rate], c->w_input = r[R_w_input], c->w_avoid_slack = r[R_w_avoid_slack];
    c->avoid = iv[I_avoidance_enabled] != 0;
    c->clearance = r[R_safety_distance] + r[R_safety_margin];
    c->clearance_v = r[R_safety_height] + r[R_safety_margin];
    c->band = r[R_right_of_way_band];
    c->speed_cmd = speed, c->speed_mode = iv[I_speed_mode];
    c->acceptance_radius = r[R_acceptance_radius], c->los_distance = r[R_los_distance];
    c->daa_enabled = iv[I_daa_enabled] != 0;
    c->daa_dmod = r[R_daa_dmod], c->daa_hmd = r[R_daa_hmd], c->daa_tau_mod = r[R_daa_tau_mod];
    c->daa_z_thr = r[R_daa_z_thr], c->daa_look_ahead = r[R_daa_look_ahead];
    return 0;
}

/* The controller of the values (build_controller); 0, or -1 with the reason. */
static int build(Model *m, const ModelValues *v, double speed, char *why, size_t size)
{
    CtrlConfig cfg;
    if (config_of(v, speed, &cfg, why, size) != 0) return -1;
    NnModel nn;
    nn_load(&nn);
    if (ctrl_init(&m->ctrl, &cfg, &nn, why, size) != 0) return -1;
    m->applied_speed_cmd = speed;
    return 0;
}

/* _publish */
static void publish(const CtrlResult *res, ModelValues *v)
{
    for (int k = 0; k < 6; ++k) v->r[io_command_r[k]] = res->u[k];
    v->i[I_status] = res->status;
    v->i[I_qp_iterations] = res->iterations;
    v->r[R_qp_solve_time] = res->solve_time;
    v->r[R_step_time] = res->step_time;
    v->i[I_wp_index] = res->wp_index;
    v->b[B_mission_complete] = res->mission_complete != 0;
    v->r[R_cross_track_error] = res->cross_track_error;
    v->r[R_heading_ref] = res->heading_ref;
    v->r[R_altitude_ref] = res->altitude_ref;
    v->r[R_min_predicted_separation] = res->min_predicted_separation;
    v->i[I_critical_slot] = res->critical_slot;
    v->b[B_avoidance_active] = res->avoidance_active != 0;
    v->b[B_daa_conflict] = res->daa_conflict != 0;
    v->r[R_daa_time_to_lowc] = res->daa_time_to_lowc;
    v->i[I_daa_kind] = res->daa_kind;
    v->i[I_encounter_class] = res->encounter_class;
    v->i[I_ownship_role] = res->ownship_role;
    for (int j = 0; j < PLAN_POINTS; ++j)
        for (int k = 0; k < 3; ++k) v->r[io_plan_r[3 * j + k]] = res->plan_points[j][k];
}

int model_initialise(Model *m, ModelValues *v, const ModelLog *log)
{
    char why[CTRL_MSG];
    memset(m, 0, sizeof *m);
    if (build(m, v, v->r[R_speed_cmd], why, sizeof why) != 0) {
        model_log(log, MODEL_ERROR, "invalid parameter: %s", why);
        return MODEL_ERROR;
    }
    CtrlResult res;
    ctrl_trim_output(&m->ctrl, &res);
    publish(&res, v);
    return MODEL_OK;
}

/* _apply_tunables: a new speed_cmd rebuilds the controller and carries its hidden state over. */
static int apply_tunables(Model *m, ModelValues *v, const ModelLog *log)
{
    double speed = v->r[R_speed_cmd];
    if (speed == m->applied_speed_cmd) return MODEL_OK;
    char why[CTRL_MSG], a[32];
    CtrlConfig cfg;
    if (config_of(v, speed, &cfg, why, sizeof why) != 0) {
        model_log(log, MODEL_WARNING, "rejected new value(s) of ['speed_cmd']: %s; keeping speed_cmd = %s", why,
                  py_float_repr(m->applied_speed_cmd, a));
        v->r[R_speed_cmd] = m->applied_speed_cmd;
        return MODEL_OK;
    }
    double state[CS_LEN];
    ctrl_get_state(&m->ctrl, state);
    if (build(m, v, speed, why, sizeof why) != 0 || ctrl_set_state(&m->ctrl, state, why, sizeof why) != 0) {
        model_log(log, MODEL_ERROR, "speed_cmd = %s: rebuilding the controller failed: %s", py_float_repr(speed, a), why);
        return MODEL_ERROR;
    }
    return MODEL_OK;
}

int model_step(Model *m, ModelValues *v, double t, double h, const ModelLog *log)
{
    mpc_qp_bind(&m->ctrl.qp); /* this instance's solver, also after a copy */
    if (!m->started) {
        m->started = 1;
        m->t_start = t;
    }
    if (apply_tunables(m, v, log) != MODEL_OK) return MODEL_ERROR;
    double ts = m->ctrl.cfg.Ts;
    if (h > ts * (1.0 + 1e-9) && !m->warned_long_step) {
        m->warned_long_step = 1;
        model_log(log, MODEL_WARNING,
                  "communication step %g s is longer than sample_period = %g s: the controller samples once per step", h,
                  ts);
    }
    if (t >= m->t_start + (double)m->k_next * ts - 1e-9 * ts) {
        double x[12], obs[MAX_OBSTACLES * N_OBS_FIELDS], wind[3];
        for (int k = 0; k < 12; ++k) x[k] = v->r[io_state_r[k]];
        for (int i = 0; i < MAX_OBSTACLES; ++i) {
            double *row = obs + i * N_OBS_FIELDS;
            row[0] = v->b[io_obs_active_b[i]] ? 1.0 : 0.0;
            row[1] = (double)v->i[io_obs_kind_i[i]];
            for (int k = 0; k < 7; ++k) row[2 + k] = v->r[io_obs_real_r[7 * i + k]];
        }
        for (int k = 0; k < 3; ++k) wind[k] = v->r[io_wind_r[k]];
        CtrlResult res;
        ctrl_step(&m->ctrl, t, x, obs, wind, &res);
        for (int k = 0; k < res.n_messages; ++k) model_log(log, MODEL_WARNING, "%s", res.messages[k]);
        publish(&res, v);
        long long k_now = (long long)floor((t - m->t_start) / ts + 1e-9);
        m->k_next = m->k_next + 1 > k_now + 1 ? m->k_next + 1 : k_now + 1;
    }
    return MODEL_OK;
}

void model_get_hidden(const Model *m, double *reals, uint64_t *words)
{
    ctrl_get_state(&m->ctrl, reals);
    reals[CS_LEN] = m->applied_speed_cmd;
    reals[CS_LEN + 1] = m->t_start;
    words[0] = (uint64_t)m->started;
    words[1] = (uint64_t)m->k_next;
    words[2] = (uint64_t)m->warned_long_step;
}

int model_set_hidden(Model *out, const ModelValues *values, const double *reals, const uint64_t *words, char *why,
                     size_t why_size)
{
    char msg[CTRL_MSG];
    memset(out, 0, sizeof *out);
    if (words[0] > 1 || words[2] > 1 || words[1] > (uint64_t)1 << 53) {
        snprintf(why, why_size, "started and warned_long_step must be 0 or 1, k_next a sample count");
        return MODEL_ERROR;
    }
    if (build(out, values, reals[CS_LEN], msg, sizeof msg) != 0) {
        snprintf(why, why_size, "invalid parameter: %s", msg);
        return MODEL_ERROR;
    }
    if (ctrl_set_state(&out->ctrl, reals, msg, sizeof msg) != 0) {
        snprintf(why, why_size, "%s", msg);
        return MODEL_ERROR;
    }
    out->t_start = reals[CS_LEN + 1];
    out->started = (int)words[0];
    out->k_next = (long long)words[1];
    out->warned_long_step = (int)words[2];
    return MODEL_OK;
}
