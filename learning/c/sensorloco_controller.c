/* sensorloco_controller.c: see sensorloco_controller.h. Compile with a C99 compiler,
 * e.g. cc -O3 -std=c99 -c sensorloco_controller.c (learning.export_c builds and tests it
 * against the numpy export). */
#define _POSIX_C_SOURCE 199309L
#include "sensorloco_controller.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define MAX_LAYERS 16
#define MEAS SLC_MEAS_DIM
/* the part of the state the sensors measure: state[8:35] = meas[3:30] */
#define MEASURED_STATE 8
#define MEASURED_MEAS 3
#define N_MEASURED 27

struct slc_controller {
    int kind, space, n_hist, pool, measured, phase[2];
    float kp, kd, kp_track, kd_track, limit;
    int n_layers[2];
    int dims[2][MAX_LAYERS + 1];
    const float *w[2][MAX_LAYERS]; /* into params: (dims[j] + 1) x dims[j + 1] */
    float *params;
    float *x0, *x1;       /* [history, phase input], [first stage's output, phase input] */
    float *h[2];          /* two hidden buffers of the widest layer */
    float *out;           /* the second stage's output (the action) */
    double *ring, *sums, *leaving; /* pooled history: ring of n_hist * pool rows */
    int head, first;
    long since, resum_every;
};

/* y = [x, 1] W: the bias row first, then one axpy per nonzero input (a ReLU's zeros
 * add nothing, exactly), so the inner loop runs over the outputs and vectorizes. */
static void affine(const float *restrict x, int n_in, const float *restrict w, int n_out,
                   float *restrict y) {
    memcpy(y, w + (size_t)n_in * n_out, (size_t)n_out * sizeof(float));
    for (int i = 0; i < n_in; ++i) {
        const float xi = x[i];
        if (xi == 0.0f) continue;
        const float *restrict wi = w + (size_t)i * n_out;
        for (int j = 0; j < n_out; ++j) y[j] += xi * wi[j];
    }
}

static void relu(float *x, int n) {
    for (int i = 0; i < n; ++i) x[i] = x[i] > 0.0f ? x[i] : 0.0f;
}

/* x (width dims[0]) -> ReLU layers -> the affine last layer into out */
static void chain(slc_controller *c, int s, const float *x, float *out) {
    const int L = c->n_layers[s];
    for (int j = 0; j < L; ++j) {
        float *y = (j == L - 1) ? out : c->h[j & 1];
        affine(x, c->dims[s][j], c->w[s][j], c->dims[s][j + 1], y);
        if (j < L - 1) relu(y, c->dims[s][j + 1]);
        x = y;
    }
}

slc_controller *slc_create(const int32_t *ints, const float *floats, const float *weights) {
    if (ints[0] != SLC_VERSION) return NULL;
    slc_controller *c = calloc(1, sizeof *c);
    if (!c) return NULL;
    c->kind = ints[1], c->space = ints[2], c->n_hist = ints[3], c->pool = ints[4];
    c->measured = ints[5], c->n_layers[0] = ints[6], c->n_layers[1] = ints[7];
    c->phase[0] = ints[8], c->phase[1] = ints[9];
    c->kp = floats[0], c->kd = floats[1], c->kp_track = floats[2], c->kd_track = floats[3];
    c->limit = floats[4];
    const int32_t *d = ints + 10;
    size_t n_params = 0;
    int widest = 0, ok = c->kind >= 0 && c->kind <= 1 && c->space >= 0 && c->space <= 2
                         && c->n_hist >= 1 && c->pool >= 1 && c->phase[0] >= 1
                         && c->phase[0] <= 2 && c->phase[1] >= 1 && c->phase[1] <= 2;
    for (int s = 0; s < 2 && ok; ++s) {
        ok = c->n_layers[s] >= 1 && c->n_layers[s] <= MAX_LAYERS;
        for (int j = 0; ok && j <= c->n_layers[s]; ++j) {
            c->dims[s][j] = *d++;
            ok = c->dims[s][j] >= 1;
            if (ok && j > 0) {
                n_params += (size_t)(c->dims[s][j - 1] + 1) * c->dims[s][j];
                if (c->dims[s][j] > widest) widest = c->dims[s][j];
            }
        }
    }
    const int n_act = c->space == 2 ? 3 * SLC_N_JOINTS : SLC_N_JOINTS;
    ok = ok && c->dims[0][0] == c->n_hist * MEAS + c->phase[0]
         && c->dims[1][0] == c->dims[0][c->n_layers[0]] + c->phase[1]
         && c->dims[1][c->n_layers[1]] == n_act
         && (!(c->kind == 0 && c->measured) || c->dims[0][c->n_layers[0]] >= 35);
    const size_t L = (size_t)c->n_hist * c->pool;
    if (ok) {
        c->params = malloc(n_params * sizeof(float));
        c->x0 = calloc((size_t)c->dims[0][0], sizeof(float));
        c->x1 = calloc((size_t)c->dims[1][0], sizeof(float));
        c->h[0] = calloc((size_t)widest, sizeof(float));
        c->h[1] = calloc((size_t)widest, sizeof(float));
        c->out = calloc((size_t)n_act, sizeof(float));
        if (c->pool > 1) {
            c->ring = calloc(L * MEAS, sizeof(double));
            c->sums = calloc((size_t)c->n_hist * MEAS, sizeof(double));
            c->leaving = calloc((size_t)c->n_hist * MEAS, sizeof(double));
        }
        ok = c->params && c->x0 && c->x1 && c->h[0] && c->h[1] && c->out
             && (c->pool == 1 || (c->ring && c->sums && c->leaving));
    }
    if (!ok) {
        slc_free(c);
        return NULL;
    }
    memcpy(c->params, weights, n_params * sizeof(float));
    const float *p = c->params;
    for (int s = 0; s < 2; ++s)
        for (int j = 0; j < c->n_layers[s]; ++j) {
            c->w[s][j] = p;
            p += (size_t)(c->dims[s][j] + 1) * c->dims[s][j + 1];
        }
    c->resum_every = 100000;
    c->first = 1;
    return c;
}

void slc_free(slc_controller *c) {
    if (!c) return;
    free(c->params), free(c->x0), free(c->x1), free(c->h[0]), free(c->h[1]), free(c->out);
    free(c->ring), free(c->sums), free(c->leaving);
    free(c);
}

void slc_reset(slc_controller *c) { c->first = 1; }

void slc_set_resum_every(slc_controller *c, long n) { c->resum_every = n > 0 ? n : 1; }

/* The pooled history slides by one measurement: block j loses its oldest sample
 * (logical index j P of the ring, oldest first) and gains the next block's oldest
 * ((j + 1) P; the new measurement for the last block); the block means go to x0. */
static void push_pooled(slc_controller *c, const float *meas) {
    const int n = c->n_hist, P = c->pool, L = n * P;
    double *ring = c->ring, *sums = c->sums;
    if (c->first || c->since >= c->resum_every) {
        if (c->first) {
            for (int r = 0; r < L; ++r)
                for (int k = 0; k < MEAS; ++k) ring[r * MEAS + k] = meas[k];
            c->head = 0, c->first = 0;
        }
        for (int j = 0; j < n; ++j) /* exact sums, oldest first (bounds the round-off) */
            for (int k = 0; k < MEAS; ++k) {
                double s = 0.0;
                for (int i = 0; i < P; ++i) s += ring[((c->head + j * P + i) % L) * MEAS + k];
                sums[j * MEAS + k] = s;
            }
        c->since = 0;
    }
    const int h = c->head;
    for (int j = 0; j < n; ++j)
        memcpy(c->leaving + j * MEAS, ring + ((h + j * P) % L) * MEAS, MEAS * sizeof(double));
    for (int k = 0; k < MEAS; ++k) ring[h * MEAS + k] = meas[k];
    for (int j = 0; j < n; ++j) {
        const double *in = ring + ((h + (j + 1) * P) % L) * MEAS;
        for (int k = 0; k < MEAS; ++k) {
            double s = sums[j * MEAS + k] + in[k];
            sums[j * MEAS + k] = s - c->leaving[j * MEAS + k];
        }
    }
    c->head = h + 1 < L ? h + 1 : 0;
    c->since += 1;
    const double inv = 1.0 / P;
    for (int i = 0; i < n * MEAS; ++i) c->x0[i] = (float)(sums[i] * inv);
}

int slc_step(slc_controller *c, const float *meas, float phase, float *tau) {
    for (int k = 0; k < MEAS; ++k)
        if (!isfinite(meas[k])) return -1;
    const int n = c->n_hist;
    if (c->pool > 1) {
        push_pooled(c, meas);
    } else if (c->first) {
        for (int j = 0; j < n; ++j) memcpy(c->x0 + j * MEAS, meas, MEAS * sizeof(float));
        c->first = 0;
    } else {
        memmove(c->x0, c->x0 + MEAS, (size_t)(n - 1) * MEAS * sizeof(float));
        memcpy(c->x0 + (n - 1) * MEAS, meas, MEAS * sizeof(float));
    }
    const int d0 = c->dims[0][0], d1 = c->dims[1][0];
    if (c->phase[0] == 2 || c->phase[1] == 2) { /* the phase on the circle */
        const float a = 6.28318530717958647692f * phase, s = sinf(a), co = cosf(a);
        if (c->phase[0] == 2) c->x0[d0 - 2] = s, c->x0[d0 - 1] = co;
        if (c->phase[1] == 2) c->x1[d1 - 2] = s, c->x1[d1 - 1] = co;
    }
    if (c->phase[0] == 1) c->x0[d0 - 1] = phase;
    if (c->phase[1] == 1) c->x1[d1 - 1] = phase;
    chain(c, 0, c->x0, c->x1);
    if (c->kind == 0 && c->measured)
        memcpy(c->x1 + MEASURED_STATE, meas + MEASURED_MEAS, N_MEASURED * sizeof(float));
    chain(c, 1, c->x1, c->out);
    const float *a = c->out, *q = meas + 6, *v = meas + 18;
    for (int i = 0; i < SLC_N_JOINTS; ++i) {
        float t;
        if (c->space == 0) {
            t = a[i];
        } else if (c->space == 1) { /* eq. 4: kp (a - q) - kd v */
            t = (a[i] - q[i]) * c->kp - v[i] * c->kd;
        } else { /* eq. 3: tau_ff + kp (q_d - q) + kd (v_d - v) */
            t = (a[12 + i] - q[i]) * c->kp_track + (a[24 + i] - v[i]) * c->kd_track + a[i];
        }
        tau[i] = t < c->limit ? (t > -c->limit ? t : -c->limit) : c->limit;
    }
    return 0;
}

const float *slc_first_output(const slc_controller *c, int *n) {
    if (n) *n = c->dims[0][c->n_layers[0]];
    return c->x1;
}

const float *slc_history(const slc_controller *c, int *n) {
    if (n) *n = c->dims[0][0];
    return c->x0;
}

void slc_bench(slc_controller *c, const float *meas, float phase, int n, double *ns) {
    float tau[SLC_N_JOINTS];
    struct timespec t0, t1;
    for (int i = 0; i < n; ++i) {
        clock_gettime(CLOCK_MONOTONIC, &t0);
        slc_step(c, meas, phase, tau);
        clock_gettime(CLOCK_MONOTONIC, &t1);
        ns[i] = (double)(t1.tv_sec - t0.tv_sec) * 1e9 + (double)(t1.tv_nsec - t0.tv_nsec);
    }
}
