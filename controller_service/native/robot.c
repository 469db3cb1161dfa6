/*
 * robot.c - the car-like robot's formulas (WMR-SPEC.md sections 1-3): angle wrapping, the
 * look-ahead output zeta and the decoupling matrix A(theta, phi) of zeta-dot = A v + Gamma1,
 * the disturbance map Gamma1, and the flatness map from a reference sample to the reference
 * state q_d, inputs v_d and dv_d1. The block forms (_n) apply the same function per step.
 */
#include <math.h>

#include "wmr_control.h"

#define WMR_PI 3.14159265358979323846
#define TWO_PI (2.0 * WMR_PI)

double wmr_wrap_angle(double angle) {
    /* to (-pi, pi]: fmod, then add exactly 0 or 2 pi */
    double wrapped = fmod(angle + WMR_PI, TWO_PI);
    wrapped += TWO_PI * (wrapped <= 0.0 ? 1.0 : 0.0);
    return wrapped - WMR_PI;
}

double wmr_clamp(double value, double limit) {
    if (value > limit) {
        return limit;
    }
    if (value < -limit) {
        return -limit;
    }
    return value;
}

void wmr_output_map(double x, double y, double theta, double phi, const WmrGeometry *geometry,
                    double out[6]) {
    const double ct = cos(theta), st = sin(theta);
    const double tp = theta + phi;
    const double ctp = cos(tp), stp = sin(tp);
    const double tphi = tan(phi);
    const double l = geometry->l, delta = geometry->delta;
    const double ratio = delta / l;
    out[0] = x + l * ct + delta * ctp;             /* zeta1 */
    out[1] = y + l * st + delta * stp;             /* zeta2 */
    out[2] = ct - tphi * (st + ratio * stp);       /* a11 */
    out[3] = -delta * stp;                         /* a12 */
    out[4] = st + tphi * (ct + ratio * ctp);       /* a21 */
    out[5] = delta * ctp;                          /* a22 */
}

void wmr_solve_a(const double a[4], double b1, double b2, double u[2]) {
    /* det A = delta / cos(phi) never vanishes */
    const double det = a[0] * a[3] - a[1] * a[2];
    u[0] = (a[3] * b1 - a[1] * b2) / det;
    u[1] = (a[0] * b2 - a[2] * b1) / det;
}

void wmr_gamma1(double theta, double phi, const double d[4], const WmrGeometry *geometry, double out[2]) {
    const double tp = theta + phi;
    const double d34 = d[2] + d[3];
    out[0] = d[0] - geometry->l * sin(theta) * d[2] - geometry->delta * sin(tp) * d34;
    out[1] = d[1] + geometry->l * cos(theta) * d[2] + geometry->delta * cos(tp) * d34;
}

/* The flatness map as IEEE arithmetic gives it: at zero speed its divisions give inf or NaN. */
static double flat_state(const double ref[8], double l, double out[7]) {
    const double dx = ref[1], ddx = ref[2], dddx = ref[3];
    const double dy = ref[5], ddy = ref[6], dddy = ref[7];
    const double speed_sq = dx * dx + dy * dy;
    const double v1 = sqrt(speed_sq);
    const double n = dx * ddy - dy * ddx;
    const double v1_cubed = v1 * speed_sq;
    const double along = dx * ddx + dy * ddy;
    const double denominator = v1_cubed * v1_cubed + l * l * n * n;
    out[0] = ref[0];
    out[1] = ref[4];
    out[2] = atan2(dy, dx);                                                        /* theta_d */
    out[3] = atan(l * n / v1_cubed);                                               /* phi_d */
    out[4] = v1;                                                                   /* v_d1 */
    out[5] = l * v1 * ((dx * dddy - dy * dddx) * speed_sq - 3.0 * n * along) / denominator; /* v_d2 */
    out[6] = along / v1;                                                           /* dv_d1 */
    return v1 == 0.0 ? 0.0 : denominator;
}

int wmr_flat_state(const double ref[8], double l, double out[7]) {
    double values[7];
    int c;
    if (flat_state(ref, l, values) == 0.0) {
        return WMR_ZERO_SPEED; /* heading and steering are undefined where the car stops */
    }
    for (c = 0; c < 7; c++) {
        out[c] = values[c];
    }
    return WMR_OK;
}

void wmr_wrap_angle_n(size_t n, const double *angle, double *out) {
    size_t i;
    for (i = 0; i < n; i++) {
        out[i] = wmr_wrap_angle(angle[i]);
    }
}

void wmr_output_map_n(size_t n, const double *x, const double *y, const double *theta, const double *phi,
                      const WmrGeometry *geometry, double *const out[6]) {
    size_t i;
    int c;
    double row[6];
    for (i = 0; i < n; i++) {
        wmr_output_map(x[i], y[i], theta[i], phi[i], geometry, row);
        for (c = 0; c < 6; c++) {
            out[c][i] = row[c];
        }
    }
}

void wmr_gamma1_n(size_t n, const double *theta, const double *phi, const double *const d[4],
                  const WmrGeometry *geometry, double *const out[2]) {
    size_t i;
    double di[4], row[2];
    for (i = 0; i < n; i++) {
        di[0] = d[0][i];
        di[1] = d[1][i];
        di[2] = d[2][i];
        di[3] = d[3][i];
        wmr_gamma1(theta[i], phi[i], di, geometry, row);
        out[0][i] = row[0];
        out[1][i] = row[1];
    }
}

void wmr_flat_state_n(size_t n, const double *const ref[8], double l, double *const out[7]) {
    size_t i;
    int c;
    double sample[8], row[7];
    for (i = 0; i < n; i++) {
        for (c = 0; c < 8; c++) {
            sample[c] = ref[c][i];
        }
        flat_state(sample, l, row);
        for (c = 0; c < 7; c++) {
            out[c][i] = row[c];
        }
    }
}
