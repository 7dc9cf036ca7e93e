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
EnvFactory = Callable[[], "tuple[Environment, EnvParams]"]

_REGISTRY: dict[str, EnvFactory] = {}


def register(name: str, factory: EnvFactory) -> None:
    """Registers `factory` (no arguments -> `(env, params)`) under `name`."""
    if name in _REGISTRY:
        raise ValueError(f"environment {name!r} is already registered")
    _REGISTRY[name] = factory


def names() -> tuple[str, ...]:
    """The registered environment names, sorted."""
    return tuple(sorted(_REGISTRY))


def make(name: str, episode_cap: int | None = None) -> tuple[Environment, EnvParams]:
    """Returns `(env, params)` for a registered environment name.

    Args:
      name: a registered environment name.
      episode_cap: steps after which an episode is truncated; None keeps the
        registered cap (CartPole-v1 1000, MountainCar-v0 200, LunarLander 1000).

    Raises:
      KeyError: if `name` is not registered; the message lists the valid names.
    """
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise KeyError(
            f"unknown environment {name!r}; valid names are: {', '.join(names())}"
        ) from None
    env, params = factory()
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


def _lunar_lander() -> tuple[Environment, EnvParams]:
    # Imported lazily: the other environments need none of the Box2D port.
    from vbdsqn_jax.envs.lunar_lander import LunarLander

    env = LunarLander()
    return env, env.default_params  # 1000-step cap, as gymnasium's registration


register("CartPole-v1", _cartpole)
register("MountainCar-v0", _mountain_car)
register("LunarLander-v3", _lunar_lander)
# Without wind, v2 and v3 share their dynamics (v3 changed wind seeding and bounds).
register("LunarLander-v2", _lunar_lander)
