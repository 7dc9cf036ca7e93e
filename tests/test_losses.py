"""The paper's formulas against NumPy references and hand-computed cases."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from absl.testing import parameterized

from vbdsqn_jax import losses

GAMMA = 0.99


def np_beta_paper(x, y, tau):
    """Eq. 6 exactly as printed, in float64: |(e^{x/τ} − e^{y/τ}) / (e^{x/τ} + e^{y/τ})|."""
    ex, ey = np.exp(np.float64(x) / tau), np.exp(np.float64(y) / tau)
    return np.abs((ex - ey) / (ex + ey))


def random_batch(seed, batch=16, actions=3):
    rng = np.random.default_rng(seed)
    return dict(
        q_tm1=rng.normal(size=(batch, actions)).astype(np.float32) * 5,
        a_tm1=rng.integers(0, actions, size=batch).astype(np.int32),
        r_t=rng.normal(size=batch).astype(np.float32),
        discount_t=(GAMMA * (rng.random(batch) > 0.2)).astype(np.float32),
        q_t_value=rng.normal(size=(batch, actions)).astype(np.float32) * 5,
        q_t_selector=rng.normal(size=(batch, actions)).astype(np.float32) * 5,
        a_t=rng.integers(0, actions, size=batch).astype(np.int32),
    )


class HandComputedTest(chex.TestCase):
    """One transition, worked by hand: Q(s)=[1, 2], a=1, r=1, γ=0.5,
    Q̂(s')=[3, 5] (target), Q(s')=[4, 1] (online)."""

    q_tm1 = jnp.array([1.0, 2.0])
    a_tm1 = jnp.array(1, jnp.int32)
    r_t = jnp.array(1.0)
    discount_t = jnp.array(0.5)
    q_t_value = jnp.array([3.0, 5.0])
    q_t_selector = jnp.array([4.0, 1.0])

    @chex.variants(with_jit=True, without_jit=True)
    def test_q_learning(self):
        # y = 1 + 0.5 * max(3, 5) = 3.5; δ = 3.5 − 2.
        td = self.variant(losses.q_learning)(self.q_tm1, self.a_tm1, self.r_t, self.discount_t, self.q_t_value)
        np.testing.assert_allclose(td, 1.5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_double_q_learning(self):
        # online argmax at s' is action 0, valued by the target net: y = 1 + 0.5 * 3 = 2.5.
        td = self.variant(losses.double_q_learning)(
            self.q_tm1, self.a_tm1, self.r_t, self.discount_t, self.q_t_value, self.q_t_selector
        )
        np.testing.assert_allclose(td, 0.5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_sarsa(self):
        a_t = jnp.array(1, jnp.int32)  # y = 1 + 0.5 * 5 = 3.5
        td = self.variant(losses.sarsa)(self.q_tm1, self.a_tm1, self.r_t, self.discount_t, self.q_t_value, a_t)
        np.testing.assert_allclose(td, 1.5)
        a_t = jnp.array(0, jnp.int32)  # y = 1 + 0.5 * 3 = 2.5
        td = self.variant(losses.sarsa)(self.q_tm1, self.a_tm1, self.r_t, self.discount_t, self.q_t_value, a_t)
        np.testing.assert_allclose(td, 0.5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_vbdsqn(self):
        # a_t = 1: β = |tanh((Q(s,a)=2 − Q(s',a')=1) / (2τ))| with τ = 0.5 → tanh(1).
        # y = (1 − β) * y_double(2.5) + β * y_sarsa(3.5).
        a_t, tau = jnp.array(1, jnp.int32), 0.5
        td = self.variant(losses.vbdsqn)(
            self.q_tm1, self.a_tm1, self.r_t, self.discount_t, self.q_t_value, self.q_t_selector, a_t, tau
        )
        beta = np.tanh(1.0)
        np.testing.assert_allclose(td, (1 - beta) * 2.5 + beta * 3.5 - 2.0, rtol=1e-6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_terminal_transition_has_no_bootstrap(self):
        for fn, extra in [
            (losses.q_learning, ()),
            (losses.double_q_learning, (self.q_t_selector,)),
            (losses.sarsa, (jnp.array(0, jnp.int32),)),
        ]:
            td = self.variant(fn)(self.q_tm1, self.a_tm1, self.r_t, jnp.array(0.0), self.q_t_value, *extra)
            np.testing.assert_allclose(td, 1.0 - 2.0)


class ReferenceTest(parameterized.TestCase):
    """Batched against a NumPy transcription of Table 1, for many random transitions."""

    @parameterized.parameters(0, 1, 2)
    def test_mixed_td_errors_match_numpy(self, seed):
        b = random_batch(seed)
        tau, n = 2.0, len(b["r_t"])
        idx = np.arange(n)
        y_max = b["r_t"] + b["discount_t"] * b["q_t_value"].max(1)
        y_double = b["r_t"] + b["discount_t"] * b["q_t_value"][idx, b["q_t_selector"].argmax(1)]
        y_sarsa = b["r_t"] + b["discount_t"] * b["q_t_value"][idx, b["a_t"]]
        q_taken = b["q_tm1"][idx, b["a_tm1"]]
        beta = np_beta_paper(q_taken, b["q_t_selector"][idx, b["a_t"]], tau)
        cases = {
            # (beta_dynamic, beta_constant, max_weight): expected target
            "dqn": ((0.0, 0.0, 1.0), y_max),
            "dsn": ((0.0, 1.0, 0.0), y_sarsa),
            "ddqn": ((0.0, 0.0, 0.0), y_double),
            "vbdsqn": ((1.0, 0.0, 0.0), (1 - beta) * y_double + beta * y_sarsa),
            "mix": ((0.0, 0.3, 0.0), 0.7 * y_double + 0.3 * y_sarsa),
        }
        fn = jax.jit(losses.mixed_td_errors)
        for name, ((dyn, const, w), y) in cases.items():
            td, used_beta = fn(**b, tau=tau, beta_dynamic=dyn, beta_constant=const, max_weight=w)
            chex.assert_shape([td, used_beta], [(n,), (n,)])
            np.testing.assert_allclose(td, y - q_taken, rtol=1e-5, atol=1e-5, err_msg=name)

    def test_per_transition_functions_match_batched(self):
        b = random_batch(7)
        tau = 5.0
        td_batched, _ = losses.mixed_td_errors(**b, tau=tau, beta_dynamic=1.0, beta_constant=0.0, max_weight=0.0)
        td_single = jax.vmap(losses.vbdsqn, in_axes=(0, 0, 0, 0, 0, 0, 0, None))(
            b["q_tm1"], b["a_tm1"], b["r_t"], b["discount_t"], b["q_t_value"], b["q_t_selector"], b["a_t"], tau
        )
        np.testing.assert_allclose(td_batched, td_single, rtol=1e-6)
        dqn_batched, _ = losses.mixed_td_errors(**b, tau=tau, beta_dynamic=0.0, beta_constant=0.0, max_weight=1.0)
        dqn_single = jax.vmap(losses.q_learning)(b["q_tm1"], b["a_tm1"], b["r_t"], b["discount_t"], b["q_t_value"])
        np.testing.assert_allclose(dqn_batched, dqn_single, rtol=1e-6)


class BetaTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_equals_paper_exponential_form_where_finite(self):
        rng = np.random.default_rng(0)
        x, y = rng.normal(size=1000) * 20, rng.normal(size=1000) * 20
        for tau in (0.5, 1.0, 5.0, 20.0):
            got = self.variant(losses.value_difference_beta)(x.astype(np.float32), y.astype(np.float32), tau)
            want = np_beta_paper(x.astype(np.float32), y.astype(np.float32), tau)
            assert np.all(np.isfinite(want))
            np.testing.assert_allclose(got, want, atol=2e-6, rtol=1e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_range_and_symmetry(self):
        rng = np.random.default_rng(1)
        x, y = (rng.normal(size=(2, 500)) * 100).astype(np.float32)
        beta = self.variant(losses.value_difference_beta)
        b_xy, b_yx = beta(x, y, 5.0), beta(y, x, 5.0)
        assert np.all((b_xy >= 0) & (b_xy <= 1))
        np.testing.assert_array_equal(b_xy, b_yx)
        np.testing.assert_array_equal(beta(x, x, 5.0), np.zeros_like(x))

    @chex.variants(with_jit=True, without_jit=True)
    def test_extreme_inputs_stay_finite_and_correct(self):
        # |Q|/τ up to 1e6: the exponential form overflows float32 past 88.
        tau = 1.0
        x = jnp.array([1e6, -1e6, 1e6, 5e5, 1e6, 100.0], jnp.float32)
        y = jnp.array([-1e6, 1e6, 1e6, 5e5 + 1.0, 1e6 - 2.0, 99.0], jnp.float32)
        got = self.variant(losses.value_difference_beta)(x, y, tau)
        assert np.all(np.isfinite(got))
        want = np.abs(np.tanh((np.asarray(x, np.float64) - np.asarray(y, np.float64)) / 2.0))
        np.testing.assert_allclose(got, want, atol=1e-6)
        with np.errstate(over="ignore", invalid="ignore"):
            naive = np.abs((np.exp(x / tau) - np.exp(y / tau)) / (np.exp(x / tau) + np.exp(y / tau)))
        assert not np.all(np.isfinite(naive)), "the reference form should overflow here"

    def test_small_tau_and_large_tau(self):
        beta = losses.value_difference_beta(jnp.float32(1.0), jnp.float32(0.0), 1e-8)
        np.testing.assert_allclose(beta, 1.0)
        beta = losses.value_difference_beta(jnp.float32(1.0), jnp.float32(0.0), 1e8)
        np.testing.assert_allclose(beta, 0.0, atol=1e-8)


class MixingTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_mixed_equals_double_at_beta_0_and_sarsa_at_beta_1(self):
        b = {k: v[0] for k, v in random_batch(3).items()}
        mixed = self.variant(losses.mixed_td_error)
        args = (b["q_tm1"], b["a_tm1"], b["r_t"], b["discount_t"], b["q_t_value"], b["q_t_selector"], b["a_t"])
        double = losses.double_q_learning(*args[:6])
        sarsa = losses.sarsa(*args[:5], b["a_t"])
        np.testing.assert_allclose(mixed(*args, 0.0), double, rtol=1e-6)
        np.testing.assert_allclose(mixed(*args, 1.0), sarsa, rtol=1e-6)
        np.testing.assert_allclose(mixed(*args, 0.0, 1.0), losses.q_learning(*args[:5]), rtol=1e-6)

    def test_no_gradient_through_target_or_beta(self):
        b = {k: v[0] for k, v in random_batch(4).items()}

        def loss(q_tm1, q_t_value, q_t_selector):
            td = losses.vbdsqn(
                q_tm1, b["a_tm1"], b["r_t"], b["discount_t"], q_t_value, q_t_selector, b["a_t"], 2.0
            )
            return 0.5 * td**2

        g_tm1, g_value, g_selector = jax.grad(loss, argnums=(0, 1, 2))(
            b["q_tm1"], b["q_t_value"], b["q_t_selector"]
        )
        np.testing.assert_array_equal(g_value, 0.0)
        np.testing.assert_array_equal(g_selector, 0.0)
        # Only Q(s_j, a_j) gets a gradient, and it is −δ (β held constant).
        td = losses.vbdsqn(b["q_tm1"], b["a_tm1"], b["r_t"], b["discount_t"], b["q_t_value"], b["q_t_selector"], b["a_t"], 2.0)
        expected = np.zeros_like(b["q_tm1"])
        expected[b["a_tm1"]] = -td
        np.testing.assert_allclose(g_tm1, expected, rtol=1e-6)

    def test_beta_has_no_gradient(self):
        g = jax.grad(lambda x: losses.value_difference_beta(x, 0.0, 1.0))(0.3)
        assert g == 0.0

    def test_batched_loss_is_mean_squared_error(self):
        td = jnp.array([1.0, -2.0, 3.0])
        np.testing.assert_allclose(losses.mse_loss(td), (1 + 4 + 9) / 3)


def test_rejects_wrong_ranks():
    with pytest.raises(AssertionError):
        losses.q_learning(jnp.zeros((2, 3)), jnp.int32(0), 1.0, 0.9, jnp.zeros(3))
