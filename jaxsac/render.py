"""A deterministic episode of a trained policy: an HTML viewer for Brax envs (brax's own
exporter), an animated GIF for Pendulum and for MuJoCo Playground envs (MuJoCo's renderer,
headless through EGL: `jaxsac render` sets MUJOCO_GL=egl unless it is set)."""

from __future__ import annotations

import contextlib
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxsac.envs import BraxEnv, Pendulum
from jaxsac.envs.playground import PlaygroundEnv
from jaxsac.run.rundir import replacing


def rollout(loop, state, index: int = 0) -> tuple[Any, np.ndarray, float]:
    """One episode of agent `index` (replica 0) with actions tanh(mean) on the raw env (no autoreset:
    the last frame is the real last state), from where the first evaluation episode at this env
    step starts, so their returns match. Returns (inner states over time from the reset state,
    shown mask per frame, episode return)."""
    env, raw, num_eval = loop.env, loop.env.raw, loop.config.eval_episodes
    picked = (state.agent, state.obs_stats, state.eval_key, state.env_steps)
    agent, stats, eval_key, env_steps = jax.tree.map(lambda x: x[index, 0], picked)

    @jax.jit
    def run(agent, stats, eval_key, env_steps):
        # The same key path as the loop's `evaluate` followed by `AutoResetEnv.reset`.
        key = jax.random.split(jax.random.fold_in(eval_key, env_steps), num_eval)[0]
        _, reset_key = jax.random.split(key)
        inner, obs = raw.reset(reset_key)

        def body(carry, _):
            inner, obs, ret, alive = carry
            action = loop.act(agent, stats, obs[None])[0]
            inner, obs, reward, terminated = raw.step(inner, env.scale_action(action))
            ret = ret + alive * reward
            alive = alive * (1.0 - (terminated > 0).astype(jnp.float32))
            return (inner, obs, ret, alive), (inner, alive)

        init = (inner, jnp.asarray(obs, jnp.float32), jnp.zeros((), jnp.float32), jnp.ones((), jnp.float32))
        (_, _, ret, _), (inners, alive) = jax.lax.scan(body, init, None, length=env.episode_length)
        inners = jax.tree.map(lambda first, rest: jnp.concatenate([first[None], rest]), inner, inners)
        # A frame is shown while the episode was alive when it was produced.
        shown = jnp.concatenate([jnp.ones((2,)), alive[:-1]])
        return inners, shown, ret

    inners, shown, ret = run(agent, stats, eval_key, env_steps)
    return jax.device_get(inners), np.asarray(shown) > 0, float(ret)


def write_brax_html(sys, pipeline_states, path: str) -> str:
    """brax's HTML viewer of `pipeline_states` (a pytree stacked over time) to `path`."""
    from brax.io import html
    n = int(jax.tree.leaves(pipeline_states)[0].shape[0])
    states = [jax.tree.map(lambda x, i=i: x[i], pipeline_states) for i in range(n)]
    with open(path, "w") as f:
        f.write(html.render(sys, states, height=480, colab=False))
    return path


def write_pendulum_gif(thetas: np.ndarray, path: str, *, fps: int = 20, title: str = "") -> str:
    """An animated GIF of the pendulum at angles `thetas` (0 = upright, as in gymnasium)."""
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(3, 3), dpi=64)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(-1.25, 1.25)
    ax.set_ylim(-1.25, 1.25)
    ax.set_aspect("equal")
    ax.axis("off")
    (rod,) = ax.plot([], [], color="#c0392b", linewidth=6, solid_capstyle="round")
    ax.plot([0], [0], "o", color="black", markersize=5)
    text = ax.text(-1.2, 1.1, "", fontsize=8)

    def draw(i):
        th = float(thetas[i])
        rod.set_data([0.0, np.sin(th)], [0.0, np.cos(th)])
        text.set_text(f"{title}  t={i}")
        return rod, text

    anim = FuncAnimation(fig, draw, frames=len(thetas), blit=False)
    anim.save(path, writer=PillowWriter(fps=fps))
    return path


def mujoco_renderer(mj_model, size=(240, 320)):
    """MuJoCo's offscreen renderer for `mj_model`, or a ValueError saying why this machine has none."""
    import mujoco

    try:
        return mujoco.Renderer(mj_model, *size)
    except Exception as e:  # no GL context on this machine: EGL missing, no display for GLFW
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"no MuJoCo renderer on this machine (MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}: "
                         f"{reason}); rendering a Playground env needs EGL or OSMesa") from None


def write_mujoco_gif(renderer, mj_model, qpos: np.ndarray, path: str, *, control_dt: float) -> str:
    """An animated GIF of `mj_model` at the configurations `qpos` [frames, nq], drawn by `renderer`
    (`mujoco_renderer`'s), at most 30 frames per second of simulated time; the model's first camera
    (the DM Control Suite's tracking ones), or the free camera where it has none."""
    import mujoco
    from PIL import Image

    stride = max(1, round(1.0 / (30.0 * control_dt)))
    data = mujoco.MjData(mj_model)
    frames = []
    for q in qpos[::stride]:
        data.qpos[:] = q
        mujoco.mj_forward(mj_model, data)
        renderer.update_scene(data, camera=0 if mj_model.ncam else -1)
        frames.append(Image.fromarray(renderer.render()))
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=round(1000 * stride * control_dt), loop=0)
    return path


def render_state(loop, state, out: str, index: int = 0) -> tuple[str, float]:
    """Write the viewer for agent `index` of `state`; returns (path, episode return)."""
    raw = loop.env.raw
    ext = os.path.splitext(out)[1].lower()
    if isinstance(raw, BraxEnv) and ext not in (".html", ".htm"):
        raise ValueError(f"a Brax env renders to an HTML viewer; use an --out ending in .html, got {out}")
    for kind, name in ((Pendulum, "Pendulum"), (PlaygroundEnv, "A Playground env")):
        if isinstance(raw, kind) and ext != ".gif":
            raise ValueError(f"{name} renders to an animated GIF; use an --out ending in .gif, got {out}")
    if not isinstance(raw, (BraxEnv, Pendulum, PlaygroundEnv)):
        raise ValueError(f"no renderer for env {loop.env.name!r}")
    # A machine without a renderer says so before the rollout (its compile and its steps).
    renderer = mujoco_renderer(raw.env.mj_model) if isinstance(raw, PlaygroundEnv) else contextlib.nullcontext()
    with renderer:
        inners, shown, ret = rollout(loop, state, index)
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        frames = np.flatnonzero(shown)
        with replacing(out) as tmp:
            if isinstance(raw, BraxEnv):
                pipeline = jax.tree.map(lambda x: x[frames], inners.pipeline_state)
                write_brax_html(raw.env.sys, pipeline, tmp)
            elif isinstance(raw, PlaygroundEnv):
                qpos = np.asarray(inners.data.qpos)[frames]
                write_mujoco_gif(renderer, raw.env.mj_model, qpos, tmp, control_dt=raw.control_dt)
            else:
                write_pendulum_gif(np.asarray(inners)[frames, 0], tmp, title=f"return {ret:.1f}")
    return out, ret
