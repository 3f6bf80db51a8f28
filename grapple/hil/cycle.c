/* The HIL bridge's cycle from the FMU's inputs to the commands on the wire, in one call
   (grapple/hil/cycle.py loads it): the planner's step (the pair loop's pair_step), the joint
   commands made from its rate and acceleration outputs (the frame core's gc_joint_commands) and,
   where the link takes them directly, sealed and written to its socket (gc_link_send). The three
   come in as function pointers from their own libraries, so this file knows neither the FMI nor the
   CAN frames: only the order, and when each part ended (CLOCK_MONOTONIC, time.monotonic()'s clock). */

#define _POSIX_C_SOURCE 200809L /* clock_gettime under -std=c99 */

#include <stddef.h>
#include <time.h>

typedef int (*step_fn)(void *fmu, double h, double *row, int *status);
typedef long (*commands_fn)(void *table, long n, const double *rate, const double *accel, int enable, void *out);
typedef long (*send_fn)(void *sealer, const void *frames, long n, int fd, void *records);

#define CALL_TERMINATED 4 /* pair_loop.c's: the FMU asked to end, its outputs are good */

typedef struct {
    step_fn step;
    void *fmu;
    double *row;
    int *status;
    commands_fn commands;
    void *commands_table;
    long n_joints, rate_at, accel_at; /* where the rate and acceleration commands sit in the row */
    void *frames;                     /* the commands made, n_joints of them */
    send_fn send;                     /* NULL: the caller sends the frames */
    void *sealer;
    void *records;
    int fd, pad;
    /* what the last run did: the step's failing call (0: none), the bytes the socket took, and when
       the step, the frames and the hand-over ended */
    long call, sent;
    double stepped, made, handed_over;
} hil_cycle;

size_t hil_cycle_size(void) { return sizeof(hil_cycle); }

static double monotonic(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* steps by h; on a good step makes the commands and, with `send` set, writes them. A failed step
   makes and sends nothing. */
void hil_cycle_run(hil_cycle *c, double h) {
    c->sent = 0;
    c->call = c->step(c->fmu, h, c->row, c->status);
    c->stepped = c->made = c->handed_over = monotonic();
    if (c->call && c->call != CALL_TERMINATED) return;
    c->commands(c->commands_table, c->n_joints, c->row + c->rate_at, c->row + c->accel_at, 1, c->frames);
    c->made = c->handed_over = monotonic();
    if (c->send != NULL) {
        c->sent = c->send(c->sealer, c->frames, c->n_joints, c->fd, c->records);
        c->handed_over = monotonic();
    }
}
