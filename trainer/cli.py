"""``trainer``: train, evaluate, distill and import data for TransFusion."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from edge.files import path_argument  # shipped:NAME (edge.files.SHIPPED) or a path; pure Python like the next
from edge.model.sampling import BACKENDS, PRECISIONS  # pure Python: the parser imports no torch

log = logging.getLogger("trainer")


def _setup_logging(level: str) -> None:
    logging.basicConfig(level=getattr(logging, level.upper()), format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        stream=sys.stderr)


def cmd_train(args) -> int:
    from .config import load_train_config
    from .train import train

    cfg = load_train_config(args.config)
    if args.out:
        cfg.run.out = args.out
    if args.iterations:
        cfg.optim.iterations = args.iterations
    if args.minutes is not None:
        cfg.optim.time_budget_minutes = args.minutes
    path = train(cfg, resume=not args.no_resume)
    log.info("checkpoint: %s", path)
    return 0


def cmd_eval(args) -> int:
    import torch

    from .evaluate import evaluate, markdown_table

    if args.threads:
        torch.set_num_threads(args.threads)
    result = evaluate(args.checkpoint, args.data, args.meta, args.subjects, samples=args.samples, seed=args.seed,
                      batch_windows=args.batch_windows, multimodal_threshold=args.multimodal_threshold,
                      progress=not args.no_progress, max_windows=args.max_windows, spread=args.spread,
                      stream=args.stream, ddim_steps=args.ddim_steps, sampler=args.sampler, guidance_scale=args.guidance_scale, precision=args.precision,
                      backend=args.backend,
                      temperature=args.temperature, anchor_frames=args.anchor_frames,
                      keep_bones=None if args.keep_bones is None else args.keep_bones == "on",
                      guidance=None if args.guidance is None else args.guidance == "on",
                      example_hypotheses=args.plot_hypotheses if args.plots else 0)
    if args.plots:
        from .plots import write_plots

        write_plots(result, args.plots)
    result.pop("example", None)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    print(markdown_table(result))
    return 0


def cmd_compare(args) -> int:
    import torch

    from .compare import compare, markdown, parse_requirement, write_json

    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        requirements = dict(parse_requirement(r) for r in args.require) if args.require else None
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    result = compare(args.old, args.new, args.data, seeds=args.seeds, samples=args.samples,
                     requirements=requirements, max_windows=args.max_windows, subjects=args.subjects)
    if args.json:
        write_json(result, args.json)
    print(markdown(result))
    return 0 if result["verdict"] == "promote" else 1


def cmd_calibrate(args) -> int:
    import torch

    from .calibrate import calibrate

    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        calibrate(args.checkpoint, args.data, args.out, args.meta, args.subjects, samples=args.samples,
                  seed=args.seed, coverage=args.coverage, stride=args.stride, max_windows=args.max_windows,
                  cross_fit=args.cross_fit or (), balance=args.balance,
                  **({} if args.speed_weight is None else {"speed_weight": args.speed_weight}),
                  **({} if args.joint_speed is None else {"joint_speed": args.joint_speed}))
    except ValueError as exc:  # a bad setting or a cross-fit model that does not fit (DatasetError is one too)
        log.error("%s", exc)
        return 2
    return 0


def cmd_import_bvh(args) -> int:
    from .data.bvh.folder import import_bvh_folder

    import_bvh_folder(args.folder, args.out, rate=args.rate, subject=args.subject)
    return 0


def cmd_subset(args) -> int:
    from .data.dataset import subset_dataset

    result = subset_dataset(args.data, args.out, args.clips, args.meta)
    log.info("wrote %s: %d subjects, %d clips", args.out, result["subjects"], result["clips"])
    return 0


def cmd_distill(args) -> int:
    from .distill import distill_main

    return distill_main(args)


def cmd_import_recordings(args) -> int:
    from .data.recordings import import_recordings

    report = import_recordings(args.paths, args.out, min_seconds=args.min_seconds, validation=args.validation,
                               test=args.test, max_speed=args.max_speed, config=args.config)
    if args.report:
        Path(args.report).write_text(json.dumps(report, indent=2) + "\n")
    return 0


def _train_arguments(p: argparse.ArgumentParser) -> None:
    """``trainer train``: the configuration and what overrides it."""
    p.add_argument("--config", required=True)
    p.add_argument("--out", help="output folder (overrides run.out)")
    p.add_argument("--iterations", type=int, help="override optim.iterations")
    p.add_argument("--minutes", type=float, help="override optim.time_budget_minutes")
    p.add_argument("--no-resume", action="store_true", help="start afresh even if OUT/state.pt exists")


def _eval_arguments(p: argparse.ArgumentParser) -> None:
    """``trainer eval``: the checkpoint, the data, the sampling and what is written."""
    p.add_argument("--checkpoint", required=True, type=path_argument, help="a file or a shipped model "
                   "(shipped:transfusion-cmu)")
    p.add_argument("--data", required=True, help="dataset .npz (positions_3d layout)")
    p.add_argument("--meta", help="metadata JSON (default: meta.json beside the npz)")
    p.add_argument("--subjects", nargs="+", help="default: the metadata's test subjects (all if none); "
                   "'validation': the clips the checkpoint's training held out")
    p.add_argument("--samples", type=int, default=50, help="hypotheses K per window")
    p.add_argument("--ddim-steps", type=int, help="default: the checkpoint's")
    p.add_argument("--sampler", choices=["ddim", "dpmsolver"])
    p.add_argument("--guidance", choices=["on", "off"], help="noisy-observation guidance (default: checkpoint's)")
    p.add_argument("--guidance-scale", type=float, help="classifier-free guidance scale (1.0: the paper)")
    p.add_argument("--temperature", type=float, help="scale of the initial noise (default: checkpoint's; 1.0: the paper)")
    p.add_argument("--precision", choices=PRECISIONS)
    p.add_argument("--backend", choices=BACKENDS, help="where the network runs (default torch; auto: the faster "
                   "here)")
    p.add_argument("--anchor-frames", type=int, help="frames over which a hypothesis's start is pulled onto the "
                   "current pose and velocity (0: off; default: the predictor's)")
    p.add_argument("--keep-bones", choices=["on", "off"], help="hypotheses keep the observed bone lengths")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--multimodal-threshold", type=float, default=0.5)
    p.add_argument("--batch-windows", type=int, default=4)
    p.add_argument("--max-windows", type=int, help="evaluate only the first N windows (quick looks)")
    p.add_argument("--spread", action="store_true", help="with --max-windows: N windows evenly spaced over all "
                   "of them (every subject and clip in proportion), not the first N")
    p.add_argument("--stream", action="store_true", help="score what a cell publishes: the windows in order through "
                   "the edge's envelope, its online recalibration and safety net learning as it goes (needs a "
                   "calibrated checkpoint)")
    p.add_argument("--threads", type=int)
    p.add_argument("--json", help="write every metric and the configuration used here")
    p.add_argument("--plots", metavar="DIR", help="write PNG figures here (needs matplotlib: the 'plots' extra)")
    p.add_argument("--plot-hypotheses", type=int, default=5, help="hypotheses drawn in the example window")
    p.add_argument("--no-progress", action="store_true")


def _compare_arguments(p: argparse.ArgumentParser) -> None:
    """``trainer compare``: the two checkpoints, the data, the seeds and the promotion gate."""
    p.add_argument("old", type=path_argument, help="a file or a shipped model (shipped:transfusion-cmu)")
    p.add_argument("new", type=path_argument)
    p.add_argument("--data", nargs="+", required=True, help="datasets (each scored on its test split)")
    p.add_argument("--subjects", nargs="+", help="instead of each dataset's test split")
    p.add_argument("--seeds", type=int, default=3, help="seeds per model; differences within their spread are ties")
    p.add_argument("--samples", type=int, default=50)
    p.add_argument("--require", nargs="+", help="METRIC=TOLERANCE the new model may be worse by (default "
                   "ADE=1%% FDE=1%% ADE-M=1%% FDE-M=1%%)")
    p.add_argument("--max-windows", type=int)
    p.add_argument("--threads", type=int)
    p.add_argument("--json")


def _calibrate_arguments(p: argparse.ArgumentParser) -> None:
    """``trainer calibrate``: the checkpoint, the held-out data and the envelope's settings."""
    p.add_argument("--checkpoint", required=True, type=path_argument, help="a file or a shipped model "
                   "(shipped:transfusion-cmu)")
    p.add_argument("--data", required=True, help="dataset .npz (positions_3d layout)")
    p.add_argument("--meta")
    p.add_argument("--subjects", nargs="+", help="default: validation (the clips the checkpoint's training held out)")
    p.add_argument("--out", help="write the calibrated checkpoint here (default: in place)")
    p.add_argument("--samples", type=int, default=50, help="hypotheses per window, as the edge will publish")
    p.add_argument("--coverage", type=float, nargs="+", default=[0.9, 0.99, 0.999],
                   help="the levels to fit, the first the checkpoint's own (default edge.model.calibration.LEVELS)")
    p.add_argument("--stride", type=int, default=5, help="a calibration window every N frames")
    p.add_argument("--max-windows", type=int)
    p.add_argument("--speed-weight", type=float,
                   help="the radius's motion term: this x the observed speed x the time ahead (0: the spread "
                        "alone; default edge.model.calibration.SPEED_WEIGHT, 1.0)")
    p.add_argument("--joint-speed", type=float,
                   help="the share of the motion term from each joint's own speed, 0-1 (0: the mean joint speed for "
                        "every joint; default edge.model.calibration.JOINT_SPEED)")
    p.add_argument("--cross-fit", nargs="+", metavar="CHECKPOINT", type=path_argument,
                   help="the same recipe trained with other people held out: each is scored on its own held-out "
                        "clips and pooled with the checkpoint's (more held-out people than one training leaves)")
    p.add_argument("--balance", choices=["window", "person"], nargs="+", default=["window"],
                   help="every calibration window weighs alike (default), or every person: one for every level, or "
                        "one per --coverage level")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int)


def _import_bvh_arguments(p: argparse.ArgumentParser) -> None:
    """``trainer import-bvh``: the folder, the npz and the output rate."""
    p.add_argument("folder")
    p.add_argument("--out", required=True)
    p.add_argument("--rate", type=float, default=50.0)
    p.add_argument("--subject", help="subject name for every clip (default: from the file names)")


def _import_recordings_arguments(p: argparse.ArgumentParser) -> None:
    """``trainer import-recordings``: the recordings, the npz, the split and the cleaning."""
    p.add_argument("paths", nargs="+", help="MCAP files or folders (searched recursively)")
    p.add_argument("--out", required=True)
    p.add_argument("--validation", nargs="+", help="sessions (name patterns) for validation (default: the one "
                   "before the last, with three or more sessions)")
    p.add_argument("--test", nargs="+", help="sessions (name patterns) for test (default: the last, with two or more)")
    p.add_argument("--min-seconds", type=float, default=2.5)
    p.add_argument("--max-speed", type=float, default=12.0, help="m/s: faster implied joint motion is cut out")
    p.add_argument("--report", help="write the data-quality report here (JSON)")
    p.add_argument("--config", help="a cell YAML: decode the recorded input frames with its skeleton section (a "
                   "corrected preset, units or transform) and filter them afresh, instead of the recorded filtered "
                   "frames")


def _subset_arguments(p: argparse.ArgumentParser) -> None:
    """``trainer subset``: the dataset, the clips and the npz."""
    p.add_argument("data")
    p.add_argument("--clips", nargs="+", required=True, help="SUBJECT/CLIP or SUBJECT")
    p.add_argument("--meta")
    p.add_argument("--out", required=True)


def _distill_arguments(p: argparse.ArgumentParser) -> None:
    """``trainer distill``: the configuration and what overrides it."""
    p.add_argument("--config", required=True)
    p.add_argument("--teacher", type=path_argument, help="override teacher (a path from the current directory, "
                   "or shipped:transfusion-cmu-teacher)")
    p.add_argument("--out", help="override out")
    p.add_argument("--minutes", type=float,
                   help="override time_budget_minutes (a slower machine keeps the recipe's iterations)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="trainer", description=__doc__)
    p.add_argument("--log-level", default="info")
    p.add_argument("--nice", type=int, default=0,
                   help="lower this process's priority by N first (edge-predict's swap gate runs compare beside it)")
    sub = p.add_subparsers(dest="command", required=True)
    for name, func, arguments, about in (
        ("train", cmd_train, _train_arguments, "train TransFusion from a YAML configuration"),
        ("eval", cmd_eval, _eval_arguments, "evaluate a checkpoint with the paper's protocol"),
        ("compare", cmd_compare, _compare_arguments,
         "two checkpoints on the same windows and seeds, with a promotion gate"),
        ("calibrate", cmd_calibrate, _calibrate_arguments,
         "fit the conformal envelope on held-out windows, store it in the checkpoint"),
        ("import-bvh", cmd_import_bvh, _import_bvh_arguments, "convert a folder of CMU BVH files into the npz layout"),
        ("import-recordings", cmd_import_recordings, _import_recordings_arguments,
         "turn edge MCAP recordings into the npz layout for retraining"),
        ("subset", cmd_subset, _subset_arguments, "copy some clips of a dataset into a new npz (+ .meta.json)"),
        ("distill", cmd_distill, _distill_arguments, "distill a many-step sampler into a few-step student checkpoint"),
    ):
        c = sub.add_parser(name, help=about)
        arguments(c)
        c.set_defaults(func=func)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _setup_logging(args.log_level)
    if args.nice:
        try:
            os.nice(args.nice)
        except OSError as exc:  # not allowed here (a negative N without the right): say so and go on
            log.warning("--nice %d: %s", args.nice, exc)
    from edge.model.checkpoint import CheckpointError
    from edge.typedconfig import ConfigError

    from .data.dataset import DatasetError

    try:
        return args.func(args)
    except (ConfigError, CheckpointError, DatasetError) as exc:
        log.error("%s", exc)
        return 2


if __name__ == "__main__":
    sys.exit(main())
