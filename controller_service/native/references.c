/*
 * references.c - reference trajectories as flat outputs with exact derivatives to third order:
 * the paper's sinusoid, a circle, a figure-eight (lemniscate of Gerono) and timed waypoints
 * (a quintic interpolating spline, built in Python by scipy and evaluated here piece by piece).
 */
#include <math.h>

#include "wmr_control.h"

static void sinusoid(const double p[5], double t, double out[8]) {
    const double amplitude = p[0], w = p[1], speed = p[2], x0 = p[3], y0 = p[4];
    const double a_sin = amplitude * sin(w * t);
    const double aw_cos = amplitude * w * cos(w * t);
    out[0] = x0 + speed * t;
    out[1] = speed;
    out[2] = 0.0;
    out[3] = 0.0;
    out[4] = y0 + a_sin;
    out[5] = aw_cos;
    out[6] = -w * w * a_sin;
    out[7] = -w * w * aw_cos;
}

static void circle(const double p[5], double t, double out[8]) {
    const double radius = p[0], w = p[1], cx = p[2], cy = p[3], phase = p[4];
    const double angle = w * t + phase;
    const double r_cos = radius * cos(angle);
    const double r_sin = radius * sin(angle);
    const double w2 = w * w;
    out[0] = cx + r_cos;
    out[1] = -w * r_sin;
    out[2] = -w2 * r_cos;
    out[3] = w2 * w * r_sin;
    out[4] = cy + r_sin;
    out[5] = w * r_cos;
    out[6] = -w2 * r_sin;
    out[7] = -w2 * w * r_cos;
}

static void figure_eight(const double p[5], double t, double out[8]) {
    const double a = p[0], w = p[1], cx = p[2], cy = p[3];
    const double u = w * t;
    const double sin_u = sin(u), cos_u = cos(u);
    /* sin u cos u = sin(2u)/2 makes y's derivatives one-liners */
    const double sin_2u = 2.0 * sin_u * cos_u, cos_2u = cos_u * cos_u - sin_u * sin_u;
    const double w2 = w * w;
    out[0] = cx + a * sin_u;
    out[1] = a * w * cos_u;
    out[2] = -a * w2 * sin_u;
    out[3] = -a * w2 * w * cos_u;
    out[4] = cy + 0.5 * a * sin_2u;
    out[5] = a * w * cos_2u;
    out[6] = -2.0 * a * w2 * sin_2u;
    out[7] = -4.0 * a * w2 * w * cos_2u;
}

/* Value and first three derivatives of b0 + b1 s + ... + b5 s^5 by Horner's rule. */
static void quintic(const double b[6], double s, double out[4]) {
    out[0] = b[0] + s * (b[1] + s * (b[2] + s * (b[3] + s * (b[4] + s * b[5]))));
    out[1] = b[1] + s * (2.0 * b[2] + s * (3.0 * b[3] + s * (4.0 * b[4] + s * 5.0 * b[5])));
    out[2] = 2.0 * b[2] + s * (6.0 * b[3] + s * (12.0 * b[4] + s * 20.0 * b[5]));
    out[3] = 6.0 * b[3] + s * (24.0 * b[4] + s * 60.0 * b[5]);
}

static int waypoints(const WmrReference *r, double t, double out[8]) {
    size_t low = 0, high = r->n_pieces, piece;
    double s;
    if (t < r->t_start - r->tolerance || t > r->t_end + r->tolerance) {
        return WMR_OUTSIDE;
    }
    /* the last piece starting at or before t (the first, for t before it) */
    while (low < high) {
        const size_t middle = low + (high - low) / 2;
        if (t < r->starts[middle]) {
            high = middle;
        } else {
            low = middle + 1;
        }
    }
    piece = low > 0 ? low - 1 : 0;
    s = t - r->starts[piece];
    quintic(r->coefficients + 12 * piece, s, out);
    quintic(r->coefficients + 12 * piece + 6, s, out + 4);
    return WMR_OK;
}

int wmr_reference_sample(const WmrReference *reference, double t, double out[8]) {
    switch (reference->kind) {
    case WMR_SINUSOID:
        sinusoid(reference->p, t, out);
        return WMR_OK;
    case WMR_CIRCLE:
        circle(reference->p, t, out);
        return WMR_OK;
    case WMR_FIGURE_EIGHT:
        figure_eight(reference->p, t, out);
        return WMR_OK;
    default:
        return waypoints(reference, t, out);
    }
}

size_t wmr_reference_sample_steps(const WmrReference *reference, long k0, size_t n, double h, double *out) {
    size_t i;
    for (i = 0; i < n; i++) {
        /* t_k = k h with an integer k, never a running sum */
        if (wmr_reference_sample(reference, (double)(k0 + (long)i) * h, out + 8 * i) != WMR_OK) {
            return i;
        }
    }
    return n;
}
