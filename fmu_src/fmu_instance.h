/* Instance bookkeeping shared by the FMI 2.0 and FMI 3.0 wrappers: variable storage, call
 * sequencing and the call into the generated step function. No control math lives here. */
#ifndef GRAPPLE_FMU_INSTANCE_H
#define GRAPPLE_FMU_INSTANCE_H

#include <stddef.h>

/* Status codes share the numeric values of fmi2Status and fmi3Status. */
enum { STATUS_OK = 0, STATUS_WARNING = 1, STATUS_DISCARD = 2, STATUS_ERROR = 3, STATUS_FATAL = 4 };

typedef enum { KIND_REAL, KIND_INTEGER, KIND_BOOLEAN, KIND_ENUMERATION } VarKind; /* FMI 3 reads enumerations as Int64 */
typedef enum { CAUSALITY_INPUT, CAUSALITY_PARAMETER, CAUSALITY_OUTPUT } VarCausality;

typedef struct {
    const char *name;
    int offset; /* first scalar in Instance.values */
    int size;
    VarKind kind;
    VarCausality causality;
} VarInfo;

typedef enum {
    MODE_INSTANTIATED,
    MODE_INITIALIZATION,
    MODE_STEP,
    MODE_TERMINATED,
    MODE_ERROR
} InstanceMode;

typedef struct {
    int var; /* index in the variable table */
    double min, max;
} ParameterRange;

typedef void (*LogFunction)(void *env, const char *instance_name, int status, const char *category,
                            const char *message);

typedef struct Instance Instance;

/* Linkage of the functions below. The FMU is one translation unit (the generated fmu.c includes every
 * source and defines GRAPPLE_INTERNAL as static), so nothing but the FMI functions is visible outside:
 * several source FMUs link into one program. Compiled file by file, they are ordinary externs. */
#ifndef GRAPPLE_INTERNAL
#define GRAPPLE_INTERNAL
#endif

GRAPPLE_INTERNAL Instance *instance_new(const char *name, LogFunction log, void *env);
GRAPPLE_INTERNAL void instance_free(Instance *inst);
GRAPPLE_INTERNAL int instance_reset(Instance *inst);
/* Switch the log categories on or off: all of them (n = 0), or those named; an unknown name is an
 * error, logged, and changes nothing. */
GRAPPLE_INTERNAL int instance_set_debug_logging(Instance *inst, int on, size_t n, const char *const names[],
                                                const char *caller);
GRAPPLE_INTERNAL int instance_setup_experiment(Instance *inst, double start_time, const char *caller);
GRAPPLE_INTERNAL int instance_enter_initialization(Instance *inst, const char *caller);
GRAPPLE_INTERNAL int instance_exit_initialization(Instance *inst, const char *caller);
GRAPPLE_INTERNAL int instance_terminate(Instance *inst, const char *caller);
GRAPPLE_INTERNAL int instance_do_step(Instance *inst, double current_time, double step_size, const char *caller);
GRAPPLE_INTERNAL double instance_time(const Instance *inst);
/* The variables' storage, for the FMU's CAN terminal (offsets from grapple_model.h). */
GRAPPLE_INTERNAL double *instance_values(Instance *inst);

/* Look up a variable for reading or writing by its value reference: FMI 3's (k >= 1 is variable k - 1
 * of the table, arrays whole; 0 is time, the wrapper's) or FMI 2's (the scalar index). Checks that the
 * reference exists, the kind, and whether the variable may be set now; every refusal is logged. On
 * success *slot points at its first scalar. */
GRAPPLE_INTERNAL int instance_variable(Instance *inst, unsigned vr, VarKind kind, int for_set, double **slot, int *size,
                                       const char *caller);
GRAPPLE_INTERNAL int instance_scalar(Instance *inst, unsigned vr, VarKind kind, int for_set, double **slot,
                                     const char *caller);
GRAPPLE_INTERNAL int instance_unknown_reference(Instance *inst, unsigned vr, const char *caller);
/* `caller` is the FMI function's name: every error message starts with it. */
/* Check that a call is allowed in the current mode; logs and returns STATUS_ERROR if not. */
GRAPPLE_INTERNAL int instance_require(Instance *inst, unsigned allowed_modes, const char *caller);
GRAPPLE_INTERNAL void instance_log(Instance *inst, int status, const char *category, const char *format, ...);

#define ALLOW(mode) (1u << (mode))
#define ALLOW_ALL_LIVE (ALLOW(MODE_INSTANTIATED) | ALLOW(MODE_INITIALIZATION) | ALLOW(MODE_STEP) | \
                        ALLOW(MODE_TERMINATED) | ALLOW(MODE_ERROR))

GRAPPLE_INTERNAL int grapple_variable_count(void);
GRAPPLE_INTERNAL int grapple_variable_size(int var_index); /* scalars in a variable of the table */
GRAPPLE_INTERNAL const char *grapple_instantiation_token(void);

#endif
