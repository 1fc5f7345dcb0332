"""Compiled CPU kernels of the multiscale Sinkhorn match: cells, coarse solve, neighbours,
support, sparse iterations, assignment.

:mod:`img_core.transport.multiscale` runs a large problem (global mapping's whole cloud at every
step) on a sparse support of tens of thousands of pairs. In torch each of the solve's iterations
and the assignment's rounds are a dozen small tensor operations, whose dispatch dominated. These
numba kernels do the same arithmetic as loops over the CSR arrays (float32, the same clamps,
stopping rule and over-relaxation safeguard, the same tie-breaking); the k nearest neighbours
come from an exact grid search; the exponentials are a vectorised polynomial (within 2 ulp) and
the over-relaxed powers exp of a vectorised log, so the kernels agree with the torch path to
float32 rounding, not bit for bit. The k-NN queries, the kernel's exponentials and its products
with a vector run on torch's thread count (numba ``prange``; K^T u as the transpose's rows, in
the order the serial scatter added them, so the sums are the same). They run on CPU tensors'
numpy views; CUDA problems keep the torch code. The first call in a fresh checkout compiles them
(a few seconds, cached beside this file). The timings behind each step:
docs/benchmark-history.md, "Sinkhorn".

Over 400 lines: one kernel per stage of one algorithm, which share their array layout and
helpers; split, each file would import the others' private loops.
"""

from __future__ import annotations

import os

import numba as nb
import numpy as np

if not {"NUMBA_THREADING_LAYER", "NUMBA_THREADING_LAYER_PRIORITY"} & os.environ.keys():
    # OpenMP before TBB for the parallel kernels: with an old libtbb installed, numba's default
    # (TBB first) prints a warning in every fresh process. The user's own choice wins.
    nb.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]  # type: ignore[attr-defined]

_TINY = np.float32(np.finfo(np.float32).tiny)
_LOW = np.float32(-80.0)  # the torch path's exponent clamp (its exp's fast range)
_HIGH = np.float32(60.0)
_LOG2E = np.float32(1.4426950408889634)
_LN2_HI = np.float32(0.693359375)  # ln 2 in two parts (Cody-Waite): k ln2_hi is exact
_LN2_LO = np.float32(-2.12194440e-4)
_LN2 = np.float32(0.6931471805599453)
_HUGE = np.float32(np.finfo(np.float32).max)
# IEEE division (inf / NaN as torch gives them, no ZeroDivisionError), cached compilation.
_jit = nb.njit(cache=True, error_model="numpy")
# Loops over independent queries or rows, split across numba's threads (the CPU is otherwise
# idle while a match runs; the wrappers in ``sinkhorn`` set the count to torch's).
_par = nb.njit(cache=True, error_model="numpy", parallel=True)


def use_threads(count: int) -> None:
    """Run the parallel kernels on ``count`` threads (capped at numba's pool; this thread only)."""
    nb.set_num_threads(max(1, min(int(count), nb.config.NUMBA_NUM_THREADS)))  # type: ignore[attr-defined]


@_jit
def grid(points: np.ndarray, factor: float = 1.5) -> tuple:
    """Uniform grid over ``points`` (P, 3) float32 for :func:`knn`: lower corner (3,), cells
    per axis (3,), CSR cell offsets and the point order, cell size.

    ``factor`` * P^(1/3) cells along the longest side; 1.5 puts about 3 points of a
    2,500-point surface in each occupied cell, the fastest for k = 12 queries.
    """
    p = points.shape[0]
    lo = np.empty(3, np.float64)
    hi = np.empty(3, np.float64)
    for d in range(3):
        lo[d] = points[:, d].min()
        hi[d] = points[:, d].max()
    extent = max((hi - lo).max(), 1e-12)
    cell = extent / max(np.cbrt(p) * factor, 1.0) * 1.0001
    dims = np.empty(3, np.int64)
    for d in range(3):
        dims[d] = int((hi[d] - lo[d]) / cell) + 1
    label = np.empty(p, np.int64)
    offsets = np.zeros(dims[0] * dims[1] * dims[2] + 1, np.int64)
    for i in range(p):
        c0 = min(int((points[i, 0] - lo[0]) / cell), dims[0] - 1)
        c1 = min(int((points[i, 1] - lo[1]) / cell), dims[1] - 1)
        c2 = min(int((points[i, 2] - lo[2]) / cell), dims[2] - 1)
        label[i] = (c0 * dims[1] + c1) * dims[2] + c2
        offsets[label[i] + 1] += 1
    for c in range(offsets.shape[0] - 1):
        offsets[c + 1] += offsets[c]
    order = np.empty(p, np.int64)
    fill = offsets[:-1].copy()
    for i in range(p):
        order[fill[label[i]]] = i
        fill[label[i]] += 1
    return lo, dims, offsets, order, cell


@_jit
def _gap(q, start, cell):
    """Squared distance from coordinate q to the interval [start, start + cell]."""
    if q < start:
        return (start - q) ** 2
    if q > start + cell:
        return (q - start - cell) ** 2
    return 0.0


def knn(points, lo, dims, offsets, order, cell, queries, k):
    """(Q, k) int64 indices of the k nearest ``points`` of each query, nearest first (exact;
    ties in point order). Searches rings of cells around the query's cell until no unvisited
    cell can hold a point closer than the k-th found. The queries are split into one block per
    thread (:func:`use_threads`)."""
    return _knn(points, lo, dims, offsets, order, cell, queries, min(k, points.shape[0]),
                nb.get_num_threads())


@_par
def _knn(points, lo, dims, offsets, order, cell, queries, k, blocks):
    q_count = queries.shape[0]
    out = np.empty((q_count, k), np.int64)
    for blk in nb.prange(blocks):
        _knn_block(points, lo, dims, offsets, order, cell, queries, k, out,
                   blk * q_count // blocks, (blk + 1) * q_count // blocks)
    return out


@_jit
def _knn_block(points, lo, dims, offsets, order, cell, queries, k, out, first, stop):
    """:func:`knn` of the queries ``first`` to ``stop`` - 1, written into ``out``."""
    best_d = np.empty(k, np.float64)
    best_i = np.empty(k, np.int64)
    c = np.empty(3, np.int64)
    for qi in range(first, stop):
        qx, qy, qz = queries[qi, 0], queries[qi, 1], queries[qi, 2]
        for d in range(3):
            c[d] = min(max(int(np.floor((queries[qi, d] - lo[d]) / cell)), 0), dims[d] - 1)
        found = 0
        r = 0
        while True:
            for a in range(max(c[0] - r, 0), min(c[0] + r, dims[0] - 1) + 1):
                gap_a = _gap(qx, lo[0] + cell * a, cell)
                for b in range(max(c[1] - r, 0), min(c[1] + r, dims[1] - 1) + 1):
                    gap_ab = gap_a + _gap(qy, lo[1] + cell * b, cell)
                    if found == k and gap_ab >= best_d[k - 1]:
                        continue
                    ring = abs(a - c[0]) == r or abs(b - c[1]) == r
                    step = 1 if ring else 2 * r
                    z = max(c[2] - r, 0) if ring else c[2] - r
                    while z <= min(c[2] + r, dims[2] - 1):
                        # Cells farther than the k-th found cannot hold a nearer point.
                        if z >= 0 and not (found == k and gap_ab + _gap(
                                qz, lo[2] + cell * z, cell) >= best_d[k - 1]):
                            cid = (a * dims[1] + b) * dims[2] + z
                            for s in range(offsets[cid], offsets[cid + 1]):
                                i = order[s]
                                dx = points[i, 0] - qx
                                dy = points[i, 1] - qy
                                dz = points[i, 2] - qz
                                dist = dx * dx + dy * dy + dz * dz
                                if found < k or dist < best_d[found - 1]:
                                    t = found if found < k else k - 1
                                    while t > 0 and best_d[t - 1] > dist:
                                        best_d[t] = best_d[t - 1]
                                        best_i[t] = best_i[t - 1]
                                        t -= 1
                                    best_d[t] = dist
                                    best_i[t] = i
                                    if found < k:
                                        found += 1
                        z += step  # 1 along the ring, else its two faces 2r apart
            # Every unvisited point lies beyond one of the visited block's inner faces.
            bound = np.inf
            for d in range(3):
                if c[d] - r > 0:
                    bound = min(bound, queries[qi, d] - (lo[d] + cell * (c[d] - r)))
                if c[d] + r + 1 < dims[d]:
                    bound = min(bound, lo[d] + cell * (c[d] + r + 1) - queries[qi, d])
            # Done when the block covers the whole grid or no unvisited point can be nearer.
            if bound == np.inf or (found == k and best_d[k - 1] <= bound * bound):
                break
            r += 1
        out[qi, :found] = best_i[:found]


@_jit
def cells(points: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``sinkhorn._cluster``: centroids (C, 3) float32, point counts (C,) float32 and cell label
    (P,) int64 of the occupied cubic cells of size ``cell``, labelled in the order of their
    (x, y, z) keys as torch.unique numbers them."""
    p = points.shape[0]
    size = np.float32(cell)
    index = np.empty((p, 3), np.int64)
    for i in range(p):
        for d in range(3):
            index[i, d] = np.int64(np.floor(points[i, d] / size))
    for d in range(3):
        index[:, d] -= index[:, d].min()
    span = index.max() + 1
    keys = (index[:, 0] * span + index[:, 1]) * span + index[:, 2]
    order = np.argsort(keys, kind="mergesort")
    label = np.empty(p, np.int64)
    count = -1
    last = -1
    for q in range(p):
        k = keys[order[q]]
        if k != last:
            count += 1
            last = k
        label[order[q]] = count
    counts = np.zeros(count + 1, np.float32)
    sums = np.zeros((count + 1, 3), np.float32)
    for i in range(p):
        counts[label[i]] += np.float32(1.0)
        for d in range(3):
            sums[label[i], d] += points[i, d]
    for c in range(count + 1):
        for d in range(3):
            sums[c, d] /= counts[c]
    return sums, counts, label


@_jit
def support(
    rows: np.ndarray, cols: np.ndarray, x: np.ndarray, y: np.ndarray
) -> tuple[np.ndarray, ...]:
    """CSR union of candidate pairs, both ways round.

    Args:
        rows: (N, k) int64 candidate targets of each source; cols: (M, k') int64 candidate
            sources of each target; x: (N, 3), y: (M, 3) float32 points.

    Returns:
        row, col, crow, cost (pairs sorted by source, then target) and t_row, t_col, t_crow,
        t_cost (the transpose: sorted by target, then source), as ``sinkhorn._Edges``.
    """
    n, kr = rows.shape
    m, kc = cols.shape
    start = np.zeros(n + 1, np.int64)
    for i in range(n):
        start[i + 1] += kr
    for j in range(m):
        for t in range(kc):
            start[cols[j, t] + 1] += 1
    for i in range(n):
        start[i + 1] += start[i]
    bucket = np.empty(start[n], np.int64)
    fill = start[:n].copy()
    for i in range(n):
        for t in range(kr):
            bucket[fill[i]] = rows[i, t]
            fill[i] += 1
    for j in range(m):
        for t in range(kc):
            i = cols[j, t]
            bucket[fill[i]] = j
            fill[i] += 1
    crow = np.zeros(n + 1, np.int64)
    col = np.empty(start[n], np.int64)
    e = 0
    for i in range(n):
        lo, hi = start[i], start[i + 1]
        for q in range(lo + 1, hi):  # insertion sort: a few dozen candidates per source
            v = bucket[q]
            r = q - 1
            while r >= lo and bucket[r] > v:
                bucket[r + 1] = bucket[r]
                r -= 1
            bucket[r + 1] = v
        last = -1
        for q in range(lo, hi):
            if bucket[q] != last:
                last = bucket[q]
                col[e] = last
                e += 1
        crow[i + 1] = e
    col = col[:e]
    row = np.empty(e, np.int64)
    cost = np.empty(e, np.float32)
    t_crow = np.zeros(m + 1, np.int64)
    for i in range(n):
        for p in range(crow[i], crow[i + 1]):
            j = col[p]
            row[p] = i
            d0 = x[i, 0] - y[j, 0]
            d1 = x[i, 1] - y[j, 1]
            d2 = x[i, 2] - y[j, 2]
            cost[p] = d0 * d0 + d1 * d1 + d2 * d2
            t_crow[j + 1] += 1
    for j in range(m):
        t_crow[j + 1] += t_crow[j]
    t_fill = t_crow[:m].copy()
    t_row = np.empty(e, np.int64)
    t_col = np.empty(e, np.int64)
    t_cost = np.empty(e, np.float32)
    for p in range(e):  # sources ascend, so each target's sources come out sorted
        j = col[p]
        q = t_fill[j]
        t_fill[j] += 1
        t_row[q] = j
        t_col[q] = row[p]
        t_cost[q] = cost[p]
    return row, col, crow, cost, t_row, t_col, t_crow, t_cost


@_par
def _rows_times(crow, col, kernel, v, out):
    """out = K v for the CSR kernel (each row's terms added in column order)."""
    for i in nb.prange(crow.shape[0] - 1):
        acc = np.float32(0.0)
        for p in range(crow[i], crow[i + 1]):
            acc += kernel[p] * v[col[p]]
        out[i] = acc


# The dense solve's loops run over rows of 2-D views (numba then drops the index checks that
# stop vectorisation, several times faster for a coarse problem) on one thread (a few hundred
# rows: a parallel region's start-up would cost more than it saves). Its sums are reassociated
# so that they vectorise: the dense coarse solve agrees with the torch path to rounding only.
@nb.njit(cache=True, error_model="numpy", fastmath={"reassoc", "contract"})
def _dense_rows_times(kernel, v, out):
    """out = K v for a dense row-major (len(out), len(v)) kernel, flattened."""
    k = kernel.reshape((out.shape[0], v.shape[0]))
    for i in range(k.shape[0]):
        row = k[i]
        acc = np.float32(0.0)
        for j in range(row.shape[0]):
            acc += row[j] * v[j]
        out[i] = acc


@_jit
def _dense_cols_times(kernel, u, out):
    """out = K^T u for a dense row-major (len(u), len(out)) kernel, flattened (rows in order)."""
    k = kernel.reshape((u.shape[0], out.shape[0]))
    out[:] = 0.0
    for i in range(k.shape[0]):
        row = k[i]
        ui = u[i]
        for j in range(row.shape[0]):
            out[j] += row[j] * ui


@_jit
def _times(crow, col, kernel, v, out, transposed):
    """out = K v (``transposed``: K^T v) for a CSR kernel, or, when ``crow`` is empty, for the
    dense row-major kernel of a dense problem (``kernel`` is then the same in both directions)."""
    if crow.shape[0] > 0:
        _rows_times(crow, col, kernel, v, out)
    elif transposed:
        _dense_cols_times(kernel, v, out)
    else:
        _dense_rows_times(kernel, v, out)


@_jit
def _log_into(x, out, scratch):
    """out = log(x) for positive normal float32 ``x`` (anything else gives garbage), within
    about 2 ulp; ``scratch``: int32 of its length. x = m 2^e with m in [sqrt(1/2), sqrt(2)),
    then log(m) by the series in s = (m - 1) / (m + 1), all of which vectorises."""
    bits = x.view(np.int32)
    for i in range(x.shape[0]):
        e = (bits[i] - np.int32(0x3F3504F3)) >> np.int32(23)  # 0x3F3504F3: sqrt(1/2)
        scratch[i] = bits[i] - (e << np.int32(23))
        out[i] = np.float32(e)
    m = scratch.view(np.float32)
    for i in range(x.shape[0]):
        f = m[i] - np.float32(1.0)
        t = f / (np.float32(2.0) + f)
        z = t * t
        w = z * z
        r = z * (np.float32(0.66666662693) + w * np.float32(0.28498786688)) + w * (
            np.float32(0.40000972152) + w * np.float32(0.24279078841))
        half = np.float32(0.5) * f * f
        out[i] = out[i] * _LN2 + (f - (half - t * (half + r)))


@_jit
def _relaxed(new, old, mass, relax):
    """new <- new^relax old^(1 - relax) where mass > 0, else 0 (as the torch path).

    As exp(relax log new + (1 - relax) log old) with the vectorised log and exp, on one
    thread (14 us for 2,500 values against 31-33 us of scalar powf calls on two threads; 13
    relaxed iterations a global-step match call it 26 times); values outside their range
    (zero, subnormal, infinite, NaN, or a result beyond [e^-80, e^60]) take powf."""
    n = new.shape[0]
    rest = np.float32(1.0) - relax
    log_new = np.empty(n, np.float32)
    log_old = np.empty(n, np.float32)
    bits = np.empty(n, np.int32)
    _log_into(new, log_new, bits)
    _log_into(old, log_old, bits)
    for i in range(n):
        log_new[i] = relax * log_new[i] + rest * log_old[i]
    log_old[:] = log_new
    _exp_clamped(log_old, bits)
    for i in range(n):
        x, y, z = new[i], old[i], log_new[i]
        if mass[i] <= 0:
            new[i] = np.float32(0.0)
        elif _TINY <= x <= _HUGE and _TINY <= y <= _HUGE and _LOW <= z <= _HIGH:
            new[i] = log_old[i]
        else:
            new[i] = x ** relax * y ** rest


@_jit
def _exp_clamped(z, bits):
    """z <- exp(clamp(z, -80, 60)) in place for a float32 vector, within 2 ulp; ``bits``: int32
    scratch of its length.

    numba's np.exp is a scalar libm call (3.5 ns a value here); this splits off 2^k, takes a
    degree-7 Taylor polynomial of e^r on |r| <= ln2 / 2 and builds 2^k from its exponent bits,
    all of which vectorises (1 ns)."""
    for q in range(z.shape[0]):
        x = min(max(z[q], _LOW), _HIGH)
        k = np.floor(x * _LOG2E + np.float32(0.5))
        r = (x - k * _LN2_HI) - k * _LN2_LO
        p = np.float32(1.0 / 5040.0)
        p = p * r + np.float32(1.0 / 720.0)
        p = p * r + np.float32(1.0 / 120.0)
        p = p * r + np.float32(1.0 / 24.0)
        p = p * r + np.float32(1.0 / 6.0)
        p = p * r + np.float32(0.5)
        p = p * r + np.float32(1.0)
        z[q] = p * r + np.float32(1.0)
        bits[q] = (np.int32(k) + np.int32(127)) << np.int32(23)  # 2^k, k in [-116, 87]
    scale = bits.view(np.float32)
    for q in range(z.shape[0]):
        z[q] *= scale[q]


@_par
def _exp_kernel(crow, col, cost, f, g, eps, out, bits, blocks):
    """out[p] = exp(clamp((f_i + g_j - cost_p) / eps)) over the CSR pairs (i, j = col[p]);
    the exponentials in ``blocks`` ranges."""
    for i in nb.prange(crow.shape[0] - 1):
        fi = f[i]
        for p in range(crow[i], crow[i + 1]):
            out[p] = (fi + g[col[p]] - cost[p]) / eps
    e = out.shape[0]
    for blk in nb.prange(blocks):
        lo, hi = blk * e // blocks, (blk + 1) * e // blocks
        _exp_clamped(out[lo:hi], bits[lo:hi])


@_jit
def _dense_exp_kernel(cost, f, g, eps, out, bits):
    """out[i, j] = exp(clamp((f_i + g_j - cost_ij) / eps)) over a dense row-major kernel."""
    n, m = f.shape[0], g.shape[0]
    c2 = cost.reshape((n, m))
    o2 = out.reshape((n, m))
    for i in range(n):
        c_row, o_row, fi = c2[i], o2[i], f[i]
        for j in range(m):
            o_row[j] = (fi + g[j] - c_row[j]) / eps
    _exp_clamped(out, bits)


@_jit
def _marginal_error(u, kv, a, a_sum):
    err = np.float32(0.0)
    for i in range(u.shape[0]):
        err += abs(u[i] * kv[i] - a[i])
    return err / a_sum


@_jit
def _all_finite(v):
    return np.isfinite(v).all()


@_jit
def _iterate(crow, col, kernel, t_crow, t_col, t_kernel, a, b, iterations, tolerance, omega):
    """``sinkhorn._iterate`` for one sparse problem; tolerance < 0: no early stop. ``t_*``: the
    transposed kernel, whose rows list each target's sources in ascending order, so K^T u adds
    them in the order the torch path's scatter does. Empty ``crow`` and ``t_crow``: ``kernel``
    is a dense problem's row-major kernel (see :func:`_times`)."""
    n, m = a.shape[0], b.shape[0]
    u = np.ones(n, np.float32)
    v = np.ones(m, np.float32)
    safe_u, safe_v = u.copy(), v.copy()
    kv = np.empty(n, np.float32)
    ktu = np.empty(m, np.float32)
    a_sum = a.sum()
    relax = np.float32(1.0)
    relaxing = False
    done = 0
    for it in range(iterations):
        _times(crow, col, kernel, v, kv, False)
        if tolerance >= 0 and it > 0:
            err = _marginal_error(u, kv, a, a_sum)
            if relaxing and not np.isfinite(err):
                # Over-relaxation diverged: back to the last finite scalings, omega = 1.
                u[:] = safe_u
                v[:] = safe_v
                relax = np.float32(1.0)
                _times(crow, col, kernel, v, kv, False)
                err = _marginal_error(u, kv, a, a_sum)
            if err < tolerance:
                break
            safe_u[:] = u
            safe_v[:] = v
        u_new = a / np.maximum(kv, _TINY)
        if relaxing:
            _relaxed(u_new, u, a, relax)
        u = u_new
        _times(t_crow, t_col, t_kernel, u, ktu, True)
        v_new = b / np.maximum(ktu, _TINY)
        if relaxing:
            _relaxed(v_new, v, b, relax)
        v = v_new
        if omega != 1.0 and not relaxing:
            relaxing = True
            relax = np.float32(omega)
        done += 1
    if not (_all_finite(u) and _all_finite(v)):
        u, v = safe_u, safe_v
    return u, v, done


@_jit
def _stage(crow, col, kernel, t_crow, t_col, t_kernel, a, b, f, g, eps, last, stage_iterations,
           iterations, tolerance, omega):
    """One epsilon stage on the kernel of potentials f, g: ``stage_iterations`` plain
    iterations, or for the ``last`` stage up to ``iterations`` over-relaxed ones stopped at
    ``tolerance``; returns the potentials with the scalings absorbed and the iterations run."""
    u, v, done = _iterate(
        crow, col, kernel, t_crow, t_col, t_kernel, a, b,
        iterations if last else stage_iterations,
        tolerance if last else -1.0,
        omega if last else 1.0,
    )
    return f + eps * np.log(np.maximum(u, _TINY)), g + eps * np.log(np.maximum(v, _TINY)), done


@_jit
def solve(crow, col, cost, t_crow, t_col, t_cost, a, b, g, epsilons, stage_iterations,
          iterations, tolerance, omega, blocks):
    """``sinkhorn._solve_sparse`` on CSR arrays: balanced Sinkhorn restricted to the support.

    Args:
        crow (N + 1,), col (E,) int64, cost (E,) float32: the support; t_crow (M + 1,),
        t_col (E,), t_cost (E,): its transpose; a (N,), b (M,) float32 masses; g (M,) float32
        initial target potential; epsilons (S,) float64 stages; blocks: the thread count.

    Returns:
        f (N,), g (M,) float32 potentials and the iterations run.
    """
    n = a.shape[0]
    g = g.copy()
    f = np.empty(n, np.float32)
    for i in range(n):  # the hard c-transform of g: every kernel row peaks at exp(0)
        best = -np.inf
        for p in range(crow[i], crow[i + 1]):
            best = max(best, g[col[p]] - cost[p])
        f[i] = -best
    kernel = np.empty(cost.shape[0], np.float32)
    t_kernel = np.empty(cost.shape[0], np.float32)
    bits = np.empty(cost.shape[0], np.int32)
    total = 0
    stages = epsilons.shape[0]
    for s in range(stages):
        eps = np.float32(epsilons[s])
        _exp_kernel(crow, col, cost, f, g, eps, kernel, bits, blocks)
        _exp_kernel(t_crow, t_col, t_cost, g, f, eps, t_kernel, bits, blocks)  # transposed
        f, g, done = _stage(crow, col, kernel, t_crow, t_col, t_kernel, a, b, f, g, eps,
                            s == stages - 1, stage_iterations, iterations, tolerance, omega)
        total += done
    return f, g, total


@_jit
def dense_solve(x, y, a, b, epsilons, stage_iterations, iterations, tolerance, omega):
    """``sinkhorn._solve`` for one small unpadded problem from g = 0 (the multiscale solve's
    coarse problem between cell centroids), then the plan's barycentres.

    Args:
        x (N, 3), y (M, 3) float32 points; a (N,), b (M,) float32 masses of equal totals;
        epsilons (S,) float64 stages; the rest as :func:`solve`.

    Returns:
        f (N,), g (M,) float32 potentials, the iterations run, and, under the plan at the last
        epsilon, where each source goes (N, 3) and where each target comes from (M, 3).
    """
    n, m = x.shape[0], y.shape[0]
    cost = np.empty(n * m, np.float32)
    f = np.empty(n, np.float32)
    g = np.zeros(m, np.float32)
    for i in range(n):
        best = np.inf
        for j in range(m):
            d0 = x[i, 0] - y[j, 0]
            d1 = x[i, 1] - y[j, 1]
            d2 = x[i, 2] - y[j, 2]
            c = d0 * d0 + d1 * d1 + d2 * d2
            cost[i * m + j] = c
            best = min(best, c)
        f[i] = best  # the hard c-transform of g = 0: every kernel row peaks at exp(0)
    kernel = np.empty(n * m, np.float32)
    bits = np.empty(n * m, np.int32)
    none = np.empty(0, np.int64)
    total = 0
    stages = epsilons.shape[0]
    for s in range(stages):
        eps = np.float32(epsilons[s])
        _dense_exp_kernel(cost, f, g, eps, kernel, bits)
        f, g, done = _stage(none, none, kernel, none, none, kernel, a, b, f, g, eps,
                            s == stages - 1, stage_iterations, iterations, tolerance, omega)
        total += done
    _dense_exp_kernel(cost, f, g, np.float32(epsilons[stages - 1]), kernel, bits)
    plan = kernel.reshape((n, m))
    to_y = np.zeros((n, 3), np.float32)
    from_x = np.zeros((m, 3), np.float32)
    col_mass = np.zeros(m, np.float32)
    for i in range(n):
        row = plan[i]
        mass = np.float32(0.0)
        for j in range(m):
            mass += row[j]
            col_mass[j] += row[j]
            for d in range(3):
                to_y[i, d] += row[j] * y[j, d]
                from_x[j, d] += row[j] * x[i, d]
        to_y[i] /= mass
    for j in range(m):
        from_x[j] /= col_mass[j]
    return f, g, total, to_y, from_x


@_jit
def _best_free(x, y, f, g, i, taken):
    """Best untaken target of source i over all targets (-1, -inf if none)."""
    best, pick = -np.inf, -1
    for j in range(y.shape[0]):
        if taken[j]:
            continue
        gj = g[j] if np.isfinite(g[j]) else np.float32(0.0)
        s = np.float32(2.0) * (x[i, 0] * y[j, 0] + x[i, 1] * y[j, 1] + x[i, 2] * y[j, 2]) + (
            gj - (y[j, 0] * y[j, 0] + y[j, 1] * y[j, 1] + y[j, 2] * y[j, 2]))
        if s > best:
            best, pick = s, j
    fi = f[i] if np.isfinite(f[i]) else np.float32(0.0)
    return pick, best + fi - (x[i, 0] * x[i, 0] + x[i, 1] * x[i, 1] + x[i, 2] * x[i, 2])


@_jit
def _edge_best(crow, col, score, i, taken):
    """Source i's edge of largest score whose target is free (first one on ties)."""
    best, pick = -np.inf, -1
    for p in range(crow[i], crow[i + 1]):
        s = score[p]
        if s > best and not taken[col[p]]:
            best, pick = s, col[p]
    return pick, best


@_jit
def assign(crow, col, cost, x, y, f, g, one_to_one):
    """``sinkhorn._assign_sparse``: (N,) plan row argmax over the support, then, when
    ``one_to_one`` and N <= M, rounds in which a target claimed by several sources keeps the
    largest plan entry (the first claim on ties) and the others take their best free target.
    Returns the assignment and the rounds run (-1: a round found no winner, non-finite plan)."""
    n, m = x.shape[0], y.shape[0]
    score = np.empty(cost.shape[0], np.float32)
    for i in range(n):
        for p in range(crow[i], crow[i + 1]):
            score[p] = f[i] + g[col[p]] - cost[p]
    taken = np.zeros(m, np.bool_)
    choice = np.empty(n, np.int64)
    value = np.empty(n, np.float32)
    for i in range(n):
        choice[i], value[i] = _edge_best(crow, col, score, i, taken)
        if choice[i] < 0:  # no finite plan entry on the support (e.g. underflow)
            choice[i], value[i] = _best_free(x, y, f, g, i, taken)
    if not one_to_one or n > m:
        return choice, 0
    pending = np.arange(n)
    top = np.empty(m, np.float32)
    first = np.empty(m, np.int64)
    rounds = 0
    while pending.shape[0] > 0:
        rounds += 1
        for q in range(pending.shape[0]):
            top[choice[pending[q]]] = -np.inf
            first[choice[pending[q]]] = -1
        for q in range(pending.shape[0]):
            j = choice[pending[q]]
            top[j] = max(top[j], value[pending[q]])
        for q in range(pending.shape[0]):
            j = choice[pending[q]]
            if first[j] < 0 and value[pending[q]] >= top[j]:
                first[j] = q
        lost = 0
        for q in range(pending.shape[0]):
            j = choice[pending[q]]
            if first[j] == q:
                taken[j] = True
            else:
                pending[lost] = pending[q]
                lost += 1
        if lost == pending.shape[0]:
            return choice, -1
        pending = pending[:lost]
        for q in range(lost):
            i = pending[q]
            choice[i], value[i] = _edge_best(crow, col, score, i, taken)
            if choice[i] < 0:  # every candidate taken: look at every free target
                choice[i], value[i] = _best_free(x, y, f, g, i, taken)
    return choice, rounds
