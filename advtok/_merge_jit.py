"""Compiled BPE merging (numba, the ``speed`` extra): HF tokenizers' merge result, all words in one pass.

HF tokenizers merges each word with a priority queue ordered by (merge rank,
position). A BPE merge table has one property that makes a queue unneeded: a
pair that contains the token a merge just made always ranks after that merge
(the token did not exist before it). So every word applies its merges in
non-decreasing rank order, and all words can be processed together, rank by
rank, from buckets; inside a bucket positions run left to right, which is the
queue's tie-break. Should a table break that property, the function says so
and the caller falls back to HF tokenizers.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _lookup(table_keys, table_vals, key):
    """Open-addressing hash lookup of a pair key; -1 when absent."""
    mask = table_keys.size - 1
    h = (key * 0x9E3779B97F4A7C15) >> 20 & mask
    while True:
        k = table_keys[h]
        if k == key:
            return table_vals[h]
        if k == -1:
            return -1
        h = (h + 1) & mask


@njit(cache=True, nogil=True)
def build_table(keys):
    """Hash table from pair key to its index in ``keys``."""
    size = 1
    while size < 4 * max(keys.size, 1):
        size <<= 1
    table_keys = np.full(size, -1, dtype=np.int64)
    table_vals = np.full(size, -1, dtype=np.int64)
    mask = size - 1
    for i in range(keys.size):
        h = (keys[i] * 0x9E3779B97F4A7C15) >> 20 & mask
        while table_keys[h] != -1:
            h = (h + 1) & mask
        table_keys[h] = keys[i]
        table_vals[h] = i
    return table_keys, table_vals


BLOCK = 1 << 12  # symbols merged together; small enough to stay in cache


@njit(cache=True, nogil=True)
def merge_words(symbols, word_len, table_keys, table_vals, ranks, news, n_ids):
    """Ragged initial symbols (-1 = no id, dropped) -> (merged flat ids, lengths, ok)."""
    n_words = word_len.size
    n_ranks = 1
    for r in ranks:
        if r + 1 > n_ranks:
            n_ranks = r + 1
    longest = 0
    for w in range(n_words):
        longest = max(longest, word_len[w])
    size = max(BLOCK, longest) + 1
    sym = np.empty(size, dtype=np.int32)
    nxt = np.empty(size, dtype=np.int32)
    prv = np.empty(size, dtype=np.int32)
    first = np.empty(size, dtype=np.int32)
    head = np.full(n_ranks, -1, dtype=np.int32)
    pool_pos = np.empty(3 * size, dtype=np.int32)
    pool_next = np.empty(3 * size, dtype=np.int32)
    buf = np.empty(3 * size, dtype=np.int32)
    # Per merge rank: the pair it merges (keys are left * n_ids + right) and where it sits in `news`.
    left_of = np.full(n_ranks, -1, dtype=np.int64)
    right_of = np.full(n_ranks, -1, dtype=np.int64)
    rank_to_m = np.zeros(n_ranks, dtype=np.int64)
    for i in range(table_keys.size):
        m = table_vals[i]
        if m >= 0:
            rank_to_m[ranks[m]] = m
            left_of[ranks[m]] = table_keys[i] // n_ids
            right_of[ranks[m]] = table_keys[i] % n_ids
    out = np.empty(symbols.size, dtype=np.int64)
    out_len = np.zeros(n_words, dtype=np.int64)
    o = 0
    j = 0
    w0 = 0
    while w0 < n_words:
        # One block: whole words, up to BLOCK symbols (or one longer word).
        w1 = w0
        count = 0
        while w1 < n_words and (w1 == w0 or count + word_len[w1] <= BLOCK):
            count += word_len[w1]
            w1 += 1
        n = 0
        for w in range(w0, w1):
            last = -1
            first[w - w0] = -1
            for _ in range(word_len[w]):
                s = symbols[j]
                j += 1
                if s < 0:
                    continue
                sym[n] = s
                prv[n] = last
                nxt[n] = -1
                if last >= 0:
                    nxt[last] = n
                else:
                    first[w - w0] = n
                last = n
                n += 1
        if not _merge_block(sym, nxt, prv, n, head, pool_pos, pool_next, buf, table_keys, table_vals, ranks, news,
                            n_ids, n_ranks, left_of, right_of, rank_to_m):
            return out[:0], out_len, False
        for w in range(w0, w1):
            i = first[w - w0]
            while i >= 0:
                out[o] = sym[i]
                o += 1
                out_len[w] += 1
                i = nxt[i]
        w0 = w1
    return out[:o], out_len, True


@njit(cache=True, nogil=True)
def _merge_block(sym, nxt, prv, n, head, pool_pos, pool_next, buf, table_keys, table_vals, ranks, news, n_ids,
                 n_ranks, left_of, right_of, rank_to_m):
    used = 0
    lo_rank = n_ranks
    # Initial pairs, pushed right to left so that each bucket lists them left to right.
    for i in range(n - 1, -1, -1):
        if nxt[i] >= 0:
            m = _lookup(table_keys, table_vals, np.int64(sym[i]) * n_ids + sym[nxt[i]])
            if m >= 0:
                r = ranks[m]
                pool_pos[used] = i
                pool_next[used] = head[r]
                head[r] = used
                used += 1
                lo_rank = min(lo_rank, r)
    ok = True
    for r in range(lo_rank, n_ranks):
        e = head[r]
        if e < 0:
            continue
        count = 0
        ordered = True
        while e >= 0:
            buf[count] = pool_pos[e]
            if count and buf[count] < buf[count - 1]:
                ordered = False
            count += 1
            e = pool_next[e]
        head[r] = -1
        if not ordered:
            buf[:count].sort()
        want_left, want_right, new_id = left_of[r], right_of[r], news[rank_to_m[r]]
        for t in range(count):
            pos = buf[t]
            right = nxt[pos]
            if right < 0 or sym[pos] != want_left or sym[right] != want_right:
                continue  # stale: the pair changed since it was queued
            sym[pos] = new_id
            sym[right] = -1
            after = nxt[right]
            nxt[pos] = after
            if after >= 0:
                prv[after] = pos
            for side in range(2):
                a = prv[pos] if side == 0 else pos
                b = pos if side == 0 else after
                if a >= 0 and b >= 0:
                    m2 = _lookup(table_keys, table_vals, np.int64(sym[a]) * n_ids + sym[b])
                    if m2 >= 0:
                        r2 = ranks[m2]
                        if r2 <= r:
                            ok = False
                        pool_pos[used] = a
                        pool_next[used] = head[r2]
                        head[r2] = used
                        used += 1
        if not ok:
            head[:] = -1
            return False
    return True


_L, _N, _O, _W, _P = 0, 1, 2, 3, 4


@njit(cache=True, nogil=True)
def split_to_bytes(codes, classes, first_b, last_b, width, inner, byte_ids):
    """Rows of code points -> the byte-level symbols of their words, split as the reference splits.

    Words follow the GPT-2 pattern (see ``advtok.bpe.gpt2_word_starts``, which this mirrors) and
    are cut further where no token holds the byte pair. Returns (symbols, word lengths in bytes,
    row of each word); a symbol of -1 is a byte the vocabulary has no id for.
    """
    n, k = codes.shape
    total = 0
    for i in range(n):
        for j in range(k):
            total += width[codes[i, j]]
    symbols = np.empty(total, dtype=np.int64)
    word_len = np.empty(n * k, dtype=np.int64)
    word_row = np.empty(n * k, dtype=np.int64)
    start = np.empty(k, dtype=np.bool_)
    cls = np.empty(k, dtype=np.int64)
    o = 0
    w = -1
    for i in range(n):
        row = codes[i]
        for j in range(k):
            cls[j] = classes[row[j]]
        for j in range(k):
            g = _W if cls[j] >= _W else cls[j]
            gp = _W if j and cls[j - 1] >= _W else (cls[j - 1] if j else -1)
            start[j] = j == 0 or g != gp
        for j in range(k - 1):
            if cls[j] >= _W and cls[j + 1] < _W:  # the last whitespace before a word stands alone ...
                start[j] = True
                if cls[j] == _P:  # ... and a plain space there joins the next word
                    start[j + 1] = False
        # Contractions where an apostrophe starts a word (collected first, as the array version does).
        n_apos = 0
        for j in range(k):
            if row[j] == 39 and start[j]:
                n_apos += 1
        apos = np.empty(n_apos, dtype=np.int64)
        n_apos = 0
        for j in range(k):
            if row[j] == 39 and start[j]:
                apos[n_apos] = j
                n_apos += 1
        for a in apos:
            length = 0
            if a + 1 < k:
                c1 = row[a + 1]
                if c1 == 115 or c1 == 116 or c1 == 109 or c1 == 100:  # s t m d
                    length = 2
                elif a + 2 < k:
                    c2 = row[a + 2]
                    if (c1 == 114 and c2 == 101) or (c1 == 118 and c2 == 101) or (c1 == 108 and c2 == 108):
                        length = 3  # re ve ll
            if length:
                for t in range(a + 1, a + length):
                    start[t] = False
                if a + length < k:
                    start[a + length] = True
        for j in range(1, k):
            if not inner[last_b[row[j - 1]], first_b[row[j]]]:
                start[j] = True
        for j in range(k):
            if start[j]:
                w += 1
                word_len[w] = 0
                word_row[w] = i
            cp = row[j]
            nb = width[cp]
            if nb == 1:
                symbols[o] = byte_ids[cp]
            elif nb == 2:
                symbols[o] = byte_ids[0xC0 | (cp >> 6)]
                symbols[o + 1] = byte_ids[0x80 | (cp & 0x3F)]
            elif nb == 3:
                symbols[o] = byte_ids[0xE0 | (cp >> 12)]
                symbols[o + 1] = byte_ids[0x80 | ((cp >> 6) & 0x3F)]
                symbols[o + 2] = byte_ids[0x80 | (cp & 0x3F)]
            else:
                symbols[o] = byte_ids[0xF0 | (cp >> 18)]
                symbols[o + 1] = byte_ids[0x80 | ((cp >> 12) & 0x3F)]
                symbols[o + 2] = byte_ids[0x80 | ((cp >> 6) & 0x3F)]
                symbols[o + 3] = byte_ids[0x80 | (cp & 0x3F)]
            o += nb
            word_len[w] += nb
    return symbols, word_len[: w + 1], word_row[: w + 1]


@njit(cache=True, nogil=True)
def gather_bytes(ids, table, offsets, lengths):
    """Concatenate the byte strings ``table[offsets[i]:offsets[i] + lengths[i]]`` of every id."""
    total = 0
    for t in ids:
        total += lengths[t]
    out = np.empty(total, dtype=np.uint8)
    o = 0
    for t in ids:
        s = offsets[t]
        for j in range(lengths[t]):
            out[o + j] = table[s + j]
        o += lengths[t]
    return out


@njit(cache=True, nogil=True)
def tokens_to_codes(flat, lengths, k, cp_flat, cp_off, cp_len, whole, n_vocab):
    """Ragged ids -> (codes (N, K), state (N,)) through each token's own code points.

    state: 0 valid; 1 an id out of range; 2 wrong number of values; 3 a token that is not whole
    UTF-8 characters (the caller decodes that row from bytes instead).
    """
    n = lengths.size
    codes = np.zeros((n, k), dtype=np.int64)
    state = np.zeros(n, dtype=np.int64)
    o = 0
    for i in range(n):
        count = 0
        for t in range(lengths[i]):
            tid = flat[o + t]
            if tid < 0 or tid >= n_vocab:
                state[i] = 1
                break
            if not whole[tid]:
                state[i] = 3
                break
            s = cp_off[tid]
            for j in range(cp_len[tid]):
                if count < k:
                    codes[i, count] = cp_flat[s + j]
                count += 1
        if state[i] == 0 and count != k:
            state[i] = 2
        o += lengths[i]
    return codes, state
