/* The FAST encode path without numba: quantize and advtok's symbol BPE, compiled when advtok is installed.
 *
 * Plain C99 loaded with ctypes (advtok/_native.py), which releases the GIL around every call. Each
 * function is a line-for-line port of a numba kernel, so both give the same bits:
 *
 *   quantize_f32 / quantize_f64   advtok/_kernels.py::quantize
 *   dct_f64, dct_quantize_f64     advtok/stages.py::DCT.sums, then quantize (advtok's own FAST)
 *   build_table                   advtok/_merge_jit.py::build_table
 *   encode_symbol_rows            advtok/_merge_jit.py::encode_symbol_rows and what it calls
 *
 * Read the docstrings there for the run-node merge; the comments here only mark where C differs.
 * Arrays come in C-contiguous with the dtypes the loader checks; callers own every output array.
 */

#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#if defined(_WIN32)
#define EXPORT __declspec(dllexport)
#else
#define EXPORT __attribute__((visibility("default")))
#endif

/* ---------------------------------------------------------------------------------------------- */
/* quantize: out[i] = rint(coef[i] * scale) - offset, clipped to [0, high] (no upper clip if high < 0). */

/* numba's float -> int64 is x86's cvtt: out-of-range values and NaN become INT64_MIN. C leaves the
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

EXPORT void quantize_f32(const float *coef, int64_t size, float scale, int64_t offset, int64_t high, int32_t *out,
                         int64_t *stats) {
    QUANTIZE_BODY(rintf)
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
/* The merge table. */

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

#define BLOCK (1 << 12) /* symbols merged together, as advtok._merge_jit.BLOCK */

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

/* Queue node under rank r2 (-1: no merge) while merging rank r; -1 once a rank does not come after r. */
static inline int64_t queue(Nodes *b, int64_t used, int32_t node, int64_t r2, int64_t r) {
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

#define MAX(a, b) ((a) > (b) ? (a) : (b))
#define MIN(a, b) ((a) < (b) ? (a) : (b))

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
                    if (after >= 0 && !wstart[after]) {
                        int64_t r2 = rank_of(t, x, sym[after]);
                        used = queue(b, used, tn, r2, r);
                        hi = MAX(hi, r2);
                    }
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
            if (cnt[zn] >= 2) {
                used = queue(b, used, zn, t->self_rank[z], r);
                hi = MAX(hi, (int64_t)t->self_rank[z]);
            }
            if (!wstart[zn]) {
                int64_t r2 = rank_of(t, sym[prv[zn]], z);
                used = queue(b, used, prv[zn], r2, r);
                hi = MAX(hi, r2);
            }
            after = nxt[zn];
            if (after >= 0 && !wstart[after]) {
                int64_t r2 = rank_of(t, z, sym[after]);
                used = queue(b, used, zn, r2, r);
                hi = MAX(hi, r2);
            }
            if (used < 0)
                return -1;
        }
    }
    return n;
}

/* _flush: link and merge the m run nodes of a block holding rows row0 .. row0 + nb_rows - 1, then append
 * each row's ids to out. Returns the new write position, or -1 when the table is not rank-monotone.
 * out never grows: a row yields at most one id per symbol, and the caller sized out for all symbols. */
static int64_t flush(Nodes *b, int64_t m, int64_t row0, int64_t nb_rows, const int64_t *row_first, int32_t *out,
                     int64_t o, int64_t *lengths, const Table *t) {
    for (int64_t i = 0; i < m; i++) {
        b->prv[i] = (int32_t)(i - 1);
        b->nxt[i] = (int32_t)(i + 1);
    }
    if (m)
        b->nxt[m - 1] = -1;
    if (merge_runs(b, m, t) < 0)
        return -1;
    for (int64_t r = 0; r < nb_rows; r++) {
        int64_t i = row_first[r];
        int64_t end = r + 1 < nb_rows ? row_first[r + 1] : m;
        if (i == end)
            continue; /* a row with no symbols */
        int64_t stop = r + 1 < nb_rows ? end : -1;
        while (i != stop) {
            int32_t c = b->cnt[i];
            for (int32_t j = 0; j < c; j++)
                out[o++] = b->sym[i];
            lengths[row0 + r] += c;
            i = b->nxt[i];
        }
    }
    return o;
}

/* encode_symbol_rows: (n, k) rows of codes, each row one word of the symbols symbol_ids[code], through
 * the merge table. out holds n * k ids, lengths n zeros. Returns the ids written, -1 when the table is
 * not rank-monotone (the caller falls back to HF tokenizers), -2 when memory runs out. */
EXPORT int64_t encode_symbol_rows(const int32_t *codes, int64_t n, int64_t k, const int32_t *symbol_ids,
                                  const int64_t *table_keys, int64_t n_keys, const int32_t *table_ranks,
                                  const int32_t *left_of, const int32_t *right_of, const int32_t *new_of,
                                  const int32_t *self_rank, int64_t n_ranks, int64_t n_ids, int32_t *out,
                                  int64_t *lengths) {
    Table t = {n_keys ? table_keys : NULL, n_keys, table_ranks, left_of, right_of, new_of, self_rank, n_ranks, n_ids};
    int64_t total = n * k, longest = n ? k : 0;
    int64_t cap = MAX(MAX(MIN((int64_t)BLOCK, total), longest), 1); /* small batches touch small buffers */
    int64_t max_rows = MIN(cap, n) + 1;
    Nodes b;
    int64_t *row_first = malloc((size_t)(max_rows + 1) * sizeof(int64_t));
    int ok = nodes_alloc(&b, cap, n_ranks) && row_first;
    int64_t o = 0, m = 0, filled = 0, nb_rows = 0, row0 = 0;
    for (int64_t i = 0; ok && i <= n; i++) {
        if (i == n || filled + k > cap || nb_rows == max_rows) {
            o = flush(&b, m, row0, nb_rows, row_first, out, o, lengths, &t);
            if (o < 0 || i == n)
                break;
            m = 0;
            filled = 0;
            nb_rows = 0;
            row0 = i;
        }
        filled += k;
        row_first[nb_rows] = m;
        const int32_t *row = codes + i * k;
        for (int64_t j = 0; j < k; j++) {
            int32_t s = symbol_ids[row[j]];
            if (j && b.sym[m - 1] == s) {
                b.cnt[m - 1] += 1; /* the run goes on */
                continue;
            }
            b.sym[m] = s;
            b.cnt[m] = 1;
            b.wstart[m] = j == 0;
            m++;
        }
        nb_rows++;
        row_first[nb_rows] = m;
    }
    nodes_free(&b);
    free(row_first);
    return ok ? o : -2;
}
