"""Another JAX project's training code, using vbdsqn-jax's loss functions only.

Checks the VBDSQN TD error of a batch, under jit and vmap, against the paper's
formula written out here in NumPy (Eq. 5-6: y = (1 - beta) y_double + beta y_sarsa,
beta = |tanh((Q(s, a) - Q(s', a')) / 2 tau)|), and its gradient against the online
Q-value it trains.
"""

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax import double_q_learning, sarsa, value_difference_beta, vbdsqn

rng = np.random.default_rng(0)
B, A, TAU = 64, 4, 5.0
q_tm1 = rng.normal(size=(B, A)).astype(np.float32) * 10
a_tm1 = rng.integers(0, A, B)
r_t = rng.normal(size=B).astype(np.float32)
discount_t = np.where(rng.random(B) < 0.1, 0.0, 0.99).astype(np.float32)
q_t_value = rng.normal(size=(B, A)).astype(np.float32) * 10
q_t_selector = rng.normal(size=(B, A)).astype(np.float32) * 10
a_t = rng.integers(0, A, B)

batched = jax.jit(jax.vmap(vbdsqn, in_axes=(0, 0, 0, 0, 0, 0, 0, None)))
td = np.asarray(batched(q_tm1, a_tm1, r_t, discount_t, q_t_value, q_t_selector, a_t, TAU))

i = np.arange(B)
q_sa, q_next = q_tm1[i, a_tm1].astype(np.float64), q_t_selector[i, a_t].astype(np.float64)
beta = np.abs(np.tanh((q_sa - q_next) / (2 * TAU)))
y_double = r_t + discount_t * q_t_value[i, np.argmax(q_t_selector, axis=1)]
y_sarsa = r_t + discount_t * q_t_value[i, a_t]
expected = (1 - beta) * y_double + beta * y_sarsa - q_sa
np.testing.assert_allclose(td, expected, rtol=1e-5, atol=1e-4)

# The pieces agree with the whole: beta = 0 is the double estimator, beta = 1 Sarsa.
np.testing.assert_allclose(np.asarray(jax.vmap(value_difference_beta, (0, 0, None))(q_sa, q_next, TAU)), beta, rtol=1e-5)
dq = np.asarray(jax.vmap(double_q_learning)(q_tm1, a_tm1, r_t, discount_t, q_t_value, q_t_selector))
ds = np.asarray(jax.vmap(sarsa)(q_tm1, a_tm1, r_t, discount_t, q_t_value, a_t))
np.testing.assert_allclose(td, (1 - beta) * dq + beta * ds, rtol=1e-5, atol=1e-4)

# The target is a constant: d(0.5 td^2)/dq_tm1[a_tm1] = -td, nothing flows into beta.
grad = jax.grad(lambda q: 0.5 * jnp.sum(batched(q, a_tm1, r_t, discount_t, q_t_value, q_t_selector, a_t, TAU) ** 2))(q_tm1)
np.testing.assert_allclose(np.asarray(grad)[i, a_tm1], -td, rtol=1e-5, atol=1e-4)
print(f"losses client: {B} transitions match the paper's formula")
