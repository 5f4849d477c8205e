/*
 * uav_controller_model.h - the native controller FMU's model: what fmu_src/fmi/uav_mpc_controller_fmu.py
 * does around fmu_src/mpc/controller.py MpcController (mpc_controller.c), for the generic wrapper
 * fmi2_cs.c (see fmi2_model.h): the parameters to the configuration with the checks and messages of
 * fmu_src/fmi/config.py, the sample-and-hold on the grid t_start + k Ts, the tunable speed_cmd, the
 * outputs and the hidden state.
 */
#ifndef UAV_CONTROLLER_MODEL_H
#define UAV_CONTROLLER_MODEL_H

#include "mpc_controller.h"

typedef struct {
    MpcController ctrl;
    double applied_speed_cmd; /* the speed_cmd the controller was built with (a new value applies at the next step) */
    int started;              /* a step was taken: t_start is known */
    double t_start;           /* the first communication point (the start time), s */
    long long k_next;         /* the next sample is at t_start + k_next Ts */
    int warned_long_step;
} Model;

/* Hidden state: the controller's (CS_LEN), applied_speed_cmd, t_start; words: started, k_next,
 * warned_long_step. */
#define MODEL_HIDDEN_REALS (CS_LEN + 2)
#define MODEL_HIDDEN_WORDS 3

#endif
