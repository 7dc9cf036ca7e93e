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

The host only calls `Experiment.run_chunk` again and again; it never steps an
environment or an agent itself. Algorithms differ only by traced scalars
(`losses.mixed_td_errors`), so DQN, DSN and VBDSQN runs share every instruction and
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
import functools
import os
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from vbdsqn_jax import buffer as replay
from vbdsqn_jax import envs, lanes, losses
from vbdsqn_jax.config import ALGORITHMS, Config
from vbdsqn_jax.networks import QNetwork, online_pair

# Fast paths (benchmarks/README.md). Read when a program is traced, so a
# benchmark can A/B them; each computes what the plain path computes.
# FUSED_ONLINE_PASS: Q(s; θ) and Q(s'; θ) in one forward pass over 2B rows, backward
#   over the B rows of Q(s; θ) only (`networks.online_pair`).
# UNROLLED_THREEFRY: XLA:CPU gets JAX's *rolled* threefry (a 5-trip while loop per
#   random draw, ~16 per env step); the unrolled lowering (JAX's GPU one) is the same
#   function, compiles faster here and runs without the loop overhead. It is a
#   process-wide lowering rule, registered when a Program is built.
FUSED_ONLINE_PASS = True
UNROLLED_THREEFRY = True


def use_threefry_lowering(unrolled: bool) -> bool:
    """Registers JAX's unrolled (or, with False, its default rolled) threefry lowering for CPU.

    Same bits either way (both lower `threefry2x32_p`). Uses a private JAX module;
    returns False, changing nothing, where that has moved.
    """
    try:
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32 as tf

        rule = tf._threefry2x32_lowering_rule if unrolled else tf._threefry2x32_cpu_lowering_rule
        mlir.register_lowering(tf.threefry2x32_p, rule, platform="cpu")
    except (ImportError, AttributeError):
        return False
    return True


# Bits of `EvalSlots.flags`: why a snapshot was taken.
EVAL_BY_EPISODE = 1
EVAL_BY_STEP = 2
EVAL_FINAL = 4


@struct.dataclass
class HParams:
    """Per-run numbers, all traced. Every leaf has shape [] per run ([run] stacked)."""

    root_seed: jax.Array  # int32: config.seed
    seed: jax.Array  # int32: run key = fold_in(key(root_seed), seed)
    lr: jax.Array
    adam_b1: jax.Array
    adam_b2: jax.Array
    adam_eps: jax.Array
    max_grad_norm: jax.Array
    gamma: jax.Array
    tau: jax.Array
    max_weight: jax.Array  # weight of the DQN max target in y_off
    beta_dynamic: jax.Array  # 1: β from value difference (VBDSQN)
    beta_constant: jax.Array  # β when beta_dynamic = 0
    eps_start: jax.Array
    eps_end: jax.Array
    eps_decay_steps: jax.Array
    target_period: jax.Array  # int32
    total_steps: jax.Array  # int32; shared by all runs (the loop's budget)
    learning_starts: jax.Array  # int32; shared by all runs (it gates the vmapped update)
    eval_every_episodes: jax.Array  # int32; 0 = off
    eval_every_steps: jax.Array  # int32; 0 = off
    eval_final: jax.Array  # bool
    eval_epsilon: jax.Array


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """What distinguishes one run; `tau` is None for algorithms that do not use τ."""

    index: int
    algorithm: str
    tau: float | None
    seed: int


@struct.dataclass
class EvalSlots:
    """Parameter snapshots waiting for evaluation. Leaves [slots, ...] per run."""

    params: Any
    episode: jax.Array  # int32 [slots]: training episodes completed at the snapshot
    env_step: jax.Array  # int32 [slots]: env steps done at the snapshot
    flags: jax.Array  # int32 [slots]: EVAL_* bits
    count: jax.Array  # int32 []: slots in use


@struct.dataclass
class EpisodeLog:
    """Training episodes completed during the current chunk. Leaves [slots] per run."""

    returns: jax.Array
    lengths: jax.Array  # int32
    end_step: jax.Array  # int32: env step at which the episode ended
    count: jax.Array  # int32 []


@struct.dataclass
class Diagnostics:
    """Sums over the gradient updates of the current chunk (per run, shape [])."""

    updates: jax.Array
    loss: jax.Array
    beta: jax.Array
    q_taken: jax.Array  # mean Q(s_j, a_j) of the minibatch: watches over-estimation


@struct.dataclass
class TrainState:
    """Everything that changes during training, for one run ([run, ...] stacked)."""

    params: Any
    target_params: Any
    opt_state: Any
    buffer: replay.Transition  # leaves [buffer_size, ...]; row i = i-th step mod capacity
    env_state: Any
    obs: jax.Array
    key: jax.Array  # the training stream: split once per env step
    eval_key: jax.Array  # constant; snapshot at step t is evaluated with fold_in(eval_key, t)
    step: jax.Array  # int32: env steps done
    episodes: jax.Array  # int32: training episodes completed
    episode_return: jax.Array
    episode_length: jax.Array  # int32
    eval_slots: EvalSlots
    episode_log: EpisodeLog
    diagnostics: Diagnostics


class ChunkMetrics(NamedTuple):
    """What one chunk returns to the host. Leading axes: [run, ...].

    eval_returns [run, eval_slots, eval_episodes]; eval_episode, eval_env_step,
    eval_flags [run, eval_slots]; eval_count [run] (slots valid, first ones).
    episode_returns, episode_lengths, episode_end_step [run, episode_slots];
    episode_count [run]. updates, loss_sum, beta_sum, q_sum [run].
    """

    eval_returns: jax.Array
    eval_episode: jax.Array
    eval_env_step: jax.Array
    eval_flags: jax.Array
    eval_count: jax.Array
    episode_returns: jax.Array
    episode_lengths: jax.Array
    episode_end_step: jax.Array
    episode_count: jax.Array
    updates: jax.Array
    loss_sum: jax.Array
    beta_sum: jax.Array
    q_sum: jax.Array


def run_specs(config: Config) -> tuple[RunSpec, ...]:
    """The runs axis: algorithms × τ values (τ-using algorithms only) × seeds."""
    specs = []
    for name in config.algorithms:
        taus = config.taus if ALGORITHMS[name].uses_tau else (None,)
        for tau in taus:
            for seed in range(config.seeds):
                specs.append(RunSpec(len(specs), name, tau, seed))
    return tuple(specs)


def make_hparams(config: Config, runs: tuple[RunSpec, ...]) -> HParams:
    """Stacks the traced numbers of every run: leaves of shape [run]."""
    rows = []
    for run in runs:
        algo = ALGORITHMS[run.algorithm]
        beta_constant = config.fixed_beta if algo.beta_constant is None else algo.beta_constant
        rows.append(
            dict(
                root_seed=config.seed,
                seed=run.seed,
                lr=config.lr,
                adam_b1=config.adam_b1,
                adam_b2=config.adam_b2,
                adam_eps=config.adam_eps,
                max_grad_norm=config.max_grad_norm,
                gamma=config.gamma,
                # τ-free algorithms still get a finite τ: their β term is multiplied by 0.
                tau=config.tau if run.tau is None else run.tau,
                max_weight=algo.max_weight,
                beta_dynamic=algo.beta_dynamic,
                beta_constant=beta_constant,
                eps_start=config.eps_start,
                eps_end=config.eps_end,
                eps_decay_steps=config.decay_steps,
                target_period=config.target_period,
                total_steps=config.total_steps,
                learning_starts=config.learning_starts,
                eval_every_episodes=config.eval_every_episodes,
                eval_every_steps=config.eval_every_steps,
                eval_final=config.eval_final,
                eval_epsilon=config.eval_epsilon,
            )
        )
    int_fields = {"root_seed", "seed", "target_period", "total_steps", "learning_starts",
                  "eval_every_episodes", "eval_every_steps"}
    dtype = lambda name: jnp.int32 if name in int_fields else jnp.bool_ if name == "eval_final" else jnp.float32
    columns = {
        f.name: jnp.asarray(np.array([r[f.name] for r in rows]), dtype(f.name))
        for f in dataclasses.fields(HParams)
    }
    return HParams(**columns)


def epsilon(hp: HParams, step: jax.Array) -> jax.Array:
    """Linear ε from eps_start to eps_end over eps_decay_steps, then constant (Section 3)."""
    frac = jnp.clip(step.astype(jnp.float32) / hp.eps_decay_steps, 0.0, 1.0)
    return hp.eps_start + frac * (hp.eps_end - hp.eps_start)


def epsilon_greedy(key: jax.Array, q: jax.Array, eps: jax.Array) -> jax.Array:
    """ε-greedy actions for Q-values [..., A] -> int32 [...] (Table 1, steps 5 and 11).

    One uniform draw per action decides explore-or-not and, if exploring, which
    action (`floor(u · A)` is uniform over the A actions): a single PRNG call, which
    matters for compile time under nested vmaps.
    """
    u = jax.random.uniform(key, (*q.shape[:-1], 2))
    num_actions = q.shape[-1]
    random_action = jnp.minimum(jnp.floor(u[..., 1] * num_actions), num_actions - 1).astype(jnp.int32)
    return jnp.where(u[..., 0] < eps, random_action, jnp.argmax(q, axis=-1).astype(jnp.int32))


def clip_transform(max_value, mode: str = "global_norm") -> optax.GradientTransformation:
    """The paper's "gradients were clipped at 10", in one of two readings: rescale
    the whole gradient to global norm <= max_value ("global_norm"), or clip every
    element to [-max_value, max_value] ("value"). mode is static."""
    if mode == "global_norm":
        return optax.clip_by_global_norm(max_value)
    if mode == "value":
        return optax.clip(max_value)
    raise ValueError(f"unknown clip mode {mode!r}; valid: global_norm, value")


def make_optimizer(hp: HParams, clip: str = "global_norm") -> optax.GradientTransformation:
    """Adam after gradient clipping (Section 3), built from traced numbers.

    `optax.adam(lr)` with the learning rate folded into the chain, so lr, β1, β2 and
    the clip threshold can differ per run inside one vmapped program; the optimizer
    state does not depend on them. clip: static, see `clip_transform`.
    """
    return optax.chain(
        clip_transform(hp.max_grad_norm, clip),
        optax.scale_by_adam(b1=hp.adam_b1, b2=hp.adam_b2, eps=hp.adam_eps),
        optax.scale_by_learning_rate(hp.lr),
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
        self.env, self.env_params = envs.make(static.env)
        self.num_actions = self.env.action_space(self.env_params).n
        self.obs_shape = tuple(self.env.observation_space(self.env_params).shape)
        self.network = QNetwork(
            num_actions=self.num_actions,
            hidden=tuple(static.hidden),
            matmul_dtype=jnp.dtype(static.matmul_dtype),
            initializer=static.init,
        )
        if UNROLLED_THREEFRY:
            use_threefry_lowering(True)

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

    def _loss(self, params, target_params, batch: replay.Transition, key, hp: HParams, eps):
        """MSE of the mixed TD error on a minibatch (Table 1, steps 9–15). Returns (loss, aux)."""
        if FUSED_ONLINE_PASS:
            q_tm1, q_t_selector = online_pair(params, batch.obs, batch.next_obs, self.network.matmul_dtype)
        else:
            q_tm1 = self.network.apply(params, batch.obs)  # [B, A]
            q_t_selector = jax.lax.stop_gradient(self.network.apply(params, batch.next_obs))
        q_t_value = self.network.apply(target_params, batch.next_obs)
        a_t = epsilon_greedy(key, q_t_selector, eps)  # step 11: redrawn at update time
        discount_t = hp.gamma * (1.0 - batch.terminated.astype(jnp.float32))
        td, beta = losses.mixed_td_errors(
            q_tm1, batch.action, batch.reward, discount_t, q_t_value, q_t_selector, a_t,
            hp.tau, hp.beta_dynamic, hp.beta_constant, hp.max_weight,
        )
        q_taken = jnp.take_along_axis(q_tm1, batch.action[:, None], axis=1)
        return losses.mse_loss(td), (jnp.mean(beta), jnp.mean(q_taken))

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
        (loss, (beta, q_taken)), grads = jax.value_and_grad(self._loss, has_aux=True)(
            params, target_params, batch, k_next, hp, epsilon(hp, step - 1)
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

    def _evaluate(self, slots: EvalSlots, eval_key: jax.Array, hp: HParams) -> jax.Array:
        """Returns of `eval_episodes` greedy episodes per snapshot slot of every run.

        Args: slots, eval_key, hp with leading [run] axes. Returns f32
        [run, slots, eval_episodes]; unused slots (index >= count) score 0.

        The episodes of all runs and slots are one flat batch of lanes. The policy
        runs per (run, slot) on its lanes; the environment steps only the lanes whose
        episode is still running (`lanes.where_lanes`), so evaluation costs what the
        used slots' episodes cost, and a finished or unused lane does no physics.
        Every episode ends by the env's time limit, so the loop is bounded.
        """
        c = self.config
        n_runs = eval_key.shape[0]
        n_slots, n_eps = c.eval_slots, c.eval_episodes
        n_lanes = n_runs * n_slots * n_eps
        flat = lambda x: x.reshape((n_lanes,) + x.shape[3:])  # noqa: E731
        grouped = lambda x: x.reshape((n_runs, n_slots, n_eps) + x.shape[1:])  # noqa: E731
        split_per_episode = jax.vmap(jax.vmap(lambda k: jax.random.split(k, n_eps)))

        # A snapshot's randomness is a function of the run and the step it was taken
        # at, never of where a chunk happened to end: so a run's results do not depend
        # on the other runs it is trained with.
        keys = jax.vmap(jax.vmap(jax.random.fold_in, in_axes=(None, 0)))(eval_key, slots.env_step)
        keys, k_reset = jnp.moveaxis(jax.vmap(jax.vmap(jax.random.split))(keys), 2, 0)  # [run, slots]
        used = jnp.arange(n_slots)[None, :] < slots.count[:, None]
        alive = flat(jnp.broadcast_to(used[:, :, None], (n_runs, n_slots, n_eps)))
        reset = lambda k: self.env.reset(k, self.env_params)  # noqa: E731
        reset_keys = flat(split_per_episode(k_reset))
        blank = jax.tree.map(
            lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(jax.vmap(reset), reset_keys)
        )
        obs, env_state = lanes.where_lanes(alive, reset, (reset_keys,), blank)
        policy = jax.vmap(jax.vmap(self.network.apply))  # [run, slots]: [eps, obs] -> [eps, A]
        greedy = jax.vmap(jax.vmap(epsilon_greedy, in_axes=(0, 0, None)))

        def step(key, env_state, action):
            obs, env_state, reward, terminated, truncated, _ = self.env.step(
                key, env_state, action, self.env_params
            )
            return obs, env_state, reward.astype(jnp.float32), terminated | truncated

        def body(carry):
            # One key per slot and iteration, split for all its episodes at once: few
            # PRNG call sites keep the program quick to compile.
            obs, env_state, keys, alive, returns = carry
            keys, k_act, k_env = jnp.moveaxis(
                jax.vmap(jax.vmap(lambda k: jax.random.split(k, 3)))(keys), 2, 0
            )
            q = policy(slots.params, grouped(obs).astype(jnp.float32))  # [run, slots, eps, A]
            action = flat(greedy(k_act, q, hp.eval_epsilon))
            stay = (obs, env_state, jnp.zeros((n_lanes,), jnp.float32), ~alive)
            obs, env_state, reward, done = lanes.where_lanes(
                alive, step, (flat(split_per_episode(k_env)), env_state, action), stay
            )
            returns = returns + jnp.where(alive, reward, 0.0)
            return obs, env_state, keys, alive & ~done, returns

        carry = (obs, env_state, keys, alive, jnp.zeros((n_lanes,), jnp.float32))
        carry = jax.lax.while_loop(lambda carry: jnp.any(carry[3]), body, carry)
        return grouped(carry[4])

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


_init = jax.jit(Program.init, static_argnums=0)
_run_chunk = jax.jit(Program.run_chunk, static_argnums=0, donate_argnums=1)


@functools.lru_cache(maxsize=None)
def _sharded(program: Program, devices: tuple) -> tuple[Callable, Callable, NamedSharding]:
    """init and run_chunk with the runs axis split over `devices`.

    Each device trains its block of runs with its own while loop: runs never talk
    to each other, so no collective is needed, and a device whose block needs an
    early chunk end does not stop the others. Results are the same as on one device
    (a run's randomness depends on nothing but itself).
    """
    mesh = Mesh(np.array(devices), ("runs",))
    runs = PartitionSpec("runs")
    init = jax.jit(
        jax.shard_map(program.init, mesh=mesh, in_specs=(runs,), out_specs=runs, check_vma=False)
    )
    chunk = jax.jit(
        jax.shard_map(
            program.run_chunk,
            mesh=mesh,
            in_specs=(runs, runs, PartitionSpec()),
            out_specs=(runs, runs),
            check_vma=False,
        ),
        donate_argnums=0,
    )
    return init, chunk, NamedSharding(mesh, runs)


def to_host(tree):
    """The values of a pytree of arrays as numpy, whole: with several processes
    (`jax.distributed`) each process holds only its devices' runs, and the pieces are
    gathered from all of them (every process must call this together)."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


class DeviceError(ValueError):
    """The config asks for more devices than JAX has; the message says what to do."""


def resolve_devices(requested: int) -> int:
    """Devices to split the runs axis over: `requested`, or every device for 0 (with
    `jax.distributed`, the devices of every process)."""
    available = len(jax.devices())
    if requested == 0:
        return available
    if requested > available:
        raise DeviceError(
            f"the config asks for {requested} devices but JAX has {available}; call "
            f"vbdsqn_jax.use_cpu_cores({requested}) before JAX runs anything (the sweep CLI does), "
            "or set devices to at most that"
        )
    return requested


def use_cpu_cores(count: int | None = None) -> int:
    """Makes XLA:CPU expose `count` devices (default: every core) so that one
    experiment can spread its runs over the cores; returns the device count.

    XLA runs one program's small matmuls on about one core, so runs split over
    devices are ~1.8-2x faster on 2 cores (benchmarks/README.md). Must be called
    before JAX runs anything; later it leaves the devices as they are.
    """
    count = count or os.cpu_count() or 1
    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:
        pass  # backends already initialised: keep what they have
    return len(jax.devices())


class Experiment:
    """An experiment ready to run: its runs, their hyper-parameters, the program.

    With several devices the runs axis is split over them; if the run count does not
    divide evenly it is padded with copies of the last run, whose results are
    dropped (`num_runs` counts real runs, the state's leading axis all of them).

    Attributes:
      config: the Config.
      runs: one RunSpec per (real) run, in the order of the [run] axis.
      hparams: HParams with leaves [padded runs].
      program: the Program (env, network and the pure step functions).
      num_devices: devices the runs axis is split over.
    """

    def __init__(self, config: Config):
        self.config = config
        self.runs = run_specs(config)
        self.program = Program(Static.from_config(config))
        self.num_devices = min(resolve_devices(config.devices), len(self.runs))
        padded = -(-len(self.runs) // self.num_devices) * self.num_devices
        specs = self.runs + (self.runs[-1],) * (padded - len(self.runs))
        hparams = make_hparams(config, specs)
        if self.num_devices > 1:
            devices = tuple(jax.devices()[: self.num_devices])
            self._init, self._chunk, self.sharding = _sharded(self.program, devices)
            hparams = jax.device_put(hparams, self.sharding)
        else:
            self._init = functools.partial(_init, self.program)
            self._chunk = functools.partial(_run_chunk, self.program)
            self.sharding = None
        self.hparams = hparams

    @property
    def num_runs(self) -> int:
        return len(self.runs)

    @property
    def env(self):
        return self.program.env

    @property
    def env_params(self):
        return self.program.env_params

    @property
    def network(self) -> QNetwork:
        return self.program.network

    def init(self) -> TrainState:
        """The initial TrainState of every run (leaves [run, ...])."""
        return self._init(self.hparams)

    def place(self, state: TrainState) -> TrainState:
        """Puts a state (e.g. read from a checkpoint) where `run_chunk` expects it."""
        return state if self.sharding is None else jax.device_put(state, self.sharding)

    def run_chunk(self, state: TrainState) -> tuple[TrainState, ChunkMetrics]:
        """Advances every run by up to `chunk_steps` env steps, then evaluates.

        A chunk ends early when a run's evaluation snapshots or episode log are full
        (on several devices, per device). The input state is donated (its memory is
        reused): do not use it again.
        """
        return self._chunk(state, self.hparams, jnp.int32(self.config.chunk_steps))

    def lower(self, state: TrainState):
        """`run_chunk` lowered for `state`; `.compile()` it to time compilation. The
        compiled function takes `(state, hparams, chunk_steps)`."""
        args = (state, self.hparams, jnp.int32(self.config.chunk_steps))
        if self.sharding is None:
            return _run_chunk.lower(self.program, *args)
        return self._chunk.lower(*args)

    def env_steps(self, state: TrainState) -> np.ndarray:
        """[run] env steps done by each (real) run."""
        return np.asarray(to_host(state.step))[: self.num_runs]

    def done(self, state: TrainState) -> bool:
        """Whether every run has reached `total_steps`."""
        return int(self.env_steps(state).min()) >= self.config.total_steps
