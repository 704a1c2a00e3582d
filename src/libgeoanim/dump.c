/*
 * geoanim-dump - prints the pose of a .geoanim 3.0 container at given times.
 *
 *     geoanim-dump [--animation K] FILE.geoanim T1 T2 ...
 *
 * For each time (in the order given) and each joint j, one line
 *
 *     t j qw qx qy qz tx ty tz sx sy sz
 *
 * with every number printed by %.17g.
 *
 *     geoanim-dump --info [--animation K] FILE.geoanim
 *
 * prints "joints J", "frames F", "fps X", "duration D", "scale 0|1",
 * "animations N", "animation K NAME", then one line "joint j parent name" per joint.
 * --animation K (default 0) picks one animation of a version-2.0 file.
 *
 * A file that cannot be read or is refused gives one line
 * "geoanim-dump: error: FILE: message" on stderr and exit status 2.
 */
#include "geoanim.h"
#include "readfile.h"

#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static int usage(void)
{
    fprintf(stderr, "usage: geoanim-dump [--animation K] FILE.geoanim T1 [T2 ...] | "
                    "geoanim-dump --info [--animation K] FILE.geoanim\n");
    return 2;
}

int main(int argc, char **argv)
{
    const char *path;
    unsigned char *data;
    size_t size;
    geoanim_clip *clip;
    char err[512];
    int info = 0, first = 1, J, anim = 0, count;
    double *times, *rot, *trans, *scale;
    int ntimes;

    for (;;) {
        if (first < argc && strcmp(argv[first], "--info") == 0 && !info) {
            info = 1;
            first++;
        } else if (first + 1 < argc && strcmp(argv[first], "--animation") == 0) {
            char *end;
            long k = strtol(argv[first + 1], &end, 10);
            if (end == argv[first + 1] || *end != '\0' || k < 0 || k > 65535) {
                fprintf(stderr, "geoanim-dump: error: '%s' is not an animation index\n", argv[first + 1]);
                return 2;
            }
            anim = (int)k;
            first += 2;
        } else
            break;
    }
    if (info ? argc != first + 1 : argc < first + 2)
        return usage();
    path = argv[first];
    ntimes = info ? 0 : argc - first - 1;
    times = (double *)malloc(((size_t)ntimes + 1) * sizeof *times);
    if (times == NULL) {
        fprintf(stderr, "geoanim-dump: error: out of memory\n");
        return 2;
    }
    for (int i = 0; i < ntimes; i++) {
        const char *s = argv[first + 1 + i];
        char *end;
        errno = 0;
        times[i] = strtod(s, &end);
        if (end == s || *end != '\0') {
            fprintf(stderr, "geoanim-dump: error: '%s' is not a time in seconds\n", s);
            free(times);
            return 2;
        }
    }
    if (geoanim_read_file(path, &data, &size) != 0) {
        fprintf(stderr, "geoanim-dump: error: %s: %s\n", path, strerror(errno));
        free(times);
        return 2;
    }
    count = geoanim_animation_count(data, size, err, sizeof err);
    if (count < 0 || geoanim_open_animation(data, size, anim, &clip, err, sizeof err) != 0) {
        fprintf(stderr, "geoanim-dump: error: %s: %s\n", path, err);
        free(data);
        free(times);
        return 2;
    }
    free(data);
    J = geoanim_joint_count(clip);
    if (info) {
        printf("joints %d\nframes %ld\nfps %.17g\nduration %.17g\nscale %d\n", J,
               geoanim_frame_count(clip), geoanim_fps(clip), geoanim_duration(clip),
               geoanim_has_scale(clip));
        printf("animations %d\nanimation %d %s\n", count, anim, geoanim_animation_name(clip, NULL));
        for (int j = 0; j < J; j++)
            printf("joint %d %d %s\n", j, geoanim_joint_parent(clip, j),
                   geoanim_joint_name(clip, j, NULL));
        geoanim_close(clip);
        free(times);
        return 0;
    }
    rot = (double *)malloc((size_t)J * 4 * sizeof *rot);
    trans = (double *)malloc((size_t)J * 3 * sizeof *trans);
    scale = (double *)malloc((size_t)J * 3 * sizeof *scale);
    if (rot == NULL || trans == NULL || scale == NULL) {
        fprintf(stderr, "geoanim-dump: error: out of memory\n");
        return 2;
    }
    for (int i = 0; i < ntimes; i++) {
        geoanim_sample(clip, times[i], rot, trans, scale);
        for (int j = 0; j < J; j++) {
            const double *q = rot + 4 * j, *t = trans + 3 * j, *s = scale + 3 * j;
            printf("%.17g %d %.17g %.17g %.17g %.17g %.17g %.17g %.17g %.17g %.17g %.17g\n",
                   times[i], j, q[0], q[1], q[2], q[3], t[0], t[1], t[2], s[0], s[1], s[2]);
        }
    }
    free(rot);
    free(trans);
    free(scale);
    free(times);
    geoanim_close(clip);
    if (fflush(stdout) != 0 || ferror(stdout)) {
        fprintf(stderr, "geoanim-dump: error: cannot write the output\n");
        return 2;
    }
    return 0;
}
