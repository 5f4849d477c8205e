/*
 * Compiled kernels of the controller's per-sample arithmetic (optional).
 *
 * The numpy implementations in fmu_src/mpc/sdc.py, fmu_src/mpc/discretize.py and
 * fmu_src/mpc/avoidance.py are the definitions; these functions compute the same numbers for
 * a batch of small matrices without numpy's per-call overhead, which dominates at the
 * controller's sizes (12 states, 30 nodes). fmu_src/mpc/kernels.py loads this file with
 * ctypes, and tests/test_kernels.py checks every function against its numpy definition.
 *
 * Plain C99, no Python or numpy headers, no global state: any C compiler, and the same
 * library serves every interpreter. All arrays are dense, row-major (C order) doubles.
 */

#include <float.h>
#include <math.h>
#include <string.h>

#if defined(_WIN32)
#define KERNEL_API __declspec(dllexport)
#else
#define KERNEL_API __attribute__((visibility("default")))
#endif
#if defined(__GNUC__) || defined(__clang__)
#define KERNEL_INLINE static inline __attribute__((always_inline))
#else
#define KERNEL_INLINE static inline
#endif

/* Bumped whenever a signature or a meaning changes; fmu_src/mpc/kernels.py checks it. */
#define KERNELS_ABI 1

KERNEL_API int uavmpc_kernels_abi(void) { return KERNELS_ABI; }

/* ---------------------------------------------------------------------------------------
 * SDC model (fmu_src/mpc/sdc.py: SdcModel.A and position_attitude_jacobian)
 * ------------------------------------------------------------------------------------- */

#define NX 12
/* Below this |x| the Taylor series of sinc and cosc are used (fmu_src.mpc.sdc.TAYLOR_BELOW). */
#define TAYLOR_BELOW 1e-3

static double sinc(double x) {
    if (fabs(x) < TAYLOR_BELOW) {
        double x2 = x * x;
        return 1.0 - x2 / 6.0 * (1.0 - x2 / 20.0 * (1.0 - x2 / 42.0));
    }
    return sin(x) / x;
}

static double cosc(double x) {
    if (fabs(x) < TAYLOR_BELOW) {
        double x2 = x * x;
        return -x / 2.0 * (1.0 - x2 / 12.0 * (1.0 - x2 / 30.0));
    }
    double s = sin(0.5 * x);
    return -2.0 * s * s / x;
}

/*
 * A_c(x) for K states x (K, 12) into A (K, 12, 12), which is overwritten.
 * par = [mass, g, rho, CdA_x, CdA_y, CdA_z, J_xx, J_yy, J_zz]; drag: include A22.
 */
KERNEL_API void uavmpc_sdc_a(int K, const double *x, const double *par, int drag, double *A) {
    const double mass = par[0], g = par[1], rho = par[2];
    const double jx = par[6], jy = par[7], jz = par[8];
    for (int k = 0; k < K; ++k) {
        const double *s = x + (size_t)k * NX;
        double *a = A + (size_t)k * NX * NX;
        memset(a, 0, sizeof(double) * NX * NX);
        const double u = s[3], v = s[4], w = s[5];
        const double phi = s[6], th = s[7], psi = s[8];
        const double pr = s[9], qr = s[10], rr = s[11];
        const double cf = cos(phi), sf = sin(phi), ct = cos(th), st = sin(th), cp = cos(psi), sp = sin(psi);
#define E(i, j) a[(i) * NX + (j)]
        E(0, 3) = ct * cp;
        E(0, 4) = sf * st * cp - cf * sp;
        E(0, 5) = cf * st * cp + sf * sp;
        E(1, 3) = ct * sp;
        E(1, 4) = sf * st * sp + cf * cp;
        E(1, 5) = cf * st * sp - sf * cp;
        E(2, 3) = -st;
        E(2, 4) = sf * ct;
        E(2, 5) = cf * ct;
        if (drag) {
            const double kd = -0.5 * rho / mass * sqrt(u * u + v * v + w * w);
            E(3, 3) = kd * par[3];
            E(4, 4) = kd * par[4];
            E(5, 5) = kd * par[5];
        }
        E(3, 7) = -g * sinc(th);
        E(4, 6) = g * ct * sinc(phi);
        E(5, 6) = g * ct * cosc(phi);
        E(5, 7) = g * cosc(th);
        E(3, 10) = -w;
        E(3, 11) = v;
        E(4, 9) = w;
        E(4, 11) = -u;
        E(5, 9) = -v;
        E(5, 10) = u;
        const double tt = st / ct;
        E(6, 9) = 1.0;
        E(6, 10) = sf * tt;
        E(6, 11) = cf * tt;
        E(7, 10) = cf;
        E(7, 11) = -sf;
        E(8, 10) = sf / ct;
        E(8, 11) = cf / ct;
        E(9, 10) = rr * jy / jx;
        E(9, 11) = -qr * jz / jx;
        E(10, 9) = -rr * jx / jy;
        E(10, 11) = pr * jz / jy;
        E(11, 9) = qr * jx / jz;
        E(11, 10) = -pr * jy / jz;
#undef E
    }
}

/* d(R_nb(Theta) v_b)/d(phi, theta, psi) for K states (K, 12) into J (K, 3, 3). */
KERNEL_API void uavmpc_position_attitude_jacobian(int K, const double *x, double *J) {
    for (int k = 0; k < K; ++k) {
        const double *s = x + (size_t)k * NX;
        double *j = J + (size_t)k * 9;
        const double u = s[3], v = s[4], w = s[5];
        const double cf = cos(s[6]), sf = sin(s[6]), ct = cos(s[7]), st = sin(s[7]);
        const double cp = cos(s[8]), sp = sin(s[8]);
        /* R = Rz(psi) Ry(theta) Rx(phi); a = Rx v, b = Ry a, c = Rz b = R v. */
        const double a1 = u, a2 = cf * v - sf * w, a3 = sf * v + cf * w;
        const double b1 = ct * a1 + st * a3, b2 = a2, b3 = -st * a1 + ct * a3;
        const double c1 = cp * b1 - sp * b2, c2 = sp * b1 + cp * b2;
        /* d/dphi = R (e_x x v) = R [0, -w, v] */
        const double f2 = -cf * w - sf * v, f3 = -sf * w + cf * v;
        const double g1 = st * f3, g2 = f2, g3 = ct * f3;
        j[0] = cp * g1 - sp * g2;
        j[3] = sp * g1 + cp * g2;
        j[6] = g3;
        /* d/dtheta = Rz (e_y x b) = Rz [b3, 0, -b1] */
        j[1] = cp * b3;
        j[4] = sp * b3;
        j[7] = -b1;
        /* d/dpsi = e_z x (R v) = [-c2, c1, 0] */
        j[2] = -c2;
        j[5] = c1;
        j[8] = 0.0;
    }
}

/* ---------------------------------------------------------------------------------------
 * Zero-order hold (fmu_src/mpc/discretize.py: BatchZoh and expm_top_rows)
 * ------------------------------------------------------------------------------------- */

/* Largest sizes the stack buffers hold. */
#define ZOH_MAX_N 16
#define ZOH_MAX_M 16
#define ZOH_MAX_W (ZOH_MAX_N + ZOH_MAX_M)
/* 1-norm that the scaled matrix must not exceed (fmu_src.mpc.discretize._THETA). */
#define ZOH_THETA 0.5

/* C (n, w) = L[:, :n] @ R (n, w); L and R have row stride w; C may not alias.
   Always inlined so that the controller's sizes get loops of constant length. */
KERNEL_INLINE void top_product(int n, int w, const double *L, const double *R, double *C) {
    for (int i = 0; i < n; ++i) {
        double *c = C + i * w;
        for (int j = 0; j < w; ++j) c[j] = 0.0;
        const double *l = L + i * w;
        for (int k = 0; k < n; ++k) {
            const double lik = l[k];
            if (lik == 0.0) continue; /* the SDC blocks are sparse: zeros are common */
            const double *r = R + k * w;
            for (int j = 0; j < w; ++j) c[j] += lik * r[j];
        }
    }
}

/*
 * Top n rows of expm([[F, G], [0, 0]]) for T = [F, G] (n, n + m), in place: degree-12
 * Taylor polynomial (Paterson-Stockmeyer in X^4) with scaling and squaring, the scaling
 * 2^-s with s the smallest integer >= 0 such that ||T||_1 2^-s <= ZOH_THETA.
 */
KERNEL_INLINE void expm_top_rows_one(int n, int m, double *T) {
    static const double c[13] = {1.0,
                                 1.0,
                                 1.0 / 2.0,
                                 1.0 / 6.0,
                                 1.0 / 24.0,
                                 1.0 / 120.0,
                                 1.0 / 720.0,
                                 1.0 / 5040.0,
                                 1.0 / 40320.0,
                                 1.0 / 362880.0,
                                 1.0 / 3628800.0,
                                 1.0 / 39916800.0,
                                 1.0 / 479001600.0};
    const int w = n + m, nw = n * w;
    double X2[ZOH_MAX_N * ZOH_MAX_W], X3[ZOH_MAX_N * ZOH_MAX_W], X4[ZOH_MAX_N * ZOH_MAX_W];
    double E[ZOH_MAX_N * ZOH_MAX_W], P[ZOH_MAX_N * ZOH_MAX_W];
    double norm = 0.0;
    int finite = 1;
    for (int j = 0; j < w; ++j) {
        double col = 0.0;
        for (int i = 0; i < n; ++i) col += fabs(T[i * w + j]);
        if (!(col <= DBL_MAX)) finite = 0; /* NaN or inf */
        else if (col > norm) norm = col;
    }
    if (!finite) { /* a NaN result, as numpy gives; never an unbounded squaring loop */
        for (int i = 0; i < nw; ++i) T[i] = NAN;
        return;
    }
    int s = 0;
    if (norm > ZOH_THETA) s = (int)ceil(log2(norm / ZOH_THETA)); /* at most about 1025 */
    const double scale = ldexp(1.0, -s);
    double *X1 = T;
    for (int i = 0; i < nw; ++i) X1[i] *= scale;
    top_product(n, w, X1, X1, X2);
    top_product(n, w, X2, X1, X3);
    top_product(n, w, X2, X2, X4);
    for (int i = 0; i < nw; ++i) P[i] = c[12] * X4[i] + c[11] * X3[i] + c[10] * X2[i] + c[9] * X1[i];
    for (int i = 0; i < n; ++i) P[i * w + i] += c[8];
    top_product(n, w, P, X4, E);
    for (int i = 0; i < nw; ++i) E[i] += c[7] * X3[i] + c[6] * X2[i] + c[5] * X1[i];
    for (int i = 0; i < n; ++i) E[i * w + i] += c[4];
    top_product(n, w, E, X4, P);
    for (int i = 0; i < nw; ++i) P[i] += c[3] * X3[i] + c[2] * X2[i] + X1[i];
    for (int i = 0; i < n; ++i) P[i * w + i] += 1.0;
    /* Squaring of [[Phi, Gam], [0, I]]: [Phi Phi, Phi Gam + Gam]. */
    double *cur = P, *nxt = E;
    for (int q = 0; q < s; ++q) {
        top_product(n, w, cur, cur, nxt);
        for (int i = 0; i < n; ++i)
            for (int j = n; j < w; ++j) nxt[i * w + j] += cur[i * w + j];
        double *tmp = cur;
        cur = nxt;
        nxt = tmp;
    }
    memcpy(T, cur, sizeof(double) * nw);
}

/*
 * ZOH of x' = A_k x + B_k u held over dt_k, for K nodes: Ad (K, n, n), Bd (K, n, m).
 * A (K, n, n); B (K, n, m), or (n, m) shared when b_shared; dt (K,); x_scale (n,) and
 * u_scale (m,) the diagonal similarity x = D_x x~, u = D_u u~ applied before the
 * exponential and undone after it (fewer squarings, the same result).
 * Returns 0, or -1 if n or m exceeds the buffers.
 */
KERNEL_API int uavmpc_zoh(int K, int n, int m, const double *A, const double *B, int b_shared, const double *dt,
                          const double *x_scale, const double *u_scale, double *Ad, double *Bd) {
    if (n < 1 || m < 0 || n > ZOH_MAX_N || m > ZOH_MAX_M) return -1;
    const int w = n + m;
    double T[ZOH_MAX_N * ZOH_MAX_W];
    for (int k = 0; k < K; ++k) {
        const double *a = A + (size_t)k * n * n;
        const double *b = B + (b_shared ? 0 : (size_t)k * n * m);
        const double h = dt[k];
        for (int i = 0; i < n; ++i) {
            const double r = h / x_scale[i];
            for (int j = 0; j < n; ++j) T[i * w + j] = a[i * n + j] * r * x_scale[j];
            for (int j = 0; j < m; ++j) T[i * w + n + j] = b[i * m + j] * r * u_scale[j];
        }
        /* The controller's sizes (12 states; 6 inputs, or 7 with the affine column) unrolled. */
        if (n == 12 && m == 7)
            expm_top_rows_one(12, 7, T);
        else if (n == 12 && m == 6)
            expm_top_rows_one(12, 6, T);
        else
            expm_top_rows_one(n, m, T);
        double *ad = Ad + (size_t)k * n * n, *bd = Bd + (size_t)k * n * m;
        for (int i = 0; i < n; ++i) {
            for (int j = 0; j < n; ++j) ad[i * n + j] = T[i * w + j] * x_scale[i] / x_scale[j];
            for (int j = 0; j < m; ++j) bd[i * m + j] = T[i * w + n + j] * x_scale[i] / u_scale[j];
        }
    }
    return 0;
}

/* ---------------------------------------------------------------------------------------
 * Keep-out half-spaces (fmu_src/mpc/avoidance.py: keepout_rows)
 * ------------------------------------------------------------------------------------- */

/*
 * Linearised keep-out rows n' p >= lower at N nodes for K obstacles.
 * p_lin (N, 3) linearisation positions; track (N, 2) horizontal direction of travel;
 * cylinder (K,) 1 for an infinite vertical cylinder; radius (K,); o_pred (N, K, 3)
 * predicted centres; clearance: horizontal clearance (safety distance plus margin);
 * clearance_v: vertical clearance of a sphere slot's finite cylinder (safety height plus
 * margin); band: right-of-way band as a fraction of the keep-out radius. Each row is the
 * face the linearisation point is furthest outside of, in units of the face's clearance.
 * Writes normals (N, K, 3) and lower (N, K).
 */
KERNEL_API void uavmpc_keepout_rows(int N, int K, const double *p_lin, const double *track, const int *cylinder,
                                    const double *radius, const double *o_pred, double clearance,
                                    double clearance_v, double band, double *normals, double *lower) {
    for (int j = 0; j < N; ++j) {
        double t0 = track[2 * j], t1 = track[2 * j + 1];
        double tn = sqrt(t0 * t0 + t1 * t1);
        if (tn < 1e-9) tn = 1e-9;
        t0 /= tn;
        t1 /= tn;
        const double r0 = -t1, r1 = t0; /* right of the track */
        for (int i = 0; i < K; ++i) {
            const double *o = o_pred + ((size_t)j * K + i) * 3;
            double *nv = normals + ((size_t)j * K + i) * 3;
            double d0 = p_lin[3 * j] - o[0], d1 = p_lin[3 * j + 1] - o[1];
            const double dz = p_lin[3 * j + 2] - o[2];
            const double r_keep = radius[i] + clearance, h_keep = radius[i] + clearance_v;
            if (!cylinder[i] && fabs(dz) * r_keep > sqrt(d0 * d0 + d1 * d1) * h_keep) {
                const double s = dz > 0.0 ? 1.0 : -1.0; /* dz != 0 here */
                nv[0] = 0.0;
                nv[1] = 0.0;
                nv[2] = s;
                lower[(size_t)j * K + i] = s * o[2] + h_keep;
                continue;
            }
            const double along = d0 * t0 + d1 * t1, lateral = d0 * r0 + d1 * r1;
            if (along < 0.0 && fabs(lateral) < band * r_keep) {
                const double shift = band * r_keep - lateral;
                d0 += shift * r0;
                d1 += shift * r1;
            }
            const double norm = sqrt(d0 * d0 + d1 * d1);
            nv[0] = norm < 1e-6 ? r0 : d0 / norm;
            nv[1] = norm < 1e-6 ? r1 : d1 / norm;
            nv[2] = 0.0;
            lower[(size_t)j * K + i] = nv[0] * o[0] + nv[1] * o[1] + r_keep;
        }
    }
}
