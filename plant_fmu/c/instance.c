/* instance.c - state machine, checks and snapshots shared by fmi2.c and fmi3.c. */
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "instance.h"
#include "model.h"

#define WMR_NAME_ENTRY(vr, name, causality, unit, start, description) #name,
static const char *const VARIABLE_NAMES[WMR_N_VARIABLES] = {WMR_VARIABLES(WMR_NAME_ENTRY)};
#undef WMR_NAME_ENTRY

#define WMR_CAUSALITY_ENTRY(vr, name, causality, unit, start, description) \
    WMR_CAUSALITY_##causality,
static const int VARIABLE_CAUSALITIES[WMR_N_VARIABLES] = {WMR_VARIABLES(WMR_CAUSALITY_ENTRY)};
#undef WMR_CAUSALITY_ENTRY

#define WMR_START_ENTRY(vr, name, causality, unit, start, description) start,
static const double VARIABLE_STARTS[WMR_N_VARIABLES] = {WMR_VARIABLES(WMR_START_ENTRY)};
#undef WMR_START_ENTRY

/* Tolerance for "the same time" and "a whole multiple of h_int", relative. */
#define WMR_RELATIVE_TOLERANCE 1e-9

#define WMR_STATE_MAGIC 0x574d5253u /* "WMRS" */
#define WMR_STATE_VERSION 1u

/* An FMU state: everything needed to continue the run bit for bit. */
typedef struct {
    uint32_t magic;
    uint32_t version;
    uint32_t n_variables;
    int32_t mode;
    double time;
    double values[WMR_N_VARIABLES];
} WmrSnapshot;

static const char *mode_name(WmrMode mode) {
    switch (mode) {
    case WMR_MODE_INSTANTIATED: return "Instantiated";
    case WMR_MODE_INITIALIZATION: return "InitializationMode";
    case WMR_MODE_STEP: return "StepMode";
    case WMR_MODE_TERMINATED: return "Terminated";
    case WMR_MODE_ERROR: return "Error";
    }
    return "unknown";
}

static void load_start_values(WmrInstance *instance) {
    memcpy(instance->values, VARIABLE_STARTS, sizeof(instance->values));
    instance->values[VR_x] = instance->values[VR_x0];
    instance->values[VR_y] = instance->values[VR_y0];
    instance->values[VR_theta] = instance->values[VR_theta0];
    instance->values[VR_phi] = instance->values[VR_phi0];
    instance->time = 0.0;
}

void wmr_instance_init(WmrInstance *instance, const char *instance_name, int logging_on,
                       WmrLogFunction log) {
    snprintf(instance->instance_name, sizeof(instance->instance_name), "%s",
             instance_name != NULL ? instance_name : "");
    instance->mode = WMR_MODE_INSTANTIATED;
    instance->logging_on = logging_on;
    instance->log = log;
    load_start_values(instance);
}

WmrStatus wmr_fail(WmrInstance *instance, const char *function, const char *format, ...) {
    char detail[512];
    char message[640];
    va_list args;
    va_start(args, format);
    vsnprintf(detail, sizeof(detail), format, args);
    va_end(args);
    snprintf(message, sizeof(message), "%s: %s", function, detail);
    /* Errors are always reported: they are what the importer needs to see. */
    if (instance->log != NULL) {
        instance->log(instance, WMR_ERROR, "logStatusError", message);
    }
    instance->mode = WMR_MODE_ERROR;
    return WMR_ERROR;
}

void wmr_log_debug(WmrInstance *instance, const char *function, const char *message) {
    char text[512];
    if (!instance->logging_on || instance->log == NULL) {
        return;
    }
    snprintf(text, sizeof(text), "%s: %s", function, message);
    instance->log(instance, WMR_OK, "logDebug", text);
}

int wmr_check_mode(WmrInstance *instance, const char *function, unsigned allowed_modes) {
    if ((unsigned)instance->mode & allowed_modes) {
        return 1;
    }
    wmr_fail(instance, function, "must not be called in mode %s", mode_name(instance->mode));
    return 0;
}

static void model_from_values(const double values[WMR_N_VARIABLES], WmrModel *model) {
    int i;
    model->wheelbase = values[VR_l];
    model->phi_max = values[VR_phi_max];
    for (i = 0; i < WMR_N_CHANNELS; i++) {
        /* The four parameters of channel i are consecutive, channel after channel. */
        const int first = VR_d1_bias + 4 * i;
        model->bias[i] = values[first];
        model->amp[i] = values[first + 1];
        model->omega[i] = values[first + 2];
        model->phase[i] = values[first + 3];
    }
}

static void input_from_values(const double values[WMR_N_VARIABLES], WmrInput *input) {
    int i;
    input->v1 = values[VR_v1];
    input->v2 = values[VR_v2];
    for (i = 0; i < WMR_N_CHANNELS; i++) {
        input->d_ext[i] = values[VR_d1_ext + i];
    }
}

WmrStatus wmr_reset(WmrInstance *instance, const char *function) {
    (void)function;
    instance->mode = WMR_MODE_INSTANTIATED;
    load_start_values(instance);
    return WMR_OK;
}

WmrStatus wmr_enter_initialization(WmrInstance *instance, const char *function,
                                   double start_time) {
    if (!wmr_check_mode(instance, function, WMR_MODE_INSTANTIATED)) {
        return WMR_ERROR;
    }
    if (!isfinite(start_time)) {
        return wmr_fail(instance, function, "startTime = %.17g is not finite", start_time);
    }
    instance->time = start_time;
    instance->values[VR_time] = start_time;
    instance->mode = WMR_MODE_INITIALIZATION;
    return WMR_OK;
}

WmrStatus wmr_exit_initialization(WmrInstance *instance, const char *function) {
    WmrModel model;
    char message[256];
    double *values = instance->values;

    if (!wmr_check_mode(instance, function, WMR_MODE_INITIALIZATION)) {
        return WMR_ERROR;
    }
    model_from_values(values, &model);
    if (wmr_check_parameters(&model, values[VR_h_int], message, sizeof(message)) != 0) {
        return wmr_fail(instance, function, "%s", message);
    }
    if (fabs(values[VR_phi0]) > model.phi_max) {
        char phi0_text[WMR_REAL_TEXT_SIZE], low_text[WMR_REAL_TEXT_SIZE], high_text[WMR_REAL_TEXT_SIZE];
        return wmr_fail(instance, function,
                        "phi0 = %s is invalid: must lie in [-phi_max, phi_max] = [%s, %s]",
                        wmr_format_real(values[VR_phi0], phi0_text),
                        wmr_format_real(-model.phi_max, low_text),
                        wmr_format_real(model.phi_max, high_text));
    }
    values[VR_x] = values[VR_x0];
    values[VR_y] = values[VR_y0];
    values[VR_theta] = values[VR_theta0];
    values[VR_phi] = values[VR_phi0];
    instance->mode = WMR_MODE_STEP;
    return WMR_OK;
}

WmrStatus wmr_terminate(WmrInstance *instance, const char *function) {
    if (!wmr_check_mode(instance, function, WMR_MODE_STEP)) {
        return WMR_ERROR;
    }
    instance->mode = WMR_MODE_TERMINATED;
    return WMR_OK;
}

WmrStatus wmr_set_real(WmrInstance *instance, const char *function,
                       const unsigned int value_references[], size_t n_value_references,
                       const double values[]) {
    size_t i;
    if (!wmr_check_mode(instance, function,
                        WMR_MODE_INSTANTIATED | WMR_MODE_INITIALIZATION | WMR_MODE_STEP)) {
        return WMR_ERROR;
    }
    if (n_value_references > 0 && (value_references == NULL || values == NULL)) {
        return wmr_fail(instance, function, "valueReferences or values is NULL");
    }
    /* Check everything first so that a refused call changes nothing. */
    for (i = 0; i < n_value_references; i++) {
        const unsigned int vr = value_references[i];
        int causality;
        if (vr >= WMR_N_VARIABLES) {
            return wmr_fail(instance, function, "unknown value reference %u", vr);
        }
        causality = VARIABLE_CAUSALITIES[vr];
        if (causality == WMR_CAUSALITY_OUTPUT || causality == WMR_CAUSALITY_INDEPENDENT) {
            return wmr_fail(instance, function, "variable %s (value reference %u) cannot be set",
                            VARIABLE_NAMES[vr], vr);
        }
        if (causality == WMR_CAUSALITY_PARAMETER && instance->mode == WMR_MODE_STEP) {
            return wmr_fail(instance, function,
                            "parameter %s has variability fixed and cannot be set after "
                            "initialization",
                            VARIABLE_NAMES[vr]);
        }
        if (!isfinite(values[i])) {
            return wmr_fail(instance, function, "%s = %g is not finite", VARIABLE_NAMES[vr],
                            values[i]);
        }
    }
    for (i = 0; i < n_value_references; i++) {
        const unsigned int vr = value_references[i];
        instance->values[vr] = values[i];
        /* Before step mode the state outputs show the initial values. */
        if (instance->mode != WMR_MODE_STEP && vr >= VR_x0 && vr <= VR_phi0) {
            instance->values[VR_x + (vr - VR_x0)] = values[i];
        }
    }
    return WMR_OK;
}

WmrStatus wmr_get_real(WmrInstance *instance, const char *function,
                       const unsigned int value_references[], size_t n_value_references,
                       double values[]) {
    size_t i;
    int disturbance_ready = 0;
    double d[WMR_N_CHANNELS];

    if (!wmr_check_mode(instance, function,
                        WMR_MODE_INITIALIZATION | WMR_MODE_STEP | WMR_MODE_TERMINATED
                            | WMR_MODE_ERROR)) {
        return WMR_ERROR;
    }
    if (n_value_references > 0 && (value_references == NULL || values == NULL)) {
        return wmr_fail(instance, function, "valueReferences or values is NULL");
    }
    for (i = 0; i < n_value_references; i++) {
        const unsigned int vr = value_references[i];
        if (vr >= WMR_N_VARIABLES) {
            return wmr_fail(instance, function, "unknown value reference %u", vr);
        }
        if (vr >= VR_d1 && vr <= VR_d4) {
            if (!disturbance_ready) {
                /* d depends on time and d_ext: evaluate it when asked. */
                WmrModel model;
                model_from_values(instance->values, &model);
                wmr_disturbance(&model, &instance->values[VR_d1_ext], instance->time, d);
                disturbance_ready = 1;
            }
            values[i] = d[vr - VR_d1];
        } else if (vr == VR_time) {
            values[i] = instance->time;
        } else {
            values[i] = instance->values[vr];
        }
    }
    return WMR_OK;
}

WmrStatus wmr_no_variables_of_type(WmrInstance *instance, const char *function,
                                   const unsigned int value_references[],
                                   size_t n_value_references, const char *type_name) {
    if (!wmr_check_mode(instance, function, WMR_MODES_ANY)) {
        return WMR_ERROR;
    }
    if (n_value_references == 0) {
        return WMR_OK;
    }
    return wmr_fail(instance, function, "unknown value reference %u (the model has no %s variables)",
                    value_references != NULL ? value_references[0] : 0u, type_name);
}

WmrStatus wmr_do_step(WmrInstance *instance, const char *function,
                      double current_communication_point, double communication_step_size) {
    WmrModel model;
    WmrInput input;
    double q[WMR_N_STATES];
    double *values = instance->values;
    const double h_int = values[VR_h_int];
    double n_real;
    long n_steps;
    int i;

    if (!wmr_check_mode(instance, function, WMR_MODE_STEP)) {
        return WMR_ERROR;
    }
    if (!isfinite(current_communication_point)
        || fabs(current_communication_point - instance->time)
               > WMR_RELATIVE_TOLERANCE * fmax(1.0, fabs(instance->time))) {
        char time_text[WMR_REAL_TEXT_SIZE];
        return wmr_fail(instance, function,
                        "expected currentCommunicationPoint = %f but was %f (the FMU's "
                        "current time is %s)",
                        instance->time, current_communication_point,
                        wmr_format_real(instance->time, time_text));
    }
    if (!(communication_step_size > 0.0) || !isfinite(communication_step_size)) {
        return wmr_fail(instance, function, "communicationStepSize = %.17g must be > 0",
                        communication_step_size);
    }
    n_real = floor(communication_step_size / h_int + 0.5);
    if (n_real < 1.0 || n_real > 1e9
        || fabs(n_real * h_int - communication_step_size)
               > WMR_RELATIVE_TOLERANCE * communication_step_size) {
        char step_text[WMR_REAL_TEXT_SIZE], h_text[WMR_REAL_TEXT_SIZE];
        return wmr_fail(instance, function,
                        "communicationStepSize = %s is not a whole multiple of h_int = %s",
                        wmr_format_real(communication_step_size, step_text),
                        wmr_format_real(h_int, h_text));
    }
    n_steps = (long)n_real;

    for (i = VR_v1; i <= VR_d4_ext; i++) {
        if (!isfinite(values[i])) {
            return wmr_fail(instance, function, "%s = %g is not finite", VARIABLE_NAMES[i],
                            values[i]);
        }
    }
    model_from_values(values, &model);
    input_from_values(values, &input);
    for (i = 0; i < WMR_N_STATES; i++) {
        q[i] = values[VR_x + i];
    }
    /* Internal times come from the importer's communication point, not a running sum. */
    wmr_advance(&model, &input, current_communication_point, h_int, n_steps, q);
    for (i = 0; i < WMR_N_STATES; i++) {
        if (!isfinite(q[i])) {
            return wmr_fail(instance, function,
                            "state %s = %g became non-finite during the step from t = %.17g",
                            VARIABLE_NAMES[VR_x + i], q[i], current_communication_point);
        }
    }
    for (i = 0; i < WMR_N_STATES; i++) {
        values[VR_x + i] = q[i];
    }
    instance->time = current_communication_point + communication_step_size;
    values[VR_time] = instance->time;
    return WMR_OK;
}

WmrStatus wmr_unsupported(WmrInstance *instance, const char *function) {
    return wmr_fail(instance, function, "is not supported by this FMU");
}

static WmrSnapshot *snapshot_alloc(void) {
    return (WmrSnapshot *)calloc(1, sizeof(WmrSnapshot));
}

static void snapshot_fill(const WmrInstance *instance, WmrSnapshot *snapshot) {
    snapshot->magic = WMR_STATE_MAGIC;
    snapshot->version = WMR_STATE_VERSION;
    snapshot->n_variables = WMR_N_VARIABLES;
    snapshot->mode = (int32_t)instance->mode;
    snapshot->time = instance->time;
    memcpy(snapshot->values, instance->values, sizeof(snapshot->values));
}

static int snapshot_is_valid(const WmrSnapshot *snapshot) {
    const int32_t valid_modes = WMR_MODE_INSTANTIATED | WMR_MODE_INITIALIZATION | WMR_MODE_STEP
                                | WMR_MODE_TERMINATED;
    int m = snapshot->mode;
    return snapshot->magic == WMR_STATE_MAGIC && snapshot->version == WMR_STATE_VERSION
           && snapshot->n_variables == WMR_N_VARIABLES && m != 0 && (m & valid_modes) == m
           && (m & (m - 1)) == 0;
}

WmrStatus wmr_get_state(WmrInstance *instance, const char *function, void **state) {
    WmrSnapshot *snapshot;
    if (!wmr_check_mode(instance, function, WMR_MODES_ANY & ~(unsigned)WMR_MODE_ERROR)) {
        return WMR_ERROR;
    }
    if (state == NULL) {
        return wmr_fail(instance, function, "FMUstate pointer is NULL");
    }
    snapshot = (WmrSnapshot *)*state;
    if (snapshot == NULL) {
        snapshot = snapshot_alloc();
        if (snapshot == NULL) {
            return wmr_fail(instance, function, "out of memory");
        }
    }
    snapshot_fill(instance, snapshot);
    *state = snapshot;
    return WMR_OK;
}

WmrStatus wmr_set_state(WmrInstance *instance, const char *function, const void *state) {
    const WmrSnapshot *snapshot = (const WmrSnapshot *)state;
    if (!wmr_check_mode(instance, function, WMR_MODES_ANY)) {
        return WMR_ERROR;
    }
    if (snapshot == NULL || !snapshot_is_valid(snapshot)) {
        return wmr_fail(instance, function, "FMUstate is NULL or not a state of this FMU");
    }
    instance->mode = (WmrMode)snapshot->mode;
    instance->time = snapshot->time;
    memcpy(instance->values, snapshot->values, sizeof(instance->values));
    return WMR_OK;
}

WmrStatus wmr_free_state(WmrInstance *instance, const char *function, void **state) {
    (void)instance;
    (void)function;
    if (state != NULL && *state != NULL) {
        free(*state);
        *state = NULL;
    }
    return WMR_OK;
}

size_t wmr_serialized_state_size(void) { return sizeof(WmrSnapshot); }

WmrStatus wmr_serialized_size(WmrInstance *instance, const char *function, const void *state,
                              size_t *size) {
    if (!wmr_check_mode(instance, function, WMR_MODES_ANY)) {
        return WMR_ERROR;
    }
    if (state == NULL || size == NULL) {
        return wmr_fail(instance, function, "FMUstate or size is NULL");
    }
    *size = sizeof(WmrSnapshot);
    return WMR_OK;
}

WmrStatus wmr_serialize_state(WmrInstance *instance, const char *function, const void *state,
                              unsigned char *buffer, size_t size) {
    if (!wmr_check_mode(instance, function, WMR_MODES_ANY)) {
        return WMR_ERROR;
    }
    if (state == NULL || buffer == NULL) {
        return wmr_fail(instance, function, "FMUstate or buffer is NULL");
    }
    if (size < sizeof(WmrSnapshot)) {
        return wmr_fail(instance, function, "size = %lu is too small: need %lu bytes",
                        (unsigned long)size, (unsigned long)sizeof(WmrSnapshot));
    }
    /* Native byte order: a serialized state is for the same platform. */
    memcpy(buffer, state, sizeof(WmrSnapshot));
    return WMR_OK;
}

WmrStatus wmr_deserialize_state(WmrInstance *instance, const char *function,
                                const unsigned char *buffer, size_t size, void **state) {
    WmrSnapshot decoded;
    WmrSnapshot *snapshot;
    if (!wmr_check_mode(instance, function, WMR_MODES_ANY)) {
        return WMR_ERROR;
    }
    if (buffer == NULL || state == NULL) {
        return wmr_fail(instance, function, "serializedState or FMUstate pointer is NULL");
    }
    if (size != sizeof(WmrSnapshot)) {
        return wmr_fail(instance, function, "size = %lu is not the size of a state (%lu bytes)",
                        (unsigned long)size, (unsigned long)sizeof(WmrSnapshot));
    }
    memcpy(&decoded, buffer, sizeof(decoded));
    if (!snapshot_is_valid(&decoded)) {
        return wmr_fail(instance, function, "serializedState is not a state of this FMU");
    }
    snapshot = (WmrSnapshot *)*state;
    if (snapshot == NULL) {
        snapshot = snapshot_alloc();
        if (snapshot == NULL) {
            return wmr_fail(instance, function, "out of memory");
        }
    }
    *snapshot = decoded;
    *state = snapshot;
    return WMR_OK;
}
