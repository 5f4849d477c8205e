/*
 * gate.h - fmu_src/mpc/gate.py in C: the envelope of a usable measurement (measurement_problem),
 * the innovation gate against the last trusted measurement (MeasurementGate.check) with its state,
 * and the plan check (MeasurementGate.plan_violation).
 *
 * Pure C99 with libm; no globals but the constant state table, no allocation: a MeasurementGate
 * is plain data (no pointers) that the caller owns and may copy. Messages are the Python's text,
 * written into a caller buffer (truncated to its size, always NUL-terminated). Compiled with
 * -ffp-contract=off; tests/test_native_stages.py holds verdicts and messages equal to the Python.
 * Units SI; the state in the layout of plant/state.py (p_n NED m, v_b FRD m/s, Euler rad,
 * omega_b rad/s).
 */
#ifndef UAV_GATE_H
#define UAV_GATE_H

#include <stddef.h>

#include "rigid_body.h" /* Airframe, rotation_nb */

/* plant/state.py N_X. */
#define GATE_N_X 12
/* fmu_src/mpc/gate.py COS_THETA_MIN: smallest |cos(theta)| of a usable measurement. */
#define GATE_COS_THETA_MIN 0.02
/* fmu_src/mpc/gate.py GATE_HOLD_TIME: longest run of rejected measurements, s. */
#define GATE_HOLD_TIME 1.0
/* fmu_src/mpc/gate.py PREVIOUS_TIME: how long after its time the reference before an
 * accepted-after-a-hold measurement is kept, s. */
#define GATE_PREVIOUS_TIME (1.25 * GATE_HOLD_TIME)
/* fmu_src/mpc/gate.py floors: position m, NED velocity m/s, attitude rad, body rates rad/s. */
#define GATE_FLOOR_POSITION 20.0
#define GATE_FLOOR_VELOCITY 5.0
#define GATE_FLOOR_ATTITUDE 0.3
#define GATE_FLOOR_RATE 1.0
/* Length of the state array of gate_get_state / gate_set_state. */
#define GATE_STATE_LEN 36
/* State layout (as the Python's get_state dict; ref_R is rebuilt from ref_x on set). */
enum {
    GATE_S_HAS_REF = 0,  /* 1.0: ref_x is a measurement; 0.0: None (ref_x entries 0.0) */
    GATE_S_REF_X = 1,    /* the last accepted measurement (12) */
    GATE_S_REF_V_N = 13, /* its NED velocity, m/s (3) */
    GATE_S_REF_T = 16,   /* its time, s */
    GATE_S_TRUSTED = 17, /* 1.0 / 0.0 */
    GATE_S_HELD = 18,    /* consecutive rejected measurements (an integer as a double) */
    GATE_S_TURN = 19,    /* turn bound since the reference, rad */
    GATE_S_LAST_W = 20,  /* |omega| of the last plausible held measurement, rad/s */
    GATE_S_LAST_T = 21,  /* its time, s */
    GATE_S_HAS_PREV = 22, /* 1.0: prev_x is the reference before the last accepted-after-a-hold one */
    GATE_S_PREV_X = 23,  /* that reference (12; entries 0.0 without one) */
    GATE_S_PREV_T = 35   /* its time, s */
};

/* Verdicts of gate_check (the Python's strings "accept", "reject", "jump"). */
enum { GATE_ACCEPT = 0, GATE_REJECT = 1, GATE_JUMP = 2 };

/* plant/state.py STATES: names, units, ranges (gate.c; a test holds them equal to the Python). */
extern const char *const gate_state_names[GATE_N_X];
extern const char *const gate_state_units[GATE_N_X];
extern const double gate_state_min[GATE_N_X];
extern const double gate_state_max[GATE_N_X];

/* fmu_src/mpc/gate.py MeasurementGate: constants from the airframe, then the state. */
typedef struct {
    double mass;          /* kg */
    double f_max;         /* largest |force| of the airframe limits, N */
    double g;             /* m/s^2 */
    double half_rho_cda;  /* rho max(CdA) / 2, kg/m */
    double alpha0;        /* max(M_max / J), rad/s^2 */
    double axes[3][3];    /* per axis: M_max (N m), |J_j - J_k| (kg m^2), J_i (kg m^2) */
    double gyro[3];       /* per axis: |J_j - J_k| / (J_i sqrt(J_j J_k)), 1/(kg m^2) */
    double spin;          /* 2 |M_max| / sqrt(2 min J): the growth of sqrt(rotational energy), sqrt(J)/s */
    int max_hold;         /* longest run of rejected samples, >= 0 */
    double floor[GATE_N_X]; /* the bounds at t = 0, per component */
    /* state */
    int has_ref;
    double ref_x[GATE_N_X];
    double ref_R[3][3];   /* R_nb of ref_x (identity without a reference) */
    double ref_v_n[3];
    double ref_t;
    int trusted;
    int held;
    double turn, last_w, last_t;
    int has_prev;         /* the previous reference (gate.py prev_x is not None) */
    double prev_x[GATE_N_X];
    double prev_t;
} MeasurementGate;

/* Why a measured state x (12) cannot be used, as gate.measurement_problem: returns 1 and writes
 * the message ("non-finite input(s) ['v_b_x', 'phi']", "out-of-envelope input psi = 7.0 rad
 * (allowed [-6.28319, 6.28319])", the theta singularity), or 0 (msg set to ""). */
int measurement_problem(const double x[GATE_N_X], char *msg, size_t msg_size);

/* numpy's R @ v (3 x 3 times 3) in the order of the Python reference's BLAS (OpenBLAS dgemv on an
 * x86-64 with FMA, as measured here: fma(R[i][2], v[2], fma(R[i][0], v[0], R[i][1] v[1]))), so that
 * v_n = R_nb v_b is bit-identical to the Python's; with another BLAS the two differ by a rounding. */
void matvec3_numpy(double R[3][3], const double v[3], double out[3]);

/* MeasurementGate(airframe, max_hold) and reset(); max_hold < 0 is taken as 0. */
void gate_init(MeasurementGate *gate, const Airframe *af, int max_hold);
/* Forget the reference (MeasurementGate.reset). */
void gate_reset(MeasurementGate *gate);

/* MeasurementGate.check of a usable measurement x (12) at time t (s): returns GATE_ACCEPT,
 * GATE_REJECT or GATE_JUMP and writes `why` (the first component beyond its bound; "" when
 * accepted). */
int gate_check(MeasurementGate *gate, double t, const double x[GATE_N_X], char *why, size_t why_size);

/* MeasurementGate.plan_violation: whether the first m steps of a QP plan break the model it was
 * solved with. Ad (N x 12 x 12), Bd (N x 12 x 6), e (N x 12), X ((N + 1) x 12), U (N x 6), all
 * row-major, m <= N. Returns 1 with the message, or 0 (msg ""). */
int gate_plan_violation(const MeasurementGate *gate, const double *Ad, const double *Bd, const double *e,
                        const double *X, const double *U, int m, char *msg, size_t msg_size);

/* The state (get_state) as GATE_STATE_LEN doubles in the GATE_S_* layout. */
void gate_get_state(const MeasurementGate *gate, double state[GATE_STATE_LEN]);
/* Restore gate_get_state (set_state), checked whole first: finite values, the flags 0 or 1, held an
 * integer within 0 .. max_hold, turn and last_w >= 0. Returns 0, or -1 with the reason in msg and
 * the gate unchanged. */
int gate_set_state(MeasurementGate *gate, const double state[GATE_STATE_LEN], char *msg, size_t msg_size);

#endif
