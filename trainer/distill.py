"""``trainer distill --config FILE.yaml``: distil a many-step sampler into a one-step student.

Knowledge distillation of the deterministic sampler (Luhman & Luhman 2021): the teacher's DDIM
(eta = 0) maps a noise sample ``z`` and an observation to a future; the student, the same network
initialised from the teacher, learns that map in one call (``x0`` = student(z at the last step, cond)).
Pairs are generated once (``pairs.pt`` in the output folder, with a digest of the teacher file and the
settings they depend on) and reused by a rerun while that digest is unchanged. The result is an
ordinary checkpoint whose recorded sampling is DDIM with one step, so the edge loads it like any other.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from edge.files import atomic_write
from edge.model.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from edge.model.diffusion import Guidance, NoiseSchedule, denoise, make_scheduler, split_prediction
from edge.model.network import TransFusion
from edge.model.sampling import RecordedSampling
from edge.typedconfig import ConfigError, ConfigFile, load_yaml, require

from .data.dataset import MotionDataset, WindowSampler, augment, load_dataset
from .loop import Loop, Step
from .optim import EMA, learning_rate, pick_device
from .train import BatchMaker

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TeacherSampling(RecordedSampling):
    """How the teacher samples the pairs: the student learns the map from ``z`` to the teacher's future
    started from ``temperature * z``. Guidance off and ``eta`` 0 keep that map deterministic (the Eq. 11
    replacement and ``eta`` draw fresh noise at every step)."""

    ddim_steps: int = 20
    guidance: bool = False


@dataclass
class DistillConfig(ConfigFile):
    teacher: str = "runs/cmu/model.safetensors"
    data: str = "../shared/data/cmu/clips.npz"  # relative to this file
    meta: str | None = None
    train_subjects: list[str] | None = None
    # more datasets whose training subjects (their metadata's train split) the pairs are also drawn from, at
    # the teacher's rate and joints: a fine-tuned teacher is distilled on what it was trained on, e.g. the
    # original dataset plus the cell's recordings (relative to this file)
    extra_data: list[str] = field(default_factory=list)
    teacher_sampling: TeacherSampling = field(default_factory=TeacherSampling)
    windows: int = 8192  # distinct training windows ...
    noises_per_window: int = 8  # ... each with this many noise samples -> pairs
    generate_batch: int = 512
    batch_size: int = 64
    iterations: int = 10000
    time_budget_minutes: float | None = None
    # a shallower student (fewer SE-Transformer blocks, cheaper on the edge): None keeps the teacher's depth.
    # It starts from ``student_init``'s outer blocks (default: the teacher), long skips paired as they were.
    student_depth: int | None = None
    student_init: str | None = None  # a checkpoint of the teacher's width (e.g. the full-depth student)
    lr: float = 1e-4
    ema: float = 0.995
    out: str = "runs/student"  # relative to the current directory
    seed: int = 0
    log_every: int = 100
    validate_every: int = 1000
    checkpoint_every: int = 1000
    threads: int | None = None
    device: Literal["auto", "cpu", "cuda"] = "auto"  # auto: CUDA if torch sees a GPU

    def __post_init__(self):
        require(self.windows > 0, "windows", "must be positive")
        require(self.noises_per_window > 0, "noises_per_window", "must be positive")
        require(self.iterations > 0, "iterations", "must be positive")
        require(self.student_depth is None or (isinstance(self.student_depth, int) and self.student_depth > 0),
                "student_depth", "must be a positive integer or null")


def _pairs_key(cfg: DistillConfig, teacher_path: Path) -> str:
    """A digest of everything the pairs depend on: ``pairs.pt`` is reused only while it is unchanged."""
    what = {"teacher": hashlib.sha256(teacher_path.read_bytes()).hexdigest(), "data": str(cfg.resolve(cfg.data)),
            "meta": cfg.meta and str(cfg.resolve(cfg.meta)), "train_subjects": cfg.train_subjects,
            "extra_data": [str(cfg.resolve(p)) for p in cfg.extra_data],
            "teacher_sampling": asdict(cfg.teacher_sampling), "windows": cfg.windows,
            "noises_per_window": cfg.noises_per_window, "generate_batch": cfg.generate_batch, "seed": cfg.seed,
            "without_teacher_validation_clips": True}
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()


@torch.no_grad()
def generate_pairs(cfg: DistillConfig, teacher: Checkpoint, out: Path, key: str = "",
                   device: torch.device | None = None) -> dict[str, torch.Tensor]:
    """(observation DCT per window, noise, teacher's clean sample) in the teacher's normalised DCT space, on the
    CPU; the teacher runs on ``device``. Reused from ``out/pairs.pt`` when it was made with the same ``key``."""
    path = out / "pairs.pt"
    if path.exists():
        pairs = torch.load(path, weights_only=True)
        if pairs.get("key") == key:
            log.info("reusing %d teacher pairs from %s", len(pairs["z"]), path)
            return pairs
        log.warning("%s was made with other settings (teacher, data, teacher_sampling, ...): making it afresh", path)
    device = device or torch.device("cpu")
    mcfg = teacher.model
    data = load_dataset(cfg.resolve(cfg.data), cfg.resolve(cfg.meta) if cfg.meta else None, rate=teacher.rate,
                        joints=list(teacher.skeleton.joint_names))
    subjects = data.subjects(cfg.train_subjects or teacher.info.get("train_subjects") or "train")
    for i, extra in enumerate(cfg.extra_data):
        other = load_dataset(cfg.resolve(extra), rate=teacher.rate, joints=list(teacher.skeleton.joint_names))
        names = other.subjects("train")
        clash = sorted(set(names) & set(data.clips))
        if clash:
            raise ConfigError(cfg.source_file, f"extra_data[{i}]", f"{extra}: subjects {clash} are also in {cfg.data}")
        data = MotionDataset(data.clips | {s: other.clips[s] for s in names}, data.skeleton, data.rate, data.split,
                             data.source)
        subjects = subjects + names
    # kept out: they validate, tune and calibrate (a fine-tuned teacher's own, and its base's it kept out of its mix)
    held = list(teacher.info.get("validation_clips") or []) + list(teacher.info.get("mix_validation_clips") or [])
    data = data.without(held)
    subjects = [s for s in subjects if s in data.clips]
    sampler = WindowSampler(data, subjects, mcfg.frames)
    log.info("teacher pairs from %d clips of %s (%d validation clips of the teacher left out)",
             len(data.sequences(subjects)), ", ".join(subjects), len(held))
    rng = np.random.default_rng(cfg.seed)
    maker = BatchMaker(mcfg, teacher.coordinates, teacher.normalisation, teacher.heading, teacher.skeleton,
                       teacher.target, teacher.condition_normalisation, teacher.bone_lengths)
    windows = augment(sampler.sample(cfg.windows, rng), data.skeleton, rng)
    _, obs = maker(windows)  # [W, L, D] the condition
    known = maker.known(windows)
    net = teacher.build().to(device)
    ts = cfg.teacher_sampling
    guidance = Guidance(maker.codec.to(device), mcfg.observed) if ts.guidance else None
    teacher_scheduler = make_scheduler(ts.sampler, NoiseSchedule(mcfg.diffusion_steps, mcfg.schedule), mcfg.prediction,
                                       eta=ts.eta)
    gen = torch.Generator().manual_seed(cfg.seed)  # on the CPU: the same pairs whatever the device
    k = cfg.noises_per_window
    per_batch = max(1, cfg.generate_batch // k)
    zs, x0s = [], []
    t0 = time.perf_counter()
    from tqdm import tqdm

    for start in tqdm(range(0, len(obs), per_batch), desc="teacher", unit="batch", mininterval=10):
        o = obs[start:start + per_batch].to(device)
        z = torch.randn((len(o) * k, mcfg.dct_rows, mcfg.features), generator=gen)
        # the teacher's sampler, started from our own z so that the pair is known
        x = denoise(net, teacher_scheduler, o, k, ts.ddim_steps, gen, noise=z.to(device),
                    known=known[start:start + per_batch].to(device), guidance=guidance,
                    guidance_scale=ts.guidance_scale, temperature=ts.temperature)
        zs.append(z)
        x0s.append(x.reshape(z.shape).cpu())
    pairs = {"obs": obs, "z": torch.cat(zs), "x0": torch.cat(x0s), "k": torch.tensor(k), "key": key}
    log.info("generated %d pairs in %.1f min", len(pairs["z"]), (time.perf_counter() - t0) / 60)
    atomic_write(path, lambda fh: torch.save(pairs, fh))
    return pairs


def distill(cfg: DistillConfig) -> Path:
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = pick_device(cfg.device, cfg.source_file)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    teacher_path = cfg.resolve(cfg.teacher)
    teacher = load_checkpoint(teacher_path)
    pairs = generate_pairs(cfg, teacher, out, _pairs_key(cfg, teacher_path), device)
    init = load_checkpoint(cfg.resolve(cfg.student_init)) if cfg.student_init else teacher
    if init.model.width != teacher.model.width or init.model.features != teacher.model.features:
        raise ConfigError(cfg.source_file, "student_init",
                          f"student_init {cfg.student_init}: width/features differ from the teacher's")
    depth = cfg.student_depth or init.model.depth
    if depth > init.model.depth:
        raise ConfigError(cfg.source_file, "student_depth",
                          f"student_depth {depth} is deeper than the {init.model.depth} blocks it starts from")
    scfg = replace(teacher.model, prediction="x0", dropout=0.0, depth=depth)
    student = TransFusion(scfg)
    student.load_state_dict(outer_blocks(init.state, init.model.depth, depth))
    student.to(device)
    ema = EMA(student)
    opt = torch.optim.Adam(student.parameters(), lr=cfg.lr)
    schedule = NoiseSchedule(scfg.diffusion_steps, scfg.schedule)
    t_last = schedule.steps - 1
    k = int(pairs["k"])
    n = len(pairs["z"])
    held = max(n // 50, 1)  # the last pairs are for validation
    gen = torch.Generator().manual_seed(cfg.seed)
    log_file = open(out / "distill_log.jsonl", "a")
    loop = Loop(cfg.iterations, cfg.log_every, cfg.validate_every, cfg.checkpoint_every, log, log_file,
                budget_minutes=cfg.time_budget_minutes or None, budget_note=": the student is saved as it is")

    def val_loss() -> float:
        with torch.no_grad():
            idx = torch.arange(n - held, n)
            return float(_loss(ema.model, pairs, idx, k, t_last, schedule).item())

    def save(it: int, elapsed: float) -> None:
        info = dict(teacher.info)
        info.update({"distilled_by": "trainer distill", "teacher": str(cfg.teacher),
                     "teacher_sampling": asdict(cfg.teacher_sampling), "distill_iterations": it,
                     "distill_pairs": n, "student_init": cfg.student_init, "sampling": asdict(RecordedSampling(ddim_steps=1))})
        save_checkpoint(out / "model.safetensors", Checkpoint(scfg, teacher.skeleton, teacher.rate, teacher.coordinates,
                                                              teacher.normalisation, ema.model.state_dict(), info,
                                                              teacher.heading, teacher.target,
                                                              teacher.condition_normalisation,
                                                              teacher.bone_lengths))

    log.info("distilling %s into a one-step student: %d pairs, %d iterations", cfg.teacher, n, cfg.iterations)
    log_file.write(json.dumps({"iteration": 0, "val_loss": val_loss()}) + "\n")
    batch_loss = lambda it: _loss(student, pairs, torch.randint(0, n - held, (cfg.batch_size,), generator=gen), k,
                                  t_last, schedule)
    step = Step(student, opt, ema, batch_loss, lambda it: learning_rate(cfg.lr, it, cfg.iterations, "cosine"),
                lambda it: cfg.ema, 1.0)
    loop.run(step, save, val_loss)
    log_file.close()
    return out / "model.safetensors"


def outer_blocks(state: dict, depth: int, keep: int) -> dict:
    """A ``depth``-block state dict cut to ``keep`` blocks: the first ``keep // 2`` and the last ``keep // 2``
    (and the middle one for an odd ``keep``), each long skip still joining the same two blocks' streams."""
    half, kept_half = depth // 2, keep // 2
    blocks = list(range(kept_half)) + ([depth // 2] if keep % 2 else []) + list(range(depth - kept_half, depth))
    skips = {j + half - kept_half: j for j in range(kept_half)}  # teacher's long skip -> the student's
    out = {}
    for name, value in state.items():
        parts = name.split(".")
        if parts[0] == "blocks":
            if int(parts[1]) not in blocks:
                continue
            parts[1] = str(blocks.index(int(parts[1])))
        elif parts[0] == "long_skips":
            if int(parts[1]) not in skips:
                continue
            parts[1] = str(skips[int(parts[1])])
        out[".".join(parts)] = value
    return out


def _loss(net, pairs, idx, k: int, t_last: int, schedule: NoiseSchedule) -> torch.Tensor:
    """The student's one call from the noise ``z`` to the teacher's sample; the pairs (on the CPU) are moved to
    the network's device."""
    device = next(net.parameters()).device
    z, target, obs = (x.to(device) for x in (pairs["z"][idx], pairs["x0"][idx], pairs["obs"][idx // k]))
    t = torch.full((len(idx),), t_last, device=device)
    out = net(z, t, observed_dct=obs)
    x0, _ = split_prediction(out, z, schedule.level(t), "x0")
    return torch.nn.functional.mse_loss(x0, target)


def distill_main(args) -> int:
    cfg = load_yaml(args.config, DistillConfig)
    if getattr(args, "teacher", None):
        cfg.teacher = str(Path(args.teacher).resolve())
    if getattr(args, "out", None):
        cfg.out = args.out
    if getattr(args, "minutes", None) is not None:
        cfg.time_budget_minutes = args.minutes
    path = distill(cfg)
    log.info("student checkpoint: %s", path)
    return 0
