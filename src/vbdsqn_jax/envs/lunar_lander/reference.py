"""Run gymnasium's Box2D LunarLander-v3 and this port on the same random draws.

gymnasium draws everything from `self.np_random`: at reset the 12 terrain heights
(`uniform(0, H/2, size=12)`) and the initial force (two `uniform(-1000, 1000)`), then
two `uniform(-1, 1)` dispersion values in every step, reset's own `step(0)` included.
`InjectedDraws` stands in for that generator and hands out our values in that order,
checking each call's arguments, so both simulators see identical terrain, force and
engine noise. Used by the fidelity tests and the benchmark report; needs
`gymnasium[box2d]` (a test dependency), imported only when called.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax.envs.lunar_lander import env as E

OUTCOME_TIME_LIMIT = 4
OUTCOMES = E.OUTCOME_NAMES + ("time limit",)
MAX_STEPS = 1000


class InjectedDraws:
    """A stand-in for gymnasium's `np_random` that returns prescribed values.

    Args:
      heights: [12] terrain heights; force: [2]; dispersions: [T, 2] in [-1, 1), one
        row per step including reset's step(0) (row 0).
    """

    def __init__(self, heights, force, dispersions):
        self._queue = [("h", np.asarray(heights, np.float64))]
        self._queue += [("f", float(x)) for x in np.asarray(force, np.float64)]
        self._disp = np.asarray(dispersions, np.float64).reshape(-1)
        self._i = 0

    def uniform(self, low=0.0, high=1.0, size=None):
        if self._queue:
            kind, value = self._queue.pop(0)
            expect = {"h": (0.0, 400 / 30 / 2, (12,)), "f": (-1000.0, 1000.0, None)}[kind]
            if (low, high, None if size is None else tuple(np.atleast_1d(size))) != expect:
                raise AssertionError(f"unexpected draw uniform({low}, {high}, {size}) for {kind}")
            return value
        if (low, high, size) != (-1.0, 1.0, None):
            raise AssertionError(f"unexpected draw uniform({low}, {high}, {size})")
        value = self._disp[self._i]
        self._i += 1
        return float(value)

    def integers(self, *args, **kwargs):  # only the wind uses it
        raise AssertionError("wind is disabled; integers() must not be drawn")


@dataclass
class Episode:
    """One episode: obs f32 [L + 1, 8] (reset's first), rewards [L], actions [L],
    outcome (index into OUTCOMES), ret (sum of rewards), contact_step (first step with a
    touching contact, -1 if none)."""

    obs: np.ndarray
    rewards: np.ndarray
    actions: np.ndarray
    outcome: int
    ret: float
    contact_step: int


def episode_draws(key, steps: int = MAX_STEPS):
    """Our draws for one episode: heights [12], force [2], dispersions [steps + 1, 2].

    Row 0 of the dispersions is reset's step(0); row t is step t. The same key always
    gives the same draws, so our env and gymnasium can be fed identically.
    """
    k_terrain, k_force, k_disp = jax.random.split(key, 3)
    heights = E.draw_terrain(k_terrain)
    force = E.draw_force(k_force)
    disp = jax.vmap(E.draw_dispersion)(jax.random.split(k_disp, steps + 1))
    return heights, force, disp


def run_gymnasium(heights, force, dispersions, policy, steps: int = MAX_STEPS) -> Episode:
    """One gymnasium episode on the given draws.

    policy: "heuristic", or an int array [steps] of actions to replay.
    """
    from gymnasium.envs.box2d.lunar_lander import LunarLander, heuristic

    env = LunarLander()
    env._np_random = InjectedDraws(heights, force, dispersions)
    obs, _ = env.reset()
    u = env
    traj = [obs]
    rewards, actions = [], []
    outcome = OUTCOME_TIME_LIMIT
    contact_step = -1
    for t in range(steps):
        a = int(heuristic(env, obs)) if isinstance(policy, str) else int(policy[t])
        obs, r, term, _, _ = env.step(a)
        traj.append(obs)
        rewards.append(r)
        actions.append(a)
        if contact_step < 0 and any(c.touching for c in u.world.contacts):
            contact_step = t + 1
        if term:
            if not u.lander.awake:
                outcome = E.OUTCOME_LANDED
            elif u.game_over:
                outcome = E.OUTCOME_CRASHED
            else:
                outcome = E.OUTCOME_OUT_OF_BOUNDS
            break
    env.close()
    rewards = np.asarray(rewards, np.float64)
    return Episode(np.asarray(traj, np.float32), rewards, np.asarray(actions), outcome,
                   float(rewards.sum()), contact_step)


def make_rollout(env: E.LunarLander, steps: int = MAX_STEPS, policy: str = "heuristic"):
    """A jitted batch rollout of our env on explicit draws.

    Returns f(heights [B, 12], force [B, 2], disp [B, steps + 1, 2], actions [B, steps])
    -> dict of obs [B, steps + 1, 8], rewards [B, steps], actions [B, steps],
    done [B, steps] (terminated at that step), outcome [B, steps], touching [B, steps].
    `actions` is ignored for the heuristic policy. Steps after termination are
    computed on a frozen state and must be masked by the caller.
    """

    def one(heights, force, disp, acts):
        obs0, st0 = env.reset_from_draws(heights, force)

        def body(carry, x):
            obs, st, done = carry
            d, a_given, t = x
            a = E.heuristic(obs) if policy == "heuristic" else a_given
            obs2, st2, r, term = env.step_with_dispersion(st, a, d)
            # Freeze a finished episode so its values stay finite and fixed.
            st2 = jax.tree.map(lambda n, o: jnp.where(done, o, n), st2, st)
            obs2 = jnp.where(done, obs, obs2)
            out = dict(
                obs=obs2, rewards=jnp.where(done, 0.0, r), actions=a,
                done=term & ~done, outcome=E.outcome(st2),
                touching=jnp.any(st2.world.pairs.touching),
            )
            return (obs2, st2, done | term), out

        xs = (disp[1:], acts, jnp.arange(steps))
        _, out = jax.lax.scan(body, (obs0, st0, jnp.zeros((), bool)), xs)
        out["obs"] = jnp.concatenate([obs0[None], out["obs"]], 0)
        return out

    return jax.jit(jax.vmap(one))


def summarize_ours(out, steps: int = MAX_STEPS) -> list[Episode]:
    """Turn a make_rollout result (numpy) into Episodes."""
    eps = []
    n = out["rewards"].shape[0]
    for i in range(n):
        done = np.asarray(out["done"][i])
        end = int(np.argmax(done)) if done.any() else steps - 1
        length = end + 1
        if done.any():
            outcome = int(out["outcome"][i][end])
        else:
            outcome = OUTCOME_TIME_LIMIT
        touch = np.asarray(out["touching"][i][:length])
        rewards = np.asarray(out["rewards"][i][:length], np.float64)
        eps.append(Episode(
            np.asarray(out["obs"][i][: length + 1]), rewards,
            np.asarray(out["actions"][i][:length]), outcome, float(rewards.sum()),
            int(np.argmax(touch)) + 1 if touch.any() else -1,
        ))
    return eps
