/* hb_protocol.c - see hb_protocol.h. C99, no malloc. */
#include "hb_protocol.h"

#include <string.h>

uint16_t hb_crc16(const uint8_t *data, size_t len)
{
    uint16_t crc = 0xFFFFu;
    size_t i;
    int b;
    for (i = 0; i < len; i++) {
        crc ^= (uint16_t)((uint16_t)data[i] << 8);
        for (b = 0; b < 8; b++)
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
    }
    return crc;
}

size_t hb_cobs_encode(const uint8_t *in, size_t len, uint8_t *out, size_t cap)
{
    size_t code_at = 0, o = 1, i;
    uint8_t code = 1;
    if (cap < 1) return 0;
    for (i = 0; i < len; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
            if (o > cap) return 0;
        } else {
            if (o >= cap) return 0;
            out[o++] = in[i];
            if (++code == 0xFF) {
                out[code_at] = code;
                if (i + 1 == len) return o; /* a full block at the end: no trailing code */
                code_at = o++;
                code = 1;
                if (o > cap) return 0;
            }
        }
    }
    out[code_at] = code;
    return o;
}

size_t hb_cobs_decode(const uint8_t *in, size_t len, uint8_t *out, size_t cap)
{
    size_t i = 0, o = 0;
    while (i < len) {
        uint8_t code = in[i++];
        uint8_t k;
        if (code == 0) return HB_COBS_ERROR;
        for (k = 1; k < code; k++) {
            if (i >= len || in[i] == 0 || o >= cap) return HB_COBS_ERROR;
            out[o++] = in[i++];
        }
        if (code != 0xFF && i < len) {
            if (o >= cap) return HB_COBS_ERROR;
            out[o++] = 0;
        }
    }
    return o;
}

/* little-endian helpers */
static void w16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static void w24(uint8_t *p, uint32_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); p[2] = (uint8_t)(v >> 16); }
static void w32(uint8_t *p, uint32_t v) { w16(p, (uint16_t)v); w16(p + 2, (uint16_t)(v >> 16)); }
static uint16_t r16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static uint32_t r24(const uint8_t *p) { return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16); }
static uint32_t r32(const uint8_t *p) { return (uint32_t)r16(p) | ((uint32_t)r16(p + 2) << 16); }
static int32_t s24(const uint8_t *p)
{
    uint32_t v = r24(p);
    return (v & 0x800000u) ? (int32_t)(v | 0xFF000000u) : (int32_t)v;
}

static int body_len(uint8_t id)
{
    switch (id) {
    case HB_MSG_HELLO: return HB_LEN_HELLO;
    case HB_MSG_STATE: return HB_LEN_STATE;
    case HB_MSG_COMMAND: return HB_LEN_COMMAND;
    case HB_MSG_HEARTBEAT: return HB_LEN_HEARTBEAT;
    case HB_MSG_FAULT: return HB_LEN_FAULT;
    case HB_MSG_CONFIG: return HB_LEN_CONFIG;
    case HB_MSG_GET_INFO: return HB_LEN_GET_INFO;
    default: return HB_ERR_UNKNOWN;
    }
}

int hb_pack(const hb_message_t *m, uint8_t *p, size_t cap)
{
    int n = body_len(m->id);
    uint8_t *b = p + 1;
    int j;
    if (n < 0) return n;
    if (cap < (size_t)n + 1u) return HB_ERR_SPACE;
    p[0] = m->id;
    switch (m->id) {
    case HB_MSG_HELLO:
        b[0] = m->u.hello.major; b[1] = m->u.hello.minor; b[2] = m->u.hello.model;
        b[3] = m->u.hello.capabilities;
        w32(b + 4, m->u.hello.counts_per_rev); w32(b + 8, m->u.hello.serial);
        break;
    case HB_MSG_STATE:
        w32(b, m->u.state.seq); w32(b + 4, m->u.state.t_us);
        for (j = 0; j < 3; j++) w32(b + 8 + 4 * j, (uint32_t)m->u.state.enc[j]);
        for (j = 0; j < 3; j++) w16(b + 20 + 2 * j, m->u.state.gimbal[j]);
        b[26] = m->u.state.buttons; b[27] = m->u.state.status;
        break;
    case HB_MSG_COMMAND:
        if (m->u.command.scale < 1u || m->u.command.scale > 127u) return HB_ERR_VALUE;
        w32(b, m->u.command.seq);
        for (j = 0; j < 3; j++) w16(b + 4 + 2 * j, (uint16_t)m->u.command.motor[j]);
        b[10] = (uint8_t)(m->u.command.scale | (m->u.command.enable ? 0x80u : 0u));
        break;
    case HB_MSG_HEARTBEAT:
        w32(b, m->u.heartbeat.counter); b[4] = m->u.heartbeat.status;
        break;
    case HB_MSG_FAULT:
        w16(b, m->u.fault.code); w32(b + 2, m->u.fault.detail);
        break;
    case HB_MSG_CONFIG:
        if (m->u.config.rate_hz == 0) return HB_ERR_VALUE;
        w16(b, m->u.config.rate_hz); w32(b + 2, m->u.config.watchdog_us); b[6] = m->u.config.flags;
        break;
    default: /* GET_INFO: empty */
        break;
    }
    return n + 1;
}

int hb_unpack(const uint8_t *p, size_t len, hb_message_t *m)
{
    int n, j;
    const uint8_t *b = p + 1;
    if (len < 1) return HB_ERR_LENGTH;
    n = body_len(p[0]);
    if (n < 0) return n;
    if (len != (size_t)n + 1u) return HB_ERR_LENGTH;
    memset(m, 0, sizeof *m);
    m->id = p[0];
    switch (m->id) {
    case HB_MSG_HELLO:
        m->u.hello.major = b[0]; m->u.hello.minor = b[1]; m->u.hello.model = b[2];
        m->u.hello.capabilities = b[3];
        m->u.hello.counts_per_rev = r32(b + 4); m->u.hello.serial = r32(b + 8);
        break;
    case HB_MSG_STATE:
        m->u.state.seq = r32(b); m->u.state.t_us = r32(b + 4);
        for (j = 0; j < 3; j++) m->u.state.enc[j] = (int32_t)r32(b + 8 + 4 * j);
        for (j = 0; j < 3; j++) m->u.state.gimbal[j] = r16(b + 20 + 2 * j);
        m->u.state.buttons = b[26]; m->u.state.status = b[27];
        break;
    case HB_MSG_COMMAND:
        m->u.command.seq = r32(b);
        for (j = 0; j < 3; j++) m->u.command.motor[j] = (int16_t)r16(b + 4 + 2 * j);
        m->u.command.scale = (uint8_t)(b[10] & 0x7Fu);
        m->u.command.enable = (uint8_t)(b[10] >> 7);
        if (m->u.command.scale == 0) return HB_ERR_VALUE;
        break;
    case HB_MSG_HEARTBEAT:
        m->u.heartbeat.counter = r32(b); m->u.heartbeat.status = b[4];
        break;
    case HB_MSG_FAULT:
        m->u.fault.code = r16(b); m->u.fault.detail = r32(b + 2);
        break;
    case HB_MSG_CONFIG:
        m->u.config.rate_hz = r16(b); m->u.config.watchdog_us = r32(b + 2); m->u.config.flags = b[6];
        if (m->u.config.rate_hz == 0) return HB_ERR_VALUE;
        break;
    default:
        break;
    }
    return 0;
}

int hb_encode_frame(const hb_message_t *m, uint8_t *out, size_t cap)
{
    uint8_t raw[HB_MAX_PAYLOAD + 2u];
    int n = hb_pack(m, raw, HB_MAX_PAYLOAD);
    size_t k;
    uint16_t crc;
    if (n < 0) return n;
    crc = hb_crc16(raw, (size_t)n);
    w16(raw + n, crc);
    if (cap < 2) return HB_ERR_SPACE;
    k = hb_cobs_encode(raw, (size_t)n + 2u, out, cap - 1u);
    if (k == 0) return HB_ERR_SPACE;
    out[k] = 0;
    return (int)k + 1;
}

int hb_decode_frame(const uint8_t *frame, size_t len, hb_message_t *m)
{
    uint8_t raw[HB_MAX_FRAME];
    size_t n;
    if (len > 0 && frame[len - 1] == 0) len--;
    if (len == 0 || len > HB_MAX_FRAME) return HB_ERR_LENGTH;
    n = hb_cobs_decode(frame, len, raw, sizeof raw);
    if (n == HB_COBS_ERROR) return HB_ERR_COBS;
    if (n < 3) return HB_ERR_LENGTH;
    if (hb_crc16(raw, n - 2u) != r16(raw + n - 2u)) return HB_ERR_CRC;
    return hb_unpack(raw, n - 2u, m);
}

void hb_decoder_init(hb_decoder_t *d) { memset(d, 0, sizeof *d); }

int hb_decoder_feed(hb_decoder_t *d, uint8_t byte, hb_message_t *out)
{
    int r;
    if (byte != 0) {
        if (d->len < sizeof d->buf) d->buf[d->len++] = byte;
        else d->overflow = 1;
        return 0;
    }
    if (d->len == 0 && !d->overflow) return 0; /* idle delimiters */
    r = d->overflow ? HB_ERR_LENGTH : hb_decode_frame(d->buf, d->len, out);
    d->len = 0;
    d->overflow = 0;
    if (r < 0) { d->errors++; return r; }
    d->frames++;
    return 1;
}

/* ---- CAN ---- */
static void frame_at(hb_can_frame_t *f, uint16_t id, uint8_t len)
{
    memset(f, 0, sizeof *f);
    f->id = id;
    f->len = len;
}

int hb_can_pack(const hb_message_t *m, uint8_t node, int to_device, hb_can_frame_t out[3])
{
    uint8_t s;
    int j;
    if (node > HB_CAN_NODE_MASK) return HB_ERR_VALUE;
    switch (m->id) {
    case HB_MSG_STATE:
        for (j = 0; j < 3; j++)
            if (m->u.state.enc[j] < -0x800000L || m->u.state.enc[j] > 0x7FFFFFL) return HB_ERR_VALUE;
        s = (uint8_t)m->u.state.seq;
        frame_at(&out[0], (uint16_t)(HB_CAN_STATE_A + node), 8);
        out[0].data[0] = s; w24(out[0].data + 1, (uint32_t)m->u.state.enc[0]);
        w24(out[0].data + 4, (uint32_t)m->u.state.enc[1]); out[0].data[7] = m->u.state.buttons;
        frame_at(&out[1], (uint16_t)(HB_CAN_STATE_B + node), 8);
        out[1].data[0] = s; w24(out[1].data + 1, (uint32_t)m->u.state.enc[2]);
        w16(out[1].data + 4, m->u.state.gimbal[0]); w16(out[1].data + 6, m->u.state.gimbal[1]);
        frame_at(&out[2], (uint16_t)(HB_CAN_STATE_C + node), 7);
        out[2].data[0] = s; w16(out[2].data + 1, m->u.state.gimbal[2]);
        w24(out[2].data + 3, m->u.state.t_us & 0xFFFFFFu); out[2].data[6] = m->u.state.status;
        return 3;
    case HB_MSG_COMMAND:
        if (m->u.command.scale < 1u || m->u.command.scale > 127u) return HB_ERR_VALUE;
        frame_at(&out[0], (uint16_t)(HB_CAN_COMMAND + node), 8);
        out[0].data[0] = (uint8_t)m->u.command.seq;
        out[0].data[1] = (uint8_t)(m->u.command.scale | (m->u.command.enable ? 0x80u : 0u));
        for (j = 0; j < 3; j++) w16(out[0].data + 2 + 2 * j, (uint16_t)m->u.command.motor[j]);
        return 1;
    case HB_MSG_HELLO:
        frame_at(&out[0], (uint16_t)(HB_CAN_HELLO_A + node), 8);
        out[0].data[0] = m->u.hello.major; out[0].data[1] = m->u.hello.minor;
        out[0].data[2] = m->u.hello.model; out[0].data[3] = m->u.hello.capabilities;
        w32(out[0].data + 4, m->u.hello.counts_per_rev);
        frame_at(&out[1], (uint16_t)(HB_CAN_HELLO_B + node), 4);
        w32(out[1].data, m->u.hello.serial);
        return 2;
    case HB_MSG_FAULT:
        frame_at(&out[0], (uint16_t)(HB_CAN_FAULT + node), 6);
        w16(out[0].data, m->u.fault.code); w32(out[0].data + 2, m->u.fault.detail);
        return 1;
    case HB_MSG_CONFIG:
        if (m->u.config.rate_hz == 0) return HB_ERR_VALUE;
        frame_at(&out[0], (uint16_t)((to_device ? HB_CAN_CONFIG : HB_CAN_CONFIG_ACK) + node), 7);
        w16(out[0].data, m->u.config.rate_hz); w32(out[0].data + 2, m->u.config.watchdog_us);
        out[0].data[6] = m->u.config.flags;
        return 1;
    case HB_MSG_HEARTBEAT:
        frame_at(&out[0], (uint16_t)((to_device ? HB_CAN_HEARTBEAT_HOST : HB_CAN_HEARTBEAT) + node), 5);
        w32(out[0].data, m->u.heartbeat.counter); out[0].data[4] = m->u.heartbeat.status;
        return 1;
    case HB_MSG_GET_INFO:
        frame_at(&out[0], (uint16_t)(HB_CAN_GET_INFO + node), 0);
        return 1;
    default:
        return HB_ERR_UNKNOWN;
    }
}

void hb_can_decoder_init(hb_can_decoder_t *d, uint8_t node)
{
    memset(d, 0, sizeof *d);
    d->node = node;
}

static int can_len(uint16_t base)
{
    switch (base) {
    case HB_CAN_FAULT: return 6;
    case HB_CAN_COMMAND: case HB_CAN_STATE_A: case HB_CAN_STATE_B: case HB_CAN_HELLO_A: return 8;
    case HB_CAN_STATE_C: case HB_CAN_CONFIG: case HB_CAN_CONFIG_ACK: return 7;
    case HB_CAN_HELLO_B: return 4;
    case HB_CAN_GET_INFO: return 0;
    case HB_CAN_HEARTBEAT: case HB_CAN_HEARTBEAT_HOST: return 5;
    default: return HB_ERR_UNKNOWN;
    }
}

static int can_bad(hb_can_decoder_t *d, int err) { d->errors++; return err; }

int hb_can_feed(hb_can_decoder_t *d, const hb_can_frame_t *f, hb_message_t *out)
{
    uint16_t base = (uint16_t)(f->id & ~HB_CAN_NODE_MASK);
    const uint8_t *x = f->data;
    int n;
    if ((f->id & HB_CAN_NODE_MASK) != d->node) return 0;
    n = can_len(base);
    if (n < 0) return can_bad(d, n);
    if (f->len != n) return can_bad(d, HB_ERR_LENGTH);
    memset(out, 0, sizeof *out);
    switch (base) {
    case HB_CAN_STATE_A:
        memcpy(d->a, x, 8); d->have_a = 1; d->have_b = 0;
        return 0;
    case HB_CAN_STATE_B:
        if (!d->have_a || d->a[0] != x[0]) { d->have_a = 0; return can_bad(d, HB_ERR_LENGTH); }
        memcpy(d->b, x, 8); d->have_b = 1;
        return 0;
    case HB_CAN_STATE_C:
        if (!d->have_a || !d->have_b || d->b[0] != x[0]) { d->have_a = d->have_b = 0; return can_bad(d, HB_ERR_LENGTH); }
        d->have_a = d->have_b = 0;
        out->id = HB_MSG_STATE;
        out->u.state.seq = x[0];
        out->u.state.enc[0] = s24(d->a + 1); out->u.state.enc[1] = s24(d->a + 4);
        out->u.state.buttons = d->a[7];
        out->u.state.enc[2] = s24(d->b + 1);
        out->u.state.gimbal[0] = r16(d->b + 4); out->u.state.gimbal[1] = r16(d->b + 6);
        out->u.state.gimbal[2] = r16(x + 1); out->u.state.t_us = r24(x + 3); out->u.state.status = x[6];
        break;
    case HB_CAN_COMMAND:
        out->id = HB_MSG_COMMAND;
        out->u.command.seq = x[0];
        out->u.command.scale = (uint8_t)(x[1] & 0x7Fu); out->u.command.enable = (uint8_t)(x[1] >> 7);
        for (n = 0; n < 3; n++) out->u.command.motor[n] = (int16_t)r16(x + 2 + 2 * n);
        if (out->u.command.scale == 0) return can_bad(d, HB_ERR_VALUE);
        break;
    case HB_CAN_HELLO_A:
        memcpy(d->hello, x, 8); d->have_hello = 1;
        return 0;
    case HB_CAN_HELLO_B:
        if (!d->have_hello) return can_bad(d, HB_ERR_LENGTH);
        d->have_hello = 0;
        out->id = HB_MSG_HELLO;
        out->u.hello.major = d->hello[0]; out->u.hello.minor = d->hello[1];
        out->u.hello.model = d->hello[2]; out->u.hello.capabilities = d->hello[3];
        out->u.hello.counts_per_rev = r32(d->hello + 4); out->u.hello.serial = r32(x);
        break;
    case HB_CAN_FAULT:
        out->id = HB_MSG_FAULT; out->u.fault.code = r16(x); out->u.fault.detail = r32(x + 2);
        break;
    case HB_CAN_CONFIG: case HB_CAN_CONFIG_ACK:
        out->id = HB_MSG_CONFIG;
        out->u.config.rate_hz = r16(x); out->u.config.watchdog_us = r32(x + 2); out->u.config.flags = x[6];
        if (out->u.config.rate_hz == 0) return can_bad(d, HB_ERR_VALUE);
        break;
    case HB_CAN_HEARTBEAT: case HB_CAN_HEARTBEAT_HOST:
        out->id = HB_MSG_HEARTBEAT; out->u.heartbeat.counter = r32(x); out->u.heartbeat.status = x[4];
        break;
    default: /* GET_INFO */
        out->id = HB_MSG_GET_INFO;
        break;
    }
    d->frames++;
    return 1;
}
