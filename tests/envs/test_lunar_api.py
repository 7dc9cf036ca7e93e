"""LunarLander-v3's gymnax API on a wide batch. Not a claim about bits, so it compiles
at the quick level (test_lunar_lander.py's tests compile as users do)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vbdsqn_jax.envs import make
from vbdsqn_jax.envs.lunar_lander import native

BACKENDS = ["jax", pytest.param("native", marks=pytest.mark.skipif(
    not native.available(), reason=f"native step unavailable: {native.unavailable_reason()}"))]


@pytest.mark.slow
@pytest.mark.parametrize("backend", BACKENDS)
def test_gymnax_step_jit_vmap_thousands(backend):
    """The gymnax API: jit(vmap(step)) over 2048 envs, auto-reset, f32, finite. At 2048
    the batched step's contact sub-batches are wider than `world.MERGE_BODIES_UP_TO`
    (its unmerged bodies), as in the 1,024-env benchmark. Three steps: the first
    truncates and resets half the lanes, the next two step both kinds of lane (at this
    level a step of the JAX port at 2048 lanes takes ~1.7 s; staying finite over
    hundreds of steps from hard states is `test_no_nan_on_extreme_states`)."""
    env, params = make("LunarLander-v3", backend=backend)
    n = 2048
    keys = jax.random.split(jax.random.key(0), n)
    obs, st = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, params)
    assert obs.shape == (n, 8) and obs.dtype == jnp.float32
    # Half the lanes are one step from the time limit: their next step truncates and
    # auto-resets.
    st = st.replace(time=jnp.where(jnp.arange(n) % 2 == 0, 999, 0).astype(jnp.int32))
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    for t in range(3):
        keys = jax.vmap(lambda k: jax.random.fold_in(k, t))(keys)
        acts = jax.random.randint(jax.random.fold_in(jax.random.key(1), t), (n,), 0, 4)
        before = np.asarray(obs)
        obs, st, r, term, trunc, info = step(keys, st, acts, params)
        for x in (obs, r, info["final_observation"]):
            assert np.all(np.isfinite(np.asarray(x)))
        if t == 0:
            assert np.all(np.asarray(trunc) == (np.arange(n) % 2 == 0))
            # Truncated lanes restarted at the top; the others kept their episode.
            assert np.all(np.asarray(st.time)[np.asarray(trunc)] == 0)
            assert np.all(np.asarray(st.time)[~np.asarray(trunc)] == 1)
            assert not np.array_equal(np.asarray(info["final_observation"]), before)
    assert r.dtype == jnp.float32 and term.dtype == jnp.bool_ and obs.shape == (n, 8)
