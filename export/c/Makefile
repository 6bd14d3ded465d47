# Builds the portable C reader of the map file (see lmap_read.c and docs/map-format.md).
# Needs a C compiler and the SQLite headers (Debian: gcc libc6-dev libsqlite3-dev).
CC ?= cc
CFLAGS ?= -std=c99 -O2 -Wall -Wextra

lmap_read: lmap_read.c
	$(CC) $(CFLAGS) -o $@ $< -lsqlite3

clean:
	rm -f lmap_read
