/*
 * model.h - car-like wheeled mobile robot kinematics (WMR-SPEC section 1).
 *
 * Pure functions only: no FMI types, no global state, so the same code is
 * compiled into the FMI 2 and FMI 3 builds and gives bit-identical results.
 */
#ifndef WMR_MODEL_H
#define WMR_MODEL_H

#include <stddef.h>

#define WMR_N_STATES 4   /* q = [x, y, theta, phi] */
#define WMR_N_CHANNELS 4 /* d = [d1, d2, d3, d4] */

/** Parameters of the kinematics and of the disturbance profile. */
typedef struct {
    double wheelbase;                 /* l */
    double phi_max;                   /* steering hard stop */
    double bias[WMR_N_CHANNELS];
    double amp[WMR_N_CHANNELS];
    double omega[WMR_N_CHANNELS];
    double phase[WMR_N_CHANNELS];
} WmrModel;

/** Inputs, held constant over a communication step. */
typedef struct {
    double v1;
    double v2;
    double d_ext[WMR_N_CHANNELS];
} WmrInput;

/** d_i(t) = bias_i + amp_i sin(omega_i t + phase_i) + d_ext_i. */
void wmr_disturbance(const WmrModel *model, const double d_ext[WMR_N_CHANNELS],
                     double t, double d[WMR_N_CHANNELS]);

/** qdot = f(q, v, d(t)). */
void wmr_derivatives(const WmrModel *model, const WmrInput *input, double t,
                     const double q[WMR_N_STATES], double qdot[WMR_N_STATES]);

/** value limited to [-limit, limit]. */
double wmr_clamp(double value, double limit);

/** One classical RK4 step of size h from time t, then the steering clamp. */
void wmr_rk4_step(const WmrModel *model, const WmrInput *input, double t, double h,
                  double q[WMR_N_STATES]);

/**
 * n_steps RK4 steps of size h starting at t_start; internal step j starts at
 * t_start + j*h (no running sum of h, so results do not depend on history).
 */
void wmr_advance(const WmrModel *model, const WmrInput *input, double t_start,
                 double h, long n_steps, double q[WMR_N_STATES]);

/** Buffer size that wmr_format_real needs. */
#define WMR_REAL_TEXT_SIZE 32

/**
 * Shortest of %.15g/%.16g/%.17g that reads back as value (1.6, not
 * 1.6000000000000001), for messages. Returns buffer.
 */
const char *wmr_format_real(double value, char buffer[WMR_REAL_TEXT_SIZE]);

/**
 * Check l, phi_max and h_int. Returns 0 when valid; otherwise writes a message
 * naming the parameter, its value and the allowed range into message.
 */
int wmr_check_parameters(const WmrModel *model, double h_int, char *message,
                         size_t message_size);

#endif /* WMR_MODEL_H */
