"""`qdrl-render RUN_DIR` (`python -m qdrl_jax.render`): MP4 and GIF of a run's deterministic policy.

The policy is rolled out on the device as one compiled program (vmap over episodes, lax.scan
over steps); only the qpos/qvel trajectories come to the host, where MuJoCo's classic
OpenGL renderer draws them offscreen, with the step, return so far and forward velocity
written on each frame by MuJoCo's own font (``mjr_overlay``; no imaging library needed).

Headless GL: MuJoCo fixes its default GL backend when ``mujoco`` is first imported (glfw
unless ``MUJOCO_GL`` says otherwise), and the trainer may have imported it already. So this
module picks the backend itself -- ``MUJOCO_GL`` if set, else EGL when libEGL is present
(Debian: libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 on CPU; NVIDIA's driver on GPU), else OSMesa
(libosmesa6) -- and builds its own GL context instead of relying on ``mujoco.Renderer``.
"""

from __future__ import annotations

import ctypes.util
import dataclasses
import importlib
import json
import os
import shlex
import warnings

INSTALL_HINT = ("apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0"
                " (EGL), or libosmesa6 with MUJOCO_GL=osmesa")


def gl_backend() -> str | None:
    """MUJOCO_GL if set, else the first headless library found: egl, then osmesa."""
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if chosen:
        return chosen
    for name, lib in (("egl", "EGL"), ("osmesa", "OSMesa")):
        if ctypes.util.find_library(lib):
            return name
    return None


# Before any mujoco import of ours, so that mujoco's own choice (if made later) agrees.
if gl_backend() is not None:
    os.environ.setdefault("MUJOCO_GL", gl_backend())

import imageio.v2 as imageio  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from qdrl_jax.flags import output_stem  # noqa: E402
from qdrl_jax.runlog import json_safe  # noqa: E402
from qdrl_jax.trained import load_config, load_run  # noqa: E402


class GLUnavailable(RuntimeError):
    """No headless OpenGL context can be opened here."""


def _gl_context(width: int, height: int):
    backend = gl_backend()
    if backend is None:
        raise GLUnavailable(f"no headless OpenGL library found; install one: {INSTALL_HINT}")
    try:
        return importlib.import_module(f"mujoco.{backend}").GLContext(width, height)
    except Exception as err:  # missing driver/vendor library surfaces as many error types
        raise GLUnavailable(f"cannot open a MUJOCO_GL={backend} context ({err}); {INSTALL_HINT}") from err


def gl_unavailable_reason() -> str | None:
    """None when an offscreen context opens here, else why not (tests skip on it)."""
    try:
        Offscreen(mujoco.MjModel.from_xml_string("<mujoco/>"), 16, 16).close()
        return None
    except GLUnavailable as err:
        return str(err)


def _largest_frame_side() -> int | None:
    """The current GL context's largest offscreen buffer side, where PyOpenGL (which MuJoCo's EGL and
    OSMesa backends use) can ask."""
    try:
        from OpenGL import GL

        return int(GL.glGetIntegerv(GL.GL_MAX_RENDERBUFFER_SIZE))
    except Exception:  # no PyOpenGL (glfw), or a context that cannot answer: MjrContext still checks
        return None


class Offscreen:
    """Offscreen frames of `model` from its tracking camera (or one tracking the torso)."""

    def __init__(self, model: mujoco.MjModel, width: int, height: int):
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        self.model, self.data = model, mujoco.MjData(model)
        self.ctx = _gl_context(width, height)
        self.ctx.make_current()
        side = _largest_frame_side()
        if side is not None and max(width, height) > side:  # MjrContext would blame the GL library
            self.ctx.free()
            raise ValueError(f"a {width}x{height} frame is larger than this OpenGL allows ({side} pixels a side); "
                             f"give a smaller --width and --height")
        scales = mujoco.mjtFontScale  # text about 1/20 of the frame height
        scale = scales.mjFONTSCALE_50 if height < 200 else scales.mjFONTSCALE_100 if height < 400 \
            else scales.mjFONTSCALE_150
        try:  # some backends (glfw without a display) only fail here
            self.con = mujoco.MjrContext(model, scale.value)
        except mujoco.FatalError as err:
            self.ctx.free()
            raise GLUnavailable(f"MUJOCO_GL={gl_backend()}: {err}; {INSTALL_HINT}") from err
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self.con)
        self.scene = mujoco.MjvScene(model, maxgeom=2000)
        self.option, self.perturb = mujoco.MjvOption(), mujoco.MjvPerturb()
        self.camera = mujoco.MjvCamera()
        track = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "track")
        if track >= 0:  # brax's walker2d and humanoid define a side-on camera following the torso
            self.camera.type, self.camera.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, track
        elif model.nbody > 1:  # body 1 is the root (torso) of single-robot models
            self.camera.type, self.camera.trackbodyid = mujoco.mjtCamera.mjCAMERA_TRACKING, 1
            self.camera.distance, self.camera.azimuth, self.camera.elevation = 4.0, 90.0, -10.0
        self.rect = mujoco.MjrRect(0, 0, width, height)
        self.rgb = np.empty((height, width, 3), np.uint8)

    def frame(self, qpos, qvel, labels: str, values: str, footer: str = "") -> np.ndarray:
        self.data.qpos[:], self.data.qvel[:] = qpos, qvel
        mujoco.mj_forward(self.model, self.data)
        self.ctx.make_current()
        mujoco.mjv_updateScene(self.model, self.data, self.option, self.perturb, self.camera,
                               mujoco.mjtCatBit.mjCAT_ALL.value, self.scene)
        mujoco.mjr_render(self.rect, self.scene, self.con)
        font, grid = mujoco.mjtFont.mjFONT_NORMAL, mujoco.mjtGridPos
        mujoco.mjr_overlay(font, grid.mjGRID_TOPLEFT, self.rect, labels, values, self.con)
        if footer:
            mujoco.mjr_overlay(font, grid.mjGRID_BOTTOMLEFT, self.rect, footer, "", self.con)
        mujoco.mjr_readPixels(self.rgb, None, self.rect, self.con)
        return np.flipud(self.rgb).copy()  # OpenGL rows run bottom-up

    def close(self):
        self.con.free()
        self.ctx.free()


def _forward_x(env, ps):
    # What each task calls forward progress: walker2d the torso's rootx, humanoid brax's CoM x.
    return ps.qpos[0] if env.name == "walker2d" else ps.subtree_com[1, 0]


def rollout(env, sac, sac_state, episodes: int, max_steps: int, seed: int = 0) -> dict:
    """Host arrays [episodes, max_steps + 1, ...] of qpos, qvel, reward, x, and end flags. The
    env steps without its auto-reset, so the frame at termination shows the fall."""

    def record(ps, reward, fell):
        finite = jnp.isfinite(ps.qpos).all() & jnp.isfinite(ps.qvel).all() & jnp.isfinite(reward)
        f32 = lambda b: jnp.asarray(b, jnp.float32)  # noqa: E731
        return ps.qpos, ps.qvel, f32(reward), _forward_x(env, ps), f32(fell), f32(finite)

    def episode(state, key):
        s0 = env.reset(key)

        def step(carry, _):
            ps, obs = carry
            ps, obs, reward, fell, _ = env.physics(ps, sac.deterministic_policy(state, obs))
            return (ps, obs), record(ps, reward, fell)

        _, traj = jax.lax.scan(step, (s0.pipeline_state, s0.obs), None, length=max_steps)
        first = record(s0.pipeline_state, 0.0, False)
        return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), first, traj)

    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    out = jax.jit(jax.vmap(episode, in_axes=(None, 0)))(sac_state, keys)
    names = ("qpos", "qvel", "reward", "x", "done", "valid")
    return dict(zip(names, map(np.asarray, jax.device_get(out))))


def episode_length(traj: dict, k: int) -> int:
    """Steps of episode k up to its first done, or before its first non-finite step."""
    done, valid = traj["done"][k, 1:] > 0, traj["valid"][k, 1:] > 0
    ends = np.flatnonzero(done | ~valid)
    if not len(ends):
        return len(done)
    return int(ends[0]) + 1 if valid[ends[0]] else int(ends[0])


def _downsample(frame: np.ndarray, factor: int) -> np.ndarray:
    if factor <= 1:
        return frame
    h, w = (frame.shape[0] // factor) * factor, (frame.shape[1] // factor) * factor
    blocks = frame[:h, :w].reshape(h // factor, factor, w // factor, factor, 3)
    return blocks.mean(axis=(1, 3)).astype(np.uint8)


def _mp4_writer(path: str, fps: float, log):
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        log("MP4 skipped: pip install imageio-ffmpeg")
        return None
    # macro_block_size=2: yuv420p needs even sizes; imageio's default 16 would rescale the frames.
    return imageio.get_writer(path, fps=fps, codec="libx264", quality=8, macro_block_size=2,
                              ffmpeg_log_level="error")


def _frames(renderer: Offscreen, traj: dict, lengths: list[int], stride: int, dt: float, footer: str):
    """Every stride-th state of each episode, and always its last, with the overlay drawn on."""
    episodes = len(lengths)
    for k, n in enumerate(lengths):
        returns = np.cumsum(traj["reward"][k, : n + 1])
        velocity = np.diff(traj["x"][k, : n + 1], prepend=traj["x"][k, 0]) / dt
        for t in sorted(set(range(0, n + 1, stride)) | {n}):
            labels = ("episode\n" if episodes > 1 else "") + "step\nreturn\nvelocity"
            values = (f"{k + 1}/{episodes}\n" if episodes > 1 else "") + \
                f"{t}\n{returns[t]:.1f}\n{velocity[t]:+.2f} m/s"
            yield renderer.frame(traj["qpos"][k, t], traj["qvel"][k, t], labels, values, footer)


def _stem(out: str) -> tuple[str, str]:
    """--out's path stem and format: x.mp4 or x.gif writes only that format, x both."""
    return os.path.splitext(out) if out.endswith((".mp4", ".gif")) else (out, "")


def render_run(run_dir: str, episodes: int = 1, out: str | None = None, max_steps: int | None = None,
               width: int = 640, height: int = 480, stride: int | None = None, gif_downsample: int = 2,
               seed: int = 0, policy: str = "best", log=print) -> list[str]:
    """Renders `episodes` deterministic episodes of the run's `policy` (best: the best-evaluated
    one, policy_best.msgpack; latest: its latest checkpoint), back to back.

    `out` is a path stem (default RUN_DIR/videos/<policy>-<chunk>); a .mp4 or .gif suffix
    writes only that format. `stride` renders every stride-th step (default: ~30 fps of
    simulated time, played back in real time). Returns the written paths: the videos, then a
    .json of per-episode return, length and mean forward velocity.
    """
    config = load_config(run_dir)
    if config.env == "point":
        raise ValueError("the point task has no MuJoCo model to render")
    max_steps = max_steps or config.episode_length
    if out:  # before minutes of restoring and simulating
        stem, ext = _stem(out)
        output_stem(stem, (".json",) + ((".mp4", ".gif") if ext == "" else (ext,)),
                    lambda record: {"run", "fps", "frames", "episodes"} <= record.keys())  # a rendering's record
    _, env, sac, sac_state, info = load_run(run_dir, dataclasses.replace(config, episode_length=max_steps), policy, log)
    step, env_steps = info["chunk"], info["env_steps"]
    # Opened before the rollout: a frame size or an OpenGL it cannot have then costs no simulating.
    renderer = Offscreen(env.sys.mj_model.__copy__(), width, height)  # a copy: its buffers get resized
    try:
        traj = rollout(env, sac, sac_state, episodes, max_steps, seed)
        lengths = [episode_length(traj, k) for k in range(episodes)]
        summary = [{"episode": k, "return": float(traj["reward"][k, : n + 1].sum()), "length": n,
                    "forward_velocity": float((traj["x"][k, n] - traj["x"][k, 0]) / (n * env.dt)) if n else 0.0}
                   for k, n in enumerate(lengths)]

        stride = stride or max(1, round(1.0 / (30.0 * env.dt)))
        fps = 1.0 / (env.dt * stride)
        stem, ext = _stem(out or os.path.join(run_dir, "videos", f"{info['policy']}-{step}"))
        os.makedirs(os.path.dirname(os.path.abspath(stem)), exist_ok=True)
        footer = f"{config.env} {config.kind} SAC, seed {config.seed}, {info['policy']} policy, {env_steps:,} env steps"
        gif, frames = [], 0
        # The ffmpeg subprocess trips JAX's os.fork warning; it execs at once, so nothing can deadlock.
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
            mp4 = _mp4_writer(stem + ".mp4", fps, log) if ext in ("", ".mp4") else None
            try:
                for frame in _frames(renderer, traj, lengths, stride, env.dt, footer):
                    frames += 1
                    if mp4 is not None:  # streamed: a 640x480 frame is ~1 MB
                        mp4.append_data(frame)
                    if ext in ("", ".gif"):
                        gif.append(_downsample(frame, gif_downsample))
            finally:
                if mp4 is not None:
                    mp4.close()
    finally:
        renderer.close()
    written = [stem + ".mp4"] if mp4 is not None else []
    if ext in ("", ".gif"):
        imageio.mimsave(stem + ".gif", gif, duration=1000.0 / fps, loop=0)
        written.append(stem + ".gif")
    # The CLI line that redoes this rendering, whoever called, so a report can cite it.
    command = ["qdrl-render", run_dir, "--episodes", str(episodes), "--out", stem + ext,
               "--max-steps", str(max_steps), "--width", str(width), "--height", str(height),
               "--stride", str(stride), "--gif-downsample", str(gif_downsample), "--seed", str(seed),
               "--policy", policy]
    with open(stem + ".json", "w") as f:
        record = {"run": run_dir, "policy": info["policy"], "chunk": step, "env_steps": env_steps,
                  "eval_return": info["eval_return"], "fps": fps, "stride": stride,
                  "frames": frames, "episodes": summary, "command": shlex.join(command)}
        json.dump(json_safe(record), f, indent=2)
    written.append(stem + ".json")
    for s in summary:
        log(f"episode {s['episode']}: return {s['return']:.1f}, length {s['length']}, "
            f"forward velocity {s['forward_velocity']:+.2f} m/s")
    return written


def main(argv=None) -> int:
    from qdrl_jax.flags import (DefaultsHelp, Parser, UsageError, add_policy_flag, add_runtime_flags, positive_int,
                                prepare_runtime, refuse, seed)

    parser = Parser(prog="qdrl-render", description=__doc__.split("\n")[0],
                    formatter_class=DefaultsHelp)
    parser.add_argument("run_dir", help="run directory (config.json, a policy)")
    parser.add_argument("--episodes", type=positive_int, default=1, help="episodes, rendered back to back")
    parser.add_argument("--out", default=None,
                        help="output path stem (.mp4/.gif: only that format) [RUN_DIR/videos/<policy>-<chunk>]")
    add_policy_flag(parser)
    parser.add_argument("--max-steps", type=positive_int, default=None,
                        help="steps per episode [config's episode_length]")
    parser.add_argument("--width", type=positive_int, default=640, help="frame width in pixels")
    parser.add_argument("--height", type=positive_int, default=480, help="frame height in pixels")
    parser.add_argument("--stride", type=positive_int, default=None, help="render every N-th step [~30 fps]")
    parser.add_argument("--gif-downsample", type=positive_int, default=2, help="GIF size divisor (file size)")
    parser.add_argument("--seed", type=seed, default=0, help="initial-state noise of the episodes")
    add_runtime_flags(parser)
    args = parser.parse_args(argv)
    prepare_runtime(args)
    try:
        paths = render_run(args.run_dir, args.episodes, args.out, args.max_steps, args.width, args.height,
                           args.stride, args.gif_downsample, args.seed, args.policy)
    except (UsageError, GLUnavailable, OSError, ValueError) as err:  # OSError: an --out that cannot be written
        return refuse(parser.prog, err)
    print("\n".join(paths))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
