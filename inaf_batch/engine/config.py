"""Typed config sections, pipeline files, --set overrides and stable hashing.

A pipeline file (``pipelines/NAME.toml``) names its stages and may set values of their config
sections; ``--set section.key=value`` overrides on top. Every section is a frozen dataclass, so a
typo in a key or a value of the wrong type is a one-line error before anything runs, and the
resolved section hashes the same on every machine (it is part of the cache key).
"""

from __future__ import annotations

import hashlib
import json
import tomllib
import types
import typing
import dataclasses
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from inaf_batch.errors import ConfigError

PIPELINES_DIR = Path(__file__).resolve().parents[1] / "pipelines"  # package data; ./pipelines links here


@dataclass(frozen=True)
class Pipeline:
    """A resolved pipeline: its stages in the file's order and the raw section values it sets."""

    name: str
    path: Path
    stages: tuple[str, ...]
    description: str = ""
    sections: dict[str, dict[str, Any]] = field(default_factory=dict)


DEFAULT_PIPELINE = "inaf"  # the paper's method, loop closure included
BACKEND_STAGES = ("loops", "backend", "map_scans", "map")  # the paper's loop closure and what it feeds


def with_loop_closure(pipeline: Pipeline, on: bool) -> Pipeline:
    """The same pipeline with the backend's stages inserted before metrics (loops and backend
    only: the map adds no figure) or removed, for side-by-side comparisons."""
    stages = tuple(s for s in pipeline.stages if s not in BACKEND_STAGES)
    had = stages != pipeline.stages
    base = pipeline.name.removesuffix("_lc")
    if on:
        at = stages.index("metrics") if "metrics" in stages else len(stages)
        stages = (*stages[:at], "loops", "backend", *stages[at:])
        name = base + "_lc"
    else:
        name = base + "_nolc" if had and base == pipeline.name else base
    return replace(pipeline, name=name, stages=stages)


def available_pipelines() -> list[str]:
    return sorted(p.stem for p in PIPELINES_DIR.glob("*.toml"))


def pipeline_path(name_or_path: str) -> Path:
    """A pipeline by name (``icp``) from the shipped ``pipelines/``, or by path when the argument
    looks like one (ends in ``.toml`` or holds a ``/``): a folder ``./inaf`` left by an earlier
    ``--out inaf`` must not shadow the pipeline ``inaf``."""
    if names_a_file(name_or_path):
        return Path(name_or_path)
    return PIPELINES_DIR / f"{name_or_path}.toml"


def names_a_file(name_or_path: str) -> bool:
    """Whether a --pipeline argument is a path rather than a shipped pipeline's name."""
    return name_or_path.endswith(".toml") or "/" in name_or_path or "\\" in name_or_path


def load_pipeline(name_or_path: str) -> Pipeline:
    path = pipeline_path(name_or_path)
    if not path.is_file():
        known = ", ".join(available_pipelines()) or "none"
        raise ConfigError(path, f"no such pipeline (available: {known})")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(path, f"not valid TOML: {exc}") from None
    head = data.pop("pipeline", None)
    if not isinstance(head, dict) or not isinstance(head.get("stages"), list) or not head["stages"]:
        raise ConfigError(path, "needs a [pipeline] table with a non-empty 'stages' list")
    for section, values in data.items():
        if not isinstance(values, dict):
            raise ConfigError(path, f"'{section}' must be a table of stage settings")
    return Pipeline(
        name=str(head.get("name", path.stem)),
        path=path,
        stages=tuple(str(s) for s in head["stages"]),
        description=str(head.get("description", "")),
        sections=data,
    )


def parse_override(text: str) -> tuple[str, str, Any]:
    """``section.key=value`` -> (section, key, value); the value is read as TOML, else a string."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ConfigError("--set", f"'{text}' is not of the form section.key=value")
    dotted, raw = text.split("=", 1)
    section, key = dotted.strip().split(".", 1)
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return section, key, value


def _coerce(section: str, key: str, value: Any, annotation: Any) -> Any:
    """Check one value against its field type; ints are accepted where a float is expected."""
    origin = typing.get_origin(annotation)
    allowed: tuple[Any, ...] = typing.get_args(annotation) if origin in (typing.Union, types.UnionType) else (annotation,)
    for kind in allowed:
        if kind is type(None) and value is None:
            return None
        if kind is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if kind is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        if kind in (str, bool) and isinstance(value, kind):
            return value
        if typing.get_origin(kind) is tuple and isinstance(value, (list, tuple)):
            return tuple(value)
    names = " or ".join(getattr(k, "__name__", str(k)) for k in allowed)
    raise ConfigError("--set", f"{section}.{key} must be {names}, got {value!r}")


def build_section(section: str, config_type: type, *layers: dict[str, Any]) -> Any:
    """The dataclass of one stage's config with each layer of values applied in order."""
    hints = typing.get_type_hints(config_type)
    names = {f.name for f in dataclasses.fields(config_type)}
    values: dict[str, Any] = {}
    for layer in layers:
        for key, value in layer.items():
            if key not in names:
                known = ", ".join(sorted(names)) or "none"
                raise ConfigError("--set", f"unknown key {section}.{key} (known: {known})")
            values[key] = _coerce(section, key, value, hints[key])
    try:
        instance = config_type(**values)
    except (TypeError, ValueError) as exc:
        raise ConfigError("--set", f"[{section}]: {exc}") from None
    return instance


def to_jsonable(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, Path):
        return str(value)
    return value


def stable_hash(value: Any) -> str:
    """sha256 of a canonical JSON form: the same on every machine and Python run."""
    text = json.dumps(to_jsonable(value), sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()
