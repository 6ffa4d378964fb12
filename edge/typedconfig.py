"""YAML -> typed dataclasses, validated, with errors that name the file and the key.

Used by :mod:`edge.config` (the cell) and :mod:`trainer.config` (training). A dataclass checks its
own values in ``__post_init__`` by raising :class:`Invalid` (from :mod:`edge.model.validate`, so that
the model's own settings use it too) with the field name; the loader adds the file and the full key
path (``predictor.ddim_steps``).
"""

from __future__ import annotations

import dataclasses
import re
import reprlib
import types
import typing
from pathlib import Path
from typing import Any, Literal, Union

import yaml

from edge.files import ShippedNameError, resolve_path
from edge.model.validate import Invalid, require  # noqa: F401  (re-exported: what sections raise)

_YAML12_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


class ConfigError(ValueError):
    """A configuration that cannot be used; ``str()`` names the file, the key and what was expected, on one line
    (a control character in a key the file wrote, or in the message, is shown escaped)."""

    def __init__(self, source: str, key: str, message: str):
        self.source, self.key = source, key
        where = f"{source}: " + (f"key '{_printable(key)}': " if key else "")
        super().__init__(where + _printable(message))


def _printable(text: str) -> str:
    return text if text.isprintable() else "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


_SHOWN = reprlib.Repr()  # a value in an error: its repr, cut, whatever its size or nesting (YAML aliases)
_SHOWN.maxstring, _SHOWN.maxother, _SHOWN.maxlong = 120, 120, 60
_SHOWN.maxlevel, _SHOWN.maxlist, _SHOWN.maxdict = 2, 8, 6


def shown(value: Any) -> str:
    """``value`` as an error shows it: its repr, cut to a bounded length without walking all of it."""
    return _SHOWN.repr(value)


_TYPE_NAMES = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}


def _describe(tp) -> str:
    origin = typing.get_origin(tp)
    if tp in _TYPE_NAMES:
        return _TYPE_NAMES[tp]
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin in (list, tuple):
        return "a list"
    if origin is dict:
        return "a mapping"
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    if origin in (Union, types.UnionType):
        return " or ".join(_describe(a) if a is not type(None) else "null" for a in typing.get_args(tp))
    return str(tp)


def _convert(value: Any, tp, source: str, key: str):
    if isinstance(value, str):
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:  # YAML's "\ud800": a lone surrogate, which no file name or text can hold
            raise ConfigError(source, key, f"must be Unicode text (a lone surrogate), got {shown(value)}") from None
        if "\x00" in value:  # YAML's "\0": no file name (nor any other value here) holds one
            raise ConfigError(source, key, f"must not hold a NUL character, got {shown(value)}")
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, source, key)
            except ConfigError as exc:
                errors.append(exc)
        raise ConfigError(source, key, f"must be {_describe(tp)}, got {shown(value)}")
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(source, key, f"must be {_describe(tp)}, got {shown(value)}")
        return value
    if dataclasses.is_dataclass(tp):
        if value is None:
            value = {}
        if not isinstance(value, dict):
            raise ConfigError(source, key, f"must be a mapping, got {shown(value)}")
        return from_dict(tp, value, source, key)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(source, key, f"must be a list, got {shown(value)}")
        args = typing.get_args(tp)
        item = args[0] if args else Any
        items = [_convert(v, item, source, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(source, key, f"must be a mapping, got {shown(value)}")
        kt, vt = typing.get_args(tp) or (Any, Any)
        return {_convert(k, kt, source, key): _convert(v, vt, source, f"{key}.{k}") for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(source, key, f"must be true or false, got {shown(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(source, key, f"must be an integer, got {shown(value)}")
        return value
    if tp is float:
        if isinstance(value, str) and _YAML12_FLOAT.fullmatch(value):  # 5e-5: a number in YAML 1.2, a string to
            return float(value)  # PyYAML (YAML 1.1 wants 5.0e-5)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(source, key, f"must be a number, got {shown(value)}")
        try:
            return float(value)
        except OverflowError:  # an integer past a float's range
            raise ConfigError(source, key, f"must be a number within +-1.8e308, got {shown(value)}") from None
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(source, key, f"must be a string, got {shown(value)}")
        return value
    return value


@dataclasses.dataclass
class ConfigFile:
    """Base of a configuration read from a file: :func:`load_yaml` records the file in ``source_file`` (not a
    key), and :meth:`resolve` takes a path written in it relative to its folder (``~`` expanded; ``shipped:NAME``
    a shipped file, :data:`edge.files.SHIPPED`)."""

    source_file: str = dataclasses.field(default="", init=False)

    def resolve(self, path: str, key: str = "") -> Path:
        """``path`` as :func:`edge.files.resolve_path`; an unknown shipped name is a ConfigError naming ``key``."""
        try:
            return resolve_path(path, self.source_file)
        except ShippedNameError as exc:
            raise ConfigError(self.source_file, key, str(exc)) from None


def from_dict(cls, data: dict, source: str = "<config>", prefix: str = ""):
    """Build dataclass ``cls`` from ``data``; unknown keys, wrong types and invalid values raise ConfigError."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in data if k not in fields]
    if unknown:
        key = f"{prefix}.{unknown[0]}" if prefix else str(unknown[0])
        raise ConfigError(source, key, f"unknown key (expected one of: {', '.join(fields)})")
    kwargs = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else name
        kwargs[name] = _convert(value, hints[name], source, key)
    try:
        return cls(**kwargs)
    except Invalid as exc:
        key = f"{prefix}.{exc.field}" if prefix else exc.field
        raise ConfigError(source, key, str(exc)) from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(source, prefix, str(exc)) from None


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """Where and what, on one line: a character YAML does not allow, or a syntax error's mark and problem."""
    if isinstance(exc, yaml.reader.ReaderError):
        code = ord(exc.character) if isinstance(exc.character, (str, bytes)) else exc.character
        return f" (character {exc.position + 1}): character #x{code:04x}: {exc.reason}"
    mark = getattr(exc, "problem_mark", None)
    where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
    return f"{where}: {' '.join(str(getattr(exc, 'problem', None) or exc).split())}"


def load_yaml(path: str | Path, cls):
    """Read ``path`` and build ``cls``; a missing file or a YAML syntax error also names the file."""
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(source, "", f"cannot read configuration: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(source, "", f"not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(source, "", f"not valid YAML{_yaml_problem(exc)}") from None
    except ValueError as exc:  # PyYAML's int() of a number longer than Python converts (4300 digits)
        raise ConfigError(source, "", f"not valid YAML: {str(exc).split(';')[0]}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(source, "", f"top level must be a mapping, got {type(data).__name__}")
    cfg = from_dict(cls, data, source)
    if isinstance(cfg, ConfigFile):
        cfg.source_file = source
    return cfg
