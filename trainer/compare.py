"""``trainer compare OLD NEW --data ...``: two checkpoints on the same windows with the same seeds, beside zero
velocity, and a promotion gate.

For every dataset given (a cell's held-out session, the original test set, ...) both models are
evaluated as ``trainer eval`` does (same windows, same seeds ``0..seeds-1``). A metric's difference is a
tie unless it exceeds twice the larger seed-to-seed standard deviation of the two models (the noise of
sampling K hypotheses); otherwise NEW is better or worse on it. The gate refuses NEW when any gated
metric (lower is better) is worse, beyond the seed spread, by more than its tolerance, on any dataset,
and says by how much. Exit status: 0 promote, 1 refuse, 2 a usage or data error.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from .evaluate import evaluate

log = logging.getLogger(__name__)

GATED = ("ADE", "FDE", "ADE-M", "FDE-M")
REPORTED = ("ADE", "FDE", "MMADE", "MMFDE", "ADE-M", "FDE-M", "APD", "coverage@1s", "coverage@2s", "radius@1s",
            "radius@2s")


def parse_requirement(text: str) -> tuple[str, float]:
    """``ADE=1%`` or ``ADE=0.01``: NEW may be worse on ADE by at most this fraction."""
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise ValueError(f"--require takes METRIC=TOLERANCE (e.g. ADE=1%), got {text!r}")
    value = value.strip()
    tol = float(value[:-1]) / 100 if value.endswith("%") else float(value)
    if tol < 0:
        raise ValueError(f"--require {text!r}: the tolerance must not be negative")
    return name.strip(), tol


def compare(old: str, new: str, data: list[str], seeds: int = 3, samples: int = 50,
            requirements: dict[str, float] | None = None, max_windows: int | None = None,
            subjects: list[str] | None = None) -> dict:
    requirements = requirements if requirements is not None else {m: 0.01 for m in GATED}
    result = {"old": old, "new": new, "seeds": seeds, "samples": samples, "requirements": requirements,
              "datasets": {}, "refusals": []}
    for path in data:
        runs = {name: [evaluate(ckpt, path, subjects=subjects, samples=samples, seed=s, progress=False,
                                max_windows=max_windows) for s in range(seeds)]
                for name, ckpt in (("old", old), ("new", new))}
        rows = {}
        keys = [k for k in REPORTED if k in runs["old"][0]["model"] and k in runs["new"][0]["model"]]
        for k in keys + [k for k in requirements if k not in keys and k in runs["old"][0]["model"]]:
            o = np.array([r["model"][k] for r in runs["old"]])
            n = np.array([r["model"][k] for r in runs["new"]])
            spread = 2 * max(o.std(ddof=1) if seeds > 1 else 0.0, n.std(ddof=1) if seeds > 1 else 0.0)
            diff = float(n.mean() - o.mean())
            lower_better = not k.startswith(("APD", "coverage"))
            if abs(diff) <= spread:
                verdict = "tie"
            elif (diff < 0) == lower_better:
                verdict = "better"
            else:
                verdict = "worse"
            rel = diff / o.mean() if o.mean() else 0.0
            rows[k] = {"old": round(float(o.mean()), 4), "new": round(float(n.mean()), 4),
                       "zero_velocity": round(float(runs["old"][0]["baseline"].get(k, float("nan"))), 4),
                       "change": f"{rel * 100:+.2f}%", "seed_spread": round(spread, 4), "verdict": verdict}
            if k in requirements and verdict == "worse" and lower_better and rel > requirements[k]:
                result["refusals"].append(f"{Path(path).name}: {k} worse by {rel * 100:.2f}% ({o.mean():.4f} -> "
                                          f"{n.mean():.4f}; allowed {requirements[k] * 100:.2f}%, seed spread "
                                          f"{spread:.4f})")
        result["datasets"][str(path)] = {"windows": runs["old"][0]["config"]["windows"],
                                         "subjects": runs["old"][0]["config"]["subjects"], "metrics": rows}
    result["verdict"] = "refuse" if result["refusals"] else "promote"
    return result


def markdown(result: dict) -> str:
    lines = []
    for path, d in result["datasets"].items():
        lines += [f"{path}: {d['windows']} windows of {', '.join(d['subjects'])}; {result['seeds']} seeds, "
                  f"K = {result['samples']}", "",
                  "| metric | old | new | change | zero velocity | seed spread | verdict |",
                  "|---|---:|---:|---:|---:|---:|---|"]
        for k, r in d["metrics"].items():
            lines.append(f"| {k} | {r['old']:.4f} | {r['new']:.4f} | {r['change']} | {r['zero_velocity']:.4f} | "
                         f"{r['seed_spread']:.4f} | {r['verdict']} |")
        lines.append("")
    lines.append(f"verdict: {result['verdict'].upper()}" + "".join(f"\n  - {r}" for r in result["refusals"]))
    return "\n".join(lines)


def write_json(result: dict, path: str) -> None:
    Path(path).write_text(json.dumps(result, indent=2) + "\n")
