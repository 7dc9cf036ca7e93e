"""Every file of a run directory, damaged (cut at the line a third of the way in, or its bytes
overwritten with zeros), is refused in one sentence that names it, exit 2, by every
command that reads it (`report`, `evaluate`, `merge`, `sweep --resume`), and by
`RunDir` in Python with a typed error; never a traceback, never NumPy's hint about
pickles."""

from __future__ import annotations

import shutil

import pytest

from vbdsqn_jax import evaluate, merge, report
from vbdsqn_jax.checkpoint import CheckpointError
from vbdsqn_jax.rundir import RunDir, RunDirError
from vbdsqn_jax.sweep import main as sweep

DAMAGES = ("cut", "zeros")
COMMANDS = {
    "report": lambda d, out: report.main([str(d), "--out", str(out / "report")]),
    "evaluate": lambda d, out: evaluate.main([str(d), "--episodes", "1", "--out", str(out / "rescored.csv")]),
    "merge": lambda d, out: merge.main([str(out / "merged"), str(d), "--no-report"]),
    "resume": lambda d, out: sweep(["--resume", str(d), "--no-progress", "--no-report"]),
}
# (file, the commands that read it) of a finished run directory.
FINISHED = [
    ("config.yaml", ("report", "evaluate", "merge", "resume")),
    ("status.json", ("merge",)),
    ("evaluations.parquet", ("report", "merge")),
    ("episodes.parquet", ("report", "merge")),
    ("diagnostics.parquet", ("report", "merge")),
    ("policies.npz", ("evaluate", "merge")),
    ("checkpoint.npz", ("resume",)),
]
CASES = [(name, command, damage) for name, commands in FINISHED for command in commands for damage in DAMAGES]


def damage(path, how: str) -> None:
    """cut: to the end of the line a third of the way in (a text file cut between lines
    still parses, which is the hard case); zeros: every byte."""
    data = path.read_bytes()
    path.write_bytes(data[: data.rfind(b"\n", 0, len(data) // 3) + 1 or len(data) // 3] if how == "cut"
                     else bytes(len(data)))


def assert_one_sentence(err: str, path) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(path) in lines[0], err
    assert "Traceback" not in err and "pickle" not in err, err


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished smoke run with its checkpoint (no report: nothing here reads one)."""
    from smoke_runs import QUIET, SMOKE

    run_dir = tmp_path_factory.mktemp("finished") / "run"
    assert sweep([str(SMOKE), "--set", "total_steps=400", "--out", str(run_dir), *QUIET]) == 0
    return run_dir


@pytest.mark.parametrize("name, command, how", CASES)
def test_a_damaged_file_is_one_sentence_from_every_command_that_reads_it(finished, tmp_path, capsys, name, command, how):
    run_dir = tmp_path / "run"
    shutil.copytree(finished, run_dir)
    damage(run_dir / name, how)
    capsys.readouterr()
    assert COMMANDS[command](run_dir, tmp_path) == 2
    assert_one_sentence(capsys.readouterr().err, run_dir / name if name != "checkpoint.npz" else run_dir)


@pytest.mark.parametrize("how", DAMAGES)
def test_run_dir_raises_its_typed_error_for_each_damaged_file(finished, tmp_path, how):
    from vbdsqn_jax import checkpoint
    from vbdsqn_jax.experiment import Experiment

    for name, read, error in [("config.yaml", lambda d: d.config(), RunDirError),
                              ("evaluations.parquet", lambda d: d.tables(), RunDirError),
                              ("policies.npz", lambda d: d.policies(), RunDirError),
                              ("checkpoint.npz", lambda d: checkpoint.restore(d.checkpoint_file, Experiment(d.config())),
                               CheckpointError)]:
        run_dir = tmp_path / f"{name}-{how}"
        shutil.copytree(finished, run_dir)
        damage(run_dir / name, how)
        with pytest.raises(error, match=f"^{run_dir / name}") as caught:
            read(RunDir(run_dir))
        assert "pickle" not in str(caught.value) and str(caught.value).count("\n") == 0


@pytest.mark.parametrize("how", DAMAGES)
def test_a_stopped_run_whose_checkpoints_are_both_damaged_is_one_sentence(stopped, tmp_path, capsys, how):
    run_dir = tmp_path / "run"
    shutil.copytree(stopped, run_dir)
    for name in ("checkpoint.npz", "checkpoint.prev.npz"):
        damage(run_dir / name, how)
    capsys.readouterr()
    assert sweep(["--resume", str(run_dir), "--no-progress", "--no-report"]) == 2
    err = capsys.readouterr().err
    assert_one_sentence(err, run_dir / "checkpoint.npz")
    assert "rerun with --force to start the run over" in err
    assert report.main([str(run_dir)]) == 2  # nor can a partial report be made from them
    assert_one_sentence(capsys.readouterr().err, run_dir)
