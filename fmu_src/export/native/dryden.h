/*
 * dryden.h - the Dryden turbulence of plant/turbulence.py in C: the MIL-F-8785C scales and
 * intensities, the shaping filters in Jordan form, and their exact transition over a sub-step,
 * with numpy's PCG64 normals (numpy_random.h), so that a seed gives the gusts of the Python
 * plant. The operations follow plant/turbulence.py one by one (compiled with
 * -ffp-contract=off); the constants come from plant/turbulence.py through the generated
 * plant_constants.h.
 */
#ifndef DRYDEN_H
#define DRYDEN_H

#include "numpy_random.h"

typedef struct {
    double sigma_u, sigma_v, sigma_w, L_u, L_v, L_w; /* m/s, m */
} DrydenScales;

/* plant/turbulence.py _Step: the transition over one dt. */
typedef struct {
    double dt;
    double e_u, g_u, e[2], e_dt[2], l11[2], l21[2], l22[2];
} DrydenStep;

typedef struct {
    DrydenScales scales;
    double a[3];       /* V / L of u, v, w, 1/s */
    double c[2][2];    /* output rows of the lateral filters */
    double x[5];       /* u_g, (z1, z2) of v, (z1, z2) of w */
    double gust[3];    /* body FRD, m/s */
    Pcg64 rng;
    DrydenStep cached; /* the last sub-step's transition (dt = 0: none yet) */
} Dryden;

/* plant/turbulence.py dryden_scales; intensity 1, 2 or 3, height in m. */
DrydenScales dryden_scales(int intensity, double height);
/* DrydenTurbulence(scales, airspeed, seed): stationary start (five normals drawn). */
void dryden_init(Dryden *d, const DrydenScales *scales, double airspeed, uint32_t seed);
/* The filters and the output of a restored state (x, rng already set): the gust. */
void dryden_output(Dryden *d);
/* advance(dt), dt > 0. */
void dryden_advance(Dryden *d, double dt);

#endif
