/*
 * hb_protocol.h - portable C99 codec of the hapticbridge firmware protocol 1.0.
 *
 * Drop hb_protocol.c/.h into a firmware project: no malloc, no globals, no
 * libc beyond <stdint.h>/<stddef.h>/<string.h>. All multi-byte fields are
 * little-endian on the wire. The spec is ../PROTOCOL.md; ../vectors/ holds
 * the golden frames this code is tested against (make check).
 *
 * Serial frame: COBS(payload || crc16_le(payload)) || 0x00,
 *               payload = message id (1 byte) || body.
 * CAN: classic 8-byte frames, 11-bit id = base + node (0..15).
 */
#ifndef HB_PROTOCOL_H
#define HB_PROTOCOL_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define HB_PROTO_MAJOR 1
#define HB_PROTO_MINOR 0

/* message ids */
#define HB_MSG_HELLO     0x01u /* device -> host */
#define HB_MSG_STATE     0x02u /* device -> host */
#define HB_MSG_COMMAND   0x03u /* host -> device */
#define HB_MSG_HEARTBEAT 0x04u /* both ways */
#define HB_MSG_FAULT     0x05u /* device -> host */
#define HB_MSG_CONFIG    0x06u /* host -> device, echoed back as the ack */
#define HB_MSG_GET_INFO  0x07u /* host -> device, empty body */

/* body lengths (bytes, without the id) */
#define HB_LEN_HELLO     12u
#define HB_LEN_STATE     28u
#define HB_LEN_COMMAND   11u
#define HB_LEN_HEARTBEAT 5u
#define HB_LEN_FAULT     6u
#define HB_LEN_CONFIG    7u
#define HB_LEN_GET_INFO  0u

#define HB_MAX_PAYLOAD   (1u + HB_LEN_STATE)
/* COBS adds one byte per 254, plus the CRC and the delimiter */
#define HB_MAX_FRAME     (HB_MAX_PAYLOAD + 2u + 1u + 1u)

/* status flags (state.status, heartbeat.status) */
#define HB_STATUS_MOTORS_ON 0x01u
#define HB_STATUS_WATCHDOG  0x02u
#define HB_STATUS_FAULT     0x04u
#define HB_STATUS_BOOT      0x08u
#define HB_STATUS_OVERRUN   0x10u

/* capabilities (hello.capabilities) */
#define HB_CAP_GIMBAL          0x01u
#define HB_CAP_BUTTONS         0x02u
#define HB_CAP_INKWELL         0x04u
#define HB_CAP_FAULT_INJECTION 0x80u

/* fault codes */
#define HB_FAULT_WATCHDOG    1u
#define HB_FAULT_OVERCURRENT 2u
#define HB_FAULT_OVERTEMP    3u
#define HB_FAULT_ENCODER     4u
#define HB_FAULT_BAD_CONFIG  5u
#define HB_FAULT_BAD_COMMAND 6u
#define HB_FAULT_REBOOT      7u

#define HB_CONFIG_CLEAR_FAULT 0x01u

/* errors (negative return values) */
#define HB_ERR_COBS    (-1)
#define HB_ERR_CRC     (-2)
#define HB_ERR_LENGTH  (-3)
#define HB_ERR_UNKNOWN (-4)
#define HB_ERR_VALUE   (-5)
#define HB_ERR_SPACE   (-6)

typedef struct { uint8_t major, minor, model, capabilities; uint32_t counts_per_rev, serial; } hb_hello_t;
typedef struct {
    uint32_t seq, t_us;
    int32_t enc[3];
    uint16_t gimbal[3];
    uint8_t buttons, status;
} hb_state_t;
typedef struct { uint32_t seq; int16_t motor[3]; uint8_t scale; /* 1..127 uNm/count */ uint8_t enable; } hb_command_t;
typedef struct { uint32_t counter; uint8_t status; } hb_heartbeat_t;
typedef struct { uint16_t code; uint32_t detail; } hb_fault_t;
typedef struct { uint16_t rate_hz; uint32_t watchdog_us; uint8_t flags; } hb_config_t;

typedef struct {
    uint8_t id; /* HB_MSG_* */
    union {
        hb_hello_t hello;
        hb_state_t state;
        hb_command_t command;
        hb_heartbeat_t heartbeat;
        hb_fault_t fault;
        hb_config_t config;
    } u;
} hb_message_t;

/* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor */
uint16_t hb_crc16(const uint8_t *data, size_t len);

/* COBS. encode: the output length, or 0 if it does not fit. decode: the output
   length (0 is a valid, empty result), or HB_COBS_ERROR if malformed / too long */
#define HB_COBS_ERROR ((size_t)-1)
size_t hb_cobs_encode(const uint8_t *in, size_t len, uint8_t *out, size_t cap);
size_t hb_cobs_decode(const uint8_t *in, size_t len, uint8_t *out, size_t cap);

/* payload = id || body; return its length or HB_ERR_* */
int hb_pack(const hb_message_t *m, uint8_t *payload, size_t cap);
int hb_unpack(const uint8_t *payload, size_t len, hb_message_t *m);

/* whole serial frames, the trailing 0x00 included on encode and optional on decode */
int hb_encode_frame(const hb_message_t *m, uint8_t *out, size_t cap);
int hb_decode_frame(const uint8_t *frame, size_t len, hb_message_t *m);

/* streaming decoder, one byte at a time (UART ISR friendly) */
typedef struct {
    uint8_t buf[HB_MAX_FRAME];
    size_t len;
    uint8_t overflow;
    uint32_t frames, errors;
} hb_decoder_t;
void hb_decoder_init(hb_decoder_t *d);
/* 1: *out holds a message; 0: need more bytes; <0: a corrupt frame was dropped */
int hb_decoder_feed(hb_decoder_t *d, uint8_t byte, hb_message_t *out);

/* ---- CAN mapping ---- */
#define HB_CAN_FAULT          0x080u
#define HB_CAN_COMMAND        0x100u
#define HB_CAN_STATE_A        0x180u
#define HB_CAN_STATE_B        0x190u
#define HB_CAN_STATE_C        0x1A0u
#define HB_CAN_CONFIG         0x200u
#define HB_CAN_CONFIG_ACK     0x210u
#define HB_CAN_HELLO_A        0x580u
#define HB_CAN_HELLO_B        0x590u
#define HB_CAN_GET_INFO       0x600u
#define HB_CAN_HEARTBEAT      0x700u
#define HB_CAN_HEARTBEAT_HOST 0x710u
#define HB_CAN_NODE_MASK      0x00Fu

typedef struct { uint16_t id; uint8_t len; uint8_t data[8]; } hb_can_frame_t;

/* up to 3 frames; to_device selects CONFIG vs CONFIG_ACK and HEARTBEAT_HOST vs
   HEARTBEAT; returns the number of frames or HB_ERR_* */
int hb_can_pack(const hb_message_t *m, uint8_t node, int to_device, hb_can_frame_t out[3]);

typedef struct {
    uint8_t node;
    uint8_t have_a, have_b, have_hello;
    uint8_t a[8], b[8], hello[8];
    uint32_t frames, errors;
} hb_can_decoder_t;
void hb_can_decoder_init(hb_can_decoder_t *d, uint8_t node);
/* 1: *out holds a message; 0: none (other node, or a part of STATE/HELLO); <0: dropped.
   A reassembled STATE carries seq mod 256 and t_us mod 2^24. */
int hb_can_feed(hb_can_decoder_t *d, const hb_can_frame_t *f, hb_message_t *out);

#ifdef __cplusplus
}
#endif
#endif /* HB_PROTOCOL_H */
