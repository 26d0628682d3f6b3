"""Relay take-over videos: the MJX trajectory and MuJoCo's offscreen renderer.

The MJX parts run on the inverted pendulum (it compiles in a fraction of Hopper's time) with two
hand-made agents: `balance`, a PD controller on the pole angle that keeps it up, and `push`, the
same gains with the wrong sign, which drops it within a few steps. Hopper's model (its 'track'
camera) is rendered on the host only. Rendering tests skip only when no offscreen OpenGL (EGL or
OSMesa) can be created here; see relayjax/render.py for the packages that provide one.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import relay_helpers as H

from relayjax import checkpoint, render
from relayjax.checkpoint import Policy

STEPS = 80


def pendulum_agent(name: str, sign: float) -> Policy:
    # obs = (cart position, pole angle, cart velocity, pole angular velocity); action =
    # tanh(sign * (5 angle + angular velocity)), written into a 2-unit ReLU layer as
    # relu(x) - relu(-x) = x
    g = sign * np.array([0.0, 5.0, 0.0, 1.0])
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    params = {
        "params": {
            "Dense_0": {"kernel": f(np.stack([g, -g], 1)), "bias": f(np.zeros(2))},
            "Dense_1": {"kernel": f([[1.0], [-1.0]]), "bias": f(np.zeros(1))},
        }
    }
    return Policy(H.meta("sac", 0, name, (2,), "inverted_pendulum", 4, 1), params)


@pytest.fixture(scope="module")
def balance():
    return pendulum_agent("balance", 1.0)


@pytest.fixture(scope="module")
def push():
    return pendulum_agent("push", -1.0)


@pytest.fixture(scope="module")
def gl():
    try:
        ctx, name = render.gl_context(32, 32)
    except render.GLUnavailableError as e:
        pytest.skip(f"no offscreen OpenGL here: {e}")
    ctx.free()
    return name


def test_switch_changes_only_the_driver(pendulum, balance, push):
    key = jax.random.PRNGKey(0)
    # one compiled program for every switch step (the switch is a traced argument)
    alone = render.relay_trajectory(balance, balance, 0, STEPS, key, pendulum)
    same = render.relay_trajectory(balance, balance, 30, STEPS, key, pendulum)
    np.testing.assert_array_equal(alone.qpos, same.qpos)  # switching to oneself: no change
    relay_ = render.relay_trajectory(balance, push, 30, STEPS, key, pendulum)
    np.testing.assert_array_equal(relay_.qpos[:31], alone.qpos[:31])  # the stranger's part
    assert not np.allclose(relay_.qpos[31:], alone.qpos[31:])  # the test agent's part differs
    assert alone.first_termination() is None
    hit = relay_.first_termination(30)
    assert hit is not None and 30 < hit <= 30 + 10  # the push agent fails soon after take-over
    assert relay_.qpos.shape == (STEPS + 1, pendulum.brax_env.sys.mj_model.nq)
    with pytest.raises(ValueError, match="switch step 90; allowed: 0 .. steps"):
        render.relay_trajectory(balance, push, 90, STEPS, key, pendulum)


def test_frames_follow_qpos(gl, hopper):
    model = hopper.brax_env.sys.mj_model
    standing = model.qpos0.copy()
    fallen = standing.copy()
    fallen[1] = 0.3  # torso height: lying on the floor
    fallen[2] = 1.4  # torso angle
    with render.FrameRenderer(model, 64, 48, backend=gl) as r:  # Hopper's 'track' camera
        a = r.render(standing)
        b = r.render(fallen)
        a2 = r.render(standing)
    assert a.shape == (48, 64, 3) and a.dtype == np.uint8
    assert a.std() > 5  # a scene, not a blank buffer
    assert np.abs(a.astype(int) - b).mean() > 1  # the robot moved (fell)
    np.testing.assert_array_equal(a, a2)  # the same state draws the same frame
    with pytest.raises(ValueError, match="unknown camera 'nope'"):
        render.FrameRenderer(hopper.brax_env.sys.mj_model, 64, 48, camera="nope", backend=gl)


@pytest.mark.filterwarnings("ignore:os.fork")  # imageio-ffmpeg's subprocess reading the MP4
@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_render_relay_marks_switch_and_failure(gl, pendulum, balance, push, tmp_path, suffix):
    import imageio.v3 as iio

    res = render.render_relay(
        balance,
        push,
        tmp_path / f"relay{suffix}",
        30,
        STEPS,
        width=96,
        height=72,
        fps=12.5,
        backend=gl,
        pause=3,
        env=pendulum,
    )
    assert res.path.stat().st_size > 0 and res.backend == gl
    assert res.stranger_terminated is None
    assert res.test_terminated is not None and res.test_terminated <= 10
    frames = iio.imread(res.path, plugin="FFMPEG" if suffix == ".mp4" else None)
    if suffix == ".mp4":
        assert frames.shape[0] == res.frames  # GIF merges the identical held frames
    first, last = frames[0].astype(int), frames[-1].astype(int)
    assert first.shape == (72, 96, 3)
    border = lambda f: f[1, 1]  # noqa: E731 - a corner pixel: the border after the switch
    assert np.abs(border(last) - render.FAIL_COLOR).max() < 40  # red border: it failed
    assert np.abs(border(first) - render.FAIL_COLOR).max() > 60  # none while the stranger drives


def test_cli(gl, tmp_path, capsys, balance):
    a = checkpoint.save_policy(tmp_path / "a", balance)
    b = checkpoint.save_policy(tmp_path / "b", pendulum_agent("balance2", 1.0))
    out = tmp_path / "v.gif"
    argv = ["--stranger", str(a), "--test", str(b), "--switch-step", "20", "--steps", str(STEPS)]
    assert render.main([*argv, "--out", str(out), "--width", "64", "--height", "48"]) == 0
    assert "test agent did not fail" in capsys.readouterr().out and out.stat().st_size > 0
    assert render.main([*argv, "--out", str(tmp_path / "v.avi")]) == 2
    assert "suffix must be one of .mp4, .gif" in capsys.readouterr().err
    c = checkpoint.save_policy(tmp_path / "c", H.stand())
    assert render.main(["--stranger", str(a), "--test", str(c), "--out", str(out)]) == 2
    assert "a relay needs one env" in capsys.readouterr().err
