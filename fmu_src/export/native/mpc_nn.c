/*
 * mpc_nn.c - fmu_src/mpc/nn.py inference in C (see mpc_nn.h). numpy's matrix products go to its
 * BLAS; here each sum runs in index order, so the two may differ by a rounding per product.
 */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "mpc_nn.h"
#include "nn_weights.h"

#include "pyrepr.h"

void nn_load(NnModel *nn) { nn->kind = NN_WEIGHTS_KIND; }

/* math.isclose(a, b, rel_tol=1e-9) */
static int isclose(double a, double b)
{
    if (a == b) return 1;
    double d = fabs(a - b);
    return d <= 1e-9 * fabs(b) || d <= 1e-9 * fabs(a);
}

int nn_checked(const NnModel *nn, int model, const Airframe *af, char *why, size_t why_size)
{
    const char *want = model == 1 ? "full" : "residual";
    const char *have = nn->kind == NN_FULL ? "full" : "residual";
    if ((model == 1) != (nn->kind == NN_FULL)) {
        snprintf(why, why_size, "prediction_model = %d needs a '%s' network; the weights hold '%s'", model, want, have);
        return -1;
    }
    const char *names[9] = {"mass", "J_xx", "J_yy", "J_zz", "g", "rho", "CdA_x", "CdA_y", "CdA_z"};
    const double ours[9] = {af->mass, af->J_xx, af->J_yy, af->J_zz, af->g, af->rho, af->CdA_x, af->CdA_y, af->CdA_z};
    for (int k = 0; k < 9; ++k)
        if (!isclose(nn_trained_for[k], ours[k])) {
            char a[32], b[32];
            snprintf(why, why_size,
                     "%s = %s: the neural-network weights were trained for %s = %s; retrain them for this airframe "
                     "(uavmpc train) or use prediction_model = 0",
                     names[k], py_float_repr(ours[k], b), names[k], py_float_repr(nn_trained_for[k], a));
            return -1;
        }
    return 0;
}

/* The forward pass: acts[l] is the input of layer l (acts[0] the normalised features), y the output. */
static void forward(const double x[12], const double u[6], double acts[NN_LAYERS][NN_MAX_WIDTH], double y[NN_OUT])
{
    static const int feature_states[8] = {3, 4, 5, 6, 7, 9, 10, 11};
    double f[NN_IN];
    for (int k = 0; k < 8; ++k) f[k] = x[feature_states[k]];
    for (int k = 0; k < 6; ++k) f[8 + k] = u[k];
    for (int k = 0; k < NN_IN; ++k) acts[0][k] = (f[k] - nn_in_mean[k]) / nn_in_std[k];
    for (int l = 0; l < NN_LAYERS; ++l) {
        int n_in = nn_sizes[l], n_out = nn_sizes[l + 1];
        const double *W = nn_weights[l], *b = nn_biases[l];
        double *out = l == NN_LAYERS - 1 ? y : acts[l + 1];
        for (int j = 0; j < n_out; ++j) {
            double a = 0.0;
            for (int i = 0; i < n_in; ++i) a += acts[l][i] * W[i * n_out + j];
            a = a + b[j];
            out[j] = l == NN_LAYERS - 1 ? a : tanh(a);
        }
    }
}

void nn_predict_accel(const NnModel *nn, const double x[12], const double u[6], double a[6])
{
    (void)nn;
    double acts[NN_LAYERS][NN_MAX_WIDTH], y[NN_OUT];
    forward(x, u, acts, y);
    for (int k = 0; k < NN_OUT; ++k) a[k] = nn_out_mean[k] + nn_out_std[k] * y[k];
}

void nn_jacobians(const NnModel *nn, const double x[12], const double u[6], double Jx[6][12], double Ju[6][6])
{
    (void)nn;
    static const int feature_states[8] = {3, 4, 5, 6, 7, 9, 10, 11};
    double acts[NN_LAYERS][NN_MAX_WIDTH], y[NN_OUT];
    forward(x, u, acts, y);
    /* mlp_input_jacobian: G = W_L^T, then G = (G * (1 - h^2)) @ W_{l-1}^T down the layers */
    double G[NN_OUT][NN_MAX_WIDTH], H[NN_OUT][NN_MAX_WIDTH];
    int width = nn_sizes[NN_LAYERS - 1];
    const double *WL = nn_weights[NN_LAYERS - 1];
    for (int o = 0; o < NN_OUT; ++o)
        for (int i = 0; i < width; ++i) G[o][i] = WL[i * NN_OUT + o];
    for (int l = NN_LAYERS - 1; l > 0; --l) {
        int n_h = nn_sizes[l], n_prev = nn_sizes[l - 1];
        const double *h = acts[l], *W = nn_weights[l - 1];
        for (int o = 0; o < NN_OUT; ++o) {
            double gh[NN_MAX_WIDTH];
            for (int i = 0; i < n_h; ++i) gh[i] = G[o][i] * (1.0 - h[i] * h[i]);
            for (int j = 0; j < n_prev; ++j) {
                double acc = 0.0;
                for (int i = 0; i < n_h; ++i) acc += gh[i] * W[j * n_h + i];
                H[o][j] = acc;
            }
        }
        memcpy(G, H, sizeof G);
    }
    memset(Jx, 0, sizeof(double) * 6 * 12);
    for (int o = 0; o < NN_OUT; ++o) {
        for (int k = 0; k < NN_IN; ++k) G[o][k] = G[o][k] * (nn_out_std[o] / nn_in_std[k]);
        for (int k = 0; k < 8; ++k) Jx[o][feature_states[k]] = G[o][k];
        for (int k = 0; k < 6; ++k) Ju[o][k] = G[o][8 + k];
    }
}

int nn_solve6(double J[6][6], const double b[6], double s[6])
{
    double M[6][7];
    for (int i = 0; i < 6; ++i) {
        memcpy(M[i], J[i], sizeof J[i]);
        M[i][6] = b[i];
    }
    for (int c = 0; c < 6; ++c) {
        int piv = c;
        for (int r = c + 1; r < 6; ++r)
            if (fabs(M[r][c]) > fabs(M[piv][c])) piv = r;
        if (!(fabs(M[piv][c]) > 0.0)) return -1;
        if (piv != c)
            for (int k = 0; k < 7; ++k) {
                double t = M[c][k];
                M[c][k] = M[piv][k];
                M[piv][k] = t;
            }
        for (int r = c + 1; r < 6; ++r) {
            double f = M[r][c] / M[c][c];
            for (int k = c; k < 7; ++k) M[r][k] -= f * M[c][k];
        }
    }
    for (int r = 5; r >= 0; --r) {
        double acc = M[r][6];
        for (int k = r + 1; k < 6; ++k) acc -= M[r][k] * s[k];
        s[r] = acc / M[r][r];
    }
    return 0;
}
