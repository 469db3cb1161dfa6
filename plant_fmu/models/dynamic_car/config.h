/*
 * config.h - the variables of the dynamic_car model: a car-like robot with
 * first-order lags on the drive speed and the steering rate and a lateral
 * tyre slip (docs/plant.md, "The dynamic_car model").
 *
 * The single source of truth for the variables, as in models/wmr/config.h:
 * the C code derives its value references and start values from it and
 * plant_fmu/build.py writes modelDescription.xml from it.
 *
 * X(valueReference, name, causality, unit, start, description)
 */
#ifndef MODEL_CONFIG_H
#define MODEL_CONFIG_H

#define MODEL_NAME "DynamicCar"
/* Bump when the variable table or the model equations change meaning. */
#define INSTANTIATION_TOKEN "{b3c1d7e2-6f4a-4e58-8d29-7a0c5e91f364}"

#define MODEL_VARIABLES(X) \
    X( 0, time,     INDEPENDENT, "s",     0.0, "Simulation time") \
    X( 1, v1,       INPUT,       "m/s",   0.0, "Commanded drive speed of the rear axle (held over the step)") \
    X( 2, v2,       INPUT,       "rad/s", 0.0, "Commanded steering rate (held over the step)") \
    X( 3, d1_ext,   INPUT,       "m/s",   0.0, "External disturbance added to xdot (held over the step)") \
    X( 4, d2_ext,   INPUT,       "m/s",   0.0, "External disturbance added to ydot (held over the step)") \
    X( 5, d3_ext,   INPUT,       "rad/s", 0.0, "External disturbance added to thetadot (held over the step)") \
    X( 6, d4_ext,   INPUT,       "rad/s", 0.0, "External disturbance added to phidot (held over the step)") \
    X( 7, x,        OUTPUT,      "m",     0.0, "Rear-axle position, x") \
    X( 8, y,        OUTPUT,      "m",     0.0, "Rear-axle position, y") \
    X( 9, theta,    OUTPUT,      "rad",   0.0, "Heading angle") \
    X(10, phi,      OUTPUT,      "rad",   0.0, "Steering angle") \
    X(11, speed,    OUTPUT,      "m/s",   0.0, "Actual drive speed u (lags v1 with tau_v)") \
    X(12, steering_rate, OUTPUT, "rad/s", 0.0, "Actual steering rate w (lags v2 with tau_w)") \
    X(13, slip,     OUTPUT,      "m/s",   0.0, "Lateral slip velocity of the rear axle, body frame, positive to the left") \
    X(14, l,        PARAMETER,   "m",     0.5, "Wheelbase (> 0)") \
    X(15, phi_max,  PARAMETER,   "rad",   1.45, "Steering hard stop, phi is clamped to [-phi_max, phi_max] (0 < phi_max < pi/2)") \
    X(16, x0,       PARAMETER,   "m",     -2.0, "Initial x") \
    X(17, y0,       PARAMETER,   "m",     -1.0, "Initial y") \
    X(18, theta0,   PARAMETER,   "rad",   1.2626272556789118, "Initial heading, atan(pi)") \
    X(19, phi0,     PARAMETER,   "rad",   0.0, "Initial steering angle (|phi0| <= phi_max)") \
    X(20, tau_v,    PARAMETER,   "s",     0.05, "Time constant of the drive: tau_v du/dt = v1 - u (>= h_int)") \
    X(21, tau_w,    PARAMETER,   "s",     0.05, "Time constant of the steering actuator: tau_w dw/dt = v2 - w (>= h_int)") \
    X(22, k_slip,   PARAMETER,   "s2/m",  0.01, "Slip coefficient m/C_alpha: steady lateral slip = -k_slip u^2 r (>= 0)") \
    X(23, tau_slip, PARAMETER,   "s",     0.1, "Relaxation time of the lateral slip (>= h_int)") \
    X(24, h_int,    PARAMETER,   "s",     1e-3, "Internal RK4 step; communication steps must be whole multiples of it (> 0)")

/* Causality codes used in the table above. */
#define CAUSALITY_INDEPENDENT 0
#define CAUSALITY_PARAMETER   1
#define CAUSALITY_INPUT       2
#define CAUSALITY_OUTPUT      3

#define VR_ENUM_ENTRY(vr, name, causality, unit, start, description) VR_##name = vr,
enum ValueReference { MODEL_VARIABLES(VR_ENUM_ENTRY) N_VARIABLES };
#undef VR_ENUM_ENTRY

#endif /* MODEL_CONFIG_H */
