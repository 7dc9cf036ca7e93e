"""A/B: one-hot picks instead of index gathers in the loss, by monkeypatching losses.mixed_td_errors.

Usage: .venv/bin/python benchmarks/ab_onehot_loss.py RUNS CHUNK BATCH REPEATS   (e.g. 30 1000 32 7)
"""
import time, os, sys
import jax, jax.numpy as jnp, numpy as np
from vbdsqn_jax import losses, train
from vbdsqn_jax.config import Config
orig = losses.mixed_td_errors

def pick(q, a):
    return jnp.sum(q * jax.nn.one_hot(a, q.shape[-1], dtype=q.dtype), axis=-1)

def onehot_mixed(q_tm1, a_tm1, r_t, discount_t, q_t_value, q_t_selector, a_t, tau, beta_dynamic, beta_constant, max_weight):
    q_a = pick(q_tm1, a_tm1)
    beta_dyn = losses.value_difference_beta(q_a, pick(q_t_selector, a_t), tau)
    beta = beta_dynamic * beta_dyn + (1.0 - beta_dynamic) * beta_constant
    y_max = r_t + discount_t * jnp.max(q_t_value, -1)
    y_double = r_t + discount_t * pick(q_t_value, jnp.argmax(q_t_selector, -1))
    y_off = max_weight * y_max + (1.0 - max_weight) * y_double
    y_sarsa = r_t + discount_t * pick(q_t_value, a_t)
    target = (1.0 - beta) * y_off + beta * y_sarsa
    return jax.lax.stop_gradient(target) - q_a, beta

runs, chunk, batch = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
cfg = Config(env="CartPole-v1", algorithms=("vbdsqn",), seeds=runs, total_steps=chunk * 1000, batch_size=batch,
             chunk_steps=chunk, eval_every_episodes=0, eval_final=False, episode_slots=chunk // 8 + 2)
V = {}
for name, fn in [("gather (main)", orig), ("one-hot", onehot_mixed)]:
    losses.mixed_td_errors = fn
    jax.clear_caches()
    exp = train.Experiment(cfg); s = exp.init(); extra = (exp.hparams, jnp.int32(chunk))
    f = train._run_chunk.lower(exp.program, s, *extra).compile()
    s, m = f(s, *extra); jax.block_until_ready(m)
    V[name] = [f, s, extra, [], jax.tree.map(np.asarray, s.params)]
losses.mixed_td_errors = orig
for _ in range(int(sys.argv[4])):
    for v in V.values():
        t = time.perf_counter(); v[1], m = v[0](v[1], *v[2]); jax.block_until_ready(m); v[3].append(time.perf_counter() - t)
ref = V["gather (main)"][4]
for k, v in V.items():
    dp = max(float(np.max(np.abs(x - y))) for x, y in zip(jax.tree.leaves(v[4]), jax.tree.leaves(ref)))
    print(f"{k:15s} {runs * chunk / np.median(v[3]):9,.0f} env-steps/s  Δparam {dp:.1e}  {[round(x, 2) for x in v[3]]}")
print("load", os.getloadavg())
