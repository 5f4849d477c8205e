/*
 * mpc_controller.c - fmu_src/mpc/controller.py MpcController in C (see mpc_controller.h).
 *
 * Each function names the Python it follows; the floating-point operations are the Python's, in
 * its order, where numpy's order is known (element-wise arithmetic, reductions of three terms,
 * einsum). Where numpy hands a product to its BLAS (a matrix times a vector: Ad_0 x_0, the plan
 * shift S X, Bd d_hat), the C sums in row order, and the two may differ by a rounding.
 */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stdio.h>
#include <string.h>
#include <time.h>

#include "mpc_controller.h"
#include "wind.h"

#define N CTRL_N
#define NX 12
#define NU 6

/* fmu_src/mpc/native/mpc_kernels.c, compiled into this FMU (the same kernels the Python FMU loads). */
void uavmpc_sdc_a(int K, const double *x, const double *par, int drag, double *A);
void uavmpc_position_attitude_jacobian(int K, const double *x, double *J);
int uavmpc_zoh(int K, int n, int m, const double *A, const double *B, int b_shared, const double *dt,
               const double *x_scale, const double *u_scale, double *Ad, double *Bd);
void uavmpc_keepout_rows(int N_, int K, const double *p_lin, const double *track, const int *cylinder,
                         const double *radius, const double *o_pred, double clearance, double clearance_v, double band,
                         double *normals, double *lower);

static double now(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static double clampd(double v, double lo, double hi) { return v < lo ? lo : (v > hi ? hi : v); }

static void add_message(CtrlResult *out, const char *text)
{
    if (out->n_messages >= CTRL_MAX_MSGS) return;
    snprintf(out->messages[out->n_messages++], CTRL_MSG, "%s", text);
}

static const char *status_description(int status) { return status_descriptions[status - STATUS_MIN]; }

#include "pyrepr.h"

/* --- the grid (grid.py) ------------------------------------------------------------------------ */

/* time_grid */
static void time_grid(double Ts, int n, double lookahead, double *dt)
{
    if (lookahead <= n * Ts * (1 + 1e-9)) {
        for (int j = 0; j < n; ++j) dt[j] = Ts;
        return;
    }
    double lo = 1.0, hi = 2.0;
    while (Ts * (pow(hi, n) - 1) / (hi - 1) < lookahead) hi *= 2.0;
    for (int it = 0; it < 100; ++it) {
        double mid = 0.5 * (lo + hi);
        if (Ts * (pow(mid, n) - 1) / (mid - 1) < lookahead) lo = mid;
        else hi = mid;
    }
    double r = 0.5 * (lo + hi);
    for (int j = 0; j < n; ++j) dt[j] = Ts * pow(r, (double)j);
}

/* np.searchsorted(a, v, side) for an increasing a of n entries. */
static int searchsorted(const double *a, int n, double v, int right)
{
    int lo = 0, hi = n;
    while (lo < hi) {
        int mid = (lo + hi) / 2;
        if (right ? a[mid] <= v : a[mid] < v) lo = mid + 1;
        else hi = mid;
    }
    return lo;
}

static int clampi(int v, int lo, int hi) { return v < lo ? lo : (v > hi ? hi : v); }

/* PredictionGrid._shift: rows of S (index and weight of the node below) and iu. */
static void shift_operator(const MpcController *c, int samples, int *sh_i, double *sh_w, int *iu)
{
    const double *tau = c->tau_all;
    double t_new[N + 1];
    for (int k = 0; k <= N; ++k) t_new[k] = fmin(tau[k] + samples * c->cfg.Ts, tau[N]);
    for (int k = 0; k <= N; ++k) {
        int i = clampi(searchsorted(tau, N + 1, t_new[k], 1) - 1, 0, N - 1);
        sh_i[k] = i;
        sh_w[k] = clampd((t_new[k] - tau[i]) / (tau[i + 1] - tau[i]), 0.0, 1.0);
    }
    for (int k = 0; k < N; ++k) iu[k] = clampi(searchsorted(tau, N + 1, t_new[k] + 1e-12, 1) - 1, 0, N - 1);
}

static int input_step_at(const MpcController *c, int samples)
{
    int k = searchsorted(c->tau_all, N + 1, samples * c->cfg.Ts + 1e-9, 1) - 1;
    return k < N - 1 ? k : N - 1;
}

static int node_after(const MpcController *c, double seconds)
{
    int k = searchsorted(c->tau, N, seconds + 1e-9, 0) + 1;
    return k < N ? k : N;
}

/* --- small numpy pieces ------------------------------------------------------------------------ */

static void matvec(const double *M, int rows, int cols, const double *v, double *out)
{
    for (int r = 0; r < rows; ++r) {
        double acc = 0.0;
        for (int k = 0; k < cols; ++k) acc += M[r * cols + k] * v[k];
        out[r] = acc;
    }
}

/* --- life cycle -------------------------------------------------------------------------------- */

void ctrl_reset_state(MpcController *c)
{
    c->has_plan = 0;
    memset(c->plan_X, 0, sizeof c->plan_X);
    memset(c->plan_U, 0, sizeof c->plan_U);
    memset(c->plan_p0, 0, sizeof c->plan_p0);
    c->plan_age = 0;
    c->plan_linearisable = 1;
    memset(c->d_hat, 0, sizeof c->d_hat);
    c->has_x1 = 0;
    memset(c->x1_pred, 0, sizeof c->x1_pred);
    gate_reset(&c->gate);
    c->has_guidance = 0;
    memset(&c->guidance, 0, sizeof c->guidance);
    daa_reset(&c->daa);
    mpc_qp_reset_warm_start(&c->qp);
}

/* PredictionModel.trim */
static int trim_input(MpcController *c, double speed, double *u, char *why, size_t why_size);
/* PredictionModel.discretise along lin (N, 12) with the coupling Jacobians Jp (N, 3, 3) and the
 * plan's total inputs u_lin (N, 6); wind_n NULL is calm air. Into c->Ad, c->Bd, c->e_aff. */
static void discretise(MpcController *c, const double *lin, const double *Jp, const double *u_lin,
                       const double *wind_n);

int ctrl_init(MpcController *c, const CtrlConfig *cfg, const NnModel *nn, char *why, size_t why_size)
{
    memset(c, 0, sizeof *c);
    c->cfg = *cfg;
    const Airframe *p = &c->cfg.af;
    if (cfg->horizon != N) {
        snprintf(why, why_size,
                 "horizon_steps = %d: this native FMU's QP solver was generated for horizon_steps = %d (the "
                 "sparsity pattern and its factorisation are fixed at build time); rebuild it for %d, or use the "
                 "pythonfmu build",
                 cfg->horizon, N, cfg->horizon);
        return -1;
    }
    /* prediction.checked_network */
    if (cfg->model != 0 && nn_checked(nn, cfg->model, p, why, why_size) != 0) return -1;
    if (nn != NULL) c->nn = *nn;
    time_grid(cfg->Ts, N, cfg->lookahead, c->dt);
    double acc = 0.0;
    c->tau_all[0] = 0.0;
    for (int j = 0; j < N; ++j) {
        acc += c->dt[j];
        c->tau[j] = acc;
        c->tau_all[j + 1] = acc;
    }
    /* PredictionModel: SdcModel(drag = model_drag without a network), u0, u_scale, B_scaled */
    c->sdc_drag = cfg->model == 0 ? cfg->drag : 0;
    double par[9] = {p->mass, p->g, p->rho, p->CdA_x, p->CdA_y, p->CdA_z, p->J_xx, p->J_yy, p->J_zz};
    memcpy(c->sdc_par, par, sizeof par);
    memset(c->u0, 0, sizeof c->u0);
    c->u0[2] = -p->mass * p->g;
    for (int k = 0; k < NU; ++k) c->u_scale[k] = 0.5 * (p->u_max[k] - p->u_min[k]);
    memset(c->B_scaled, 0, sizeof c->B_scaled);
    for (int k = 0; k < 3; ++k) c->B_scaled[3 + k][k] = (1.0 / p->mass) * c->u_scale[k];
    double Jinv[3] = {1.0 / p->J_xx, 1.0 / p->J_yy, 1.0 / p->J_zz};
    for (int k = 0; k < 3; ++k) c->B_scaled[9 + k][3 + k] = Jinv[k] * c->u_scale[3 + k];
    for (int k = 0; k < 12; ++k) c->zoh_x_scale[k] = k < 6 ? 1.0 : 1.0 / 30.0;
    double us[7] = {1.0, 1.0, 0.1, 1.0 / 30.0, 1.0 / 30.0, 1.0 / 30.0, 1.0 / 30.0};
    memcpy(c->zoh_u_scale, us, sizeof us);
    if (trim_input(c, cfg->speed_cmd, c->u_trim, why, why_size) != 0) return -1;
    /* DisturbanceEstimator */
    double sc[6] = {p->mass, p->mass, p->mass, p->J_xx, p->J_yy, p->J_zz};
    memcpy(c->est_scale, sc, sizeof sc);
    protection_init(&c->protection, p, &c->cfg.limits, cfg->Ts);
    c->guid_cfg.speed_cmd = cfg->speed_cmd;
    c->guid_cfg.acceptance_radius = cfg->acceptance_radius;
    c->guid_cfg.los_distance = cfg->los_distance;
    c->guid_cfg.bank_turn = GUID_TURN_BANK_FRACTION * cfg->limits.bank_max;
    c->guid_cfg.climb_angle_max = cfg->limits.climb_angle_max;
    c->guid_cfg.g = p->g;
    c->guid_cfg.heading_gain = GUIDANCE_HEADING_GAIN;
    c->guid_cfg.altitude_gain = GUIDANCE_ALTITUDE_GAIN;
    c->guid_cfg.bank_ref_max = cfg->limits.bank_max;
    /* DaaStage(settings.daa, limits, speed_cmd, speed_mode == SPEED_AIR, g): the layer's defaults and
     * performance_from_limits (controller_constants.h, from the Python) */
    DaaConfig dc = {
        .dmod = cfg->daa_dmod, .hmd = cfg->daa_hmd, .tau_mod = cfg->daa_tau_mod, .z_thr = cfg->daa_z_thr,
        .t_coa = DAA_T_COA, .nmac_horizontal = DAA_NMAC_HORIZONTAL, .nmac_vertical = DAA_NMAC_VERTICAL,
        .look_ahead = cfg->daa_look_ahead, .vs_step = DAA_VS_STEP, .gs_step = DAA_GS_STEP, .piece_dt = DAA_PIECE_DT,
        .n_tracks = DAA_N_TRACKS, .bank = DAA_BANK_FRACTION * cfg->limits.bank_max,
        .climb_rate_max = cfg->speed_cmd * sin(cfg->limits.climb_angle_max),
        .descent_rate_max = cfg->speed_cmd * sin(cfg->limits.climb_angle_max), .vertical_accel = DAA_VERTICAL_ACCEL,
        .speed_min = cfg->limits.speed_min, .speed_max = cfg->limits.speed_max, .accel = DAA_ACCEL,
        .latency = DAA_LATENCY, .altitude_min = DAA_ALTITUDE_MIN, .altitude_max = DAA_ALTITUDE_MAX, .g = p->g,
        .head_on_band = DAA_HEAD_ON_BAND, .overtaking_sector = DAA_OVERTAKING_SECTOR, .priority = DAA_PRIORITY,
        .n_priority = DAA_N_PRIORITY, .max_track_change = DAA_MAX_TRACK_CHANGE, .stand_on_time = DAA_STAND_ON_TIME,
        .clear_hold = DAA_CLEAR_HOLD, .edge_margin = DAA_EDGE_MARGIN, .crossing_rate = DAA_CROSSING_RATE,
        .recovery_hysteresis = DAA_RECOVERY_HYSTERESIS, .clear_miss_factor = DAA_CLEAR_MISS_FACTOR,
    };
    daa_init(&c->daa, &dc, cfg->daa_enabled, cfg->speed_mode == WIND_SPEED_AIR);
    /* plan points: np.round(np.linspace(0, N, PLAN_POINTS)) */
    for (int k = 0; k < PLAN_POINTS; ++k) {
        double step = (double)N / (PLAN_POINTS - 1);
        double v = k == PLAN_POINTS - 1 ? (double)N : k * step;
        c->plan_idx[k] = (int)rint(v);
    }
    int max_hold = (int)ceil(GATE_HOLD_TIME / cfg->Ts - 1e-9);
    if (max_hold > N - 2) max_hold = N - 2;
    gate_init(&c->gate, p, max_hold);
    c->m_check = node_after(c, (c->gate.max_hold + 1) * cfg->Ts);
    /* _make_qp: weights per second of the grid, the nominal model at trim for the equilibration */
    double q_diag[12] = {0};
    q_diag[2] = cfg->w_altitude;
    q_diag[3] = cfg->w_speed, q_diag[4] = cfg->w_sideslip, q_diag[5] = cfg->w_heave;
    q_diag[6] = q_diag[7] = cfg->w_attitude;
    q_diag[8] = cfg->w_heading;
    q_diag[9] = q_diag[10] = q_diag[11] = cfg->w_rate;
    double Q[N][NX], R[N][NU], u_lo[NU], u_hi[NU];
    for (int j = 0; j < N; ++j) {
        for (int i = 0; i < NX; ++i) Q[j][i] = c->dt[j] * q_diag[i];
        for (int i = 0; i < NU; ++i) R[j][i] = c->dt[j] * cfg->w_input;
    }
    for (int k = 0; k < NU; ++k) {
        u_lo[k] = (p->u_min[k] - c->u0[k]) / c->u_scale[k];
        u_hi[k] = (p->u_max[k] - c->u0[k]) / c->u_scale[k];
    }
    double trim_x[NX] = {0}, lin[N][NX], Jp[N][9], u_lin[N][NU];
    trim_x[3] = cfg->speed_cmd;
    double J0[9];
    uavmpc_position_attitude_jacobian(1, trim_x, J0);
    for (int j = 0; j < N; ++j) {
        memcpy(lin[j], trim_x, sizeof trim_x);
        memcpy(Jp[j], J0, sizeof J0);
        memcpy(u_lin[j], c->u_trim, sizeof c->u_trim);
    }
    discretise(c, &lin[0][0], &Jp[0][0], &u_lin[0][0], NULL);
    QpSetup s = {c->dt, Q, R, u_lo, u_hi, SLACK_WEIGHT_QUAD, SLACK_WEIGHT_LIN, 1.0, cfg->w_avoid_slack,
                 c->Ad, c->Bd, cfg->max_iter};
    if (mpc_qp_init(&c->qp, &s, why, why_size) != 0) return -1;
    double lo[N * 4], hi[N * 4];
    envelope_bounds(&c->cfg.limits, N, NULL, lo, hi);
    mpc_qp_set_soft_bounds(&c->qp, lo, hi);
    ctrl_reset_state(c);
    return 0;
}

/* --- the prediction model (prediction.py) ------------------------------------------------------ */

static void accelerations(const MpcController *c, const double x[12], const double u[6], double a[6])
{
    nn_predict_accel(&c->nn, x, u, a);
    if (c->nn.kind == NN_RESIDUAL) { /* + sdc_xdot(sdc, x, u)[ACCEL_ROWS] of the drag-free SDC model */
        double A[144], xd[12];
        uavmpc_sdc_a(1, x, c->sdc_par, 0, A);
        for (int i = 0; i < 12; ++i) {
            double acc = 0.0;
            for (int j = 0; j < 12; ++j) acc += A[i * 12 + j] * x[j];
            xd[i] = acc;
        }
        /* (u - u0) @ B.T: B has one non-zero per accelerated row */
        double du[6];
        for (int k = 0; k < 6; ++k) du[k] = u[k] - c->u0[k];
        const Airframe *p = &c->cfg.af;
        double b[6] = {1.0 / p->mass, 1.0 / p->mass, 1.0 / p->mass, 1.0 / p->J_xx, 1.0 / p->J_yy, 1.0 / p->J_zz};
        static const int rows[6] = {3, 4, 5, 9, 10, 11};
        for (int k = 0; k < 6; ++k) a[k] = a[k] + (xd[rows[k]] + du[k] * b[k]);
    }
}

static int trim_input(MpcController *c, double speed, double *u, char *why, size_t why_size)
{
    const Airframe *p = &c->cfg.af;
    memcpy(u, c->u0, sizeof c->u0);
    if (c->sdc_drag) u[0] += 0.5 * p->rho * speed * speed * p->CdA_x;
    if (c->cfg.model == 0) return 0;
    /* Newton on the network's accelerations (4 steps, least squares of the 6 x 6 Jacobian) */
    double x[12] = {0};
    x[3] = speed;
    for (int it = 0; it < 4; ++it) {
        double a[6], Jx[6][12], Ju[6][6], step[6];
        accelerations(c, x, u, a);
        nn_jacobians(&c->nn, x, u, Jx, Ju);
        if (c->nn.kind == NN_RESIDUAL) {
            Ju[0][0] += 1.0 / p->mass, Ju[1][1] += 1.0 / p->mass, Ju[2][2] += 1.0 / p->mass;
            Ju[3][3] += 1.0 / p->J_xx, Ju[4][4] += 1.0 / p->J_yy, Ju[5][5] += 1.0 / p->J_zz;
        }
        if (nn_solve6(Ju, a, step) != 0) {
            snprintf(why, why_size, "the neural network's trim: its input Jacobian at %s m/s is singular",
                     py_float_repr(speed, (char[32]){0}));
            return -1;
        }
        for (int k = 0; k < 6; ++k) u[k] = u[k] - step[k];
    }
    return 0;
}

/* wind.drag_in_wind at one state: diag (3) and affine (3). */
static void drag_in_wind(const Airframe *p, const double *x, const double wind_n[3], double diag[3], double affine[3])
{
    double w_b[3];
    body_wind(x + 6, 1, wind_n, w_b);
    double va[3] = {x[3] - w_b[0], x[4] - w_b[1], x[5] - w_b[2]};
    double k = -0.5 * p->rho / p->mass * sqrt(va[0] * va[0] + va[1] * va[1] + va[2] * va[2]);
    double cda[3] = {p->CdA_x, p->CdA_y, p->CdA_z};
    for (int i = 0; i < 3; ++i) {
        diag[i] = k * cda[i];
        affine[i] = -diag[i] * w_b[i];
    }
}

static void discretise(MpcController *c, const double *lin, const double *Jp, const double *u_lin, const double *wind_n)
{
    static const int rows[6] = {3, 4, 5, 9, 10, 11};
    const int has_nn = c->cfg.model != 0;
    uavmpc_sdc_a(N, lin, c->sdc_par, c->sdc_drag, &c->A[0][0][0]);
    int windy = wind_n != NULL && c->sdc_drag && (wind_n[0] != 0.0 || wind_n[1] != 0.0 || wind_n[2] != 0.0);
    if (!(c->cfg.coupling || has_nn || windy)) {
        uavmpc_zoh(N, 12, 6, &c->A[0][0][0], &c->B_scaled[0][0], 1, c->dt, c->zoh_x_scale, c->zoh_u_scale,
                   &c->Ad[0][0][0], &c->Bd[0][0][0]);
        memset(c->e_aff, 0, sizeof c->e_aff);
        return;
    }
    for (int j = 0; j < N; ++j) {
        double(*A)[12] = c->A[j];
        double(*B)[7] = c->B7[j];
        const double *x = lin + j * 12;
        for (int i = 0; i < 12; ++i) {
            for (int k = 0; k < 6; ++k) B[i][k] = c->B_scaled[i][k];
            B[i][6] = 0.0;
        }
        if (windy) {
            double diag[3], affine[3];
            drag_in_wind(&c->cfg.af, x, wind_n, diag, affine);
            for (int i = 0; i < 3; ++i) A[3 + i][3 + i] = diag[i], B[3 + i][6] = affine[i];
        }
        if (c->cfg.coupling) {
            const double *J = Jp + j * 9;
            for (int i = 0; i < 3; ++i) {
                for (int k = 0; k < 3; ++k) A[i][6 + k] = J[i * 3 + k];
                double acc = 0.0; /* einsum("kij,kj->ki", Jp, lin[:, EUL]) */
                for (int k = 0; k < 3; ++k) acc += J[i * 3 + k] * x[6 + k];
                B[i][6] = -acc;
            }
        }
        if (has_nn) {
            const double *u = u_lin + j * 6;
            double a[6], Jx[6][12], Ju[6][6], cst[6];
            nn_predict_accel(&c->nn, x, u, a);
            nn_jacobians(&c->nn, x, u, Jx, Ju);
            for (int r = 0; r < 6; ++r) {
                double s1 = 0.0, s2 = 0.0;
                for (int k = 0; k < 12; ++k) s1 += Jx[r][k] * x[k];
                for (int k = 0; k < 6; ++k) s2 += Ju[r][k] * (u[k] - c->u0[k]);
                cst[r] = a[r] - s1 - s2;
            }
            for (int r = 0; r < 6; ++r) {
                int row = rows[r];
                if (c->nn.kind == NN_FULL) {
                    for (int k = 0; k < 12; ++k) A[row][k] = Jx[r][k];
                    for (int k = 0; k < 6; ++k) B[row][k] = Ju[r][k] * c->u_scale[k];
                    B[row][6] = cst[r];
                } else {
                    for (int k = 0; k < 12; ++k) A[row][k] += Jx[r][k];
                    for (int k = 0; k < 6; ++k) B[row][k] += Ju[r][k] * c->u_scale[k];
                    B[row][6] += cst[r];
                }
            }
        }
    }
    uavmpc_zoh(N, 12, 7, &c->A[0][0][0], &c->B7[0][0][0], 0, c->dt, c->zoh_x_scale, c->zoh_u_scale,
               &c->Ad[0][0][0], &c->Bd7[0][0][0]);
    for (int j = 0; j < N; ++j)
        for (int i = 0; i < 12; ++i) {
            for (int k = 0; k < 6; ++k) c->Bd[j][i][k] = c->Bd7[j][i][k];
            c->e_aff[j][i] = c->Bd7[j][i][6];
        }
}

/* --- obstacles (avoidance.py) ------------------------------------------------------------------ */

typedef struct {
    int count;
    int slot[MAX_OBSTACLES], cylinder[MAX_OBSTACLES];
    double p[MAX_OBSTACLES][3], v[MAX_OBSTACLES][3], radius[MAX_OBSTACLES];
    double centres[N][MAX_OBSTACLES][3];
} Encounter;

/* KeepoutStage.observe (parse_obstacles and the prediction over the grid) */
static void observe(const MpcController *c, const double *raw, const double p0[3], Encounter *enc, CtrlResult *out)
{
    char msg[CTRL_MSG], a[32];
    enc->count = 0;
    for (int i = 0; i < MAX_OBSTACLES; ++i) {
        const double *row = raw + i * N_OBS_FIELDS;
        double kind = row[1];
        int known = kind == KIND_SPHERE || kind == KIND_CYLINDER;
        int bad_col = -1;
        for (int k = 0; k < 7; ++k)
            if (!(row[2 + k] >= slot_column_min[k] && row[2 + k] <= slot_column_max[k])) {
                bad_col = k;
                break;
            }
        int active = row[0] > 0.5;
        if (active && (!known || bad_col >= 0)) {
            if (!known)
                snprintf(msg, sizeof msg, "obstacle slot %d ignored: unknown kind np.float64(%s) (allowed %d or %d)", i,
                         py_float_repr(kind, a), KIND_SPHERE, KIND_CYLINDER);
            else
                snprintf(msg, sizeof msg, "obstacle slot %d ignored: obs%d_%s = np.float64(%s) outside [%g, %g]", i, i,
                         slot_real_columns[bad_col], py_float_repr(row[2 + bad_col], a), slot_column_min[bad_col],
                         slot_column_max[bad_col]);
            add_message(out, msg);
            continue;
        }
        if (!active) continue;
        int k = enc->count++;
        enc->slot[k] = i;
        enc->cylinder[k] = kind == KIND_CYLINDER;
        for (int d = 0; d < 3; ++d) enc->p[k][d] = row[2 + d] - p0[d], enc->v[k][d] = row[5 + d];
        enc->radius[k] = row[8];
    }
    for (int j = 0; j < N; ++j)
        for (int k = 0; k < enc->count; ++k)
            for (int d = 0; d < 3; ++d) enc->centres[j][k][d] = enc->p[k][d] + c->tau[j] * enc->v[k][d];
}

/* KeepoutStage.rows into normals (N, MAX_OBSTACLES, 3), lower (N, MAX_OBSTACLES) */
static void keepout_rows(const MpcController *c, const Encounter *enc, const double (*plan)[12], const double *J_plan,
                         double *normals, double *lower)
{
    for (int k = 0; k < N * MAX_OBSTACLES * 3; ++k) normals[k] = 0.0;
    for (int k = 0; k < N * MAX_OBSTACLES; ++k) lower[k] = -INFINITY;
    if (!(c->cfg.avoid && enc->count)) return;
    int K = enc->count;
    double p_lin[N][3], track[N][2], o_pred[N * MAX_OBSTACLES * 3], n_out[N * MAX_OBSTACLES * 3],
        lo_out[N * MAX_OBSTACLES];
    for (int j = 0; j < N; ++j) {
        for (int d = 0; d < 3; ++d) p_lin[j][d] = plan[j + 1][d];
        const double *J = J_plan + (j + 1) * 9; /* J[1:, 1::-1, 2] * [1, -1] */
        track[j][0] = J[1 * 3 + 2] * 1.0;
        track[j][1] = J[0 * 3 + 2] * -1.0;
        for (int k = 0; k < K; ++k)
            for (int d = 0; d < 3; ++d) o_pred[(j * K + k) * 3 + d] = enc->centres[j][k][d];
    }
    uavmpc_keepout_rows(N, K, &p_lin[0][0], &track[0][0], enc->cylinder, enc->radius, o_pred, c->cfg.clearance,
                        c->cfg.clearance_v, c->cfg.band, n_out, lo_out);
    for (int j = 0; j < N; ++j)
        for (int k = 0; k < K; ++k) {
            int s = enc->slot[k];
            for (int d = 0; d < 3; ++d) normals[(j * MAX_OBSTACLES + s) * 3 + d] = n_out[(j * K + k) * 3 + d];
            lower[j * MAX_OBSTACLES + s] = lo_out[j * K + k];
        }
}

/* KeepoutStage.report */
static void report(const MpcController *c, const Encounter *enc, const double (*X)[12], CtrlResult *out)
{
    out->min_predicted_separation = 1e9;
    out->critical_slot = -1;
    out->avoidance_active = 0;
    if (!enc->count) return;
    double best = 0.0, excess_min = INFINITY;
    int best_k = -1;
    for (int j = 0; j < N; ++j)
        for (int k = 0; k < enc->count; ++k) {
            const double *o = enc->centres[j][k];
            double d[3] = {X[j + 1][0] - o[0], X[j + 1][1] - o[1], X[j + 1][2] - o[2]};
            double dz = enc->cylinder[k] ? 0.0 : d[2];
            double sep = sqrt(d[0] * d[0] + d[1] * d[1] + dz * dz) - enc->radius[k];
            if (best_k < 0 || sep < best || (isnan(sep) && !isnan(best))) best = sep, best_k = k;
            double h = sqrt(d[0] * d[0] + d[1] * d[1]) - (enc->radius[k] + c->cfg.clearance);
            double v = enc->cylinder[k] ? -INFINITY : fabs(d[2]) - (enc->radius[k] + c->cfg.clearance_v);
            double ex = h > v ? h : v;
            if (ex < excess_min) excess_min = ex;
        }
    out->min_predicted_separation = best;
    out->critical_slot = enc->slot[best_k];
    out->avoidance_active = c->cfg.avoid && excess_min <= 1.0;
}

/* --- the plan (plan.py), the estimator (estimator.py), the fallback (fallback.py) --------------- */

static void plan_drop(MpcController *c)
{
    c->has_plan = 0;
    c->plan_age = 0;
}

static void cold_start(MpcController *c)
{
    plan_drop(c);
    c->has_x1 = 0; /* estimator.forget_prediction */
    mpc_qp_forget_duals(&c->qp);
}

/* PlanMemory.shifted: 1 and the plan in X, U, or 0 (nothing to shift) */
static int plan_shifted(const MpcController *c, const double x0[12], double (*X)[12], double (*U)[6])
{
    if (!c->has_plan || (c->plan_age > 0 && !c->plan_linearisable)) return 0;
    int sh_i[N + 1], iu[N];
    double sh_w[N + 1];
    shift_operator(c, c->plan_age + 1, sh_i, sh_w, iu);
    for (int k = 0; k <= N; ++k)
        for (int d = 0; d < 12; ++d) /* S @ X: two non-zero weights per row */
            X[k][d] = (1.0 - sh_w[k]) * c->plan_X[sh_i[k]][d] + sh_w[k] * c->plan_X[sh_i[k] + 1][d];
    for (int k = 0; k < N; ++k) memcpy(U[k], c->plan_U[iu[k]], sizeof U[k]);
    double p0[3] = {X[0][0], X[0][1], X[0][2]};
    for (int k = 0; k <= N; ++k)
        for (int d = 0; d < 3; ++d) X[k][d] -= p0[d];
    const double pi = 3.141592653589793; /* np.pi */
    double turns = 2 * pi * rint((x0[8] - X[0][8]) / (2 * pi));
    for (int k = 0; k <= N; ++k) X[k][8] += turns;
    memcpy(X[0], x0, sizeof X[0]);
    return 1;
}

/* DisturbanceEstimator.update */
static void estimator_update(MpcController *c, const double x[12])
{
    if (!c->has_x1 || c->cfg.disturbance_gain <= 0.0) return;
    double err[12];
    for (int i = 0; i < 12; ++i) err[i] = x[i] - c->x1_pred[i];
    double e6[6] = {err[3], err[4], err[5], err[9], err[10], err[11]};
    for (int k = 0; k < 6; ++k) {
        double acc = e6[k] * c->est_scale[k] / c->cfg.Ts;
        c->d_hat[k] = clampd(c->d_hat[k] + c->cfg.disturbance_gain * acc, -0.5 * c->u_scale[k], 0.5 * c->u_scale[k]);
    }
    c->has_x1 = 0;
}

static void clip_input(const Airframe *p, double u[6])
{
    for (int k = 0; k < 6; ++k) u[k] = clampd(u[k], p->u_min[k], p->u_max[k]);
}

/* FallbackPolicy.recovery_command */
static void recovery_command(const MpcController *c, const double x[12], const double *wind_n, double u[6])
{
    const Airframe *p = &c->cfg.af;
    double J[3] = {p->J_xx, p->J_yy, p->J_zz};
    double wn = RECOVERY_OMEGA, zeta = RECOVERY_ZETA;
    double att_err[3] = {wrap_angle(x[6]), x[7], 0.0};
    memcpy(u, c->u_trim, sizeof c->u_trim);
    for (int k = 0; k < 3; ++k) u[3 + k] = J[k] * (-(wn * wn) * att_err[k] - 2.0 * zeta * wn * x[9 + k]);
    double cf = cos(att_err[0]);
    u[2] = c->u_trim[2] * (cf > 0.0 ? cf : 0.0);
    double held = x[3]; /* held_speed */
    if (c->cfg.speed_mode == WIND_SPEED_AIR && wind_n != NULL) {
        double w_b[3];
        body_wind(x + 6, 1, wind_n, w_b);
        held -= w_b[0];
    }
    u[0] = c->u_trim[0] + p->mass * RECOVERY_SPEED_GAIN * (c->cfg.speed_cmd - held);
    u[1] = 0.0;
    clip_input(p, u);
}

/* FallbackPolicy.command: the status; *used_up when no plan was left */
static int fallback_command(MpcController *c, int bad_input, const double *x, const double *wind_n, double u[6],
                            int *used_up)
{
    const Airframe *p = &c->cfg.af;
    if (c->has_plan && c->plan_age + 1 < N) { /* PlanMemory.open_loop_input */
        c->plan_age += 1;
        const double *du = c->plan_U[input_step_at(c, c->plan_age)];
        for (int k = 0; k < 6; ++k) u[k] = c->u0[k] + du[k] * c->u_scale[k];
        clip_input(p, u);
        *used_up = 0;
        return bad_input ? STATUS_BAD_INPUT_PLAN : STATUS_PLAN;
    }
    if (x == NULL) {
        memcpy(u, c->u_trim, sizeof c->u_trim);
        clip_input(p, u);
    } else {
        recovery_command(c, x, wind_n, u);
    }
    *used_up = 1;
    return bad_input ? STATUS_BAD_INPUT_TRIM : STATUS_RECOVERY;
}

static void clear_result(CtrlResult *out)
{
    memset(out, 0, sizeof *out);
    out->min_predicted_separation = 1e9;
    out->critical_slot = -1;
}

void ctrl_trim_output(const MpcController *c, CtrlResult *out)
{
    clear_result(out);
    memcpy(out->u, c->u_trim, sizeof c->u_trim);
    clip_input(&c->cfg.af, out->u);
    out->status = STATUS_NO_SAMPLE;
}

/* MpcController._fallback_result: u, status (the guidance outputs are the caller's) */
static int fallback_result(MpcController *c, int bad_input, const double *x, const double *wind_n, double u[6])
{
    if (!bad_input) c->plan_linearisable = 0;
    c->has_x1 = 0;
    int used_up;
    int status = fallback_command(c, bad_input, x, wind_n, u, &used_up);
    if (x != NULL) {
        int active[PROT_N];
        protection_command(&c->protection, x, u, wind_n, c->d_hat, u, active);
    }
    if (used_up) cold_start(c);
    return status;
}

/* --- the sample (controller.py step) ----------------------------------------------------------- */

static void set_speed_bounds(MpcController *c, const double *wind_b /* (N, 3) or NULL */)
{
    double lo[N * 4], hi[N * 4], wx[N];
    if (wind_b != NULL)
        for (int j = 0; j < N; ++j) wx[j] = wind_b[j * 3];
    envelope_bounds(&c->cfg.limits, N, wind_b != NULL ? wx : NULL, lo, hi);
    if (c->has_env_now) recovery_funnel(N, c->env_now, c->tau, lo, hi); /* far outside: from the aircraft */
    mpc_qp_set_soft_bounds(&c->qp, lo, hi);
}

void ctrl_step(MpcController *c, double t, const double x[12], const double *obstacles, const double wind_in[3],
               CtrlResult *out)
{
    double t_start = now();
    char msg[CTRL_MSG], problem[CTRL_PART] = "";
    clear_result(out);
    /* 1. measurement gate */
    int bad = measurement_problem(x, problem, sizeof problem);
    if (!bad) {
        char why[CTRL_PART / 2];
        int verdict = gate_check(&c->gate, t, x, why, sizeof why);
        if (verdict == GATE_REJECT) {
            snprintf(problem, sizeof problem, "measurement unreachable from the last trusted one: %s", why);
            bad = 1;
        } else if (verdict == GATE_JUMP) {
            cold_start(c);
        }
    }
    if (bad) {
        out->status = fallback_result(c, 1, NULL, NULL, out->u);
        out->wp_index = c->has_guidance ? c->guidance.index : 0;
        out->mission_complete = c->has_guidance ? c->guidance.complete : 0;
        snprintf(msg, sizeof msg, "t = %.3f s: %s: %s", t, problem, status_description(out->status));
        add_message(out, msg);
        out->step_time = now() - t_start;
        return;
    }
    if (!c->has_guidance) {
        double p[3] = {x[0], x[1], x[2]};
        guidance_init(&c->guidance, (const double (*)[3])c->cfg.wp, c->cfg.n_wp, &c->guid_cfg, p, x[8],
                      c->cfg.fly_over, NULL, 0);
        c->has_guidance = 1;
    }
    WaypointGuidance *g = &c->guidance;
    /* 2. estimator */
    estimator_update(c, x);
    /* the wind used (_wind) */
    double wind_buf[3];
    const double *wind = NULL;
    char wind_msg[CTRL_MSG] = "";
    if (wind_problem(wind_in, 3, problem, sizeof problem)) {
        snprintf(wind_msg, sizeof wind_msg, "t = %.3f s: %s: flown as calm air", t, problem);
    } else if (wind_in[0] != 0.0 || wind_in[1] != 0.0 || wind_in[2] != 0.0) {
        memcpy(wind_buf, wind_in, sizeof wind_buf);
        wind = wind_buf;
    }
    /* 3. guidance */
    guidance_update(g, x, wind);
    double R[3][3], v_n[3];
    rotation_nb(x[6], x[7], x[8], R);
    matvec3_numpy(R, x + 3, v_n);
    c->env_now[0] = x[3], c->env_now[1] = x[6], c->env_now[2] = x[7], c->env_now[3] = v_n[2];
    c->has_env_now = 1;
    double psi_cmd, z_target, xtrack;
    guidance_commands(g, x, v_n, x[8], &psi_cmd, &z_target, &xtrack);
    /* 4. obstacles, and the remain-well-clear stage on their moving traffic */
    Encounter enc;
    observe(c, obstacles, x, &enc, out);
    if (wind_msg[0]) add_message(out, wind_msg);
    DaaCommands daa;
    daa_step(&c->daa, t, v_n, x[8], psi_cmd, z_target, x[2], enc.count, &enc.p[0][0], &enc.v[0][0], enc.cylinder, wind,
             &daa);
    if (daa.has_message) add_message(out, daa.message);
    /* the path ahead; a heading resolution flies straight */
    double heading_change[N], turn_rate[N];
    if (!daa.straight)
        guidance_path_ahead(g, x, v_n, c->tau, N, c->cfg.speed_mode == WIND_SPEED_AIR ? wind : NULL, heading_change,
                            turn_rate);
    double x0[12];
    memcpy(x0, x, sizeof x0);
    x0[0] = x0[1] = x0[2] = 0.0;
    /* _references */
    double ref[N][12], u_ref[N][6];
    guidance_references(g, x0, daa.psi_cmd, daa.z_target - x[2], c->tau, N, daa.straight ? NULL : heading_change,
                        daa.straight ? NULL : turn_rate, daa.has_speed ? &daa.speed : NULL, &ref[0][0]);
    double ref_eul[N][3], wind_b_ref[N][3];
    for (int j = 0; j < N; ++j) ref_eul[j][0] = ref[j][6], ref_eul[j][1] = ref[j][7], ref_eul[j][2] = ref[j][8];
    if (wind != NULL) body_wind(&ref_eul[0][0], N, wind, &wind_b_ref[0][0]);
    if (c->cfg.speed_mode == WIND_SPEED_AIR) {
        set_speed_bounds(c, wind != NULL ? &wind_b_ref[0][0] : NULL);
        if (wind != NULL)
            for (int j = 0; j < N; ++j)
                for (int d = 0; d < 3; ++d) ref[j][3 + d] += wind_b_ref[j][d];
    }
    const Airframe *p = &c->cfg.af;
    for (int j = 0; j < N; ++j) {
        for (int k = 0; k < 6; ++k) u_ref[j][k] = (c->u_trim[k] - c->u0[k] - c->d_hat[k]) / c->u_scale[k];
        u_ref[j][2] = (-p->mass * p->g * cos(ref[j][7]) / cos(ref[j][6]) - c->u0[2] - c->d_hat[2]) / c->u_scale[2];
    }
    /* 5.-7. _solve */
    double warm_X[N + 1][12], warm_U[N][6];
    int has_warm = plan_shifted(c, x0, warm_X, warm_U);
    int n_pass = has_warm ? 1 : 2;
    double d_hat_scaled[6];
    for (int k = 0; k < 6; ++k) d_hat_scaled[k] = c->d_hat[k] / c->u_scale[k];
    double v_lin[3];
    matvec3_numpy(R, x + 3, v_lin);
    QpResult res;
    for (int pass = 0; pass < n_pass; ++pass) {
        double plan[N + 1][12];
        if (!has_warm) {
            for (int k = 0; k <= N; ++k) {
                memcpy(plan[k], x0, sizeof plan[k]);
                for (int d = 0; d < 3; ++d) plan[k][d] += c->tau_all[k] * v_lin[d];
            }
        } else {
            memcpy(plan, warm_X, sizeof plan);
        }
        double J_plan[(N + 1) * 9], u_plan[N][6];
        uavmpc_position_attitude_jacobian(N + 1, &plan[0][0], J_plan);
        for (int j = 0; j < N; ++j)
            for (int k = 0; k < 6; ++k)
                u_plan[j][k] = c->u0[k] + (has_warm ? warm_U[j][k] * c->u_scale[k] : c->u_trim[k] - c->u0[k]);
        if (c->cfg.mode == 1) {
            discretise(c, &plan[0][0], J_plan, &u_plan[0][0], wind);
        } else {
            double lin[N][12], Jl[N][9], ul[N][6];
            for (int j = 0; j < N; ++j) {
                memcpy(lin[j], x0, sizeof lin[j]);
                memcpy(Jl[j], J_plan, sizeof Jl[j]);
                memcpy(ul[j], u_plan[0], sizeof ul[j]);
            }
            discretise(c, &lin[0][0], &Jl[0][0], &ul[0][0], wind);
        }
        for (int j = 0; j < N; ++j) {
            double bd[12];
            matvec(&c->Bd[j][0][0], 12, 6, d_hat_scaled, bd);
            for (int i = 0; i < 12; ++i) c->e[j][i] = bd[i] + c->e_aff[j][i];
        }
        double normals[N * MAX_OBSTACLES * 3], lower[N * MAX_OBSTACLES];
        keepout_rows(c, &enc, (const double (*)[12])plan, J_plan, normals, lower);
        mpc_qp_set_keepout(&c->qp, normals, lower);
        /* _set_envelope and _air_references */
        double ref_pass[N][12], wind_b_plan[N][3];
        memcpy(ref_pass, ref, sizeof ref_pass);
        if (wind != NULL) {
            double eul[N][3];
            for (int j = 0; j < N; ++j) eul[j][0] = plan[j + 1][6], eul[j][1] = plan[j + 1][7], eul[j][2] = plan[j + 1][8];
            body_wind(&eul[0][0], N, wind, &wind_b_plan[0][0]);
        }
        set_speed_bounds(c, wind != NULL ? &wind_b_plan[0][0] : NULL);
        if (c->cfg.speed_mode == WIND_SPEED_AIR && wind != NULL) {
            double wb_ref[N][3];
            body_wind(&ref_eul[0][0], N, wind, &wb_ref[0][0]);
            /* the references' attitudes are ref's own: ref[:, EUL] was not changed by the wind */
            for (int j = 0; j < N; ++j)
                for (int d = 0; d < 3; ++d) ref_pass[j][3 + d] += wind_b_plan[j][d] - wb_ref[j][d];
        }
        mpc_qp_solve(&c->qp, &c->Ad[0][0][0], &c->Bd[0][0][0], &c->e[0][0], x0, &ref_pass[0][0], &u_ref[0][0],
                     has_warm ? &warm_U[0][0] : NULL, has_warm ? &warm_X[1][0] : NULL, &res);
        if (res.ok) {
            memcpy(warm_X, res.X, sizeof warm_X);
            memcpy(warm_U, res.U, sizeof warm_U);
            has_warm = 1;
        }
    }
    out->iterations = res.iterations;
    out->solve_time = res.solve_time;
    out->wp_index = g->index;
    out->mission_complete = g->complete;
    out->cross_track_error = xtrack;
    out->heading_ref = wrap_angle(daa.psi_cmd);
    out->altitude_ref = -daa.z_target;
    out->daa_conflict = daa.conflict;
    out->daa_time_to_lowc = daa.time_to_lowc;
    out->daa_kind = daa.kind;
    out->encounter_class = daa.encounter_class;
    out->ownship_role = daa.ownship_role;
    /* 8. plan check */
    char bad_plan[CTRL_PART] = "";
    if (res.ok && gate_plan_violation(&c->gate, &c->Ad[0][0][0], &c->Bd[0][0][0], &c->e[0][0], &res.X[0][0],
                                      &res.U[0][0], c->m_check, bad_plan, sizeof bad_plan))
        mpc_qp_forget_duals(&c->qp);
    if (res.ok && !bad_plan[0]) { /* _apply */
        out->status = res.status_val == QP_SOLVED ? STATUS_SOLVED : STATUS_INACCURATE;
        memcpy(c->plan_X, res.X, sizeof c->plan_X);
        memcpy(c->plan_U, res.U, sizeof c->plan_U);
        memcpy(c->plan_p0, x, sizeof c->plan_p0);
        c->has_plan = 1;
        c->plan_age = 0;
        c->plan_linearisable = 1;
        double u[6];
        for (int k = 0; k < 6; ++k) u[k] = c->u0[k] + res.U[0][k] * c->u_scale[k];
        int active[PROT_N];
        protection_command(&c->protection, x, u, wind, c->d_hat, out->u, active);
        double ua[6], x1[12], t1[12], t2[12];
        for (int k = 0; k < 6; ++k) ua[k] = (out->u[k] - c->u0[k]) / c->u_scale[k] + c->d_hat[k] / c->u_scale[k];
        matvec(&c->Ad[0][0][0], 12, 12, x0, t1);
        matvec(&c->Bd[0][0][0], 12, 6, ua, t2);
        for (int i = 0; i < 12; ++i) x1[i] = t1[i] + t2[i] + c->e_aff[0][i];
        for (int d = 0; d < 3; ++d) x1[d] += x[d];
        memcpy(c->x1_pred, x1, sizeof x1);
        c->has_x1 = 1;
        for (int k = 0; k < PLAN_POINTS; ++k)
            for (int d = 0; d < 3; ++d) out->plan_points[k][d] = c->plan_X[c->plan_idx[k]][d] + c->plan_p0[d];
        report(c, &enc, (const double (*)[12])res.X, out);
    } else {
        out->status = fallback_result(c, 0, x, wind, out->u);
        if (bad_plan[0])
            snprintf(msg, sizeof msg, "t = %.3f s: %s: %s", t, bad_plan, status_description(out->status));
        else
            snprintf(msg, sizeof msg, "t = %.3f s: QP %s after %d iterations: %s", t, res.status, res.iterations,
                     status_description(out->status));
        add_message(out, msg);
    }
    out->step_time = now() - t_start;
}

/* --- hidden state -------------------------------------------------------------------------------- */

void ctrl_get_state(const MpcController *c, double *s)
{
    memset(s, 0, sizeof(double) * CS_LEN);
    s[CS_PLAN_HAS] = c->has_plan;
    if (c->has_plan) {
        memcpy(s + CS_PLAN_X, c->plan_X, sizeof c->plan_X);
        memcpy(s + CS_PLAN_U, c->plan_U, sizeof c->plan_U);
    }
    memcpy(s + CS_PLAN_P0, c->plan_p0, sizeof c->plan_p0);
    s[CS_PLAN_AGE] = c->plan_age;
    s[CS_PLAN_LINEARISABLE] = c->plan_linearisable;
    memcpy(s + CS_D_HAT, c->d_hat, sizeof c->d_hat);
    s[CS_X1_HAS] = c->has_x1;
    if (c->has_x1) memcpy(s + CS_X1_PRED, c->x1_pred, sizeof c->x1_pred);
    gate_get_state(&c->gate, s + CS_GATE);
    s[CS_GUIDANCE_HAS] = c->has_guidance;
    if (c->has_guidance) guidance_get_state(&c->guidance, s + CS_GUIDANCE);
    memcpy(s + CS_QP_Y, c->qp.y, sizeof c->qp.y);
    s[CS_QP_RHO] = c->qp.rho;
    s[CS_QP_RHO + 1] = c->qp.rho_good;
    s[CS_QP_RHO + 2] = mpc_qp_solver_rho(&c->qp);
    daa_get_state(&c->daa, s + CS_DAA);
}

static int flag_problem(double v, const char *name, char *why, size_t size)
{
    if (v == 0.0 || v == 1.0) return 0;
    char a[32];
    snprintf(why, size, "controller state: %s = %s: must be 0 or 1", name, py_float_repr(v, a));
    return 1;
}

int ctrl_set_state(MpcController *c, const double *s, char *why, size_t why_size)
{
    char a[32];
    for (int k = 0; k < CS_LEN; ++k)
        if (!isfinite(s[k])) {
            snprintf(why, why_size, "controller state: entry %d is not finite", k);
            return -1;
        }
    if (flag_problem(s[CS_PLAN_HAS], "plan_X present", why, why_size) ||
        flag_problem(s[CS_PLAN_LINEARISABLE], "plan_linearisable", why, why_size) ||
        flag_problem(s[CS_X1_HAS], "x1_pred present", why, why_size) ||
        flag_problem(s[CS_GUIDANCE_HAS], "guidance present", why, why_size))
        return -1;
    double age = s[CS_PLAN_AGE];
    if (!(age >= 0.0 && age < N && age == floor(age))) {
        snprintf(why, why_size, "controller state: plan_age = %s: must be an integer in [0, %d]", py_float_repr(age, a),
                 N - 1);
        return -1;
    }
    for (int k = 0; k < 6; ++k)
        if (!(fabs(s[CS_D_HAT + k]) <= 0.5 * c->u_scale[k])) {
            snprintf(why, why_size, "controller state: d_hat[%d] = %s: beyond half the input range %s", k,
                     py_float_repr(s[CS_D_HAT + k], a), py_float_repr(0.5 * c->u_scale[k], (char[32]){0}));
            return -1;
        }
    for (int k = 0; k < 3; ++k)
        if (!(s[CS_QP_RHO + k] > 0.0)) {
            snprintf(why, why_size, "controller state: the solver's step size %s must be > 0", py_float_repr(s[CS_QP_RHO + k], a));
            return -1;
        }
    MeasurementGate gate = c->gate;
    if (gate_set_state(&gate, s + CS_GATE, why, why_size) != 0) return -1;
    WaypointGuidance guidance = c->guidance;
    DaaStage daa = c->daa;
    if (daa_set_state(&daa, s + CS_DAA, why, why_size) != 0) return -1;
    if (s[CS_GUIDANCE_HAS] == 1.0) {
        double p0[3] = {0.0, 0.0, 0.0};
        guidance_init(&guidance, (const double (*)[3])c->cfg.wp, c->cfg.n_wp, &c->guid_cfg, p0, 0.0, c->cfg.fly_over,
                      NULL, 0);
        if (guidance_set_state(&guidance, s + CS_GUIDANCE, why, why_size) != 0) return -1;
    }
    /* all checked: apply */
    c->has_plan = s[CS_PLAN_HAS] == 1.0;
    memcpy(c->plan_X, s + CS_PLAN_X, sizeof c->plan_X);
    memcpy(c->plan_U, s + CS_PLAN_U, sizeof c->plan_U);
    memcpy(c->plan_p0, s + CS_PLAN_P0, sizeof c->plan_p0);
    c->plan_age = (int)age;
    c->plan_linearisable = s[CS_PLAN_LINEARISABLE] == 1.0;
    memcpy(c->d_hat, s + CS_D_HAT, sizeof c->d_hat);
    c->has_x1 = s[CS_X1_HAS] == 1.0;
    memcpy(c->x1_pred, s + CS_X1_PRED, sizeof c->x1_pred);
    c->gate = gate;
    c->has_guidance = s[CS_GUIDANCE_HAS] == 1.0;
    if (c->has_guidance) c->guidance = guidance;
    else memset(&c->guidance, 0, sizeof c->guidance);
    c->daa = daa;
    memcpy(c->qp.y, s + CS_QP_Y, sizeof c->qp.y);
    c->qp.rho = s[CS_QP_RHO];
    c->qp.rho_good = s[CS_QP_RHO + 1];
    mpc_qp_set_solver_rho(&c->qp, s[CS_QP_RHO + 2]);
    return 0;
}
