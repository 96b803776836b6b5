"""Where the project lives: the repo root and how relative paths in configs resolve."""

from __future__ import annotations

from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parent.parent


def resolve_path(path: str | Path) -> Path:
    """Relative paths in configs are relative to the repo root."""
    p = Path(path)
    return p if p.is_absolute() else PROJECT_ROOT / p
