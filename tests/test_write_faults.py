"""Writes the file system refuses, and run directories the user cannot write.

A full disk, a quota or a file-size limit at hour 4 of a sweep must cost nothing of
the 4 hours: one sentence naming the file and the reason, exit code 74 (EX_IOERR), no
temporary file left behind, the last good checkpoint untouched, and the same results
after `--resume` as an uninterrupted run. The file system's refusal is real here: a
file-size limit (`RLIMIT_FSIZE`, under which a write past the limit fails with
EFBIG, "File too large") set on this process around the command.

A finished run directory the user can read but not write (a colleague's results, a
read-only mount) can be reported and re-scored with `--out`, and `--resume` says in
one sentence that it is not writable. Root ignores file permissions, so under root
those commands see the directory through a read-only bind mount.
"""

import contextlib
import json
import os
import resource
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from vbdsqn_jax import report
from vbdsqn_jax.files import EXIT_WRITE_FAILED
from vbdsqn_jax.rundir import CHECKPOINT, LOCK, POLICIES, RANDOM_CACHE, STATUS, TABLE_FILES

from quick_level import pythonpath
from smoke_runs import SMOKE
from test_failure_modes import run_cli
from test_sweep import assert_same_tables

ROOT = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def file_size_limit(nbytes: int):
    """Every file this process writes is limited to `nbytes` (Python ignores
    SIGXFSZ, so a write past it raises OSError EFBIG instead of killing the process)."""
    import jax

    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    # JAX's persistent cache would have its entries cut short too: write none.
    cache = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1e9)
    resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", cache)


def _copy(run_dir: Path, dest: Path) -> Path:
    shutil.copytree(run_dir, dest, ignore=shutil.ignore_patterns(LOCK))
    return dest


def _leftovers(run_dir: Path) -> list[str]:
    """Temporary files of atomic writes (`.NAME.tmp-…`) anywhere under run_dir."""
    return [str(p) for p in run_dir.rglob("*") if ".tmp-" in p.name]


def _last_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert "Traceback" not in err, err
    return lines[-1]


# -- the sweep: at a checkpoint, and at the final tables ----------------------------


def test_a_checkpoint_the_file_system_refuses_is_one_sentence_and_resumes_to_the_same_results(
        stopped, reference, tmp_path, capsys):
    run_dir = _copy(stopped, tmp_path / "run")
    ckpt = run_dir / CHECKPOINT
    before = ckpt.read_bytes()
    at = int(np.load(ckpt)["meta/env_step"])
    with file_size_limit(len(before) // 2):  # the next checkpoint cannot be written
        code, err = run_cli(["--resume", run_dir], capsys)
    line = _last_line(err)
    assert code == EXIT_WRITE_FAILED, err
    assert line.startswith(f"error: cannot write {ckpt} (File too large)"), line
    assert f"the last checkpoint (env step {at:,}) is intact" in line and f"--resume {run_dir}" in line
    assert ckpt.read_bytes() == before and not _leftovers(run_dir)
    code, err = run_cli(["--resume", run_dir], capsys)  # room again
    assert code == 0, err
    assert_same_tables(reference, run_dir)


def test_final_tables_the_file_system_refuses_are_one_sentence_and_resume_writes_them(reference, tmp_path, capsys):
    # A finished run whose tables were never written: what a refused final write leaves.
    run_dir = _copy(reference, tmp_path / "run")
    for name in (*TABLE_FILES, POLICIES, STATUS):
        (run_dir / name).unlink()
    ckpt = (run_dir / CHECKPOINT).read_bytes()
    with file_size_limit((run_dir / "config.yaml").stat().st_size + 64):  # config.yaml fits, a table does not
        code, err = run_cli(["--resume", run_dir], capsys)
    line = _last_line(err)
    assert code == EXIT_WRITE_FAILED, err
    assert line.startswith("error: cannot write ") and ".parquet (File too large)" in line, line
    assert "the run finished and its last checkpoint is kept" in line and f"--resume {run_dir}" in line
    assert (run_dir / CHECKPOINT).read_bytes() == ckpt and not _leftovers(run_dir)
    assert not (run_dir / STATUS).is_file() or not json.loads((run_dir / STATUS).read_text())["complete"]
    code, err = run_cli(["--resume", run_dir], capsys)
    assert code == 0, err
    assert json.loads((run_dir / STATUS).read_text())["complete"]
    assert_same_tables(reference, run_dir)
    a, b = np.load(reference / POLICIES), np.load(run_dir / POLICIES)
    assert sorted(a.files) == sorted(b.files) and all(np.array_equal(a[k], b[k]) for k in a.files)


# -- the report ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def reported(reference, tmp_path_factory) -> Path:
    """The reference run with its report, written without any limit."""
    run_dir = _copy(reference, tmp_path_factory.mktemp("reported") / "run")
    assert report.main([str(run_dir)]) == 0
    return run_dir


def _report_files(report_dir: Path, run_dir: Path | None = None) -> dict[str, bytes]:
    """The report's tables and its text, with the paths it names (the run directory
    read, and `--out` where that is another) written as RUN_DIR."""
    run_dir = run_dir or report_dir
    files = {p.relative_to(report_dir).as_posix(): p.read_bytes() for p in (report_dir / "tables").iterdir()}
    text = (report_dir / "report.md").read_text()
    if report_dir != run_dir:
        text = text.replace(f" --out {report_dir}", "")
    files["report.md"] = text.replace(str(run_dir), "RUN_DIR").encode()
    return files


def test_a_report_the_file_system_refuses_is_one_sentence_and_a_rerun_writes_it_whole(reported, reference,
                                                                                        tmp_path, capsys):
    run_dir = _copy(reference, tmp_path / "run")
    shutil.copy(reported / RANDOM_CACHE, run_dir / RANDOM_CACHE)  # measured once, as a second report reads it
    with file_size_limit(4096):  # the figures are larger
        code = report.main([str(run_dir)])
    line = _last_line(capsys.readouterr().err)
    assert code == EXIT_WRITE_FAILED
    assert line.startswith("error: cannot write ") and "(File too large)" in line, line
    assert not _leftovers(run_dir)
    assert report.main([str(run_dir)]) == 0
    assert _report_files(run_dir) == _report_files(reported)


# -- run directories the user cannot write ---------------------------------------------


# Each command a reader runs below, as `python -m MODULE ARGS`: {name: (MODULE, ARGS)},
# where {run} is the read-only run directory and {out} the writable one.
READER_COMMANDS = {
    "resume": ("vbdsqn_jax.sweep", ["--resume", "{run}", "--no-progress"]),
    "report": ("vbdsqn_jax.report", ["{run}"]),
    "report --out": ("vbdsqn_jax.report", ["{run}", "--out", "{out}/report"]),
    "evaluate": ("vbdsqn_jax.evaluate", ["{run}", "--episodes", "2"]),
    "evaluate --out": ("vbdsqn_jax.evaluate", ["{run}", "--episodes", "2", "--out", "{out}/rescored.csv"]),
    "compare": ("vbdsqn_jax.report.compare", ["{run}", "{run}"]),
}

# Runs the commands one after another in one process, each as `python -m` runs it (runpy:
# its `__main__` code, its sys.exit code, its own output and any traceback), and prints
# what each did as JSON. One interpreter instead of one per command: ~3 s less each.
_READER = """
import contextlib, io, json, runpy, sys, traceback, warnings
warnings.filterwarnings("ignore", category=RuntimeWarning, module="runpy")  # a module run twice
done = {}
for name, (module, args) in json.loads(sys.argv[1]).items():
    out, err = io.StringIO(), io.StringIO()
    sys.argv = [module, *args]
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            runpy.run_module(module, run_name="__main__", alter_sys=True)
            code = 0
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else 1
        except BaseException:
            traceback.print_exc()
            code = 1
    done[name] = {"code": code, "stdout": out.getvalue(), "stderr": err.getvalue()}
print(json.dumps(done))
"""


@pytest.fixture(scope="module")
def read_only(reported, tmp_path_factory):
    """A copy of the reported run that a reader cannot write, a writable directory for
    their --out, and what each of READER_COMMANDS did there: {name: {code, stdout,
    stderr}}. Root ignores file permissions, so as root the commands see the copy
    through a read-only bind mount (`_as_reader`); otherwise the copy's permissions
    forbid writing."""
    tmp_path = tmp_path_factory.mktemp("read_only")
    run_dir = _copy(reported, tmp_path / "run")
    out = tmp_path / "out"
    out.mkdir()
    files = [run_dir, *run_dir.rglob("*")]
    if os.geteuid() != 0:
        for p in files:
            p.chmod(p.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    commands = {name: (module, [a.format(run=run_dir, out=out) for a in args])
                for name, (module, args) in READER_COMMANDS.items()}
    p = _as_reader(["-c", _READER, json.dumps(commands)], run_dir, out)
    assert p.returncode == 0, p.stderr
    yield run_dir, out, json.loads(p.stdout.strip().splitlines()[-1])
    for p in files:
        p.chmod(p.stat().st_mode | stat.S_IWUSR)


def _as_reader(args: list, run_dir: Path, cwd: Path) -> subprocess.CompletedProcess:
    """`python ARGS` by a user who may read `run_dir` but not write it: as root, in a
    mount namespace of its own where `run_dir` is mounted read-only on itself."""
    cmd = [sys.executable, *map(str, args)]
    if os.geteuid() == 0:
        if shutil.which("unshare") is None:
            pytest.skip("root without util-linux's unshare: no read-only mount to test with")
        cmd = ["unshare", "--mount", "sh", "-c", 'mount --bind -o ro "$0" "$0" && exec "$@"', str(run_dir), *cmd]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, timeout=600)
    if p.returncode and p.stderr.startswith(("unshare:", "mount:")):
        pytest.skip(f"no read-only mount to test with: {p.stderr.strip()}")
    return p


def test_resume_of_a_run_directory_that_is_not_writable_is_one_sentence(read_only):
    run_dir, out, ran = read_only
    p = ran["resume"]
    assert p["code"] == 2 and "Traceback" not in p["stderr"], p["stderr"]
    assert p["stderr"].strip() == p["stderr"].strip().splitlines()[-1]  # one line
    assert f"{run_dir} is not writable" in p["stderr"] and "copy it" in p["stderr"]


def test_a_read_only_run_directory_is_reported_with_out_and_says_so_without(read_only, reported):
    run_dir, out, ran = read_only
    p = ran["report"]
    assert p["code"] == 2 and "Traceback" not in p["stderr"], p["stderr"]
    assert f"{run_dir} is not writable" in p["stderr"] and "--out" in p["stderr"]
    assert ran["report --out"]["code"] == 0, ran["report --out"]["stderr"]
    assert _report_files(out / "report", run_dir) == _report_files(reported)


def test_a_read_only_run_directory_is_rescored_with_out_and_says_so_without(read_only):
    run_dir, out, ran = read_only
    p = ran["evaluate"]
    assert p["code"] == 2 and "Traceback" not in p["stderr"], p["stderr"]
    assert f"{run_dir} is not writable" in p["stderr"] and "--out" in p["stderr"]
    assert ran["evaluate --out"]["code"] == 0, ran["evaluate --out"]["stderr"]
    assert len(pd.read_csv(out / "rescored.csv")) == 8  # the smoke config's runs


def test_a_rescoring_the_file_system_refuses_is_one_sentence(reported, tmp_path, capsys):
    from vbdsqn_jax import evaluate

    run_dir = _copy(reported, tmp_path / "run")
    with file_size_limit(64):  # rescored.csv is larger
        code = evaluate.main([str(run_dir), "--episodes", "2"])
    line = _last_line(capsys.readouterr().err)
    assert code == EXIT_WRITE_FAILED
    assert line.startswith(f"error: cannot write {run_dir / 'rescored.csv'} (File too large)"), line
    assert not (run_dir / "rescored.csv").exists() and not _leftovers(run_dir)


def test_compare_reads_a_read_only_run_directory(read_only):
    run_dir, out, ran = read_only
    assert ran["compare"]["code"] == 0, ran["compare"]["stderr"]


# -- what a resume and a sweep say before they train -----------------------------------


def test_resume_names_the_keys_that_differ_from_the_checkpoint(stopped, tmp_path, capsys):
    run_dir = _copy(stopped, tmp_path / "run")
    cfg = run_dir / "config.yaml"
    cfg.write_text(cfg.read_text().replace("- 32\n- 32\n", "- 16\n- 16\n"))
    code, err = run_cli(["--resume", run_dir], capsys)
    line = _last_line(err)
    assert code == 2
    assert "`hidden` is [16, 16] in config.yaml but the checkpoint was trained with [32, 32]" in line, line


def test_a_sweep_that_cannot_fit_on_the_disk_is_refused_before_it_trains(tmp_path, capsys, monkeypatch):
    from vbdsqn_jax import plan

    monkeypatch.setattr(plan, "free_disk", lambda path: 100_000)
    out = tmp_path / "run"
    code, err = run_cli([SMOKE, "--out", out], capsys)
    assert code == 2 and "Traceback" not in err
    assert "only 97.7 KiB is free" in err and "--force" in err and not out.exists()


def test_dry_run_gives_the_run_directorys_size(capsys):
    import vbdsqn_jax.sweep as sweep

    assert sweep.main([str(SMOKE), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "disk: about " in out and "per 1,000 training episodes per run" in out and "free)" in out


# -- the native LunarLander library's first-use build -----------------------------------

from test_package import source_copy  # noqa: E402


def test_a_source_checkout_that_cannot_be_written_is_one_sentence(tmp_path):
    """A source checkout without its library whose package directory refuses writes (a
    read-only mount; for a user other than root, no write permission): the library
    cannot be built in place, which is one sentence, and nothing is written."""
    src = source_copy(tmp_path, with_library=False)
    lunar = src / "vbdsqn_jax" / "envs" / "lunar_lander"
    before = sorted(lunar.iterdir())
    cmd = [sys.executable, "-c", "from vbdsqn_jax.envs.lunar_lander import native; print(native.unavailable_reason())"]
    if os.geteuid() == 0:
        if shutil.which("unshare") is None:
            pytest.skip("root without util-linux's unshare: no read-only mount to test with")
        cmd = ["unshare", "--mount", "sh", "-c", 'mount --bind -o ro "$0" "$0" && exec "$@"', str(lunar), *cmd]
        reason = "Read-only file system"
    else:
        lunar.chmod(0o555)
        reason = "Permission denied"
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=300,
                       env={**os.environ, "PYTHONPATH": pythonpath(src), "PYTHONDONTWRITEBYTECODE": "1"})
    if p.returncode and p.stderr.startswith(("unshare:", "mount:")):
        pytest.skip(f"no read-only mount to test with: {p.stderr.strip()}")
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == (f"the native library must be rebuilt from the sources beside it, but {lunar} cannot be "
                                f"written ({reason}); make it writable, or install the package (pip install .), "
                                "which builds the library")
    lunar.chmod(0o755)
    assert sorted(lunar.iterdir()) == before


def test_compare_s_out_refused_is_one_sentence_after_the_tables(reference, tmp_path, capsys):
    from vbdsqn_jax.report import compare

    out = tmp_path / "no_such_dir" / "compare.md"
    assert compare.main([str(reference), str(reference), "--out", str(out)]) == EXIT_WRITE_FAILED
    captured = capsys.readouterr()
    assert "| " in captured.out  # the tables were printed first
    assert _last_line(captured.err) == f"error: cannot write {out} (No such file or directory); the tables above are complete"
