/* The CAN bus terminal of a network FMU (FMI-LS-BUS): what fmi3_wrapper.c keeps per instance and
 * calls around each step. Built only with `--bus can` (GRAPPLE_BUS_CAN in grapple_model.h, which also
 * says whose side of the bus the FMU is: GRAPPLE_BUS_BRIDGE for the planner, else the drives). */
#ifndef GRAPPLE_CAN_TERMINAL_H
#define GRAPPLE_CAN_TERMINAL_H

#include <stddef.h>
#include <stdint.h>

#include "fmu_instance.h"
#include "sha256.h"

#define BUS_BUFFER_BYTES 16384 /* Rx_Data and Tx_Data: an Rx_Data beyond this is refused */
#define BUS_EVENT_RING 1024   /* failures remembered for the per-second limits (at most 1000 each) */
#define BUS_MAX_JOINTS 16
#define BUS_NODES 8  /* node numbers 1..7: the drives, then the gripper (7) */
#define BUS_SLOTS 16 /* a state frame's freshness slot (secoc): JointState j -> j, GripperState -> 7, JointRate j -> 8 + j */

typedef struct {
    uint8_t rx[BUS_BUFFER_BYTES], tx[BUS_BUFFER_BYTES];
    size_t rx_size, tx_size;
    int rx_clock, tx_clock;
    int secoc;          /* the profile: bus_profile at the start */
    double next_periodic; /* secoc: heartbeats and syncs, at 10 Hz */
    /* the bridge's side: counters sent (the low bits the drives echo), the drives' last states */
    uint8_t command_counter[BUS_MAX_JOINTS], gripper_counter, enable_counter;
    int has_state[BUS_MAX_JOINTS], estopped[BUS_MAX_JOINTS], echo[BUS_MAX_JOINTS], sent_at_state[BUS_MAX_JOINTS];
    int reported_errors[BUS_NODES]; /* a node's last command-error count (-1: none yet) */
    double state_at[BUS_MAX_JOINTS];
    double state_failures[BUS_EVENT_RING], command_failures[BUS_EVENT_RING];
    int state_failure_head, n_state_failures, command_failure_head, n_command_failures;
    /* the drives' side */
    uint8_t counter[BUS_MAX_JOINTS];
    int has_counter[BUS_MAX_JOINTS], has_gripper_counter, has_enable_counter;
    int watchdog[BUS_MAX_JOINTS], errors[BUS_NODES], enabled, estopped_all, close, gripper_watchdog;
    double target[BUS_MAX_JOINTS], last_valid[BUS_MAX_JOINTS], gripper_valid;
    /* secoc, both sides: the rig key, each node's challenge, state key and session */
    hmac_sha256_key rig;
    uint32_t challenge[BUS_NODES], nonce[BUS_NODES], sessions_ended[BUS_NODES];
    int has_challenge[BUS_NODES], has_session[BUS_NODES], node_enabled[BUS_NODES];
    hmac_sha256_key state_key[BUS_NODES], session_key[BUS_NODES];
    uint64_t sent_command[BUS_NODES], sent_enable[BUS_NODES], sent_state[BUS_NODES]; /* freshness values sent */
    uint64_t received_command[BUS_NODES], received_enable[BUS_NODES], received_state[BUS_SLOTS];
    int has_received_state[BUS_SLOTS];
    uint8_t heartbeat_count[BUS_NODES];
} BusTerminal;

GRAPPLE_INTERNAL void bus_reset(BusTerminal *b);
/* At the end of initialization: the profile, the key (the secoc profile needs SEC_KEY_BYTES of it), the
 * first operations (the configuration; the bridge enables the drives or waits for their heartbeats,
 * the drives send their heartbeats and first states). STATUS_ERROR, logged, without the key it needs. */
GRAPPLE_INTERNAL int bus_start(BusTerminal *b, Instance *inst, double now, const uint8_t *key, size_t key_size);
/* The Rx_Data an Rx_Clock tick brought: every operation read, the frames taken, Format Errors answered. */
GRAPPLE_INTERNAL int bus_receive(BusTerminal *b, Instance *inst, double now);
/* Before a step: the bridge's health rules (stop_request); the drives' commands and watchdogs. */
GRAPPLE_INTERNAL void bus_before_step(BusTerminal *b, Instance *inst, double now);
/* After a step: the frames that the step's outputs make, into Tx_Data. */
GRAPPLE_INTERNAL void bus_after_step(BusTerminal *b, Instance *inst, double now);

#endif
