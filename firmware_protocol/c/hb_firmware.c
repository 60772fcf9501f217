/* hb_firmware.c - see hb_firmware.h. */
#include "hb_firmware.h"

#include <string.h>

static void send(hb_fw_t *fw, const hb_message_t *m)
{
    uint8_t frame[HB_MAX_FRAME];
    int n = hb_encode_frame(m, frame, sizeof frame);
    if (n > 0 && fw->tx) fw->tx(frame, (size_t)n, fw->tx_ctx);
}

static void motors_off(hb_fw_t *fw)
{
    fw->motors_on = 0;
    fw->motor[0] = fw->motor[1] = fw->motor[2] = 0;
}

void hb_fw_init(hb_fw_t *fw, const hb_hello_t *identity, hb_tx_fn tx, void *tx_ctx, uint32_t now_us)
{
    hb_message_t m;
    memset(fw, 0, sizeof *fw);
    fw->identity = *identity;
    fw->tx = tx;
    fw->tx_ctx = tx_ctx;
    fw->boot_us = now_us;
    fw->rate_hz = 1000;
    fw->watchdog_us = 10000;
    fw->booting = 1;
    fw->scale = 20;
    hb_decoder_init(&fw->rx);
    m.id = HB_MSG_HELLO;
    m.u.hello = fw->identity;
    send(fw, &m);
}

uint32_t hb_fw_period_us(const hb_fw_t *fw) { return 1000000u / fw->rate_hz; }

uint8_t hb_fw_status(const hb_fw_t *fw)
{
    uint8_t s = 0;
    if (fw->motors_on && !fw->tripped) s |= HB_STATUS_MOTORS_ON;
    if (fw->tripped) s |= HB_STATUS_WATCHDOG;
    if (fw->booting) s |= HB_STATUS_BOOT;
    if (fw->overrun) s |= HB_STATUS_OVERRUN;
    return s;
}

static void handle(hb_fw_t *fw, const hb_message_t *m, uint32_t now_us)
{
    hb_message_t r;
    switch (m->id) {
    case HB_MSG_COMMAND:
        fw->commands++;
        fw->last_cmd_us = now_us;
        fw->armed = 1;
        if (fw->tripped) {
            if (!m->u.command.enable) fw->tripped = 0; /* the host's deliberate re-arm */
            motors_off(fw);
            return;
        }
        if (m->u.command.enable) {
            fw->motors_on = 1;
            memcpy(fw->motor, m->u.command.motor, sizeof fw->motor);
            fw->scale = m->u.command.scale;
        } else {
            motors_off(fw);
        }
        break;
    case HB_MSG_CONFIG:
        if (m->u.config.rate_hz > 10000u) {
            r.id = HB_MSG_FAULT;
            r.u.fault.code = HB_FAULT_BAD_CONFIG;
            r.u.fault.detail = m->u.config.rate_hz;
            send(fw, &r);
        } else {
            fw->rate_hz = m->u.config.rate_hz;
            fw->watchdog_us = m->u.config.watchdog_us;
        }
        fw->booting = 0;
        if (m->u.config.flags & HB_CONFIG_CLEAR_FAULT) {
            fw->tripped = 0;
            fw->armed = 0;
        }
        r.id = HB_MSG_CONFIG;
        r.u.config.rate_hz = fw->rate_hz;
        r.u.config.watchdog_us = fw->watchdog_us;
        r.u.config.flags = 0;
        send(fw, &r);
        break;
    case HB_MSG_GET_INFO:
        r.id = HB_MSG_HELLO;
        r.u.hello = fw->identity;
        send(fw, &r);
        break;
    case HB_MSG_HEARTBEAT:
        r.id = HB_MSG_HEARTBEAT;
        r.u.heartbeat.counter = m->u.heartbeat.counter;
        r.u.heartbeat.status = hb_fw_status(fw);
        send(fw, &r);
        break;
    default: /* device-to-host messages from a host: ignored */
        break;
    }
}

void hb_fw_rx_byte(hb_fw_t *fw, uint8_t byte, uint32_t now_us)
{
    hb_message_t m;
    int r = hb_decoder_feed(&fw->rx, byte, &m);
    if (r == 1) handle(fw, &m, now_us);
    else if (r < 0) fw->rx_errors++;
}

void hb_fw_tick(hb_fw_t *fw, uint32_t now_us, const int32_t enc[3], const uint16_t gimbal[3],
                uint8_t buttons, int16_t torque_out[3])
{
    hb_message_t m;
    /* signed: a command that arrived after this sample's timestamp is not "late" */
    int32_t silent = (int32_t)(now_us - fw->last_cmd_us);
    if (fw->armed && fw->watchdog_us && !fw->tripped && silent > 0 &&
        (uint32_t)silent > fw->watchdog_us) {
        fw->tripped = 1;
        fw->watchdog_trips++;
        motors_off(fw);
        m.id = HB_MSG_FAULT;
        m.u.fault.code = HB_FAULT_WATCHDOG;
        m.u.fault.detail = (uint32_t)silent;
        send(fw, &m);
    }
    memset(&m, 0, sizeof m);
    m.id = HB_MSG_STATE;
    m.u.state.seq = fw->seq++;
    m.u.state.t_us = now_us - fw->boot_us;
    memcpy(m.u.state.enc, enc, sizeof m.u.state.enc);
    memcpy(m.u.state.gimbal, gimbal, sizeof m.u.state.gimbal);
    m.u.state.buttons = buttons;
    m.u.state.status = hb_fw_status(fw);
    fw->overrun = 0;
    send(fw, &m);
    if (fw->motors_on && !fw->tripped) memcpy(torque_out, fw->motor, 3 * sizeof *torque_out);
    else torque_out[0] = torque_out[1] = torque_out[2] = 0;
}
