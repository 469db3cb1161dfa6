/*
 * ftc.c - FTC, finite-time tracking of the car-like robot in chained form (WMR-SPEC.md
 * section 6; the construction and its sources are in controller_service/laws/finite_time.py).
 *
 * Chained form z1 = x, z2 = tan(phi) / (l cos^3 theta), z3 = tan theta, z4 = y with
 * w1 = v1 cos theta. The x-subsystem converges first, w1 = x_d' - k4 sig(x - x_d)^(1/2); the
 * third-order chain of y is driven by the homogeneous finite-time law
 * y''' = y_d''' - k1 sig(xi1)^a1 - k2 sig(xi2)^a2 - k3 sig(xi3)^a3 with a3 = alpha,
 * a2 = alpha / (2 - alpha), a1 = alpha / (3 - 2 alpha). The measured heading is kept within
 * +-theta_max and |w1| >= w1_min.
 */
#include <math.h>

#include "../wmr_control.h"

/* Exponent of the x-subsystem's finite-time law. */
#define X_EXPONENT 0.5

/* sign(value) |value|^exponent */
static double sig(double value, double exponent) {
    return copysign(pow(fabs(value), exponent), value);
}

void wmr_ftc_reset(WmrFtcState *state, const WmrFtcGains *gains) {
    const double alpha = gains->alpha;
    state->alpha1 = alpha / (3.0 - 2.0 * alpha);
    state->alpha2 = alpha / (2.0 - alpha);
    state->alpha3 = alpha;
}

int wmr_ftc_step(WmrFtcState *state, const WmrFtcGains *g, const WmrGeometry *geometry, double h,
                 const double q[4], const double ref[8], double v[2], double diag[WMR_DIAGNOSTICS]) {
    const double l = geometry->l;
    const double x = q[0], y = q[1];
    const double phi = wmr_clamp(q[3], geometry->phi_max);
    /* wrapped first: the chained form needs theta in (-pi/2, pi/2) modulo 2 pi, not the raw angle */
    const double theta = wmr_clamp(wmr_wrap_angle(q[2]), g->theta_max);
    const double ct = cos(theta), st = sin(theta);
    const double tphi = tan(phi);
    const double z2 = tphi / (l * ct * ct * ct);
    const double z3 = st / ct;
    double w1, xi1, xi2, xi3, y3, w2, v1, cphi;
    int i;
    (void)h;
    w1 = ref[1] - g->k4 * sig(x - ref[0], X_EXPONENT);
    if (fabs(w1) < g->w1_min) {
        w1 = copysign(g->w1_min, w1);
    }
    xi1 = y - ref[4];
    xi2 = w1 * z3 - ref[5];
    xi3 = ref[2] * z3 + w1 * w1 * z2 - ref[6];
    y3 = (ref[7] - g->k1 * sig(xi1, state->alpha1) - g->k2 * sig(xi2, state->alpha2)
          - g->k3 * sig(xi3, state->alpha3));
    w2 = (y3 - ref[3] * z3 - 3.0 * ref[2] * w1 * z2) / (w1 * w1);

    v1 = w1 / ct;
    /* z2' = v2 / (l cos^3 theta cos^2 phi) + 3 tan^2 phi sin theta v1 / (l^2 cos^4 theta), solved for v2 */
    cphi = cos(phi);
    v[0] = v1;
    v[1] = (w2 - 3.0 * tphi * tphi * st * v1 / (l * l * pow(ct, 4.0))) * l * pow(ct, 3.0) * cphi * cphi;
    for (i = 0; i < WMR_DIAGNOSTICS; i++) {
        diag[i] = NAN;
    }
    diag[6] = w1;
    diag[7] = w2;
    return WMR_OK;
}
