/*
 * rigid_body.h - the 6-DoF rigid-body dynamics of plant/dynamics.py and the RK4 sub-step of
 * plant/integrators.py, in C, for the native plant FMU.
 *
 * Written by hand, term by term in the order of the Python (plant/dynamics.py _rates, _drag,
 * f_quat, _rotation_of_quat, euler_from_quat; plant/integrators.py rk4_step and the quaternion
 * normalisation) and compiled with -ffp-contract=off, so that the floating-point operations
 * are the same; tests/test_native_plant.py holds the two equal.
 */
#ifndef RIGID_BODY_H
#define RIGID_BODY_H

/* plant/params.py AirframeParams, the fields the dynamics use. */
typedef struct {
    double mass, J_xx, J_yy, J_zz, g, rho, CdA_x, CdA_y, CdA_z;
    double u_min[6], u_max[6];
} Airframe;

/* What the right-hand side needs besides the state and the input. */
typedef struct {
    const Airframe *af;
    const double *wind_n; /* NED, m/s; NULL: no wind (plant/integrators.py keeps None for a zero wind) */
    const double *gust_b; /* body FRD, m/s; NULL: no turbulence */
} Forcing;

/* Rows of R_nb of a unit quaternion [w, x, y, z]. */
void rotation_of_quat(double w, double a, double b, double c, double R[3][3]);
/* R_nb of Z-Y-X Euler angles (plant/dynamics.py rotation_nb). */
void rotation_nb(double phi, double theta, double psi, double R[3][3]);
/* [w, x, y, z] of Z-Y-X Euler angles (plant/dynamics.py quat_from_euler). */
void quat_from_euler(double phi, double theta, double psi, double q[4]);
/* (phi, theta, psi) of a unit quaternion (plant/dynamics.py euler_from_quat). */
void euler_from_quat(const double q[4], double e[3]);
/* The 13-state quaternion form s' = f_quat(s, u) (u already saturated), drag included. */
void f_quat(const double s[13], const double u[6], const Forcing *f, double sdot[13]);
/* One RK4 step of dt s, then the quaternion put back on the unit sphere. */
void rk4_substep(double s[13], const double u[6], const Forcing *f, double dt);
/* u clipped to the airframe's limits (plant/dynamics.py saturate). */
void saturate(const double u[6], const Airframe *af, double out[6]);

#endif
