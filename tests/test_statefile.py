"""The neutral state-file format (relayjax.statefile): round trip through relayjax's own state
files, and one-line errors naming the field for bad files."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from relayjax import relay, statefile
from relayjax.envs import snapshot


@pytest.fixture(scope="module")
def states(pendulum):
    """A relayjax StateSet of d0 states (brax's own resets) of the pendulum."""
    st = jax.jit(jax.vmap(pendulum.brax_env.reset))(jax.random.split(jax.random.PRNGKey(0), 6))
    snaps = jax.tree.map(np.asarray, jax.vmap(lambda s: snapshot(s, 0))(st))
    n = len(snaps)
    return relay.StateSet(
        snapshots=snaps,
        episode=np.arange(n, dtype=np.int32),
        time=np.zeros(n, np.int32),
        rewards_after=np.zeros((n, 1), np.float32),
        episode_returns=np.zeros(n, np.float32),
        episode_lengths=np.zeros(n, np.int32),
        kept=np.ones(n, bool),
        meta={"env": "inverted_pendulum", "agent": "brax_d0"},
    )


def test_export_round_trip(pendulum, states, tmp_path):
    src = relay.save_states(tmp_path / "ours.npz", states)
    dst = statefile.export(src, tmp_path / "neutral.npz")
    assert statefile.is_neutral(dst) and not statefile.is_neutral(src)
    back = statefile.load(dst, pendulum)
    for k, v in states.snapshots.to_numpy().items():
        np.testing.assert_array_equal(getattr(back, k), v, err_msg=k)
    assert json.loads(str(np.load(dst)["meta"]))["agent"] == "brax_d0"
    assert statefile.main(["check", str(dst), "--env", "inverted_pendulum"]) == 0


def test_optional_fields_filled_in(pendulum, states, tmp_path):
    s = states.snapshots
    path = statefile.save(
        tmp_path / "min.npz", "inverted_pendulum", qpos=s.qpos, qvel=s.qvel, ctrl=s.ctrl,
        obs=s.obs, t=s.t,
    )  # fmt: skip
    back = statefile.load(path, pendulum)
    assert not back.qacc_warmstart.any()
    # at a d0 state brax's link transforms are those of its qpos: recomputed exactly
    np.testing.assert_allclose(back.xpos, s.xpos, atol=1e-6)
    np.testing.assert_allclose(back.xquat, s.xquat, atol=1e-6)


def _bad(tmp_path, states, env="inverted_pendulum", drop=(), **change):
    fields = {k: np.asarray(v) for k, v in states.snapshots.to_numpy().items() if k not in drop}
    fields.update(change)
    fields["meta"] = json.dumps({"format": statefile.FORMAT, "env": env})
    np.savez(tmp_path / "bad.npz", **fields)  # as another tool would write it
    return tmp_path / "bad.npz"


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"drop": ("qvel",)}, "missing field 'qvel'"),
        ({"qpos": np.zeros((6, 3))}, r"field 'qpos' has shape \(6, 3\); env inverted_pendulum "),
        ({"obs": np.full((6, 4), np.nan)}, "field 'obs' has non-finite values in 6 state"),
        ({"env": "hopper"}, "states of env 'hopper', not 'inverted_pendulum'"),
        ({"t": np.zeros((6, 2))}, r"field 't' has shape \(6, 2\)"),
    ],
)
def test_bad_files_give_one_line_errors(pendulum, states, tmp_path, kwargs, message):
    drop = kwargs.pop("drop", ())
    path = _bad(tmp_path, states, drop=drop, **kwargs)
    with pytest.raises(ValueError, match=message) as e:
        statefile.load(path, pendulum)
    assert "\n" not in str(e.value) and str(path) in str(e.value)
