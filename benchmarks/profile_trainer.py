"""Per-component cost of one training env step of vbdsqn_jax, by cumulative ablation.

Builds the trainer's step from the trainer's own parts (the gymnax env, QNetwork,
replay.add/sample, losses.mixed_td_errors, make_optimizer) in stages, each stage
adding one component to the previous one, runs each stage as the trainer does (a
`lax.while_loop` over a vmapped step, `runs` runs, `chunk` steps, state donated)
and reports the time per env step of every stage; the differences are the
component costs. The last row is the real `Experiment.run_chunk`, evaluation off,
so the gap between the last stage and it is the trainer's bookkeeping (episode log,
evaluation snapshots, diagnostics, ε schedule, learning-start masking).

Stages are compiled first, then timed round-robin (`--repeats` rounds) so that
machine noise hits every stage alike; medians are reported.

Usage: .venv/bin/python benchmarks/profile_trainer.py [--runs 10] [--batch 32] [--chunk 2000]
Extra XLA flags can be tried with XLA_FLAGS=... in front.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from vbdsqn_jax import buffer as replay
from vbdsqn_jax import losses, train
from vbdsqn_jax.config import Config

STAGES = (
    "env step (random actions)",
    "+ act (Q(s) forward, ε-greedy)",
    "+ buffer write",
    "+ sample minibatch",
    "+ 3 forward passes + loss",
    "+ backward",
    "+ optimizer (clip, Adam) + target copy",
)


def make_stage(exp: train.Experiment, level: int):
    c = exp.config
    env, env_params, net = exp.env, exp.env_params, exp.network

    def act(params, env_state, obs, key, t, hp):
        key, k_act, k_env, k_learn = jax.random.split(key, 4)
        eps = train.epsilon(hp, t)
        if level >= 1:
            q = net.apply(params, obs)
            action = train.epsilon_greedy(k_act, q, eps)
        else:
            action = jax.random.randint(k_act, (), 0, exp.program.num_actions)
        obs2, env_state, reward, terminated, truncated, info = env.step(k_env, env_state, action, env_params)
        row = replay.Transition(obs=obs, action=action, reward=reward.astype(jnp.float32),
                                next_obs=info["final_observation"].astype(jnp.float32), terminated=terminated)
        return env_state, obs2.astype(jnp.float32), key, k_learn, row

    def learn(params, target, opt_state, buf, t, k_learn, acc, hp):
        k_sample, k_next = jax.random.split(k_learn)
        eps = train.epsilon(hp, t)
        if level >= 3:
            batch = replay.sample(buf, k_sample, c.batch_size, t + 1)
            acc = acc + jnp.sum(batch.reward)
        if level >= 4:
            def loss_fn(p):
                q_tm1 = net.apply(p, batch.obs)
                q_sel = jax.lax.stop_gradient(net.apply(p, batch.next_obs))
                q_val = net.apply(target, batch.next_obs)
                a_t = train.epsilon_greedy(k_next, q_sel, eps)
                disc = hp.gamma * (1.0 - batch.terminated.astype(jnp.float32))
                td, beta = losses.mixed_td_errors(q_tm1, batch.action, batch.reward, disc, q_val, q_sel, a_t,
                                                  hp.tau, hp.beta_dynamic, hp.beta_constant, hp.max_weight)
                return losses.mse_loss(td)

            if level == 4:
                acc = acc + loss_fn(params)
            else:
                loss, grads = jax.value_and_grad(loss_fn)(params)
                acc = acc + loss
                if level == 5:
                    params = jax.tree.map(lambda p, g: p - 1e-6 * g, params, grads)
                else:
                    updates, opt_state = train.make_optimizer(hp).update(grads, opt_state, params)
                    params = optax.apply_updates(params, updates)
                    target = train._select((t + 1) % hp.target_period == 0, params, target)
        return params, target, opt_state, acc

    def step_all(carry, hp):
        params, target, opt_state, buf, env_state, obs, key, t, acc = carry
        env_state, obs2, key, k_learn, rows = jax.vmap(act)(params, env_state, obs, key, t, hp)
        if level >= 2:  # as the trainer: one shared write position for all runs
            buf = jax.vmap(replay.add, in_axes=(0, 0, None))(buf, rows, t[0])
        params, target, opt_state, acc = jax.vmap(learn)(params, target, opt_state, buf, t, k_learn, acc, hp)
        return (params, target, opt_state, buf, env_state, obs2, key, t + 1, acc)

    def chunk(carry, hparams):
        start = carry[7][0]
        return jax.lax.while_loop(lambda s: s[7][0] - start < c.chunk_steps,
                                  lambda s: step_all(s, hparams), carry)

    return jax.jit(chunk, donate_argnums=(0,))


def init_carry(exp: train.Experiment, state: train.TrainState):
    R = exp.num_runs
    return (state.params, state.target_params, state.opt_state, state.buffer, state.env_state, state.obs,
            state.key, state.step, jnp.zeros((R,), jnp.float32))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--chunk", type=int, default=2000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--algorithm", default="vbdsqn")
    p.add_argument("--json")
    a = p.parse_args(argv)
    cfg = Config(env="CartPole-v1", algorithms=(a.algorithm,), seeds=a.runs, total_steps=a.chunk * 1000,
                 batch_size=a.batch, chunk_steps=a.chunk, eval_every_episodes=0, eval_final=False,
                 episode_slots=a.chunk // 8 + 2, learning_starts=0)
    exp = train.Experiment(cfg)
    # A filled buffer so sampling reads real rows (the cost does not depend on the contents).
    state = exp.init()
    state, _ = exp.run_chunk(state)
    names = list(STAGES) + ["trainer run_chunk (bookkeeping incl.)"]
    fns, carries, compile_s = [], [], []
    for level in range(len(STAGES)):
        f = make_stage(exp, level)
        carry = jax.tree.map(jnp.copy, init_carry(exp, state))
        t0 = time.perf_counter()
        f = f.lower(carry, exp.hparams).compile()
        compile_s.append(time.perf_counter() - t0)
        carry = f(carry, exp.hparams)
        jax.block_until_ready(carry)
        fns.append(f)
        carries.append(carry)
    t0 = time.perf_counter()
    extra = (exp.hparams, jnp.int32(a.chunk))
    full = train._run_chunk.lower(exp.program, state, *extra).compile()
    compile_s.append(time.perf_counter() - t0)
    state, m = full(state, *extra)
    jax.block_until_ready(m)
    times = [[] for _ in names]
    load0 = os.getloadavg()[0]
    for _ in range(a.repeats):
        for i, f in enumerate(fns):
            t0 = time.perf_counter()
            carries[i] = f(carries[i], exp.hparams)
            jax.block_until_ready(carries[i])
            times[i].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        state, m = full(state, *extra)
        jax.block_until_ready(m)
        times[-1].append(time.perf_counter() - t0)
    med = [float(np.median(t)) for t in times]
    per_step_us = [m_ / a.chunk * 1e6 for m_ in med]
    print(f"runs {a.runs}, batch {a.batch}, chunk {a.chunk}, {a.algorithm}; load {load0:.2f} -> {os.getloadavg()[0]:.2f}")
    print("| stage | µs per env step (all runs) | component µs | env-steps/s summed |")
    print("|---|---|---|---|")
    prev = 0.0
    for n, us in zip(names, per_step_us):
        comp = us - prev if n != names[-1] else us - per_step_us[-2]
        print(f"| {n} | {us:.1f} | {comp:+.1f} | {a.runs * 1e6 / us:,.0f} |")
        prev = us
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"args": vars(a), "stages": names, "us_per_step": per_step_us, "compile_s": compile_s,
                       "loadavg": [load0, os.getloadavg()[0]]}, fh, indent=1)


if __name__ == "__main__":
    main()
