"""The compiled loop behind :meth:`vfa.geometry.geodesic.GeodesicSolver.knn` (numba).

``k``-label Dijkstra: one priority queue of (distance, vertex, source) labels; a vertex keeps at
most ``k`` tentative labels of distinct sources and is *settled* for a source when that label
leaves the queue. Exact on the graph: if source ``s`` is among the ``k`` nearest of ``v`` and the
shortest path from ``s`` to ``v`` passes through ``u``, then ``s`` is also among the ``k`` nearest
of ``u`` (any ``k`` sources nearer to ``u`` would be nearer to ``v`` through ``u``), so dropping
labels that are not among a vertex's ``k`` best never loses a needed path. Each vertex settles at
most ``k`` labels: the cost is about ``k`` single-source Dijkstras over the whole graph, whatever
the number of sources.
"""

from __future__ import annotations

import numpy as np
import numba


@numba.njit(cache=True, nogil=True)
def knn_labels(indptr, indices, weights, seed_v, seed_s, seed_d, n, k):
    """The ``k`` nearest sources of every vertex of a graph.

    Args:
        indptr, indices, weights: CSR adjacency of the ``n`` vertices (directed rows; parallel
            edges allowed, weights > 0).
        seed_v, seed_s, seed_d: ``(E,)`` initial labels: source ``seed_s`` reaches vertex
            ``seed_v`` at distance ``seed_d`` (a source's edges to its surroundings).
        k: labels per vertex.

    Returns ``index (n, k) int64`` (-1 = fewer than ``k`` sources reach the vertex) and
    ``dist (n, k) float64`` (inf there), each row sorted by distance.

    One loop body (no helper calls: a call passing arrays costs reference counting per edge).
    """
    tent_s = np.full((n, k), -1, np.int32)  # tentative labels of each vertex: source ...
    tent_d = np.full((n, k), np.inf)  # ... distance ...
    tent_done = np.zeros((n, k), np.bool_)  # ... and settled flag
    ntent = np.zeros(n, np.int32)
    maxd = np.full(n, np.inf)  # the largest tentative distance once a vertex holds k labels
    out_s = np.full((n, k), -1, np.int64)
    out_d = np.full((n, k), np.inf)
    nset = np.zeros(n, np.int64)
    hd = np.empty(max(1024, 2 * n))  # binary min-heap of (distance, vertex, source)
    hv = np.empty(len(hd), np.int64)
    hs = np.empty(len(hd), np.int64)
    size = 0
    nseed = len(seed_v)
    q = 0
    while True:
        if q < nseed:  # first the seeds, each as a one-edge relaxation
            v, s, d = -1, seed_s[q], 0.0
            lo, hi = q, q + 1
            q += 1
        else:
            if size == 0:
                break
            # pop the smallest label
            d, v, s = hd[0], hv[0], hs[0]
            size -= 1
            dl, vl, sl = hd[size], hv[size], hs[size]
            i = 0
            while True:
                c = 2 * i + 1
                if c >= size:
                    break
                if c + 1 < size and hd[c + 1] < hd[c]:
                    c += 1
                if hd[c] >= dl:
                    break
                hd[i], hv[i], hs[i] = hd[c], hv[c], hs[c]
                i = c
            if size > 0:
                hd[i], hv[i], hs[i] = dl, vl, sl
            # settle it unless superseded or evicted
            j = -1
            for t in range(ntent[v]):
                if tent_s[v, t] == s:
                    j = t
                    break
            if j < 0 or tent_done[v, j] or tent_d[v, j] != d:
                continue
            tent_done[v, j] = True
            out_s[v, nset[v]] = s
            out_d[v, nset[v]] = d
            nset[v] += 1
            lo, hi = indptr[v], indptr[v + 1]
        for e in range(lo, hi):
            if v < 0:
                w, nd = seed_v[e], seed_d[e]
            else:
                w, nd = indices[e], d + weights[e]
            if nd >= maxd[w]:  # w holds k labels, all nearer: s is not among its k nearest
                continue
            j = -1
            for t in range(ntent[w]):
                if tent_s[w, t] == s:
                    j = t
                    break
            if j >= 0:
                if tent_done[w, j] or nd >= tent_d[w, j]:
                    continue
            elif ntent[w] < k:
                j = ntent[w]
                ntent[w] += 1
                tent_s[w, j] = s
            else:  # replace the worst unsettled label (maxd says one is worse than nd)
                worst = -1.0
                for u in range(k):
                    if not tent_done[w, u] and tent_d[w, u] > worst:
                        worst = tent_d[w, u]
                        j = u
                if j < 0 or nd >= worst:
                    continue
                tent_s[w, j] = s
            tent_d[w, j] = nd
            if ntent[w] == k:
                m = tent_d[w, 0]
                for u in range(1, k):
                    if tent_d[w, u] > m:
                        m = tent_d[w, u]
                maxd[w] = m
            # push (nd, w, s)
            if size == len(hd):
                hd = np.concatenate((hd, np.empty(len(hd))))
                hv = np.concatenate((hv, np.empty(len(hv), np.int64)))
                hs = np.concatenate((hs, np.empty(len(hs), np.int64)))
            i = size
            while i > 0:
                p = (i - 1) >> 1
                if hd[p] <= nd:
                    break
                hd[i], hv[i], hs[i] = hd[p], hv[p], hs[p]
                i = p
            hd[i], hv[i], hs[i] = nd, w, s
            size += 1
    return out_s, out_d
