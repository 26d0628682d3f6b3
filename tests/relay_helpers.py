"""Hand-made Hopper agents for the relay tests: no training, behaviour known in advance.

All share one architecture (deterministic, one hidden layer of 22 ReLU units) so that they stack,
except `tiny_random`, which has another one (to test grouping by architecture).

- stand: a PD controller on the three joint angles, written into the weights with the identity
  relu(x) - relu(-x) = x; it keeps Hopper upright for hundreds of steps.
- fall: constant action -1 on every joint (bias only); Hopper falls within ~10 steps.
- zero: all-zero weights, action 0; Hopper collapses slowly (~100+ steps from d0).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from relayjax import networks
from relayjax.checkpoint import Policy

OBS, ACT, HID = 11, 3, 22


def meta(
    algo: str, seed: int, name: str, hidden=(HID,), env: str = "hopper", obs=OBS, act=ACT
) -> dict:
    """An exported deterministic policy's metadata (Hopper's sizes unless told otherwise)."""
    return {
        "env": env,
        "algo": algo,
        "seed": seed,
        "name": name,
        "kind": "deterministic",
        "hidden": list(hidden),
        "activation": "relu",
        "obs_size": obs,
        "action_size": act,
        "normalize": False,
    }


def _params(w1, b1, w2, b2) -> dict:
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return {
        "params": {
            "Dense_0": {"kernel": f(w1), "bias": f(b1)},
            "Dense_1": {"kernel": f(w2), "bias": f(b2)},
        }
    }


def stand(algo: str = "sac", seed: int = 0, kp: float = 5.0, kd: float = 0.5) -> Policy:
    # Hopper obs = qpos[1:] (z, torso angle, thigh, leg, foot) ++ qvel (6): joints at 2..4, their
    # velocities at 8..10.
    gains = np.zeros((OBS, ACT))
    for j in range(ACT):
        gains[2 + j, j] = -kp
        gains[8 + j, j] = -kd
    w1 = np.concatenate([np.eye(OBS), -np.eye(OBS)], 1)
    w2 = np.concatenate([gains, -gains], 0)
    params = _params(w1, np.zeros(HID), w2, np.zeros(ACT))
    return Policy(meta(algo, seed, f"{algo}_stand{seed}"), params)


def fall(algo: str = "td3", seed: int = 0) -> Policy:
    params = _params(np.zeros((OBS, HID)), np.zeros(HID), np.zeros((HID, ACT)), -3 * np.ones(ACT))
    return Policy(meta(algo, seed, f"{algo}_fall{seed}"), params)


def zero(algo: str = "td3", seed: int = 1) -> Policy:
    params = _params(np.zeros((OBS, HID)), np.zeros(HID), np.zeros((HID, ACT)), np.zeros(ACT))
    return Policy(meta(algo, seed, f"{algo}_zero{seed}"), params)


def tiny_random(algo: str = "ppo", seed: int = 0) -> Policy:
    net = networks.policy_network("deterministic", ACT, (4,), "relu")
    params = net.init(jax.random.PRNGKey(seed), jnp.zeros((OBS,)))
    return Policy(meta(algo, seed, f"{algo}_rand{seed}", hidden=(4,)), params)
