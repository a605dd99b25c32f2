"""K-means key points: pre-binning, deterministic initialisation, scikit-learn / numpy / global k-means."""

import numpy as np
import pytest

from perception.keypoints import (global_kmeans, kmeans_keypoints, keypoints_from_samples, prebin, prebin_columns,
                                  quantile_init, _kmeans)


def step_profile(n=4000, seed=0, noise=0.0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.1, 1.0, n)
    z = np.where(x > 0.5, 0.08, 0.0) + rng.normal(0, noise, n) if noise else np.where(x > 0.5, 0.08, 0.0)
    face = np.stack([np.full(200, 0.5), rng.uniform(0, 0.08, 200)], 1)
    return np.vstack([np.stack([x, z], 1), face])


def test_prebin_keeps_the_weighted_mean_and_count():
    p = step_profile()
    s, w = prebin(p, 0.005)
    assert w.sum() == len(p)
    np.testing.assert_allclose((s * w[:, None]).sum(0) / w.sum(), p.mean(0), atol=1e-12)
    # cells are 5 mm: every sample lies within a cell of its points
    assert len(s) < len(p) / 5
    s0, w0 = prebin(p, 0.0)
    assert len(s0) == len(p) and np.all(w0 == 1)


def test_prebin_columns_equals_prebin_and_handles_a_sparse_grid():
    p = step_profile()
    a = prebin(p, 0.005)
    b = prebin_columns(p[:, 0].copy(), p[:, 1].copy(), 0.005)
    np.testing.assert_allclose(a[0], b[0])
    far = np.array([[0.0, 0.0], [100.0, 50.0]])  # 20000 x 10000 cells: the sparse path
    s, w = prebin(far, 0.005)
    assert s.tolist() == far.tolist() and w.tolist() == [1.0, 1.0]
    with pytest.raises(ValueError, match="bin_m"):
        prebin(p, -1.0)
    with pytest.raises(ValueError, match=r"expected shape \(N, 2\)"):
        prebin(np.zeros((5, 3)))


def test_quantile_init_is_deterministic_and_spread_along_x():
    p = step_profile()
    s, w = prebin(p, 0.005)
    a, b = quantile_init(s, w, 12), quantile_init(s, w, 12)
    np.testing.assert_array_equal(a, b)
    assert len(a) == 12 and np.all(np.diff(a[:, 0]) > 0)


def test_sklearn_and_numpy_lloyd_agree():
    p = step_profile(noise=0.002)
    s, w = prebin(p, 0.005)
    init = quantile_init(s, w, 12)
    c1, _, i1 = _kmeans(s, w, init, "sklearn", 300)
    c2, _, i2 = _kmeans(s, w, init, "numpy", 300)
    np.testing.assert_allclose(np.sort(c1, 0), np.sort(c2, 0), atol=1e-6)
    assert i1 == pytest.approx(i2, rel=1e-6)


def test_binning_moves_key_points_by_millimetres_only():
    p = step_profile(noise=0.002)
    a = kmeans_keypoints(p, 12, bin_m=0.0)
    b = kmeans_keypoints(p, 12, bin_m=0.005)
    assert np.abs(a - b).max() < 0.01


def test_global_kmeans_finds_separated_groups_and_never_increases_the_error():
    rng = np.random.default_rng(2)
    centres = np.array([[0.1, 0.0], [0.4, 0.0], [0.6, 0.16], [0.9, 0.16]])
    x = np.vstack([c + rng.normal(0, 0.005, (100, 2)) for c in centres])
    w = np.ones(len(x))
    c, lab, inertia = global_kmeans(x, w, 4, backend="numpy")
    np.testing.assert_allclose(np.sort(c[:, 0]), centres[:, 0], atol=0.005)
    prev = np.inf
    for k in range(1, 6):
        _, _, e = global_kmeans(x, w, k, backend="sklearn")
        assert e <= prev + 1e-9
        prev = e


def test_more_clusters_than_samples_and_single_sample():
    kp = keypoints_from_samples(np.array([[0.1, 0.0], [0.2, 0.0]]), np.ones(2), 12)
    assert kp.shape == (2, 2)
    kp1 = keypoints_from_samples(np.array([[0.3, 0.05]]), np.array([4.0]), 12)
    assert kp1.tolist() == [[0.3, 0.05]]
    assert kmeans_keypoints(np.zeros((0, 2))).shape == (0, 2)


def test_bad_parameters():
    p = step_profile()
    with pytest.raises(ValueError, match="n_clusters"):
        kmeans_keypoints(p, 0)
    with pytest.raises(ValueError, match="method"):
        kmeans_keypoints(p, 4, method="dbscan")
    with pytest.raises(ValueError, match="backend"):
        kmeans_keypoints(p, 4, backend="torch")
    bad = p.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        kmeans_keypoints(bad, 4, bin_m=0.0)
    with pytest.raises(ValueError, match="expected finite points"):
        kmeans_keypoints(bad, 4)
