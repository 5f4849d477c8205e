/*
 * mpc_controller.h - fmu_src/mpc/controller.py MpcController in C: one controller sample as the
 * Python's sequence of stages (measurement gate, disturbance estimator, guidance, references,
 * obstacles, remain well clear, prediction model, keep-out rows, QP, plan check and fallback, protections), on the
 * grid, the plan memory and the fallback policy of fmu_src/mpc (grid.py, plan.py, fallback.py,
 * estimator.py, prediction.py, avoidance.py), the QP of mpc_qp.c and the stages of guidance.c,
 * gate.c, protection.c, wind.c and daa.c.
 *
 * Plain data (no pointers but into itself through the QP's solver, which mpc_qp_bind re-points):
 * an MpcController may be copied by value. Units SI, NED and FRD; states in the layout of
 * plant/state.py; inputs [F_b (N), M_b (N m)].
 */
#ifndef MPC_CONTROLLER_H
#define MPC_CONTROLLER_H

#include <stddef.h>

#include "controller_constants.h"
#include "daa.h"
#include "gate.h"
#include "guidance.h"
#include "mpc_nn.h"
#include "mpc_qp.h"
#include "protection.h"

#define CTRL_N QP_N
#define CTRL_MSG 1024    /* bytes of one message (a skipped detect-and-avoid sample names its intruders) */
#define CTRL_PART 400    /* bytes of the part of a message a stage writes (the sample adds its time and status) */
#define CTRL_MAX_MSGS 12 /* messages of one sample (slots, wind, fallback) */

/* fmu_src/mpc/settings.py ControllerConfig, flattened. */
typedef struct {
    Airframe af;
    double Ts, lookahead;
    int horizon, mode, model, coupling, drag, max_iter;
    double disturbance_gain;
    /* weights */
    double w_altitude, w_speed, w_sideslip, w_heave, w_attitude, w_heading, w_rate, w_input, w_avoid_slack;
    EnvelopeLimits limits;
    /* avoidance */
    int avoid;
    double clearance, clearance_v, band;
    /* mission */
    int n_wp;
    double wp[MAX_WAYPOINTS][3];
    int fly_over[MAX_WAYPOINTS];
    double speed_cmd;
    int speed_mode;
    double acceptance_radius, los_distance;
    /* remain well clear (settings.py DaaSettings) */
    int daa_enabled;
    double daa_dmod, daa_hmd, daa_tau_mod, daa_z_thr, daa_look_ahead;
} CtrlConfig;

/* What one sample produces (controller.py StepResult). */
typedef struct {
    double u[6];
    int status, iterations;
    double solve_time, step_time;
    int wp_index, mission_complete;
    double cross_track_error, heading_ref, altitude_ref;
    double plan_points[PLAN_POINTS][3];
    double min_predicted_separation;
    int critical_slot, avoidance_active;
    int daa_conflict;
    double daa_time_to_lowc;
    int daa_kind, encounter_class, ownship_role;
    int n_messages;
    char messages[CTRL_MAX_MSGS][CTRL_MSG];
} CtrlResult;

/* The hidden state (controller.py get_state) as doubles, in this order. */
enum {
    CS_PLAN_HAS = 0,                                       /* 1: plan_X and plan_U hold a plan */
    CS_PLAN_X = 1,                                         /* (N + 1) x 12 */
    CS_PLAN_U = CS_PLAN_X + (CTRL_N + 1) * 12,             /* N x 6 */
    CS_PLAN_P0 = CS_PLAN_U + CTRL_N * 6,                   /* 3 */
    CS_PLAN_AGE = CS_PLAN_P0 + 3,
    CS_PLAN_LINEARISABLE = CS_PLAN_AGE + 1,
    CS_D_HAT = CS_PLAN_LINEARISABLE + 1,                   /* 6 */
    CS_X1_HAS = CS_D_HAT + 6,
    CS_X1_PRED = CS_X1_HAS + 1,                            /* 12 */
    CS_GATE = CS_X1_PRED + 12,                             /* GATE_STATE_LEN */
    CS_GUIDANCE_HAS = CS_GATE + GATE_STATE_LEN,
    CS_GUIDANCE = CS_GUIDANCE_HAS + 1,                     /* GUID_STATE_LEN */
    CS_QP_Y = CS_GUIDANCE + GUID_STATE_LEN,                /* QP_NC */
    CS_QP_RHO = CS_QP_Y + QP_NC,                           /* rho, rho_good, the solver's rho */
    CS_DAA = CS_QP_RHO + 3,                                /* DAA_STATE_LEN */
    CS_LEN = CS_DAA + DAA_STATE_LEN
};

typedef struct {
    CtrlConfig cfg;
    NnModel nn; /* the network of prediction models 1 and 2 (mpc_nn.h) */
    /* the grid (grid.py) */
    double dt[CTRL_N], tau[CTRL_N], tau_all[CTRL_N + 1];
    /* the prediction model (prediction.py) */
    double u0[6], u_scale[6], u_trim[6];
    double B_scaled[12][6];
    double sdc_par[9];
    int sdc_drag;
    double zoh_x_scale[12], zoh_u_scale[7];
    double est_scale[6];
    int plan_idx[PLAN_POINTS];
    int m_check;
    GuidanceConfig guid_cfg;
    EnvelopeProtection protection;
    MeasurementGate gate;
    MpcQp qp;
    /* state */
    int has_plan;
    double plan_X[CTRL_N + 1][12], plan_U[CTRL_N][6], plan_p0[3];
    int plan_age, plan_linearisable;
    double d_hat[6];
    int has_x1;
    double x1_pred[12];
    int has_guidance;
    WaypointGuidance guidance;
    DaaStage daa; /* the remain-well-clear stage and its hysteresis (daa.h) */
    /* scratch of one sample */
    int has_env_now;   /* env_now holds this sample's measurement (controller.py _envelope_now) */
    double env_now[4]; /* the envelope rows' quantities measured (protection.envelope_quantities) */
    double Ad[CTRL_N][12][12], Bd[CTRL_N][12][6], e[CTRL_N][12], e_aff[CTRL_N][12];
    double A[CTRL_N][12][12], B7[CTRL_N][12][7], Ad7[CTRL_N][12][12], Bd7[CTRL_N][12][7];
} MpcController;

/* Build the controller from its configuration (MpcController.__init__ + reset_state): 0, or -1
 * with the reason in why. The network must be loaded into c->nn first for models 1 and 2. */
int ctrl_init(MpcController *c, const CtrlConfig *cfg, const NnModel *nn, char *why, size_t why_size);
/* The output before the first sample (trim_output). */
void ctrl_trim_output(const MpcController *c, CtrlResult *out);
/* One sample at time t (s): x (12) measured state, obstacles (MAX_OBSTACLES x 9) the slots
 * [active, kind, p_n (3), v_n (3), radius], wind_n (3, NED, m/s). */
void ctrl_step(MpcController *c, double t, const double x[12], const double *obstacles, const double wind_n[3],
               CtrlResult *out);
/* The hidden state (CS_* layout, CS_LEN doubles), and its restore into a controller built from the
 * same configuration, checked whole first (0, or -1 with the reason; c unchanged then). */
void ctrl_get_state(const MpcController *c, double *state);
int ctrl_set_state(MpcController *c, const double *state, char *why, size_t why_size);
/* Forget the plan, the estimator, the gate, the guidance and the solver's memory (reset_state). */
void ctrl_reset_state(MpcController *c);

#endif
