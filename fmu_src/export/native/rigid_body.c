/* rigid_body.c - see rigid_body.h. The order of every operation follows plant/dynamics.py. */
#include "rigid_body.h"

#include <math.h>
#include <stddef.h>

void rotation_of_quat(double w, double a, double b, double c, double R[3][3])
{
    R[0][0] = 1 - 2 * (b * b + c * c);
    R[0][1] = 2 * (a * b - w * c);
    R[0][2] = 2 * (a * c + w * b);
    R[1][0] = 2 * (a * b + w * c);
    R[1][1] = 1 - 2 * (a * a + c * c);
    R[1][2] = 2 * (b * c - w * a);
    R[2][0] = 2 * (a * c - w * b);
    R[2][1] = 2 * (b * c + w * a);
    R[2][2] = 1 - 2 * (a * a + b * b);
}

void rotation_nb(double phi, double theta, double psi, double R[3][3])
{
    double cf = cos(phi), sf = sin(phi), ct = cos(theta), st = sin(theta), cp = cos(psi), sp = sin(psi);
    R[0][0] = ct * cp;
    R[0][1] = sf * st * cp - cf * sp;
    R[0][2] = cf * st * cp + sf * sp;
    R[1][0] = ct * sp;
    R[1][1] = sf * st * sp + cf * cp;
    R[1][2] = cf * st * sp - sf * cp;
    R[2][0] = -st;
    R[2][1] = sf * ct;
    R[2][2] = cf * ct;
}

void quat_from_euler(double phi, double theta, double psi, double q[4])
{
    double cf = cos(phi / 2), sf = sin(phi / 2), ct = cos(theta / 2), st = sin(theta / 2);
    double cp = cos(psi / 2), sp = sin(psi / 2);
    q[0] = cf * ct * cp + sf * st * sp;
    q[1] = sf * ct * cp - cf * st * sp;
    q[2] = cf * st * cp + sf * ct * sp;
    q[3] = cf * ct * sp - sf * st * cp;
}

void euler_from_quat(const double q[4], double e[3])
{
    double w = q[0], a = q[1], b = q[2], c = q[3];
    double st = 2 * (w * b - c * a);
    e[0] = atan2(2 * (w * a + b * c), 1 - 2 * (a * a + b * b));
    e[1] = asin(st < -1.0 ? -1.0 : (st > 1.0 ? 1.0 : st));
    e[2] = atan2(2 * (w * c + a * b), 1 - 2 * (b * b + c * c));
}

/* plant/dynamics.py _drag: quadratic drag on the air-relative velocity, body axes, N. */
static void drag(double u, double v, double w, double R[3][3], const Forcing *f, double d[3])
{
    if (f->wind_n != NULL) {
        double wn = f->wind_n[0], we = f->wind_n[1], wd = f->wind_n[2];
        u -= R[0][0] * wn + R[1][0] * we + R[2][0] * wd;
        v -= R[0][1] * wn + R[1][1] * we + R[2][1] * wd;
        w -= R[0][2] * wn + R[1][2] * we + R[2][2] * wd;
    }
    if (f->gust_b != NULL) {
        u -= f->gust_b[0];
        v -= f->gust_b[1];
        w -= f->gust_b[2];
    }
    double k = -0.5 * f->af->rho * sqrt(u * u + v * v + w * w);
    d[0] = k * f->af->CdA_x * u;
    d[1] = k * f->af->CdA_y * v;
    d[2] = k * f->af->CdA_z * w;
}

void f_quat(const double s[13], const double u[6], const Forcing *f, double sdot[13])
{
    const Airframe *af = f->af;
    double uu = s[3], vv = s[4], ww = s[5], qw = s[6], qx = s[7], qy = s[8], qz = s[9];
    double p = s[10], q = s[11], r = s[12];
    double R[3][3], d[3];
    rotation_of_quat(qw, qx, qy, qz, R);
    drag(uu, vv, ww, R, f, d);
    double fx = u[0] + d[0], fy = u[1] + d[1], fz = u[2] + d[2];
    double g = af->g, m = af->mass, jx = af->J_xx, jy = af->J_yy, jz = af->J_zz;
    sdot[0] = R[0][0] * uu + R[0][1] * vv + R[0][2] * ww;
    sdot[1] = R[1][0] * uu + R[1][1] * vv + R[1][2] * ww;
    sdot[2] = R[2][0] * uu + R[2][1] * vv + R[2][2] * ww;
    sdot[3] = fx / m + g * R[2][0] - (q * ww - r * vv);
    sdot[4] = fy / m + g * R[2][1] - (r * uu - p * ww);
    sdot[5] = fz / m + g * R[2][2] - (p * vv - q * uu);
    sdot[6] = 0.5 * (-qx * p - qy * q - qz * r);
    sdot[7] = 0.5 * (qw * p + qy * r - qz * q);
    sdot[8] = 0.5 * (qw * q + qz * p - qx * r);
    sdot[9] = 0.5 * (qw * r + qx * q - qy * p);
    sdot[10] = (u[3] - (jz - jy) * q * r) / jx;
    sdot[11] = (u[4] - (jx - jz) * r * p) / jy;
    sdot[12] = (u[5] - (jy - jx) * p * q) / jz;
}

void rk4_substep(double s[13], const double u[6], const Forcing *f, double dt)
{
    double k1[13], k2[13], k3[13], k4[13], t[13];
    double half = 0.5 * dt, sixth = dt / 6.0;
    f_quat(s, u, f, k1);
    for (int i = 0; i < 13; ++i) t[i] = s[i] + half * k1[i];
    f_quat(t, u, f, k2);
    for (int i = 0; i < 13; ++i) t[i] = s[i] + half * k2[i];
    f_quat(t, u, f, k3);
    for (int i = 0; i < 13; ++i) t[i] = s[i] + dt * k3[i];
    f_quat(t, u, f, k4);
    for (int i = 0; i < 13; ++i) s[i] = s[i] + sixth * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    double n = sqrt(s[6] * s[6] + s[7] * s[7] + s[8] * s[8] + s[9] * s[9]);
    for (int i = 6; i < 10; ++i) s[i] /= n;
}

void saturate(const double u[6], const Airframe *af, double out[6])
{
    for (int i = 0; i < 6; ++i) {
        double x = u[i] < af->u_min[i] ? af->u_min[i] : u[i];
        out[i] = x > af->u_max[i] ? af->u_max[i] : x;
    }
}
