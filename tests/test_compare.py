"""`trainer compare`: the same windows and seeds for both models, ties within the seed spread, and a gate."""

import json

import torch

from edge.model.checkpoint import load_checkpoint, save_checkpoint
from tests.conftest import SAMPLE
from trainer.cli import main


def args(old, new, out, *extra):
    return ["compare", str(old), str(new), "--data", str(SAMPLE), "--seeds", "2", "--samples", "6",
            "--max-windows", "12", "--json", str(out), *extra]


def test_a_model_against_itself_is_a_tie_and_promoted(tiny_checkpoint, tmp_path, capsys):
    assert main(args(tiny_checkpoint, tiny_checkpoint, tmp_path / "same.json")) == 0
    result = json.loads((tmp_path / "same.json").read_text())
    metrics = result["datasets"][str(SAMPLE)]["metrics"]
    assert {r["verdict"] for r in metrics.values()} == {"tie"} and result["verdict"] == "promote"
    assert metrics["ADE"]["zero_velocity"] > 0 and metrics["ADE"]["seed_spread"] > 0
    assert "verdict: PROMOTE" in capsys.readouterr().out


def test_a_worse_model_is_refused_with_how_much_worse(tiny_checkpoint, tmp_path, capsys):
    ckpt = load_checkpoint(tiny_checkpoint)
    gen = torch.Generator().manual_seed(0)
    ckpt.state = {k: v + 0.5 * torch.randn(v.shape, generator=gen) if v.dtype.is_floating_point else v
                  for k, v in ckpt.state.items()}  # a broken fine-tune
    worse = tmp_path / "worse.safetensors"
    save_checkpoint(worse, ckpt)
    assert main(args(tiny_checkpoint, worse, tmp_path / "worse.json")) == 1
    result = json.loads((tmp_path / "worse.json").read_text())
    assert result["verdict"] == "refuse" and any("ADE worse by" in r for r in result["refusals"])
    out = capsys.readouterr().out
    assert "verdict: REFUSE" in out and "allowed 1.00%" in out
    # a tolerance loose enough lets it through; a malformed one is a usage error
    assert main(args(tiny_checkpoint, worse, tmp_path / "loose.json", "--require", "ADE=1000%")) == 0
    assert main(args(tiny_checkpoint, worse, tmp_path / "bad.json", "--require", "ADE")) == 2
