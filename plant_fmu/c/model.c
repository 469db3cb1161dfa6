/* model.c - WMR kinematics, disturbance profile, RK4 and steering clamp. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>

#include "model.h"

/* pi/2 written out: M_PI is not part of C99. */
#define WMR_HALF_PI 1.5707963267948966

void wmr_disturbance(const WmrModel *model, const double d_ext[WMR_N_CHANNELS],
                     double t, double d[WMR_N_CHANNELS]) {
    int i;
    for (i = 0; i < WMR_N_CHANNELS; i++) {
        d[i] = model->bias[i] + model->amp[i] * sin(model->omega[i] * t + model->phase[i])
               + d_ext[i];
    }
}

void wmr_derivatives(const WmrModel *model, const WmrInput *input, double t,
                     const double q[WMR_N_STATES], double qdot[WMR_N_STATES]) {
    double d[WMR_N_CHANNELS];
    wmr_disturbance(model, input->d_ext, t, d);
    qdot[0] = cos(q[2]) * input->v1 + d[0];
    qdot[1] = sin(q[2]) * input->v1 + d[1];
    qdot[2] = tan(q[3]) / model->wheelbase * input->v1 + d[2];
    qdot[3] = input->v2 + d[3];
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

void wmr_rk4_step(const WmrModel *model, const WmrInput *input, double t, double h,
                  double q[WMR_N_STATES]) {
    double k1[WMR_N_STATES], k2[WMR_N_STATES], k3[WMR_N_STATES], k4[WMR_N_STATES];
    double stage[WMR_N_STATES];
    const double t_mid = t + 0.5 * h;
    const double t_end = t + h;
    int i;

    wmr_derivatives(model, input, t, q, k1);
    for (i = 0; i < WMR_N_STATES; i++) stage[i] = q[i] + 0.5 * h * k1[i];
    wmr_derivatives(model, input, t_mid, stage, k2);
    for (i = 0; i < WMR_N_STATES; i++) stage[i] = q[i] + 0.5 * h * k2[i];
    wmr_derivatives(model, input, t_mid, stage, k3);
    for (i = 0; i < WMR_N_STATES; i++) stage[i] = q[i] + h * k3[i];
    wmr_derivatives(model, input, t_end, stage, k4);
    for (i = 0; i < WMR_N_STATES; i++) {
        q[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
    /* The steering hard stop (paper Assumption 4) keeps tan(phi) finite. */
    q[3] = wmr_clamp(q[3], model->phi_max);
}

void wmr_advance(const WmrModel *model, const WmrInput *input, double t_start,
                 double h, long n_steps, double q[WMR_N_STATES]) {
    long j;
    for (j = 0; j < n_steps; j++) {
        wmr_rk4_step(model, input, t_start + (double)j * h, h, q);
    }
}

const char *wmr_format_real(double value, char buffer[WMR_REAL_TEXT_SIZE]) {
    int precision;
    for (precision = 15; precision < 17; precision++) {
        snprintf(buffer, WMR_REAL_TEXT_SIZE, "%.*g", precision, value);
        if (strtod(buffer, NULL) == value) {
            return buffer;
        }
    }
    /* 17 significant digits always round-trip; NaN never compares equal and lands here too. */
    snprintf(buffer, WMR_REAL_TEXT_SIZE, "%.17g", value);
    return buffer;
}

int wmr_check_parameters(const WmrModel *model, double h_int, char *message,
                         size_t message_size) {
    char text[WMR_REAL_TEXT_SIZE];
    char limit[WMR_REAL_TEXT_SIZE];
    /* Written as negated comparisons so that NaN is rejected too. */
    if (!(model->wheelbase > 0.0)) {
        snprintf(message, message_size, "l = %s is invalid: the wheelbase must be > 0",
                 wmr_format_real(model->wheelbase, text));
        return 1;
    }
    if (!(model->phi_max > 0.0 && model->phi_max < WMR_HALF_PI)) {
        snprintf(message, message_size,
                 "phi_max = %s is invalid: must lie in the open interval (0, pi/2) = (0, %s)",
                 wmr_format_real(model->phi_max, text), wmr_format_real(WMR_HALF_PI, limit));
        return 1;
    }
    if (!(h_int > 0.0)) {
        snprintf(message, message_size, "h_int = %s is invalid: must be > 0",
                 wmr_format_real(h_int, text));
        return 1;
    }
    return 0;
}
