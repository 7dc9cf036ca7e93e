"""The agent of one run: its Q-network, ε-greedy acting, the optimizer and the loss
(Table 1 of the paper, steps 5 and 9–15).

    agent = Agent(QNetwork(num_actions=2))
    params = agent.init(key, obs_shape)
    action = agent.act(params, obs, key, eps)                     # int32 [...]
    params, opt_state, metrics = agent.update(params, target_params, opt_state,
                                              batch, key, hp, eps)

Every function works on one run (no [run] axis): the trainer vmaps them. An
algorithm of the TD family is data (`HParams.target_coefficients`, a row of
`config.ALGORITHMS` and a rule of `losses.BETA_RULES`), not code here. The metrics
are a dict of named scalars; the names (`METRICS`) are the diagnostics table's
columns.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from vbdsqn_jax import buffer as replay
from vbdsqn_jax import losses
from vbdsqn_jax.networks import q_pair
from vbdsqn_jax.runs import HParams

# What one update reports, by name: summed over a chunk's updates by the trainer and
# divided by `updates` on the host (`results.Records`). A new metric is one more key
# of `Agent.loss`'s dict and of this tuple.
METRICS = ("loss", "beta", "q")  # q: mean Q(s_j, a_j) of the minibatch (over-estimation)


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


@dataclasses.dataclass(frozen=True)
class Agent:
    """A Q-learning agent of the TD family around any flax Q-network.

    Attributes:
      network: a flax module mapping observations [..., obs_dim] to Q-values
        [..., num_actions] (`networks.QNetwork` is the paper's MLP; for it the
        update's two forward passes over s and s' are fused, `networks.q_pair`).
      clip: static gradient-clipping mode (`clip_transform`).

    Hashable, so it can sit inside a static argument of `jax.jit`.
    """

    network: nn.Module
    clip: str = "global_norm"

    def init(self, key: jax.Array, obs_shape: tuple[int, ...]) -> Any:
        """The network's parameters for observations of shape `obs_shape`."""
        return self.network.init(key, jnp.zeros(obs_shape, jnp.float32))

    def q_values(self, params, obs: jax.Array) -> jax.Array:
        """Q-values [..., A] of observations [..., obs_dim]."""
        return self.network.apply(params, obs)

    def act(self, params, obs: jax.Array, key: jax.Array, eps: jax.Array) -> jax.Array:
        """ε-greedy actions (int32 [...]) for observations [..., obs_dim]."""
        return epsilon_greedy(key, self.q_values(params, obs), eps)

    def optimizer(self, hp: HParams) -> optax.GradientTransformation:
        return make_optimizer(hp, self.clip)

    def loss(self, params, target_params, batch: replay.Transition, key: jax.Array, hp: HParams, eps):
        """MSE of the mixed TD error on a minibatch (Table 1, steps 9–15).

        batch: Transition with leaves [B, ...]. Q(s; θ) and Q(s'; θ) come from
        `networks.q_pair`; the Sarsa action a' is redrawn ε-greedily at update time
        (step 11) with `eps`. The TD errors are `losses.adaptive_td_error` vmapped
        over the batch: the public per-transition function is the one we train with.

        Returns (loss [], {"beta": mean β [], "q": mean Q(s_j, a_j) []}).
        """
        q_tm1, q_t_selector = q_pair(self.network, params, batch.obs, batch.next_obs)
        q_t_value = self.network.apply(target_params, batch.next_obs)
        a_t = epsilon_greedy(key, q_t_selector, eps)
        discount_t = hp.gamma * (1.0 - batch.terminated.astype(jnp.float32))
        td, beta = jax.vmap(losses.adaptive_td_error, in_axes=(0, 0, 0, 0, 0, 0, 0, None))(
            q_tm1, batch.action, batch.reward, discount_t, q_t_value, q_t_selector, a_t, hp.target_coefficients()
        )
        q_taken = jnp.take_along_axis(q_tm1, batch.action[:, None], axis=1)
        return losses.mse_loss(td), {"beta": jnp.mean(beta), "q": jnp.mean(q_taken)}

    def update(self, params, target_params, opt_state, batch: replay.Transition, key: jax.Array, hp: HParams, eps):
        """One clipped Adam step on `loss`.

        Returns (params, opt_state, metrics): metrics is a dict with every name of
        `METRICS` (the loss and the loss's own metrics), each [].
        """
        (loss, metrics), grads = jax.value_and_grad(self.loss, has_aux=True)(
            params, target_params, batch, key, hp, eps
        )
        updates, opt_state = self.optimizer(hp).update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, {"loss": loss, **metrics}
