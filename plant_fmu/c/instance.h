/*
 * instance.h - FMI-version-independent instance: variable store, state
 * machine, argument checks and FMU-state snapshots. fmi2.c and fmi3.c are
 * thin adapters from the FMI API onto these functions, in the manner of
 * modelica/Reference-FMUs. The model itself comes in through config.h (its
 * variable table) and the hooks of model.h.
 */
#ifndef WMR_INSTANCE_H
#define WMR_INSTANCE_H

#include <stddef.h>

#include "config.h"

/* Same numeric values as fmi2Status and fmi3Status. */
typedef enum {
    WMR_OK = 0,
    WMR_WARNING = 1,
    WMR_DISCARD = 2,
    WMR_ERROR = 3,
    WMR_FATAL = 4
} WmrStatus;

/* Bit flags so that each FMI function can name the set of modes it accepts. */
typedef enum {
    WMR_MODE_INSTANTIATED = 1 << 0,
    WMR_MODE_INITIALIZATION = 1 << 1,
    WMR_MODE_STEP = 1 << 2,
    WMR_MODE_TERMINATED = 1 << 3,
    WMR_MODE_ERROR = 1 << 4
} WmrMode;

#define WMR_MODES_ANY (WMR_MODE_INSTANTIATED | WMR_MODE_INITIALIZATION | WMR_MODE_STEP \
                       | WMR_MODE_TERMINATED | WMR_MODE_ERROR)

typedef struct WmrInstance WmrInstance;

/** The glue's logger: forwards one formatted message to the importer. */
typedef void (*WmrLogFunction)(WmrInstance *instance, WmrStatus status,
                               const char *category, const char *message);

struct WmrInstance {
    char instance_name[128];
    WmrMode mode;
    int logging_on;
    double time;                       /* current communication point */
    double values[N_VARIABLES];        /* every variable, indexed by value reference */
    int initialized;                   /* ExitInitializationMode has completed */
    int dirty;                         /* derived values need model_calculate_values */
    WmrLogFunction log;
    void *resources;                   /* what the model read from resources/, or NULL */
};

void wmr_instance_init(WmrInstance *instance, const char *instance_name, int logging_on,
                       WmrLogFunction log);

/**
 * Load the model's resources from `location`, an FMI 2 fmuResourceLocation URI
 * (is_uri non-zero: file:///path, percent-encoded) or an FMI 3 resourcePath.
 * Returns 0, or 1 with the reason in message (a model that needs resources and
 * got no usable location, or whose files are missing or malformed). A model
 * without resources always succeeds.
 */
int wmr_instance_load_resources(WmrInstance *instance, const char *location, int is_uri, char *message,
                                size_t message_size);

/** Free the instance's resources (before the instance itself is freed). */
void wmr_instance_free_resources(WmrInstance *instance);

/** Log an error "<function>: <message>", enter the error mode, return WMR_ERROR. */
WmrStatus wmr_fail(WmrInstance *instance, const char *function, const char *format, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 3, 4)))
#endif
    ;

/** Log a debug message when logging is on. */
void wmr_log_debug(WmrInstance *instance, const char *function, const char *message);

/** Non-zero when the current mode is one of allowed_modes; otherwise fails. */
int wmr_check_mode(WmrInstance *instance, const char *function, unsigned allowed_modes);

WmrStatus wmr_reset(WmrInstance *instance, const char *function);
WmrStatus wmr_enter_initialization(WmrInstance *instance, const char *function,
                                   double start_time);
WmrStatus wmr_exit_initialization(WmrInstance *instance, const char *function);
WmrStatus wmr_terminate(WmrInstance *instance, const char *function);

WmrStatus wmr_set_real(WmrInstance *instance, const char *function,
                       const unsigned int value_references[], size_t n_value_references,
                       const double values[]);
WmrStatus wmr_get_real(WmrInstance *instance, const char *function,
                       const unsigned int value_references[], size_t n_value_references,
                       double values[]);
/** Refuse access to a type the model has no variables of (unless n == 0). */
WmrStatus wmr_no_variables_of_type(WmrInstance *instance, const char *function,
                                   const unsigned int value_references[],
                                   size_t n_value_references, const char *type_name);

WmrStatus wmr_do_step(WmrInstance *instance, const char *function,
                      double current_communication_point, double communication_step_size);

WmrStatus wmr_unsupported(WmrInstance *instance, const char *function);

/* FMU state snapshots (get/set/free, serialize/deserialize). */
WmrStatus wmr_get_state(WmrInstance *instance, const char *function, void **state);
WmrStatus wmr_set_state(WmrInstance *instance, const char *function, const void *state);
WmrStatus wmr_free_state(WmrInstance *instance, const char *function, void **state);
size_t wmr_serialized_state_size(void);
WmrStatus wmr_serialized_size(WmrInstance *instance, const char *function, const void *state,
                              size_t *size);
WmrStatus wmr_serialize_state(WmrInstance *instance, const char *function, const void *state,
                              unsigned char *buffer, size_t size);
WmrStatus wmr_deserialize_state(WmrInstance *instance, const char *function,
                                const unsigned char *buffer, size_t size, void **state);

#endif /* WMR_INSTANCE_H */
