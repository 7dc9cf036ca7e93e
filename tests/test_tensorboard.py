"""TensorBoard curves of a sweep: the event files hold the run directory's tables
point for point, a resumed sweep continues them with no point twice (also after a
crash between the curves and the checkpoint), and a real TensorBoard server serves
them over its HTTP data API."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from vbdsqn_jax.rundir import RunDir
from vbdsqn_jax.runs import run_specs
from vbdsqn_jax.tensorboard import DIR, SCORE_TAG, config_name, run_name

pytest.importorskip("tensorboard")
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402
from tensorboardX.proto import plugin_hparams_pb2  # noqa: E402

from smoke_runs import QUIET  # noqa: E402
from vbdsqn_jax.sweep import main  # noqa: E402

TIMED = {"charts/SPS"}  # wall-clock values: their steps are compared, not their values


def read(run_dir: Path, name: str) -> EventAccumulator:
    acc = EventAccumulator(str(Path(run_dir) / DIR / name), size_guidance={"scalars": 0, "tensors": 0})
    acc.Reload()
    return acc


def curves(run_dir: Path) -> dict[str, dict[str, list[tuple[int, float]]]]:
    """Every TensorBoard run of a run directory: tag -> [(step, value)] in file order."""
    root = Path(run_dir) / DIR
    names = sorted({p.parent.relative_to(root).as_posix() for p in root.rglob("events.out.tfevents.*")})
    out = {}
    for name in names:
        acc = read(run_dir, "" if name == "." else name)
        out[name] = {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
    return out


def assert_same_curves(a: Path, b: Path) -> None:
    ca, cb = curves(a), curves(b)
    assert ca.keys() == cb.keys()
    for name in ca:
        assert ca[name].keys() == cb[name].keys(), name
        for tag, points in ca[name].items():
            other = cb[name][tag]
            if tag in TIMED:
                assert [s for s, _ in points] == [s for s, _ in other], (name, tag)
            else:
                assert points == other, (name, tag)
            steps = [s for s, _ in points]
            assert steps == sorted(steps) and len(set(steps)) == len(steps), (name, tag)  # no point twice


def f32(values) -> list[float]:
    return [float(v) for v in np.asarray(values, dtype=np.float32)]


def test_curves_are_the_tables_point_for_point(reference):
    tables = RunDir(reference).tables()
    specs = run_specs(tables.config)
    got = curves(reference)
    assert set(got) == {run_name(s) for s in specs} | {f"mean/{config_name(s)}" for s in specs} | {"."}
    for spec in specs:
        c = got[run_name(spec)]
        ev = tables.evaluations[tables.evaluations["run"] == spec.index]
        assert {f"eval/{s}/return" for s in ev["schedule"]} <= c.keys()
        for schedule, rows in ev.groupby("schedule"):
            assert c[f"eval/{schedule}/return"] == list(zip(rows["env_step"], f32(rows["eval_return"])))
            assert c[f"eval/{schedule}/return_std"] == list(zip(rows["env_step"], f32(rows["eval_std"])))
        ep = tables.episodes[tables.episodes["run"] == spec.index]
        assert len(ep) > 10
        assert c["charts/episodic_return"] == list(zip(ep["end_step"], f32(ep["return"])))
        assert c["charts/episodic_length"] == list(zip(ep["end_step"], f32(ep["length"])))
        d = tables.diagnostics[tables.diagnostics["run"] == spec.index]
        assert c["losses/td_loss"] == list(zip(d["env_step"], f32(d["loss"])))
        assert c["losses/q_values"] == list(zip(d["env_step"], f32(d["q"])))
        assert ("losses/beta" in c) == (spec.algorithm == "vbdsqn")  # β of the paper's target
        if spec.algorithm == "vbdsqn":
            assert c["losses/beta"] == list(zip(d["env_step"], f32(d["beta"])))
            assert all(0 <= b <= 1 for _, b in c["losses/beta"]) and any(b > 0 for _, b in c["losses/beta"])
        eps = [e for _, e in c["charts/epsilon"]]
        assert eps == sorted(eps, reverse=True) and eps[-1] == pytest.approx(tables.config.eps_end)
        assert [s for s, _ in c["charts/SPS"]] == list(d["env_step"]) and all(v > 0 for _, v in c["charts/SPS"])
        assert len(c[SCORE_TAG]) == 1  # the HParams metric, written once the run ended
    # One curve per configuration: mean and mean ± std over its seeds at each point.
    ev = tables.evaluations[tables.evaluations["schedule"] == "episode"]
    for name in {config_name(s) for s in specs}:
        mine = ev[[config_name(specs[r]) == name for r in ev["run"]]]
        seeds = mine["run"].nunique()
        mine = mine[mine.groupby("episode")["run"].transform("size") == seeds]  # the points every seed reached
        assert len(mine) >= 2 * seeds
        per_point = mine.groupby("episode")["eval_return"]
        mean = got[f"mean/{name}"]["eval_over_seeds/episode/return_mean"]
        assert [s for s, _ in mean] == list(per_point.mean().index)
        np.testing.assert_allclose([v for _, v in mean], per_point.mean().to_numpy(), rtol=1e-6)
        upper = got[f"mean/{name}"]["eval_over_seeds/episode/return_upper"]
        np.testing.assert_allclose([v for _, v in upper], (per_point.mean() + per_point.std(ddof=0)).to_numpy(), rtol=1e-5)


def test_every_run_s_hyperparameters_are_grouped_by_configuration(reference):
    config = RunDir(reference).config()
    for spec in run_specs(config):
        content = read(reference, run_name(spec)).PluginTagToContent("hparams")["_hparams_/session_start_info"]
        info = plugin_hparams_pb2.HParamsPluginData.FromString(content).session_start_info
        assert info.group_name == config_name(spec)  # the seeds of one configuration sit together
        assert info.hparams["algorithm"].string_value == spec.algorithm
        assert info.hparams["seed"].number_value == spec.seed
    experiment = read(reference, "").PluginTagToContent("hparams")["_hparams_/experiment"]
    metrics = plugin_hparams_pb2.HParamsPluginData.FromString(experiment).experiment.metric_infos
    assert [m.name.tag for m in metrics] == [SCORE_TAG]


@pytest.mark.parametrize("crash", [False, True])
def test_a_resumed_sweep_continues_the_curves_with_no_point_twice(stopped, reference, tmp_path, crash):
    """A stopped sweep, resumed, has the uninterrupted run's curves. crash: the sweep
    died after writing a chunk's curves but before its checkpoint (the previous
    checkpoint is the newest): the resume cuts the curves back to that checkpoint."""
    run_dir = tmp_path / "run"
    shutil.copytree(stopped, run_dir)
    if crash:
        (run_dir / "checkpoint.npz").unlink()
        (run_dir / "checkpoint.prev.npz").rename(run_dir / "checkpoint.npz")
    assert main(["--resume", str(run_dir), *QUIET]) == 0
    assert_same_curves(reference, run_dir)
    assert len(list((run_dir / DIR).glob("dqn_seed0/events.out.tfevents.*"))) == 2  # one file per sitting


def test_curves_of_a_run_directory_from_before_them_are_rebuilt_on_resume(stopped, reference, tmp_path):
    """No curves (or no record of their sizes): the resume writes them from the records,
    every point but the SPS of the chunks before it."""
    run_dir = tmp_path / "run"
    shutil.copytree(stopped, run_dir)
    shutil.rmtree(run_dir / DIR)
    assert main(["--resume", str(run_dir), *QUIET]) == 0
    ours, theirs = curves(run_dir), curves(reference)
    for name in theirs:
        for tag, points in theirs[name].items():
            if tag not in TIMED:
                assert ours[name][tag] == points, (name, tag)


def test_no_tensorboard_writes_none(tmp_path):
    from smoke_runs import SMOKE

    run_dir = tmp_path / "run"
    assert main([str(SMOKE), "--set", "total_steps=200", "--out", str(run_dir), "--no-tensorboard", *QUIET]) == 0
    assert not (run_dir / DIR).exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str):
    with urllib.request.urlopen(url, timeout=10) as response:
        return json.loads(response.read())


def test_a_tensorboard_server_serves_every_run_and_its_curves(reference):
    """`tensorboard --logdir RUN_DIR/tensorboard`, as docs/sweep.md says, answers its
    HTTP data API with every run and the evaluation curve of the tables."""
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-c", "from tensorboard.main import run_main; run_main()",
                             "--logdir", str(reference / DIR), "--host", "127.0.0.1", "--port", str(port),
                             "--reload_interval", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    base = f"http://127.0.0.1:{port}"
    specs = run_specs(RunDir(reference).config())
    name = run_name(specs[-1])
    try:
        deadline, runs = time.monotonic() + 120, []
        while time.monotonic() < deadline:
            try:
                runs = _get(f"{base}/data/runs")
                if name in runs and len(runs) >= len(specs):
                    break
            except OSError:
                pass
            assert proc.poll() is None, proc.communicate()[1][-2000:]
            time.sleep(0.5)
        assert {run_name(s) for s in specs} <= set(runs), runs
        query = urllib.parse.urlencode({"run": name, "tag": "eval/episode/return"})
        series = _get(f"{base}/data/plugin/scalars/scalars?{query}")
        ev = RunDir(reference).tables().evaluations
        rows = ev[(ev["run"] == specs[-1].index) & (ev["schedule"] == "episode")]
        assert [(step, value) for _, step, value in series] == list(zip(rows["env_step"], f32(rows["eval_return"])))
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_the_disk_estimate_counts_every_event_the_curves_hold(reference):
    """`--dry-run`'s disk estimate counts one event per training episode, evaluation
    point and chunk of every run at `tensorboard.event_bytes`: no event in the files is
    larger than its estimate (steps up to 1M), and the files are no larger in all."""
    import struct

    from tensorboardX.proto import event_pb2

    from vbdsqn_jax import tensorboard as tb
    from vbdsqn_jax.experiment import Experiment
    from vbdsqn_jax.plan import estimate_disk

    budget = {tuple(tb.EPISODE_TAGS): tb.event_bytes(tb.EPISODE_TAGS)}
    seen, total = 0, 0
    for path in (reference / DIR).rglob("events.out.tfevents.*"):
        data = path.read_bytes()
        total += len(data)
        at = 0
        while at < len(data):
            (length,) = struct.unpack("<Q", data[at:at + 8])
            event = event_pb2.Event.FromString(data[at + 12:at + 12 + length])
            tags = tuple(v.tag for v in event.summary.value)
            if tags in budget:
                assert length + 16 <= budget[tags]
                seen += 1
            at += length + 16
    tables = RunDir(reference).tables()
    assert seen == len(tables.episodes)
    experiment = Experiment(tables.config)
    episodes = int(tables.episodes.groupby("run").size().max())
    assert total <= estimate_disk(experiment).at(episodes)
