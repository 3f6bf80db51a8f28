/* FMI-LS-BUS CAN operations: see ls_bus_can.h. Each operation is laid out argument by argument, so
 * nothing depends on the compiler's struct packing or the host's byte order. */
#include <string.h>

#include "ls_bus_can.h"

static void put_u16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v, p[1] = (uint8_t)(v >> 8); }
static void put_u32(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)v, p[1] = (uint8_t)(v >> 8), p[2] = (uint8_t)(v >> 16), p[3] = (uint8_t)(v >> 24);
}
static uint16_t get_u16(const uint8_t *p) { return (uint16_t)(p[0] | p[1] << 8); }
static uint32_t get_u32(const uint8_t *p) {
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

static int is_flag(uint8_t v) { return v <= 1; }

/* CAN FD's data lengths: 0..8, then 12, 16, 20, 24, 32, 48, 64 */
static int fd_length(unsigned n) { return n <= 8 || n == 12 || n == 16 || n == 20 || n == 24 || n == 32 || n == 48 || n == 64; }

static int data_fits(uint32_t op, unsigned n) {
    switch (op) {
    case LSB_CAN_TRANSMIT: return n <= 8;
    case LSB_CANFD_TRANSMIT: return fd_length(n);
    case LSB_CANXL_TRANSMIT: return n >= 1 && n <= LSB_MAX_DATA;
    default: return n <= 0xFFFFu;
    }
}

/* The bytes of an operation's arguments before its data (its fixed part), or -1: no such operation.
 * A Configuration's depends on its parameter kind. */
static int fixed_arguments(uint32_t op, uint8_t parameter) {
    switch (op) {
    case LSB_FORMAT_ERROR: return 2;
    case LSB_CAN_TRANSMIT: return 8;
    case LSB_CANFD_TRANSMIT: return 9;
    case LSB_CANXL_TRANSMIT: return 14;
    case LSB_CONFIRM: case LSB_ARBITRATION_LOST: return 4;
    case LSB_BUS_ERROR: return 7;
    case LSB_CONFIGURATION:
        return parameter >= LSB_CAN_BAUDRATE && parameter <= LSB_CANXL_BAUDRATE ? 5
               : parameter == LSB_ARBITRATION_LOST_BEHAVIOR ? 2 : -1;
    case LSB_STATUS: return 1;
    case LSB_WAKEUP: return 0;
    default: return -1;
    }
}

static int has_data(uint32_t op) {
    return op == LSB_FORMAT_ERROR || op == LSB_CAN_TRANSMIT || op == LSB_CANFD_TRANSMIT || op == LSB_CANXL_TRANSMIT;
}

/* Whether an operation's arguments take values the standard defines. */
static int well_formed(const lsb_operation *op) {
    switch (op->op) {
    case LSB_CAN_TRANSMIT: return is_flag(op->ide) && is_flag(op->rtr) && data_fits(op->op, op->data_length);
    case LSB_CANFD_TRANSMIT:
        return is_flag(op->ide) && is_flag(op->brs) && is_flag(op->esi) && data_fits(op->op, op->data_length);
    case LSB_CANXL_TRANSMIT: return is_flag(op->ide) && is_flag(op->sec) && data_fits(op->op, op->data_length);
    case LSB_BUS_ERROR:
        return op->error_code >= 1 && op->error_code <= 6 && op->error_flag >= 1 && op->error_flag <= 2 &&
               is_flag(op->is_sender);
    case LSB_CONFIGURATION:
        return op->parameter != LSB_ARBITRATION_LOST_BEHAVIOR ||
               (op->value >= LSB_BUFFER_AND_RETRANSMIT && op->value <= LSB_DISCARD_AND_NOTIFY);
    case LSB_STATUS: return op->status >= LSB_ERROR_ACTIVE && op->status <= LSB_BUS_OFF;
    default: return 1;
    }
}

int lsb_write(lsb_buffer *buffer, const lsb_operation *op) {
    int fixed = fixed_arguments(op->op, op->parameter);
    size_t data = has_data(op->op) ? op->data_length : 0, length;
    uint8_t *p;
    if (fixed < 0 || !well_formed(op) || (data && !op->data)) return -1;
    length = LSB_HEADER_BYTES + (size_t)fixed + data;
    if (buffer->used > buffer->capacity || buffer->capacity - buffer->used < length) return -1;
    p = buffer->bytes + buffer->used;
    put_u32(p, op->op);
    put_u32(p + 4, (uint32_t)length);
    p += LSB_HEADER_BYTES;
    switch (op->op) {
    case LSB_FORMAT_ERROR: put_u16(p, op->data_length); break;
    case LSB_CAN_TRANSMIT: put_u32(p, op->id), p[4] = op->ide, p[5] = op->rtr, put_u16(p + 6, op->data_length); break;
    case LSB_CANFD_TRANSMIT:
        put_u32(p, op->id), p[4] = op->ide, p[5] = op->brs, p[6] = op->esi, put_u16(p + 7, op->data_length);
        break;
    case LSB_CANXL_TRANSMIT:
        put_u32(p, op->id), p[4] = op->ide, p[5] = op->sec, p[6] = op->sdt, p[7] = op->vcid;
        put_u32(p + 8, op->af), put_u16(p + 12, op->data_length);
        break;
    case LSB_CONFIRM: case LSB_ARBITRATION_LOST: put_u32(p, op->id); break;
    case LSB_BUS_ERROR: put_u32(p, op->id), p[4] = op->error_code, p[5] = op->error_flag, p[6] = op->is_sender; break;
    case LSB_CONFIGURATION:
        p[0] = op->parameter;
        if (fixed == 5) put_u32(p + 1, op->value);
        else p[1] = (uint8_t)op->value;
        break;
    case LSB_STATUS: p[0] = op->status; break;
    default: break; /* Wakeup: no arguments */
    }
    if (data) memcpy(p + fixed, op->data, data);
    buffer->used += length;
    return 0;
}

/* The Format Error that answers `n` refused bytes at `at`. */
static int format_error(lsb_operation *op, const uint8_t *at, size_t n) {
    memset(op, 0, sizeof *op);
    op->op = LSB_FORMAT_ERROR;
    op->data = at;
    op->data_length = (uint16_t)(n > 0xFFFFu ? 0xFFFFu : n);
    return -1;
}

int lsb_read(const uint8_t *bytes, size_t size, size_t *pos, lsb_operation *op) {
    const uint8_t *at = bytes + *pos, *p;
    size_t left = size - *pos, length, data = 0;
    int fixed;
    if (*pos >= size) return 0;
    if (left < LSB_HEADER_BYTES || get_u32(at + 4) < LSB_HEADER_BYTES || get_u32(at + 4) > left) {
        *pos = size; /* no length to trust: the rest is refused */
        return format_error(op, at, left);
    }
    length = get_u32(at + 4);
    *pos += length;
    memset(op, 0, sizeof *op);
    op->op = get_u32(at);
    p = at + LSB_HEADER_BYTES;
    if (op->op == LSB_CONFIGURATION && length > LSB_HEADER_BYTES) op->parameter = p[0];
    fixed = fixed_arguments(op->op, op->parameter);
    if (fixed < 0 && op->op != LSB_CONFIGURATION) { /* a later version's operation: handed on as it is */
        op->data = p;
        op->data_length = (uint16_t)(length - LSB_HEADER_BYTES > 0xFFFFu ? 0xFFFFu : length - LSB_HEADER_BYTES);
        return 1;
    }
    if (fixed < 0 || length < LSB_HEADER_BYTES + (size_t)fixed) return format_error(op, at, length);
    switch (op->op) {
    case LSB_FORMAT_ERROR: data = get_u16(p); break;
    case LSB_CAN_TRANSMIT: op->id = get_u32(p), op->ide = p[4], op->rtr = p[5], data = get_u16(p + 6); break;
    case LSB_CANFD_TRANSMIT: op->id = get_u32(p), op->ide = p[4], op->brs = p[5], op->esi = p[6], data = get_u16(p + 7); break;
    case LSB_CANXL_TRANSMIT:
        op->id = get_u32(p), op->ide = p[4], op->sec = p[5], op->sdt = p[6], op->vcid = p[7];
        op->af = get_u32(p + 8), data = get_u16(p + 12);
        break;
    case LSB_CONFIRM: case LSB_ARBITRATION_LOST: op->id = get_u32(p); break;
    case LSB_BUS_ERROR: op->id = get_u32(p), op->error_code = p[4], op->error_flag = p[5], op->is_sender = p[6]; break;
    case LSB_CONFIGURATION: op->value = fixed == 5 ? get_u32(p + 1) : p[1]; break;
    case LSB_STATUS: op->status = p[0]; break;
    default: break;
    }
    /* a Configuration may also come as long as the C struct with its union (13 bytes, whatever the
     * parameter): what writers that copy the standard header's struct send, such as fmi-ls-bus 0.3.0 */
    if (length != LSB_HEADER_BYTES + (size_t)fixed + data && !(op->op == LSB_CONFIGURATION && length == LSB_HEADER_BYTES + 5))
        return format_error(op, at, length);
    op->data_length = (uint16_t)data;
    op->data = data ? p + fixed : NULL;
    if (!well_formed(op)) return format_error(op, at, length);
    return 1;
}
