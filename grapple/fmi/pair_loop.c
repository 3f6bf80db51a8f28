/* The master's inner loop for two co-simulation FMUs (the planner and a plant FMU), and one FMU's
 * step on its own (the planner's, in the HIL bridge and the master's stepped runs), compiled by
 * grapple/fmi/pair_loop.py on first use. Python sets the FMUs up through fmpy and hands over their
 * instances and FMI function pointers; this loop then steps both, moving every connected value
 * through one row of doubles, and logs the row after each step. It decides nothing: when to stop,
 * what to record and what the run means stay in Python, which calls it one chunk of steps at a time.
 *
 * Each step: write A's inputs from the row, A's doStep, read A's outputs into the row, then the same
 * for B. A value of any FMI type passes through a double (integers and booleans exactly).
 */
#include <stddef.h>
#include <string.h>
#include "fmi2FunctionTypes.h"
#include "fmi3FunctionTypes.h"

enum { KIND_REAL = 0, KIND_INTEGER = 1, KIND_BOOLEAN = 2, KIND_INT64 = 3, KIND_COUNT = 4 };
enum { CALL_SET = 1, CALL_DO_STEP = 2, CALL_GET = 3, CALL_TERMINATED = 4 };
#define MAX_GROUP_VALUES 512 /* the largest transfer group (values of one type moved in one call) */

typedef struct {
    int kind;
    const unsigned int *vrs; /* FMI 2: one per scalar; FMI 3: one per variable */
    size_t n_vrs;
    size_t n_values;
    const size_t *row_index; /* where each value sits in the row */
} PairGroup;

typedef struct {
    int version; /* 2 or 3 */
    void *instance;
    void *do_step;
    void *get[KIND_COUNT];
    void *set[KIND_COUNT];
    const PairGroup *inputs;
    size_t n_inputs;
    const PairGroup *outputs;
    size_t n_outputs;
    double time; /* the current communication point, advanced by h after every step */
} PairFmu;

typedef struct {
    int fmu;    /* 0 for A, 1 for B */
    int call;   /* CALL_* */
    int status; /* the FMI status returned */
    long step;  /* the step within the chunk */
} PairError;

typedef union {
    double reals[MAX_GROUP_VALUES];
    int ints[MAX_GROUP_VALUES];
    fmi3Boolean bools[MAX_GROUP_VALUES];
    fmi3Int64 longs[MAX_GROUP_VALUES];
} GroupValues;

static int set_group(const PairFmu *f, const PairGroup *g, const double *row) {
    GroupValues v; /* one group is of one type: its values in the FMI type the call takes */
    size_t i, n = g->n_values;
    const size_t *at = g->row_index;
    if (g->kind == KIND_REAL) {
        for (i = 0; i < n; i++) v.reals[i] = row[at[i]];
        return f->version == 2 ? ((fmi2SetRealTYPE *)f->set[KIND_REAL])(f->instance, g->vrs, g->n_vrs, v.reals)
                               : ((fmi3SetFloat64TYPE *)f->set[KIND_REAL])(f->instance, g->vrs, g->n_vrs, v.reals, n);
    }
    if (f->version == 2 || g->kind == KIND_INTEGER) { /* FMI 2 passes booleans and enumerations as int too */
        for (i = 0; i < n; i++) v.ints[i] = (int)row[at[i]];
        if (f->version == 2) return ((fmi2SetIntegerTYPE *)f->set[g->kind])(f->instance, g->vrs, g->n_vrs, v.ints);
        return ((fmi3SetInt32TYPE *)f->set[KIND_INTEGER])(f->instance, g->vrs, g->n_vrs, v.ints, n);
    }
    if (g->kind == KIND_BOOLEAN) {
        for (i = 0; i < n; i++) v.bools[i] = row[at[i]] != 0.0;
        return ((fmi3SetBooleanTYPE *)f->set[KIND_BOOLEAN])(f->instance, g->vrs, g->n_vrs, v.bools, n);
    }
    for (i = 0; i < n; i++) v.longs[i] = (fmi3Int64)row[at[i]];
    return ((fmi3SetInt64TYPE *)f->set[KIND_INT64])(f->instance, g->vrs, g->n_vrs, v.longs, n);
}

static int get_group(const PairFmu *f, const PairGroup *g, double *row) {
    GroupValues v; /* one group is of one type: its values in the FMI type the call takes */
    size_t i, n = g->n_values;
    const size_t *at = g->row_index;
    int status;
    if (g->kind == KIND_REAL) {
        status = f->version == 2 ? ((fmi2GetRealTYPE *)f->get[KIND_REAL])(f->instance, g->vrs, g->n_vrs, v.reals)
                                 : ((fmi3GetFloat64TYPE *)f->get[KIND_REAL])(f->instance, g->vrs, g->n_vrs, v.reals, n);
        for (i = 0; i < n; i++) row[at[i]] = v.reals[i];
    } else if (f->version == 2 || g->kind == KIND_INTEGER) {
        status = f->version == 2 ? ((fmi2GetIntegerTYPE *)f->get[g->kind])(f->instance, g->vrs, g->n_vrs, v.ints)
                                 : ((fmi3GetInt32TYPE *)f->get[KIND_INTEGER])(f->instance, g->vrs, g->n_vrs, v.ints, n);
        for (i = 0; i < n; i++) row[at[i]] = v.ints[i];
    } else if (g->kind == KIND_BOOLEAN) {
        status = ((fmi3GetBooleanTYPE *)f->get[KIND_BOOLEAN])(f->instance, g->vrs, g->n_vrs, v.bools, n);
        for (i = 0; i < n; i++) row[at[i]] = v.bools[i] ? 1.0 : 0.0;
    } else {
        status = ((fmi3GetInt64TYPE *)f->get[KIND_INT64])(f->instance, g->vrs, g->n_vrs, v.longs, n);
        for (i = 0; i < n; i++) row[at[i]] = (double)v.longs[i];
    }
    return status;
}

static int do_step(PairFmu *f, double h, int *terminated) {
    int status;
    *terminated = 0;
    if (f->version == 2) {
        status = ((fmi2DoStepTYPE *)f->do_step)(f->instance, f->time, h, fmi2True);
    } else {
        fmi3Boolean event = fmi3False, terminate = fmi3False, early = fmi3False;
        fmi3Float64 last = f->time;
        status = ((fmi3DoStepTYPE *)f->do_step)(f->instance, f->time, h, fmi3True, &event, &terminate, &early, &last);
        *terminated = terminate || early;
    }
    if (status <= fmi2Warning) f->time += h;
    return status;
}

/* One FMU's share of a step: inputs, doStep, outputs. 0, or the failing call. */
static int advance(PairFmu *f, double h, double *row, int *status) {
    size_t i;
    int terminated;
    for (i = 0; i < f->n_inputs; i++)
        if ((*status = set_group(f, &f->inputs[i], row)) > fmi2Warning) return CALL_SET;
    if ((*status = do_step(f, h, &terminated)) > fmi2Warning) return CALL_DO_STEP;
    for (i = 0; i < f->n_outputs; i++)
        if ((*status = get_group(f, &f->outputs[i], row)) > fmi2Warning) return CALL_GET;
    return terminated ? CALL_TERMINATED : 0;
}

/* Steps A then B `n_steps` times by h, appending the row after each step to `log` (n_steps rows of
 * `width`). Returns the steps completed; on a failed call, fills `error` and returns that count too
 * (the failing step is not logged). */
long pair_run(PairFmu *a, PairFmu *b, double h, long n_steps, double *row, size_t width, double *log,
              PairError *error) {
    long k;
    int status = 0, call;
    PairFmu *fmus[2] = {a, b};
    error->call = 0;
    for (k = 0; k < n_steps; k++) {
        int which;
        for (which = 0; which < 2; which++) {
            if ((call = advance(fmus[which], h, row, &status)) != 0) {
                error->fmu = which;
                error->call = call;
                error->status = status;
                error->step = k;
                if (call != CALL_TERMINATED) return k;
            }
        }
        memcpy(log + (size_t)k * width, row, width * sizeof(double));
        if (error->call == CALL_TERMINATED) return k + 1;
    }
    return k;
}

/* One FMU alone: its inputs from `row`, doStep by h, its outputs into `row`. 0, or the failing call
 * (CALL_*) with the FMI status in *status. */
int pair_step(PairFmu *f, double h, double *row, int *status) {
    *status = 0;
    return advance(f, h, row, status);
}

/* The largest group this loop can move (Python checks its groups against it). */
size_t pair_max_group_values(void) { return MAX_GROUP_VALUES; }
