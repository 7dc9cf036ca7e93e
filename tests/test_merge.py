"""Seed shards: `first_seed` picks a slice of the seeds, and `merge` joins shards into
the run directory one sweep of all their seeds writes."""

import fcntl
import json

import jax
import numpy as np
import pandas as pd
import pytest

from vbdsqn_jax import Config
from vbdsqn_jax.experiment import Experiment
from vbdsqn_jax.merge import main as merge_main
from vbdsqn_jax.merge import merge, merged_config
from vbdsqn_jax.rundir import DIAGNOSTICS, EPISODES, EVALUATIONS, POLICIES, RESCORED, STATUS, RunDir, RunDirError
from vbdsqn_jax.runs import make_hparams, run_specs
from vbdsqn_jax.sweep import main as sweep_main
from smoke_runs import QUIET, SMOKE

SHARD = Config(env="CartPole-v1", algorithms=("dqn", "vbdsqn"), tau=5.0, tau_sweep=(2.0,), total_steps=100, seeds=1)


def test_first_seed_shifts_the_run_seeds():
    config = SHARD.replace(first_seed=3, seeds=2)
    assert [(s.algorithm, s.tau, s.seed) for s in run_specs(config)] == [
        ("dqn", None, 3), ("dqn", None, 4), ("vbdsqn", 5.0, 3), ("vbdsqn", 5.0, 4), ("vbdsqn", 2.0, 3), ("vbdsqn", 2.0, 4)]
    np.testing.assert_array_equal(make_hparams(config, run_specs(config)).seed, [3, 4, 3, 4, 3, 4])


def test_a_shard_s_run_starts_as_the_same_seed_of_the_full_config():
    """Run keys come from the root seed and the run seed alone, so seed 1 of a shard
    holding seeds 1–1 starts from the same network and env state as seed 1 of the
    config holding seeds 0–1."""
    tiny = dict(hidden=(8,), buffer_size=64, batch_size=4, learning_starts=8, devices=1)
    full = Experiment(SHARD.replace(seeds=2, **tiny)).init()
    shard = Experiment(SHARD.replace(first_seed=1, seeds=1, **tiny)).init()
    for i_shard, i_full in [(0, 1), (1, 3), (2, 5)]:  # dqn, vbdsqn τ 5, vbdsqn τ 2 at seed 1
        for a, b in zip(jax.tree.leaves(shard.params), jax.tree.leaves(full.params), strict=True):
            np.testing.assert_array_equal(np.asarray(a)[i_shard], np.asarray(b)[i_full])
        np.testing.assert_array_equal(np.asarray(shard.obs)[i_shard], np.asarray(full.obs)[i_full])
    assert not np.array_equal(np.asarray(shard.obs)[0], np.asarray(full.obs)[0])


def _tables(config: Config) -> dict:
    """Tiny tables for `config`'s runs whose numbers encode (run seed, run) so a test
    can see where each row went."""
    specs = run_specs(config)
    runs = dict(run=[s.index for s in specs], algorithm=[s.algorithm for s in specs], label=[s.algorithm.upper() for s in specs],
                tau=[np.nan if s.tau is None else s.tau for s in specs], seed=[s.seed for s in specs])
    code = [100 * s.seed + 10 * (s.tau or 0) for s in specs]
    n = len(specs)
    return {
        EVALUATIONS: pd.DataFrame({**runs, "schedule": "episode", "episode": [0] * n, "env_step": [0] * n, "eval_return": code,
                                   "eval_std": [0.0] * n, "eval_returns": [np.array([c, c]) for c in code]}),
        EPISODES: pd.DataFrame({**runs, "episode": [1] * n, "return": code, "length": [9] * n, "end_step": [9] * n}),
        DIAGNOSTICS: pd.DataFrame({**runs, "env_step": [100] * n, "updates": [50] * n, "loss": code, "beta": [0.0] * n, "q": [1.0] * n}),
    }


def _shard(tmp_path, first_seed: int, seeds: int, elapsed: float = 10.0, complete: bool = True, **changes):
    config = SHARD.replace(name=f"s{first_seed}", first_seed=first_seed, seeds=seeds, **changes)
    run_dir = tmp_path / config.name
    RunDir(run_dir).save_frames(config, _tables(config))
    specs = run_specs(config)
    RunDir(run_dir).save_policies({"params": {"Dense_0": {"kernel": np.array([[[s.seed, s.tau or 0]] for s in specs], np.float32)}}})
    status = dict(complete=complete, env_step=100 + first_seed, total_steps=100, episodes=7 + first_seed, total_episodes=None, runs=len(specs),
                  chunks=2, elapsed_s=elapsed, compile_s=1.0, cpus=[f"cpu{first_seed}"])
    (run_dir / STATUS).write_text(json.dumps(status))
    (run_dir / RESCORED).write_text("run,seed\n0,0\n")  # scored by run index: never carried over
    return run_dir


def test_merge_writes_what_one_sweep_of_all_seeds_writes(tmp_path):
    # Shards given out of order, of uneven sizes, and laid out on other devices.
    shards = [_shard(tmp_path, 2, 1, elapsed=5.0, devices=1), _shard(tmp_path, 0, 2, elapsed=20.0)]
    out = merge(tmp_path / "merged", shards, name="all", write_report=False)
    merged = RunDir(out).tables()
    assert merged.config == SHARD.replace(name="all", seeds=3, devices=1)  # the first shard's layout
    full = _tables(merged.config)
    for name, attr in ((EVALUATIONS, "evaluations"), (EPISODES, "episodes"), (DIAGNOSTICS, "diagnostics")):
        got, want = getattr(merged, attr), full[name]
        pd.testing.assert_frame_equal(got.drop(columns="eval_returns", errors="ignore"),
                                      want.drop(columns="eval_returns", errors="ignore"), check_dtype=False)
    kernel = RunDir(out).policies()["params"]["Dense_0"]["kernel"]
    np.testing.assert_array_equal(kernel[:, 0], [[s.seed, s.tau or 0] for s in run_specs(merged.config)])
    status = json.loads((out / STATUS).read_text())
    assert status["complete"] and status["runs"] == 9 and status["episodes"] == 7 and status["env_step"] == 100
    assert status["elapsed_s"] == 25.0 and status["cpus"] == ["cpu2", "cpu0"]
    assert [(s["first_seed"], s["seeds"]) for s in status["shards"]] == [(2, 1), (0, 2)]
    assert not (out / RESCORED).exists()
    assert (out / POLICIES).is_file() and "merged from seed shards" in (out / "config.yaml").read_text()


def test_merge_passes_empty_tables_through(tmp_path):
    shards = [_shard(tmp_path, 0, 1), _shard(tmp_path, 1, 1)]
    for d in shards:
        frame = pd.read_parquet(d / DIAGNOSTICS)
        frame.iloc[:0].to_parquet(d / DIAGNOSTICS, index=False)
    merged = RunDir(merge(tmp_path / "merged", shards, write_report=False)).tables()
    assert merged.diagnostics.empty and len(merged.episodes) == 6


@pytest.mark.parametrize("second, message", [
    (dict(first_seed=1, seeds=1), "seed 1 is in .*s0 and in .*s1"),
    (dict(first_seed=3, seeds=1), "no shard holds seed 2"),
    (dict(first_seed=2, seeds=1, lr=0.5), "s2 was trained with other lr than .*s0"),
    (dict(first_seed=2, seeds=1, chunk_steps=50), "other chunk_steps"),
    (dict(first_seed=2, seeds=1, complete=False), "has not finished training"),
])
def test_merge_refuses_shards_that_do_not_join(tmp_path, second, message):
    shards = [_shard(tmp_path, 0, 2), _shard(tmp_path, **second)]
    with pytest.raises(RunDirError, match=message):
        merge(tmp_path / "merged", shards, write_report=False)
    assert not (tmp_path / "merged").exists()


def test_merge_refuses_shards_whose_config_was_edited(tmp_path):
    shards = [_shard(tmp_path, 0, 1), _shard(tmp_path, 1, 1)]
    for d in shards:  # τ = 2 trained, τ = 3 claimed
        (d / "config.yaml").write_text((d / "config.yaml").read_text().replace("- 2.0", "- 3.0"))
    with pytest.raises(RunDirError, match="do not match the runs its config.yaml names"):
        merge(tmp_path / "merged", shards, write_report=False)


def test_merge_cli_errors_are_one_sentence_and_exit_2(tmp_path, capsys):
    shards = [str(_shard(tmp_path, 0, 1)), str(_shard(tmp_path, 1, 1))]
    assert merge_main([str(tmp_path / "m"), *shards, "--no-report"]) == 0
    assert "6 runs, seeds 0–1, from 2 shards" in capsys.readouterr().out
    assert merge_main([str(tmp_path / "m"), *shards, "--no-report"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "already exists; use --force" in err and err.count("\n") == 1
    assert merge_main([str(tmp_path / "m"), *shards, "--no-report", "--force"]) == 0
    with open(tmp_path / "m" / ".lock.p1", "a+") as held:  # a sweep writing it
        fcntl.flock(held, fcntl.LOCK_EX)
        assert merge_main([str(tmp_path / "m"), *shards, "--no-report", "--force"]) == 2
        assert "is in use by a sweep" in capsys.readouterr().err
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "a.txt").write_text("keep")
    assert merge_main([str(tmp_path / "notes"), *shards, "--no-report", "--force"]) == 2
    assert "not a finished run directory" in capsys.readouterr().err and (tmp_path / "notes" / "a.txt").exists()
    assert merge_main([str(tmp_path), *shards, "--no-report", "--force"]) == 2
    assert "holds the shard" in capsys.readouterr().err
    assert merge_main([shards[0], *shards, "--no-report"]) == 2
    assert "is or holds the shard" in capsys.readouterr().err
    assert merge_main([str(tmp_path / "m2"), shards[0], shards[0], "--no-report"]) == 2
    assert "a shard is given twice" in capsys.readouterr().err


def test_merged_config_keeps_the_first_shard_s_devices():
    a, b = SHARD.replace(seeds=2, devices=2), SHARD.replace(first_seed=2, seeds=3, devices=1)
    assert merged_config([b, a]) == SHARD.replace(first_seed=0, seeds=5, devices=1)


@pytest.mark.optimized
@pytest.mark.slow
def test_merged_shards_equal_one_sweep_of_every_seed(tmp_path):
    """The smoke config trained as one sweep of seeds 0–1 and as two one-seed shards,
    on one device: the merged directory holds the same tables, bit for bit, and the
    same networks up to the last bits of float32 (XLA:CPU may round an op over 8
    runs and over 4 runs differently; measured: at most 3e-8)."""
    one = ["devices=1", "total_steps=400"]
    assert sweep_main([str(SMOKE), "--set", *one, "--out", str(tmp_path / "full"), *QUIET]) == 0
    for s in (0, 1):
        assert sweep_main([str(SMOKE), "--set", *one, f"first_seed={s}", "seeds=1", "--out", str(tmp_path / f"s{s}"), *QUIET]) == 0
    out = merge(tmp_path / "merged", [tmp_path / "s1", tmp_path / "s0"], name="smoke", write_report=False)
    full, merged = RunDir(tmp_path / "full").tables(), RunDir(out).tables()
    assert merged.config == full.config
    for attr in ("episodes", "diagnostics"):
        pd.testing.assert_frame_equal(getattr(merged, attr), getattr(full, attr))
    pd.testing.assert_frame_equal(merged.evaluations.drop(columns="eval_returns"), full.evaluations.drop(columns="eval_returns"))
    for a, b in zip(jax.tree.leaves(RunDir(out).policies()), jax.tree.leaves(RunDir(tmp_path / "full").policies()), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    from test_tensorboard import assert_same_curves

    assert_same_curves(tmp_path / "full", out)  # each run's curves from its shard, the means from the joined tables


def test_a_merge_the_file_system_refuses_is_one_sentence_and_leaves_out_as_it_was(tmp_path, capsys):
    from test_write_faults import _last_line, _leftovers, file_size_limit

    shards = [str(_shard(tmp_path, 0, 1)), str(_shard(tmp_path, 1, 1))]
    out = tmp_path / "m"
    assert merge_main([str(out), *shards, "--no-report"]) == 0
    files = lambda: {p.relative_to(out).as_posix(): p.read_bytes() for p in out.rglob("*") if p.is_file()}  # noqa: E731
    before = files()
    assert "tensorboard/events.out.tfevents.0000.vbdsqn" in before  # the merged curves are part of it
    capsys.readouterr()
    with file_size_limit(256):  # config.yaml and the tables are larger
        assert merge_main([str(out), *shards, "--no-report", "--force"]) == 74
    line = _last_line(capsys.readouterr().err)
    assert line.startswith("error: cannot write ") and "(File too large)" in line, line
    assert files() == before
    assert not _leftovers(tmp_path) and not list(tmp_path.glob(".m.merging-*"))
