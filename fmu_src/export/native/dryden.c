/* dryden.c - see dryden.h; every formula as in plant/turbulence.py. */
#include "dryden.h"

#include <math.h>

#include "plant_constants.h"

static void low_altitude(int intensity, double h_ft, double out[6])
{
    double k = 0.177 + 0.000823 * h_ft;
    double sigma_w = 0.1 * TURB_W20_KNOTS[intensity] * TURB_KNOT / TURB_FT;
    double sigma_uv = sigma_w / pow(k, 0.4);
    double L_uv = h_ft / pow(k, 1.2);
    out[0] = sigma_uv, out[1] = sigma_uv, out[2] = sigma_w, out[3] = L_uv, out[4] = L_uv, out[5] = h_ft;
}

/* numpy.interp(x, xp, fp) for x inside or beyond the table (numpy's arithmetic). */
static double interp(double x, const double *xp, const double *fp, int n)
{
    if (x < xp[0]) return fp[0];
    if (x >= xp[n - 1]) return x == xp[n - 1] ? fp[n - 1] : fp[n - 1];
    int j = 0;
    while (j + 1 < n && xp[j + 1] <= x) ++j;
    double slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j]);
    double y = slope * (x - xp[j]) + fp[j];
    if (isnan(y)) y = slope * (x - xp[j + 1]) + fp[j + 1];
    return y;
}

static void high_altitude(int intensity, double h_ft, double out[6])
{
    double sigma = interp(h_ft, TURB_POE_ALTITUDES_FT, TURB_POE_SIGMA_FT_S[intensity], TURB_POE_N);
    double L = TURB_HIGH_ALTITUDE_SCALE_FT;
    out[0] = sigma, out[1] = sigma, out[2] = sigma, out[3] = L, out[4] = L, out[5] = L;
}

DrydenScales dryden_scales(int intensity, double height)
{
    double ft[6], h_ft = height / TURB_FT;
    if (h_ft < TURB_MIN_HEIGHT_FT) h_ft = TURB_MIN_HEIGHT_FT;
    if (h_ft <= TURB_LOW_ALTITUDE_FT) {
        low_altitude(intensity, h_ft, ft);
    } else if (h_ft >= TURB_MEDIUM_ALTITUDE_FT) {
        high_altitude(intensity, h_ft, ft);
    } else {
        double lo[6], hi[6];
        double s = (h_ft - TURB_LOW_ALTITUDE_FT) / (TURB_MEDIUM_ALTITUDE_FT - TURB_LOW_ALTITUDE_FT);
        low_altitude(intensity, TURB_LOW_ALTITUDE_FT, lo);
        high_altitude(intensity, TURB_MEDIUM_ALTITUDE_FT, hi);
        for (int i = 0; i < 6; ++i) ft[i] = lo[i] + s * (hi[i] - lo[i]);
    }
    DrydenScales sc = {TURB_FT * ft[0], TURB_FT * ft[1], TURB_FT * ft[2],
                       TURB_FT * ft[3], TURB_FT * ft[4], TURB_FT * ft[5]};
    return sc;
}

/* plant/turbulence.py gamma_p: P(n, x) for integer n >= 1. */
static double gamma_p(int n, double x)
{
    if (x == INFINITY) return 1.0;
    if (x <= 0.0) return 0.0;
    if (x > 1.0) {
        double term = 1.0, total = 1.0;
        for (int k = 1; k < n; ++k) {
            term *= x / k;
            total += term;
        }
        return 1.0 - exp(-x) * total;
    }
    double factorial = 1.0;
    for (int k = 2; k <= n; ++k) factorial *= k;
    double term = pow(x, n) / factorial, total = term;
    int k = n;
    while (term > 1e-17 * total) {
        k += 1;
        term *= x / k;
        total += term;
    }
    return exp(-x) * total;
}

static void second_order_noise(double a, double dt, double *l11, double *l21, double *l22)
{
    double b = 2.0 * a, x = 2.0 * a * dt;
    double j0 = (x != INFINITY ? -expm1(-x) : 1.0) / b;
    double j1 = gamma_p(2, x) / pow(b, 2);
    double j2 = 2.0 * gamma_p(3, x) / pow(b, 3);
    *l11 = sqrt(j2);
    *l21 = *l11 > 0.0 ? j1 / *l11 : 0.0;
    double rest = j0 - *l21 * *l21;
    *l22 = sqrt(rest > 0.0 ? rest : 0.0);
}

static void make_step(const Dryden *d, double dt, DrydenStep *st)
{
    int inf = dt == INFINITY;
    st->dt = dt;
    st->e_u = inf ? 0.0 : exp(-d->a[0] * dt);
    st->g_u = d->scales.sigma_u * sqrt(inf ? 1.0 : -expm1(-2.0 * d->a[0] * dt));
    for (int k = 0; k < 2; ++k) {
        st->e[k] = inf ? 0.0 : exp(-d->a[1 + k] * dt);
        st->e_dt[k] = inf ? 0.0 : st->e[k] * dt;
        second_order_noise(d->a[1 + k], dt, &st->l11[k], &st->l21[k], &st->l22[k]);
    }
}

static void apply(Dryden *d, const DrydenStep *st)
{
    double n[5];
    for (int i = 0; i < 5; ++i) n[i] = numpy_standard_normal(&d->rng);
    double u = d->x[0], v1 = d->x[1], v2 = d->x[2], w1 = d->x[3], w2 = d->x[4];
    d->x[0] = st->e_u * u + st->g_u * n[0];
    d->x[1] = st->e[0] * v1 + st->e_dt[0] * v2 + st->l11[0] * n[1];
    d->x[2] = st->e[0] * v2 + st->l21[0] * n[1] + st->l22[0] * n[2];
    d->x[3] = st->e[1] * w1 + st->e_dt[1] * w2 + st->l11[1] * n[3];
    d->x[4] = st->e[1] * w2 + st->l21[1] * n[3] + st->l22[1] * n[4];
}

void dryden_output(Dryden *d)
{
    d->gust[0] = d->x[0];
    d->gust[1] = d->c[0][0] * d->x[1] + d->c[0][1] * d->x[2];
    d->gust[2] = d->c[1][0] * d->x[3] + d->c[1][1] * d->x[4];
}

void dryden_init(Dryden *d, const DrydenScales *scales, double airspeed, uint32_t seed)
{
    d->scales = *scales;
    d->a[0] = airspeed / scales->L_u;
    d->a[1] = airspeed / scales->L_v;
    d->a[2] = airspeed / scales->L_w;
    double av = d->a[1], aw = d->a[2], sv = scales->sigma_v, sw = scales->sigma_w;
    d->c[0][0] = sv * sqrt(av) * av * (1.0 - sqrt(3.0));
    d->c[0][1] = sv * sqrt(av) * sqrt(3.0);
    d->c[1][0] = sw * sqrt(aw) * aw * (1.0 - sqrt(3.0));
    d->c[1][1] = sw * sqrt(aw) * sqrt(3.0);
    pcg64_seed(&d->rng, seed);
    for (int i = 0; i < 5; ++i) d->x[i] = 0.0;
    DrydenStep st;
    make_step(d, INFINITY, &st);
    apply(d, &st);
    dryden_output(d);
    d->cached.dt = 0.0;
}

void dryden_advance(Dryden *d, double dt)
{
    if (d->cached.dt != dt) make_step(d, dt, &d->cached);
    apply(d, &d->cached);
    dryden_output(d);
}
