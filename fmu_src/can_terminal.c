/* The CAN bus terminal of a network FMU (FMI-LS-BUS, built with `--bus can`): the rig's DBC frames
 * carried as LS-BUS operations in Rx_Data and Tx_Data, in either profile of docs/can_bus.md (bus_profile):
 * plain (rolling counters and CRC-8) or secoc (freshness values and truncated HMAC-SHA256s under keys
 * derived from the rig key, per-node challenges and sessions, heartbeats and syncs at 10 Hz), as
 * bus_adapters/secoc.py and drives.py speak them on the rig.
 *
 * The planner FMU takes the bridge's side: after each step it sends its joint and gripper commands
 * (secoc: opening a session on each node it has heard from); the drives' state frames it receives set
 * q, qd and grasp_confirmed; and it keeps the HIL bridge's health rules (a silent drive, an e-stop, a
 * drive that lags our commands, drives that reject commands, states that fail their MAC or the
 * plausibility gate), raising stop_request, and so SAFE_STOP, when one breaks. The plant FMU takes
 * the drives' side: it takes the commands a drive would (plain: the CRC right, the counter moved on;
 * secoc: verified in the node's session), holds a joint whose watchdog ran out or whose node is not
 * enabled, and sends the drives' states after each step. Both count what they send, receive and
 * refuse. The layouts come from the DBC files through build.py (grapple_model.h); the bit packing is
 * can_signals.h's, the HIL frame core's too. */
#include <stdio.h>
#include <string.h>

#include "can_signals.h"
#include "can_terminal.h"
#include "grapple_model.h" /* generated: the DBC's layouts and where the terminal's variables live */
#include "ls_bus_can.h"
#include "sha256.h"

#define COUNTER_MASK 0xFu
#define PERIODIC_S 0.1 /* heartbeats and syncs */
#define OPERATIONAL 5 /* a heartbeat's NMT state */
#define COMMAND_DISABLE 0
#define COMMAND_ENABLE 1
#define COMMAND_ESTOP 2

static void terminal_log(Instance *inst, const char *what, double now) {
    instance_log(inst, STATUS_WARNING, "logStatusWarning", "t = %g: CAN bus: %s", now, what);
}

void bus_reset(BusTerminal *b) { memset(b, 0, sizeof *b); }

static void count(double *values, int offset) { values[offset] += 1.0; }

/* the node numbers on the bus: the joints' drives 1..BUS_JOINTS, then the gripper */
static int node_at(int i) { return i < BUS_JOINTS ? i + 1 : SEC_GRIPPER_NODE; }
#define N_NODES (BUS_JOINTS + 1)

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

/* ------------------------------------------------------------------ secoc: keys, MACs, freshness */
static const uint8_t LABEL[16] = {'g', 'r', 'a', 'p', 'p', 'l', 'e', '-', 's', 'e', 'c', 'o', 'c', '/', '1', ' '};

static void put_be(uint8_t *out, uint64_t v, int n) {
    for (int i = 0; i < n; i++) out[i] = (uint8_t)(v >> (8 * (n - 1 - i)));
}

/* HMAC-SHA256(K, LABEL | purpose | node (1 byte) | value (4, big-endian) | more (more_bytes, big-endian)) */
static void rig_hmac(const BusTerminal *b, const char *purpose, int node, uint32_t value, uint32_t more, int more_bytes,
                     uint8_t out[32]) {
    uint8_t parts[9]; /* node, value, more: at most 1 + 4 + 4 */
    const uint8_t *data[3] = {LABEL, (const uint8_t *)purpose, parts};
    size_t sizes[3] = {sizeof LABEL, strlen(purpose), (size_t)(5 + more_bytes)};
    parts[0] = (uint8_t)node;
    put_be(parts + 1, value, 4);
    put_be(parts + 5, more, more_bytes);
    hmac_sha256(&b->rig, data, sizes, 3, out);
}

/* a node's state key, HMAC(K, "state" | node | challenge), and a session's, HMAC(K, "session" | node |
 * challenge | nonce): their first 16 bytes, as bus_adapters/secoc.py derives them */
static void derive_key(const BusTerminal *b, const char *purpose, int node, uint32_t nonce, int nonce_bytes,
                       hmac_sha256_key *out) {
    uint8_t digest[32];
    rig_hmac(b, purpose, node, b->challenge[node], nonce, nonce_bytes, digest);
    hmac_key(out, digest, 16);
}

/* The truncated MAC of a frame: HMAC(key, identifier (2, big-endian) | freshness (8) | the bytes before the MAC). */
static void frame_mac(const hmac_sha256_key *k, uint32_t id, uint64_t freshness, const uint8_t *head, int head_bytes,
                      uint8_t out[32]) {
    uint8_t prefix[10];
    const uint8_t *data[2] = {prefix, head};
    size_t sizes[2] = {sizeof prefix, (size_t)head_bytes};
    put_be(prefix, id, 2);
    put_be(prefix + 2, freshness, 8);
    hmac_sha256(k, data, sizes, 2, out);
}

static uint64_t mask_of(int bits) { return bits >= 64 ? ~0ull : (1ull << bits) - 1; }

/* the first freshness value after `last` whose low `bits` bits are `low` (secoc.next_freshness) */
static uint64_t next_freshness(uint64_t last, uint64_t low, int bits) {
    uint64_t size = 1ull << bits, candidate = (last & ~(size - 1)) | low;
    return candidate <= last ? candidate + size : candidate;
}

/* A signed frame: `bits` hold its signals but the freshness, whose low bits it gets, and the MAC. */
static void send_signed(BusTerminal *b, double *values, uint32_t id, int dlc, int mac_bytes, const can_signal *fresh,
                        uint64_t bits, uint64_t freshness, const hmac_sha256_key *key) {
    uint8_t data[8], mac[32];
    int head = dlc - mac_bytes;
    bits |= (freshness & mask_of(fresh->length)) << fresh->start;
    can_put_le(data, bits, dlc);
    frame_mac(key, id, freshness, data, head, mac);
    memcpy(data + head, mac, (size_t)mac_bytes);
    send_frame(b, values, id, data, dlc);
}

static int mac_matches(const hmac_sha256_key *k, const lsb_operation *op, int mac_bytes, uint64_t freshness) {
    uint8_t mac[32], diff = 0;
    int head = op->data_length - mac_bytes, i;
    frame_mac(k, op->id, freshness, op->data, head, mac);
    for (i = 0; i < mac_bytes; i++) diff |= mac[i] ^ op->data[head + i]; /* in constant time */
    return diff == 0;
}

/* Whether a signed frame verifies after freshness `last`, and its whole freshness value: the next one
 * with its low bits, or for a sync its 32 bits as they are, never behind `last`. */
static int verifies(const hmac_sha256_key *k, const lsb_operation *op, int mac_bytes, const can_signal *fresh,
                    uint64_t last, int sync, uint64_t *freshness) {
    uint64_t low = can_raw(fresh, can_get_le(op->data, op->data_length));
    uint64_t f = sync ? (last & ~mask_of(fresh->length)) | low : next_freshness(last, low, fresh->length);
    if (sync && f < last) return 0; /* an older sync, replayed */
    if (!mac_matches(k, op, mac_bytes, f)) return 0;
    *freshness = f;
    return 1;
}

static void set_challenge(BusTerminal *b, int node, uint32_t challenge) {
    b->challenge[node] = challenge, b->has_challenge[node] = 1;
    derive_key(b, "state", node, 0, 0, &b->state_key[node]);
}

static int start_secoc(BusTerminal *b, Instance *inst, const uint8_t *key, size_t key_size) {
    if (key_size != SEC_KEY_BYTES) {
        instance_log(inst, STATUS_ERROR, "logStatusError",
                     "bus_key: the secoc profile needs the rig key, %d bytes (got %zu)", SEC_KEY_BYTES, key_size);
        return STATUS_ERROR;
    }
    hmac_key(&b->rig, key, key_size);
    return STATUS_OK;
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

static void state_failed(BusTerminal *b, double now) {
    note_event(b->state_failures, &b->state_failure_head, &b->n_state_failures, now);
}

/* a node's command-error count as it reports it (plain: in each JointState; secoc: in its heartbeat) */
static void errors_reported(BusTerminal *b, int node, int errors, double now) {
    int *last = &b->reported_errors[node], k, more = (errors - *last) & 0xFF;
    if (*last >= 0)
        for (k = 0; k < more && k < BUS_EVENT_RING; k++)
            note_event(b->command_failures, &b->command_failure_head, &b->n_command_failures, now);
    *last = errors;
}

int bus_start(BusTerminal *b, Instance *inst, double now, const uint8_t *key, size_t key_size) {
    double *values = instance_values(inst);
    int j;
    b->secoc = values[BUS_PROFILE_VALUE] == 1.0;
    if (b->secoc && start_secoc(b, inst, key, key_size)) return STATUS_ERROR;
    send_configuration(b);
    for (j = 0; j < BUS_JOINTS; j++) b->state_at[j] = now;
    for (j = 0; j < BUS_NODES; j++) b->reported_errors[j] = -1;
    b->next_periodic = now;
    if (!b->secoc) /* enable the drives (EnableEStop, Command 1); secoc: each node's session, once it is heard */
        send_checked(b, values, BUS_ENABLE_ID, BUS_ENABLE_BYTES, &BUS_ENABLE_COUNTER,
                     can_encoded(&BUS_ENABLE_COMMAND, COMMAND_ENABLE), &b->enable_counter);
    return STATUS_OK;
}

/* the bridge's plausibility gate: no drive reports a rate beyond its bound, or moves farther than that
 * allows since its last state (+ 50 ms of arrival jitter + 1 mrad) */
static double rate_bound(const double *values, int j) { return 1.5 * values[BUS_QD_MAX_VALUE + j] + 0.1; }

static int plausible_rate(const double *values, int j, double velocity) { return fabs(velocity) <= rate_bound(values, j); }

static int plausible_position(const BusTerminal *b, const double *values, int j, double position, double now) {
    return !b->has_state[j] ||
           fabs(position - values[BUS_Q_VALUE + j]) <= rate_bound(values, j) * (now - b->state_at[j] + 0.05) + 1e-3;
}

static void take_position(BusTerminal *b, double *values, int j, double position, double now) {
    values[BUS_Q_VALUE + j] = position;
    b->has_state[j] = 1, b->state_at[j] = now;
}

static void drive_flags(BusTerminal *b, int j, int estopped, int echo) {
    b->estopped[j] = estopped, b->echo[j] = echo;
    b->sent_at_state[j] = b->command_counter[j]; /* the lag is against what we had sent when this state came */
}

/* plain: 1 taken, -1 refused by the gate, 0 no frame of ours */
static int take_plain(BusTerminal *b, double *values, const lsb_operation *op, double now) {
    uint32_t id = op->id;
    uint64_t bits = can_get_le(op->data, op->data_length);
    if (id > BUS_JOINT_STATE_BASE && id <= BUS_JOINT_STATE_BASE + BUS_JOINTS && op->data_length == BUS_STATE_BYTES) {
        int j = (int)(id - BUS_JOINT_STATE_BASE) - 1;
        double position = can_value(&BUS_STATE_POSITION, bits), velocity = can_value(&BUS_STATE_VELOCITY, bits);
        if (!plausible_rate(values, j, velocity) || !plausible_position(b, values, j, position, now)) {
            state_failed(b, now);
            return -1;
        }
        take_position(b, values, j, position, now);
        values[BUS_QD_VALUE + j] = velocity;
        drive_flags(b, j, (int)can_raw(&BUS_STATE_ESTOPPED, bits), (int)can_raw(&BUS_STATE_COUNTER_ECHO, bits));
        errors_reported(b, j + 1, (int)can_raw(&BUS_STATE_COMMAND_ERRORS, bits), now);
        return 1;
    }
    if (id == BUS_GRIPPER_STATE_ID && op->data_length == BUS_GRIPPER_STATE_BYTES) {
        values[BUS_GRASP_VALUE] = (double)can_raw(&BUS_GRIPPER_STATE_GRASPED, bits);
        return 1;
    }
    return 0;
}

/* secoc: a state frame of `node` in freshness slot `slot` that verifies under the node's state key
 * (1 and *freshness); -1 one that fails (a state failure once the slot is in step); 0 before the
 * node's heartbeat and first frame put it in step (a bridge joining a running bus) */
static int state_verifies(BusTerminal *b, const lsb_operation *op, int node, int slot, int mac_bytes,
                          const can_signal *fresh, double now) {
    uint64_t f;
    if (!b->has_challenge[node]) return 0;
    if (!verifies(&b->state_key[node], op, mac_bytes, fresh, b->received_state[slot], 0, &f)) {
        if (!b->has_received_state[slot]) return 0;
        state_failed(b, now);
        return -1;
    }
    b->received_state[slot] = f, b->has_received_state[slot] = 1;
    return 1;
}

/* the freshness slots of a node's state frames: a joint's JointState and JointRate, the gripper's one
 * (for the gripper both entries are its one slot) */
static void state_slots(int node, int slots[2]) {
    slots[0] = node, slots[1] = node == SEC_GRIPPER_NODE ? node : 8 + node;
}

static void heard(BusTerminal *b, int node, uint64_t bits, double now) {
    uint32_t challenge = (uint32_t)can_raw(&SEC_HB_CHALLENGE, bits);
    if (!b->has_challenge[node] || challenge != b->challenge[node]) { /* restarted, or it ended our session */
        int slots[2];
        set_challenge(b, node, challenge);
        state_slots(node, slots);
        b->has_received_state[slots[0]] = b->has_received_state[slots[1]] = 0;
        b->has_session[node] = 0;
    }
    errors_reported(b, node, (int)can_raw(&SEC_HB_ERRORS, bits), now);
}

static int take_secoc(BusTerminal *b, double *values, const lsb_operation *op, double now) {
    uint32_t id = op->id;
    int n = op->data_length, ok;
    uint64_t bits = can_get_le(op->data, n);
    if (id > SEC_HEARTBEAT_BASE && id <= SEC_HEARTBEAT_BASE + SEC_GRIPPER_NODE && n == SEC_HB_BYTES) {
        heard(b, (int)(id - SEC_HEARTBEAT_BASE), bits, now);
        return 1;
    }
    if (id > BUS_JOINT_STATE_BASE && id <= BUS_JOINT_STATE_BASE + BUS_JOINTS && n == SEC_JS_BYTES) {
        int node = (int)(id - BUS_JOINT_STATE_BASE), j = node - 1;
        double position = can_value(&SEC_JS_POSITION, bits);
        if ((ok = state_verifies(b, op, node, node, SEC_JS_MAC_BYTES, &SEC_JS_FRESH, now)) <= 0) return ok;
        if (!plausible_position(b, values, j, position, now)) {
            state_failed(b, now);
            return -1;
        }
        take_position(b, values, j, position, now);
        drive_flags(b, j, (int)can_raw(&SEC_JS_ESTOPPED, bits), (int)can_raw(&SEC_JS_ECHO, bits));
        return 1;
    }
    if (id > SEC_JOINT_RATE_BASE && id <= SEC_JOINT_RATE_BASE + BUS_JOINTS && n == SEC_JR_BYTES) {
        int node = (int)(id - SEC_JOINT_RATE_BASE);
        double velocity = can_value(&SEC_JR_VELOCITY, bits);
        if ((ok = state_verifies(b, op, node, 8 + node, SEC_JR_MAC_BYTES, &SEC_JR_FRESH, now)) <= 0) return ok;
        if (!plausible_rate(values, node - 1, velocity)) {
            state_failed(b, now);
            return -1;
        }
        values[BUS_QD_VALUE + node - 1] = velocity;
        return 1;
    }
    if (id == BUS_GRIPPER_STATE_ID && n == SEC_GS_BYTES) {
        if ((ok = state_verifies(b, op, SEC_GRIPPER_NODE, SEC_GRIPPER_NODE, SEC_GS_MAC_BYTES, &SEC_GS_FRESH, now)) <= 0)
            return ok;
        values[BUS_GRASP_VALUE] = (double)can_raw(&SEC_GS_GRASPED, bits);
        return 1;
    }
    if (id > SEC_STATE_SYNC_BASE && id <= SEC_STATE_SYNC_BASE + SEC_GRIPPER_NODE && n == SEC_SS_BYTES) {
        /* the node's whole state freshness: its slots move forward to it (the frames between were lost) */
        int node = (int)(id - SEC_STATE_SYNC_BASE), slots[2], k;
        uint64_t last = 0, f;
        if (!b->has_challenge[node]) return 0;
        state_slots(node, slots);
        for (k = 0; k < 2; k++) last = b->received_state[slots[k]] > last ? b->received_state[slots[k]] : last;
        if (!verifies(&b->state_key[node], op, SEC_SS_MAC_BYTES, &SEC_SS_FRESH, last, 1, &f)) return -1;
        for (k = 0; k < 2; k++)
            if (f > b->received_state[slots[k]] || !b->has_received_state[slots[k]])
                b->received_state[slots[k]] = f, b->has_received_state[slots[k]] = 1;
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
        snprintf(why, n, "%d state frames failed their MAC or the plausibility gate in the last second", recent);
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

/* secoc: a session on a node heard from: its nonce derived from the rig key and the node's challenge
 * (a new challenge, a new nonce), enabled by a SessionEnable at freshness 0 */
static void open_session(BusTerminal *b, double *values, int node) {
    uint8_t digest[32];
    rig_hmac(b, "nonce", node, b->challenge[node], b->sessions_ended[node], 4, digest);
    b->nonce[node] = (uint32_t)digest[0] << 16 | (uint32_t)digest[1] << 8 | digest[2];
    derive_key(b, "session", node, b->nonce[node], 3, &b->session_key[node]);
    b->has_session[node] = 1, b->sent_enable[node] = 0, b->sent_command[node] = 0;
    send_signed(b, values, SEC_SESSION_ENABLE_BASE + (uint32_t)node, SEC_SE_BYTES, SEC_SE_MAC_BYTES, &SEC_SE_FRESH,
                can_encoded(&SEC_SE_COMMAND, COMMAND_ENABLE) | can_encoded(&SEC_SE_NONCE, b->nonce[node]), 0,
                &b->session_key[node]);
}

/* a node's command frame, signed in its session; none before the node is heard from and its session
 * opened (the HIL bridge, too, commands nothing before it enabled the drives) */
static void send_command(BusTerminal *b, double *values, int node, uint32_t id, int dlc, int mac_bytes,
                         const can_signal *fresh, uint64_t bits) {
    if (b->has_session[node])
        send_signed(b, values, id, dlc, mac_bytes, fresh, bits, ++b->sent_command[node], &b->session_key[node]);
}

void bus_after_step(BusTerminal *b, Instance *inst, double now) {
    double *values = instance_values(inst);
    int i, j;
    if (b->secoc && now >= b->next_periodic) {
        /* each session's whole command freshness, and our heartbeat; before this step's commands, which
         * the syncs must not cover: a CommandSync outranks them in arbitration, and would overtake them */
        uint8_t data[8];
        for (i = 0; i < N_NODES; i++) {
            int node = node_at(i);
            if (b->has_session[node] && b->sent_command[node])
                send_signed(b, values, SEC_COMMAND_SYNC_BASE + (uint32_t)node, SEC_CS_BYTES, SEC_CS_MAC_BYTES,
                            &SEC_CS_FRESH, 0, b->sent_command[node], &b->session_key[node]);
        }
        can_put_le(data, (uint64_t)OPERATIONAL | (uint64_t)b->heartbeat_count[0]++ << 8, SEC_BHB_BYTES);
        send_frame(b, values, SEC_HEARTBEAT_BASE + SEC_BRIDGE_NODE, data, SEC_BHB_BYTES);
        b->next_periodic += PERIODIC_S;
    }
    if (b->secoc)
        for (i = 0; i < N_NODES; i++)
            if (b->has_challenge[node_at(i)] && !b->has_session[node_at(i)]) open_session(b, values, node_at(i));
    for (j = 0; j < BUS_JOINTS; j++) {
        double qd = values[BUS_QD_CMD_VALUE + j], qdd = values[BUS_QDD_CMD_VALUE + j];
        uint32_t id = BUS_JOINT_COMMAND_BASE + (uint32_t)j + 1;
        if (b->secoc) {
            send_command(b, values, j + 1, id, SEC_JC_BYTES, SEC_JC_MAC_BYTES, &SEC_JC_FRESH,
                         can_encoded(&SEC_JC_VELOCITY, qd) | can_encoded(&SEC_JC_ACCELERATION, qdd) |
                             can_encoded(&SEC_JC_ENABLE, 1.0));
            b->command_counter[j] = (uint8_t)(b->sent_command[j + 1] & COUNTER_MASK);
        } else {
            send_checked(b, values, id, BUS_COMMAND_BYTES, &BUS_COMMAND_COUNTER,
                         can_encoded(&BUS_COMMAND_VELOCITY, qd) | can_encoded(&BUS_COMMAND_ACCELERATION, qdd) |
                             can_encoded(&BUS_COMMAND_ENABLE, 1.0),
                         &b->command_counter[j]);
        }
    }
    if (b->secoc) {
        send_command(b, values, SEC_GRIPPER_NODE, BUS_GRIPPER_COMMAND_ID, SEC_GC_BYTES, SEC_GC_MAC_BYTES, &SEC_GC_FRESH,
                     can_encoded(&SEC_GC_CLOSE, values[BUS_CLOSE_VALUE] != 0.0));
    } else {
        send_checked(b, values, BUS_GRIPPER_COMMAND_ID, BUS_GRIPPER_COMMAND_BYTES, &BUS_GRIPPER_COMMAND_COUNTER,
                     can_encoded(&BUS_GRIPPER_COMMAND_CLOSE, values[BUS_CLOSE_VALUE] != 0.0), &b->gripper_counter);
    }
}

static int take_frame(BusTerminal *b, double *values, const lsb_operation *op, double now) {
    if (op->ide || op->rtr) return 0;
    return b->secoc ? take_secoc(b, values, op, now) : take_plain(b, values, op, now);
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

/* secoc: a node's new challenge (at the start, and when it ends a session), so that nothing of an
 * earlier session verifies again; drawn from the rig key, the seed and the sessions it ended */
static void draw_challenge(BusTerminal *b, const double *values, int node) {
    uint8_t digest[32];
    rig_hmac(b, "challenge", node, (uint32_t)values[BUS_SEED_VALUE], b->sessions_ended[node], 4, digest);
    set_challenge(b, node, (uint32_t)digest[0] << 24 | (uint32_t)digest[1] << 16 | (uint32_t)digest[2] << 8 | digest[3]);
    b->sent_state[node] = 0;
}

static void end_session(BusTerminal *b, const double *values, int node) {
    b->has_session[node] = 0, b->node_enabled[node] = 0;
    b->sessions_ended[node]++;
    draw_challenge(b, values, node);
}

/* each node's heartbeat (its challenge and command-error count): before the states, which the bridge
 * verifies with the key the challenge gives */
static void drives_heartbeats(BusTerminal *b, double *values) {
    int i;
    for (i = 0; i < N_NODES; i++) {
        int node = node_at(i);
        uint8_t data[8];
        uint64_t bits = can_encoded(&SEC_HB_STATE, OPERATIONAL) | can_encoded(&SEC_HB_COUNTER, b->heartbeat_count[node]++) |
                        can_encoded(&SEC_HB_CHALLENGE, b->challenge[node]) |
                        can_encoded(&SEC_HB_ERRORS, b->errors[node] & 0xFF);
        can_put_le(data, bits, SEC_HB_BYTES);
        send_frame(b, values, SEC_HEARTBEAT_BASE + (uint32_t)node, data, SEC_HB_BYTES);
    }
}

/* each node's whole state freshness: after the states it covers, which outrank a StateSync in
 * arbitration, so that it never arrives before them */
static void drives_syncs(BusTerminal *b, double *values) {
    int i;
    for (i = 0; i < N_NODES; i++) {
        int node = node_at(i);
        if (b->sent_state[node])
            send_signed(b, values, SEC_STATE_SYNC_BASE + (uint32_t)node, SEC_SS_BYTES, SEC_SS_MAC_BYTES, &SEC_SS_FRESH, 0,
                        b->sent_state[node], &b->state_key[node]);
    }
}

int bus_start(BusTerminal *b, Instance *inst, double now, const uint8_t *key, size_t key_size) {
    double *values = instance_values(inst);
    int i, j;
    b->secoc = values[BUS_PROFILE_VALUE] == 1.0;
    if (b->secoc && start_secoc(b, inst, key, key_size)) return STATUS_ERROR;
    send_configuration(b);
    for (j = 0; j < BUS_JOINTS; j++) b->last_valid[j] = now;
    b->gripper_valid = now;
    if (b->secoc)
        for (i = 0; i < N_NODES; i++) draw_challenge(b, values, node_at(i));
    b->next_periodic = now;
    bus_after_step(b, inst, now); /* the first heartbeats (secoc) and the drives' states at the start */
    return STATUS_OK;
}

/* A SessionEnable (secoc): opens the node's session (at freshness 0, under the key bound to its
 * challenge and the bridge's nonce), or, within it, enables, disables or e-stops. */
static int take_session_enable(BusTerminal *b, const double *values, int node, const lsb_operation *op) {
    uint64_t bits = can_get_le(op->data, op->data_length), f;
    uint32_t nonce = (uint32_t)can_raw(&SEC_SE_NONCE, bits);
    int command = (int)can_raw(&SEC_SE_COMMAND, bits);
    if (!b->has_session[node] || nonce != b->nonce[node]) {
        hmac_sha256_key opened;
        if (can_raw(&SEC_SE_FRESH, bits) != 0 || command == COMMAND_DISABLE) return -1;
        derive_key(b, "session", node, nonce, 3, &opened);
        if (!mac_matches(&opened, op, SEC_SE_MAC_BYTES, 0)) return -1;
        b->session_key[node] = opened, b->nonce[node] = nonce, b->has_session[node] = 1;
        b->received_enable[node] = 0, b->received_command[node] = 0;
    } else {
        if (!verifies(&b->session_key[node], op, SEC_SE_MAC_BYTES, &SEC_SE_FRESH, b->received_enable[node], 0, &f))
            return -1;
        b->received_enable[node] = f;
    }
    if (command == COMMAND_ESTOP) b->estopped_all = 1; /* one e-stop chain: every drive, latched */
    if (command == COMMAND_ENABLE && !b->estopped_all) b->node_enabled[node] = 1;
    else end_session(b, values, node);
    return 1;
}

/* A command frame in the node's session (secoc): 1 and its freshness, the gap since the last counted as missed. */
static int take_signed_command(BusTerminal *b, int node, const lsb_operation *op, int mac_bytes, const can_signal *fresh,
                               uint64_t *freshness) {
    uint64_t last = b->received_command[node];
    if (!b->has_session[node] || !verifies(&b->session_key[node], op, mac_bytes, fresh, last, 0, freshness)) return -1;
    b->errors[node] += (int)(*freshness - last - 1);
    b->received_command[node] = *freshness;
    return 1;
}

static int take_secoc(BusTerminal *b, double *values, const lsb_operation *op, double now) {
    uint32_t id = op->id;
    int n = op->data_length, node;
    uint64_t bits = can_get_le(op->data, n), f;
    if (id > SEC_SESSION_ENABLE_BASE && id <= SEC_SESSION_ENABLE_BASE + SEC_GRIPPER_NODE && n == SEC_SE_BYTES) {
        node = (int)(id - SEC_SESSION_ENABLE_BASE);
        if (node > BUS_JOINTS && node != SEC_GRIPPER_NODE) return 0;
        return take_session_enable(b, values, node, op) > 0 ? 1 : (b->errors[node]++, -1);
    }
    if (id > BUS_JOINT_COMMAND_BASE && id <= BUS_JOINT_COMMAND_BASE + BUS_JOINTS && n == SEC_JC_BYTES) {
        int j = (int)(id - BUS_JOINT_COMMAND_BASE) - 1;
        if (take_signed_command(b, j + 1, op, SEC_JC_MAC_BYTES, &SEC_JC_FRESH, &f) < 0) return b->errors[j + 1]++, -1;
        b->echo[j] = (int)(f & COUNTER_MASK);
        b->target[j] = can_raw(&SEC_JC_ENABLE, bits) ? can_value(&SEC_JC_VELOCITY, bits) : 0.0;
        b->last_valid[j] = now;
        return 1;
    }
    if (id == BUS_GRIPPER_COMMAND_ID && n == SEC_GC_BYTES) {
        if (take_signed_command(b, SEC_GRIPPER_NODE, op, SEC_GC_MAC_BYTES, &SEC_GC_FRESH, &f) < 0)
            return b->errors[SEC_GRIPPER_NODE]++, -1;
        b->close = (int)can_raw(&SEC_GC_CLOSE, bits);
        b->gripper_valid = now;
        return 1;
    }
    if (id == SEC_HEARTBEAT_BASE + SEC_BRIDGE_NODE && n == SEC_BHB_BYTES) return 1; /* the bridge is alive */
    if (id > SEC_COMMAND_SYNC_BASE && id <= SEC_COMMAND_SYNC_BASE + SEC_GRIPPER_NODE && n == SEC_CS_BYTES) {
        /* the bridge's whole command freshness: ours moves forward to it (the frames between were missed) */
        uint64_t last;
        node = (int)(id - SEC_COMMAND_SYNC_BASE);
        if (node > BUS_JOINTS && node != SEC_GRIPPER_NODE) return 0;
        last = b->received_command[node];
        if (!b->has_session[node] || !verifies(&b->session_key[node], op, SEC_CS_MAC_BYTES, &SEC_CS_FRESH, last, 1, &f))
            return b->errors[node]++, -1;
        b->errors[node] += (int)(f - last);
        b->received_command[node] = f;
        return 1;
    }
    return 0;
}

static int take_plain(BusTerminal *b, const lsb_operation *op, double now) {
    uint32_t id = op->id;
    const uint8_t *data = op->data;
    int n = op->data_length;
    if (id > BUS_JOINT_COMMAND_BASE && id <= BUS_JOINT_COMMAND_BASE + BUS_JOINTS && n == BUS_COMMAND_BYTES) {
        int j = (int)(id - BUS_JOINT_COMMAND_BASE) - 1;
        uint64_t bits = can_get_le(data, n);
        if (!checked_frame_taken(data, n, id, &BUS_COMMAND_COUNTER, &b->has_counter[j], &b->counter[j])) {
            b->errors[j + 1]++;
            return -1;
        }
        b->echo[j] = b->counter[j];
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
        if (command == COMMAND_ESTOP) b->estopped_all = 1; /* one e-stop chain: every drive, latched */
        b->enabled = command == COMMAND_ENABLE && !b->estopped_all;
        return 1;
    }
    return 0;
}

static int take_frame(BusTerminal *b, double *values, const lsb_operation *op, double now) {
    if (op->ide || op->rtr) return 0;
    return b->secoc ? take_secoc(b, values, op, now) : take_plain(b, op, now);
}

/* whether a node follows commands: plain, once the bridge enabled the drives; secoc, in a session that enabled it */
static int node_follows(const BusTerminal *b, int node) {
    return b->secoc ? b->has_session[node] && b->node_enabled[node] && !b->estopped_all : b->enabled;
}

void bus_before_step(BusTerminal *b, Instance *inst, double now) {
    double *values = instance_values(inst);
    double watchdog = values[BUS_WATCHDOG_VALUE];
    int j;
    for (j = 0; j < BUS_JOINTS; j++) {
        b->watchdog[j] = now - b->last_valid[j] > watchdog;
        values[BUS_QD_CMD_VALUE + j] = node_follows(b, j + 1) && !b->watchdog[j] ? b->target[j] : 0.0; /* else it holds */
    }
    b->gripper_watchdog = now - b->gripper_valid > watchdog;
    values[BUS_CLOSE_VALUE] = b->close && !b->gripper_watchdog;
}

void bus_after_step(BusTerminal *b, Instance *inst, double now) {
    double *values = instance_values(inst);
    uint8_t data[8];
    uint64_t bits;
    int j, periodic = b->secoc && now >= b->next_periodic;
    if (periodic) drives_heartbeats(b, values);
    for (j = 0; j < BUS_JOINTS; j++) {
        uint32_t node = (uint32_t)j + 1;
        double position = values[BUS_Q_VALUE + j], velocity = values[BUS_QD_VALUE + j];
        int on = node_follows(b, (int)node), estop = b->estopped_all;
        if (b->secoc) {
            uint64_t f = ++b->sent_state[node]; /* the node's JointState and JointRate of a tick share it */
            bits = can_encoded(&SEC_JS_POSITION, position) | can_encoded(&SEC_JS_ENABLED, on) |
                   can_encoded(&SEC_JS_WATCHDOG, b->watchdog[j]) | can_encoded(&SEC_JS_ESTOPPED, estop) |
                   can_encoded(&SEC_JS_ECHO, b->echo[j]);
            send_signed(b, values, BUS_JOINT_STATE_BASE + node, SEC_JS_BYTES, SEC_JS_MAC_BYTES, &SEC_JS_FRESH, bits, f,
                        &b->state_key[node]);
            send_signed(b, values, SEC_JOINT_RATE_BASE + node, SEC_JR_BYTES, SEC_JR_MAC_BYTES, &SEC_JR_FRESH,
                        can_encoded(&SEC_JR_VELOCITY, velocity), f, &b->state_key[node]);
        } else {
            bits = can_encoded(&BUS_STATE_POSITION, position) | can_encoded(&BUS_STATE_VELOCITY, velocity) |
                   can_encoded(&BUS_STATE_ENABLED, on) | can_encoded(&BUS_STATE_WATCHDOG, b->watchdog[j]) |
                   can_encoded(&BUS_STATE_ESTOPPED, estop) | can_encoded(&BUS_STATE_COUNTER_ECHO, b->echo[j]) |
                   can_encoded(&BUS_STATE_COMMAND_ERRORS, b->errors[node] & 0xFF);
            can_put_le(data, bits, BUS_STATE_BYTES);
            send_frame(b, values, BUS_JOINT_STATE_BASE + node, data, BUS_STATE_BYTES);
        }
    }
    bits = can_encoded(&BUS_GRIPPER_STATE_CLOSED, values[BUS_GRIPPER_CLOSED_VALUE]) |
           can_encoded(&BUS_GRIPPER_STATE_CLOSING, b->close) | can_encoded(&BUS_GRIPPER_STATE_WATCHDOG, b->gripper_watchdog) |
           can_encoded(&BUS_GRIPPER_STATE_GRASPED, values[BUS_GRASP_VALUE] != 0.0); /* the same bits in both profiles */
    if (b->secoc) {
        send_signed(b, values, BUS_GRIPPER_STATE_ID, SEC_GS_BYTES, SEC_GS_MAC_BYTES, &SEC_GS_FRESH, bits,
                    ++b->sent_state[SEC_GRIPPER_NODE], &b->state_key[SEC_GRIPPER_NODE]);
    } else {
        can_put_le(data, bits, BUS_GRIPPER_STATE_BYTES);
        send_frame(b, values, BUS_GRIPPER_STATE_ID, data, BUS_GRIPPER_STATE_BYTES);
    }
    if (periodic) {
        drives_syncs(b, values);
        b->next_periodic += PERIODIC_S;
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
            if (taken < 0) terminal_log(inst, "a frame was refused (its CRC, counter, MAC or freshness, or the gate)", now);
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
