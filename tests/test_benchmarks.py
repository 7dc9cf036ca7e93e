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


def _loop_profile():
    import importlib.util

    spec = importlib.util.spec_from_file_location("loop_profile", ROOT / "benchmarks" / "loop_profile.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_loop_profile_records_a_test_and_sums_its_kinds(tmp_path, monkeypatch):
    """The test-loop profiler (benchmarks/loop_profile.py): one recorded test, with the
    compile events and report time that happened during it and none from before."""
    lp = _loop_profile()
    monkeypatch.setenv("LOOP_PROFILE_DIR", str(tmp_path))
    monkeypatch.setenv("PYTEST_XDIST_WORKER", "gw7")
    lp._listener("/jax/core/compile/backend_compile_duration", 9.0, fun_name="jit(before)")
    before = lp._snapshot()
    lp._listener("/jax/core/compile/backend_compile_duration", 1.5, fun_name="jit(run_chunk)")
    lp._listener("/jax/core/compile/backend_compile_duration", 0.5, fun_name="jit(run_chunk)")
    lp._listener("/jax/core/compile/jaxpr_trace_duration", 0.25)
    lp._reports.append(2.0)
    sum(i * i for i in range(200_000))  # some CPU time of this process
    lp._record(type("Item", (), {"nodeid": "tests/test_x.py::test_y"})(), before)
    rows = lp.load(tmp_path)
    assert [(r["test"], r["worker"]) for r in rows] == [("tests/test_x.py::test_y", "gw7")]
    assert rows[0]["xla_compile"] == 2.0 and rows[0]["tracing"] == 0.25 and rows[0]["reports"] == [2.0]
    assert rows[0]["cpu_own"] > 0 and rows[0]["cpu_children"] == 0
    s = lp.summarize(rows * 2, top=5)
    assert s["tests"] == 2 and s["programs_compiled"] == 4
    assert s["by_program"] == [{"program": "jit(run_chunk)", "compiles": 4, "seconds": 4.0, "mean_s": 1.0}]
    assert s["by_module"][0]["module"] == "tests/test_x.py" and s["by_module"][0]["reports_s"] == 4.0
    kinds = {k["what"]: k["seconds"] for k in s["by_kind"]}
    assert kinds["XLA backend compile (wall)"] == 4.0 and kinds["write_report (CPU)"] == 4.0
