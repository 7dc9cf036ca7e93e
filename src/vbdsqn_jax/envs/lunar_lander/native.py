"""The native LunarLander step: the C++ port in `cpp/` called through XLA FFI (CPU).

The C++ mirrors the JAX port module by module (`cpp/bodies.h` is `bodies.py`, and so
on) and steps each world alone with scalar float32 code: no fast-math, no FMA
contraction, so its bits do not depend on the compiler's choices, and a world's
result never depends on the batch around it. It is one custom call per batched step
inside the compiled program: state in, state out, as the same `EnvState` pytree; all
randomness stays in JAX.

**Build.** The library (`_lunar_lander.so`, beside this file) is compiled when the
package is built: a wheel carries it, so an install needs no compiler and writes
nothing at run time. A source checkout (the `cpp/` sources beside this file) rebuilds
it in place on first use when it is missing or was built from other sources
(`native_build.py` has the flags and the command; `cpp/third_party/` the XLA FFI
headers of the oldest supported jaxlib). It is never loaded from anywhere else, and not
at all when it or its directory could be written by another user.
"""

from __future__ import annotations

import ctypes
import fcntl
import functools
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax.envs.lunar_lander import constants as C, native_build
from vbdsqn_jax.envs.lunar_lander.env import EnvParams, EnvState, LunarLanderBase, draw_dispersion, step_draws
from vbdsqn_jax.files import trust_problem

LIBRARY = native_build.HERE / native_build.LIBRARY_NAME
CXXFLAGS = native_build.CXXFLAGS
find_compiler = native_build.find_compiler
_TARGETS = {
    "step": "LunarLanderStep",
    "step_autoreset": "LunarLanderStepAutoReset",
    "reset": "LunarLanderReset",
    "collide": "LunarLanderCollide",
    "toi": "LunarLanderTimeOfImpact",
}
_PREFIX = "vbdsqn_lunar_lander_"

NE, NB = C.N_EDGES, 3
# The EnvState leaves in the order of cpp/ffi.cc's visit_state: (path, dtype, shape).
STATE_LEAVES = (
    ("world.bodies.c", jnp.float32, (NB, 2)),
    ("world.bodies.a", jnp.float32, (NB,)),
    ("world.bodies.v", jnp.float32, (NB, 2)),
    ("world.bodies.w", jnp.float32, (NB,)),
    ("world.joints.impulse", jnp.float32, (2, 3)),
    ("world.joints.motor", jnp.float32, (2,)),
    ("world.joints.limit", jnp.int32, (2,)),
    ("world.pairs.exists", jnp.bool_, (NB, NE)),
    ("world.pairs.key", jnp.int32, (NB, NE)),
    ("world.pairs.touching", jnp.bool_, (NB, NE)),
    ("world.pairs.count", jnp.int32, (NB, NE)),
    ("world.pairs.kind", jnp.int32, (NB, NE)),
    ("world.pairs.normal", jnp.float32, (NB, NE, 2)),
    ("world.pairs.point", jnp.float32, (NB, NE, 2)),
    ("world.pairs.points", jnp.float32, (NB, NE, 2, 2)),
    ("world.pairs.ids", jnp.int32, (NB, NE, 2)),
    ("world.pairs.ni", jnp.float32, (NB, NE, 2)),
    ("world.pairs.ti", jnp.float32, (NB, NE, 2)),
    ("world.fat", jnp.float32, (NB, 4)),
    ("world.sleep_time", jnp.float32, (NB,)),
    ("world.awake", jnp.bool_, ()),
    ("world.leg_contact", jnp.bool_, (2,)),
    ("world.game_over", jnp.bool_, ()),
    ("world.key_counter", jnp.int32, ()),
    ("world.stepped", jnp.bool_, ()),
    ("smooth_y", jnp.float32, (C.CHUNKS,)),
    ("prev_shaping", jnp.float32, ()),
    ("last_action", jnp.int32, ()),
    ("time", jnp.int32, ()),
)


class NativeUnavailable(RuntimeError):
    """The native library could not be built or loaded here (the message says why)."""


def is_source_checkout() -> bool:
    """Whether the C++ sources sit beside this module (a clone, an sdist, an editable
    install): then the library is rebuilt in place when it is stale."""
    return native_build.SOURCE_DIR.is_dir()


def _refuse_untrusted(path: pathlib.Path) -> None:
    problem = trust_problem(path)
    if problem:
        raise NativeUnavailable(f"the native library is not loaded from {path.parent}: {problem} "
                                "(it must be writable by its owner only)")


def _stale(lib: pathlib.Path) -> bool:
    return not lib.exists() or native_build.built_hash(lib) != native_build.source_hash()


def _build_in_place(lib: pathlib.Path) -> None:
    """A source checkout's first use: compile the library beside its sources, once
    (concurrent processes wait on a file lock and load the one result)."""
    def unwritable(err: OSError) -> NativeUnavailable:  # a read-only checkout, a full disk, a quota
        return NativeUnavailable(f"the native library must be rebuilt from the sources beside it, but {lib.parent} "
                                 f"cannot be written ({err.strerror or err}); make it writable, or install the package "
                                 "(pip install .), which builds the library")

    try:
        lock = open(lib.parent / ".native-build.lock", "a")
    except OSError as err:
        raise unwritable(err) from None
    with lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not _stale(lib):
            return
        try:
            warnings = native_build.compile_library(lib)
        except native_build.BuildError as err:
            raise NativeUnavailable(str(err)) from None
        except OSError as err:
            raise unwritable(err) from None
        if warnings.strip():
            print(warnings.rstrip(), file=sys.stderr)


def library() -> pathlib.Path:
    """The library this process loads: the one built with the package, rebuilt first in
    a source checkout where it is missing or stale. Raises NativeUnavailable."""
    lib = LIBRARY
    if is_source_checkout():
        _refuse_untrusted(lib)  # before anything is read or written there
        if _stale(lib):
            _build_in_place(lib)
    elif not lib.exists():
        raise NativeUnavailable(f"this installation of vbdsqn-jax has no native library ({lib}); reinstall it from "
                                "its wheel, or from its sdist on a machine with a C++ compiler")
    _refuse_untrusted(lib)
    return lib


@functools.lru_cache(maxsize=None)
def _load() -> str:
    """Build (a stale source checkout only), load and register the FFI targets once per
    process. Returns "" on success, else the reason the library is unavailable."""
    try:
        path = library()
    except NativeUnavailable as err:
        return str(err)
    try:
        lib = ctypes.CDLL(str(path))
        handlers = {name: getattr(lib, symbol) for name, symbol in _TARGETS.items()}
    except (OSError, AttributeError) as err:
        return f"{path} could not be loaded as the native LunarLander library ({err}); reinstall vbdsqn-jax"
    for name, handler in handlers.items():
        jax.ffi.register_ffi_target(_PREFIX + name, jax.ffi.pycapsule(handler), platform="cpu")
    return ""


def unavailable_reason() -> str:
    """Why the native step cannot run here, or "" when it can (builds it if needed)."""
    return _load()


def available() -> bool:
    return not _load()


def _require():
    reason = _load()
    if reason:
        raise NativeUnavailable(reason)


# --- the EnvState as leaves ----------------------------------------------------------


def _get(tree, path: str):
    for part in path.split("."):
        tree = getattr(tree, part)
    return tree


def state_leaves(state) -> list[jax.Array]:
    """The EnvState's leaves in the native interface's order."""
    return [jnp.asarray(_get(state, path), dtype) for path, dtype, _ in STATE_LEAVES]


def state_from_leaves(leaves):
    """An EnvState from leaves in the native interface's order."""
    from vbdsqn_jax.envs.lunar_lander import bodies as B, joint as J, pairs as P, world as Wd

    d = {path: leaf for (path, _, _), leaf in zip(STATE_LEAVES, leaves)}
    sub = lambda prefix, cls: cls(**{f: d[f"{prefix}.{f}"] for f in cls._fields})  # noqa: E731
    world = Wd.World(
        bodies=sub("world.bodies", B.Bodies), joints=sub("world.joints", J.Joints),
        pairs=sub("world.pairs", P.Pairs),
        **{f: d[f"world.{f}"] for f in Wd.World._fields if f not in ("bodies", "joints", "pairs")},
    )
    return EnvState(world=world, smooth_y=d["smooth_y"], prev_shaping=d["prev_shaping"],
                      last_action=d["last_action"], time=d["time"])


def _state_shapes(batch):
    return [jax.ShapeDtypeStruct(tuple(batch) + shape, dtype) for _, dtype, shape in STATE_LEAVES]


def _call(name: str, results, *args, velocity_iterations: int, position_iterations: int):
    _require()
    # broadcast_all: under vmap the batch grows leading dimensions, and the kernel steps
    # every world of the flattened batch in one call.
    return jax.ffi.ffi_call(_PREFIX + name, results, vmap_method="broadcast_all")(
        *args, velocity_iterations=np.int64(velocity_iterations),
        position_iterations=np.int64(position_iterations),
    )


# --- the env's operations --------------------------------------------------------------


def reset(heights, force, velocity_iterations: int, position_iterations: int):
    """reset_from_draws: heights f32 [..., 12], force f32 [..., 2] -> (obs [..., 8], state)."""
    heights = jnp.asarray(heights, jnp.float32)
    force = jnp.asarray(force, jnp.float32)
    batch = force.shape[:-1]
    out = _call("reset", [jax.ShapeDtypeStruct(batch + (8,), jnp.float32), *_state_shapes(batch)],
                heights, force, velocity_iterations=velocity_iterations,
                position_iterations=position_iterations)
    return out[0], state_from_leaves(out[1:])


def step(state, action, dispersion, velocity_iterations: int, position_iterations: int):
    """step_with_dispersion plus the outcome: (obs [..., 8], state, reward, terminated,
    outcome), for a state with leading batch dimensions `action.shape`."""
    action = jnp.asarray(action, jnp.int32)
    batch = action.shape
    n = len(STATE_LEAVES)
    out = _call("step", [
        jax.ShapeDtypeStruct(batch + (8,), jnp.float32), *_state_shapes(batch),
        jax.ShapeDtypeStruct(batch, jnp.float32), jax.ShapeDtypeStruct(batch, jnp.bool_),
        jax.ShapeDtypeStruct(batch, jnp.int32),
    ], *state_leaves(state), action, jnp.asarray(dispersion, jnp.float32),
        velocity_iterations=velocity_iterations, position_iterations=position_iterations)
    return out[0], state_from_leaves(out[1 : n + 1]), out[n + 1], out[n + 2], out[n + 3]


def step_autoreset(state, action, dispersion, heights, force, max_steps,
                   velocity_iterations: int, position_iterations: int):
    """gymnax's step: the step, the time limit, and a reset from the given draws where
    the episode ended. Returns (obs, state, reward, terminated, truncated,
    final_observation, outcome); obs and state are the reset ones where it ended."""
    action = jnp.asarray(action, jnp.int32)
    batch = action.shape
    n = len(STATE_LEAVES)
    max_steps = jnp.broadcast_to(jnp.asarray(max_steps, jnp.int32), batch)
    out = _call("step_autoreset", [
        jax.ShapeDtypeStruct(batch + (8,), jnp.float32), *_state_shapes(batch),
        jax.ShapeDtypeStruct(batch, jnp.float32), jax.ShapeDtypeStruct(batch, jnp.bool_),
        jax.ShapeDtypeStruct(batch, jnp.int32), jax.ShapeDtypeStruct(batch, jnp.bool_),
        jax.ShapeDtypeStruct(batch + (8,), jnp.float32),
    ], *state_leaves(state), action, jnp.asarray(dispersion, jnp.float32),
        jnp.asarray(heights, jnp.float32), jnp.asarray(force, jnp.float32), max_steps,
        velocity_iterations=velocity_iterations, position_iterations=position_iterations)
    obs, st = out[0], state_from_leaves(out[1 : n + 1])
    reward, terminated, outcome, truncated, final_obs = out[n + 1 :]
    return obs, st, reward, terminated, truncated, final_obs, outcome


# --- the env -----------------------------------------------------------------------------


class NativeLunarLander(LunarLanderBase):
    """LunarLander-v3 stepped by the C++ port (CPU; `LunarLanderBase` has the
    observation, actions and rewards). The same keys, draws and bits as the JAX
    port's `LunarLander`.

    Batching: every operation is one FFI call whose batch is explicit
    (`vmap_method="broadcast_all"`): under `jax.vmap`, however nested, the batch grows
    leading dimensions and the kernel steps every world of it in one call, resetting
    only the worlds whose episode ended. `step_batch` is `jax.vmap(step)`.
    """

    backend = "native"

    def reset_from_draws(self, heights, force) -> tuple[jax.Array, EnvState]:
        return reset(heights, force, **self._iterations)

    def step_with_dispersion(self, state: EnvState, action, dispersion):
        return step(state, action, dispersion, **self._iterations)[:4]

    def step_env(self, key, state: EnvState, action, params: EnvParams):
        obs, state, reward, terminated, out = step(state, action, draw_dispersion(key), **self._iterations)
        return obs, state, reward, terminated, {"outcome": out}

    def step(self, key, state: EnvState, action, params: EnvParams | None = None):
        """gymnax's `step` in one native call: the same keys and draws as the JAX
        port's (dispersion from the step key; terrain and force from the reset key),
        with the reset done only where the episode ended.

        Returns (obs, state, reward, terminated, truncated, info) as gymnax does.
        """
        if params is None:
            params = self.default_params
        dispersion, heights, force = step_draws(key)
        obs, new, reward, terminated, truncated, final_obs, out = step_autoreset(
            state, jnp.asarray(action, jnp.int32), dispersion, heights, force, params.max_steps_in_episode,
            **self._iterations,
        )
        info = {"outcome": out, "terminated": terminated, "truncated": truncated, "final_observation": final_obs}
        return obs, new, reward, terminated, truncated, info

    def step_batch(self, key, state: EnvState, action, params: EnvParams):
        return jax.vmap(self.step, in_axes=(0, 0, 0, None))(key, state, action, params)


# --- test entry points: the narrow phase and time of impact ---------------------------


def _shape_ids(shape_name: str, n: int):
    return jnp.full((n,), {"hull": 0, "leg": 1}[shape_name], jnp.int32)


def collide_edge_polygon(shape_name: str, edges, xf):
    """cpp/collide.h's collide_edge_polygon for a batch: edges f32 [N, 4], xf f32 [N, 4]
    (sin, cos, px, py). Returns the collide.Manifold fields, leading axis N."""
    from vbdsqn_jax.envs.lunar_lander.collide import Manifold

    _require()
    n = edges.shape[0]
    s = lambda *shape, d=jnp.float32: jax.ShapeDtypeStruct((n,) + shape, d)  # noqa: E731
    out = jax.ffi.ffi_call(_PREFIX + "collide", [s(d=jnp.int32), s(d=jnp.int32), s(2), s(2), s(2, 2), s(2, d=jnp.int32)])(
        _shape_ids(shape_name, n), jnp.asarray(edges, jnp.float32), jnp.asarray(xf, jnp.float32))
    return Manifold(*out)


def time_of_impact(shape_name: str, edges, sweeps):
    """cpp/toi.h's time_of_impact for a batch: edges f32 [N, 4], sweeps f32 [N, 9]
    (local centre, c0, a0, c, a, alpha0). Returns (state int32 [N], t f32 [N])."""
    _require()
    n = edges.shape[0]
    return jax.ffi.ffi_call(_PREFIX + "toi", [jax.ShapeDtypeStruct((n,), jnp.int32), jax.ShapeDtypeStruct((n,), jnp.float32)])(
        _shape_ids(shape_name, n), jnp.asarray(edges, jnp.float32), jnp.asarray(sweeps, jnp.float32))
