/*
 * mpc_nn.h - the inference of fmu_src/mpc/nn.py NnModel in C (predict_accel, jacobians): the tanh
 * multilayer perceptron whose weights the build wrote into nn_weights.h (from the .npz of
 * build_fmu.py --nn, or the shipped default weights, as the pythonfmu FMU loads them), and the
 * check of prediction.py checked_network.
 */
#ifndef MPC_NN_H
#define MPC_NN_H

#include <stddef.h>

#include "rigid_body.h" /* Airframe */

enum { NN_NONE = 0, NN_FULL = 1, NN_RESIDUAL = 2 };

/* The network of the build (the weights themselves are constant data of nn_weights.h). */
typedef struct {
    int kind; /* NN_FULL or NN_RESIDUAL */
} NnModel;

void nn_load(NnModel *nn);
/* prediction.py checked_network for prediction_model 1 or 2: 0, or -1 with the Python's message. */
int nn_checked(const NnModel *nn, int model, const Airframe *af, char *why, size_t why_size);
/* [v_b' (m/s^2), omega_b' (rad/s^2)] (or their residual) at the state x (12) and total input u (6). */
void nn_predict_accel(const NnModel *nn, const double x[12], const double u[6], double a[6]);
/* Their Jacobians w.r.t. the state (6 x 12) and the input (6 x 6), by reverse mode. */
void nn_jacobians(const NnModel *nn, const double x[12], const double u[6], double Jx[6][12], double Ju[6][6]);
/* Solve J s = b (6 x 6) by Gaussian elimination with partial pivoting: 0, or -1 if J is singular. */
int nn_solve6(double J[6][6], const double b[6], double s[6]);

#endif
