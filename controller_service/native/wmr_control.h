/*
 * wmr_control.h - the control side's math in C: the robot's formulas, the reference
 * trajectories and the three built-in control laws (HC, FC, FTC).
 *
 * This is the one implementation. The Python classes (controller_service.robot,
 * controller_service.references, controller_service.laws) call it through ctypes
 * (controller_service.native), and the controller FMU compiles the same files, so every
 * run, in process, over Zenoh, as a ROS 2 node or inside another co-simulation master,
 * steps the same code. Each formula is written as the spec gives it (WMR-SPEC.md
 * sections 1-6); the order of operations is the one the project has always evaluated, so
 * results carry over to the bit. Compiled with -ffp-contract=off: no fused multiply-add.
 *
 * Arrays of a reference sample are the flat outputs and their derivatives,
 * (x, dx, ddx, dddx, y, dy, ddy, dddy); a state is (x, y, theta, phi).
 */
#ifndef WMR_CONTROL_H
#define WMR_CONTROL_H

#include <stddef.h>

/* Robot geometry: wheelbase l > 0, look-ahead delta != 0, steering stop phi_max. */
typedef struct {
    double l;
    double delta;
    double phi_max;
} WmrGeometry;

/* Result codes of the functions that can fail. */
#define WMR_OK 0
#define WMR_ZERO_SPEED 1 /* a reference sample with zero speed: heading undefined */
#define WMR_OUTSIDE 2    /* a time outside a waypoint reference's range */

/* ---- robot.c: spec sections 1-3 ------------------------------------------------------- */

double wmr_wrap_angle(double angle);
double wmr_clamp(double value, double limit);
/* zeta1, zeta2 and A = [[a11, a12], [a21, a22]]: out[6]. */
void wmr_output_map(double x, double y, double theta, double phi, const WmrGeometry *geometry,
                    double out[6]);
/* Solve A u = b by Cramer's rule: a[4] row-major, u[2]. */
void wmr_solve_a(const double a[4], double b1, double b2, double u[2]);
/* Gamma1(d) of zeta-dot: d[4], out[2]. */
void wmr_gamma1(double theta, double phi, const double d[4], const WmrGeometry *geometry, double out[2]);
/* Flatness map: (x_d, y_d, theta_d, phi_d, v_d1, v_d2, dv_d1) = out[7]; WMR_ZERO_SPEED. */
int wmr_flat_state(const double ref[8], double l, double out[7]);

/* The same over n steps, columns as arrays (struct of arrays): in[c][i] is column c of step i. */
void wmr_wrap_angle_n(size_t n, const double *angle, double *out);
void wmr_output_map_n(size_t n, const double *x, const double *y, const double *theta, const double *phi,
                      const WmrGeometry *geometry, double *const out[6]);
void wmr_gamma1_n(size_t n, const double *theta, const double *phi, const double *const d[4],
                  const WmrGeometry *geometry, double *const out[2]);
/* Zero speed is not refused here: the block gives what IEEE arithmetic gives (inf, NaN). */
void wmr_flat_state_n(size_t n, const double *const ref[8], double l, double *const out[7]);

/* ---- references.c: reference trajectories ---------------------------------------------- */

#define WMR_SINUSOID 0     /* p = amplitude, omega, speed, x0, y0 */
#define WMR_CIRCLE 1       /* p = radius, omega, cx, cy, phase */
#define WMR_FIGURE_EIGHT 2 /* p = a, omega, cx, cy */
#define WMR_WAYPOINTS 3    /* pieces of a quintic spline, below */

typedef struct {
    int kind;
    double p[5];
    /* WMR_WAYPOINTS: n_pieces intervals starting at starts[i], each with the ascending
       coefficients of x(t) and y(t) in s = t - starts[i]: coefficients[12 i .. 12 i + 11]
       = b0..b5 of x, then of y. Defined on [t_start - tolerance, t_end + tolerance]. */
    size_t n_pieces;
    const double *starts;
    const double *coefficients;
    double t_start;
    double t_end;
    double tolerance;
} WmrReference;

int wmr_reference_sample(const WmrReference *reference, double t, double out[8]);
/* Steps k0 .. k0 + n - 1 at t_k = k h, rows of 8: out[8 i + j]. Returns n, or the index of
   the first step outside a waypoint reference's range. */
size_t wmr_reference_sample_steps(const WmrReference *reference, long k0, size_t n, double h, double *out);

/* ---- laws/: the control laws --------------------------------------------------------------
 * Each law has its gains, its state (what reset clears), a reset and a step. A step reads the
 * measured state q[4] and the reference sample ref[8] at t_k and writes the command v[2] for
 * [t_k, t_k+1) and the diagnostics diag[10] (x1..x4, sigma_hat1, sigma_hat2, u1, u2, u21,
 * u22; NaN where the law has no such quantity). It returns WMR_OK or WMR_ZERO_SPEED.
 */

#define WMR_DIAGNOSTICS 10

/* The laws, by number (the controller FMU's CONTROLLER_LAW). */
#define WMR_LAW_HC 0
#define WMR_LAW_FC 1
#define WMR_LAW_FTC 2

typedef struct {
    double ko1, ko2, lo1, lo2, beta2, beta3, beta5, beta6;
} WmrHcGains;
typedef struct {
    int started;
    double v1, v2, xc1, xc2, ehat1, ehat2, sig1, sig2;
} WmrHcState;
void wmr_hc_reset(WmrHcState *state, const WmrHcGains *gains);
int wmr_hc_step(WmrHcState *state, const WmrHcGains *gains, const WmrGeometry *geometry, double h,
                const double q[4], const double ref[8], double v[2], double diag[WMR_DIAGNOSTICS]);

typedef struct {
    double ka1, kv1, kp1, ka2, kv2, kp2, xi1_min;
} WmrFcGains;
typedef struct {
    int started;
    double xi1, xi2;
} WmrFcState;
void wmr_fc_reset(WmrFcState *state, const WmrFcGains *gains);
int wmr_fc_step(WmrFcState *state, const WmrFcGains *gains, const WmrGeometry *geometry, double h,
                const double q[4], const double ref[8], double v[2], double diag[WMR_DIAGNOSTICS]);

typedef struct {
    double k1, k2, k3, k4, alpha, theta_max, w1_min;
} WmrFtcGains;
typedef struct {
    double alpha1, alpha2, alpha3;
} WmrFtcState;
void wmr_ftc_reset(WmrFtcState *state, const WmrFtcGains *gains);
int wmr_ftc_step(WmrFtcState *state, const WmrFtcGains *gains, const WmrGeometry *geometry, double h,
                 const double q[4], const double ref[8], double v[2], double diag[WMR_DIAGNOSTICS]);

#endif /* WMR_CONTROL_H */
