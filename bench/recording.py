"""Recording size per hour per person at the cell's settings, and what each channel costs.

Runs the real ``edge-predict`` on the embedded replay (the shipped clips at 120 Hz, ``--tracks`` people,
predictions at the cell's rate) for ``--seconds``, once with the recording settings of ``--config``
(default: ``configs/cell.yaml``) and once with ``full_predictions: true`` (every prediction as published),
and prints MB per hour per person, split by channel kind, from the MCAP files each run wrote.

    .venv/bin/python -m bench.recording --seconds 60 --json runs/recording.json
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

from bench.cells import EDGE_PREDICT, ROOT, free_port, save


def kind(topic: str) -> str:
    for part in ("skeleton", "filtered", "prediction", "predictor", "rejected", "scene"):
        if f"/{part}" in topic:
            return {"skeleton": "input frames", "filtered": "filtered frames", "prediction": "predictions",
                    "predictor": "status", "rejected": "rejected", "scene": "scene"}[part]
    return "other"


VARIANTS = {  # name -> recording keys over the cell's
    "cell default": {},
    "every 10th prediction as published": {"full_predictions": True, "prediction_every": 10},
    "every prediction as published": {"full_predictions": True, "prediction_every": 1},
}


def run(config: Path, seconds: float, tracks: int, name: str, tmp: Path) -> dict:
    from mcap.reader import make_reader

    import yaml

    rec = tmp / f"rec{list(VARIANTS).index(name)}"
    # the cell's file with its relative paths resolved from its own folder, the people asked for, no live view
    data = yaml.safe_load(config.read_text().replace("../edge/assets/", str(ROOT / "edge" / "assets") + "/")) or {}
    data.setdefault("source", {}).setdefault("replay", {})["tracks"] = tracks
    data["recording"] = {**(data.get("recording") or {}), **VARIANTS[name]}
    data["view"] = {"backend": "none"}
    data["log"] = {"status_line": False}
    data.setdefault("zenoh", {})["listen"] = [f"tcp/127.0.0.1:{free_port()}"]
    overrides = tmp / f"{rec.name}.yaml"
    overrides.write_text(yaml.safe_dump(data))
    subprocess.run([*EDGE_PREDICT, "--config", str(overrides), "--duration", str(seconds),
                    "--recordings", str(rec)], cwd=ROOT, check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    files = sorted(rec.glob("*.mcap"))
    by_kind: dict[str, int] = defaultdict(int)
    messages: dict[str, int] = defaultdict(int)
    for path in files:
        with open(path, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages():
                by_kind[kind(channel.topic)] += len(message.data)
                messages[kind(channel.topic)] += 1
    total = sum(p.stat().st_size for p in files)
    per_hour_person = total / 1e6 * 3600 / seconds / tracks
    raw = sum(by_kind.values())
    return {"file_mb": total / 1e6, "mb_per_hour_per_person": per_hour_person,
            "share_uncompressed": {k: v / raw for k, v in sorted(by_kind.items())}, "messages": dict(messages)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=str(ROOT / "configs" / "cell.yaml"))
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--tracks", type=int, default=1)
    p.add_argument("--json")
    args = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench-recording-"))
    out = {"seconds": args.seconds, "tracks": args.tracks, "variants": {}}
    for name in VARIANTS:
        out["variants"][name] = r = run(Path(args.config), args.seconds, args.tracks, name, tmp)
        print(f"{name}: {r['mb_per_hour_per_person']:.0f} MB per hour per person ({r['file_mb']:.1f} MB in "
              f"{args.seconds:g} s, {args.tracks} people)")
        for k, share in r["share_uncompressed"].items():
            print(f"    {k:16s} {share:6.1%} of the uncompressed bytes, {r['messages'][k]} messages")
    base = out["variants"]["cell default"]["mb_per_hour_per_person"]
    for name, r in out["variants"].items():
        print(f"{r['mb_per_hour_per_person'] / base:6.1f}x  {name}")
    save(args.json, out, "bench.recording", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
