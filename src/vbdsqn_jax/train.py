"""The trainer: every run of an experiment in one jit-compiled, vmapped program.

Shape of the program:

  Config ─► Static (shapes, loop lengths, env id, Python branches): jit's static arg
         ├► HParams (traced leaves with a leading [run] axis: algorithm coefficients,
         │  τ, seeds, learning rate, ε schedule, …)
         └► Budget (traced scalars every run shares: total_steps, learning_starts)

  run_chunk(state[run], hparams[run], budget, chunk_steps) = jit(
      do { while_loop(step) while some run has a free snapshot slot;
           evaluate(the parameter snapshots) into the chunk's record }
      until `chunk_steps` env steps, the budget, or a per-run log is full)

  step = vmap(act) → store → cond(learning started: vmap(update.learn))
         → cond(any run's target is due: copy) → cond(any snapshot due: snapshot)

Four pieces, each readable alone: the agent (`agent.Agent`: network, acting and
optimizer), the update (`update`: sample, paired forward, TD error, gradient,
optimizer step: the hot path), the schedule (`schedule`: when to learn and copy) and the
evaluation (`evaluation`: when to snapshot, how to play and record the episodes). `Program` puts them in one
loop. The host (`experiment.Experiment`) only calls `run_chunk` again and again; it
never steps an environment or an agent itself. Algorithms differ only by traced
scalars (`losses.adaptive_td_error`), so DQN, DSN and VBDSQN runs share every
instruction and no `lax.cond` ever branches on a per-run value.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from vbdsqn_jax import buffer as replay
from vbdsqn_jax import envs, evaluation, lanes, schedule, update
from vbdsqn_jax.agent import Agent, epsilon
from vbdsqn_jax.config import Config
from vbdsqn_jax.devices import TRAINER_COMPILER_OPTIONS
from vbdsqn_jax.networks import QNetwork
from vbdsqn_jax.runs import Budget, HParams
from vbdsqn_jax.evaluation import EvalSlots, Moment
from vbdsqn_jax.state import ChunkMetrics, EpisodeLog, TrainState
from vbdsqn_jax.update import METRICS


# The TrainState fields `Program.act` advances (what a finished run keeps as it was).
ACT_FIELDS = ("env_state", "obs", "key", "step", "episodes", "episode_return", "episode_length", "episode_log")


def run_keys(hp: HParams) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """A run's four key streams, from its seeds alone: (training, network init, env
    reset, evaluation). `hp` is one run's HParams (no [run] axis)."""
    key = jax.random.fold_in(jax.random.key(hp.root_seed), hp.seed)
    key, k_net, k_env, k_eval = jax.random.split(key, 4)
    return key, k_net, k_env, k_eval


@dataclasses.dataclass(frozen=True)
class Static:
    """What sets shapes, loop lengths and Python branches of the compiled program.

    Everything else about a run is a traced leaf of HParams or Budget. Two
    experiments with equal Static share one compilation (jit caches on it), whatever
    their seeds, algorithms, τ values, learning rates or step budgets.
    """

    env: str
    episode_cap: int | None
    backend: str
    hidden: tuple[int, ...]
    matmul_dtype: str
    init: str
    clip: str
    buffer_size: int
    batch_size: int
    eval_episodes: int
    eval_slots: int
    episode_slots: int
    episode_budget: bool  # runs stop at `total_episodes`: finished runs are masked

    @classmethod
    def from_config(cls, config: Config) -> "Static":
        return cls(**{f.name: getattr(config, f.name) for f in dataclasses.fields(cls)})


class Program:
    """The pure functions of one experiment's compiled program, closed over Static.

    Attributes: static (the Static), env and env_params (the gymnax-style env),
    lane_capacity (its `EnvSpec`'s), agent (`agent.Agent` around the Q-network),
    obs_shape. Hashable by its Static, so it can be a static argument of `jax.jit`.
    """

    def __init__(self, static: Static):
        self.static = static
        self.env, self.env_params = envs.make(static.env, static.episode_cap, static.backend)
        self.lane_capacity = envs.spec(static.env).lane_capacity  # of the evaluation's batched steps
        self.obs_shape = tuple(self.env.observation_space(self.env_params).shape)
        network = QNetwork(
            num_actions=self.env.action_space(self.env_params).n,
            hidden=tuple(static.hidden),
            matmul_dtype=jnp.dtype(static.matmul_dtype),
            initializer=static.init,
        )
        self.agent = Agent(network, static.clip)
        # The evaluation schedules the program is traced with, part of its identity so
        # that a program with another set never reuses this one's compilation.
        self.schedules = evaluation.SCHEDULES

    def __hash__(self) -> int:
        return hash((self.static, self.schedules))

    def __eq__(self, other) -> bool:
        return isinstance(other, Program) and (other.static, other.schedules) == (self.static, self.schedules)

    # -- init -----------------------------------------------------------------------

    def init(self, hparams: HParams) -> TrainState:
        """The initial TrainState of every run: hparams leaves [run] -> state [run, ...]."""
        return jax.vmap(self.init_run)(hparams)

    def init_run(self, hp: HParams) -> TrainState:
        """One run's initial state (no [run] axis)."""
        c = self.static
        key, k_net, k_env, k_eval = run_keys(hp)
        params = self.agent.init(k_net, self.obs_shape)
        obs, env_state = self.env.reset(k_env, self.env_params)
        # Strongly typed, as a checkpoint restores every leaf: a weak-typed leaf (gymnax's
        # CartPole counts `time` from a Python 0) would make a resumed run's chunk a
        # second program, compiled again, of the same bits.
        env_state = jax.tree.map(lambda x: jnp.asarray(x, x.dtype), env_state)
        slots = evaluation.snapshot(
            evaluation.empty_slots(params, c.eval_slots), params, jnp.int32(0), jnp.int32(0), evaluation.first_flags(hp)
        )
        return TrainState(
            params=params,
            target_params=params,
            opt_state=self.agent.optimizer(hp).init(params),
            buffer=replay.init(c.buffer_size, self.obs_shape),
            env_state=env_state,
            obs=obs.astype(jnp.float32),
            key=key,
            eval_key=k_eval,
            step=jnp.int32(0),
            episodes=jnp.int32(0),
            episode_return=jnp.float32(0.0),
            episode_length=jnp.int32(0),
            eval_slots=slots,
            episode_log=self.empty_log(),
            metric_sums=self.zero_metrics(),
        )

    def empty_log(self) -> EpisodeLog:
        n = self.static.episode_slots
        return EpisodeLog(
            returns=jnp.zeros((n,), jnp.float32),
            lengths=jnp.zeros((n,), jnp.int32),
            end_step=jnp.zeros((n,), jnp.int32),
            count=jnp.int32(0),
        )

    @staticmethod
    def zero_metrics() -> dict[str, jax.Array]:
        return {name: jnp.float32(0.0) for name in ("updates", *METRICS)}

    # -- one env step ---------------------------------------------------------------

    def act(self, state: TrainState, hp: HParams, budget: Budget):
        """Table 1 steps 5–7 for one run: act ε-greedily and step the env (auto-reset).

        Returns (state, row, learn_key, eval_flags): the state advanced by one env
        step with its episode bookkeeping, the transition to store (step 8), a key for
        the update, and the `evaluation.flags` of the snapshots this step calls for.
        """
        key, k_act, k_env, k_learn = jax.random.split(state.key, 4)
        action = self.agent.act(state.params, state.obs, k_act, epsilon(hp, state.step))
        obs, env_state, reward, terminated, truncated, info = self.env.step(
            k_env, state.env_state, action, self.env_params
        )
        reward = reward.astype(jnp.float32)
        row = replay.Transition(
            obs=state.obs,
            action=action,
            reward=reward,
            # On truncation `obs` is already the next episode's first observation; the
            # bootstrap must use the pre-reset one. Only `terminated` zeroes it.
            next_obs=info["final_observation"].astype(jnp.float32),
            terminated=terminated,
        )
        step = state.step + 1
        done = jnp.logical_or(terminated, truncated)
        episode_return = state.episode_return + reward
        episode_length = state.episode_length + 1
        log = state.episode_log
        log = EpisodeLog(
            returns=evaluation.write_slot(log.returns, log.count, episode_return, done),
            lengths=evaluation.write_slot(log.lengths, log.count, episode_length, done),
            end_step=evaluation.write_slot(log.end_step, log.count, step, done),
            count=log.count + done.astype(jnp.int32),
        )
        episodes = state.episodes + done.astype(jnp.int32)
        state = state.replace(
            env_state=env_state,
            obs=obs.astype(jnp.float32),
            key=key,
            step=step,
            episodes=episodes,
            episode_return=jnp.where(done, 0.0, episode_return),
            episode_length=jnp.where(done, 0, episode_length),
            episode_log=log,
        )
        return state, row, k_learn, evaluation.flags(Moment(hp, budget, done, episodes, step, self.static.episode_budget))

    def learn(self, state: TrainState, buffer: replay.Transition, step: jax.Array, key: jax.Array, hp: HParams):
        """Table 1 steps 9–15 for one run (`update.learn`), and the update's metrics
        added to the chunk's sums. Returns (params, opt_state, metric_sums)."""
        params, opt_state, metrics = update.learn(
            self.agent, state.params, state.target_params, state.opt_state, buffer, step, key, hp,
            epsilon(hp, step - 1), self.static.batch_size,
        )
        sums = state.metric_sums
        return params, opt_state, {"updates": sums["updates"] + 1.0, **{k: sums[k] + metrics[k] for k in METRICS}}

    def shared_step(self, s: TrainState) -> jax.Array:
        """The env steps of the runs still training (batched state -> int32 []): every
        such run steps in every iteration, so they share one count. With an episode
        budget finished runs stop counting, and the others are ahead of them."""
        return jnp.max(s.step) if self.static.episode_budget else s.step[0]

    def training(self, s: TrainState, budget: Budget) -> jax.Array:
        """bool [run]: the runs that still train (`schedule.training`)."""
        return jax.vmap(schedule.training, in_axes=(None, 0, 0, None))(budget, s.step, s.episodes, self.static.episode_budget)

    def step(self, s: TrainState, hparams: HParams, budget: Budget) -> TrainState:
        """One env step and (once learning has started) one update, for every run.

        Works on the batched state. What happens rarely or for all runs at once
        (learning start, target copies, snapshots) sits under a `lax.cond` on an
        unbatched predicate, so the common step pays nothing for it. With an episode
        budget, runs that have their episodes are computed and then masked (nothing
        branches on a per-run value): their state, networks and logs stay as they are.
        """
        masked = self.static.episode_budget
        rows_before = self.shared_step(s)
        before = s
        s, rows, learn_keys, flags = jax.vmap(self.act, in_axes=(0, 0, None))(s, hparams, budget)
        if masked:
            active = self.training(before, budget)
            s = s.replace(**{f: jax.vmap(lanes.select)(active, getattr(s, f), getattr(before, f)) for f in ACT_FIELDS})
            flags = jnp.where(active, flags, 0)
        # Step 8: store; the write position is shared, so this stays in place (a
        # finished run's buffer is never read again).
        buffer = jax.vmap(replay.add, in_axes=(0, 0, None))(s.buffer, rows, rows_before)
        step = rows_before + 1

        learn = jax.vmap(self.learn, in_axes=(0, 0, None, 0, 0))
        params, opt_state, metric_sums = jax.lax.cond(
            schedule.learning_started(budget, step),
            lambda: learn(s, buffer, step, learn_keys, hparams),
            lambda: (s.params, s.opt_state, s.metric_sums),
        )
        if masked:
            params, opt_state, metric_sums = jax.vmap(lanes.select)(
                active, (params, opt_state, metric_sums), (s.params, s.opt_state, s.metric_sums)
            )

        # Step 16: hard target copy every C steps (C may differ per run).
        copy = jax.vmap(schedule.target_due, in_axes=(0, None))(hparams, step)
        if masked:
            copy = copy & active
        target_params = jax.lax.cond(
            jnp.any(copy),
            lambda: jax.vmap(lanes.select)(copy, params, s.target_params),
            lambda: s.target_params,
        )
        slots = jax.lax.cond(
            jnp.any(flags != 0),
            lambda: jax.vmap(evaluation.snapshot)(s.eval_slots, params, s.episodes, s.step, flags),
            lambda: s.eval_slots,
        )
        return s.replace(
            params=params,
            target_params=target_params,
            opt_state=opt_state,
            buffer=buffer,
            eval_slots=slots,
            metric_sums=metric_sums,
        )

    # -- evaluation -----------------------------------------------------------------

    def evaluate(self, slots: EvalSlots, eval_key: jax.Array, hp: HParams, wave: int | None = None) -> jax.Array:
        """`evaluation.evaluate` with this program's agent and env: returns f32 [run,
        slots, eval_episodes] of the snapshots in `slots` (leaves [run, slots, ...])."""
        return evaluation.evaluate(slots, eval_key, hp, q_values=self.agent.q_values, env=self.env,
                                   env_params=self.env_params, eval_episodes=self.static.eval_episodes,
                                   lane_capacity=self.lane_capacity, wave=wave)

    # -- the compiled chunk ---------------------------------------------------------

    def run_chunk(
        self, state: TrainState, hparams: HParams, budget: Budget, chunk_steps: jax.Array
    ) -> tuple[TrainState, ChunkMetrics]:
        """Up to `chunk_steps` (traced int32) env steps of every run, with the
        evaluation of every snapshot they take.

        Args:
          state: TrainState, leaves [run, ...].
          hparams: HParams, leaves [run].
          budget: Budget, scalars.
          chunk_steps: [] int32.

        Returns:
          (state, ChunkMetrics with leading [run] axes).
        """
        c = self.static
        start = self.shared_step(state)
        state = state.replace(
            episode_log=jax.vmap(lambda _: self.empty_log())(state.step),
            metric_sums=jax.tree.map(jnp.zeros_like, state.metric_sums),
        )
        points = jax.vmap(lambda _: evaluation.empty_record(c.eval_slots, c.eval_episodes))(state.step)

        # The chunk ends at `chunk_steps`, at the budget, or (rarely) when a run's
        # episode log or evaluation record is full; never because snapshot slots are
        # full (those are played and freed on the way). So on every device, each
        # running its own loop, a chunk ends at the same env step in the common case,
        # and no device waits idle for another.
        def stepping(s):
            step = self.shared_step(s)
            going = jnp.any(self.training(s, budget)) if c.episode_budget else step < budget.total_steps
            return (step - start < chunk_steps) & going & jnp.all(s.episode_log.count < c.episode_slots)

        def slots_free(s):
            return jnp.all(jax.vmap(evaluation.has_room)(s.eval_slots))

        def train_then_evaluate(carry):
            s, points, _ = carry
            s = jax.lax.while_loop(lambda s: stepping(s) & slots_free(s), lambda s: self.step(s, hparams, budget), s)
            slots = s.eval_slots
            points = jax.vmap(evaluation.append)(points, slots, self.evaluate(slots, s.eval_key, hparams))
            return s.replace(eval_slots=slots.replace(count=jnp.zeros_like(slots.count))), points, jnp.bool_(False)

        def again(carry):  # a do-while: the first pass plays the snapshots the chunk starts with
            s, points, first = carry
            return first | (stepping(s) & jnp.all(jax.vmap(evaluation.record_has_room)(points, s.eval_slots)))

        state, points, _ = jax.lax.while_loop(again, train_then_evaluate, (state, points, jnp.bool_(True)))
        return state, ChunkMetrics(evaluations=points, episodes=state.episode_log, updates=state.metric_sums)


compiled_init = jax.jit(Program.init, static_argnums=0, compiler_options=TRAINER_COMPILER_OPTIONS)
compiled_run_chunk = jax.jit(
    Program.run_chunk, static_argnums=0, donate_argnums=1, compiler_options=TRAINER_COMPILER_OPTIONS
)
