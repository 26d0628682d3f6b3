"""`train --relay-states`: relay failure from a fixed state set at each evaluation, in
metrics.jsonl, TensorBoard and the learning curve."""

import jax
import numpy as np
import pytest

from relayjax import statefile, train
from relayjax.envs import snapshot

# compile-bound: see conftest.cheap_compiles
pytestmark = pytest.mark.cheap_compile

# tests/test_train_cli.py's tiny run (the same programs, shared through the compile cache)
ARGS = ["--env", "inverted_pendulum", "--algo", "sac", "--preset", "tiny", "--steps", "800"]
ARGS += ["--set", "total_steps=12000", "--eval-steps", "200", "--checkpoint-minutes", "0"]
ARGS += ["--quiet", "--seeds", "2"]


def _states(pendulum, path):
    st = jax.jit(jax.vmap(pendulum.brax_env.reset))(jax.random.split(jax.random.PRNGKey(5), 5))
    s = jax.tree.map(np.asarray, jax.vmap(lambda x: snapshot(x, 0))(st))
    return statefile.save(path, "inverted_pendulum", **s.to_numpy())


@pytest.mark.slow
def test_relay_states_logged_at_each_evaluation(pendulum, tmp_path):
    f = _states(pendulum, tmp_path / "s.npz")
    out = tmp_path / "run"
    train.main([*ARGS, "--out", str(out), "--relay-states", str(f), "--relay-length", "30"])
    rows = train.read_metrics(out)
    evals = [r for r in rows if r.get("eval_return") is not None]
    relay_rows = [r for r in rows if r.get("eval_relay_failure_rate") is not None]
    assert evals and len(relay_rows) == len(evals)  # every evaluation, every seed
    assert all(0.0 <= r["eval_relay_failure_rate"] <= 1.0 for r in relay_rows)
    assert all(np.isfinite(r["eval_relay_return"]) for r in relay_rows)
    events = b"".join(p.read_bytes() for p in (out / "tb").rglob("events.*"))
    assert b"eval/eval_relay_failure_rate" in events  # the scalar's tag, in the records
    assert (out / "learning_curve.png").is_file()


def test_relay_flags_without_states_fail(tmp_path):
    with pytest.raises(SystemExit, match="--relay-length / --relay-max-states need"):
        train.main([*ARGS, "--out", str(tmp_path / "r"), "--relay-length", "30"])
    with pytest.raises(SystemExit, match="no state file"):
        train.main([*ARGS, "--out", str(tmp_path / "r"), "--relay-states", "nope.npz"])
