# Host builds of the tests. Firmware projects need hb_protocol.c/.h (the codec) and,
# optionally, hb_firmware.c/.h (stream timing, watchdog, answers).
CC ?= cc
CFLAGS ?= -std=c99 -O2 -Wall -Wextra -Wpedantic -Werror

test_vectors: test_vectors.c hb_protocol.c hb_protocol.h
	$(CC) $(CFLAGS) -o $@ test_vectors.c hb_protocol.c

test_firmware: test_firmware.c hb_firmware.c hb_firmware.h hb_protocol.c hb_protocol.h
	$(CC) $(CFLAGS) -o $@ test_firmware.c hb_firmware.c hb_protocol.c

# the reference firmware on a POSIX pseudo-terminal (prints serial:/dev/pts/N)
pty_firmware: pty_firmware.c hb_firmware.c hb_firmware.h hb_protocol.c hb_protocol.h
	$(CC) $(CFLAGS) -o $@ pty_firmware.c hb_firmware.c hb_protocol.c

check: test_vectors test_firmware
	./test_vectors ../vectors
	./test_firmware

clean:
	rm -f test_vectors test_firmware pty_firmware

.PHONY: check clean
