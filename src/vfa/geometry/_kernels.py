"""Compiled loops (numba) of the geometry stage: what numpy cannot vectorise or does in too many passes.

- :func:`knn_labels`, :func:`merge_labels`: the ``k`` nearest sources of every vertex, behind
  :meth:`vfa.geometry.geodesic.GeodesicSolver.knn`;
- :func:`face_neighbours`, :func:`face_frames`, :func:`strip_edges` (:func:`strip_edges_of`), :func:`unique_edges`,
  :func:`symmetric_csr`: the surface graph (:func:`vfa.geometry.geodesic.face_layout`,
  :func:`vfa.geometry.geodesic.build_surface_graph`), with the arithmetic of the numpy versions
  they replaced, so the graph is the same bit for bit (``tests/test_geodesic.py`` checks them
  against slow references);
- :func:`blend_translations`: the per-frame blend of controller translations with an optional
  rigid transform of the result (:func:`vfa.geometry.skinning.blend`);
- :func:`icp_point_to_plane`: the iterations of the head pose's ICP
  (:func:`vfa.geometry.icp.icp_point_to_plane`; its numpy twin is the tests' reference).

The first use after an install compiles them (a few seconds, once: ``cache=True`` keeps the
machine code beside the module).

``k``-label Dijkstra: a vertex keeps at most ``k`` tentative labels (source, distance) of
distinct sources and is *settled* for a source when that label leaves the priority queue (of
vertices, keyed by their nearest unsettled label). Exact on the graph: if source ``s`` is among the ``k`` nearest of ``v`` and the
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
def knn_labels(indptr, indices, weights, seed_v, seed_s, seed_d, n, k, bound, me):
    """The ``k`` nearest sources of every vertex of a graph, or of one group of sources in a
    parallel run (:meth:`vfa.geometry.geodesic.GeodesicSolver.knn`).

    Args:
        indptr, indices, weights: CSR adjacency of the ``n`` vertices (directed rows; parallel
            edges allowed, weights > 0).
        seed_v, seed_s, seed_d: ``(E,)`` initial labels: source ``seed_s`` reaches vertex
            ``seed_v`` at distance ``seed_d`` (a source's edges to its surroundings).
        k: labels per vertex.
        bound: ``(P, n) float64``, inf at the start: row ``me`` is this run's; this run writes
            there the largest of a vertex's labels once it holds ``k`` (so ``k`` sources of its
            group are at most that far). The other rows are other runs' (other threads, other
            source groups, running at the same time): a label at least as long as any row's
            value at its vertex cannot be among the vertex's ``k`` nearest of all groups, and is
            dropped. Any value read there is an upper bound of the true ``k``-th distance, so
            the labels that matter are exact whatever the threads' timing.
        me: this run's row of ``bound``.

    Returns ``index (n, k) int64`` (-1 = fewer than ``k`` sources reach the vertex) and
    ``dist (n, k) float64`` (inf there), each row sorted by distance. With one row in ``bound``
    these are the exact ``k`` nearest; with several, each run's rows hold its group's sources
    among the ``k`` nearest of all groups with their exact distances (and perhaps others,
    farther), so the ``k`` smallest of the runs' rows merged are the exact answer.

    The queue is an indexed 4-ary heap of vertices, each keyed by its nearest unsettled label: a
    pop settles that label and sifts the vertex down from the root with its next one (or lets it
    leave when it has none), and an offer touches the heap only when it becomes its vertex's
    nearest (a heap of label slots, one per vertex and label, was 18 % slower: ten times the
    entries, and a heap update for every accepted offer).
    One loop body, no helper calls (a call passing arrays costs reference counting per edge).
    """
    tent_s = np.full(n * k, -1, np.int32)  # label slot v*k+t: source, distance, settled
    tent_d = np.full(n * k, np.inf)
    tent_done = np.zeros(n * k, np.bool_)
    ntent = np.zeros(n, np.int32)
    maxd = bound[me]  # this run's largest tentative distance once a vertex holds k labels
    P = bound.shape[0]
    out_s = np.full((n, k), -1, np.int64)
    out_d = np.full((n, k), np.inf)
    nset = np.zeros(n, np.int32)
    heap = np.empty(n, np.int32)   # vertices keyed by their nearest unsettled label
    hkey = np.empty(n)
    pos = np.full(n, -1, np.int32)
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
            v = heap[0]  # settle its nearest unsettled label (d, source s); d2: the next one
            base = v * k
            j = -1
            d = np.inf
            d2 = np.inf
            for t in range(base, base + ntent[v]):
                if not tent_done[t]:
                    if tent_d[t] < d:
                        d2 = d
                        d = tent_d[t]
                        j = t
                    elif tent_d[t] < d2:
                        d2 = tent_d[t]
            s = tent_s[j]
            tent_done[j] = True
            out_s[v, nset[v]] = s
            out_d[v, nset[v]] = d
            nset[v] += 1
            if d2 < np.inf:  # v stays at the root with its next label: sift it down
                last, dl = v, d2
            else:  # v leaves the queue: the last entry moves to the root
                pos[v] = -1
                size -= 1
                last, dl = heap[size], hkey[size]
            i = 0
            while True:
                c = 4 * i + 1
                if c >= size:
                    break
                km = hkey[c]
                for cc in range(c + 1, min(c + 4, size)):
                    if hkey[cc] < km:
                        km = hkey[cc]
                        c = cc
                if km >= dl:
                    break
                heap[i] = heap[c]
                hkey[i] = hkey[c]
                pos[heap[i]] = i
                i = c
            if size > 0:
                heap[i] = last
                hkey[i] = dl
                pos[last] = i
            lo, hi = indptr[v], indptr[v + 1]
        for e in range(lo, hi):
            if v < 0:
                w, nd = seed_v[e], seed_d[e]
            else:
                w, nd = indices[e], d + weights[e]
            if nd >= maxd[w]:  # w holds k labels of this run, all nearer: s is not among its k nearest
                continue
            pruned = False  # nor if another run holds k labels there, all nearer
            for o in range(P):
                if o != me and nd >= bound[o, w]:
                    pruned = True
                    break
            if pruned:
                continue
            base = w * k
            j = -1
            for t in range(base, base + ntent[w]):
                if tent_s[t] == s:
                    j = t
                    break
            if j >= 0:
                if tent_done[j] or nd >= tent_d[j]:
                    continue
            elif ntent[w] < k:
                j = base + ntent[w]
                ntent[w] += 1
                tent_s[j] = s
            else:  # replace the worst unsettled label (maxd says one is worse than nd)
                worst = -1.0
                for u in range(base, base + k):
                    if not tent_done[u] and tent_d[u] > worst:
                        worst = tent_d[u]
                        j = u
                if j < 0 or nd >= worst:
                    continue
                tent_s[j] = s
            tent_d[j] = nd
            if ntent[w] == k:
                m = tent_d[base]
                for u in range(base + 1, base + k):
                    if tent_d[u] > m:
                        m = tent_d[u]
                maxd[w] = m
            # w into the queue, or a lower key, when nd is now its nearest unsettled label: sift up
            i = pos[w]
            if i >= 0:
                if hkey[i] <= nd:
                    continue
            else:
                i = size
                size += 1
            while i > 0:
                p = (i - 1) >> 2
                if hkey[p] <= nd:
                    break
                heap[i] = heap[p]
                hkey[i] = hkey[p]
                pos[heap[i]] = i
                i = p
            heap[i] = w
            hkey[i] = nd
            pos[w] = i
    return out_s, out_d


@numba.njit(cache=True, nogil=True)
def merge_labels(index, dist, k):
    """Per row, the ``k`` labels of ``index, dist (V, m)`` (-1 / inf = none) with the smallest
    distances, ordered by distance and then source index (one order for equal distances, however
    the labels were split among runs): ``(V, k)`` int64 / float64. An insertion sort of each row."""
    V, m = index.shape
    out_i = np.full((V, k), -1, np.int64)
    out_d = np.full((V, k), np.inf)
    bi = np.empty(m, np.int64)
    bd = np.empty(m)
    for v in range(V):
        n = 0
        for c in range(m):
            s = index[v, c]
            if s < 0:
                continue
            d = dist[v, c]
            y = n
            while y > 0 and (bd[y - 1] > d or (bd[y - 1] == d and bi[y - 1] > s)):
                bd[y] = bd[y - 1]
                bi[y] = bi[y - 1]
                y -= 1
            bd[y] = d
            bi[y] = s
            n += 1
        for c in range(min(n, k)):
            out_i[v, c] = bi[c]
            out_d[v, c] = bd[c]
    return out_i, out_d


# ---------------------------------------------------------------------- surface graph edges
@numba.njit(cache=True, nogil=True)
def face_neighbours(F):
    """For each face f and corner k of ``F (F,3)``: the face across the edge opposite corner k and
    its far vertex (-1 where the edge is a boundary or non-manifold, i.e. not held by exactly two
    face corners). Returns ``nb, far (F,3) int64``.

    The half-edges are bucketed by their lower vertex (counting sort) and matched by their upper
    one within a bucket: O(F), no global sort."""
    m = len(F)
    n = 0
    for f in range(m):
        for c in range(3):
            n = max(n, F[f, c] + 1)
    lo = np.empty(3 * m, np.int64)
    hi = np.empty(3 * m, np.int64)
    start = np.zeros(n + 1, np.int64)
    for f in range(m):
        for k in range(3):
            a, b = F[f, (k + 1) % 3], F[f, (k + 2) % 3]
            h = 3 * f + k
            lo[h], hi[h] = min(a, b), max(a, b)
            start[lo[h] + 1] += 1
    for v in range(n):
        start[v + 1] += start[v]
    fill = start[:n].copy()
    bucket = np.empty(3 * m, np.int64)
    for h in range(3 * m):
        bucket[fill[lo[h]]] = h
        fill[lo[h]] += 1
    nb = np.full((m, 3), -1, np.int64)
    far = np.full((m, 3), -1, np.int64)
    for v in range(n):
        for x in range(start[v], start[v + 1]):
            h = bucket[x]
            other = -1
            count = 0
            for y in range(start[v], start[v + 1]):
                g = bucket[y]
                if hi[g] == hi[h]:
                    count += 1
                    if g != h:
                        other = g
            if count != 2:
                continue
            f, k = h // 3, h % 3
            g = other // 3
            nb[f, k] = g
            ea, eb = F[f, (k + 1) % 3], F[f, (k + 2) % 3]
            far[f, k] = F[g, 0]  # the first corner of g off the shared edge (corner 0 if none)
            for c in range(3):
                if F[g, c] != ea and F[g, c] != eb:
                    far[f, k] = F[g, c]
                    break
    return nb, far


@numba.njit(cache=True, nogil=True, inline="always")
def _norm3(x, y, z):
    return np.sqrt(x * x + y * y + z * z)


@numba.njit(cache=True, nogil=True)
def face_frames(V, F, nb, far):
    """``P2 (F,3,2)``: each face laid out in 2D (corner 0 at the origin, corner 1 on +x);
    ``U (F,3,2)``: the far vertex across each edge (``nb, far`` of :func:`face_neighbours`)
    unfolded into that layout, on the other side of the edge from the face (NaN = no neighbour).
    The arithmetic of ``vfa.geometry.geodesic._unfold``, in the same order."""
    m = len(F)
    P2 = np.zeros((m, 3, 2))
    U = np.full((m, 3, 2), np.nan)
    for f in range(m):
        i0, i1, i2 = F[f, 0], F[f, 1], F[f, 2]
        e0, e1, e2 = V[i1, 0] - V[i0, 0], V[i1, 1] - V[i0, 1], V[i1, 2] - V[i0, 2]
        l01 = _norm3(e0, e1, e2)
        s = max(l01, 1e-300)
        x0, x1, x2 = e0 / s, e1 / s, e2 / s
        g0, g1, g2 = V[i2, 0] - V[i0, 0], V[i2, 1] - V[i0, 1], V[i2, 2] - V[i0, 2]
        cx = g0 * x0 + g1 * x1 + g2 * x2
        cy = _norm3(g0 - cx * x0, g1 - cx * x1, g2 - cx * x2)
        P2[f, 1, 0] = l01
        P2[f, 2, 0] = cx
        P2[f, 2, 1] = cy
        for k in range(3):
            if nb[f, k] < 0:
                continue
            a, b = (k + 1) % 3, (k + 2) % 3
            p, va, vb = far[f, k], F[f, a], F[f, b]
            lx = _norm3(V[p, 0] - V[va, 0], V[p, 1] - V[va, 1], V[p, 2] - V[va, 2])
            ly = _norm3(V[p, 0] - V[vb, 0], V[p, 1] - V[vb, 1], V[p, 2] - V[vb, 2])
            X0, X1 = P2[f, a, 0], P2[f, a, 1]
            d0, d1 = P2[f, b, 0] - X0, P2[f, b, 1] - X1
            L = max(np.sqrt(d0 * d0 + d1 * d1), 1e-300)
            al = (lx * lx - ly * ly + L * L) / (2 * L)
            h = np.sqrt(max(lx * lx - al * al, 0.0))
            u0, u1 = d0 / L, d1 / L
            n0, n1 = -u1, u0
            sd = (P2[f, k, 0] - X0) * n0 + (P2[f, k, 1] - X1) * n1
            side = 1.0 if sd >= 0 else -1.0
            if np.isnan(sd):
                side = np.nan
            U[f, k, 0] = X0 + al * u0 - (side * h) * n0
            U[f, k, 1] = X1 + al * u1 - (side * h) * n1
    return P2, U


@numba.njit(cache=True, nogil=True)
def unique_edges(n, V, F, I, J, W):
    """The undirected edge set of the mesh edges of ``F`` (lengths from ``V``) and the extra
    edges ``(I, J, W)``: ``(i, j, w)`` with ``i < j``, sorted by ``(i, j)``, each pair once with
    its smallest length; self-loops dropped. Counting sort by ``i``, then a sort within each row."""
    m = len(F)
    E = 3 * m + len(I)
    lo = np.empty(E, np.int64)
    hi = np.empty(E, np.int64)
    ww = np.empty(E)
    for f in range(m):
        for c in range(3):
            a, b = F[f, c], F[f, (c + 1) % 3]
            e = 3 * f + c
            lo[e], hi[e] = min(a, b), max(a, b)
            ww[e] = _norm3(V[a, 0] - V[b, 0], V[a, 1] - V[b, 1], V[a, 2] - V[b, 2])
    for x in range(len(I)):
        e = 3 * m + x
        lo[e], hi[e], ww[e] = min(I[x], J[x]), max(I[x], J[x]), W[x]
    start = np.zeros(n + 1, np.int64)
    for e in range(E):
        if lo[e] != hi[e]:
            start[lo[e] + 1] += 1
    for v in range(n):
        start[v + 1] += start[v]
    fill = start[:n].copy()
    col = np.empty(start[n], np.int64)
    val = np.empty(start[n])
    for e in range(E):
        if lo[e] != hi[e]:
            col[fill[lo[e]]] = hi[e]
            val[fill[lo[e]]] = ww[e]
            fill[lo[e]] += 1
    out_i = np.empty(start[n], np.int64)
    out_j = np.empty(start[n], np.int64)
    out_w = np.empty(start[n])
    q = 0
    for v in range(n):
        r0, r1 = start[v], start[v + 1]
        for x in range(r0 + 1, r1):  # insertion sort of the row by column
            c, w = col[x], val[x]
            y = x
            while y > r0 and col[y - 1] > c:
                col[y] = col[y - 1]
                val[y] = val[y - 1]
                y -= 1
            col[y], val[y] = c, w
        for x in range(r0, r1):
            if q > 0 and out_i[q - 1] == v and out_j[q - 1] == col[x]:
                out_w[q - 1] = min(out_w[q - 1], val[x])
            else:
                out_i[q], out_j[q], out_w[q] = v, col[x], val[x]
                q += 1
    return out_i[:q], out_j[:q], out_w[:q]


@numba.njit(cache=True, nogil=True)
def symmetric_csr(n, i, j, w):
    """CSR rows ``(indptr, indices, data)`` (int64 indices) of the symmetric graph with the
    undirected edges ``(i, j, w)`` (``i < j``, sorted by ``(i, j)``, no duplicates): each row's
    columns ascending, as ``scipy.sparse.csr_matrix`` builds it from the COO entries."""
    E = len(i)
    indptr = np.zeros(n + 1, np.int64)
    for e in range(E):
        indptr[i[e] + 1] += 1
        indptr[j[e] + 1] += 1
    for v in range(n):
        indptr[v + 1] += indptr[v]
    fill = indptr[:n].copy()
    indices = np.empty(2 * E, np.int64)
    data = np.empty(2 * E)
    for e in range(E):  # row r: first its neighbours i < r (edges (i, r)), then j > r
        indices[fill[j[e]]] = i[e]
        data[fill[j[e]]] = w[e]
        fill[j[e]] += 1
    for e in range(E):
        indices[fill[i[e]]] = j[e]
        data[fill[i[e]]] = w[e]
        fill[i[e]] += 1
    return indptr, indices, data


@numba.njit(cache=True, nogil=True, inline="always")
def _cross(px, py, qx, qy, ax, ay, bx, by):
    """Whether segment PQ crosses segment AB strictly inside AB (2D); as
    ``vfa.geometry.geodesic._segments_cross``."""
    dx, dy = qx - px, qy - py
    ex, ey = bx - ax, by - ay
    den = dx * ey - dy * ex
    if not abs(den) > 1e-12 * (np.sqrt(dx * dx + dy * dy) * np.sqrt(ex * ex + ey * ey) + 1e-300):
        return False
    s = ((ax - px) * ey - (ay - py) * ex) / den
    r = ((ax - px) * dy - (ay - py) * dx) / den
    return s > 0 and s < 1 and r > 1e-9 and r < 1 - 1e-9


@numba.njit(cache=True, nogil=True)
def strip_edges(V, F, nb, far, P2, U, strips):
    """The 2-, 3- and 4-strip edges of ``vfa.geometry.geodesic.build_surface_graph`` (its module
    docstring), one loop over the faces: ``(i, j, w)`` arrays, unordered, with duplicates.

    ``nb, far (F,3)``: the face across the edge opposite each corner and its far vertex (-1 =
    none); ``P2 (F,3,2)``: each face laid out in 2D; ``U (F,3,2)``: the far vertex across each
    edge unfolded into that layout."""
    return strip_edges_of(V, F, nb, far, P2, U, strips, 0, len(F))


@numba.njit(cache=True, nogil=True)
def strip_edges_of(V, F, nb, far, P2, U, strips, f0, f1):
    """:func:`strip_edges` of the faces ``f0 .. f1 - 1`` only (the strips may reach any face):
    threads build the graph in face ranges, and the edges of all ranges together are those of
    :func:`strip_edges`."""
    m = f1 - f0
    cap = 3 * m * (1 + (strips >= 3) + 4 * (strips >= 4))
    I = np.empty(cap, np.int64)
    J = np.empty(cap, np.int64)
    W = np.empty(cap)
    n = 0
    for f in range(f0, f1):
        for k in range(3):  # 2-strip: corner k to the far vertex across the edge opposite it
            a, b = (k + 1) % 3, (k + 2) % 3
            if nb[f, k] >= 0 and _cross(P2[f, k, 0], P2[f, k, 1], U[f, k, 0], U[f, k, 1],
                                        P2[f, a, 0], P2[f, a, 1], P2[f, b, 0], P2[f, b, 1]):
                I[n], J[n] = F[f, k], far[f, k]
                W[n] = np.hypot(U[f, k, 0] - P2[f, k, 0], U[f, k, 1] - P2[f, k, 1])
                n += 1
        if strips >= 3:  # far vertex across edge k1 to far vertex across edge k2 (they meet at k3)
            for k1 in range(3):
                k2 = (k1 + 1) % 3
                k3 = 3 - k1 - k2
                if nb[f, k1] < 0 or nb[f, k2] < 0:
                    continue
                px, py, qx, qy = U[f, k1, 0], U[f, k1, 1], U[f, k2, 0], U[f, k2, 1]
                if (_cross(px, py, qx, qy, P2[f, k2, 0], P2[f, k2, 1], P2[f, k3, 0], P2[f, k3, 1])
                        and _cross(px, py, qx, qy, P2[f, k1, 0], P2[f, k1, 1], P2[f, k3, 0], P2[f, k3, 1])):
                    I[n], J[n] = far[f, k1], far[f, k2]
                    W[n] = np.hypot(px - qx, py - qy)
                    n += 1
        if strips >= 4:  # t0-t1-t2-t3 around t1's edge k shared with t2, each middle edge once
            for k in range(3):
                t2 = nb[f, k]
                if t2 <= f:
                    continue
                a, b = (k + 1) % 3, (k + 2) % 3
                qx, qy = U[f, k, 0], U[f, k, 1]  # t2's far vertex q in t1's frame
                q = far[f, k]
                for side in range(2):
                    keep_c, other_c = (a, b) if side == 0 else (b, a)
                    # t3: across t2's edge (vertex keep_c of t1, q), opposite t1's other_c vertex
                    kk = 0
                    for c in range(3):
                        if F[t2, c] == F[f, other_c]:
                            kk = c
                    t3 = nb[t2, kk]
                    if t3 < 0:
                        continue
                    r = far[t2, kk]
                    lk = np.sqrt(((V[r] - V[F[f, keep_c]]) ** 2).sum())
                    lq = np.sqrt(((V[r] - V[q]) ** 2).sum())
                    # unfold r across the line (keep_c, q), away from other_c
                    xx, xy = P2[f, keep_c, 0], P2[f, keep_c, 1]
                    ex, ey = qx - xx, qy - xy
                    L = max(np.sqrt(ex * ex + ey * ey), 1e-300)
                    al = (lk * lk - lq * lq + L * L) / (2 * L)
                    h = np.sqrt(max(lk * lk - al * al, 0.0))
                    ux, uy = ex / L, ey / L
                    nx, ny = -uy, ux
                    sd = (P2[f, other_c, 0] - xx) * nx + (P2[f, other_c, 1] - xy) * ny
                    sg = -1.0 if sd < 0 else 1.0
                    rx = xx + al * ux - sg * h * nx
                    ry = xy + al * uy - sg * h * ny
                    for k0 in (a, b):  # t0 across t1's edge opposite corner k0
                        c_other = b if k0 == a else a
                        if nb[f, k0] < 0:
                            continue
                        px, py = U[f, k0, 0], U[f, k0, 1]
                        if (_cross(px, py, rx, ry, P2[f, k, 0], P2[f, k, 1], P2[f, c_other, 0], P2[f, c_other, 1])
                                and _cross(px, py, rx, ry, P2[f, a, 0], P2[f, a, 1], P2[f, b, 0], P2[f, b, 1])
                                and _cross(px, py, rx, ry, P2[f, keep_c, 0], P2[f, keep_c, 1], qx, qy)):
                            I[n], J[n] = far[f, k0], r
                            W[n] = np.hypot(px - rx, py - ry)
                            n += 1
    return I[:n], J[:n], W[:n]


# ---------------------------------------------------------------------- per-frame blend
@numba.njit(cache=True, nogil=True, inline="always")
def _blended(x, y, z, den, rx, ry, rz, fx, fy, fz):
    """The blended position ``rest + (x, y, z) / den`` of one row, or ``rest + fallback`` when
    ``den <= 1e-6``, and whether it fell back. Scalars only: an inlined helper that takes arrays
    pays their reference counting on every row (10x the blend's cost at 100k vertices)."""
    if not den > 1e-6:
        return rx + fx, ry + fy, rz + fz, True
    return rx + x / den, ry + y / den, rz + z / den, False


@numba.njit(cache=True, nogil=True)
def blend_translations(index, weight, rest, tm, fallback, R, tr, out):
    """``out[v] = R (rest[v] + d_v) + tr`` with ``d_v = sum_j w_vj m_j t_j / sum_j w_vj m_j`` over
    the row ``v`` of ``index, weight (V, n)`` (padding: weight 0), ``tm (K, 4) = [m t, m]`` (``m``
    the 0/1 validity of the frame), or ``fallback (3,)`` where that sum is at most 1e-6 (no tracked
    controller). Float64 throughout. Returns the number of fallback rows."""
    n_bad = 0
    V, n = index.shape
    f0, f1, f2 = fallback[0], fallback[1], fallback[2]
    for v in range(V):
        den = 0.0
        x = 0.0
        y = 0.0
        z = 0.0
        for j in range(n):
            c = index[v, j]
            w = weight[v, j]
            x += w * tm[c, 0]
            y += w * tm[c, 1]
            z += w * tm[c, 2]
            den += w * tm[c, 3]
        px, py, pz, bad = _blended(x, y, z, den, rest[v, 0], rest[v, 1], rest[v, 2], f0, f1, f2)
        n_bad += bad
        for i in range(3):
            out[v, i] = R[i, 0] * px + R[i, 1] * py + R[i, 2] * pz + tr[i]
    return n_bad


@numba.njit(cache=True, nogil=True)
def blend_translations_csr(indptr, indices, data, rest, tm, fallback, R, tr, out):
    """:func:`blend_translations` over the CSR rows ``(indptr, indices, data)`` (rows of very
    different lengths: smoothed weights)."""
    n_bad = 0
    f0, f1, f2 = fallback[0], fallback[1], fallback[2]
    for v in range(len(rest)):
        den = 0.0
        x = 0.0
        y = 0.0
        z = 0.0
        for e in range(indptr[v], indptr[v + 1]):
            c = indices[e]
            w = data[e]
            x += w * tm[c, 0]
            y += w * tm[c, 1]
            z += w * tm[c, 2]
            den += w * tm[c, 3]
        px, py, pz, bad = _blended(x, y, z, den, rest[v, 0], rest[v, 1], rest[v, 2], f0, f1, f2)
        n_bad += bad
        for i in range(3):
            out[v, i] = R[i, 0] * px + R[i, 1] * py + R[i, 2] * pz + tr[i]
    return n_bad


# ---------------------------------------------------------------------- flow inversion
@numba.njit(cache=True, nogil=True, inline="always")
def _bilinear2(img, x, y):
    """``vfa.retarget.track.bilinear`` of a 2-channel ``img (H, W, 2)`` at one pixel, float64."""
    H, W = img.shape[0], img.shape[1]
    u = 0.0 if np.isnan(x) else min(max(x, 0.0), W - 1.0)
    v = 0.0 if np.isnan(y) else min(max(y, 0.0), H - 1.0)
    u0 = min(int(np.floor(u)), W - 2) if W > 1 else 0
    v0 = min(int(np.floor(v)), H - 2) if H > 1 else 0
    fu, fv = u - u0, v - v0
    u1, v1 = min(u0 + 1, W - 1), min(v0 + 1, H - 1)
    a0 = np.float64(img[v0, u0, 0]) * (1 - fu) + np.float64(img[v0, u1, 0]) * fu
    b0 = np.float64(img[v1, u0, 0]) * (1 - fu) + np.float64(img[v1, u1, 0]) * fu
    a1 = np.float64(img[v0, u0, 1]) * (1 - fu) + np.float64(img[v0, u1, 1]) * fu
    b1 = np.float64(img[v1, u0, 1]) * (1 - fu) + np.float64(img[v1, u1, 1]) * fu
    return a0 * (1 - fv) + b0 * fv, a1 * (1 - fv) + b1 * fv


@numba.njit(cache=True, nogil=True)
def invert_flow(flow, q, iters, tol_px, grid, p, res):
    """Per point, the fixed-point iteration of ``vfa.retarget.track.invert_flow_at``
    (``p <- p + (q - g(p))`` until the step is at most ``tol_px`` or the flow is NaN), then the
    residual at the returned point (inf outside the image). Writes ``p (K,2)`` and ``res (K,)``."""
    H, W = flow.shape[0], flow.shape[1]
    sx, sy = W / 2.0, H / 2.0
    for i in range(len(q)):
        px, py = q[i, 0], q[i, 1]
        for _ in range(iters):
            gx, gy = _bilinear2(flow, px, py)
            if grid:
                gx, gy = (gx + 1.0) * sx - 0.5, (gy + 1.0) * sy - 0.5
            rx, ry = q[i, 0] - gx, q[i, 1] - gy
            if not (np.isfinite(rx) and np.isfinite(ry)):
                break
            px += rx
            py += ry
            if not np.sqrt(rx * rx + ry * ry) > tol_px:
                break
        p[i, 0], p[i, 1] = px, py
        if px >= -0.5 and px <= W - 0.5 and py >= -0.5 and py <= H - 0.5:
            gx, gy = _bilinear2(flow, px, py)
            if grid:
                gx, gy = (gx + 1.0) * sx - 0.5, (gy + 1.0) * sy - 0.5
            rx, ry = q[i, 0] - gx, q[i, 1] - gy
            res[i] = np.sqrt(rx * rx + ry * ry)
        else:
            res[i] = np.inf


# ---------------------------------------------------------------------- rigid fit
@numba.njit(cache=True, nogil=True)
def kabsch_weighted(P, Q, w):
    """``vfa.retarget.rigid.kabsch`` for ``P, Q (N, 3)``, weights ``w (N,)`` with a positive sum:
    ``(R (3,3), t (3,))``, float64, a proper rotation."""
    sw = 0.0
    cp = np.zeros(3)
    cq = np.zeros(3)
    for i in range(len(P)):
        sw += w[i]
        for a in range(3):
            cp[a] += w[i] * P[i, a]
            cq[a] += w[i] * Q[i, a]
    cp /= sw
    cq /= sw
    H = np.zeros((3, 3))
    for i in range(len(P)):
        for a in range(3):
            pa = (P[i, a] - cp[a]) * w[i]
            for b in range(3):
                H[a, b] += pa * (Q[i, b] - cq[b])
    U, _, Vt = np.linalg.svd(H)
    d = np.linalg.det(Vt.T @ U.T)
    D = np.eye(3)
    D[2, 2] = -1.0 if d < 0 else 1.0
    R = Vt.T @ D @ U.T
    return R, cq - R @ cp


@numba.njit(cache=True, nogil=True)
def tukey_irls(P, Q, wi, R, t, min_scale, iters):
    """The IRLS loop of ``vfa.retarget.rigid.robust_rigid`` from ``(R, t)``: Tukey-biweight
    weights with the cut-off ``4.685 * max(median residual / 1.54, min_scale)``, refit, until the
    fit moves by less than 1e-7 (rotation) and ``1e-4 * min_scale`` (translation), fewer than 3
    points keep a weight, or ``iters`` refits. Returns ``(R, t, weights (N,))``."""
    N = len(P)
    w = wi.copy()
    r = np.empty(N)
    for _ in range(iters):
        for i in range(N):
            s = 0.0
            for a in range(3):
                x = R[a, 0] * P[i, 0] + R[a, 1] * P[i, 1] + R[a, 2] * P[i, 2] + t[a] - Q[i, a]
                s += x * x
            r[i] = np.sqrt(s)
        pos = w > 0
        med = np.median(r[pos]) if pos.any() else np.median(r)
        c = 4.685 * max(med / 1.54, min_scale)  # the median norm of 3D Gaussian residuals is 1.54 sigma
        w_new = np.zeros(N)
        n_pos = 0
        for i in range(N):
            u = r[i] / c
            if u < 1:
                w_new[i] = wi[i] * (1 - u * u) ** 2
            if w_new[i] > 0:
                n_pos += 1
        if n_pos < 3:
            break
        R_new, t_new = kabsch_weighted(P, Q, w_new)
        done = np.abs(R_new - R).max() < 1e-7 and np.abs(t_new - t).max() < 1e-4 * min_scale
        R, t, w = R_new, t_new, w_new
        if done:
            break
    return R, t, w


@numba.njit(cache=True, nogil=True)
def _depth_normal(d, K, vi, ui, out):
    """The normal of :func:`vfa.geometry.icp.depth_normals` at one pixel ``(vi, ui)`` of depth
    ``d (H,W)``, from its four neighbours back-projected through ``K``; written to ``out (3,)``.
    Returns False where that function has none (border, a hole among the five, a zero cross)."""
    H, W = d.shape
    if vi < 1 or ui < 1 or vi > H - 2 or ui > W - 2:
        return False
    dc, dl, dr, du_, dd = d[vi, ui], d[vi, ui - 1], d[vi, ui + 1], d[vi - 1, ui], d[vi + 1, ui]
    if not (dc > 0 and dl > 0 and dr > 0 and du_ > 0 and dd > 0):
        return False
    # back-projection as backproject(): ((u - cx) d / fx, (v - cy) d / fy, d)
    a0 = (ui + 1 - K[0, 2]) * dr / K[0, 0] - (ui - 1 - K[0, 2]) * dl / K[0, 0]
    a1 = (vi - K[1, 2]) * dr / K[1, 1] - (vi - K[1, 2]) * dl / K[1, 1]
    a2 = dr - dl
    b0 = (ui - K[0, 2]) * dd / K[0, 0] - (ui - K[0, 2]) * du_ / K[0, 0]
    b1 = (vi + 1 - K[1, 2]) * dd / K[1, 1] - (vi - 1 - K[1, 2]) * du_ / K[1, 1]
    b2 = dd - du_
    n0, n1, n2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    norm = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    if not norm > 0:
        return False
    out[0], out[1], out[2] = n0 / norm, n1 / norm, n2 / norm
    if out[2] > 0:
        out[0], out[1], out[2] = -out[0], -out[1], -out[2]
    return True


@numba.njit(cache=True, nogil=True)
def icp_point_to_plane(P, d, K, R, t, iters, max_dist, min_scale, min_points, tol):
    """The iterations of :func:`vfa.geometry.icp.icp_point_to_plane` (same arithmetic, one pass per
    iteration): ``P (N,3)``, depth ``d (H,W)``, ``K (3,3)``, start ``R (3,3), t (3,)`` (updated in
    place). The normals of :func:`vfa.geometry.icp.depth_normals` are computed at the paired pixels
    only (a few hundred, not the whole frame). Returns ``n_used`` (-1: fewer than ``min_points``
    pairs)."""
    H, W = d.shape
    n = P.shape[0]
    r = np.empty(n)
    Y = np.empty((n, 3))
    nv = np.empty((n, 3))
    nrm = np.empty(3)
    ok = np.zeros(n, dtype=np.bool_)
    n_used = 0
    for _ in range(iters):
        m = 0
        for i in range(n):
            ok[i] = False
            for a in range(3):
                Y[i, a] = R[a, 0] * P[i, 0] + R[a, 1] * P[i, 1] + R[a, 2] * P[i, 2] + t[a]
            if Y[i, 2] <= 1e-9:
                continue
            u = K[0, 0] * Y[i, 0] / Y[i, 2] + K[0, 2]
            v = K[1, 1] * Y[i, 1] / Y[i, 2] + K[1, 2]
            if not (u >= 0 and u < W - 1 and v >= 0 and v < H - 1):
                continue
            u0 = min(max(int(np.floor(u)), 0), W - 2)
            v0 = min(max(int(np.floor(v)), 0), H - 2)
            fu, fv = u - u0, v - v0
            a00, a01, a10, a11 = d[v0, u0], d[v0, u0 + 1], d[v0 + 1, u0], d[v0 + 1, u0 + 1]
            if not (a00 > 0 and a01 > 0 and a10 > 0 and a11 > 0):
                continue
            ui, vi = int(np.rint(u)), int(np.rint(v))
            if not _depth_normal(d, K, vi, ui, nrm):
                continue
            z = (1 - fv) * ((1 - fu) * a00 + fu * a01) + fv * ((1 - fu) * a10 + fu * a11)
            q0 = (u - K[0, 2]) * z / K[0, 0]
            q1 = (v - K[1, 2]) * z / K[1, 1]
            res = (Y[i, 0] - q0) * nrm[0] + (Y[i, 1] - q1) * nrm[1] + (Y[i, 2] - z) * nrm[2]
            if abs(res) >= max_dist:
                continue
            ok[i] = True
            r[i] = res
            for a in range(3):
                nv[i, a] = nrm[a]
            m += 1
        if m < min_points:
            return -1
        ro = np.empty(m)
        j = 0
        for i in range(n):
            if ok[i]:
                ro[j] = r[i]
                j += 1
        med = np.median(ro)
        cut = 4.685 * max(1.4826 * np.median(np.abs(ro - med)), min_scale)
        AtA = np.zeros((6, 6))
        Atb = np.zeros(6)
        n_used = 0
        row = np.empty(6)
        for i in range(n):
            if not ok[i] or abs(r[i]) >= cut:
                continue
            w = (1 - (r[i] / cut) ** 2) ** 2
            if w <= 0:
                continue
            n_used += 1
            row[0] = Y[i, 1] * nv[i, 2] - Y[i, 2] * nv[i, 1]
            row[1] = Y[i, 2] * nv[i, 0] - Y[i, 0] * nv[i, 2]
            row[2] = Y[i, 0] * nv[i, 1] - Y[i, 1] * nv[i, 0]
            row[3], row[4], row[5] = nv[i, 0], nv[i, 1], nv[i, 2]
            for a in range(6):
                Atb[a] -= w * row[a] * r[i]
                for b in range(6):
                    AtA[a, b] += w * row[a] * row[b]
        if n_used < min_points:
            return -1
        for a in range(6):
            AtA[a, a] += 1e-12
        step = np.linalg.solve(AtA, Atb)
        ang = np.sqrt(step[0] ** 2 + step[1] ** 2 + step[2] ** 2)
        dR = np.eye(3)
        if ang >= 1e-15:
            k0, k1, k2 = step[0] / ang, step[1] / ang, step[2] / ang
            Kx = np.array([[0.0, -k2, k1], [k2, 0.0, -k0], [-k1, k0, 0.0]])
            dR = np.eye(3) + np.sin(ang) * Kx + (1 - np.cos(ang)) * (Kx @ Kx)
        R[:, :] = dR @ R
        t[:] = dR @ t + step[3:]
        if np.sqrt((step ** 2).sum()) < tol:
            break
    return n_used
