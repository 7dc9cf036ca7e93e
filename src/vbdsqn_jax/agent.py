"""The agent of one run: its Q-network, ε-greedy acting and the optimizer (Table 1 of
the paper, steps 5 and 11; the update of steps 9–15 is `update`).

    agent = Agent(QNetwork(num_actions=2))
    params = agent.init(key, obs_shape)
    action = agent.act(params, obs, key, eps)                     # int32 [...]
    opt_state = agent.optimizer(hp).init(params)

Every function works on one run (no [run] axis): the trainer vmaps them. An
algorithm of the TD family is data (`HParams.target_coefficients`, a row of
`config.ALGORITHMS` and a rule of `losses.BETA_RULES`), not code here.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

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


# XLA:CPU rewrites a sum over more than this many elements into a tree of
# reduce-windows, which nothing fuses into: the squares of the norm would be written
# out and read back (about 8x slower for the paper's 100 x 100 layer,
# benchmarks/README.md). The leaves are grouped by rows, which is what the 100-row
# layers need; a leaf of at most 32 rows (the 8 x 100 input layer) stays one sum, small.
_REDUCE_WIDTH = 32


def _sum_of_squares(x: jax.Array) -> jax.Array:
    """Σ x² of one leaf, its squares fused into the first sum.

    The leaf's rows are summed in groups of `_REDUCE_WIDTH` (zero rows pad the last
    group; adding zero is exact), a sum short enough for XLA:CPU to fuse the squaring
    into; a barrier keeps XLA from merging that sum with the sum of the few partial
    sums left, which would bring the rewrite back.
    """
    if x.size == 0:
        return jnp.float32(0.0)
    x = x.reshape(x.shape[0] if x.ndim else 1, -1)
    if x.shape[0] > _REDUCE_WIDTH:
        x = jnp.pad(x, ((0, -x.shape[0] % _REDUCE_WIDTH), (0, 0))).reshape(-1, _REDUCE_WIDTH, x.shape[1])
        return jnp.sum(jax.lax.optimization_barrier(jnp.sum(jnp.square(x), axis=1)))
    return jnp.sum(jnp.square(x))


def squared_global_norm(tree) -> jax.Array:
    """Σ x² over every leaf of `tree` (`optax.tree.norm(tree) ** 2`, summed in another order).

    Leaf by leaf (`_sum_of_squares`), added in leaf order. The trainer's programs
    leave every reduction to XLA's own loop (`devices.TRAINER_COMPILER_OPTIONS`),
    which adds in the same order whatever the [run] axis around it; written as optax
    writes it (one sum per leaf), XLA:CPU would write the squares out and read them
    back.
    """
    total = jnp.float32(0.0)
    for x in jax.tree.leaves(tree):
        total = total + _sum_of_squares(x)
    return total


def clip_by_global_norm(max_norm) -> optax.GradientTransformation:
    """`optax.clip_by_global_norm(max_norm)` with the norm of `squared_global_norm`."""

    def update_fn(updates, state, params=None):
        del params
        g_norm_squared = squared_global_norm(updates)
        trigger = jnp.sqrt(g_norm_squared) < max_norm
        # Mask before the sqrt and the division, as optax does (a finite unused branch).
        g_norm = jnp.sqrt(jnp.where(trigger, 1.0, g_norm_squared))
        return jax.tree.map(lambda t: jax.lax.select(trigger, t, (t / g_norm.astype(t.dtype)) * max_norm), updates), state

    return optax.GradientTransformation(optax.init_empty_state, update_fn)


def clip_transform(max_value, mode: str = "global_norm") -> optax.GradientTransformation:
    """The paper's "gradients were clipped at 10", in one of two readings: rescale
    the whole gradient to global norm <= max_value ("global_norm"), or clip every
    element to [-max_value, max_value] ("value"). mode is static."""
    if mode == "global_norm":
        return clip_by_global_norm(max_value)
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
        [..., num_actions] (`networks.QNetwork` is the paper's MLP; a network that
        declares `q_pair` gives the update its own paired forward, `networks.q_pair`).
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
