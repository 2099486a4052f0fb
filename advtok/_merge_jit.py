"""Compiled BPE encoding (numba, the ``speed`` extra): HF tokenizers' merge result, many rows per call.

HF tokenizers merges each word with a priority queue ordered by (merge rank,
position). A BPE merge table has one property that makes a queue unneeded: a
pair that contains the token a merge just made always ranks after that merge
(the token did not exist before it). So every word applies its merges in
non-decreasing rank order, and all words of a block can be processed
together, rank by rank, from buckets. Inside a bucket the order matters only
for a pair of two equal symbols ``(x, x)``, whose occurrences can overlap; the
queue then pairs each run of ``x`` from its left end, and so does the loop
here. Should a table break the rank property, the functions say so and the
caller falls back to HF tokenizers.

Words of a block live in one linked list; a word-start flag on a node stops
pairs from forming across it.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


@njit(cache=True, inline="always")
def _slot(key, mask):
    return np.int64((np.uint64(key) * _GOLDEN) >> np.uint64(40)) & mask


@njit(cache=True, inline="always")
def _rank(table_keys, table_ranks, left, right, n_ids):
    """Merge rank of the pair (left, right); -1 when the table has no such merge.

    A table with no keys is dense: ``table_ranks[left * n_ids + right]``.
    """
    key = np.int64(left) * n_ids + right
    if table_keys.size == 0:
        return np.int64(table_ranks[key])
    mask = table_keys.size - 1
    h = _slot(key, mask)
    while True:
        k = table_keys[h]
        if k == key:
            return np.int64(table_ranks[h])
        if k == -1:
            return np.int64(-1)
        h = (h + 1) & mask


@njit(cache=True, nogil=True)
def build_table(keys, ranks):
    """Open-addressing hash table from pair key (left * n_ids + right) to merge rank.

    A pair listed twice keeps its last rank, as HF tokenizers' merge map does.
    """
    size = 1
    while size < 4 * max(keys.size, 1):
        size <<= 1
    table_keys = np.full(size, -1, dtype=np.int64)
    table_ranks = np.full(size, -1, dtype=np.int32)
    mask = size - 1
    for i in range(keys.size):
        h = _slot(keys[i], mask)
        while table_keys[h] != -1 and table_keys[h] != keys[i]:
            h = (h + 1) & mask
        if table_keys[h] == -1 or ranks[i] > table_ranks[h]:
            table_keys[h] = keys[i]
            table_ranks[h] = ranks[i]
    return table_keys, table_ranks


BLOCK = 1 << 12  # symbols merged together; small enough to stay in cache


@njit(cache=True, inline="always")
def _push(pool_pos, pool_next, head, used, node, r):
    pool_pos[used] = node
    pool_next[used] = head[r]
    head[r] = used
    return used + 1


@njit(cache=True, inline="always")
def _queue(pool_pos, pool_next, head, used, node, r2, r):
    """Queue ``node`` under rank r2 (-1: no merge) while merging rank r; -1 once a rank does not come after r."""
    if used < 0 or r2 < 0:
        return used
    if r2 <= r:
        return -1
    return _push(pool_pos, pool_next, head, used, node, r2)


@njit(cache=True, inline="always")
def _unlink(node, nxt, prv, sym):
    a, b = prv[node], nxt[node]
    if a >= 0:
        nxt[a] = b
    if b >= 0:
        prv[b] = a
    sym[node] = -1


@njit(cache=True, nogil=True)
def _merge_runs(sym, cnt, nxt, prv, wstart, n, head, pool_pos, pool_next, table_keys, table_ranks, left_of,
                right_of, new_of, self_rank, n_ids):
    """Merge a block of run nodes in place. Returns the node count, or -1 when the table is not rank-monotone.

    Node i stands for ``cnt[i]`` consecutive copies of the symbol ``sym[i]``
    (merged-away nodes get sym -1). Neighbouring nodes of one word never share
    a symbol, so a pair ``(x, x)`` lives inside a node, and ``(x, y)`` at the
    border of two. Merging ``(x, x)`` halves a run as pairing it from the left
    would; merging ``(x, y)`` takes one symbol from each side.
    """
    used = 0
    lo = head.size
    hi = -1
    for i in range(n):
        if cnt[i] >= 2 and self_rank[sym[i]] >= 0:
            used = _push(pool_pos, pool_next, head, used, i, self_rank[sym[i]])
            lo = min(lo, self_rank[sym[i]])
            hi = max(hi, self_rank[sym[i]])
        if i + 1 < n and not wstart[i + 1]:
            r = _rank(table_keys, table_ranks, sym[i], sym[i + 1], n_ids)
            if r >= 0:
                used = _push(pool_pos, pool_next, head, used, i, r)
                lo = min(lo, r)
                hi = max(hi, r)
    r = lo
    while r <= hi:
        e = head[r]
        head[r] = -1
        x, y, z = left_of[r], right_of[r], new_of[r]
        while e >= 0:
            p = pool_pos[e]
            e = pool_next[e]
            if sym[p] != x:
                continue  # stale: the node changed since it was queued
            if x == y:
                c = cnt[p]
                if c < 2:
                    continue
                zn = p
                sym[p] = z
                cnt[p] = c // 2
                if c % 2:  # the odd copy of x stays, right of the new run
                    t = n
                    n += 1
                    sym[t] = x
                    cnt[t] = 1
                    wstart[t] = False
                    after = nxt[p]
                    prv[t] = p
                    nxt[t] = after
                    nxt[p] = t
                    if after >= 0:
                        prv[after] = t
                    if after >= 0 and not wstart[after]:
                        r2 = _rank(table_keys, table_ranks, x, sym[after], n_ids)
                        used = _queue(pool_pos, pool_next, head, used, t, r2, r)
                        hi = max(hi, r2)
            else:
                q = nxt[p]
                if q < 0 or wstart[q] or sym[q] != y:
                    continue
                if cnt[p] == 1:
                    zn = p
                    sym[p] = z
                    if cnt[q] == 1:
                        _unlink(q, nxt, prv, sym)
                    else:
                        cnt[q] -= 1
                elif cnt[q] == 1:
                    cnt[p] -= 1
                    zn = q
                    sym[q] = z
                else:
                    cnt[p] -= 1
                    cnt[q] -= 1
                    zn = n
                    n += 1
                    sym[zn] = z
                    cnt[zn] = 1
                    wstart[zn] = False
                    prv[zn] = p
                    nxt[zn] = q
                    nxt[p] = zn
                    prv[q] = zn
            # Runs stay maximal: absorb a neighbour that now holds z too.
            if not wstart[zn] and sym[prv[zn]] == z:
                left = prv[zn]
                cnt[left] += cnt[zn]
                _unlink(zn, nxt, prv, sym)
                zn = left
            after = nxt[zn]
            if after >= 0 and not wstart[after] and sym[after] == z:
                cnt[zn] += cnt[after]
                _unlink(after, nxt, prv, sym)
            # Queue the pairs the new run takes part in.
            if cnt[zn] >= 2:
                used = _queue(pool_pos, pool_next, head, used, zn, self_rank[z], r)
                hi = max(hi, self_rank[z])
            if not wstart[zn]:
                r2 = _rank(table_keys, table_ranks, sym[prv[zn]], z, n_ids)
                used = _queue(pool_pos, pool_next, head, used, prv[zn], r2, r)
                hi = max(hi, r2)
            after = nxt[zn]
            if after >= 0 and not wstart[after]:
                r2 = _rank(table_keys, table_ranks, z, sym[after], n_ids)
                used = _queue(pool_pos, pool_next, head, used, zn, r2, r)
                hi = max(hi, r2)
            if used < 0:
                return -1
        r += 1
    return n


@njit(cache=True, nogil=True)
def _flush(sym, cnt, nxt, prv, wstart, m, rows, row_first, out, o, lengths, head, pool_pos, pool_next, table_keys,
           table_ranks, left_of, right_of, new_of, self_rank, n_ids):
    """Link and merge the m run nodes of a block, then append each row's ids to ``out``. Returns (out, o, ok)."""
    for t in range(m):
        prv[t] = t - 1
        nxt[t] = t + 1
    if m:
        nxt[m - 1] = -1
    if _merge_runs(sym, cnt, nxt, prv, wstart, m, head, pool_pos, pool_next, table_keys, table_ranks, left_of,
                   right_of, new_of, self_rank, n_ids) < 0:
        return out, o, False
    for b in range(rows.size):
        t = row_first[b]
        end = row_first[b + 1] if b + 1 < rows.size else m
        if t == end:
            continue  # a row with no symbols
        stop = end if b + 1 < rows.size else -1
        while t != stop:
            c = cnt[t]
            if o + c > out.size:
                grown = np.empty(max(2 * out.size, o + c), dtype=np.int32)
                grown[:o] = out[:o]
                out = grown
            for _ in range(c):
                out[o] = sym[t]
                o += 1
            lengths[rows[b]] += c
            t = nxt[t]
    return out, o, True


@njit(cache=True, nogil=True)
def _buffers(cap, n_ranks):
    """Node arrays for a block of up to ``cap`` symbols.

    A block of s symbols has at most s nodes to start with and at most s - 1 merges, each adding
    at most one node and queueing at most four pairs.
    """
    sym = np.empty(2 * cap + 1, dtype=np.int32)
    cnt = np.empty(2 * cap + 1, dtype=np.int32)
    nxt = np.empty(2 * cap + 1, dtype=np.int32)
    prv = np.empty(2 * cap + 1, dtype=np.int32)
    wstart = np.empty(2 * cap + 1, dtype=np.bool_)
    head = np.full(n_ranks, -1, dtype=np.int32)
    pool_pos = np.empty(6 * cap + 8, dtype=np.int32)  # 2 pairs per node at first, at most 4 per merge
    pool_next = np.empty(6 * cap + 8, dtype=np.int32)
    return sym, cnt, nxt, prv, wstart, head, pool_pos, pool_next


_L, _N, _O, _W, _P = 0, 1, 2, 3, 4


@njit(cache=True, inline="always")
def _word_starts(row, k, classes, first_b, last_b, inner, cls, start, apos):
    """Fill ``start[:k]``: where the reference splits a row of code points into words.

    Words follow the GPT-2 pattern (see ``advtok.bpe.gpt2_word_starts``, which this mirrors) and
    are cut further where no token holds the byte pair, so no merge can cross the cut.
    """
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
            apos[n_apos] = j
            n_apos += 1
    for t in range(n_apos):
        a = apos[t]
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
            for s in range(a + 1, a + length):
                start[s] = False
            if a + length < k:
                start[a + length] = True
    for j in range(1, k):
        if not inner[last_b[row[j - 1]], first_b[row[j]]]:
            start[j] = True


@njit(cache=True, nogil=True)
def encode_byte_rows(codes, classes, first_b, last_b, width, inner, byte_ids, table_keys, table_ranks, left_of,
                     right_of, new_of, self_rank, n_ids):
    """Rows of code points -> the reference's byte-level BPE ids: (flat int32, lengths, complete, ok).

    A row is incomplete when the vocabulary has no id for one of its bytes; the
    byte is dropped, as the reference drops it. ``ok`` is False when the merge
    table is not rank-monotone.
    """
    needs = np.empty(codes.shape[0], dtype=np.int64)  # bytes per row
    for i in range(codes.shape[0]):
        need = 0
        for j in range(codes.shape[1]):
            need += width[codes[i, j]]
        needs[i] = need
    return _encode_rows(codes, needs, True, np.zeros(0, dtype=codes.dtype), classes, first_b, last_b, width, inner, byte_ids,
                        table_keys, table_ranks, left_of, right_of, new_of, self_rank, n_ids)


@njit(cache=True, nogil=True)
def encode_symbol_rows(codes, symbol_ids, table_keys, table_ranks, left_of, right_of, new_of, self_rank, n_ids):
    """Rows of codes, each row one word of the symbols ``symbol_ids[code]`` -> (flat int32 ids, lengths, ok)."""
    needs = np.full(codes.shape[0], codes.shape[1], dtype=np.int64)
    none = np.zeros(0, dtype=np.int64)
    out, lengths, _, ok = _encode_rows(codes, needs, False, symbol_ids, none.astype(np.int8), none.astype(np.uint8),
                                       none.astype(np.uint8), none, np.zeros((0, 0), dtype=np.bool_), none,
                                       table_keys, table_ranks, left_of, right_of, new_of, self_rank, n_ids)
    return out, lengths, ok


@njit(cache=True, nogil=True)
def _encode_rows(codes, needs, byte_level, symbol_ids, classes, first_b, last_b, width, inner, byte_ids, table_keys,
                 table_ranks, left_of, right_of, new_of, self_rank, n_ids):
    """Both encoders: rows become run nodes (``needs[i]`` symbols at most), merged a block at a time."""
    n, k = codes.shape
    total = 0
    longest = 0
    for i in range(n):
        total += needs[i]
        longest = max(longest, needs[i])
    cap = max(min(BLOCK, total), longest, 1)  # small batches touch small buffers
    sym, cnt, nxt, prv, wstart, head, pool_pos, pool_next = _buffers(cap, left_of.size)
    start = np.empty(k, dtype=np.bool_)
    cls = np.empty(k, dtype=np.int64)
    apos = np.empty(k, dtype=np.int64)
    rows = np.empty(min(cap, n) + 1, dtype=np.int64)
    row_first = np.empty(min(cap, n) + 2, dtype=np.int64)
    out = np.empty(max(256, total // 2), dtype=np.int32)
    lengths = np.zeros(n, dtype=np.int64)
    complete = np.ones(n, dtype=np.bool_)
    o = 0
    m = 0  # nodes in the block
    filled = 0  # symbols in the block: the buffers' bounds hold for up to `cap` of them
    nb_rows = 0
    for i in range(n + 1):
        if i == n or filled + needs[i] > cap or nb_rows == rows.size:
            out, o, ok = _flush(sym, cnt, nxt, prv, wstart, m, rows[:nb_rows], row_first, out, o, lengths, head,
                                pool_pos, pool_next, table_keys, table_ranks, left_of, right_of, new_of, self_rank,
                                n_ids)
            if not ok:
                return out[:0], lengths, complete, False
            if i == n:
                break
            m = 0
            filled = 0
            nb_rows = 0
        filled += needs[i]
        rows[nb_rows] = i
        row_first[nb_rows] = m
        if byte_level:
            m = _byte_nodes(codes[i], k, m, classes, first_b, last_b, width, inner, byte_ids, cls, start, apos, sym,
                            cnt, wstart, complete, i)
        else:
            for j in range(k):
                s = symbol_ids[codes[i, j]]
                if j and sym[m - 1] == s:
                    cnt[m - 1] += 1  # the run goes on
                    continue
                sym[m] = s
                cnt[m] = 1
                wstart[m] = j == 0
                m += 1
        nb_rows += 1
        row_first[nb_rows] = m
    return out[:o], lengths, complete, True


@njit(cache=True, inline="always")
def _byte_nodes(row, k, m, classes, first_b, last_b, width, inner, byte_ids, cls, start, apos, sym, cnt, wstart,
                complete, i):
    """Append the run nodes of one row's UTF-8 bytes, split into words as the reference splits; returns m."""
    first = m
    _word_starts(row, k, classes, first_b, last_b, inner, cls, start, apos)
    carry = False  # a word start waiting for the word's first byte that has an id
    for j in range(k):
        cp = row[j]
        carry = carry or start[j]
        nb = width[cp]
        for b in range(nb):
            if nb == 1:
                byte = cp
            elif b == 0:
                byte = (0xC0 if nb == 2 else 0xE0 if nb == 3 else 0xF0) | (cp >> (6 * (nb - 1)))
            else:
                byte = 0x80 | ((cp >> (6 * (nb - 1 - b))) & 0x3F)
            s = byte_ids[byte]
            if s < 0:
                complete[i] = False
                continue
            if not carry and m > first and sym[m - 1] == s:
                cnt[m - 1] += 1  # the run goes on
                continue
            sym[m] = s
            cnt[m] = 1
            wstart[m] = carry
            carry = False
            m += 1
    return m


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
def tokens_to_codes(flat, starts, lengths, k, cp_flat, cp_off, cp_len, whole, n_vocab, offset, scale, out):
    """Ragged ids -> ``out[i] = (code points + offset) / scale`` (N, K), through each token's own code points.

    Returns the state per row: 0 valid; 1 an id out of range; 2 wrong number
    of values; 3 a token that is not whole UTF-8 characters (the caller decodes
    that row from bytes instead). Rows that are not valid hold zeros.
    """
    n = lengths.size
    state = np.zeros(n, dtype=np.int64)
    for i in range(n):
        o = starts[i]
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
            c = cp_len[tid]
            if count + c > k:
                count += c
                break
            for j in range(c):
                out[i, count + j] = (cp_flat[s + j] + offset) / scale
            count += c
        if state[i] == 0 and count != k:
            state[i] = 2
        if state[i] != 0:
            out[i] = 0
    return state
