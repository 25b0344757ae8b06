"""A recorded LeRobotDataset v3.0 as a world (world.py), and the format on disk (format.py)."""

from data.lerobot.world import LeRobotDataModule

__all__ = ["LeRobotDataModule"]
