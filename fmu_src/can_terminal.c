/* The CAN bus terminal of a network FMU (FMI-LS-BUS, built with `--bus can`): the rig's DBC frames
 * (the plain profile: rolling counters and CRC-8) carried as LS-BUS operations in Rx_Data and Tx_Data.
 *
 * The planner FMU takes the bridge's side: after each step it sends its joint and gripper commands;
 * the drives' state frames it receives set q, qd and grasp_confirmed; and it keeps the HIL bridge's
 * health rules (a silent drive, an e-stop, a drive that lags our commands, drives that reject
 * commands, states the plausibility gate refuses), raising stop_request, and so SAFE_STOP, when one
 * breaks. The plant FMU takes the drives' side: it takes the commands a drive would (the CRC right,
 * the counter advanced), holds a joint whose watchdog ran out, and sends the drives' states after each
 * step. Both count what they send, receive and refuse. The message layouts come from the DBC through
 * build.py (grapple_model.h); the bit packing is can_signals.h's, the frame core's too. */
#include <stdio.h>
#include <string.h>

#include "can_signals.h"
#include "can_terminal.h"
#include "grapple_model.h" /* generated: the DBC's layouts and where the terminal's variables live */
#include "ls_bus_can.h"

#define COUNTER_MASK 0xFu

static void terminal_log(Instance *inst, const char *what, double now) {
    instance_log(inst, STATUS_WARNING, "logStatusWarning", "t = %g: CAN bus: %s", now, what);
}

void bus_reset(BusTerminal *b) { memset(b, 0, sizeof *b); }

static void count(double *values, int offset) { values[offset] += 1.0; }

/* Append a Transmit of an 11-bit frame to Tx_Data. */
static void send_frame(BusTerminal *b, double *values, uint32_t id, const uint8_t *data, int dlc) {
    lsb_buffer tx = {b->tx, sizeof b->tx, b->tx_size};
    lsb_operation op;
    memset(&op, 0, sizeof op);
    op.op = LSB_CAN_TRANSMIT, op.id = id, op.data_length = (uint16_t)dlc, op.data = data;
    if (lsb_write(&tx, &op) == 0) {
        b->tx_size = tx.used;
        count(values, BUS_FRAMES_SENT_VALUE);
    }
}

static void send_configuration(BusTerminal *b) {
    lsb_buffer tx = {b->tx, sizeof b->tx, b->tx_size};
    lsb_operation op;
    memset(&op, 0, sizeof op);
    op.op = LSB_CONFIGURATION, op.parameter = LSB_CAN_BAUDRATE, op.value = BUS_BAUDRATE;
    lsb_write(&tx, &op);
    op.parameter = LSB_ARBITRATION_LOST_BEHAVIOR, op.value = LSB_BUFFER_AND_RETRANSMIT;
    lsb_write(&tx, &op);
    b->tx_size = tx.used;
}

/* ------------------------------------------------------------------ the planner: the bridge's side */
#ifdef GRAPPLE_BUS_BRIDGE

/* A frame of the plain profile that ends in counter and CRC: `bits` holds its other signals. */
static void send_checked(BusTerminal *b, double *values, uint32_t id, int dlc, const can_signal *counter,
                         uint64_t bits, uint8_t *sent_counter) {
    uint8_t data[8];
    *sent_counter = (uint8_t)((*sent_counter + 1) & COUNTER_MASK);
    bits |= (uint64_t)*sent_counter << counter->start;
    can_put_le(data, bits, dlc);
    data[dlc - 1] = can_crc8_j1850((uint8_t)id, data, dlc - 1);
    send_frame(b, values, id, data, dlc);
}

static void note_event(double *ring, int *head, int *n, double now) {
    ring[*head] = now;
    *head = (*head + 1) % BUS_EVENT_RING;
    if (*n < BUS_EVENT_RING) (*n)++;
}

/* how many of the events in the ring happened within the last second */
static int recent_events(const double *ring, int n, double now) {
    int i, k = 0;
    for (i = 0; i < n; i++) k += now - ring[i] <= 1.0;
    return k;
}

void bus_start(BusTerminal *b, Instance *inst, double now) {
    double *values = instance_values(inst);
    int j;
    send_configuration(b);
    for (j = 0; j < BUS_JOINTS; j++) b->state_at[j] = now, b->reported_errors[j] = -1;
    /* enable the drives (EnableEStop, Command 1) */
    send_checked(b, values, BUS_ENABLE_ID, BUS_ENABLE_BYTES, &BUS_ENABLE_COUNTER, can_encoded(&BUS_ENABLE_COMMAND, 1.0),
                 &b->enable_counter);
}

/* 1: taken; -1: refused by the gate */
static int take_state(BusTerminal *b, double *values, int j, const uint8_t *data, double now) {
    uint64_t bits = can_get_le(data, BUS_STATE_BYTES);
    double position = can_value(&BUS_STATE_POSITION, bits), velocity = can_value(&BUS_STATE_VELOCITY, bits);
    double qd_max = values[BUS_QD_MAX_VALUE + j], rate_bound = 1.5 * qd_max + 0.1;
    int errors = (int)can_raw(&BUS_STATE_COMMAND_ERRORS, bits);
    /* the bridge's plausibility gate: no drive reports a rate beyond its bound, or moves farther than it allows */
    if (fabs(velocity) > rate_bound ||
        (b->has_state[j] && fabs(position - values[BUS_Q_VALUE + j]) >
                                rate_bound * (now - b->state_at[j] + 0.05) + 1e-3)) {
        note_event(b->state_failures, &b->state_failure_head, &b->n_state_failures, now);
        return -1;
    }
    values[BUS_Q_VALUE + j] = position, values[BUS_QD_VALUE + j] = velocity;
    b->has_state[j] = 1, b->state_at[j] = now;
    b->estopped[j] = (int)can_raw(&BUS_STATE_ESTOPPED, bits);
    b->echo[j] = (int)can_raw(&BUS_STATE_COUNTER_ECHO, bits);
    b->sent_at_state[j] = b->command_counter[j]; /* the lag is against what we had sent when this state came */
    if (b->reported_errors[j] >= 0 && errors != b->reported_errors[j]) {
        int k, more = (errors - b->reported_errors[j]) & 0xFF;
        for (k = 0; k < more && k < BUS_EVENT_RING; k++)
            note_event(b->command_failures, &b->command_failure_head, &b->n_command_failures, now);
    }
    b->reported_errors[j] = errors;
    return 1;
}

static int take_frame(BusTerminal *b, double *values, const lsb_operation *op, double now) {
    uint32_t id = op->id;
    if (op->ide || op->rtr) return 0;
    if (id > BUS_JOINT_STATE_BASE && id <= BUS_JOINT_STATE_BASE + BUS_JOINTS && op->data_length == BUS_STATE_BYTES) {
        return take_state(b, values, (int)(id - BUS_JOINT_STATE_BASE) - 1, op->data, now);
    }
    if (id == BUS_GRIPPER_STATE_ID && op->data_length == BUS_GRIPPER_STATE_BYTES) {
        uint64_t bits = can_get_le(op->data, op->data_length);
        values[BUS_GRASP_VALUE] = (double)can_raw(&BUS_GRIPPER_STATE_GRASPED, bits);
        return 1;
    }
    return 0;
}

/* Why the planner must stop, as the HIL bridge's JointLink.health says it, or NULL. */
static const char *broken_rule(BusTerminal *b, const double *values, double now, int *code, char *why, size_t n) {
    int j, recent;
    recent = recent_events(b->state_failures, b->n_state_failures, now);
    if (recent > (int)values[BUS_MAX_STATE_ERRORS_VALUE]) {
        *code = 5;
        snprintf(why, n, "%d state frames failed the plausibility gate in the last second", recent);
        return why;
    }
    for (j = 0; j < BUS_JOINTS; j++)
        if (now - b->state_at[j] > values[BUS_DRIVE_TIMEOUT_VALUE]) {
            *code = 1;
            snprintf(why, n, "joint %d drive silent for %.3f s", j + 1, now - b->state_at[j]);
            return why;
        }
    for (j = 0; j < BUS_JOINTS; j++) {
        int lag = (b->sent_at_state[j] - b->echo[j]) & (int)COUNTER_MASK;
        if (b->estopped[j]) {
            *code = 2;
            snprintf(why, n, "joint %d e-stopped", j + 1);
            return why;
        }
        if (b->has_state[j] && lag > (int)values[BUS_MAX_ECHO_LAG_VALUE]) {
            *code = 3;
            snprintf(why, n, "joint %d drive is %d command frames behind", j + 1, lag);
            return why;
        }
    }
    recent = recent_events(b->command_failures, b->n_command_failures, now);
    if (recent > (int)values[BUS_MAX_COMMAND_ERRORS_VALUE]) {
        *code = 4;
        snprintf(why, n, "drives rejected or missed %d command frames in the last second", recent);
        return why;
    }
    return NULL;
}

void bus_before_step(BusTerminal *b, Instance *inst, double now) {
    double *values = instance_values(inst);
    char why[160];
    int code = 0;
    if (values[BUS_FAULT_VALUE] == 0.0 && broken_rule(b, values, now, &code, why, sizeof why)) {
        values[BUS_FAULT_VALUE] = code;
        terminal_log(inst, why, now);
        instance_log(inst, STATUS_OK, "grappleSafeStop", "t = %g: safe stop requested: %s", now, why);
    }
    if (values[BUS_FAULT_VALUE] != 0.0) values[BUS_STOP_VALUE] = 1.0; /* latched, whatever the importer sets */
}

void bus_after_step(BusTerminal *b, Instance *inst, double now) {
    double *values = instance_values(inst);
    int j;
    (void)now;
    for (j = 0; j < BUS_JOINTS; j++) {
        uint64_t bits = can_encoded(&BUS_COMMAND_VELOCITY, values[BUS_QD_CMD_VALUE + j]) |
                        can_encoded(&BUS_COMMAND_ACCELERATION, values[BUS_QDD_CMD_VALUE + j]) |
                        can_encoded(&BUS_COMMAND_ENABLE, 1.0);
        send_checked(b, values, BUS_JOINT_COMMAND_BASE + (uint32_t)j + 1, BUS_COMMAND_BYTES, &BUS_COMMAND_COUNTER, bits,
                     &b->command_counter[j]);
    }
    send_checked(b, values, BUS_GRIPPER_COMMAND_ID, BUS_GRIPPER_COMMAND_BYTES, &BUS_GRIPPER_COMMAND_COUNTER,
                 can_encoded(&BUS_GRIPPER_COMMAND_CLOSE, values[BUS_CLOSE_VALUE] != 0.0), &b->gripper_counter);
}

#else
/* ------------------------------------------------------------------ the plant: the drives' side */

/* Whether a checked frame's CRC is right and its counter moved on from *last (the first one always does). */
static int checked_frame_taken(const uint8_t *data, int dlc, uint32_t id, const can_signal *counter, int *has_last,
                               uint8_t *last) {
    uint8_t value;
    if (can_crc8_j1850((uint8_t)id, data, dlc - 1) != data[dlc - 1]) return 0;
    value = (uint8_t)can_raw(counter, can_get_le(data, dlc));
    if (*has_last && value == *last) return 0;
    *has_last = 1, *last = value;
    return 1;
}


void bus_start(BusTerminal *b, Instance *inst, double now) {
    int j;
    send_configuration(b);
    for (j = 0; j < BUS_JOINTS; j++) b->last_valid[j] = now;
    b->gripper_valid = now;
    bus_after_step(b, inst, now); /* the drives' states at the start */
}

static int take_frame(BusTerminal *b, double *values, const lsb_operation *op, double now) {
    uint32_t id = op->id;
    const uint8_t *data = op->data;
    int n = op->data_length;
    if (op->ide || op->rtr) return 0;
    if (id > BUS_JOINT_COMMAND_BASE && id <= BUS_JOINT_COMMAND_BASE + BUS_JOINTS && n == BUS_COMMAND_BYTES) {
        int j = (int)(id - BUS_JOINT_COMMAND_BASE) - 1;
        uint64_t bits = can_get_le(data, n);
        if (!checked_frame_taken(data, n, id, &BUS_COMMAND_COUNTER, &b->has_counter[j], &b->counter[j])) {
            b->command_errors[j]++;
            return -1;
        }
        b->target[j] = can_raw(&BUS_COMMAND_ENABLE, bits) ? can_value(&BUS_COMMAND_VELOCITY, bits) : 0.0;
        b->last_valid[j] = now;
        return 1;
    }
    if (id == BUS_GRIPPER_COMMAND_ID && n == BUS_GRIPPER_COMMAND_BYTES) {
        if (!checked_frame_taken(data, n, id, &BUS_GRIPPER_COMMAND_COUNTER, &b->has_gripper_counter, &b->gripper_counter))
            return -1;
        b->close = (int)can_raw(&BUS_GRIPPER_COMMAND_CLOSE, can_get_le(data, n));
        b->gripper_valid = now;
        return 1;
    }
    if (id == BUS_ENABLE_ID && n == BUS_ENABLE_BYTES) {
        int command;
        if (!checked_frame_taken(data, n, id, &BUS_ENABLE_COUNTER, &b->has_enable_counter, &b->enable_counter)) return -1;
        command = (int)can_raw(&BUS_ENABLE_COMMAND, can_get_le(data, n));
        if (command == 2) b->estopped_all = 1; /* one e-stop chain: every drive, latched */
        b->enabled = command == 1 && !b->estopped_all;
        return 1;
    }
    (void)values;
    return 0;
}

void bus_before_step(BusTerminal *b, Instance *inst, double now) {
    double *values = instance_values(inst);
    double watchdog = values[BUS_WATCHDOG_VALUE];
    int j;
    for (j = 0; j < BUS_JOINTS; j++) {
        b->watchdog[j] = now - b->last_valid[j] > watchdog;
        values[BUS_QD_CMD_VALUE + j] = b->enabled && !b->watchdog[j] ? b->target[j] : 0.0; /* else the drive holds */
    }
    b->gripper_watchdog = now - b->gripper_valid > watchdog;
    values[BUS_CLOSE_VALUE] = b->close && !b->gripper_watchdog;
}

void bus_after_step(BusTerminal *b, Instance *inst, double now) {
    double *values = instance_values(inst);
    int j;
    (void)now;
    for (j = 0; j < BUS_JOINTS; j++) {
        uint8_t data[8];
        uint64_t bits = can_encoded(&BUS_STATE_POSITION, values[BUS_Q_VALUE + j]) |
                        can_encoded(&BUS_STATE_VELOCITY, values[BUS_QD_VALUE + j]) |
                        can_encoded(&BUS_STATE_ENABLED, b->enabled) | can_encoded(&BUS_STATE_WATCHDOG, b->watchdog[j]) |
                        can_encoded(&BUS_STATE_ESTOPPED, b->estopped_all) |
                        can_encoded(&BUS_STATE_COUNTER_ECHO, b->counter[j]) |
                        can_encoded(&BUS_STATE_COMMAND_ERRORS, b->command_errors[j] & 0xFF);
        can_put_le(data, bits, BUS_STATE_BYTES);
        send_frame(b, values, BUS_JOINT_STATE_BASE + (uint32_t)j + 1, data, BUS_STATE_BYTES);
    }
    {
        uint8_t data[8];
        uint64_t bits = can_encoded(&BUS_GRIPPER_STATE_CLOSED, values[BUS_GRIPPER_CLOSED_VALUE]) |
                        can_encoded(&BUS_GRIPPER_STATE_CLOSING, b->close) |
                        can_encoded(&BUS_GRIPPER_STATE_WATCHDOG, b->gripper_watchdog) |
                        can_encoded(&BUS_GRIPPER_STATE_GRASPED, values[BUS_GRASP_VALUE] != 0.0);
        can_put_le(data, bits, BUS_GRIPPER_STATE_BYTES);
        send_frame(b, values, BUS_GRIPPER_STATE_ID, data, BUS_GRIPPER_STATE_BYTES);
    }
}
#endif

int bus_receive(BusTerminal *b, Instance *inst, double now) {
    double *values = instance_values(inst);
    size_t pos = 0;
    lsb_operation op;
    int read;
    while ((read = lsb_read(b->rx, b->rx_size, &pos, &op)) != 0) {
        if (read < 0) {
            count(values, BUS_FORMAT_ERRORS_VALUE);
            lsb_buffer tx = {b->tx, sizeof b->tx, b->tx_size};
            if (lsb_write(&tx, &op) == 0) b->tx_size = tx.used; /* answered with a Format Error */
            continue;
        }
        if (op.op == LSB_CAN_TRANSMIT) {
            int taken = take_frame(b, values, &op, now);
            count(values, taken > 0 ? BUS_FRAMES_RECEIVED_VALUE : BUS_FRAMES_REJECTED_VALUE);
            if (taken < 0) terminal_log(inst, "a frame was refused (its CRC, its counter or the plausibility gate)", now);
        } else if (op.op == LSB_CANFD_TRANSMIT || op.op == LSB_CANXL_TRANSMIT) {
            count(values, BUS_FRAMES_REJECTED_VALUE); /* the rig's bus is classic CAN */
        }
        /* Confirm, Bus Error, Arbitration Lost, Status, Configuration, Wakeup, a peer's Format Error: the
         * terminal sends fire-and-forget and asks the bus simulation to buffer and retransmit, so none
         * of them changes what it does */
    }
    b->rx_size = 0;
    return 0;
}
