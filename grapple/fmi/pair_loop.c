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
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include "fmi2FunctionTypes.h"
#include "fmi3FunctionTypes.h"

enum { KIND_REAL = 0, KIND_INTEGER = 1, KIND_BOOLEAN = 2, KIND_INT64 = 3, KIND_COUNT = 4 };
enum { CALL_SET = 1, CALL_DO_STEP = 2, CALL_GET = 3, CALL_TERMINATED = 4, CALL_EVENT = 5 };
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

/* doStep by h; *terminated: the FMU asked to stop; *event: it needs an event (FMI 3) */
static int do_step(PairFmu *f, double h, int *terminated, int *event) {
    int status;
    *terminated = *event = 0;
    if (f->version == 2) {
        status = ((fmi2DoStepTYPE *)f->do_step)(f->instance, f->time, h, fmi2True);
    } else {
        fmi3Boolean needed = fmi3False, terminate = fmi3False, early = fmi3False;
        fmi3Float64 last = f->time;
        status = ((fmi3DoStepTYPE *)f->do_step)(f->instance, f->time, h, fmi3True, &needed, &terminate, &early, &last);
        *terminated = terminate || early;
        *event = needed;
    }
    if (status <= fmi2Warning) f->time += h;
    return status;
}

/* The largest group this loop can move (Python checks its groups against it). */
size_t pair_max_group_values(void) { return MAX_GROUP_VALUES; }

/* ------------------------------------------------------------------ FMI-LS-BUS between network FMUs
 * Two FMI 3 network FMUs, each with one CAN bus terminal (Rx_Data, Tx_Data and their clocks), joined
 * either directly (the standard's ideal connection: what one sends reaches the other at its next
 * communication point, unchanged) or through a simple bus simulation: frames take the bus one at a
 * time for their bit time at the configured baud rate, the lowest identifier winning arbitration
 * among those waiting, and reach the other FMU at its first communication point after their last bit;
 * faults (HIL's can_loss, can_corrupt, can_delay on the first FMU's frames, drive_silent on one
 * joint's state frames of the second) are injected there. Every frame on the bus is logged. */
#define GRAPPLE_INTERNAL static
#include "ls_bus_can.c"

#define BUS_QUEUE 4096  /* frames in flight */
#define BUS_BUFFER 16384 /* one Rx_Data */
#define BUS_FAULTS 8

typedef struct {
    void *enter_event_mode, *update_discrete_states, *enter_step_mode, *get_clock, *set_clock, *get_binary, *set_binary;
    unsigned int rx_data, tx_data, rx_clock, tx_clock;
} BusTerminal;

typedef struct {
    double t;       /* when it was on the bus: the sender's communication point (direct), its last bit (simulated) */
    uint32_t id;
    uint8_t sender; /* 0 the first FMU, 1 the second */
    uint8_t dlc, data[8], extended, pad[5];
} BusFrame;

typedef struct {
    int kind;       /* BUS_LOSS, BUS_CORRUPT, BUS_DELAY, BUS_SILENT */
    int joint;      /* BUS_SILENT: the joint whose state frames are lost */
    double start, end, probability, delay;
} BusFault;

enum { BUS_LOSS = 1, BUS_CORRUPT = 2, BUS_DELAY = 3, BUS_SILENT = 4 };

typedef struct {
    double ready;   /* when it may take the bus */
    uint32_t id;
    uint8_t sender, dlc, data[8], extended, pad;
    long order;     /* FIFO among equal identifiers */
} InFlight;

typedef struct {
    int simulated;
    double bit_time;            /* s per bit: 1 / the baud rate the FMUs configured (1 Mbit/s until they do) */
    uint32_t state_base, rate_base; /* the second FMU's joint state and rate identifiers: base + joint */
    BusFault faults[BUS_FAULTS];
    int n_faults;
    uint64_t rng;
    /* the operations each FMU gets at its next communication point, as LS-BUS bytes */
    uint8_t pending[2][BUS_BUFFER];
    size_t pending_size[2];
    uint8_t scratch[BUS_BUFFER]; /* a Tx_Data copied out (see bus_collect) */
    InFlight queue[BUS_QUEUE];
    int n_queue;
    long order;
    double bus_free;            /* the simulated bus is idle from here */
    BusFrame *log;
    long log_capacity, n_log;
    /* counters */
    long delivered, lost, corrupted, delayed, silenced, overflow, format_errors;
} PairBus;

static uint64_t bus_random(PairBus *bus) { /* SplitMix64, as the FMUs' own noise */
    uint64_t z = (bus->rng += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}

static double bus_uniform(PairBus *bus) { return (double)(bus_random(bus) >> 11) * (1.0 / 9007199254740992.0); }

static void bus_log(PairBus *bus, double t, int sender, const lsb_operation *op) {
    BusFrame *f;
    if (bus->n_log >= bus->log_capacity) {
        bus->overflow++;
        return;
    }
    f = &bus->log[bus->n_log++];
    memset(f, 0, sizeof *f);
    f->t = t, f->id = op->id, f->sender = (uint8_t)sender, f->extended = op->ide;
    f->dlc = (uint8_t)(op->data_length > 8 ? 8 : op->data_length);
    memcpy(f->data, op->data, f->dlc);
}

static void bus_forward(PairBus *bus, int to, const lsb_operation *op) {
    lsb_buffer b = {bus->pending[to], BUS_BUFFER, bus->pending_size[to]};
    if (lsb_write(&b, op) == 0) bus->pending_size[to] = b.used;
    else bus->overflow++;
}

static const BusFault *active_fault(const PairBus *bus, int kind, double t) {
    int i;
    for (i = 0; i < bus->n_faults; i++)
        if (bus->faults[i].kind == kind && t >= bus->faults[i].start && t < bus->faults[i].end) return &bus->faults[i];
    return NULL;
}

/* A Transmit from `sender` at time t onto the simulated bus, through the faults. */
static void bus_enqueue(PairBus *bus, int sender, const lsb_operation *op, double t) {
    InFlight *f;
    const BusFault *fault;
    double ready = t;
    if (sender == 0 && (fault = active_fault(bus, BUS_LOSS, t)) && bus_uniform(bus) < fault->probability) {
        bus->lost++;
        return;
    }
    if (sender == 1 && (fault = active_fault(bus, BUS_SILENT, t)) &&
        (op->id == bus->state_base + (uint32_t)fault->joint || op->id == bus->rate_base + (uint32_t)fault->joint)) {
        bus->silenced++;
        return;
    }
    if (sender == 0 && (fault = active_fault(bus, BUS_DELAY, t)) && bus_uniform(bus) < fault->probability) {
        ready += fault->delay;
        bus->delayed++;
    }
    if (bus->n_queue >= BUS_QUEUE || op->data_length > 8 || op->op != LSB_CAN_TRANSMIT) {
        bus->overflow++;
        return;
    }
    f = &bus->queue[bus->n_queue++];
    memset(f, 0, sizeof *f);
    f->ready = ready, f->id = op->id, f->sender = (uint8_t)sender, f->extended = op->ide;
    f->dlc = (uint8_t)op->data_length, f->order = bus->order++;
    memcpy(f->data, op->data, f->dlc);
    if (sender == 0 && (fault = active_fault(bus, BUS_CORRUPT, t)) && bus_uniform(bus) < fault->probability && f->dlc) {
        f->data[bus_random(bus) % f->dlc] ^= (uint8_t)(1u << (bus_random(bus) % 8)); /* one bit, after the CRC */
        bus->corrupted++;
    }
}

/* A classic data frame's bits on the wire: 11-bit identifier 47 + 8 per byte, 29-bit 67 + 8 per byte
 * (no stuff bits: a lower bound, as the standard leaves bit timing to the bus simulation). */
static double frame_bits(const InFlight *f) { return (f->extended ? 67.0 : 47.0) + 8.0 * f->dlc; }

/* Run the simulated bus up to time t: every frame whose last bit is at or before t goes to its
 * receiver's pending operations, in the order they won the bus. */
static void bus_run_until(PairBus *bus, double t) {
    for (;;) {
        int i, best = -1;
        double start, end, earliest = 1e300;
        if (bus->n_queue == 0) return;
        for (i = 0; i < bus->n_queue; i++) earliest = bus->queue[i].ready < earliest ? bus->queue[i].ready : earliest;
        start = bus->bus_free > earliest ? bus->bus_free : earliest;
        for (i = 0; i < bus->n_queue; i++) { /* arbitration: the lowest identifier among those waiting at `start` */
            const InFlight *q = &bus->queue[i];
            if (q->ready > start) continue;
            if (best < 0 || q->id < bus->queue[best].id || (q->id == bus->queue[best].id && q->order < bus->queue[best].order))
                best = i;
        }
        end = start + frame_bits(&bus->queue[best]) * bus->bit_time;
        if (end > t) return;
        {
            InFlight f = bus->queue[best];
            lsb_operation op;
            memset(&op, 0, sizeof op);
            op.op = LSB_CAN_TRANSMIT, op.id = f.id, op.ide = f.extended, op.data_length = f.dlc, op.data = f.data;
            bus->queue[best] = bus->queue[--bus->n_queue];
            bus->bus_free = end;
            bus_forward(bus, 1 - f.sender, &op);
            bus_log(bus, end, f.sender, &op);
            bus->delivered++;
        }
    }
}

/* What an FMU put into Tx_Data at time t: to the other FMU (direct) or onto the bus (simulated). */
static void bus_take(PairBus *bus, int sender, const uint8_t *bytes, size_t size, double t) {
    size_t pos = 0;
    lsb_operation op;
    int read;
    while ((read = lsb_read(bytes, size, &pos, &op)) != 0) {
        if (read < 0) { /* not a well-formed operation: the sender gets the Format Error */
            bus->format_errors++;
            bus_forward(bus, sender, &op);
            continue;
        }
        if (op.op == LSB_CONFIGURATION && op.parameter == LSB_CAN_BAUDRATE && op.value > 0 && bus->simulated)
            bus->bit_time = 1.0 / op.value;
        if (!bus->simulated) { /* a transmit, a wake-up or a peer's Format Error goes across; Configuration
                                * and Status are a bus simulation's, and there is none */
            if (op.op == LSB_CAN_TRANSMIT) {
                bus_log(bus, t, sender, &op);
                bus->delivered++;
            }
            if (op.op != LSB_CONFIGURATION && op.op != LSB_STATUS) bus_forward(bus, 1 - sender, &op);
        } else if (op.op == LSB_CAN_TRANSMIT) {
            bus_enqueue(bus, sender, &op, t);
        } else if (op.op == LSB_FORMAT_ERROR) {
            bus_forward(bus, 1 - sender, &op);
        } /* Configuration and Status are the bus simulation's own; nothing else is sent by our FMUs */
    }
}

/* In event mode: the FMU's Tx_Data if its Tx_Clock ticked, to the bus. */
static int bus_collect(PairFmu *f, const BusTerminal *term, PairBus *bus, int side) {
    fmi3Clock tick = fmi3ClockInactive;
    int status = ((fmi3GetClockTYPE *)term->get_clock)(f->instance, &term->tx_clock, 1, &tick);
    if (status > fmi3Warning || !tick) return status;
    {
        /* FMI 3 has the FMU point `value` at its own bytes; an FMU made with fmi-export 0.3.0 copies into
         * the importer's buffer instead, up to `size`: offering one serves both */
        size_t size = sizeof bus->scratch;
        fmi3Binary value = bus->scratch;
        status = ((fmi3GetBinaryTYPE *)term->get_binary)(f->instance, &term->tx_data, 1, &size, &value, 1);
        if (status <= fmi3Warning && size) bus_take(bus, side, value, size, f->time);
    }
    return status;
}

static int update_and_step_mode(PairFmu *f, const BusTerminal *term) {
    fmi3Boolean need = fmi3False, terminate = fmi3False, nominals = fmi3False, values = fmi3False, next = fmi3False;
    fmi3Float64 next_time = 0.0;
    int status = ((fmi3UpdateDiscreteStatesTYPE *)term->update_discrete_states)(f->instance, &need, &terminate, &nominals,
                                                                               &values, &next, &next_time);
    if (status > fmi3Warning) return status;
    return ((fmi3EnterStepModeTYPE *)term->enter_step_mode)(f->instance);
}

/* The operations waiting for an FMU, handed over in an event (entered here unless `in_event`). */
static int bus_deliver(PairFmu *f, const BusTerminal *term, PairBus *bus, int side, int in_event) {
    int status = 0;
    size_t size = bus->pending_size[side];
    if (!size && !in_event) return 0;
    if (!in_event && (status = ((fmi3EnterEventModeTYPE *)term->enter_event_mode)(f->instance)) > fmi3Warning) return status;
    if (size) {
        const fmi3Binary value = bus->pending[side];
        const fmi3Clock tick = fmi3ClockActive;
        if ((status = ((fmi3SetBinaryTYPE *)term->set_binary)(f->instance, &term->rx_data, 1, &size, &value, 1)) > fmi3Warning)
            return status;
        if ((status = ((fmi3SetClockTYPE *)term->set_clock)(f->instance, &term->rx_clock, 1, &tick)) > fmi3Warning)
            return status;
        bus->pending_size[side] = 0;
    }
    return update_and_step_mode(f, term);
}

/* After both FMUs left initialization (each in event mode, its first operations in Tx_Data): their
 * first exchange, then both in step mode. 0, or the failing FMU + 1 with its status in *status. */
int bus_start(PairFmu *a, PairFmu *b, const BusTerminal *terms, PairBus *bus, int *status) {
    PairFmu *fmus[2] = {a, b};
    int side;
    for (side = 0; side < 2; side++)
        if ((*status = bus_collect(fmus[side], &terms[side], bus, side)) > fmi3Warning) return side + 1;
    if (bus->simulated) bus_run_until(bus, a->time);
    for (side = 0; side < 2; side++)
        if ((*status = bus_deliver(fmus[side], &terms[side], bus, side, 1)) > fmi3Warning) return side + 1;
    return 0;
}

/* One FMU's share of a step: inputs, doStep, outputs; on a bus (`term` and `bus` not NULL), its frames to
 * the bus in the event it asked for. 0, or the failing call. */
static int advance(PairFmu *f, double h, double *row, int *status, const BusTerminal *term, PairBus *bus, int side) {
    size_t i;
    int terminated, event;
    for (i = 0; i < f->n_inputs; i++)
        if ((*status = set_group(f, &f->inputs[i], row)) > fmi2Warning) return CALL_SET;
    if ((*status = do_step(f, h, &terminated, &event)) > fmi2Warning) return CALL_DO_STEP;
    if (event && bus) {
        if ((*status = ((fmi3EnterEventModeTYPE *)term->enter_event_mode)(f->instance)) > fmi3Warning) return CALL_EVENT;
        if ((*status = bus_collect(f, term, bus, side)) > fmi3Warning) return CALL_EVENT;
        if ((*status = update_and_step_mode(f, term)) > fmi3Warning) return CALL_EVENT;
    }
    for (i = 0; i < f->n_outputs; i++)
        if ((*status = get_group(f, &f->outputs[i], row)) > fmi2Warning) return CALL_GET;
    return terminated ? CALL_TERMINATED : 0;
}

/* One FMU alone: its inputs from `row`, doStep by h, its outputs into `row`. 0, or the failing call
 * (CALL_*) with the FMI status in *status. */
int pair_step(PairFmu *f, double h, double *row, int *status) {
    *status = 0;
    return advance(f, h, row, status, NULL, NULL, 0);
}

/* Steps A then B `n_steps` times by h, appending the row after each step to `log` (n_steps rows of
 * `width`). Returns the steps completed; on a failed call, fills `error` and returns that count too
 * (the failing step is not logged). With a bus (`terms` and `bus` not NULL), the two are network FMUs:
 * after each one's step, what reached the other by its communication point is handed to it, and the
 * frames on the bus go to bus->log. */
long pair_run(PairFmu *a, PairFmu *b, const BusTerminal *terms, PairBus *bus, double h, long n_steps, double *row,
              size_t width, double *log, PairError *error) {
    long k;
    int status = 0, call;
    PairFmu *fmus[2] = {a, b};
    error->call = 0;
    for (k = 0; k < n_steps; k++) {
        int which;
        for (which = 0; which < 2; which++) {
            PairFmu *f = fmus[which], *next = fmus[1 - which];
            call = advance(f, h, row, &status, bus ? &terms[which] : NULL, bus, which);
            if (call != 0) {
                error->fmu = which, error->call = call, error->status = status, error->step = k;
                if (call != CALL_TERMINATED) return k;
            }
            if (!bus) continue;
            if (bus->simulated) bus_run_until(bus, next->time);
            if ((status = bus_deliver(next, &terms[1 - which], bus, 1 - which, 0)) > fmi3Warning) {
                error->fmu = 1 - which, error->call = CALL_EVENT, error->status = status, error->step = k;
                return k;
            }
        }
        memcpy(log + (size_t)k * width, row, width * sizeof(double));
        if (error->call == CALL_TERMINATED) return k + 1;
    }
    return k;
}

/* The bus's life, for pair_loop.py (the structure stays opaque to Python). */
PairBus *bus_new(int simulated, unsigned int state_base, unsigned int rate_base, unsigned long long seed) {
    PairBus *bus = calloc(1, sizeof *bus);
    if (!bus) return NULL;
    bus->simulated = simulated, bus->state_base = state_base, bus->rate_base = rate_base, bus->rng = seed;
    bus->bit_time = 1e-6;
    return bus;
}

int bus_add_fault(PairBus *bus, int kind, int joint, double start, double end, double probability, double delay) {
    BusFault *f;
    if (bus->n_faults >= BUS_FAULTS) return -1;
    f = &bus->faults[bus->n_faults++];
    f->kind = kind, f->joint = joint, f->start = start, f->end = end, f->probability = probability, f->delay = delay;
    return 0;
}

/* Where the next chunk's frames go (the count starts again). */
void bus_set_log(PairBus *bus, BusFrame *log, long capacity) { bus->log = log, bus->log_capacity = capacity, bus->n_log = 0; }
long bus_logged(const PairBus *bus) { return bus->n_log; }

/* delivered, lost, corrupted, delayed, silenced, overflow, format errors, in flight */
void bus_counters(const PairBus *bus, long out[8]) {
    out[0] = bus->delivered, out[1] = bus->lost, out[2] = bus->corrupted, out[3] = bus->delayed;
    out[4] = bus->silenced, out[5] = bus->overflow, out[6] = bus->format_errors, out[7] = bus->n_queue;
}

void bus_free(PairBus *bus) { free(bus); }
size_t bus_frame_size(void) { return sizeof(BusFrame); }
