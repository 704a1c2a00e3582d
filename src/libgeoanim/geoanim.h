/*
 * geoanim.h - a C99 reader of the .geoanim container, version 3.0.
 *
 * The format is specified in docs/format.md; this reader follows that document
 * alone.  It needs only the C library and libm (compression 1 is inflated by its
 * own RFC 1950/1951 decoder).
 *
 * Usage:
 *
 *     geoanim_clip *clip;
 *     char err[256];
 *     if (geoanim_open(bytes, size, &clip, err, sizeof err) != 0)
 *         fprintf(stderr, "%s\n", err);
 *     double *rot = malloc(J * 4 * sizeof(double));   // J = geoanim_joint_count(clip)
 *     ...
 *     geoanim_sample(clip, t, rot, trans, scale);
 *     geoanim_close(clip);
 *
 * geoanim_open checks everything of spec sections 2 to 4 and refuses a file at
 * the first failure with a one-line message.  Readings of the specification
 * where its text leaves a choice:
 *   - a section tag with a byte above 0x7F is refused (a tag is 4 ASCII bytes);
 *   - a known section must have flags 0 or 1; an unknown section is skipped or
 *     refused by its bit 0 alone;
 *   - the XTRA body, which this reader does not use otherwise, must be valid
 *     UTF-8 and one RFC 8259 JSON text whose value is an object (so NaN and
 *     Infinity are refused);
 *   - the skeleton flags of SKEL are not compared with the joint flags: a joint
 *     record's layout follows its own flags;
 *   - the first key's index i is not required to name its largest component.  It reconstructs the rotation keys
 * of every keyed track once (spec 3.5).  Sampling (spec 6) then reads only the
 * opened clip: it allocates nothing, finds each track's segment from a lookup
 * table over that track's key frames (one entry per frame, or per 2^s frames
 * for long clips with few keys, then a short forward scan), reads a rotation's
 * segment from one 64-byte line (its key, its velocity divided by the segment's
 * length and its first frame), and decodes the translation and scale keys of
 * that segment directly from their bit strings.  An opened clip is never
 * modified, so several threads may sample the same clip at once.
 *
 * Memory of an opened clip: the payload after decompression, 64 bytes per key of
 * each keyed rotation track (the key and its segment's velocity, one cache line)
 * plus 16 bytes per block of 16 segments, 4 bytes per key frame of each key list
 * with dbits > 0, 4 bytes per entry of its lookup table (at most 64 per segment),
 * and a few hundred bytes per joint.
 * A key list with dbits = 0 (key frames k dmin) and a vector track take no
 * memory per key (vector keys are decoded from their bit string when sampled).
 * A rotation track's bit string holds at least 15 bits per 16 segments, so its
 * keys take at most about 550 bytes per byte of the payload.
 *
 * Files of major version 1 are refused with a message naming the version.  A file of
 * several animations (the version-2.0 wrapper, docs/format-v1.md section 5) is opened one
 * animation at a time with geoanim_open_animation; geoanim_open refuses it.
 */
#ifndef GEOANIM_H
#define GEOANIM_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct geoanim_clip geoanim_clip;

/*
 * Opens the container in data[0 .. size).  On success stores a new clip in *out
 * and returns 0; the clip keeps its own copy of everything it needs, so data may
 * be freed afterwards.  On a refusal (or when memory runs out) returns nonzero,
 * stores NULL in *out and writes a one-line message (no newline, truncated to
 * errlen - 1 bytes) to err unless err is NULL or errlen is 0.
 */
int geoanim_open(const unsigned char *data, size_t size, geoanim_clip **out,
                 char *err, size_t errlen);

/*
 * The number of animations in data[0 .. size): N (2 .. 65535) for a version-2.0 file, whose
 * wrapper is checked whole (its entries are checked when opened); 1 for any other file
 * (which geoanim_open then checks).  On a refusal of the wrapper returns -1 and writes the
 * message to err as geoanim_open does.
 */
int geoanim_animation_count(const unsigned char *data, size_t size, char *err, size_t errlen);

/*
 * Opens animation `index` (0 .. N - 1) as geoanim_open opens a file: for a version-2.0 file,
 * its entry (which must be a version-3 container) after the whole wrapper is checked; for any
 * other file, index 0 is the file itself.  A refused entry's message starts "animation K: ".
 */
int geoanim_open_animation(const unsigned char *data, size_t size, int index,
                           geoanim_clip **out, char *err, size_t errlen);

/* The animation's name in its version-2.0 file (NUL-terminated UTF-8, *len its byte length);
 * "" for a clip opened from a single container. */
const char *geoanim_animation_name(const geoanim_clip *clip, size_t *len);

/* Frees a clip returned by geoanim_open or geoanim_open_animation (NULL is allowed). */
void geoanim_close(geoanim_clip *clip);

/* J, the joint count (1 .. 65536). */
int geoanim_joint_count(const geoanim_clip *clip);
/* F, the source frame count (1 .. 2^28). */
long geoanim_frame_count(const geoanim_clip *clip);
/* The source frame rate (finite, > 0). */
double geoanim_fps(const geoanim_clip *clip);
/* (F - 1) / fps, the time of the last source frame. */
double geoanim_duration(const geoanim_clip *clip);
/* The minor version of the file (read as 0: spec 2). */
int geoanim_minor_version(const geoanim_clip *clip);
/* 1 when the clip has scale tracks (a SCAL section), else 0. */
int geoanim_has_scale(const geoanim_clip *clip);
/* The source format byte of HEAD (0 unknown, 1 BVH, 2 glTF, 3 GLB, 4 geoanim). */
int geoanim_source_format(const geoanim_clip *clip);
/* The source animation name: NUL-terminated UTF-8; *len (if len is not NULL)
 * receives its byte length, which counts any NUL bytes inside the name. */
const char *geoanim_source_name(const geoanim_clip *clip, size_t *len);

/* Joint j's name (0 <= j < J), as geoanim_source_name; NULL when j is out of range. */
const char *geoanim_joint_name(const geoanim_clip *clip, int j, size_t *len);
/* Joint j's parent index (-1 for a root; -2 when j is out of range). */
int geoanim_joint_parent(const geoanim_clip *clip, int j);
/* Joint j's rest transform: translation (x, y, z), rotation (w, x, y, z) divided
 * by its norm, scale (x, y, z).  Any pointer may be NULL.  Returns 0, or -1 when j
 * is out of range. */
int geoanim_joint_rest(const geoanim_clip *clip, int j, double trans[3], double rot[4],
                       double scale[3]);
/* Joint j's metric: beta, gamma and side (0 left-invariant, 1 right-invariant).
 * Any pointer may be NULL.  Returns 0, or -1 when j is out of range. */
int geoanim_joint_metric(const geoanim_clip *clip, int j, double *beta, double *gamma,
                         int *side);

/*
 * The pose at time t in seconds (spec 6): for every joint j, its local rotation
 * (w, x, y, z) in rot[4j .. 4j+3], translation in trans[3j .. 3j+2] and scale in
 * scale[3j .. 3j+2].  Any of the three arrays may be NULL (that part is then not
 * computed).  t is clamped to [0, duration]; a NaN t is read as 0.  A rotation
 * inside a segment is EXP(q_k, u v_k) as the spec gives it: its norm may differ
 * from 1 by rounding.
 */
void geoanim_sample(const geoanim_clip *clip, double t, double *rot, double *trans,
                    double *scale);

/* One joint of geoanim_sample (nothing is written when j is out of range). */
void geoanim_sample_joint(const geoanim_clip *clip, int j, double t, double rot[4],
                          double trans[3], double scale[3]);

#ifdef __cplusplus
}
#endif

#endif /* GEOANIM_H */
