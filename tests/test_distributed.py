"""`--distributed`: the runs axis over the devices of several processes
(`jax.distributed`), here two local CPU processes with one device each, must give the
bits of one process with two devices, and end as one when one process fails."""

import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import pytest

from vbdsqn_jax import checkpoint

from smoke_runs import MANY_CHUNKS, ROOT, SMOKE
from test_sweep import assert_same_tables, status

# MANY_CHUNKS, the smoke runs' 15 chunks of 40 steps: a failure injected after the 4th
# lands mid-run (a chunk of a distributed sweep costs ~0.2 s: its collectives and two
# checkpoints).


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(args, processes=2, per_process=None):
    """The sweep in `processes` local processes sharing a coordinator (per_process:
    each one's own extra arguments)."""
    port = _free_port()
    procs = []
    for i in range(processes):
        own = per_process[i] if per_process else []
        env = dict(os.environ, JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES=str(processes),
                   JAX_PROCESS_ID=str(i))
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "vbdsqn_jax.sweep", *map(str, args), "--distributed", "--no-progress", "--no-report",
             *own],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        ))
    return procs


def finish(procs, timeout=240):
    for p in procs:
        _, err = p.communicate(timeout=timeout)
        assert p.returncode == 0, err[-2000:]


@pytest.mark.optimized
def test_two_processes_give_the_bits_of_one_process_with_two_devices(tmp_path, optimized_reference):
    """In the code users run (XLA's full optimisation): the one-process run is
    conftest's `optimized_reference`. The other tests here compare a distributed run
    with conftest's `reference`, at the quick level: their claims are about failures
    and resuming, and this one makes the bits' claim."""
    run_dir = tmp_path / "run"
    finish(start([SMOKE, "--set", *MANY_CHUNKS, "--out", run_dir]))
    assert_same_tables(optimized_reference, run_dir)  # evaluations, episodes, diagnostics
    assert (run_dir / "checkpoint.p0.npz").is_file() and (run_dir / "checkpoint.p1.npz").is_file()
    assert not (run_dir / "checkpoint.npz").exists()
    assert _same_npz(run_dir / "policies.npz", optimized_reference / "policies.npz")


def _same_npz(a, b) -> bool:
    import numpy as np

    x, y = np.load(a), np.load(b)
    return sorted(x.files) == sorted(y.files) and all(np.array_equal(x[k], y[k]) for k in x.files)


# How long each kind of failure in process 1 may take to end process 0 (seconds after
# it): the failures a process announces are read within a second or two; a process
# killed without a word is declared gone after cohort.SILENCE seconds of silence.
FAILURES = {"write": (74, 20), "exception": (1, 20), "sigterm": (75, 30), "sigkill": (75, 30 + 20)}


@pytest.mark.parametrize("kind", list(FAILURES))
def test_a_failing_process_ends_every_process_and_resume_is_bit_identical(tmp_path, reference, kind):
    """One process fails (a refused write, an exception, SIGTERM to it alone, SIGKILL)
    once both have checkpointed: every process ends within the stated bound, with the
    exit code of the failure (75 to requeue) and a sentence naming process 1; the run
    then resumes to the bits of an uninterrupted one."""
    import resource

    from vbdsqn_jax import cohort

    assert FAILURES["sigkill"][1] > cohort.SILENCE
    code, bound = FAILURES[kind]
    run_dir = tmp_path / "run"
    extra = [["--raise-after-chunks", "6"] if kind == "exception" and i == 1 else [] for i in range(2)]
    procs = start([SMOKE, "--set", *MANY_CHUNKS, "--out", run_dir], per_process=extra)
    deadline = time.time() + 180
    while status(run_dir).get("chunks", 0) < 4:
        assert time.time() < deadline and all(p.poll() is None for p in procs), "the run made no progress"
        time.sleep(0.01)
    injected = time.monotonic()
    if kind == "write":  # process 1's next checkpoint is refused (EFBIG)
        size = (run_dir / "checkpoint.p1.npz").stat().st_size
        resource.prlimit(procs[1].pid, resource.RLIMIT_FSIZE, (size // 2, resource.RLIM_INFINITY))
    elif kind == "sigterm":
        procs[1].send_signal(signal.SIGTERM)
    elif kind == "sigkill":
        procs[1].send_signal(signal.SIGKILL)
    errs = []
    for p in procs:
        errs.append(p.communicate(timeout=bound + 60)[1])
    took = time.monotonic() - injected
    assert took < bound, (kind, took)
    codes = [p.returncode for p in procs]
    assert codes == ([code, -signal.SIGKILL] if kind == "sigkill" else [code, code]), (codes, errs)
    said = errs[0].strip().splitlines()[-1]
    if kind == "sigterm":  # a stop by agreement: both stop after the same chunk and say how to resume
        assert "process 1 of 2 was asked to stop (SIGTERM or SIGUSR1): every process stops after this chunk" in errs[0]
        assert said.startswith("stopped at env step") and f"--resume {run_dir} --distributed" in said
        assert checkpoint.progress(run_dir / "checkpoint.p0.npz") == checkpoint.progress(run_dir / "checkpoint.p1.npz")
    else:
        why = {"write": ["process 1 of 2 ended with exit 74: cannot write"],
               "exception": ["process 1 of 2 ended with exit 1: RuntimeError: a failure injected"],
               # inside a collective the broken connection says it first; elsewhere the missing heartbeats
               "sigkill": ["the connection to another process broke", "process 1 of 2 has not been heard from for"]}[kind]
        assert any(said.startswith(f"error: {w}") for w in why), said
        assert said.endswith(f"python -m vbdsqn_jax.sweep --resume {run_dir} --distributed continues from it"), said
        assert "Traceback" not in errs[0] and "Stack trace" not in errs[0]
    assert status(run_dir)["complete"] is False
    finish(start(["--resume", run_dir]))
    assert_same_tables(reference, run_dir)


@pytest.mark.parametrize("delay", [0.5, 4.0])
def test_a_signal_to_one_process_during_the_start_up_ends_both(tmp_path, delay):
    """SIGTERM to process 1 while it imports (0.5 s: before it joined the others, so it
    joins them to say so) or while it starts (4 s): both exit 75 within seconds, process
    0 saying why, instead of waiting for JAX's start-up timeout (300 s) and aborting."""
    run_dir = tmp_path / "run"
    procs = start([SMOKE, "--set", *MANY_CHUNKS, "--out", run_dir])
    time.sleep(delay)
    procs[1].send_signal(signal.SIGTERM)
    started = time.monotonic()
    errs = [p.communicate(timeout=120)[1] for p in procs]
    assert time.monotonic() - started < 60
    assert [p.returncode for p in procs] == [75, 75], errs
    said = errs[0].strip().splitlines()[-1]
    assert (said.startswith("error: process 1 of 2 ended with exit 75: it got SIGTERM before training began")
            or said.startswith("stopped at env step")), said  # the chunk loop had begun: a stop by agreement
    assert "Traceback" not in errs[0] + errs[1] and "Check failure" not in errs[0] + errs[1]


def test_processes_resume_at_their_common_chunk(tmp_path, reference):
    # Process 1 was killed before writing its latest checkpoint: it is one chunk behind.
    run_dir = tmp_path / "run"
    procs = start([SMOKE, "--set", *MANY_CHUNKS, "--out", run_dir, "--stop-after-chunks", "3"])
    for p in procs:
        p.communicate(timeout=240)
        assert p.returncode == 130
    behind = run_dir / "checkpoint.p1.npz"
    shutil.copy(checkpoint.previous(behind), behind)
    assert checkpoint.progress(behind) < checkpoint.progress(run_dir / "checkpoint.p0.npz")
    procs = start(["--resume", run_dir])
    finish(procs)
    assert_same_tables(reference, run_dir)


def test_a_distributed_run_resumes_only_with_distributed(tmp_path, capsys):
    from vbdsqn_jax.sweep import main

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.yaml").write_text(SMOKE.read_text())
    (run_dir / "checkpoint.p0.npz").write_bytes(b"")
    (run_dir / "checkpoint.p1.npz").write_bytes(b"")
    assert main(["--resume", str(run_dir), "--no-progress"]) == 2
    assert "--distributed" in capsys.readouterr().err


pytestmark = [pytest.mark.skipif(sys.platform == "win32", reason="fcntl locks and gloo: Linux and macOS"),
              pytest.mark.slow]  # minutes: part of make test-all
