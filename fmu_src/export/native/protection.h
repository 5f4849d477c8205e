/*
 * protection.h - fmu_src/mpc/protection.py in C: the soft envelope bounds of the QP's nodes and the
 * command layer of the flight-envelope protections (EnvelopeProtection.command).
 *
 * Pure C99 with libm, no globals, no allocation: an EnvelopeProtection is plain data the caller
 * owns. The forecast uses the plant's rotation (rigid_body.c rotation_nb) and the drag of
 * plant/dynamics.py drag_force_b. Compiled with -ffp-contract=off, in the order of the Python
 * (tests/test_native_stages.py holds the two equal). Units SI; state in the layout of
 * plant/state.py; inputs [F_b (N), M_b (N m)], body FRD.
 */
#ifndef UAV_PROTECTION_H
#define UAV_PROTECTION_H

#include "rigid_body.h" /* Airframe */

/* fmu_src/mpc/protection.py PLAN_MARGIN: airspeed m/s, bank rad, pitch rad, vertical speed m/s. */
#define PROT_PLAN_MARGIN_AIRSPEED 1.0
#define PROT_PLAN_MARGIN_BANK 0.017453292519943295
#define PROT_PLAN_MARGIN_PITCH 0.017453292519943295
#define PROT_PLAN_MARGIN_VS 0.5
/* BRAKING_FRACTION, MIN_PITCH_AUTHORITY. */
#define PROT_BRAKING_FRACTION 0.5
#define PROT_MIN_PITCH_AUTHORITY 0.2
/* COMMAND_MARGIN: bank, pitch rad; vertical speed, airspeed m/s. */
#define PROT_COMMAND_MARGIN_BANK 0.0017453292519943296
#define PROT_COMMAND_MARGIN_PITCH 0.0017453292519943296
#define PROT_COMMAND_MARGIN_VS 0.05
#define PROT_COMMAND_MARGIN_AIRSPEED 0.1
/* RECOVER_BAND: bank, pitch rad; vertical speed, airspeed m/s. */
#define PROT_RECOVER_BAND_BANK 0.08726646259971647
#define PROT_RECOVER_BAND_PITCH 0.08726646259971647
#define PROT_RECOVER_BAND_VS 2.0
#define PROT_RECOVER_BAND_AIRSPEED 5.0

/* FUNNEL_RATE: airspeed m/s^2, bank rad/s, pitch rad/s, vertical speed m/s^2 (FUNNEL_BAND is
 * RECOVER_BAND plus PLAN_MARGIN). */
#define PROT_FUNNEL_RATE_AIRSPEED 1.0
#define PROT_FUNNEL_RATE_BANK 0.2
#define PROT_FUNNEL_RATE_PITCH 0.1
#define PROT_FUNNEL_RATE_VS 1.0

/* The protections, as codes of the active list (the Python's names "airspeed", "vs", "bank",
 * "pitch"; protection_name gives them). */
enum { PROT_AIRSPEED = 0, PROT_VS = 1, PROT_BANK = 2, PROT_PITCH = 3, PROT_N = 4 };

/* fmu_src/mpc/settings.py Limits. */
typedef struct {
    double speed_min, speed_max;       /* airspeed band, m/s */
    double bank_max, pitch_max;        /* largest |roll|, |pitch|, rad */
    double climb_angle_max;            /* rad (the guidance's) */
    double stall_speed, stall_margin;  /* m/s, factor */
    double vs_climb_max, vs_descent_max; /* largest climb and descent rate over ground, m/s (> 0) */
} EnvelopeLimits;

/* fmu_src/mpc/protection.py EnvelopeProtection. */
typedef struct {
    Airframe af;
    EnvelopeLimits lim;
    double Ts;            /* sample period, s */
    double J[3];          /* J_xx, J_yy, J_zz, kg m^2 */
    double full_brake[2]; /* M_x_max / J_xx, M_y_max / J_yy, rad/s^2 */
    double brake[2];      /* BRAKING_FRACTION of full_brake */
} EnvelopeProtection;

/* The name of a protection code ("airspeed", "vs", "bank", "pitch"; "?" otherwise). */
const char *protection_name(int code);

/* protection.envelope_bounds: soft bounds lo, hi (n x 4, row-major) on [v_b_x (m/s), phi (rad),
 * theta (rad), v_n_z (m/s)] at the n nodes; wind_b_x (n, body-x wind at the nodes, m/s; NULL:
 * calm air) moves the airspeed bounds. */
void envelope_bounds(const EnvelopeLimits *lim, int n, const double *wind_b_x, double *lo, double *hi);
/* protection.recovery_funnel, in place: lo, hi (n x 4, row-major) widened to the funnel from the
 * measured quantities y0 [v_b_x (m/s), phi (rad), theta (rad), v_n_z (m/s)] at the node times tau (n, s). */
void recovery_funnel(int n, const double y0[4], const double *tau, double *lo, double *hi);

/* EnvelopeProtection(airframe, limits, Ts). */
void protection_init(EnvelopeProtection *p, const Airframe *af, const EnvelopeLimits *lim, double Ts);

/* EnvelopeProtection.command: u (6, N and N m) limited so that the protected quantities stay within
 * their limits, from the measured state x (12), the wind wind_n (3, NED, m/s; NULL: None) and the
 * estimated disturbance d_hat (6, N and N m). Writes the command into u_out (6; may be u) and the
 * protections that changed it into active (PROT_N entries: the codes in the order the Python's
 * tuple lists them, unique). Returns their number (0 .. PROT_N). */
int protection_command(const EnvelopeProtection *p, const double x[12], const double u[6], const double *wind_n,
                       const double d_hat[6], double u_out[6], int active[PROT_N]);

#endif
