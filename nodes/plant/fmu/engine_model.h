/* The paper's linear engine model (eq. 45), the numerics shared by the FMI 2 and FMI 3
 * wrappers (fmi2_engine.c, fmi3_engine.c). Python twin: nodes/plant/engine.py (LinearEngine).
 *
 *   x' = A x + B u                                                            (eq. 45)
 *   x = [dn_h, dpi_t], u = [dWf, dA8, dA125], normalised deviations: one unit is
 *   unit_fraction (0.185, ERRATA item 11) of the design value.
 *
 * Integrated exactly for inputs held over each communication step (zero-order hold:
 * exp([[A, B], [0, 0]] h) = [[Ad, Bd], [0, I]]), as the Python engine is. Per ERRATA item 1 both
 * states are outputs: n_h and pi_t (the paper's C = [0 1] measures pi_t, not n_h).
 */
#ifndef ENGINE_MODEL_H
#define ENGINE_MODEL_H

#include <stddef.h>

/* Value references, shared by both model descriptions. */
enum {
    VR_WF = 1, VR_A8, VR_A125,                                  /* inputs: kg/s, m2, m2 */
    VR_NH = 10, VR_PI_T, VR_P_IN, VR_P_OUT, VR_T_GAS,           /* outputs: %, 1, kPa, kPa, K */
    VR_A11 = 20, VR_A12, VR_A21, VR_A22,                        /* eq. 45: A */
    VR_B11 = 30, VR_B12, VR_B13, VR_B21, VR_B22, VR_B23,        /* eq. 45: B */
    VR_UNIT_FRACTION = 40, VR_NH_DESIGN, VR_PI_T_DESIGN, VR_P_OUT_DESIGN, VR_T_GAS_DESIGN,
    VR_WF_DESIGN, VR_A8_DESIGN, VR_A125_DESIGN,
    VR_T_GAS_DX1 = 50, VR_T_GAS_DX2, VR_T_GAS_DU1, VR_T_GAS_DU2, VR_T_GAS_DU3,
    VR_X0_NH = 60, VR_X0_PI_T,                                  /* initial state, normalised */
    VR_MAX = 62
};

typedef struct {
    double p[VR_MAX];    /* every variable by value reference: parameters, inputs, outputs */
    double x[2];         /* state, normalised */
    double u[3];         /* inputs held over the last step, normalised */
    double time;         /* communication point reached */
    double h_cached;     /* step of the cached discretisation (0: none) */
    double ad[2][2], bd[2][3];
} EngineModel;

/* 1 if vr names a variable of the model; a parameter; an input. */
int engine_known(unsigned vr);
int engine_is_parameter(unsigned vr);
int engine_is_input(unsigned vr);

/* Defaults (those of config/rig.toml), then the state from x0_*. */
void engine_defaults(EngineModel *m);
void engine_initialize(EngineModel *m, double start_time);

/* Check the inputs; 0 and a message in msg (size n) when one is out of its physical range. */
int engine_inputs_ok(const EngineModel *m, char *msg, size_t n);

/* Advance from the communication point t by h with the inputs held (exact ZOH); then the outputs. */
void engine_step(EngineModel *m, double t, double h);
void engine_outputs(EngineModel *m);

#endif
