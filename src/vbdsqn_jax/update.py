"""One gradient update of one run: the hot path of every experiment (Table 1, steps 9–15).

    sample → paired forward → TD error → gradient → optimiser

    params, opt_state, metrics = update.learn(agent, params, target_params, opt_state,
                                              buffer, rows_written, key, hp, eps, batch_size)

Every function works on one run (no [run] axis): the trainer vmaps `learn` over its
runs, so one program steps DQN, DSN and VBDSQN together (their targets differ only by
traced coefficients, `losses.adaptive_td_error`). What one update reads: the minibatch
(`batch_size` rows of the replay buffer), the online and target parameters and the
optimiser state. What it computes: Q(s; θ) and Q(s'; θ) (the network's paired forward,
`networks.q_pair`, with the backward pass through Q(s; θ) only), Q̂(s'; θ⁻), the TD
errors, their gradient, a clipped Adam step. What it writes: the parameters, the
optimiser state, and the metrics of `METRICS`.

Where its time goes, and why the paired forward is written as it is, is measured in
benchmarks/README.md ("The update against the cores' own limit"): `benchmarks/update_speed.py`
times it against the cores' own matmul rate.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

from vbdsqn_jax import buffer as replay
from vbdsqn_jax import losses
from vbdsqn_jax.agent import Agent, epsilon_greedy
from vbdsqn_jax.networks import q_pair
from vbdsqn_jax.runs import HParams

# What one update reports, by name: summed over a chunk's updates by the trainer and
# divided by `updates` on the host (`results.Records`). A new metric is one more key
# of `td_loss`'s dict and of this tuple.
METRICS = ("loss", "beta", "q")  # q: mean Q(s_j, a_j) of the minibatch (over-estimation)


def td_loss(agent: Agent, params, target_params, batch: replay.Transition, key: jax.Array, hp: HParams, eps):
    """MSE of the mixed TD error on a minibatch (Table 1, steps 9–15).

    batch: Transition with leaves [B, ...]. Q(s; θ) and Q(s'; θ) come from
    `networks.q_pair`; the Sarsa action a' is redrawn ε-greedily at update time
    (step 11) with `eps`. The TD errors are `losses.adaptive_td_error` vmapped over the
    batch: the public per-transition function is the one we train with.

    Returns (loss [], {"beta": mean β [], "q": mean Q(s_j, a_j) []}).
    """
    q_tm1, q_t_selector = q_pair(agent.network, params, batch.obs, batch.next_obs)
    q_t_value = agent.q_values(target_params, batch.next_obs)
    a_t = epsilon_greedy(key, q_t_selector, eps)
    discount_t = hp.gamma * (1.0 - batch.terminated.astype(jnp.float32))
    td, beta = jax.vmap(losses.adaptive_td_error, in_axes=(0, 0, 0, 0, 0, 0, 0, None))(
        q_tm1, batch.action, batch.reward, discount_t, q_t_value, q_t_selector, a_t, hp.target_coefficients()
    )
    q_taken = jnp.take_along_axis(q_tm1, batch.action[:, None], axis=1)
    return losses.mse_loss(td), {"beta": jnp.mean(beta), "q": jnp.mean(q_taken)}


def step(agent: Agent, params, target_params, opt_state, batch: replay.Transition, key: jax.Array, hp: HParams, eps):
    """One clipped Adam step on `td_loss` for a given minibatch.

    Returns (params, opt_state, metrics): metrics is a dict with every name of
    `METRICS`, each [].
    """
    (loss, metrics), grads = jax.value_and_grad(td_loss, argnums=1, has_aux=True)(
        agent, params, target_params, batch, key, hp, eps
    )
    updates, opt_state = agent.optimizer(hp).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, {"loss": loss, **metrics}


def learn(
    agent: Agent, params, target_params, opt_state: Any, buffer: replay.Transition, rows_written: jax.Array,
    key: jax.Array, hp: HParams, eps, batch_size: int,
):
    """Samples `batch_size` rows (static) of the buffer's first `rows_written` and
    takes one `step` on them. Returns (params, opt_state, metrics)."""
    k_sample, k_next = jax.random.split(key)
    batch = replay.sample(buffer, k_sample, batch_size, rows_written)
    return step(agent, params, target_params, opt_state, batch, k_next, hp, eps)
