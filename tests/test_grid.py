"""Sensitivity grids: `grid` in a config, the runs axis it makes, and its tables."""

from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest
import yaml
from test_train import TINY, run_all

from vbdsqn_jax import Config, run_experiment
from vbdsqn_jax.config import GRID_KEYS, ConfigError, from_dict, load
from vbdsqn_jax.experiment import Experiment
from vbdsqn_jax.runs import HParams, make_hparams, run_specs

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
SMALL = dict(env="CartPole-v1", algorithms=("dqn", "vbdsqn"), seeds=2, total_steps=300, chunk_steps=100,
             hidden=(12, 12), buffer_size=256, batch_size=8, learning_starts=50, target_period=20,
             eval_every_episodes=5, eval_episodes=2, eval_slots=4)


def test_every_grid_key_changes_a_traced_hparams_leaf():
    """A grid key is traced: a new value changes a leaf of HParams (fixed_beta through
    the mix's β, eps_decay_steps through ε's decay), never the program."""
    base = Config(**{**SMALL, "algorithms": ("mix",)})
    before = make_hparams(base, run_specs(base))
    for key in GRID_KEYS:
        value = getattr(base, key) if getattr(base, key) is not None else base.decay_steps
        other = value * 2 if key in ("target_period", "eps_decay_steps") else (value / 2 if value else 0.1)
        c = base.replace(grid=((key, (value, other)),))
        hp = make_hparams(c, run_specs(c))
        changed = [f.name for f in HParams.__dataclass_fields__.values()
                   if not np.array_equal(np.asarray(getattr(hp, f.name))[:2], np.asarray(getattr(before, f.name))[:2])
                   or not np.array_equal(np.asarray(getattr(hp, f.name))[2:], np.asarray(getattr(before, f.name))[:2])]
        assert changed, key
        assert Experiment(c).program == Experiment(base).program  # the same compiled program


@pytest.mark.parametrize("grid, words", [
    ({"hidden": [[8], [16]]}, "`grid` cannot vary `hidden`: it shapes the compiled program"),
    ({"batch_size": [8, 16]}, "`grid` cannot vary `batch_size`: it shapes the compiled program"),
    ({"learning_starts": [10, 20]}, "it is the step budget every run of a program shares"),
    ({"tau": [1, 2]}, "τ has its own axis: list its values in `tau_sweep`"),
    ({"eval_every_episodes": [5, 10]}, "every grid point is evaluated on the same schedule"),
    ({"lerning_rate": [1e-3]}, "unknown key `lerning_rate`; did you mean `lr`?"),
    ({"lr": [1e-4, -1.0]}, "in `grid`, `lr` is -1.0, but it must be a positive number."),
    ({"lr": []}, "`grid` gives `lr` no values"),
    ({"gamma": [0.9, 0.9]}, "lists a value of `gamma` twice"),
    ([1e-4], "`grid` must map keys to lists of values"),
])
def test_a_grid_key_that_cannot_vary_is_refused_in_one_sentence(grid, words):
    with pytest.raises(ConfigError) as err:
        from_dict({"grid": grid})
    assert words in str(err.value) and str(err.value).count("\n") == 0


def test_the_grid_makes_one_runs_axis_of_every_point():
    c = from_dict({**SMALL, "tau_sweep": [1.0], "grid": {"lr": [1e-4, 3e-4], "target_period": [100, 300]}})
    specs = run_specs(c)
    # dqn × 4 points × 2 seeds + vbdsqn × 2 τ × 4 points × 2 seeds
    assert len(specs) == 8 + 16 and len(c.grid_points) == 4
    assert [s.point for s in specs[:4]] == [(("lr", 1e-4), ("target_period", 100))] * 2 + [
        (("lr", 1e-4), ("target_period", 300))] * 2
    hp = make_hparams(c, specs)
    assert np.allclose(np.asarray(hp.lr)[:8], [1e-4] * 4 + [3e-4] * 4)
    np.testing.assert_array_equal(np.asarray(hp.target_period)[:8], [100, 100, 300, 300] * 2)
    assert len({s.key for s in specs}) == len(specs)
    # No grid: one empty point, and the runs axis of before.
    assert [s.point for s in run_specs(Config(**SMALL))] == [()] * 4


def test_a_grid_round_trips_through_yaml_and_set(tmp_path):
    c = from_dict({"grid": {"lr": [1e-4, 3e-4], "target_period": [100, 300]}})
    assert c.to_dict()["grid"] == {"lr": [1e-4, 3e-4], "target_period": [100, 300]}
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(c.to_dict()))
    assert load(path) == c
    assert load(CONFIGS / "smoke.yaml", ["grid={gamma: [0.9, 0.99]}"]).grid == (("gamma", (0.9, 0.99)),)
    assert isinstance(load(path).grid[1][1][0], int)  # target_period stays an integer


def test_the_tables_name_every_runs_grid_point():
    # 3 algorithms x 2 points x 1 seed at TINY's shape: tiny()'s 6 runs, its program.
    c = Config(**{**TINY, "algorithms": ("dqn", "dsn", "vbdsqn"), "seeds": 1}, grid=(("lr", (1e-4, 1e-3)),))
    assert len(run_specs(c)) == len(run_specs(Config(**TINY)))
    results = run_experiment(c, progress=False)
    for table in (results.evaluations(), results.episodes(), results.diagnostics()):
        assert "lr" in table.columns
        assert set(np.round(table["lr"], 12)) == {1e-4, 1e-3}
        per_run = table.groupby("run")["lr"].nunique()
        assert (per_run == 1).all()


@pytest.mark.optimized
@pytest.mark.slow
@pytest.mark.xdist_group("cartpole-config-shape")  # test_bits[cartpole]'s programs: 9 runs and 1 (2 rows)
def test_a_run_inside_a_grid_equals_the_same_run_alone_at_the_shipped_shape():
    """On one device, the run (VBDSQN, lr 3e-4, seed 0) of a learning-rate grid has the
    bits of the same run in a config that sets lr 3e-4 alone, at configs/cartpole.yaml's
    network, batch and buffer: a grid value is a traced number, not another program."""
    shipped = load(CONFIGS / "cartpole.yaml")
    base = shipped.replace(total_steps=1500, learning_starts=500, chunk_steps=750, eval_every_episodes=10,
                           eval_episodes=2, eval_slots=16, episode_slots=400, tau_sweep=(), devices=1, seeds=1)
    grid = base.replace(grid=(("lr", (1e-4, 3e-4, 1e-3)),))
    alone = base.replace(lr=3e-4, algorithms=("vbdsqn",))
    s_grid, c_grid = run_all(Experiment(grid))
    s_one, c_one = run_all(Experiment(alone))
    specs = run_specs(grid)
    assert len(specs) == 9 and len(run_specs(alone)) == 1  # 3 lr x 3 algorithms; the run alone
    for j, spec in enumerate(run_specs(alone)):
        i = next(s.index for s in specs if (s.algorithm, s.seed, s.point) == (spec.algorithm, spec.seed, (("lr", 3e-4),)))
        for a, b in zip(jax.tree.leaves(s_grid.params), jax.tree.leaves(s_one.params), strict=True):
            np.testing.assert_array_equal(np.asarray(a)[i], np.asarray(b)[j])
        for ca, co in zip(c_grid, c_one, strict=True):
            for table in ("evaluations", "episodes", "updates"):
                for a, b in zip(jax.tree.leaves(getattr(ca, table)), jax.tree.leaves(getattr(co, table)), strict=True):
                    np.testing.assert_array_equal(np.asarray(a)[i], np.asarray(b)[j])


# The grid sweep the three tests below share: smoke.yaml over 2 learning rates, 2 seeds
# (16 runs), 300 steps (chunks of 200 and 100), with its report. One program serves
# every sweep of them (total_steps, seeds' values and the grid's values are traced).
GRID_SWEEP = [str(CONFIGS / "smoke.yaml"), "--set", "grid={lr: [0.0001, 0.001]}", "total_steps=300"]


@pytest.fixture(scope="module")
def grid_full(tmp_path_factory) -> Path:
    from vbdsqn_jax.sweep import main

    out = tmp_path_factory.mktemp("grid") / "full"
    assert main([*GRID_SWEEP, "seeds=2", "--out", str(out), "--no-progress"]) == 0
    return out


def test_a_grid_sweep_writes_its_point_columns_and_its_report_names_the_point(grid_full, capsys):
    from vbdsqn_jax.rundir import RunDir
    from vbdsqn_jax.sweep import main

    out = grid_full
    tables = RunDir(out).tables()
    assert tables.config.grid == (("lr", (1e-4, 1e-3)),)
    assert set(tables.evaluations["lr"]) == {1e-4, 1e-3}
    report = (out / "report.md").read_text()
    assert "**Grid**: lr ∈ {0.0001, 0.001} (2 points" in report and "shows the point lr = 0.0001" in report
    assert main([str(CONFIGS / "smoke.yaml"), "--set", "grid={gamma: [0.9, 0.99]}", "--dry-run"]) == 0
    assert "× 2 gamma values (0.9, 0.99)" in capsys.readouterr().out


def test_grid_seed_shards_merge_into_the_grid(grid_full, tmp_path):
    from vbdsqn_jax.merge import merge
    from vbdsqn_jax.rundir import RunDir
    from vbdsqn_jax.sweep import main

    for first in (0, 1):
        assert main([*GRID_SWEEP, "seeds=1", f"first_seed={first}", "--out", str(tmp_path / f"s{first}"),
                     "--no-progress", "--no-report"]) == 0
    merged = RunDir(merge(tmp_path / "merged", [tmp_path / "s0", tmp_path / "s1"], write_report=False)).tables()
    full = RunDir(grid_full).tables()
    pd.testing.assert_frame_equal(merged.evaluations, full.evaluations)


def test_a_grid_sweep_resumes_bit_identically(grid_full, tmp_path):
    from test_sweep import assert_same_tables

    from vbdsqn_jax.sweep import main

    stopped = tmp_path / "stopped"
    assert main([*GRID_SWEEP, "seeds=2", "--out", str(stopped), "--no-progress", "--no-report",
                 "--stop-after-chunks", "1"]) == 130
    assert main(["--resume", str(stopped), "--no-progress", "--no-report"]) == 0
    assert_same_tables(grid_full, stopped)
