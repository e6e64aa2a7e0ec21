/* sensorloco_controller.h: a learned proprioceptive controller (learning/export.py) in C99.
 *
 * The same computation as learning.export.NumpyController, for a robot's computer:
 * a measurement history (optionally pooled into block means), two chains of affine
 * layers with ReLUs between them (estimator -> policy, or the end-to-end network), and
 * the action space's torque law (eq. 3 or 4) clipped to the torque limit. No allocation
 * after slc_create, one thread, no dependencies beyond libc and libm.
 *
 *   slc_controller *c = slc_create(SLC_INTS, SLC_FLOATS, SLC_WEIGHTS);  // the params
 *   float tau[12];                                                     // header, or
 *   slc_step(c, meas, phase, tau);  // meas[33] = [acc, gyro, q, v, up], phase in [0, 1)
 *
 * Parameter layout (written by learning.export_c):
 *   ints    = {version, kind (0 estimator, 1 end_to_end), space (0 torque, 1 pd,
 *              2 structured), n_hist, pool, measured, n_layers[0], n_layers[1],
 *              phase[0], phase[1] (each stage's phase input: 1 the phase, 2 its sine
 *              and cosine of 2 pi phase, the last inputs of the stage),
 *              dims of stage 0 (n_layers[0] + 1 widths, input first, no constant),
 *              dims of stage 1 (n_layers[1] + 1)}
 *   floats  = {kp, kd, kp_track, kd_track, torque_limit}
 *   weights = every layer's (d_in + 1) x d_out matrix, row-major, its last row the
 *             bias: stage 0's layers, then stage 1's.
 */
#ifndef SENSORLOCO_CONTROLLER_H
#define SENSORLOCO_CONTROLLER_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define SLC_VERSION 3
#define SLC_MEAS_DIM 33
#define SLC_N_JOINTS 12

typedef struct slc_controller slc_controller;

/* A controller from its parameters (copied); NULL on a bad layout or out of memory. */
slc_controller *slc_create(const int32_t *ints, const float *floats, const float *weights);
void slc_free(slc_controller *c);
/* Forget the history: the next step fills it with its measurement. */
void slc_reset(slc_controller *c);
/* One control step: tau[12] from meas[33] and the gait phase; 0, or -1 on a
 * non-finite measurement (tau then untouched). */
int slc_step(slc_controller *c, const float *meas, float phase, float *tau);
/* The first stage's output: the estimator's state estimate (43), the end-to-end
 * network's latent; n receives its width. */
const float *slc_first_output(const slc_controller *c, int *n);
/* The first stage's input (the history features, n_hist * 33, then the phase's). */
const float *slc_history(const slc_controller *c, int *n);
/* Steps between exact re-summations of the pooled running sums (default 100000). */
void slc_set_resum_every(slc_controller *c, long n);
/* n steps on one measurement, each timed (CLOCK_MONOTONIC) into ns[i]. */
void slc_bench(slc_controller *c, const float *meas, float phase, int n, double *ns);

#ifdef __cplusplus
}
#endif
#endif
