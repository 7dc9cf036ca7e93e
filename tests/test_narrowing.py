"""Under an episode budget the runner steps only the runs still training
(`vbdsqn_jax.narrowing`): the same results, bit for bit, as the program that keeps
computing the finished runs, through checkpoints and a restore too."""

from pathlib import Path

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


def _train(narrow: str, stop_after: int | None = None, path=None) -> Runner:
    """Trains CONFIG to its end; with `stop_after`, checkpoints to `path` after that
    many chunks and continues from a restore. The runner gets the program's width
    after each chunk (`widths`) and the env steps of all runs (`progress`)."""
    runner = Runner(Experiment(CONFIG), narrow=narrow)
    widths, progress = [], []
    while not runner.done:
        if stop_after is not None and len(widths) == stop_after:
            checkpoint.save(path, state=runner.state, records=runner.records, config=CONFIG, env_steps=runner.env_steps)
            runner = Runner.restore(path, CONFIG, narrow=narrow)
        runner.run_chunk()
        widths.append(runner.width)
        progress.append(int(runner.env_steps.sum()))
    runner.widths, runner.progress = widths, progress
    return runner


@pytest.fixture(scope="module")
def wide() -> Runner:
    return _train(narrow="never")


@pytest.fixture(scope="module")
def narrowed() -> Runner:
    return _train(narrow="always")


def _assert_same_results(a: Runner, b: Runner) -> None:
    for name, column in a.records.to_dict().items():
        np.testing.assert_array_equal(column, b.records.to_dict()[name], err_msg=name)
    assert tree_equal(a.final_params(), b.final_params())
    assert tree_equal({f: getattr(a.state, f) for f in CARRIED}, {f: getattr(b.state, f) for f in CARRIED})


def test_auto_keeps_a_short_sweep_s_program():
    # Chunks of milliseconds: no narrowing would save a compile's time.
    assert set(_train(narrow="auto").widths) == {10}


@pytest.mark.optimized
def test_narrowing_changes_no_bit_of_the_results(wide, narrowed):
    assert set(wide.widths) == {10}
    assert narrowed.widths[0] == 10 and narrowed.widths[-1] < 10  # it did narrow
    assert (narrowed.episodes == 15).all()
    _assert_same_results(wide, narrowed)


@pytest.mark.optimized
def test_a_narrowed_run_checkpoints_the_full_layout_and_resumes_to_the_same_bits(wide, narrowed, tmp_path):
    stop = next(i for i, w in enumerate(narrowed.widths) if w < 10) + 1  # a chunk after the first narrowing
    path = tmp_path / "checkpoint.npz"
    resumed = _train(narrow="always", stop_after=stop, path=path)
    # The checkpoint was written from the narrower program and holds every run: the
    # restore checks each leaf against the experiment's full shapes.
    assert resumed.widths[stop - 1] < 10 and checkpoint.progress(path) == narrowed.progress[stop - 1]
    _assert_same_results(wide, resumed)


@pytest.mark.optimized
@pytest.mark.slow
def test_narrowing_changes_no_bit_at_the_10k_episode_configs_shape():
    """At configs/lunar-10k-fig10.yaml's network, batch, buffer and devices, down to
    one live run beside copies of itself."""
    if not native.available():
        pytest.skip("the native LunarLander step does not build here")
    config = load(CONFIGS / "lunar-10k-fig10.yaml", ["seeds=3", "total_episodes=60", "chunk_steps=2000",
                                                      "eval_every_episodes=10", "eval_episodes=5", "devices=2"])
    runners = {}
    for narrow in ("never", "always"):
        runner = Runner(Experiment(config), narrow=narrow)
        while not runner.done:
            runner.run_chunk()
        runners[narrow] = runner
    assert [n["live"] for n in runners["always"].narrowings][-1] == 1
    _assert_same_results(runners["never"], runners["always"])
