"""Extension sections: typed sub-sections that a registered benchmark adds to `data` or `eval`.

The built-in benchmarks' sections (`data.calvin`, `data.libero`, `eval.calvin_env`, ...) are
ordinary fields of the schema. A benchmark added from outside the package registers its own
section class under a name (`register_section(DataConfig, "toy", ToyDataConfig)`, done by
`platform.benchmarks.register`); from then on `data.toy.x` is parsed, type-checked, saved in
`config.yaml` and read as `cfg.data.toy.x` like a built-in section. Instances keep such
sections in their `ext` field; `to_dict` writes them beside the other sections.
"""

from __future__ import annotations

from typing import Any

_SECTIONS: dict[type, dict[str, type]] = {}


def register_section(owner: type, name: str, cls: type) -> None:
    """Let configs of class `owner` hold a section `name` of dataclass `cls`."""
    fields = getattr(owner, "__dataclass_fields__", {})
    if name in fields:
        raise ValueError(f"{owner.__name__} already has a field {name!r}")
    known = _SECTIONS.setdefault(owner, {})
    if known.get(name, cls) is not cls:
        raise ValueError(f"{owner.__name__} section {name!r} is already registered as {known[name].__name__}")
    known[name] = cls


def unregister_section(owner: type, name: str) -> None:
    """Forget section `name` of `owner` (configs made from now on no longer hold it)."""
    _SECTIONS.get(owner, {}).pop(name, None)


def extension_sections(owner: type) -> dict[str, type]:
    """{name: dataclass} of the sections registered for `owner` (empty for most classes)."""
    return dict(_SECTIONS.get(owner, {}))


class Extensible:
    """Mixin of a config section with an `ext: dict` field holding registered sections."""

    ext: dict[str, Any]

    def _fill_extensions(self) -> None:
        """Give every registered section its default instance (called from __post_init__)."""
        self.ext = dict(self.ext)  # dataclasses.replace passes the old instance's dict
        for name, cls in extension_sections(type(self)).items():
            if name not in self.ext:
                self.ext[name] = cls()

    def __getattr__(self, name: str) -> Any:
        # only reached when normal lookup fails: `cfg.data.toy` reads the registered section
        ext = self.__dict__.get("ext")
        if ext is not None and name in ext:
            return ext[name]
        raise AttributeError(f"{type(self).__name__} has no section {name!r}")
