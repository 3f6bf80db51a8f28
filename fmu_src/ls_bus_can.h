/* FMI-LS-BUS 1.0.0-beta.1, CAN network abstraction ("low cut"): the bus operations that a network FMU
 * writes into its Tx_Data and reads from its Rx_Data binary variables. Written from the standard's
 * byte layouts (its section 4.4.1): every operation is packed and little-endian, an OP code (4 bytes),
 * the operation's total length in bytes (4 bytes), then its arguments. */
#ifndef GRAPPLE_LS_BUS_CAN_H
#define GRAPPLE_LS_BUS_CAN_H

#include <stddef.h>
#include <stdint.h>

#ifndef GRAPPLE_INTERNAL
#define GRAPPLE_INTERNAL
#endif

#define LSB_MIME_TYPE "application/org.fmi-standard.fmi-ls-bus.can; version=\"1.0.0-beta.1\""

enum {
    LSB_FORMAT_ERROR = 0x01,
    LSB_CAN_TRANSMIT = 0x10,
    LSB_CANFD_TRANSMIT = 0x11,
    LSB_CANXL_TRANSMIT = 0x12,
    LSB_CONFIRM = 0x20,
    LSB_ARBITRATION_LOST = 0x30,
    LSB_BUS_ERROR = 0x31,
    LSB_CONFIGURATION = 0x40,
    LSB_STATUS = 0x41,
    LSB_WAKEUP = 0x42
};

/* Configuration's parameter kinds; the arbitration-lost behaviours; Status's node states */
enum { LSB_CAN_BAUDRATE = 1, LSB_CANFD_BAUDRATE = 2, LSB_CANXL_BAUDRATE = 3, LSB_ARBITRATION_LOST_BEHAVIOR = 4 };
enum { LSB_BUFFER_AND_RETRANSMIT = 1, LSB_DISCARD_AND_NOTIFY = 2 };
enum { LSB_ERROR_ACTIVE = 1, LSB_ERROR_PASSIVE = 2, LSB_BUS_OFF = 3 };

#define LSB_HEADER_BYTES 8
#define LSB_MAX_DATA 2048 /* CAN XL's longest data field */

/* One operation, whichever kind: `op` says which fields mean something. */
typedef struct {
    uint32_t op;
    uint32_t id;                /* the transmits, Confirm, Arbitration Lost, Bus Error */
    uint8_t ide, rtr;           /* CAN: extended identifier, remote request (0 or 1) */
    uint8_t brs, esi;           /* CAN FD: bit rate switch, error state indicator */
    uint8_t sec, sdt, vcid;     /* CAN XL: simple extended content, SDU type, virtual CAN network */
    uint32_t af;                /* CAN XL: acceptance field */
    uint8_t error_code;         /* Bus Error: 1 bit .. 6 broken error frame */
    uint8_t error_flag;         /* Bus Error: 1 primary, 2 secondary */
    uint8_t is_sender;          /* Bus Error: the error answers this FMU's transmission */
    uint8_t status;             /* Status: LSB_ERROR_ACTIVE .. LSB_BUS_OFF */
    uint8_t parameter;          /* Configuration: LSB_CAN_BAUDRATE .. LSB_ARBITRATION_LOST_BEHAVIOR */
    uint32_t value;             /* Configuration: the baud rate (bit/s) or the behaviour */
    uint16_t data_length;
    const uint8_t *data;        /* the transmits: the frame's data; Format Error: the refused bytes */
} lsb_operation;

typedef struct {
    uint8_t *bytes;
    size_t capacity, used;
} lsb_buffer;

/* Append `op` to the buffer. 0, or -1 with nothing written: no room, an unknown OP code, a flag that
 * is not 0 or 1, or a parameter kind or value the standard does not define. */
GRAPPLE_INTERNAL int lsb_write(lsb_buffer *buffer, const lsb_operation *op);

/* Read the operation at bytes[*pos]. 1: *op holds it and *pos is past it. 0: no more operations.
 * -1: the bytes there are no well-formed operation; *op is the Format Error that answers them (its data
 * the refused operation, or the rest of the buffer when even its length cannot be trusted) and *pos is
 * past them. An OP code this version does not define is read as it is, with its arguments as data. A
 * Configuration is also taken at the length of the standard header's C struct (13 bytes). */
GRAPPLE_INTERNAL int lsb_read(const uint8_t *bytes, size_t size, size_t *pos, lsb_operation *op);

#endif
