/*
 * test_vectors.c - checks hb_protocol.c against ../vectors/{serial,can}.json.
 *
 *   make check               (or: ./test_vectors ../vectors)
 *
 * For every vector: pack the fields and compare with the golden bytes, then
 * decode the golden bytes and compare the fields; every "invalid" frame must
 * be refused with the expected error; the streaming decoder must recover
 * every frame from a stream with garbage between them. Host-only (uses stdio).
 */
#include "hb_protocol.h"

#include <ctype.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* ---- a minimal JSON reader, enough for the vector files ---- */
enum { J_OBJ, J_ARR, J_STR, J_PRIM };
typedef struct { int type, start, end, next; } jtok;
#define MAXT 20000
static jtok toks[MAXT];
static int ntok, jpos, jn;
static const char *js;

static void ws(void) { while (jpos < jn && isspace((unsigned char)js[jpos])) jpos++; }

static int pv(void)
{
    int i;
    char c;
    ws();
    if (jpos >= jn || ntok >= MAXT) return -1;
    i = ntok++;
    c = js[jpos];
    toks[i].start = jpos;
    if (c == '{' || c == '[') {
        char close = c == '{' ? '}' : ']';
        toks[i].type = c == '{' ? J_OBJ : J_ARR;
        jpos++;
        ws();
        if (jpos < jn && js[jpos] == close) {
            jpos++;
        } else {
            for (;;) {
                if (c == '{') {
                    if (pv() < 0) return -1;
                    ws();
                    if (jpos >= jn || js[jpos] != ':') return -1;
                    jpos++;
                }
                if (pv() < 0) return -1;
                ws();
                if (jpos < jn && js[jpos] == ',') { jpos++; continue; }
                if (jpos < jn && js[jpos] == close) { jpos++; break; }
                return -1;
            }
        }
    } else if (c == '"') {
        toks[i].type = J_STR;
        toks[i].start = ++jpos;
        while (jpos < jn && js[jpos] != '"') jpos += (js[jpos] == '\\') ? 2 : 1;
        if (jpos >= jn) return -1;
        toks[i].end = jpos++;
        toks[i].next = ntok;
        return i;
    } else {
        toks[i].type = J_PRIM;
        while (jpos < jn && !strchr(",}] \n\r\t", js[jpos])) jpos++;
    }
    toks[i].end = jpos;
    toks[i].next = ntok;
    return i;
}

static int jeq(int t, const char *s)
{
    int n = toks[t].end - toks[t].start;
    return toks[t].type == J_STR && (int)strlen(s) == n && strncmp(js + toks[t].start, s, (size_t)n) == 0;
}

/* value token of key in object obj, or -1 */
static int jget(int obj, const char *key)
{
    int k = obj + 1;
    if (obj < 0 || toks[obj].type != J_OBJ) return -1;
    while (k < toks[obj].next) {
        if (jeq(k, key)) return k + 1;
        k = toks[k + 1].next;
    }
    return -1;
}

static long long jint(int t)
{
    char buf[32];
    int n = toks[t].end - toks[t].start;
    if (t < 0 || n <= 0 || n > 30) return 0;
    memcpy(buf, js + toks[t].start, (size_t)n);
    buf[n] = 0;
    return strtoll(buf, NULL, 10);
}

static int jhex(int t, uint8_t *out, int cap)
{
    int n = (toks[t].end - toks[t].start) / 2, i;
    if (n > cap) return -1;
    for (i = 0; i < n; i++) {
        char b[3] = {js[toks[t].start + 2 * i], js[toks[t].start + 2 * i + 1], 0};
        out[i] = (uint8_t)strtol(b, NULL, 16);
    }
    return n;
}

static char *slurp(const char *path, int *len)
{
    FILE *f = fopen(path, "rb");
    char *buf;
    long n;
    if (!f) return NULL;
    fseek(f, 0, SEEK_END);
    n = ftell(f);
    fseek(f, 0, SEEK_SET);
    buf = (char *)malloc((size_t)n + 1);
    if (!buf || fread(buf, 1, (size_t)n, f) != (size_t)n) { fclose(f); free(buf); return NULL; }
    fclose(f);
    buf[n] = 0;
    *len = (int)n;
    return buf;
}

/* ---- message <-> named fields ---- */
static int msg_id(int t)
{
    if (jeq(t, "HELLO")) return HB_MSG_HELLO;
    if (jeq(t, "STATE")) return HB_MSG_STATE;
    if (jeq(t, "COMMAND")) return HB_MSG_COMMAND;
    if (jeq(t, "HEARTBEAT")) return HB_MSG_HEARTBEAT;
    if (jeq(t, "FAULT")) return HB_MSG_FAULT;
    if (jeq(t, "CONFIG")) return HB_MSG_CONFIG;
    if (jeq(t, "GET_INFO")) return HB_MSG_GET_INFO;
    return -1;
}

/* pointer-free field table: get or set field `name` of m as long long */
static int field(hb_message_t *m, const char *name, long long *v, int set)
{
#define F(str, lval, type) if (strcmp(name, str) == 0) { if (set) lval = (type)*v; else *v = (long long)(lval); return 0; }
    switch (m->id) {
    case HB_MSG_HELLO:
        F("major", m->u.hello.major, uint8_t) F("minor", m->u.hello.minor, uint8_t)
        F("model", m->u.hello.model, uint8_t) F("capabilities", m->u.hello.capabilities, uint8_t)
        F("counts_per_rev", m->u.hello.counts_per_rev, uint32_t) F("serial", m->u.hello.serial, uint32_t)
        break;
    case HB_MSG_STATE:
        F("seq", m->u.state.seq, uint32_t) F("t_us", m->u.state.t_us, uint32_t)
        F("enc1", m->u.state.enc[0], int32_t) F("enc2", m->u.state.enc[1], int32_t)
        F("enc3", m->u.state.enc[2], int32_t)
        F("gimbal1", m->u.state.gimbal[0], uint16_t) F("gimbal2", m->u.state.gimbal[1], uint16_t)
        F("gimbal3", m->u.state.gimbal[2], uint16_t)
        F("buttons", m->u.state.buttons, uint8_t) F("status", m->u.state.status, uint8_t)
        break;
    case HB_MSG_COMMAND:
        F("seq", m->u.command.seq, uint32_t)
        F("motor1", m->u.command.motor[0], int16_t) F("motor2", m->u.command.motor[1], int16_t)
        F("motor3", m->u.command.motor[2], int16_t)
        F("scale", m->u.command.scale, uint8_t) F("enable", m->u.command.enable, uint8_t)
        break;
    case HB_MSG_HEARTBEAT:
        F("counter", m->u.heartbeat.counter, uint32_t) F("status", m->u.heartbeat.status, uint8_t)
        break;
    case HB_MSG_FAULT:
        F("code", m->u.fault.code, uint16_t) F("detail", m->u.fault.detail, uint32_t)
        break;
    case HB_MSG_CONFIG:
        F("rate_hz", m->u.config.rate_hz, uint16_t) F("watchdog_us", m->u.config.watchdog_us, uint32_t)
        F("flags", m->u.config.flags, uint8_t)
        break;
    default:
        break;
    }
#undef F
    return -1;
}

static int failures, checks;

static void fail(const char *name, const char *what)
{
    failures++;
    fprintf(stderr, "FAIL %s: %s\n", name, what);
}

static void tok_str(int t, char *out, size_t cap)
{
    size_t n = (size_t)(toks[t].end - toks[t].start);
    if (n >= cap) n = cap - 1;
    memcpy(out, js + toks[t].start, n);
    out[n] = 0;
}

/* fill m from the "fields" object; returns 0 or -1 on an unknown field */
static int build(int vec, hb_message_t *m)
{
    int fields = jget(vec, "fields"), k;
    memset(m, 0, sizeof *m);
    m->id = (uint8_t)msg_id(jget(vec, "message"));
    for (k = fields + 1; k < toks[fields].next; k = toks[k + 1].next) {
        char key[40];
        long long v = jint(k + 1);
        tok_str(k, key, sizeof key);
        if (field(m, key, &v, 1) != 0) return -1;
    }
    return 0;
}

/* compare decoded m with the "fields" object, masking wrapping CAN fields */
static void compare(int vec, hb_message_t *m, const char *name, int can)
{
    int fields = jget(vec, "fields"), k;
    for (k = fields + 1; k < toks[fields].next; k = toks[k + 1].next) {
        char key[40], msg[120];
        long long want = jint(k + 1), got = 0;
        tok_str(k, key, sizeof key);
        if (can && m->id == HB_MSG_STATE && strcmp(key, "seq") == 0) want &= 0xFF;
        if (can && m->id == HB_MSG_STATE && strcmp(key, "t_us") == 0) want &= 0xFFFFFF;
        if (can && m->id == HB_MSG_COMMAND && strcmp(key, "seq") == 0) want &= 0xFF;
        checks++;
        if (field(m, key, &got, 0) != 0 || got != want) {
            snprintf(msg, sizeof msg, "field %s decoded %lld, expected %lld", key, got, want);
            fail(name, msg);
        }
    }
}

static int error_code(int t)
{
    if (jeq(t, "cobs")) return HB_ERR_COBS;
    if (jeq(t, "crc")) return HB_ERR_CRC;
    if (jeq(t, "length")) return HB_ERR_LENGTH;
    if (jeq(t, "unknown")) return HB_ERR_UNKNOWN;
    if (jeq(t, "value")) return HB_ERR_VALUE;
    return 0;
}

static void serial_tests(const char *dir)
{
    char path[512], name[80];
    int len, root, arr, v, nvec = 0;
    char *text;
    static uint8_t stream[65536];
    size_t slen = 0, i;
    hb_decoder_t dec;
    int decoded = 0;
    snprintf(path, sizeof path, "%s/serial.json", dir);
    text = slurp(path, &len);
    if (!text) { fail(path, "cannot read"); return; }
    js = text; jn = len; jpos = 0; ntok = 0;
    root = pv();
    if (root < 0) { fail(path, "JSON parse error"); free(text); return; }
    arr = jget(root, "vectors");
    for (v = arr + 1; v < toks[arr].next; v = toks[v].next) {
        hb_message_t m, d;
        uint8_t want[128], got[128];
        int nw, ng, r;
        tok_str(jget(v, "name"), name, sizeof name);
        if (build(v, &m) != 0) { fail(name, "unknown field"); continue; }
        nw = jhex(jget(v, "frame"), want, (int)sizeof want);
        ng = hb_encode_frame(&m, got, sizeof got);
        checks++;
        if (ng != nw || memcmp(want, got, (size_t)nw) != 0) fail(name, "encoded frame differs from the vector");
        r = hb_decode_frame(want, (size_t)nw, &d);
        checks++;
        if (r != 0) fail(name, "golden frame did not decode");
        else compare(v, &d, name, 0);
        /* stream: garbage, a delimiter, then the frame */
        stream[slen++] = 0x55; stream[slen++] = 0x13; stream[slen++] = 0x00;
        memcpy(stream + slen, want, (size_t)nw);
        slen += (size_t)nw;
        nvec++;
    }
    arr = jget(root, "invalid");
    for (v = arr + 1; v < toks[arr].next; v = toks[v].next) {
        hb_message_t d;
        uint8_t frame[128];
        int n, r, want;
        tok_str(jget(v, "name"), name, sizeof name);
        n = jhex(jget(v, "frame"), frame, (int)sizeof frame);
        want = error_code(jget(v, "error"));
        r = hb_decode_frame(frame, (size_t)n, &d);
        checks++;
        if (r != want) {
            char msg[80];
            snprintf(msg, sizeof msg, "invalid frame returned %d, expected %d", r, want);
            fail(name, msg);
        }
    }
    hb_decoder_init(&dec);
    for (i = 0; i < slen; i++) {
        hb_message_t d;
        if (hb_decoder_feed(&dec, stream[i], &d) == 1) decoded++;
    }
    checks++;
    if (decoded != nvec) fail("stream", "the streaming decoder did not recover every frame");
    printf("serial: %d vectors, stream recovered %d/%d, %u dropped\n", nvec, decoded, nvec, dec.errors);
    free(text);
}

static void can_tests(const char *dir)
{
    char path[512], name[80];
    int len, root, arr, v, nvec = 0;
    char *text;
    snprintf(path, sizeof path, "%s/can.json", dir);
    text = slurp(path, &len);
    if (!text) { fail(path, "cannot read"); return; }
    js = text; jn = len; jpos = 0; ntok = 0;
    root = pv();
    if (root < 0) { fail(path, "JSON parse error"); free(text); return; }
    arr = jget(root, "vectors");
    for (v = arr + 1; v < toks[arr].next; v = toks[v].next) {
        hb_message_t m, d;
        hb_can_frame_t out[3];
        hb_can_decoder_t dec;
        int node = (int)jint(jget(v, "node"));
        int to_dev = jeq(jget(v, "to_device"), "true") || js[toks[jget(v, "to_device")].start] == 't';
        int frames = jget(v, "frames"), f, n, k = 0, got = 0;
        tok_str(jget(v, "name"), name, sizeof name);
        if (build(v, &m) != 0) { fail(name, "unknown field"); continue; }
        n = hb_can_pack(&m, (uint8_t)node, to_dev, out);
        hb_can_decoder_init(&dec, (uint8_t)node);
        for (f = frames + 1; f < toks[frames].next; f = toks[f].next, k++) {
            uint8_t data[8];
            int dl = jhex(jget(f, "data"), data, 8);
            long long id = jint(jget(f, "id"));
            hb_can_frame_t in;
            checks++;
            if (k >= n || out[k].id != id || out[k].len != dl || memcmp(out[k].data, data, (size_t)dl) != 0)
                fail(name, "CAN frame differs from the vector");
            memset(&in, 0, sizeof in);
            in.id = (uint16_t)id; in.len = (uint8_t)dl; memcpy(in.data, data, (size_t)dl);
            if (hb_can_feed(&dec, &in, &d) == 1) got++;
        }
        checks++;
        if (k != n) fail(name, "wrong number of CAN frames");
        if (got != 1) fail(name, "CAN frames did not reassemble into one message");
        else compare(v, &d, name, 1);
        nvec++;
    }
    printf("can: %d vectors\n", nvec);
    free(text);
}

int main(int argc, char **argv)
{
    const char *dir = argc > 1 ? argv[1] : "../vectors";
    serial_tests(dir);
    can_tests(dir);
    printf("%d checks, %d failures\n", checks, failures);
    return failures ? 1 : 0;
}
