/* wind.c - see wind.h. The order of every operation follows fmu_src/mpc/wind.py. */
#include "wind.h"

#include "pyrepr.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

void body_wind(const double *euler, int k, const double wind_n[3], double *out)
{
    double wn = wind_n[0], we = wind_n[1], wd = wind_n[2];
    for (int i = 0; i < k; ++i) {
        const double *e = euler + 3 * i;
        double sf = sin(e[0]), cf = cos(e[0]), st = sin(e[1]), ct = cos(e[1]), sp = sin(e[2]), cp = cos(e[2]);
        double *o = out + 3 * i;
        /* Columns of R_nb (body axes in NED) dotted with the wind. */
        o[0] = ct * cp * wn + ct * sp * we - st * wd;
        o[1] = (sf * st * cp - cf * sp) * wn + (sf * st * sp + cf * cp) * we + sf * ct * wd;
        o[2] = (cf * st * cp + sf * sp) * wn + (cf * st * sp - sf * cp) * we + cf * ct * wd;
    }
}

/* Python's repr of a list of floats, "[1.0, nan, -0.0]", into buf (size bytes, truncated). */
static void list_repr(const double *v, int n, char *buf, size_t size)
{
    size_t used = 0;
    char r[32];
    buf[0] = '\0';
    for (int i = 0; i <= n && used + 1 < size; ++i) {
        const char *piece = i == n ? "]" : py_float_repr(v[i], r);
        int w = snprintf(buf + used, size - used, "%s%s", i == 0 ? "[" : (i == n ? "" : ", "), piece);
        if (w < 0) break;
        used += (size_t)w;
    }
    if (n == 0 && size > 2) snprintf(buf, size, "[]");
}

int wind_problem(const double *wind_n, int n, char *msg, size_t msg_size)
{
    char list[160];
    int finite = 1;
    double big = 0.0;
    for (int i = 0; i < n; ++i) {
        if (!isfinite(wind_n[i])) finite = 0;
        else if (fabs(wind_n[i]) > big) big = fabs(wind_n[i]);
    }
    if (msg_size) msg[0] = '\0';
    if (n != 3 || !finite) {
        list_repr(wind_n, n, list, sizeof list);
        if (msg_size) snprintf(msg, msg_size, "wind_n = %s m/s is not three finite numbers", list);
        return 1;
    }
    if (big > WIND_MAX) {
        list_repr(wind_n, n, list, sizeof list);
        if (msg_size) snprintf(msg, msg_size, "wind_n = %s m/s is beyond +-%g m/s", list, WIND_MAX);
        return 1;
    }
    return 0;
}
