"""SE(2) identities, wrap ranges, diffusion state and the rot90 augmentation."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from cf2loc_jax.core import geometry as G
from cf2loc_jax.floorplan import rays

finite = st.floats(-50.0, 50.0, allow_nan=False, width=64)
angle = st.floats(-20.0, 20.0, allow_nan=False, width=64)
pose_st = st.tuples(finite, finite, angle).map(lambda t: np.array(t, dtype=np.float64))


def assert_pose_close(a, b, atol=1e-9):
    a, b = np.asarray(a), np.asarray(b)
    np.testing.assert_allclose(a[..., :2], b[..., :2], atol=atol)
    np.testing.assert_allclose(np.abs(G.angle_diff(a[..., 2], b[..., 2])), 0.0, atol=atol)


@given(pose_st)
def test_compose_with_inverse_is_identity(p):
    assert_pose_close(G.compose(p, G.inverse(p)), np.zeros(3))
    assert_pose_close(G.compose(G.inverse(p), p), np.zeros(3))


@given(pose_st, pose_st, pose_st)
def test_compose_is_associative(a, b, c):
    assert_pose_close(G.compose(G.compose(a, b), c), G.compose(a, G.compose(b, c)), atol=1e-8)


@given(pose_st, pose_st)
def test_relative_recovers_b(a, b):
    assert_pose_close(G.compose(a, G.relative(a, b)), b, atol=1e-8)


@given(pose_st, st.lists(st.tuples(finite, finite), min_size=1, max_size=5))
def test_points_round_trip_and_match_compose(p, pts):
    pts = np.array(pts)
    world = G.transform_points(p, pts)
    np.testing.assert_allclose(G.to_local(p, world), pts, atol=1e-8)
    # A point is the translation of a composed pose.
    composed = G.compose(np.broadcast_to(p, (len(pts), 3)), np.c_[pts, np.zeros(len(pts))])
    np.testing.assert_allclose(composed[:, :2], world, atol=1e-8)


def test_heading_convention():
    # theta = 90 deg points along +row (down on screen); local +x is forward, +y is right.
    p = np.array([10.0, 20.0, math.pi / 2])
    np.testing.assert_allclose(G.transform_points(p, np.array([[1.0, 0.0]])), [[10.0, 21.0]], atol=1e-12)
    np.testing.assert_allclose(G.transform_points(p, np.array([[0.0, 1.0]])), [[9.0, 20.0]], atol=1e-12)


@given(st.floats(-1e4, 1e4, allow_nan=False, width=32))
def test_wrap_ranges(t):
    t32 = np.float32(t)
    w = G.wrap_angle(t32)
    assert 0.0 <= w < 2 * math.pi
    v = G.wrap_to_pi(np.float64(t))
    assert -math.pi < v <= math.pi
    np.testing.assert_allclose(np.cos(v), np.cos(np.float64(t)), atol=1e-9)


@given(angle, angle)
def test_angle_diff_is_the_wrapped_difference(a, b):
    d = G.angle_diff(np.float64(a), np.float64(b))
    assert -math.pi < d <= math.pi
    np.testing.assert_allclose([np.cos(d), np.sin(d)], [np.cos(a - b), np.sin(a - b)], atol=1e-9)


def test_angle_diff_broadcasts_in_jax():
    a = np.random.default_rng(0).uniform(-20.0, 20.0, (64, 1)).astype(np.float32)
    d = np.asarray(jax.jit(G.angle_diff)(a, a.T))
    assert d.shape == (64, 64) and np.all((d > -math.pi) & (d <= math.pi))
    np.testing.assert_allclose(np.exp(1j * d), np.exp(1j * (a - a.T).astype(np.float64)), atol=2e-5)
    assert np.all(np.diag(d) == 0.0)


def test_wrap_edges():
    assert G.wrap_to_pi(np.float64(math.pi)) == pytest.approx(math.pi)
    assert G.wrap_to_pi(np.float64(-math.pi)) == pytest.approx(math.pi)
    assert G.wrap_angle(np.float32(-1e-9)) < 2 * math.pi
    np.testing.assert_allclose(G.angle_error(np.float64(0.1), np.float64(2 * math.pi - 0.1)), 0.2)


@given(pose_st)
def test_px_m_round_trip(p):
    np.testing.assert_allclose(G.m_to_px(G.px_to_m(p, 0.02), 0.02), p, atol=1e-9)
    np.testing.assert_allclose(G.px_to_m(p, 0.02)[2], p[2])


@given(st.floats(0, 499, width=64), st.floats(0, 299, width=64), st.floats(0, 2 * math.pi - 1e-6, width=64))
def test_state_round_trip(x, y, t):
    wh = np.array([500.0, 300.0])
    p = np.array([x, y, t])
    s = G.pose_to_state(p, wh)
    assert np.all(np.abs(s[:2]) <= 1.0)
    np.testing.assert_allclose(s[2:], [math.sin(t), math.cos(t)])  # sin before cos
    assert_pose_close(G.state_to_pose(s, wh), p, atol=1e-8)


def test_state_decode_constrains():
    wh = np.array([100.0, 50.0])
    p = G.state_to_pose(np.array([3.0, -2.0, 0.0, -5.0]), wh)
    np.testing.assert_allclose(p, [100.0, 0.0, math.pi], atol=1e-12)


def test_batch_shapes_and_jit_agree():
    key = jax.random.PRNGKey(0)
    a = jax.random.normal(key, (4, 7, 3))
    b = jax.random.normal(jax.random.PRNGKey(1), (4, 7, 3))
    wh = jnp.array([320.0, 200.0])
    out = jax.jit(G.compose)(a, b)
    chex.assert_shape(out, (4, 7, 3))
    np.testing.assert_allclose(out, G.compose(np.asarray(a), np.asarray(b)), atol=1e-5)
    chex.assert_shape(jax.jit(G.pose_to_state)(a, wh), (4, 7, 4))
    chex.assert_shape(jax.jit(G.state_to_pose)(jnp.ones((4, 7, 4)), wh), (4, 7, 3))
    chex.assert_shape(G.transform_points(a[:, 0], jnp.ones((4, 5, 2))), (4, 5, 2))
    chex.assert_shape(jax.jit(G.rot90_pose, static_argnums=2)(a, wh, 1), (4, 7, 3))
    assert isinstance(G.compose(np.asarray(a), np.asarray(b)), np.ndarray)


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_rot90_four_times_is_identity(k):
    rng = np.random.default_rng(k)
    m = rng.integers(0, 255, (37, 53), dtype=np.uint8)
    p = np.array([12.0, 30.0, 1.1])
    m2, p2 = m, p
    for _ in range(4):
        m2, p2 = G.rot90_map_pose(m2, p2, k)
    np.testing.assert_array_equal(m2, m)
    assert_pose_close(p2, p, atol=1e-9)


def _room_map():
    """A 60x90 room with an interior wall fragment and a pillar: asymmetric on purpose."""
    m = np.full((60, 90), 255, np.uint8)
    m[0, :] = m[-1, :] = 0
    m[:, 0] = m[:, -1] = 0
    m[10:35, 55] = 0
    m[40:44, 20:26] = 0
    return m


@pytest.mark.parametrize("k", [1, 2, 3])
def test_rot90_keeps_pixel_under_pose_and_wall_looked_at(k):
    m = _room_map()
    rng = np.random.default_rng(7)
    for _ in range(25):
        p = np.array([rng.integers(2, 88), rng.integers(2, 58), rng.uniform(0, 2 * math.pi)], float)
        m2, p2 = G.rot90_map_pose(m, p, k)
        assert m2.shape == (m.shape[::-1] if k % 2 else m.shape)
        # Integer pixel centres: the pixel under the pose is the same map content.
        assert m2[int(p2[1]), int(p2[0])] == m[int(p[1]), int(p[0])]
        # The wall the pose looks at is at the same range (pixel centres -> +0.5 offsets).
        centre = lambda q: q[:2] + 0.5
        r1 = rays.cast_rays(m != 255, centre(p)[None], np.array([p[2]]), 500.0)
        r2 = rays.cast_rays(m2 != 255, centre(p2)[None], np.array([p2[2]]), 500.0)
        np.testing.assert_allclose(r2, r1, atol=1e-6)


def test_rot90_matches_official_formulas():
    w, h = 90.0, 60.0
    p = np.array([[10.0, 20.0, 0.3]])
    wh = np.array([w, h])
    np.testing.assert_allclose(G.rot90_pose(p, wh, 1), [[20.0, w - 1 - 10.0, 0.3 - math.pi / 2 + 2 * math.pi]])
    np.testing.assert_allclose(G.rot90_pose(p, wh, 2), [[w - 1 - 10.0, h - 1 - 20.0, 0.3 + math.pi]])
    np.testing.assert_allclose(G.rot90_pose(p, wh, 3), [[h - 1 - 20.0, 10.0, 0.3 + math.pi / 2]])


def test_flip_rows_is_an_involution_and_mirrors_the_view():
    m = _room_map()
    h = m.shape[0]
    flipped = m[::-1]
    rng = np.random.default_rng(3)
    for _ in range(20):
        p = np.array([rng.uniform(2, 88), rng.uniform(2, 58), rng.uniform(0, 2 * math.pi)])
        q = G.flip_rows_pose(p, h)
        assert_pose_close(G.flip_rows_pose(q, h), p, atol=1e-9)
        # The ray the pose casts at +a in one frame is the one at -a in the other: the flip
        # mirrors left and right, so depth40 read left-to-right reverses.
        a = rng.uniform(-0.7, 0.7)
        r1 = rays.cast_rays(m != 255, p[None, :2], np.array([p[2] + a]), 500.0)
        r2 = rays.cast_rays(flipped != 255, q[None, :2], np.array([q[2] - a]), 500.0)
        np.testing.assert_allclose(r2, r1, atol=1e-6)
