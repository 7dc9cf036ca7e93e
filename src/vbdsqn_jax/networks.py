"""The paper's Q-network: an MLP with ReLU hidden layers (Section 3: 2 × 100)."""

from __future__ import annotations

from functools import partial
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from vbdsqn_jax.config import INITS


class QNetwork(nn.Module):
    """Maps observations [..., obs_dim] to Q-values [..., num_actions].

    Attributes:
      num_actions: size of the discrete action space.
      hidden: widths of the hidden layers; the paper uses (100, 100).
      matmul_dtype: dtype the dense layers compute in. float32 by default;
        bfloat16 runs the matmuls on bf16 units with float32 parameters and
        float32 accumulation (`preferred_element_type`), and returns float32.
      initializer: how the dense layers are initialised, as each framework's default
        (see `_initializers`): "flax" (LeCun-normal weights, zero biases), "torch"
        (weights and biases U(±1/√fan_in)) or "tensorflow" (Glorot-uniform weights,
        zero biases; the paper's framework).
    """

    num_actions: int
    hidden: Sequence[int] = (100, 100)
    matmul_dtype: jnp.dtype = jnp.float32
    initializer: str = "flax"  # not `init`: flax modules have an init method

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = obs.astype(jnp.float32)
        for width in self.hidden:
            x = nn.relu(self._dense(width, x.shape[-1])(x))
        return self._dense(self.num_actions, x.shape[-1])(x).astype(jnp.float32)

    def q_pair(self, params, obs: jax.Array, next_obs: jax.Array):
        """The update's `(Q(obs; θ), stop_gradient(Q(next_obs; θ)))` (`networks.q_pair`),
        with the backward pass of `online_pair`."""
        return online_pair(params, obs, next_obs, self.matmul_dtype)

    def _dense(self, features: int, fan_in: int) -> nn.Dense:
        kernel_init, bias_init = _initializers(self.initializer, fan_in)
        return nn.Dense(
            features,
            kernel_init=kernel_init,
            bias_init=bias_init,
            dtype=self.matmul_dtype,
            param_dtype=jnp.float32,
            dot_general=_accumulate_in_float32 if self.matmul_dtype != jnp.float32 else jax.lax.dot_general,
        )


def _torch_uniform(key, shape, dtype=jnp.float32, fan_in=None):
    """U(-1/sqrt(fan_in), 1/sqrt(fan_in)): torch.nn.Linear's default for weights
    (kaiming_uniform with a = sqrt(5)) and biases."""
    bound = 1.0 / jnp.sqrt(jnp.asarray(fan_in, dtype))
    return jax.random.uniform(key, shape, dtype, -bound, bound)


def _torch_kernel(key, shape, dtype=jnp.float32):
    return _torch_uniform(key, shape, dtype, fan_in=shape[0])  # flax kernels are [in, out]


def _initializers(init: str, fan_in: int):
    """(kernel_init, bias_init) of a dense layer with `fan_in` inputs, as the named
    framework's default. A flax bias initialiser is not told the fan-in, so torch's
    bias bound is closed over here."""
    if init == "flax":
        return nn.initializers.lecun_normal(), nn.initializers.zeros
    if init == "tensorflow":
        return nn.initializers.glorot_uniform(), nn.initializers.zeros
    if init == "torch":
        return _torch_kernel, partial(_torch_uniform, fan_in=fan_in)
    raise ValueError(f"unknown init {init!r}; valid: {', '.join(INITS)}")



def _accumulate_in_float32(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
    """A dot_general that multiplies in the inputs' dtype and accumulates in float32."""
    del preferred_element_type
    return jax.lax.dot_general(
        lhs, rhs, dimension_numbers, precision=precision, preferred_element_type=jnp.float32
    )


# ---------------------------------------------------------------------------------
# One forward pass for Q(s; θ) and Q(s'; θ), backward only through Q(s; θ).


def q_pair(network: nn.Module, params, obs: jax.Array, next_obs: jax.Array):
    """`(Q(obs; θ), stop_gradient(Q(next_obs; θ)))` of any flax Q-network.

    obs, next_obs: [B, obs_dim] -> two arrays [B, A]. The update needs both (the
    second selects the double / Sarsa actions and carries no gradient). A network
    that declares its own paired forward, a method `q_pair(params, obs, next_obs)`
    with this contract (`QNetwork.q_pair`: a hand-written backward pass, tested equal
    to `jax.grad` of two applies), gets it; any other module takes the generic path:
    two applies.
    """
    paired = getattr(type(network), "q_pair", None)
    if paired is not None:
        return paired(network, params, obs, next_obs)
    return network.apply(params, obs), jax.lax.stop_gradient(network.apply(params, next_obs))


def dense_layers(params) -> list[tuple[jax.Array, jax.Array]]:
    """The (kernel [in, out], bias [out]) pairs of a QNetwork's params, input layer first."""
    p = params["params"]
    return [(p[f"Dense_{i}"]["kernel"], p[f"Dense_{i}"]["bias"]) for i in range(len(p))]


def _matmul(x, w, dtype):
    if dtype == jnp.float32:
        return x @ w
    return jnp.dot(x.astype(dtype), w.astype(dtype), preferred_element_type=jnp.float32)


def online_pair(params, obs: jax.Array, next_obs: jax.Array, matmul_dtype=jnp.float32):
    """`(Q(obs; θ), Q(next_obs; θ))` of a QNetwork, the gradient through the first only.

    obs, next_obs: [B, obs_dim] -> two arrays [B, A], equal (to float rounding) to two
    `QNetwork.apply` calls. The second output is the action selector of the double /
    Sarsa targets, which the update wraps in `stop_gradient` anyway, so its cotangent
    is dropped instead of costing a backward pass over B more rows. The backward pass
    is written out (`_online_pair_bwd`) so that every one of its matmuls is a plain
    GEMM: XLA:CPU runs a transposed-operand GEMM at about half the speed
    (`_weight_gradient`, `_input_gradient`). The two forward passes are two [B]-row
    passes, not one [2B]-row pass over their concatenation: at the trainer's shapes
    the concatenation and the slices of its activations cost more than the larger
    GEMM saves (benchmarks/README.md).
    """
    q_s, q_next = _online_pair(jnp.dtype(matmul_dtype), params, obs, next_obs)
    return q_s, jax.lax.stop_gradient(q_next)


def _forward(params, x, dtype, keep: bool):
    """The MLP on x [B, in] -> (Q [B, A], per-layer inputs and ReLU masks if `keep`)."""
    layers = dense_layers(params)
    inputs, masks = [], []
    x = x.astype(jnp.float32)
    for i, (w, bias) in enumerate(layers):
        if keep:
            inputs.append(x)
        z = _matmul(x, w, dtype) + bias
        if i < len(layers) - 1:
            if keep:
                masks.append(z > 0)
            x = jnp.maximum(z, 0.0)
        else:
            x = z
    return x, (inputs, masks)


# A layer whose output is at most this wide (the Q head) gets its weight gradient
# transposed: (gᵀ h)ᵀ, a GEMM with M = out, not hᵀ g with N = out (benchmarks/README.md).
THIN = 8


def _weight_gradient(h, g, dtype):
    """hᵀ g for h [B, in], g [B, out] -> [in, out], as a plain (untransposed) GEMM.

    XLA would fold a transpose into the dot as a transposed-operand GEMM, which
    XLA:CPU leaves to Eigen at about half the speed of the plain GEMM it hands to
    YNNPACK; the barriers keep the transposes copies of the small operand (B rows)
    and of a thin result, so the dot itself is plain.
    """
    barrier = jax.lax.optimization_barrier
    if g.shape[-1] <= THIN:
        return barrier(_matmul(barrier(g.T), h, dtype)).T
    return _matmul(barrier(h.T), g, dtype)


def _input_gradient(w, g, dtype):
    """g wᵀ for w [in, out], g [B, out] -> [B, in], computed as (w gᵀ)ᵀ.

    As g wᵀ the weights are the transposed operand, which XLA:CPU packs more slowly
    than a plain one (about 0.6× in the update); as w gᵀ they are a plain left
    operand and only the small g (B rows) and the small result are transposed.
    """
    barrier = jax.lax.optimization_barrier
    return barrier(_matmul(w, barrier(g.T), dtype)).T


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _online_pair(dtype, params, obs, next_obs):
    return _forward(params, obs, dtype, False)[0], _forward(params, next_obs, dtype, False)[0]


def _online_pair_fwd(dtype, params, obs, next_obs):
    q_s, res = _forward(params, obs, dtype, True)
    q_next, _ = _forward(params, next_obs, dtype, False)
    return (q_s, q_next), (params, res, obs, next_obs)


def _online_pair_bwd(dtype, saved, cotangents):
    params, (inputs, masks), obs, next_obs = saved
    g = cotangents[0]  # [B, A]; the cotangent of q_next is dropped by design
    layers = dense_layers(params)
    grads = [None] * len(layers)
    for i in range(len(layers) - 1, -1, -1):
        w, _ = layers[i]
        grads[i] = (_weight_gradient(inputs[i], g, dtype), jnp.sum(g, axis=0))
        if i > 0:
            g = jnp.where(masks[i - 1], _input_gradient(w, g, dtype), 0.0)
    tree = {"params": {f"Dense_{i}": {"kernel": gw, "bias": gb} for i, (gw, gb) in enumerate(grads)}}
    tree = jax.tree.map(lambda gr, p: gr.astype(p.dtype), tree, params)
    return tree, jnp.zeros_like(obs), jnp.zeros_like(next_obs)


_online_pair.defvjp(_online_pair_fwd, _online_pair_bwd)
