/*
 * model.c - the WMR model: car-like wheeled mobile robot kinematics with a
 * disturbance profile (WMR-SPEC section 1), classical RK4 with a fixed
 * internal step h_int and the steering clamp. The FMI glue is shared
 * (plant_fmu/c); this file holds the equations and the three model hooks.
 */
#include <math.h>
#include <stdio.h>

#include "model.h"

#define N_STATES 4   /* q = [x, y, theta, phi] */
#define N_CHANNELS 4 /* d = [d1, d2, d3, d4] */

/* pi/2 written out: M_PI is not part of C99. */

/* Parameters of the kinematics and of the disturbance profile. */
typedef struct {
    double wheelbase; /* l */
    double phi_max;   /* steering hard stop */
    double bias[N_CHANNELS];
    double amp[N_CHANNELS];
    double omega[N_CHANNELS];
    double phase[N_CHANNELS];
} Model;

/* Inputs, held constant over a communication step. */
typedef struct {
    double v1;
    double v2;
    double d_ext[N_CHANNELS];
} Input;

static void model_from_values(const double values[N_VARIABLES], Model *model) {
    int i;
    model->wheelbase = values[VR_l];
    model->phi_max = values[VR_phi_max];
    for (i = 0; i < N_CHANNELS; i++) {
        /* The four parameters of channel i are consecutive, channel after channel. */
        const int first = VR_d1_bias + 4 * i;
        model->bias[i] = values[first];
        model->amp[i] = values[first + 1];
        model->omega[i] = values[first + 2];
        model->phase[i] = values[first + 3];
    }
}

/* d_i(t) = bias_i + amp_i sin(omega_i t + phase_i) + d_ext_i. */
static void disturbance(const Model *model, const double d_ext[N_CHANNELS], double t,
                        double d[N_CHANNELS]) {
    int i;
    for (i = 0; i < N_CHANNELS; i++) {
        d[i] = model->bias[i] + model->amp[i] * sin(model->omega[i] * t + model->phase[i])
               + d_ext[i];
    }
}

/* qdot = f(q, v, d(t)). */
static void derivatives(const Model *model, const Input *input, double t,
                        const double q[N_STATES], double qdot[N_STATES]) {
    double d[N_CHANNELS];
    disturbance(model, input->d_ext, t, d);
    qdot[0] = cos(q[2]) * input->v1 + d[0];
    qdot[1] = sin(q[2]) * input->v1 + d[1];
    qdot[2] = tan(q[3]) / model->wheelbase * input->v1 + d[2];
    qdot[3] = input->v2 + d[3];
}

static double clamp(double value, double limit) {
    if (value > limit) {
        return limit;
    }
    if (value < -limit) {
        return -limit;
    }
    return value;
}

/* One classical RK4 step of size h from time t, then the steering clamp. */
static void rk4_step(const Model *model, const Input *input, double t, double h,
                     double q[N_STATES]) {
    double k1[N_STATES], k2[N_STATES], k3[N_STATES], k4[N_STATES];
    double stage[N_STATES];
    const double t_mid = t + 0.5 * h;
    const double t_end = t + h;
    int i;

    derivatives(model, input, t, q, k1);
    for (i = 0; i < N_STATES; i++) stage[i] = q[i] + 0.5 * h * k1[i];
    derivatives(model, input, t_mid, stage, k2);
    for (i = 0; i < N_STATES; i++) stage[i] = q[i] + 0.5 * h * k2[i];
    derivatives(model, input, t_mid, stage, k3);
    for (i = 0; i < N_STATES; i++) stage[i] = q[i] + h * k3[i];
    derivatives(model, input, t_end, stage, k4);
    for (i = 0; i < N_STATES; i++) {
        q[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
    /* The steering hard stop (paper Assumption 4) keeps tan(phi) finite. */
    q[3] = clamp(q[3], model->phi_max);
}

void model_calculate_values(const void *resources, double values[N_VARIABLES], double time, int before_step) {
    (void)resources;
    Model model;
    double d[N_CHANNELS];
    int i;
    if (before_step) {
        values[VR_x] = values[VR_x0];
        values[VR_y] = values[VR_y0];
        values[VR_theta] = values[VR_theta0];
        values[VR_phi] = values[VR_phi0];
    }
    /* The outputs d1..d4 are the disturbance in force now, including d_ext. */
    model_from_values(values, &model);
    disturbance(&model, &values[VR_d1_ext], time, d);
    for (i = 0; i < N_CHANNELS; i++) {
        values[VR_d1 + i] = d[i];
    }
}

int model_check_parameters(const void *resources, const double values[N_VARIABLES], char *message,
                           size_t message_size) {
    (void)resources;
    return wmr_check_car_parameters(values[VR_l], values[VR_phi_max], values[VR_h_int], values[VR_phi0], message,
                                    message_size);
}

int model_do_step(const void *resources, double values[N_VARIABLES], double t, double step, char *message,
                  size_t message_size) {
    (void)resources;
    Model model;
    Input input;
    double q[N_STATES];
    const double h_int = values[VR_h_int];
    const long n_steps = wmr_internal_steps(step, h_int, message, message_size);
    long j;
    int i;

    if (n_steps == 0) {
        return 1;
    }
    model_from_values(values, &model);
    input.v1 = values[VR_v1];
    input.v2 = values[VR_v2];
    for (i = 0; i < N_CHANNELS; i++) {
        input.d_ext[i] = values[VR_d1_ext + i];
    }
    for (i = 0; i < N_STATES; i++) {
        q[i] = values[VR_x + i];
    }
    /* Internal step j starts at t + j*h_int: no running sum of h_int. */
    for (j = 0; j < n_steps; j++) {
        rk4_step(&model, &input, t + (double)j * h_int, h_int, q);
    }
    for (i = 0; i < N_STATES; i++) {
        if (!isfinite(q[i])) {
            snprintf(message, message_size,
                     "state %s = %g became non-finite during the step from t = %.17g",
                     i == 0 ? "x" : i == 1 ? "y" : i == 2 ? "theta" : "phi", q[i], t);
            return 1;
        }
    }
    for (i = 0; i < N_STATES; i++) {
        values[VR_x + i] = q[i];
    }
    return 0;
}
