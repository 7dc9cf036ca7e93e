"""Pictures of LunarLander states, in the look of gymnasium's renderer.

`render(state)` rasterizes one state with jnp (so it jits and vmaps): black sky above the
terrain, white ground below it, the yellow pad flags, the hull and legs in gymnasium's
colours, and a flame at the engine that fired the last action (gymnasium draws exhaust
particles; they have no effect on the physics, so here they are a drawn flame).
`rollout_frames` plays a policy and `write_gif` saves the frames (Pillow, which
matplotlib already requires).
"""

from __future__ import annotations

from functools import partial
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax.envs.lunar_lander import constants as C
from vbdsqn_jax.envs.lunar_lander import bodies as B
from vbdsqn_jax.envs.lunar_lander import collide as G
from vbdsqn_jax.envs.lunar_lander.math2d import mul_xf

HULL_FILL = np.array([128, 102, 230], np.float32)
HULL_EDGE = np.array([77, 77, 128], np.float32)
FLAG = np.array([204, 204, 0], np.float32)
FLAME = np.array([255, 160, 40], np.float32)
FLAME_CORE = np.array([255, 240, 180], np.float32)


def _inside_convex(px, py, vx, vy):
    """Pixels inside a counter-clockwise convex polygon: bool [H, W]."""
    inside = jnp.ones(px.shape, bool)
    n = vx.shape[0]
    for i in range(n):
        j = (i + 1) % n
        ex, ey = vx[j] - vx[i], vy[j] - vy[i]
        inside &= ex * (py - vy[i]) - ey * (px - vx[i]) >= 0
    return inside


def _near_outline(px, py, vx, vy, width):
    near = jnp.zeros(px.shape, bool)
    n = vx.shape[0]
    for i in range(n):
        j = (i + 1) % n
        ex, ey = vx[j] - vx[i], vy[j] - vy[i]
        ee = ex * ex + ey * ey
        u = jnp.clip(((px - vx[i]) * ex + (py - vy[i]) * ey) / ee, 0.0, 1.0)
        dx, dy = px - (vx[i] + u * ex), py - (vy[i] + u * ey)
        near |= dx * dx + dy * dy <= width * width
    return near


@partial(jax.jit, static_argnames=("scale",))
def render(state, params=None, scale: float = 1.0) -> jax.Array:
    """Draw one EnvState: uint8 [400 * scale, 600 * scale, 3] RGB, row 0 at the top."""
    del params
    h_px, w_px = int(round(C.VIEWPORT_H * scale)), int(round(C.VIEWPORT_W * scale))
    ppm = C.SCALE * scale  # pixels per metre
    px = (jnp.arange(w_px, dtype=jnp.float32) + 0.5)[None, :] / ppm
    py = (h_px - (jnp.arange(h_px, dtype=jnp.float32) + 0.5))[:, None] / ppm
    px, py = jnp.broadcast_to(px, (h_px, w_px)), jnp.broadcast_to(py, (h_px, w_px))

    ground = py <= jnp.interp(px, jnp.asarray(C.CHUNK_X, jnp.float32), state.smooth_y)
    img = jnp.where(ground[..., None], 255.0, 0.0) * jnp.ones(3)

    # Pad flags: a white pole 50 px up from the pad, a yellow pennant at its top.
    pad_y = np.float32(C.HELIPAD_Y)
    for fx in (C.HELIPAD_X1, C.HELIPAD_X2):
        top = pad_y + 50.0 / C.SCALE
        pole = (jnp.abs(px - fx) <= 0.5 / ppm + 0.5 / C.SCALE) & (py >= pad_y) & (py <= top)
        img = jnp.where(pole[..., None], 255.0, img)
        tri_x = jnp.array([fx, fx + 25.0 / C.SCALE, fx], jnp.float32)
        tri_y = jnp.array([top - 10.0 / C.SCALE, top - 5.0 / C.SCALE, top], jnp.float32)
        img = jnp.where(_inside_convex(px, py, tri_x, tri_y)[..., None], FLAG, img)

    # Flame at the engine that fired (drawn under the bodies).
    w = state.world
    s, c, ox, oy = B.origin(B.HULL, w.bodies.c[0, 0], w.bodies.c[0, 1], w.bodies.a[0])
    act = state.last_action
    down = jnp.stack([s, -c])  # the hull's "down" axis
    side = jnp.stack([c, s])
    main_base = jnp.stack([ox, oy]) + down * (10.0 / C.SCALE)
    side_dir = jnp.where(act == 1, 1.0, -1.0)  # left engine pushes the hull right
    side_base = jnp.stack([ox, oy]) + side * (-side_dir * 17.0 / C.SCALE) - down * (C.SIDE_ENGINE_HEIGHT / C.SCALE)
    base = jnp.where(act == 2, main_base, side_base)
    axis = jnp.where(act == 2, down, -side * side_dir)
    length = jnp.where(act == 2, 0.9, 0.4)
    half_w = jnp.where(act == 2, 0.22, 0.1)
    rx, ry = px - base[0], py - base[1]
    along = rx * axis[0] + ry * axis[1]
    across = -rx * axis[1] + ry * axis[0]
    t = along / length
    flame = (t >= 0) & (t <= 1) & (jnp.abs(across) <= half_w * (1.0 - t))
    core = (t >= 0) & (t <= 0.6) & (jnp.abs(across) <= 0.45 * half_w * (1.0 - t / 0.6))
    fired = act != 0
    img = jnp.where((flame & fired)[..., None], FLAME, img)
    img = jnp.where((core & fired)[..., None], FLAME_CORE, img)

    # Legs, then the hull on top, each filled with a darker outline.
    for b, shape in ((B.LEG0, G.LEG), (B.LEG1, G.LEG), (B.HULL, G.HULL)):
        sb, cb, bx, by = B.origin(b, w.bodies.c[b, 0], w.bodies.c[b, 1], w.bodies.a[b])
        vx, vy = mul_xf(sb, cb, bx, by, jnp.asarray(shape.verts[:, 0]), jnp.asarray(shape.verts[:, 1]))
        fill = _inside_convex(px, py, vx, vy)
        edge = _near_outline(px, py, vx, vy, 1.0 / ppm)
        img = jnp.where(fill[..., None], HULL_FILL, img)
        img = jnp.where(edge[..., None], HULL_EDGE, img)
    return img.astype(jnp.uint8)


def rollout_frames(
    env, params, policy: Callable, key, max_steps: int = 1000, every: int = 1, scale: float = 0.5
) -> list[np.ndarray]:
    """Play one episode and return its frames (uint8 [H, W, 3]), one every `every`
    steps plus the last one.

    policy: f(obs [8]) -> action, jnp-traceable (e.g. `env_module.heuristic` or a
    trained network's greedy action).
    """
    k_reset, key = jax.random.split(key)
    obs, state = env.reset(k_reset, params)
    step = jax.jit(lambda k, s, o: env.step_env(k, s, policy(o), params))
    frames = [np.asarray(render(state, scale=scale))]
    for t in range(max_steps):
        key, k = jax.random.split(key)
        obs, state, _, done, _ = step(k, state, obs)
        last = bool(done) or t == max_steps - 1
        if (t + 1) % every == 0 or last:
            frames.append(np.asarray(render(state, scale=scale)))
        if last:
            break
    return frames


def write_gif(frames, path, fps: float = C.FPS, hold_last: float = 1.0) -> None:
    """Write frames (uint8 [H, W, 3]) as a looping GIF at `fps`, holding the last
    frame for `hold_last` seconds."""
    from PIL import Image

    images = [Image.fromarray(np.asarray(f)) for f in frames]
    durations = [int(round(1000 / fps))] * len(images)
    durations[-1] += int(hold_last * 1000)
    images[0].save(
        path, save_all=True, append_images=images[1:], duration=durations, loop=0, optimize=True
    )


def main(argv=None) -> int:
    """`python -m vbdsqn_jax.envs.lunar_lander.render`: gymnasium's heuristic landing
    as a GIF (and its last frame as a PNG)."""
    import argparse

    from vbdsqn_jax.envs.lunar_lander import LunarLander
    from vbdsqn_jax.envs.lunar_lander.env import heuristic

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--out", default="docs/lunar_lander.gif")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scale", type=float, default=0.5)
    ap.add_argument("--every", type=int, default=2, help="keep one frame in this many steps")
    args = ap.parse_args(argv)
    env = LunarLander()
    frames = rollout_frames(
        env, env.default_params, heuristic, jax.random.key(args.seed), every=args.every, scale=args.scale
    )
    write_gif(frames, args.out, fps=C.FPS / args.every)
    from PIL import Image

    Image.fromarray(frames[len(frames) // 2]).save(args.out.rsplit(".", 1)[0] + ".png")
    print(f"wrote {args.out} ({len(frames)} frames)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
