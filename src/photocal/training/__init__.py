"""Training the calibration network (``photocal train``): the loop, its config and losses."""

from .train import TrainConfig, resolve_config, train

__all__ = ["TrainConfig", "resolve_config", "train"]
