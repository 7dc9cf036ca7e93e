"""rejax 0.1.3 DQN, run by peers.py inside its own venv (rejax needs gymnax 0.0.9).

Set up for a like-for-like comparison: `DQN.create`, then the 64x64 swish agent swapped for the
paper's 2x100 ReLU, vanilla DQN target (ddqn=False), hard target copy every 300 steps
(polyak=0 with target_update_freq=300), runs vmapped with `jax.vmap(algo.train)`.
rejax's `max_grad_norm` feeds `optax.clip`, which clips each gradient *element* at 10;
we keep that (same cost as a global-norm clip, different meaning).
Evaluation is replaced by a no-op so only training is timed.

Timing: `algo.train(train_state=ts)` continues a run, so one compiled chunk of
`chunk` env steps per run is called once to warm up (filling the buffer past
learning starts) and then `repeats` times; every timed env step does one update.
With --sampler uniform, `ReplayBuffer.sample` (weighted choice without replacement
over the whole buffer) is monkeypatched to uniform `randint` over the filled part.
"""

from __future__ import annotations

import time
from functools import partial

import jax
import jax.numpy as jnp
from flax import linen as nn

import _timing

A = _timing.args()

from rejax import DQN  # noqa: E402
from rejax import buffers  # noqa: E402
from rejax.networks import DiscreteQNetwork, EpsilonGreedyPolicy  # noqa: E402

if A["sampler"] == "uniform":

    @partial(jax.jit, static_argnames=("num",))
    def _uniform_sample(self, num, rng):
        idx = jax.random.randint(rng, (num,), 0, self.num_entries)
        return jax.tree.map(lambda arr: arr[idx], self.data)

    buffers.ReplayBuffer.sample = _uniform_sample


def make_algo(chunk: int):
    algo = DQN.create(
        env="CartPole-v1",
        total_timesteps=chunk,
        eval_freq=chunk,
        skip_initial_evaluation=True,
        fill_buffer=A["learning_starts"],
        batch_size=A["batch"],
        buffer_size=A["buffer_size"],
        learning_rate=A["lr"],
        gamma=0.99,
        target_update_freq=A["target_period"],
        polyak=0.0,
        ddqn=False,
        max_grad_norm=10.0,
        eps_start=0.5,
        eps_end=0.01,
        exploration_fraction=1.0,
    )
    agent = EpsilonGreedyPolicy(DiscreteQNetwork)(
        hidden_layer_sizes=tuple(A["hidden"]), action_dim=2, activation=nn.relu
    )
    return algo.replace(agent=agent, eval_callback=lambda algo, ts, rng: jnp.zeros(()))


def main():
    runs, chunk = A["runs"], A["chunk"]
    algo = make_algo(chunk)
    keys = jax.random.split(jax.random.key(A.get("seed", 0)), runs)
    ts = jax.jit(jax.vmap(algo.init_state))(keys)
    jax.block_until_ready(ts)
    shapes = sorted(x.shape[1:] for x in jax.tree.leaves(ts.q_ts.params) if x.ndim == 3)
    assert shapes == sorted([(4, A["hidden"][0]), *zip(A["hidden"][:-1], A["hidden"][1:]), (A["hidden"][-1], 2)]), shapes

    chunk_fn = jax.jit(jax.vmap(lambda ts: algo.train(train_state=ts)[0]), donate_argnums=0)
    t0 = time.perf_counter()
    compiled = chunk_fn.lower(ts).compile()
    compile_s = time.perf_counter() - t0

    state = {"ts": ts}

    def call():
        state["ts"] = compiled(state["ts"])
        jax.block_until_ready(state["ts"])

    load0 = _timing.loadavg()
    warm = _timing.timed(call, 1)  # fills the buffer past learning starts
    cpu = []
    times = _timing.timed(call, A["repeats"], cpu)
    steps = runs * chunk
    rec = {
        "system": "rejax" if A["sampler"] == "stock" else "rejax+uniform",
        "algorithm": "dqn",
        "runs": runs,
        "batch": A["batch"],
        "chunk": chunk,
        "compile_s": compile_s,
        "warmup_s": warm[0],
        "loadavg": [load0, _timing.loadavg()],
        "jax": jax.__version__,
        "global_step": int(jnp.max(state["ts"].global_step)),
        **_timing.summarize(times, steps, steps, cpu),
    }
    _timing.emit(rec)


main()
