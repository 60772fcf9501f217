/*
 * hb_firmware.h - the device side of protocol 1.0 (PROTOCOL.md section 4),
 * ready to wire into a board: stream timing, CONFIG/GET_INFO/HEARTBEAT
 * answers, the command watchdog and its deliberate re-arm. C99, no malloc.
 *
 *   UART RX ISR:       hb_fw_rx_byte(&fw, byte, micros());
 *   timer at rate_hz:  hb_fw_tick(&fw, micros(), enc, gimbal, buttons, torque);
 *                      drive the motors with torque[i] * fw.scale uN.m (0 when off)
 *   every tx callback: send the bytes on the UART (one call per frame)
 *
 * hb_fw_period_us(&fw) is the timer period the host asked for.
 * Use hb_fw_tick from one context only (or guard it against the RX ISR).
 */
#ifndef HB_FIRMWARE_H
#define HB_FIRMWARE_H

#include "hb_protocol.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef void (*hb_tx_fn)(const uint8_t *frame, size_t len, void *ctx);

typedef struct {
    hb_hello_t identity;
    hb_decoder_t rx;
    hb_tx_fn tx;
    void *tx_ctx;
    uint32_t seq;
    uint32_t boot_us;
    uint16_t rate_hz;
    uint32_t watchdog_us;
    uint32_t last_cmd_us;
    uint8_t armed, tripped, motors_on, booting;
    int16_t motor[3];
    uint8_t scale;
    uint32_t rx_errors, commands, watchdog_trips;
    /* set by the caller when it skipped stream deadlines (sampled late): the next STATE
       carries STATUS_OVERRUN, and its t_us may advance more than its seq (PROTOCOL.md 4) */
    uint8_t overrun;
} hb_fw_t;

void hb_fw_init(hb_fw_t *fw, const hb_hello_t *identity, hb_tx_fn tx, void *tx_ctx, uint32_t now_us);
void hb_fw_rx_byte(hb_fw_t *fw, uint8_t byte, uint32_t now_us);
/* one sample: runs the watchdog, sends STATE, fills torque_out (counts; zeros when off) */
void hb_fw_tick(hb_fw_t *fw, uint32_t now_us, const int32_t enc[3], const uint16_t gimbal[3],
                uint8_t buttons, int16_t torque_out[3]);
uint32_t hb_fw_period_us(const hb_fw_t *fw);
uint8_t hb_fw_status(const hb_fw_t *fw);

#ifdef __cplusplus
}
#endif
#endif /* HB_FIRMWARE_H */
