"""The paper's Q-network: an MLP with ReLU hidden layers (Section 3: 2 × 100)."""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


class QNetwork(nn.Module):
    """Maps observations [..., obs_dim] to Q-values [..., num_actions].

    Attributes:
      num_actions: size of the discrete action space.
      hidden: widths of the hidden layers; the paper uses (100, 100).
      matmul_dtype: dtype the dense layers compute in. float32 by default;
        bfloat16 runs the matmuls on bf16 units with float32 parameters and
        float32 accumulation (`preferred_element_type`), and returns float32.
    """

    num_actions: int
    hidden: Sequence[int] = (100, 100)
    matmul_dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = obs.astype(jnp.float32)
        for width in self.hidden:
            x = nn.relu(self._dense(width)(x))
        return self._dense(self.num_actions)(x).astype(jnp.float32)

    def _dense(self, features: int) -> nn.Dense:
        return nn.Dense(
            features,
            dtype=self.matmul_dtype,
            param_dtype=jnp.float32,
            dot_general=_accumulate_in_float32 if self.matmul_dtype != jnp.float32 else jax.lax.dot_general,
        )


def _accumulate_in_float32(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
    """A dot_general that multiplies in the inputs' dtype and accumulates in float32."""
    del preferred_element_type
    return jax.lax.dot_general(
        lhs, rhs, dimension_numbers, precision=precision, preferred_element_type=jnp.float32
    )
