/*
 * model.h - what each model's model.c gives the shared FMI glue (instance.c).
 *
 * A model is a directory plant_fmu/models/<name>/ with config.h (its variable
 * table, MODEL_VARIABLES) and model.c (its equations and these three hooks),
 * in the manner of modelica/Reference-FMUs. The hooks see the variable store
 * only, indexed by value reference, and what the model read from its FMU's
 * resources/ folder: no FMI types, no global state, so the same code gives
 * bit-identical FMI 2 and FMI 3 builds.
 *
 * A model whose config.h defines MODEL_USES_RESOURCES also gives
 * model_load_resources and model_free_resources; the others get resources NULL.
 */
#ifndef WMR_MODEL_H
#define WMR_MODEL_H

#include <stddef.h>

#include "config.h"

/**
 * Bring the derived values up to date at `time`: outputs computed from the
 * inputs and parameters (e.g. a disturbance in force now) and, while
 * before_step is non-zero (before ExitInitializationMode has finished), the
 * state outputs showing the initial values the parameters give.
 */
void model_calculate_values(const void *resources, double values[N_VARIABLES], double time, int before_step);

/**
 * Check the parameters at ExitInitializationMode. Returns 0 when valid;
 * otherwise writes a message naming the parameter, its value and the allowed
 * range into message.
 */
int model_check_parameters(const void *resources, const double values[N_VARIABLES], char *message,
                           size_t message_size);

/**
 * Advance the state over one communication step [t, t + step) with the
 * inputs held. Returns 0 on success; otherwise writes a message (e.g. a step
 * that is not a whole multiple of the internal step, a state turning
 * non-finite) and leaves values unchanged.
 */
int model_do_step(const void *resources, double values[N_VARIABLES], double t, double step, char *message,
                  size_t message_size);

#if defined(MODEL_USES_RESOURCES)
/**
 * Read what the model needs from its resources folder (resource_dir ends with a
 * '/'), once per instance at instantiation. Returns the model's own data, or NULL
 * with a message naming the file and what is wrong with it.
 */
void *model_load_resources(const char *resource_dir, char *message, size_t message_size);

/** Free what model_load_resources returned. */
void model_free_resources(void *resources);
#endif

/** Buffer size that wmr_format_real needs. */
#define WMR_REAL_TEXT_SIZE 32

/**
 * Shortest of %.15g/%.16g/%.17g that reads back as value (1.6, not
 * 1.6000000000000001), for messages. Returns buffer. (Defined in instance.c.)
 */
const char *wmr_format_real(double value, char buffer[WMR_REAL_TEXT_SIZE]);

/**
 * The checks every car-like model shares: wheelbase l > 0, steering limit phi_max in
 * (0, pi/2), internal step h_int > 0, |phi0| <= phi_max (NaN fails each). Returns 0, or 1
 * with the first problem in message, naming the parameter. (Defined in instance.c.)
 */
int wmr_check_car_parameters(double l, double phi_max, double h_int, double phi0, char *message,
                             size_t message_size);

/** Tolerance for "the same time" and "a whole multiple of a step", relative. */
#define WMR_RELATIVE_TOLERANCE 1e-9

/**
 * Number of internal steps h_int in a communication step, or 0 (the reason in
 * message) when the step is not a whole multiple of h_int (within
 * WMR_RELATIVE_TOLERANCE).
 */
long wmr_internal_steps(double step, double h_int, char *message, size_t message_size);

#endif /* WMR_MODEL_H */
