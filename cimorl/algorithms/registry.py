"""The registry of algorithms: a name -> (algorithm class, config dataclass), filled by decorators.

A new algorithm is one file that defines its config dataclass and its class and decorates the class
with :func:`register`, plus one YAML in ``cimorl/conf/algo/`` whose ``algorithm`` field names it;
nothing else switches on its name.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, is_dataclass
from typing import Any

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from cimorl._utils import locate
from cimorl.errors import ConfigError

__all__ = ["AlgorithmEntry", "get_algorithm", "register", "registered", "to_config"]


@dataclass(frozen=True)
class AlgorithmEntry:
    """One registered algorithm: its name, class and config dataclass."""

    name: str
    cls: type
    config_cls: type


_REGISTRY: dict[str, AlgorithmEntry] = {}


def register(name: str, config: type) -> Callable[[type], type]:
    """Class decorator: make the algorithm available as ``algo.algorithm=name`` with schema ``config``."""
    if not is_dataclass(config):
        raise TypeError(f"register({name!r}): config must be a dataclass, got {config!r}")

    def deco(cls: type) -> type:
        if name in _REGISTRY and _REGISTRY[name].cls is not cls:
            raise ValueError(f"an algorithm named {name!r} is already registered")
        _REGISTRY[name] = AlgorithmEntry(name, cls, config)
        return cls

    return deco


def registered() -> dict[str, AlgorithmEntry]:
    """Every registered algorithm, by name."""
    return dict(sorted(_REGISTRY.items()))


def get_algorithm(name: str) -> AlgorithmEntry:
    """The entry registered as ``name``, or of the class at ``"package.module:Class"``.

    An import path imports the module (whose decorator registers the class), so an algorithm
    defined outside cimorl needs no edit of cimorl. A ``ConfigError`` lists the known names.
    """
    if name in _REGISTRY:
        return _REGISTRY[name]
    if ":" in name:
        try:
            cls = locate(name)
        except ImportError as err:
            raise ConfigError(f"algo.algorithm={name!r} cannot be imported: {err}") from None
        for entry in _REGISTRY.values():
            if entry.cls is cls:
                return entry
        raise ConfigError(f"algo.algorithm={name!r} is not decorated with @register")
    raise ConfigError(
        f"unknown algo.algorithm={name!r}; registered: {sorted(_REGISTRY)} (or give "
        "'package.module:Class' of a registered class)"
    )


def to_config(config_cls: type, config: Any) -> Any:
    """A config dataclass instance from a dataclass, a ``DictConfig`` or a mapping, validated.

    Missing fields, unknown fields and values of the wrong type raise ``ConfigError`` naming them.
    A field named in the class's ``LEGACY_DEFAULTS`` (fields added after checkpoints were written)
    takes that value when the mapping lacks it, so older checkpoints' configs still load; the
    schema itself keeps the field ``MISSING``, so composition always takes the YAML's value.
    """
    if isinstance(config, config_cls):
        return config
    data = (
        OmegaConf.to_container(config, resolve=True)
        if OmegaConf.is_config(config)
        else dict(config)
        if isinstance(config, Mapping)
        else config
    )
    if isinstance(data, dict):
        for key, value in getattr(config_cls, "LEGACY_DEFAULTS", {}).items():
            data.setdefault(key, value)
    try:
        merged = OmegaConf.merge(OmegaConf.structured(config_cls), data)
        return OmegaConf.to_object(merged)  # runs the dataclass's own checks (__post_init__)
    except OmegaConfBaseException as err:
        raise ConfigError(f"{config_cls.__name__}: {err}".split("\n    full_key")[0]) from None
    except ValueError as err:
        raise ConfigError(str(err)) from None
