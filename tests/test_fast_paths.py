"""The trainer's fast paths compute what the plain paths compute."""

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vbdsqn_jax import buffer as replay
from vbdsqn_jax import update
from vbdsqn_jax.agent import Agent
from vbdsqn_jax.config import Config
from vbdsqn_jax.devices import use_unrolled_threefry
from vbdsqn_jax.experiment import Experiment
from vbdsqn_jax.networks import QNetwork, online_pair, q_pair
from vbdsqn_jax.runs import make_hparams, run_specs
from vbdsqn_jax.update import METRICS


@pytest.mark.parametrize(
    "matmul_dtype, tol, obs_dim, hidden, actions, batch",
    [
        ("float32", 1e-5, 5, (16, 8), 3, 7),  # a thin hidden layer (width <= networks.THIN)
        ("bfloat16", 3e-2, 5, (16, 8), 3, 7),
        ("float32", 1e-5, 8, (100, 100), 4, 32),  # configs/lunar.yaml's shape
    ],
)
def test_online_pair_matches_two_applies_and_their_gradient(matmul_dtype, tol, obs_dim, hidden, actions, batch):
    """The hand-written backward pass (every matmul a plain GEMM) is jax.grad's. (One
    jitted program per shape: run op by op, the same checks compile hundreds.)"""
    net = QNetwork(num_actions=actions, hidden=hidden, matmul_dtype=jnp.dtype(matmul_dtype))

    @jax.jit
    def losses_and_grads(key):
        k0, k1, k2, k3 = jax.random.split(key, 4)
        params = net.init(k0, jnp.zeros(obs_dim))
        s, s2 = jax.random.normal(k1, (batch, obs_dim)), jax.random.normal(k2, (batch, obs_dim))
        a = jax.random.randint(k3, (batch,), 0, actions)

        def loss(p, fused):
            if fused:
                q, q2 = online_pair(p, s, s2, matmul_dtype)
            else:
                q, q2 = net.apply(p, s), jax.lax.stop_gradient(net.apply(p, s2))
            chex.assert_shape([q, q2], (batch, actions))
            return jnp.mean((q[jnp.arange(batch), a] - 0.9 * q2.max(-1)) ** 2)

        return [(loss(params, fused), jax.grad(loss)(params, fused)) for fused in (True, False)]

    (l_fused, g_fused), (l_plain, g_plain) = losses_and_grads(jax.random.key(1))
    np.testing.assert_allclose(l_fused, l_plain, rtol=tol)
    for x, y in zip(jax.tree.leaves(g_fused), jax.tree.leaves(g_plain), strict=True):
        np.testing.assert_allclose(x, y, rtol=tol, atol=tol * float(np.max(np.abs(y))))


def test_online_pair_drops_the_selector_gradient():
    net = QNetwork(num_actions=2, hidden=(8,))

    @jax.jit
    def selector_gradient(key):
        params = net.init(key, jnp.zeros(3))
        s = jax.random.normal(jax.random.fold_in(key, 1), (4, 3))
        return jax.grad(lambda p: jnp.sum(online_pair(p, s, s)[1]))(params)

    assert all(float(np.max(np.abs(x))) == 0.0 for x in jax.tree.leaves(selector_gradient(jax.random.key(0))))


def _train():
    cfg = Config(algorithms=("dqn", "vbdsqn"), seeds=2, total_steps=600, chunk_steps=300, learning_starts=100,
                 batch_size=8, buffer_size=500, hidden=(16, 16), eval_every_episodes=5, eval_episodes=2,
                 eval_slots=8, episode_slots=64, target_period=50)
    exp = Experiment(cfg)
    state = exp.init()
    out = []
    while not exp.done(state):
        state, m = exp.run_chunk(state)
        out.append(jax.tree.map(np.asarray, m))
    return jax.tree.map(np.asarray, state.params), out


@pytest.mark.optimized
@pytest.mark.slow
def test_unrolled_threefry_trains_to_the_same_bits():
    """The opt-in PRNG lowering is a faster lowering of the same function: a short
    training gives identical parameters and metrics either way."""
    try:
        assert use_unrolled_threefry(True)
        jax.clear_caches()  # jit caches by Static, not by lowering rule
        p_fast, m_fast = _train()
    finally:
        assert use_unrolled_threefry(False)  # JAX's default again, for the other tests
        jax.clear_caches()
    p_plain, m_plain = _train()
    for x, y in zip(jax.tree.leaves(p_fast), jax.tree.leaves(p_plain), strict=True):
        np.testing.assert_array_equal(x, y)
    for a, b in zip(m_fast, m_plain, strict=True):
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            np.testing.assert_array_equal(x, y)
        assert np.all(a.evaluations.count > 0)


class _LayerNormQ(nn.Module):
    """A Q-network that is not the paper's MLP (a LayerNorm torso)."""

    num_actions: int

    @nn.compact
    def __call__(self, obs):
        return nn.Dense(self.num_actions)(nn.relu(nn.LayerNorm()(nn.Dense(16)(obs))))


def test_q_pair_takes_the_generic_path_for_any_flax_module():
    net = _LayerNormQ(3)

    @jax.jit
    def pair_apply_and_gradient(key):
        params = net.init(key, jnp.zeros(5))
        s, s2 = jax.random.normal(jax.random.fold_in(key, 1), (2, 7, 5))
        q, q2 = q_pair(net, params, s, s2)
        g = jax.grad(lambda p: jnp.sum(q_pair(net, p, s, s2)[1]))(params)
        return (q, q2), (net.apply(params, s), net.apply(params, s2)), g

    pair, applied, g = pair_apply_and_gradient(jax.random.key(0))
    for x, y in zip(pair, applied, strict=True):
        np.testing.assert_array_equal(x, y)
    assert all(float(np.max(np.abs(x))) == 0.0 for x in jax.tree.leaves(g))


def test_an_agent_around_another_network_updates_and_reports_its_metrics():
    agent = Agent(_LayerNormQ(2))
    params = agent.init(jax.random.key(0), (4,))
    config = Config(algorithms=("vbdsqn",), seeds=1)
    hp = jax.tree.map(lambda x: x[0], make_hparams(config, run_specs(config)))
    k = jax.random.split(jax.random.key(1), 4)
    batch = replay.Transition(
        obs=jax.random.normal(k[0], (8, 4)), action=jax.random.randint(k[1], (8,), 0, 2),
        reward=jax.random.normal(k[2], (8,)), next_obs=jax.random.normal(k[3], (8, 4)),
        terminated=jnp.zeros((8,), bool),
    )
    new, _, metrics = jax.jit(update.step, static_argnums=0)(agent, params, params, agent.optimizer(hp).init(params), batch, k[0], hp, 0.1)
    assert set(metrics) == set(METRICS)
    assert all(np.isfinite(float(v)) for v in metrics.values())
    assert 0.0 <= float(metrics["beta"]) <= 1.0
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(params)))
