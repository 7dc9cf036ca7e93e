"""The `clip` key: the paper's "gradients were clipped at 10" by global norm or per element."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from vbdsqn_jax.config import Config, ConfigError
from vbdsqn_jax import update
from vbdsqn_jax.agent import clip_by_global_norm, clip_transform, squared_global_norm
from vbdsqn_jax.buffer import Transition
from vbdsqn_jax.runs import make_hparams, run_specs
from vbdsqn_jax.train import Program, Static

from test_train import tiny

GRADS = {"a": jnp.array([100.0, -0.5, -30.0]), "b": jnp.array([[2.0]])}


def _clipped(mode):
    t = clip_transform(jnp.float32(10.0), mode)
    updates, _ = t.update(GRADS, t.init(GRADS))
    return jax.tree.map(np.asarray, updates)


def test_value_clips_each_element():
    out = _clipped("value")
    np.testing.assert_array_equal(out["a"], [10.0, -0.5, -10.0])
    np.testing.assert_array_equal(out["b"], [[2.0]])


def test_global_norm_rescales_the_whole_gradient():
    out = _clipped("global_norm")
    norm = np.sqrt(sum(float((x**2).sum()) for x in jax.tree.leaves(out)))
    np.testing.assert_allclose(norm, 10.0, rtol=1e-6)
    scale = out["a"][0] / 100.0  # one factor for every element
    np.testing.assert_allclose(out["a"], np.array([100.0, -0.5, -30.0]) * scale, rtol=1e-6)
    np.testing.assert_allclose(out["b"], [[2.0 * scale]], rtol=1e-6)
    assert optax.tree.norm(GRADS) > 10


@pytest.mark.parametrize("hidden, obs_dim, actions", [((100, 100), 8, 4), ((100, 100), 4, 2), ((16, 16), 8, 4), ((101, 33), 3, 5)])
def test_the_global_norm_equals_optax_s_at_the_shipped_shapes(hidden, obs_dim, actions):
    """Summed in another order than optax (squares fused into short sums), so equal to
    float rounding, with leaves wider and narrower than one sum (32 rows) and not a
    multiple of it; and the clip it drives rescales as optax's does."""
    from vbdsqn_jax.networks import QNetwork

    @jax.jit  # one program: run op by op, these checks compile a hundred
    def norms_and_clips(key):
        params = QNetwork(actions, hidden).init(key, jnp.zeros(obs_dim))
        grads = jax.tree.map(lambda p: 3.0 * jax.random.normal(jax.random.key(p.size), p.shape), params)
        return (squared_global_norm(grads), optax.tree.norm(grads) ** 2, clip_by_global_norm(10.0).update(grads, ())[0],
                optax.clip_by_global_norm(10.0).update(grads, optax.EmptyState())[0], jax.tree.map(lambda g: g * 1e-4, grads))

    ours_norm, optax_norm, ours, theirs, small = norms_and_clips(jax.random.key(0))
    # Under the threshold, a gradient passed in (not one computed in the same program,
    # which XLA may fold into the clip's own arithmetic):
    kept = jax.jit(lambda g: clip_by_global_norm(10.0).update(g, ())[0])(small)
    np.testing.assert_allclose(ours_norm, optax_norm, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(theirs), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(kept), jax.tree.leaves(small), strict=True))  # bit for bit


def test_config_default_and_unknown_mode():
    assert Config().clip == "global_norm"
    with pytest.raises(ConfigError, match="clip"):
        Config(clip="elementwise")


def test_the_config_s_clip_mode_reaches_the_trainer_s_update():
    """`clip` travels from the Config to the update the trainer runs: one update of
    the same network on the same minibatch, at a threshold both modes hit, gives
    finite and different parameters under the two modes. (The update, not a whole
    trained chunk: the trainer calls `update.step` and nothing else depends on the
    mode, and one update compiles in a fraction of the trainer's time.)"""
    config = tiny(max_grad_norm=0.01)
    hp = jax.tree.map(lambda x: x[0], make_hparams(config, run_specs(config)))
    keys = jax.random.split(jax.random.key(0), 3)
    obs = jax.random.normal(keys[0], (8, 4))
    batch = Transition(obs=obs, action=jnp.arange(8) % 2, reward=jnp.ones(8), next_obs=obs + 0.1,
                       terminated=jnp.zeros(8, bool))
    params = {}
    for mode in ("global_norm", "value"):
        agent = Program(Static.from_config(config.replace(clip=mode))).agent
        assert agent.clip == mode
        net = agent.init(keys[1], (4,))
        new, _, _ = jax.jit(update.step, static_argnums=0)(agent, net, net, agent.optimizer(hp).init(net), batch, keys[2], hp, jnp.float32(0.1))
        params[mode] = jax.tree.map(np.asarray, new)
    for leaf in jax.tree.leaves(params["value"]):
        assert np.all(np.isfinite(leaf))
    assert not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(params["value"]), jax.tree.leaves(params["global_norm"])))
