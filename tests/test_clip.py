"""The `clip` key: the paper's "gradients were clipped at 10" by global norm or per element."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from vbdsqn_jax.config import Config, ConfigError
from vbdsqn_jax.agent import clip_transform
from vbdsqn_jax.experiment import Experiment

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


def test_config_default_and_unknown_mode():
    assert Config().clip == "global_norm"
    with pytest.raises(ConfigError, match="clip"):
        Config(clip="elementwise")


def test_training_with_value_clipping_runs_and_differs():
    states = {}
    for mode in ("global_norm", "value"):
        exp = Experiment(tiny(clip=mode, max_grad_norm=0.01))  # a threshold both modes hit
        state, _ = exp.run_chunk(exp.init())
        states[mode] = jax.tree.map(np.asarray, state.params)
    for leaf in jax.tree.leaves(states["value"]):
        assert np.all(np.isfinite(leaf))
    assert not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(states["value"]), jax.tree.leaves(states["global_norm"])))
