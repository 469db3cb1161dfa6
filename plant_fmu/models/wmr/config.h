/*
 * config.h - the variables of the WMR model (kinematic car-like robot).
 *
 * This table is the single source of truth for the variables: the C code
 * derives its value-reference enum and start values from it, and the Python
 * build script (plant_fmu/build.py) parses it to write modelDescription.xml.
 * Keep one X(...) entry per line and the value references contiguous from 0.
 *
 * X(valueReference, name, causality, unit, start, description)
 */
#ifndef MODEL_CONFIG_H
#define MODEL_CONFIG_H

#define MODEL_NAME "WMR"
/* Bump when the variable table or the model equations change meaning. */
#define INSTANTIATION_TOKEN "{5e0f6a1c-3b7d-4f2a-9c85-2d64b1e7a903}"

#define MODEL_VARIABLES(X) \
    X( 0, time,     INDEPENDENT, "s",     0.0, "Simulation time") \
    X( 1, v1,       INPUT,       "m/s",   0.0, "Linear velocity of the rear axle (held over the step)") \
    X( 2, v2,       INPUT,       "rad/s", 0.0, "Steering rate (held over the step)") \
    X( 3, d1_ext,   INPUT,       "m/s",   0.0, "External disturbance added to d1 (held over the step)") \
    X( 4, d2_ext,   INPUT,       "m/s",   0.0, "External disturbance added to d2 (held over the step)") \
    X( 5, d3_ext,   INPUT,       "rad/s", 0.0, "External disturbance added to d3 (held over the step)") \
    X( 6, d4_ext,   INPUT,       "rad/s", 0.0, "External disturbance added to d4 (held over the step)") \
    X( 7, x,        OUTPUT,      "m",     0.0, "Rear-axle position, x") \
    X( 8, y,        OUTPUT,      "m",     0.0, "Rear-axle position, y") \
    X( 9, theta,    OUTPUT,      "rad",   0.0, "Heading angle") \
    X(10, phi,      OUTPUT,      "rad",   0.0, "Steering angle") \
    X(11, d1,       OUTPUT,      "m/s",   0.0, "Disturbance on xdot in force now (including d1_ext)") \
    X(12, d2,       OUTPUT,      "m/s",   0.0, "Disturbance on ydot in force now (including d2_ext)") \
    X(13, d3,       OUTPUT,      "rad/s", 0.0, "Disturbance on thetadot in force now (including d3_ext)") \
    X(14, d4,       OUTPUT,      "rad/s", 0.0, "Disturbance on phidot in force now (including d4_ext)") \
    X(15, l,        PARAMETER,   "m",     0.5, "Wheelbase (> 0)") \
    X(16, phi_max,  PARAMETER,   "rad",   1.45, "Steering hard stop, phi is clamped to [-phi_max, phi_max] (0 < phi_max < pi/2)") \
    X(17, x0,       PARAMETER,   "m",     -2.0, "Initial x") \
    X(18, y0,       PARAMETER,   "m",     -1.0, "Initial y") \
    X(19, theta0,   PARAMETER,   "rad",   1.2626272556789118, "Initial heading, atan(pi)") \
    X(20, phi0,     PARAMETER,   "rad",   0.0, "Initial steering angle (|phi0| <= phi_max)") \
    X(21, h_int,    PARAMETER,   "s",     1e-3, "Internal RK4 step; communication steps must be whole multiples of it (> 0)") \
    X(22, d1_bias,  PARAMETER,   "m/s",   0.0, "d1 = d1_bias + d1_amp*sin(d1_omega*t + d1_phase) + d1_ext") \
    X(23, d1_amp,   PARAMETER,   "m/s",   0.0, "Amplitude of the sinusoid in d1") \
    X(24, d1_omega, PARAMETER,   "rad/s", 0.0, "Angular frequency of the sinusoid in d1") \
    X(25, d1_phase, PARAMETER,   "rad",   0.0, "Phase of the sinusoid in d1") \
    X(26, d2_bias,  PARAMETER,   "m/s",   0.0, "d2 = d2_bias + d2_amp*sin(d2_omega*t + d2_phase) + d2_ext") \
    X(27, d2_amp,   PARAMETER,   "m/s",   0.0, "Amplitude of the sinusoid in d2") \
    X(28, d2_omega, PARAMETER,   "rad/s", 0.0, "Angular frequency of the sinusoid in d2") \
    X(29, d2_phase, PARAMETER,   "rad",   0.0, "Phase of the sinusoid in d2") \
    X(30, d3_bias,  PARAMETER,   "rad/s", 0.0, "d3 = d3_bias + d3_amp*sin(d3_omega*t + d3_phase) + d3_ext") \
    X(31, d3_amp,   PARAMETER,   "rad/s", 0.0, "Amplitude of the sinusoid in d3") \
    X(32, d3_omega, PARAMETER,   "rad/s", 0.0, "Angular frequency of the sinusoid in d3") \
    X(33, d3_phase, PARAMETER,   "rad",   0.0, "Phase of the sinusoid in d3") \
    X(34, d4_bias,  PARAMETER,   "rad/s", 0.0, "d4 = d4_bias + d4_amp*sin(d4_omega*t + d4_phase) + d4_ext") \
    X(35, d4_amp,   PARAMETER,   "rad/s", 0.0, "Amplitude of the sinusoid in d4") \
    X(36, d4_omega, PARAMETER,   "rad/s", 0.0, "Angular frequency of the sinusoid in d4") \
    X(37, d4_phase, PARAMETER,   "rad",   0.0, "Phase of the sinusoid in d4")

/* Causality codes used in the table above. */
#define CAUSALITY_INDEPENDENT 0
#define CAUSALITY_PARAMETER   1
#define CAUSALITY_INPUT       2
#define CAUSALITY_OUTPUT      3

#define VR_ENUM_ENTRY(vr, name, causality, unit, start, description) VR_##name = vr,
enum ValueReference { MODEL_VARIABLES(VR_ENUM_ENTRY) N_VARIABLES };
#undef VR_ENUM_ENTRY

#endif /* MODEL_CONFIG_H */
