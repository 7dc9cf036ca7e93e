"""The agent's maths for one run: ε schedule, ε-greedy actions, the optimizer and
the minibatch loss (Table 1 of the paper, steps 5 and 9–15)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from vbdsqn_jax import buffer as replay
from vbdsqn_jax import losses
from vbdsqn_jax.networks import QNetwork, online_pair
from vbdsqn_jax.runs import HParams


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


def minibatch_loss(
    network: QNetwork, params, target_params, batch: replay.Transition, key: jax.Array, hp: HParams, eps
):
    """MSE of the mixed TD error on a minibatch (Table 1, steps 9–15).

    batch: Transition with leaves [B, ...]. Q(s; θ) and Q(s'; θ) come from one
    forward pass over 2B rows (`networks.online_pair`); the Sarsa action a' is
    redrawn ε-greedily at update time (step 11) with `eps`. The TD errors are
    `losses.adaptive_td_error` vmapped over the batch: the public per-transition
    function is the one we train with.

    Returns (loss [], (mean β [], mean Q(s_j, a_j) [])).
    """
    q_tm1, q_t_selector = online_pair(params, batch.obs, batch.next_obs, network.matmul_dtype)
    q_t_value = network.apply(target_params, batch.next_obs)
    a_t = epsilon_greedy(key, q_t_selector, eps)
    discount_t = hp.gamma * (1.0 - batch.terminated.astype(jnp.float32))
    td, beta = jax.vmap(losses.adaptive_td_error, in_axes=(0, 0, 0, 0, 0, 0, 0, None))(
        q_tm1, batch.action, batch.reward, discount_t, q_t_value, q_t_selector, a_t, hp.target_coefficients()
    )
    q_taken = jnp.take_along_axis(q_tm1, batch.action[:, None], axis=1)
    return losses.mse_loss(td), (jnp.mean(beta), jnp.mean(q_taken))
