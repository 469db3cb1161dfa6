/*
 * hc.c - HC, the paper's observer-based nonlinear H-infinity tracking controller (WMR-SPEC.md
 * section 4), forward Euler at step h.
 *
 * Per channel i the decoupled error system x'_{2i-1} = x_{2i} + w, x'_{2i} = u_i + sigma_i is
 * driven by u_i = -sigma_hat_i + u_2i, where sigma_hat_i comes from a super-twisting-like
 * observer on e_i = x_{2i} - x_ci (x_ci integrates the applied u_i) and
 * u_2i = -(beta x_{2i-1} + beta' x_{2i}) / 2 is the H-infinity state feedback of Theorem 1
 * (channel 1: beta2, beta3; channel 2: beta5, beta6). The input is reconstructed by
 * u_bar = A(theta, phi)^-1 u, v' = u_bar, so the law is dynamic: v is its own integrator state.
 */
#include <math.h>

#include "../wmr_control.h"

void wmr_hc_reset(WmrHcState *state, const WmrHcGains *gains) {
    (void)gains;
    state->started = 0;
    state->v1 = state->v2 = 0.0;
    state->xc1 = state->xc2 = 0.0;
    state->ehat1 = state->ehat2 = 0.0;
    state->sig1 = state->sig2 = 0.0;
}

/* sign(0) = 0, as the spec asks: copysign alone would give +-1 */
static double sign(double value) {
    return value != 0.0 ? copysign(1.0, value) : 0.0;
}

int wmr_hc_step(WmrHcState *state, const WmrHcGains *g, const WmrGeometry *geometry, double h,
                const double q[4], const double ref[8], double v[2], double diag[WMR_DIAGNOSTICS]) {
    double fs[7], z[6], zd[6], ub[2];
    double v1, v2, x1, x2, x3, x4, sig1, sig2, u21, u22, u1, u2, et1, et2;
    const double phi = wmr_clamp(q[3], geometry->phi_max);
    if (wmr_flat_state(ref, geometry->l, fs) != WMR_OK) {
        return WMR_ZERO_SPEED;
    }
    /* z = (zeta1, zeta2, a11, a12, a21, a22) at the measured and at the reference state */
    wmr_output_map(q[0], q[1], q[2], phi, geometry, z);
    wmr_output_map(fs[0], fs[1], fs[2], fs[3], geometry, zd);
    if (!state->started) {
        state->v1 = fs[4];
        state->v2 = fs[5];
    }
    v1 = state->v1;
    v2 = state->v2;
    x1 = z[0] - zd[0];
    x2 = z[2] * v1 + z[3] * v2 - (zd[2] * fs[4] + zd[3] * fs[5]);
    x3 = z[1] - zd[1];
    x4 = z[4] * v1 + z[5] * v2 - (zd[4] * fs[4] + zd[5] * fs[5]);
    if (!state->started) {
        state->xc1 = x2;
        state->xc2 = x4;
        state->started = 1;
    }

    sig1 = state->sig1;
    sig2 = state->sig2;
    u21 = -0.5 * (g->beta2 * x1 + g->beta3 * x2);
    u22 = -0.5 * (g->beta5 * x3 + g->beta6 * x4);
    u1 = u21 - sig1;
    u2 = u22 - sig2;

    /* the observer */
    et1 = x2 - state->xc1 - state->ehat1;
    et2 = x4 - state->xc2 - state->ehat2;
    state->ehat1 += h * (g->ko1 * et1 + sig1);
    state->ehat2 += h * (g->ko2 * et2 + sig2);
    state->sig1 = sig1 + h * g->lo1 * sign(et1);
    state->sig2 = sig2 + h * g->lo2 * sign(et2);
    state->xc1 += h * u1;
    state->xc2 += h * u2;

    wmr_solve_a(z + 2, u1, u2, ub);
    state->v1 = v1 + h * ub[0];
    state->v2 = v2 + h * ub[1];
    v[0] = state->v1;
    v[1] = state->v2;
    diag[0] = x1;
    diag[1] = x2;
    diag[2] = x3;
    diag[3] = x4;
    diag[4] = sig1;
    diag[5] = sig2;
    diag[6] = u1;
    diag[7] = u2;
    diag[8] = u21;
    diag[9] = u22;
    return WMR_OK;
}
