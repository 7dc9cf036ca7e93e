"""A user's mistakes and a machine's accidents: one sentence, exit 2, nothing lost.

Each test stands for a class of failure: integers a 32-bit counter cannot hold, a
config that cannot produce results, unreadable checkpoints, run directories that
cannot be created or are in use, experiments too large for the machine, empty config
files, and the smaller warnings. Most fail before anything is compiled.
"""

import fcntl
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from vbdsqn_jax import checkpoint, stats
from vbdsqn_jax.config import INT32_MAX, Config, ConfigError, from_dict, warnings_for
from vbdsqn_jax.rundir import CHECKPOINT, LOCK
from vbdsqn_jax.rundir import RunDir, RunDirError
from vbdsqn_jax.sweep import build_parser, main, split_config_argument

from smoke_runs import SMOKE
from test_sweep import assert_same_tables


def run_cli(args, capsys) -> tuple[int, str]:
    code = main([*map(str, args), "--no-progress", "--no-report"])
    return code, capsys.readouterr().err


# -- 1. integers --------------------------------------------------------------------


@pytest.mark.parametrize("key, value", [
    ("total_steps", 3_000_000_000), ("seed", 2**32), ("seed", "1e20"), ("buffer_size", 2**31),
    ("hidden", [100, 2**40]), ("eval_every_steps", 10**12),
])
def test_integers_beyond_int32_are_refused(key, value):
    with pytest.raises(ConfigError, match=f"`{key}` is .* at most {INT32_MAX:,}"):
        from_dict({key: value})


def test_the_largest_int32_is_accepted():
    assert Config(total_steps=INT32_MAX).total_steps == INT32_MAX


def test_an_out_of_range_seed_exits_2_and_leaves_no_directory(tmp_path, capsys):
    out = tmp_path / "run"
    code, err = run_cli([SMOKE, "--set", "seed=1e20", "--out", out], capsys)
    assert code == 2 and "32-bit" in err and "Traceback" not in err
    assert not out.exists()


# -- 2. a config that cannot produce results ----------------------------------------


def test_all_evaluation_off_is_refused_up_front(tmp_path, capsys):
    out = tmp_path / "run"
    code, err = run_cli([SMOKE, "--set", "eval_every_episodes=0", "eval_final=false", "--out", out], capsys)
    assert code == 2 and "every evaluation is off" in err and not out.exists()
    # The library still trains without evaluations (benchmarks do); the sweep needs them.
    Config(eval_every_episodes=0, eval_every_steps=0, eval_final=False)


# -- 3. checkpoints -----------------------------------------------------------------


# `stopped` (tests/conftest.py): the smoke run of `reference` stopped after 3 chunks,
# with a checkpoint and its previous one. Tests copy it before they change anything.


def _copy(run_dir, dest):
    import shutil

    shutil.copytree(run_dir, dest, ignore=shutil.ignore_patterns(LOCK))
    return dest


def test_save_keeps_the_previous_checkpoint(stopped):
    ckpt = stopped / CHECKPOINT
    prev = checkpoint.previous(ckpt)
    assert prev.name == "checkpoint.prev.npz" and prev.is_file()
    assert int(np.load(prev)["meta/env_step"]) < int(np.load(ckpt)["meta/env_step"])


@pytest.mark.parametrize("damage", ["truncate", "empty", "garbage"])
def test_a_damaged_checkpoint_falls_back_to_the_previous_one(stopped, tmp_path, capsys, damage, reference):
    run_dir = _copy(stopped, tmp_path / "run")
    ckpt = run_dir / CHECKPOINT
    data = ckpt.read_bytes()
    ckpt.write_bytes({"truncate": data[:100], "empty": b"", "garbage": b"not a checkpoint" * 10}[damage])
    # The truncated one runs to the end; the others stop after redoing one chunk.
    more = [] if damage == "truncate" else ["--stop-after-chunks", "4"]
    code, err = run_cli(["--resume", run_dir, *more], capsys)
    assert code == (0 if damage == "truncate" else 130), err
    assert "cannot be read" in err and "previous checkpoint" in err and "Traceback" not in err
    assert (run_dir / "checkpoint.corrupt.npz").is_file()
    if damage == "truncate":
        # One chunk is redone from the previous checkpoint; the results are unchanged.
        assert_same_tables(reference, run_dir)


def test_both_checkpoints_damaged_is_one_sentence(stopped, tmp_path, capsys):
    run_dir = _copy(stopped, tmp_path / "run")
    for f in (run_dir / CHECKPOINT, checkpoint.previous(run_dir / CHECKPOINT)):
        f.write_bytes(b"")
    code, err = run_cli(["--resume", run_dir], capsys)
    assert code == 2 and "Traceback" not in err
    assert err.count("\n") == 1 and "cannot be read" in err


def test_resume_says_what_was_edited(stopped, tmp_path, capsys):
    run_dir = _copy(stopped, tmp_path / "run")
    cfg = run_dir / "config.yaml"
    cfg.write_text(cfg.read_text().replace("total_steps: 600", "total_steps: 640"))
    code, err = run_cli(["--resume", run_dir, "--stop-after-chunks", "4"], capsys)
    assert code == 130
    assert "was edited since the checkpoint (`total_steps` is 640 in config.yaml but the checkpoint was trained with 600)" in err


# -- 4. run directories that cannot be created ---------------------------------------


def test_bad_out_paths_are_one_sentence_and_create_nothing(tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    for out in (a_file, a_file / "run", "/proc/vbdsqn-test/run", "/sys/vbdsqn-test"):
        code, err = run_cli([SMOKE, "--out", out], capsys)
        assert code == 2, out
        assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    assert a_file.read_text() == "" and sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


def test_a_failed_mkdir_removes_the_parents_it_made(tmp_path, capsys, monkeypatch):
    from pathlib import Path

    real_open = open

    def no_lock_file(path, *a, **k):  # fail after mkdir, when the lock file is created
        if str(path).endswith(LOCK):
            raise PermissionError(13, "Permission denied")
        return real_open(path, *a, **k)

    monkeypatch.setattr("builtins.open", no_lock_file)
    code, err = run_cli([SMOKE, "--out", tmp_path / "x" / "y" / "run"], capsys)
    monkeypatch.undo()
    assert code == 2 and "Permission denied" in err
    assert not Path(tmp_path / "x").exists()


# -- 5. one process per run directory -------------------------------------------------


def test_a_locked_run_directory_is_refused(stopped, tmp_path, capsys):
    run_dir = _copy(stopped, tmp_path / "run")
    held = RunDir(run_dir).lock()
    try:
        code, err = run_cli(["--resume", run_dir], capsys)
        assert code == 2 and "in use by another sweep" in err
        with pytest.raises(RunDirError):
            RunDir(run_dir).lock()
    finally:
        held.close()
    RunDir(run_dir).lock().close()  # free again once the holder is gone


def test_the_lock_dies_with_its_process(tmp_path):
    # A process that takes the lock and is killed: the OS releases it.
    code = f"import fcntl, os; f = open({str(tmp_path / LOCK)!r}, 'a+'); fcntl.flock(f, fcntl.LOCK_EX); os.kill(os.getpid(), 9)"
    proc = subprocess.run([sys.executable, "-c", code])
    assert proc.returncode == -9
    with open(tmp_path / LOCK, "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)


# -- 6. experiments larger than the machine -----------------------------------------


def test_an_experiment_too_large_for_memory_is_refused(tmp_path, capsys):
    code, err = run_cli([SMOKE, "--set", "seeds=100000", "--out", tmp_path / "big"], capsys)
    assert code == 2 and "GiB for its state" in err and "--force" in err
    assert not (tmp_path / "big").exists()


# -- 7. config files without keys ---------------------------------------------------


@pytest.mark.parametrize("text", ["", "# only a comment\n", "[]\n", "{}\n"])
def test_a_config_file_without_keys_is_an_error(tmp_path, capsys, text):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    code, err = run_cli([path], capsys)
    assert code == 2 and "c.yaml" in err and "Traceback" not in err


# -- 8. the smaller ones --------------------------------------------------------------


def test_the_config_may_come_after_set():
    args = build_parser().parse_args(["--set", "seeds=2", "total_steps=100", "configs/smoke.yaml"])
    split_config_argument(args)
    assert args.config == "configs/smoke.yaml" and args.overrides == ["seeds=2", "total_steps=100"]


def test_long_values_are_cut_in_messages():
    with pytest.raises(ConfigError) as err:
        Config(env="x" * 100_000)
    assert len(str(err.value)) < 300


def test_warnings_for_settings_rarely_meant():
    assert warnings_for(Config()) == []
    (w,) = warnings_for(Config(total_steps=500, learning_starts=1000))
    assert "never update" in w
    (w,) = warnings_for(Config(eps_start=0.0, eps_end=0.1))
    assert "eps_start" in w


# -- 9. the diagnostics figure with runs split over devices --------------------------


def test_chunks_align_when_devices_end_them_at_different_steps():
    # Two seeds whose chunks end at different env steps (as on two devices).
    rows = pd.DataFrame({
        "seed": [0, 0, 0, 1, 1, 1],
        "env_step": [100, 210, 330, 104, 200, 340],
        "beta": [0.1, 0.2, 0.3, 0.5, 0.6, 0.7],
    })
    x, values = stats.align_on_chunks(rows, "beta")
    np.testing.assert_allclose(x, [102, 205, 335])
    np.testing.assert_allclose(values, [[0.1, 0.2, 0.3], [0.5, 0.6, 0.7]])
    # Matching on exact env steps finds no common point.
    assert stats.align_on(rows, "env_step", "beta")[1].shape[1] == 0
