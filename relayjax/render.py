"""Video of a relay take-over: a stranger drives from d0 for t steps, then a test agent takes over.

    python -m relayjax.render --stranger runs/hopper/td3/policies/td3_s0.policy \
        --test runs/hopper/sac/policies/sac_s0.policy --switch-step 200 --steps 500 --out relay.mp4

The trajectory is simulated with MJX (one jitted scan; at step t the action switches from the
stranger's policy to the test agent's, on the very state the stranger reached: the same take-over
as relay evaluation's snapshot/restore, which tests/test_envs.py pins as bit-exact on the CPU).
Frames are drawn on the host by MuJoCo's own OpenGL renderer (mjv_updateScene / mjr_render into
an offscreen buffer) from an `mujoco.MjData` filled with each step's qpos and qvel, on the
env's `MjModel` (brax keeps it as `sys.mj_model`).

The switch is marked: until it, a grey caption names the stranger; from it, an orange border and
caption name the test agent, and the switch frame is held for `--pause` frames. If the test agent
terminates (falls: the relay failure), a red caption says so and the video ends `--after-fail`
steps later. MP4 needs the imageio-ffmpeg package (it ships its own ffmpeg); GIF needs only Pillow.

Offscreen OpenGL
----------------
MuJoCo picks its GL backend from MUJOCO_GL when it is first imported (which brax does, before
this module can act), so this module creates its own context instead: MUJOCO_GL's value if it is
'egl' or 'osmesa', else EGL, then OSMesa. On a GPU machine EGL uses the GPU. On a CPU, Mesa's EGL
(packages libegl1 + libegl-mesa0 + libgl1-mesa-dri) renders in software; OSMesa needs
`apt-get install -y libosmesa6` (then MUJOCO_GL=osmesa, or let the fallback find it). Measured
here (Debian 12, 2-core CPU, Mesa 22.3): both work; EGL is tried first. Without either,
`GLUnavailableError` says what was tried.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import functools
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from relayjax import checkpoint, compile_cache
from relayjax.checkpoint import Policy
from relayjax.envs import Env, make_env

GL_BACKENDS = ("egl", "osmesa")
VIDEO_SUFFIXES = (".mp4", ".gif")
STRANGER_COLOR = (170, 170, 170)
TEST_COLOR = (255, 140, 0)
FAIL_COLOR = (230, 30, 30)


class GLUnavailableError(RuntimeError):
    """No offscreen OpenGL context could be created (no EGL, no OSMesa)."""


def gl_context(width: int, height: int, backend: str = "auto") -> tuple[Any, str]:
    """An offscreen OpenGL context (made current) and the backend's name.

    backend: 'egl', 'osmesa', or 'auto' (MUJOCO_GL if it names one of them, else EGL then OSMesa).
    Raises GLUnavailableError listing every backend tried and why it failed.
    """
    if backend not in ("auto", *GL_BACKENDS):
        raise ValueError(f"unknown GL backend {backend!r}; choose auto, {', '.join(GL_BACKENDS)}")
    if backend == "auto":
        env_gl = os.environ.get("MUJOCO_GL", "").strip().lower()
        order = [env_gl] if env_gl in GL_BACKENDS else list(GL_BACKENDS)
    else:
        order = [backend]
    errors = []
    for name in order:
        try:
            if name == "egl":
                from mujoco.egl import GLContext
            else:
                from mujoco.osmesa import GLContext
            ctx = GLContext(width, height)
            ctx.make_current()
            return ctx, name
        except Exception as e:  # noqa: BLE001 - any failure means "this backend is not usable"
            try:
                msg = str(e)
            except Exception:  # noqa: BLE001 - PyOpenGL's EGL errors can fail to format
                msg = ""
            errors.append(f"{name}: {type(e).__name__} {msg}".strip())
    raise GLUnavailableError(
        "no offscreen OpenGL context (" + "; ".join(errors) + "). On a CPU install OSMesa "
        "(apt-get install -y libosmesa6) or Mesa's EGL (libegl1 libegl-mesa0 libgl1-mesa-dri); "
        "on a GPU set MUJOCO_GL=egl"
    )


class FrameRenderer:
    """Renders frames of an MjModel from qpos (and qvel) on the host. Use as a context manager
    (or call close()) to free the GL context.

    camera: the name of a camera of the model (brax's Hopper / Walker2d / Ant / Humanoid have a
    'track' camera that follows the robot), 'free' for a tracking camera on body 1, or 'auto':
    'track' if the model has it, else 'free'.
    """

    def __init__(
        self,
        model: Any,
        width: int = 480,
        height: int = 360,
        camera: str = "auto",
        backend: str = "auto",
    ):
        import mujoco

        if width < 16 or height < 16:
            raise ValueError(f"frame size {width}x{height}; allowed: at least 16x16")
        self._mj = mujoco
        # our own copy: the offscreen buffer size is a model field, and the env's model is shared
        self.model = copy.deepcopy(model)
        self.model.vis.global_.offwidth = max(int(self.model.vis.global_.offwidth), width)
        self.model.vis.global_.offheight = max(int(self.model.vis.global_.offheight), height)
        self.data = mujoco.MjData(self.model)
        self.width, self.height = int(width), int(height)
        self._ctx, self.backend = gl_context(self.width, self.height, backend)
        try:
            self._con = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_150)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        except Exception:
            self._ctx.free()
            raise
        self._scene = mujoco.MjvScene(self.model, maxgeom=10_000)
        self._opt = mujoco.MjvOption()
        self._cam = self._camera(camera)
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._rgb = np.empty((self.height, self.width, 3), np.uint8)

    def _camera(self, camera: str) -> Any:
        mj = self._mj
        cam = mj.MjvCamera()
        names = [self.model.camera(i).name for i in range(self.model.ncam)]
        if camera == "auto":
            camera = "track" if "track" in names else "free"
        if camera in names:
            cam.type = mj.mjtCamera.mjCAMERA_FIXED
            cam.fixedcamid = names.index(camera)
        elif camera == "free":
            cam.type = mj.mjtCamera.mjCAMERA_TRACKING
            cam.trackbodyid = 1 if self.model.nbody > 1 else 0
            cam.distance = 4.0 * float(self.model.stat.extent) / 2.0 + 1.0
            cam.elevation = -15.0
            cam.azimuth = 90.0
        else:
            raise ValueError(
                f"unknown camera {camera!r}; this model has {names + ['free', 'auto']}"
            )
        return cam

    def render(self, qpos: np.ndarray, qvel: np.ndarray | None = None) -> np.ndarray:
        """The frame of one state: [height, width, 3] uint8."""
        mj, m, d = self._mj, self.model, self.data
        d.qpos[:] = np.asarray(qpos, np.float64)
        d.qvel[:] = 0.0 if qvel is None else np.asarray(qvel, np.float64)
        mj.mj_forward(m, d)
        self._ctx.make_current()
        mj.mjv_updateScene(m, d, self._opt, None, self._cam, mj.mjtCatBit.mjCAT_ALL, self._scene)
        mj.mjr_render(self._rect, self._scene, self._con)
        mj.mjr_readPixels(self._rgb, None, self._rect, self._con)
        return np.flipud(self._rgb).copy()  # OpenGL's rows start at the bottom

    def close(self) -> None:
        if self._ctx is not None:
            self._con.free()
            self._ctx.free()
            self._ctx = None

    def __enter__(self) -> FrameRenderer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# The trajectory (MJX)


@dataclasses.dataclass
class Trajectory:
    """A relay run from d0, per step i = 0 .. steps-1 (the state *after* step i), numpy:
    qpos [steps+1, nq] / qvel [steps+1, nv] (row 0: the d0 state), reward [steps],
    terminated [steps] bool (the env's own termination flag at that step)."""

    qpos: np.ndarray
    qvel: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    switch: int

    def first_termination(self, lo: int = 0, hi: int | None = None) -> int | None:
        """1-based step of the first termination in steps lo+1 .. hi, or None."""
        hits = np.flatnonzero(self.terminated[lo:hi])
        return int(lo + hits[0] + 1) if hits.size else None


@functools.partial(jax.jit, static_argnames=("env", "arch_s", "arch_t", "steps"))
def _relay_scan(
    params_s: Any,
    norm_s: Any,
    params_t: Any,
    norm_t: Any,
    key: jax.Array,
    switch: jax.Array,
    *,
    env: Env,
    arch_s: tuple,
    arch_t: tuple,
    steps: int,
) -> tuple[jax.Array, ...]:
    # switch is a traced argument: one compiled program for every switch step
    act_s, act_t = checkpoint.act_of_arch(arch_s), checkpoint.act_of_arch(arch_t)
    start = env.reset(key)

    def body(state, i):
        a = jnp.where(
            i < switch, act_s(params_s, norm_s, state.obs), act_t(params_t, norm_t, state.obs)
        )
        nxt, term = env.step(state, a)
        ps = nxt.pipeline_state
        return nxt, (ps.qpos, ps.qvel, nxt.reward, term)

    _, (qpos, qvel, reward, term) = jax.lax.scan(body, start, jnp.arange(steps))
    ps0 = start.pipeline_state
    return (
        jnp.concatenate([ps0.qpos[None], qpos]),
        jnp.concatenate([ps0.qvel[None], qvel]),
        reward,
        term,
    )


def relay_trajectory(
    stranger: Policy,
    test: Policy,
    switch_step: int,
    steps: int,
    key: jax.Array,
    env: Env | None = None,
) -> Trajectory:
    """Simulate: the stranger acts on steps 0 .. switch_step-1 from a d0 state drawn with `key`,
    the test agent from then on, `steps` steps in all (physics runs on through terminations)."""

    env = env or make_env(stranger.meta["env"])
    for p in (stranger, test):
        for k, want in (
            ("env", env.name),
            ("obs_size", env.obs_size),
            ("action_size", env.action_size),
        ):
            if p.meta.get(k) != want:
                raise ValueError(f"policy {p.name}: {k} = {p.meta.get(k)!r}, but env has {want!r}")
    if not 0 <= switch_step <= steps:
        raise ValueError(f"switch step {switch_step}; allowed: 0 .. steps ({steps})")
    if steps < 1:
        raise ValueError(f"steps = {steps}; allowed: >= 1")
    out = _relay_scan(
        stranger.params,
        stranger.normalizer,
        test.params,
        test.normalizer,
        key,
        jnp.asarray(switch_step, jnp.int32),
        env=env,
        arch_s=checkpoint.arch_of(stranger.meta),
        arch_t=checkpoint.arch_of(test.meta),
        steps=int(steps),
    )
    qpos, qvel, reward, term = (np.asarray(x) for x in out)
    return Trajectory(qpos, qvel, reward, term.astype(bool), int(switch_step))


# --------------------------------------------------------------------------------------------
# Captions and video


def _font(size: int) -> Any:
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: fixed-size bitmap font
        return ImageFont.load_default()


def annotate(
    frame: np.ndarray, lines: Sequence[str], color: tuple[int, int, int], border: int = 0
) -> np.ndarray:
    """Caption lines (top left, on a dark box) and an optional coloured border of `border` px."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(frame)
    draw = ImageDraw.Draw(img)
    h = frame.shape[0]
    font = _font(max(10, h // 26))
    y = 6 + border
    for line in lines:
        box = draw.textbbox((8 + border, y), line, font=font)
        draw.rectangle((box[0] - 3, box[1] - 2, box[2] + 3, box[3] + 2), fill=(0, 0, 0))
        draw.text((8 + border, y), line, fill=color, font=font)
        y = box[3] + 5
    out = np.asarray(img).copy()
    if border:
        out[:border], out[-border:] = color, color
        out[:, :border], out[:, -border:] = color, color
    return out


@dataclasses.dataclass
class RenderResult:
    path: Path
    frames: int
    fps: float
    backend: str
    switch_step: int
    stranger_terminated: int | None  # step of the stranger's termination before the switch
    test_terminated: int | None  # step (counted from the switch) of the test agent's termination
    stranger_return: float
    test_return: float  # from the switch to its termination (or the end)


def write_video(path: str | os.PathLike, frames: Sequence[np.ndarray], fps: float) -> Path:
    """MP4 (imageio-ffmpeg, H.264) or GIF (Pillow), by the file suffix."""
    import imageio.v3 as iio

    path = Path(path)
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise ValueError(f"video file {path}: suffix must be one of {', '.join(VIDEO_SUFFIXES)}")
    if not frames:
        raise ValueError("no frames to write")
    path.parent.mkdir(parents=True, exist_ok=True)
    stack = np.stack(frames)
    if path.suffix.lower() == ".gif":
        iio.imwrite(path, stack, extension=".gif", duration=1000.0 / fps, loop=0)
    else:
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise ValueError(
                "MP4 needs the imageio-ffmpeg package (pip install imageio-ffmpeg); or write .gif"
            ) from None
        with warnings.catch_warnings():
            # imageio-ffmpeg starts ffmpeg with subprocess (fork + exec at once), which JAX's
            # fork warning does not distinguish from a bare fork
            warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
            iio.imwrite(
                path,
                stack,
                plugin="FFMPEG",
                fps=fps,
                codec="libx264",
                macro_block_size=8,
                quality=7,
            )
    return path


def render_relay(
    stranger: Policy,
    test: Policy,
    out: str | os.PathLike,
    switch_step: int = 200,
    steps: int | None = None,
    *,
    seed: int = 0,
    width: int = 480,
    height: int = 360,
    fps: float = 30.0,
    camera: str = "auto",
    backend: str = "auto",
    after_fail: int = 60,
    pause: int = 10,
    env: Env | None = None,
) -> RenderResult:
    """Simulate a relay take-over and write it as a video (see the module docstring).

    steps: total steps (default switch_step + 300); frames are drawn every round(1 / (dt * fps))
    steps so that the video plays in real time; after_fail: steps still shown after the test
    agent's termination (-1: all); pause: frames the switch is held for.
    """
    if Path(out).suffix.lower() not in VIDEO_SUFFIXES:
        raise ValueError(f"video file {out}: suffix must be one of {', '.join(VIDEO_SUFFIXES)}")
    env = env or make_env(stranger.meta["env"])
    steps = int(steps if steps is not None else switch_step + 300)
    if fps <= 0:
        raise ValueError(f"fps = {fps}; allowed: > 0")
    traj = relay_trajectory(stranger, test, switch_step, steps, jax.random.PRNGKey(seed), env)
    s_term = traj.first_termination(0, switch_step)
    t_term_abs = traj.first_termination(switch_step)
    end = steps
    if t_term_abs is not None and after_fail >= 0:
        end = min(steps, t_term_abs + after_fail)
    every = max(1, round(1.0 / (env.dt * fps)))
    real_fps = 1.0 / (env.dt * every)
    # every k-th state, plus the take-over state and the failure state, whatever k is
    marks = {switch_step} | ({t_term_abs} if t_term_abs is not None else set())
    shown = sorted(i for i in set(range(0, end + 1, every)) | marks if i <= end)
    frames = []
    with FrameRenderer(env.brax_env.sys.mj_model, width, height, camera, backend) as r:
        for i in shown:
            img = r.render(traj.qpos[i], traj.qvel[i])
            if i < switch_step:
                lines = [f"stranger: {stranger.name}", f"t = {i}  (take-over at {switch_step})"]
                if s_term is not None and i >= s_term:
                    lines.append(f"stranger terminated at t = {s_term}")
                frames.append(annotate(img, lines, STRANGER_COLOR))
                continue
            lines = [f"test agent: {test.name}", f"t = {i}  (took over at {switch_step})"]
            color = TEST_COLOR
            if t_term_abs is not None and i >= t_term_abs:
                lines.append(f"FAILED: terminated {t_term_abs - switch_step} steps after take-over")
                color = FAIL_COLOR
            frame = annotate(img, lines, color, border=max(3, height // 60))
            frames.append(frame)
            if i == switch_step:
                held = annotate(img, [*lines, "<< SWITCH >>"], color, border=max(3, height // 60))
                frames += [held] * pause
    path = write_video(out, frames, real_fps)
    rw = traj.reward
    t_end = t_term_abs if t_term_abs is not None else steps
    return RenderResult(
        path=path,
        frames=len(frames),
        fps=real_fps,
        backend=r.backend,
        switch_step=switch_step,
        stranger_terminated=s_term,
        test_terminated=None if t_term_abs is None else t_term_abs - switch_step,
        stranger_return=float(rw[: s_term or switch_step].sum()),
        test_return=float(rw[switch_step:t_end].sum()),
    )


# --------------------------------------------------------------------------------------------
# CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m relayjax.render",
        description="Render a relay take-over (the stranger drives, the test agent takes over) "
        "to MP4 or GIF with MuJoCo's offscreen renderer.",
    )
    p.add_argument(
        "--stranger", required=True, metavar="POLICY", help="who drives first (or zoo:ENV/AGENT)"
    )
    p.add_argument("--test", required=True, metavar="POLICY", help="who takes over")
    p.add_argument("--switch-step", type=int, default=200, help="steps the stranger drives")
    p.add_argument("--steps", type=int, default=None, help="total steps (default switch + 300)")
    p.add_argument("--out", default="relay.mp4", help="output video (.mp4 or .gif)")
    p.add_argument("--seed", type=int, default=0, help="seed of the d0 start state")
    p.add_argument("--width", type=int, default=480)
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--fps", type=float, default=30.0, help="target frame rate (real time)")
    p.add_argument(
        "--camera", default="auto", help="a camera of the model, 'free', or 'auto' (track if any)"
    )
    p.add_argument("--gl", default="auto", choices=("auto", *GL_BACKENDS), help="OpenGL backend")
    p.add_argument(
        "--after-fail", type=int, default=60, help="steps shown after the test agent fails (-1 all)"
    )
    p.add_argument("--pause", type=int, default=10, help="frames the switch is held for")
    compile_cache.add_argument(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    compile_cache.enable(args.compile_cache)
    try:
        stranger = checkpoint.load_policy(args.stranger)
        test = checkpoint.load_policy(args.test)
        if stranger.meta.get("env") != test.meta.get("env"):
            raise ValueError(
                f"stranger is for {stranger.meta.get('env')!r}, test agent for "
                f"{test.meta.get('env')!r}: a relay needs one env"
            )
        res = render_relay(
            stranger,
            test,
            args.out,
            args.switch_step,
            args.steps,
            seed=args.seed,
            width=args.width,
            height=args.height,
            fps=args.fps,
            camera=args.camera,
            backend=args.gl,
            after_fail=args.after_fail,
            pause=args.pause,
        )
    except (ValueError, FileNotFoundError, GLUnavailableError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    fate = (
        f"failed {res.test_terminated} steps after take-over"
        if res.test_terminated is not None
        else "did not fail"
    )
    print(
        f"wrote {res.path}: {res.frames} frames at {res.fps:.1f} fps ({res.backend}); "
        f"test agent {fate}; returns: stranger {res.stranger_return:.1f}, "
        f"test {res.test_return:.1f}"
    )
    if res.stranger_terminated is not None:
        print(
            f"note: the stranger itself terminated at t = {res.stranger_terminated}, before "
            "the switch: not a controllable take-over state",
            file=sys.stderr,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
