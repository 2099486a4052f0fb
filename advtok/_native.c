/* advtok's hot loops, compiled when advtok is installed: every loop that runs per value or per token.
 *
 * Plain C99 loaded with ctypes (advtok/_native.py), which releases the GIL around every call. Each
 * function gives the same bits as its readable counterpart in advtok/_reference.py (numpy and HF
 * tokenizers), which the tests use as the oracle:
 *
 *   quantize_f32 / quantize_f64   rint(coef * scale) - offset, clipped and counted
 *   dct_f64, dct_quantize_f64     advtok/stages.py::DCT.sums, then quantize (advtok's own FAST)
 *   build_table, encode_rows      the BPE merge: advtok's symbol BPE and the reference byte-level BPE
 *   encode_words, words_open      (GPT-2 split and UTF-8 bytes included, each distinct word merged once
 *                                 through a word cache kept between calls), HF tokenizers' ids
 *   tokens_to_values              decode: ids -> each token's (dequantized) values
 *   gather_bytes                  decode: ids -> the bytes of their tokens
 *   text_ids                      integers -> VLM ids through a per-integer table (vla0, textual-fast)
 *   parse_digits                  decode: VLM digit ids -> integers (vla0, textual-fast)
 *   layout_rows                   advtok/verify.py's row layout (ids, masks, positions)
 *
 * Arrays come in C-contiguous with the dtypes the loader checks; callers own every output array.
 */

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#if defined(_WIN32)
#define EXPORT __declspec(dllexport)
#else
#define EXPORT __attribute__((visibility("default")))
#endif

/* ---------------------------------------------------------------------------------------------- */
/* quantize: out[i] = rint(coef[i] * scale) - offset, clipped to [0, high] (no upper clip if high < 0). */

/* As numpy's float -> int64 on x86 (cvtt), out-of-range values and NaN become INT64_MIN. C leaves the
 * cast undefined there, so it is spelled out. */
#define TO_INT64(r) ((r) >= -9223372036854775808.0 && (r) < 9223372036854775808.0 ? (int64_t)(r) : INT64_MIN)

/* stats[0..2]: values clipped below, values clipped above, largest code. */
#define QUANTIZE_BODY(ROUND)                                                                                \
    int64_t below = 0, above = 0, top = 0;                                                                  \
    for (int64_t i = 0; i < size; i++) {                                                                    \
        int64_t v = TO_INT64(ROUND(coef[i] * scale)) - offset; /* the product in the coefficients' type */ \
        if (v < 0) {                                                                                        \
            below++;                                                                                        \
            v = 0;                                                                                          \
        } else if (high >= 0 && v > high) {                                                                 \
            above++;                                                                                        \
            v = high;                                                                                       \
        }                                                                                                   \
        if (v > top)                                                                                        \
            top = v;                                                                                        \
        out[i] = (int32_t)v;                                                                                \
    }                                                                                                       \
    stats[0] = below;                                                                                       \
    stats[1] = above;                                                                                       \
    stats[2] = top;

/* rint rounds half to even under the default rounding mode, as np.rint does. Below 2^51 in magnitude,
 * adding and taking away 1.5 * 2^52 rounds the same way without a libm call (ISO C keeps the two apart). */
static inline double rint_fast(double v) {
    const double m = 6755399441055744.0;
    return fabs(v) < 2251799813685248.0 ? (v + m) - m : rint(v);
}

/* The same for float: below 2^22, adding and taking away 1.5 * 2^23 rounds half to even. */
static inline float rintf_fast(float v) {
    const float m = 12582912.0f;
    return fabsf(v) < 4194304.0f ? (v + m) - m : rintf(v);
}

EXPORT void quantize_f32(const float *coef, int64_t size, float scale, int64_t offset, int64_t high, int32_t *out,
                         int64_t *stats) {
    QUANTIZE_BODY(rintf_fast)
}

EXPORT void quantize_f64(const double *coef, int64_t size, double scale, int64_t offset, int64_t high, int32_t *out,
                         int64_t *stats) {
    QUANTIZE_BODY(rint_fast)
}

/* ---------------------------------------------------------------------------------------------- */
/* advtok's own FAST (not the reference's): the DCT as fixed-order sums, then quantize, in one pass.
 *
 * coef[k, d] = ((c[k, 0] * x[0, d] + c[k, 1] * x[1, d]) + ...) + c[k, H-1] * x[H-1, d], each product
 * rounded and then added, in that order. advtok/stages.py::DCT.sums does the same in numpy, so both
 * give the same bits (ISO C mode, -std=c99, keeps GCC from fusing the multiply-adds). */

static void dct_chunk(const double *restrict x, int64_t h, int64_t d, const double *restrict c, double *restrict coef) {
    for (int64_t k = 0; k < h; k++) {
        const double *ck = c + k * h;
        double *out = coef + k * d;
        int64_t j = 0;
        for (; j + 4 <= d; j += 4) { /* four sums in registers across t; each in the order above */
            double a0 = ck[0] * x[j], a1 = ck[0] * x[j + 1], a2 = ck[0] * x[j + 2], a3 = ck[0] * x[j + 3];
            for (int64_t t = 1; t < h; t++) {
                const double *xt = x + t * d + j;
                a0 = a0 + ck[t] * xt[0];
                a1 = a1 + ck[t] * xt[1];
                a2 = a2 + ck[t] * xt[2];
                a3 = a3 + ck[t] * xt[3];
            }
            out[j] = a0;
            out[j + 1] = a1;
            out[j + 2] = a2;
            out[j + 3] = a3;
        }
        for (; j < d; j++) {
            double a = ck[0] * x[j];
            for (int64_t t = 1; t < h; t++)
                a = a + ck[t] * x[t * d + j];
            out[j] = a;
        }
    }
}

/* coef (n, h, d) float64 from x (n, h, d) float64 and the (h, h) DCT-II matrix c. */
EXPORT void dct_f64(const double *x, int64_t n, int64_t h, int64_t d, const double *c, double *coef) {
    for (int64_t i = 0; i < n; i++)
        dct_chunk(x + i * h * d, h, d, c, coef + i * h * d);
}

/* codes (n, h*d) int32 = quantize_f64(dct_f64(x)) without the coefficient array; scratch holds h*d doubles. */
EXPORT void dct_quantize_f64(const double *x, int64_t n, int64_t h, int64_t d, const double *c, double scale,
                             int64_t offset, int64_t high, int32_t *codes, int64_t *stats, double *scratch) {
    int64_t below = 0, above = 0, top = 0, size = h * d, part[3];
    for (int64_t i = 0; i < n; i++) {
        dct_chunk(x + i * size, h, d, c, scratch);
        quantize_f64(scratch, size, scale, offset, high, codes + i * size, part);
        below += part[0];
        above += part[1];
        top = part[2] > top ? part[2] : top;
    }
    stats[0] = below;
    stats[1] = above;
    stats[2] = top;
}

/* ---------------------------------------------------------------------------------------------- */
/* The BPE merge.
 *
 * HF tokenizers merges each word with a priority queue ordered by (merge rank, position). A BPE merge
 * table has one property that makes a queue unneeded: a pair that contains the token a merge just made
 * always ranks after that merge (the token did not exist before it). So every word applies its merges
 * in non-decreasing rank order, and all words of a block can be processed together, rank by rank, from
 * buckets. Inside a bucket the order matters only for a pair of two equal symbols (x, x), whose
 * occurrences can overlap; the queue then pairs each run of x from its left end, and so does the loop
 * here. Should a table break the rank property, the encoder says so and the caller falls back to HF
 * tokenizers. Words of a block live in one linked list of run nodes (node i: cnt[i] copies of sym[i]);
 * a word-start flag on a node stops pairs from forming across it.
 *
 * The merge table: open addressing from pair key (left * n_ids + right) to merge rank. */

static inline int64_t slot(int64_t key, int64_t mask) {
    return (int64_t)(((uint64_t)key * UINT64_C(0x9E3779B97F4A7C15)) >> 40) & mask;
}

/* table_keys (size, a power of two) comes filled with -1, table_ranks with -1. */
EXPORT void build_table(const int64_t *keys, const int32_t *ranks, int64_t n, int64_t *table_keys,
                        int32_t *table_ranks, int64_t size) {
    int64_t mask = size - 1;
    for (int64_t i = 0; i < n; i++) {
        int64_t h = slot(keys[i], mask);
        while (table_keys[h] != -1 && table_keys[h] != keys[i])
            h = (h + 1) & mask;
        if (table_keys[h] == -1 || ranks[i] > table_ranks[h]) {
            table_keys[h] = keys[i];
            table_ranks[h] = ranks[i];
        }
    }
}

typedef struct {
    const int64_t *keys; /* NULL (n_keys 0): the dense table ranks[left * n_ids + right] */
    int64_t n_keys;
    const int32_t *ranks;
    const int32_t *left_of, *right_of, *new_of, *self_rank;
    int64_t n_ranks, n_ids;
} Table;

static inline int64_t rank_of(const Table *t, int64_t left, int64_t right) {
    int64_t key = left * t->n_ids + right;
    if (t->n_keys == 0)
        return t->ranks[key];
    int64_t mask = t->n_keys - 1;
    int64_t h = slot(key, mask);
    for (;;) {
        int64_t k = t->keys[h];
        if (k == key)
            return t->ranks[h];
        if (k == -1)
            return -1;
        h = (h + 1) & mask;
    }
}

/* ---------------------------------------------------------------------------------------------- */
/* Run nodes of one block, and the per-rank queues. */

#define BLOCK (1 << 12) /* symbols merged together; small enough to stay in cache */

typedef struct {
    int32_t *sym, *cnt, *nxt, *prv;
    unsigned char *wstart;
    int32_t *head, *pool_pos, *pool_next;
} Nodes;

/* _buffers: a block of s symbols has at most s nodes to start with and at most s - 1 merges, each
 * adding at most one node and queueing at most four pairs. Returns 0 when memory runs out. */
static int nodes_alloc(Nodes *b, int64_t cap, int64_t n_ranks) {
    size_t nodes = (size_t)(2 * cap + 1), pool = (size_t)(6 * cap + 8);
    b->sym = malloc(nodes * sizeof(int32_t));
    b->cnt = malloc(nodes * sizeof(int32_t));
    b->nxt = malloc(nodes * sizeof(int32_t));
    b->prv = malloc(nodes * sizeof(int32_t));
    b->wstart = malloc(nodes);
    b->head = malloc((size_t)(n_ranks > 0 ? n_ranks : 1) * sizeof(int32_t));
    b->pool_pos = malloc(pool * sizeof(int32_t));
    b->pool_next = malloc(pool * sizeof(int32_t));
    if (!(b->sym && b->cnt && b->nxt && b->prv && b->wstart && b->head && b->pool_pos && b->pool_next))
        return 0;
    for (int64_t r = 0; r < n_ranks; r++)
        b->head[r] = -1;
    return 1;
}

static void nodes_free(Nodes *b) {
    free(b->sym);
    free(b->cnt);
    free(b->nxt);
    free(b->prv);
    free(b->wstart);
    free(b->head);
    free(b->pool_pos);
    free(b->pool_next);
}

static inline int64_t push(Nodes *b, int64_t used, int32_t node, int64_t r) {
    b->pool_pos[used] = node;
    b->pool_next[used] = b->head[r];
    b->head[r] = (int32_t)used;
    return used + 1;
}

#define MAX(a, b) ((a) > (b) ? (a) : (b))
#define MIN(a, b) ((a) < (b) ? (a) : (b))

/* Queue node under rank r2 (-1: no merge) while merging rank r, and raise *hi to r2; -1 once a rank does not
 * come after r. */
static inline int64_t queue(Nodes *b, int64_t used, int32_t node, int64_t r2, int64_t r, int64_t *hi) {
    *hi = MAX(*hi, r2);
    if (used < 0 || r2 < 0)
        return used;
    if (r2 <= r)
        return -1;
    return push(b, used, node, r2);
}

static inline void unlink_node(Nodes *b, int32_t node) {
    int32_t a = b->prv[node], c = b->nxt[node];
    if (a >= 0)
        b->nxt[a] = c;
    if (c >= 0)
        b->prv[c] = a;
    b->sym[node] = -1;
}

/* _merge_runs: merge the n run nodes of a block in place; the node count, or -1 when the table is not
 * rank-monotone. */
static int64_t merge_runs(Nodes *b, int64_t n, const Table *t) {
    int32_t *sym = b->sym, *cnt = b->cnt, *nxt = b->nxt, *prv = b->prv;
    unsigned char *wstart = b->wstart;
    int64_t used = 0, lo = t->n_ranks, hi = -1;
    for (int64_t i = 0; i < n; i++) {
        int64_t sr = t->self_rank[sym[i]];
        if (cnt[i] >= 2 && sr >= 0) {
            used = push(b, used, (int32_t)i, sr);
            lo = MIN(lo, sr);
            hi = MAX(hi, sr);
        }
        if (i + 1 < n && !wstart[i + 1]) {
            int64_t r = rank_of(t, sym[i], sym[i + 1]);
            if (r >= 0) {
                used = push(b, used, (int32_t)i, r);
                lo = MIN(lo, r);
                hi = MAX(hi, r);
            }
        }
    }
    for (int64_t r = lo; r <= hi; r++) {
        int32_t e = b->head[r];
        b->head[r] = -1;
        int32_t x = t->left_of[r], y = t->right_of[r], z = t->new_of[r];
        while (e >= 0) {
            int32_t p = b->pool_pos[e], zn;
            e = b->pool_next[e];
            if (sym[p] != x)
                continue; /* stale: the node changed since it was queued */
            if (x == y) {
                int32_t c = cnt[p];
                if (c < 2)
                    continue;
                zn = p;
                sym[p] = z;
                cnt[p] = c / 2;
                if (c % 2) { /* the odd copy of x stays, right of the new run */
                    int32_t tn = (int32_t)n++;
                    sym[tn] = x;
                    cnt[tn] = 1;
                    wstart[tn] = 0;
                    int32_t after = nxt[p];
                    prv[tn] = p;
                    nxt[tn] = after;
                    nxt[p] = tn;
                    if (after >= 0)
                        prv[after] = tn;
                    if (after >= 0 && !wstart[after])
                        used = queue(b, used, tn, rank_of(t, x, sym[after]), r, &hi);
                }
            } else {
                int32_t q = nxt[p];
                if (q < 0 || wstart[q] || sym[q] != y)
                    continue;
                if (cnt[p] == 1) {
                    zn = p;
                    sym[p] = z;
                    if (cnt[q] == 1)
                        unlink_node(b, q);
                    else
                        cnt[q] -= 1;
                } else if (cnt[q] == 1) {
                    cnt[p] -= 1;
                    zn = q;
                    sym[q] = z;
                } else {
                    cnt[p] -= 1;
                    cnt[q] -= 1;
                    zn = (int32_t)n++;
                    sym[zn] = z;
                    cnt[zn] = 1;
                    wstart[zn] = 0;
                    prv[zn] = p;
                    nxt[zn] = q;
                    nxt[p] = zn;
                    prv[q] = zn;
                }
            }
            /* Runs stay maximal: absorb a neighbour that now holds z too. */
            if (!wstart[zn] && sym[prv[zn]] == z) {
                int32_t left = prv[zn];
                cnt[left] += cnt[zn];
                unlink_node(b, zn);
                zn = left;
            }
            int32_t after = nxt[zn];
            if (after >= 0 && !wstart[after] && sym[after] == z) {
                cnt[zn] += cnt[after];
                unlink_node(b, after);
            }
            /* Queue the pairs the new run takes part in. */
            if (cnt[zn] >= 2)
                used = queue(b, used, zn, t->self_rank[z], r, &hi);
            if (!wstart[zn])
                used = queue(b, used, prv[zn], rank_of(t, sym[prv[zn]], z), r, &hi);
            after = nxt[zn];
            if (after >= 0 && !wstart[after])
                used = queue(b, used, zn, rank_of(t, z, sym[after]), r, &hi);
            if (used < 0)
                return -1;
        }
    }
    return n;
}

/* ---------------------------------------------------------------------------------------------- */
/* The reference's byte-level split: GPT-2 words of code points, then UTF-8 bytes.  */

enum { C_L, C_N, C_O, C_W, C_P }; /* letter, number, other, whitespace, the plain space */

typedef struct {
    const int8_t *classes;                /* per code point */
    const uint8_t *first_b, *last_b;      /* per code point: first and last UTF-8 byte */
    const int8_t *width;                  /* per code point: UTF-8 bytes */
    const uint8_t *inner;                 /* (256, 256): byte pairs that occur inside some token */
    const int32_t *byte_ids;              /* per byte: its symbol id, -1 when the vocabulary has none */
    int8_t *cls;                          /* scratch, k each */
    unsigned char *start;
    int64_t *apos;
} Split;

/* start[:k]: where the reference splits a row of code points into words. Words follow the GPT-2
 * pattern 's|'t|'re|'ve|'m|'ll|'d| ?\p{L}+| ?\p{N}+| ?[^\s\p{L}\p{N}]+|\s+(?!\S)|\s+ and are cut further
 * where no token holds the byte pair, so no merge can cross the cut. */
static void word_starts(const int32_t *row, int64_t k, const Split *sp) {
    int8_t *cls = sp->cls;
    unsigned char *start = sp->start;
    for (int64_t j = 0; j < k; j++)
        cls[j] = sp->classes[row[j]];
    for (int64_t j = 0; j < k; j++) {
        int g = cls[j] >= C_W ? C_W : cls[j];
        int gp = j ? (cls[j - 1] >= C_W ? C_W : cls[j - 1]) : -1;
        start[j] = j == 0 || g != gp;
    }
    for (int64_t j = 0; j + 1 < k; j++)
        if (cls[j] >= C_W && cls[j + 1] < C_W) { /* the last whitespace before a word stands alone ... */
            start[j] = 1;
            if (cls[j] == C_P) /* ... and a plain space there joins the next word */
                start[j + 1] = 0;
        }
    /* Contractions where an apostrophe starts a word (all found first, then applied). */
    int64_t n_apos = 0;
    for (int64_t j = 0; j < k; j++)
        if (row[j] == '\'' && start[j])
            sp->apos[n_apos++] = j;
    for (int64_t t = 0; t < n_apos; t++) {
        int64_t a = sp->apos[t], length = 0;
        if (a + 1 < k) {
            int32_t c1 = row[a + 1];
            if (c1 == 's' || c1 == 't' || c1 == 'm' || c1 == 'd')
                length = 2;
            else if (a + 2 < k) {
                int32_t c2 = row[a + 2];
                if ((c1 == 'r' && c2 == 'e') || (c1 == 'v' && c2 == 'e') || (c1 == 'l' && c2 == 'l'))
                    length = 3;
            }
        }
        if (length) {
            for (int64_t s = a + 1; s < a + length; s++)
                start[s] = 0;
            if (a + length < k)
                start[a + length] = 1;
        }
    }
    for (int64_t j = 1; j < k; j++)
        if (!sp->inner[sp->last_b[row[j - 1]] * 256 + sp->first_b[row[j]]])
            start[j] = 1;
}

/* Symbol s after the m nodes so far: the last node's run goes on when it holds s and s does not start a word,
 * else s is a new node. Returns the new node count. */
static inline int64_t append_symbol(Nodes *b, int64_t m, int32_t s, int starts_word) {
    if (!starts_word && b->sym[m - 1] == s) {
        b->cnt[m - 1] += 1;
        return m;
    }
    b->sym[m] = s;
    b->cnt[m] = 1;
    b->wstart[m] = (unsigned char)starts_word;
    return m + 1;
}

/* Append the run nodes of one word's UTF-8 bytes (code points cps[0 .. len)); returns the new node count
 * and adds the bytes kept to *kept. A byte without an id is dropped, as the reference drops it, and
 * *whole cleared. The first node starts the word (the first byte that has an id). */
static int64_t word_nodes(const int32_t *cps, int64_t len, int64_t m, const Split *sp, Nodes *b, uint8_t *whole,
                          int64_t *kept) {
    int64_t first = m;
    for (int64_t j = 0; j < len; j++) {
        int32_t cp = cps[j];
        int nb = sp->width[cp];
        for (int i = 0; i < nb; i++) {
            int byte;
            if (nb == 1)
                byte = cp;
            else if (i == 0)
                byte = (nb == 2 ? 0xC0 : nb == 3 ? 0xE0 : 0xF0) | (cp >> (6 * (nb - 1)));
            else
                byte = 0x80 | ((cp >> (6 * (nb - 1 - i))) & 0x3F);
            int32_t s = sp->byte_ids[byte];
            if (s < 0) {
                *whole = 0;
                continue;
            }
            *kept += 1;
            m = append_symbol(b, m, s, m == first);
        }
    }
    return m;
}

/* Append the run nodes of one row of codes, the whole row one word of the symbols symbol_ids[code]. */
static int64_t symbol_nodes(const int32_t *row, int64_t k, int64_t m, const int32_t *symbol_ids, Nodes *b) {
    for (int64_t j = 0; j < k; j++)
        m = append_symbol(b, m, symbol_ids[row[j]], j == 0);
    return m;
}

/* Link the m run nodes of a block in order and merge them in place; -1 when the table is not rank-monotone. */
static int64_t merge_block(Nodes *b, int64_t m, const Table *t) {
    for (int64_t i = 0; i < m; i++) {
        b->prv[i] = (int32_t)(i - 1);
        b->nxt[i] = (int32_t)(i + 1);
    }
    if (m)
        b->nxt[m - 1] = -1;
    return merge_runs(b, m, t);
}

/* The ids of the merged word whose first node is i, into dst; their count. A word's first node starts
 * it and is never unlinked; the next word's first node (or -1) ends it. */
static int64_t word_ids(const Nodes *b, int64_t i, int32_t *dst) {
    int64_t n = 0;
    while (i >= 0) {
        for (int32_t c = 0; c < b->cnt[i]; c++)
            dst[n++] = b->sym[i];
        i = b->nxt[i];
        if (i >= 0 && b->wstart[i])
            break;
    }
    return n;
}

/* _flush: merge the m run nodes of a block holding rows row0 .. row0 + nb_rows - 1, then append
 * each row's ids to out. Returns the new write position, or -1 when the table is not rank-monotone.
 * out never grows: a row yields at most one id per symbol, and the caller sized out for all symbols. */
static int64_t flush(Nodes *b, int64_t m, int64_t row0, int64_t nb_rows, const int64_t *row_first, int32_t *out,
                     int64_t o, int64_t *lengths, const Table *t) {
    if (merge_block(b, m, t) < 0)
        return -1;
    for (int64_t r = 0; r < nb_rows; r++)
        if (row_first[r] < row_first[r + 1]) { /* a row with symbols is one word, from its first node */
            int64_t c = word_ids(b, row_first[r], out + o);
            o += c;
            lengths[row0 + r] += c;
        }
    return o;
}

/* Rows per block: small batches touch small buffers, and a row longer than a block gets a block of its own. */
static int64_t block_cap(const int64_t *needs, int64_t n) {
    int64_t total = 0, longest = 0;
    for (int64_t i = 0; i < n; i++) {
        total += needs[i];
        longest = MAX(longest, needs[i]);
    }
    return MAX(MAX(MIN((int64_t)BLOCK, total), longest), 1);
}

/* encode_rows: (n, k) rows of codes through the merge table, each row one word of the symbols
 * symbol_ids[code] (advtok's BPE). needs[i] bounds the symbols of row i; out holds sum(needs) ids,
 * lengths n zeros. Returns the ids written, -1 when the table is not rank-monotone (the caller falls
 * back to HF tokenizers), -2 when memory runs out. */
static int64_t encode_rows(const int32_t *codes, int64_t n, int64_t k, const int64_t *needs, const int32_t *symbol_ids,
                           const Table *t, int32_t *out, int64_t *lengths) {
    int64_t cap = block_cap(needs, n);
    int64_t max_rows = MIN(cap, n) + 1;
    Nodes b;
    int64_t *row_first = malloc((size_t)(max_rows + 1) * sizeof(int64_t));
    int ok = nodes_alloc(&b, cap, t->n_ranks) && row_first;
    int64_t o = 0, m = 0, filled = 0, nb_rows = 0, row0 = 0;
    for (int64_t i = 0; ok && i <= n; i++) {
        if (i == n || filled + needs[i] > cap || nb_rows == max_rows) {
            o = flush(&b, m, row0, nb_rows, row_first, out, o, lengths, t);
            if (o < 0 || i == n)
                break;
            m = 0;
            filled = 0;
            nb_rows = 0;
            row0 = i;
        }
        filled += needs[i];
        row_first[nb_rows] = m;
        m = symbol_nodes(codes + i * k, k, m, symbol_ids, &b);
        nb_rows++;
        row_first[nb_rows] = m;
    }
    nodes_free(&b);
    free(row_first);
    return ok ? o : -2;
}

/* The byte-level path: each distinct word merged once.
 *
 * A word's ids depend on its code points only (no pair forms across a word start), and the words of
 * action chunks repeat: a batch of so101-record-test's 1,432 chunks holds 9,501 words, 1,767 of them
 * distinct, and the next batch of the same data mostly the same ones. A cache (one per thread of a
 * tokenizer, kept between calls, as HF tokenizers keeps its word cache) holds the words met so far in
 * a hash table; a word met before is copied from there, and only the new words of a block go through
 * the merge. A cache holds the first words it meets (the common ones come early), up to WORDS_KEPT
 * words and CPS_KEPT code points (some 20 MB at most); words past that are merged where they stand. */

#define WORDS_KEPT (1 << 16)
#define CPS_KEPT (1 << 22)

typedef struct {
    int64_t *slot; /* size (a power of two): entry + 1, 0 while empty */
    int64_t size;
    uint64_t *hash;
    int64_t *at;    /* where its code points start in cps */
    int32_t *len;   /* its code points */
    int64_t *id_at; /* its ids in ids */
    int32_t *n_id;  /* its id count; -1 while it waits for its block's merge */
    int32_t *node;  /* while it waits: its first node in the block */
    uint8_t *whole; /* every byte had an id */
    int64_t n, cap;
    int32_t *cps, *ids;
    int64_t n_cps, cap_cps, n_ids, cap_ids;
} Words;

static inline uint64_t hash_cps(const int32_t *c, int64_t len) {
    uint64_t h = (uint64_t)len * UINT64_C(0x9E3779B97F4A7C15);
    int64_t j = 0;
    for (; j + 2 <= len; j += 2) /* two code points a step: half the multiplies in the chain */
        h = (h ^ ((uint64_t)(uint32_t)c[j] | (uint64_t)(uint32_t)c[j + 1] << 32)) * UINT64_C(0x100000001B3);
    if (j < len)
        h = (h ^ (uint32_t)c[j]) * UINT64_C(0x100000001B3);
    return h ^ (h >> 31);
}

static void words_free(Words *w) {
    free(w->slot);
    free(w->hash);
    free(w->at);
    free(w->len);
    free(w->id_at);
    free(w->n_id);
    free(w->node);
    free(w->whole);
    free(w->cps);
    free(w->ids);
    memset(w, 0, sizeof(*w));
}

/* Grow *p to hold cap elements of the given size; 0 when memory runs out (*p is kept, freed later). */
static int grow(void **p, int64_t cap, size_t elem) {
    void *q = realloc(*p, (size_t)cap * elem);
    if (!q)
        return 0;
    *p = q;
    return 1;
}

static int words_entries(Words *w, int64_t cap) {
    int ok = grow((void **)&w->hash, cap, sizeof(uint64_t)) && grow((void **)&w->at, cap, sizeof(int64_t)) &&
             grow((void **)&w->len, cap, sizeof(int32_t)) && grow((void **)&w->id_at, cap, sizeof(int64_t)) &&
             grow((void **)&w->n_id, cap, sizeof(int32_t)) && grow((void **)&w->node, cap, sizeof(int32_t)) &&
             grow((void **)&w->whole, cap, 1);
    if (ok)
        w->cap = cap;
    return ok;
}

/* A new table of `size` slots (a power of two) holding every entry. */
static int words_slots(Words *w, int64_t size) {
    int64_t *slot = calloc((size_t)size, sizeof(int64_t));
    if (!slot)
        return 0;
    for (int64_t e = 0; e < w->n; e++) {
        int64_t s = (int64_t)(w->hash[e] & (uint64_t)(size - 1));
        while (slot[s])
            s = (s + 1) & (size - 1);
        slot[s] = e + 1;
    }
    free(w->slot);
    w->slot = slot;
    w->size = size;
    return 1;
}

/* An empty cache; 0 when memory runs out (free it still). */
static int words_init(Words *w) {
    memset(w, 0, sizeof(*w));
    w->cap_ids = w->cap_cps = 1 << 12;
    return words_entries(w, 1 << 10) && words_slots(w, 1 << 12) &&
           grow((void **)&w->ids, w->cap_ids, sizeof(int32_t)) && grow((void **)&w->cps, w->cap_cps, sizeof(int32_t));
}

/* room for `more` values past *n in *p (capacity *cap); 0 when memory runs out. */
static int reserve(int32_t **p, int64_t n, int64_t *cap, int64_t more) {
    if (n + more <= *cap)
        return 1;
    int64_t c = MAX(2 * *cap, n + more);
    if (!grow((void **)p, c, sizeof(int32_t)))
        return 0;
    *cap = c;
    return 1;
}

EXPORT void *words_open(void) {
    Words *w = malloc(sizeof(Words));
    if (w && !words_init(w)) {
        words_free(w);
        free(w);
        w = NULL;
    }
    return w;
}

EXPORT void words_close(void *w) {
    if (w)
        words_free((Words *)w);
    free(w);
}

/* The entry of the word cps[0 .. len), or a new one (its code points copied) while the cache has room;
 * -1 when memory runs out, -2 for a word not kept. *is_new says which. */
static int64_t words_get(Words *w, const int32_t *cps, int64_t len, int *is_new) {
    uint64_t h = hash_cps(cps, len);
    int64_t mask = w->size - 1, s = (int64_t)(h & (uint64_t)mask);
    for (; w->slot[s]; s = (s + 1) & mask) {
        int64_t e = w->slot[s] - 1;
        if (w->hash[e] == h && w->len[e] == len && !memcmp(w->cps + w->at[e], cps, (size_t)len * sizeof(int32_t))) {
            *is_new = 0;
            return e;
        }
    }
    if (w->n >= WORDS_KEPT || w->n_cps + len > CPS_KEPT)
        return -2;
    if ((w->n == w->cap && !words_entries(w, 2 * w->cap)) || !reserve(&w->cps, w->n_cps, &w->cap_cps, len))
        return -1;
    int64_t e = w->n++;
    memcpy(w->cps + w->n_cps, cps, (size_t)len * sizeof(int32_t));
    w->hash[e] = h;
    w->at[e] = w->n_cps;
    w->n_cps += len;
    w->len[e] = (int32_t)len;
    w->slot[s] = e + 1;
    if (2 * w->n > w->size && !words_slots(w, 2 * w->size))
        return -1;
    *is_new = 1;
    return e;
}

/* Merge the waiting words' nodes, store their ids, then append every row's words to out (a reference
 * below 0 is a word not kept, -1 - its first node). Returns the
 * new write position, -1 when the table is not rank-monotone, -2 when memory runs out. */
static int64_t flush_words(Nodes *b, int64_t m, Words *w, const int32_t *wait, int64_t n_wait, const int32_t *refs,
                           const int64_t *row_ref, int64_t nb_rows, int64_t row0, int32_t *out, int64_t o,
                           int64_t *lengths, uint8_t *complete, const Table *t) {
    if (merge_block(b, m, t) < 0)
        return -1;
    for (int64_t q = 0; q < n_wait; q++) {
        int64_t e = wait[q];
        if (!reserve(&w->ids, w->n_ids, &w->cap_ids, 4 * (int64_t)w->len[e])) /* one id per UTF-8 byte at most */
            return -2;
        int64_t got = w->node[e] >= 0 ? word_ids(b, w->node[e], w->ids + w->n_ids) : 0;
        w->id_at[e] = w->n_ids;
        w->n_id[e] = (int32_t)got;
        w->n_ids += got;
    }
    for (int64_t r = 0; r < nb_rows; r++) {
        int64_t count = 0;
        for (int64_t q = row_ref[r]; q < row_ref[r + 1]; q++) {
            int64_t e = refs[q];
            if (e < 0) {
                count += word_ids(b, -1 - e, out + o + count);
                continue;
            }
            memcpy(out + o + count, w->ids + w->id_at[e], (size_t)w->n_id[e] * sizeof(int32_t));
            count += w->n_id[e];
            if (!w->whole[e])
                complete[row0 + r] = 0;
        }
        o += count;
        lengths[row0 + r] += count;
    }
    return o;
}

/* encode_words: (n, k) rows of code points through the reference's byte-level split and the merge table,
 * with the words of cache w. needs[i] bounds the UTF-8 bytes of row i; out holds sum(needs) ids, lengths n
 * zeros, complete n ones. Returns as encode_rows. */
static int64_t encode_words(const int32_t *codes, int64_t n, int64_t k, const int64_t *needs, Split *sp,
                            const Table *t, int32_t *out, int64_t *lengths, uint8_t *complete, Words *w) {
    if (k == 0)
        return 0;
    if (!w->slot && !words_init(w)) /* a cache that ran out of memory before */
        return -2;
    int64_t cap = block_cap(needs, n);
    int64_t wcap = cap + k; /* word references (and rows) per block; a row has at most k words */
    Nodes b;
    int32_t *refs = malloc((size_t)wcap * sizeof(int32_t)), *wait = malloc((size_t)wcap * sizeof(int32_t));
    int64_t *row_ref = malloc((size_t)(wcap + 1) * sizeof(int64_t));
    int ok = nodes_alloc(&b, cap, t->n_ranks) && refs && wait && row_ref;
    /* filled: the bytes of the block's new words; the node buffers are sized by bytes (merges), not nodes */
    int64_t o = ok ? 0 : -2, m = 0, filled = 0, n_refs = 0, nb_rows = 0, n_wait = 0, row0 = 0;
    for (int64_t i = 0; ok && i <= n; i++) {
        if (i == n || filled + needs[i] > cap || n_refs + k > wcap || nb_rows == wcap) {
            row_ref[nb_rows] = n_refs;
            o = flush_words(&b, m, w, wait, n_wait, refs, row_ref, nb_rows, row0, out, o, lengths, complete, t);
            if (o < 0 || i == n)
                break;
            m = filled = n_refs = nb_rows = n_wait = 0;
            row0 = i;
        }
        const int32_t *row = codes + i * k;
        word_starts(row, k, sp);
        row_ref[nb_rows++] = n_refs;
        for (int64_t j0 = 0, j1; j0 < k; j0 = j1) {
            for (j1 = j0 + 1; j1 < k && !sp->start[j1]; j1++) {
            }
            int is_new;
            int64_t e = words_get(w, row + j0, j1 - j0, &is_new);
            if (e == -2) { /* not kept: merged in this block, its ids read straight from the nodes */
                uint8_t whole = 1;
                int64_t m2 = word_nodes(row + j0, j1 - j0, m, sp, &b, &whole, &filled);
                if (!whole)
                    complete[i] = 0;
                if (m2 > m)
                    refs[n_refs++] = (int32_t)(-1 - m);
                m = m2;
                continue;
            }
            if (e < 0) {
                o = -2;
                ok = 0;
                break;
            }
            if (is_new) {
                w->whole[e] = 1;
                int64_t m2 = word_nodes(row + j0, j1 - j0, m, sp, &b, &w->whole[e], &filled);
                w->node[e] = m2 > m ? (int32_t)m : -1; /* -1: every byte was dropped, no ids */
                w->n_id[e] = -1;
                wait[n_wait++] = (int32_t)e; /* every new word: ids are stored in entry order */
                m = m2;
            }
            refs[n_refs++] = (int32_t)e;
        }
    }
    nodes_free(&b);
    if (o < 0) { /* words still waiting for a merge must not stay */
        words_free(w);
        if (!words_init(w))
            words_free(w);
    }
    free(refs);
    free(wait);
    free(row_ref);
    return o;
}

EXPORT int64_t encode_symbol_rows(const int32_t *codes, int64_t n, int64_t k, const int32_t *symbol_ids,
                                  const int64_t *table_keys, int64_t n_keys, const int32_t *table_ranks,
                                  const int32_t *left_of, const int32_t *right_of, const int32_t *new_of,
                                  const int32_t *self_rank, int64_t n_ranks, int64_t n_ids, int32_t *out,
                                  int64_t *lengths, const int64_t *needs) {
    Table t = {n_keys ? table_keys : NULL, n_keys, table_ranks, left_of, right_of, new_of, self_rank, n_ranks, n_ids};
    return encode_rows(codes, n, k, needs, symbol_ids, &t, out, lengths);
}

/* The reference byte-level BPE: needs[i] is row i's UTF-8 byte count; complete (n) comes filled with 1; cache
 * from words_open, used by one call at a time. */
EXPORT int64_t encode_byte_rows(const int32_t *codes, int64_t n, int64_t k, const int8_t *classes,
                                const uint8_t *first_b, const uint8_t *last_b, const int8_t *width,
                                const uint8_t *inner, const int32_t *byte_ids, const int64_t *table_keys,
                                int64_t n_keys, const int32_t *table_ranks, const int32_t *left_of,
                                const int32_t *right_of, const int32_t *new_of, const int32_t *self_rank,
                                int64_t n_ranks, int64_t n_ids, int32_t *out, int64_t *lengths, uint8_t *complete,
                                const int64_t *needs, void *cache) {
    Table t = {n_keys ? table_keys : NULL, n_keys, table_ranks, left_of, right_of, new_of, self_rank, n_ranks, n_ids};
    Split sp = {classes, first_b, last_b, width, inner, byte_ids, malloc((size_t)MAX(k, 1)),
                malloc((size_t)MAX(k, 1)), malloc((size_t)MAX(k, 1) * sizeof(int64_t))};
    int64_t o = -2;
    if (sp.cls && sp.start && sp.apos)
        o = encode_words(codes, n, k, needs, &sp, &t, out, lengths, complete, (Words *)cache);
    free(sp.cls);
    free(sp.start);
    free(sp.apos);
    return o;
}

/* ---------------------------------------------------------------------------------------------- */
/* Decode. */

/* Ragged ids (row i: flat[starts[i] .. starts[i] + lengths[i])) -> out[i, :k], each token's own values
 * (vals[off[id] .. off[id] + len[id]]; the caller's table, already dequantized). state[i]: 0 valid; 1 an
 * id out of range; 2 the wrong number of values; 3 a token that is not whole values (whole[id] == 0; the
 * caller decodes that row another way). Rows that are not valid hold zeros. */
EXPORT void tokens_to_values(const int64_t *flat, const int64_t *starts, const int64_t *lengths, int64_t n, int64_t k,
                             const double *vals, const int64_t *off, const int64_t *len, const uint8_t *whole,
                             int64_t n_vocab, double *out, int8_t *state) {
    for (int64_t i = 0; i < n; i++) {
        const int64_t *ids = flat + starts[i];
        double *row = out + i * k;
        int64_t count = 0;
        int8_t st = 0;
        for (int64_t t = 0; t < lengths[i]; t++) {
            int64_t id = ids[t];
            if (id < 0 || id >= n_vocab) {
                st = 1;
                break;
            }
            if (!whole[id]) {
                st = 3;
                break;
            }
            int64_t c = len[id];
            if (count + c > k) {
                st = 2;
                break;
            }
            const double *v = vals + off[id];
            for (int64_t j = 0; j < c; j++)
                row[count + j] = v[j];
            count += c;
        }
        if (st == 0 && count != k)
            st = 2;
        if (st)
            for (int64_t j = 0; j < k; j++)
                row[j] = 0.0;
        state[i] = st;
    }
}

/* out = the bytes table[offsets[id] .. offsets[id] + lengths[id]) of every id, back to back. */
EXPORT void gather_bytes(const int64_t *ids, int64_t n, const uint8_t *table, const int64_t *offsets,
                         const int64_t *lengths, uint8_t *out) {
    int64_t o = 0;
    for (int64_t i = 0; i < n; i++) {
        const uint8_t *src = table + offsets[ids[i]];
        for (int64_t j = 0; j < lengths[ids[i]]; j++)
            out[o++] = src[j];
    }
}

/* ---------------------------------------------------------------------------------------------- */
/* Rows of integers -> VLM ids: each value's ids from the table (t_flat[t_off[v] .. + t_len[v])), the
 * separator's ids between values. With out NULL, returns the ids it would write, or -1 when a value has
 * no table entry (the caller then renders the rows as text); else writes them and the row lengths. */
EXPORT int64_t text_ids(const int64_t *vals, const int64_t *counts, int64_t n_rows, const int64_t *t_flat,
                        const int64_t *t_off, const int64_t *t_len, int64_t n_table, const int64_t *sep, int64_t n_sep,
                        int32_t *out, int64_t *lengths) {
    int64_t total = 0, n_vals = 0;
    for (int64_t i = 0; i < n_rows; i++) {
        n_vals += counts[i];
        if (counts[i] > 1)
            total += (counts[i] - 1) * n_sep;
    }
    for (int64_t j = 0; j < n_vals; j++) {
        if (vals[j] < 0 || vals[j] >= n_table)
            return -1;
        total += t_len[vals[j]];
    }
    if (!out)
        return total;
    int64_t o = 0, j = 0;
    for (int64_t i = 0; i < n_rows; i++) {
        int64_t start = o;
        for (int64_t t = 0; t < counts[i]; t++, j++) {
            if (t)
                for (int64_t s = 0; s < n_sep; s++)
                    out[o++] = (int32_t)sep[s];
            for (int64_t s = t_off[vals[j]]; s < t_off[vals[j]] + t_len[vals[j]]; s++)
                out[o++] = (int32_t)t_flat[s];
        }
        lengths[i] = o - start;
    }
    return total;
}

/* VLM ids -> integers, the inverse of text_ids when every digit and the separator is one token.
 * codes[id]: 0..9 a digit, 10 the separator, -1 anything else (ids outside 0..n_codes - 1 too). state[i]:
 * 0 the row is numbers of 1..width digits without a leading zero, one separator between two (or the row
 * is empty); its counts[i] values go to vals. 2 such a row holding a value above max_value (its values are
 * written too, for the message). 1 anything else: no values; the caller reads that row as text. vals
 * holds at most one value per id. Returns the values written. */
EXPORT int64_t parse_digits(const int64_t *flat, const int64_t *lengths, int64_t n, const int8_t *codes,
                            int64_t n_codes, int64_t width, int64_t max_value, int64_t *vals, int64_t *counts,
                            int8_t *state) {
    int64_t o = 0, p = 0;
    for (int64_t i = 0; i < n; i++) {
        const int64_t *ids = flat + p;
        int64_t len = lengths[i], start = o, digits = 0, v = 0;
        int8_t st = 0;
        p += len;
        for (int64_t t = 0; t < len && !st; t++) {
            int c = ids[t] >= 0 && ids[t] < n_codes ? codes[ids[t]] : -1;
            if (c < 0 || (c == 10 && digits == 0) || (c < 10 && digits == 1 && v == 0) || (c < 10 && digits == width))
                st = 1; /* not a digit; a separator first or after one; a leading zero; too many digits */
            else if (c == 10) {
                vals[o++] = v;
                digits = v = 0;
            } else {
                v = v * 10 + c;
                digits++;
            }
        }
        if (!st && len) {
            if (digits == 0)
                st = 1; /* the row ends with a separator */
            else
                vals[o++] = v;
        }
        for (int64_t j = start; j < o && !st; j++)
            if (vals[j] > max_value)
                st = 2;
        if (st == 1)
            o = start;
        counts[i] = o - start;
        state[i] = st;
    }
    return o;
}

/* ---------------------------------------------------------------------------------------------- */
/* advtok/verify.py's rows: head + actions[m] + suffix, padded to width on the left or right. ids comes
 * filled with pad_id, attention and loss with zeros. The loss mask is True on [lo_in, len - n_suf +
 * hi_extra) of each row's own tokens; position_ids are max(col - start, 0); loss_rows/loss_cols list the
 * loss mask's cells in row-major order. */
EXPORT void layout_rows(const int64_t *head, int64_t n_head, const int64_t *flat, const int64_t *act_len,
                        int64_t m_rows, const int64_t *suffix, int64_t n_suf, int left, int64_t lo_in,
                        int64_t hi_extra, int64_t width, int64_t *ids, int64_t *attention, uint8_t *loss,
                        int64_t *position, int64_t *starts, int64_t *loss_rows, int64_t *loss_cols) {
    int64_t o = 0, t_loss = 0;
    for (int64_t m = 0; m < m_rows; m++) {
        int64_t seq = n_head + act_len[m] + n_suf, s = left ? width - seq : 0;
        int64_t *row = ids + m * width, c = s;
        starts[m] = s;
        for (int64_t i = 0; i < n_head; i++)
            row[c++] = head[i];
        for (int64_t i = 0; i < act_len[m]; i++)
            row[c++] = flat[o + i];
        o += act_len[m];
        for (int64_t i = 0; i < n_suf; i++)
            row[c++] = suffix[i];
        for (c = s; c < s + seq; c++)
            attention[m * width + c] = 1;
        for (c = s + lo_in; c < s + n_head + act_len[m] + hi_extra; c++) {
            loss[m * width + c] = 1;
            loss_rows[t_loss] = m;
            loss_cols[t_loss++] = c;
        }
        for (c = 0; c < width; c++)
            position[m * width + c] = c > s ? c - s : 0;
    }
}
