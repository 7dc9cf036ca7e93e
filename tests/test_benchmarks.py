"""The prepared accelerator check (benchmarks/accelerator.py) runs end to end.

It is run where an accelerator is at hand, which is rarely this suite's machine, so it
is kept working here: on the CPU, at a tiny shape, in its own process (it sets the
PRNG lowering process-wide). Speed is not asserted; only that every measurement ran
and was written.
"""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_accelerator_script_measures_and_writes_every_shape(tmp_path):
    out = tmp_path / "accelerator.json"
    done = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "accelerator.py"), "--shapes", "cartpole:1,cartpole:2",
         "--steps", "20", "--matmul", "128", "--out", str(out)],
        capture_output=True, text=True, timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["platform"] == "cpu"
    steps = [m for m in report["measurements"] if m["what"] == "training step"]
    # 1 run is padded to 2 rows (MIN_RUNS_PER_DEVICE): the second shape is the first's
    # program, a hit in the on-disk cache the script inherits (conftest).
    assert [m["runs"] for m in steps] == [1, 2]
    for m in steps:
        assert "error" not in m and "skipped" not in m, m
        assert m["env_steps_per_s"] > 0 and 0 < m["fraction_of_f32"]


def test_accelerator_script_refuses_a_malformed_shape_in_one_sentence(tmp_path):
    done = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "accelerator.py"), "--shapes", "pong:10", "--out", str(tmp_path / "x.json")],
        capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == 2
    assert "pong:10" in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "x.json").exists()
