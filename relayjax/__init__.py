"""relayjax: relay evaluation and Self-Trajectory Augmentation on MuJoCo XLA."""

import contextlib
import io
import warnings

from relayjax import xla_cpu

# before mujoco.mjx (or anything) starts jax's backends: XLA reads XLA_FLAGS then
xla_cpu.apply()

# mujoco.mjx prints a line when its optional warp backend is missing, and brax warns on every model
# load that its own pipelines are unmaintained (we use MJX, which is). Every relayjax tool imports
# mujoco.mjx, so silence both once, here, whatever module is imported first.
warnings.filterwarnings("ignore", message="Brax System, piplines and environments")
with contextlib.redirect_stdout(io.StringIO()):
    import mujoco.mjx  # noqa: F401

__version__ = "0.1.0"
