/* instance.c - state machine, checks and snapshots shared by fmi2.c and fmi3.c. */
#include <ctype.h>
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "instance.h"
#include "model.h"

#define WMR_NAME_ENTRY(vr, name, causality, unit, start, description) #name,
static const char *const VARIABLE_NAMES[N_VARIABLES] = {MODEL_VARIABLES(WMR_NAME_ENTRY)};
#undef WMR_NAME_ENTRY

#define WMR_CAUSALITY_ENTRY(vr, name, causality, unit, start, description) \
    CAUSALITY_##causality,
static const int VARIABLE_CAUSALITIES[N_VARIABLES] = {MODEL_VARIABLES(WMR_CAUSALITY_ENTRY)};
#undef WMR_CAUSALITY_ENTRY

#define WMR_START_ENTRY(vr, name, causality, unit, start, description) start,
static const double VARIABLE_STARTS[N_VARIABLES] = {MODEL_VARIABLES(WMR_START_ENTRY)};
#undef WMR_START_ENTRY

#define WMR_STATE_MAGIC 0x574d5253u /* "WMRS" */
#define WMR_STATE_VERSION 2u

/* An FMU state: everything needed to continue the run bit for bit. */
typedef struct {
    uint32_t magic;
    uint32_t version;
    uint32_t n_variables;
    int32_t mode;
    int32_t initialized;
    double time;
    double values[N_VARIABLES];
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
    instance->time = 0.0;
    instance->initialized = 0;
    instance->dirty = 1;
}

/* Derived values are computed when read, once per change (Reference-FMUs' isDirtyValues). */
static void update_values(WmrInstance *instance) {
    if (instance->dirty) {
        model_calculate_values(instance->resources, instance->values, instance->time, !instance->initialized);
        instance->dirty = 0;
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

int wmr_check_car_parameters(double l, double phi_max, double h_int, double phi0, char *message,
                             size_t message_size) {
    const double half_pi = 1.5707963267948966;
    char text[WMR_REAL_TEXT_SIZE], low[WMR_REAL_TEXT_SIZE], high[WMR_REAL_TEXT_SIZE];
    /* Written as negated comparisons so that NaN is rejected too. */
    if (!(l > 0.0)) {
        snprintf(message, message_size, "l = %s is invalid: the wheelbase must be > 0",
                 wmr_format_real(l, text));
        return 1;
    }
    if (!(phi_max > 0.0 && phi_max < half_pi)) {
        snprintf(message, message_size,
                 "phi_max = %s is invalid: must lie in the open interval (0, pi/2) = (0, %s)",
                 wmr_format_real(phi_max, text), wmr_format_real(half_pi, low));
        return 1;
    }
    if (!(h_int > 0.0)) {
        snprintf(message, message_size, "h_int = %s is invalid: must be > 0", wmr_format_real(h_int, text));
        return 1;
    }
    if (fabs(phi0) > phi_max) {
        snprintf(message, message_size, "phi0 = %s is invalid: must lie in [-phi_max, phi_max] = [%s, %s]",
                 wmr_format_real(phi0, text), wmr_format_real(-phi_max, low), wmr_format_real(phi_max, high));
        return 1;
    }
    return 0;
}

long wmr_internal_steps(double step, double h_int, char *message, size_t message_size) {
    const double n_real = floor(step / h_int + 0.5);
    if (!(n_real >= 1.0 && n_real <= 1e9)
        || fabs(n_real * h_int - step) > WMR_RELATIVE_TOLERANCE * step) {
        char step_text[WMR_REAL_TEXT_SIZE], h_text[WMR_REAL_TEXT_SIZE];
        snprintf(message, message_size, "communicationStepSize = %s is not a whole multiple of h_int = %s",
                 wmr_format_real(step, step_text), wmr_format_real(h_int, h_text));
        return 0;
    }
    return (long)n_real;
}

void wmr_instance_init(WmrInstance *instance, const char *instance_name, int logging_on,
                       WmrLogFunction log) {
    snprintf(instance->instance_name, sizeof(instance->instance_name), "%s",
             instance_name != NULL ? instance_name : "");
    instance->mode = WMR_MODE_INSTANTIATED;
    instance->logging_on = logging_on;
    instance->log = log;
    instance->resources = NULL;
    load_start_values(instance);
}

#if defined(MODEL_USES_RESOURCES)
/* The folder of a file: URI (file:///a/b, file:/a/b, file://localhost/a/b), percent-decoded. */
static int path_of_uri(const char *uri, char *path, size_t size) {
    const char *p;
    size_t n = 0;
    if (strncmp(uri, "file:", 5) != 0) {
        return 1;
    }
    p = uri + 5;
    if (strncmp(p, "//localhost/", 12) == 0) {
        p += 11;
    } else if (strncmp(p, "///", 3) == 0) {
        p += 2;
    } else if (strncmp(p, "//", 2) == 0) {
        return 1; /* a host other than this one */
    }
    while (*p != '\0' && n + 1 < size) {
        if (p[0] == '%' && isxdigit((unsigned char)p[1]) && isxdigit((unsigned char)p[2])) {
            char hex[3] = {p[1], p[2], '\0'};
            path[n++] = (char)strtol(hex, NULL, 16);
            p += 3;
        } else {
            path[n++] = *p++;
        }
    }
    path[n] = '\0';
    return *p != '\0'; /* too long */
}
#endif

int wmr_instance_load_resources(WmrInstance *instance, const char *location, int is_uri, char *message,
                                size_t message_size) {
#if defined(MODEL_USES_RESOURCES)
    char folder[4096];
    size_t length;
    if (location == NULL || location[0] == '\0') {
        snprintf(message, message_size, "no resource location given: this FMU reads files from resources/");
        return 1;
    }
    if (is_uri) {
        if (path_of_uri(location, folder, sizeof(folder) - 1) != 0) {
            snprintf(message, message_size, "expected fmuResourceLocation = file:///... (a local folder) but was %s",
                     location);
            return 1;
        }
    } else {
        snprintf(folder, sizeof(folder) - 1, "%s", location);
    }
    length = strlen(folder);
    if (length == 0 || folder[length - 1] != '/') {
        folder[length] = '/';
        folder[length + 1] = '\0';
    }
    instance->resources = model_load_resources(folder, message, message_size);
    return instance->resources == NULL;
#else
    (void)instance;
    (void)location;
    (void)is_uri;
    (void)message;
    (void)message_size;
    return 0;
#endif
}

void wmr_instance_free_resources(WmrInstance *instance) {
#if defined(MODEL_USES_RESOURCES)
    if (instance->resources != NULL) {
        model_free_resources(instance->resources);
    }
#endif
    instance->resources = NULL;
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
    instance->dirty = 1;
    instance->mode = WMR_MODE_INITIALIZATION;
    return WMR_OK;
}

WmrStatus wmr_exit_initialization(WmrInstance *instance, const char *function) {
    char message[256];

    if (!wmr_check_mode(instance, function, WMR_MODE_INITIALIZATION)) {
        return WMR_ERROR;
    }
    if (model_check_parameters(instance->resources, instance->values, message, sizeof(message)) != 0) {
        return wmr_fail(instance, function, "%s", message);
    }
    /* The states start from the values the parameters give. */
    model_calculate_values(instance->resources, instance->values, instance->time, 1);
    instance->initialized = 1;
    instance->dirty = 1;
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
        if (vr >= N_VARIABLES) {
            return wmr_fail(instance, function, "unknown value reference %u", vr);
        }
        causality = VARIABLE_CAUSALITIES[vr];
        if (causality == CAUSALITY_OUTPUT || causality == CAUSALITY_INDEPENDENT
#if defined(CAUSALITY_LOCAL)
            || causality == CAUSALITY_LOCAL
#endif
        ) {
            return wmr_fail(instance, function, "variable %s (value reference %u) cannot be set",
                            VARIABLE_NAMES[vr], vr);
        }
        if (causality == CAUSALITY_PARAMETER && instance->mode == WMR_MODE_STEP) {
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
    }
    instance->dirty = 1;
    return WMR_OK;
}

WmrStatus wmr_get_real(WmrInstance *instance, const char *function,
                       const unsigned int value_references[], size_t n_value_references,
                       double values[]) {
    size_t i;

    if (!wmr_check_mode(instance, function,
                        WMR_MODE_INITIALIZATION | WMR_MODE_STEP | WMR_MODE_TERMINATED
                            | WMR_MODE_ERROR)) {
        return WMR_ERROR;
    }
    if (n_value_references > 0 && (value_references == NULL || values == NULL)) {
        return wmr_fail(instance, function, "valueReferences or values is NULL");
    }
    update_values(instance);
    for (i = 0; i < n_value_references; i++) {
        const unsigned int vr = value_references[i];
        if (vr >= N_VARIABLES) {
            return wmr_fail(instance, function, "unknown value reference %u", vr);
        }
        if (vr == VR_time) {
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
    char message[256];
    int vr;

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
    for (vr = 0; vr < N_VARIABLES; vr++) {
        if (VARIABLE_CAUSALITIES[vr] == CAUSALITY_INPUT && !isfinite(instance->values[vr])) {
            return wmr_fail(instance, function, "%s = %g is not finite", VARIABLE_NAMES[vr],
                            instance->values[vr]);
        }
    }
    /* Internal times come from the importer's communication point, not a running sum. */
    if (model_do_step(instance->resources, instance->values, current_communication_point, communication_step_size,
                      message, sizeof(message)) != 0) {
        return wmr_fail(instance, function, "%s", message);
    }
    instance->time = current_communication_point + communication_step_size;
    instance->values[VR_time] = instance->time;
    instance->dirty = 1;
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
    snapshot->n_variables = N_VARIABLES;
    snapshot->mode = (int32_t)instance->mode;
    snapshot->initialized = instance->initialized;
    snapshot->time = instance->time;
    memcpy(snapshot->values, instance->values, sizeof(snapshot->values));
}

static int snapshot_is_valid(const WmrSnapshot *snapshot) {
    const int32_t valid_modes = WMR_MODE_INSTANTIATED | WMR_MODE_INITIALIZATION | WMR_MODE_STEP
                                | WMR_MODE_TERMINATED;
    int m = snapshot->mode;
    return snapshot->magic == WMR_STATE_MAGIC && snapshot->version == WMR_STATE_VERSION
           && snapshot->n_variables == N_VARIABLES && m != 0 && (m & valid_modes) == m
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
    instance->initialized = snapshot->initialized != 0;
    instance->time = snapshot->time;
    memcpy(instance->values, snapshot->values, sizeof(instance->values));
    instance->dirty = 1;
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
