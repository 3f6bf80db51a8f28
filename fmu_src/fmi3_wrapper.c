/* FMI 3.0 co-simulation wrapper: maps the FMI 3 API onto fmu_instance. Value reference 0 is
 * time; value reference k >= 1 is variable k - 1 of the table, arrays whole (q, qd, ...). */
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"
#include "fmu_instance.h"
#ifdef GRAPPLE_BUS_CAN
#include "can_terminal.h"
#include "ls_bus_can.h"
#endif

typedef struct {
    Instance *inst;
    fmi3InstanceEnvironment env;
    fmi3LogMessageCallback log;
#ifdef GRAPPLE_BUS_CAN
    int in_event_mode;
    BusTerminal bus;
    uint8_t key[SEC_KEY_BYTES]; /* bus_key: set before initialization ends, never read back */
    size_t key_size;
#endif
} Component;

static void log_fmi3(void *env, const char *instance_name, int status, const char *category, const char *message) {
    Component *c = env;
    (void)instance_name;
    if (c->log) c->log(c->env, (fmi3Status)status, category, message);
}

#define INSTANCE(c) (((Component *)(c))->inst)
#define CHECK_INSTANCE(c)           \
    do {                            \
        if (!(c)) return fmi3Error; \
    } while (0)
#define TIME_VR 0u

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance c, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    CHECK_INSTANCE(c);
    return (fmi3Status)instance_set_debug_logging(INSTANCE(c), loggingOn, nCategories, categories,
                                                     "fmi3SetDebugLogging");
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                         fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    Component *c;
    (void)resourcePath;
    (void)visible;
    (void)earlyReturnAllowed;
    (void)requiredIntermediateVariables;
    (void)nRequiredIntermediateVariables;
    (void)intermediateUpdate;
#ifdef GRAPPLE_BUS_CAN /* the CAN terminal's clocks tick only in event mode */
    const int event_mode_refused = !eventModeUsed;
    const char *event_mode_message = "this FMU's CAN bus terminal needs event mode (eventModeUsed = true)";
#else
    const int event_mode_refused = eventModeUsed;
    const char *event_mode_message = "event mode is not supported";
#endif
    if (!instantiationToken || strcmp(instantiationToken, grapple_instantiation_token()) != 0 || event_mode_refused) {
        if (logMessage)
            logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                       event_mode_refused ? event_mode_message : "instantiation token does not match");
        return NULL;
    }
    c = calloc(1, sizeof *c);
    if (!c) return NULL;
    c->env = instanceEnvironment;
    c->log = logMessage;
    c->inst = instance_new(instanceName, log_fmi3, c);
    if (!c->inst) {
        free(c);
        return NULL;
    }
    instance_set_debug_logging(c->inst, loggingOn, 0, NULL, "");
    return c;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    if (logMessage) logMessage(instanceEnvironment, fmi3Error, "logStatusError", "co-simulation only");
    return NULL;
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage,
                                               fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)clockUpdate; (void)lockPreemption; (void)unlockPreemption;
    return fmi3InstantiateModelExchange(instanceName, instantiationToken, resourcePath, visible, loggingOn,
                                        instanceEnvironment, logMessage);
}

void fmi3FreeInstance(fmi3Instance c) {
    if (!c) return;
    instance_free(INSTANCE(c));
    free(c);
}

fmi3Status fmi3EnterInitializationMode(fmi3Instance c, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    CHECK_INSTANCE(c);
    if (instance_setup_experiment(INSTANCE(c), startTime, "fmi3EnterInitializationMode")) return fmi3Error;
    return (fmi3Status)instance_enter_initialization(INSTANCE(c), "fmi3EnterInitializationMode");
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance c) {
    int status;
    CHECK_INSTANCE(c);
    status = instance_exit_initialization(INSTANCE(c), "fmi3ExitInitializationMode");
#ifdef GRAPPLE_BUS_CAN
    if (status <= STATUS_WARNING) { /* on to event mode, with the terminal's first operations to send */
        Component *cc = c;
        bus_reset(&cc->bus);
        if (bus_start(&cc->bus, cc->inst, instance_time(cc->inst), cc->key, cc->key_size)) return fmi3Error;
        cc->bus.tx_clock = cc->bus.tx_size > 0;
        cc->in_event_mode = 1;
    }
#endif
    return (fmi3Status)status;
}

fmi3Status fmi3Terminate(fmi3Instance c) {
    CHECK_INSTANCE(c);
    return (fmi3Status)instance_terminate(INSTANCE(c), "fmi3Terminate");
}

fmi3Status fmi3Reset(fmi3Instance c) {
    CHECK_INSTANCE(c);
#ifdef GRAPPLE_BUS_CAN
    ((Component *)c)->in_event_mode = 0;
    bus_reset(&((Component *)c)->bus);
#endif
    return (fmi3Status)instance_reset(INSTANCE(c));
}

fmi3Status fmi3DoStep(fmi3Instance c, fmi3Float64 currentCommunicationPoint, fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint, fmi3Boolean *eventHandlingNeeded,
                      fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    int status;
    (void)noSetFMUStatePriorToCurrentPoint;
    CHECK_INSTANCE(c);
#ifdef GRAPPLE_BUS_CAN
    Component *cc = c;
    if (cc->in_event_mode) {
        instance_log(cc->inst, STATUS_ERROR, "logStatusError", "fmi3DoStep is not allowed in event mode (fmi3EnterStepMode first)");
        return fmi3Error;
    }
    if (instance_require(cc->inst, ALLOW(MODE_STEP), "fmi3DoStep")) return fmi3Error;
    bus_before_step(&cc->bus, cc->inst, currentCommunicationPoint);
#endif
    status = instance_do_step(INSTANCE(c), currentCommunicationPoint, communicationStepSize, "fmi3DoStep");
#ifdef GRAPPLE_BUS_CAN
    if (status <= STATUS_WARNING) bus_after_step(&cc->bus, cc->inst, instance_time(cc->inst));
    cc->bus.tx_clock = cc->bus.tx_size > 0;
    if (eventHandlingNeeded) *eventHandlingNeeded = cc->bus.tx_clock ? fmi3True : fmi3False; /* frames to send */
#else
    if (eventHandlingNeeded) *eventHandlingNeeded = fmi3False;
#endif
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (earlyReturn) *earlyReturn = fmi3False;
    if (lastSuccessfulTime) *lastSuccessfulTime = instance_time(INSTANCE(c));
    return (fmi3Status)status;
}

/* Value reference -> index in the variable table, or -1 (unknown), without signed overflow for any vr. */
static int variable_index(fmi3ValueReference vr) {
    return vr >= 1 && vr <= (fmi3ValueReference)grapple_variable_count() ? (int)(vr - 1) : -1;
}

/* The number of values that value references hold (unknown ones count 0: they are refused later). */
static size_t values_needed(const fmi3ValueReference vr[], size_t nvr, VarKind kind) {
    size_t i, n = 0;
    for (i = 0; i < nvr; i++) {
        int var = variable_index(vr[i]);
        if (kind == KIND_REAL && vr[i] == TIME_VR) n += 1;
        else if (var >= 0) n += (size_t)grapple_variable_size(var);
    }
    return n;
}

static fmi3Status values_mismatch(fmi3Instance c, const char *caller, VarKind kind, size_t nValues,
                                  const fmi3ValueReference vr[], size_t nvr) {
    instance_log(INSTANCE(c), STATUS_ERROR, "logStatusError",
                 "%s: nValues is %zu, but the %zu value reference(s) hold %zu value(s)", caller, nValues, nvr,
                 values_needed(vr, nvr, kind));
    return fmi3Error;
}

/* Copy whole variables between the FMI 3 value array and the instance; nValues must match exactly. */
#define FMI3_ACCESSORS(TYPE, NAME, KIND, TO_FMI, FROM_FMI)                                                    \
    fmi3Status fmi3Get##NAME(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, TYPE values[],       \
                             size_t nValues) {                                                                \
        size_t i, k = 0;                                                                                      \
        int j, size;                                                                                          \
        double *slot;                                                                                         \
        CHECK_INSTANCE(c);                                                                                    \
        for (i = 0; i < nvr; i++) {                                                                           \
            if (KIND == KIND_REAL && vr[i] == TIME_VR) {                                                      \
                if (k + 1 > nValues) return values_mismatch(c, "fmi3Get" #NAME, KIND, nValues, vr, nvr);            \
                values[k++] = (TYPE)instance_time(INSTANCE(c));                                               \
                continue;                                                                                     \
            }                                                                                                 \
            if (instance_variable(INSTANCE(c), vr[i], KIND, 0, &slot, &size, "fmi3Get" #NAME))                  \
                return fmi3Error;                                                                             \
            if (k + (size_t)size > nValues) return values_mismatch(c, "fmi3Get" #NAME, KIND, nValues, vr, nvr);   \
            for (j = 0; j < size; j++) values[k++] = TO_FMI(slot[j]);                                         \
        }                                                                                                     \
        return k == nValues ? fmi3OK : values_mismatch(c, "fmi3Get" #NAME, KIND, nValues, vr, nvr);                \
    }                                                                                                         \
    fmi3Status fmi3Set##NAME(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const TYPE values[], \
                             size_t nValues) {                                                                \
        size_t i, k = 0;                                                                                      \
        int j, size;                                                                                          \
        double *slot;                                                                                         \
        CHECK_INSTANCE(c);                                                                                    \
        for (i = 0; i < nvr; i++)                                                                             \
            if (variable_index(vr[i]) < 0 && !(KIND == KIND_REAL && vr[i] == TIME_VR))                        \
                return (fmi3Status)instance_unknown_reference(INSTANCE(c), vr[i], "fmi3Set" #NAME);          \
        if (values_needed(vr, nvr, KIND) != nValues) return values_mismatch(c, "fmi3Set" #NAME, KIND, nValues, vr, nvr); \
        for (i = 0; i < nvr; i++) {                                                                           \
            if (KIND == KIND_REAL && vr[i] == TIME_VR) {                                                      \
                instance_log(INSTANCE(c), STATUS_ERROR, "logStatusError",                                     \
                             "fmi3Set" #NAME ": time (value reference 0) cannot be set");                     \
                return fmi3Error;                                                                             \
            }                                                                                                 \
            if (instance_variable(INSTANCE(c), vr[i], KIND, 1, &slot, &size, "fmi3Set" #NAME))                  \
                return fmi3Error;                                                                             \
            for (j = 0; j < size; j++) slot[j] = FROM_FMI(values[k++]);                                       \
        }                                                                                                     \
        return fmi3OK;                                                                                        \
    }

#define AS_REAL(x) (x)
#define AS_INT(x) ((fmi3Int32)(x))
#define AS_INT64(x) ((fmi3Int64)(x))
#define AS_BOOL(x) ((x) != 0.0 ? fmi3True : fmi3False)
#define FROM_INT(x) ((double)(x))
#define FROM_BOOL(x) ((x) ? 1.0 : 0.0)

FMI3_ACCESSORS(fmi3Float64, Float64, KIND_REAL, AS_REAL, AS_REAL)
FMI3_ACCESSORS(fmi3Int32, Int32, KIND_INTEGER, AS_INT, FROM_INT)
FMI3_ACCESSORS(fmi3Int64, Int64, KIND_ENUMERATION, AS_INT64, FROM_INT) /* the enumerations */
FMI3_ACCESSORS(fmi3Boolean, Boolean, KIND_BOOLEAN, AS_BOOL, FROM_BOOL)

static fmi3Status unsupported(fmi3Instance c, const char *name) {
    CHECK_INSTANCE(c);
    instance_log(INSTANCE(c), STATUS_ERROR, "logStatusError", "%s is not supported by this FMU", name);
    return fmi3Error;
}

/* Types the FMU has no variables of: any access is an error. */
#define FMI3_NO_VARIABLES(TYPE, NAME)                                                                     \
    fmi3Status fmi3Get##NAME(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, TYPE values[],   \
                             size_t nValues) {                                                            \
        (void)vr; (void)nvr; (void)values; (void)nValues;                                                 \
        return unsupported(c, "fmi3Get" #NAME);                                                           \
    }                                                                                                     \
    fmi3Status fmi3Set##NAME(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const TYPE values[], \
                             size_t nValues) {                                                            \
        (void)vr; (void)nvr; (void)values; (void)nValues;                                                 \
        return unsupported(c, "fmi3Set" #NAME);                                                           \
    }

FMI3_NO_VARIABLES(fmi3Float32, Float32)
FMI3_NO_VARIABLES(fmi3Int8, Int8)
FMI3_NO_VARIABLES(fmi3UInt8, UInt8)
FMI3_NO_VARIABLES(fmi3Int16, Int16)
FMI3_NO_VARIABLES(fmi3UInt16, UInt16)
FMI3_NO_VARIABLES(fmi3UInt32, UInt32)
FMI3_NO_VARIABLES(fmi3UInt64, UInt64)
FMI3_NO_VARIABLES(fmi3String, String)

#ifdef GRAPPLE_BUS_CAN
/* The terminal's variables follow the table: Rx_Data, Tx_Data, Rx_Clock, Tx_Clock. */
#define RX_DATA_VR ((fmi3ValueReference)grapple_variable_count() + 1u)
#define TX_DATA_VR (RX_DATA_VR + 1u)
#define RX_CLOCK_VR (RX_DATA_VR + 2u)
#define TX_CLOCK_VR (RX_DATA_VR + 3u)
#define KEY_VR (RX_DATA_VR + 4u)

static fmi3Status bus_refused(fmi3Instance c, const char *caller, fmi3ValueReference vr, const char *why) {
    instance_log(INSTANCE(c), STATUS_ERROR, "logStatusError", "%s: value reference %u %s", caller, vr, why);
    return fmi3Error;
}

static fmi3Status one_value_each(fmi3Instance c, const char *caller, size_t nValues, size_t nvr) {
    instance_log(INSTANCE(c), STATUS_ERROR, "logStatusError", "%s: nValues is %zu for %zu binary variables", caller,
                 nValues, nvr);
    return fmi3Error;
}

fmi3Status fmi3GetBinary(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, size_t sizes[],
                         fmi3Binary values[], size_t nValues) {
    size_t i;
    Component *cc = c;
    CHECK_INSTANCE(c);
    if (nValues != nvr) return one_value_each(c, "fmi3GetBinary", nValues, nvr);
    for (i = 0; i < nvr; i++) {
        if (vr[i] == TX_DATA_VR) sizes[i] = cc->bus.tx_size, values[i] = cc->bus.tx;
        else if (vr[i] == RX_DATA_VR) sizes[i] = cc->bus.rx_size, values[i] = cc->bus.rx;
        else if (vr[i] == KEY_VR) return bus_refused(c, "fmi3GetBinary", vr[i], "(bus_key) is write-only");
        else return bus_refused(c, "fmi3GetBinary", vr[i], "is no binary variable");
    }
    return fmi3OK;
}

fmi3Status fmi3SetBinary(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const size_t sizes[],
                         const fmi3Binary values[], size_t nValues) {
    size_t i;
    Component *cc = c;
    CHECK_INSTANCE(c);
    if (nValues != nvr) return one_value_each(c, "fmi3SetBinary", nValues, nvr);
    for (i = 0; i < nvr; i++) {
        if (vr[i] == KEY_VR) {
            if (instance_require(cc->inst, ALLOW(MODE_INSTANTIATED) | ALLOW(MODE_INITIALIZATION), "fmi3SetBinary"))
                return fmi3Error;
            if (sizes[i] > sizeof cc->key || (sizes[i] && !values[i]))
                return bus_refused(c, "fmi3SetBinary", vr[i], "(bus_key) takes at most the rig key's bytes");
            memcpy(cc->key, values[i], sizes[i]);
            cc->key_size = sizes[i];
            continue;
        }
        if (vr[i] != RX_DATA_VR) return bus_refused(c, "fmi3SetBinary", vr[i], "is no binary input");
        if (!cc->in_event_mode) return bus_refused(c, "fmi3SetBinary", vr[i], "(Rx_Data, clocked) is set only in event mode");
        if (sizes[i] > BUS_BUFFER_BYTES) {
            instance_log(cc->inst, STATUS_ERROR, "logStatusError", "fmi3SetBinary: Rx_Data of %zu bytes is more than %d",
                         sizes[i], BUS_BUFFER_BYTES);
            return fmi3Error;
        }
        if (sizes[i] && !values[i]) return bus_refused(c, "fmi3SetBinary", vr[i], "given a null value");
        memcpy(cc->bus.rx, values[i], sizes[i]);
        cc->bus.rx_size = sizes[i];
    }
    return fmi3OK;
}

fmi3Status fmi3GetClock(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3Clock values[]) {
    size_t i;
    Component *cc = c;
    CHECK_INSTANCE(c);
    for (i = 0; i < nvr; i++) {
        if (vr[i] == TX_CLOCK_VR) {
            values[i] = cc->in_event_mode && cc->bus.tx_clock ? fmi3ClockActive : fmi3ClockInactive;
            cc->bus.tx_clock = 0; /* a triggered output clock ticks once */
        } else if (vr[i] == RX_CLOCK_VR) {
            values[i] = cc->bus.rx_clock ? fmi3ClockActive : fmi3ClockInactive;
        } else {
            return bus_refused(c, "fmi3GetClock", vr[i], "is no clock");
        }
    }
    return fmi3OK;
}

fmi3Status fmi3SetClock(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3Clock values[]) {
    size_t i;
    Component *cc = c;
    CHECK_INSTANCE(c);
    for (i = 0; i < nvr; i++) {
        if (vr[i] != RX_CLOCK_VR) return bus_refused(c, "fmi3SetClock", vr[i], "is no input clock");
        if (!cc->in_event_mode) return bus_refused(c, "fmi3SetClock", vr[i], "(Rx_Clock) ticks only in event mode");
        cc->bus.rx_clock = values[i] ? 1 : 0;
    }
    return fmi3OK;
}

fmi3Status fmi3EnterEventMode(fmi3Instance c) {
    Component *cc = c;
    CHECK_INSTANCE(c);
    if (instance_require(cc->inst, ALLOW(MODE_STEP), "fmi3EnterEventMode")) return fmi3Error;
    cc->in_event_mode = 1;
    return fmi3OK;
}

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance c, fmi3Boolean *discreteStatesNeedUpdate, fmi3Boolean *terminateSimulation,
                                    fmi3Boolean *nominalsChanged, fmi3Boolean *valuesChanged,
                                    fmi3Boolean *nextEventTimeDefined, fmi3Float64 *nextEventTime) {
    Component *cc = c;
    int received = 0;
    CHECK_INSTANCE(c);
    if (!cc->in_event_mode) {
        instance_log(cc->inst, STATUS_ERROR, "logStatusError", "fmi3UpdateDiscreteStates is allowed in event mode only");
        return fmi3Error;
    }
    if (cc->bus.rx_clock) { /* the Rx_Data of this tick: its frames change the inputs the bus feeds */
        bus_receive(&cc->bus, cc->inst, instance_time(cc->inst));
        cc->bus.rx_clock = 0;
        received = 1;
    }
    if (discreteStatesNeedUpdate) *discreteStatesNeedUpdate = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (nominalsChanged) *nominalsChanged = fmi3False;
    if (valuesChanged) *valuesChanged = received ? fmi3True : fmi3False;
    if (nextEventTimeDefined) *nextEventTimeDefined = fmi3False;
    if (nextEventTime) *nextEventTime = 0.0;
    return fmi3OK;
}

fmi3Status fmi3EnterStepMode(fmi3Instance c) {
    Component *cc = c;
    CHECK_INSTANCE(c);
    if (!cc->in_event_mode) {
        instance_log(cc->inst, STATUS_ERROR, "logStatusError", "fmi3EnterStepMode is allowed in event mode only");
        return fmi3Error;
    }
    cc->in_event_mode = 0;
    cc->bus.tx_size = 0; /* what this event's Tx_Clock carried has been sent */
    cc->bus.tx_clock = 0;
    return fmi3OK;
}
#else
fmi3Status fmi3GetBinary(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, size_t sizes[],
                         fmi3Binary values[], size_t nValues) {
    (void)vr; (void)nvr; (void)sizes; (void)values; (void)nValues;
    return unsupported(c, "fmi3GetBinary");
}
fmi3Status fmi3SetBinary(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const size_t sizes[],
                         const fmi3Binary values[], size_t nValues) {
    (void)vr; (void)nvr; (void)sizes; (void)values; (void)nValues;
    return unsupported(c, "fmi3SetBinary");
}
fmi3Status fmi3GetClock(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3Clock values[]) {
    (void)vr; (void)nvr; (void)values; return unsupported(c, "fmi3GetClock");
}
fmi3Status fmi3SetClock(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3Clock values[]) {
    (void)vr; (void)nvr; (void)values; return unsupported(c, "fmi3SetClock");
}
fmi3Status fmi3EnterEventMode(fmi3Instance c) { return unsupported(c, "fmi3EnterEventMode"); }
#endif

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance c, fmi3ValueReference vr, size_t *n) {
    (void)vr; (void)n; return unsupported(c, "fmi3GetNumberOfVariableDependencies");
}
fmi3Status fmi3GetVariableDependencies(fmi3Instance c, fmi3ValueReference dependent, size_t elementIndices[],
                                       fmi3ValueReference independents[], size_t independentElementIndices[],
                                       fmi3DependencyKind kinds[], size_t n) {
    (void)dependent; (void)elementIndices; (void)independents; (void)independentElementIndices; (void)kinds; (void)n;
    return unsupported(c, "fmi3GetVariableDependencies");
}
fmi3Status fmi3GetFMUState(fmi3Instance c, fmi3FMUState *s) { (void)s; return unsupported(c, "fmi3GetFMUState"); }
fmi3Status fmi3SetFMUState(fmi3Instance c, fmi3FMUState s) { (void)s; return unsupported(c, "fmi3SetFMUState"); }
fmi3Status fmi3FreeFMUState(fmi3Instance c, fmi3FMUState *s) { (void)s; return unsupported(c, "fmi3FreeFMUState"); }
fmi3Status fmi3SerializedFMUStateSize(fmi3Instance c, fmi3FMUState s, size_t *n) {
    (void)s; (void)n; return unsupported(c, "fmi3SerializedFMUStateSize");
}
fmi3Status fmi3SerializeFMUState(fmi3Instance c, fmi3FMUState s, fmi3Byte b[], size_t n) {
    (void)s; (void)b; (void)n; return unsupported(c, "fmi3SerializeFMUState");
}
fmi3Status fmi3DeserializeFMUState(fmi3Instance c, const fmi3Byte b[], size_t n, fmi3FMUState *s) {
    (void)s; (void)b; (void)n; return unsupported(c, "fmi3DeserializeFMUState");
}
fmi3Status fmi3GetDirectionalDerivative(fmi3Instance c, const fmi3ValueReference u[], size_t nu,
                                        const fmi3ValueReference k[], size_t nk, const fmi3Float64 s[], size_t ns,
                                        fmi3Float64 r[], size_t nr) {
    (void)u; (void)nu; (void)k; (void)nk; (void)s; (void)ns; (void)r; (void)nr;
    return unsupported(c, "fmi3GetDirectionalDerivative");
}
fmi3Status fmi3GetAdjointDerivative(fmi3Instance c, const fmi3ValueReference u[], size_t nu,
                                    const fmi3ValueReference k[], size_t nk, const fmi3Float64 s[], size_t ns,
                                    fmi3Float64 r[], size_t nr) {
    (void)u; (void)nu; (void)k; (void)nk; (void)s; (void)ns; (void)r; (void)nr;
    return unsupported(c, "fmi3GetAdjointDerivative");
}
fmi3Status fmi3EnterConfigurationMode(fmi3Instance c) { return unsupported(c, "fmi3EnterConfigurationMode"); }
fmi3Status fmi3ExitConfigurationMode(fmi3Instance c) { return unsupported(c, "fmi3ExitConfigurationMode"); }
fmi3Status fmi3GetIntervalDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3Float64 v[],
                                  fmi3IntervalQualifier q[]) {
    (void)vr; (void)nvr; (void)v; (void)q; return unsupported(c, "fmi3GetIntervalDecimal");
}
fmi3Status fmi3GetIntervalFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3UInt64 v[],
                                   fmi3UInt64 r[], fmi3IntervalQualifier q[]) {
    (void)vr; (void)nvr; (void)v; (void)r; (void)q; return unsupported(c, "fmi3GetIntervalFraction");
}
fmi3Status fmi3GetShiftDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3Float64 v[]) {
    (void)vr; (void)nvr; (void)v; return unsupported(c, "fmi3GetShiftDecimal");
}
fmi3Status fmi3GetShiftFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3UInt64 v[],
                                fmi3UInt64 r[]) {
    (void)vr; (void)nvr; (void)v; (void)r; return unsupported(c, "fmi3GetShiftFraction");
}
fmi3Status fmi3SetIntervalDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3Float64 v[]) {
    (void)vr; (void)nvr; (void)v; return unsupported(c, "fmi3SetIntervalDecimal");
}
fmi3Status fmi3SetIntervalFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3UInt64 v[],
                                   const fmi3UInt64 r[]) {
    (void)vr; (void)nvr; (void)v; (void)r; return unsupported(c, "fmi3SetIntervalFraction");
}
fmi3Status fmi3SetShiftDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3Float64 v[]) {
    (void)vr; (void)nvr; (void)v; return unsupported(c, "fmi3SetShiftDecimal");
}
fmi3Status fmi3SetShiftFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3UInt64 v[],
                                const fmi3UInt64 r[]) {
    (void)vr; (void)nvr; (void)v; (void)r; return unsupported(c, "fmi3SetShiftFraction");
}
fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance c) { return unsupported(c, "fmi3EvaluateDiscreteStates"); }
#ifndef GRAPPLE_BUS_CAN
fmi3Status fmi3UpdateDiscreteStates(fmi3Instance c, fmi3Boolean *a, fmi3Boolean *b, fmi3Boolean *d, fmi3Boolean *e,
                                    fmi3Boolean *f, fmi3Float64 *g) {
    (void)a; (void)b; (void)d; (void)e; (void)f; (void)g; return unsupported(c, "fmi3UpdateDiscreteStates");
}
#endif
fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance c) { return unsupported(c, "fmi3EnterContinuousTimeMode"); }
fmi3Status fmi3CompletedIntegratorStep(fmi3Instance c, fmi3Boolean a, fmi3Boolean *b, fmi3Boolean *d) {
    (void)a; (void)b; (void)d; return unsupported(c, "fmi3CompletedIntegratorStep");
}
fmi3Status fmi3SetTime(fmi3Instance c, fmi3Float64 t) { (void)t; return unsupported(c, "fmi3SetTime"); }
fmi3Status fmi3SetContinuousStates(fmi3Instance c, const fmi3Float64 x[], size_t n) {
    (void)x; (void)n; return unsupported(c, "fmi3SetContinuousStates");
}
fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance c, fmi3Float64 x[], size_t n) {
    (void)x; (void)n; return unsupported(c, "fmi3GetContinuousStateDerivatives");
}
fmi3Status fmi3GetEventIndicators(fmi3Instance c, fmi3Float64 x[], size_t n) {
    (void)x; (void)n; return unsupported(c, "fmi3GetEventIndicators");
}
fmi3Status fmi3GetContinuousStates(fmi3Instance c, fmi3Float64 x[], size_t n) {
    (void)x; (void)n; return unsupported(c, "fmi3GetContinuousStates");
}
fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance c, fmi3Float64 x[], size_t n) {
    (void)x; (void)n; return unsupported(c, "fmi3GetNominalsOfContinuousStates");
}
fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance c, size_t *n) {
    (void)n; return unsupported(c, "fmi3GetNumberOfEventIndicators");
}
fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance c, size_t *n) {
    (void)n; return unsupported(c, "fmi3GetNumberOfContinuousStates");
}
#ifndef GRAPPLE_BUS_CAN
fmi3Status fmi3EnterStepMode(fmi3Instance c) { return unsupported(c, "fmi3EnterStepMode"); }
#endif
fmi3Status fmi3GetOutputDerivatives(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3Int32 o[],
                                    fmi3Float64 v[], size_t nv) {
    (void)vr; (void)nvr; (void)o; (void)v; (void)nv; return unsupported(c, "fmi3GetOutputDerivatives");
}
fmi3Status fmi3ActivateModelPartition(fmi3Instance c, fmi3ValueReference vr, fmi3Float64 t) {
    (void)vr; (void)t; return unsupported(c, "fmi3ActivateModelPartition");
}
