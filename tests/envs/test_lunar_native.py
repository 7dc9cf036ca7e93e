"""The native LunarLander step (C++ through XLA FFI): build, backend selection and
recording, batch independence.

The fidelity checks against gymnasium, and the native step against the JAX port on
the same draws, run in test_lunar_lander.py; the narrow phase and time of impact for
both in test_lunar_narrow_phase.py.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from vbdsqn_jax import envs
from vbdsqn_jax.envs.lunar_lander import make_lunar_lander, native, native_constants

from quick_level import pythonpath

ROOT = Path(__file__).resolve().parents[2]
needs_native = pytest.mark.skipif(not native.available(), reason=f"native step unavailable: {native.unavailable_reason()}")


def _python(code: str, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                          env={**os.environ, **env}, timeout=600)


def test_constants_header_is_the_jax_ports_constants():
    """cpp/constants.h is generated from constants.py; a stale header fails here. (The
    checkout's header: an installed copy has the library, not its sources. The build
    itself, warnings-clean, is tested in test_package.py.)"""
    header = ROOT / "src" / "vbdsqn_jax" / "envs" / "lunar_lander" / "cpp" / native_constants.HEADER.name
    assert header.read_text() == native_constants.constants_header()


def test_state_leaves_cover_the_env_state():
    """The FFI's leaf list is exactly the EnvState pytree, shapes and dtypes included
    (shapes only: nothing is computed)."""
    _, st = jax.eval_shape(make_lunar_lander("jax").reset_from_draws, jnp.ones(12), jnp.zeros(2))
    leaves = jax.eval_shape(native.state_leaves, st)
    assert len(leaves) == len(jax.tree.leaves(st)) == len(native.STATE_LEAVES)
    for (path, dtype, shape), leaf in zip(native.STATE_LEAVES, leaves):
        assert leaf.shape == shape and leaf.dtype == dtype, path
    # The way back gives the same tree with the same dtypes: a declared dtype that
    # differed from the state's would have cast the leaf on the way in.
    back = jax.eval_shape(native.state_from_leaves, leaves)
    assert jax.tree.structure(back) == jax.tree.structure(st)
    assert jax.tree.map(lambda a: (a.shape, a.dtype), back) == jax.tree.map(lambda a: (a.shape, a.dtype), st)


def test_unknown_backend_is_one_sentence():
    with pytest.raises(ValueError, match=r"^`backend` is 'gpu', but it must be one of auto, native, jax$"):
        make_lunar_lander("gpu")
    with pytest.raises(ValueError, match="CartPole-v1 has no native step"):
        envs.make("CartPole-v1", backend="native")
    assert envs.resolve_backend("CartPole-v1", "auto") == "jax"


def test_auto_falls_back_to_jax_where_the_library_cannot_be_built(tmp_path):
    """A source checkout with no library and no compiler: `auto` runs the JAX port after
    one warning line; `native` is one sentence; the sweep says it and exits 2. (An
    installed copy carries its library and needs no compiler: test_package.py.)"""
    from test_package import source_copy

    env = {**os.environ, "CXX": str(tmp_path / "no-such-compiler"),
           "PYTHONPATH": pythonpath(source_copy(tmp_path, with_library=False))}
    res = subprocess.run([sys.executable, "-c", "from vbdsqn_jax.envs.lunar_lander import make_lunar_lander; "
                          "print(make_lunar_lander().backend, make_lunar_lander('auto').backend)"],
                         capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["jax", "jax"]
    warning = [ln for ln in res.stderr.splitlines() if "native" in ln]
    assert len(warning) == 1 and "no C++ compiler found" in warning[0] and "using the JAX port" in warning[0]
    res = subprocess.run([sys.executable, "-m", "vbdsqn_jax.sweep", "configs/smoke.yaml", "--set", "env=LunarLander-v3",
                          "backend=native", "--out", str(tmp_path / "run")], capture_output=True, text=True, cwd=ROOT,
                         env=env, timeout=600)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        "error: `backend` is native, but the native LunarLander step is not available here: "
        "no C++ compiler found (install g++ or set CXX)"
    ]


def test_sweep_refuses_native_for_an_env_without_one(tmp_path):
    res = subprocess.run([sys.executable, "-m", "vbdsqn_jax.sweep", "configs/smoke.yaml", "--set", "backend=native",
                          "--out", str(tmp_path / "run")], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        "error: `backend` is native, but CartPole-v1 has no native step (only LunarLander-v2, LunarLander-v3 has)"
    ]


LUNAR_SMOKE = ["env=LunarLander-v3", "total_steps=400", "chunk_steps=200", "hidden=[16]", "learning_starts=50",
               "eval_every_episodes=0", "eval_every_steps=200", "eval_episodes=2", "tau_sweep=[]", "seeds=1"]


@needs_native
def test_sweep_records_the_backend_and_resumes_only_on_it(tmp_path, capsys):
    """config.yaml, the checkpoint and the report name the backend used (`auto`
    resolves to native here); a resume that asks for another backend is refused.
    (In process: the subprocess path of the CLI is tested in test_sweep.py.)"""
    from vbdsqn_jax import checkpoint
    from vbdsqn_jax.sweep import main

    run_dir = tmp_path / "run"
    base = [str(ROOT / "configs" / "smoke.yaml"), "--no-progress", "--out", str(run_dir), "--set", *LUNAR_SMOKE]
    assert main([*base, "--stop-after-chunks", "1"]) == 130, capsys.readouterr().err
    saved = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert saved["backend"] == "native"
    assert checkpoint.saved_config(run_dir / "checkpoint.npz")["backend"] == "native"
    (run_dir / "config.yaml").write_text(yaml.safe_dump({**saved, "backend": "jax"}, sort_keys=False))
    capsys.readouterr()
    assert main(["--resume", str(run_dir), "--no-progress"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "error: this run was trained with the native backend and its config.yaml now asks for jax; "
        "a run resumes only on the backend it started with (native)"
    ]
    (run_dir / "config.yaml").write_text(yaml.safe_dump({**saved, "backend": "auto"}, sort_keys=False))
    assert main(["--resume", str(run_dir), "--no-progress"]) == 0, capsys.readouterr().err
    assert "- **Environment step**: native (the C++ port through XLA FFI, CPU)" in (run_dir / "report.md").read_text()


@pytest.mark.optimized
@needs_native
def test_native_step_is_one_call_whatever_the_batch_nesting():
    """Under nested vmaps, jit and scan (as a third-party trainer would call it) the
    native step gives every world the bits it gets alone."""
    env = make_lunar_lander("native")
    params = env.default_params
    keys = jax.random.split(jax.random.key(0), 6).reshape(2, 3)
    step = jax.vmap(jax.vmap(env.step, in_axes=(0, 0, 0, None)), in_axes=(0, 0, 0, None))

    @jax.jit
    def roll(keys):
        _, st = jax.vmap(jax.vmap(env.reset, in_axes=(0, None)), in_axes=(0, None))(keys, params)

        def body(st, t):
            k = jax.vmap(jax.vmap(lambda k: jax.random.fold_in(k, t)))(keys)
            a = jax.vmap(jax.vmap(lambda k: jax.random.randint(jax.random.fold_in(k, 10_000), (), 0, 4)))(k)
            obs, st, r, term, trunc, info = step(k, st, a, params)
            return st, (obs, r, term)

        return jax.lax.scan(body, st, jnp.arange(120))[1]

    nested = roll(keys)
    for i in range(2):
        for j in range(3):
            one = roll(keys[i, j].reshape(1, 1))
            for x, y in zip(nested, one):
                np.testing.assert_array_equal(np.asarray(x)[:, i, j], np.asarray(y)[:, 0, 0])
    assert np.all(np.isfinite(np.asarray(nested[0])))


@pytest.fixture
def unrolled_threefry():
    """The PRNG lowering the sweep runs with (`use_unrolled_threefry`): its draws fuse
    with the float arithmetic after them, where contexts can differ."""
    from vbdsqn_jax import use_unrolled_threefry

    use_unrolled_threefry(True)
    yield
    use_unrolled_threefry(False)


def _assert_same_in_every_context(fn, keys):
    """fn over a batch of keys gives plain vmap's bits per lane inside `lanes.where_lanes`
    at two sub-batch widths (a while loop, gathers and scatters around the same call)."""
    from vbdsqn_jax import lanes

    n = keys.shape[0]
    shapes = jax.eval_shape(jax.vmap(fn), keys)
    blank = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
    alive = jnp.ones((n,), bool)
    plain = jax.jit(jax.vmap(fn))(keys)
    for c in (16, 64):
        looped = jax.jit(lambda a, k, c=c: lanes.where_lanes(a, fn, (k,), blank, c))(alive, keys)
        for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(looped), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.optimized
def test_env_draws_are_the_same_bits_in_every_compiled_context(unrolled_threefry):
    """The JAX-side draws of a reset (terrain, initial force) must not depend on how
    XLA compiles the code around them. uniform(-1000, 1000) did: u * 2000 - 1000 was
    fused into one multiply-add inside the loop and not outside, one ulp apart in
    half the forces."""
    from vbdsqn_jax.envs.lunar_lander import env as E

    def draws(key):  # reset_env's draws, keyed as reset_env keys them
        k_terrain, k_force, _ = jax.random.split(key, 3)
        return E.draw_terrain(k_terrain), E.draw_force(k_force), E.draw_dispersion(k_force)

    _assert_same_in_every_context(draws, jax.random.split(jax.random.key(5), 200))


@pytest.mark.optimized
@needs_native
def test_native_reset_is_the_same_bits_inside_the_evaluation_loop(unrolled_threefry):
    """The evaluation resets its episodes inside `lanes.where_lanes`, at a width that
    follows from the runs per device: every width must give the reset of plain vmap."""
    env = make_lunar_lander("native")
    _assert_same_in_every_context(lambda k: env.reset(k, env.default_params), jax.random.split(jax.random.key(5), 200))


# That a native run trained alone equals, bit for bit, the same run among others
# (every algorithm, many seeds) is tests/test_bits.py's claim at configs/lunar.yaml's
# shape.


def test_the_jax_port_imports_nothing_native():
    """The two LunarLanders share env.py, which imports neither the FFI binding nor the
    module that picks a backend: the imports run one way (native.py -> env.py)."""
    import ast

    tree = ast.parse((ROOT / "src/vbdsqn_jax/envs/lunar_lander/env.py").read_text())
    imported = {a.name for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) for a in node.names}
    imported |= {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module}
    assert not {n for n in imported if n.split(".")[-1] in ("native", "backends")}, imported


def test_the_two_classes_share_state_spaces_and_draws():
    from vbdsqn_jax.envs.lunar_lander import LunarLander, LunarLanderBase, NativeLunarLander

    ours, theirs = LunarLander(), NativeLunarLander()
    assert isinstance(ours, LunarLanderBase) and isinstance(theirs, LunarLanderBase)
    assert ours != theirs and hash(ours) != hash(theirs)  # separate jit cache entries
    assert ours.observation_space(ours.default_params).shape == theirs.observation_space(theirs.default_params).shape
    assert ours.reset_env.__func__ is theirs.reset_env.__func__  # the same draws, from the same keys
