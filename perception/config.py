"""Configuration as validated data: TOML/YAML files loaded into pydantic models.

Every subsystem's options are a pydantic model with ``extra="forbid"``; a file is validated
once, at the edge, and any error names the file and the dotted field path.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import pydantic
import yaml

from perception.errors import ConfigError

Model = TypeVar("Model", bound=pydantic.BaseModel)


class Options(pydantic.BaseModel):
    """Base of every options model: unknown fields are errors, values are immutable."""

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)

    def echo(self) -> str:
        """One line per option, for start-up logs (OpenVINS-style)."""
        return "\n".join(f"{k} = {v!r}" for k, v in self.model_dump().items())


def read_mapping(path: str | Path) -> dict[str, Any]:
    """Read a TOML or YAML file into a mapping; errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such file")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read: {err.strerror or err}") from None
    try:
        if path.suffix.lower() == ".toml":
            data = tomllib.loads(text)
        elif path.suffix.lower() in (".yaml", ".yml"):
            data = yaml.safe_load(text)
        else:
            raise ConfigError(f"{path}: unknown configuration format (use .toml, .yaml or .yml)")
    except (tomllib.TOMLDecodeError, yaml.YAMLError) as err:
        raise ConfigError(f"{path}: cannot parse: {err}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a table/mapping")
    return data


def validate(data: dict[str, Any], model: type[Model], source: str) -> Model:
    """Validate ``data`` against ``model``; errors name ``source`` and each failing field."""
    try:
        return model.model_validate(data)
    except pydantic.ValidationError as err:
        lines = []
        for e in err.errors():
            field = ".".join(str(p) for p in e["loc"]) or "(top level)"
            lines.append(f"{source}: field '{field}': {e['msg']}")
        raise ConfigError("\n".join(lines)) from None


def field_errors(err: pydantic.ValidationError, name: Callable[[tuple[Any, ...]], str]) -> str:
    """One line for a validation error: ``NAME: message`` per failing field, ``name`` turning
    the field's location into what the user typed (a command-line flag, say)."""
    return "; ".join(f"{name(tuple(e['loc']))}: {e['msg']}" for e in err.errors())


def load_config(path: str | Path, model: type[Model]) -> Model:
    """Load and validate a TOML/YAML file into ``model``."""
    return validate(read_mapping(path), model, str(path))


def finite(value: float, name: str = "value") -> float:
    """Return ``value`` if it is a finite float, else raise ``ValueError`` naming it."""
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return value
