"""One registry for every environment the trainer can run, and everything the library
knows about each.

    envs.register(envs.EnvSpec("Acrobot-v1", lambda: gymnax.make("Acrobot-v1"), reward_scale=1.0))
    env, params = envs.make("Acrobot-v1")
    envs.spec("LunarLander-v2").gymnasium_id          # "LunarLander-v3"

`make(name)` returns a gymnax environment and its default params, with the episode
caps the paper uses. Environments are gymnax `Environment`s: pure `reset_env` /
`step_env` over pytree states, so they jit, vmap and scan. An `EnvSpec` holds the
facts the trainer, the divergence check, gymnasium scoring and the report ask of an
env, so adding one is one `register` call.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Callable

if TYPE_CHECKING:
    from gymnax.environments.environment import Environment, EnvParams

# Factories import gymnax when called, not here: importing gymnax starts JAX's
# backends, and `vbdsqn_jax.use_cpu_cores` must run before that.
EnvFactory = Callable[..., "tuple[Environment, EnvParams]"]
BACKENDS = ("auto", "native", "jax")


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """One environment and what the library knows about it.

    Attributes:
      name: the config's `env` value.
      factory: `factory()` -> `(env, params)`; with `native`, `factory(backend)` with
        backend "native" or "jax".
      native: whether the env has a native (C++) step (`resolve_backend`).
      reward_scale: the largest |reward| of one step, for the divergence check's
        bound on |Q| (`divergence.q_bound`); None turns the check off for this env.
      gymnasium_id: the gymnasium environment `evaluate --gymnasium` scores in; None:
        no counterpart.
      paper_name: the paper's task these runs reproduce (its tables and figures in
        `paper`); None: not one of the paper's.
      port_of: the simulator the env's JAX step reproduces ("Box2D"), named in the
        report's backend line; None for an env that is JAX from the start.
      lane_capacity: the sub-batch width in which the evaluation steps a changing
        subset of many episodes (`lanes.where_lanes`); None steps them all at once.
        An env whose batched step is costly per call (LunarLander's, near its best
        speed per episode from ~256 episodes: benchmarks/README.md) sets it, so a few
        long episodes do not pay for a whole pool.
    """

    name: str
    factory: EnvFactory
    native: bool = False
    reward_scale: float | None = None
    gymnasium_id: str | None = None
    paper_name: str | None = None
    port_of: str | None = None
    lane_capacity: int | None = None


_REGISTRY: dict[str, EnvSpec] = {}


def register(spec: EnvSpec, *, replace: bool = False) -> None:
    """Registers an environment under `spec.name`; `replace` overrides a registration
    (e.g. `dataclasses.replace(envs.spec(name), lane_capacity=64)`)."""
    if spec.name in _REGISTRY and not replace:
        raise ValueError(f"environment {spec.name!r} is already registered; pass replace=True to override it")
    _REGISTRY[spec.name] = spec


def spec(name: str) -> EnvSpec:
    """The EnvSpec registered under `name`.

    Raises:
      KeyError: if `name` is not registered; the message lists the valid names.
    """
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown environment {name!r}; valid names are: {', '.join(names())}") from None


def find(name: str) -> EnvSpec | None:
    """The EnvSpec registered under `name`, or None (a run directory may name an env
    this installation does not register)."""
    return _REGISTRY.get(name)


def specs() -> tuple[EnvSpec, ...]:
    """Every registered EnvSpec, sorted by name."""
    return tuple(_REGISTRY[n] for n in names())


def resolve_backend(name: str, backend: str = "auto") -> str:
    """The backend an environment runs on: "native" or "jax".

    "auto" is native where the env has a native step, the default device is a CPU
    and the library builds (see envs/lunar_lander/native.py), else jax.

    Raises:
      ValueError: one sentence, for an unknown backend, "native" for an env without a
        native step, or "native" where it cannot run.
    """
    if backend not in BACKENDS:
        raise ValueError(f"`backend` is {backend!r}, but it must be one of {', '.join(BACKENDS)}")
    if not spec(name).native:
        if backend == "native":
            native = ", ".join(s.name for s in specs() if s.native)
            raise ValueError(f"`backend` is native, but {name} has no native step (only {native} has)")
        return "jax"
    from vbdsqn_jax.envs.lunar_lander.backends import resolve_backend as resolve_lunar

    return resolve_lunar(backend)


def names() -> tuple[str, ...]:
    """The registered environment names, sorted."""
    return tuple(sorted(_REGISTRY))


def make(name: str, episode_cap: int | None = None, backend: str = "auto") -> tuple[Environment, EnvParams]:
    """Returns `(env, params)` for a registered environment name.

    Args:
      name: a registered environment name.
      episode_cap: steps after which an episode is truncated; None keeps the
        registered cap (CartPole-v1 1000, MountainCar-v0 200, LunarLander 1000).
      backend: "auto", "native" or "jax" (`resolve_backend`).

    Raises:
      KeyError: if `name` is not registered; the message lists the valid names.
    """
    registered = spec(name)
    resolved = resolve_backend(name, backend)
    env, params = registered.factory(resolved) if registered.native else registered.factory()
    if episode_cap is not None:
        params = params.replace(max_steps_in_episode=int(episode_cap))
    return env, params


def _cartpole() -> tuple[Environment, EnvParams]:
    import gymnax

    env, params = gymnax.make("CartPole-v1")
    # The paper caps CartPole-v1 episodes at 1000 steps (threshold Δ, Section 3.1),
    # not gymnasium's 500.
    return env, params.replace(max_steps_in_episode=1000)


def _mountain_car() -> tuple[Environment, EnvParams]:
    import gymnax

    return gymnax.make("MountainCar-v0")  # 200-step cap, as gymnasium's registration


def _lunar_lander(backend: str) -> tuple[Environment, EnvParams]:
    # Imported lazily: the other environments need none of the Box2D port.
    from vbdsqn_jax.envs.lunar_lander import make_lunar_lander

    env = make_lunar_lander(backend)
    return env, env.default_params  # 1000-step cap, as gymnasium's registration


register(EnvSpec("CartPole-v1", _cartpole, reward_scale=1.0, gymnasium_id="CartPole-v1", paper_name="CartPole-v1"))
register(EnvSpec("MountainCar-v0", _mountain_car, reward_scale=1.0, gymnasium_id="MountainCar-v0",
                 paper_name="MountainCar-v0"))
# Without wind, v2 and v3 share their dynamics (v3 changed wind seeding and bounds), so
# both are the paper's LunarLander-v2 and both score in gymnasium's LunarLander-v3 (the
# v2 registration is gone from gymnasium). Reward scale: the ±100 of a crash or a landing.
for _name in ("LunarLander-v3", "LunarLander-v2"):
    register(EnvSpec(_name, _lunar_lander, native=True, reward_scale=100.0, gymnasium_id="LunarLander-v3",
                     paper_name="LunarLander-v2", port_of="Box2D", lane_capacity=256))
