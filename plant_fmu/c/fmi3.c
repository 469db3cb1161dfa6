/* fmi3.c - FMI 3.0 Co-Simulation interface onto the generic instance. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"
#include "instance.h"

typedef struct {
    WmrInstance base; /* first member: a WmrInstance* is an Fmi3Instance* */
    fmi3InstanceEnvironment environment;
    fmi3LogMessageCallback log_message;
} Fmi3Instance;

static void fmi3_log(WmrInstance *instance, WmrStatus status, const char *category,
                     const char *message) {
    Fmi3Instance *self = (Fmi3Instance *)instance;
    if (self->log_message != NULL) {
        self->log_message(self->environment, (fmi3Status)status, category, message);
    }
}

#define GET_INSTANCE(inst)                          \
    WmrInstance *instance = (WmrInstance *)(inst);  \
    if (instance == NULL) return fmi3Error

#define STATUS(expression) ((fmi3Status)(expression))

/* Values of a type this model has no variables of: only the empty request succeeds. */
#define NO_VARIABLES_GETTER(function, type, type_name)                                       \
    fmi3Status function(fmi3Instance inst, const fmi3ValueReference valueReferences[],       \
                        size_t nValueReferences, type values[], size_t nValues) {            \
        GET_INSTANCE(inst);                                                                  \
        (void)values;                                                                        \
        (void)nValues;                                                                       \
        return STATUS(wmr_no_variables_of_type(instance, #function, valueReferences,         \
                                               nValueReferences, type_name));                \
    }
#define NO_VARIABLES_SETTER(function, type, type_name)                                       \
    fmi3Status function(fmi3Instance inst, const fmi3ValueReference valueReferences[],       \
                        size_t nValueReferences, const type values[], size_t nValues) {      \
        GET_INSTANCE(inst);                                                                  \
        (void)values;                                                                        \
        (void)nValues;                                                                       \
        return STATUS(wmr_no_variables_of_type(instance, #function, valueReferences,         \
                                               nValueReferences, type_name));                \
    }

static void log_without_instance(fmi3InstanceEnvironment environment,
                                 fmi3LogMessageCallback log_message, const char *message) {
    if (log_message != NULL) {
        log_message(environment, fmi3Error, "logStatusError", message);
    }
}

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance inst, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    GET_INSTANCE(inst);
    (void)nCategories;
    (void)categories;
    instance->logging_on = loggingOn ? 1 : 0;
    return fmi3OK;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName,
                                          fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible,
                                          fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)instanceName;
    (void)instantiationToken;
    (void)resourcePath;
    (void)visible;
    (void)loggingOn;
    log_without_instance(instanceEnvironment, logMessage,
                         "fmi3InstantiateModelExchange: this FMU supports Co-Simulation only");
    return NULL;
}

fmi3Instance fmi3InstantiateCoSimulation(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
    fmi3Boolean visible, fmi3Boolean loggingOn, fmi3Boolean eventModeUsed,
    fmi3Boolean earlyReturnAllowed, const fmi3ValueReference requiredIntermediateVariables[],
    size_t nRequiredIntermediateVariables, fmi3InstanceEnvironment instanceEnvironment,
    fmi3LogMessageCallback logMessage, fmi3IntermediateUpdateCallback intermediateUpdate) {
    Fmi3Instance *self;
    char message[256];
    (void)visible;
    (void)earlyReturnAllowed;
    (void)requiredIntermediateVariables;
    (void)intermediateUpdate;

    if (instanceName == NULL || instanceName[0] == '\0') {
        log_without_instance(instanceEnvironment, logMessage,
                             "fmi3InstantiateCoSimulation: instanceName must be a non-empty string");
        return NULL;
    }
    if (instantiationToken == NULL || strcmp(instantiationToken, INSTANTIATION_TOKEN) != 0) {
        snprintf(message, sizeof(message),
                 "fmi3InstantiateCoSimulation: expected instantiationToken = %s but was %s",
                 INSTANTIATION_TOKEN, instantiationToken != NULL ? instantiationToken : "NULL");
        log_without_instance(instanceEnvironment, logMessage, message);
        return NULL;
    }
    if (eventModeUsed) {
        log_without_instance(instanceEnvironment, logMessage,
                             "fmi3InstantiateCoSimulation: eventModeUsed = true is not supported "
                             "(hasEventMode = false)");
        return NULL;
    }
    if (nRequiredIntermediateVariables > 0) {
        log_without_instance(instanceEnvironment, logMessage,
                             "fmi3InstantiateCoSimulation: intermediate variables are not "
                             "supported (providesIntermediateUpdate = false)");
        return NULL;
    }
    self = (Fmi3Instance *)calloc(1, sizeof(Fmi3Instance));
    if (self == NULL) {
        log_without_instance(instanceEnvironment, logMessage,
                             "fmi3InstantiateCoSimulation: out of memory");
        return NULL;
    }
    self->environment = instanceEnvironment;
    self->log_message = logMessage;
    wmr_instance_init(&self->base, instanceName, loggingOn ? 1 : 0, fmi3_log);
    if (wmr_instance_load_resources(&self->base, resourcePath, 0, message, sizeof(message)) != 0) {
        char text[600];
        snprintf(text, sizeof(text), "fmi3InstantiateCoSimulation: %s", message);
        log_without_instance(instanceEnvironment, logMessage, text);
        free(self);
        return NULL;
    }
    return self;
}

fmi3Instance fmi3InstantiateScheduledExecution(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
    fmi3Boolean visible, fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
    fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
    fmi3LockPreemptionCallback lockPreemption, fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instanceName;
    (void)instantiationToken;
    (void)resourcePath;
    (void)visible;
    (void)loggingOn;
    (void)clockUpdate;
    (void)lockPreemption;
    (void)unlockPreemption;
    log_without_instance(instanceEnvironment, logMessage,
                         "fmi3InstantiateScheduledExecution: this FMU supports Co-Simulation only");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance inst) {
    if (inst != NULL) {
        wmr_instance_free_resources((WmrInstance *)inst);
    }
    free(inst);
}

fmi3Status fmi3EnterInitializationMode(fmi3Instance inst, fmi3Boolean toleranceDefined,
                                       fmi3Float64 tolerance, fmi3Float64 startTime,
                                       fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    GET_INSTANCE(inst);
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    return STATUS(wmr_enter_initialization(instance, "fmi3EnterInitializationMode", startTime));
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance inst) {
    GET_INSTANCE(inst);
    return STATUS(wmr_exit_initialization(instance, "fmi3ExitInitializationMode"));
}

fmi3Status fmi3EnterEventMode(fmi3Instance inst) {
    GET_INSTANCE(inst);
    return STATUS(wmr_unsupported(instance, "fmi3EnterEventMode"));
}

fmi3Status fmi3Terminate(fmi3Instance inst) {
    GET_INSTANCE(inst);
    return STATUS(wmr_terminate(instance, "fmi3Terminate"));
}

fmi3Status fmi3Reset(fmi3Instance inst) {
    GET_INSTANCE(inst);
    return STATUS(wmr_reset(instance, "fmi3Reset"));
}

fmi3Status fmi3GetFloat64(fmi3Instance inst, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Float64 values[], size_t nValues) {
    GET_INSTANCE(inst);
    if (nValues != nValueReferences) {
        /* Every variable is a scalar. */
        return STATUS(wmr_fail(instance, "fmi3GetFloat64",
                               "nValues = %lu but nValueReferences = %lu (all variables are scalars)",
                               (unsigned long)nValues, (unsigned long)nValueReferences));
    }
    return STATUS(wmr_get_real(instance, "fmi3GetFloat64", valueReferences, nValueReferences,
                               values));
}

fmi3Status fmi3SetFloat64(fmi3Instance inst, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Float64 values[], size_t nValues) {
    GET_INSTANCE(inst);
    if (nValues != nValueReferences) {
        return STATUS(wmr_fail(instance, "fmi3SetFloat64",
                               "nValues = %lu but nValueReferences = %lu (all variables are scalars)",
                               (unsigned long)nValues, (unsigned long)nValueReferences));
    }
    return STATUS(wmr_set_real(instance, "fmi3SetFloat64", valueReferences, nValueReferences,
                               values));
}

NO_VARIABLES_GETTER(fmi3GetFloat32, fmi3Float32, "Float32")
NO_VARIABLES_GETTER(fmi3GetInt8, fmi3Int8, "Int8")
NO_VARIABLES_GETTER(fmi3GetUInt8, fmi3UInt8, "UInt8")
NO_VARIABLES_GETTER(fmi3GetInt16, fmi3Int16, "Int16")
NO_VARIABLES_GETTER(fmi3GetUInt16, fmi3UInt16, "UInt16")
NO_VARIABLES_GETTER(fmi3GetInt32, fmi3Int32, "Int32")
NO_VARIABLES_GETTER(fmi3GetUInt32, fmi3UInt32, "UInt32")
NO_VARIABLES_GETTER(fmi3GetInt64, fmi3Int64, "Int64")
NO_VARIABLES_GETTER(fmi3GetUInt64, fmi3UInt64, "UInt64")
NO_VARIABLES_GETTER(fmi3GetBoolean, fmi3Boolean, "Boolean")
NO_VARIABLES_GETTER(fmi3GetString, fmi3String, "String")
NO_VARIABLES_SETTER(fmi3SetFloat32, fmi3Float32, "Float32")
NO_VARIABLES_SETTER(fmi3SetInt8, fmi3Int8, "Int8")
NO_VARIABLES_SETTER(fmi3SetUInt8, fmi3UInt8, "UInt8")
NO_VARIABLES_SETTER(fmi3SetInt16, fmi3Int16, "Int16")
NO_VARIABLES_SETTER(fmi3SetUInt16, fmi3UInt16, "UInt16")
NO_VARIABLES_SETTER(fmi3SetInt32, fmi3Int32, "Int32")
NO_VARIABLES_SETTER(fmi3SetUInt32, fmi3UInt32, "UInt32")
NO_VARIABLES_SETTER(fmi3SetInt64, fmi3Int64, "Int64")
NO_VARIABLES_SETTER(fmi3SetUInt64, fmi3UInt64, "UInt64")
NO_VARIABLES_SETTER(fmi3SetBoolean, fmi3Boolean, "Boolean")
NO_VARIABLES_SETTER(fmi3SetString, fmi3String, "String")

fmi3Status fmi3GetBinary(fmi3Instance inst, const fmi3ValueReference valueReferences[],
                         size_t nValueReferences, size_t valueSizes[], fmi3Binary values[],
                         size_t nValues) {
    GET_INSTANCE(inst);
    (void)valueSizes;
    (void)values;
    (void)nValues;
    return STATUS(wmr_no_variables_of_type(instance, "fmi3GetBinary", valueReferences,
                                           nValueReferences, "Binary"));
}

fmi3Status fmi3SetBinary(fmi3Instance inst, const fmi3ValueReference valueReferences[],
                         size_t nValueReferences, const size_t valueSizes[],
                         const fmi3Binary values[], size_t nValues) {
    GET_INSTANCE(inst);
    (void)valueSizes;
    (void)values;
    (void)nValues;
    return STATUS(wmr_no_variables_of_type(instance, "fmi3SetBinary", valueReferences,
                                           nValueReferences, "Binary"));
}

fmi3Status fmi3GetClock(fmi3Instance inst, const fmi3ValueReference valueReferences[],
                        size_t nValueReferences, fmi3Clock values[]) {
    GET_INSTANCE(inst);
    (void)values;
    return STATUS(wmr_no_variables_of_type(instance, "fmi3GetClock", valueReferences,
                                           nValueReferences, "Clock"));
}

fmi3Status fmi3SetClock(fmi3Instance inst, const fmi3ValueReference valueReferences[],
                        size_t nValueReferences, const fmi3Clock values[]) {
    GET_INSTANCE(inst);
    (void)values;
    return STATUS(wmr_no_variables_of_type(instance, "fmi3SetClock", valueReferences,
                                           nValueReferences, "Clock"));
}

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance inst,
                                               fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    GET_INSTANCE(inst);
    (void)valueReference;
    (void)nDependencies;
    return STATUS(wmr_unsupported(instance, "fmi3GetNumberOfVariableDependencies"));
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance inst, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[],
                                       fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[],
                                       fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies) {
    GET_INSTANCE(inst);
    (void)dependent;
    (void)elementIndicesOfDependent;
    (void)independents;
    (void)elementIndicesOfIndependents;
    (void)dependencyKinds;
    (void)nDependencies;
    return STATUS(wmr_unsupported(instance, "fmi3GetVariableDependencies"));
}

fmi3Status fmi3GetFMUState(fmi3Instance inst, fmi3FMUState *FMUState) {
    GET_INSTANCE(inst);
    return STATUS(wmr_get_state(instance, "fmi3GetFMUState", FMUState));
}

fmi3Status fmi3SetFMUState(fmi3Instance inst, fmi3FMUState FMUState) {
    GET_INSTANCE(inst);
    return STATUS(wmr_set_state(instance, "fmi3SetFMUState", FMUState));
}

fmi3Status fmi3FreeFMUState(fmi3Instance inst, fmi3FMUState *FMUState) {
    GET_INSTANCE(inst);
    return STATUS(wmr_free_state(instance, "fmi3FreeFMUState", FMUState));
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance inst, fmi3FMUState FMUState, size_t *size) {
    GET_INSTANCE(inst);
    return STATUS(wmr_serialized_size(instance, "fmi3SerializedFMUStateSize", FMUState, size));
}

fmi3Status fmi3SerializeFMUState(fmi3Instance inst, fmi3FMUState FMUState,
                                 fmi3Byte serializedState[], size_t size) {
    GET_INSTANCE(inst);
    return STATUS(wmr_serialize_state(instance, "fmi3SerializeFMUState", FMUState,
                                      serializedState, size));
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance inst, const fmi3Byte serializedState[],
                                   size_t size, fmi3FMUState *FMUState) {
    GET_INSTANCE(inst);
    return STATUS(wmr_deserialize_state(instance, "fmi3DeserializeFMUState", serializedState,
                                        size, FMUState));
}

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance inst, const fmi3ValueReference unknowns[],
                                        size_t nUnknowns, const fmi3ValueReference knowns[],
                                        size_t nKnowns, const fmi3Float64 seed[], size_t nSeed,
                                        fmi3Float64 sensitivity[], size_t nSensitivity) {
    GET_INSTANCE(inst);
    (void)unknowns;
    (void)nUnknowns;
    (void)knowns;
    (void)nKnowns;
    (void)seed;
    (void)nSeed;
    (void)sensitivity;
    (void)nSensitivity;
    return STATUS(wmr_unsupported(instance, "fmi3GetDirectionalDerivative"));
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance inst, const fmi3ValueReference unknowns[],
                                    size_t nUnknowns, const fmi3ValueReference knowns[],
                                    size_t nKnowns, const fmi3Float64 seed[], size_t nSeed,
                                    fmi3Float64 sensitivity[], size_t nSensitivity) {
    GET_INSTANCE(inst);
    (void)unknowns;
    (void)nUnknowns;
    (void)knowns;
    (void)nKnowns;
    (void)seed;
    (void)nSeed;
    (void)sensitivity;
    (void)nSensitivity;
    return STATUS(wmr_unsupported(instance, "fmi3GetAdjointDerivative"));
}

fmi3Status fmi3EnterConfigurationMode(fmi3Instance inst) {
    GET_INSTANCE(inst);
    return STATUS(wmr_unsupported(instance, "fmi3EnterConfigurationMode"));
}

fmi3Status fmi3ExitConfigurationMode(fmi3Instance inst) {
    GET_INSTANCE(inst);
    return STATUS(wmr_unsupported(instance, "fmi3ExitConfigurationMode"));
}

fmi3Status fmi3GetIntervalDecimal(fmi3Instance inst, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, fmi3Float64 intervals[],
                                  fmi3IntervalQualifier qualifiers[]) {
    GET_INSTANCE(inst);
    (void)valueReferences;
    (void)nValueReferences;
    (void)intervals;
    (void)qualifiers;
    return STATUS(wmr_unsupported(instance, "fmi3GetIntervalDecimal"));
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance inst, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, fmi3UInt64 counters[],
                                   fmi3UInt64 resolutions[], fmi3IntervalQualifier qualifiers[]) {
    GET_INSTANCE(inst);
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    (void)qualifiers;
    return STATUS(wmr_unsupported(instance, "fmi3GetIntervalFraction"));
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance inst, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Float64 shifts[]) {
    GET_INSTANCE(inst);
    (void)valueReferences;
    (void)nValueReferences;
    (void)shifts;
    return STATUS(wmr_unsupported(instance, "fmi3GetShiftDecimal"));
}

fmi3Status fmi3GetShiftFraction(fmi3Instance inst, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt64 counters[],
                                fmi3UInt64 resolutions[]) {
    GET_INSTANCE(inst);
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    return STATUS(wmr_unsupported(instance, "fmi3GetShiftFraction"));
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance inst, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, const fmi3Float64 intervals[]) {
    GET_INSTANCE(inst);
    (void)valueReferences;
    (void)nValueReferences;
    (void)intervals;
    return STATUS(wmr_unsupported(instance, "fmi3SetIntervalDecimal"));
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance inst, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, const fmi3UInt64 counters[],
                                   const fmi3UInt64 resolutions[]) {
    GET_INSTANCE(inst);
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    return STATUS(wmr_unsupported(instance, "fmi3SetIntervalFraction"));
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance inst, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Float64 shifts[]) {
    GET_INSTANCE(inst);
    (void)valueReferences;
    (void)nValueReferences;
    (void)shifts;
    return STATUS(wmr_unsupported(instance, "fmi3SetShiftDecimal"));
}

fmi3Status fmi3SetShiftFraction(fmi3Instance inst, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt64 counters[],
                                const fmi3UInt64 resolutions[]) {
    GET_INSTANCE(inst);
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    return STATUS(wmr_unsupported(instance, "fmi3SetShiftFraction"));
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance inst) {
    GET_INSTANCE(inst);
    return STATUS(wmr_unsupported(instance, "fmi3EvaluateDiscreteStates"));
}

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance inst, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation,
                                    fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged,
                                    fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime) {
    GET_INSTANCE(inst);
    (void)discreteStatesNeedUpdate;
    (void)terminateSimulation;
    (void)nominalsOfContinuousStatesChanged;
    (void)valuesOfContinuousStatesChanged;
    (void)nextEventTimeDefined;
    (void)nextEventTime;
    return STATUS(wmr_unsupported(instance, "fmi3UpdateDiscreteStates"));
}

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance inst) {
    GET_INSTANCE(inst);
    return STATUS(wmr_unsupported(instance, "fmi3EnterContinuousTimeMode"));
}

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance inst,
                                       fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode,
                                       fmi3Boolean *terminateSimulation) {
    GET_INSTANCE(inst);
    (void)noSetFMUStatePriorToCurrentPoint;
    (void)enterEventMode;
    (void)terminateSimulation;
    return STATUS(wmr_unsupported(instance, "fmi3CompletedIntegratorStep"));
}

fmi3Status fmi3SetTime(fmi3Instance inst, fmi3Float64 time) {
    GET_INSTANCE(inst);
    (void)time;
    return STATUS(wmr_unsupported(instance, "fmi3SetTime"));
}

fmi3Status fmi3SetContinuousStates(fmi3Instance inst, const fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    GET_INSTANCE(inst);
    (void)continuousStates;
    (void)nContinuousStates;
    return STATUS(wmr_unsupported(instance, "fmi3SetContinuousStates"));
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance inst, fmi3Float64 derivatives[],
                                             size_t nContinuousStates) {
    GET_INSTANCE(inst);
    (void)derivatives;
    (void)nContinuousStates;
    return STATUS(wmr_unsupported(instance, "fmi3GetContinuousStateDerivatives"));
}

fmi3Status fmi3GetEventIndicators(fmi3Instance inst, fmi3Float64 eventIndicators[],
                                  size_t nEventIndicators) {
    GET_INSTANCE(inst);
    (void)eventIndicators;
    (void)nEventIndicators;
    return STATUS(wmr_unsupported(instance, "fmi3GetEventIndicators"));
}

fmi3Status fmi3GetContinuousStates(fmi3Instance inst, fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    GET_INSTANCE(inst);
    (void)continuousStates;
    (void)nContinuousStates;
    return STATUS(wmr_unsupported(instance, "fmi3GetContinuousStates"));
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance inst, fmi3Float64 nominals[],
                                             size_t nContinuousStates) {
    GET_INSTANCE(inst);
    (void)nominals;
    (void)nContinuousStates;
    return STATUS(wmr_unsupported(instance, "fmi3GetNominalsOfContinuousStates"));
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance inst, size_t *nEventIndicators) {
    GET_INSTANCE(inst);
    (void)nEventIndicators;
    return STATUS(wmr_unsupported(instance, "fmi3GetNumberOfEventIndicators"));
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance inst, size_t *nContinuousStates) {
    GET_INSTANCE(inst);
    (void)nContinuousStates;
    return STATUS(wmr_unsupported(instance, "fmi3GetNumberOfContinuousStates"));
}

fmi3Status fmi3EnterStepMode(fmi3Instance inst) {
    GET_INSTANCE(inst);
    /* Without event mode, fmi3ExitInitializationMode already enters step mode. */
    return STATUS(wmr_unsupported(instance, "fmi3EnterStepMode"));
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance inst, const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, const fmi3Int32 orders[],
                                    fmi3Float64 values[], size_t nValues) {
    GET_INSTANCE(inst);
    (void)valueReferences;
    (void)nValueReferences;
    (void)orders;
    (void)values;
    (void)nValues;
    return STATUS(wmr_unsupported(instance, "fmi3GetOutputDerivatives"));
}

fmi3Status fmi3DoStep(fmi3Instance inst, fmi3Float64 currentCommunicationPoint,
                      fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation,
                      fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    WmrStatus status;
    GET_INSTANCE(inst);
    (void)noSetFMUStatePriorToCurrentPoint;
    if (eventHandlingNeeded == NULL || terminateSimulation == NULL || earlyReturn == NULL
        || lastSuccessfulTime == NULL) {
        return STATUS(wmr_fail(instance, "fmi3DoStep", "an output argument pointer is NULL"));
    }
    status = wmr_do_step(instance, "fmi3DoStep", currentCommunicationPoint, communicationStepSize);
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = fmi3False;
    *earlyReturn = fmi3False;
    *lastSuccessfulTime = instance->time;
    return STATUS(status);
}

fmi3Status fmi3ActivateModelPartition(fmi3Instance inst, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    GET_INSTANCE(inst);
    (void)clockReference;
    (void)activationTime;
    return STATUS(wmr_unsupported(instance, "fmi3ActivateModelPartition"));
}
