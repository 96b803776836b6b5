"""What decides whether a pipeline stage's recorded outputs are still valid: digests of the
resolved configs it runs, of its inputs and, when asked for, of the code's git commit."""

from __future__ import annotations

import hashlib
import json
from typing import Any

from platform.config import ExperimentConfig, parse_overrides, to_dict
from platform.publish import code_version  # noqa: F401 - the stages' commit


def digest(obj: Any) -> str:
    """A short hash of a JSON-able object (keys sorted)."""
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


def without_tracking(cfg: ExperimentConfig) -> dict:
    """A config as a dict, without where its results are tracked."""
    data = to_dict(cfg)
    data.pop("tracking", None)
    return data


def config_digest(cfg: ExperimentConfig) -> str:
    """A hash of what a config computes: without the seed and where results are tracked."""
    data = without_tracking(cfg)
    data.pop("seed", None)
    data.pop("output_dir", None)
    return digest(data)


def flat_sets(overrides: dict[str, Any], cli_sets: list[str]) -> dict[str, Any]:
    """A pipeline's `set:` mapping with the command line's `--set` items applied on top."""
    out = dict(overrides)
    out.update(dict(parse_overrides(cli_sets)))
    return out
