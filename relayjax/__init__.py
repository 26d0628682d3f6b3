"""relayjax: relay evaluation and Self-Trajectory Augmentation on MuJoCo XLA."""

__version__ = "0.1.0"
