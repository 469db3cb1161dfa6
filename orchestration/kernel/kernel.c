/*
 * kernel.c - the in-process lockstep loop in C: a block of steps of a run whose law is one of
 * the bench's own (controller_service/native) and whose plant is an FMU loaded by fmpy.
 *
 * Per step k, exactly as orchestration/loops.py's lockstep_steps does it: the plant's outputs
 * q_k, d_k; the measurement q_k + n_k (the run's own noise samples, handed in per block); the
 * reference r(t_k) at t_k = k h; the law's command (with coupling "jacobi": the measurement
 * and the command one step old); the raw row of the recorder; then the FMU's set, doStep,
 * get through the very functions fmpy bound. The same operations on the same doubles give
 * the same bits as the Python loop; any step that would end the run (a state or command not
 * finite, a refused FMU call, a law error) stops the block there, and the Python loop takes
 * that step over, so it ends the run as it always has.
 */
#define _POSIX_C_SOURCE 199309L /* clock_gettime under -std=c99 */
#include <math.h>
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>
#include <time.h>

#define RAW_WIDTH 33 /* q 4, q_meas 4, ref 8, v 2, d 4, diagnostics 10, rtt 1 */

typedef int (*Fmi2SetReal)(void *, const unsigned int *, size_t, const double *);
typedef int (*Fmi2DoStep)(void *, double, double, int);
typedef int (*Fmi2GetReal)(void *, const unsigned int *, size_t, double *);
typedef int (*Fmi3SetFloat64)(void *, const uint32_t *, size_t, const double *, size_t);
typedef int (*Fmi3DoStep)(void *, double, double, bool, bool *, bool *, bool *, double *);
typedef int (*Fmi3GetFloat64)(void *, const uint32_t *, size_t, double *, size_t);
/* the laws' and references' signatures of controller_service/native/wmr_control.h */
typedef int (*LawStep)(void *state, const void *gains, const void *geometry, double h, const double q[4],
                       const double ref[8], double v[2], double diag[10]);
typedef int (*ReferenceSample)(const void *reference, double t, double out[8]);

typedef struct {
    /* the plant */
    int fmi;
    void *component;
    void *set_real, *do_step, *get_real;
    unsigned int command_refs[2];
    unsigned int d_ext_refs[4];
    int n_d_ext; /* mapped d*_ext inputs, channels d_ext_channel[0..n-1] */
    int d_ext_channel[4];
    unsigned int output_refs[8];
    int n_outputs;        /* the FMU's outputs among q, d (8, or 4 plus those d it has) */
    int output_slots[8];  /* out[i] = fmu_out[slot], or d_ext_last[-1 - slot] for a d the FMU lacks */
    double fmu_out[8];
    double out[8];        /* the plant's outputs now: q, d */
    double d_ext_last[4]; /* the d_ext the FMU holds, sent only when it changes */
    int d_ext_known;
    /* the law and the reference */
    void *law_step, *law_state;
    const void *law_gains, *law_geometry;
    double h;
    void *sample;
    const void *reference;
    /* the loop */
    int jacobi, add_noise;
    int have_sensed;
    double sensed[4], held[2];
    /* where a block stopped: 0 ok, 1 a state not finite, 2 the law refused, 3 a command not
       finite, 4 the reference refused t_k, 5 an FMU call refused (fmi_call 0 set, 1 doStep,
       2 get, 3 set d_ext; fmi_status) */
    int stop, fmi_call, fmi_status;
    double last_v[2]; /* the command that was not finite (stop 3) */
} Kernel;

static int64_t now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static int set_values(Kernel *kn, const unsigned int *refs, size_t n, const double *values) {
    if (kn->fmi == 2) {
        return ((Fmi2SetReal)kn->set_real)(kn->component, refs, n, values);
    }
    return ((Fmi3SetFloat64)kn->set_real)(kn->component, (const uint32_t *)refs, n, values, n);
}

/* set v (and d_ext when it changed), doStep over [k h, (k+1) h), get the outputs */
static int plant_step(Kernel *kn, long k, const double v[2], const double *d_ext) {
    int status, i;
    status = set_values(kn, kn->command_refs, 2, v);
    if (status > 1) {
        kn->fmi_call = 0;
        return status;
    }
    if (d_ext != NULL && (!kn->d_ext_known || memcmp(d_ext, kn->d_ext_last, sizeof(kn->d_ext_last)) != 0)) {
        double values[4];
        for (i = 0; i < kn->n_d_ext; i++) {
            values[i] = d_ext[kn->d_ext_channel[i]];
        }
        if (kn->n_d_ext > 0) {
            status = set_values(kn, kn->d_ext_refs, (size_t)kn->n_d_ext, values);
            if (status > 1) {
                kn->fmi_call = 3;
                return status;
            }
        }
        memcpy(kn->d_ext_last, d_ext, sizeof(kn->d_ext_last));
        kn->d_ext_known = 1;
    }
    if (kn->fmi == 2) {
        status = ((Fmi2DoStep)kn->do_step)(kn->component, (double)k * kn->h, kn->h, 1);
    } else {
        bool event = false, terminate = false, early = false;
        double last = 0.0;
        status = ((Fmi3DoStep)kn->do_step)(kn->component, (double)k * kn->h, kn->h, true, &event, &terminate, &early,
                                           &last);
    }
    if (status > 1) {
        kn->fmi_call = 1;
        return status;
    }
    if (kn->fmi == 2) {
        status = ((Fmi2GetReal)kn->get_real)(kn->component, kn->output_refs, (size_t)kn->n_outputs, kn->fmu_out);
    } else {
        status = ((Fmi3GetFloat64)kn->get_real)(kn->component, (const uint32_t *)kn->output_refs,
                                                (size_t)kn->n_outputs, kn->fmu_out, (size_t)kn->n_outputs);
    }
    if (status > 1) {
        kn->fmi_call = 2;
        return status;
    }
    for (i = 0; i < 8; i++) {
        const int slot = kn->output_slots[i];
        kn->out[i] = slot >= 0 ? kn->fmu_out[slot] : kn->d_ext_last[-1 - slot];
    }
    return status;
}

/*
 * Steps k0 .. k0 + n - 1: noise[4 i + c] is n_{k0+i} (unused without add_noise), d_ext the
 * per-step d*_ext (NULL: none), raw the recorder's rows. Returns the number of rows written;
 * kn->stop says why it is fewer than n. A stop before a row is written (1..4) leaves the law's
 * and the loop's state as they were before that step; an FMU refusal (5) comes after its row.
 */
size_t wmr_kernel_steps(Kernel *kn, long k0, size_t n, const double *noise, const double *d_ext, double *raw) {
    size_t i;
    int c;
    kn->stop = 0;
    for (i = 0; i < n; i++) {
        const long k = k0 + (long)i;
        double *row = raw + RAW_WIDTH * i;
        double qm[4], given[4], ref[8], v[2], applied[2], diag[10];
        int64_t started;
        int status;
        if (!(isfinite(kn->out[0]) && isfinite(kn->out[1]))) {
            kn->stop = 1;
            return i;
        }
        for (c = 0; c < 4; c++) {
            qm[c] = kn->add_noise ? kn->out[c] + noise[4 * i + c] : kn->out[c];
        }
        if (((ReferenceSample)kn->sample)(kn->reference, (double)k * kn->h, ref) != 0) {
            kn->stop = 4;
            return i;
        }
        memcpy(given, (kn->jacobi && kn->have_sensed) ? kn->sensed : qm, sizeof(given));
        started = now_ns();
        if (((LawStep)kn->law_step)(kn->law_state, kn->law_gains, kn->law_geometry, kn->h, given, ref, v, diag) != 0) {
            kn->stop = 2;
            return i;
        }
        if (!(isfinite(v[0]) && isfinite(v[1]))) {
            kn->stop = 3; /* after the law's step, as the Python loop checks it */
            memcpy(kn->last_v, v, sizeof(v));
            return i;
        }
        memcpy(applied, v, sizeof(v));
        if (kn->jacobi) {
            memcpy(applied, kn->held, sizeof(applied));
            memcpy(kn->held, v, sizeof(v));
            memcpy(kn->sensed, qm, sizeof(qm));
            kn->have_sensed = 1;
        }
        memcpy(row, kn->out, 4 * sizeof(double));
        memcpy(row + 4, given, 4 * sizeof(double));
        memcpy(row + 8, ref, 8 * sizeof(double));
        row[16] = applied[0];
        row[17] = applied[1];
        memcpy(row + 18, kn->out + 4, 4 * sizeof(double));
        memcpy(row + 22, diag, 10 * sizeof(double));
        row[32] = (double)(now_ns() - started) * 1e-3;
        status = plant_step(kn, k, applied, d_ext != NULL ? d_ext + 4 * i : NULL);
        if (status > 1) {
            kn->stop = 5;
            kn->fmi_status = status;
            return i + 1;
        }
    }
    return n;
}

size_t wmr_kernel_size(void) { return sizeof(Kernel); }
