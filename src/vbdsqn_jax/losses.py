"""TD errors of DQN, Double DQN, Deep Sarsa and VBDSQN, in the style of rlax.

Each function takes ONE transition and returns its TD error `y - q_tm1[a_tm1]`;
batch with `jax.vmap`. Arguments are named by time step:

  q_tm1       [A]  Q(s_j, ·; θ), online network at the sampled state.
  a_tm1       []   a_j, the action stored in the replay buffer.
  r_t         []   r_j, the reward of that transition.
  discount_t  []   γ · (1 − terminated_j): zero only on a true terminal state, so a
                   time-limit truncation still bootstraps.
  q_t         [A]  Q-values at the next state s_{j+1} (which network depends on the
                   function: see each docstring).
  a_t         []   a_{j+1}, the next action the Sarsa target evaluates.

Targets carry no gradient (`stop_gradient`), so `jax.grad` of the squared TD error
differentiates only through `q_tm1`. Equation and step numbers refer to the paper
"Deep Reinforcement Learning with Adaptive Update Target Combination" (Eq. 4–6,
Table 1).
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

Array = chex.Array
Numeric = chex.Numeric


def _check_transition(q_tm1, a_tm1, r_t, discount_t, *qs_t) -> None:
    chex.assert_rank([q_tm1, a_tm1, r_t, discount_t, *qs_t], [1, 0, 0, 0] + [1] * len(qs_t))
    chex.assert_type([q_tm1, a_tm1, r_t, discount_t], [float, int, float, float])
    chex.assert_equal_shape([q_tm1, *qs_t])


def q_learning_target(r_t: Numeric, discount_t: Numeric, q_t: Array) -> Array:
    """DQN target `r + γ max_a Q̂(s', a)` (Eq. 4). Shapes: [], [], [A] -> []."""
    return r_t + discount_t * jnp.max(q_t)


def double_q_learning_target(
    r_t: Numeric, discount_t: Numeric, q_t_value: Array, q_t_selector: Array
) -> Array:
    """Double-estimator target `r + γ Q̂(s', argmax_a Q(s', a))` (Table 1, step 10).

    `q_t_selector` [A] (online network) picks the action, `q_t_value` [A] (target
    network) values it. Returns [].
    """
    return r_t + discount_t * q_t_value[jnp.argmax(q_t_selector)]


def sarsa_target(r_t: Numeric, discount_t: Numeric, q_t: Array, a_t: Numeric) -> Array:
    """Sarsa target `r + γ Q̂(s', a')` (Eq. 3; Table 1, step 12). Shapes: [], [], [A], [] -> []."""
    return r_t + discount_t * q_t[a_t]


def value_difference_beta(q_tm1_a: Numeric, q_t_a: Numeric, tau: Numeric) -> Array:
    """The VBDSQN mixing weight β (Eq. 6; Table 1, step 14).

    The paper writes `β = |(e^{x/τ} − e^{y/τ}) / (e^{x/τ} + e^{y/τ})|` with
    `x = Q(s_j, a_j)`, `y = Q(s_{j+1}, a_{j+1})`. Dividing through by
    `e^{(x+y)/2τ}` gives exactly `|tanh((x − y) / 2τ)|`, which stays finite and exact
    where the exponential form overflows (float32 once |Q|/τ > 88).

    Args:
      q_tm1_a: [] (or any shape) Q(s_j, a_j).
      q_t_a: same shape, Q(s_{j+1}, a_{j+1}).
      tau: [] or broadcastable, inverse sensitivity τ > 0.

    Returns:
      β in [0, 1], same shape as the inputs, with no gradient.
    """
    beta = jnp.abs(jnp.tanh((q_tm1_a - q_t_a) / (2.0 * tau)))
    return jax.lax.stop_gradient(beta)


def q_learning(
    q_tm1: Array, a_tm1: Numeric, r_t: Numeric, discount_t: Numeric, q_t: Array
) -> Array:
    """DQN TD error (Eq. 4): `r + γ max_a q_t[a] − q_tm1[a_tm1]`.

    Args:
      q_tm1: [A] online Q-values at s_j.
      a_tm1: [] action taken at s_j.
      r_t: [] reward.
      discount_t: [] γ·(1 − terminated).
      q_t: [A] target-network Q-values at s_{j+1}.

    Returns:
      [] TD error.
    """
    _check_transition(q_tm1, a_tm1, r_t, discount_t, q_t)
    target = jax.lax.stop_gradient(q_learning_target(r_t, discount_t, q_t))
    return target - q_tm1[a_tm1]


def double_q_learning(
    q_tm1: Array,
    a_tm1: Numeric,
    r_t: Numeric,
    discount_t: Numeric,
    q_t_value: Array,
    q_t_selector: Array,
) -> Array:
    """Double-estimator TD error (Table 1, step 10; van Hasselt et al., DDQN).

    Args:
      q_tm1: [A] online Q-values at s_j.
      a_tm1: [] action taken at s_j.
      r_t: [] reward.
      discount_t: [] γ·(1 − terminated).
      q_t_value: [A] target-network Q-values at s_{j+1} (evaluate the action).
      q_t_selector: [A] online Q-values at s_{j+1} (select the action).

    Returns:
      [] TD error.
    """
    _check_transition(q_tm1, a_tm1, r_t, discount_t, q_t_value, q_t_selector)
    target = double_q_learning_target(r_t, discount_t, q_t_value, q_t_selector)
    return jax.lax.stop_gradient(target) - q_tm1[a_tm1]


def sarsa(
    q_tm1: Array, a_tm1: Numeric, r_t: Numeric, discount_t: Numeric, q_t: Array, a_t: Numeric
) -> Array:
    """Sarsa / Deep Sarsa (DSN) TD error (Eq. 3; Table 1, step 12).

    Args:
      q_tm1: [A] online Q-values at s_j.
      a_tm1: [] action taken at s_j.
      r_t: [] reward.
      discount_t: [] γ·(1 − terminated).
      q_t: [A] target-network Q-values at s_{j+1}.
      a_t: [] next action a_{j+1} (ε-greedy on the online network, step 11).

    Returns:
      [] TD error.
    """
    _check_transition(q_tm1, a_tm1, r_t, discount_t, q_t)
    chex.assert_rank(a_t, 0)
    target = sarsa_target(r_t, discount_t, q_t, a_t)
    return jax.lax.stop_gradient(target) - q_tm1[a_tm1]


def mixed_td_error(
    q_tm1: Array,
    a_tm1: Numeric,
    r_t: Numeric,
    discount_t: Numeric,
    q_t_value: Array,
    q_t_selector: Array,
    a_t: Numeric,
    beta: Numeric,
    max_weight: Numeric = 0.0,
) -> Array:
    """TD error of the mixed target `y = (1 − β) y_off + β y_sarsa` (Eq. 5; step 13).

    The one piece of arithmetic behind every algorithm of the project:
    `y_off = w · y_max + (1 − w) · y_double` with `w = max_weight`, so DQN is
    `(w=1, β=0)`, DSN `β=1`, DDQN `(w=0, β=0)` and VBDSQN `(w=0, β=value-difference β)`.
    Selecting an algorithm with traced scalars, not Python branches, lets all of them
    share one vmapped program.

    Args:
      q_tm1: [A] online Q-values at s_j.
      a_tm1: [] action taken at s_j.
      r_t: [] reward.
      discount_t: [] γ·(1 − terminated).
      q_t_value: [A] target-network Q-values at s_{j+1}.
      q_t_selector: [A] online Q-values at s_{j+1}.
      a_t: [] next action for the Sarsa target.
      beta: [] mixing weight in [0, 1].
      max_weight: [] weight of the DQN max target inside the off-policy target.

    Returns:
      [] TD error.
    """
    _check_transition(q_tm1, a_tm1, r_t, discount_t, q_t_value, q_t_selector)
    y_max = q_learning_target(r_t, discount_t, q_t_value)
    y_double = double_q_learning_target(r_t, discount_t, q_t_value, q_t_selector)
    y_off = max_weight * y_max + (1.0 - max_weight) * y_double
    y_sarsa = sarsa_target(r_t, discount_t, q_t_value, a_t)
    target = (1.0 - beta) * y_off + beta * y_sarsa
    return jax.lax.stop_gradient(target) - q_tm1[a_tm1]


def vbdsqn(
    q_tm1: Array,
    a_tm1: Numeric,
    r_t: Numeric,
    discount_t: Numeric,
    q_t_value: Array,
    q_t_selector: Array,
    a_t: Numeric,
    tau: Numeric,
) -> Array:
    """VBDSQN TD error (Table 1, steps 10–14).

    The double-estimator target and the Sarsa target mixed by
    `β = |tanh((Q(s_j, a_j) − Q(s_{j+1}, a_{j+1})) / 2τ)|`, where both Q-values come
    from the online network (`q_tm1`, `q_t_selector`).

    Args:
      q_tm1: [A] online Q-values at s_j.
      a_tm1: [] action taken at s_j.
      r_t: [] reward.
      discount_t: [] γ·(1 − terminated).
      q_t_value: [A] target-network Q-values at s_{j+1}.
      q_t_selector: [A] online Q-values at s_{j+1}.
      a_t: [] next action a_{j+1}.
      tau: [] inverse sensitivity τ > 0.

    Returns:
      [] TD error.
    """
    beta = value_difference_beta(q_tm1[a_tm1], q_t_selector[a_t], tau)
    return mixed_td_error(
        q_tm1, a_tm1, r_t, discount_t, q_t_value, q_t_selector, a_t, beta, max_weight=0.0
    )


def _pick(q: Array, a: Array) -> Array:
    """q[..., a] as a one-hot contraction: [B, A], [B] -> [B].

    Same numbers as indexing, but its gradient is a product, not the scatter that a
    gather's transpose lowers to, which is the slower of the two on CPU.
    """
    return jnp.sum(q * jax.nn.one_hot(a, q.shape[-1], dtype=q.dtype), axis=-1)


def mixed_td_errors(
    q_tm1: Array,
    a_tm1: Array,
    r_t: Array,
    discount_t: Array,
    q_t_value: Array,
    q_t_selector: Array,
    a_t: Array,
    tau: Numeric,
    beta_dynamic: Numeric,
    beta_constant: Numeric,
    max_weight: Numeric,
) -> tuple[Array, Array]:
    """Batched TD errors for any algorithm of the family, and the β used.

    `β = beta_dynamic · value_difference_beta(...) + (1 − beta_dynamic) · beta_constant`,
    then the target of `mixed_td_error` for every transition (the same arithmetic,
    written for a batch).

    Args:
      q_tm1: [B, A]; a_tm1: [B] int; r_t: [B]; discount_t: [B];
      q_t_value: [B, A] (target network); q_t_selector: [B, A] (online network);
      a_t: [B] int next actions; tau, beta_dynamic, beta_constant, max_weight: [] scalars.

    Returns:
      (td_errors [B], beta [B]).
    """
    chex.assert_rank([q_tm1, a_tm1, r_t, discount_t, a_t, q_t_value, q_t_selector], [2, 1, 1, 1, 1, 2, 2])
    chex.assert_equal_shape([q_tm1, q_t_value, q_t_selector])
    q_taken = _pick(q_tm1, a_tm1)
    beta_dyn = value_difference_beta(q_taken, _pick(q_t_selector, a_t), tau)
    beta = beta_dynamic * beta_dyn + (1.0 - beta_dynamic) * beta_constant
    y_max = r_t + discount_t * jnp.max(q_t_value, axis=-1)
    y_double = r_t + discount_t * _pick(q_t_value, jnp.argmax(q_t_selector, axis=-1))
    y_off = max_weight * y_max + (1.0 - max_weight) * y_double
    y_sarsa = r_t + discount_t * _pick(q_t_value, a_t)
    target = (1.0 - beta) * y_off + beta * y_sarsa
    return jax.lax.stop_gradient(target) - q_taken, beta


def mse_loss(td_errors: Array) -> Array:
    """Mean squared TD error `mean((y − Q(s, a))²)` (Table 1, step 15). [B] -> []."""
    return jnp.mean(jnp.square(td_errors))
