"""A run's bits do not depend on how many runs share its device, at the shipped shapes.

The README promises it for CartPole, MountainCar and native LunarLander runs. It
failed once at `configs/lunar.yaml`'s network and batch (100 × 100, batch 32) and
held at the tiny shapes the other tests use: XLA:CPU lowers a vmapped reduction
differently by its size (a YNNPACK reduction or XLA's own loop), and the bias
gradients and the clip's global norm are such reductions; the trainer's programs now
leave every reduction to XLA's loop (`devices.TRAINER_COMPILER_OPTIONS`). So this
test trains at the configs' own shapes.
"""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_train import run_all

from vbdsqn_jax.config import load
from vbdsqn_jax.envs.lunar_lander import native
from vbdsqn_jax.experiment import Experiment
from vbdsqn_jax.runs import run_specs

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


# The run trained alone: VBDSQN's on native LunarLander (the native step steps each
# world alone, so its runs are independent of their batch whatever their algorithm),
# DQN's on CartPole.
ALONE = {"lunar": "vbdsqn", "cartpole": "dqn"}


@pytest.mark.optimized
@pytest.mark.slow
@pytest.mark.parametrize("name", ["lunar", pytest.param("cartpole", marks=pytest.mark.xdist_group("cartpole-config-shape"))])
def test_a_run_has_the_same_bits_alone_and_among_51_runs_of_every_algorithm_at_the_config_shape(name):
    """Seed 0 of one algorithm (`ALONE`) trained alone (beside a copy of itself) and
    among 51 runs (every algorithm × 17 seeds): one program of many runs with runs of
    the other algorithms beside it, so the two claims (the run count, the other runs'
    algorithms) share one compile."""
    if name == "lunar" and not native.available():
        pytest.skip("the native LunarLander step does not build here")
    shipped = load(CONFIGS / f"{name}.yaml")
    base = shipped.replace(
        total_steps=1500, learning_starts=500, chunk_steps=750, eval_every_episodes=10, eval_episodes=2,
        eval_slots=16, episode_slots=400, tau_sweep=(), devices=1,
    )
    assert (base.hidden, base.batch_size, base.buffer_size) == (shipped.hidden, shipped.batch_size, shipped.buffer_size)
    alone = base.replace(algorithms=(ALONE[name],), seeds=1)
    others = base.replace(seeds=17)
    specs = run_specs(others)
    assert len(specs) == 51 and {s.algorithm for s in specs} == {"dqn", "dsn", "vbdsqn"}
    s_one, c_one = run_all(Experiment(alone))
    s_all, c_all = run_all(Experiment(others))
    i = next(s.index for s in specs if (s.algorithm, s.seed) == (ALONE[name], 0))
    for a, b in zip(jax.tree.leaves(s_all.params), jax.tree.leaves(s_one.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a)[i], np.asarray(b)[0])
    for a, b in zip(jax.tree.leaves(s_all.opt_state), jax.tree.leaves(s_one.opt_state), strict=True):
        np.testing.assert_array_equal(np.asarray(a)[i], np.asarray(b)[0])
    # Slots that never fill end every chunk at chunk_steps, so the chunks are the same.
    for ca, co in zip(c_all, c_one, strict=True):
        assert co.evaluations.count[0] > 0 or co.episodes.count[0] > 0
        for table in ("evaluations", "episodes", "updates"):
            for a, b in zip(jax.tree.leaves(getattr(ca, table)), jax.tree.leaves(getattr(co, table)), strict=True):
                np.testing.assert_array_equal(np.asarray(a)[i], np.asarray(b)[0])


def test_the_trainer_s_compiler_options_make_a_vmapped_sum_independent_of_the_run_count():
    """The mechanism behind the promise, at the bias gradient's shape (batch 32 × 100)
    and the global norm's (a 100 × 100 leaf): with XLA:CPU's defaults a run's column
    sum changes from 2 runs on (a YNNPACK reduction); under the trainer's options
    (`devices.TRAINER_COMPILER_OPTIONS`) it does not, and no reduction is left to
    YNNPACK while the dots still are."""
    from vbdsqn_jax.agent import squared_global_norm
    from vbdsqn_jax.devices import TRAINER_COMPILER_OPTIONS

    rng = np.random.default_rng(0)
    g = rng.standard_normal((50, 32, 100)).astype(np.float32)
    w = rng.standard_normal((50, 100, 100)).astype(np.float32)

    def run0(fn, options, runs):
        return np.asarray(jax.jit(jax.vmap(fn), compiler_options=options)(*(a[:runs] for a in (g, w))))[0]

    def bias_and_norm(g, w):
        return jnp.concatenate([g.sum(axis=0), squared_global_norm({"w": w, "g": g})[None]])

    default = [run0(lambda g, w: g.sum(axis=0), {}, n) for n in (1, 2)]
    assert not np.array_equal(*default)  # if this fails, XLA:CPU no longer lowers by size
    ours = [run0(bias_and_norm, TRAINER_COMPILER_OPTIONS, n) for n in (1, 2, 9, 50)]
    assert all(np.array_equal(ours[0], o) for o in ours[1:])
    hlo = jax.jit(jax.vmap(lambda g, w: (g.sum(axis=0), g @ w[:32, :].T)),
                  compiler_options=TRAINER_COMPILER_OPTIONS).lower(g, w).compile().as_text()
    ynn = [ln for ln in hlo.splitlines() if "__ynn_fusion" in ln]
    assert ynn and all("dot_general" in ln for ln in ynn)
