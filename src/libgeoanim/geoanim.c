/*
 * geoanim.c - reader of the .geoanim container version 3.0 (docs/format.md).
 *
 * Layout of this file:
 *   1. errors, little-endian and bit-string reading, UTF-8 validation;
 *   2. CRC-32, Adler-32 and an inflate (RFC 1950 / RFC 1951) bounded by R;
 *   3. the metric exponential (spec 5);
 *   4. the parser of the file (spec 2) and of its sections (spec 3, 4);
 *   5. sampling (spec 6) and the accessors.
 *
 * All arithmetic of the pose is binary64.  Build with -ffp-contract=off so that
 * no multiply-add is fused and the results are the same on every platform.
 */
#include "geoanim.h"

#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* ------------------------------------------------------------------------ */
/* 1. errors, reading                                                        */
/* ------------------------------------------------------------------------ */

typedef struct {
    char *err;
    size_t errlen;
} ga_ctx;

static void ga_fail(ga_ctx *cx, const char *fmt, ...)
{
    va_list ap;
    if (cx->err == NULL || cx->errlen == 0)
        return;
    va_start(ap, fmt);
    vsnprintf(cx->err, cx->errlen, fmt, ap);
    va_end(ap);
}

#define FAIL(...) do { ga_fail(cx, __VA_ARGS__); return -1; } while (0)
#define TRY(x) do { if ((x) != 0) return -1; } while (0)

static uint16_t le16(const unsigned char *p) { return (uint16_t)(p[0] | (p[1] << 8)); }

static uint32_t le32(const unsigned char *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

static uint64_t le64(const unsigned char *p)
{
    return (uint64_t)le32(p) | ((uint64_t)le32(p + 4) << 32);
}

static double lef64(const unsigned char *p)
{
    uint64_t u = le64(p);
    double d;
    memcpy(&d, &u, sizeof d);
    return d;
}

static double lef32(const unsigned char *p)
{
    uint32_t u = le32(p);
    float f;
    memcpy(&f, &u, sizeof f);
    return (double)f;
}

/* A bounded reader over one section body; what names the section in messages. */
typedef struct {
    const unsigned char *p;
    uint64_t n, i;
    const char *what;
} ga_rd;

static uint64_t rd_left(const ga_rd *r) { return r->n - r->i; }

static int rd_need(ga_ctx *cx, ga_rd *r, uint64_t k, const char *field)
{
    if (rd_left(r) < k)
        FAIL("%s: body ends inside %s (%llu bytes needed, %llu left)", r->what, field,
             (unsigned long long)k, (unsigned long long)rd_left(r));
    return 0;
}

static int rd_u8(ga_ctx *cx, ga_rd *r, unsigned *v, const char *field)
{
    TRY(rd_need(cx, r, 1, field));
    *v = r->p[r->i];
    r->i += 1;
    return 0;
}

static int rd_u16(ga_ctx *cx, ga_rd *r, unsigned *v, const char *field)
{
    TRY(rd_need(cx, r, 2, field));
    *v = le16(r->p + r->i);
    r->i += 2;
    return 0;
}

static int rd_u32(ga_ctx *cx, ga_rd *r, uint32_t *v, const char *field)
{
    TRY(rd_need(cx, r, 4, field));
    *v = le32(r->p + r->i);
    r->i += 4;
    return 0;
}

static int rd_f64(ga_ctx *cx, ga_rd *r, double *v, const char *field)
{
    TRY(rd_need(cx, r, 8, field));
    *v = lef64(r->p + r->i);
    r->i += 8;
    return 0;
}

static int rd_f32(ga_ctx *cx, ga_rd *r, double *v, const char *field)
{
    TRY(rd_need(cx, r, 4, field));
    *v = lef32(r->p + r->i);
    r->i += 4;
    return 0;
}

static int rd_end(ga_ctx *cx, const ga_rd *r)
{
    if (r->i != r->n)
        FAIL("%s: %llu bytes left after the last field (a body must be consumed exactly)",
             r->what, (unsigned long long)(r->n - r->i));
    return 0;
}

/* 1 when s[0 .. n) is valid UTF-8 (RFC 3629: no overlong forms, no surrogates,
 * nothing above U+10FFFF). */
static int utf8_valid(const unsigned char *s, uint64_t n)
{
    uint64_t i = 0;
    while (i < n) {
        unsigned c = s[i];
        unsigned k, lo = 0x80, hi = 0xBF;
        if (c < 0x80) { i++; continue; }
        if (c >= 0xC2 && c <= 0xDF) k = 1;
        else if (c >= 0xE0 && c <= 0xEF) {
            k = 2;
            if (c == 0xE0) lo = 0xA0;
            if (c == 0xED) hi = 0x9F;
        } else if (c >= 0xF0 && c <= 0xF4) {
            k = 3;
            if (c == 0xF0) lo = 0x90;
            if (c == 0xF4) hi = 0x8F;
        } else
            return 0;
        if (n - i - 1 < k)
            return 0;
        if (s[i + 1] < lo || s[i + 1] > hi)
            return 0;
        for (unsigned m = 2; m <= k; m++)
            if (s[i + m] < 0x80 || s[i + m] > 0xBF)
                return 0;
        i += k + 1;
    }
    return 1;
}

/* JSON (RFC 8259) syntax, for the XTRA body. */
static size_t json_ws(const unsigned char *s, size_t n, size_t i)
{
    while (i < n && (s[i] == ' ' || s[i] == '\t' || s[i] == '\n' || s[i] == '\r'))
        i++;
    return i;
}

static int json_hex(unsigned c)
{
    return (c >= '0' && c <= '9') || (c >= 'a' && c <= 'f') || (c >= 'A' && c <= 'F');
}

/* The string starting at s[*i] == '"'; *i moves past its closing quote.  Bytes
 * from 0x80 up are taken as they are (the body's UTF-8 is checked as a whole). */
static int json_string(const unsigned char *s, size_t n, size_t *i)
{
    size_t k = *i + 1;
    while (k < n) {
        unsigned c = s[k];
        if (c == '"') {
            *i = k + 1;
            return 1;
        }
        if (c < 0x20)
            return 0;
        if (c == '\\') {
            if (k + 1 >= n)
                return 0;
            c = s[k + 1];
            if (c == 'u') {
                if (n - k < 6 || !json_hex(s[k + 2]) || !json_hex(s[k + 3]) || !json_hex(s[k + 4]) ||
                    !json_hex(s[k + 5]))
                    return 0;
                k += 6;
                continue;
            }
            if (!strchr("\"\\/bfnrt", (int)c) || c == 0)
                return 0;
            k += 2;
            continue;
        }
        k++;
    }
    return 0;
}

static int json_digits(const unsigned char *s, size_t n, size_t *i)
{
    size_t k = *i;
    while (k < n && s[k] >= '0' && s[k] <= '9')
        k++;
    if (k == *i)
        return 0;
    *i = k;
    return 1;
}

/* The number starting at s[*i]: -? (0 | [1-9][0-9]*) (. [0-9]+)? ([eE] [+-]? [0-9]+)? */
static int json_number(const unsigned char *s, size_t n, size_t *i)
{
    size_t k = *i;
    if (k < n && s[k] == '-')
        k++;
    if (k < n && s[k] == '0')
        k++;
    else if (!json_digits(s, n, &k))
        return 0;
    if (k < n && s[k] == '.') {
        k++;
        if (!json_digits(s, n, &k))
            return 0;
    }
    if (k < n && (s[k] == 'e' || s[k] == 'E')) {
        k++;
        if (k < n && (s[k] == '+' || s[k] == '-'))
            k++;
        if (!json_digits(s, n, &k))
            return 0;
    }
    *i = k;
    return 1;
}

/* 1 when s[0 .. n) is one JSON text (RFC 8259) whose value is an object.  The
 * nesting is followed with a stack of n bytes at most, without recursion.
 * Returns -1 when memory runs out. */
static int json_object(const unsigned char *s, size_t n)
{
    enum { VALUE, VALUE_OR_END, KEY, KEY_OR_END, AFTER } st = VALUE;
    unsigned char *stack;
    size_t depth = 0, i = json_ws(s, n, 0);
    int ok = 0;
    if (i >= n || s[i] != '{')
        return 0;
    stack = (unsigned char *)malloc(n);
    if (stack == NULL)
        return -1;
    for (;;) {
        i = json_ws(s, n, i);
        if (st == AFTER) {
            if (depth == 0) {
                ok = i == n;
                break;
            }
            if (i >= n)
                break;
            if (s[i] == ',') {
                i++;
                st = stack[depth - 1] == '{' ? KEY : VALUE;
            } else if (s[i] == (stack[depth - 1] == '{' ? '}' : ']')) {
                i++;
                depth--;
            } else
                break;
            continue;
        }
        if (i >= n)
            break;
        if (st == KEY || st == KEY_OR_END) {
            if (st == KEY_OR_END && s[i] == '}') {
                i++;
                depth--;
                st = AFTER;
                continue;
            }
            if (s[i] != '"' || !json_string(s, n, &i))
                break;
            i = json_ws(s, n, i);
            if (i >= n || s[i] != ':')
                break;
            i++;
            st = VALUE;
            continue;
        }
        if (st == VALUE_OR_END && s[i] == ']') {
            i++;
            depth--;
            st = AFTER;
            continue;
        }
        /* a value */
        if (s[i] == '{' || s[i] == '[') {
            stack[depth++] = s[i];
            st = s[i] == '{' ? KEY_OR_END : VALUE_OR_END;
            i++;
            continue;
        }
        if (s[i] == '"') {
            if (!json_string(s, n, &i))
                break;
        } else if (s[i] == '-' || (s[i] >= '0' && s[i] <= '9')) {
            if (!json_number(s, n, &i))
                break;
        } else if (n - i >= 4 && memcmp(s + i, "true", 4) == 0)
            i += 4;
        else if (n - i >= 5 && memcmp(s + i, "false", 5) == 0)
            i += 5;
        else if (n - i >= 4 && memcmp(s + i, "null", 4) == 0)
            i += 4;
        else
            break;
        st = AFTER;
    }
    free(stack);
    return ok;
}

/* A string with a length prefix of lenbytes (2: str16, 4: str32); *s points into
 * the body. */
static int rd_str(ga_ctx *cx, ga_rd *r, int lenbytes, const unsigned char **s, uint32_t *len,
                  const char *field)
{
    uint32_t n;
    if (lenbytes == 2) {
        unsigned n16;
        TRY(rd_u16(cx, r, &n16, field));
        n = n16;
    } else
        TRY(rd_u32(cx, r, &n, field));
    TRY(rd_need(cx, r, n, field));
    if (!utf8_valid(r->p + r->i, n))
        FAIL("%s: %s is not valid UTF-8", r->what, field);
    *s = r->p + r->i;
    *len = n;
    r->i += n;
    return 0;
}

/* The field of nb bits (0 <= nb <= 32) at bit offset off of the bit string p
 * (spec 1: least-significant bit first).  Reads only the bytes that hold the
 * field's bits. */
static uint32_t bits_at(const unsigned char *p, uint64_t off, unsigned nb)
{
    uint64_t v = 0;
    const unsigned char *b;
    unsigned sh, nbytes;
    if (nb == 0)
        return 0;
    b = p + (off >> 3);
    sh = (unsigned)(off & 7);
    nbytes = (sh + nb + 7) >> 3;
    for (unsigned i = 0; i < nbytes; i++)
        v |= (uint64_t)b[i] << (8 * i);
    v >>= sh;
    if (nb < 32)
        v &= ((uint64_t)1 << nb) - 1;
    return (uint32_t)v;
}

/* A two's-complement field of nb bits (spec 3.5). */
static int64_t sbits_at(const unsigned char *p, uint64_t off, unsigned nb)
{
    uint32_t u = bits_at(p, off, nb);
    if (nb >= 1 && (u >> (nb - 1)) & 1u)
        return (int64_t)u - ((int64_t)1 << nb);
    return (int64_t)u;
}

/* Takes a bit string of nbits bits from the body: checks that its
 * ceil(nbits / 8) bytes are there and that its padding bits are zero. */
static int rd_bits(ga_ctx *cx, ga_rd *r, uint64_t nbits, const unsigned char **s,
                   const char *field)
{
    uint64_t nbytes = (nbits + 7) / 8;
    TRY(rd_need(cx, r, nbytes, field));
    *s = r->p + r->i;
    if (nbits & 7) {
        unsigned last = r->p[r->i + nbytes - 1];
        if (last >> (nbits & 7))
            FAIL("%s: nonzero padding bits after %s", r->what, field);
    }
    r->i += nbytes;
    return 0;
}

/* ------------------------------------------------------------------------ */
/* 2. CRC-32, Adler-32, inflate                                              */
/* ------------------------------------------------------------------------ */

static uint32_t crc32_of(const unsigned char *p, size_t n)
{
    uint32_t table[256];
    uint32_t c = 0xFFFFFFFFu;
    for (uint32_t i = 0; i < 256; i++) {
        uint32_t v = i;
        for (int k = 0; k < 8; k++)
            v = (v & 1) ? 0xEDB88320u ^ (v >> 1) : v >> 1;
        table[i] = v;
    }
    for (size_t i = 0; i < n; i++)
        c = table[(c ^ p[i]) & 0xFF] ^ (c >> 8);
    return c ^ 0xFFFFFFFFu;
}

static uint32_t adler32_of(const unsigned char *p, size_t n)
{
    uint32_t a = 1, b = 0;
    while (n > 0) {
        size_t k = n < 5552 ? n : 5552;   /* b stays below 2^32 over 5552 bytes */
        n -= k;
        while (k--) {
            a += *p++;
            b += a;
        }
        a %= 65521u;
        b %= 65521u;
    }
    return (b << 16) | a;
}

/* A canonical Huffman code (RFC 1951 3.2.2): count[len] codes of each length
 * and the symbols ordered by code. */
typedef struct {
    uint16_t count[16];
    uint16_t symbol[288];
} ga_huff;

typedef struct {
    const unsigned char *in;
    size_t inlen, inpos;
    uint32_t bitbuf;
    unsigned bitcnt;
    unsigned char *out;
    size_t outlen, outcap, outmax;
    const char *msg;          /* the first error, or NULL */
} ga_inflate;

static int inf_bits(ga_inflate *s, unsigned need, uint32_t *v)
{
    while (s->bitcnt < need) {
        if (s->inpos == s->inlen) {
            s->msg = "the zlib stream ends before its last block";
            return -1;
        }
        s->bitbuf |= (uint32_t)s->in[s->inpos++] << s->bitcnt;
        s->bitcnt += 8;
    }
    *v = need ? s->bitbuf & ((1u << need) - 1) : 0;
    s->bitbuf = need < 32 ? s->bitbuf >> need : 0;
    s->bitcnt -= need;
    return 0;
}

/* Builds h from lengths[0 .. n).  Returns the number of unused codes (0 for a
 * complete code) or -1 for an over-subscribed set. */
static int huff_build(ga_huff *h, const unsigned char *lengths, unsigned n)
{
    uint16_t offs[16];
    int left = 1;
    memset(h->count, 0, sizeof h->count);
    for (unsigned i = 0; i < n; i++)
        h->count[lengths[i]]++;
    if (h->count[0] == n)
        return 0;                 /* no codes: any decode from it fails */
    for (unsigned len = 1; len < 16; len++) {
        left <<= 1;
        left -= h->count[len];
        if (left < 0)
            return -1;
    }
    offs[1] = 0;
    for (unsigned len = 1; len < 15; len++)
        offs[len + 1] = (uint16_t)(offs[len] + h->count[len]);
    for (unsigned i = 0; i < n; i++)
        if (lengths[i] != 0)
            h->symbol[offs[lengths[i]]++] = (uint16_t)i;
    return left;
}

/* 1 when the code of lengths[0 .. n) is empty or complete, or is a single code of
 * length 1 (the incomplete set RFC 1951 allows for one distance code; zlib
 * accepts it for literal/length codes as well). */
static int huff_acceptable(const unsigned char *lengths, unsigned n, int left)
{
    unsigned used = 0, max = 0;
    if (left == 0)
        return 1;
    for (unsigned i = 0; i < n; i++)
        if (lengths[i]) {
            used++;
            if (lengths[i] > max)
                max = lengths[i];
        }
    return used == 0 || (used == 1 && max == 1);
}

static int inf_decode(ga_inflate *s, const ga_huff *h, unsigned *sym)
{
    int code = 0, first = 0, index = 0;
    for (unsigned len = 1; len < 16; len++) {
        uint32_t b;
        int count;
        if (inf_bits(s, 1, &b))
            return -1;
        code |= (int)b;
        count = h->count[len];
        if (code - count < first) {
            *sym = h->symbol[index + (code - first)];
            return 0;
        }
        index += count;
        first += count;
        first <<= 1;
        code <<= 1;
    }
    s->msg = "invalid Huffman code in the zlib stream";
    return -1;
}

static int inf_put(ga_inflate *s, unsigned char c)
{
    if (s->outlen == s->outcap) {
        size_t cap;
        unsigned char *p;
        if (s->outcap == s->outmax) {
            s->msg = "the zlib stream inflates to more than R bytes";
            return -1;
        }
        cap = s->outcap < s->outmax / 2 ? s->outcap * 2 : s->outmax;
        if (cap < 4096)
            cap = s->outmax < 4096 ? s->outmax : 4096;
        p = (unsigned char *)realloc(s->out, cap);
        if (p == NULL) {
            s->msg = "out of memory";
            return -1;
        }
        s->out = p;
        s->outcap = cap;
    }
    s->out[s->outlen++] = c;
    return 0;
}

static const uint16_t len_base[29] = {
    3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 15, 17, 19, 23, 27, 31,
    35, 43, 51, 59, 67, 83, 99, 115, 131, 163, 195, 227, 258};
static const uint16_t len_extra[29] = {
    0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2,
    3, 3, 3, 3, 4, 4, 4, 4, 5, 5, 5, 5, 0};
static const uint16_t dist_base[30] = {
    1, 2, 3, 4, 5, 7, 9, 13, 17, 25, 33, 49, 65, 97, 129, 193,
    257, 385, 513, 769, 1025, 1537, 2049, 3073, 4097, 6145, 8193, 12289, 16385, 24577};
static const uint16_t dist_extra[30] = {
    0, 0, 0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6,
    7, 7, 8, 8, 9, 9, 10, 10, 11, 11, 12, 12, 13, 13};

static int inf_codes(ga_inflate *s, const ga_huff *lencode, const ga_huff *distcode)
{
    for (;;) {
        unsigned sym;
        uint32_t extra;
        size_t len, dist;
        if (inf_decode(s, lencode, &sym))
            return -1;
        if (sym < 256) {
            if (inf_put(s, (unsigned char)sym))
                return -1;
            continue;
        }
        if (sym == 256)
            return 0;
        sym -= 257;
        if (sym >= 29) {
            s->msg = "invalid length code in the zlib stream";
            return -1;
        }
        if (inf_bits(s, len_extra[sym], &extra))
            return -1;
        len = len_base[sym] + extra;
        if (inf_decode(s, distcode, &sym))
            return -1;
        if (sym >= 30) {
            s->msg = "invalid distance code in the zlib stream";
            return -1;
        }
        if (inf_bits(s, dist_extra[sym], &extra))
            return -1;
        dist = dist_base[sym] + extra;
        if (dist > s->outlen) {
            s->msg = "a distance in the zlib stream reaches before its start";
            return -1;
        }
        while (len--)
            if (inf_put(s, s->out[s->outlen - dist]))
                return -1;
    }
}

static int inf_stored(ga_inflate *s)
{
    unsigned len, nlen;
    s->bitbuf = 0;                /* to the next byte boundary */
    s->bitcnt = 0;
    if (s->inlen - s->inpos < 4) {
        s->msg = "the zlib stream ends inside a stored block header";
        return -1;
    }
    len = le16(s->in + s->inpos);
    nlen = le16(s->in + s->inpos + 2);
    s->inpos += 4;
    if (len != (~nlen & 0xFFFFu)) {
        s->msg = "a stored block of the zlib stream has LEN != ~NLEN";
        return -1;
    }
    if (s->inlen - s->inpos < len) {
        s->msg = "the zlib stream ends inside a stored block";
        return -1;
    }
    while (len--)
        if (inf_put(s, s->in[s->inpos++]))
            return -1;
    return 0;
}

static int inf_fixed(ga_inflate *s)
{
    ga_huff lencode, distcode;
    unsigned char l[288];
    unsigned i;
    for (i = 0; i < 144; i++) l[i] = 8;
    for (; i < 256; i++) l[i] = 9;
    for (; i < 280; i++) l[i] = 7;
    for (; i < 288; i++) l[i] = 8;
    huff_build(&lencode, l, 288);
    for (i = 0; i < 30; i++) l[i] = 5;
    huff_build(&distcode, l, 30);   /* 30 of the 32 five-bit codes: 30 and 31 are invalid */
    return inf_codes(s, &lencode, &distcode);
}

static int inf_dynamic(ga_inflate *s)
{
    static const unsigned char order[19] = {16, 17, 18, 0, 8, 7, 9, 6, 10, 5, 11, 4, 12, 3, 13,
                                            2, 14, 1, 15};
    unsigned char lengths[320];
    ga_huff lencode, distcode;
    uint32_t nlen, ndist, ncode, v;
    unsigned idx;
    int left;
    if (inf_bits(s, 5, &nlen) || inf_bits(s, 5, &ndist) || inf_bits(s, 4, &ncode))
        return -1;
    nlen += 257;
    ndist += 1;
    ncode += 4;
    if (nlen > 286 || ndist > 30) {
        s->msg = "too many length or distance codes in the zlib stream";
        return -1;
    }
    memset(lengths, 0, sizeof lengths);
    for (idx = 0; idx < ncode; idx++) {
        if (inf_bits(s, 3, &v))
            return -1;
        lengths[order[idx]] = (unsigned char)v;
    }
    left = huff_build(&lencode, lengths, 19);
    if (left != 0) {
        s->msg = "invalid code-length code in the zlib stream";
        return -1;
    }
    idx = 0;
    while (idx < nlen + ndist) {
        unsigned sym, len = 0, rep;
        if (inf_decode(s, &lencode, &sym))
            return -1;
        if (sym < 16) {
            lengths[idx++] = (unsigned char)sym;
            continue;
        }
        if (sym == 16) {
            if (idx == 0) {
                s->msg = "a repeat with no previous length in the zlib stream";
                return -1;
            }
            len = lengths[idx - 1];
            if (inf_bits(s, 2, &v))
                return -1;
            rep = 3 + v;
        } else if (sym == 17) {
            if (inf_bits(s, 3, &v))
                return -1;
            rep = 3 + v;
        } else {
            if (inf_bits(s, 7, &v))
                return -1;
            rep = 11 + v;
        }
        if (idx + rep > nlen + ndist) {
            s->msg = "too many code lengths in the zlib stream";
            return -1;
        }
        while (rep--)
            lengths[idx++] = (unsigned char)len;
    }
    if (lengths[256] == 0) {
        s->msg = "a block of the zlib stream has no end-of-block code";
        return -1;
    }
    left = huff_build(&lencode, lengths, nlen);
    if (left < 0 || !huff_acceptable(lengths, nlen, left)) {
        s->msg = "invalid literal/length code in the zlib stream";
        return -1;
    }
    left = huff_build(&distcode, lengths + nlen, ndist);
    if (left < 0 || !huff_acceptable(lengths + nlen, ndist, left)) {
        s->msg = "invalid distance code set in the zlib stream";
        return -1;
    }
    return inf_codes(s, &lencode, &distcode);
}

/* Inflates the RFC 1950 stream in[0 .. inlen) into a new buffer of exactly r
 * bytes (*out; NULL when r is 0).  The stream must end, with its Adler-32,
 * exactly at inlen. */
static int zlib_inflate(ga_ctx *cx, const unsigned char *in, size_t inlen, size_t r,
                        unsigned char **out)
{
    ga_inflate s;
    uint32_t last, type;
    *out = NULL;
    if (inlen < 6)
        FAIL("the zlib stream of %zu bytes is too short", inlen);
    if ((in[0] & 0x0F) != 8 || (in[0] >> 4) > 7)
        FAIL("the zlib stream is not deflate with a window of at most 32 KiB (CMF 0x%02x)", in[0]);
    if (((unsigned)in[0] * 256u + in[1]) % 31u != 0)
        FAIL("the zlib stream header check fails (FCHECK)");
    if (in[1] & 0x20)
        FAIL("the zlib stream asks for a preset dictionary");
    memset(&s, 0, sizeof s);
    s.in = in;
    s.inlen = inlen;
    s.inpos = 2;
    s.outmax = r;
    do {
        if (inf_bits(&s, 1, &last) || inf_bits(&s, 2, &type))
            break;
        if (type == 0) {
            if (inf_stored(&s))
                break;
        } else if (type == 1) {
            if (inf_fixed(&s))
                break;
        } else if (type == 2) {
            if (inf_dynamic(&s))
                break;
        } else {
            s.msg = "a block of the zlib stream has type 3";
            break;
        }
    } while (!last);
    if (s.msg == NULL) {
        if (s.inlen - s.inpos < 4)
            s.msg = "the zlib stream ends before its Adler-32";
        else if (s.inlen - s.inpos > 4)
            s.msg = "bytes follow the zlib stream inside the stored payload";
        else if (s.outlen != r) {
            free(s.out);
            FAIL("the zlib stream inflates to %zu bytes, not R = %zu", s.outlen, r);
        } else {
            const unsigned char *a = s.in + s.inpos;     /* big-endian (RFC 1950) */
            uint32_t stored = ((uint32_t)a[0] << 24) | ((uint32_t)a[1] << 16) |
                              ((uint32_t)a[2] << 8) | a[3];
            if (stored != adler32_of(s.out, s.outlen))
                s.msg = "the Adler-32 of the zlib stream does not match";
        }
    }
    if (s.msg != NULL) {
        free(s.out);
        FAIL("%s", s.msg);
    }
    *out = s.out;
    return 0;
}

/* ------------------------------------------------------------------------ */
/* 3. the metric exponential (spec 5)                                        */
/* ------------------------------------------------------------------------ */

typedef struct {
    double beta, gamma;
    int side;              /* 0 left-invariant, 1 right-invariant */
    int axis;              /* d: 0 x, 1 y, 2 z */
    double iperp;          /* I_perp */
    double k;              /* 1 / I_d - 1 / I_perp */
} ga_metric;

static void qmul(const double a[4], const double b[4], double o[4])
{
    double w = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3];
    double x = a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2];
    double y = a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1];
    double z = a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0];
    o[0] = w;
    o[1] = x;
    o[2] = y;
    o[3] = z;
}

/* expq(x) of spec 5. */
static void expq(double x0, double x1, double x2, double o[4])
{
    double th = sqrt(x0 * x0 + x1 * x1 + x2 * x2), s, c;
    if (th < 1e-3) {
        double t2 = th * th, t4 = t2 * t2;
        s = 0.5 - t2 / 48.0 + t4 / 3840.0;
        c = 1.0 - t2 / 8.0 + t4 / 384.0;
    } else if (th < 0.5) {
        /* sin(th/2)/th and cos(th/2) by their Taylor series to th^12: within 1e-17 of the
           exact values below 0.5 rad (spec 7 allows 1e-6), without libm's sin and cos */
        double t2 = th * th;
        s = 0.5 + t2 * (-1.0 / 48.0 + t2 * (1.0 / 3840.0 + t2 * (-1.0 / 645120.0 + t2 * (1.0 / 185794560.0
            + t2 * (-1.0 / 81749606400.0 + t2 * (1.0 / 51011754393600.0))))));
        c = 1.0 + t2 * (-1.0 / 8.0 + t2 * (1.0 / 384.0 + t2 * (-1.0 / 46080.0 + t2 * (1.0 / 10321920.0
            + t2 * (-1.0 / 3715891200.0 + t2 * (1.0 / 1961990553600.0))))));
    } else {
        s = sin(th / 2.0) / th;
        c = cos(th / 2.0);
    }
    o[0] = c;
    o[1] = s * x0;
    o[2] = s * x1;
    o[3] = s * x2;
}

static void metric_init(ga_metric *m, double beta, double gamma, int side)
{
    double id;
    m->beta = beta;
    m->gamma = gamma;
    m->side = side;
    if (beta == gamma) {
        m->axis = 0;
        m->iperp = beta;
        id = 1.0;
    } else if (gamma == 1.0) {
        m->axis = 1;
        m->iperp = 1.0;
        id = beta;
    } else {
        m->axis = 2;
        m->iperp = 1.0;
        id = gamma;
    }
    m->k = 1.0 / id - 1.0 / m->iperp;
}

/* G(u): the geodesic from the identity at time 1 with body velocity u. */
static void geo_g(const ga_metric *m, double u0, double u1, double u2, double o[4])
{
    double M[3], A[4], B[4], e[3] = {0.0, 0.0, 0.0};
    M[0] = u0;
    M[1] = m->beta * u1;
    M[2] = m->gamma * u2;
    expq(M[0] / m->iperp, M[1] / m->iperp, M[2] / m->iperp, A);
    if (m->k == 0.0) {
        /* w = 0: B = expq(0) = (1, 0, 0, 0) and A (x) B = A (up to the sign of a zero) */
        memcpy(o, A, sizeof A);
        return;
    }
    e[m->axis] = m->k * M[m->axis];
    expq(e[0], e[1], e[2], B);
    qmul(A, B, o);
}

/* EXP(p, v) of spec 5. */
static void geo_exp(const ga_metric *m, const double p[4], double v0, double v1, double v2,
                    double o[4])
{
    double g[4];
    if (m->side == 0) {
        geo_g(m, v0, v1, v2, g);
        qmul(p, g, o);
    } else {
        geo_g(m, -v0, -v1, -v2, g);
        g[1] = -g[1];
        g[2] = -g[2];
        g[3] = -g[3];
        qmul(g, p, o);
    }
}

static double qnorm(const double q[4])
{
    return sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
}

static void qdiv(double q[4], double n)
{
    q[0] /= n;
    q[1] /= n;
    q[2] /= n;
    q[3] /= n;
}

/* ------------------------------------------------------------------------ */
/* 4. the clip and its parser                                                */
/* ------------------------------------------------------------------------ */

typedef struct {
    uint32_t n;            /* segments */
    uint32_t dmin;
    uint32_t *f;           /* key frames f_0 .. f_n, or NULL when dbits == 0 (f_k = k dmin) */
    uint32_t *look;        /* look[x >> shift]: the segment holding frame x >> shift << shift */
    unsigned shift;
} ga_list;

typedef struct {
    uint64_t off;          /* bit offset of the block's first segment fields */
    uint8_t w[3];          /* the widths w_x, w_y, w_z */
    uint8_t wsum;
} ga_block;

typedef struct {
    const ga_list *list;   /* NULL: the rotation is c at every time */
    double c[4];           /* the value of a mode-0 or mode-2 track */
    double *keys;          /* 8 doubles per key k: q_k (4), v_k / (f_{k+1} - f_k) (3; 0 at k = n)
                              and f_k, so that a sample reads one 64-byte line */
    ga_block *blocks;      /* ceil(n / 16) velocity blocks */
    const unsigned char *bits;   /* the track's bit string (in the clip's payload) */
    double vstep;
} ga_rot;

typedef struct {
    const ga_list *list;   /* NULL: the vector is c at every time */
    double c[3];
    const unsigned char *bits;
    unsigned b[3], bsum;
    double step, base[3];
} ga_vec;

typedef struct {
    const unsigned char *name;   /* into the payload */
    uint32_t len;
    int32_t parent;
    double rest[10];
} ga_joint;

struct geoanim_clip {
    unsigned char *payload;       /* the payload after decompression; its bit strings
                                     are read while sampling */
    size_t plen;
    unsigned minor;
    double fps;
    uint32_t F, J;
    int has_scale, source;
    char *source_name;
    uint32_t source_len;
    char *anim_name;              /* the entry's name in a version-2.0 file, else "" */
    size_t anim_len;
    char *names;                  /* J NUL-terminated names */
    size_t *name_off;
    ga_joint *joints;
    ga_metric *metric;
    uint32_t L;
    ga_list *lists;
    ga_rot *rot;
    ga_vec *tran, *scal;
};

enum { S_HEAD, S_SKEL, S_METR, S_KEYS, S_ROTS, S_TRAN, S_SCAL, S_XTRA, S_KNOWN };
static const char *const known_tags[S_KNOWN] = {"HEAD", "SKEL", "METR", "KEYS",
                                                "ROTS", "TRAN", "SCAL", "XTRA"};
static const int known_required[S_KNOWN] = {1, 1, 1, 1, 1, 1, 1, 0};

typedef struct {
    int present;
    const unsigned char *body;
    uint64_t len;
} ga_sec;

/* |v| <= 1e12 for every component (rest translations, rest scales, End Site offsets) */
static int in_range(const double *v, int n)
{
    for (int i = 0; i < n; i++)
        if (!(fabs(v[i]) <= 1e12))
            return 0;
    return 1;
}

static int finite_all(const double *v, int n)
{
    for (int i = 0; i < n; i++)
        if (!isfinite(v[i]))
            return 0;
    return 1;
}

static int parse_head(ga_ctx *cx, geoanim_clip *c, const ga_sec *s)
{
    ga_rd r = {s->body, s->len, 0, "HEAD"};
    uint32_t F, J, nlen;
    unsigned flags, source;
    const unsigned char *name;
    TRY(rd_f64(cx, &r, &c->fps, "fps"));
    if (!isfinite(c->fps) || !(c->fps > 0))
        FAIL("HEAD: fps %.17g is not finite and > 0", c->fps);
    TRY(rd_u32(cx, &r, &F, "F"));
    if (F < 1 || F > (1u << 28))
        FAIL("HEAD: frame count F = %lu is outside [1, 2^28]", (unsigned long)F);
    TRY(rd_u32(cx, &r, &J, "J"));
    if (J < 1 || J > 65536)
        FAIL("HEAD: joint count J = %lu is outside [1, 65536]", (unsigned long)J);
    TRY(rd_u8(cx, &r, &flags, "flags"));
    if (flags & ~1u)
        FAIL("HEAD: flags 0x%02x have bits other than bit 0", flags);
    TRY(rd_u8(cx, &r, &source, "source format"));
    if (source > 4)
        FAIL("HEAD: source format %u is above 4", source);
    TRY(rd_str(cx, &r, 4, &name, &nlen, "the source animation name"));
    TRY(rd_end(cx, &r));
    c->F = F;
    c->J = J;
    c->has_scale = (int)(flags & 1u);
    c->source = (int)source;
    c->source_name = (char *)malloc((size_t)nlen + 1);
    if (c->source_name == NULL)
        FAIL("out of memory");
    memcpy(c->source_name, name, nlen);
    c->source_name[nlen] = '\0';
    c->source_len = nlen;
    return 0;
}

static int name_cmp(const void *a, const void *b)
{
    const ga_joint *x = *(const ga_joint *const *)a, *y = *(const ga_joint *const *)b;
    if (x->len != y->len)
        return x->len < y->len ? -1 : 1;
    return x->len ? memcmp(x->name, y->name, x->len) : 0;
}

/* An offset of SKEL (spec 3.2): 3 x f64 with decimals 255, else 3 x i32 n with
 * the value n / 10^decimals. */
static int rd_offset(ga_ctx *cx, ga_rd *r, unsigned decimals, double v[3], const char *field)
{
    static const double pow10[10] = {1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9};
    for (int i = 0; i < 3; i++) {
        if (decimals == 255)
            TRY(rd_f64(cx, r, &v[i], field));
        else {
            uint32_t u;
            int64_t n;
            TRY(rd_u32(cx, r, &u, field));
            n = u >= 0x80000000u ? (int64_t)u - ((int64_t)1 << 32) : (int64_t)u;
            v[i] = (double)n / pow10[decimals];
        }
    }
    return 0;
}

static int parse_skel(ga_ctx *cx, geoanim_clip *c, const ga_sec *s)
{
    ga_rd r = {s->body, s->len, 0, "SKEL"};
    unsigned skflags, decimals;
    uint32_t J = c->J;
    size_t total = 0;
    const ga_joint **sorted;
    TRY(rd_u8(cx, &r, &skflags, "the skeleton flags"));
    if (skflags & ~3u)
        FAIL("SKEL: skeleton flags 0x%02x have bits other than bits 0 and 1", skflags);
    TRY(rd_u8(cx, &r, &decimals, "decimals"));
    if (decimals > 9 && decimals != 255)
        FAIL("SKEL: decimals %u is not 0 to 9 or 255", decimals);
    /* a joint record has at least 2 + 4 + 1 bytes and its rest translation */
    if (rd_left(&r) / (decimals == 255 ? 31 : 19) < J)
        FAIL("SKEL: a body of %llu bytes cannot hold %lu joint records",
             (unsigned long long)s->len, (unsigned long)J);
    c->joints = (ga_joint *)calloc(J, sizeof *c->joints);
    if (c->joints == NULL)
        FAIL("out of memory");
    for (uint32_t j = 0; j < J; j++) {
        ga_joint *jt = &c->joints[j];
        uint32_t parent;
        unsigned flags;
        TRY(rd_str(cx, &r, 2, &jt->name, &jt->len, "a joint name"));
        TRY(rd_u32(cx, &r, &parent, "a parent index"));
        jt->parent = (int32_t)parent;
        if (parent == 0xFFFFFFFFu)
            jt->parent = -1;
        else if (parent >= j)
            FAIL("SKEL: joint %lu has parent %ld, outside [-1, %lu)", (unsigned long)j,
                 parent > 0x7FFFFFFFu ? -(long)(0xFFFFFFFFu - parent) - 1 : (long)parent,
                 (unsigned long)j);
        TRY(rd_u8(cx, &r, &flags, "joint flags"));
        TRY(rd_offset(cx, &r, decimals, jt->rest, "a rest translation"));
        if (flags & 64u) {
            jt->rest[3] = 1.0;
            jt->rest[4] = jt->rest[5] = jt->rest[6] = 0.0;
        } else {
            double nrm;
            for (int i = 3; i < 7; i++)
                TRY(rd_f64(cx, &r, &jt->rest[i], "a rest rotation"));
            if (!finite_all(jt->rest + 3, 4))
                FAIL("SKEL: joint %lu has a rest rotation that is not finite", (unsigned long)j);
            nrm = qnorm(jt->rest + 3);
            if (!(nrm > 0.5 && nrm < 2.0))
                FAIL("SKEL: joint %lu has a rest rotation of norm %.17g, outside (0.5, 2)",
                     (unsigned long)j, nrm);
            qdiv(jt->rest + 3, nrm);
        }
        if (flags & 128u)
            jt->rest[7] = jt->rest[8] = jt->rest[9] = 1.0;
        else
            for (int i = 7; i < 10; i++)
                TRY(rd_f64(cx, &r, &jt->rest[i], "a rest scale"));
        if (!finite_all(jt->rest, 3) || !finite_all(jt->rest + 7, 3))
            FAIL("SKEL: joint %lu has a rest translation or scale that is not finite",
                 (unsigned long)j);
        if (!in_range(jt->rest, 3) || !in_range(jt->rest + 7, 3))
            FAIL("SKEL: joint %lu has a rest translation or scale beyond 1e12", (unsigned long)j);
        if (flags & 8u) {
            double es[3];
            TRY(rd_offset(cx, &r, decimals, es, "an End Site offset"));
            if (!finite_all(es, 3))
                FAIL("SKEL: joint %lu has an End Site offset that is not finite",
                     (unsigned long)j);
            if (!in_range(es, 3))
                FAIL("SKEL: joint %lu has an End Site offset beyond 1e12", (unsigned long)j);
        }
        if (flags & 16u) {
            uint32_t node;
            TRY(rd_u32(cx, &r, &node, "a glTF node index"));
        }
        if (flags & 32u) {
            unsigned nch;
            TRY(rd_u8(cx, &r, &nch, "a BVH channel count"));
            for (unsigned i = 0; i < nch; i++) {
                unsigned code;
                TRY(rd_u8(cx, &r, &code, "a BVH channel code"));
                if (code == 255) {
                    const unsigned char *ch;
                    uint32_t chlen;
                    TRY(rd_str(cx, &r, 2, &ch, &chlen, "a BVH channel name"));
                } else if (code > 5)
                    FAIL("SKEL: joint %lu has BVH channel code %u, not 0 to 5 or 255",
                         (unsigned long)j, code);
            }
        }
        total += (size_t)jt->len + 1;
    }
    TRY(rd_end(cx, &r));

    sorted = (const ga_joint **)malloc((size_t)J * sizeof *sorted);
    if (sorted == NULL)
        FAIL("out of memory");
    for (uint32_t j = 0; j < J; j++)
        sorted[j] = &c->joints[j];
    qsort(sorted, J, sizeof *sorted, name_cmp);
    for (uint32_t j = 1; j < J; j++)
        if (name_cmp(&sorted[j - 1], &sorted[j]) == 0) {
            unsigned long a = (unsigned long)(sorted[j - 1] - c->joints);
            unsigned long b = (unsigned long)(sorted[j] - c->joints);
            free(sorted);
            FAIL("SKEL: joints %lu and %lu have the same name", a < b ? a : b, a < b ? b : a);
        }
    free(sorted);

    c->names = (char *)malloc(total);
    c->name_off = (size_t *)malloc((size_t)J * sizeof *c->name_off);
    if (c->names == NULL || c->name_off == NULL)
        FAIL("out of memory");
    total = 0;
    for (uint32_t j = 0; j < J; j++) {
        c->name_off[j] = total;
        memcpy(c->names + total, c->joints[j].name, c->joints[j].len);
        total += c->joints[j].len;
        c->names[total++] = '\0';
    }
    return 0;
}

static int parse_metr(ga_ctx *cx, geoanim_clip *c, const ga_sec *s)
{
    ga_rd r = {s->body, s->len, 0, "METR"};
    if (s->len != (uint64_t)c->J * 17)
        FAIL("METR: body of %llu bytes, not 17 J = %llu", (unsigned long long)s->len,
             (unsigned long long)c->J * 17);
    c->metric = (ga_metric *)calloc(c->J, sizeof *c->metric);
    if (c->metric == NULL)
        FAIL("out of memory");
    for (uint32_t j = 0; j < c->J; j++) {
        double beta, gamma;
        unsigned side;
        TRY(rd_f64(cx, &r, &beta, "beta"));
        TRY(rd_f64(cx, &r, &gamma, "gamma"));
        TRY(rd_u8(cx, &r, &side, "side"));
        if (!(beta >= 1e-6 && beta <= 1e6) || !(gamma >= 1e-6 && gamma <= 1e6))
            FAIL("METR: joint %lu has beta %.17g, gamma %.17g: not both in [1e-6, 1e6]",
                 (unsigned long)j, beta, gamma);
        if (!(beta == gamma || gamma == 1.0 || beta == 1.0))
            FAIL("METR: joint %lu has beta %.17g, gamma %.17g: not a symmetric top "
                 "(beta == gamma, gamma == 1 or beta == 1)", (unsigned long)j, beta, gamma);
        if (side > 1)
            FAIL("METR: joint %lu has side %u, not 0 or 1", (unsigned long)j, side);
        metric_init(&c->metric[j], beta, gamma, (int)side);
    }
    return rd_end(cx, &r);
}

/* A table that starts the segment search near its end: one entry per 2^shift frames, about
 * one per segment (so the scan after it takes a step or two on average). */
static int build_lookup(ga_ctx *cx, ga_list *kl, uint64_t last)
{
    unsigned shift = 0;
    uint64_t m;
    uint32_t k = 0;
    /* one entry per frame while that is at most 64 per segment; else coarser */
    while (shift < 31 && (last >> shift) > 64 * (uint64_t)kl->n)
        shift++;
    m = (last >> shift) + 1;
    kl->shift = shift;
    kl->look = (uint32_t *)malloc((size_t)m * sizeof *kl->look);
    if (kl->look == NULL)
        FAIL("out of memory");
    for (uint64_t b = 0; b < m; b++) {
        uint64_t x = b << shift;
        while (k < kl->n && kl->f[k + 1] <= x)
            k++;
        kl->look[b] = k;          /* n at the last frame */
    }
    return 0;
}

static int parse_keys(ga_ctx *cx, geoanim_clip *c, const ga_sec *s)
{
    ga_rd r = {s->body, s->len, 0, "KEYS"};
    uint32_t L;
    const uint64_t last = (uint64_t)c->F - 1;
    TRY(rd_u32(cx, &r, &L, "the key list count"));
    if ((uint64_t)L > 3 * (uint64_t)c->J)
        FAIL("KEYS: %lu key lists, more than 3 J = %llu", (unsigned long)L,
             3 * (unsigned long long)c->J);
    if (c->F == 1 && L != 0)
        FAIL("KEYS: %lu key lists in a clip of one frame (L must be 0)", (unsigned long)L);
    if (rd_left(&r) / 9 < L)
        FAIL("KEYS: a body of %llu bytes cannot hold %lu key lists",
             (unsigned long long)s->len, (unsigned long)L);
    c->L = L;
    if (L == 0)
        return rd_end(cx, &r);
    c->lists = (ga_list *)calloc(L, sizeof *c->lists);
    if (c->lists == NULL)
        FAIL("out of memory");
    uint64_t total = 0;
    for (uint32_t i = 0; i < L; i++) {
        ga_list *kl = &c->lists[i];
        uint32_t n, dmin;
        unsigned dbits;
        const unsigned char *bits;
        TRY(rd_u32(cx, &r, &n, "a segment count"));
        total += n;
        if (total > ((uint64_t)1 << 24))
            FAIL("KEYS: more than 2^24 segments in all");
        if (n < 1 || n > last)
            FAIL("KEYS: list %lu has %lu segments, outside [1, F - 1 = %llu]", (unsigned long)i,
                 (unsigned long)n, (unsigned long long)last);
        TRY(rd_u32(cx, &r, &dmin, "dmin"));
        if (dmin < 1)
            FAIL("KEYS: list %lu has dmin 0", (unsigned long)i);
        TRY(rd_u8(cx, &r, &dbits, "dbits"));
        if (dbits > 28)
            FAIL("KEYS: list %lu has dbits %u, above 28", (unsigned long)i, dbits);
        TRY(rd_bits(cx, &r, (uint64_t)n * dbits, &bits, "the frame codes"));
        kl->n = n;
        kl->dmin = dmin;
        if (dbits == 0) {
            if ((uint64_t)n * dmin != last)
                FAIL("KEYS: list %lu ends at frame %llu, not F - 1 = %llu", (unsigned long)i,
                     (unsigned long long)n * dmin, (unsigned long long)last);
        } else {
            uint64_t f = 0;
            kl->f = (uint32_t *)malloc(((size_t)n + 1) * sizeof *kl->f);
            if (kl->f == NULL)
                FAIL("out of memory");
            kl->f[0] = 0;
            for (uint32_t k = 0; k < n; k++) {
                f += (uint64_t)dmin + bits_at(bits, (uint64_t)k * dbits, dbits);
                if (f > last)
                    FAIL("KEYS: list %lu passes F - 1 = %llu at key %lu", (unsigned long)i,
                         (unsigned long long)last, (unsigned long)k + 1);
                kl->f[k + 1] = (uint32_t)f;
            }
            if (f != last)
                FAIL("KEYS: list %lu ends at frame %llu, not F - 1 = %llu", (unsigned long)i,
                     (unsigned long long)f, (unsigned long long)last);
            TRY(build_lookup(cx, kl, last));
        }
    }
    return rd_end(cx, &r);
}

/* The J track modes of ROTS, TRAN or SCAL: 0 constant, 1 keyed, 2 rest. */
static int rd_modes(ga_ctx *cx, ga_rd *r, uint32_t J, const unsigned char **modes)
{
    TRY(rd_need(cx, r, J, "the track modes"));
    *modes = r->p + r->i;
    for (uint32_t j = 0; j < J; j++)
        if ((*modes)[j] > 2)
            FAIL("%s: joint %lu has track mode %u, not 0, 1 or 2", r->what, (unsigned long)j,
                 (*modes)[j]);
    r->i += J;
    return 0;
}

static int rd_list(ga_ctx *cx, const geoanim_clip *c, ga_rd *r, uint32_t j,
                   const ga_list **kl)
{
    uint32_t li;
    TRY(rd_u32(cx, r, &li, "a track's key list index"));
    if (li >= c->L)
        FAIL("%s: joint %lu uses key list %lu, but KEYS has %lu", r->what, (unsigned long)j,
             (unsigned long)li, (unsigned long)c->L);
    *kl = &c->lists[li];
    return 0;
}

/* A quaternion from its largest component's index i (2 bits at bit 0 of bits) and
 * the codes of the other three (qbits each, from bit 2): spec 3.5. */
static void first_key(const unsigned char *bits, unsigned qbits, double q[4])
{
    const double N = (double)((1u << qbits) - 1u);
    double other[3], sq;
    unsigned i0 = bits_at(bits, 0, 2);
    int o = 0;
    for (int i = 0; i < 3; i++) {
        double code = (double)bits_at(bits, 2 + (uint64_t)i * qbits, qbits);
        other[i] = (2.0 * code / N - 1.0) / sqrt(2.0);
    }
    sq = 1.0 - other[0] * other[0] - other[1] * other[1] - other[2] * other[2];
    for (unsigned i = 0; i < 4; i++)
        q[i] = i == i0 ? sqrt(sq > 0.0 ? sq : 0.0) : other[o++];
    qdiv(q, qnorm(q));
}

static int rd_qbits(ga_ctx *cx, ga_rd *r, uint32_t j, unsigned *qbits)
{
    TRY(rd_u8(cx, r, qbits, "qbits"));
    if (*qbits < 4 || *qbits > 31)
        FAIL("ROTS: joint %lu has qbits %u, outside [4, 31]", (unsigned long)j, *qbits);
    return 0;
}

/* The keyed rotation track of joint j: its header, its bit string (the first key
 * and the velocity blocks) and its keys. */
static int rd_rot_track(ga_ctx *cx, geoanim_clip *c, ga_rd *r, uint32_t j)
{
    ga_rot *t = &c->rot[j];
    const ga_list *kl;
    const ga_metric *m = &c->metric[j];
    unsigned qbits;
    uint64_t nbits, avail, nblocks;
    const unsigned char *bits;
    TRY(rd_list(cx, c, r, j, &kl));
    TRY(rd_qbits(cx, r, j, &qbits));
    TRY(rd_f32(cx, r, &t->vstep, "vstep"));
    if (!isfinite(t->vstep) || !(t->vstep > 0))
        FAIL("ROTS: joint %lu has vstep %.9g, not finite and > 0", (unsigned long)j, t->vstep);
    bits = r->p + r->i;
    avail = 8 * rd_left(r);
    nbits = 2 + 3 * (uint64_t)qbits;
    nblocks = ((uint64_t)kl->n + 15) / 16;
    /* each block takes 15 bits at least */
    if (nbits + 15 * nblocks > avail)
        FAIL("ROTS: body ends inside the bit string of joint %lu's rotation track",
             (unsigned long)j);
    t->blocks = (ga_block *)malloc((size_t)nblocks * sizeof *t->blocks);
    t->keys = (double *)calloc(((size_t)kl->n + 1) * 8, sizeof *t->keys);
    if (t->blocks == NULL || t->keys == NULL)
        FAIL("out of memory");
    for (uint64_t b = 0; b < nblocks; b++) {
        ga_block *bl = &t->blocks[b];
        uint64_t cnt = (uint64_t)kl->n - 16 * b < 16 ? (uint64_t)kl->n - 16 * b : 16;
        if (avail - nbits < 15)
            FAIL("ROTS: body ends inside the bit string of joint %lu's rotation track",
                 (unsigned long)j);
        for (int i = 0; i < 3; i++)
            bl->w[i] = (uint8_t)bits_at(bits, nbits + 5 * (uint64_t)i, 5);
        nbits += 15;
        bl->off = nbits;
        bl->wsum = (uint8_t)(bl->w[0] + bl->w[1] + bl->w[2]);
        if (bl->wsum != 0 && (avail - nbits) / bl->wsum < cnt)
            FAIL("ROTS: body ends inside the bit string of joint %lu's rotation track",
                 (unsigned long)j);
        nbits += cnt * bl->wsum;
    }
    if ((nbits & 7) && (bits[nbits / 8] >> (nbits & 7)))
        FAIL("ROTS: nonzero padding bits after joint %lu's rotation track", (unsigned long)j);
    r->i += (nbits + 7) / 8;
    t->bits = bits;
    t->list = kl;

    first_key(bits, qbits, t->keys);
    for (uint32_t k = 0; k < kl->n; k++) {
        const ga_block *bl = &t->blocks[k / 16];
        uint64_t off = bl->off + (uint64_t)(k % 16) * bl->wsum;
        double v[3], e[4];
        for (int i = 0; i < 3; i++) {
            v[i] = t->vstep * (double)sbits_at(bits, off, bl->w[i]);
            off += bl->w[i];
        }
        geo_exp(m, t->keys + 8 * (size_t)k, v[0], v[1], v[2], e);
        qdiv(e, qnorm(e));
        {
            double fk = kl->f ? (double)kl->f[k] : (double)k * (double)kl->dmin;
            double fk1 = kl->f ? (double)kl->f[k + 1] : (double)(k + 1) * (double)kl->dmin;
            double *kv = t->keys + 8 * (size_t)k;
            kv[4] = v[0] / (fk1 - fk);
            kv[5] = v[1] / (fk1 - fk);
            kv[6] = v[2] / (fk1 - fk);
            kv[7] = fk;
        }
        memcpy(t->keys + 8 * ((size_t)k + 1), e, sizeof e);
    }
    return 0;
}

static int parse_rots(ga_ctx *cx, geoanim_clip *c, const ga_sec *s)
{
    ga_rd r = {s->body, s->len, 0, "ROTS"};
    const unsigned char *modes;
    TRY(rd_modes(cx, &r, c->J, &modes));
    c->rot = (ga_rot *)calloc(c->J, sizeof *c->rot);
    if (c->rot == NULL)
        FAIL("out of memory");
    for (uint32_t j = 0; j < c->J; j++) {
        ga_rot *t = &c->rot[j];
        unsigned qbits;
        const unsigned char *bits;
        if (modes[j] == 2)
            memcpy(t->c, c->joints[j].rest + 3, sizeof t->c);
        if (modes[j] != 0)
            continue;
        TRY(rd_qbits(cx, &r, j, &qbits));
        TRY(rd_bits(cx, &r, 2 + 3 * (uint64_t)qbits, &bits, "a constant rotation"));
        first_key(bits, qbits, t->c);
    }
    for (uint32_t j = 0; j < c->J; j++)
        if (modes[j] == 1)
            TRY(rd_rot_track(cx, c, &r, j));
    return rd_end(cx, &r);
}

/* TRAN or SCAL; rest is the index in a joint's rest values of the ones a mode-2
 * track takes (0: translation, 7: scale). */
static int parse_vecs(ga_ctx *cx, geoanim_clip *c, const ga_sec *s, const char *what, int rest,
                      ga_vec **out)
{
    ga_rd r = {s->body, s->len, 0, what};
    const unsigned char *modes;
    ga_vec *v;
    TRY(rd_modes(cx, &r, c->J, &modes));
    v = *out = (ga_vec *)calloc(c->J, sizeof **out);
    if (v == NULL)
        FAIL("out of memory");
    for (uint32_t j = 0; j < c->J; j++) {
        if (modes[j] == 2)
            memcpy(v[j].c, c->joints[j].rest + rest, sizeof v[j].c);
        if (modes[j] != 0)
            continue;
        for (int i = 0; i < 3; i++)
            TRY(rd_f64(cx, &r, &v[j].c[i], "a constant value"));
        if (!finite_all(v[j].c, 3))
            FAIL("%s: joint %lu has a constant value that is not finite", what, (unsigned long)j);
    }
    for (uint32_t j = 0; j < c->J; j++) {
        ga_vec *t = &v[j];
        const ga_list *kl;
        if (modes[j] != 1)
            continue;
        TRY(rd_list(cx, c, &r, j, &kl));
        for (int i = 0; i < 3; i++) {
            TRY(rd_u8(cx, &r, &t->b[i], "bits"));
            if (t->b[i] > 32)
                FAIL("%s: joint %lu has %u bits per component, above 32", what, (unsigned long)j,
                     t->b[i]);
        }
        TRY(rd_f32(cx, &r, &t->step, "step"));
        if (!isfinite(t->step) || !(t->step > 0))
            FAIL("%s: joint %lu has step %.9g, not finite and > 0", what, (unsigned long)j,
                 t->step);
        for (int i = 0; i < 3; i++)
            TRY(rd_f32(cx, &r, &t->base[i], "base"));
        if (!finite_all(t->base, 3))
            FAIL("%s: joint %lu has a base that is not finite", what, (unsigned long)j);
        t->bsum = t->b[0] + t->b[1] + t->b[2];
        TRY(rd_bits(cx, &r, ((uint64_t)kl->n + 1) * t->bsum, &t->bits, "a vector track's bit string"));
        t->list = kl;
    }
    return rd_end(cx, &r);
}

/* A tag for messages: its printable ASCII bytes, '?' for the others. */
static void tag_text(const unsigned char *t, char out[5])
{
    for (int i = 0; i < 4; i++)
        out[i] = (t[i] >= 0x20 && t[i] < 0x7F) ? (char)t[i] : '?';
    out[4] = '\0';
}

static void put_tag(uint32_t t, unsigned char b[4])
{
    for (int i = 0; i < 4; i++)
        b[i] = (unsigned char)(t >> (8 * i));
}

static int tag_cmp(const void *a, const void *b)
{
    uint32_t x = *(const uint32_t *)a, y = *(const uint32_t *)b;
    return x < y ? -1 : x > y;
}

/* Spec 2's frame checks shared by every version: the stored length S against the file size and
 * the CRC-32 (the caller has checked the magic, the 36 bytes and the version). */
static int check_frame(ga_ctx *cx, const unsigned char *data, size_t size, uint64_t *S, uint64_t *R)
{
    *S = le64(data + 16);
    *R = le64(data + 24);
    if (*S != (uint64_t)size - 36)
        FAIL("the stored payload length S = %llu does not match the file size %zu "
             "(32 + S + 4 bytes expected)", (unsigned long long)*S, size);
    if (crc32_of(data, size - 4) != le32(data + size - 4))
        FAIL("the CRC-32 does not match");
    return 0;
}

static int parse_file(ga_ctx *cx, geoanim_clip *c, const unsigned char *data, size_t size)
{
    static const unsigned char magic[8] = {'G', 'E', 'O', 'A', 'N', 'I', 'M', 0};
    unsigned major, minor, comp;
    uint64_t S, R;
    ga_sec sec[S_KNOWN];
    uint32_t *tags = NULL;
    uint64_t ntags = 0, pos;
    const unsigned char *pl;

    /* spec 2, in its order */
    if (size < 8 || memcmp(data, magic, 8) != 0)
        FAIL("not a .geoanim container (the magic does not match)");
    if (size < 36)
        FAIL("a file of %zu bytes is too short for a .geoanim container (36 bytes at least)", size);
    major = le16(data + 8);
    minor = le16(data + 10);
    if (major == 1)
        FAIL("version %u.%u containers are read by the Python geoanim only", major, minor);
    if (major == 2)
        FAIL("a version %u.%u file holds several animations: open one with "
             "geoanim_open_animation", major, minor);
    if (major != 3)
        FAIL("container version %u.%u is not supported (this reader reads version 3)", major,
             minor);
    TRY(check_frame(cx, data, size, &S, &R));
    if (data[13] || data[14] || data[15])
        FAIL("the reserved header bytes are not 0");
    comp = data[12];
    if (comp > 1)
        FAIL("compression %u is not 0 (none) or 1 (zlib)", comp);
    if (R > ((uint64_t)1 << 30))
        FAIL("the payload length R = %llu is above 2^30", (unsigned long long)R);
    if (comp == 0) {
        if (R != S)
            FAIL("R = %llu differs from S = %llu without compression", (unsigned long long)R,
                 (unsigned long long)S);
        c->payload = (unsigned char *)malloc(S ? (size_t)S : 1);
        if (c->payload == NULL)
            FAIL("out of memory");
        memcpy(c->payload, data + 32, (size_t)S);
    } else
        TRY(zlib_inflate(cx, data + 32, (size_t)S, (size_t)R, &c->payload));
    c->plen = (size_t)R;
    c->minor = minor;
    pl = c->payload;

    /* the section headers (spec 3) */
    memset(sec, 0, sizeof sec);
    for (pos = 0; pos < R;) {
        uint64_t L;
        if (R - pos < 16)
            FAIL("a section header at payload offset %llu overruns the payload",
                 (unsigned long long)pos);
        L = le64(pl + pos + 8);
        if (L > R - pos - 16) {
            char tag[5];
            tag_text(pl + pos, tag);
            FAIL("section '%s' has a body of %llu bytes, more than the %llu left in the payload",
                 tag, (unsigned long long)L, (unsigned long long)(R - pos - 16));
        }
        pos += 16 + L;
        ntags++;
    }
    /* each section takes at least 16 bytes: ntags <= R / 16 */
    tags = (uint32_t *)malloc((size_t)(ntags ? ntags : 1) * sizeof *tags);
    if (tags == NULL)
        FAIL("out of memory");
    ntags = 0;
    for (pos = 0; pos < R;) {
        const unsigned char *h = pl + pos;
        uint32_t flags = le32(h + 4);
        uint64_t L = le64(h + 8);
        int k;
        char tag[5];
        tag_text(h, tag);
        for (int i = 0; i < 4; i++)
            if (h[i] > 0x7F) {
                free(tags);
                FAIL("section tag '%s' at payload offset %llu is not 4 ASCII bytes", tag,
                     (unsigned long long)pos);
            }
        tags[ntags++] = le32(h);
        for (k = 0; k < S_KNOWN; k++)
            if (memcmp(h, known_tags[k], 4) == 0)
                break;
        /* a known section has flags 0 or 1; an unknown one is skipped or refused by
           its bit 0 alone (its other bits are not looked at) */
        if (k < S_KNOWN) {
            if (flags & ~1u) {
                free(tags);
                FAIL("section %s has flags 0x%08lx with bits other than bit 0", tag,
                     (unsigned long)flags);
            }
            if ((int)(flags & 1u) != known_required[k]) {
                free(tags);
                FAIL("section %s has required bit %lu, not %d", tag, (unsigned long)(flags & 1u),
                     known_required[k]);
            }
            if (!sec[k].present) {
                sec[k].present = 1;
                sec[k].body = h + 16;
                sec[k].len = L;
            }
        } else if (flags & 1u) {
            free(tags);
            FAIL("unknown required section '%s'", tag);
        }
        pos += 16 + L;
    }
    /* a tag appears at most once */
    qsort(tags, (size_t)ntags, sizeof *tags, tag_cmp);
    for (uint64_t i = 1; i < ntags; i++)
        if (tags[i] == tags[i - 1]) {
            unsigned char b[4];
            char tag[5];
            put_tag(tags[i], b);
            tag_text(b, tag);
            free(tags);
            FAIL("section '%s' appears more than once", tag);
        }
    free(tags);
    for (int k = 0; k < S_KNOWN; k++)
        if (known_required[k] && k != S_SCAL && !sec[k].present)
            FAIL("the required section %s is missing", known_tags[k]);

    TRY(parse_head(cx, c, &sec[S_HEAD]));
    if (c->has_scale && !sec[S_SCAL].present)
        FAIL("HEAD flag bit 0 says the clip has scale tracks, but SCAL is missing");
    if (!c->has_scale && sec[S_SCAL].present)
        FAIL("SCAL is present, but HEAD flag bit 0 is 0");
    TRY(parse_skel(cx, c, &sec[S_SKEL]));
    TRY(parse_metr(cx, c, &sec[S_METR]));
    TRY(parse_keys(cx, c, &sec[S_KEYS]));
    TRY(parse_rots(cx, c, &sec[S_ROTS]));
    TRY(parse_vecs(cx, c, &sec[S_TRAN], "TRAN", 0, &c->tran));
    if (c->has_scale)
        TRY(parse_vecs(cx, c, &sec[S_SCAL], "SCAL", 7, &c->scal));
    if (sec[S_XTRA].present) {
        int ok;
        if (!utf8_valid(sec[S_XTRA].body, sec[S_XTRA].len))
            FAIL("XTRA: the body is not valid UTF-8");
        ok = json_object(sec[S_XTRA].body, (size_t)sec[S_XTRA].len);
        if (ok < 0)
            FAIL("out of memory");
        if (!ok)
            FAIL("XTRA: the body is not a JSON object (RFC 8259)");
    }
    return 0;
}

void geoanim_close(geoanim_clip *c)
{
    if (c == NULL)
        return;
    if (c->rot != NULL)
        for (uint32_t j = 0; j < c->J; j++) {
            free(c->rot[j].keys);
            free(c->rot[j].blocks);
        }
    if (c->lists != NULL)
        for (uint32_t i = 0; i < c->L; i++) {
            free(c->lists[i].f);
            free(c->lists[i].look);
        }
    free(c->rot);
    free(c->tran);
    free(c->scal);
    free(c->lists);
    free(c->metric);
    free(c->joints);
    free(c->names);
    free(c->name_off);
    free(c->source_name);
    free(c->anim_name);
    free(c->payload);
    free(c);
}

/* The version-2.0 wrapper (docs/format-v1.md section 5), checked whole: magic, version 2.0,
 * 32 + S + 4 == size, the CRC, compression 0, R == S <= 2^30, 2 <= N <= 65535, every name
 * (UTF-8) and entry length against the bytes left, the entries ending exactly at the payload's
 * end.  *n receives N; entry `want` (when 0 <= want < N) its name and bytes. */
static int parse_wrapper(ga_ctx *cx, const unsigned char *data, size_t size, long want,
                         uint32_t *n, const unsigned char **name, size_t *nlen,
                         const unsigned char **entry, size_t *elen)
{
    static const unsigned char magic[8] = {'G', 'E', 'O', 'A', 'N', 'I', 'M', 0};
    uint64_t S, R, p, end;
    if (size < 8 || memcmp(data, magic, 8) != 0)
        FAIL("not a .geoanim container (the magic does not match)");
    if (size < 36)
        FAIL("a file of %zu bytes is too short for a .geoanim container (36 bytes at least)", size);
    if (le16(data + 8) != 2 || le16(data + 10) != 0)
        FAIL("container version %u.%u is not the version-2.0 wrapper", le16(data + 8),
             le16(data + 10));
    TRY(check_frame(cx, data, size, &S, &R));
    if (data[12] != 0 || R != S)
        FAIL("a version-2.0 file is stored uncompressed (compression 0, R = S)");
    if (R > ((uint64_t)1 << 30))
        FAIL("the payload length R = %llu is above 2^30", (unsigned long long)R);
    p = 32;
    end = 32 + S;
    if (end - p < 4)
        FAIL("version-2.0 file: the animation count is truncated");
    *n = le32(data + p);
    p += 4;
    if (*n < 2 || *n > 65535)
        FAIL("version-2.0 file: %lu animations (2 to 65535 allowed)", (unsigned long)*n);
    for (uint32_t i = 0; i < *n; i++) {
        uint64_t ln, len;
        if (end - p < 2)
            FAIL("animation %lu: name length truncated", (unsigned long)i);
        ln = le16(data + p);
        p += 2;
        if (end - p < ln + 8)
            FAIL("animation %lu: name or length truncated", (unsigned long)i);
        if (!utf8_valid(data + p, ln))
            FAIL("animation %lu: name is not UTF-8", (unsigned long)i);
        if ((long)i == want) {
            *name = data + p;
            *nlen = (size_t)ln;
        }
        p += ln;
        len = le64(data + p);
        p += 8;
        if (len > end - p)
            FAIL("animation %lu: %llu bytes announced, %llu left", (unsigned long)i,
                 (unsigned long long)len, (unsigned long long)(end - p));
        if ((long)i == want) {
            *entry = data + p;
            *elen = (size_t)len;
        }
        p += len;
    }
    if (p != end)
        FAIL("version-2.0 file: %llu bytes after the last animation", (unsigned long long)(end - p));
    return 0;
}

static int is_wrapper(const unsigned char *data, size_t size)
{
    return data != NULL && size >= 12 && memcmp(data, "GEOANIM", 8) == 0 && le16(data + 8) == 2;
}

int geoanim_animation_count(const unsigned char *data, size_t size, char *err, size_t errlen)
{
    ga_ctx cx = {err, errlen};
    uint32_t n = 0;
    const unsigned char *name = NULL, *entry = NULL;
    size_t nlen = 0, elen = 0;
    if (err != NULL && errlen > 0)
        err[0] = '\0';
    if (data == NULL && size != 0) {
        ga_fail(&cx, "no data");
        return -1;
    }
    if (!is_wrapper(data, size))
        return 1;
    if (parse_wrapper(&cx, data, size, -1, &n, &name, &nlen, &entry, &elen) != 0)
        return -1;
    return (int)n;
}

int geoanim_open_animation(const unsigned char *data, size_t size, int index, geoanim_clip **out,
                           char *err, size_t errlen)
{
    ga_ctx cx = {err, errlen};
    uint32_t n = 0;
    const unsigned char *name = NULL, *entry = NULL;
    size_t nlen = 0, elen = 0;
    int rc;
    char sub[224];
    if (out == NULL)
        return -1;
    *out = NULL;
    if (err != NULL && errlen > 0)
        err[0] = '\0';
    if (!is_wrapper(data, size)) {
        if (index != 0) {
            ga_fail(&cx, "animation %d: the file holds one animation (index 0)", index);
            return -1;
        }
        return geoanim_open(data, size, out, err, errlen);
    }
    if (parse_wrapper(&cx, data, size, index, &n, &name, &nlen, &entry, &elen) != 0)
        return -1;
    if (index < 0 || (uint32_t)index >= n) {
        ga_fail(&cx, "animation %d: the file holds %lu animations (0 to %lu)", index,
                (unsigned long)n, (unsigned long)n - 1);
        return -1;
    }
    if (is_wrapper(entry, elen)) {
        ga_fail(&cx, "animation %d: a version-2.0 entry inside a version-2.0 file", index);
        return -1;
    }
    rc = geoanim_open(entry, elen, out, sub, sizeof sub);
    if (rc != 0) {
        ga_fail(&cx, "animation %d: %s", index, sub);
        return rc;
    }
    (*out)->anim_name = (char *)malloc(nlen + 1);
    if ((*out)->anim_name == NULL) {
        geoanim_close(*out);
        *out = NULL;
        ga_fail(&cx, "out of memory");
        return -1;
    }
    memcpy((*out)->anim_name, name, nlen);
    (*out)->anim_name[nlen] = '\0';
    (*out)->anim_len = nlen;
    return 0;
}

const char *geoanim_animation_name(const geoanim_clip *c, size_t *len)
{
    if (len != NULL)
        *len = c->anim_name ? c->anim_len : 0;
    return c->anim_name ? c->anim_name : "";
}

int geoanim_open(const unsigned char *data, size_t size, geoanim_clip **out, char *err,
                 size_t errlen)
{
    ga_ctx cx = {err, errlen};
    geoanim_clip *c;
    if (out == NULL)
        return -1;
    *out = NULL;
    if (err != NULL && errlen > 0)
        err[0] = '\0';
    if (data == NULL && size != 0) {
        ga_fail(&cx, "no data");
        return -1;
    }
    c = (geoanim_clip *)calloc(1, sizeof *c);
    if (c == NULL) {
        ga_fail(&cx, "out of memory");
        return -1;
    }
    if (parse_file(&cx, c, data, size) != 0) {
        geoanim_close(c);
        return -1;
    }
    *out = c;
    return 0;
}

/* ------------------------------------------------------------------------ */
/* 5. sampling and accessors                                                 */
/* ------------------------------------------------------------------------ */

/* The source frame position of t (spec 6 step 1). */
static double frame_pos(const geoanim_clip *c, double t)
{
    double x = t * c->fps, last = (double)(c->F - 1);
    if (!(x > 0.0))
        return 0.0;                 /* also a NaN t */
    return x < last ? x : last;
}

/* The segment of a rotation track at frame position x: the last k < n with f_k <= x, or n
 * when x >= f_n (spec 6). */
static uint32_t rot_segment(const ga_list *kl, double x)
{
    uint32_t k;
    if (kl->f == NULL) {
        double d = (double)kl->dmin, q;
        if (x >= (double)kl->n * d)
            return kl->n;
        q = floor(x / d);
        k = q < 0.0 ? 0 : (q >= (double)kl->n ? kl->n - 1 : (uint32_t)q);
        if ((double)k * d > x && k > 0)
            k--;
        else if (k + 1 < kl->n && (double)(k + 1) * d <= x)
            k++;
        return k;
    }
    {
        const uint32_t xi = (uint32_t)x;
        k = kl->look[xi >> kl->shift];
        while (k < kl->n && kl->f[k + 1] <= xi)
            k++;
        return k;
    }
}

/* Segment k of list kl holding x (f_k <= x < f_{k+1}) and u; returns -1 when
 * x >= f_n (the track gives key n): rot_segment's k, with the key frames around it. */
static long find_segment(const ga_list *kl, double x, double *u)
{
    double fk, fk1;
    uint32_t k = rot_segment(kl, x);
    if (k == kl->n)
        return -1;
    if (kl->f == NULL) {
        fk = (double)k * (double)kl->dmin;
        fk1 = (double)(k + 1) * (double)kl->dmin;
    } else {
        fk = (double)kl->f[k];
        fk1 = (double)kl->f[k + 1];
    }
    *u = (x - fk) / (fk1 - fk);
    return (long)k;
}

static void sample_rot(const geoanim_clip *c, uint32_t j, double x, double o[4])
{
    const ga_rot *t = &c->rot[j];
    const double *kv;
    double d;
    uint32_t k;
    if (t->list == NULL) {
        memcpy(o, t->c, 4 * sizeof *o);
        return;
    }
    k = rot_segment(t->list, x);
    kv = t->keys + 8 * (size_t)k;
    if (k == t->list->n) {
        memcpy(o, kv, 4 * sizeof *o);
        return;
    }
    /* u v_k = (x - f_k) (v_k / (f_{k+1} - f_k)): within an ulp of spec 6's product */
    d = x - kv[7];
    geo_exp(&c->metric[j], kv, d * kv[4], d * kv[5], d * kv[6], o);
}

static void vec_key(const ga_vec *t, uint64_t k, double a[3])
{
    uint64_t off = k * t->bsum;
    for (int i = 0; i < 3; i++) {
        a[i] = t->base[i] + t->step * (double)bits_at(t->bits, off, t->b[i]);
        off += t->b[i];
    }
}

static void sample_vec(const ga_vec *t, double x, double o[3])
{
    double u, a[3], b[3];
    long k;
    if (t->list == NULL) {
        memcpy(o, t->c, 3 * sizeof *o);
        return;
    }
    k = find_segment(t->list, x, &u);
    if (k < 0) {
        vec_key(t, t->list->n, o);
        return;
    }
    vec_key(t, (uint64_t)k, a);
    vec_key(t, (uint64_t)k + 1, b);
    for (int i = 0; i < 3; i++)
        o[i] = a[i] + u * (b[i] - a[i]);
}

static void sample_at(const geoanim_clip *c, uint32_t j, double x, double *rot, double *trans,
                      double *scale)
{
    if (rot != NULL)
        sample_rot(c, j, x, rot);
    if (trans != NULL)
        sample_vec(&c->tran[j], x, trans);
    if (scale != NULL) {
        if (c->scal != NULL)
            sample_vec(&c->scal[j], x, scale);
        else
            scale[0] = scale[1] = scale[2] = 1.0;
    }
}

void geoanim_sample(const geoanim_clip *c, double t, double *rot, double *trans, double *scale)
{
    double x = frame_pos(c, t);
    for (uint32_t j = 0; j < c->J; j++)
        sample_at(c, j, x, rot ? rot + 4 * (size_t)j : NULL, trans ? trans + 3 * (size_t)j : NULL,
                  scale ? scale + 3 * (size_t)j : NULL);
}

void geoanim_sample_joint(const geoanim_clip *c, int j, double t, double rot[4], double trans[3],
                          double scale[3])
{
    if (j < 0 || (uint32_t)j >= c->J)
        return;
    sample_at(c, (uint32_t)j, frame_pos(c, t), rot, trans, scale);
}

int geoanim_joint_count(const geoanim_clip *c) { return (int)c->J; }
long geoanim_frame_count(const geoanim_clip *c) { return (long)c->F; }
double geoanim_fps(const geoanim_clip *c) { return c->fps; }
double geoanim_duration(const geoanim_clip *c) { return (double)(c->F - 1) / c->fps; }
int geoanim_minor_version(const geoanim_clip *c) { return (int)c->minor; }
int geoanim_has_scale(const geoanim_clip *c) { return c->has_scale; }
int geoanim_source_format(const geoanim_clip *c) { return c->source; }

const char *geoanim_source_name(const geoanim_clip *c, size_t *len)
{
    if (len != NULL)
        *len = c->source_len;
    return c->source_name;
}

const char *geoanim_joint_name(const geoanim_clip *c, int j, size_t *len)
{
    if (j < 0 || (uint32_t)j >= c->J)
        return NULL;
    if (len != NULL)
        *len = c->joints[j].len;
    return c->names + c->name_off[j];
}

int geoanim_joint_parent(const geoanim_clip *c, int j)
{
    if (j < 0 || (uint32_t)j >= c->J)
        return -2;
    return (int)c->joints[j].parent;
}

int geoanim_joint_rest(const geoanim_clip *c, int j, double trans[3], double rot[4],
                       double scale[3])
{
    const double *r;
    if (j < 0 || (uint32_t)j >= c->J)
        return -1;
    r = c->joints[j].rest;
    if (trans != NULL)
        memcpy(trans, r, 3 * sizeof *r);
    if (rot != NULL)
        memcpy(rot, r + 3, 4 * sizeof *r);
    if (scale != NULL)
        memcpy(scale, r + 7, 3 * sizeof *r);
    return 0;
}

int geoanim_joint_metric(const geoanim_clip *c, int j, double *beta, double *gamma, int *side)
{
    if (j < 0 || (uint32_t)j >= c->J)
        return -1;
    if (beta != NULL)
        *beta = c->metric[j].beta;
    if (gamma != NULL)
        *gamma = c->metric[j].gamma;
    if (side != NULL)
        *side = c->metric[j].side;
    return 0;
}
