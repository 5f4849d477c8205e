/*
 * mpc_qp.h - the controller's LTV-MPC quadratic program (fmu_src/mpc/qp.py LtvMpcQp) on OSQP's
 * generated solver: the fixed equilibration, the value updates of one sample, the warm start and
 * the solver memory (duals and step size), for the layout of mpc_qp_layout.h (generated from
 * fmu_src/mpc/qp_layout.py for the parameters' defaults: the horizon is fixed by it).
 *
 * Decision vector z = [x_1 .. x_N, u_0 .. u_{N-1}, s_1 .. s_N, a_1 .. a_N]; every array here is
 * dense, row-major. Plain data: an MpcQp may be copied by value; mpc_qp_bind() then points the
 * solver at the copy's own memory (every entry point calls it).
 */
#ifndef MPC_QP_H
#define MPC_QP_H

#include "mpc_qp_layout.h"
#include "osqp_instance.h"

/* fmu_src/mpc/qp.py: DATA_MAX, DUAL_MAX, RHO_RANGE, STATUS_INVALID_DATA, _OSQP_INF. */
#define QP_DATA_MAX 1e9
#define QP_DUAL_MAX 1e6
#define QP_RHO_MIN 1e-6
#define QP_RHO_MAX 1e6
#define QP_STATUS_INVALID_DATA (-100)
#define QP_OSQP_INF 1e30

/* OSQP status codes (OsqpStatus). */
enum { QP_SOLVED = 1, QP_SOLVED_INACCURATE = 2, QP_MAX_ITER_REACHED = 7, QP_TIME_LIMIT_REACHED = 8 };

typedef struct {
    OsqpInstance osqp;
    double D[QP_NZ], E[QP_NC], c; /* the fixed equilibration: x = D x~, rows scaled by E, cost by c */
    double fA[QP_NNZ_A];          /* E_i D_j of every value of A */
    double Ax[QP_NNZ_A];          /* unscaled values of A */
    double q[QP_NZ], l[QP_NC], u[QP_NC];
    double Q[QP_N][QP_NX], R[QP_N][QP_NU];
    double soft_lo[QP_N][QP_NSOFT], soft_hi[QP_N][QP_NSOFT];
    double rate_x0;               /* 1 / dt_0 */
    double y[QP_NC];              /* duals of the next warm start (unscaled) */
    double rho, rho_good, rho0;
    double q_s[QP_NZ], l_s[QP_NC], u_s[QP_NC], Ax_s[QP_NNZ_A], z_s[QP_NZ]; /* scratch of one solve */
} MpcQp;

typedef struct {
    int status_val; /* OSQP's status, or QP_STATUS_INVALID_DATA */
    int ok;         /* a usable solution */
    char status[160];
    double X[QP_N + 1][QP_NX];
    double U[QP_N][QP_NU];
    int iterations;
    double solve_time, update_time; /* s (clock_gettime) */
} QpResult;

/* What the QP is built from (LtvMpcQp.__init__). */
typedef struct {
    const double *dt;                 /* (N,) step lengths, s */
    const double (*Q)[QP_NX];         /* (N, 12) diagonal state weights of nodes 1..N */
    const double (*R)[QP_NU];         /* (N, 6) input weights */
    const double *u_lo, *u_hi;        /* (6,) scaled input bounds */
    double slack_quad, slack_lin;     /* penalty of one slack unit of the soft bounds */
    double ko_quad, ko_lin;           /* of the keep-out slacks */
    const double (*Ad_nominal)[QP_NX][QP_NX]; /* (N, 12, 12) typical Ad, for the equilibration */
    const double (*Bd_nominal)[QP_NX][QP_NU]; /* (N, 12, 6) */
    int max_iter;
} QpSetup;

/* Build the QP: 0, or -1 when OSQP's generated workspace could not be set up (`why` says). */
int mpc_qp_init(MpcQp *qp, const QpSetup *s, char *why, size_t why_size);
void mpc_qp_bind(MpcQp *qp);
void mpc_qp_reset_warm_start(MpcQp *qp);
void mpc_qp_forget_duals(MpcQp *qp);
/* normals (N, K, 3) and lower (N, K); -inf: an inactive row. */
void mpc_qp_set_keepout(MpcQp *qp, const double *normals, const double *lower);
/* lo, hi (N, n_soft): row j bounds node j + 1. */
void mpc_qp_set_soft_bounds(MpcQp *qp, const double *lo, const double *hi);
/* One sample (LtvMpcQp.solve): Ad (N,12,12), Bd (N,12,6), e (N,12), x0 (12), x_ref (N,12), u_ref (N,6);
 * warm_U (N,6) and warm_X (N,12, nodes 1..N) or both NULL. */
void mpc_qp_solve(MpcQp *qp, const double *Ad, const double *Bd, const double *e, const double *x0, const double *x_ref,
                  const double *u_ref, const double *warm_U, const double *warm_X, QpResult *res);
/* The OSQP step size now in the solver (it may differ from qp->rho after a solve that adapted it). */
double mpc_qp_solver_rho(const MpcQp *qp);
/* Set the solver's step size (a restored state). */
void mpc_qp_set_solver_rho(MpcQp *qp, double rho);

#endif
