/* FMI 2.0 co-simulation wrapper: maps the FMI 2 API onto fmu_instance. Value references are
 * scalar indices: q[1]..q[n] are consecutive. */
#include <stdio.h>
#include <string.h>

#include "fmi2Functions.h"
#ifdef FMI2_FUNCTION_PREFIX
/* the standard's header prefixes the FMI functions for static linking; the copy fmpy ships does not:
   the functions defined below take the prefix all the same */
#undef fmi2FullName
#define GRAPPLE_PASTE(a, b) a##b
#define GRAPPLE_PASTE_EXPANDED(a, b) GRAPPLE_PASTE(a, b)
#define fmi2FullName(name) GRAPPLE_PASTE_EXPANDED(FMI2_FUNCTION_PREFIX, name)
#endif
#include "fmu_instance.h"

typedef struct {
    Instance *inst;
    fmi2CallbackFunctions callbacks;
} Component;

static void log_fmi2(void *env, const char *instance_name, int status, const char *category, const char *message) {
    Component *c = env;
    if (c->callbacks.logger)
        c->callbacks.logger(c->callbacks.componentEnvironment, instance_name, (fmi2Status)status, category, "%s",
                            message);
}

#define INSTANCE(c) (((Component *)(c))->inst)
#define CHECK_COMPONENT(c)          \
    do {                            \
        if (!(c)) return fmi2Error; \
    } while (0)

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    CHECK_COMPONENT(c);
    return (fmi2Status)instance_set_debug_logging(INSTANCE(c), loggingOn, nCategories, categories,
                                                     "fmi2SetDebugLogging");
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    Component *c;
    (void)fmuResourceLocation;
    (void)visible;
    if (!functions || !functions->allocateMemory || !functions->freeMemory) return NULL;
    if (fmuType != fmi2CoSimulation || !fmuGUID || strcmp(fmuGUID, grapple_instantiation_token()) != 0) {
        if (functions->logger)
            functions->logger(functions->componentEnvironment, instanceName, fmi2Error, "logStatusError",
                              "this FMU supports co-simulation only, with GUID %s", grapple_instantiation_token());
        return NULL;
    }
    c = functions->allocateMemory(1, sizeof *c);
    if (!c) return NULL;
    c->callbacks = *functions;
    c->inst = instance_new(instanceName, log_fmi2, c);
    if (!c->inst) {
        functions->freeMemory(c);
        return NULL;
    }
    instance_set_debug_logging(c->inst, loggingOn, 0, NULL, "");
    return c;
}

void fmi2FreeInstance(fmi2Component c) {
    Component *comp = c;
    if (!comp) return;
    instance_free(comp->inst);
    comp->callbacks.freeMemory(comp);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    CHECK_COMPONENT(c);
    return (fmi2Status)instance_setup_experiment(INSTANCE(c), startTime, "fmi2SetupExperiment");
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    CHECK_COMPONENT(c);
    return (fmi2Status)instance_enter_initialization(INSTANCE(c), "fmi2EnterInitializationMode");
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    CHECK_COMPONENT(c);
    return (fmi2Status)instance_exit_initialization(INSTANCE(c), "fmi2ExitInitializationMode");
}

fmi2Status fmi2Terminate(fmi2Component c) {
    CHECK_COMPONENT(c);
    return (fmi2Status)instance_terminate(INSTANCE(c), "fmi2Terminate");
}

fmi2Status fmi2Reset(fmi2Component c) {
    CHECK_COMPONENT(c);
    return (fmi2Status)instance_reset(INSTANCE(c));
}

/* One getter/setter body per FMI 2 scalar type; values are stored as doubles. */
#define FMI2_ACCESSORS(TYPE, NAME, KIND, TO_FMI, FROM_FMI)                                               \
    fmi2Status fmi2Get##NAME(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, TYPE value[]) { \
        size_t i;                                                                                        \
        double *slot;                                                                                    \
        CHECK_COMPONENT(c);                                                                              \
        for (i = 0; i < nvr; i++) {                                                                      \
            if (instance_scalar(INSTANCE(c), vr[i], KIND, 0, &slot, "fmi2Get" #NAME)) return fmi2Error;         \
            value[i] = TO_FMI(*slot);                                                                    \
        }                                                                                                \
        return fmi2OK;                                                                                   \
    }                                                                                                    \
    fmi2Status fmi2Set##NAME(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,                 \
                             const TYPE value[]) {                                                       \
        size_t i;                                                                                        \
        double *slot;                                                                                    \
        CHECK_COMPONENT(c);                                                                              \
        for (i = 0; i < nvr; i++) {                                                                      \
            if (instance_scalar(INSTANCE(c), vr[i], KIND, 1, &slot, "fmi2Set" #NAME)) return fmi2Error;         \
            *slot = FROM_FMI(value[i]);                                                                  \
        }                                                                                                \
        return fmi2OK;                                                                                   \
    }

#define AS_REAL(x) (x)
#define AS_INT(x) ((fmi2Integer)(x))
#define AS_BOOL(x) ((x) != 0.0 ? fmi2True : fmi2False)
#define FROM_INT(x) ((double)(x))
#define FROM_BOOL(x) ((x) ? 1.0 : 0.0)

FMI2_ACCESSORS(fmi2Real, Real, KIND_REAL, AS_REAL, AS_REAL)
FMI2_ACCESSORS(fmi2Integer, Integer, KIND_INTEGER, AS_INT, FROM_INT)
FMI2_ACCESSORS(fmi2Boolean, Boolean, KIND_BOOLEAN, AS_BOOL, FROM_BOOL)

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    (void)vr;
    (void)value;
    CHECK_COMPONENT(c);
    if (nvr == 0) return fmi2OK;
    instance_log(INSTANCE(c), STATUS_ERROR, "logStatusError", "fmi2GetString: the FMU has no string variables");
    return fmi2Error;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    (void)vr;
    (void)value;
    CHECK_COMPONENT(c);
    if (nvr == 0) return fmi2OK;
    instance_log(INSTANCE(c), STATUS_ERROR, "logStatusError", "fmi2SetString: the FMU has no string variables");
    return fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    (void)noSetFMUStatePriorToCurrentPoint;
    CHECK_COMPONENT(c);
    return (fmi2Status)instance_do_step(INSTANCE(c), currentCommunicationPoint, communicationStepSize, "fmi2DoStep");
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    CHECK_COMPONENT(c);
    instance_log(INSTANCE(c), STATUS_ERROR, "logStatusError", "fmi2CancelStep: steps never run asynchronously");
    return fmi2Error;
}

/* Capabilities this FMU does not declare in modelDescription.xml: calling them is an error. */
static fmi2Status unsupported(fmi2Component c, const char *name) {
    CHECK_COMPONENT(c);
    instance_log(INSTANCE(c), STATUS_ERROR, "logStatusError", "%s is not supported by this FMU", name);
    return fmi2Error;
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)s; return unsupported(c, "fmi2GetFMUstate"); }
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) { (void)s; return unsupported(c, "fmi2SetFMUstate"); }
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)s; return unsupported(c, "fmi2FreeFMUstate"); }
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n) {
    (void)s; (void)n; return unsupported(c, "fmi2SerializedFMUstateSize");
}
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n) {
    (void)s; (void)b; (void)n; return unsupported(c, "fmi2SerializeFMUstate");
}
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s) {
    (void)s; (void)b; (void)n; return unsupported(c, "fmi2DeSerializeFMUstate");
}
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu,
                                        const fmi2ValueReference z[], size_t nz, const fmi2Real dv[],
                                        fmi2Real dz[]) {
    (void)u; (void)nu; (void)z; (void)nz; (void)dv; (void)dz;
    return unsupported(c, "fmi2GetDirectionalDerivative");
}
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    return unsupported(c, "fmi2SetRealInputDerivatives");
}
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    return unsupported(c, "fmi2GetRealOutputDerivatives");
}
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *v) {
    (void)s; (void)v; return unsupported(c, "fmi2GetStatus");
}
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *v) {
    (void)s; (void)v; return unsupported(c, "fmi2GetRealStatus");
}
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *v) {
    (void)s; (void)v; return unsupported(c, "fmi2GetIntegerStatus");
}
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *v) {
    (void)s; (void)v; return unsupported(c, "fmi2GetBooleanStatus");
}
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *v) {
    (void)s; (void)v; return unsupported(c, "fmi2GetStringStatus");
}
