"""SE(2) KDE: the official density and top-k pick, and mean-shift modes on known mixtures."""

import math

import chex
import jax
import numpy as np
import pytest

from cf2loc_jax.core import geometry as G
from cf2loc_jax.models import kde

RES = 0.02  # m/px (S3D)
P = 64
K = 5
# Jitted once per module; tests share shapes and call signatures so compiled programs are reused.
_select = jax.jit(kde.select_modes, static_argnames=("method", "k"))


def select(poses, res, method, k=K, nms_radius_m=kde.NMS_RADIUS_M):
    return _select(poses, res, method=method, k=k, nms_radius_m=nms_radius_m)


density_of = jax.jit(kde.kde_density)
kernel = jax.jit(kde.kernel_weights)


def _mixture(seed, components, n=P, res=RES):
    """``n`` particles from Gaussian clusters ``(weight, x_px, y_px, theta, sigma_m, sigma_deg)``,
    shuffled; float32 ``[n, 3]`` with theta in [0, 2*pi)."""
    rng = np.random.default_rng(seed)
    weights = np.array([c[0] for c in components])
    counts = np.floor(weights / weights.sum() * n).astype(int)
    counts[0] += n - counts.sum()
    parts = []
    for count, (_, x, y, theta, s_m, s_deg) in zip(counts, components):
        xy = np.array([x, y]) + rng.normal(0.0, s_m / res, (count, 2))
        th = G.wrap_angle(theta + np.deg2rad(rng.normal(0.0, s_deg, count)))
        parts.append(np.c_[xy, th])
    return rng.permutation(np.concatenate(parts)).astype(np.float32)


# Heaviest mode straddles theta = 0/2*pi; the second differs from it only in heading.
THREE_MODES = [
    (0.5, 200.0, 150.0, 0.0, 0.2, 5.0),
    (0.3, 200.0, 150.0, math.pi / 2, 0.2, 5.0),
    (0.2, 400.0, 300.0, math.pi, 0.2, 5.0),
]


@pytest.fixture(scope="module")
def three_modes():
    return _mixture(0, THREE_MODES)[None]


def _reference_density(poses, res, sigma_m=kde.SIGMA_M, sigma_deg=kde.SIGMA_DEG):
    """The official formula, one pair at a time in float64."""
    out = np.zeros(len(poses))
    for i, a in enumerate(poses):
        for b in poses:
            d2 = ((a[0] - b[0]) * res) ** 2 + ((a[1] - b[1]) * res) ** 2
            dt = math.remainder(a[2] - b[2], 2 * math.pi)
            out[i] += math.exp(-0.5 * (d2 / sigma_m**2 + dt**2 / math.radians(sigma_deg) ** 2))
    return out


def _assert_near(mode, component, tol_m=0.15, tol_deg=4.0, res=RES):
    _, x, y, theta, _, _ = component
    assert np.hypot(mode[0] - x, mode[1] - y) * res < tol_m, (mode, component)
    assert np.degrees(G.angle_error(float(mode[2]), theta)) < tol_deg, (mode, component)


def test_density_matches_official_formula():
    rng = np.random.default_rng(1)
    poses = np.c_[rng.uniform(0, 150, (2, 16, 2)), rng.uniform(0, 2 * math.pi, (2, 16, 1))].astype(np.float32)
    res = np.array([0.02, 0.01], np.float32)
    density = density_of(poses, res)
    chex.assert_shape(density, (2, 16))
    for b in range(2):
        reference = _reference_density(poses[b].astype(np.float64), res[b])
        np.testing.assert_allclose(density[b], reference, rtol=2e-5)
    # Self included: a lone particle has density 1; headings across the wrap are close.
    lone = np.array([[[0.0, 0.0, 0.01], [0.0, 0.0, 2 * math.pi - 0.01], [5000.0, 0.0, 1.0]]], np.float32)
    expected = 1.0 + math.exp(-0.5 * (0.02 / math.radians(20.0)) ** 2)
    np.testing.assert_allclose(density_of(lone, RES), [[expected, expected, 1.0]], rtol=1e-6)


def test_top_k_is_the_official_pick():
    poses = _mixture(2, THREE_MODES)[None]
    density = np.asarray(density_of(poses, RES))
    top_poses, top_density, _ = select(poses, RES, method="top_k", k=K)
    order = np.argsort(-density[0], kind="stable")[:K]
    np.testing.assert_array_equal(top_poses[0], poses[0, order])
    np.testing.assert_array_equal(top_density[0], density[0, order])
    # k = 1 is argmax with ties to the first index (two lone particles: equal density 1).
    lone = np.array([[[0.0, 0.0, 0.0], [9000.0, 0.0, 3.0]]], np.float32)
    for pair in (lone, lone[:, ::-1]):
        modes = select(pair, RES, method="top_k", k=1)
        np.testing.assert_array_equal(modes.poses[0, 0], pair[0, 0])
        assert bool(modes.valid.all())


def test_top_k_returns_a_particle_of_the_heaviest_mode(three_modes):
    modes = select(three_modes, RES, method="top_k", k=K)
    chex.assert_shape(modes.poses, (1, K, 3))
    assert any(np.all(np.isclose(modes.poses[0, 0], p)) for p in three_modes[0])
    _assert_near(modes.poses[0, 0], THREE_MODES[0], tol_m=0.6, tol_deg=15.0)


def test_find_modes_in_order_of_mass(three_modes):
    modes = select(three_modes, RES, method="mean_shift", k=K)
    chex.assert_shape(modes.poses, (1, K, 3))
    chex.assert_shape([modes.density, modes.valid], (1, K))
    np.testing.assert_array_equal(modes.valid[0], [True, True, True, False, False])
    for mode, component in zip(modes.poses[0], THREE_MODES):
        _assert_near(mode, component)
    density = np.asarray(modes.density[0])
    assert density[0] > density[1] > density[2] > 0 and np.all(density[3:] == 0)
    # Padding repeats the best mode; theta stays in [0, 2*pi).
    np.testing.assert_array_equal(modes.poses[0, 3:], np.broadcast_to(modes.poses[0, :1], (2, 3)))
    assert np.all((modes.poses[..., 2] >= 0) & (modes.poses[..., 2] < 2 * math.pi))


def test_modes_are_local_maxima(three_modes):
    modes = select(three_modes, RES, method="mean_shift", k=K)
    # The best mode is at least as dense as the densest particle (the top_k pick) ...
    assert float(modes.density[0, 0]) >= float(density_of(three_modes, RES).max()) - 1e-4
    # ... and every mode beats small steps away from it in x, y and theta.
    steps = np.array([[2.5, 0, 0], [-2.5, 0, 0], [0, 2.5, 0], [0, -2.5, 0], [0, 0, 0.04], [0, 0, -0.04]])
    for mode, dens in zip(np.asarray(modes.poses[0, :3]), np.asarray(modes.density[0, :3])):
        probes = (mode + steps).astype(np.float32)[None]
        around = kernel(probes, three_modes, RES).sum(-1)
        assert np.all(np.asarray(around) < dens + 1e-5), (mode, dens, around)


def test_nms_radius_merges_modes():
    # Two clusters 2.5 m apart with the same heading.
    two = _mixture(3, [(0.6, 100.0, 100.0, 1.0, 0.1, 3.0), (0.4, 225.0, 100.0, 1.0, 0.1, 3.0)])[None]
    apart = select(two, RES, method="mean_shift", k=K)
    np.testing.assert_array_equal(apart.valid[0], [True, True, False, False, False])
    merged = select(two, RES, method="mean_shift", k=K, nms_radius_m=3.0)
    np.testing.assert_array_equal(merged.valid[0], [True, False, False, False, False])
    np.testing.assert_allclose(merged.poses[0, 0], apart.poses[0, 0])


def test_mean_and_first_particle_baselines():
    # One cluster straddling theta = 0 / 2*pi: the circular mean is near 0, an arithmetic one near pi.
    poses = _mixture(5, [(1.0, 200.0, 150.0, 0.0, 0.3, 8.0)])[None]
    assert np.ptp(poses[0, :, 2]) > math.pi  # the cluster does wrap
    mean = select(poses, RES, method="mean", k=K)
    np.testing.assert_allclose(mean.poses[0, 0, :2], poses[0, :, :2].mean(0), rtol=1e-5)
    assert np.degrees(G.angle_error(float(mean.poses[0, 0, 2]), 0.0)) < 3.0
    np.testing.assert_array_equal(mean.valid[0], [True, False, False, False, False])
    np.testing.assert_array_equal(mean.poses[0, 1:], np.broadcast_to(mean.poses[0, :1], (K - 1, 3)))
    probe = np.asarray(kernel(np.asarray(mean.poses[:, :1]), poses, RES)).sum(-1)
    np.testing.assert_allclose(mean.density[0], [probe[0, 0], 0, 0, 0, 0], rtol=1e-5)
    first = select(poses, RES, method="first", k=K)
    np.testing.assert_array_equal(first.poses[0], poses[0, :K])
    assert bool(first.valid.all())
    np.testing.assert_allclose(first.density[0], np.asarray(density_of(poses, RES))[0, :K], rtol=1e-5)


def test_batch_matches_single_queries():
    wrapped_pair = [(0.7, 50.0, 60.0, 6.0, 0.3, 8.0), (0.3, 300.0, 60.0, 0.5, 0.3, 8.0)]
    components = [THREE_MODES, wrapped_pair, THREE_MODES[::-1]]
    poses = np.stack([_mixture(10 + b, c) for b, c in enumerate(components)])
    res = np.array([0.02, 0.01, 0.02], np.float32)
    for method in kde.MODE_METHODS:
        batched = select(poses, res, method=method, k=K)
        chex.assert_shape(batched.poses, (3, K, 3))
        for b in range(3):
            single = select(poses[b : b + 1], float(res[b]), method=method)
            for u, v in zip(batched, single):
                np.testing.assert_allclose(u[b : b + 1], v, rtol=1e-5, atol=1e-4)


def test_bad_arguments(three_modes):
    with pytest.raises(ValueError, match="k must be"):
        kde.find_modes(three_modes, RES, k=P + 1)
    with pytest.raises(ValueError, match="k must be"):
        kde.select_modes(three_modes, RES, k=0)
    with pytest.raises(ValueError, match="unknown mode selection method"):
        kde.select_modes(three_modes, RES, method="argmax")
    with pytest.raises(ValueError, match="resolution"):
        kde.kde_density(three_modes, np.array([0.02, 0.01]))


class JitAgreesTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_select_modes(self):
        poses = _mixture(4, THREE_MODES)[None]
        for method in kde.MODE_METHODS:
            fn = self.variant(lambda p, method=method: kde.select_modes(p, RES, method=method, k=K))
            for u, v in zip(fn(poses), select(poses, RES, method=method)):
                np.testing.assert_allclose(u, v, rtol=1e-6, atol=1e-4)
