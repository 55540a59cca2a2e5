/* The paper's eq. 45 engine: see engine_model.h. */
#include "engine_model.h"

#include <math.h>
#include <stdio.h>
#include <string.h>

#define N_AUG 5   /* [[A, B], [0, 0]]: 2 states + 3 inputs */

int engine_is_input(unsigned vr) { return vr >= VR_WF && vr <= VR_A125; }

int engine_is_parameter(unsigned vr) {
    return (vr >= VR_A11 && vr <= VR_A22) || (vr >= VR_B11 && vr <= VR_B23)
        || (vr >= VR_UNIT_FRACTION && vr <= VR_A125_DESIGN) || (vr >= VR_T_GAS_DX1 && vr <= VR_T_GAS_DU3)
        || vr == VR_X0_NH || vr == VR_X0_PI_T;
}

int engine_known(unsigned vr) {
    return engine_is_input(vr) || engine_is_parameter(vr) || (vr >= VR_NH && vr <= VR_T_GAS);
}

void engine_defaults(EngineModel *m) {
    static const double a[4] = {-6.746, -0.306, 0.128, -6.594};                /* eq. 45 */
    static const double b[6] = {1.629, 1.925, 0.608, 0.818, 2.331, -0.857};    /* eq. 45 */
    memset(m, 0, sizeof *m);
    for (int i = 0; i < 4; i++) m->p[VR_A11 + i] = a[i];
    for (int i = 0; i < 6; i++) m->p[VR_B11 + i] = b[i];
    m->p[VR_UNIT_FRACTION] = 0.185;     /* ERRATA item 11: 0.1 normalised = 1.85 % */
    m->p[VR_NH_DESIGN] = 100.0;
    m->p[VR_PI_T_DESIGN] = 4.0;         /* assumptions of config/rig.toml [plant.engine] */
    m->p[VR_P_OUT_DESIGN] = 250.0;
    m->p[VR_T_GAS_DESIGN] = 1050.0;
    m->p[VR_WF_DESIGN] = 1.0;
    m->p[VR_A8_DESIGN] = 0.09712;       /* the paper's design point, double bypass mode */
    m->p[VR_A125_DESIGN] = 0.01370;
    m->p[VR_T_GAS_DX1] = 0.3;
    m->p[VR_T_GAS_DU1] = 0.5;
    m->p[VR_WF] = m->p[VR_WF_DESIGN];
    m->p[VR_A8] = m->p[VR_A8_DESIGN];
    m->p[VR_A125] = m->p[VR_A125_DESIGN];
}

void engine_initialize(EngineModel *m, double start_time) {
    m->x[0] = m->p[VR_X0_NH];
    m->x[1] = m->p[VR_X0_PI_T];
    m->u[0] = m->u[1] = m->u[2] = 0.0;
    m->time = start_time;
    m->h_cached = 0.0;
    engine_outputs(m);
}

int engine_inputs_ok(const EngineModel *m, char *msg, size_t n) {
    static const char *names[3] = {"Wf", "A8", "A125"};
    static const char *units[3] = {"kg/s", "m2", "m2"};
    for (int i = 0; i < 3; i++) {
        double v = m->p[VR_WF + i];
        if (!isfinite(v) || v < 0.0 || (i > 0 && v == 0.0)) {
            snprintf(msg, n, "%s = %.6g %s: expected a finite %s", names[i], v, units[i],
                     i == 0 ? "fuel flow >= 0" : "area > 0");
            return 0;
        }
    }
    return 1;
}

/* exp(M) of an N_AUG x N_AUG matrix: Taylor series after scaling by 2^-s, then s squarings. */
static void expm(double mat[N_AUG][N_AUG], double out[N_AUG][N_AUG]) {
    double norm = 0.0;
    for (int j = 0; j < N_AUG; j++) {
        double col = 0.0;
        for (int i = 0; i < N_AUG; i++) col += fabs(mat[i][j]);
        if (col > norm) norm = col;
    }
    int s = 0;
    while (norm > 0.5) { norm *= 0.5; s++; }
    double scale = ldexp(1.0, -s), term[N_AUG][N_AUG], next[N_AUG][N_AUG];
    for (int i = 0; i < N_AUG; i++)
        for (int j = 0; j < N_AUG; j++) {
            term[i][j] = (i == j) ? 1.0 : 0.0;
            out[i][j] = term[i][j];
        }
    for (int k = 1; k <= 30; k++) {    /* ||M||/2^s <= 0.5: 30 terms are far below 1 ulp */
        double size = 0.0;
        for (int i = 0; i < N_AUG; i++)
            for (int j = 0; j < N_AUG; j++) {
                double acc = 0.0;
                for (int l = 0; l < N_AUG; l++) acc += term[i][l] * mat[l][j] * scale;
                next[i][j] = acc / k;
                size += fabs(next[i][j]);
            }
        memcpy(term, next, sizeof term);
        for (int i = 0; i < N_AUG; i++)
            for (int j = 0; j < N_AUG; j++) out[i][j] += term[i][j];
        if (size < 1e-20) break;
    }
    for (; s > 0; s--) {
        for (int i = 0; i < N_AUG; i++)
            for (int j = 0; j < N_AUG; j++) {
                double acc = 0.0;
                for (int l = 0; l < N_AUG; l++) acc += out[i][l] * out[l][j];
                next[i][j] = acc;
            }
        memcpy(out, next, sizeof next);
    }
}

/* Zero-order hold of eq. 45 over h (the Python engine's zoh()). */
static void discretise(EngineModel *m, double h) {
    double big[N_AUG][N_AUG] = {{0}}, e[N_AUG][N_AUG];
    for (int i = 0; i < 2; i++) {
        for (int j = 0; j < 2; j++) big[i][j] = m->p[VR_A11 + 2 * i + j] * h;
        for (int j = 0; j < 3; j++) big[i][2 + j] = m->p[VR_B11 + 3 * i + j] * h;
    }
    expm(big, e);
    for (int i = 0; i < 2; i++) {
        for (int j = 0; j < 2; j++) m->ad[i][j] = e[i][j];
        for (int j = 0; j < 3; j++) m->bd[i][j] = e[i][2 + j];
    }
    m->h_cached = h;
}

void engine_step(EngineModel *m, double t, double h) {
    static const int design[3] = {VR_WF_DESIGN, VR_A8_DESIGN, VR_A125_DESIGN};
    double f = m->p[VR_UNIT_FRACTION];
    if (h != m->h_cached) discretise(m, h);
    for (int i = 0; i < 3; i++) {      /* engineering input -> normalised deviation */
        double d = m->p[design[i]];
        m->u[i] = (m->p[VR_WF + i] - d) / (f * d);
    }
    double x0 = m->x[0], x1 = m->x[1], u0 = m->u[0], u1 = m->u[1], u2 = m->u[2];
    m->x[0] = m->ad[0][0] * x0 + m->ad[0][1] * x1 + m->bd[0][0] * u0 + m->bd[0][1] * u1 + m->bd[0][2] * u2;
    m->x[1] = m->ad[1][0] * x0 + m->ad[1][1] * x1 + m->bd[1][0] * u0 + m->bd[1][1] * u1 + m->bd[1][2] * u2;
    m->time = t + h;
    engine_outputs(m);
}

/* Engineering outputs (the Python engine's outputs()): n_h and pi_t from the states, the
 * turbine outlet pressure held at design, p_in = pi_t p_out, and the assumed static gas
 * temperature map T = T_design (1 + f (t_gas_dx . x + t_gas_du . u)), u held over the last step. */
void engine_outputs(EngineModel *m) {
    double *p = m->p, f = p[VR_UNIT_FRACTION];
    double pi_t = p[VR_PI_T_DESIGN] * (1.0 + f * m->x[1]);
    double dt = p[VR_T_GAS_DX1] * m->x[0] + p[VR_T_GAS_DX2] * m->x[1] + p[VR_T_GAS_DU1] * m->u[0]
              + p[VR_T_GAS_DU2] * m->u[1] + p[VR_T_GAS_DU3] * m->u[2];
    p[VR_NH] = p[VR_NH_DESIGN] * (1.0 + f * m->x[0]);
    p[VR_PI_T] = pi_t;
    p[VR_P_IN] = pi_t * p[VR_P_OUT_DESIGN];
    p[VR_P_OUT] = p[VR_P_OUT_DESIGN];
    p[VR_T_GAS] = p[VR_T_GAS_DESIGN] * (1.0 + f * dt);
}
