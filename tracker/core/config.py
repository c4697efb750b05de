"""Configuration: the one YAML loader (strict: an unknown key is an error naming it and the file), the
user-error types for bad config and bad specs, and the files shipped with the package (models/, config/)."""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file that is missing, not YAML, or has an unknown or badly typed key; the message names it."""


class SpecError(ValueError):
    """A malformed command-line spec (a synthetic: source, a shape source)."""


def data_path(*parts: str) -> Path:
    """A file shipped with any6d: under tracker/_data/ in a built wheel, the repository's own models/ and
    config/ in a source checkout or an editable install."""
    package = Path(__file__).resolve().parents[1]   # tracker/
    root = package / "_data" if (package / "_data").is_dir() else package.parent
    return root.joinpath(*parts)


DEFAULT_CONFIG = data_path("config", "default.yaml")


def read_yaml(path: str | Path) -> dict[str, Any]:
    """A YAML file's top-level mapping ({} for an empty file)."""
    import yaml
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({' '.join(str(e).split())})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of keys to values, got {type(data).__name__}")
    return data


def from_mapping(cls: type[T], data: Mapping[str, Any] | None, where: str = "config", prefix: str = "") -> T:
    """A frozen dataclass from a mapping. Nested dataclass fields take nested mappings; lists become tuples."""
    if data is not None and not isinstance(data, Mapping):
        raise ConfigError(f"{where}: '{prefix.rstrip('.') or cls.__name__}' must be a mapping, "
                          f"got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values = {}
    for key, value in (data or {}).items():
        if key not in fields:
            raise ConfigError(f"{where}: unknown key '{prefix}{key}' (known: {', '.join(fields)})")
        default = fields[key].default
        if dataclasses.is_dataclass(default) and (value is None or isinstance(value, Mapping)):
            value = from_mapping(type(default), value, where, f"{prefix}{key}.")
        elif isinstance(value, list):
            value = tuple(value)
        values[key] = value
    try:
        return cls(**values)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {prefix.rstrip('.') or 'config'}: {e}") from None


def load(cls: type[T], path: str | Path | None, overrides: Mapping[str, Any] | None = None) -> T:
    """`cls` from a YAML file (None: the defaults), with top-level `overrides` that are not None on top."""
    data = read_yaml(path) if path is not None else {}
    data.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return from_mapping(cls, data, str(path) if path is not None else "config")
