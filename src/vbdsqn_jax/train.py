"""The trainer: every run of an experiment in one jit-compiled, vmapped program.

Shape of the program:

  Config ─► Static (shapes, loop lengths, env id, Python branches): jit's static arg
         └► HParams (traced leaves with a leading [run] axis: algorithm coefficients,
            τ, seeds, learning rate, ε schedule, …)

  run_chunk(state[run], hparams[run], chunk_steps) = jit(
      while_loop(step_all) until `chunk_steps` env steps, the step budget, or a
      per-run log is full;  then vmap(evaluate the parameter snapshots))

  step_all = vmap(act) → store → cond(learning started: vmap(learn))
             → cond(any run's target is due: copy) → cond(any snapshot due: copy)

The host (`experiment.Experiment`) only calls `run_chunk` again and again; it never steps an
environment or an agent itself. Algorithms differ only by traced scalars
(`losses.adaptive_td_error`), so DQN, DSN and VBDSQN runs share every instruction and
no `lax.cond` ever branches on a per-run value.

Evaluation: a run's greedy policy is evaluated every `eval_every_episodes` of its own
training episodes (and/or every `eval_every_steps` env steps, and at the end). Runs
cross those boundaries at different steps, so a step copies the parameters into a
per-run snapshot slot when it crosses one, and the snapshots are evaluated, vmapped,
at the end of the chunk. A chunk ends early when any run's snapshot slots or episode
log would overflow, so nothing is ever dropped.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax

from vbdsqn_jax import buffer as replay
from vbdsqn_jax import envs, lanes
from vbdsqn_jax.agent import epsilon, epsilon_greedy, make_optimizer, minibatch_loss
from vbdsqn_jax.config import Config
from vbdsqn_jax.networks import QNetwork
from vbdsqn_jax.runs import HParams
from vbdsqn_jax.state import (
    EVAL_BY_EPISODE,
    EVAL_BY_STEP,
    EVAL_FINAL,
    ChunkMetrics,
    Diagnostics,
    EpisodeLog,
    EvalSlots,
    TrainState,
)


def _select(pred: jax.Array, on_true: Any, on_false: Any) -> Any:
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


def _write_slot(store: Any, index: jax.Array, value: Any, pred: jax.Array) -> Any:
    """store[index] = value where pred, for every leaf of a pytree of [slots, ...]."""
    return jax.tree.map(
        lambda s, v: s.at[index].set(jnp.where(pred, v, s[index])), store, value
    )


@dataclasses.dataclass(frozen=True)
class Static:
    """What sets shapes, loop lengths and Python branches of the compiled program.

    Everything else about a run is a traced leaf of HParams. Two experiments with
    equal Static share one compilation (jit caches on it), whatever their seeds,
    algorithms, τ values or learning rates.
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

    @classmethod
    def from_config(cls, config: Config) -> "Static":
        return cls(**{f.name: getattr(config, f.name) for f in dataclasses.fields(cls)})


class Program:
    """The pure functions of one experiment's compiled program, closed over Static.

    Hashable by its Static, so it can be a static argument of `jax.jit`.
    """

    def __init__(self, static: Static):
        self.config = static
        self.env, self.env_params = envs.make(static.env, static.episode_cap, static.backend)
        self.env_backend = getattr(self.env, "backend", "jax")  # "native" or "jax"
        self.num_actions = self.env.action_space(self.env_params).n
        self.obs_shape = tuple(self.env.observation_space(self.env_params).shape)
        self.network = QNetwork(
            num_actions=self.num_actions,
            hidden=tuple(static.hidden),
            matmul_dtype=jnp.dtype(static.matmul_dtype),
            initializer=static.init,
        )

    def __hash__(self) -> int:
        return hash(self.config)

    def __eq__(self, other) -> bool:
        return isinstance(other, Program) and other.config == self.config

    def init(self, hparams: HParams) -> TrainState:
        return jax.vmap(self._init_run)(hparams)

    # -- one run ------------------------------------------------------------------

    def _init_run(self, hp: HParams) -> TrainState:
        c = self.config
        key = jax.random.fold_in(jax.random.key(hp.root_seed), hp.seed)
        key, k_net, k_env, k_eval = jax.random.split(key, 4)
        params = self.network.init(k_net, jnp.zeros(self.obs_shape, jnp.float32))
        obs, env_state = self.env.reset(k_env, self.env_params)
        slots = EvalSlots(
            params=jax.tree.map(lambda p: jnp.zeros((c.eval_slots, *p.shape), p.dtype), params),
            episode=jnp.zeros((c.eval_slots,), jnp.int32),
            env_step=jnp.zeros((c.eval_slots,), jnp.int32),
            flags=jnp.zeros((c.eval_slots,), jnp.int32),
            count=jnp.int32(0),
        )
        # The untrained policy is evaluation point 0 of both schedules.
        first_flags = jnp.where(hp.eval_every_episodes > 0, EVAL_BY_EPISODE, 0) | jnp.where(
            hp.eval_every_steps > 0, EVAL_BY_STEP, 0
        )
        slots = self._snapshot(slots, params, jnp.int32(0), jnp.int32(0), first_flags)
        return TrainState(
            params=params,
            target_params=params,
            opt_state=make_optimizer(hp, self.config.clip).init(params),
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
            episode_log=self._empty_log(),
            diagnostics=Diagnostics(*(jnp.float32(0.0) for _ in range(4))),
        )

    def _empty_log(self) -> EpisodeLog:
        n = self.config.episode_slots
        return EpisodeLog(
            returns=jnp.zeros((n,), jnp.float32),
            lengths=jnp.zeros((n,), jnp.int32),
            end_step=jnp.zeros((n,), jnp.int32),
            count=jnp.int32(0),
        )

    @staticmethod
    def _snapshot(slots: EvalSlots, params, episode, env_step, flags) -> EvalSlots:
        take = flags != 0
        i = jnp.minimum(slots.count, slots.episode.shape[0] - 1)
        return EvalSlots(
            params=_write_slot(slots.params, i, params, take),
            episode=_write_slot(slots.episode, i, episode, take),
            env_step=_write_slot(slots.env_step, i, env_step, take),
            flags=_write_slot(slots.flags, i, flags, take),
            count=slots.count + take.astype(jnp.int32),
        )

    def _act(self, state: TrainState, hp: HParams):
        """Table 1 steps 5–7 for one run: act ε-greedily and step the env (auto-reset).

        Returns (state, row, learn_key, eval_flags): the state advanced by one env
        step with its episode bookkeeping, the transition to store (step 8), a key for
        the update, and the EVAL_* bits of the snapshots this step calls for.
        """
        key, k_act, k_env, k_learn = jax.random.split(state.key, 4)
        eps = epsilon(hp, state.step)
        q = self.network.apply(state.params, state.obs)
        action = epsilon_greedy(k_act, q, eps)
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
            returns=_write_slot(log.returns, log.count, episode_return, done),
            lengths=_write_slot(log.lengths, log.count, episode_length, done),
            end_step=_write_slot(log.end_step, log.count, step, done),
            count=log.count + done.astype(jnp.int32),
        )
        episodes = state.episodes + done.astype(jnp.int32)
        # Which evaluation schedules this step completes (a period of 0 turns one off).
        every_episodes = jnp.maximum(hp.eval_every_episodes, 1)
        every_steps = jnp.maximum(hp.eval_every_steps, 1)
        flags = (
            jnp.where((hp.eval_every_episodes > 0) & done & (episodes % every_episodes == 0), EVAL_BY_EPISODE, 0)
            | jnp.where((hp.eval_every_steps > 0) & (step % every_steps == 0), EVAL_BY_STEP, 0)
            | jnp.where(hp.eval_final & (step == hp.total_steps), EVAL_FINAL, 0)
        )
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
        return state, row, k_learn, flags

    def _learn(self, params, target_params, opt_state, buffer, diagnostics, step, key, hp: HParams):
        """Table 1 steps 9–15 for one run: sample, mixed target, one clipped Adam step."""
        k_sample, k_next = jax.random.split(key)
        batch = replay.sample(buffer, k_sample, self.config.batch_size, step)
        (loss, (beta, q_taken)), grads = jax.value_and_grad(minibatch_loss, argnums=1, has_aux=True)(
            self.network, params, target_params, batch, k_next, hp, epsilon(hp, step - 1)
        )
        updates, opt_state = make_optimizer(hp, self.config.clip).update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        d = diagnostics
        diagnostics = Diagnostics(
            updates=d.updates + 1.0, loss=d.loss + loss, beta=d.beta + beta, q_taken=d.q_taken + q_taken
        )
        return params, opt_state, diagnostics

    def _step_all(self, s: TrainState, hparams: HParams) -> TrainState:
        """One env step and (once learning has started) one update, for every run.

        Works on the batched state. What happens rarely or for all runs at once
        (learning start, target copies, snapshots) sits under a `lax.cond` on an
        unbatched predicate, so the common step pays nothing for it.
        """
        rows_before = s.step[0]  # all runs step in lockstep
        s, rows, learn_keys, flags = jax.vmap(self._act)(s, hparams)
        # Step 8: store; the write position is shared, so this stays in place.
        buffer = jax.vmap(replay.add, in_axes=(0, 0, None))(s.buffer, rows, rows_before)
        step = rows_before + 1

        learn = jax.vmap(self._learn, in_axes=(0, 0, 0, 0, 0, None, 0, 0))
        params, opt_state, diagnostics = jax.lax.cond(
            step >= jnp.maximum(hparams.learning_starts[0], 1),
            lambda: learn(s.params, s.target_params, s.opt_state, buffer, s.diagnostics, step, learn_keys, hparams),
            lambda: (s.params, s.opt_state, s.diagnostics),
        )

        # Step 16: hard target copy every C steps (C may differ per run).
        copy = step % hparams.target_period == 0
        target_params = jax.lax.cond(
            jnp.any(copy),
            lambda: jax.vmap(_select)(copy, params, s.target_params),
            lambda: s.target_params,
        )
        slots = jax.lax.cond(
            jnp.any(flags != 0),
            lambda: jax.vmap(self._snapshot)(s.eval_slots, params, s.episodes, s.step, flags),
            lambda: s.eval_slots,
        )
        return s.replace(
            params=params,
            target_params=target_params,
            opt_state=opt_state,
            buffer=buffer,
            eval_slots=slots,
            diagnostics=diagnostics,
        )

    def _evaluate(
        self, slots: EvalSlots, eval_key: jax.Array, hp: HParams, wave: int | None = None
    ) -> jax.Array:
        """Returns of `eval_episodes` greedy episodes per snapshot slot of every run.

        Args: slots, eval_key, hp with leading [run] axes; wave (static): snapshots
        evaluated together (default: one per run). Returns f32 [run, slots,
        eval_episodes]; unused slots (index >= count) score 0.

        The used (run, slot) snapshots are packed into a queue and evaluated `wave`
        at a time, so a chunk that took one snapshot per run costs one wave whatever
        `eval_slots` is. A wave's episodes are one flat batch of lanes: the policy
        runs per snapshot on its lanes, and the environment steps only the lanes
        whose episode is still running (`lanes.where_lanes`), in sub-batches of the
        env's `lane_capacity` (where it has one), so a few long episodes do not pay
        for a whole pool. Every episode ends by the env's time limit, so each loop
        is bounded. A snapshot's returns depend on nothing but its run's key, its
        step and its parameters: not on the other snapshots of its wave.
        """
        c = self.config
        n_runs = eval_key.shape[0]
        n_slots, n_eps = c.eval_slots, c.eval_episodes
        n_jobs = n_runs * n_slots
        wave = min(wave or n_runs, n_jobs)
        n_lanes = wave * n_eps
        flat = lambda x: x.reshape((n_lanes,) + x.shape[2:])  # noqa: E731
        grouped = lambda x: x.reshape((wave, n_eps) + x.shape[1:])  # noqa: E731
        jobs = lambda x: x.reshape((n_jobs,) + x.shape[2:])  # noqa: E731  [run, slots, ...] -> [job, ...]
        split_per_episode = jax.vmap(lambda k: jax.random.split(k, n_eps))
        capacity = getattr(self.env, "lane_capacity", None)
        # Never wider than the wave, but always whole vectors: a snapshot's returns
        # must not change with the number of runs beside it.
        capacity = lanes.sub_batch_width(n_lanes, capacity) if capacity else None

        # A snapshot's randomness is a function of the run and the step it was taken
        # at, never of where a chunk happened to end: so a run's results do not depend
        # on the other runs it is trained with.
        keys = jax.vmap(jax.vmap(jax.random.fold_in, in_axes=(None, 0)))(eval_key, slots.env_step)
        keys, k_reset = jnp.moveaxis(jax.vmap(jax.vmap(jax.random.split))(keys), 2, 0)  # [run, slots]
        used = jobs(jnp.arange(n_slots)[None, :] < slots.count[:, None])
        # The used jobs first, then padding (n_jobs) up to a whole number of waves.
        (queue,) = jnp.nonzero(used, size=-(-n_jobs // wave) * wave, fill_value=n_jobs)
        job_eps = jobs(jnp.broadcast_to(hp.eval_epsilon[:, None], (n_runs, n_slots)))
        job_params, job_keys, job_reset = jax.tree.map(jobs, (slots.params, keys, k_reset))
        reset = lambda k: self.env.reset(k, self.env_params)  # noqa: E731
        policy = jax.vmap(self.network.apply)  # [wave]: [eps, obs] -> [eps, A]
        greedy = jax.vmap(epsilon_greedy)

        def step(key, env_state, action):
            obs, env_state, reward, terminated, truncated, _ = self.env.step(
                key, env_state, action, self.env_params
            )
            return obs, env_state, reward.astype(jnp.float32), terminated | truncated

        def evaluate_wave(w, returns):
            idx = jax.lax.dynamic_slice_in_dim(queue, w * wave, wave)  # [wave] jobs; n_jobs is padding
            valid = idx < n_jobs
            take = lambda x: x[jnp.minimum(idx, n_jobs - 1)]  # noqa: E731
            params, keys, k_reset, eps = jax.tree.map(take, (job_params, job_keys, job_reset, job_eps))
            alive = flat(jnp.broadcast_to(valid[:, None], (wave, n_eps)))
            reset_keys = flat(split_per_episode(k_reset))
            blank = jax.tree.map(
                lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(jax.vmap(reset), reset_keys)
            )
            obs, env_state = lanes.where_lanes(alive, reset, (reset_keys,), blank, capacity)

            def body(carry):
                # One key per snapshot and iteration, split for all its episodes at
                # once: few PRNG call sites keep the program quick to compile.
                obs, env_state, keys, alive, total = carry
                keys, k_act, k_env = jnp.moveaxis(jax.vmap(lambda k: jax.random.split(k, 3))(keys), 1, 0)
                q = policy(params, grouped(obs).astype(jnp.float32))  # [wave, eps, A]
                action = flat(greedy(k_act, q, eps))
                stay = (obs, env_state, jnp.zeros((n_lanes,), jnp.float32), ~alive)
                obs, env_state, reward, done = lanes.where_lanes(
                    alive, step, (flat(split_per_episode(k_env)), env_state, action), stay, capacity
                )
                total = total + jnp.where(alive, reward, 0.0)
                return obs, env_state, keys, alive & ~done, total

            carry = (obs, env_state, keys, alive, jnp.zeros((n_lanes,), jnp.float32))
            total = jax.lax.while_loop(lambda carry: jnp.any(carry[3]), body, carry)[4]
            return returns.at[idx].set(grouped(total), mode="drop", unique_indices=True)

        n_waves = -(-jnp.sum(used) // wave)
        returns = jax.lax.fori_loop(0, n_waves, evaluate_wave, jnp.zeros((n_jobs, n_eps), jnp.float32))
        return returns.reshape((n_runs, n_slots, n_eps))

    # -- the compiled chunk ---------------------------------------------------------

    def run_chunk(
        self, state: TrainState, hparams: HParams, chunk_steps: jax.Array
    ) -> tuple[TrainState, ChunkMetrics]:
        """Up to `chunk_steps` (traced int32) env steps of every run, then evaluation.

        Args:
          state: TrainState, leaves [run, ...].
          hparams: HParams, leaves [run].
          chunk_steps: [] int32.

        Returns:
          (state, ChunkMetrics with leading [run] axes).
        """
        c = self.config
        start = state.step[0]
        state = state.replace(
            episode_log=jax.vmap(lambda _: self._empty_log())(state.step),
            diagnostics=jax.tree.map(jnp.zeros_like, state.diagnostics),
        )

        def keep_going(carry):
            s = carry
            room = jnp.all(s.eval_slots.count < c.eval_slots) & jnp.all(
                s.episode_log.count < c.episode_slots
            )
            return (s.step[0] - start < chunk_steps) & (s.step[0] < hparams.total_steps[0]) & room

        state = jax.lax.while_loop(keep_going, lambda s: self._step_all(s, hparams), state)

        slots = state.eval_slots
        eval_returns = self._evaluate(slots, state.eval_key, hparams)
        log, diag = state.episode_log, state.diagnostics
        metrics = ChunkMetrics(
            eval_returns=eval_returns,
            eval_episode=slots.episode,
            eval_env_step=slots.env_step,
            eval_flags=slots.flags,
            eval_count=slots.count,
            episode_returns=log.returns,
            episode_lengths=log.lengths,
            episode_end_step=log.end_step,
            episode_count=log.count,
            updates=diag.updates,
            loss_sum=diag.loss,
            beta_sum=diag.beta,
            q_sum=diag.q_taken,
        )
        state = state.replace(eval_slots=slots.replace(count=jnp.zeros_like(slots.count)))
        return state, metrics


compiled_init = jax.jit(Program.init, static_argnums=0)
compiled_run_chunk = jax.jit(Program.run_chunk, static_argnums=0, donate_argnums=1)


