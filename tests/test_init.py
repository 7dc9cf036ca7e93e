"""The `init` key: each framework's default dense-layer initialisation."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vbdsqn_jax.config import Config, ConfigError
from vbdsqn_jax.networks import QNetwork, dense_layers

FAN_IN, WIDTH = 400, 300


def _layers(init):
    net = QNetwork(num_actions=WIDTH, hidden=(WIDTH,), initializer=init)
    params = net.init(jax.random.key(0), jnp.zeros((1, FAN_IN)))
    return [(np.asarray(k), np.asarray(b)) for k, b in dense_layers(params)]


def test_torch_is_uniform_within_one_over_sqrt_fan_in():
    for (k, b), fan_in in zip(_layers("torch"), (FAN_IN, WIDTH)):
        bound = 1 / np.sqrt(fan_in)
        for x in (k, b):
            assert np.abs(x).max() <= bound
            assert np.abs(x).max() > 0.98 * bound  # fills the interval
            np.testing.assert_allclose(x.var(), bound**2 / 3, rtol=0.1 if x.ndim == 2 else 0.3)


def test_tensorflow_is_glorot_uniform_with_zero_biases():
    for (k, b), (fan_in, fan_out) in zip(_layers("tensorflow"), ((FAN_IN, WIDTH), (WIDTH, WIDTH))):
        limit = np.sqrt(6 / (fan_in + fan_out))
        assert np.abs(k).max() <= limit and np.abs(k).max() > 0.98 * limit
        np.testing.assert_allclose(k.var(), limit**2 / 3, rtol=0.05)
        assert not b.any()


def test_flax_is_lecun_normal_with_zero_biases_and_unchanged():
    layers = _layers("flax")
    for (k, b), fan_in in zip(layers, (FAN_IN, WIDTH)):
        np.testing.assert_allclose(k.std(), 1 / np.sqrt(fan_in), rtol=0.05)
        assert not b.any()

    # The default is flax's own nn.Dense default, bit for bit.
    class Plain(nn.Module):
        @nn.compact
        def __call__(self, x):
            x = nn.relu(nn.Dense(WIDTH)(x))
            return nn.Dense(WIDTH)(x)

    ref = Plain().init(jax.random.key(0), jnp.zeros((1, FAN_IN)))
    for (k, b), (rk, rb) in zip(layers, dense_layers(ref)):
        np.testing.assert_array_equal(k, np.asarray(rk))
        np.testing.assert_array_equal(b, np.asarray(rb))


def test_inits_differ_and_config_rejects_unknown():
    a, b, c = (_layers(i)[0][0] for i in ("flax", "torch", "tensorflow"))
    assert not np.array_equal(a, b) and not np.array_equal(b, c)
    assert Config(init="torch").init == "torch"
    with pytest.raises(ConfigError, match="init"):
        Config(init="keras")


def test_default_is_the_papers_framework():
    # The paper used TensorFlow, so a config that names no `init` trains with its
    # dense-layer default.
    assert Config().init == "tensorflow"
