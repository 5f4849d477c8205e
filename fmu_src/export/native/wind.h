/*
 * wind.h - fmu_src/mpc/wind.py in C: the wind in body axes and the check of a wind input.
 *
 * Pure C99 with libm, no globals, no allocation; compiled with -ffp-contract=off, in the order of
 * the Python (tests/test_native_stages.py holds the two equal). Units SI: NED wind, m/s; Z-Y-X
 * Euler angles, rad.
 */
#ifndef UAV_WIND_H
#define UAV_WIND_H

#include <stddef.h>

/* fmu_src/mpc/settings.py WIND_MAX: largest wind component the controller accepts, m/s. */
#define WIND_MAX 150.0
/* fmu_src/mpc/wind.py speed_mode values. */
#define WIND_SPEED_AIR 0
#define WIND_SPEED_GROUND 1

/* R_nb(phi, theta, psi)^T wind_n at each of the k attitudes euler (k x 3, row-major, rad): out
 * (k x 3, body FRD, m/s), as wind.body_wind. */
void body_wind(const double *euler, int k, const double wind_n[3], double *out);

/* Why a wind input of n components (the controller's: 3) is not used, as wind.wind_problem:
 * returns 1 with the message ("wind_n = [1.0, nan, 0.0] m/s is not three finite numbers", "wind_n
 * = [...] m/s is beyond +-150 m/s"), or 0 (msg ""). */
int wind_problem(const double *wind_n, int n, char *msg, size_t msg_size);

#endif
