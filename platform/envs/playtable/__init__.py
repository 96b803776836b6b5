"""Built-in pybullet play table modelled on CALVIN (headless, DIRECT mode)."""

from platform.config.playtable import PlayTableConfig

__all__ = ["PlayTableConfig"]
