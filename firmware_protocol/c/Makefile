# Host build of the codec test. Firmware projects only need hb_protocol.c/.h.
CC ?= cc
CFLAGS ?= -std=c99 -O2 -Wall -Wextra -Wpedantic -Werror

test_vectors: test_vectors.c hb_protocol.c hb_protocol.h
	$(CC) $(CFLAGS) -o $@ test_vectors.c hb_protocol.c

check: test_vectors
	./test_vectors ../vectors

clean:
	rm -f test_vectors

.PHONY: check clean
