"""The configuration reference page and the starter configuration, both generated from edge/config.py."""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field

import pytest
import yaml

from edge.config import CellConfig, load_config
from edge.config_reference import (
    COMMAND,
    REFERENCE,
    STARTER,
    MissingDescription,
    main,
    reference_markdown,
    sections,
    starter_yaml,
)
from edge.runtime import cli
from tests.conftest import ROOT


def flat(data: dict, prefix: str = "") -> dict:
    """A nested mapping's leaves by dotted key."""
    out = {}
    for k, v in data.items():
        path = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict) and k != "mapping":  # skeleton.mapping is a value, not a section
            out |= flat(v, path)
        else:
            out[path] = v
    return out


def values(cfg: CellConfig) -> dict:
    return {k: v for k, v in flat(dataclasses.asdict(cfg)).items() if k != "source_file"}


def test_the_committed_reference_is_what_the_command_writes(tmp_path):
    out = tmp_path / "configuration.md"
    assert main([str(out)]) == 0
    assert out.read_text() == reference_markdown()  # deterministic: the same text twice
    committed = (ROOT / REFERENCE).read_text()
    assert committed == out.read_text(), f"{REFERENCE} is not what edge/config.py says now: run `{COMMAND}`"


def test_the_reference_has_every_key_once_and_says_how_it_is_made():
    page = reference_markdown()
    assert COMMAND in page.split("\n## ")[0]
    rows = re.findall(r"^\| `([a-z0-9_.]+)` \|", page, flags=re.MULTILINE)
    assert len(rows) == len(set(rows))
    leaves = {k for k in values(CellConfig())}
    assert leaves <= set(rows), leaves - set(rows)
    assert {"## `source.replay`", "## `predictor.swap_gate`", "## `view`"} <= set(page.splitlines())
    mode = "| `zenoh.mode` | one of `peer`, `client`, `router` or null | `null` (without `config_file`: `peer`) |"
    assert mode in page


@dataclass
class _Described:
    """A section with every key described."""

    # the comment right above
    above: float = 1.0
    beside: str = "a"  # the comment beside


@dataclass
class _Undescribed:
    """A section with a key nobody explained."""

    speed: float = 1.0  # described
    size: int = 3


@dataclass
class _NoDocstring:
    level: int = 0  # described


@dataclass
class _Cell:
    good: _Described = field(default_factory=_Described)
    bad: _Undescribed = field(default_factory=_Undescribed)
    plain: _NoDocstring = field(default_factory=_NoDocstring)


@dataclass
class _GoodCell:
    good: _Described = field(default_factory=_Described)


def test_a_key_or_section_without_a_description_fails_the_generator():
    with pytest.raises(MissingDescription) as info:
        reference_markdown(_Cell)
    msg = str(info.value)
    assert "bad.size" in msg and "_Undescribed.size" in msg and "plain (" in msg, msg
    assert "bad.speed" not in msg and "good" not in msg, msg
    with pytest.raises(MissingDescription):
        starter_yaml(_Cell, settings={})
    (good,) = sections(_GoodCell)
    assert [(k.path, k.description) for k in good.keys] == [("good.above", "the comment right above"),
                                                             ("good.beside", "the comment beside")]


def test_init_writes_every_key_with_its_default_but_the_starters(tmp_path):
    """The starter sets, deliberately, only what :data:`STARTER` lists: source.kind (zenoh, a real cell) and
    recording.folder (beside the file); every other key is written with its typed default."""
    path = tmp_path / "cell.yaml"
    assert cli.main(["init", str(path)]) == 0
    assert set(STARTER) == {"source.kind", "recording.folder"}
    written = flat(yaml.safe_load(path.read_text()))
    defaults = values(CellConfig())
    assert set(written) == set(defaults)  # every key is in the file
    loaded = values(load_config(path))
    changed = {k: v for k, v in loaded.items() if v != defaults[k]}
    assert changed == {k: value for k, (value, _) in STARTER.items()}
    for key, (value, why) in STARTER.items():
        assert value != defaults[key] and why, key  # each is a real change, said in the file
    text = path.read_text()
    assert "# Set to zenoh here (default replay)" in text and "set replay" in text


def test_init_refuses_to_overwrite_unless_forced(tmp_path):
    path = tmp_path / "cell.yaml"
    path.write_text("mine\n")
    assert cli.main(["init", str(path)]) == 1
    assert path.read_text() == "mine\n"
    assert cli.main(["init", str(path), "--force"]) == 0
    assert path.read_text() == starter_yaml()


def test_an_edited_starter_is_read_as_edited(tmp_path):
    path = tmp_path / "cell.yaml"
    assert cli.main(["init", str(path)]) == 0
    text = path.read_text()
    predictor = text.index("\npredictor:\n")
    rate = text.index("\n  rate_hz: ", predictor)
    end = text.index("\n", rate + 1)
    text = text[:rate] + "\n  rate_hz: 4.5" + text[end:]
    path.write_text(text.replace("\n  kind: zenoh\n", "\n  kind: replay\n"))  # the demo, as its comment says
    cfg = load_config(path)
    assert cfg.predictor.rate_hz == 4.5 and cfg.source.kind == "replay"
    assert cfg.view.rate_hz == CellConfig().view.rate_hz
    assert cfg.resolve(cfg.source.replay.path).is_file()


def test_without_a_config_outside_the_checkout_it_says_what_to_run(tmp_path, monkeypatch, caplog):
    monkeypatch.chdir(tmp_path)  # no configs/cell.yaml here
    assert cli.main([]) == 2
    assert "edge-predict --demo" in caplog.text and "edge-predict init" in caplog.text
