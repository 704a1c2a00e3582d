# libgeoanim: a C99 reader of .geoanim 3.0 containers (docs/format.md).
#
#   make            libgeoanim.a, geoanim-dump and geoanim-bench
#   make fuzz       geoanim-fuzz, built with AddressSanitizer and UBSan
#   make clean
#
# -ffp-contract=off: no fused multiply-add, so that every platform computes the
# same binary64 results.

CC ?= cc
CFLAGS ?= -std=c99 -O2 -Wall -Wextra -Werror -ffp-contract=off
LDLIBS = -lm
SANFLAGS = -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer -g

PROGRAMS = geoanim-dump geoanim-bench

all: libgeoanim.a $(PROGRAMS)

geoanim.o: geoanim.c geoanim.h
	$(CC) $(CFLAGS) -c geoanim.c -o $@

readfile.o: readfile.c readfile.h
	$(CC) $(CFLAGS) -c readfile.c -o $@

libgeoanim.a: geoanim.o
	rm -f $@
	ar rcs $@ geoanim.o

geoanim-dump: dump.c readfile.o libgeoanim.a
	$(CC) $(CFLAGS) dump.c readfile.o libgeoanim.a $(LDLIBS) -o $@

geoanim-bench: bench.c readfile.o libgeoanim.a
	$(CC) $(CFLAGS) bench.c readfile.o libgeoanim.a $(LDLIBS) -o $@

fuzz: geoanim-fuzz

geoanim-fuzz: fuzz.c geoanim.c geoanim.h readfile.c readfile.h
	$(CC) $(CFLAGS) $(SANFLAGS) fuzz.c readfile.c $(LDLIBS) -o $@

clean:
	rm -f geoanim.o readfile.o libgeoanim.a $(PROGRAMS) geoanim-fuzz

.PHONY: all fuzz clean
