"""The cell configuration described from :mod:`edge.config` itself: the reference page and the starter file.

Each key's description is the comment beside its field (trailing, or the comment lines right above it) in the
class that declares it; a section's is its class docstring. A key or a section without one is an error, so
neither output can leave a key unexplained. Both outputs are deterministic (the dataclasses' field order).

    python -m edge.config_reference docs/reference/configuration.md    # the reference page
    edge-predict init cell.yaml [--force]                              # a starter configuration
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import io
import logging
import re
import sys
import textwrap
import tokenize
import types
import typing
from pathlib import Path
from typing import Any, Literal, Union

import yaml

from edge.config import CellConfig

log = logging.getLogger("edge")

COMMAND = "python -m edge.config_reference docs/reference/configuration.md"
REFERENCE = "docs/reference/configuration.md"
# what the starter sets over the defaults: key -> (value, why, said as the key's comment)
STARTER: dict[str, tuple[Any, str]] = {
    "source.kind": ("zenoh", ("A live cell: the mocap system publishes SkeletonFrame messages on "
                              "<prefix>/<cell>/skeleton/<track>. For the replayed demo instead, set replay: "
                              "source.replay.path (the shipped demo clips) is then published in-process.")),
    "recording.folder": ("recordings", "Beside this file."),
}


class MissingDescription(ValueError):
    """A configuration key or section that has no comment or docstring to describe it."""


@dataclasses.dataclass(frozen=True)
class Key:
    """One key: its dotted path, type, default and description; ``section`` is set for a nested section."""

    path: str
    tp: Any
    default: Any
    description: str
    section: type | None = None

    @property
    def name(self) -> str:
        return self.path.rsplit(".", 1)[-1]


@dataclasses.dataclass(frozen=True)
class Section:
    path: str
    cls: type
    description: str
    keys: tuple[Key, ...]


@functools.cache
def _parsed(filename: str) -> tuple[ast.Module, dict[int, str], frozenset[int]]:
    """A source file's tree, its comments by line, and the lines that hold nothing but a comment."""
    text = Path(filename).read_text()
    comments, code_lines = {}, set()
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
        elif tok.type not in (tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT, tokenize.ENDMARKER):
            code_lines.update(range(tok.start[0], tok.end[0] + 1))
    return ast.parse(text), comments, frozenset(set(comments) - code_lines)


def _class_node(cls: type) -> tuple[ast.ClassDef, dict[int, str], frozenset[int]]:
    tree, comments, alone = _parsed(inspect.getsourcefile(cls))
    body: list[ast.stmt] = tree.body
    for part in cls.__qualname__.split("."):
        node = next((n for n in body if isinstance(n, ast.ClassDef) and n.name == part), None)
        if node is None:
            raise MissingDescription(f"{cls.__module__}.{cls.__qualname__}: class not found in its source file")
        body = node.body
    return node, comments, alone


def field_comments(cls: type) -> dict[str, str]:
    """The comment of each field ``cls`` declares itself: the lines right above it, then the one beside it."""
    node, comments, alone = _class_node(cls)
    found = {}
    for stmt in node.body:
        if not (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)):
            continue
        above, line = [], stmt.lineno - 1
        while line in alone:
            above.insert(0, comments[line])
            line -= 1
        beside = [comments[n] for n in range(stmt.lineno, stmt.end_lineno + 1) if n in comments and n not in alone]
        text = " ".join(above + beside).strip()
        if text:
            found[stmt.target.id] = text
    return found


def class_doc(cls: type) -> str:
    """The docstring written in ``cls``'s source (not the one dataclasses makes up), or ``""``."""
    return ast.get_docstring(_class_node(cls)[0]) or ""


def _declaring(cls: type, name: str) -> type:
    return next(c for c in cls.__mro__ if name in inspect.get_annotations(c))


def _default(f: dataclasses.Field) -> Any:
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


def sections(root: type = CellConfig) -> list[Section]:
    """``root``'s sections, each followed by its nested ones; raises MissingDescription naming every key and
    section that lacks a description."""
    missing: list[str] = []
    found = _walk(root, "", missing)
    if missing:
        raise MissingDescription("no description (a comment beside the field, or a class docstring) for: "
                                 + "; ".join(missing))
    return found


def _walk(root: type, prefix: str, missing: list[str]) -> list[Section]:
    hints = typing.get_type_hints(root)
    keys, nested = [], []
    own_first = sorted(dataclasses.fields(root), key=lambda f: _declaring(root, f.name) is not root)
    for f in own_first:  # a section's own keys, then those it inherits (predictor's sampling keys)
        if not f.init:
            continue
        path = f"{prefix}.{f.name}" if prefix else f.name
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            inner = _walk(tp, path, missing)
            nested += inner
            keys.append(Key(path, tp, None, inner[0].description, tp))
            continue
        owner = _declaring(root, f.name)
        text = field_comments(owner).get(f.name, "")
        if not text:
            missing.append(f"{path} ({owner.__module__}.{owner.__qualname__}.{f.name})")
        keys.append(Key(path, tp, _default(f), text))
    if not prefix:
        return nested
    doc = class_doc(root)
    if not doc:
        missing.append(f"{prefix} ({root.__module__}.{root.__qualname__})")
    return [Section(prefix, root, doc, tuple(keys))] + nested


def yaml_value(value: Any) -> str:
    """``value`` as one line of YAML that :func:`edge.typedconfig.load_yaml` reads back as the same value."""
    return yaml.safe_dump(value, default_flow_style=True, width=10**6).removesuffix("\n...\n").strip()


def type_words(tp: Any) -> str:
    """A type in words: ``integer``, ``list of string``, ``one of `a`, `b` or null``."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (Union, types.UnionType):
        parts = [type_words(a) for a in args if a is not type(None)]
        return " or ".join(parts) + (" or null" if type(None) in args else "")
    if origin is Literal:
        return "one of " + ", ".join(f"`{a}`" for a in args)
    if origin in (list, tuple):
        return f"list of {type_words(args[0])}" if args else "list"
    if origin is dict:
        return f"mapping of {type_words(args[0])} to {type_words(args[1])}" if args else "mapping"
    if dataclasses.is_dataclass(tp):
        return "section"
    return {str: "string", int: "integer", float: "number", bool: "true or false"}.get(tp, getattr(tp, "__name__",
                                                                                                   str(tp)))


def plain(doc: str) -> str:
    """reST markup of a docstring as markdown: ``x`` and :mod:`x` as `x`."""
    doc = re.sub(r":\w+:`~?([^`]+)`", r"`\1`", doc)
    return doc.replace("``", "`")


def _fallback(key: Key, cls: type) -> str | None:
    """A ``None`` default's meaning when its class says it in a ``DEFAULTS`` mapping (zenoh's keys)."""
    defaults = getattr(cls, "DEFAULTS", None)
    if key.default is None and isinstance(defaults, dict) and key.name in defaults:
        return yaml_value(defaults[key.name])
    return None


def _cell(text: str, table: bool = True) -> str:
    """Markdown text on one line: outside code spans ``|``, ``<`` and ``*`` escaped; in a table a code span
    holding a pipe is written as escaped text (some renderers end a cell at any pipe)."""
    parts = " ".join(text.split()).split("`")
    if len(parts) % 2 == 0:  # an unpaired backtick: all text
        parts = ["\\`".join(parts)]
    out = []
    for i, part in enumerate(parts):
        escaped = part.replace("|", "\\|").replace("<", "&lt;")
        if i % 2 == 0:
            out.append(escaped.replace("*", "\\*"))
        else:
            out.append(escaped.replace("*", "\\*") if table and "|" in part else f"`{part}`")
    return "".join(out)


def _code(text: str) -> str:
    return _cell(f"`{text}`")


def _paragraphs(doc: str) -> list[str]:
    return [_cell(p, table=False) for p in plain(doc).split("\n\n") if p.strip()]


def reference_markdown(root: type = CellConfig) -> str:
    """The reference page: one section per configuration section, one table row per key."""
    out = ["# Configuration reference", "",
           f"This page is generated from `edge/config.py` by `{COMMAND}`; edit the comments there, not this page.",
           "",
           ("Every key of the cell configuration (the file given to `edge-predict --config`), with its type, its "
            "default and what it does. A key left out takes its default; an unknown key or a value of the wrong "
            "type stops `edge-predict` with an error that names the file and the key. Relative paths are relative "
            "to the configuration file's folder; `shipped:NAME` names a file shipped with the package. "
            "`edge-predict init cell.yaml` writes a starter file with every key below and its default."), ""]
    for sec in sections(root):
        out += [f"## `{sec.path}`", ""]
        for para in _paragraphs(sec.description):
            out += [para, ""]
        out += ["| Key | Type | Default | Description |", "| --- | --- | --- | --- |"]
        for key in sec.keys:
            if key.section is not None:
                out.append(f"| {_code(key.path)} | section | | the section {_code(key.path)} below |")
                continue
            default = _code(yaml_value(key.default))
            fallback = _fallback(key, sec.cls)
            if fallback is not None:
                default += f" (without `config_file`: {_code(fallback)})"
            out.append(f"| {_code(key.path)} | {_cell(type_words(key.tp))} | {default} | "
                       f"{_cell(plain(key.description))} |")
        out.append("")
    return "\n".join(out)


def _comment(text: str, indent: str) -> list[str]:
    text = " ".join(plain(text).replace("`", "").split())
    return textwrap.wrap(text, width=110 - len(indent), initial_indent=indent + "# ",
                         subsequent_indent=indent + "# ", break_on_hyphens=False)


def starter_yaml(root: type = CellConfig, settings: dict[str, tuple[Any, str]] | None = None) -> str:
    """A starter configuration: every section and key with its description as a comment and its default,
    except the keys in ``settings`` (default :data:`STARTER`), written with their value and why."""
    settings = STARTER if settings is None else settings
    out = ["# transfusion-edge cell configuration, written by `edge-predict init`: every key with its default.",
           "# Relative paths are relative to this file's folder; a key left out takes its default.",
           f"# Types and allowed values of every key: {REFERENCE}.", ""]
    unused = set(settings)
    for sec in sections(root):
        depth = sec.path.count(".")
        indent = "  " * depth
        if depth == 0 and out[-1] != "":
            out.append("")
        out += _comment(sec.description.split("\n\n")[0], indent)
        out.append(f"{indent}{sec.path.rsplit('.', 1)[-1]}:")
        for key in sec.keys:
            if key.section is not None:
                continue
            words = key.description
            if typing.get_origin(key.tp) is Literal:
                words += "; one of: " + ", ".join(str(a) for a in typing.get_args(key.tp))
            fallback = _fallback(key, sec.cls)
            if fallback is not None:
                words += f" (null without config_file: {fallback})"
            out += _comment(words, indent + "  ")
            value = key.default
            if key.path in settings:
                value, why = settings[key.path]
                unused.discard(key.path)
                out += _comment(f"Set to {yaml_value(value)} here (default {yaml_value(key.default)}). {why}",
                                indent + "  ")
            out.append(f"{indent}  {key.name}: {yaml_value(value)}")
        # a nested section's own keys follow as its own block, under this one, in sections()' order
    if unused:
        raise KeyError(f"starter settings for unknown keys: {', '.join(sorted(unused))}")
    return "\n".join(out) + "\n"


def write_starter(path: str | Path, force: bool = False) -> int:
    """``edge-predict init PATH``: write the starter configuration; an existing file only with ``force``."""
    path = Path(path)
    if path.exists() and not force:
        log.error("%s exists: not overwritten (--force replaces it)", path)
        return 1
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(starter_yaml())
    log.info("wrote %s: every key with its default, but %s", path,
             ", ".join(f"{k}: {yaml_value(v)}" for k, (v, _) in STARTER.items()))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m edge.config_reference",
                                description="Write the configuration reference page from edge/config.py.")
    p.add_argument("output", nargs="?", default=REFERENCE, help=f"the page to write (default {REFERENCE})")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        text = reference_markdown()
    except MissingDescription as exc:
        log.error("%s", exc)
        return 1
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text(text)
    log.info("wrote %s", args.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
