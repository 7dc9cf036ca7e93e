"""Config loading and validation: every user mistake is one sentence, exit code 2."""

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from vbdsqn_jax import Config, ConfigError, envs
from vbdsqn_jax.config import load, parse_overrides
from vbdsqn_jax.sweep import main

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def write(tmp_path, text: str) -> Path:
    path = tmp_path / "exp.yaml"
    path.write_text(textwrap.dedent(text))
    return path


def cli_error(capsys, argv) -> str:
    """Runs the sweep CLI in-process; asserts exit code 2 and a one-line message."""
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert err.startswith("error: ")
    assert "\n" not in err, err
    assert "Traceback" not in err
    return err


def _needs_registered_env(name: str) -> None:
    env = load_yaml_env(CONFIGS / f"{name}.yaml")
    if env not in envs.names():
        pytest.skip(f"{env} is not registered in this checkout")


def load_yaml_env(path: Path) -> str:
    import yaml

    return yaml.safe_load(path.read_text())["env"]


@pytest.mark.parametrize("name", ["cartpole", "mountaincar", "lunar", "smoke", "quickstart"])
def test_shipped_configs_load(name):
    _needs_registered_env(name)
    config = load(CONFIGS / f"{name}.yaml")
    assert config.name == name
    assert set(config.algorithms) >= {"dqn", "dsn", "vbdsqn"}


@pytest.mark.parametrize("name", ["lunar-10k-episodes", "lunar-10k-fig10", "mountaincar-fig9"])
def test_shipped_reproduction_arms_load(name):
    _needs_registered_env(name.split("-")[0])
    config = load(CONFIGS / f"{name}.yaml")
    assert config.name == name


def test_the_episode_arm_follows_the_step_runs_epsilon():
    # Its seeds replay configs/lunar.yaml's for their first 1M steps: same ε schedule.
    _needs_registered_env("lunar")
    arm, base = load(CONFIGS / "lunar-10k-episodes.yaml"), load(CONFIGS / "lunar.yaml")
    assert arm.total_episodes == 10_000 and arm.decay_steps == base.decay_steps == 1_000_000
    changed = {k for k, v in arm.to_dict().items() if base.to_dict()[k] != v}
    assert changed == {"name", "seeds", "total_steps", "total_episodes", "eps_decay_steps", "tau_sweep"}


def test_the_lunar_tau_sweep_pools_with_the_episode_arm():
    # report.tau pools two directories only if they differ in the run layout alone,
    # and refuses a run found in both.
    from vbdsqn_jax.report.tau import LAYOUT_KEYS

    _needs_registered_env("lunar")
    sweep, arm = load(CONFIGS / "lunar-10k-fig10.yaml"), load(CONFIGS / "lunar-10k-episodes.yaml")
    assert {k for k, v in sweep.to_dict().items() if arm.to_dict()[k] != v} <= LAYOUT_KEYS
    assert sweep.taus == (1.0, 20.0) and arm.taus == (5.0,)


def test_paper_protocol_in_configs():
    _needs_registered_env("lunar")
    cartpole, mountaincar, lunar = (load(CONFIGS / f"{n}.yaml") for n in ("cartpole", "mountaincar", "lunar"))
    assert (cartpole.seeds, cartpole.eval_every_episodes, cartpole.eval_episodes) == (10, 100, 10)
    assert (mountaincar.seeds, mountaincar.eval_every_episodes, mountaincar.eval_episodes) == (10, 100, 20)
    assert (lunar.seeds, lunar.eval_every_episodes, lunar.eval_episodes) == (20, 100, 50)
    # MountainCar's cap is inferred from the paper's Random score of -600.0; the others are the envs'.
    assert (cartpole.episode_cap, mountaincar.episode_cap, lunar.episode_cap) == (None, 600, None)
    for c in (cartpole, mountaincar, lunar):
        assert (c.lr, c.adam_b1, c.max_grad_norm, c.gamma, c.buffer_size, c.target_period, c.tau) == (
            1e-4, 0.95, 10.0, 0.99, 10_000, 300, 5.0
        )
        assert (c.eps_start, c.eps_end, c.decay_steps) == (0.5, 0.01, c.total_steps)
        assert c.hidden == (100, 100)
        assert len(c.taus) >= 3


def test_numbers_written_without_a_dot_are_numbers(tmp_path):
    config = load(write(tmp_path, "lr: 3e-4\ntotal_steps: 2e5\ntau_sweep: [1, 2.5]\n"))
    assert config.lr == 3e-4 and config.total_steps == 200_000 and config.tau_sweep == (1.0, 2.5)


def test_overrides(tmp_path):
    path = write(tmp_path, "seeds: 3\n")
    config = load(path, ["seeds=4", "total_steps=50000", "algorithms=[dqn, vbdsqn]", "tau_sweep=[0.5]"])
    assert (config.seeds, config.total_steps, config.algorithms, config.tau_sweep) == (4, 50_000, ("dqn", "vbdsqn"), (0.5,))
    assert parse_overrides(["hidden=[64, 64]"]) == {"hidden": [64, 64]}


BAD_FILES = {
    "unknown key, closest suggested": ("total_step: 100\n", "unknown key `total_step`; did you mean `total_steps`?"),
    "wrong type": ("seeds: ten\n", "`seeds` must be an integer, not 'ten'"),
    "wrong type in a list": ("hidden: [100, wide]\n", "`hidden[1]` must be an integer"),
    "tau not positive": ("tau: 0\n", "`tau` is 0.0, but it must be a positive number"),
    "tau sweep not positive": ("tau_sweep: [1, -2]\n", "`tau_sweep`"),
    "gamma out of range": ("gamma: 1.5\n", "`gamma` is 1.5, but it must be in [0, 1]"),
    "epsilon out of range": ("eps_start: 2\n", "`eps_start` is 2.0, but it must be in [0, 1]"),
    "final epsilon out of range": ("eps_end: -0.1\n", "`eps_end`"),
    "batch larger than buffer": ("batch_size: 64\nbuffer_size: 32\n", "larger than `buffer_size` 32"),
    "unknown algorithm": ("algorithms: [dqn, a2c]\n", "unknown algorithm 'a2c' in `algorithms`; valid algorithms are: dqn, dsn, vbdsqn, ddqn, mix"),
    "unknown env": ("env: Pong-v5\n", "unknown env 'Pong-v5'; valid envs are: "),
    "malformed YAML": ("seeds: 3\nalgorithms: [dqn, dsn\nlr: 1\n", "malformed YAML at line"),
    "not a mapping": ("- seeds\n- 3\n", "the top level must be a mapping"),
}


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_bad_config_file_is_one_sentence_exit_2(tmp_path, capsys, case):
    text, expected = BAD_FILES[case]
    path = write(tmp_path, text)
    err = cli_error(capsys, [str(path), "--out", str(tmp_path / "run")])
    assert expected in err, err
    assert str(path) in err
    if case == "unknown env":
        assert "CartPole-v1" in err and "MountainCar-v0" in err
    assert not (tmp_path / "run").exists()


def test_missing_file(tmp_path, capsys):
    err = cli_error(capsys, [str(tmp_path / "nope.yaml")])
    assert "no such config file" in err


BAD_OVERRIDES = {
    "unknown key": (["seed=1", "batchsize=3"], "--set: unknown key `batchsize`; did you mean `batch_size`?"),
    "not key=value": (["seeds"], "`seeds` is not of the form key=value"),
    "out of range": (["gamma=-1"], "--set: `gamma` is -1.0"),
    "wrong type": (["total_steps=lots"], "`total_steps` must be an integer"),
    "episode cap not positive": (["episode_cap=0"], "--set: `episode_cap` is 0, but it must be at least 1, or null"),
}


@pytest.mark.parametrize("case", list(BAD_OVERRIDES))
def test_bad_override_is_one_sentence_exit_2(tmp_path, capsys, case):
    overrides, expected = BAD_OVERRIDES[case]
    err = cli_error(capsys, [str(CONFIGS / "smoke.yaml"), "--set", *overrides, "--out", str(tmp_path / "r")])
    assert expected in err, err


def test_bad_command_lines(tmp_path, capsys):
    assert "give a config file" in cli_error(capsys, [])
    assert "not a run directory" in cli_error(capsys, ["--resume", str(tmp_path)])
    assert "--resume takes only the run directory" in cli_error(
        capsys, ["--resume", str(tmp_path), "--set", "seeds=2"]
    )
    assert "unrecognized arguments" in cli_error(capsys, [str(CONFIGS / "smoke.yaml"), "--bogus"])
    existing = tmp_path / "exists"
    existing.mkdir()
    (existing / "config.yaml").write_text("seeds: 1\n")
    err = cli_error(capsys, [str(CONFIGS / "smoke.yaml"), "--out", str(existing)])
    assert "already exists" in err and "--resume" in err and "--force" in err


def test_python_api_raises_config_error():
    with pytest.raises(ConfigError, match="`gamma`"):
        Config(gamma=2.0)
    with pytest.raises(ConfigError, match="batch_size"):
        Config(batch_size=100, buffer_size=10)


def test_real_entry_point_prints_no_traceback(tmp_path):
    path = write(tmp_path, "tau: -1\n")
    proc = subprocess.run(
        [sys.executable, "-m", "vbdsqn_jax.sweep", str(path)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr
    assert "`tau` is -1.0" in proc.stderr


def test_import_leaves_jax_backends_alone():
    """`use_cpu_cores` must be callable after `import vbdsqn_jax` (gymnax, imported
    at module level, would start the backends)."""
    code = (
        "from jax._src import xla_bridge as xb; import vbdsqn_jax, vbdsqn_jax.sweep, vbdsqn_jax.report; "
        "assert not xb.backends_are_initialized(); print(vbdsqn_jax.use_cpu_cores(3))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "3"


def test_run_seeds_and_their_span():
    assert list(Config(seeds=3).run_seeds) == [0, 1, 2] and Config(seeds=3).seed_span == "0–2"
    shard = Config(first_seed=4, seeds=2)
    assert list(shard.run_seeds) == [4, 5] and shard.seed_span == "4–5"
    assert Config(first_seed=7, seeds=1).seed_span == "7"
