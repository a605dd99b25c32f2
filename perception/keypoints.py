"""Key points and the elevation map: K-means on the sagittal projection.

The paper prunes the projected cloud with K-means (it cites global k-means, Likas, Vlassis and
Verbeek 2003) into key points; sorted by x they form the elevation map. Here:

* :func:`prebin` sums the projected points into an (x, z) grid of ``bin_m`` cells and returns one
  weighted sample per occupied cell (the mean of its points, weight = count). Weighted K-means on
  those samples minimises the same objective as K-means on all points, except that the points of
  one cell cannot be split between clusters; with 5 mm cells that moves no centroid by more than
  a few millimetres (``tools/tune_keypoints.py``) while cutting tens of thousands of points to a
  few hundred. ``bin_m=0`` turns binning off.
* :func:`kmeans_keypoints` runs scikit-learn's ``KMeans`` (default, ``n_init=1``) from a
  deterministic initialisation (weighted quantiles along x, so the same frame always gives the
  same key points), a small numpy Lloyd iteration (``backend="numpy"``, same initialisation, same
  objective; measured against scikit-learn in ``stepsight bench``), or global k-means
  (``method="global"``) in the fast variant of Likas et al. (2003, section 2.1): clusters are added
  one at a time, each new centre starts at the sample that maximises the guaranteed error
  reduction ``b_n = sum_j w_j max(d_j - |x_n - x_j|^2, 0)``, then all centres are refined with K-means.

Defaults (``n_clusters=24``, ``bin_m=0.005``) come from ``tools/tune_keypoints.py`` run on
synthetic scenes and seeds that the tests do not use; the figures are in ``docs/perception.md``.
"""

from __future__ import annotations

import numpy as np

#: Default number of key points (measured in docs/perception.md: 24 beats the notes' 12 in paper mode).
N_CLUSTERS = 24
#: Default pre-binning cell (metres) in x and z.
BIN_M = 0.005


def prebin(points_xz: np.ndarray, bin_m: float = BIN_M):
    """Sum sagittal points into an (x, z) grid; one weighted sample per occupied cell.

    Parameters
    ----------
    points_xz : (N, 2) float
        Sagittal projection (x, z), world frame, metres.
    bin_m : float
        Cell size in metres; 0 returns the points with unit weights.

    Returns
    -------
    samples : (M, 2) float64
        Mean (x, z) of the points in each occupied cell, sorted by cell (x major).
    weights : (M,) float64
        Number of points in each cell.

    Examples
    --------
    >>> s, w = prebin(np.array([[0.001, 0.0], [0.002, 0.0], [0.5, 0.1]]), 0.01)
    >>> np.round(s, 4).tolist(), w.tolist()
    ([[0.0015, 0.0], [0.5, 0.1]], [2.0, 1.0])
    """
    p = np.asarray(points_xz)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points_xz: expected shape (N, 2), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("points_xz: expected finite points (NaN or inf found)")
    return prebin_columns(np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1]), bin_m)


def prebin_columns(x: np.ndarray, z: np.ndarray, bin_m: float = BIN_M):
    """:func:`prebin` on separate contiguous x and z arrays (the pipeline's layout; faster).

    The values must be finite (the pipeline's crop comparisons guarantee it); not checked here.
    """
    if bin_m < 0:
        raise ValueError(f"bin_m: expected >= 0 metres, got {bin_m}")
    if len(x) == 0 or bin_m == 0:
        return np.stack([x, z], axis=1).astype(np.float64), np.ones(len(x))
    inv = 1.0 / bin_m
    ix = ((x - x.min()) * inv).astype(np.intp)
    iz = ((z - z.min()) * inv).astype(np.intp)
    nz = int(iz.max()) + 1
    cell = ix * nz + iz
    n_cells = (int(ix.max()) + 1) * nz
    if n_cells <= 4 * len(x) + 65536:
        counts = np.bincount(cell, minlength=n_cells)
        occ = np.flatnonzero(counts)
        sx = np.bincount(cell, weights=x, minlength=n_cells)[occ]
        sz = np.bincount(cell, weights=z, minlength=n_cells)[occ]
        w = counts[occ].astype(np.float64)
    else:  # sparse grid (a long, tall range): sort instead of a dense histogram
        occ, inv_idx, cnt = np.unique(cell, return_inverse=True, return_counts=True)
        sx = np.bincount(inv_idx, weights=x)
        sz = np.bincount(inv_idx, weights=z)
        w = cnt.astype(np.float64)
    return np.stack([sx / w, sz / w], axis=1), w


def quantile_init(samples: np.ndarray, weights: np.ndarray, k: int) -> np.ndarray:
    """Deterministic K-means initialisation: the samples at k evenly spaced weighted ranks along x.

    Returns
    -------
    centres : (k, 2) float64 (distinct samples; fewer rows if there are fewer distinct samples)

    Examples
    --------
    >>> quantile_init(np.array([[0., 0], [1, 0], [2, 0], [3, 0]]), np.ones(4), 2).tolist()
    [[0.0, 0.0], [2.0, 0.0]]
    """
    order = np.argsort(samples[:, 0], kind="stable")
    cw = np.cumsum(weights[order])
    targets = (np.arange(k) + 0.5) / k * cw[-1]
    idx = np.unique(order[np.minimum(np.searchsorted(cw, targets), len(order) - 1)])
    return samples[idx]


def _lloyd_numpy(x: np.ndarray, w: np.ndarray, centres: np.ndarray, max_iter: int = 100, tol: float = 1e-4):
    """Weighted Lloyd iterations with scikit-learn's stopping rule; returns (centres, labels, inertia).

    Stops when the labels no longer change, or when the summed squared centre shift falls below
    ``tol`` times the mean per-feature variance of x (as ``sklearn.cluster.KMeans``). Empty
    clusters keep their centre.
    """
    c = np.array(centres, dtype=np.float64)
    x0, x1 = np.ascontiguousarray(x[:, 0]), np.ascontiguousarray(x[:, 1])
    tol_abs = tol * float(np.mean(np.var(x, axis=0)))
    k = len(c)
    lab_old = None
    for _ in range(max_iter):
        d2 = (x0[:, None] - c[None, :, 0]) ** 2 + (x1[:, None] - c[None, :, 1]) ** 2
        lab = d2.argmin(axis=1)
        if lab_old is not None and np.array_equal(lab, lab_old):
            break
        sw = np.bincount(lab, weights=w, minlength=k)
        ok = sw > 0
        new = c.copy()
        new[ok, 0] = np.bincount(lab, weights=w * x0, minlength=k)[ok] / sw[ok]
        new[ok, 1] = np.bincount(lab, weights=w * x1, minlength=k)[ok] / sw[ok]
        shift = float(((new - c) ** 2).sum())
        c, lab_old = new, lab
        if shift <= tol_abs:
            break
    # labels and inertia of the final centres
    d2 = (x0[:, None] - c[None, :, 0]) ** 2 + (x1[:, None] - c[None, :, 1]) ** 2
    lab = d2.argmin(axis=1)
    inertia = float((w * d2[np.arange(len(x)), lab]).sum())
    return c, lab, inertia


_CONTROLLER = None


def _single_thread():
    """A context limiting OpenMP to one thread (created once; entering it costs ~10 us).

    scikit-learn's Lloyd loop is OpenMP-parallel; on a few hundred samples the threads only
    synchronise, and when the other core is busy every barrier waits for a time slice (measured:
    0.6 ms single-threaded versus 16 ms with two threads on a loaded 2-core machine).
    """
    global _CONTROLLER
    if _CONTROLLER is None:
        from threadpoolctl import ThreadpoolController

        _CONTROLLER = ThreadpoolController()
    return _CONTROLLER.limit(limits=1, user_api="openmp")


def _kmeans(x, w, init, backend: str, max_iter: int):
    if backend == "sklearn":
        import sklearn
        from sklearn.cluster import KMeans

        km = KMeans(n_clusters=len(init), init=init, n_init=1, max_iter=max_iter, algorithm="lloyd")
        # the samples are finite (crop comparisons drop NaN and inf) and the parameters are built
        # here, so scikit-learn's per-call checks are skipped: a third of its time on 300 samples
        with _single_thread(), sklearn.config_context(assume_finite=True, skip_parameter_validation=True):
            km.fit(x, sample_weight=w)
        return km.cluster_centers_, km.labels_, float(km.inertia_)
    if backend == "numpy":
        return _lloyd_numpy(x, w, init, max_iter=max_iter)
    raise ValueError(f"backend: expected 'sklearn' or 'numpy', got {backend!r}")


def global_kmeans(x: np.ndarray, w: np.ndarray, k: int, backend: str = "sklearn", max_iter: int = 100):
    """Fast global k-means (Likas, Vlassis and Verbeek 2003), weighted samples.

    Returns (centres (k', 2), labels (M,), inertia); k' = min(k, number of distinct samples).

    Examples
    --------
    >>> x = np.array([[0., 0], [0.01, 0], [1, 0], [1.01, 0]])
    >>> c, _, _ = global_kmeans(x, np.ones(4), 2, backend="numpy")
    >>> np.round(np.sort(c[:, 0]), 3).tolist()
    [0.005, 1.005]
    """
    wsum = w.sum()
    c = (x * w[:, None]).sum(axis=0, keepdims=True) / wsum
    d_best = ((x - c) ** 2).sum(axis=1)
    lab = np.zeros(len(x), dtype=np.int64)
    inertia = float((w * d_best).sum())
    # pairwise squared distances between samples (M is a few hundred after binning)
    pd2 = ((x[:, None, :] - x[None, :, :]) ** 2).sum(axis=2)
    for _ in range(1, k):
        gain = (w[None, :] * np.maximum(d_best[None, :] - pd2, 0.0)).sum(axis=1)
        n = int(np.argmax(gain))
        if gain[n] <= 0:
            break
        c, lab, inertia = _kmeans(x, w, np.vstack([c, x[n]]), backend, max_iter)
        d_best = ((x - c[lab]) ** 2).sum(axis=1)
    return c, lab, inertia


def kmeans_keypoints(points_xz: np.ndarray, n_clusters: int = N_CLUSTERS, bin_m: float = BIN_M,
                     method: str = "kmeans", backend: str = "sklearn", max_iter: int = 100) -> np.ndarray:
    """Key points of a sagittal projection, sorted by x: the elevation map's vertices.

    Parameters
    ----------
    points_xz : (N, 2) float
        Sagittal projection (x, z), world frame, metres.
    n_clusters : int
        Number of key points (fewer if there are fewer distinct samples).
    bin_m : float
        Pre-binning cell (metres, see :func:`prebin`); 0 clusters every point.
    method : {"kmeans", "global"}
        K-means from the deterministic quantile initialisation, or global k-means.
    backend : {"sklearn", "numpy"}
        scikit-learn's ``KMeans`` or the numpy Lloyd iteration for each K-means run.

    Returns
    -------
    keypoints : (K, 2) float64, (x, z), world frame, metres, sorted by x

    Examples
    --------
    >>> x = np.linspace(0, 1, 101)
    >>> pts = np.stack([x, np.where(x > 0.5, 0.08, 0.0)], axis=1)
    >>> kp = kmeans_keypoints(pts, n_clusters=4, backend="numpy")
    >>> kp.shape, float(kp[:, 1].max())
    ((4, 2), 0.08)
    """
    if not isinstance(n_clusters, (int, np.integer)) or n_clusters < 1:
        raise ValueError(f"n_clusters: expected a positive integer, got {n_clusters!r}")
    if method not in ("kmeans", "global"):
        raise ValueError(f"method: expected 'kmeans' or 'global', got {method!r}")
    samples, weights = prebin(points_xz, bin_m)
    return keypoints_from_samples(samples, weights, n_clusters, method, backend, max_iter)


def keypoints_from_samples(samples: np.ndarray, weights: np.ndarray, n_clusters: int = N_CLUSTERS,
                           method: str = "kmeans", backend: str = "sklearn", max_iter: int = 100) -> np.ndarray:
    """The K-means part of :func:`kmeans_keypoints` on weighted samples (e.g. from :func:`prebin_columns`)."""
    if len(samples) == 0:
        return np.zeros((0, 2))
    if not (np.all(np.isfinite(samples)) and np.all(np.isfinite(weights)) and np.all(weights > 0)):
        raise ValueError("samples, weights: expected finite samples and positive finite weights")
    if method == "global":
        c, _, _ = global_kmeans(samples, weights, int(n_clusters), backend, max_iter)
    else:
        init = quantile_init(samples, weights, int(n_clusters))
        if len(init) == 1:
            c = (samples * weights[:, None]).sum(axis=0, keepdims=True) / weights.sum()
        else:
            c, _, _ = _kmeans(samples, weights, init, backend, max_iter)
    c = np.asarray(c, dtype=np.float64)
    return c[np.argsort(c[:, 0], kind="stable")]
