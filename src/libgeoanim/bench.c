/*
 * geoanim-bench - time per pose of the C reader.
 *
 *     geoanim-bench FILE.geoanim N [REPEAT]
 *
 * Opens the file once (the open time is printed separately), draws N times
 * uniformly in [0, duration] with a fixed-seed generator, then samples every
 * joint's rotation, translation and scale at each of them, REPEAT times
 * (default 5).  Prints the best of the repeats in wall time as "ns_per_pose X"
 * and in the process's CPU time as "cpu_ns_per_pose X" (which does not count
 * the time the process waits for a core on a loaded machine), the open time as
 * "open_ms X", "joints J", "frames F", and a checksum of the poses (so the work
 * cannot be optimised away).
 */
#define _POSIX_C_SOURCE 199309L
#include "geoanim.h"
#include "readfile.h"

#include <errno.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

static double clock_s(clockid_t id)
{
    struct timespec ts;
    clock_gettime(id, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static double now_s(void) { return clock_s(CLOCK_MONOTONIC); }
static double cpu_s(void) { return clock_s(CLOCK_PROCESS_CPUTIME_ID); }

int main(int argc, char **argv)
{
    unsigned char *data;
    size_t size;
    geoanim_clip *clip;
    char err[512];
    long n, repeat = 5;
    double *times, *rot, *trans, *scale, t0, c0, best = 1e300, best_cpu = 1e300, sum = 0.0, open_s;
    uint64_t state = 0x9E3779B97F4A7C15ull;
    int J;
    if (argc < 3 || argc > 4) {
        fprintf(stderr, "usage: geoanim-bench FILE.geoanim N [REPEAT]\n");
        return 2;
    }
    n = strtol(argv[2], NULL, 10);
    if (argc == 4)
        repeat = strtol(argv[3], NULL, 10);
    if (n < 1 || repeat < 1) {
        fprintf(stderr, "geoanim-bench: error: N and REPEAT must be positive\n");
        return 2;
    }
    if (geoanim_read_file(argv[1], &data, &size) != 0) {
        fprintf(stderr, "geoanim-bench: error: %s: %s\n", argv[1], strerror(errno));
        return 2;
    }
    t0 = now_s();
    if (geoanim_open(data, size, &clip, err, sizeof err) != 0) {
        fprintf(stderr, "geoanim-bench: error: %s: %s\n", argv[1], err);
        return 2;
    }
    open_s = now_s() - t0;
    free(data);
    J = geoanim_joint_count(clip);
    times = (double *)malloc((size_t)n * sizeof *times);
    rot = (double *)malloc((size_t)J * 4 * sizeof *rot);
    trans = (double *)malloc((size_t)J * 3 * sizeof *trans);
    scale = (double *)malloc((size_t)J * 3 * sizeof *scale);
    if (times == NULL || rot == NULL || trans == NULL || scale == NULL) {
        fprintf(stderr, "geoanim-bench: error: out of memory\n");
        return 2;
    }
    for (long i = 0; i < n; i++) {
        /* splitmix64 */
        uint64_t z = (state += 0x9E3779B97F4A7C15ull);
        z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
        z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
        z ^= z >> 31;
        times[i] = (double)(z >> 11) / 9007199254740992.0 * geoanim_duration(clip);
    }
    for (long r = 0; r < repeat; r++) {
        double dt, dc;
        t0 = now_s();
        c0 = cpu_s();
        for (long i = 0; i < n; i++) {
            geoanim_sample(clip, times[i], rot, trans, scale);
            sum += rot[0] + trans[3 * (J - 1)] + scale[0];
        }
        dt = now_s() - t0;
        dc = cpu_s() - c0;
        if (dt < best)
            best = dt;
        if (dc < best_cpu)
            best_cpu = dc;
    }
    printf("joints %d\nframes %ld\nopen_ms %.6f\nns_per_pose %.3f\ncpu_ns_per_pose %.3f\n"
           "checksum %.17g\n", J, geoanim_frame_count(clip), 1e3 * open_s, 1e9 * best / (double)n,
           1e9 * best_cpu / (double)n, sum);
    free(times);
    free(rot);
    free(trans);
    free(scale);
    geoanim_close(clip);
    return 0;
}
