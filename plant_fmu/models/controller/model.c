/*
 * model.c - the controller FMU: one of the bench's built-in laws (HC, FC, FTC) with its
 * reference, as a discrete FMI co-simulation component of period h.
 *
 * Its config.h is written by the exporter (orchestration/export/controller.py) for one
 * scenario: the law (CONTROLLER_LAW), the reference kind (REFERENCE_KIND) and the variable
 * table, in sections the hooks below address by their first value reference: the inputs
 * x, y, theta, phi (the measured pose); the outputs v1, v2 and the ten diagnostics; the
 * parameters l, delta, phi_max and h, the law's gains (VR_GAINS_FIRST) and the reference's
 * parameters (VR_REFERENCE_FIRST); and, as local variables, the law's state (VR_STATE_FIRST),
 * so that an FMU-state snapshot carries it. The math is controller_service/native, compiled
 * in: the very code the bench runs.
 *
 * A step [t_k, t_k+1) reads the inputs at t_k = k h (k from the communication point, never a
 * running sum), samples the reference at t_k, steps the law and sets the outputs to the
 * command v_k for [t_k, t_k+1) and its diagnostics. Before the first step the outputs are 0.
 * A waypoint reference is read from resources/reference.txt.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "model.h"
#include "wmr_control.h"

#define HALF_PI 1.5707963267948966

#if CONTROLLER_LAW == WMR_LAW_HC
typedef WmrHcGains Gains;
typedef WmrHcState State;
#define law_reset wmr_hc_reset
#define law_step wmr_hc_step
#elif CONTROLLER_LAW == WMR_LAW_FC
typedef WmrFcGains Gains;
typedef WmrFcState State;
#define law_reset wmr_fc_reset
#define law_step wmr_fc_step
#else
typedef WmrFtcGains Gains;
typedef WmrFtcState State;
#define law_reset wmr_ftc_reset
#define law_step wmr_ftc_step
#endif

/* The gains struct is N_GAINS doubles, read straight from the variable store. */
typedef char gains_are_doubles[(sizeof(Gains) == N_GAINS * sizeof(double)) ? 1 : -1];

static void gains_of(const double values[N_VARIABLES], Gains *gains) {
    memcpy(gains, values + VR_GAINS_FIRST, sizeof(Gains));
}

static void geometry_of(const double values[N_VARIABLES], WmrGeometry *geometry) {
    geometry->l = values[VR_l];
    geometry->delta = values[VR_delta];
    geometry->phi_max = values[VR_phi_max];
}

/* The law's state as local variables: started (0 or 1) first for the laws that have it. */
static void state_of(const double values[N_VARIABLES], State *state) {
    const double *v = values + VR_STATE_FIRST;
#if CONTROLLER_LAW == WMR_LAW_HC
    state->started = v[0] != 0.0;
    state->v1 = v[1];
    state->v2 = v[2];
    state->xc1 = v[3];
    state->xc2 = v[4];
    state->ehat1 = v[5];
    state->ehat2 = v[6];
    state->sig1 = v[7];
    state->sig2 = v[8];
#elif CONTROLLER_LAW == WMR_LAW_FC
    state->started = v[0] != 0.0;
    state->xi1 = v[1];
    state->xi2 = v[2];
#else
    state->alpha1 = v[0];
    state->alpha2 = v[1];
    state->alpha3 = v[2];
#endif
}

static void store_state(const State *state, double values[N_VARIABLES]) {
    double *v = values + VR_STATE_FIRST;
#if CONTROLLER_LAW == WMR_LAW_HC
    v[0] = state->started ? 1.0 : 0.0;
    v[1] = state->v1;
    v[2] = state->v2;
    v[3] = state->xc1;
    v[4] = state->xc2;
    v[5] = state->ehat1;
    v[6] = state->ehat2;
    v[7] = state->sig1;
    v[8] = state->sig2;
#elif CONTROLLER_LAW == WMR_LAW_FC
    v[0] = state->started ? 1.0 : 0.0;
    v[1] = state->xi1;
    v[2] = state->xi2;
#else
    v[0] = state->alpha1;
    v[1] = state->alpha2;
    v[2] = state->alpha3;
#endif
}

/* ---- the reference ---------------------------------------------------------------------- */

#if REFERENCE_KIND == WMR_WAYPOINTS
typedef struct {
    WmrReference reference;
    double *starts;
    double *coefficients;
} Waypoints;

void *model_load_resources(const char *resource_dir, char *message, size_t message_size) {
    char path[4200];
    FILE *file;
    Waypoints *w;
    unsigned long n = 0, i;
    int c;
    snprintf(path, sizeof(path), "%sreference.txt", resource_dir);
    file = fopen(path, "r");
    if (file == NULL) {
        snprintf(message, message_size, "cannot read the waypoint reference %s", path);
        return NULL;
    }
    w = (Waypoints *)calloc(1, sizeof(Waypoints));
    if (w == NULL || fscanf(file, "pieces %lu %lf %lf %lf", &n, &w->reference.t_start, &w->reference.t_end,
                            &w->reference.tolerance) != 4 || n == 0 || n > 10000000UL) {
        snprintf(message, message_size, "%s: expected a first line 'pieces N t_start t_end tolerance'", path);
        fclose(file);
        free(w);
        return NULL;
    }
    w->starts = (double *)malloc(n * sizeof(double));
    w->coefficients = (double *)malloc(12 * n * sizeof(double));
    for (i = 0; w->starts != NULL && w->coefficients != NULL && i < n; i++) {
        if (fscanf(file, "%lf", &w->starts[i]) != 1) {
            break;
        }
        for (c = 0; c < 12; c++) {
            if (fscanf(file, "%lf", &w->coefficients[12 * i + c]) != 1) {
                break;
            }
        }
        if (c < 12) {
            break;
        }
    }
    fclose(file);
    if (i < n) {
        snprintf(message, message_size, "%s: piece %lu of %lu is missing or not 13 numbers (start, 6 + 6 coefficients)",
                 path, i + 1, n);
        free(w->starts);
        free(w->coefficients);
        free(w);
        return NULL;
    }
    w->reference.kind = WMR_WAYPOINTS;
    w->reference.n_pieces = n;
    w->reference.starts = w->starts;
    w->reference.coefficients = w->coefficients;
    return w;
}

void model_free_resources(void *resources) {
    Waypoints *w = (Waypoints *)resources;
    free(w->starts);
    free(w->coefficients);
    free(w);
}

static void reference_of(const void *resources, const double values[N_VARIABLES], WmrReference *reference) {
    (void)values;
    *reference = ((const Waypoints *)resources)->reference;
}
#else
static void reference_of(const void *resources, const double values[N_VARIABLES], WmrReference *reference) {
    int i;
    (void)resources;
    memset(reference, 0, sizeof(*reference));
    reference->kind = REFERENCE_KIND;
    for (i = 0; i < N_REFERENCE_PARAMETERS; i++) {
        reference->p[i] = values[VR_REFERENCE_FIRST + i];
    }
}
#endif

/* ---- the hooks -------------------------------------------------------------------------- */

void model_calculate_values(const void *resources, double values[N_VARIABLES], double time, int before_step) {
    (void)resources;
    (void)time;
    if (before_step) {
        /* the law's state before its first step, for the gains as they are now */
        Gains gains;
        State state;
        gains_of(values, &gains);
        law_reset(&state, &gains);
        store_state(&state, values);
    }
}

static int refuse(char *message, size_t message_size, const char *name, double value, const char *expected) {
    char text[WMR_REAL_TEXT_SIZE];
    snprintf(message, message_size, "%s = %s is invalid: expected %s", name, wmr_format_real(value, text), expected);
    return 1;
}

int model_check_parameters(const void *resources, const double values[N_VARIABLES], char *message,
                           size_t message_size) {
    static const char *const gain_names[N_GAINS] = GAIN_NAMES;
    int i;
    (void)resources; /* every value is finite: fmi*SetReal refuses any other */
    if (!(values[VR_l] > 0.0)) {
        return refuse(message, message_size, "l", values[VR_l], "the wheelbase > 0");
    }
    if (values[VR_delta] == 0.0) {
        return refuse(message, message_size, "delta", values[VR_delta], "a non-zero look-ahead distance");
    }
    if (!(values[VR_phi_max] > 0.0 && values[VR_phi_max] < HALF_PI)) {
        return refuse(message, message_size, "phi_max", values[VR_phi_max], "in (0, pi/2)");
    }
    if (!(values[VR_h] > 0.0)) {
        return refuse(message, message_size, "h", values[VR_h], "the control period > 0 s");
    }
    for (i = 0; i < N_GAINS; i++) {
        if (!(values[VR_GAINS_FIRST + i] > 0.0)) {
            return refuse(message, message_size, gain_names[i], values[VR_GAINS_FIRST + i], "> 0");
        }
    }
#if CONTROLLER_LAW == WMR_LAW_FC
    if (!(values[VR_ka1] * values[VR_kv1] > values[VR_kp1])) {
        return refuse(message, message_size, "kp1", values[VR_kp1], "< ka1 * kv1 (s^3 + ka1 s^2 + kv1 s + kp1 Hurwitz)");
    }
    if (!(values[VR_ka2] * values[VR_kv2] > values[VR_kp2])) {
        return refuse(message, message_size, "kp2", values[VR_kp2], "< ka2 * kv2 (s^3 + ka2 s^2 + kv2 s + kp2 Hurwitz)");
    }
#elif CONTROLLER_LAW == WMR_LAW_FTC
    if (!(values[VR_alpha] < 1.0)) {
        return refuse(message, message_size, "alpha", values[VR_alpha], "in (0, 1)");
    }
    if (!(values[VR_theta_max] < HALF_PI)) {
        return refuse(message, message_size, "theta_max", values[VR_theta_max], "in (0, pi/2)");
    }
    if (!(values[VR_k3] * values[VR_k2] > values[VR_k1])) {
        return refuse(message, message_size, "k1", values[VR_k1], "< k3 * k2 (s^3 + k3 s^2 + k2 s + k1 Hurwitz)");
    }
#endif
#if REFERENCE_KIND == WMR_CIRCLE
    if (!(values[VR_reference_radius] > 0.0)) {
        return refuse(message, message_size, "reference_radius", values[VR_reference_radius], "> 0 m");
    }
#endif
    return 0;
}

int model_do_step(const void *resources, double values[N_VARIABLES], double t, double step, char *message,
                  size_t message_size) {
    const double h = values[VR_h];
    double q[4], ref[8], v[2], diag[WMR_DIAGNOSTICS];
    double k;
    Gains gains;
    State state;
    WmrGeometry geometry;
    WmrReference reference;
    int i;
    if (fabs(step - h) > WMR_RELATIVE_TOLERANCE * h) {
        char step_text[WMR_REAL_TEXT_SIZE], h_text[WMR_REAL_TEXT_SIZE];
        snprintf(message, message_size,
                 "communicationStepSize = %s is not the controller's period h = %s: a discrete controller "
                 "steps once per period", wmr_format_real(step, step_text), wmr_format_real(h, h_text));
        return 1;
    }
    k = floor(t / h + 0.5); /* the step index: t_k = k h, exactly as the bench computes it */
    reference_of(resources, values, &reference);
    if (wmr_reference_sample(&reference, k * h, ref) != WMR_OK) {
        char text[WMR_REAL_TEXT_SIZE];
        snprintf(message, message_size, "t = %s s is outside the waypoint reference's time range",
                 wmr_format_real(k * h, text));
        return 1;
    }
    q[0] = values[VR_x];
    q[1] = values[VR_y];
    q[2] = values[VR_theta];
    q[3] = values[VR_phi];
    gains_of(values, &gains);
    geometry_of(values, &geometry);
    state_of(values, &state);
    if (law_step(&state, &gains, &geometry, h, q, ref, v, diag) != WMR_OK) {
        char text[WMR_REAL_TEXT_SIZE];
        snprintf(message, message_size, "the reference's speed is zero at t = %s s: heading undefined",
                 wmr_format_real(k * h, text));
        return 1;
    }
    store_state(&state, values);
    values[VR_v1] = v[0];
    values[VR_v2] = v[1];
    for (i = 0; i < WMR_DIAGNOSTICS; i++) {
        values[VR_DIAGNOSTICS_FIRST + i] = diag[i];
    }
    return 0;
}
