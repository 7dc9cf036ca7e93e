"""The sweep CLI end to end: run directory, tables, report, checkpoints and resume."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from vbdsqn_jax import checkpoint
from vbdsqn_jax.config import load
from vbdsqn_jax.devices import cpu_kind
from vbdsqn_jax.rundir import CHECKPOINT, STATUS, RunDir, code_version
from vbdsqn_jax.runner import Runner
from vbdsqn_jax.sweep import main

from smoke_runs import MANY_CHUNKS, QUIET, ROOT, SMOKE, train_stopped

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def sweep_process(*args, **kwargs) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "vbdsqn_jax.sweep", *map(str, args), "--no-progress"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs,
    )


def status(run_dir: Path) -> dict:
    try:
        return json.loads((run_dir / STATUS).read_text())
    except (OSError, ValueError):
        return {}


def wait_for_chunks(run_dir: Path, proc: subprocess.Popen, chunks: int, timeout: float = 300) -> None:
    deadline = time.time() + timeout
    while status(run_dir).get("chunks", 0) < chunks:
        assert proc.poll() is None, proc.communicate()
        assert time.time() < deadline, "the run made no progress"
        time.sleep(0.005)


def assert_same_tables(dir_a: Path, dir_b: Path) -> None:
    a, b = RunDir(dir_a).tables(), RunDir(dir_b).tables()
    assert a.config == b.config.replace(name=a.config.name)
    for name in ("evaluations", "episodes", "diagnostics"):
        pd.testing.assert_frame_equal(getattr(a, name), getattr(b, name), check_exact=True, obj=name)


# `reference` (tests/conftest.py) is the smoke config with MANY_CHUNKS, trained without
# interruption: every resumed run must give its bits.


def test_smoke_end_to_end_through_the_cli(tmp_path):
    """`python -m vbdsqn_jax.sweep smoke` as a user of the installed package runs it: a
    shipped config by name, from a directory without configs/ in which it writes
    nothing but the run, with no compiler and a home that cannot be written. (XLA's
    cache stays the tests' own, so the smoke program compiled by other tests is reused.)"""
    from test_package import run_client, user_env

    cwd = tmp_path / "empty"
    cwd.mkdir()
    proc = run_client(["-m", "vbdsqn_jax.sweep", "smoke", "--no-progress", "--out", "smoke"], cwd=cwd,
                      env=user_env(tmp_path), timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in cwd.iterdir()) == ["smoke"]
    run_dir = cwd / "smoke"
    config = load(run_dir / "config.yaml")
    # The saved config is the resolved one: `backend: auto` becomes the env's backend.
    assert config == load(SMOKE).replace(name=config.name, backend="jax")
    assert (run_dir / "config.yaml").read_text().startswith("# started on ")
    assert status(run_dir)["cpus"] == [cpu_kind()]
    assert status(run_dir)["code"] == [code_version()] and code_version().startswith("vbdsqn-jax ")
    assert f"# code: {code_version()}" in (run_dir / "config.yaml").read_text()
    assert "- **Machine**: " in (run_dir / "report.md").read_text()
    tables = RunDir(run_dir).tables()
    evaluations, episodes = tables.evaluations, tables.episodes
    runs = 3 * 2 + 2  # dqn, dsn, vbdsqn at τ = 5 × 2 seeds, + vbdsqn at τ = 1 × 2 seeds
    assert evaluations.run.nunique() == runs
    assert {"run", "algorithm", "tau", "seed", "schedule", "episode", "env_step", "eval_return"} <= set(evaluations.columns)
    for run, group in evaluations[evaluations.schedule == "episode"].groupby("run"):
        done = episodes[episodes.run == run].episode.max()
        np.testing.assert_array_equal(group.episode, np.arange(0, done + 1, config.eval_every_episodes))
    final = evaluations[evaluations.schedule == "final"]
    assert len(final) == runs and (final.env_step == config.total_steps).all()
    assert sorted(evaluations[evaluations.algorithm == "vbdsqn"].tau.unique()) == [1.0, 5.0]
    assert evaluations[evaluations.algorithm != "vbdsqn"].tau.isna().all()
    assert (episodes.groupby("run").length.sum() <= config.total_steps).all()
    report = (run_dir / "report.md").read_text()
    assert "Table 2" in report
    figures = sorted((run_dir / "figures").glob("*.png"))
    assert figures
    for figure in figures:
        data = figure.read_bytes()
        assert data[:8] == PNG_SIGNATURE and len(data) > 5_000, figure
        assert f"figures/{figure.name}" in report
    assert status(run_dir)["complete"] is True


def test_same_seed_and_config_give_identical_results(tmp_path, reference):
    again = tmp_path / "again"
    assert main([str(SMOKE), "--set", *MANY_CHUNKS, "--out", str(again), *QUIET]) == 0
    assert_same_tables(reference, again)


def test_stop_then_resume_is_bit_identical(tmp_path, reference):
    run_dir = train_stopped(tmp_path / "stopped")
    assert status(run_dir)["complete"] is False and status(run_dir)["chunks"] == 3
    assert not (run_dir / "evaluations.parquet").exists()
    assert main(["--resume", str(run_dir), *QUIET]) == 0
    assert_same_tables(reference, run_dir)
    assert status(run_dir)["chunks"] == status(reference)["chunks"]


def test_kill_between_chunks_then_resume_is_bit_identical(tmp_path, reference):
    run_dir = tmp_path / "killed"
    proc = sweep_process(SMOKE, "--set", *MANY_CHUNKS, "--out", run_dir, "--no-report")
    wait_for_chunks(run_dir, proc, 2)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert status(run_dir)["complete"] is False
    # The kill needs a process; the resume does not (it reads only the run directory).
    assert main(["--resume", str(run_dir), *QUIET]) == 0
    assert_same_tables(reference, run_dir)


def test_ctrl_c_saves_and_exits_cleanly(tmp_path, reference, monkeypatch, capsys):
    """A real SIGINT, sent to this process right after the first checkpoint is saved
    (in process, so the moment is exact; the SIGTERM test below runs the CLI in a
    process of its own)."""
    run_dir = tmp_path / "interrupted"
    save = checkpoint.save

    def save_then_interrupt(path, **saved):
        save(path, **saved)
        os.kill(os.getpid(), signal.SIGINT)  # handled here, between two Python bytecodes

    monkeypatch.setattr(checkpoint, "save", save_then_interrupt)
    assert main([str(SMOKE), "--set", *MANY_CHUNKS, "--out", str(run_dir), *QUIET]) == 130
    monkeypatch.undo()
    err = capsys.readouterr().err
    assert "SIGINT: finishing the current chunk, then saving a checkpoint (Ctrl-C again to stop at once)" in err
    assert f"--resume {run_dir}" in err.strip().splitlines()[-1]
    assert status(run_dir)["complete"] is False and status(run_dir)["chunks"] == 1
    assert main(["--resume", str(run_dir), *QUIET]) == 0
    assert_same_tables(reference, run_dir)


@pytest.mark.parametrize("sig", [signal.SIGTERM, pytest.param(signal.SIGUSR1, marks=pytest.mark.slow)])
def test_sigterm_saves_says_how_to_resume_and_resumes_bit_identically(tmp_path, reference, sig):
    """What SLURM, Kubernetes and `timeout` send before a kill: the chunk in flight
    finishes, a checkpoint is saved, one line says how to resume, exit code 75."""
    run_dir = tmp_path / "preempted"
    proc = sweep_process(SMOKE, "--set", *MANY_CHUNKS, "--out", run_dir, "--no-report")
    wait_for_chunks(run_dir, proc, 1)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 75, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert lines[-2] == f"{sig.name}: finishing the current chunk, then saving a checkpoint ({sig.name} again to stop at once)"
    assert lines[-1].startswith("stopped at env step ") and lines[-1].endswith(f"continue with: python -m vbdsqn_jax.sweep --resume {run_dir}")
    assert status(run_dir)["complete"] is False
    assert main(["--resume", str(run_dir), *QUIET]) == 0
    assert_same_tables(reference, run_dir)
    from test_tensorboard import assert_same_curves

    assert_same_curves(reference, run_dir)  # every tag's steps once each, as the uninterrupted run's


def test_force_overwrites(tmp_path):
    run_dir = tmp_path / "forced"
    run_dir.mkdir()
    (run_dir / "stale.txt").write_text("old")
    args = [str(SMOKE), "--set", "total_steps=200", "--out", str(run_dir), "--no-progress", "--no-report"]
    assert main(args) == 2
    assert main([*args, "--force"]) == 0
    assert not (run_dir / "stale.txt").exists()
    assert (run_dir / "evaluations.parquet").exists()


def test_checkpoint_write_is_atomic(tmp_path, reference, monkeypatch):
    config = load(reference / "config.yaml")
    path = reference / CHECKPOINT
    runner = Runner.restore(path, config)
    before = path.read_bytes()

    def crash(file, **arrays):
        file.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", crash)
    with pytest.raises(OSError):
        checkpoint.save(path, state=runner.state, records=runner.records, config=config, env_steps=runner.env_steps)
    assert path.read_bytes() == before
    monkeypatch.undo()
    Runner.restore(path, config)  # still loads


def test_checkpoint_from_another_config_is_refused(reference, tmp_path, capsys):
    other = load(reference / "config.yaml").replace(hidden=(8,))
    with pytest.raises(checkpoint.CheckpointError, match="does not match"):
        Runner.restore(reference / CHECKPOINT, other)


def test_a_diverging_run_is_named_and_marked_in_the_report(tmp_path, capsys):
    """lr=1000 blows the Q-values up: every run gets one warning line naming it and
    the env step, and the report's tables mark the algorithms whose runs diverged."""
    run_dir = tmp_path / "diverged"
    # (lr is a value of the program, not its shape: the smoke program, compiled once.)
    assert main([str(SMOKE), "--set", "lr=1000", "--out", str(run_dir), "--no-progress"]) == 0
    err = capsys.readouterr().err
    warnings = [ln for ln in err.splitlines() if ln.startswith("warning: run ") and "diverged by env step" in ln]
    assert len(warnings) == 8, err  # 3 algorithms x 2 seeds and VBDSQN τ=1 x 2 seeds, each named once
    assert any(ln.startswith("warning: run VBDSQN τ=5 seed 1 diverged by env step ") for ln in warnings)
    assert any(ln.startswith("warning: run VBDSQN τ=1 seed 0 diverged by env step ") for ln in warnings)
    report = (run_dir / "report.md").read_text()
    assert "| DQN †" in report and "† Runs that diverged, left in the scores: run DQN seed 0 diverged" in report


def test_a_learning_run_is_not_flagged(reference):
    from vbdsqn_jax import divergence

    t = RunDir(reference).tables()
    assert divergence.diverged(t.diagnostics, t.config).empty
    assert divergence.q_bound(t.config) == pytest.approx(1000.0)


def test_keys_lists_every_config_key_with_a_meaning(capsys):
    from vbdsqn_jax.config import FIELDS, KEY_HELP

    assert set(KEY_HELP) == set(FIELDS)
    assert main(["--keys"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert [ln.split()[0] for ln in out[2:]] == list(FIELDS)
    # config cannot import evaluation (evaluation imports runs, which imports config),
    # so the record's size is spelled out in the help text: it must stay the constant's.
    from vbdsqn_jax.evaluation import RECORD_SLOTS_PER_SLOT

    assert f"{RECORD_SLOTS_PER_SLOT} times as many points" in KEY_HELP["eval_slots"]


def test_dry_run_trains_nothing(tmp_path, capsys):
    run_dir = tmp_path / "dry"
    # (The budget is a value of the program, not its shape: the smoke program, timed.)
    assert main([str(SMOKE), "--set", "total_steps=900", "--dry-run", "--out", str(run_dir)]) == 0
    out = capsys.readouterr().out
    assert "total_steps: 900" in out and "runs: 8 (dqn 2, dsn 2, vbdsqn 4;" in out
    assert "memory: state ≈ " in out and "time: about " in out and out.strip().endswith("nothing was trained (--dry-run)")
    assert "of training on this machine" in out and "env-steps/s with updates, timed over 200 steps" in out
    assert not run_dir.exists()


def test_dry_run_does_not_time_an_experiment_that_would_not_fit(capsys, monkeypatch):
    from vbdsqn_jax import plan

    monkeypatch.setattr(plan, "machine_memory", lambda: 1_000)  # 1 kB: even smoke's state does not fit

    def build(*args, **kwargs):
        raise AssertionError("timing would build the state")

    monkeypatch.setattr(plan, "estimate_time", build)
    assert main([str(SMOKE), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "time: not timed, since the state would take more than 75% of this machine's memory" in out


def test_time_estimate_times_the_programs_own_steps_and_scales_them_to_the_budget():
    from vbdsqn_jax.experiment import Experiment
    from vbdsqn_jax.plan import estimate_time

    config = load(SMOKE, ["total_steps=1000000", "chunk_steps=150"])
    t = estimate_time(Experiment(config), steps=500)
    assert t.steps_timed == 150  # never past a chunk: the episode log is sized for one
    assert all(np.isfinite(x) and x > 0 for x in (t.compile_s, t.acting_step_s, t.update_step_s))
    ls = config.learning_starts
    assert t.training_s == pytest.approx(t.compile_s + ls * t.acting_step_s + (1_000_000 - ls) * t.update_step_s)
