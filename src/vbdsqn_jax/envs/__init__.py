"""One registry for every environment the trainer can run.

`make(name)` returns a gymnax environment and its default params, with the
episode caps the paper uses. Environments are gymnax `Environment`s: pure
`reset_env` / `step_env` over pytree states, so they jit, vmap and scan.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

if TYPE_CHECKING:
    from gymnax.environments.environment import Environment, EnvParams

# Factories import gymnax when called, not here: importing gymnax starts JAX's
# backends, and `vbdsqn_jax.use_cpu_cores` must run before that.
EnvFactory = Callable[..., "tuple[Environment, EnvParams]"]

_REGISTRY: dict[str, EnvFactory] = {}
_NATIVE: set[str] = set()  # environments with a native (C++) step
BACKENDS = ("auto", "native", "jax")


def register(name: str, factory: EnvFactory, native: bool = False) -> None:
    """Registers `factory` under `name`: `factory()` -> `(env, params)`, and for an
    environment with a native step (`native=True`) `factory(backend)` with backend
    "native" or "jax"."""
    if name in _REGISTRY:
        raise ValueError(f"environment {name!r} is already registered")
    _REGISTRY[name] = factory
    if native:
        _NATIVE.add(name)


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
    if name not in _NATIVE:
        if backend == "native":
            raise ValueError(f"`backend` is native, but {name} has no native step (only {', '.join(sorted(_NATIVE))} has)")
        return "jax"
    from vbdsqn_jax.envs.lunar_lander.env import resolve_backend as resolve_lunar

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
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise KeyError(
            f"unknown environment {name!r}; valid names are: {', '.join(names())}"
        ) from None
    resolved = resolve_backend(name, backend)
    env, params = factory(resolved) if name in _NATIVE else factory()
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
    from vbdsqn_jax.envs.lunar_lander import LunarLander

    env = LunarLander(backend=backend)
    return env, env.default_params  # 1000-step cap, as gymnasium's registration


register("CartPole-v1", _cartpole)
register("MountainCar-v0", _mountain_car)
register("LunarLander-v3", _lunar_lander, native=True)
# Without wind, v2 and v3 share their dynamics (v3 changed wind seeding and bounds).
register("LunarLander-v2", _lunar_lander, native=True)
