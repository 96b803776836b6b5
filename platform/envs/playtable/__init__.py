"""Built-in pybullet play table modelled on CALVIN (headless, DIRECT mode)."""

from platform.envs.playtable.config import PlayTableConfig

__all__ = ["PlayTableConfig"]
