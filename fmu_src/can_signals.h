/* A CAN frame's signals as the rig's DBC lays them out (little-endian, start bits from bit 0 of byte
 * 0), and the plain profile's CRC-8: shared by the FMUs' CAN terminal (can_terminal.c) and the HIL
 * frame core (bus_adapters/frame_core.c), so a frame means the same on every side of the bus. */
#ifndef GRAPPLE_CAN_SIGNALS_H
#define GRAPPLE_CAN_SIGNALS_H

#include <math.h>
#include <stdint.h>

typedef struct {
    int32_t start, length, is_signed, pad; /* length 0: the message has no such signal */
    double scale, offset, minimum, maximum;
} can_signal;

static void can_put_le(uint8_t *out, uint64_t v, int n) {
    for (int i = 0; i < n; i++) out[i] = (uint8_t)(v >> (8 * i));
}

static uint64_t can_get_le(const uint8_t *in, int n) {
    uint64_t v = 0;
    for (int i = 0; i < n; i++) v |= (uint64_t)in[i] << (8 * i);
    return v;
}

static uint64_t can_raw(const can_signal *f, uint64_t bits) {
    uint64_t mask = f->length >= 64 ? ~0ull : ((1ull << f->length) - 1);
    return (bits >> f->start) & mask;
}

/* a signal's value as cantools decodes it: raw * scale + offset */
static double can_value(const can_signal *f, uint64_t bits) {
    uint64_t raw = can_raw(f, bits);
    int64_t v = (int64_t)raw;
    if (f->is_signed && f->length < 64 && (raw >> (f->length - 1)) & 1) v = (int64_t)(raw | ~((1ull << f->length) - 1));
    return (double)v * f->scale + f->offset;
}

/* a value's bits in place, held to the signal's range first (as cantools encodes with scaling); a NaN
   goes out as the signal's maximum, a value no receiver's plausibility gate takes */
static uint64_t can_encoded(const can_signal *f, double value) {
    if (!f->length) return 0;
    double held = value < f->minimum ? f->minimum : (value > f->maximum || value != value) ? f->maximum : value;
    int64_t raw = (int64_t)nearbyint((held - f->offset) / f->scale);
    uint64_t mask = f->length >= 64 ? ~0ull : ((1ull << f->length) - 1);
    return ((uint64_t)raw & mask) << f->start;
}

static uint8_t can_crc8_step(uint8_t crc, uint8_t byte) { /* SAE J1850: polynomial 0x1D */
    crc ^= byte;
    for (int bit = 0; bit < 8; bit++) crc = (uint8_t)(crc & 0x80 ? (crc << 1) ^ 0x1D : crc << 1);
    return crc;
}

/* the plain profile's CRC: over the identifier's low byte, then the bytes; initial value and final XOR 0xFF */
static uint8_t can_crc8_j1850(uint8_t first, const uint8_t *data, int n) {
    uint8_t crc = can_crc8_step(0xFF, first);
    for (int i = 0; i < n; i++) crc = can_crc8_step(crc, data[i]);
    return crc ^ 0xFF;
}

#endif
