"""TD errors of DQN, Double DQN, Deep Sarsa and VBDSQN, in the style of rlax.

Each function takes ONE transition and returns its TD error `y - q_tm1[a_tm1]`;
batch with `jax.vmap`. The trainer vmaps `adaptive_td_error`, which selects any
algorithm of the family (DQN, DSN, VBDSQN, …) by traced coefficients and a β rule
from `BETA_RULES`; the named functions are its special cases. Arguments are named by time step:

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

import dataclasses
from typing import Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp

Array = chex.Array
Numeric = chex.Numeric


def _check_transition(q_tm1, a_tm1, r_t, discount_t, *qs_t) -> None:
    chex.assert_rank([q_tm1, a_tm1, r_t, discount_t, *qs_t], [1, 0, 0, 0] + [1] * len(qs_t))
    chex.assert_type([q_tm1, a_tm1, r_t, discount_t], [float, int, float, float])
    chex.assert_equal_shape([q_tm1, *qs_t])


def _pick(q: Array, a: Numeric) -> Array:
    """q[..., a] as a one-hot contraction: [..., A], [...] -> [...].

    Same number as indexing, but its gradient is a product, not the scatter that a
    gather's transpose lowers to (the slower of the two on CPU, once vmapped).
    """
    return jnp.sum(q * jax.nn.one_hot(a, q.shape[-1], dtype=q.dtype), axis=-1)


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
    return target - _pick(q_tm1, a_tm1)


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
    return jax.lax.stop_gradient(target) - _pick(q_tm1, a_tm1)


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
    return jax.lax.stop_gradient(target) - _pick(q_tm1, a_tm1)


def off_policy_target(
    r_t: Numeric, discount_t: Numeric, q_t_value: Array, q_t_selector: Array, max_weight: Numeric
) -> Array:
    """`y_off = w · y_max + (1 − w) · y_double`: DQN's max target for w = 1, the
    double-estimator target of Table 1 (step 10) for w = 0. Shapes: [], [], [A], [A], [] -> []."""
    y_max = q_learning_target(r_t, discount_t, q_t_value)
    y_double = double_q_learning_target(r_t, discount_t, q_t_value, q_t_selector)
    return max_weight * y_max + (1.0 - max_weight) * y_double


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
    y_off = off_policy_target(r_t, discount_t, q_t_value, q_t_selector, max_weight)
    y_sarsa = sarsa_target(r_t, discount_t, q_t_value, a_t)
    target = (1.0 - beta) * y_off + beta * y_sarsa
    return jax.lax.stop_gradient(target) - _pick(q_tm1, a_tm1)


# -- β rules ------------------------------------------------------------------------


class BetaInputs(NamedTuple):
    """What a β rule may look at, for one transition (no gradient in any of it).

    The whole transition, so a new rule reads what it needs without a change here:
      r_t [], discount_t [], a_t [] (the Sarsa action a_{j+1});
      q_t_value [A]: the target network at s_{j+1}, Q̂(s_{j+1}, ·);
      q_t_selector [A]: the online network at s_{j+1}, Q(s_{j+1}, ·).
    And what the paper's rules use, precomputed (shape []):
      q_taken: Q(s_j, a_j; θ).  q_next: Q(s_{j+1}, a_{j+1}; θ), the online network's
      value of the Sarsa action; q_next_target: the target network's, Q̂(s_{j+1}, a_{j+1}).
      td_off: y_off − Q(s_j, a_j), the off-policy TD error.
      tau: the run's τ.  constant: the run's constant β (`fixed_beta`, or the
      algorithm's own).
    """

    q_taken: Array
    q_next: Array
    q_next_target: Array
    td_off: Array
    tau: Array
    constant: Array
    r_t: Array
    discount_t: Array
    q_t_value: Array
    q_t_selector: Array
    a_t: Array


@dataclasses.dataclass(frozen=True)
class BetaRule:
    """A way to choose β per transition: `fn(BetaInputs) -> β in [0, 1]`."""

    fn: Callable[[BetaInputs], Array]
    uses_tau: bool
    description: str


def td_error_beta(td_off: Numeric, tau: Numeric) -> Array:
    """β from the size of the off-policy TD error: `|tanh(δ_off / 2τ)|`.

    The value-difference rule's shape applied to the surprise of the off-policy
    target instead: where the max/double target disagrees strongly with the current
    estimate, lean on the (lower-variance) Sarsa target. Shapes as the inputs; no
    gradient.
    """
    return jax.lax.stop_gradient(jnp.abs(jnp.tanh(td_off / (2.0 * tau))))


# The β rules of the family, blended per run by traced weights (`beta_weights`, one
# per rule in this order), so runs of different rules share one program. A new rule
# is one entry here and one row of `config.ALGORITHMS`.
BETA_RULES: dict[str, BetaRule] = {
    "constant": BetaRule(lambda x: x.constant, False, "a constant β"),
    "value_difference": BetaRule(
        lambda x: value_difference_beta(x.q_taken, x.q_next, x.tau), True,
        "|tanh((Q(s,a) − Q(s',a')) / 2τ)|, the paper's Eq. 6",
    ),
    # The paper does not say which network gives Q(s', a') in Eq. 6; we read the online
    # one (as Q(s, a)), and this rule is the other reading (docs/readings.md).
    "value_difference_target": BetaRule(
        lambda x: value_difference_beta(x.q_taken, x.q_next_target, x.tau), True,
        "|tanh((Q(s,a) − Q̂(s',a')) / 2τ)|: Eq. 6 with the target network at s'",
    ),
    "td_error": BetaRule(
        lambda x: td_error_beta(x.td_off, x.tau), True, "|tanh(δ_off / 2τ)| of the off-policy TD error"
    ),
}


def beta_weights(rule: str) -> tuple[float, ...]:
    """The one-hot blend weights of `rule` over BETA_RULES, in its order."""
    if rule not in BETA_RULES:
        raise ValueError(f"unknown β rule {rule!r}; valid: {', '.join(BETA_RULES)}")
    return tuple(float(name == rule) for name in BETA_RULES)


class TargetCoefficients(NamedTuple):
    """The traced numbers that select an algorithm of the family (per run, no batch axis).

    max_weight: [] weight of y_max inside y_off.  beta_weights: [len(BETA_RULES)]
    blend of the β rules.  beta_constant: [] the constant rule's β.  tau: [] τ.
    """

    max_weight: Numeric
    beta_weights: Array
    beta_constant: Numeric
    tau: Numeric


def adaptive_td_error(
    q_tm1: Array,
    a_tm1: Numeric,
    r_t: Numeric,
    discount_t: Numeric,
    q_t_value: Array,
    q_t_selector: Array,
    a_t: Numeric,
    coefficients: TargetCoefficients,
) -> tuple[Array, Array]:
    """TD error and β of any algorithm of the family, for one transition.

    `β = Σ_k beta_weights[k] · BETA_RULES[k](inputs)`, then `mixed_td_error` with it.
    This is the function the trainer vmaps over its minibatch.

    Args:
      q_tm1, a_tm1, r_t, discount_t, q_t_value, q_t_selector, a_t: as `mixed_td_error`.
      coefficients: TargetCoefficients of the run.

    Returns:
      (td_error [], beta []).
    """
    c = coefficients
    q_taken = _pick(q_tm1, a_tm1)
    y_off = off_policy_target(r_t, discount_t, q_t_value, q_t_selector, c.max_weight)
    inputs = BetaInputs(
        q_taken=jax.lax.stop_gradient(q_taken),
        q_next=jax.lax.stop_gradient(_pick(q_t_selector, a_t)),
        q_next_target=jax.lax.stop_gradient(_pick(q_t_value, a_t)),
        td_off=jax.lax.stop_gradient(y_off - q_taken),
        tau=c.tau,
        constant=c.beta_constant,
        r_t=r_t,
        discount_t=discount_t,
        q_t_value=jax.lax.stop_gradient(q_t_value),
        q_t_selector=jax.lax.stop_gradient(q_t_selector),
        a_t=a_t,
    )
    chex.assert_shape(c.beta_weights, (len(BETA_RULES),))
    rules = [rule.fn(inputs) for rule in BETA_RULES.values()]
    beta = c.beta_weights[0] * rules[0]
    for k in range(1, len(rules)):
        beta = beta + c.beta_weights[k] * rules[k]
    td = mixed_td_error(q_tm1, a_tm1, r_t, discount_t, q_t_value, q_t_selector, a_t, beta, c.max_weight)
    return td, beta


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
    beta = value_difference_beta(_pick(q_tm1, a_tm1), _pick(q_t_selector, a_t), tau)
    return mixed_td_error(
        q_tm1, a_tm1, r_t, discount_t, q_t_value, q_t_selector, a_t, beta, max_weight=0.0
    )


def mse_loss(td_errors: Array) -> Array:
    """Mean squared TD error `mean((y − Q(s, a))²)` (Table 1, step 15). [B] -> []."""
    return jnp.mean(jnp.square(td_errors))
