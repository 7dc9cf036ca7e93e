"""Stop signals at any moment of a sweep's start-up: SIGTERM and SIGUSR1 exit 75,
SIGINT 130, each with one line saying whether there is anything to resume, never the
default action's silent death (143) or a traceback; a resumed run's checkpoint stays as
it was. (The chunk loop's handling, finish the chunk, checkpoint, exit, is tested in
test_sweep.py; here a late signal may land there too, which is also a valid answer.)"""

from __future__ import annotations

import re
import shutil
import signal
import time
from pathlib import Path

import pytest

from smoke_runs import SMOKE
from test_sweep import sweep_process

LONG = ["--set", "total_steps=200000"]  # so that a signal after the start-up lands in the chunk loop


def _answers(run_dir, resumed: bool) -> list[str]:
    resume = re.escape(f"python -m vbdsqn_jax.sweep --resume {run_dir}")
    began = "this sitting trained" if resumed else "training began"
    return [
        r"^SIG\w+: stopped before training began; nothing to resume: run the same command again$",
        rf"^SIG\w+: stopped before {began}; continue with: {resume}$",
        rf"^stopped at env step \d+ of \d+; continue with: {resume}$",  # the chunk loop had taken over
    ]


def _handles(pid: int, sig: int) -> bool:
    """Whether process `pid` has a handler for `sig` (its SigCgt mask in /proc)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:  # it exited
        return True
    caught = int(next(ln for ln in status.splitlines() if ln.startswith("SigCgt:")).split()[1], 16)
    return bool(caught >> (sig - 1) & 1)


def _stop_at(args, delay: float, sig: int) -> tuple[int, str]:
    """`delay` seconds after the command's first instruction, which takes the stop
    signals over. (Before it the interpreter is starting, and a signal has its default
    action: on a loaded machine that window alone can be longer than 50 ms.)"""
    proc = sweep_process(*args)
    if Path("/proc/self/status").is_file():
        deadline = time.monotonic() + 60
        while proc.poll() is None and not _handles(proc.pid, sig) and time.monotonic() < deadline:
            time.sleep(0.001)
    time.sleep(delay)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=300)
    return proc.returncode, err


def _check(code: int, err: str, sig: int, run_dir, resumed: bool) -> str:
    assert code == (130 if sig == signal.SIGINT else 75), err[-3000:]
    assert "Traceback" not in err and "Exception ignored" not in err, err[-3000:]
    last = err.strip().splitlines()[-1]
    assert any(re.match(p, last) for p in _answers(run_dir, resumed)), last
    return last


FAST = [(0.05, signal.SIGTERM), (1.5, signal.SIGTERM)]
SLOW = [(d, s) for d in (0.3, 0.8, 3.0, 6.0) for s in (signal.SIGTERM, signal.SIGUSR1)] + [(1.0, signal.SIGINT)]


@pytest.mark.parametrize("delay,sig", FAST + [pytest.param(d, s, marks=pytest.mark.slow) for d, s in SLOW])
def test_a_signal_during_a_new_sweep_s_start_up(tmp_path, delay, sig):
    run_dir = tmp_path / "run"
    code, err = _stop_at([SMOKE, *LONG, "--out", run_dir, "--no-report"], delay, sig)
    last = _check(code, err, sig, run_dir, resumed=False)
    if "nothing to resume" in last:
        assert not (run_dir / "checkpoint.npz").exists()


@pytest.mark.parametrize("delay,sig", [(0.05, signal.SIGTERM), pytest.param(1.0, signal.SIGTERM, marks=pytest.mark.slow),
                                       pytest.param(2.5, signal.SIGUSR1, marks=pytest.mark.slow),
                                       pytest.param(2.0, signal.SIGINT, marks=pytest.mark.slow)])
def test_a_signal_during_a_resume_s_start_up(stopped, tmp_path, delay, sig):
    """While a resumed run loads, restores and compiles: its checkpoint stays as it was."""
    run_dir = tmp_path / "run"
    shutil.copytree(stopped, run_dir)
    before = (run_dir / "checkpoint.npz").read_bytes()
    code, err = _stop_at(["--resume", run_dir], delay, sig)
    last = _check(code, err, sig, run_dir, resumed=True)
    assert "nothing to resume" not in last
    if "stopped before" in last:
        assert (run_dir / "checkpoint.npz").read_bytes() == before
