"""Under an episode budget the runner steps only the runs still training
(`vbdsqn_jax.narrowing`): the same results, bit for bit, as the program that keeps
computing the finished runs, through checkpoints and a restore too."""

from pathlib import Path

import jax
import numpy as np
import pytest
from test_train import tree_equal

from vbdsqn_jax import Config, checkpoint
from vbdsqn_jax.config import load
from vbdsqn_jax.envs.lunar_lander import native
from vbdsqn_jax.experiment import Experiment
from vbdsqn_jax.narrowing import NARROW_AT, pays, plan, steps_left
from vbdsqn_jax.runner import Runner

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
# Ten CartPole runs on two devices whose 15th training episodes end between ~400 and
# ~1,900 env steps, so the live runs drop from 10 to 4 and then 2.
CONFIG = Config(
    env="CartPole-v1", algorithms=("dqn", "vbdsqn"), seeds=5, hidden=(16, 16), buffer_size=256, batch_size=8,
    learning_starts=50, target_period=20, eval_every_episodes=4, eval_episodes=2, eval_slots=4, episode_slots=32,
    chunk_steps=150, eps_decay_steps=400, devices=2, total_episodes=15, total_steps=5_000,
)
# What the runs carry from step to step. The rest is a finished run's dead state:
# the masked program still writes its buffer at the shared position (never read
# again), and the episode log and metric sums restart every chunk.
CARRIED = ("params", "target_params", "opt_state", "env_state", "obs", "key", "eval_key", "step", "episodes",
           "episode_return", "episode_length", "eval_slots")


def test_plan_narrows_only_runs_at_one_step_and_only_when_it_pays():
    steps = np.array([900, 700, 900, 900, 650, 900, 900, 600])
    training = steps == 900
    assert plan(steps, training, devices=2, rows=8).tolist() == [0, 2, 3, 5, 6, 6]  # 5 live: 3 a device
    assert plan(steps, training, devices=2, rows=6) is None  # 6 rows is no narrower
    assert plan(steps, steps >= 700, devices=2, rows=8) is None  # live runs at two steps
    assert plan(steps, np.zeros(8, bool), devices=2, rows=8) is None  # nothing trains
    # One live run keeps both devices (a program on one device rounds differently),
    # with copies of it as padding.
    assert plan(steps, steps == 700, devices=2, rows=8).tolist() == [1, 1, 1, 1]
    # On one device 5 live runs take 5 rows: worth it from 5 / NARROW_AT rows up.
    assert plan(steps, training, devices=1, rows=7) is not None and plan(steps, training, devices=1, rows=6) is None
    assert 6 < 5 / NARROW_AT <= 7


def test_the_steps_left_come_from_the_last_chunk_s_episode_lengths_and_the_cap():
    training = np.array([True, True, False, True])
    before = (np.array([1000, 1000, 900, 1000]), np.array([10, 20, 30, 10]))
    after = (np.array([2000, 2000, 900, 2000]), np.array([20, 24, 30, 10]))
    # 100-step episodes with 80 to go; 250-step ones with 76 to go; the finished run
    # is left out; one that ended none in the chunk may need the whole cap.
    assert steps_left(training[:2], after[0][:2], after[1][:2], before[0][:2], before[1][:2], 100, 50_000) == 19_000
    assert steps_left(training, *after, *before, total_episodes=100, total_steps=50_000) == 48_000
    assert steps_left(training, *after, *before, total_episodes=100, total_steps=10_000) == 8_000


def test_narrowing_pays_only_when_its_saving_beats_twice_the_compile():
    # Dropping half the rows of 2 ms steps saves 1 s per 1,000 steps.
    assert pays(10, 20, 2e-3, steps_left=100_000, compile_seconds=20.0)  # 100 s saved
    assert not pays(10, 20, 2e-3, steps_left=30_000, compile_seconds=20.0)  # 30 s saved


def _train(narrow: str, stop_after: int | None = None, path=None, config: Config = CONFIG) -> Runner:
    """Trains `config` to its end; with `stop_after`, checkpoints to `path` after that
    many chunks and continues from a restore. The runner gets the program's width
    after each chunk (`widths`), the env steps of all runs (`progress`) and which
    runs were training before it (`training`, bool [run] each)."""
    runner = Runner(Experiment(config), narrow=narrow)
    widths, progress, training = [], [], []
    while not runner.done:
        if stop_after is not None and len(widths) == stop_after:
            checkpoint.save(path, state=runner.state, records=runner.records, config=config, env_steps=runner.env_steps)
            runner = Runner.restore(path, config, narrow=narrow)
        training.append(runner.experiment.training(runner.env_steps, runner.episodes))
        runner.run_chunk()
        widths.append(runner.width)
        progress.append(int(runner.env_steps.sum()))
    runner.widths, runner.progress, runner.training = widths, progress, training
    return runner


def _assert_same_results(a: Runner, b: Runner) -> None:
    for name, column in a.records.to_dict().items():
        np.testing.assert_array_equal(column, b.records.to_dict()[name], err_msg=name)
    assert tree_equal(a.final_params(), b.final_params())
    assert tree_equal({f: getattr(a.state, f) for f in CARRIED}, {f: getattr(b.state, f) for f in CARRIED})


def test_narrowing_steps_only_the_live_runs_and_a_narrowed_checkpoint_resumes(tmp_path):
    """The narrowing's logic, at the quick level: `auto` keeps a short sweep's
    program; `always` narrows from 10 runs to 4 and 2, every run gets its 15 episodes,
    the runs that had finished when it first narrowed end as in the wide program,
    and a run checkpointed from a narrower program resumes to the uninterrupted run's
    bits. That the live runs' narrower programs give the wide one's bits is a claim
    about optimised code at the shapes users train: the slow test below makes it at
    the shipped 10k-episode config's shape (at the quick level XLA rounds a narrower
    program differently)."""
    wide = _train(narrow="auto")
    assert set(wide.widths) == {10}  # chunks of milliseconds: no narrowing would save a compile's time
    narrowed = _train(narrow="always")
    assert narrowed.widths[0] == 10 and len(set(narrowed.widths)) >= 3  # it narrowed twice
    assert (narrowed.episodes == 15).all()
    first = next(i for i, w in enumerate(narrowed.widths) if w < 10)
    finished = ~narrowed.training[first]
    assert finished.any() and narrowed.training[first].any()
    assert (narrowed.env_steps[finished] == wide.env_steps[finished]).all()
    assert tree_equal(*(jax.tree.map(lambda x: x[finished], r.final_params()) for r in (wide, narrowed)))
    # Stopped a chunk after the first narrowing, checkpointed and restored: the
    # checkpoint was written from the narrower program and holds every run (the
    # restore checks each leaf against the full shapes), and the restored runner
    # narrows again as the uninterrupted one did.
    stop = first + 1
    path = tmp_path / "checkpoint.npz"
    resumed = _train(narrow="always", stop_after=stop, path=path)
    assert resumed.widths[stop - 1] < 10 and checkpoint.progress(path) == narrowed.progress[stop - 1]
    assert resumed.widths == narrowed.widths
    _assert_same_results(narrowed, resumed)


@pytest.mark.optimized
@pytest.mark.slow
def test_narrowing_changes_no_bit_at_the_10k_episode_configs_shape():
    """At configs/lunar-10k-fig10.yaml's network, batch, buffer and devices, in the
    code users run: narrowing down to one live run beside copies of itself (its last
    chunk) gives the wide program's bits, and every run gets its episode budget. With
    the fast test's (a run resumed from a narrowed checkpoint runs the uninterrupted
    run's programs, to its bits), a resumed narrowed run has the wide run's bits."""
    if not native.available():
        pytest.skip("the native LunarLander step does not build here")
    config = load(CONFIGS / "lunar-10k-fig10.yaml", ["seeds=3", "total_episodes=60", "chunk_steps=2000",
                                                      "eval_every_episodes=10", "eval_episodes=5", "devices=2"])
    wide, narrowed = (_train(narrow, config=config) for narrow in ("never", "always"))
    assert [n["live"] for n in narrowed.narrowings][-1] == 1
    assert set(wide.widths) == {narrowed.widths[0]} and narrowed.widths[-1] < narrowed.widths[0]
    assert (narrowed.episodes == 60).all()
    _assert_same_results(wide, narrowed)
