"""The training program: shapes, schedules, truncation, determinism, vmapped == alone."""

import importlib.util

import chex
import gymnax
import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from vbdsqn_jax import ALGORITHMS, Config, envs, evaluation, losses, run_experiment
from vbdsqn_jax.agent import epsilon
from vbdsqn_jax.update import METRICS
from vbdsqn_jax.devices import DeviceError
from vbdsqn_jax.experiment import Experiment
from vbdsqn_jax.runs import make_hparams, run_specs

# A CartPole whose episodes are cut by the time limit after 6 steps: from the reset
# state (|θ| < 0.05) the pole cannot fall that fast, so every episode is truncated.
TRUNCATED_ENV = "CartPole-truncated-6"
if TRUNCATED_ENV not in envs.names():

    def _truncated_cartpole():
        env, params = gymnax.make("CartPole-v1")
        return env, params.replace(max_steps_in_episode=6)

    envs.register(envs.EnvSpec(TRUNCATED_ENV, _truncated_cartpole))

TINY = dict(
    env="CartPole-v1",
    seeds=2,
    total_steps=300,
    chunk_steps=100,
    hidden=(16, 16),
    buffer_size=256,
    batch_size=8,
    learning_starts=50,
    target_period=20,
    eval_every_episodes=5,
    eval_episodes=2,
    eval_slots=4,
    episode_slots=32,
)


def tiny(**changes) -> Config:
    return Config(**{**TINY, **changes})


@pytest.mark.parametrize("env", ["CartPole-v1", "MountainCar-v0", "LunarLander-v3"])
def test_the_initial_state_is_typed_as_a_restored_one(env):
    """A checkpoint restores every leaf strongly typed: a weak-typed leaf in the initial
    state (gymnax's CartPole counts `time` from a Python 0) would make every resumed
    run's chunk a second program to compile. Traced only (eval_shape), not compiled."""
    shapes = Experiment(tiny(env=env)).state_shapes()
    weak = [jax.tree_util.keystr(p) for p, x in jax.tree_util.tree_flatten_with_path(shapes)[0] if x.weak_type]
    assert weak == []


def run_all(exp: Experiment):
    state = exp.init()
    chunks = []
    while not exp.done(state):
        state, metrics = exp.run_chunk(state)
        chunks.append(jax.device_get(metrics))
    return state, chunks


def tree_equal(a, b) -> bool:
    def raw(x):
        return np.asarray(jax.random.key_data(x)) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else np.asarray(x)

    leaves_a, leaves_b = jax.tree.leaves(jax.tree.map(raw, a)), jax.tree.leaves(jax.tree.map(raw, b))
    return all(np.array_equal(x, y) for x, y in zip(leaves_a, leaves_b, strict=True))


def test_run_axis_is_algorithms_by_taus_by_seeds():
    cfg = tiny(algorithms=("dqn", "vbdsqn", "dsn"), tau=5.0, tau_sweep=(0.5, 5.0, 20.0), seeds=3)
    specs = run_specs(cfg)
    assert [(s.algorithm, s.tau) for s in specs[::3]] == [
        ("dqn", None), ("vbdsqn", 5.0), ("vbdsqn", 0.5), ("vbdsqn", 20.0), ("dsn", None)
    ]
    assert [s.seed for s in specs] == [0, 1, 2] * 5
    hp = make_hparams(cfg, specs)
    chex.assert_shape([x for x in jax.tree.leaves(hp) if x.ndim == 1], (15,))
    np.testing.assert_array_equal(hp.max_weight[::3], [1, 0, 0, 0, 0])
    rules = list(losses.BETA_RULES)
    vd, const = rules.index("value_difference"), rules.index("constant")
    chex.assert_shape(hp.beta_weights, (15, len(rules)))
    np.testing.assert_array_equal(hp.beta_weights[::3, vd], [0, 1, 1, 1, 0])
    np.testing.assert_array_equal(hp.beta_weights[::3, const], [1, 0, 0, 0, 1])
    np.testing.assert_array_equal(hp.beta_weights.sum(1), 1)
    np.testing.assert_array_equal(hp.beta_constant[::3], [0, 0, 0, 0, 1])
    np.testing.assert_array_equal(hp.tau[3:12:3], [5.0, 0.5, 20.0])


def test_each_run_s_hyperparameters_are_those_of_its_run_alone():
    """make_hparams builds one row per (grid point, algorithm, τ) and a column of
    seeds: every run's row must equal the hyperparameters of a config holding that run
    alone, at its grid point, τ and seed."""
    cfg = tiny(algorithms=("dqn", "vbdsqn", "dsn"), tau_sweep=(0.5, 20.0), seeds=3, first_seed=4, seed=9,
               grid=(("lr", (1e-3, 3e-4)), ("gamma", (0.9, 0.99))))
    specs = run_specs(cfg)
    hp = make_hparams(cfg, specs)
    assert len(specs) == 5 * 4 * 3  # (dqn, vbdsqn at 3 τ, dsn) x 4 grid points x 3 seeds
    for spec in specs:
        alone = cfg.replace(grid=(), **dict(spec.point), algorithms=(spec.algorithm,), tau_sweep=(), seeds=1,
                            first_seed=spec.seed, **({} if spec.tau is None else {"tau": spec.tau}))
        (one,) = run_specs(alone)
        mine = make_hparams(alone, (one,))
        for name in hp.__dataclass_fields__:
            np.testing.assert_array_equal(np.asarray(getattr(hp, name))[spec.index], np.asarray(getattr(mine, name))[0],
                                          err_msg=f"{name} of {spec}")


def test_state_and_metric_shapes_and_finiteness():
    cfg = tiny()
    exp = Experiment(cfg)
    state = exp.init()
    runs, obs_dim = exp.num_runs, 4
    chex.assert_shape(state.obs, (runs, obs_dim))
    chex.assert_shape(state.buffer.obs, (runs, cfg.buffer_size, obs_dim))
    chex.assert_shape(state.buffer.action, (runs, cfg.buffer_size))
    chex.assert_shape(state.params["params"]["Dense_0"]["kernel"], (runs, obs_dim, 16))
    chex.assert_shape(state.params["params"]["Dense_2"]["kernel"], (runs, 16, 2))
    chex.assert_shape(state.eval_slots.params["params"]["Dense_1"]["kernel"], (runs, cfg.eval_slots, 16, 16))
    state, metrics = exp.run_chunk(state)
    ev, ep, up = metrics.evaluations, metrics.episodes, metrics.updates
    points = evaluation.RECORD_SLOTS_PER_SLOT * cfg.eval_slots
    chex.assert_shape(ev.returns, (runs, points, cfg.eval_episodes))
    chex.assert_shape([ev.episode, ev.env_step, ev.flags], (runs, points))
    chex.assert_shape([ep.returns, ep.lengths, ep.end_step], (runs, cfg.episode_slots))
    chex.assert_shape([ev.count, ep.count, *up.values()], (runs,))
    assert set(up) == {"updates", *METRICS}
    chex.assert_tree_all_finite(state.params)
    chex.assert_tree_all_finite(state.opt_state)
    assert np.all(np.isfinite(up["loss"]))
    steps = int(state.step[0])
    assert 0 < steps <= cfg.chunk_steps
    np.testing.assert_array_equal(state.step, steps)
    # updates start at `learning_starts` and then happen once per env step.
    np.testing.assert_array_equal(up["updates"], max(0, steps - cfg.learning_starts + 1))


def test_target_network_copied_exactly_every_c_steps():
    period = 7
    exp = Experiment(tiny(chunk_steps=1, total_steps=40, learning_starts=3, target_period=period, eval_every_episodes=0, eval_final=False))
    state = exp.init()
    previous_target = jax.tree.map(np.asarray, state.target_params)
    copies = 0
    while not exp.done(state):
        state, _ = exp.run_chunk(state)
        step = int(state.step[0])
        params = jax.tree.map(np.asarray, state.params)
        target = jax.tree.map(np.asarray, state.target_params)
        if step % period == 0:
            assert tree_equal(target, params), step
            copies += 1
        else:
            assert tree_equal(target, previous_target), step
            if step > 3:
                assert not tree_equal(target, params), step
        previous_target = target
    assert copies == 40 // period


def test_epsilon_schedule():
    cfg = tiny(eps_start=0.5, eps_end=0.01, total_steps=1000)
    hp = jax.tree.map(lambda x: x[0], make_hparams(cfg, run_specs(cfg)))
    steps = jnp.array([0, 250, 500, 1000, 5000])
    np.testing.assert_allclose(jax.vmap(lambda t: epsilon(hp, t))(steps), [0.5, 0.3775, 0.255, 0.01, 0.01], rtol=1e-6)
    cfg = tiny(eps_decay_steps=100)
    hp = jax.tree.map(lambda x: x[0], make_hparams(cfg, run_specs(cfg)))
    np.testing.assert_allclose(epsilon(hp, jnp.int32(50)), 0.255, rtol=1e-6)


def test_truncation_bootstraps_and_termination_does_not():
    """Every episode of TRUNCATED_ENV is cut by the time limit: the stored rows must
    say `terminated=False` and hold the pre-reset observation as next_obs. A trainer
    that treated truncation as terminal (or stored the reset observation) fails."""
    exp = Experiment(tiny(env=TRUNCATED_ENV, algorithms=("vbdsqn",), seeds=1, total_steps=60, chunk_steps=60,
                          eval_every_episodes=0, eval_final=False))
    state, chunks = run_all(exp)
    buf = jax.tree.map(lambda x: np.asarray(x[0, :60]), state.buffer)
    assert not buf.terminated.any()
    ends = np.arange(5, 60, 6)  # rows 5, 11, ...: the 6th step of each episode
    # Within an episode next_obs is the following row's obs; at a cut it is not (the
    # env reset), yet it still continues the physics of the row: x' = x + dt·ẋ.
    inner = np.setdiff1d(np.arange(59), ends)
    np.testing.assert_array_equal(buf.next_obs[inner], buf.obs[inner + 1])
    assert np.all(np.abs(buf.next_obs[ends[:-1]] - buf.obs[ends[:-1] + 1]).max(axis=1) > 1e-3)
    np.testing.assert_allclose(buf.next_obs[ends, 0], buf.obs[ends, 0] + 0.02 * buf.obs[ends, 1], atol=1e-6)
    assert int(chunks[0].episodes.count[0]) == 10
    np.testing.assert_array_equal(chunks[0].episodes.lengths[0, :10], 6)

    # And CartPole's real terminations are stored as terminal (the TINY program).
    exp = Experiment(tiny(total_steps=200, chunk_steps=200, eval_every_episodes=0, eval_final=False))
    state, chunks = run_all(exp)
    lengths = chunks[0].episodes.lengths[0, : int(chunks[0].episodes.count[0])]
    assert lengths.max() < 1000
    np.testing.assert_array_equal(np.nonzero(np.asarray(state.buffer.terminated[0, :200]))[0] + 1, np.cumsum(lengths))


def test_same_key_gives_bit_identical_results():
    cfg = tiny()
    state_a, chunks_a = run_all(Experiment(cfg))
    state_b, chunks_b = run_all(Experiment(cfg))
    assert tree_equal(state_a, state_b)
    assert tree_equal(chunks_a, chunks_b)


def test_different_seeds_differ():
    cfg = tiny(algorithms=("dqn", "dsn"), seeds=3)  # 6 runs: the TINY program
    exp = Experiment(cfg)
    state = exp.init()
    kernels = np.asarray(state.params["params"]["Dense_0"]["kernel"])
    assert not np.array_equal(kernels[0], kernels[1])
    assert not np.array_equal(kernels[1], kernels[2])
    assert not np.array_equal(np.asarray(state.obs[0]), np.asarray(state.obs[1]))
    state, chunks = run_all(exp)
    # Each seed's first training episodes (over all chunks: a chunk may end inside one).
    first_returns = [
        tuple(np.concatenate([c.episodes.returns[r, : c.episodes.count[r]] for c in chunks])[:2]) for r in range(3)
    ]
    assert all(len(f) == 2 for f in first_returns) and len(set(first_returns)) == 3
    # A different root seed changes seed 0 too.
    other = Experiment(tiny(algorithms=("dqn",), seeds=1, seed=1)).init()
    assert not np.array_equal(np.asarray(other.params["params"]["Dense_0"]["kernel"][0]), kernels[0])


@pytest.mark.optimized
@pytest.mark.slow
def test_vmapped_runs_equal_runs_trained_alone():
    # On one device (on several, XLA:CPU rounds the last bits per layout: README).
    # Every registered algorithm, so a new β rule is covered without touching this test.
    together = tiny(algorithms=tuple(ALGORITHMS), tau_sweep=(1.0,), seeds=2, devices=1)
    state_all, chunks_all = run_all(Experiment(together))
    specs = run_specs(together)

    def pick(tree, k):
        return jax.tree.map(lambda x: x[k], tree)

    # Each alone-config has 2 runs, so they share one compiled program.
    for name, tau in [("dqn", 5.0), ("dsn", 5.0), ("vbdsqn", 1.0), ("mix", 5.0), ("tdsqn", 1.0)]:
        alone_cfg = tiny(algorithms=(name,), seeds=2, tau=tau, devices=1)
        state_one, chunks_one = run_all(Experiment(alone_cfg))
        for j, spec in enumerate(run_specs(alone_cfg)):
            i = next(s.index for s in specs if (s.algorithm, s.tau, s.seed) == (spec.algorithm, spec.tau, spec.seed))
            assert tree_equal(pick(state_all.params, i), pick(state_one.params, j)), (name, spec)
            for ca, co in zip(chunks_all, chunks_one, strict=True):
                np.testing.assert_array_equal(ca.evaluations.returns[i], co.evaluations.returns[j])
                np.testing.assert_array_equal(ca.episodes.returns[i], co.episodes.returns[j])


def test_runs_split_over_devices():
    """Six runs on the two test devices (conftest): three per device, all recorded;
    five runs are padded to six and the padding never reaches the results."""
    assert len(jax.devices()) == 2, "conftest asks for two CPU devices"
    exp = Experiment(tiny())
    assert exp.num_devices == 2 and exp.sharding is not None
    state_a, chunks_a = run_all(exp)
    again = Experiment(tiny())
    # The same static config on the same devices reuses the jitted program (no retrace).
    assert again.chunk_fn is exp.chunk_fn and Experiment(tiny(hidden=(8,))).chunk_fn is not exp.chunk_fn
    state_b, chunks_b = run_all(again)
    assert tree_equal(state_a, state_b) and tree_equal(chunks_a, chunks_b)  # deterministic
    assert len({d for x in jax.tree.leaves(state_a) for d in x.devices()}) == 2
    odd = tiny(algorithms=("dqn",), seeds=5)
    results = run_experiment(odd, progress=False)
    table = results.evaluations()
    assert sorted(table.run.unique()) == [0, 1, 2, 3, 4]
    assert sorted(results.episodes().seed.unique()) == [0, 1, 2, 3, 4]
    with pytest.raises(DeviceError, match="use_cpu_cores"):
        Experiment(tiny(devices=3))


def test_results_do_not_depend_on_chunk_boundaries():
    """Chunks end where the host asks or where any run's log fills up, and snapshots
    are played whenever a run's slots are full, so a run's randomness must not depend
    on either: one long chunk, many short ones, and chunks cut early by a full episode
    log in which two snapshot slots fill mid-chunk give the same run (every episode
    evaluated). A chunk's evaluation record (16 points a slot) never fills here.

    A claim about the keys and counters, so it compiles at the quick level. (The
    bits of optimised programs of other shapes, the rounding side, are
    test_bits.py's, at the shipped configs' shapes.)"""
    cfg = tiny(eval_every_episodes=1, episode_slots=32)
    # Two programs (chunk_steps is traced): the first three share tiny()'s. The last
    # one cuts its chunks early with a full 4-episode log and plays its 2 snapshot
    # slots mid-chunk (every 2 episodes).
    cut = cfg.replace(eval_slots=2, episode_slots=4)
    exp = Experiment(cut)
    state, metrics = exp.run_chunk(exp.init())
    assert (np.asarray(state.step) < cut.chunk_steps).any()  # a full log ended the chunk early
    assert (np.asarray(metrics.evaluations.count) > cut.eval_slots).any()  # slots played mid-chunk
    tables = []
    for changes in (dict(chunk_steps=300), dict(chunk_steps=37), dict(chunk_steps=1),
                    dict(eval_slots=2, episode_slots=4)):
        results = run_experiment(cfg.replace(**changes), progress=False)
        tables.append((results.evaluations(), results.episodes()))
    for evaluations, episodes in tables[1:]:
        pd.testing.assert_frame_equal(evaluations, tables[0][0], check_exact=True)
        pd.testing.assert_frame_equal(episodes, tables[0][1], check_exact=True)


def test_algorithms_actually_differ():
    state, _ = run_all(Experiment(tiny()))
    kernels = np.asarray(state.params["params"]["Dense_2"]["kernel"])[::2]  # seed 0 of dqn, dsn, vbdsqn
    assert not np.array_equal(kernels[0], kernels[1])
    assert not np.array_equal(kernels[1], kernels[2])
    assert not np.array_equal(kernels[0], kernels[2])


def test_a_chunk_plays_its_snapshots_as_the_slots_fill_and_ends_at_chunk_steps():
    """More evaluation points than snapshot slots within one chunk: the chunk plays
    them on the way, so every run's chunk still ends at `chunk_steps` (on each device
    alike) and records every point."""
    cfg = tiny(eval_every_episodes=1, eval_slots=2, episode_slots=512, total_steps=400, chunk_steps=200)
    exp = Experiment(cfg)
    state = exp.init()
    state, metrics = exp.run_chunk(state)
    points = np.asarray(metrics.evaluations.count)
    episodes = np.asarray(metrics.episodes.count)
    np.testing.assert_array_equal(np.asarray(state.step), 200)
    assert (points > cfg.eval_slots).all() and points.max() > 3 * cfg.eval_slots
    np.testing.assert_array_equal(points, episodes + 1)  # the untrained policy and one per episode
    steps = np.asarray(metrics.evaluations.env_step)
    for run, n in enumerate(points):
        assert (np.diff(steps[run, :n]) > 0).all()  # in the order they were taken


def test_evaluation_schedule_never_drops_points():
    # Four slots and an evaluation every 2 episodes: the slots are played mid-chunk, never dropped.
    cfg = tiny(eval_every_episodes=2, total_steps=400, chunk_steps=400)
    results = run_experiment(cfg, progress=False)
    table = results.evaluations()
    episodes = results.episodes()
    for run, group in table[table.schedule == "episode"].groupby("run"):
        completed = int(episodes[episodes.run == run].episode.max())
        np.testing.assert_array_equal(group.episode.to_numpy(), np.arange(0, completed + 1, 2))
        # each point's env_step is the step at which that episode ended
        ends = episodes[episodes.run == run].set_index("episode").end_step
        for ep, step in zip(group.episode.to_numpy()[1:], group.env_step.to_numpy()[1:]):
            assert ends[ep] == step
    final = table[table.schedule == "final"]
    assert len(final) == results.config.seeds * 3
    np.testing.assert_array_equal(final.env_step, cfg.total_steps)
    returns = results.eval_returns()
    assert returns.shape[0] == 6 and returns.shape[2] == cfg.eval_episodes


def test_step_based_evaluation():
    cfg = tiny(eval_every_episodes=0, eval_every_steps=100, eval_final=False)
    table = run_experiment(cfg, progress=False).evaluations()
    assert set(table.schedule) == {"step"}
    for _, group in table.groupby("run"):
        np.testing.assert_array_equal(group.env_step, [0, 100, 200, 300])


def test_smoke_two_seeds_three_algorithms():
    """The CI smoke run: a few hundred steps, 2 seeds × 3 algorithms, through the API."""
    results = run_experiment(tiny(), progress=False)
    table = results.evaluations()
    assert set(table.algorithm) == {"dqn", "dsn", "vbdsqn"}
    assert table.groupby("algorithm").seed.nunique().eq(2).all()
    assert np.isfinite(table.eval_return).all()
    assert {"algorithm", "tau", "seed", "episode", "env_step", "eval_return"} <= set(table.columns)
    diag = results.diagnostics()
    beta = diag.groupby("algorithm").beta.mean()
    assert beta["dqn"] == 0 and beta["dsn"] == 1 and 0 < beta["vbdsqn"] < 1


@pytest.mark.optimized
@pytest.mark.slow
def test_evaluation_waves_do_not_change_returns():
    """The used snapshots are evaluated `wave` at a time; a snapshot's returns must
    not depend on the wave size or on which other slots are filled, and unused
    slots score 0."""
    exp = Experiment(tiny(eval_every_episodes=0, eval_final=False, eval_episodes=3))
    program = exp.program
    state = exp.init()
    runs, n_slots = state.step.shape[0], exp.config.eval_slots
    # Distinct parameters per (run, slot), and a different number of used slots per run.
    noise = jax.random.split(jax.random.key(7), runs * n_slots).reshape(runs, n_slots)
    params = jax.tree.map(
        lambda p: p[:, None] + 0.3 * jax.vmap(jax.vmap(lambda k: jax.random.normal(k, p.shape[1:])))(noise),
        state.params,
    )
    counts = jnp.arange(runs, dtype=jnp.int32) % (n_slots + 1)
    slots = state.eval_slots.replace(
        params=params, count=counts, env_step=jnp.broadcast_to(jnp.arange(n_slots, dtype=jnp.int32) * 11, (runs, n_slots))
    )
    evaluate = jax.jit(program.evaluate, static_argnums=3)
    reference = np.asarray(evaluate(slots, state.eval_key, exp.hparams, 1))
    for wave in (None, 3, 7, runs * n_slots):  # 7 divides neither the jobs nor the used ones
        np.testing.assert_array_equal(np.asarray(evaluate(slots, state.eval_key, exp.hparams, wave)), reference)
    used = np.arange(n_slots)[None, :] < np.asarray(counts)[:, None]
    assert (reference[~used] == 0).all() and (reference[used] != 0).all()
    # A run evaluated alone scores what it scores among the others (all slots used).
    full = slots.replace(count=jnp.full_like(counts, n_slots))
    run_2 = jax.tree.map(lambda x: x[2:3], (full, state.eval_key, exp.hparams))
    pooled = np.asarray(evaluate(full, state.eval_key, exp.hparams, None))
    np.testing.assert_array_equal(np.asarray(evaluate(*run_2, None))[0], pooled[2])


@pytest.mark.optimized
@pytest.mark.slow
def test_episode_cap_truncates_as_a_shorter_registered_cap_does():
    """`episode_cap` gives the very runs an env registered with that cap gives."""
    capped = run_experiment(tiny(algorithms=("vbdsqn",), episode_cap=6), progress=False)
    registered = run_experiment(tiny(algorithms=("vbdsqn",), env=TRUNCATED_ENV), progress=False)
    episodes = capped.episodes()
    assert (episodes.length == 6).all() and len(episodes) > 0
    pd.testing.assert_frame_equal(episodes, registered.episodes())
    pd.testing.assert_frame_equal(capped.evaluations(), registered.evaluations())
    assert (capped.evaluations().eval_return == 6).all()


def test_a_flat_discrete_gymnax_env_is_one_register_call(tmp_path, capsys):
    """Adding an environment: any gymnax env with a flat observation and discrete
    actions trains, evaluates (in gymnasium too), reports and dry-runs after one
    `envs.register(EnvSpec(...))`, and every fact it declares reaches its user."""
    from vbdsqn_jax import divergence, evaluate, paper, report, sweep

    if "Acrobot-v1" not in envs.names():
        envs.register(envs.EnvSpec("Acrobot-v1", lambda: gymnax.make("Acrobot-v1"), reward_scale=1.0,
                                   gymnasium_id="Acrobot-v1"))
    from vbdsqn_jax.rundir import RunDir

    # The facts of the spec, where they are used: a divergence bound from its reward
    # scale (10 x 1 x min(1 / (1 - γ), the 100-step cap)), no paper task.
    assert divergence.q_bound(tiny(env="Acrobot-v1", episode_cap=100)) == pytest.approx(1000.0)
    assert paper.paper_env("Acrobot-v1") is None and paper.paper_env("LunarLander-v3") == "LunarLander-v2"

    # The user's path: the sweep (the training run), gymnasium scoring, the report, the dry run.
    config = tmp_path / "acrobot.yaml"
    config.write_text("env: Acrobot-v1\nalgorithms: [vbdsqn]\nseeds: 2\ntotal_steps: 400\nchunk_steps: 200\n"
                      "hidden: [16]\nbuffer_size: 200\nbatch_size: 8\nlearning_starts: 50\nepisode_cap: 100\n"
                      "eval_every_episodes: 2\neval_episodes: 2\ndevices: 1\n")
    run_dir = tmp_path / "run"
    # The report is written once, by `report` below (the sweep's own would be the same call).
    assert sweep.main([str(config), "--out", str(run_dir), "--no-report"]) == 0
    tables = RunDir(run_dir).tables()
    ev = tables.evaluations
    assert set(ev.schedule) == {"episode", "final"} and np.isfinite(ev.eval_return).all()
    assert (ev.eval_return >= -100).all() and (tables.episodes.length <= 100).all() and len(tables.episodes) > 0
    assert np.isfinite(tables.diagnostics[list(METRICS)].to_numpy()).all() and len(tables.diagnostics) > 0
    if importlib.util.find_spec("gymnasium") is not None:
        assert evaluate.main([str(run_dir), "--episodes", "2", "--gymnasium"]) == 0
    assert report.main([str(run_dir)]) == 0 and (run_dir / "report.md").exists()
    capsys.readouterr()
    assert sweep.main([str(config), "--dry-run"]) == 0
    assert "Acrobot-v1" in capsys.readouterr().out
