/*
 * pty_firmware.c - hb_firmware.c on a POSIX pseudo-terminal: the C reference
 * firmware as a process a host can connect to (serial:/dev/pts/N, printed as
 * the first line). The "arm" is a toy: each joint's encoder moves by
 * motor/256 counts per tick, so commanded torques are visible in the state.
 *
 *   ./pty_firmware [seconds]          (default 10; host-only, needs POSIX)
 */
#define _XOPEN_SOURCE 600
#include "hb_firmware.h"

#include <fcntl.h>
#include <stdio.h>
#include <stdlib.h>
#include <sys/select.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

static int master = -1;

static uint32_t micros(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint32_t)((uint64_t)ts.tv_sec * 1000000u + (uint64_t)ts.tv_nsec / 1000u);
}

static void tx(const uint8_t *frame, size_t len, void *ctx)
{
    (void)ctx;
    if (write(master, frame, len) < 0) { /* nobody reading: drop, like a UART */ }
}

int main(int argc, char **argv)
{
    double seconds = argc > 1 ? atof(argv[1]) : 10.0;
    hb_hello_t id = {HB_PROTO_MAJOR, HB_PROTO_MINOR, 1, HB_CAP_GIMBAL | HB_CAP_BUTTONS, 15000, 0xC0DE};
    hb_fw_t fw;
    int32_t enc[3] = {0, 0, 731};
    uint16_t gim[3] = {2048, 2048, 2048};
    int16_t tq[3];
    struct termios tio;
    int slave;
    uint32_t start, next;

    master = posix_openpt(O_RDWR | O_NOCTTY);
    if (master < 0 || grantpt(master) != 0 || unlockpt(master) != 0) { perror("pty"); return 1; }
    slave = open(ptsname(master), O_RDWR | O_NOCTTY);     /* held open: the pty outlives hosts */
    if (slave < 0 || tcgetattr(slave, &tio) != 0) { perror("pty slave"); return 1; }
    tio.c_iflag &= ~(tcflag_t)(IGNBRK | BRKINT | PARMRK | ISTRIP | INLCR | IGNCR | ICRNL | IXON);
    tio.c_oflag &= ~(tcflag_t)OPOST;                     /* raw: no echo, no line discipline */
    tio.c_lflag &= ~(tcflag_t)(ECHO | ECHONL | ICANON | ISIG | IEXTEN);
    tio.c_cflag &= ~(tcflag_t)(CSIZE | PARENB);
    tio.c_cflag |= CS8;
    tcsetattr(slave, TCSANOW, &tio);
    fcntl(master, F_SETFL, fcntl(master, F_GETFL) | O_NONBLOCK);
    printf("serial:%s\n", ptsname(master));
    fflush(stdout);

    start = micros();
    hb_fw_init(&fw, &id, tx, NULL, start);
    next = start + hb_fw_period_us(&fw);
    while ((double)(uint32_t)(micros() - start) < seconds * 1e6) {
        uint32_t now = micros();
        int32_t wait = (int32_t)(next - now);
        if (wait > 0) {
            fd_set rd;
            struct timeval tv = {0, wait};
            FD_ZERO(&rd);
            FD_SET(master, &rd);
            select(master + 1, &rd, NULL, NULL, &tv);
        }
        for (;;) {
            uint8_t buf[512];
            ssize_t n = read(master, buf, sizeof buf), i;
            if (n <= 0) break;
            for (i = 0; i < n; i++) hb_fw_rx_byte(&fw, buf[i], micros());
        }
        now = micros();
        if ((int32_t)(now - next) >= 0) {
            int j;
            hb_fw_tick(&fw, next, enc, gim, 0, tq);
            for (j = 0; j < 3; j++) enc[j] += tq[j] / 256;
            next += hb_fw_period_us(&fw);
            if ((int32_t)(now - next) > 50000) {   /* far behind: skip ahead, say so */
                next = now;
                fw.overrun = 1;
            }
        }
    }
    close(slave);
    close(master);
    return 0;
}
