"""XLA:CPU code-generation helpers of the Box2D port.

XLA:CPU gives every output of a computation its own loop (separate fusions, or one
loop per operand of a concatenate) and recomputes the shared producers in each: a
contact solve with 7 outputs ran ~45x slower than with one. These helpers make a
constraint's outputs one loop: a variadic reduce over a dummy axis (one loop, many
outputs, whose element cache computes the shared chain once), behind an optimization
barrier so XLA neither merges nor splits them again.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

BARRIER = jax.lax.optimization_barrier


def fused_outputs(*outs):
    """Materialize several values computed from shared work in one XLA:CPU loop.

    A variadic reduce over a dummy axis of size 2 (each value paired with 0) is a
    single loop with several outputs, and its element cache computes the shared chain
    once. x + 0 == x exactly (f32, int32).
    """
    ops = tuple(jnp.stack([o, jnp.zeros_like(o)]) for o in outs)
    zeros = tuple(jnp.zeros((), o.dtype) for o in outs)
    return jax.lax.reduce(ops, zeros, lambda a, b: tuple(x + y for x, y in zip(a, b)), (0,))


def fuse_tree(tree):
    """`fused_outputs` for a pytree of small arrays (any shapes, f32/int32/bool): every
    element becomes one output of the same loop."""
    leaves, treedef = jax.tree.flatten(tree)
    scalars, meta = [], []
    for leaf in leaves:
        leaf = jnp.asarray(leaf)
        dt = leaf.dtype
        flat = leaf.astype(jnp.int32) if dt == jnp.bool_ else leaf
        flat = flat.reshape(-1)
        meta.append((leaf.shape, dt, flat.shape[0]))
        scalars.extend(flat[i] for i in range(flat.shape[0]))
    red = fused_outputs(*scalars)
    out, i = [], 0
    for shape, dt, n in meta:
        v = jnp.stack(red[i : i + n]).reshape(shape) if n else jnp.zeros(shape, dt)
        out.append(v.astype(dt))
        i += n
    return jax.tree.unflatten(treedef, out)


class Pack:
    """Named float32 state for a Gauss-Seidel loop, kept as small per-group vectors.

    A name is a tuple whose first entries name its group (`group_len` of them), e.g.
    ("v", b, i) is component i of body b's velocity in group ("v", b). Each constraint
    reads its inputs and returns the updated groups, computed by `fused_outputs` and
    behind an optimization barrier: XLA emits one loop per constraint, recomputes
    nothing, and rewrites only the groups the constraint touched.
    """

    def __init__(self, names, group_len=2):
        self.names = list(names)
        self.group_len = group_len
        self.groups = {}
        for n in self.names:
            g = self._group(n)
            self.groups.setdefault(g, []).append(n)
        self.pos = {n: (self._group(n), self.groups[self._group(n)].index(n)) for n in self.names}

    def _group(self, n):
        # Pytree dict keys must sort, so groups are named by strings.
        return str(n[: self.group_len]) if isinstance(n, tuple) else str(n)

    def make(self, values: dict):
        return {g: jnp.stack([jnp.asarray(values[n], jnp.float32) for n in ns]) for g, ns in self.groups.items()}

    def get(self, s, name):
        g, i = self.pos[name]
        return s[g][i]

    def update(self, s, values: dict):
        changed = [n for n in self.names if n in values]
        new = dict(zip(changed, fused_outputs(*(jnp.asarray(values[n], jnp.float32) for n in changed))))
        touched = {self.pos[n][0] for n in changed}
        out = dict(s)
        upd = {
            g: jnp.stack([new[n] if n in new else s[g][i] for i, n in enumerate(self.groups[g])])
            for g in touched
        }
        out.update(BARRIER(upd))
        return out


