/*
 * test_firmware.c - host test of hb_firmware.c: boot, CONFIG, commands, the
 * watchdog trip and its deliberate re-arm, heartbeats, corrupt input.
 *   make check
 */
#include "hb_firmware.h"

#include <stdio.h>
#include <string.h>

#define RING 64
static hb_message_t sent[RING]; /* the newest RING frames the firmware sent */
static int nsent, per_id[256];
static int failures;

static void tx(const uint8_t *frame, size_t len, void *ctx)
{
    hb_message_t m;
    (void)ctx;
    if (hb_decode_frame(frame, len, &m) != 0) { failures++; fprintf(stderr, "FAIL: undecodable frame\n"); return; }
    sent[nsent++ % RING] = m;
    per_id[m.id]++;
}

static void host_send(hb_fw_t *fw, const hb_message_t *m, uint32_t now)
{
    uint8_t frame[HB_MAX_FRAME];
    int n = hb_encode_frame(m, frame, sizeof frame), i;
    for (i = 0; i < n; i++) hb_fw_rx_byte(fw, frame[i], now);
}

static int count(uint8_t id) { return per_id[id]; }

static const hb_message_t *last(uint8_t id)
{
    int i;
    for (i = nsent - 1; i >= 0 && i >= nsent - RING; i--)
        if (sent[i % RING].id == id) return &sent[i % RING];
    return NULL;
}

#define CHECK(cond) do { if (!(cond)) { failures++; fprintf(stderr, "FAIL line %d: %s\n", __LINE__, #cond); } } while (0)

static void command(hb_fw_t *fw, int16_t m1, uint8_t enable, uint32_t now)
{
    hb_message_t m;
    memset(&m, 0, sizeof m);
    m.id = HB_MSG_COMMAND;
    m.u.command.motor[0] = m1;
    m.u.command.scale = 20;
    m.u.command.enable = enable;
    host_send(fw, &m, now);
}

int main(void)
{
    hb_fw_t fw;
    hb_hello_t id = {HB_PROTO_MAJOR, HB_PROTO_MINOR, 1, HB_CAP_GIMBAL | HB_CAP_BUTTONS, 15000, 0x1234};
    hb_message_t m;
    int32_t enc[3] = {10, -20, 30};
    uint16_t gim[3] = {2048, 2000, 2100};
    int16_t tq[3];
    uint32_t now = 5000, t;
    uint8_t junk[] = {0x11, 0x22, 0x00, 0x05, 0x01, 0x02, 0x03, 0x04, 0x00};
    size_t i;

    hb_fw_init(&fw, &id, tx, NULL, now);
    CHECK(count(HB_MSG_HELLO) == 1 && last(HB_MSG_HELLO)->u.hello.serial == 0x1234);
    hb_fw_tick(&fw, now += 1000, enc, gim, 1, tq);
    CHECK(last(HB_MSG_STATE)->u.state.status & HB_STATUS_BOOT);
    CHECK(last(HB_MSG_STATE)->u.state.enc[1] == -20 && last(HB_MSG_STATE)->u.state.t_us == 1000);

    memset(&m, 0, sizeof m);
    m.id = HB_MSG_CONFIG;
    m.u.config.rate_hz = 500;
    m.u.config.watchdog_us = 20000;
    m.u.config.flags = HB_CONFIG_CLEAR_FAULT;
    host_send(&fw, &m, now);
    CHECK(last(HB_MSG_CONFIG) && last(HB_MSG_CONFIG)->u.config.rate_hz == 500);
    CHECK(hb_fw_period_us(&fw) == 2000);

    /* not armed before the first command: no fault however long the silence */
    for (t = 0; t < 50; t++) hb_fw_tick(&fw, now += 2000, enc, gim, 0, tq);
    CHECK(count(HB_MSG_FAULT) == 0 && !(last(HB_MSG_STATE)->u.state.status & HB_STATUS_BOOT));

    command(&fw, 1500, 1, now);
    hb_fw_tick(&fw, now += 2000, enc, gim, 0, tq);
    CHECK(tq[0] == 1500 && (last(HB_MSG_STATE)->u.state.status & HB_STATUS_MOTORS_ON));

    for (i = 0; i < sizeof junk; i++) hb_fw_rx_byte(&fw, junk[i], now);   /* garbage: no command */
    CHECK(fw.rx_errors >= 1 && fw.commands == 1);

    for (t = 0; t < 15; t++) hb_fw_tick(&fw, now += 2000, enc, gim, 0, tq);  /* 30 ms silence */
    CHECK(count(HB_MSG_FAULT) == 1 && last(HB_MSG_FAULT)->u.fault.code == HB_FAULT_WATCHDOG);
    CHECK(tq[0] == 0 && (last(HB_MSG_STATE)->u.state.status & HB_STATUS_WATCHDOG));

    command(&fw, 1500, 1, now);                        /* enable alone does not re-arm */
    hb_fw_tick(&fw, now += 2000, enc, gim, 0, tq);
    CHECK(tq[0] == 0 && fw.tripped);
    command(&fw, 0, 0, now);                           /* enable = 0 re-arms */
    command(&fw, 700, 1, now);
    hb_fw_tick(&fw, now += 2000, enc, gim, 0, tq);
    CHECK(tq[0] == 700 && !fw.tripped && count(HB_MSG_FAULT) == 1);

    memset(&m, 0, sizeof m);
    m.id = HB_MSG_HEARTBEAT;
    m.u.heartbeat.counter = 77;
    host_send(&fw, &m, now);
    CHECK(last(HB_MSG_HEARTBEAT) && last(HB_MSG_HEARTBEAT)->u.heartbeat.counter == 77);

    printf("firmware: %d checks failed, %d frames sent\n", failures, nsent);
    return failures ? 1 : 0;
}
