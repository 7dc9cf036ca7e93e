"""Learning: each algorithm solves CartPole-v1 (greedy mean return ≥ 195) on a budget.

Budget (stated in the README): 4 seeds × {DQN, DSN, VBDSQN} = 12 runs in one program,
20,000 env steps each, the paper's network, target period, buffer, batch 32 and
γ = 0.99, but lr 1e-3 and ε decayed over 10,000 steps instead of the paper's 1e-4 and
N (those need ~10× more steps). "Reaches" means: at some evaluation point (every
2,000 steps, 10 greedy episodes per run) the mean over the 4 seeds is ≥ 195.
"""

import pytest

from vbdsqn_jax import Config, run_experiment

BUDGET = Config(
    name="cartpole-learning-test",
    env="CartPole-v1",
    algorithms=("dqn", "dsn", "vbdsqn"),
    seeds=4,
    total_steps=20_000,
    lr=1e-3,
    eps_decay_steps=10_000,
    eval_every_episodes=0,
    eval_every_steps=2_000,
    eval_episodes=10,
    chunk_steps=2_000,
    episode_slots=1024,
)


@pytest.mark.slow
@pytest.mark.optimized
def test_every_algorithm_reaches_195_on_cartpole():
    table = run_experiment(BUDGET, progress=False).evaluations()
    curve = table.groupby(["algorithm", "env_step"]).eval_return.mean().unstack(0)
    best = curve.max()
    assert set(best.index) == {"dqn", "dsn", "vbdsqn"}
    for algorithm, score in best.items():
        assert score >= 195, f"{algorithm} peaked at {score:.1f}:\n{curve.round(1)}"
    # and they learned: the untrained policy scores far below.
    assert (curve.loc[0] < 60).all()
