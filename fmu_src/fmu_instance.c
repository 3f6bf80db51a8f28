/* Instance bookkeeping for the Grapple FMUs, planner and plant alike (see fmu_instance.h). */
#include "fmu_instance.h"

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "grapple_model.h" /* generated: variable table, start values, state size, the CasADi step */

struct Instance {
    char name[128];
    LogFunction log;
    void *env;
    unsigned log_mask; /* one bit per entry of LOG_CATEGORIES */
    InstanceMode mode;
    double time;
    double values[GRAPPLE_N_VALUES];
    double state[GRAPPLE_N_STATE];
    double state_next[GRAPPLE_N_STATE];
    const casadi_real **arg;
    casadi_real **res;
    casadi_int *iw;
    casadi_real *w;
#if GRAPPLE_N_NOISE > 0
    unsigned long long rng; /* SplitMix64 state, seeded from the seed parameter at initialization */
    double noise[GRAPPLE_N_NOISE]; /* the draws of one call: GRAPPLE_N_UNIFORM uniforms, then normals */
#endif
};

static const char *MODE_NAMES[] = {"instantiated", "initialization", "step", "terminated", "error"};
/* the categories declared in modelDescription.xml (the model's, from build.py; warnings and errors first) */
static const char *LOG_CATEGORIES[] = GRAPPLE_LOG_CATEGORIES;
#define N_LOG_CATEGORIES ((int)(sizeof LOG_CATEGORIES / sizeof LOG_CATEGORIES[0]))

static int category_index(const char *name) {
    int i;
    for (i = 0; name && i < N_LOG_CATEGORIES; i++)
        if (strcmp(name, LOG_CATEGORIES[i]) == 0) return i;
    return -1;
}

int grapple_variable_count(void) { return GRAPPLE_N_VARS; }
int grapple_variable_size(int var_index) { return GRAPPLE_VARS[var_index].size; }
const char *grapple_instantiation_token(void) { return GRAPPLE_INSTANTIATION_TOKEN; }

void instance_log(Instance *inst, int status, const char *category, const char *format, ...) {
    char message[512];
    va_list args;
    int category_bit = category_index(category);
    if (!inst->log || category_bit < 0 || !(inst->log_mask & (1u << category_bit))) return;
    va_start(args, format);
    vsnprintf(message, sizeof message, format, args);
    va_end(args);
    inst->log(inst->env, inst->name, status, category, message);
}

static void load_start_values(Instance *inst) {
    memcpy(inst->values, GRAPPLE_START, sizeof inst->values);
    memcpy(inst->state, GRAPPLE_STATE_START, sizeof inst->state);
    inst->time = 0.0;
}

Instance *instance_new(const char *name, LogFunction log, void *env) {
    casadi_int n_arg, n_res, n_iw, n_w;
    Instance *inst = calloc(1, sizeof *inst);
    if (!inst) return NULL;
    strncpy(inst->name, name ? name : "grapple", sizeof inst->name - 1);
    inst->log = log;
    inst->env = env;
    if (grapple_step_work(&n_arg, &n_res, &n_iw, &n_w)) {
        free(inst);
        return NULL;
    }
#ifdef GRAPPLE_HAS_INIT
    { /* one set of work arrays serves both functions: the larger of each */
        casadi_int a, r, iw, w;
        if (grapple_init_work(&a, &r, &iw, &w)) {
            free(inst);
            return NULL;
        }
        n_arg = a > n_arg ? a : n_arg;
        n_res = r > n_res ? r : n_res;
        n_iw = iw > n_iw ? iw : n_iw;
        n_w = w > n_w ? w : n_w;
    }
#endif
    inst->arg = calloc((size_t)n_arg + 1, sizeof *inst->arg);
    inst->res = calloc((size_t)n_res + 1, sizeof *inst->res);
    inst->iw = calloc((size_t)n_iw + 1, sizeof *inst->iw);
    inst->w = calloc((size_t)n_w + 1, sizeof *inst->w);
    if (!inst->arg || !inst->res || !inst->iw || !inst->w) {
        instance_free(inst);
        return NULL;
    }
    load_start_values(inst);
    inst->mode = MODE_INSTANTIATED;
    return inst;
}

void instance_free(Instance *inst) {
    if (!inst) return;
    free(inst->arg);
    free(inst->res);
    free(inst->iw);
    free(inst->w);
    free(inst);
}

int instance_require(Instance *inst, unsigned allowed_modes, const char *caller) {
    if (allowed_modes & ALLOW(inst->mode)) return STATUS_OK;
    instance_log(inst, STATUS_ERROR, "logStatusError", "%s is not allowed in %s mode", caller,
                 MODE_NAMES[inst->mode]);
    return STATUS_ERROR;
}

int instance_reset(Instance *inst) {
    load_start_values(inst);
    inst->mode = MODE_INSTANTIATED;
    return STATUS_OK;
}

int instance_set_debug_logging(Instance *inst, int on, size_t n, const char *const names[], const char *caller) {
    unsigned mask = 0;
    size_t i;
    if (n == 0) {
        inst->log_mask = on ? (1u << N_LOG_CATEGORIES) - 1u : 0u;
        return STATUS_OK;
    }
    for (i = 0; i < n; i++) {
        int k = category_index(names ? names[i] : NULL);
        if (k < 0) {
            unsigned saved = inst->log_mask;
            inst->log_mask |= 1u << 1; /* the error is said even with logging off for this category */
            instance_log(inst, STATUS_ERROR, "logStatusError",
                         "%s: unknown log category '%s' (known: %s)", caller, names && names[i] ? names[i] : "(null)", GRAPPLE_LOG_CATEGORY_LIST);
            inst->log_mask = saved;
            return STATUS_ERROR;
        }
        mask |= 1u << k;
    }
    inst->log_mask = on ? inst->log_mask | mask : inst->log_mask & ~mask;
    return STATUS_OK;
}

int instance_setup_experiment(Instance *inst, double start_time, const char *caller) {
    if (instance_require(inst, ALLOW(MODE_INSTANTIATED), caller)) return STATUS_ERROR;
    if (!isfinite(start_time)) {
        instance_log(inst, STATUS_ERROR, "logStatusError", "%s: start time is not finite", caller);
        return STATUS_ERROR;
    }
    inst->time = start_time;
    return STATUS_OK;
}

int instance_enter_initialization(Instance *inst, const char *caller) {
    if (instance_require(inst, ALLOW(MODE_INSTANTIATED), caller)) return STATUS_ERROR;
    inst->mode = MODE_INITIALIZATION;
    return STATUS_OK;
}

/* Every parameter finite and inside its declared range, else the first one that is not, logged. */
static int check_parameters(Instance *inst, const char *caller) {
    int i, r, k;
    for (i = 0; i < GRAPPLE_N_VARS; i++) {
        const VarInfo *var = &GRAPPLE_VARS[i];
        if (var->causality != CAUSALITY_PARAMETER) continue;
        for (k = 0; k < var->size; k++) {
            if (!isfinite(inst->values[var->offset + k])) {
                instance_log(inst, STATUS_ERROR, "logStatusError",
                             "%s: parameter %s is not finite", caller, var->name);
                return STATUS_ERROR;
            }
        }
    }
    for (r = 0; r < GRAPPLE_N_RANGES; r++) {
        const VarInfo *var = &GRAPPLE_VARS[GRAPPLE_RANGES[r].var];
        for (k = 0; k < var->size; k++) {
            double v = inst->values[var->offset + k];
            if (v < GRAPPLE_RANGES[r].min || v > GRAPPLE_RANGES[r].max) {
                instance_log(inst, STATUS_ERROR, "logStatusError",
                             "%s: parameter %s = %g is outside its range [%g, %g]", caller, var->name, v,
                             GRAPPLE_RANGES[r].min, GRAPPLE_RANGES[r].max);
                return STATUS_ERROR;
            }
        }
    }
    return STATUS_OK;
}

#if GRAPPLE_N_NOISE > 0
/* SplitMix64 (Steele, Lea and Flood 2014): small, fast, and the same stream on every platform. */
static unsigned long long next_random(Instance *inst) {
    unsigned long long z = (inst->rng += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}

static double uniform(Instance *inst) { return (double)(next_random(inst) >> 11) * (1.0 / 9007199254740992.0); }

/* The draws of one call of the model's functions: uniforms in [0, 1), then standard normals (Box-Muller). */
static void draw_noise(Instance *inst) {
    int i;
    for (i = 0; i < GRAPPLE_N_UNIFORM; i++) inst->noise[i] = uniform(inst);
    for (; i < GRAPPLE_N_NOISE; i++) {
        double u1 = 1.0 - uniform(inst), u2 = uniform(inst);
        inst->noise[i] = sqrt(-2.0 * log(u1)) * cos(6.283185307179586 * u2);
    }
}
#endif

#ifdef GRAPPLE_HAS_INIT
/* The state and outputs at the start time, from the parameters (a plant's poses and sensors). */
static int initialize_model(Instance *inst, const char *caller) {
    inst->rng = (unsigned long long)inst->values[GRAPPLE_SEED_VALUE];
    draw_noise(inst);
    inst->arg[0] = inst->values + GRAPPLE_PARAMETER_OFFSET;
    inst->arg[1] = inst->noise;
    inst->res[0] = inst->state;
    inst->res[1] = inst->values + GRAPPLE_OUTPUT_OFFSET;
    if (grapple_init(inst->arg, inst->res, inst->iw, inst->w, 0)) {
        instance_log(inst, STATUS_ERROR, "logStatusError", "%s: the model's initialization failed", caller);
        return STATUS_ERROR;
    }
    return STATUS_OK;
}
#endif

int instance_exit_initialization(Instance *inst, const char *caller) {
    if (instance_require(inst, ALLOW(MODE_INITIALIZATION), caller)) return STATUS_ERROR;
    if (check_parameters(inst, caller)) {
        inst->mode = MODE_ERROR;
        return STATUS_ERROR;
    }
#ifdef GRAPPLE_HAS_INIT
    if (initialize_model(inst, caller)) {
        inst->mode = MODE_ERROR;
        return STATUS_ERROR;
    }
#endif
    inst->mode = MODE_STEP;
    return STATUS_OK;
}

int instance_terminate(Instance *inst, const char *caller) {
    if (instance_require(inst, ALLOW(MODE_STEP) | ALLOW(MODE_ERROR), caller)) return STATUS_ERROR;
    inst->mode = MODE_TERMINATED;
    return STATUS_OK;
}

double instance_time(const Instance *inst) { return inst->time; }

double *instance_values(Instance *inst) { return inst->values; }

int instance_do_step(Instance *inst, double current_time, double step_size, const char *caller) {
    int i, non_finite = 0, status = STATUS_OK;
    casadi_real t = current_time, h = step_size;
#ifdef GRAPPLE_PHASE_VALUE
    double previous_fault = inst->values[GRAPPLE_FAULT_VALUE], previous_phase = inst->values[GRAPPLE_PHASE_VALUE];
#endif
    if (instance_require(inst, ALLOW(MODE_STEP), caller)) return STATUS_ERROR;
    if (!(step_size > 0.0) || !isfinite(step_size)) {
        instance_log(inst, STATUS_ERROR, "logStatusError", "%s: communication step size %g must be positive",
                     caller, step_size);
        return STATUS_ERROR;
    }
    if (!isfinite(current_time) || fabs(current_time - inst->time) > 1e-9 * (1.0 + fabs(inst->time))) {
        instance_log(inst, STATUS_ERROR, "logStatusError",
                     "%s at t = %.17g, but the FMU is at t = %.17g", caller, current_time, inst->time);
        return STATUS_ERROR;
    }
    for (i = 0; i < GRAPPLE_N_INPUT_VALUES; i++) non_finite += !isfinite(inst->values[i]);
    if (non_finite) {
#ifdef GRAPPLE_REFUSES_NON_FINITE_INPUTS /* a plant cannot move a joint at NaN rad/s: nothing steps */
        instance_log(inst, STATUS_ERROR, "logStatusError", "%s: %d non-finite input value(s) at t = %g", caller,
                     non_finite, current_time);
        return STATUS_ERROR;
#else /* the planner's step replaces them and goes to SAFE_STOP */
        instance_log(inst, STATUS_WARNING, "logStatusWarning",
                     "%d non-finite input value(s) at t = %g: SAFE_STOP", non_finite, current_time);
        status = STATUS_WARNING;
#endif
    }
    inst->arg[0] = inst->state;
    inst->arg[1] = inst->values + GRAPPLE_INPUT_OFFSET;
    inst->arg[2] = inst->values + GRAPPLE_PARAMETER_OFFSET;
    inst->arg[3] = &t;
    inst->arg[4] = &h;
    inst->res[0] = inst->state_next;
    inst->res[1] = inst->values + GRAPPLE_OUTPUT_OFFSET;
#if GRAPPLE_N_NOISE > 0
    draw_noise(inst);
    inst->arg[5] = inst->noise;
#endif
    if (grapple_step(inst->arg, inst->res, inst->iw, inst->w, 0)) {
        instance_log(inst, STATUS_ERROR, "logStatusError", "%s: the step function failed", caller);
        inst->mode = MODE_ERROR;
        return STATUS_ERROR;
    }
    /* Last line of defence: the step function sanitizes its inputs, so this never fires unless
     * a parameter was set to a non-finite value. (A plant's readings may carry NaN on purpose: its
     * non_finite sensor fault.) */
    for (i = 0; GRAPPLE_CHECKS_OUTPUTS && i < GRAPPLE_N_OUTPUT_VALUES; i++) {
        if (!isfinite(inst->values[GRAPPLE_OUTPUT_OFFSET + i])) {
            instance_log(inst, STATUS_ERROR, "logStatusError", "%s: non-finite output (check the parameters)", caller);
            memset(inst->values + GRAPPLE_OUTPUT_OFFSET, 0, GRAPPLE_N_OUTPUT_VALUES * sizeof(double));
            inst->mode = MODE_ERROR;
            return STATUS_ERROR;
        }
    }
#ifdef GRAPPLE_PHASE_VALUE
    if (inst->values[GRAPPLE_PHASE_VALUE] != previous_phase)
        instance_log(inst, STATUS_OK, "grapplePhase", "t = %g: phase %g -> %g", current_time, previous_phase,
                     inst->values[GRAPPLE_PHASE_VALUE]);
    if (inst->values[GRAPPLE_FAULT_VALUE] != previous_fault)
        instance_log(inst, STATUS_OK, "grappleSafeStop", "t = %g: SAFE_STOP, fault %g (see the fault variable)",
                     current_time, inst->values[GRAPPLE_FAULT_VALUE]);
    if (inst->values[GRAPPLE_FAULT_VALUE] == GRAPPLE_FAULT_IMPLAUSIBLE_INPUT && previous_fault != GRAPPLE_FAULT_IMPLAUSIBLE_INPUT) {
        instance_log(inst, STATUS_WARNING, "logStatusWarning",
                     "an input beyond its plausibility bound (plausible_* parameters) at t = %g: SAFE_STOP", current_time);
        status = STATUS_WARNING;
    }
#endif
    memcpy(inst->state, inst->state_next, sizeof inst->state);
    inst->time = current_time + step_size;
    return status;
}

static int check_access(Instance *inst, const VarInfo *var, VarKind kind, int for_set, const char *caller) {
    static const char *KIND_NAMES[] = {"real", "integer", "boolean", "enumeration"};
    if (var->kind != kind) {
        instance_log(inst, STATUS_ERROR, "logStatusError", "%s: variable %s is %s, not %s", caller, var->name,
                     KIND_NAMES[var->kind], KIND_NAMES[kind]);
        return STATUS_ERROR;
    }
    if (!for_set) return instance_require(inst, ALLOW_ALL_LIVE, caller);
    if (var->causality == CAUSALITY_OUTPUT) {
        instance_log(inst, STATUS_ERROR, "logStatusError", "%s: output %s cannot be set", caller, var->name);
        return STATUS_ERROR;
    }
    if (var->causality == CAUSALITY_PARAMETER)
        return instance_require(inst, ALLOW(MODE_INSTANTIATED) | ALLOW(MODE_INITIALIZATION), caller);
    return instance_require(inst, ALLOW(MODE_INSTANTIATED) | ALLOW(MODE_INITIALIZATION) | ALLOW(MODE_STEP),
                            caller);
}

int instance_unknown_reference(Instance *inst, unsigned vr, const char *caller) {
    instance_log(inst, STATUS_ERROR, "logStatusError", "%s: unknown value reference %u", caller, vr);
    return STATUS_ERROR;
}

int instance_variable(Instance *inst, unsigned vr, VarKind kind, int for_set, double **slot, int *size,
                      const char *caller) {
    const VarInfo *var;
    if (vr < 1 || vr > (unsigned)GRAPPLE_N_VARS) return instance_unknown_reference(inst, vr, caller);
    var = &GRAPPLE_VARS[vr - 1];
    if (check_access(inst, var, kind, for_set, caller)) return STATUS_ERROR;
    *slot = inst->values + var->offset;
    *size = var->size;
    return STATUS_OK;
}

int instance_scalar(Instance *inst, unsigned vr, VarKind kind, int for_set, double **slot, const char *caller) {
    if (vr >= (unsigned)GRAPPLE_N_VALUES) return instance_unknown_reference(inst, vr, caller);
    if (check_access(inst, &GRAPPLE_VARS[GRAPPLE_SCALAR_VAR[vr]], kind, for_set, caller)) return STATUS_ERROR;
    *slot = inst->values + vr;
    return STATUS_OK;
}
