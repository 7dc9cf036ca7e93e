"""The paper's formulas against NumPy references and hand-computed cases."""

from unittest import mock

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


RULES = list(losses.BETA_RULES)


def coefficients(rule, max_weight=0.0, beta_constant=0.0, tau=2.0):
    return losses.TargetCoefficients(
        max_weight=max_weight, beta_weights=jnp.asarray(losses.beta_weights(rule)),
        beta_constant=beta_constant, tau=tau,
    )


def adaptive_batch(b, c):
    """`adaptive_td_error` vmapped over a batch, as the trainer does."""
    fn = jax.vmap(losses.adaptive_td_error, in_axes=(0, 0, 0, 0, 0, 0, 0, None))
    return jax.jit(fn)(b["q_tm1"], b["a_tm1"], b["r_t"], b["discount_t"], b["q_t_value"], b["q_t_selector"], b["a_t"], c)


class ReferenceTest(parameterized.TestCase):
    """The trainer's TD arithmetic (`adaptive_td_error`, vmapped) against a NumPy
    transcription of Table 1, for many random transitions."""

    @parameterized.parameters(0, 1, 2)
    def test_every_algorithm_of_the_family_matches_numpy(self, seed):
        b = random_batch(seed)
        tau, n = 2.0, len(b["r_t"])
        idx = np.arange(n)
        y_max = b["r_t"] + b["discount_t"] * b["q_t_value"].max(1)
        y_double = b["r_t"] + b["discount_t"] * b["q_t_value"][idx, b["q_t_selector"].argmax(1)]
        y_sarsa = b["r_t"] + b["discount_t"] * b["q_t_value"][idx, b["a_t"]]
        q_taken = b["q_tm1"][idx, b["a_tm1"]]
        beta_vd = np_beta_paper(q_taken, b["q_t_selector"][idx, b["a_t"]], tau)
        beta_td = np.abs(np.tanh((y_double.astype(np.float64) - q_taken) / (2 * tau)))
        beta_vd_target = np_beta_paper(q_taken, b["q_t_value"][idx, b["a_t"]], tau)
        cases = {
            # (rule, max_weight, beta_constant): (expected target, expected β)
            "dqn": (("constant", 1.0, 0.0), y_max, 0.0),
            "dsn": (("constant", 0.0, 1.0), y_sarsa, 1.0),
            "ddqn": (("constant", 0.0, 0.0), y_double, 0.0),
            "vbdsqn": (("value_difference", 0.0, 0.0), (1 - beta_vd) * y_double + beta_vd * y_sarsa, beta_vd),
            "mix": (("constant", 0.0, 0.3), 0.7 * y_double + 0.3 * y_sarsa, 0.3),
            "tdsqn": (("td_error", 0.0, 0.0), (1 - beta_td) * y_double + beta_td * y_sarsa, beta_td),
            "vbdsqn_target": (("value_difference_target", 0.0, 0.0),
                              (1 - beta_vd_target) * y_double + beta_vd_target * y_sarsa, beta_vd_target),
        }
        for name, ((rule, w, const), y, beta) in cases.items():
            td, used_beta = adaptive_batch(b, coefficients(rule, w, const, tau))
            chex.assert_shape([td, used_beta], [(n,), (n,)])
            np.testing.assert_allclose(td, y - q_taken, rtol=1e-5, atol=1e-5, err_msg=name)
            np.testing.assert_allclose(used_beta, np.broadcast_to(beta, (n,)), rtol=1e-5, atol=1e-6, err_msg=name)

    def test_named_functions_are_special_cases(self):
        b = random_batch(7)
        args = [b[k] for k in ("q_tm1", "a_tm1", "r_t", "discount_t", "q_t_value", "q_t_selector", "a_t")]
        vbdsqn, _ = adaptive_batch(b, coefficients("value_difference", tau=5.0))
        np.testing.assert_allclose(vbdsqn, jax.vmap(losses.vbdsqn, in_axes=(0,) * 7 + (None,))(*args, 5.0), rtol=1e-6)
        dqn, _ = adaptive_batch(b, coefficients("constant", max_weight=1.0))
        np.testing.assert_allclose(dqn, jax.vmap(losses.q_learning)(*args[:5]), rtol=1e-6)
        dsn, _ = adaptive_batch(b, coefficients("constant", beta_constant=1.0))
        np.testing.assert_allclose(dsn, jax.vmap(losses.sarsa)(*args[:5], args[6]), rtol=1e-6)

    def test_gradient_flows_only_through_q_taken(self):
        b = {k: v[0] for k, v in random_batch(5).items()}
        for rule in RULES:
            c = coefficients(rule, beta_constant=0.4)

            def loss(q_tm1, q_t_value, q_t_selector):
                td, _ = losses.adaptive_td_error(
                    q_tm1, b["a_tm1"], b["r_t"], b["discount_t"], q_t_value, q_t_selector, b["a_t"], c
                )
                return 0.5 * td**2

            g = jax.grad(loss, argnums=(0, 1, 2))(b["q_tm1"], b["q_t_value"], b["q_t_selector"])
            np.testing.assert_array_equal(g[1], 0.0, err_msg=rule)
            np.testing.assert_array_equal(g[2], 0.0, err_msg=rule)
            assert np.count_nonzero(np.asarray(g[0])) <= 1, rule


class BetaRuleTest(chex.TestCase):
    def test_rules_stay_in_unit_interval_and_finite_at_extremes(self):
        rng = np.random.default_rng(3)
        n = 400
        x = losses.BetaInputs(
            q_taken=jnp.asarray(rng.normal(size=n) * 1e6, jnp.float32),
            q_next=jnp.asarray(rng.normal(size=n) * 1e6, jnp.float32),
            q_next_target=jnp.asarray(rng.normal(size=n) * 1e6, jnp.float32),
            td_off=jnp.asarray(np.concatenate([rng.normal(size=n - 2) * 1e6, [np.inf, -np.inf]]), jnp.float32),
            tau=jnp.float32(1e-3),
            constant=jnp.float32(0.25),
            r_t=jnp.asarray(rng.normal(size=n) * 1e6, jnp.float32),
            discount_t=jnp.float32(0.99),
            q_t_value=jnp.asarray(rng.normal(size=(n, 3)) * 1e6, jnp.float32),
            q_t_selector=jnp.asarray(rng.normal(size=(n, 3)) * 1e6, jnp.float32),
            a_t=jnp.zeros((n,), jnp.int32),
        )
        for name, rule in losses.BETA_RULES.items():
            beta = jnp.broadcast_to(rule.fn(x), (n,))
            assert np.all(np.isfinite(beta)) and np.all((beta >= 0) & (beta <= 1)), name

    def test_a_new_rule_reads_any_part_of_the_transition(self):
        # A rule on the reward and max Q̂(s', ·) is one entry of BETA_RULES: the
        # inputs already hold the whole transition.
        rule = losses.BetaRule(lambda x: jnp.clip(jnp.abs(x.r_t) / (1.0 + jnp.max(x.q_t_value)), 0.0, 1.0), False, "test")
        rules = {**losses.BETA_RULES, "reward_over_max": rule}
        with mock.patch.object(losses, "BETA_RULES", rules):
            weights = jnp.asarray([0.0] * (len(rules) - 1) + [1.0])
            coefficients = losses.TargetCoefficients(0.0, weights, 0.0, 1.0)
            q_t_value = jnp.asarray([0.5, 3.0])
            _, beta = losses.adaptive_td_error(
                jnp.asarray([1.0, 2.0]), 0, jnp.float32(-2.0), jnp.float32(0.9), q_t_value, jnp.asarray([0.0, 1.0]), 1,
                coefficients,
            )
        np.testing.assert_allclose(beta, 2.0 / 4.0, rtol=1e-6)

    def test_td_error_rule(self):
        # δ_off = 2, τ = 0.5: β = tanh(2) either sign, 0 when the target equals Q.
        np.testing.assert_allclose(losses.td_error_beta(2.0, 0.5), np.tanh(2.0), rtol=1e-6)
        np.testing.assert_allclose(losses.td_error_beta(-2.0, 0.5), np.tanh(2.0), rtol=1e-6)
        assert float(losses.td_error_beta(0.0, 0.5)) == 0.0
        assert jax.grad(lambda d: losses.td_error_beta(d, 1.0))(0.3) == 0.0

    def test_weights_are_one_hot_in_registry_order(self):
        for k, name in enumerate(RULES):
            w = losses.beta_weights(name)
            assert w[k] == 1.0 and sum(w) == 1.0
        with pytest.raises(ValueError, match="unknown β rule"):
            losses.beta_weights("nope")

    def test_every_algorithm_names_a_registered_rule(self):
        from vbdsqn_jax.config import ALGORITHMS

        for algo in ALGORITHMS.values():
            assert algo.beta_rule in losses.BETA_RULES, algo.name
            assert algo.uses_tau == losses.BETA_RULES[algo.beta_rule].uses_tau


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
