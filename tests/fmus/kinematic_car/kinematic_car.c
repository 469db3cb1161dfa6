/*
 * kinematic_car.c - a kinematic bicycle-model car as an FMI 2.0 co-simulation FMU, written
 * by hand to the standard (with modelDescription.xml beside it), independently of wmr-cosim's
 * plant_fmu build: its own names (px py yaw steer / speed steering_rate / wheelbase ...), its
 * own value references, and one RK4 step per communication step. The tests compile it with
 * gcc against fmpy's FMI 2 headers and zip it; the bench must run it through a [plant] mapping.
 *
 *   px' = cos(yaw) speed,  py' = sin(yaw) speed,  yaw' = tan(steer) / wheelbase speed,
 *   steer' = steering_rate,  steer clamped to [-steer_max, steer_max] after each step.
 *
 * For the tests of a run's end, a build may plant a fault from communication point FAULT_AT (s)
 * on: FAULT_KIND 1 refuses fmi2DoStep, 2 steps px to NaN (a diverged state the FMU does not see).
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#define GUID "{kinematic-car-7d1e4b0a}"

enum { VR_PX = 100, VR_PY, VR_YAW, VR_STEER, VR_CURVATURE };
enum { VR_SPEED = 200, VR_STEERING_RATE };
enum { VR_WHEELBASE = 300, VR_STEER_MAX, VR_PX0, VR_PY0, VR_YAW0, VR_STEER0 };
enum { VR_SUBSTEPS = 400 };

typedef enum { INSTANTIATED, INITIALIZING, STEPPING, TERMINATED, FAILED } Mode;

typedef struct {
    fmi2CallbackFunctions cb;
    char name[64];
    Mode mode;
    double time;
    double q[4];            /* px, py, yaw, steer */
    double speed, steering_rate;
    double wheelbase, steer_max, q0[4];
    int substeps;
} Car;

static fmi2Status fail(Car *car, const char *function, const char *message) {
    car->cb.logger(car->cb.componentEnvironment, car->name, fmi2Error, "logStatusError", "%s: %s",
                   function, message);
    car->mode = FAILED;
    return fmi2Error;
}

static double *real_slot(Car *car, fmi2ValueReference vr, int for_set) {
    switch (vr) {
    case VR_PX: case VR_PY: case VR_YAW: case VR_STEER: return for_set ? NULL : &car->q[vr - VR_PX];
    case VR_SPEED: return &car->speed;
    case VR_STEERING_RATE: return &car->steering_rate;
    case VR_WHEELBASE: return (for_set && car->mode == STEPPING) ? NULL : &car->wheelbase;
    case VR_STEER_MAX: return (for_set && car->mode == STEPPING) ? NULL : &car->steer_max;
    case VR_PX0: case VR_PY0: case VR_YAW0: case VR_STEER0:
        return (for_set && car->mode == STEPPING) ? NULL : &car->q0[vr - VR_PX0];
    }
    return NULL;
}

static void f(const Car *car, const double q[4], double dq[4]) {
    dq[0] = cos(q[2]) * car->speed;
    dq[1] = sin(q[2]) * car->speed;
    dq[2] = tan(q[3]) / car->wheelbase * car->speed;
    dq[3] = car->steering_rate;
}

static void rk4(Car *car, double h) {
    double k1[4], k2[4], k3[4], k4[4], s[4];
    int i;
    f(car, car->q, k1);
    for (i = 0; i < 4; i++) s[i] = car->q[i] + 0.5 * h * k1[i];
    f(car, s, k2);
    for (i = 0; i < 4; i++) s[i] = car->q[i] + 0.5 * h * k2[i];
    f(car, s, k3);
    for (i = 0; i < 4; i++) s[i] = car->q[i] + h * k3[i];
    f(car, s, k4);
    for (i = 0; i < 4; i++) car->q[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    if (car->q[3] > car->steer_max) car->q[3] = car->steer_max;
    if (car->q[3] < -car->steer_max) car->q[3] = -car->steer_max;
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String location,
                              const fmi2CallbackFunctions *cb, fmi2Boolean visible, fmi2Boolean logging) {
    Car *car;
    (void)location; (void)visible; (void)logging;
    if (cb == NULL || cb->logger == NULL) return NULL;
    if (type != fmi2CoSimulation || guid == NULL || strcmp(guid, GUID) != 0) {
        cb->logger(cb->componentEnvironment, name, fmi2Error, "logStatusError",
                   "fmi2Instantiate: expected a co-simulation instance with guid %s", GUID);
        return NULL;
    }
    car = (Car *)calloc(1, sizeof(Car));
    if (car == NULL) return NULL;
    car->cb = *cb;
    snprintf(car->name, sizeof(car->name), "%s", name ? name : "");
    car->mode = INSTANTIATED;
    car->wheelbase = 1.0;
    car->steer_max = 1.45;
    car->substeps = 1;
    return car;
}

void fmi2FreeInstance(fmi2Component c) { free(c); }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cats[]) {
    (void)c; (void)on; (void)n; (void)cats;
    return fmi2OK;
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDef, fmi2Real tol, fmi2Real start,
                               fmi2Boolean stopDef, fmi2Real stop) {
    Car *car = (Car *)c;
    (void)tolDef; (void)tol; (void)stopDef; (void)stop;
    if (car->mode != INSTANTIATED) return fail(car, "fmi2SetupExperiment", "expected mode Instantiated");
    car->time = start;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    Car *car = (Car *)c;
    if (car->mode != INSTANTIATED) return fail(car, "fmi2EnterInitializationMode", "expected mode Instantiated");
    car->mode = INITIALIZING;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Car *car = (Car *)c;
    if (car->mode != INITIALIZING) return fail(car, "fmi2ExitInitializationMode", "expected mode Initialization");
    if (!(car->wheelbase > 0.0)) return fail(car, "fmi2ExitInitializationMode", "wheelbase must be > 0");
    if (car->substeps < 1) return fail(car, "fmi2ExitInitializationMode", "substeps must be >= 1");
    memcpy(car->q, car->q0, sizeof(car->q));
    car->mode = STEPPING;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) { ((Car *)c)->mode = TERMINATED; return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) { ((Car *)c)->mode = INSTANTIATED; return fmi2OK; }

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    Car *car = (Car *)c;
    size_t i;
    for (i = 0; i < n; i++) {
        double *slot;
        if (car->mode != STEPPING && vr[i] >= VR_PX && vr[i] <= VR_STEER) {
            v[i] = car->q0[vr[i] - VR_PX];   /* before initialization the outputs are the start pose */
            continue;
        }
        if (vr[i] == VR_CURVATURE) { v[i] = tan(car->q[3]) / car->wheelbase; continue; }
        slot = real_slot(car, vr[i], 0);
        if (slot == NULL) return fail(car, "fmi2GetReal", "unknown value reference");
        v[i] = *slot;
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
    Car *car = (Car *)c;
    size_t i;
    if (car->mode == FAILED || car->mode == TERMINATED) return fail(car, "fmi2SetReal", "wrong mode");
    for (i = 0; i < n; i++) {
        double *slot = real_slot(car, vr[i], 1);
        if (slot == NULL) return fail(car, "fmi2SetReal", "value reference cannot be set now");
        if (!isfinite(v[i])) return fail(car, "fmi2SetReal", "value is not finite");
        *slot = v[i];
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) {
    Car *car = (Car *)c;
    size_t i;
    for (i = 0; i < n; i++) {
        if (vr[i] != VR_SUBSTEPS) return fail(car, "fmi2GetInteger", "unknown value reference");
        v[i] = car->substeps;
    }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]) {
    Car *car = (Car *)c;
    size_t i;
    for (i = 0; i < n; i++) {
        if (vr[i] != VR_SUBSTEPS || car->mode == STEPPING) return fail(car, "fmi2SetInteger", "cannot set");
        car->substeps = v[i];
    }
    return fmi2OK;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noPrior) {
    Car *car = (Car *)c;
    int j;
    (void)noPrior;
    if (car->mode != STEPPING) return fail(car, "fmi2DoStep", "expected mode StepMode");
    if (fabs(t - car->time) > 1e-9 * fmax(1.0, fabs(t))) return fail(car, "fmi2DoStep", "wrong communication point");
    if (!(h > 0.0)) return fail(car, "fmi2DoStep", "communicationStepSize must be > 0");
#ifdef FAULT_AT
    if (t >= FAULT_AT && FAULT_KIND == 1) return fail(car, "fmi2DoStep", "the planted fault at FAULT_AT");
#endif
    for (j = 0; j < car->substeps; j++) rk4(car, h / car->substeps);
#ifdef FAULT_AT
    if (t >= FAULT_AT && FAULT_KIND == 2) car->q[0] = NAN;
#endif
    car->time = t + h;
    return fmi2OK;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    Car *car = (Car *)c;
    if (s != fmi2LastSuccessfulTime) return fail(car, "fmi2GetRealStatus", "not supported");
    *value = car->time;
    return fmi2OK;
}

/* Everything else this FMU does not support: it says so and fails. */
#define UNSUPPORTED(name, ...) \
    fmi2Status name(fmi2Component c, __VA_ARGS__) { return fail((Car *)c, #name, "not supported"); }

UNSUPPORTED(fmi2GetBoolean, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[])
UNSUPPORTED(fmi2GetString, const fmi2ValueReference vr[], size_t n, fmi2String v[])
UNSUPPORTED(fmi2SetBoolean, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[])
UNSUPPORTED(fmi2SetString, const fmi2ValueReference vr[], size_t n, const fmi2String v[])
UNSUPPORTED(fmi2GetFMUstate, fmi2FMUstate *s)
UNSUPPORTED(fmi2SetFMUstate, fmi2FMUstate s)
UNSUPPORTED(fmi2FreeFMUstate, fmi2FMUstate *s)
UNSUPPORTED(fmi2SerializedFMUstateSize, fmi2FMUstate s, size_t *size)
UNSUPPORTED(fmi2SerializeFMUstate, fmi2FMUstate s, fmi2Byte b[], size_t size)
UNSUPPORTED(fmi2DeSerializeFMUstate, const fmi2Byte b[], size_t size, fmi2FMUstate *s)
UNSUPPORTED(fmi2GetDirectionalDerivative, const fmi2ValueReference u[], size_t nu,
            const fmi2ValueReference k[], size_t nk, const fmi2Real dk[], fmi2Real du[])
UNSUPPORTED(fmi2SetRealInputDerivatives, const fmi2ValueReference vr[], size_t n,
            const fmi2Integer order[], const fmi2Real v[])
UNSUPPORTED(fmi2GetRealOutputDerivatives, const fmi2ValueReference vr[], size_t n,
            const fmi2Integer order[], fmi2Real v[])
UNSUPPORTED(fmi2GetStatus, const fmi2StatusKind s, fmi2Status *v)
UNSUPPORTED(fmi2GetIntegerStatus, const fmi2StatusKind s, fmi2Integer *v)
UNSUPPORTED(fmi2GetBooleanStatus, const fmi2StatusKind s, fmi2Boolean *v)
UNSUPPORTED(fmi2GetStringStatus, const fmi2StatusKind s, fmi2String *v)

fmi2Status fmi2CancelStep(fmi2Component c) { return fail((Car *)c, "fmi2CancelStep", "not supported"); }
