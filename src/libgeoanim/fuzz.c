/*
 * geoanim-fuzz - deterministic mutation driver of the reader.
 *
 *     geoanim-fuzz [-n N] [-s SEED] [-w DIR] [-v] SEED1.geoanim [SEED2.geoanim ...]
 *
 * Makes N mutated containers from the seed containers (mutation i depends only
 * on SEED, i and the seeds), opens each with geoanim_open_animation (animation 0:
 * the file itself, or the first entry of a version-2.0 file) and, when it opens,
 * samples it at times that include 0, negative, huge and infinite values (never
 * NaN), through geoanim_sample and geoanim_sample_joint, and reads every
 * accessor.  A sampled pose must be finite with rotations of norm 1 within 1e-6
 * and scales of 1 when the clip has no SCAL; anything else is reported as a
 * finding (exit status 1).
 *
 * Mutations (after each one the CRC-32 is recomputed unless the mutation is a
 * plain truncation):
 *   - of the file as stored: truncation, bit flips (also inside a zlib stream),
 *     header field overwrites (version, compression, reserved, S, R);
 *   - of the decompressed payload, re-wrapped with compression 0 or as stored
 *     deflate blocks with compression 1 (so that the section parsers are
 *     reached): bit flips, byte overwrites, overwrites of section lengths and
 *     of u8/u16/u32/u64 fields inside section bodies with boundary values,
 *     section deletion, duplication, reordering, flag and tag edits, body
 *     truncation, extension, insertion and deletion (with L adjusted), one to
 *     three of these stacked.
 *
 * With -w DIR every mutated container is written to DIR/NNNNNN.geoanim and a
 * line "NNNNNN ok" or "NNNNNN refused: MESSAGE" is printed for it; -v prints
 * those lines without writing files.  The last line is a summary.
 *
 * The driver is compiled together with geoanim.c (it includes it) to reuse its
 * CRC-32 and inflate for reading the seeds.
 */
#include "geoanim.c"
#include "readfile.h"

#include <errno.h>
#include <float.h>

typedef struct {
    unsigned char *p;
    size_t n, cap;
} buf;

static void die(const char *msg)
{
    fprintf(stderr, "geoanim-fuzz: error: %s\n", msg);
    exit(2);
}

static void b_reserve(buf *b, size_t n)
{
    if (n > b->cap) {
        size_t cap = b->cap ? b->cap : 256;
        while (cap < n)
            cap *= 2;
        b->p = (unsigned char *)realloc(b->p, cap);
        if (b->p == NULL)
            die("out of memory");
        b->cap = cap;
    }
}

static void b_put(buf *b, const void *p, size_t n)
{
    b_reserve(b, b->n + n);
    if (n)
        memcpy(b->p + b->n, p, n);
    b->n += n;
}

static void put_le(unsigned char *p, uint64_t v, int n)
{
    for (int i = 0; i < n; i++)
        p[i] = (unsigned char)(v >> (8 * i));
}

/* splitmix64 */
static uint64_t rng_state;
static uint64_t rnd(void)
{
    uint64_t z = (rng_state += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}
static uint64_t below(uint64_t n) { return n ? rnd() % n : 0; }

typedef struct {
    unsigned char *file;      /* as read */
    size_t size;
    unsigned char *payload;   /* after decompression */
    size_t plen;
} seed;

/* a section of a payload being edited */
typedef struct {
    unsigned char tag[4];
    uint32_t flags;
    buf body;
} section;

static size_t split_sections(const unsigned char *p, size_t n, section *out, size_t max)
{
    size_t pos = 0, k = 0;
    while (pos + 16 <= n && k < max) {
        uint64_t L = le64(p + pos + 8);
        if (L > n - pos - 16)
            break;
        memcpy(out[k].tag, p + pos, 4);
        out[k].flags = le32(p + pos + 4);
        out[k].body.p = NULL;
        out[k].body.n = out[k].body.cap = 0;
        b_put(&out[k].body, p + pos + 16, (size_t)L);
        k++;
        pos += 16 + (size_t)L;
    }
    return k;
}

static void join_sections(section *s, size_t k, buf *out)
{
    out->n = 0;
    for (size_t i = 0; i < k; i++) {
        unsigned char h[16];
        memcpy(h, s[i].tag, 4);
        put_le(h + 4, s[i].flags, 4);
        put_le(h + 8, s[i].body.n, 8);
        b_put(out, h, 16);
        b_put(out, s[i].body.p, s[i].body.n);
    }
}

static const uint64_t interesting[] = {
    0, 1, 2, 3, 4, 5, 7, 8, 15, 16, 17, 27, 28, 29, 30, 31, 32, 33, 63, 64, 127, 128, 255, 256,
    0x7FFF, 0x8000, 0xFFFF, 0x10000, 0x10001, 0x0FFFFFFF, 0x10000000, 0x10000001, 0x3FFFFFFF,
    0x40000000, 0x40000001, 0x7FFFFFFF, 0x80000000u, 0xFFFFFFFEu, 0xFFFFFFFFu,
    0x100000000ull, 0x7FFFFFFFFFFFFFFFull, 0x8000000000000000ull, 0xFFFFFFFFFFFFFFFFull};

static uint64_t pick_value(uint64_t old)
{
    switch (below(4)) {
    case 0: return old + 1;
    case 1: return old - 1;
    case 2: return rnd();
    default: return interesting[below(sizeof interesting / sizeof interesting[0])];
    }
}

/* one edit of the payload's sections */
static void edit_payload(buf *pl)
{
    section s[64];
    size_t k = split_sections(pl->p, pl->n, s, 60), i, j;
    unsigned op = (unsigned)below(14);
    if (k == 0 || op == 0) {
        /* bit flips anywhere in the payload */
        unsigned nflip = 1 + (unsigned)below(8);
        for (unsigned f = 0; f < nflip && pl->n; f++) {
            size_t at = (size_t)below(pl->n);
            pl->p[at] ^= (unsigned char)(1u << below(8));
        }
        for (i = 0; i < k; i++)
            free(s[i].body.p);
        return;
    }
    i = (size_t)below(k);
    switch (op) {
    case 1: {   /* a section's L field (written directly into the joined payload) */
        buf out = {NULL, 0, 0};
        size_t off = 0;
        join_sections(s, k, &out);
        for (j = 0; j < i; j++)
            off += 16 + s[j].body.n;
        put_le(out.p + off + 8, pick_value(s[i].body.n), 8);
        free(pl->p);
        *pl = out;
        for (i = 0; i < k; i++)
            free(s[i].body.p);
        return;
    }
    case 2:     /* a u8 field in a body */
    case 3:     /* a u16 */
    case 4:     /* a u32 */
    case 5: {   /* a u64 */
        int w = op == 2 ? 1 : op == 3 ? 2 : op == 4 ? 4 : 8;
        if (s[i].body.n >= (size_t)w) {
            size_t at = (size_t)below(s[i].body.n - (size_t)w + 1);
            uint64_t old = 0;
            for (int m = 0; m < w; m++)
                old |= (uint64_t)s[i].body.p[at + m] << (8 * m);
            put_le(s[i].body.p + at, pick_value(old), w);
        }
        break;
    }
    case 6:     /* delete a section */
        free(s[i].body.p);
        memmove(s + i, s + i + 1, (k - i - 1) * sizeof *s);
        k--;
        break;
    case 7:     /* duplicate a section */
        if (k < 63) {
            section d = s[i];
            d.body.p = NULL;
            d.body.n = d.body.cap = 0;
            b_put(&d.body, s[i].body.p, s[i].body.n);
            j = (size_t)below(k + 1);
            memmove(s + j + 1, s + j, (k - j) * sizeof *s);
            s[j] = d;
            k++;
        }
        break;
    case 8: {   /* swap two sections */
        section t;
        j = (size_t)below(k);
        t = s[i];
        s[i] = s[j];
        s[j] = t;
        break;
    }
    case 9:     /* flags */
        s[i].flags ^= below(4) ? 1u : (uint32_t)(1u << below(32));
        break;
    case 10:    /* a tag byte */
        s[i].tag[below(4)] = below(2) ? (unsigned char)('A' + below(26)) : (unsigned char)rnd();
        break;
    case 11:    /* truncate a body */
        if (s[i].body.n)
            s[i].body.n = (size_t)below(s[i].body.n);
        break;
    case 12: {  /* insert bytes into a body */
        size_t at = (size_t)below(s[i].body.n + 1), cnt = 1 + (size_t)below(below(2) ? 4 : 64);
        b_reserve(&s[i].body, s[i].body.n + cnt);
        memmove(s[i].body.p + at + cnt, s[i].body.p + at, s[i].body.n - at);
        for (j = 0; j < cnt; j++)
            s[i].body.p[at + j] = below(2) ? 0 : (unsigned char)rnd();
        s[i].body.n += cnt;
        break;
    }
    default: {  /* delete bytes from a body */
        if (s[i].body.n) {
            size_t at = (size_t)below(s[i].body.n);
            size_t cnt = 1 + (size_t)below(s[i].body.n - at < 16 ? s[i].body.n - at : 16);
            memmove(s[i].body.p + at, s[i].body.p + at + cnt, s[i].body.n - at - cnt);
            s[i].body.n -= cnt;
        }
        break;
    }
    }
    join_sections(s, k, pl);
    for (i = 0; i < k; i++)
        free(s[i].body.p);
}

/* an RFC 1950 stream of stored deflate blocks holding p[0 .. n) */
static void zlib_stored(const unsigned char *p, size_t n, buf *out)
{
    unsigned char h[5];
    uint32_t a = adler32_of(p, n);
    out->n = 0;
    h[0] = 0x78;
    h[1] = 0x01;
    b_put(out, h, 2);
    do {
        size_t m = n > 65535 ? 65535 : n;
        h[0] = n == m ? 1 : 0;
        put_le(h + 1, m, 2);
        put_le(h + 3, ~m & 0xFFFF, 2);
        b_put(out, h, 5);
        b_put(out, p, m);
        p += m;
        n -= m;
    } while (n > 0);
    h[0] = (unsigned char)(a >> 24);
    h[1] = (unsigned char)(a >> 16);
    h[2] = (unsigned char)(a >> 8);
    h[3] = (unsigned char)a;
    b_put(out, h, 4);
}

static void fix_crc(buf *f)
{
    if (f->n >= 4)
        put_le(f->p + f->n - 4, crc32_of(f->p, f->n - 4), 4);
}

/* the container of payload p with compression comp (0, or 1 as stored blocks) */
static void wrap(const unsigned char *p, size_t n, int comp, buf *out)
{
    unsigned char h[32];
    buf z = {NULL, 0, 0};
    const unsigned char *stored = p;
    size_t S = n;
    if (comp) {
        zlib_stored(p, n, &z);
        stored = z.p;
        S = z.n;
    }
    memcpy(h, "GEOANIM\0", 8);
    put_le(h + 8, 3, 2);
    put_le(h + 10, 0, 2);
    h[12] = (unsigned char)comp;
    h[13] = h[14] = h[15] = 0;
    put_le(h + 16, S, 8);
    put_le(h + 24, n, 8);
    out->n = 0;
    b_put(out, h, 32);
    b_put(out, stored, S);
    b_put(out, "\0\0\0\0", 4);
    fix_crc(out);
    free(z.p);
}

static void mutate(const seed *sd, buf *out)
{
    unsigned kind = (unsigned)below(16);
    out->n = 0;
    if (kind == 0) {            /* plain truncation */
        b_put(out, sd->file, (size_t)below(sd->size));
    } else if (kind == 1) {     /* truncated payload, S, R and CRC fixed */
        size_t S = (size_t)below(sd->size - 36 + 1);
        b_put(out, sd->file, 32 + S);
        put_le(out->p + 16, S, 8);
        if (out->p[12] == 0)
            put_le(out->p + 24, S, 8);
        b_put(out, "\0\0\0\0", 4);
        fix_crc(out);
    } else if (kind == 2) {     /* bit flips in the file as stored */
        unsigned nflip = 1 + (unsigned)below(4);
        b_put(out, sd->file, sd->size);
        for (unsigned f = 0; f < nflip; f++) {
            size_t at = out->n > 36 && below(4) ? 32 + (size_t)below(out->n - 36)
                                                 : (size_t)below(out->n);
            out->p[at] ^= (unsigned char)(1u << below(8));
        }
        fix_crc(out);
    } else if (kind == 3) {     /* header fields */
        b_put(out, sd->file, sd->size);
        switch (below(6)) {
        case 0: put_le(out->p + 8, below(5), 2); break;
        case 1: put_le(out->p + 10, rnd(), 2); break;
        case 2: out->p[12] = (unsigned char)(below(2) ? below(4) : rnd()); break;
        case 3: out->p[13 + below(3)] = (unsigned char)(1 + below(255)); break;
        case 4: put_le(out->p + 16, pick_value(le64(out->p + 16)), 8); break;
        default: put_le(out->p + 24, pick_value(le64(out->p + 24)), 8); break;
        }
        fix_crc(out);
    } else {                    /* payload edits, re-wrapped */
        buf pl = {NULL, 0, 0};
        unsigned nedit = 1 + (below(3) == 0 ? (unsigned)below(3) : 0);
        b_put(&pl, sd->payload, sd->plen);
        for (unsigned e = 0; e < nedit; e++)
            edit_payload(&pl);
        wrap(pl.p, pl.n, below(4) == 0, out);
        free(pl.p);
    }
}

static const char *check_pose(const geoanim_clip *c, const double *rot, const double *tr,
                              const double *sc)
{
    int J = geoanim_joint_count(c);
    for (int j = 0; j < J; j++) {
        const double *q = rot + 4 * j;
        double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
        for (int i = 0; i < 4; i++)
            if (!isfinite(q[i]))
                return "a rotation is not finite";
        if (fabs(n - 1.0) > 1e-6)
            return "a rotation's norm differs from 1 by more than 1e-6";
        for (int i = 0; i < 3; i++) {
            if (!isfinite(tr[3 * j + i]) || !isfinite(sc[3 * j + i]))
                return "a translation or scale is not finite";
            if (!geoanim_has_scale(c) && sc[3 * j + i] != 1.0)
                return "a scale is not 1 in a clip without SCAL";
        }
    }
    return NULL;
}

static const char *exercise(const geoanim_clip *c, double *rot, double *tr, double *sc)
{
    double d = geoanim_duration(c), fps = geoanim_fps(c);
    double times[16];
    int J = geoanim_joint_count(c), nt = 0;
    const char *bad;
    times[nt++] = 0.0;
    times[nt++] = -0.0;
    times[nt++] = -1.0;
    times[nt++] = -1e300;
    times[nt++] = 1e300;
    times[nt++] = DBL_MAX;
    times[nt++] = -INFINITY;
    times[nt++] = INFINITY;
    times[nt++] = d;
    times[nt++] = d * 0.5;
    times[nt++] = 4.9e-324;
    times[nt++] = 1.0 / fps;
    times[nt++] = d - 1e-9;
    for (; nt < 16;)
        times[nt++] = (double)(rnd() >> 11) / 9007199254740992.0 * (d + 2.0) - 1.0;
    for (int i = 0; i < nt; i++) {
        geoanim_sample(c, times[i], rot, tr, sc);
        if ((bad = check_pose(c, rot, tr, sc)) != NULL)
            return bad;
    }
    geoanim_sample(c, times[9], NULL, NULL, NULL);
    for (int j = 0; j < J; j++) {
        size_t len;
        double r[10], b, g;
        int side;
        geoanim_sample_joint(c, j, times[15], rot + 4 * j, tr + 3 * j, sc + 3 * j);
        if (geoanim_joint_name(c, j, &len) == NULL || geoanim_joint_parent(c, j) >= j ||
            geoanim_joint_parent(c, j) < -1)
            return "a joint name or parent is wrong";
        geoanim_joint_rest(c, j, r, r + 3, r + 7);
        geoanim_joint_metric(c, j, &b, &g, &side);
    }
    if ((bad = check_pose(c, rot, tr, sc)) != NULL)
        return bad;
    geoanim_sample_joint(c, -1, 0.0, rot, tr, sc);
    geoanim_sample_joint(c, J, 0.0, rot, tr, sc);
    (void)geoanim_frame_count(c);
    (void)geoanim_minor_version(c);
    (void)geoanim_source_format(c);
    (void)geoanim_source_name(c, NULL);
    return NULL;
}

int main(int argc, char **argv)
{
    long n = 1000;
    uint64_t seedval = 1;
    const char *dir = NULL;
    int verbose = 0, nseeds = 0, a;
    seed *seeds;
    long opened = 0, refused = 0, findings = 0;
    buf m = {NULL, 0, 0};
    for (a = 1; a < argc && argv[a][0] == '-'; a++) {
        if (strcmp(argv[a], "-n") == 0 && a + 1 < argc)
            n = strtol(argv[++a], NULL, 10);
        else if (strcmp(argv[a], "-s") == 0 && a + 1 < argc)
            seedval = strtoull(argv[++a], NULL, 10);
        else if (strcmp(argv[a], "-w") == 0 && a + 1 < argc)
            dir = argv[++a];
        else if (strcmp(argv[a], "-v") == 0)
            verbose = 1;
        else {
            fprintf(stderr, "usage: geoanim-fuzz [-n N] [-s SEED] [-w DIR] [-v] SEED.geoanim ...\n");
            return 2;
        }
    }
    if (a >= argc) {
        fprintf(stderr, "usage: geoanim-fuzz [-n N] [-s SEED] [-w DIR] [-v] SEED.geoanim ...\n");
        return 2;
    }
    seeds = (seed *)calloc((size_t)(argc - a), sizeof *seeds);
    if (seeds == NULL)
        die("out of memory");
    for (; a < argc; a++) {
        seed *sd = &seeds[nseeds];
        char err[512];
        ga_ctx cx = {err, sizeof err};
        if (geoanim_read_file(argv[a], &sd->file, &sd->size) != 0) {
            fprintf(stderr, "geoanim-fuzz: error: %s: %s\n", argv[a], strerror(errno));
            return 2;
        }
        if (sd->size < 36 || le64(sd->file + 16) != sd->size - 36) {
            fprintf(stderr, "geoanim-fuzz: error: %s: not a seed container\n", argv[a]);
            return 2;
        }
        sd->plen = (size_t)le64(sd->file + 24);
        if (sd->file[12] == 1) {
            if (zlib_inflate(&cx, sd->file + 32, sd->size - 36, sd->plen, &sd->payload) != 0) {
                fprintf(stderr, "geoanim-fuzz: error: %s: %s\n", argv[a], err);
                return 2;
            }
        } else {
            sd->payload = (unsigned char *)malloc(sd->plen ? sd->plen : 1);
            if (sd->payload == NULL)
                die("out of memory");
            memcpy(sd->payload, sd->file + 32, sd->plen);
        }
        nseeds++;
    }
    for (long i = 0; i < n; i++) {
        geoanim_clip *c;
        char err[512];
        unsigned char *exact;
        int rc;
        rng_state = seedval * 0xD1B54A32D192ED03ull ^ (uint64_t)i * 0x9E3779B97F4A7C15ull;
        (void)rnd();
        mutate(&seeds[below((uint64_t)nseeds)], &m);
        /* an exactly sized copy, so that any read past the end is caught */
        exact = (unsigned char *)malloc(m.n ? m.n : 1);
        if (exact == NULL)
            die("out of memory");
        memcpy(exact, m.p, m.n);
        if (dir != NULL) {
            char path[4096];
            FILE *f;
            snprintf(path, sizeof path, "%s/%06ld.geoanim", dir, i);
            f = fopen(path, "wb");
            if (f == NULL || fwrite(exact, 1, m.n, f) != m.n || fclose(f) != 0)
                die("cannot write a mutated container");
        }
        rc = geoanim_open_animation(exact, m.n, 0, &c, err, sizeof err);
        free(exact);
        if (rc == 0) {
            int J = geoanim_joint_count(c);
            double *rot = (double *)malloc((size_t)J * 4 * sizeof *rot);
            double *tr = (double *)malloc((size_t)J * 3 * sizeof *tr);
            double *sc = (double *)malloc((size_t)J * 3 * sizeof *sc);
            const char *bad;
            if (rot == NULL || tr == NULL || sc == NULL)
                die("out of memory");
            bad = exercise(c, rot, tr, sc);
            if (bad != NULL) {
                fprintf(stderr, "geoanim-fuzz: finding: mutation %ld: %s\n", i, bad);
                findings++;
            }
            free(rot);
            free(tr);
            free(sc);
            geoanim_close(c);
            opened++;
            if (dir != NULL || verbose)
                printf("%06ld ok\n", i);
        } else {
            refused++;
            if (err[0] == '\0' || strchr(err, '\n') != NULL) {
                fprintf(stderr, "geoanim-fuzz: finding: mutation %ld: refusal without a one-line message\n", i);
                findings++;
            }
            if (dir != NULL || verbose)
                printf("%06ld refused: %s\n", i, err);
        }
    }
    printf("geoanim-fuzz: %ld containers from %d seeds: %ld opened, %ld refused, %ld findings\n",
           n, nseeds, opened, refused, findings);
    for (int s = 0; s < nseeds; s++) {
        free(seeds[s].file);
        free(seeds[s].payload);
    }
    free(seeds);
    free(m.p);
    return findings ? 1 : 0;
}
