"""Does a calibration fitted on some people hold on others? The choice of the envelope's motion term and of
how the calibration people are weighed.

    .venv/bin/python -m bench.calibration_transfer [--checkpoint edge/assets/transfusion-cmu.safetensors]
        [--cross-fit runs/fold1/student-shallow/model.safetensors ...] [--data ../shared/data/cmu/clips.npz]
        [--weights 0 0.25 0.5 0.75 1] [--joint-speed 0] [--coverage 0.9 ...] [--leave-one-out] [--json out.json]

Only held-out people (those the checkpoint's training held out, and with ``--cross-fit`` those each fold's
model held out, scored by that model; never the test subjects). Two designs:

- groups (default): the envelope is fitted on one group of people (``--group``, for the shipped models S60)
  and its coverage measured on the others, both ways;
- ``--leave-one-out``: each person in turn is left out, the envelope fitted on all the others (every
  window alike, and every person alike: :func:`edge.model.calibration.person_weights`) and measured on
  that person: how a calibration holds for a person it never saw, the question a new cell asks; and the
  mean radius the left-out person gets (what the coverage costs a planner), each person alike.

for each weight of the motion term (the radius is ``scale x (spread + weight x speed x frames ahead +
floor)``, :mod:`edge.model.calibration`; weight 0 is the spread alone) and each share of the speed that is the
joint's own (``--joint-speed``; 0: every joint the mean joint speed), at 0.5/1/1.5/2 s, and for each level
(``--coverage``, one or several: the same scores serve every level). The rule, at each level: the setting whose
worst coverage error over the horizons is smallest: for groups, the worst of both directions; left out one by
one, the mean over the people of each one's worst (a person of a dozen windows is noisy, and one of them must
not decide).
Zero velocity is scored the same way (a ball around the last observed pose with the same motion term).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from bench.cells import save
from edge.model.calibration import FLOOR_M, Calibration
from edge.model.checkpoint import load_checkpoint
from trainer.calibrate import held_out, stand_in_sampling

ROOT = Path(__file__).resolve().parents[1]

AT = (0.5, 1.0, 1.5, 2.0)


def coverage(score: np.ndarray, fit: np.ndarray, held: np.ndarray, people: np.ndarray | None = None,
             unit: np.ndarray | None = None, level: float = 0.9) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Per future frame: the share of ``held`` windows' joints inside the per-joint scale that
    :meth:`Calibration.fit` fits at ``level`` on the ``fit`` windows (every person alike when ``people`` is given); with
    ``unit`` (``[W, F, J]`` metres, :meth:`HeldOut.units`) also the mean radius on the ``held`` windows."""
    cal = Calibration.fit(score[fit], score[fit], level, FLOOR_M, {}, people=None if people is None else people[fit])
    scale = cal.scale("joint")[None, :, None]
    share = (score[held] <= scale).mean(axis=(0, 2))
    return share if unit is None else (share, (scale * unit[held]).mean(axis=(0, 2)))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=str(ROOT / "edge/assets/transfusion-cmu.safetensors"),
                   help="a model that held people out (the shipped default holds out S08, S16 and S60)")
    p.add_argument("--cross-fit", nargs="*", default=[], metavar="CHECKPOINT",
                   help="the same recipe with other people held out: their people, scored by that model, join")
    p.add_argument("--data", default=str(ROOT.parent / "shared/data/cmu/clips.npz"))
    p.add_argument("--group", nargs="+", default=["S60"], help="held-out people fitted against the rest")
    p.add_argument("--leave-one-out", action="store_true", help="each person against all the others")
    p.add_argument("--weights", type=float, nargs="+", default=[0.0, 0.25, 0.5, 0.75, 1.0])
    p.add_argument("--joint-speed", type=float, nargs="+", default=[0.0],
                   help="shares of each joint's own speed in its motion term to try (with every weight but 0)")
    p.add_argument("--coverage", type=float, nargs="+", default=[0.9],
                   help="the levels fitted and judged, each on its own (0.9, 0.99, 0.999)")
    p.add_argument("--samples", type=int, default=50)
    p.add_argument("--stride", type=int, default=5)
    p.add_argument("--json")
    args = p.parse_args(argv)

    as_checkpoint = stand_in_sampling(load_checkpoint(args.checkpoint))  # the folds sampled as the checkpoint is
    sets = [held_out(c, args.data, samples=args.samples, seed=i, stride=args.stride, batch_windows=16,
                     **({} if i == 0 else as_checkpoint))
            for i, c in enumerate([args.checkpoint, *args.cross_fit])]
    people = np.concatenate([s.people for s in sets])
    names = sorted(set(people.tolist()))
    steps = {t: int(round(t * sets[0].rate)) for t in AT}
    at = {f"{t:g}s": n - 1 for t, n in steps.items() if n <= sets[0].truth.shape[1]}
    cols = list(at.values())
    print(f"{len(people)} windows: {', '.join(f'{s} {int((people == s).sum())}' for s in names)}")
    rows = []
    grid = [(w, j) for w in args.weights for j in (args.joint_speed if w else [0.0])]
    for weight, joint in grid:
        both = [s.scores(FLOOR_M, weight, joint) for s in sets]  # (model, zero velocity) of each set
        metres = [s.units(FLOOR_M, weight, joint) for s in sets] if args.leave_one_out else None
        for k, name in enumerate(("model", "zero velocity")):
            score = np.concatenate([b[k] for b in both])
            unit = np.concatenate([m[k] for m in metres]) if args.leave_one_out else None
            for level in args.coverage:
                setting = {"coverage": level, "weight": weight, "joint_speed": joint, "envelope": name}
                if args.leave_one_out:
                    for balance in ("window", "person"):
                        per, radius = {}, {}
                        for q in names:
                            c, r = coverage(score, people != q, people == q, people if balance == "person" else None,
                                            unit, level)
                            per[q], radius[q] = c[cols], r[cols]
                        rows.append(setting | {
                            "balance": balance,
                            "worst_error": float(max(np.abs(c - level).max() for c in per.values())),
                            "mean_worst_error": float(np.mean([np.abs(c - level).max() for c in per.values()])),
                            "people": {q: dict(zip(at, c.tolist())) for q, c in per.items()},
                            "radius": {q: dict(zip(at, r.tolist())) for q, r in radius.items()},
                            "mean_radius": dict(zip(at, np.mean(list(radius.values()), axis=0).tolist()))})
                else:
                    a = np.isin(people, args.group)
                    if a.all() or not a.any():
                        raise SystemExit(f"--group {args.group} must name some but not all of the people {names}")
                    one = coverage(score, a, ~a, level=level)[cols]
                    two = coverage(score, ~a, a, level=level)[cols]
                    rows.append(setting | {
                        "forward": dict(zip(at, one.tolist())), "backward": dict(zip(at, two.tolist())),
                        "worst_error": float(max(np.abs(one - level).max(), np.abs(two - level).max()))})
    if args.leave_one_out:
        print("\n| level | weight | joint's own speed | envelope | each | " + " | ".join(f"{q} left out" for q in names)
              + " | worst error | mean of each person's worst | mean radius, each person alike (m) |\n|---|---|---|---|"
              + "---|" * (len(names) + 4))
        for r in rows:
            print(f"| {r['coverage']:g} | {r['weight']:g} | {r['joint_speed']:g} | {r['envelope']} | {r['balance']} | "
                  + " | ".join(" / ".join(f"{x:.3f}" for x in r["people"][q].values()) for q in names)
                  + f" | {r['worst_error']:.3f} | {r['mean_worst_error']:.4f} | "
                  + " / ".join(f"{x:.3f}" for x in r["mean_radius"].values()) + " |")
    else:
        rest = sorted(set(names) - set(args.group))
        print(f"\n| level | weight | joint's own speed | envelope | fit {'+'.join(args.group)} -> {'+'.join(rest)} | fit "
              f"{'+'.join(rest)} -> {'+'.join(args.group)} | worst error |\n|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['coverage']:g} | {r['weight']:g} | {r['joint_speed']:g} | {r['envelope']} | "
                  f"{' / '.join(f'{x:.3f}' for x in r['forward'].values())} | "
                  f"{' / '.join(f'{x:.3f}' for x in r['backward'].values())} | {r['worst_error']:.3f} |")
    key = "mean_worst_error" if args.leave_one_out else "worst_error"  # one small person's noise must not decide
    best = []
    for level in args.coverage:
        pick = min((r for r in rows if r["envelope"] == "model" and r["coverage"] == level), key=lambda r: r[key])
        best.append({k: pick[k] for k in ("coverage", "weight", "joint_speed", key)}
                    | ({"balance": pick["balance"]} if args.leave_one_out else {}))
        print(f"at {level:g}, the smallest {key.replace('_', ' ')} of the model's envelope: weight {pick['weight']:g}, "
              f"joint's own speed {pick['joint_speed']:g}"
              + (f", every {pick['balance']} alike" if args.leave_one_out else "") + f" ({pick[key]:.4f})")
    save(args.json, {"checkpoint": args.checkpoint, "cross_fit": args.cross_fit, "windows": len(people),
                     "people": names, "best": best, "rows": rows}, "bench.calibration_transfer", argv)


if __name__ == "__main__":
    main()
