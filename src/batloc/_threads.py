"""Both cores for the array work: fixed row ranges on a persistent thread pool (private).

Work is cut into ``CHUNKS`` fixed row ranges that depend on the sizes only, never on the number
of threads, and each range runs on one thread of a pool kept for the process (numpy's ufuncs,
BLAS, the ``nogil`` numba kernels and scipy's KD-tree queries release the GIL). Callers add
the ranges' partial results in range order, so what they compute is the same bit for bit
whatever ``workers`` is.

:func:`kd_query` is ``cKDTree.query`` over those ranges: scipy's own ``workers=-1`` starts new
threads on every call, which costs more than the search itself for the 10^4-10^5 queries of the
fine stage (20,000 nearest-neighbour queries into a 157,000-point scan: 11.0 ms with
``workers=-1``, 13.5 ms on one thread, 6.7 ms on this pool's two). :func:`kd_tree` builds the
trees it queries with scipy's sliding-midpoint split instead of the median one: 31 instead of
53 ms for that scan, the queries as fast or faster, the answers the same (the nearest point is
the nearest point, whatever the tree's shape; only exact ties may come in another order).
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import numpy as np

__all__ = ["CHUNKS", "MIN_PARALLEL_WORK", "blas_one_thread", "kd_query", "kd_tree", "map_ranges", "n_workers"]

#: fixed number of row ranges work is cut into (up to this many threads are used)
CHUNKS = 4
#: below this much work (point pairs, neighbour entries, query-neighbour pairs) one range, one
#: thread: 250,000 until the ninth session, which left BCPD++'s neighbour E-step at preset B
#: (10,000 targets x 24 neighbours) on one core; 100,000 took 7 % off the fine stage
MIN_PARALLEL_WORK = 100_000
#: a KD-tree query counts as this many units of work per neighbour asked for
KD_QUERY_WORK = 20

_POOLS: dict[int, ThreadPoolExecutor] = {}
_BLAS_CONTROLLER = None


def n_workers(workers: int | None) -> int:
    """Threads to use: ``workers``, or the cores this process may run on when None."""
    if workers is not None:
        return max(1, int(workers))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def _ranges(n: int, work: int) -> list[tuple[int, int]]:
    """Fixed row ranges of ``range(n)``: ``CHUNKS`` of them when ``work`` is large, else one."""
    k = CHUNKS if work >= MIN_PARALLEL_WORK else 1
    k = max(1, min(k, n))
    cuts = [n * i // k for i in range(k + 1)]
    return [(cuts[i], cuts[i + 1]) for i in range(k)]


def map_ranges(fn, n: int, work: int, workers: int | None):
    """``[fn(lo, hi) for (lo, hi) in _ranges(n, work)]``, run on up to ``workers`` threads."""
    rr = _ranges(n, work)
    w = min(n_workers(workers), len(rr))
    if w <= 1:
        return [fn(lo, hi) for lo, hi in rr]
    pool = _POOLS.get(w)
    if pool is None:
        pool = _POOLS[w] = ThreadPoolExecutor(max_workers=w, thread_name_prefix="batloc-pool")
    return list(pool.map(lambda r: fn(*r), rr))


def kd_tree(points: np.ndarray):
    """A ``scipy.spatial.cKDTree`` over ``points`` (n, D), built by sliding-midpoint splits
    (``balanced_tree=False``): faster to build on the scans' and models' surfaces, same answers."""
    from scipy.spatial import cKDTree

    return cKDTree(np.asarray(points, float), balanced_tree=False)


def kd_query(tree, queries: np.ndarray, k: int = 1, distance_upper_bound: float = np.inf,
             workers: int | None = None, eps: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``tree.query(queries, k=k, distance_upper_bound=..., eps=...)`` on the pool's threads.

    Parameters
    ----------
    tree : scipy.spatial.cKDTree
    queries : ndarray, shape (n, D)
    k : int
        Neighbours per query (``k = 1``: 1-D results, as scipy gives them).
    distance_upper_bound : float
        Neighbours farther than this are reported as ``inf`` and ``tree.n``.
    workers : int or None
        Threads (None: all cores); the result does not depend on it.
    eps : float
        scipy's approximate search (the ``k``-th neighbour within ``1 + eps`` of the true one).

    Returns
    -------
    d, i : ndarray, shape (n,) or (n, k)
        Exactly what one ``tree.query`` call returns: each query's answer is independent of the
        others, so the ranges' answers, stacked in order, are the whole call's.

    Examples
    --------
    >>> from scipy.spatial import cKDTree
    >>> P = np.random.default_rng(0).random((500, 3))
    >>> d, i = kd_query(cKDTree(P), P + 1e-3, k=2)
    >>> i.shape, bool((i[:, 0] == np.arange(500)).all())
    ((500, 2), True)
    """
    Q = np.asarray(queries, float)

    def part(lo, hi):
        return tree.query(Q[lo:hi], k=k, distance_upper_bound=distance_upper_bound, eps=eps)

    parts = map_ranges(part, len(Q), len(Q) * max(int(k), 1) * KD_QUERY_WORK, workers)
    if len(parts) == 1:
        return parts[0]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


@contextmanager
def blas_one_thread():
    """BLAS limited to one thread while our own threads split the work (OpenBLAS' threads on
    top of ours oversubscribe the cores, far slower on a shared machine). Loads scipy.linalg
    first so that its own OpenBLAS is limited too; ~10 us once set up."""
    global _BLAS_CONTROLLER
    if _BLAS_CONTROLLER is None:
        import scipy.linalg  # noqa: F401
        from threadpoolctl import ThreadpoolController

        _BLAS_CONTROLLER = ThreadpoolController()
    with _BLAS_CONTROLLER.limit(limits=1, user_api="blas"):
        yield
