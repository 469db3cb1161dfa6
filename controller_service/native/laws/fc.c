/*
 * fc.c - FC, dynamic feedback linearization of the car-like robot (De Luca, Oriolo, Samson;
 * WMR-SPEC.md section 5).
 *
 * Output (x, y) of the rear axle with the dynamic extension v1 = xi1, xi1' = xi2, xi2' = a.
 * The map (a, v2) -> (x''', y''') is invertible while xi1 != 0 (|xi1| >= xi1_min keeps it so),
 * so each output error obeys e''' + k_a e'' + k_v e' + k_p e = 0.
 */
#include <math.h>

#include "../wmr_control.h"

void wmr_fc_reset(WmrFcState *state, const WmrFcGains *gains) {
    (void)gains;
    state->started = 0;
    state->xi1 = state->xi2 = 0.0;
}

int wmr_fc_step(WmrFcState *state, const WmrFcGains *g, const WmrGeometry *geometry, double h,
                const double q[4], const double ref[8], double v[2], double diag[WMR_DIAGNOSTICS]) {
    const double l = geometry->l;
    const double x = q[0], y = q[1], theta = q[2];
    const double phi = wmr_clamp(q[3], geometry->phi_max);
    double xi1, xi2, ct, st, tphi, turn, dx, dy, ddx, ddy, u1, u2, accel, cphi;
    int i;
    if (!state->started) {
        double fs[7];
        if (wmr_flat_state(ref, l, fs) != WMR_OK) {
            return WMR_ZERO_SPEED;
        }
        state->xi1 = fs[4];
        state->xi2 = fs[6];
        state->started = 1;
    }
    xi1 = state->xi1;
    xi2 = state->xi2;
    if (fabs(xi1) < g->xi1_min) {
        xi1 = copysign(g->xi1_min, xi1);
    }
    ct = cos(theta);
    st = sin(theta);
    tphi = tan(phi);
    turn = xi1 * xi1 * tphi / l; /* xi1 theta', the lateral acceleration */
    dx = xi1 * ct;
    dy = xi1 * st;
    ddx = xi2 * ct - turn * st;
    ddy = xi2 * st + turn * ct;
    u1 = ref[3] + g->ka1 * (ref[2] - ddx) + g->kv1 * (ref[1] - dx) + g->kp1 * (ref[0] - x);
    u2 = ref[7] + g->ka2 * (ref[6] - ddy) + g->kv2 * (ref[5] - dy) + g->kp2 * (ref[4] - y);
    accel = u1 * ct + u2 * st + xi1 * xi1 * xi1 * tphi * tphi / (l * l);
    cphi = cos(phi);
    v[1] = -3.0 * xi2 * sin(phi) * cphi / xi1 + l * cphi * cphi * (u2 * ct - u1 * st) / (xi1 * xi1);
    v[0] = xi1;
    state->xi1 = xi1 + h * xi2;
    state->xi2 = xi2 + h * accel;
    for (i = 0; i < WMR_DIAGNOSTICS; i++) {
        diag[i] = NAN;
    }
    diag[6] = u1;
    diag[7] = u2;
    return WMR_OK;
}
