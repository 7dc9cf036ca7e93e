"""lanes.while_lanes / where_lanes give each lane what vmap gives it, bit for bit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vbdsqn_jax import lanes

# Every claim here is about the bits of optimised code (a lane inside a loop against plain vmap).
pytestmark = pytest.mark.optimized


def _cond(c):
    return c["n"] > 0


def _body(c):
    # A float recurrence (rounding-sensitive) with a per-lane number of turns.
    x = c["x"]
    return {"x": jnp.sin(x) * 1.7 + x * x * 0.3 - 0.1, "n": c["n"] - 1, "k": c["k"] + 1}


def _carry(n, seed=0):
    rng = np.random.default_rng(seed)
    turns = rng.integers(0, 40, n).astype(np.int32)
    turns[rng.random(n) < 0.8] = 0  # most lanes idle, as in the physics
    return {
        "x": jnp.asarray(rng.uniform(-1, 1, (n, 3)), jnp.float32),
        "n": jnp.asarray(turns),
        "k": jnp.zeros((n,), jnp.int32),
    }


@pytest.mark.parametrize("capacity", [None, 16, 64, 200])
def test_while_lanes_matches_vmapped_while_loop(capacity):
    carry = _carry(200)
    want = jax.jit(jax.vmap(lambda c: jax.lax.while_loop(_cond, _body, c)))(carry)
    got = jax.jit(lambda c: lanes.while_lanes(_cond, _body, c, capacity))(carry)
    for k in want:
        np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(want[k]))
    assert int(got["n"].sum()) == 0


def test_while_lanes_batched_body_sees_the_busy_mask():
    """A batched body gets the sub-batch and which of its lanes are busy; what it
    does to the others is dropped."""
    carry = _carry(200)
    want = jax.jit(jax.vmap(lambda c: jax.lax.while_loop(_cond, _body, c)))(carry)

    def body(sub, busy):
        assert busy.shape == (16,) and busy.dtype == jnp.bool_
        out = jax.vmap(_body)(sub)
        # Garbage in the lanes that are not busy must not leak out.
        return jax.tree.map(lambda x: jnp.where(busy.reshape((-1,) + (1,) * (x.ndim - 1)), x, x * 0 + 7), out)

    got = jax.jit(lambda c: lanes.while_lanes(_cond, body, c, 16, batched_body=True))(carry)
    for k in want:
        np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(want[k]))


def test_while_lanes_all_busy_and_all_idle():
    busy = _carry(64)
    busy["n"] = jnp.full((64,), 5, jnp.int32)
    got = jax.jit(lambda c: lanes.while_lanes(_cond, _body, c, 16))(busy)
    np.testing.assert_array_equal(np.asarray(got["k"]), 5)
    idle = _carry(64)
    idle["n"] = jnp.zeros((64,), jnp.int32)
    got = jax.jit(lambda c: lanes.while_lanes(_cond, _body, c, 16))(idle)
    np.testing.assert_array_equal(np.asarray(got["x"]), np.asarray(idle["x"]))


def test_a_lane_does_not_depend_on_the_others():
    a, b = _carry(128, seed=1), _carry(128, seed=2)
    # Lane 7 is the same in both batches; everything else differs.
    b = jax.tree.map(lambda x, y: y.at[7].set(x[7]), a, b)
    f = jax.jit(lambda c: lanes.while_lanes(_cond, _body, c, 16))
    ga, gb = f(a), f(b)
    for k in ga:
        np.testing.assert_array_equal(np.asarray(ga[k][7]), np.asarray(gb[k][7]))


@pytest.mark.parametrize("capacity", [None, 8, 100])
def test_where_lanes_matches_select(capacity):
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.uniform(-2, 2, (100, 2)), jnp.float32)
    pred = jnp.asarray(rng.random(100) < 0.3)
    default = {"y": -jnp.ones((100, 2), jnp.float32), "z": jnp.zeros((100,), jnp.int32)}

    def fn(v):
        return {"y": jnp.cos(v) * v, "z": (v[0] > 0).astype(jnp.int32) + 1}

    got = jax.jit(lambda p, v: lanes.where_lanes(p, fn, (v,), default, capacity))(pred, x)
    full = jax.vmap(fn)(x)
    for k in got:
        want = jnp.where(pred.reshape((-1,) + (1,) * (full[k].ndim - 1)), full[k], default[k])
        np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(want))


def test_default_capacity():
    assert lanes.default_capacity(8) == 16  # one whole vector, though wider than the batch
    assert lanes.default_capacity(64) == 16
    assert lanes.default_capacity(1024) == 128
    assert lanes.default_capacity(1030) % 16 == 0
    assert [lanes.whole_vectors(n) for n in (1, 16, 17, 100, 256)] == [16, 16, 32, 112, 256]
    # What the evaluation uses: the env's limit, or the wave in whole vectors when smaller.
    assert [lanes.sub_batch_width(n, 256) for n in (3, 100, 256, 2500)] == [16, 112, 256, 256]
