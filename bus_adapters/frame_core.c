/* The CAN frames' hot path, compiled (bus_adapters/frame_core.py loads it).

   The CAN link's records: each frame's record (identifier, DLC, data, timestamp) and its 64-bit
   truncated HMAC-SHA256 over a direction label, a per-direction sequence number and the record,
   sealed and opened here for both ends of the link.

   The bridge's state frames: JointState, JointRate (secoc) and GripperState, verified (secoc: the
   node's state key and the frame's freshness), decoded from the DBC's layouts (which Python reads
   from cantools and hands over), passed through the plausibility gate and filed into the joint
   table, a run of frames per call. The first frame that is anything else, or that is not the usual
   case (no key or freshness yet, a MAC that does not verify, a gate that refuses it, a drive's new
   command-error count), ends the run untouched: Python's JointLink._take takes it with every rule of
   the protocol, reading and writing the same table.

   HMAC-SHA256 (RFC 2104) is built on the SHA-256 of the system's libcrypto, reached through function
   pointers (no OpenSSL headers are needed to build this), with each key's inner and outer states
   computed once: 0.13 us a MAC, where libcrypto's one-shot HMAC() takes 3.5 (its look-ups per call). */

#define _POSIX_C_SOURCE 200809L /* send() and its flags under -std=c99 */

#include <errno.h>
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/types.h>

#include "can_signals.h" /* fmu_src/: the signal layouts and the CRC, as the FMUs' CAN terminal reads them */

typedef int (*sha_init_fn)(void *ctx);
typedef int (*sha_update_fn)(void *ctx, const void *data, size_t n);
typedef int (*sha_final_fn)(unsigned char *out, void *ctx);

static sha_init_fn sha_init;
static sha_update_fn sha_update;
static sha_final_fn sha_final;

#define SHA_CTX_BYTES 128 /* OpenSSL's SHA256_CTX is 112 bytes */
#define SHA_BLOCK 64

typedef struct {
    uint8_t inner[SHA_CTX_BYTES], outer[SHA_CTX_BYTES]; /* after the key's ipad and opad blocks */
} gc_hmac_key;

#define RECORD_BYTES 21 /* identifier (4), DLC (1), data (8), timestamp (8), little-endian */
#define TAG_BYTES 8
#define EXTENDED_FLAG 0x80000000u
#define MAX_JOINTS 6
#define NODES 8 /* node numbers 1..7 (the gripper is 7) */
#define SLOTS 16 /* freshness slots: JointState j -> j, GripperState -> 7, JointRate j -> 8 + j */
#define LABEL_BYTES 16
#define GRIPPER_NODE 7
#define HEARTBEAT_NODES 128 /* node numbers of a heartbeat's identifier: 0..0x7F */

typedef struct {
    uint32_t id;
    uint8_t extended, dlc, data[8], pad[2];
    double stamp;
} gc_frame;

typedef struct {
    gc_hmac_key key;
    uint8_t label[LABEL_BYTES];
    int32_t label_len, pad;
    uint64_t seq;
} gc_sealer;

enum { F_POSITION, F_VELOCITY, F_ENABLED, F_WATCHDOG, F_ESTOPPED, F_ECHO, F_ERRORS, F_CLOSED, F_GRASPED,
       F_FRESH, F_MAC, F_CHALLENGE, F_COUNT };

typedef can_signal gc_field;

typedef struct {
    int32_t length, pad;
    gc_field f[F_COUNT];
} gc_layout;

#define MAX_FIELDS 12

/* any message of a profile, for encoding: its fields in the DBC's order, and which of them carry the
   freshness value and the MAC (secoc) or the rolling counter and the CRC (plain commands); -1: none */
typedef struct {
    int32_t length, n_fields, fresh, mac, counter, crc;
    gc_field f[MAX_FIELDS];
} gc_message;

typedef struct {
    int32_t secoc, n_joints, joint_state_base, joint_rate_base, gripper_state_id, pad0;
    gc_layout joint_state, joint_rate, gripper_state;
    uint8_t state_key[NODES][16];
    gc_hmac_key state_mac_key[NODES];
    int32_t has_state_key[NODES];
    uint64_t received[SLOTS];
    int32_t has_received[SLOTS];
    double position[MAX_JOINTS], velocity[MAX_JOINTS], received_at[MAX_JOINTS], rate_at[MAX_JOINTS];
    double gate_rate[MAX_JOINTS];
    int32_t enabled[MAX_JOINTS], watchdog[MAX_JOINTS], estopped[MAX_JOINTS], counter_echo[MAX_JOINTS];
    int32_t sent_counter[MAX_JOINTS], last_command[MAX_JOINTS], reported_errors[MAX_JOINTS]; /* -1: none yet */
    double gate_slack, gate_step, gripper_closed;
    int32_t grasped, pad1;
    int64_t counter_gaps, frames_taken;
    /* the drives' heartbeats (their challenge, secoc, and command-error count: the usual case is one
       that brings neither new) and StateSyncs (secoc) */
    int32_t heartbeat_base, state_sync_base;
    gc_layout heartbeat, state_sync;
    uint32_t challenge[NODES];
    int32_t has_challenge[NODES];
    double heartbeat_at[HEARTBEAT_NODES];
    int32_t heard_drives, pad2;
    int64_t resyncs;
} gc_core;

size_t gc_core_size(void) { return sizeof(gc_core); }
size_t gc_frame_size(void) { return sizeof(gc_frame); }
size_t gc_sealer_size(void) { return sizeof(gc_sealer); }

void gc_init(void *init, void *update, void *final) {
    sha_init = (sha_init_fn)init, sha_update = (sha_update_fn)update, sha_final = (sha_final_fn)final;
}

static void hmac_key(gc_hmac_key *k, const uint8_t *key, size_t n) { /* n <= SHA_BLOCK */
    uint8_t pad[SHA_BLOCK];
    memset(pad, 0x36, SHA_BLOCK);
    for (size_t i = 0; i < n; i++) pad[i] ^= key[i];
    sha_init(k->inner), sha_update(k->inner, pad, SHA_BLOCK);
    memset(pad, 0x5c, SHA_BLOCK);
    for (size_t i = 0; i < n; i++) pad[i] ^= key[i];
    sha_init(k->outer), sha_update(k->outer, pad, SHA_BLOCK);
}

static void hmac_sha256(const gc_hmac_key *k, const uint8_t *data, size_t n, uint8_t out[32]) {
    uint8_t ctx[SHA_CTX_BYTES];
    memcpy(ctx, k->inner, SHA_CTX_BYTES);
    sha_update(ctx, data, n), sha_final(out, ctx);
    memcpy(ctx, k->outer, SHA_CTX_BYTES);
    sha_update(ctx, out, 32), sha_final(out, ctx);
}

void gc_sealer_init(gc_sealer *s, const uint8_t *key32) { hmac_key(&s->key, key32, 32); }

void gc_set_state_key(gc_core *c, int node, const uint8_t *key16) {
    memcpy(c->state_key[node], key16, 16);
    hmac_key(&c->state_mac_key[node], key16, 16);
    c->has_state_key[node] = 1;
}

/* HMAC-SHA256 of data under a key of up to 64 bytes (for tests against Python's hmac) */
void gc_hmac(const uint8_t *key, size_t key_len, const uint8_t *data, size_t n, uint8_t out[32]) {
    gc_hmac_key k;
    hmac_key(&k, key, key_len);
    hmac_sha256(&k, data, n, out);
}

static int equal_in_constant_time(const uint8_t *a, const uint8_t *b, size_t n) {
    uint8_t diff = 0;
    for (size_t i = 0; i < n; i++) diff |= a[i] ^ b[i];
    return diff == 0;
}

/* the record of a frame, and its tag under the sealer (which moves on by one) */
static void tag(gc_sealer *s, const uint8_t *record, uint8_t *out) {
    uint8_t message[LABEL_BYTES + 8 + RECORD_BYTES], mac[32];
    memcpy(message, s->label, (size_t)s->label_len);
    can_put_le(message + s->label_len, s->seq++, 8);
    memcpy(message + s->label_len + 8, record, RECORD_BYTES);
    hmac_sha256(&s->key, message, (size_t)s->label_len + 8 + RECORD_BYTES, mac);
    memcpy(out, mac, TAG_BYTES);
}

/* the frames that pass the n_filters (identifier, mask) filters (n_filters < 0: no filters, all pass;
   a frame passes one when (its identifier ^ the filter's) & the mask is 0), sealed into records of
   RECORD_BYTES + TAG_BYTES each, in order; returns how many */
long gc_link_seal(gc_sealer *s, const gc_frame *frames, long n, const uint32_t *filter_ids, const uint32_t *filter_masks,
                  long n_filters, uint8_t *out) {
    long written = 0;
    for (long i = 0; i < n; i++) {
        const gc_frame *f = &frames[i];
        int passes = n_filters < 0;
        for (long k = 0; k < n_filters && !passes; k++) passes = ((f->id ^ filter_ids[k]) & filter_masks[k]) == 0;
        if (!passes) continue;
        uint8_t dlc = f->dlc > 8 ? 8 : f->dlc;
        can_put_le(out, f->id | (f->extended ? EXTENDED_FLAG : 0), 4);
        out[4] = dlc;
        memset(out + 5, 0, 8);
        memcpy(out + 5, f->data, dlc);
        memcpy(out + 13, &f->stamp, 8); /* x86-64 and aarch64: little-endian doubles */
        tag(s, out, out + RECORD_BYTES);
        out += RECORD_BYTES + TAG_BYTES, written++;
    }
    return written;
}

/* the frames sealed into out (as gc_link_seal, unfiltered) and written to the socket fd in one
   non-blocking send; returns the bytes it took (fewer than n records' worth: the caller writes the
   rest from out), or -errno */
long gc_link_send(gc_sealer *s, const gc_frame *frames, long n, int fd, uint8_t *out) {
    size_t bytes = (size_t)gc_link_seal(s, frames, n, NULL, NULL, -1, out) * (RECORD_BYTES + TAG_BYTES);
    ssize_t sent = send(fd, out, bytes, MSG_DONTWAIT | MSG_NOSIGNAL);
    if (sent < 0) return errno == EAGAIN || errno == EWOULDBLOCK ? 0 : -errno;
    return (long)sent;
}

/* n records into frames, in order; returns how many verified (the first that does not ends it) */
long gc_link_open(gc_sealer *s, const uint8_t *records, long n, gc_frame *out) {
    for (long i = 0; i < n; i++, records += RECORD_BYTES + TAG_BYTES) {
        uint8_t expected[TAG_BYTES];
        tag(s, records, expected);
        if (!equal_in_constant_time(expected, records + RECORD_BYTES, TAG_BYTES)) {
            s->seq--; /* as if never tried: the link is closed on a bad record anyway */
            return i;
        }
        uint32_t ident = (uint32_t)can_get_le(records, 4);
        gc_frame *f = &out[i];
        memset(f, 0, sizeof *f);
        f->id = ident & ~EXTENDED_FLAG;
        f->extended = (ident & EXTENDED_FLAG) != 0;
        f->dlc = records[4] > 8 ? 8 : records[4];
        memcpy(f->data, records + 5, f->dlc);
        memcpy(&f->stamp, records + 13, 8);
    }
    return n;
}

/* the first freshness value after last whose low `bits` bits are `low` (secoc.next_freshness) */
static uint64_t next_freshness(uint64_t last, uint64_t low, int bits) {
    uint64_t size = 1ull << bits, candidate = (last & ~(size - 1)) | low;
    return candidate <= last ? candidate + size : candidate;
}

/* a secoc frame's MAC (the frame carries its first bytes): HMAC-SHA256 under k over the identifier
   (2 bytes) and the whole freshness value (8 bytes, both big-endian), then the bytes before the MAC */
static void frame_mac(const gc_hmac_key *k, uint32_t id, uint64_t freshness, const uint8_t *head, int head_bytes,
                      uint8_t mac[32]) {
    uint8_t message[2 + 8 + 8];
    message[0] = (uint8_t)(id >> 8), message[1] = (uint8_t)id;
    for (int b = 0; b < 8; b++) message[2 + b] = (uint8_t)(freshness >> (56 - 8 * b));
    memcpy(message + 10, head, (size_t)head_bytes);
    hmac_sha256(k, message, (size_t)(10 + head_bytes), mac);
}

/* whether a received frame ends in the MAC of its bytes at this freshness value */
static int mac_verifies(const gc_hmac_key *k, const gc_frame *f, int mac_bytes, uint64_t freshness) {
    uint8_t mac[32];
    int head = f->dlc - mac_bytes;
    frame_mac(k, f->id, freshness, f->data, head, mac);
    return equal_in_constant_time(mac, f->data + head, (size_t)mac_bytes);
}

/* a secoc state frame's MAC under the node's state key and the freshness rebuilt after last */
static int verifies(const gc_core *c, const gc_frame *f, const gc_layout *layout, int node, uint64_t last,
                    uint64_t bits, uint64_t *freshness) {
    *freshness = next_freshness(last, can_raw(&layout->f[F_FRESH], bits), layout->f[F_FRESH].length);
    return mac_verifies(&c->state_mac_key[node], f, layout->f[F_MAC].length / 8, *freshness);
}

/* JointLink._plausible: a rate within the gate, a position step that rate allows since the last state */
static int plausible(const gc_core *c, int j, double position, double velocity, double now, int rate_only) {
    int step_ok = rate_only || !isfinite(c->received_at[j]) ||
                  fabs(position - c->position[j]) <= c->gate_rate[j] * (now - c->received_at[j] + c->gate_slack) + c->gate_step;
    return step_ok && fabs(velocity) <= c->gate_rate[j] && isfinite(position) && isfinite(velocity);
}

/* a node's heartbeat that tells nothing new: its time, and that the drives speak this profile */
static int heartbeat_taken(gc_core *c, const gc_frame *f, int node, double now) {
    const gc_layout *layout = &c->heartbeat;
    if (f->extended || f->dlc != layout->length) return 0;
    uint64_t bits = can_get_le(f->data, f->dlc);
    if (c->secoc && (!c->has_challenge[node] || c->challenge[node] != (uint32_t)can_raw(&layout->f[F_CHALLENGE], bits)))
        return 0; /* a new challenge: a new state key, the node's session gone */
    if (layout->f[F_ERRORS].length && node <= c->n_joints) {
        int errors = (int)can_raw(&layout->f[F_ERRORS], bits), j = node - 1;
        if (c->reported_errors[j] >= 0 && errors != c->reported_errors[j]) return 0; /* an event */
        c->reported_errors[j] = errors;
    }
    c->heartbeat_at[node] = now, c->heard_drives = 1;
    c->frames_taken++;
    return 1;
}

/* a node's StateSync that verifies and is not behind: its state frames' freshness moved to it */
static int state_sync_taken(gc_core *c, const gc_frame *f, int node) {
    const gc_layout *layout = &c->state_sync;
    int slots[2] = {node, node < GRIPPER_NODE ? 8 + node : node};
    if (f->extended || f->dlc != layout->length || !c->has_state_key[node]) return 0;
    uint64_t last = 0;
    for (int i = 0; i < 2; i++)
        if (c->has_received[slots[i]] && c->received[slots[i]] > last) last = c->received[slots[i]];
    const gc_field *fresh = &layout->f[F_FRESH];
    uint64_t mask = fresh->length >= 64 ? ~0ull : ((1ull << fresh->length) - 1);
    uint64_t freshness = (last & ~mask) | can_raw(fresh, can_get_le(f->data, f->dlc));
    if (freshness < last || !mac_verifies(&c->state_mac_key[node], f, layout->f[F_MAC].length / 8, freshness)) return 0;
    if (freshness > last) c->counter_gaps += (int64_t)(freshness - last), c->resyncs++;
    for (int i = 0; i < 2; i++) {
        int s = slots[i];
        if (!c->has_received[s] || c->received[s] < freshness) c->received[s] = freshness;
        c->has_received[s] = 1;
    }
    c->frames_taken++;
    return 1;
}

static int take_one(gc_core *c, const gc_frame *f, double now) {
    const gc_layout *layout;
    int j = -1, node, slot;
    if (f->extended) return 0;
    if (f->id > (uint32_t)c->heartbeat_base && f->id <= (uint32_t)c->heartbeat_base + GRIPPER_NODE)
        return heartbeat_taken(c, f, (int)f->id - c->heartbeat_base, now);
    if (c->secoc && f->id > (uint32_t)c->state_sync_base && f->id <= (uint32_t)c->state_sync_base + GRIPPER_NODE)
        return state_sync_taken(c, f, (int)f->id - c->state_sync_base);
    if (f->id > (uint32_t)c->joint_state_base && f->id <= (uint32_t)(c->joint_state_base + c->n_joints)) {
        layout = &c->joint_state, j = (int)f->id - c->joint_state_base - 1, node = slot = j + 1;
    } else if (c->secoc && f->id > (uint32_t)c->joint_rate_base && f->id <= (uint32_t)(c->joint_rate_base + c->n_joints)) {
        layout = &c->joint_rate, j = (int)f->id - c->joint_rate_base - 1, node = j + 1, slot = 8 + j + 1;
    } else if (f->id == (uint32_t)c->gripper_state_id) {
        layout = &c->gripper_state, node = slot = 7;
    } else {
        return 0;
    }
    if (f->dlc != layout->length) return 0;
    uint64_t bits = can_get_le(f->data, f->dlc), freshness = 0;
    if (c->secoc && (!c->has_received[slot] || !c->has_state_key[node] ||
                     !verifies(c, f, layout, node, c->received[slot], bits, &freshness)))
        return 0;
    const gc_field *fs = layout->f;
    if (layout == &c->joint_state) {
        double position = can_value(&fs[F_POSITION], bits);
        double velocity = fs[F_VELOCITY].length ? can_value(&fs[F_VELOCITY], bits) : c->velocity[j];
        int errors = fs[F_ERRORS].length ? (int)can_raw(&fs[F_ERRORS], bits) : -1;
        if (errors >= 0 && c->reported_errors[j] >= 0 && errors != c->reported_errors[j]) return 0; /* an event */
        if (!plausible(c, j, position, velocity, now, 0)) return 0;
        if (errors >= 0) c->reported_errors[j] = errors;
        c->position[j] = position, c->received_at[j] = now;
        if (fs[F_VELOCITY].length) c->velocity[j] = velocity, c->rate_at[j] = now;
        c->enabled[j] = (int)can_raw(&fs[F_ENABLED], bits);
        c->watchdog[j] = (int)can_raw(&fs[F_WATCHDOG], bits);
        c->estopped[j] = (int)can_raw(&fs[F_ESTOPPED], bits);
        c->counter_echo[j] = (int)can_raw(&fs[F_ECHO], bits);
        c->sent_counter[j] = c->last_command[j];
    } else if (layout == &c->joint_rate) {
        double velocity = can_value(&fs[F_VELOCITY], bits);
        if (!plausible(c, j, c->position[j], velocity, now, 1)) return 0;
        c->velocity[j] = velocity, c->rate_at[j] = now;
    } else {
        c->gripper_closed = can_value(&fs[F_CLOSED], bits);
        c->grasped = (int)can_raw(&fs[F_GRASPED], bits);
    }
    if (c->secoc) {
        c->counter_gaps += (int64_t)(freshness - c->received[slot] - 1);
        c->received[slot] = freshness;
    }
    c->frames_taken++;
    return 1;
}

/* takes frames in order while they are the usual state frames; returns how many it took */
long gc_take(gc_core *c, const gc_frame *frames, long n, double now) {
    for (long i = 0; i < n; i++)
        if (!take_one(c, &frames[i], now)) return i;
    return n;
}

/* the first drive that must stop the bridge, by the checks' order: one silent for longer than
   timeout (any joint before the rest), else one e-stopped or whose accepted commands lag ours by
   more than max_lag (4-bit counters). Returns GC_HEALTHY, or the check (GC_SILENT, GC_ESTOPPED,
   GC_LAGGING) times 256 plus the joint's index; the caller words the reason. */
enum { GC_HEALTHY = 0, GC_SILENT = 1, GC_ESTOPPED = 2, GC_LAGGING = 3 };

long gc_drives_unhealthy(const gc_core *c, double now, double timeout, int max_lag) {
    for (int j = 0; j < c->n_joints; j++)
        if (now - c->received_at[j] > timeout) return GC_SILENT * 256 + j;
    for (int j = 0; j < c->n_joints; j++) {
        if (c->estopped[j]) return GC_ESTOPPED * 256 + j;
        if (((c->sent_counter[j] - c->counter_echo[j]) & 0xF) > max_lag) return GC_LAGGING * 256 + j;
    }
    return GC_HEALTHY;
}

/* a value into its signal as cantools encodes it: held within the DBC's range, (v - offset) / scale
   rounded half to even, in two's complement over the signal's bits */
/* n frames: frame i of message table[which[i]], its identifier ids[i], its field k the value
   values[i * MAX_FIELDS + k]. A signed message's freshness field carries the low bits of counts[i]
   and its MAC the truncated HMAC-SHA256 under the 16-byte key keys[16 i] over the identifier, the
   whole freshness value and the bytes before the MAC; a checked one's counter field the low bits of
   counts[i], and its CRC byte the CRC-8 over the identifier's low byte and the bytes before it */
/* one frame of message m under identifier id from its field values v (see gc_encode); key: the
   secoc MAC's (NULL for a checked or plain message) */
static void encode_one(const gc_message *m, uint32_t id, const double *v, const gc_hmac_key *key, uint64_t count,
                       gc_frame *f) {
    uint64_t bits = 0;
    for (int k = 0; k < m->n_fields; k++) {
        const gc_field *field = &m->f[k];
        if (k == m->mac || k == m->crc) continue;
        if (k == m->fresh || k == m->counter) {
            uint64_t mask = field->length >= 64 ? ~0ull : ((1ull << field->length) - 1);
            bits |= (count & mask) << field->start;
        } else {
            bits |= can_encoded(field, v[k]);
        }
    }
    memset(f, 0, sizeof *f);
    f->id = id, f->dlc = (uint8_t)m->length;
    can_put_le(f->data, bits, m->length);
    if (m->mac >= 0) {
        int mac_bytes = m->f[m->mac].length / 8, head = m->length - mac_bytes;
        uint8_t mac[32];
        frame_mac(key, f->id, count, f->data, head, mac);
        memcpy(f->data + head, mac, (size_t)mac_bytes);
    } else if (m->crc >= 0) {
        f->data[m->length - 1] = can_crc8_j1850((uint8_t)f->id, f->data, m->length - 1);
    }
}

/* n frames: frame i of message table[which[i]], its identifier ids[i], its field k the value
   values[i * MAX_FIELDS + k]. A signed message's freshness field carries the low bits of counts[i]
   and its MAC the truncated HMAC-SHA256 under the 16-byte key keys[16 i] over the identifier, the
   whole freshness value and the bytes before the MAC; a checked one's counter field the low bits of
   counts[i], and its CRC byte the CRC-8 over the identifier's low byte and the bytes before it */
void gc_encode(const gc_message *table, const int32_t *which, const uint32_t *ids, const double *values,
               const uint8_t *keys, const uint64_t *counts, long n, gc_frame *out) {
    for (long i = 0; i < n; i++) {
        const gc_message *m = &table[which[i]];
        gc_hmac_key k;
        if (m->mac >= 0) hmac_key(&k, keys + 16 * i, 16);
        encode_one(m, ids[i], values + i * MAX_FIELDS, &k, counts[i], &out[i]);
    }
}

/* The bridge's side of the joint commands (bridge_io.JointLink's usual cycle): a JointCommand per
   joint from the joint rates and accelerations, at the joint's next counter or freshness, in one
   call, as the profiles' joint_commands make them through gc_encode. The counters and freshness
   values live here (Python's rules for single frames and syncs read and write them too). */
typedef struct {
    int32_t secoc, joint_command_base, velocity, acceleration, enable, pad; /* velocity ..: fields of `command` */
    gc_message command;
    gc_hmac_key session_mac_key[MAX_JOINTS], no_session_key; /* no session: a zero key, as the profile signs then */
    int32_t has_session[MAX_JOINTS];
    uint64_t sent[MAX_JOINTS]; /* secoc: the last freshness sent in the joint's session; plain: the last counter */
    int32_t has_sent[MAX_JOINTS];
} gc_commands;

size_t gc_commands_size(void) { return sizeof(gc_commands); }

void gc_set_command_key(gc_commands *c, int joint, const uint8_t *key16) { /* key16 NULL: no session */
    c->has_session[joint] = key16 != NULL;
    if (key16 != NULL) hmac_key(&c->session_mac_key[joint], key16, 16);
}

void gc_commands_init(gc_commands *c) {
    static const uint8_t zeros[16];
    hmac_key(&c->no_session_key, zeros, 16);
}

/* joints 1..n's command frames (Enable = enable) into out; returns n. secoc: a joint in session at
   its next freshness under its session key, one without at freshness 1 under the zero key (a frame
   no drive accepts; its freshness is not kept); plain: at its next 4-bit counter */
long gc_joint_commands(gc_commands *c, long n, const double *rate, const double *accel, int enable, gc_frame *out) {
    for (long j = 0; j < n; j++) {
        double v[MAX_FIELDS] = {0};
        v[c->velocity] = rate[j], v[c->acceleration] = accel[j], v[c->enable] = enable;
        uint64_t last = c->has_sent[j] ? c->sent[j] : 0, count;
        const gc_hmac_key *key = NULL;
        if (c->secoc) {
            key = c->has_session[j] ? &c->session_mac_key[j] : &c->no_session_key;
            count = c->has_session[j] ? last + 1 : 1;
        } else {
            count = (last + 1) & 0xF;
        }
        if (!c->secoc || c->has_session[j]) c->sent[j] = count, c->has_sent[j] = 1;
        encode_one(&c->command, (uint32_t)(c->joint_command_base + j + 1), v, key, count, &out[j]);
    }
    return n;
}

/* The drives' side (the rig emulator): the joint command frames they accept, applied to the drives'
   targets a run at a time, as DriveSet.poll and the profile's accept do for the usual case (secoc: a
   JointCommand that verifies in its node's session; plain: one whose CRC is right and whose counter
   advanced by 1 to max_counter_step). Any other frame, or any that does not pass, ends the run
   untouched, for Python. */
typedef struct {
    int32_t secoc, n_joints, joint_command_base, velocity, enable, max_counter_step; /* velocity, enable: fields of `command` */
    gc_message command;
    uint8_t session_key[MAX_JOINTS][16];
    gc_hmac_key session_mac_key[MAX_JOINTS];
    int32_t has_session[MAX_JOINTS];
    uint64_t received[MAX_JOINTS]; /* secoc: the last freshness accepted (0: none); plain: the last counter */
    int32_t has_received[MAX_JOINTS];
    int32_t echo[MAX_JOINTS], has_echo[MAX_JOINTS];
    double target[MAX_JOINTS], last_valid[MAX_JOINTS], qd_max[MAX_JOINTS];
    int64_t accepted, counter_gaps, taken;
} gc_drives;

size_t gc_drives_size(void) { return sizeof(gc_drives); }

void gc_set_session_key(gc_drives *d, int joint, const uint8_t *key16) { /* key16 NULL: no session */
    d->has_session[joint] = key16 != NULL;
    if (key16 != NULL) {
        memcpy(d->session_key[joint], key16, 16);
        hmac_key(&d->session_mac_key[joint], key16, 16);
    }
}

static int command_taken(gc_drives *d, const gc_frame *f, double now) {
    const gc_message *m = &d->command;
    if (f->extended || f->id <= (uint32_t)d->joint_command_base || f->id > (uint32_t)(d->joint_command_base + d->n_joints) ||
        f->dlc != m->length)
        return 0;
    int j = (int)f->id - d->joint_command_base - 1;
    uint64_t bits = can_get_le(f->data, f->dlc);
    if (d->secoc) {
        if (!d->has_session[j]) return 0;
        const gc_field *fresh = &m->f[m->fresh];
        uint64_t last = d->received[j], freshness = next_freshness(last, can_raw(fresh, bits), fresh->length);
        if (!mac_verifies(&d->session_mac_key[j], f, m->f[m->mac].length / 8, freshness)) return 0;
        d->counter_gaps += (int64_t)(freshness - last - 1);
        d->received[j] = freshness, d->has_received[j] = 1;
        d->echo[j] = (int32_t)(freshness & 0xF), d->has_echo[j] = 1;
    } else {
        if (can_crc8_j1850((uint8_t)f->id, f->data, f->dlc - 1) != f->data[f->dlc - 1]) return 0;
        uint64_t counter = can_raw(&m->f[m->counter], bits);
        if (d->has_received[j]) {
            uint64_t step = (counter - d->received[j]) & 0xF;
            if (step == 0 || step > (uint64_t)d->max_counter_step) return 0;
            d->counter_gaps += (int64_t)(step - 1);
        }
        d->received[j] = counter, d->has_received[j] = 1;
    }
    d->accepted++;
    double command = can_raw(&m->f[d->enable], bits) ? can_value(&m->f[d->velocity], bits) : 0.0;
    double limit = d->qd_max[j];
    command = command < -limit ? -limit : command;
    d->target[j] = command > limit ? limit : command;
    d->last_valid[j] = now;
    d->taken++;
    return 1;
}

/* takes frames in order while they are the usual joint commands; returns how many it took */
long gc_drives_take(gc_drives *d, const gc_frame *frames, long n, double now) {
    for (long i = 0; i < n; i++)
        if (!command_taken(d, &frames[i], now)) return i;
    return n;
}
