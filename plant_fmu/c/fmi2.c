/* fmi2.c - FMI 2.0 Co-Simulation interface onto the generic instance. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "instance.h"

typedef struct {
    WmrInstance base; /* first member: a WmrInstance* is an Fmi2Instance* */
    fmi2CallbackFunctions callbacks;
} Fmi2Instance;

static void fmi2_log(WmrInstance *instance, WmrStatus status, const char *category,
                     const char *message) {
    Fmi2Instance *self = (Fmi2Instance *)instance;
    if (self->callbacks.logger != NULL) {
        /* Pass the text as an argument, never as the format. */
        self->callbacks.logger(self->callbacks.componentEnvironment, instance->instance_name,
                               (fmi2Status)status, category, "%s", message);
    }
}

/* Every entry point starts with this: a NULL instance cannot log, so it just fails. */
#define GET_INSTANCE(c)                          \
    WmrInstance *instance = (WmrInstance *)(c);  \
    if (instance == NULL) return fmi2Error

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    GET_INSTANCE(c);
    (void)nCategories;
    (void)categories;
    instance->logging_on = loggingOn ? 1 : 0;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn) {
    Fmi2Instance *self;
    char message[512];
    (void)visible;

    if (functions == NULL || functions->logger == NULL) {
        return NULL;
    }
    if (instanceName == NULL || instanceName[0] == '\0') {
        functions->logger(functions->componentEnvironment, "", fmi2Error, "logStatusError",
                          "%s", "fmi2Instantiate: instanceName must be a non-empty string");
        return NULL;
    }
    if (fmuType != fmi2CoSimulation) {
        functions->logger(functions->componentEnvironment, instanceName, fmi2Error,
                          "logStatusError", "%s",
                          "fmi2Instantiate: fmuType must be fmi2CoSimulation (this FMU "
                          "supports Co-Simulation only)");
        return NULL;
    }
    if (fmuGUID == NULL || strcmp(fmuGUID, INSTANTIATION_TOKEN) != 0) {
        snprintf(message, sizeof(message), "fmi2Instantiate: expected fmuGUID = %s but was %s",
                 INSTANTIATION_TOKEN, fmuGUID != NULL ? fmuGUID : "NULL");
        functions->logger(functions->componentEnvironment, instanceName, fmi2Error,
                          "logStatusError", "%s", message);
        return NULL;
    }
    self = (Fmi2Instance *)calloc(1, sizeof(Fmi2Instance));
    if (self == NULL) {
        functions->logger(functions->componentEnvironment, instanceName, fmi2Error,
                          "logStatusError", "%s", "fmi2Instantiate: out of memory");
        return NULL;
    }
    self->callbacks = *functions;
    wmr_instance_init(&self->base, instanceName, loggingOn ? 1 : 0, fmi2_log);
    if (wmr_instance_load_resources(&self->base, fmuResourceLocation, 1, message, sizeof(message)) != 0) {
        functions->logger(functions->componentEnvironment, instanceName, fmi2Error, "logStatusError",
                          "fmi2Instantiate: %s", message);
        free(self);
        return NULL;
    }
    return self;
}

void fmi2FreeInstance(fmi2Component c) {
    if (c != NULL) {
        wmr_instance_free_resources((WmrInstance *)c);
    }
    free(c);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    GET_INSTANCE(c);
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    if (!wmr_check_mode(instance, "fmi2SetupExperiment", WMR_MODE_INSTANTIATED)) {
        return fmi2Error;
    }
    if (!isfinite(startTime)) {
        return (fmi2Status)wmr_fail(instance, "fmi2SetupExperiment",
                                    "startTime = %g is not finite", startTime);
    }
    instance->time = startTime;
    instance->values[VR_time] = startTime;
    instance->dirty = 1;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    GET_INSTANCE(c);
    return (fmi2Status)wmr_enter_initialization(instance, "fmi2EnterInitializationMode",
                                                instance->time);
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    GET_INSTANCE(c);
    return (fmi2Status)wmr_exit_initialization(instance, "fmi2ExitInitializationMode");
}

fmi2Status fmi2Terminate(fmi2Component c) {
    GET_INSTANCE(c);
    return (fmi2Status)wmr_terminate(instance, "fmi2Terminate");
}

fmi2Status fmi2Reset(fmi2Component c) {
    GET_INSTANCE(c);
    return (fmi2Status)wmr_reset(instance, "fmi2Reset");
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       fmi2Real value[]) {
    GET_INSTANCE(c);
    return (fmi2Status)wmr_get_real(instance, "fmi2GetReal", vr, nvr, value);
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Integer value[]) {
    GET_INSTANCE(c);
    (void)value;
    return (fmi2Status)wmr_no_variables_of_type(instance, "fmi2GetInteger", vr, nvr, "Integer");
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[]) {
    GET_INSTANCE(c);
    (void)value;
    return (fmi2Status)wmr_no_variables_of_type(instance, "fmi2GetBoolean", vr, nvr, "Boolean");
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[]) {
    GET_INSTANCE(c);
    (void)value;
    return (fmi2Status)wmr_no_variables_of_type(instance, "fmi2GetString", vr, nvr, "String");
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[]) {
    GET_INSTANCE(c);
    return (fmi2Status)wmr_set_real(instance, "fmi2SetReal", vr, nvr, value);
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Integer value[]) {
    GET_INSTANCE(c);
    (void)value;
    return (fmi2Status)wmr_no_variables_of_type(instance, "fmi2SetInteger", vr, nvr, "Integer");
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[]) {
    GET_INSTANCE(c);
    (void)value;
    return (fmi2Status)wmr_no_variables_of_type(instance, "fmi2SetBoolean", vr, nvr, "Boolean");
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[]) {
    GET_INSTANCE(c);
    (void)value;
    return (fmi2Status)wmr_no_variables_of_type(instance, "fmi2SetString", vr, nvr, "String");
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    GET_INSTANCE(c);
    return (fmi2Status)wmr_get_state(instance, "fmi2GetFMUstate", FMUstate);
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    GET_INSTANCE(c);
    return (fmi2Status)wmr_set_state(instance, "fmi2SetFMUstate", FMUstate);
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    GET_INSTANCE(c);
    return (fmi2Status)wmr_free_state(instance, "fmi2FreeFMUstate", FMUstate);
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    GET_INSTANCE(c);
    return (fmi2Status)wmr_serialized_size(instance, "fmi2SerializedFMUstateSize", FMUstate,
                                           size);
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate,
                                 fmi2Byte serializedState[], size_t size) {
    GET_INSTANCE(c);
    return (fmi2Status)wmr_serialize_state(instance, "fmi2SerializeFMUstate", FMUstate,
                                           (unsigned char *)serializedState, size);
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[],
                                   size_t size, fmi2FMUstate *FMUstate) {
    GET_INSTANCE(c);
    return (fmi2Status)wmr_deserialize_state(instance, "fmi2DeSerializeFMUstate",
                                             (const unsigned char *)serializedState, size,
                                             FMUstate);
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                        size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[]) {
    GET_INSTANCE(c);
    (void)vUnknown_ref;
    (void)nUnknown;
    (void)vKnown_ref;
    (void)nKnown;
    (void)dvKnown;
    (void)dvUnknown;
    return (fmi2Status)wmr_unsupported(instance, "fmi2GetDirectionalDerivative");
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                       size_t nvr, const fmi2Integer order[],
                                       const fmi2Real value[]) {
    GET_INSTANCE(c);
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return (fmi2Status)wmr_unsupported(instance, "fmi2SetRealInputDerivatives");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                        size_t nvr, const fmi2Integer order[],
                                        fmi2Real value[]) {
    GET_INSTANCE(c);
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return (fmi2Status)wmr_unsupported(instance, "fmi2GetRealOutputDerivatives");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    GET_INSTANCE(c);
    (void)noSetFMUStatePriorToCurrentPoint;
    return (fmi2Status)wmr_do_step(instance, "fmi2DoStep", currentCommunicationPoint,
                                   communicationStepSize);
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    GET_INSTANCE(c);
    /* doStep always completes synchronously, so there is never a step to cancel. */
    return (fmi2Status)wmr_unsupported(instance, "fmi2CancelStep");
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    GET_INSTANCE(c);
    (void)s;
    (void)value;
    return (fmi2Status)wmr_unsupported(instance, "fmi2GetStatus");
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    GET_INSTANCE(c);
    if (s == fmi2LastSuccessfulTime && value != NULL) {
        *value = instance->time;
        return fmi2OK;
    }
    return (fmi2Status)wmr_unsupported(instance, "fmi2GetRealStatus");
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    GET_INSTANCE(c);
    (void)s;
    (void)value;
    return (fmi2Status)wmr_unsupported(instance, "fmi2GetIntegerStatus");
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    GET_INSTANCE(c);
    (void)s;
    (void)value;
    return (fmi2Status)wmr_unsupported(instance, "fmi2GetBooleanStatus");
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    GET_INSTANCE(c);
    (void)s;
    (void)value;
    return (fmi2Status)wmr_unsupported(instance, "fmi2GetStringStatus");
}
