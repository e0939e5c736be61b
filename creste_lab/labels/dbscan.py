"""Point-cloud clustering primitives: DBSCAN on a k-d tree, multi-threshold DBSCAN, RANSAC ground plane.

:func:`dbscan` is the fast kernel (``scipy.spatial.cKDTree`` pair query + sparse connected components);
:func:`dbscan_reference` is the slow, obviously-correct textbook algorithm beside it (O(N²)), used by
the tests. Conventions follow scikit-learn: a point is *core* when at least ``min_samples`` points
(itself included) lie within ``eps``; clusters are the connected components of core points plus the
border points within ``eps`` of a core point; the rest is noise (−1). A border point within reach of
several clusters joins the one of its **nearest** core point (scikit-learn: the first one expanded), so
the result does not depend on the point order. Cluster ids are numbered by their lowest point index.

The reference runs ``cuml`` DBSCAN at eps (0.1, 0.2, 0.3) m with min_samples (5, 3, 5) on the non-ground
points, the ground being removed by Open3D's RANSAC plane (0.2 m, 3 points, 1000 iterations);
:func:`multi_dbscan` and :func:`ransac_plane` do the same without those libraries.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["dbscan", "dbscan_reference", "multi_dbscan", "ransac_plane"]


def _check(points: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 1:
        raise ValueError(f"dbscan: points must be (N, D), got {p.shape}")
    if not eps > 0 or min_samples < 1:
        raise ValueError(f"dbscan: need eps > 0 and min_samples >= 1, got {eps}, {min_samples}")
    return p


def _renumber(labels: np.ndarray) -> np.ndarray:
    """Renumber cluster ids 0.. by their lowest point index; keep −1."""
    out = np.full_like(labels, -1)
    m = labels >= 0
    if not m.any():
        return out
    ids = labels[m]
    first: dict[int, int] = {}
    for i, c in zip(np.flatnonzero(m), ids):
        if c not in first:
            first[c] = len(first)
    lut = np.array([first[c] for c in ids])
    out[m] = lut
    return out


def dbscan(points: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """Cluster (N, D) points; returns (N,) int64 labels, −1 = noise.

    Example:
        >>> pts = np.array([[0.0], [0.1], [0.2], [5.0]])
        >>> dbscan(pts, eps=0.15, min_samples=2).tolist()
        [0, 0, 0, -1]
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    p = _check(points, eps, min_samples)
    n = len(p)
    labels = np.full(n, -1, np.int64)
    if n == 0:
        return labels
    tree = cKDTree(p)
    pairs = tree.query_pairs(eps, output_type="ndarray")
    deg = np.ones(n, np.int64) + np.bincount(pairs.ravel(), minlength=n) if len(pairs) else np.ones(n, np.int64)
    core = deg >= min_samples
    if not core.any():
        return labels
    cc_pairs = pairs[core[pairs[:, 0]] & core[pairs[:, 1]]] if len(pairs) else pairs
    ci = np.flatnonzero(core)
    pos = np.full(n, -1)
    pos[ci] = np.arange(len(ci))
    g = (
        coo_matrix((np.ones(len(cc_pairs)), (pos[cc_pairs[:, 0]], pos[cc_pairs[:, 1]])), shape=(len(ci), len(ci)))
        if len(cc_pairs)
        else coo_matrix((len(ci), len(ci)))
    )
    _, comp = connected_components(g, directed=False)
    labels[ci] = comp
    # Border points: nearest core point within eps.
    border = np.flatnonzero(~core)
    if len(border):
        ctree = cKDTree(p[ci])
        d, j = ctree.query(p[border], k=1, distance_upper_bound=eps * (1 + 1e-12))
        ok = np.isfinite(d) & (d <= eps)
        labels[border[ok]] = comp[j[ok]]
    return _renumber(labels)


def dbscan_reference(points: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """Textbook DBSCAN by brute-force distances (O(N²)); border points join their nearest core point."""
    p = _check(points, eps, min_samples)
    n = len(p)
    if n == 0:
        return np.zeros(0, np.int64)
    D = np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(-1))
    nb = D <= eps
    core = nb.sum(1) >= min_samples
    labels = np.full(n, -1, np.int64)
    c = 0
    for i in range(n):
        if not core[i] or labels[i] >= 0:
            continue
        labels[i] = c
        stack = [i]
        while stack:
            q = stack.pop()
            for r in np.flatnonzero(nb[q] & core):
                if labels[r] < 0:
                    labels[r] = c
                    stack.append(int(r))
        c += 1
    for b in np.flatnonzero(~core):
        cand = np.flatnonzero(nb[b] & core)
        if len(cand):
            labels[b] = labels[cand[np.argmin(D[b, cand])]]
    return _renumber(labels)


def multi_dbscan(
    points: np.ndarray, eps: Sequence[float] = (0.1, 0.2, 0.3), min_samples: Sequence[int] = (5, 3, 5)
) -> list[np.ndarray]:
    """DBSCAN at several densities (the reference's three runs); returns one label array per run."""
    if len(eps) != len(min_samples):
        raise ValueError(f"multi_dbscan: {len(eps)} eps values but {len(min_samples)} min_samples")
    return [dbscan(points, e, m) for e, m in zip(eps, min_samples)]


def ransac_plane(
    points: np.ndarray, rng: np.random.Generator, *, threshold_m: float = 0.2, iterations: int = 1000, batch: int = 100
) -> tuple[np.ndarray, np.ndarray]:
    """Fit the dominant plane by RANSAC (3-point hypotheses); return ``(plane, inliers)``.

    Args:
        points: (N, ≥3) points, metres.
        rng: random generator for the hypotheses.
        threshold_m: inlier distance.
        iterations: hypotheses tried.
        batch: hypotheses scored per vectorised step.

    Returns:
        ``plane`` (4,) = (a, b, c, d) with unit normal, c ≥ 0, and ``a x + b y + c z + d = 0``;
        ``inliers`` (N,) bool, refined by a least-squares refit on the best hypothesis' inliers.

    Raises:
        ValueError: fewer than 3 points.
    """
    p = np.asarray(points, dtype=np.float64)[:, :3]
    n = len(p)
    if n < 3:
        raise ValueError(f"ransac_plane: need at least 3 points, got {n}")
    best_count, best = -1, None
    for start in range(0, iterations, batch):
        m = min(batch, iterations - start)
        idx = rng.integers(0, n, size=(m, 3))
        a, b, c = p[idx[:, 0]], p[idx[:, 1]], p[idx[:, 2]]
        nrm = np.cross(b - a, c - a)
        norm = np.linalg.norm(nrm, axis=1)
        ok = norm > 1e-9
        if not ok.any():
            continue
        nrm = nrm[ok] / norm[ok, None]
        d = -(nrm * a[ok]).sum(1)
        counts = (np.abs(p @ nrm.T + d) <= threshold_m).sum(0)
        j = int(np.argmax(counts))
        if counts[j] > best_count:
            best_count, best = int(counts[j]), (nrm[j], d[j])
    if best is None:
        raise ValueError("ransac_plane: all sampled point triples were degenerate (collinear points)")
    nrm, d = best
    inl = np.abs(p @ nrm + d) <= threshold_m
    if inl.sum() >= 3:  # least-squares refit
        q = p[inl]
        cen = q.mean(0)
        _, _, Vt = np.linalg.svd(q - cen, full_matrices=False)
        nrm2 = Vt[-1]
        d2 = -nrm2 @ cen
        inl2 = np.abs(p @ nrm2 + d2) <= threshold_m
        if inl2.sum() >= inl.sum():
            nrm, d, inl = nrm2, d2, inl2
    if nrm[2] < 0:
        nrm, d = -nrm, -d
    return np.array([*nrm, d]), inl
