/* FMI 2.0 co-simulation interface of the eq. 45 engine (engine_model.c).
 * Built by `rig fmu build` (nodes/plant/fmu/build.py) with fmpy's FMI 2 headers. */
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "engine_model.h"

#define GUID "{5f0e7a52-45e0-4c1b-9a62-7d2c1b3e4501}"

typedef enum { INSTANTIATED, INITIALIZATION, STEPPING, FAILED, TERMINATED } Phase;

typedef struct {
    EngineModel model;
    Phase phase;
    fmi2CallbackFunctions cb;
    char name[64];
    int logging;
} Instance;

static fmi2Status fail(Instance *inst, fmi2Status status, const char *fmt, ...) {
    char msg[256];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(msg, sizeof msg, fmt, ap);
    va_end(ap);
    if (inst && inst->cb.logger)
        inst->cb.logger(inst->cb.componentEnvironment, inst->name, status, "logStatusError", "%s", msg);
    if (inst && status >= fmi2Error) inst->phase = FAILED;
    return status;
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cat[]) {
    (void)n; (void)cat;
    ((Instance *)c)->logging = on;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String resources,
                              const fmi2CallbackFunctions *cb, fmi2Boolean visible, fmi2Boolean logging) {
    (void)resources; (void)visible;
    if (!cb || !cb->logger) return NULL;
    if (type != fmi2CoSimulation || !guid || strcmp(guid, GUID) != 0) {
        cb->logger(cb->componentEnvironment, name, fmi2Error, "logStatusError",
                   type != fmi2CoSimulation ? "only co-simulation is supported" : "wrong GUID %s", guid);
        return NULL;
    }
    Instance *inst = calloc(1, sizeof *inst);
    if (!inst) return NULL;
    inst->cb = *cb;
    inst->logging = logging;
    snprintf(inst->name, sizeof inst->name, "%s", name ? name : "engine");
    engine_defaults(&inst->model);
    inst->phase = INSTANTIATED;
    return inst;
}

void fmi2FreeInstance(fmi2Component c) { free(c); }

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDef, fmi2Real tol, fmi2Real start,
                               fmi2Boolean stopDef, fmi2Real stop) {
    (void)tolDef; (void)tol; (void)stopDef; (void)stop;
    ((Instance *)c)->model.time = start;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    ((Instance *)c)->phase = INITIALIZATION;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Instance *inst = c;
    engine_initialize(&inst->model, inst->model.time);
    inst->phase = STEPPING;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) { ((Instance *)c)->phase = TERMINATED; return fmi2OK; }

fmi2Status fmi2Reset(fmi2Component c) {
    Instance *inst = c;
    engine_defaults(&inst->model);
    inst->phase = INSTANTIATED;
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real value[]) {
    Instance *inst = c;
    for (size_t i = 0; i < n; i++) {
        if (!engine_known(vr[i])) return fail(inst, fmi2Error, "fmi2GetReal: unknown value reference %u", vr[i]);
        value[i] = inst->model.p[vr[i]];
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real value[]) {
    Instance *inst = c;
    for (size_t i = 0; i < n; i++) {
        int par = engine_is_parameter(vr[i]);
        if (!(engine_is_input(vr[i]) || (par && (inst->phase == INSTANTIATED || inst->phase == INITIALIZATION))))
            return fail(inst, fmi2Error, "fmi2SetReal: value reference %u cannot be set now", vr[i]);
        inst->model.p[vr[i]] = value[i];
    }
    return fmi2OK;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSetPrior) {
    Instance *inst = c;
    char msg[160];
    (void)noSetPrior;
    if (inst->phase != STEPPING) return fail(inst, fmi2Error, "fmi2DoStep: not in step mode");
    if (!(h > 0.0)) return fail(inst, fmi2Error, "fmi2DoStep: step %g s, expected > 0", h);
    double tol = 1e-9 * (1.0 + (t < 0 ? -t : t));
    if (t - inst->model.time > tol || inst->model.time - t > tol)
        return fail(inst, fmi2Error, "fmi2DoStep: communication point %.9g s, the model is at %.9g s", t, inst->model.time);
    if (!engine_inputs_ok(&inst->model, msg, sizeof msg))
        return fail(inst, fmi2Error, "fmi2DoStep: %s", msg);
    engine_step(&inst->model, t, h);
    return fmi2OK;
}

/* getFMUstate / setFMUstate: a copy of the instance (the engine state, inputs and parameters). */
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *state) {
    Instance *copy = *state ? *state : malloc(sizeof *copy);
    if (!copy) return fail(c, fmi2Error, "fmi2GetFMUstate: out of memory");
    memcpy(copy, c, sizeof *copy);
    *state = copy;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate state) {
    Instance *inst = c;
    fmi2CallbackFunctions cb = inst->cb;
    memcpy(inst, state, sizeof *inst);
    inst->cb = cb;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *state) {
    (void)c;
    free(*state);
    *state = NULL;
    return fmi2OK;
}

/* Not supported (the model description says so): integers, booleans, strings, serialisation,
 * derivatives, asynchronous steps. */
#define UNSUPPORTED(c) return fail((Instance *)(c), fmi2Error, "%s is not supported", __func__)

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) {
    (void)vr; (void)n; (void)v; UNSUPPORTED(c);
}
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]) {
    (void)vr; (void)n; (void)v; UNSUPPORTED(c);
}
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]) {
    (void)vr; (void)n; (void)v; UNSUPPORTED(c);
}
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]) {
    (void)vr; (void)n; (void)v; UNSUPPORTED(c);
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]) {
    (void)vr; (void)n; (void)v; UNSUPPORTED(c);
}
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]) {
    (void)vr; (void)n; (void)v; UNSUPPORTED(c);
}
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *size) {
    (void)s; (void)size; UNSUPPORTED(c);
}
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t size) {
    (void)s; (void)b; (void)size; UNSUPPORTED(c);
}
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t size, fmi2FMUstate *s) {
    (void)b; (void)size; (void)s; UNSUPPORTED(c);
}
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu,
                                        const fmi2ValueReference z[], size_t nz, const fmi2Real dz[], fmi2Real du[]) {
    (void)u; (void)nu; (void)z; (void)nz; (void)dz; (void)du; UNSUPPORTED(c);
}
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                       const fmi2Integer order[], const fmi2Real v[]) {
    (void)vr; (void)n; (void)order; (void)v; UNSUPPORTED(c);
}
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                        const fmi2Integer order[], fmi2Real v[]) {
    (void)vr; (void)n; (void)order; (void)v; UNSUPPORTED(c);
}
fmi2Status fmi2CancelStep(fmi2Component c) { UNSUPPORTED(c); }
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status *v) { (void)k; (void)v; UNSUPPORTED(c); }
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *v) { (void)k; (void)v; UNSUPPORTED(c); }
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer *v) { (void)k; (void)v; UNSUPPORTED(c); }
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean *v) { (void)k; (void)v; UNSUPPORTED(c); }
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String *v) { (void)k; (void)v; UNSUPPORTED(c); }
