"""``trainer distill --config FILE.yaml``: distil a many-step sampler into a one-step student.

Knowledge distillation of the deterministic sampler (Luhman & Luhman 2021): the teacher's DDIM
(eta = 0) maps a noise sample ``z`` and an observation to a future; the student, the same network
initialised from the teacher, learns that map in one call (``x0`` = student(z at the last step, cond)).
Pairs are generated once (``pairs.pt`` in the output folder) and reused on resume. The result is an
ordinary checkpoint whose recorded sampling is DDIM with one step, so the edge loads it like any other.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from edge.model.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from edge.model.diffusion import Guidance, NoiseSchedule, make_sampler, split_prediction
from edge.model.network import TransFusion
from edge.typedconfig import load_yaml, require

from .data.dataset import WindowSampler, augment, load_dataset
from .train import BatchMaker

log = logging.getLogger(__name__)


@dataclass
class TeacherSampling:
    sampler: str = "ddim"
    ddim_steps: int = 20
    guidance: bool = False  # the Eq. 11 replacement draws fresh noise each step: off keeps the map deterministic
    guidance_scale: float = 1.0
    temperature: float = 1.0  # the teacher starts from temperature * z; the student learns z -> that future


@dataclass
class DistillConfig:
    teacher: str = "runs/cmu/model.safetensors"
    data: str = "../shared/data/cmu/clips.npz"  # relative to this file
    meta: str | None = None
    train_subjects: list[str] | None = None
    teacher_sampling: TeacherSampling = field(default_factory=TeacherSampling)
    windows: int = 8192  # distinct training windows ...
    noises_per_window: int = 8  # ... each with this many noise samples -> pairs
    generate_batch: int = 512
    batch_size: int = 64
    iterations: int = 10000
    time_budget_minutes: float | None = None
    lr: float = 1e-4
    ema: float = 0.995
    out: str = "runs/student"  # relative to the current directory
    seed: int = 0
    log_every: int = 100
    validate_every: int = 1000
    checkpoint_every: int = 1000
    threads: int | None = None
    source: str = field(default="", init=False)

    def __post_init__(self):
        require(self.windows > 0, "windows", "must be positive")
        require(self.noises_per_window > 0, "noises_per_window", "must be positive")
        require(self.iterations > 0, "iterations", "must be positive")

    def resolve(self, path: str) -> Path:
        p = Path(path)
        return p if p.is_absolute() or not self.source else Path(self.source).parent / p


@torch.no_grad()
def generate_pairs(cfg: DistillConfig, teacher: Checkpoint, out: Path) -> dict[str, torch.Tensor]:
    """(observation DCT per window, noise, teacher's clean sample) in the teacher's normalised DCT space."""
    path = out / "pairs.pt"
    if path.exists():
        pairs = torch.load(path, weights_only=True)
        log.info("reusing %d teacher pairs from %s", len(pairs["z"]), path)
        return pairs
    mcfg = teacher.model
    data = load_dataset(cfg.resolve(cfg.data), cfg.resolve(cfg.meta) if cfg.meta else None, rate=teacher.rate,
                        joints=list(teacher.skeleton.joint_names))
    subjects = data.subjects(cfg.train_subjects or teacher.info.get("train_subjects") or "train")
    sampler = WindowSampler(data, subjects, mcfg.frames)
    rng = np.random.default_rng(cfg.seed)
    maker = BatchMaker(mcfg, teacher.coordinates, teacher.normalisation, teacher.heading, teacher.skeleton,
                       teacher.target, teacher.condition_normalisation)
    windows = augment(sampler.sample(cfg.windows, rng), data.skeleton, rng)
    _, obs = maker(windows)  # [W, L, D] the condition
    known = maker.known(windows)
    net = teacher.build()
    ts = cfg.teacher_sampling
    guidance = Guidance(maker.codec, mcfg.observed) if ts.guidance else None
    teacher_sampler = make_sampler(ts.sampler, NoiseSchedule(mcfg.diffusion_steps, mcfg.schedule), mcfg.prediction,
                                   ts.ddim_steps, guidance, ts.guidance_scale)
    gen = torch.Generator().manual_seed(cfg.seed)
    k = cfg.noises_per_window
    per_batch = max(1, cfg.generate_batch // k)
    zs, x0s = [], []
    t0 = time.perf_counter()
    from tqdm import tqdm

    for start in tqdm(range(0, len(obs), per_batch), desc="teacher", unit="batch", mininterval=10):
        o = obs[start:start + per_batch]
        kn = known[start:start + per_batch]
        z = torch.randn((len(o) * k, mcfg.dct_rows, mcfg.features), generator=gen)
        # the teacher's sampler, started from our own z so that the pair is known
        x = teacher_sampler.run(net, ts.temperature * z, teacher_sampler.timesteps(),
                                net.embed_observation(o).repeat_interleave(k, 0), None if ts.guidance_scale == 1
                                else net.embed_observation(o, torch.zeros(len(o))).repeat_interleave(k, 0),
                                kn.repeat_interleave(k, 0), gen)
        zs.append(z)
        x0s.append(x)
    pairs = {"obs": obs, "z": torch.cat(zs), "x0": torch.cat(x0s), "k": torch.tensor(k)}
    log.info("generated %d pairs in %.1f min", len(pairs["z"]), (time.perf_counter() - t0) / 60)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(pairs, tmp)
    tmp.replace(path)
    return pairs


def distill(cfg: DistillConfig) -> Path:
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    teacher = load_checkpoint(cfg.resolve(cfg.teacher))
    pairs = generate_pairs(cfg, teacher, out)
    scfg = replace(teacher.model, prediction="x0", dropout=0.0)
    student = TransFusion(scfg)
    student.load_state_dict(teacher.state)
    ema = copy.deepcopy(student).eval()
    opt = torch.optim.Adam(student.parameters(), lr=cfg.lr)
    schedule = NoiseSchedule(scfg.diffusion_steps, scfg.schedule)
    t_last = schedule.steps - 1
    k = int(pairs["k"])
    n = len(pairs["z"])
    held = max(n // 50, 1)  # the last pairs are for validation
    gen = torch.Generator().manual_seed(cfg.seed)
    log_file = open(out / "distill_log.jsonl", "a")
    t0 = time.perf_counter()

    def val_loss(net) -> float:
        with torch.no_grad():
            idx = torch.arange(n - held, n)
            return float(_loss(net, pairs, idx, k, t_last, schedule).item())

    def save(it: int) -> Path:
        info = dict(teacher.info)
        info.update({"distilled_by": "trainer distill", "teacher": str(cfg.teacher),
                     "teacher_sampling": asdict(cfg.teacher_sampling), "distill_iterations": it,
                     "distill_pairs": n, "sampling": {"sampler": "ddim", "ddim_steps": 1, "guidance": True,
                                                     "guidance_scale": 1.0, "eta": 0.0,
                                                     "temperature": 1.0}})
        path = out / "model.safetensors"
        save_checkpoint(path, Checkpoint(scfg, teacher.skeleton, teacher.rate, teacher.coordinates,
                                         teacher.normalisation, ema.state_dict(), info, teacher.heading,
                                         teacher.target, teacher.condition_normalisation))
        return path

    log.info("distilling %s into a one-step student: %d pairs, %d iterations", cfg.teacher, n, cfg.iterations)
    log_file.write(json.dumps({"iteration": 0, "val_loss": val_loss(ema)}) + "\n")
    running = []
    it = 0
    for it in range(cfg.iterations):
        if cfg.time_budget_minutes and time.perf_counter() - t0 > cfg.time_budget_minutes * 60:
            break
        lr = cfg.lr * 0.5 * (1 + math.cos(math.pi * it / cfg.iterations))
        for g in opt.param_groups:
            g["lr"] = lr
        idx = torch.randint(0, n - held, (cfg.batch_size,), generator=gen)
        loss = _loss(student, pairs, idx, k, t_last, schedule)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(student.parameters(), 1.0)
        opt.step()
        with torch.no_grad():
            for pe, p in zip(ema.parameters(), student.parameters()):
                pe.lerp_(p, 1 - cfg.ema)
        running.append(loss.item())
        done = it + 1
        if done % cfg.log_every == 0:
            rec = {"iteration": done, "loss": float(np.mean(running)), "lr": lr,
                   "minutes": (time.perf_counter() - t0) / 60}
            if done % cfg.validate_every == 0:
                rec["val_loss"] = val_loss(ema)
            running = []
            log.info(" ".join(f"{a}={b:.4g}" if isinstance(b, float) else f"{a}={b}" for a, b in rec.items()))
            log_file.write(json.dumps(rec) + "\n")
            log_file.flush()
        if done % cfg.checkpoint_every == 0:
            save(done)
    else:
        it = cfg.iterations
    path = save(it)
    log_file.close()
    return path


def _loss(net, pairs, idx, k: int, t_last: int, schedule: NoiseSchedule) -> torch.Tensor:
    z, target = pairs["z"][idx], pairs["x0"][idx]
    obs = pairs["obs"][idx // k]
    t = torch.full((len(idx),), t_last)
    out = net(z, t, observed_dct=obs)
    x0, _ = split_prediction(out, z, schedule.level(t), "x0")
    return torch.nn.functional.mse_loss(x0, target)


def distill_main(args) -> int:
    cfg = load_yaml(args.config, DistillConfig)
    cfg.source = str(args.config)
    path = distill(cfg)
    log.info("student checkpoint: %s", path)
    return 0
