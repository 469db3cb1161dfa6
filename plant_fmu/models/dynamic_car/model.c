/*
 * model.c - the dynamic_car model: a car-like robot whose drive speed u and
 * steering rate w follow the commands through first-order lags, and whose
 * rear axle slips sideways with velocity s (a linear tyre relaxed to its
 * steady state). State q = [x, y, theta, phi, u, w, s]:
 *
 *   xdot     = u cos(theta) - s sin(theta) + d1_ext
 *   ydot     = u sin(theta) + s cos(theta) + d2_ext
 *   thetadot = r + d3_ext,            r = u tan(phi) / l
 *   phidot   = w + d4_ext             (phi clamped to [-phi_max, phi_max])
 *   udot     = (v1 - u) / tau_v
 *   wdot     = (v2 - w) / tau_w
 *   sdot     = (-k_slip u^2 r - s) / tau_slip
 *
 * Classical RK4 with a fixed internal step h_int, inputs held over the step.
 * With tau_v, tau_w, k_slip -> 0 it is the wmr model's kinematics.
 */
#include <math.h>
#include <stdio.h>

#include "model.h"

#define N_STATES 7 /* x, y, theta, phi, u, w, s */

/* pi/2 written out: M_PI is not part of C99. */

typedef struct {
    double wheelbase, phi_max, tau_v, tau_w, k_slip, tau_slip;
    double v1, v2;
    double d_ext[4];
} Car;

static const char *const STATE_NAMES[N_STATES] = {"x", "y", "theta", "phi", "speed",
                                                  "steering_rate", "slip"};
/* Value reference of each state, in the order of q. */
static const int STATE_REFERENCES[N_STATES] = {VR_x, VR_y, VR_theta, VR_phi, VR_speed,
                                               VR_steering_rate, VR_slip};

static void derivatives(const Car *car, const double q[N_STATES], double qdot[N_STATES]) {
    const double theta = q[2], u = q[4], s = q[6];
    const double r = u * tan(q[3]) / car->wheelbase;
    qdot[0] = u * cos(theta) - s * sin(theta) + car->d_ext[0];
    qdot[1] = u * sin(theta) + s * cos(theta) + car->d_ext[1];
    qdot[2] = r + car->d_ext[2];
    qdot[3] = q[5] + car->d_ext[3];
    qdot[4] = (car->v1 - u) / car->tau_v;
    qdot[5] = (car->v2 - q[5]) / car->tau_w;
    qdot[6] = (-car->k_slip * u * u * r - s) / car->tau_slip;
}

static void rk4_step(const Car *car, double h, double q[N_STATES]) {
    double k1[N_STATES], k2[N_STATES], k3[N_STATES], k4[N_STATES], stage[N_STATES];
    int i;
    derivatives(car, q, k1);
    for (i = 0; i < N_STATES; i++) stage[i] = q[i] + 0.5 * h * k1[i];
    derivatives(car, stage, k2);
    for (i = 0; i < N_STATES; i++) stage[i] = q[i] + 0.5 * h * k2[i];
    derivatives(car, stage, k3);
    for (i = 0; i < N_STATES; i++) stage[i] = q[i] + h * k3[i];
    derivatives(car, stage, k4);
    for (i = 0; i < N_STATES; i++) {
        q[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
    /* The steering hard stop keeps tan(phi) finite. */
    if (q[3] > car->phi_max) q[3] = car->phi_max;
    if (q[3] < -car->phi_max) q[3] = -car->phi_max;
}

void model_calculate_values(const void *resources, double values[N_VARIABLES], double time, int before_step) {
    (void)resources;
    (void)time;
    if (before_step) {
        /* At rest in the initial pose: the actuators and the slip start from zero. */
        values[VR_x] = values[VR_x0];
        values[VR_y] = values[VR_y0];
        values[VR_theta] = values[VR_theta0];
        values[VR_phi] = values[VR_phi0];
        values[VR_speed] = 0.0;
        values[VR_steering_rate] = 0.0;
        values[VR_slip] = 0.0;
    }
}

static int at_least_h_int(const double values[N_VARIABLES], int vr, const char *name,
                          char *message, size_t message_size) {
    char text[WMR_REAL_TEXT_SIZE], h_text[WMR_REAL_TEXT_SIZE];
    /* RK4 is stable for a lag only while h_int / tau stays below 2.78; ask for tau >= h_int. */
    if (!(values[vr] >= values[VR_h_int])) {
        snprintf(message, message_size, "%s = %s is invalid: must be >= h_int = %s", name,
                 wmr_format_real(values[vr], text), wmr_format_real(values[VR_h_int], h_text));
        return 1;
    }
    return 0;
}

int model_check_parameters(const void *resources, const double values[N_VARIABLES], char *message,
                           size_t message_size) {
    (void)resources;
    char text[WMR_REAL_TEXT_SIZE];
    if (wmr_check_car_parameters(values[VR_l], values[VR_phi_max], values[VR_h_int], values[VR_phi0], message,
                                 message_size)) {
        return 1;
    }
    if (!(values[VR_k_slip] >= 0.0)) {
        snprintf(message, message_size, "k_slip = %s is invalid: must be >= 0",
                 wmr_format_real(values[VR_k_slip], text));
        return 1;
    }
    return at_least_h_int(values, VR_tau_v, "tau_v", message, message_size)
           || at_least_h_int(values, VR_tau_w, "tau_w", message, message_size)
           || at_least_h_int(values, VR_tau_slip, "tau_slip", message, message_size);
}

int model_do_step(const void *resources, double values[N_VARIABLES], double t, double step, char *message,
                  size_t message_size) {
    (void)resources;
    Car car;
    double q[N_STATES];
    const double h_int = values[VR_h_int];
    const long n_steps = wmr_internal_steps(step, h_int, message, message_size);
    long j;
    int i;

    if (n_steps == 0) {
        return 1;
    }
    car.wheelbase = values[VR_l];
    car.phi_max = values[VR_phi_max];
    car.tau_v = values[VR_tau_v];
    car.tau_w = values[VR_tau_w];
    car.k_slip = values[VR_k_slip];
    car.tau_slip = values[VR_tau_slip];
    car.v1 = values[VR_v1];
    car.v2 = values[VR_v2];
    for (i = 0; i < 4; i++) {
        car.d_ext[i] = values[VR_d1_ext + i];
    }
    for (i = 0; i < N_STATES; i++) {
        q[i] = values[STATE_REFERENCES[i]];
    }
    /* Autonomous between communication points: no time argument, nothing accumulated. */
    for (j = 0; j < n_steps; j++) {
        rk4_step(&car, h_int, q);
    }
    for (i = 0; i < N_STATES; i++) {
        if (!isfinite(q[i])) {
            snprintf(message, message_size,
                     "state %s = %g became non-finite during the step from t = %.17g",
                     STATE_NAMES[i], q[i], t);
            return 1;
        }
    }
    for (i = 0; i < N_STATES; i++) {
        values[STATE_REFERENCES[i]] = q[i];
    }
    return 0;
}
