/*
 * uav_plant_model.h - the native plant FMU's model: what fmu_src/fmi/uav_plant_fmu.py does around
 * plant/integrators.py RigidBodyPlant, for the generic wrapper fmi2_cs.c (see fmi2_model.h).
 */
#ifndef UAV_PLANT_MODEL_H
#define UAV_PLANT_MODEL_H

#include "dryden.h"
#include "rigid_body.h"

typedef struct {
    Airframe af;
    double wind_n[3];
    int has_wind;        /* a zero wind is no wind, as plant_from_parameters has it */
    double max_substep;  /* s */
    double s[13];        /* [p_n, v_b, q_nb (w, x, y, z), omega_b] */
    double u_held[6];    /* the last finite input, N and N m */
    unsigned bad_inputs; /* bit per input that is non-finite now (logged once) */
    int turbulent;
    Dryden turbulence;
} Model;

/* Hidden state: s (13), u_held (6), the turbulence filter (5); words: bad_inputs, the PCG64
 * state (state hi/lo, increment hi/lo, has_uint32, uinteger). */
#define MODEL_HIDDEN_REALS 24
#define MODEL_HIDDEN_WORDS 7

#endif
