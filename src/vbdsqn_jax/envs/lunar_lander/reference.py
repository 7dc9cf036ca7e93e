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


class Rollout:
    """Batched episodes of our env on explicit draws, run in compiled chunks of steps.

    One compiled chunk function serves every policy and batch content of a given batch
    size: the policy (gymnasium's heuristic or replayed actions) is a traced flag.

    Args:
      env: the LunarLander.
      chunk: steps per compiled call; the run stops after the chunk in which every
        episode has ended.
    """

    def __init__(self, env: E.LunarLander, chunk: int = 100):
        self.env = env
        self.chunk = chunk

        def body(carry, x):
            obs, st, done = carry
            d, a_given, use_heuristic, freeze = x
            a = jnp.where(use_heuristic, E.heuristic(obs), a_given).astype(jnp.int32)
            obs2, st2, r, term = env.step_with_dispersion(st, a, d)
            # A finished episode is frozen (unless `freeze` is off, for robustness
            # tests that keep simulating after termination).
            hold = done & freeze
            st2 = jax.tree.map(lambda n, o: jnp.where(hold, o, n), st2, st)
            obs2 = jnp.where(hold, obs, obs2)
            out = dict(
                obs=obs2, rewards=jnp.where(done, 0.0, r), actions=a,
                done=term & ~done, outcome=E.outcome(st2),
                touching=jnp.any(st2.world.pairs.touching),
            )
            return (obs2, st2, done | term), out

        def run(obs, st, done, disp, acts, use_heuristic, freeze):
            n = disp.shape[0]
            xs = (disp, acts, jnp.broadcast_to(use_heuristic, (n,)), jnp.broadcast_to(freeze, (n,)))
            (obs, st, done), out = jax.lax.scan(body, (obs, st, done), xs)
            return obs, st, done, out

        self._chunk = jax.jit(jax.vmap(run, in_axes=(0, 0, 0, 0, 0, None, None)))
        self._reset = jax.jit(jax.vmap(env.reset_from_draws))

    def reset(self, heights, force):
        """(obs [B, 8], state) after reset on the given draws."""
        return self._reset(heights, force)

    def run(self, heights, force, disp, actions=None, heuristic=True, steps=MAX_STEPS,
            start=None, freeze=True):
        """Run B episodes for up to `steps` steps.

        Args:
          heights [B, 12], force [B, 2], disp [B, steps + 1, 2] (row 0 is reset's),
          actions [B, steps] (replayed unless heuristic), start: optional (obs, state)
          to begin from instead of the reset.
        Returns numpy arrays: obs [B, L + 1, 8], rewards/actions/done/outcome/touching
        [B, L] with L <= steps the steps actually run.
        """
        b = heights.shape[0]
        obs, st = self.reset(heights, force) if start is None else start
        done = jnp.zeros(b, bool)
        if actions is None:
            actions = jnp.zeros((b, steps), jnp.int32)
        outs = []
        for t0 in range(0, steps, self.chunk):
            n = min(self.chunk, steps - t0)
            d = disp[:, 1 + t0 : 1 + t0 + self.chunk]
            a = actions[:, t0 : t0 + self.chunk]
            if n < self.chunk:  # keep one compiled shape; the padding steps are dropped
                d = jnp.pad(d, ((0, 0), (0, self.chunk - n), (0, 0)))
                a = jnp.pad(a, ((0, 0), (0, self.chunk - n)))
            first_obs = obs
            obs, st, done, out = self._chunk(obs, st, done, d, a, jnp.asarray(heuristic), jnp.asarray(freeze))
            out = jax.tree.map(lambda x: np.asarray(x)[:, :n], out)
            if not outs:
                out["obs"] = np.concatenate([np.asarray(first_obs)[:, None], out["obs"]], 1)
            outs.append(out)
            if freeze and bool(np.all(np.asarray(done))):
                break
        self.last_state = st
        return {k: np.concatenate([o[k] for o in outs], 1) for k in outs[0]}


def summarize_ours(out, steps: int = MAX_STEPS) -> list[Episode]:
    """Turn a Rollout.run result into Episodes."""
    eps = []
    n, run = out["rewards"].shape
    for i in range(n):
        done = np.asarray(out["done"][i])
        end = int(np.argmax(done)) if done.any() else run - 1
        length = end + 1
        outcome = int(out["outcome"][i][end]) if done.any() else OUTCOME_TIME_LIMIT
        touch = np.asarray(out["touching"][i][:length])
        rewards = np.asarray(out["rewards"][i][:length], np.float64)
        eps.append(Episode(
            np.asarray(out["obs"][i][: length + 1]), rewards,
            np.asarray(out["actions"][i][:length]), outcome, float(rewards.sum()),
            int(np.argmax(touch)) + 1 if touch.any() else -1,
        ))
    return eps


def mean_difference(ours, theirs) -> tuple[float, float]:
    """Difference of two sample means and its (Welch) standard error.

    Args: ours [n], theirs [m] episode returns. Returns (mean(ours) - mean(theirs), s.e.).
    """
    ours, theirs = np.asarray(ours, np.float64), np.asarray(theirs, np.float64)
    se = np.sqrt(ours.var(ddof=1) / len(ours) + theirs.var(ddof=1) / len(theirs))
    return float(ours.mean() - theirs.mean()), float(se)


def run_gymnasium_seeded(seed: int, policy: str = "heuristic", rng=None) -> Episode:
    """A plain gymnasium episode from `reset(seed=seed)` (its own draws), for
    distribution comparisons. policy: "heuristic" or "random" (actions from rng)."""
    from gymnasium.envs.box2d.lunar_lander import LunarLander, heuristic

    env = LunarLander()
    obs, _ = env.reset(seed=seed)
    rewards, outcome = [], OUTCOME_TIME_LIMIT
    for _ in range(MAX_STEPS):
        a = int(heuristic(env, obs)) if policy == "heuristic" else int(rng.integers(4))
        obs, r, term, _, _ = env.step(a)
        rewards.append(r)
        if term:
            outcome = (E.OUTCOME_LANDED if not env.lander.awake else
                       E.OUTCOME_CRASHED if env.game_over else E.OUTCOME_OUT_OF_BOUNDS)
            break
    env.close()
    rewards = np.asarray(rewards, np.float64)
    return Episode(np.zeros((0, 8), np.float32), rewards, np.zeros(0), outcome,
                   float(rewards.sum()), -1)


def native_vs_jax(free_episodes: int = 20, heuristic_episodes: int = 100) -> dict:
    """The native step against the JAX port on the same draws.

    Free flight: random actions, the contact-free part of the first 100 steps of
    `free_episodes` episodes, max |obs difference| (overall and per component).
    Through landing: gymnasium's heuristic on `heuristic_episodes` episodes, how many
    end with the same outcome. Run it where XLA:CPU emits no fused multiply-adds
    (XLA_FLAGS=--xla_cpu_max_isa=AVX on x86-64): the native step never fuses, so
    that the comparison sees the two algorithms, not XLA's contraction.
    """
    from vbdsqn_jax.envs.lunar_lander.backends import make_lunar_lander

    n = max(free_episodes, heuristic_episodes)
    runs = {b: Rollout(make_lunar_lander(b), chunk=100) for b in ("jax", "native")}
    keys = jax.random.split(jax.random.key(11), n)
    h, f, d = jax.vmap(lambda k: episode_draws(k, MAX_STEPS))(keys)
    acts = jax.random.randint(jax.random.key(12), (n, MAX_STEPS), 0, 4)
    free = {b: summarize_ours(r.run(h, f, d, acts, heuristic=False, steps=100), 100) for b, r in runs.items()}
    worst = np.zeros(8)
    for a, b in zip(free["jax"][:free_episodes], free["native"][:free_episodes]):
        lim = min([101, len(a.obs), len(b.obs)] + [c for c in (a.contact_step, b.contact_step) if c > 0])
        worst = np.maximum(worst, np.abs(a.obs[:lim] - b.obs[:lim]).max(0))
    keys = jax.random.split(jax.random.key(21), n)
    h, f, d = jax.vmap(lambda k: episode_draws(k, MAX_STEPS))(keys)
    heur = {b: summarize_ours(r.run(h, f, d, heuristic=True)) for b, r in runs.items()}
    agree = sum(a.outcome == b.outcome for a, b in zip(heur["jax"][:heuristic_episodes], heur["native"][:heuristic_episodes]))
    return {"free_flight_max_obs_diff": float(worst.max()), "free_flight_per_component": worst.tolist(),
            "heuristic_outcomes_agree": int(agree), "heuristic_episodes": heuristic_episodes}
