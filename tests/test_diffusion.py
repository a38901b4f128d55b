"""Cosine schedule, noising, the ε loss and the DDIM sampler against closed forms, an oracle
denoiser, a plain NumPy re-statement of the official loop, and (when installed) torch."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cf2loc_jax.models import diffusion as D
from cf2loc_jax.core import geometry as G

T = D.NUM_TRAIN_STEPS


@pytest.fixture(scope="module")
def schedule():
    return D.cosine_schedule()


def _alpha_bar(t: float, s: float = D.COSINE_S) -> float:
    """f(t) / f(0) with f(t) = cos²((t/T + s)/(1 + s) π/2), in float64."""
    f = lambda u: math.cos((u / T + s) / (1 + s) * math.pi / 2) ** 2
    return f(t) / f(0)


def _states(seed, shape):
    """Random valid (constrained) float32 states for poses on a 300 x 200 map."""
    rng = np.random.default_rng(seed)
    wh = np.array([300.0, 200.0], np.float32)
    xy = rng.uniform(0, 1, shape + (2,)) * wh
    poses = np.concatenate([xy, rng.uniform(0, 2 * math.pi, shape + (1,))], -1)
    return G.pose_to_state(poses.astype(np.float32), wh)


def _normal(seed, shape):
    return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


# ------------------------------------------------------------------------------ schedule


def test_schedule_matches_closed_form(schedule):
    chex.assert_shape(list(schedule), (T,))
    chex.assert_type(list(schedule), jnp.float32)
    for t in (0, 1, 250, 500, 900, 998):
        beta = 1.0 - _alpha_bar(t + 1) / _alpha_bar(t)
        np.testing.assert_allclose(schedule.betas[t], beta, rtol=1e-6)
        # No beta before 999 is clipped, so the product telescopes to f(t+1)/f(0).
        np.testing.assert_allclose(schedule.alphas_cumprod[t], _alpha_bar(t + 1), rtol=2e-5, atol=1e-9)
    assert schedule.betas[T - 1] == np.float32(D.BETA_MAX)  # 1 - f(T)/f(T-1) = 1 is clipped
    np.testing.assert_allclose(schedule.sqrt_alphas_cumprod ** 2, schedule.alphas_cumprod, rtol=1e-6)
    np.testing.assert_allclose(
        schedule.sqrt_one_minus_alphas_cumprod ** 2, 1.0 - schedule.alphas_cumprod, rtol=1e-6, atol=1e-7
    )
    assert np.all(np.diff(np.asarray(schedule.alphas_cumprod)) < 0)


@pytest.mark.torch
def test_schedule_and_timesteps_equal_torch(schedule):
    torch = pytest.importorskip("torch")
    steps = torch.arange(T + 1, dtype=torch.float64)
    alpha_bar = torch.cos((steps / T + D.COSINE_S) / (1 + D.COSINE_S) * math.pi * 0.5) ** 2
    alpha_bar = alpha_bar / alpha_bar[0]
    betas = (1 - alpha_bar[1:] / alpha_bar[:-1]).clamp(D.BETA_MIN, D.BETA_MAX).float()
    alphas_cumprod = torch.cumprod(1.0 - betas, dim=0)
    np.testing.assert_array_equal(schedule.betas, betas.numpy())
    np.testing.assert_array_equal(schedule.alphas_cumprod, alphas_cumprod.numpy())
    # torch's CPU float32 sqrt is not always correctly rounded (1 ulp off in 4 of 1000 entries).
    np.testing.assert_allclose(schedule.sqrt_alphas_cumprod, alphas_cumprod.sqrt().numpy(), rtol=1.2e-7)
    np.testing.assert_allclose(
        schedule.sqrt_one_minus_alphas_cumprod, (1.0 - alphas_cumprod).sqrt().numpy(), rtol=1.2e-7
    )
    # Small T exercise torch's two-sided linspace formula (e.g. T=5, n=29 differs from start + i*step).
    for num_train in [T, 100, *range(1, 51)]:
        for n in range(1, 51):
            theirs = torch.unique_consecutive(torch.linspace(num_train - 1, 0, n).long()).numpy()
            ours = D.ddim_timesteps(num_train, n)
            np.testing.assert_array_equal(ours, theirs, err_msg=f"T={num_train} n={n}")


def test_ddim_timesteps():
    np.testing.assert_array_equal(D.ddim_timesteps(T, 10), [999, 888, 777, 666, 555, 444, 333, 222, 111, 0])
    np.testing.assert_array_equal(D.ddim_timesteps(T, 1), [999])
    np.testing.assert_array_equal(D.ddim_timesteps(10, 50), np.arange(9, -1, -1))  # duplicates dropped
    for n in range(2, 51):
        ts = D.ddim_timesteps(T, n)
        assert ts.dtype == np.int64 and ts[0] == T - 1 and ts[-1] == 0 and len(ts) == n
        # float32 linspace then truncation: within one of the exact value, never above it.
        exact = (T - 1) * (n - 1 - np.arange(n)) / (n - 1)
        assert np.all((ts <= exact + 1e-9) & (ts > exact - 1))
    with pytest.raises(ValueError):
        D.ddim_timesteps(T, 0)


# ------------------------------------------------------------------------------ noising


def test_q_sample_then_predict_x0_recovers_x0(schedule):
    x0 = _states(0, (3, 5))
    noise = _normal(1, x0.shape)
    q_sample, predict_x0 = jax.jit(D.q_sample), jax.jit(D.predict_x0)
    for t_value in (0, 10, 100, 500, 900):
        t = np.full((3, 5), t_value, np.int32)
        x_t = q_sample(schedule, x0, t, noise)
        np.testing.assert_allclose(predict_x0(schedule, x_t, t, noise), x0, atol=2e-5)
    # The noised state is the closed form at the same t.
    t = np.arange(15, dtype=np.int32).reshape(3, 5) * 60
    ab = np.array([_alpha_bar(int(v) + 1) for v in t.ravel()]).reshape(3, 5, 1)
    expected = np.sqrt(ab) * x0 + np.sqrt(1 - ab) * noise
    np.testing.assert_allclose(q_sample(schedule, x0, t, noise), expected, atol=2e-5)


def test_predict_x0_constrains(schedule):
    x_t = jnp.array([[[3.0, -4.0, 0.3, 0.4]]])
    out = D.predict_x0(schedule, x_t, jnp.array([[0]]), jnp.zeros_like(x_t))
    np.testing.assert_allclose(out[0, 0, :2], [1.0, -1.0])
    np.testing.assert_allclose(out[0, 0, 2:], [0.6, 0.8], rtol=1e-6)
    # sqrt(alpha_bar) is clamped to at least 1e-6 (never binds for the cosine schedule).
    zero = D.Schedule(*(np.zeros(1, np.float32) for _ in range(4)))
    out = D.predict_x0(zero, jnp.array([[[3e-7, -3e-7, 0.0, -1e-7]]]), jnp.array([[0]]), jnp.zeros((1, 1, 4)))
    np.testing.assert_allclose(out[0, 0], [0.3, -0.3, 0.0, -1.0], rtol=1e-6)


# ------------------------------------------------------------------------------ sampler


def _oracle(schedule, x0):
    """A denoiser that returns the exact ε that turns x0 into the current state."""

    def denoise(x, t):
        sa = jnp.take(schedule.sqrt_alphas_cumprod, t)[..., None]
        s1 = jnp.take(schedule.sqrt_one_minus_alphas_cumprod, t)[..., None]
        return (x - sa * x0) / s1

    return denoise


def _toy_denoiser(x, t):
    """A fixed nonlinear function of state and timestep (stands in for the network)."""
    w = jnp.array(
        [[0.5, -0.3, 0.2, 0.1], [0.1, 0.4, -0.2, 0.3], [-0.2, 0.1, 0.6, -0.4], [0.3, 0.2, 0.1, 0.5]]
    )
    return jnp.tanh(x @ w + (t[..., None] / T) * jnp.array([0.5, -0.5, 1.0, -1.0]))


def _numpy_ddim(schedule, x, timesteps):
    """The official reverse loop restated in float32 NumPy, one step at a time."""
    sa = np.asarray(schedule.sqrt_alphas_cumprod)
    s1 = np.asarray(schedule.sqrt_one_minus_alphas_cumprod)
    ac = np.asarray(schedule.alphas_cumprod)
    x = np.asarray(x, np.float32)
    for i, t in enumerate(timesteps):
        eps = np.asarray(_toy_denoiser(jnp.asarray(x), jnp.full(x.shape[:2], t, jnp.int32)))
        x0 = np.asarray(G.constrain_state((x - s1[t] * eps) / max(sa[t], D.SQRT_ALPHA_MIN)))
        if i == len(timesteps) - 1:
            return x0
        prev = ac[timesteps[i + 1]]
        x = np.sqrt(prev) * x0 + np.sqrt(np.float32(1) - prev) * eps


@pytest.mark.parametrize("num_steps", [1, 3, 10])
def test_ddim_with_oracle_lands_on_x0(schedule, num_steps):
    x0 = _states(2, (2, 16))
    x_T = _normal(3, x0.shape)
    timesteps = D.ddim_timesteps(T, num_steps)
    out = jax.jit(lambda x: D.ddim_sample(_oracle(schedule, x0), schedule, x, timesteps))(x_T)
    chex.assert_shape(out, (2, 16, 4))
    # One step from t = 999 divides float32 rounding by sqrt(alpha_bar_999) = 4.9e-5.
    np.testing.assert_allclose(out, x0, atol=1e-4 if num_steps > 1 else 1e-2)


def test_ddim_rejects_bad_timesteps(schedule):
    x_T = jnp.zeros((1, 2, 4))
    for bad in ([0, 5], [999, 999], [1000, 0], []):
        with pytest.raises(ValueError):
            D.ddim_sample(_toy_denoiser, schedule, x_T, np.array(bad, dtype=np.int64))


def test_sample_states_is_deterministic_for_a_key(schedule):
    run = jax.jit(lambda key: D.sample_states(key, _toy_denoiser, schedule, batch_size=2, num_particles=64))
    a, b = run(jax.random.PRNGKey(5)), run(jax.random.PRNGKey(5))
    chex.assert_shape(a, (2, 64, 4))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, run(jax.random.PRNGKey(6)))
    np.testing.assert_allclose(jnp.linalg.norm(a[..., 2:], axis=-1), 1.0, rtol=1e-6)  # constrained


class JitAgreesTest(chex.TestCase):
    """The sampler gives the same numbers with and without ``jit``."""

    @chex.variants(with_jit=True, without_jit=True)
    def test_ddim_matches_numpy_loop(self):
        schedule = D.cosine_schedule()
        x_T = _normal(4, (2, 8, 4))
        timesteps = D.ddim_timesteps(T, 10)
        sample = self.variant(lambda x: D.ddim_sample(_toy_denoiser, schedule, x, timesteps))
        np.testing.assert_allclose(sample(x_T), _numpy_ddim(schedule, x_T, timesteps), atol=1e-5)


# ------------------------------------------------------------------------------ training


def test_training_targets():
    schedule = D.cosine_schedule()
    x0 = _states(7, (64,))
    targets = jax.jit(lambda key, x: D.training_targets(key, x, num_particles=8))
    x_t, t, noise = targets(jax.random.PRNGKey(8), x0)
    chex.assert_shape([x_t, noise], (64, 8, 4))
    chex.assert_shape(t, (64, 8))
    chex.assert_type(t, jnp.int32)
    again = targets(jax.random.PRNGKey(8), x0)
    for u, v in zip((x_t, t, noise), again):
        np.testing.assert_array_equal(u, v)
    x_t, t, noise = np.asarray(x_t), np.asarray(t), np.asarray(noise)
    assert t.min() >= 0 and t.max() < T and t.max() > 900 and t.min() < 100
    assert np.all(np.ptp(t, axis=1) > 0)  # drawn per particle, not per image
    assert abs(noise.mean()) < 0.1 and abs(noise.std() - 1.0) < 0.1
    sa = np.asarray(schedule.sqrt_alphas_cumprod)[t][..., None]
    s1 = np.asarray(schedule.sqrt_one_minus_alphas_cumprod)[t][..., None]
    np.testing.assert_allclose(x_t, sa * x0[:, None] + s1 * noise, atol=1e-6)


def test_training_targets_checks_schedule_length(schedule):
    with pytest.raises(ValueError):
        D.training_targets(jax.random.PRNGKey(0), jnp.zeros((1, 4)), num_train_steps=100, schedule=schedule)


def test_diffusion_loss():
    noise = _normal(9, (3, 8, 4))
    pred = noise + np.array([0.1, 0.2, 0.3, 0.4], np.float32)
    xy, th = (0.01 + 0.04) / 2, (0.09 + 0.16) / 2
    loss = jax.jit(D.diffusion_loss)
    np.testing.assert_allclose(loss(pred, noise, 1.0), xy + th, rtol=1e-4)
    np.testing.assert_allclose(loss(pred, noise, 2.5), xy + 2.5 * th, rtol=1e-4)
    terms = jax.jit(D.diffusion_loss_terms)(pred, noise)
    np.testing.assert_allclose([terms["xy_noise_loss"], terms["theta_noise_loss"]], [xy, th], rtol=1e-4)
    assert float(loss(noise, noise, 1.0)) == 0.0
