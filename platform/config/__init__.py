"""Typed experiment configs: the schema, its benchmark sections and the strict loader.

Config-only: importing this package loads no reader, simulator or tracker.
"""

from platform.config.loader import (
    ConfigError,
    Layer,
    config_layers,
    flatten,
    load_yaml,
    mapping_layers,
    merge,
    nest,
    override_layers,
    parse_overrides,
    read_yaml,
    suggest,
    to_dict,
)
from platform.config.schema import (
    DataConfig,
    EvalConfig,
    ExperimentConfig,
    TrackingConfig,
    TrainConfig,
    build_config,
    dump_yaml,
    from_resolved_dict,
    from_yaml,
    load_config,
)

__all__ = [
    "ConfigError", "Layer", "config_layers", "flatten", "load_yaml", "mapping_layers", "merge", "nest",
    "override_layers", "parse_overrides", "read_yaml", "suggest", "to_dict",
    "DataConfig", "EvalConfig", "ExperimentConfig", "TrackingConfig", "TrainConfig",
    "build_config", "dump_yaml", "from_resolved_dict", "from_yaml", "load_config",
]
