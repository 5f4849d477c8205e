/*
 * mpc_qp.c - fmu_src/mpc/qp.py LtvMpcQp in C (see mpc_qp.h): the same values, the same order of
 * the floating-point operations where numpy's is known (element-wise products, the column and row
 * maxima, numpy's pairwise sum for the mean of the equilibration), OSQP's generated solver with the
 * settings it was generated with.
 */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stdio.h>
#include <string.h>
#include <time.h>

#include "mpc_qp.h"
#include "osqp.h"

#define NZ QP_NZ
#define NC QP_NC

static double now(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static OSQPSolver *solver_of(MpcQp *qp)
{
    mpc_qp_bind(qp);
    return &qp->osqp.solver;
}

void mpc_qp_bind(MpcQp *qp) { osqp_instance_bind(&qp->osqp); }

/* numpy's pairwise summation (numpy/_core/src/umath/loops_utils.h.src pairwise_sum), for np.mean. */
static double pairwise_sum(const double *a, size_t n)
{
    if (n < 8) {
        double res = 0.0;
        for (size_t i = 0; i < n; ++i) res += a[i];
        return res;
    }
    if (n <= 128) {
        double r[8];
        size_t i;
        for (int k = 0; k < 8; ++k) r[k] = a[k];
        for (i = 8; i < n - (n % 8); i += 8)
            for (int k = 0; k < 8; ++k) r[k] += a[i + k];
        double res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; ++i) res += a[i];
        return res;
    }
    size_t n2 = n / 2;
    n2 -= n2 % 8;
    return pairwise_sum(a, n2) + pairwise_sum(a + n2, n - n2);
}

static double clip(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

/* LtvMpcQp._ruiz on the diagonal P (values Pd per variable, 0 where P has no entry) and |A|. */
static void ruiz(const double *Pd, const double *Aabs, double *D, double *E, double *c)
{
    const OSQPInt *Ap = osqp_shared_data_A_csc_p, *Ai = osqp_shared_data_A_csc_i;
    static const int iterations = 15;
    double col[NZ], row[NC];
    for (int j = 0; j < NZ; ++j) D[j] = 1.0;
    for (int i = 0; i < NC; ++i) E[i] = 1.0;
    for (int it = 0; it < iterations; ++it) {
        for (int i = 0; i < NC; ++i) row[i] = 0.0;
        for (int j = 0; j < NZ; ++j) {
            double m = (D[j] * Pd[j]) * D[j]; /* diags(D) @ Pf @ diags(D) */
            for (OSQPInt k = Ap[j]; k < Ap[j + 1]; ++k) {
                double v = (E[Ai[k]] * Aabs[k]) * D[j];
                if (v > m) m = v;
                if (v > row[Ai[k]]) row[Ai[k]] = v;
            }
            col[j] = m;
        }
        for (int j = 0; j < NZ; ++j) D[j] /= sqrt(clip(col[j], 1e-4, 1e4));
        for (int i = 0; i < NC; ++i) E[i] /= sqrt(clip(row[i], 1e-4, 1e4));
    }
    for (int j = 0; j < NZ; ++j) col[j] = (D[j] * Pd[j]) * D[j];
    double mean_col = pairwise_sum(col, NZ) / (double)NZ;
    *c = 1.0 / clip(mean_col, 1e-4, 1e4);
}

/* The diagonal of P for variable j (LtvMpcQp: Q of nodes 1..N-1, P_N = diag(Q[N-1]), R, slack weights). */
static double p_diagonal(const QpSetup *s, int j)
{
    if (j < QP_IU) return s->Q[j / QP_NX][j % QP_NX];
    if (j < QP_ISL) return s->R[(j - QP_IU) / QP_NU][(j - QP_IU) % QP_NU];
    if (j < QP_IA) return s->slack_quad;
    return s->ko_quad;
}

int mpc_qp_init(MpcQp *qp, const QpSetup *s, char *why, size_t why_size)
{
    memset(qp, 0, sizeof *qp);
    if (osqp_instance_init(&qp->osqp) != 0) {
        snprintf(why, why_size, "OSQP's generated workspace: not every pointer of the solver was found");
        return -1;
    }
    memcpy(qp->Q, s->Q, sizeof qp->Q);
    memcpy(qp->R, s->R, sizeof qp->R);
    qp->rate_x0 = 1.0 / s->dt[0];
    /* A's constant values (QpLayout), the rate rows' 1 / dt from this grid */
    for (int k = 0; k < QP_NNZ_A; ++k)
        qp->Ax[k] = qp_A_dt_sign[k] != 0 ? (double)qp_A_dt_sign[k] / s->dt[qp_A_dt_node[k]] : qp_A_const[k];
    /* qp_pos_A and qp_pos_B are -1 where the pattern leaves an entry out (prediction.qp_pattern) */
    for (int k = 0; k < (QP_N - 1) * QP_NX * QP_NX; ++k)
        if (qp_pos_A[k] >= 0) qp->Ax[qp_pos_A[k]] = 1.0;
    for (int k = 0; k < QP_N * QP_NX * QP_NU; ++k)
        if (qp_pos_B[k] >= 0) qp->Ax[qp_pos_B[k]] = 1.0;
    for (int k = 0; k < QP_N * QP_NKO * 3; ++k) qp->Ax[qp_pos_K[k]] = 1.0;
    /* q, l, u as set up */
    for (int j = 0; j < NZ; ++j) qp->q[j] = 0.0;
    for (int j = QP_ISL; j < QP_IA; ++j) qp->q[j] = s->slack_lin;
    for (int j = QP_IA; j < NZ; ++j) qp->q[j] = s->ko_lin;
    for (int i = 0; i < NC; ++i) qp->l[i] = -QP_OSQP_INF, qp->u[i] = QP_OSQP_INF;
    for (int j = 0; j < QP_N; ++j)
        for (int k = 0; k < QP_NU; ++k) {
            qp->l[QP_R_U0 + j * QP_NU + k] = fmax(s->u_lo[k], -QP_OSQP_INF);
            qp->u[QP_R_U0 + j * QP_NU + k] = fmin(s->u_hi[k], QP_OSQP_INF);
        }
    for (int i = QP_R_SLACK0; i < QP_R_SLACK1; ++i) qp->l[i] = 0.0;
    for (int j = 0; j < QP_N; ++j)
        for (int k = 0; k < QP_NSOFT; ++k) qp->soft_lo[j][k] = -QP_OSQP_INF, qp->soft_hi[j][k] = QP_OSQP_INF;
    /* the fixed equilibration from the nominal values (LtvMpcQp._equilibrate) */
    double Pd[NZ];
    double *A_nom = qp->fA; /* fA is written after the equilibration: its storage holds |A_nom| meanwhile */
    for (int k = 0; k < QP_NNZ_A; ++k) A_nom[k] = qp->Ax[k];
    for (int j = 1; j < QP_N; ++j)
        for (int r = 0; r < QP_NX; ++r)
            for (int c = 0; c < QP_NX; ++c) {
                int at = qp_pos_A[((j - 1) * QP_NX + r) * QP_NX + c];
                if (at >= 0) A_nom[at] = -s->Ad_nominal[j][r][c];
            }
    for (int j = 0; j < QP_N; ++j)
        for (int r = 0; r < QP_NX; ++r)
            for (int c = 0; c < QP_NU; ++c) {
                int at = qp_pos_B[(j * QP_NX + r) * QP_NU + c];
                if (at >= 0) A_nom[at] = -s->Bd_nominal[j][r][c];
            }
    for (int k = 0; k < QP_N * QP_NKO * 3; ++k) A_nom[qp_pos_K[k]] = 1.0 / sqrt(3.0);
    for (int k = 0; k < QP_NNZ_A; ++k) A_nom[k] = fabs(A_nom[k]);
    for (int j = 0; j < NZ; ++j) Pd[j] = 0.0;
    for (int k = 0; k < QP_NNZ_P; ++k) Pd[qp_P_var[k]] = fabs(p_diagonal(s, qp_P_var[k]));
    ruiz(Pd, A_nom, qp->D, qp->E, &qp->c);
    const OSQPInt *Ap = osqp_shared_data_A_csc_p, *Ai = osqp_shared_data_A_csc_i;
    for (int j = 0; j < NZ; ++j)
        for (OSQPInt k = Ap[j]; k < Ap[j + 1]; ++k) qp->fA[k] = qp->E[Ai[k]] * qp->D[j];
    double Px[QP_NNZ_P], *Axs = qp->Ax_s;
    for (int k = 0; k < QP_NNZ_P; ++k) {
        int j = qp_P_var[k];
        Px[k] = ((qp->c * p_diagonal(s, j)) * qp->D[j]) * qp->D[j];
    }
    for (int k = 0; k < QP_NNZ_A; ++k) Axs[k] = qp->Ax[k] * qp->fA[k];
    OSQPSolver *solver = solver_of(qp);
    OSQPSettings settings = *solver->settings;
    settings.max_iter = s->max_iter;
    OSQPInt e1 = osqp_update_settings(solver, &settings);
    OSQPInt e2 = osqp_update_data_mat(solver, Px, OSQP_NULL, QP_NNZ_P, Axs, OSQP_NULL, QP_NNZ_A);
    if (e1 != 0 || e2 != 0) {
        snprintf(why, why_size, "OSQP refused the QP of these parameters (exit codes %d, %d)", (int)e1, (int)e2);
        return -1;
    }
    qp->rho0 = 0.1; /* OSQP's default rho, as LtvMpcQp sets up with */
    mpc_qp_reset_warm_start(qp);
    return 0;
}

void mpc_qp_reset_warm_start(MpcQp *qp)
{
    memset(qp->y, 0, sizeof qp->y);
    qp->rho = qp->rho_good = qp->rho0;
    osqp_update_rho(solver_of(qp), qp->rho);
}

void mpc_qp_forget_duals(MpcQp *qp)
{
    memset(qp->y, 0, sizeof qp->y);
    if (qp->rho != qp->rho_good) {
        qp->rho = qp->rho_good;
        osqp_update_rho(solver_of(qp), qp->rho);
    }
}

double mpc_qp_solver_rho(const MpcQp *qp) { return qp->osqp.settings.rho; /* a member: no pointer to follow */ }

void mpc_qp_set_solver_rho(MpcQp *qp, double rho) { osqp_update_rho(solver_of(qp), rho); }

void mpc_qp_set_keepout(MpcQp *qp, const double *normals, const double *lower)
{
    for (int j = 0; j < QP_N; ++j)
        for (int i = 0; i < QP_NKO; ++i) {
            double b = lower[j * QP_NKO + i];
            for (int a = 0; a < 3; ++a) {
                int k = (j * QP_NKO + i) * 3 + a;
                qp->Ax[qp_pos_K[k]] = isfinite(b) ? normals[k] : 0.0;
            }
            qp->l[QP_R_KO0 + j * QP_NKO + i] = fmax(b, -QP_OSQP_INF); /* np.maximum: NaN stays NaN */
            if (isnan(b)) qp->l[QP_R_KO0 + j * QP_NKO + i] = b;
        }
}

void mpc_qp_set_soft_bounds(MpcQp *qp, const double *lo, const double *hi)
{
    for (int j = 0; j < QP_N; ++j)
        for (int k = 0; k < QP_NSOFT; ++k) {
            qp->soft_lo[j][k] = lo[j * QP_NSOFT + k];
            qp->soft_hi[j][k] = hi[j * QP_NSOFT + k];
            qp->u[QP_R_SOFT0 + 2 * (j * QP_NSOFT + k)] = qp->soft_hi[j][k];
            qp->l[QP_R_SOFT0 + 2 * (j * QP_NSOFT + k) + 1] = qp->soft_lo[j][k];
        }
}

/* qp.py _first_bad for one array: NULL, or why it is unusable. */
static const char *bad_values(const double *a, size_t n)
{
    for (size_t k = 0; k < n; ++k)
        if (!isfinite(a[k])) return "has non-finite entries";
    for (size_t k = 0; k < n; ++k)
        if (fabs(a[k]) > QP_DATA_MAX) return "has entries beyond 1e+09";
    return NULL;
}

static void rejected(MpcQp *qp, const char *why, const double *x0, double t0, QpResult *res)
{
    mpc_qp_forget_duals(qp);
    memset(res->X, 0, sizeof res->X);
    memcpy(res->X[0], x0, sizeof res->X[0]);
    memset(res->U, 0, sizeof res->U);
    res->status_val = QP_STATUS_INVALID_DATA;
    res->ok = 0;
    res->iterations = 0;
    res->solve_time = 0.0;
    snprintf(res->status, sizeof res->status, "%s", why);
    res->update_time = now() - t0;
}

static int first_bad(const char *const *names, const double *const *arrays, const size_t *sizes, int n, char *why,
                     size_t size)
{
    for (int k = 0; k < n; ++k) {
        const char *b = bad_values(arrays[k], sizes[k]);
        if (b != NULL) {
            snprintf(why, size, "invalid data: %s %s", names[k], b);
            return 1;
        }
    }
    return 0;
}

/* LtvMpcQp._keep_memory */
static void keep_memory(MpcQp *qp, int status_val, const double *y_s, const OSQPInfo *info)
{
    double rho = info->rho_estimate;
    int healthy = status_val == QP_SOLVED && rho >= QP_RHO_MIN && rho <= QP_RHO_MAX;
    for (int i = 0; healthy && i < NC; ++i) healthy = y_s[i] >= -QP_DUAL_MAX && y_s[i] <= QP_DUAL_MAX;
    if (!healthy) {
        mpc_qp_forget_duals(qp);
        return;
    }
    for (int i = 0; i < NC; ++i) qp->y[i] = y_s[i] * qp->E[i] / qp->c;
    if (info->rho_updates > 0 || !(qp->rho / 5.0 <= rho && rho <= qp->rho * 5.0)) {
        qp->rho = rho;
        osqp_update_rho(solver_of(qp), rho);
    }
    qp->rho_good = qp->rho;
}

void mpc_qp_solve(MpcQp *qp, const double *Ad, const double *Bd, const double *e, const double *x0, const double *x_ref,
                  const double *u_ref, const double *warm_U, const double *warm_X, QpResult *res)
{
    const int N = QP_N, nx = QP_NX, nu = QP_NU;
    double t0 = now();
    char why[160];
    {
        const char *names[] = {"Ad", "Bd", "e", "x0", "x_ref", "u_ref", "warm_U", "warm_X"};
        const double *arrays[] = {Ad, Bd, e, x0, x_ref, u_ref, warm_U, warm_X};
        const size_t sizes[] = {(size_t)N * nx * nx, (size_t)N * nx * nu, (size_t)N * nx, nx, (size_t)N * nx,
                                (size_t)N * nu, (size_t)N * nu, (size_t)N * nx};
        int n = warm_U != NULL && warm_X != NULL ? 8 : 6;
        if (first_bad(names, arrays, sizes, n, why, sizeof why)) {
            rejected(qp, why, x0, t0, res);
            return;
        }
        for (int i = QP_R_KO0; i < QP_R_KO1; ++i)
            if (isnan(qp->l[i]) || qp->l[i] > QP_DATA_MAX) {
                rejected(qp,
                         "invalid data: keep-out lower bounds must be finite (or -inf for an inactive row) and at most "
                         "1e9 m",
                         x0, t0, res);
                return;
            }
        for (int k = 0; k < N * QP_NKO * 3; ++k) {
            double v = qp->Ax[qp_pos_K[k]];
            const char *b = bad_values(&v, 1);
            if (b != NULL) {
                snprintf(why, sizeof why, "invalid data: keepout_normals %s", b);
                rejected(qp, why, x0, t0, res);
                return;
            }
        }
        int outside = 0;
        for (int k = 0; k < (N - 1) * nx * nx; ++k) outside |= qp_pos_A[k] < 0 && Ad[nx * nx + k] != 0.0;
        for (int k = 0; k < N * nx * nu; ++k) outside |= qp_pos_B[k] < 0 && Bd[k] != 0.0;
        if (outside) {
            rejected(qp,
                     "invalid data: Ad or Bd has non-zeros outside the QP's sparsity pattern "
                     "(fmu_src.mpc.prediction.qp_pattern)",
                     x0, t0, res);
            return;
        }
    }
    /* _write_values */
    for (int j = 1; j < N; ++j)
        for (int k = 0; k < nx * nx; ++k) {
            int at = qp_pos_A[(j - 1) * nx * nx + k];
            if (at >= 0) qp->Ax[at] = -Ad[j * nx * nx + k];
        }
    for (int k = 0; k < N * nx * nu; ++k)
        if (qp_pos_B[k] >= 0) qp->Ax[qp_pos_B[k]] = -Bd[k];
    double rhs[QP_N * QP_NX];
    memcpy(rhs, e, sizeof rhs);
    for (int r = 0; r < nx; ++r) {
        double acc = 0.0;
        for (int c = 0; c < nx; ++c) acc += Ad[r * nx + c] * x0[c];
        rhs[r] += acc;
    }
    for (int i = 0; i < N * nx; ++i) qp->l[QP_R_DYN0 + i] = qp->u[QP_R_DYN0 + i] = rhs[i];
    for (int k = 0; k < QP_NSOFT; ++k)
        if (qp_soft_rate[k]) {
            int row = QP_R_SOFT0 + 2 * k;
            double shift = x0[qp_soft_index[k]] * qp->rate_x0;
            qp->u[row] = qp->soft_hi[0][k] + shift;
            qp->l[row + 1] = qp->soft_lo[0][k] + shift;
        }
    for (int j = 0; j < N; ++j)
        for (int i = 0; i < nx; ++i) {
            /* the last node's -(P_N @ x_ref[-1]), P_N = diag(Q[N-1]): one non-zero term per row */
            qp->q[QP_IX + j * nx + i] = -(qp->Q[j][i] * x_ref[j * nx + i]);
        }
    for (int k = 0; k < N * nu; ++k) qp->q[QP_IU + k] = -(qp->R[k / nu][k % nu] * u_ref[k]);
    /* _scaled_vectors */
    double *q_s = qp->q_s, *l_s = qp->l_s, *u_s = qp->u_s, *Ax_s = qp->Ax_s;
    for (int j = 0; j < NZ; ++j) q_s[j] = (qp->c * qp->D[j]) * qp->q[j];
    for (int i = 0; i < NC; ++i) {
        l_s[i] = qp->l[i] <= -QP_OSQP_INF ? -QP_OSQP_INF : qp->l[i] * qp->E[i];
        u_s[i] = qp->u[i] >= QP_OSQP_INF ? QP_OSQP_INF : qp->u[i] * qp->E[i];
    }
    for (int k = 0; k < QP_NNZ_A; ++k) Ax_s[k] = qp->Ax[k] * qp->fA[k];
    OSQPSolver *solver = solver_of(qp);
    OSQPInt code = osqp_update_data_vec(solver, q_s, l_s, u_s);
    if (code == 0) code = osqp_update_data_mat(solver, OSQP_NULL, OSQP_NULL, 0, Ax_s, OSQP_NULL, QP_NNZ_A);
    if (code != 0) {
        snprintf(why, sizeof why, "OSQP rejected the data update (exit code %d)", (int)code);
        rejected(qp, why, x0, t0, res);
        return;
    }
    double *z = qp->z_s, *yw = qp->l_s; /* l_s is in OSQP now: its storage takes the dual warm start */
    memset(z, 0, sizeof qp->z_s);
    if (warm_U != NULL && warm_X != NULL) {
        memcpy(z + QP_IX, warm_X, sizeof(double) * N * nx);
        memcpy(z + QP_IU, warm_U, sizeof(double) * N * nu);
    }
    for (int j = 0; j < NZ; ++j) z[j] = z[j] / qp->D[j];
    for (int i = 0; i < NC; ++i) yw[i] = qp->c * qp->y[i] / qp->E[i];
    osqp_warm_start(solver, z, yw);
    double t1 = now();
    res->update_time = t1 - t0;
    osqp_solve(solver);
    res->solve_time = now() - t1;
    const OSQPInfo *info = solver->info;
    int status_val = (int)info->status_val;
    keep_memory(qp, status_val, solver->solution->y, info);
    solver = solver_of(qp);
    const double *x_s = solver->solution->x;
    int finite = 1;
    for (int j = 0; j < NZ; ++j) {
        z[j] = x_s[j] * qp->D[j];
        if (!(z[j] >= -QP_DATA_MAX && z[j] <= QP_DATA_MAX)) finite = 0;
    }
    int usable = status_val == QP_SOLVED || status_val == QP_SOLVED_INACCURATE || status_val == QP_MAX_ITER_REACHED ||
                 status_val == QP_TIME_LIMIT_REACHED;
    int ok = finite && usable;
    if (ok && (status_val == QP_MAX_ITER_REACHED || status_val == QP_TIME_LIMIT_REACHED)) {
        /* _eval_dyn_residual: an unconverged iterate is used only if it meets the dynamics */
        double *Az = qp->u_s; /* u_s is in OSQP now */
        memset(Az, 0, sizeof(double) * QP_R_DYN1);
        const OSQPInt *Ap = osqp_shared_data_A_csc_p, *Ai = osqp_shared_data_A_csc_i;
        for (int j = 0; j < NZ; ++j)
            for (OSQPInt k = Ap[j]; k < Ap[j + 1]; ++k)
                if (Ai[k] < QP_R_DYN1) Az[Ai[k]] += qp->Ax[k] * z[j];
        double worst = 0.0;
        for (int i = 0; i < QP_R_DYN1; ++i) {
            double d = fabs(Az[i] - rhs[i]);
            if (!(d <= worst)) worst = d;
        }
        ok = worst < 1e-2;
    }
    if (!finite) memset(z, 0, sizeof qp->z_s);
    memcpy(res->X[0], x0, sizeof res->X[0]);
    memcpy(res->X[1], z + QP_IX, sizeof(double) * N * nx);
    memcpy(res->U, z + QP_IU, sizeof res->U);
    res->status_val = status_val;
    res->ok = ok;
    res->iterations = (int)info->iter;
    snprintf(res->status, sizeof res->status, "%s", info->status);
}
