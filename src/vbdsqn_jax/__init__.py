"""vbdsqn-jax: VBDSQN, DQN and Deep Sarsa as one vmapped, jit-compiled JAX program."""

__version__ = "0.1.0"
