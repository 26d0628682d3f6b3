"""Relay take-over videos: the MJX trajectory and MuJoCo's offscreen renderer, on hand-made Hopper
agents. Rendering tests skip only when no offscreen OpenGL (EGL or OSMesa) can be created here;
see relayjax/render.py for the packages that provide one."""

import jax
import numpy as np
import pytest
import relay_helpers as H

from relayjax import checkpoint, render

STEPS = 80


@pytest.fixture(scope="module")
def gl():
    try:
        ctx, name = render.gl_context(32, 32)
    except render.GLUnavailableError as e:
        pytest.skip(f"no offscreen OpenGL here: {e}")
    ctx.free()
    return name


def test_switch_changes_only_the_driver(hopper):
    key = jax.random.PRNGKey(0)
    stand, fall = H.stand(), H.fall()
    # one compiled program for every switch step (the switch is a traced argument)
    alone = render.relay_trajectory(stand, stand, 0, STEPS, key, hopper)
    same = render.relay_trajectory(stand, stand, 30, STEPS, key, hopper)
    np.testing.assert_array_equal(alone.qpos, same.qpos)  # switching to oneself: no change
    relay_ = render.relay_trajectory(stand, fall, 30, STEPS, key, hopper)
    np.testing.assert_array_equal(relay_.qpos[:31], alone.qpos[:31])  # the stranger's part
    assert not np.allclose(relay_.qpos[31:], alone.qpos[31:])  # the test agent's part differs
    assert alone.first_termination() is None
    hit = relay_.first_termination(30)
    assert hit is not None and 30 < hit <= 30 + 20  # the fall agent fails soon after take-over
    assert relay_.qpos.shape == (STEPS + 1, hopper.brax_env.sys.mj_model.nq)
    with pytest.raises(ValueError, match="switch step 90; allowed: 0 .. steps"):
        render.relay_trajectory(stand, fall, 90, STEPS, key, hopper)


def test_frames_follow_qpos(gl, hopper):
    traj = render.relay_trajectory(H.stand(), H.fall(), 10, STEPS, jax.random.PRNGKey(0), hopper)
    with render.FrameRenderer(hopper.brax_env.sys.mj_model, 64, 48, backend=gl) as r:
        a = r.render(traj.qpos[0], traj.qvel[0])
        b = r.render(traj.qpos[-1], traj.qvel[-1])
        a2 = r.render(traj.qpos[0], traj.qvel[0])
    assert a.shape == (48, 64, 3) and a.dtype == np.uint8
    assert a.std() > 5  # a scene, not a blank buffer
    assert np.abs(a.astype(int) - b).mean() > 1  # the robot moved (fell)
    np.testing.assert_array_equal(a, a2)  # the same state draws the same frame
    with pytest.raises(ValueError, match="unknown camera 'nope'"):
        render.FrameRenderer(hopper.brax_env.sys.mj_model, 64, 48, camera="nope", backend=gl)


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_render_relay_marks_switch_and_failure(gl, hopper, tmp_path, suffix):
    import imageio.v3 as iio

    res = render.render_relay(
        H.stand(),
        H.fall(),
        tmp_path / f"relay{suffix}",
        30,
        STEPS,
        width=96,
        height=72,
        fps=31.25,
        backend=gl,
        pause=3,
        env=hopper,
    )
    assert res.path.stat().st_size > 0 and res.backend == gl
    assert res.stranger_terminated is None
    assert res.test_terminated is not None and res.test_terminated <= 20
    frames = iio.imread(res.path, plugin="FFMPEG" if suffix == ".mp4" else None)
    if suffix == ".mp4":
        assert frames.shape[0] == res.frames  # GIF merges the identical held frames
    first, last = frames[0].astype(int), frames[-1].astype(int)
    assert first.shape == (72, 96, 3)
    border = lambda f: f[1, 1]  # noqa: E731 - a corner pixel: the border after the switch
    assert np.abs(border(last) - render.FAIL_COLOR).max() < 40  # red border: it failed
    assert np.abs(border(first) - render.FAIL_COLOR).max() > 60  # none while the stranger drives


def test_cli(gl, tmp_path, capsys):
    a = checkpoint.save_policy(tmp_path / "a", H.stand())
    b = checkpoint.save_policy(tmp_path / "b", H.stand("sac", 1, kp=4.0))
    out = tmp_path / "v.gif"
    argv = ["--stranger", str(a), "--test", str(b), "--switch-step", "20", "--steps", str(STEPS)]
    assert render.main([*argv, "--out", str(out), "--width", "64", "--height", "48"]) == 0
    assert "test agent did not fail" in capsys.readouterr().out and out.stat().st_size > 0
    assert render.main([*argv, "--out", str(tmp_path / "v.avi")]) == 2
    assert "suffix must be one of .mp4, .gif" in capsys.readouterr().err
