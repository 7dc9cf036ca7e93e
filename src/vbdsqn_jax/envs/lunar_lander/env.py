"""LunarLander-v3 (discrete actions, no wind) as a gymnax environment.

The step follows gymnasium's `LunarLander.step` line by line: two dispersion draws,
engine impulses applied to the hull at once, one `world.Step(1/50, 180, 60)`, then the
observation, the shaping reward and the termination rules. `reset` draws the terrain
and the initial random force and, as gymnasium does through `self.step(0)`, performs
the world's first step (so it also draws two, unused, dispersion values).

The Box2D part starts at `world.py`, whose docstring maps its modules.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from gymnax.environments import environment, spaces

from vbdsqn_jax import lanes
from vbdsqn_jax.envs.lunar_lander import constants as C
from vbdsqn_jax.envs.lunar_lander import bodies as B
from vbdsqn_jax.envs.lunar_lander import joint as J
from vbdsqn_jax.envs.lunar_lander import pairs as P
from vbdsqn_jax.envs.lunar_lander import world as Wd
from vbdsqn_jax.envs.lunar_lander.math2d import mul_xf

OUTCOME_RUNNING, OUTCOME_LANDED, OUTCOME_CRASHED, OUTCOME_OUT_OF_BOUNDS = 0, 1, 2, 3
OUTCOME_NAMES = ("running", "landed asleep", "crashed", "out of bounds")


@struct.dataclass
class EnvState(environment.EnvState):
    """State of one LunarLander episode.

    Attributes:
      world: the Box2D world (bodies, joints, contacts, broad-phase, sleep, flags).
      smooth_y: f32 [11] terrain heights at x = 0, 2, ..., 20 m.
      prev_shaping: f32 [] shaping term of the previous step.
      last_action: int32 [] the action that produced this state (for rendering).
      time: int32 [] steps since reset (reset's own world step not counted).
    """

    world: Wd.World
    smooth_y: jax.Array
    prev_shaping: jax.Array
    last_action: jax.Array
    time: int


@struct.dataclass
class EnvParams(environment.EnvParams):
    """gymnasium's registration caps LunarLander-v3 at 1000 steps."""

    max_steps_in_episode: int = 1000


def draw_terrain(key) -> jax.Array:
    """The 12 terrain heights ~ U(0, H/2): f32 [12] (u * H/2 + 0: fused or not, the same
    bits; see `draw_force`)."""
    return jax.random.uniform(key, (C.CHUNKS + 1,), minval=0.0, maxval=C.H / 2)


def draw_force(key) -> jax.Array:
    """The initial random force on the hull ~ U(-1000, 1000)^2: f32 [2].

    Drawn as U(-1, 1) times 1000, not as `uniform(minval=-1000, maxval=1000)`:
    that computes u * 2000 - 1000, which XLA:CPU fuses into one multiply-add in some
    compiled contexts and not in others, so the same key gave forces one ulp apart
    inside and outside a loop (and an evaluation's returns depended on its sub-batch
    width). U(-1, 1) is u * 2 - 1, exact either way, and the product by 1000 is
    one rounding, so every context gets the same bits.
    """
    return jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0) * np.float32(C.INITIAL_RANDOM)


def draw_dispersion(key) -> jax.Array:
    """The two per-step engine dispersion draws U(-1, 1) (before the 1/SCALE): f32 [2]."""
    return jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0)


def smooth_terrain(heights) -> jax.Array:
    """gymnasium's terrain: pad heights at H/4, then 0.33 * (h[i-1] + h[i] + h[i+1]).

    heights f32 [12] -> smooth_y f32 [11]; index -1 wraps to the last height.
    """
    pad = np.float32(C.HELIPAD_Y)
    mid = C.CHUNKS // 2
    h = heights.astype(jnp.float32).at[mid - 2 : mid + 3].set(pad)
    prev = jnp.roll(h, 1)[: C.CHUNKS]
    nxt = h[1 : C.CHUNKS + 1]
    return np.float32(0.33) * (prev + h[: C.CHUNKS] + nxt)


def _initial_world() -> Wd.World:
    """Bodies as gymnasium creates them, before the first step."""
    f32 = jnp.float32
    hx, hy = np.float32(C.INITIAL_X), np.float32(C.INITIAL_Y)
    pos = [(hx, hy, np.float32(0.0))] + [
        (C.LEG_X0[i], hy, C.LEG_ANGLE0[i]) for i in range(2)
    ]
    # ResetMassData puts the centre at b2Mul(xf, localCenter).
    cs, fats = [], []
    for b, (x, y, a) in enumerate(pos):
        s, c = jnp.sin(f32(a)), jnp.cos(f32(a))
        lc = B.LOCAL_CENTER[b]
        cs.append(jnp.stack(mul_xf(s, c, f32(x), f32(y), lc[0], lc[1])))
        fats.append(P.initial_fat(b, s, c, f32(x), f32(y)))
    bodies = B.Bodies(
        c=jnp.stack(cs), a=jnp.array([p[2] for p in pos], f32),
        v=jnp.zeros((3, 2), f32), w=jnp.zeros(3, f32),
    )
    joints = J.Joints(
        impulse=jnp.zeros((2, 3), f32), motor=jnp.zeros(2, f32), limit=jnp.zeros(2, jnp.int32)
    )
    return Wd.World(
        bodies=bodies, joints=joints, pairs=P.empty_pairs(), fat=jnp.stack(fats),
        sleep_time=jnp.zeros(3, f32), awake=jnp.ones((), bool),
        leg_contact=jnp.zeros(2, bool), game_over=jnp.zeros((), bool),
        key_counter=jnp.zeros((), jnp.int32), stepped=jnp.zeros((), bool),
    )


def hull_origin(world: Wd.World):
    """lander.position (the body origin, not the centre of mass): (x, y)."""
    _, _, px, py = B.origin(B.HULL, world.bodies.c[0, 0], world.bodies.c[0, 1], world.bodies.a[0])
    return px, py


def observation(world: Wd.World) -> jax.Array:
    """gymnasium's 8-vector: f32 [8]."""
    px, py = hull_origin(world)
    vx, vy = world.bodies.v[0, 0], world.bodies.v[0, 1]
    half_w = np.float32(C.W / 2)
    half_h = np.float32(C.H / 2)
    return jnp.stack(
        [
            (px - half_w) / half_w,
            (py - np.float32(C.HELIPAD_Y + C.LEG_DOWN / C.SCALE)) / half_h,
            vx * np.float32(C.W / 2 / C.FPS),
            vy * np.float32(C.H / 2 / C.FPS),
            world.bodies.a[0],
            np.float32(20.0 / C.FPS) * world.bodies.w[0],
            world.leg_contact[0].astype(jnp.float32),
            world.leg_contact[1].astype(jnp.float32),
        ]
    )


def shaping(obs) -> jax.Array:
    return (
        -100.0 * jnp.sqrt(obs[0] * obs[0] + obs[1] * obs[1])
        - 100.0 * jnp.sqrt(obs[2] * obs[2] + obs[3] * obs[3])
        - 100.0 * jnp.abs(obs[4])
        + 10.0 * obs[6]
        + 10.0 * obs[7]
    )


def apply_engines(world: Wd.World, action, dispersion) -> tuple[Wd.World, jax.Array, jax.Array]:
    """Engine impulses on the hull, before world.Step. dispersion: f32 [2] U(-1, 1).

    Returns (world, m_power, s_power).
    """
    d0 = dispersion[0] / np.float32(C.SCALE)
    d1 = dispersion[1] / np.float32(C.SCALE)
    ang = world.bodies.a[0]
    tip0, tip1 = jnp.sin(ang), jnp.cos(ang)
    side0, side1 = -tip1, tip0
    px, py = hull_origin(world)

    main = action == 2
    lever = np.float32(C.MAIN_ENGINE_Y_LOCATION / C.SCALE) + 2.0 * d0
    m_ox = tip0 * lever + side0 * d1
    m_oy = -tip1 * lever - side1 * d1
    m_imp = (-m_ox * np.float32(C.MAIN_ENGINE_POWER), -m_oy * np.float32(C.MAIN_ENGINE_POWER))
    m_pt = (px + m_ox, py + m_oy)

    side = (action == 1) | (action == 3)
    direction = (action - 2).astype(jnp.float32)
    arm = 3.0 * d1 + direction * np.float32(C.SIDE_ENGINE_AWAY / C.SCALE)
    s_ox = tip0 * d0 + side0 * arm
    s_oy = -tip1 * d0 - side1 * arm
    s_imp = (-s_ox * np.float32(C.SIDE_ENGINE_POWER), -s_oy * np.float32(C.SIDE_ENGINE_POWER))
    s_pt = (
        px + s_ox - tip0 * np.float32(17.0 / C.SCALE),
        py + s_oy + tip1 * np.float32(C.SIDE_ENGINE_HEIGHT / C.SCALE),
    )

    fired = main | side
    ix = jnp.where(main, m_imp[0], s_imp[0])
    iy = jnp.where(main, m_imp[1], s_imp[1])
    ptx = jnp.where(main, m_pt[0], s_pt[0])
    pty = jnp.where(main, m_pt[1], s_pt[1])
    # b2Body::ApplyLinearImpulse (wake = True).
    cx, cy = world.bodies.c[0, 0], world.bodies.c[0, 1]
    vx = world.bodies.v[0, 0] + C.HULL_INV_MASS * ix
    vy = world.bodies.v[0, 1] + C.HULL_INV_MASS * iy
    w = world.bodies.w[0] + C.HULL_INV_I * ((ptx - cx) * iy - (pty - cy) * ix)
    v = world.bodies.v.at[0].set(jnp.where(fired, jnp.stack([vx, vy]), world.bodies.v[0]))
    w = world.bodies.w.at[0].set(jnp.where(fired, w, world.bodies.w[0]))
    # Waking the hull resets its sleep timer; the island solve then wakes the legs.
    was_asleep = ~world.awake & fired
    world = world._replace(
        bodies=world.bodies._replace(v=v, w=w),
        awake=world.awake | fired,
        sleep_time=jnp.where(was_asleep, jnp.zeros(3, jnp.float32), world.sleep_time),
    )
    return world, main.astype(jnp.float32), side.astype(jnp.float32)


class LunarLanderBase(environment.Environment[EnvState, EnvParams]):
    """What the two LunarLanders share: gymnasium's LunarLander-v3 (discrete, no
    wind) on a port of Box2D 2.3, its state, params, spaces and draws.

    - Observation: f32 [8] (x, y, vx, vy, angle, angular velocity, leg contacts).
    - Actions: Discrete(4): 0 noop, 1 left engine, 2 main engine, 3 right engine.
    - Reward, termination: as gymnasium (+100 when the lander falls asleep, -100 on
      hull contact or |x| >= 1); truncation after `max_steps_in_episode` (1000).

    Two subclasses step the worlds: `LunarLander` (the JAX port, any device) and
    `native.NativeLunarLander` (the C++ port through XLA FFI, CPU); they take the same
    keys and draws and give the same bits (tests/envs/test_lunar_native.py).
    `make_lunar_lander(backend)` picks one. `backend` names the subclass's.

    Args:
      velocity_iterations, position_iterations: Box2D solver iteration counts
        (static; gymnasium uses 6 * 30 and 2 * 30). Lower counts trade fidelity for
        speed; `benchmarks/lunar_lander_speed.py` measures both.
    """

    backend: str  # "jax" or "native": who steps the worlds

    def __init__(self, velocity_iterations: int = 180, position_iterations: int = 60):
        super().__init__()
        self.velocity_iterations = int(velocity_iterations)
        self.position_iterations = int(position_iterations)
        self.obs_shape = (8,)

    def __hash__(self):
        return hash((type(self), self.velocity_iterations, self.position_iterations))

    def __eq__(self, other):
        return (
            type(self) is type(other)
            and self.velocity_iterations == other.velocity_iterations
            and self.position_iterations == other.position_iterations
        )

    @property
    def _iterations(self) -> dict:
        return {"velocity_iterations": self.velocity_iterations, "position_iterations": self.position_iterations}

    @property
    def default_params(self) -> EnvParams:
        return EnvParams()

    # ---- what each backend steps ------------------------------------------------------
    def reset_from_draws(self, heights, force) -> tuple[jax.Array, EnvState]:
        """reset_env with given draws. heights f32 [12], force f32 [2] -> (obs [8], state)."""
        raise NotImplementedError

    def step_with_dispersion(self, state: EnvState, action, dispersion):
        """step_env with the two dispersion draws given: f32 [2] in [-1, 1).

        Returns (obs [8], state, reward [], terminated bool []).
        """
        raise NotImplementedError

    def step_batch(self, key, state: EnvState, action, params: EnvParams):
        """gymnax's `step` (step, time limit, auto-reset) for a batch of episodes
        (leading axis N on key, state and action): bit for bit `jax.vmap(self.step)`."""
        raise NotImplementedError

    # ---- gymnax interface ----------------------------------------------------------
    def reset_env(self, key, params: EnvParams) -> tuple[jax.Array, EnvState]:
        k_terrain, k_force, _ = jax.random.split(key, 3)
        # The third key stands for the two dispersion values gymnasium draws inside
        # reset's step(0); with action 0 they do not change the physics.
        return self.reset_from_draws(draw_terrain(k_terrain), draw_force(k_force))

    def get_obs(self, state: EnvState, params=None, key=None) -> jax.Array:
        return observation(state.world)

    def is_terminated(self, state: EnvState, params: EnvParams) -> jax.Array:
        return outcome(state) != OUTCOME_RUNNING

    @property
    def name(self) -> str:
        return "LunarLander-v3"

    @property
    def num_actions(self) -> int:
        return 4

    def action_space(self, params: EnvParams | None = None) -> spaces.Discrete:
        return spaces.Discrete(4)

    def observation_space(self, params: EnvParams) -> spaces.Box:
        high = jnp.array([2.5, 2.5, 10.0, 10.0, 2 * np.pi, 10.0, 1.0, 1.0], jnp.float32)
        low = jnp.array([-2.5, -2.5, -10.0, -10.0, -2 * np.pi, -10.0, 0.0, 0.0], jnp.float32)
        return spaces.Box(low, high, (8,), dtype=jnp.float32)


class LunarLander(LunarLanderBase):
    """LunarLander-v3 on the JAX port of Box2D (any device; `LunarLanderBase` has
    the observation, actions and rewards).

    Batching: `jax.vmap(env.step)` runs `step_batch` (a `custom_vmap` rule on `step`),
    which gives the same bits as vmapping the plain per-episode step but resets only
    the episodes that ended and runs continuous collision only for those near the
    terrain. `step_batch` can be called directly on a batch, too.
    """

    backend = "jax"

    def reset_from_draws(self, heights, force) -> tuple[jax.Array, EnvState]:
        smooth_y = smooth_terrain(heights)
        edges = Wd.terrain_edges(smooth_y)
        # No contact can exist in this step (see world_step), so skip their code.
        world = Wd.world_step(
            _initial_world(), edges, force.astype(jnp.float32),
            self.velocity_iterations, self.position_iterations, contacts=False,
        )
        obs = observation(world)
        state = EnvState(
            world=world, smooth_y=smooth_y, prev_shaping=shaping(obs),
            last_action=jnp.zeros((), jnp.int32), time=jnp.zeros((), jnp.int32),
        )
        return obs, state

    def step_with_dispersion(self, state: EnvState, action, dispersion):
        world, edges, powers = self._before_world_step(state, action, dispersion)
        world = Wd.world_step(
            world, edges, jnp.zeros(2, jnp.float32), self.velocity_iterations,
            self.position_iterations,
        )
        return self._after_world_step(state, action, world, powers)

    def _before_world_step(self, state: EnvState, action, dispersion):
        action = jnp.asarray(action, jnp.int32)
        world, m_power, s_power = apply_engines(state.world, action, dispersion)
        return world, Wd.terrain_edges(state.smooth_y), (m_power, s_power)

    def _after_world_step(self, state: EnvState, action, world: Wd.World, powers):
        m_power, s_power = powers
        obs = observation(world)
        shape_ = shaping(obs)
        reward = shape_ - state.prev_shaping - 0.30 * m_power - 0.03 * s_power
        crashed = world.game_over | (jnp.abs(obs[0]) >= 1.0)
        asleep = ~world.awake
        reward = jnp.where(crashed, -100.0, reward)
        reward = jnp.where(asleep, 100.0, reward)
        terminated = crashed | asleep
        new = EnvState(
            world=world, smooth_y=state.smooth_y, prev_shaping=shape_,
            last_action=jnp.asarray(action, jnp.int32), time=state.time + 1,
        )
        return obs, new, reward.astype(jnp.float32), terminated

    def step_env_batch(self, key, state: EnvState, action, params: EnvParams):
        """`step_env` for a batch of episodes (leading axis N on every argument).

        The same result for every episode as `jax.vmap(self.step_env)`, with the
        continuous-collision loop run only for the episodes that need it.
        """
        world, edges, powers = jax.vmap(self._before_world_step)(
            state, action, jax.vmap(draw_dispersion)(key)
        )
        n = action.shape[0]
        world = Wd.world_step_batch(
            world, edges, jnp.zeros((n, 2), jnp.float32), self.velocity_iterations,
            self.position_iterations,
        )
        obs, new, reward, terminated = jax.vmap(self._after_world_step)(state, action, world, powers)
        return obs, new, reward, terminated, {"outcome": jax.vmap(outcome)(new)}

    def step_batch(self, key, state: EnvState, action, params: EnvParams):
        """Only the episodes that ended pay for a reset, only those near the terrain
        for continuous collision."""
        keys = jax.vmap(jax.random.split)(key)
        key_step, key_reset = keys[:, 0], keys[:, 1]
        obs_st, state_st, reward, terminated, info = self.step_env_batch(
            key_step, state, action, params
        )
        truncated = jax.vmap(self.is_truncated)(state_st, params)
        done = terminated | truncated
        obs, state = lanes.where_lanes(
            done, self.reset_env, (key_reset, params), (obs_st, state_st)
        )
        info = {**info, "terminated": terminated, "truncated": truncated, "final_observation": obs_st}
        return obs, state, reward, terminated, truncated, info

    def step_env(self, key, state: EnvState, action, params: EnvParams):
        obs, state, reward, terminated = self.step_with_dispersion(
            state, action, draw_dispersion(key)
        )
        return obs, state, reward, terminated, {"outcome": outcome(state)}

    def step(self, key, state: EnvState, action, params: EnvParams | None = None):
        """gymnax's `step` for one episode; under `jax.vmap` it becomes `step_batch`.

        Returns (obs, state, reward, terminated, truncated, info) as gymnax does.
        """
        if params is None:
            params = self.default_params
        return self._step(key, state, jnp.asarray(action, jnp.int32), params)

    @functools.cached_property
    def _step(self):
        plain = super().step

        @jax.custom_batching.custom_vmap
        def step(key, state, action, params):
            return plain(key, state, action, params)

        @step.def_vmap
        def step_rule(axis_size, in_batched, key, state, action, params):
            def batched(tree, is_batched):
                return jax.tree.map(
                    lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)),
                    tree, is_batched,
                )

            args = [batched(a, b) for a, b in zip((key, state, action, params), in_batched)]
            out = self.step_batch(*args)
            return out, jax.tree.map(lambda _: True, out)

        return step


def step_draws(key):
    """The draws of one gymnax step: (dispersion [2], reset heights [12], reset force [2]),
    keyed as `step_batch` keys them."""
    key_step, key_reset = jax.random.split(key)
    k_terrain, k_force, _ = jax.random.split(key_reset, 3)
    return draw_dispersion(key_step), draw_terrain(k_terrain), draw_force(k_force)


def outcome(state: EnvState) -> jax.Array:
    """Why the episode ended (OUTCOME_*), by gymnasium's precedence: sleep wins.

    int32 [].
    """
    w = state.world
    obs0 = observation(w)[0]
    return jnp.where(
        ~w.awake, OUTCOME_LANDED,
        jnp.where(w.game_over, OUTCOME_CRASHED,
                  jnp.where(jnp.abs(obs0) >= 1.0, OUTCOME_OUT_OF_BOUNDS, OUTCOME_RUNNING)),
    ).astype(jnp.int32)


def heuristic(obs) -> jax.Array:
    """gymnasium's `heuristic` controller (discrete branch) in jnp: f32 [8] -> int32 []."""
    s = obs
    angle_targ = jnp.clip(s[0] * 0.5 + s[2] * 1.0, -0.4, 0.4)
    hover_targ = 0.55 * jnp.abs(s[0])
    angle_todo = (angle_targ - s[4]) * 0.5 - s[5] * 1.0
    hover_todo = (hover_targ - s[1]) * 0.5 - s[3] * 0.5
    legs = (s[6] != 0) | (s[7] != 0)
    angle_todo = jnp.where(legs, 0.0, angle_todo)
    hover_todo = jnp.where(legs, -s[3] * 0.5, hover_todo)
    a = jnp.where(
        (hover_todo > jnp.abs(angle_todo)) & (hover_todo > 0.05), 2,
        jnp.where(angle_todo < -0.05, 3, jnp.where(angle_todo > 0.05, 1, 0)),
    )
    return a.astype(jnp.int32)
