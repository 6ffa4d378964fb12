"""``trainer train --config FILE.yaml``: DDPM training of TransFusion with EMA, resumable, DDP-ready.

Runs on ``run.device`` (``auto``: the GPU if torch sees one). Under ``torchrun`` each rank draws its own
batches; gradients are averaged by DDP (gloo on CPU, NCCL on GPUs) and rank 0 logs, validates and saves.
Checkpoints are written atomically; ``state.pt`` (weights, EMA, optimiser, iteration; tensors and plain
values only) lets a run resume.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from edge.files import sha256_of
from edge.model.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from edge.model.codec import MotionCodec
from edge.model.dct import to_dct
from edge.model.diffusion import NoiseSchedule, diffusion_loss
from edge.model.motion import Normalisation, canonicalise, feature_count, retarget, to_features
from edge.model.network import ModelConfig, TransFusion
from edge.typedconfig import ConfigError

from .config import TrainConfig
from .data.dataset import (DatasetError, MotionDataset, WindowSampler, augment, evaluation_windows, load_dataset,
                           window_frames)
from .loop import Loop, Step, load_state, save_state
from .optim import EMA, learning_rate, parameter_groups, pick_device

log = logging.getLogger(__name__)


def split_validation(dataset: MotionDataset, subjects: list[str], fraction: float, frames: int,
                     held_subjects: list[str] | None = None):
    """Hold out every k-th long-enough training clip (deterministic) for validation windows; or, with
    ``held_subjects``, those subjects' clips whole (leave-subjects-out)."""
    if held_subjects:
        missing = [s for s in held_subjects if s not in subjects]
        if missing:
            raise DatasetError(f"validation subjects {missing} are not among the training subjects {subjects}")
        mk = lambda names: MotionDataset({s: dict(dataset.clips[s]) for s in names}, dataset.skeleton, dataset.rate,
                                         {}, dataset.source)
        return mk([s for s in subjects if s not in held_subjects]), mk(held_subjects)
    long = [(s, c) for s, c, clip in dataset.sequences(subjects) if len(clip) > frames]
    if fraction <= 0 or len(long) < 2:  # nothing held out: every clip of the training subjects, and no other's
        return MotionDataset({s: dict(dataset.clips[s]) for s in subjects}, dataset.skeleton, dataset.rate, {},
                             dataset.source), None
    every = max(int(round(1 / fraction)), 2)
    held = set(long[every // 2::every])
    train = {s: {c: x for c, x in dataset.clips[s].items() if (s, c) not in held} for s in subjects}
    val = {}
    for s, c in held:
        val.setdefault(s, {})[c] = dataset.clips[s][c]
    mk = lambda clips: MotionDataset(clips, dataset.skeleton, dataset.rate, {}, dataset.source)
    return mk(train), mk(val)


class BatchMaker:
    """Windows of positions -> (clean diffusion sample ``x0``, the network's condition), via the codec;
    with ``lengths`` (canonical proportions, ``[J - 1]``) each window retargeted to those bones first."""

    def __init__(self, mcfg: ModelConfig, coordinates: str, norm: Normalisation, heading: str = "none",
                 skeleton=None, target: str = "window", condition_norm: Normalisation | None = None,
                 lengths: np.ndarray | None = None):
        self.cfg, self.coordinates, self.heading, self.skeleton = mcfg, coordinates, heading, skeleton
        self.lengths = lengths
        self.codec = MotionCodec(mcfg, norm, target, condition_norm)
        self.basis = self.codec.basis

    def features(self, windows: np.ndarray) -> torch.Tensor:
        w = torch.as_tensor(windows)
        if self.lengths is not None:
            w = retarget(w, self.lengths, self.skeleton.parents)
        if self.heading == "canonical":
            w, _ = canonicalise(w, self.cfg.observed, self.skeleton)
        feats, _ = to_features(w, self.cfg.observed, self.coordinates)
        return feats

    def __call__(self, windows: np.ndarray):
        feats = self.features(windows)
        observed = feats[:, : self.cfg.observed]
        return self.codec.encode_window(feats), self.codec.condition(observed)

    def known(self, windows: np.ndarray) -> torch.Tensor:
        return self.codec.known(self.features(windows)[:, : self.cfg.observed])


def _statistics(frames: torch.Tensor, mode: str, basis: torch.Tensor, features: int) -> Normalisation:
    if mode == "none":
        return Normalisation.identity(features)
    if mode == "dct":
        coeffs = to_dct(frames, basis).numpy()  # [W, L, D]
        return Normalisation(coeffs.mean(0).astype(np.float32), np.maximum(coeffs.std(0), 1e-3).astype(np.float32))
    flat = frames.reshape(-1, features).numpy()
    return Normalisation(flat.mean(0).astype(np.float32), np.maximum(flat.std(0), 1e-3).astype(np.float32))


def compute_normalisation(maker: BatchMaker, sampler: WindowSampler, cfg: TrainConfig, skeleton, features: int,
                          rng: np.random.Generator) -> tuple[Normalisation, Normalisation]:
    """Statistics of augmented training windows, per feature (time domain) or per DCT coefficient: of the
    diffusion target (the window, or its residual) and of the condition (the padded observation)."""
    o = cfg.optim
    windows = augment(sampler.sample(4096, rng), skeleton, rng, frames=maker.cfg.frames, observed=maker.cfg.observed,
                      **o.augmentation())
    feats = maker.features(windows)
    reference = maker.codec.reference(feats[:, : maker.cfg.observed])
    target = feats - reference if cfg.model.target == "residual" else feats
    mode = cfg.model.normalise
    cond_mode = cfg.model.condition_normalise or mode
    return _statistics(target, mode, maker.basis, features), _statistics(reference, cond_mode, maker.basis, features)


class MixedSampler:
    """Training windows drawn from several datasets by weight: ``weights[i]`` of each batch (in expectation)
    from ``samplers[i]``. The mixed datasets are resampled to the main one's rate and must share its joints."""

    def __init__(self, samplers: list, weights: list[float]):
        self.samplers, self.weights = samplers, np.asarray(weights, np.float64)

    @classmethod
    def of(cls, main, data, dataset, frames: int, cfg, exclude: list[str] = ()) -> MixedSampler:
        """``exclude``: ``SUBJECT/CLIP`` names left out of the mixed datasets (the base model's validation clips)."""
        samplers, weights = [main], [1.0 - sum(m.weight for m in data.mix)]
        for i, m in enumerate(data.mix):
            try:
                other = load_dataset(cfg.resolve(m.path), cfg.resolve(m.meta) if m.meta else None, rate=dataset.rate,
                                     joints=list(dataset.skeleton.joint_names))
            except DatasetError as exc:
                raise ConfigError(cfg.source_file, f"data.mix[{i}].path", str(exc)) from None
            if list(other.skeleton.parents) != list(dataset.skeleton.parents):
                raise ConfigError(cfg.source_file, f"data.mix[{i}].path", f"{m.path}: its skeleton's parents differ "
                                  f"from {data.path}'s")
            subjects = other.subjects(m.train_subjects or "train")
            kept = other.without(list(exclude))
            samplers.append(WindowSampler(kept, [s for s in subjects if s in kept.clips], frames))
            weights.append(m.weight)
            log.info("mixing %s (weight %.2f, %d windows, %d validation clips of the base left out) into %s", m.path,
                     m.weight, len(samplers[-1]), sum(len(v) for v in other.clips.values()) -
                     sum(len(v) for v in kept.clips.values()), data.path)
        return cls(samplers, weights)

    def __len__(self) -> int:
        return sum(len(s) for s in self.samplers)

    def sample(self, batch: int, rng: np.random.Generator) -> np.ndarray:
        counts = rng.multinomial(batch, self.weights)
        out = np.concatenate([s.sample(int(n), rng) for s, n in zip(self.samplers, counts) if n])
        return out[rng.permutation(len(out))]


def _checksum(net: torch.nn.Module) -> torch.Tensor:
    return torch.stack([p.detach().double().sum() for p in net.parameters()]).sum().reshape(1)


def _start_rank(cfg: TrainConfig) -> tuple[int, int, torch.device]:
    """``WORLD_SIZE``, this process's ``RANK`` and its device; under ``torchrun`` the process group joined."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    device = pick_device(cfg.run.device, cfg.source_file, "run.device")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if cfg.run.threads:
        torch.set_num_threads(cfg.run.threads)
    return world, rank, device


@dataclass
class TrainingData:
    """What a run trains on: ``dataset`` and its training ``subjects``, their clips split into ``train_set``
    and ``val_set``, the ``sampler`` of training windows (mixed datasets included), the model configuration
    ``mcfg``, the ``base`` checkpoint of a fine-tune with ``base_held``, its validation clips kept out of
    the mixed datasets, and the canonical proportions' bone ``lengths`` (None: own proportions)."""

    dataset: MotionDataset
    subjects: list[str]
    train_set: MotionDataset
    val_set: MotionDataset | None
    sampler: WindowSampler | MixedSampler
    mcfg: ModelConfig
    base: Checkpoint | None
    base_held: list[str]
    lengths: np.ndarray | None = None

    @classmethod
    def load(cls, cfg: TrainConfig) -> TrainingData:
        data = cfg.data
        dataset = load_dataset(cfg.resolve(data.path), cfg.resolve(data.meta) if data.meta else None,
                               rate=cfg.model.rate, joints=data.joints)
        subjects = dataset.subjects(data.train_subjects or "train")
        mcfg = ModelConfig.of(cfg.model, feature_count(dataset.skeleton.joints, cfg.model.coordinates))
        try:
            train_set, val_set = split_validation(dataset, subjects, data.validation_fraction, mcfg.frames,
                                                  data.validation_subjects)
        except DatasetError as exc:
            raise ConfigError(cfg.source_file, "data.validation_subjects", str(exc)) from None
        sampled = window_frames(mcfg.frames, cfg.optim.speed)  # longer when the speed augmentation may play it faster
        sampler = WindowSampler(train_set, list(train_set.clips), sampled)
        # a fine-tune keeps the base model's validation clips out of the data it mixes in, so that they still
        # measure what it forgot (and its distillation keeps them out too)
        base = load_checkpoint(cfg.resolve(cfg.run.init_from)) if cfg.run.init_from else None  # checked later
        base_held = list(base.info.get("validation_clips") or []) if base is not None and data.mix else []
        if data.mix:
            sampler = MixedSampler.of(sampler, data, dataset, sampled, cfg, exclude=base_held)
        lengths = None
        if cfg.model.proportions == "canonical":  # the median bones of the frames sampled; a fine-tune keeps its base's
            frames = [s.frames_all for s in (sampler.samplers if data.mix else [sampler])]
            lengths = base.bone_lengths if base is not None else dataset.skeleton.median_bone_lengths(frames)
        return cls(dataset, subjects, train_set, val_set, sampler, mcfg, base, base_held, lengths)


def _check_base(cfg: TrainConfig, base: Checkpoint, mcfg: ModelConfig) -> None:
    """A fine-tune's base must be a teacher of this configuration's model, target, heading and proportions."""
    if base.info.get("distilled_by"):
        raise ConfigError(cfg.source_file, "run.init_from", f"{cfg.run.init_from} is a distilled one-step student "
                          f"(trainer distill, from {base.info.get('teacher')}): fine-tune its teacher (for the "
                          "shipped model: edge/assets/transfusion-cmu-teacher.safetensors), then distil the "
                          "result again")
    shape = lambda m: {k: v for k, v in m.to_dict().items() if k != "dropout"}
    if shape(base.model) != shape(mcfg) or base.coordinates != cfg.model.coordinates:
        raise ConfigError(cfg.source_file, "run.init_from", f"{cfg.run.init_from} holds a different model "
                          f"({base.model}, {base.coordinates}) than this configuration's model section")
    target, heading = cfg.model.target, cfg.model.heading
    if base.target != target or base.heading != heading:
        raise ConfigError(cfg.source_file, "run.init_from", f"{cfg.run.init_from} was trained with target "
                          f"{base.target!r} and heading {base.heading!r}, not {target!r} and {heading!r}")
    if base.proportions != cfg.model.proportions:
        raise ConfigError(cfg.source_file, "run.init_from", f"{cfg.run.init_from} was trained with proportions "
                          f"{base.proportions!r}, not {cfg.model.proportions!r}")


@dataclass
class _Model:
    """The network, its EMA and optimiser, the normalisations its checkpoint records, a fine-tune's
    ``provenance``, and where a resumed run starts (``start``, ``elapsed`` seconds before)."""

    net: TransFusion
    ema: EMA
    opt: torch.optim.Optimizer
    norm: Normalisation
    cond_norm: Normalisation
    provenance: dict | None = None
    start: int = 0
    elapsed: float = 0.0


def _build_model(cfg: TrainConfig, data: TrainingData, norm: Normalisation, cond_norm: Normalisation,
                 device: torch.device, state_path: Path | None) -> _Model:
    """The network from the seed, or from the base of a fine-tune (its normalisations too); then resumed from
    ``state_path`` where it exists."""
    torch.manual_seed(cfg.run.seed)  # same initial weights on every rank
    net = TransFusion(data.mcfg).to(device)
    provenance, base = None, data.base
    if base is not None:
        _check_base(cfg, base, data.mcfg)
        net.load_state_dict(base.state)
        norm, cond_norm = base.normalisation, base.condition_normalisation
        log.info("fine-tuning from %s", cfg.run.init_from)
        provenance = {"checkpoint": str(cfg.run.init_from), "sha256": sha256_of(cfg.resolve(cfg.run.init_from)),
                      "trained_by": base.info.get("trained_by"), "dataset": base.info.get("dataset"),
                      "iterations": base.info.get("iterations")}
    ema = EMA(net)
    opt = torch.optim.AdamW(parameter_groups(net, cfg.optim.weight_decay), lr=cfg.optim.lr)
    model = _Model(net, ema, opt, norm, cond_norm, provenance)
    if state_path is not None and state_path.exists():
        state = load_state(state_path, net, ema, opt, device)
        model.norm = Normalisation(state["norm_mean"].cpu().numpy(), state["norm_std"].cpu().numpy())
        model.cond_norm = Normalisation(state["cond_mean"].cpu().numpy(), state["cond_std"].cpu().numpy())
        model.start, model.elapsed = int(state["iteration"]), float(state["elapsed"])
        log.info("resumed %s at iteration %d", state_path, model.start)
    return model


def _checkpoint_info(cfg: TrainConfig, data: TrainingData, it: int, elapsed: float, parameters: int,
                     metrics: dict, provenance: dict | None) -> dict:
    """The checkpoint's ``info``: how, on what and how long it was trained, and its last losses."""
    val_clips = data.val_set.clips if data.val_set else {}
    info = {"trained_by": "trainer train", "config": cfg.source_file, "iterations": it, "minutes": elapsed / 60,
            "train_subjects": data.subjects, "dataset": str(cfg.data.path), "parameters": parameters,
            "config_values": asdict(cfg), "mix": [asdict(m) for m in cfg.data.mix],
            "metrics": dict(metrics),
            "sampling": asdict(cfg.sampling), "augment": cfg.optim.augmentation(),
            "validation_clips": sorted(f"{s}/{c}" for s, v in val_clips.items() for c in v),
            "mix_validation_clips": sorted(data.base_held)}
    if provenance is not None:
        info["fine_tuned_from"] = provenance
    return info


def _saver(cfg: TrainConfig, data: TrainingData, m: _Model, out: Path, world: int, rank: int,
           device: torch.device, loop: Loop):
    """``save(it, elapsed)``: on rank 0 ``model.safetensors`` (the EMA weights), ``state.pt`` and a checkpoint
    record in the log; under DDP first the spread of the ranks' weight checksums (all ranks must call it)."""
    parameters = sum(p.numel() for p in m.net.parameters())

    def save(it: int, elapsed: float) -> None:
        in_step = None
        if world > 1:  # all ranks must hold identical weights
            sums = [torch.zeros(1, dtype=torch.float64, device=device) for _ in range(world)]  # NCCL: on the GPU
            dist.all_gather(sums, _checksum(m.net))
            in_step = float(max(s.item() for s in sums) - min(s.item() for s in sums))
        if rank != 0:
            return
        info = _checkpoint_info(cfg, data, it, elapsed, parameters, loop.metrics, m.provenance)
        ckpt = Checkpoint(data.mcfg, data.dataset.skeleton, data.dataset.rate, cfg.model.coordinates, m.norm,
                          {k: v.cpu() for k, v in m.ema.model.state_dict().items()}, info, cfg.model.heading,
                          cfg.model.target, m.cond_norm, data.lengths)
        save_checkpoint(out / "model.safetensors", ckpt)
        norms = {"norm_mean": torch.as_tensor(m.norm.mean), "norm_std": torch.as_tensor(m.norm.std),
                 "cond_mean": torch.as_tensor(m.cond_norm.mean), "cond_std": torch.as_tensor(m.cond_norm.std)}
        save_state(out / "state.pt", m.net, m.ema, m.opt, norms, it, elapsed)
        record = {"iteration": it, "event": "checkpoint", "path": str(out / "model.safetensors")}
        if in_step is not None:
            record["rank_checksum_spread"] = in_step
        loop.log_file.write(json.dumps(record) + "\n")
        loop.log_file.flush()

    return save


def _agree(world: int, device: torch.device):
    """``agree(stop)``: rank 0's ``stop``, for every rank."""
    def agree(stop: bool) -> bool:
        flag = torch.tensor([stop], dtype=torch.float32, device=device)
        if world > 1:
            dist.broadcast(flag, 0)
        return bool(flag.item())

    return agree


def train(cfg: TrainConfig, resume: bool = True) -> Path:
    """Trains ``cfg``'s model into ``run.out`` (resumed from its ``state.pt`` where ``resume``); returns the
    checkpoint's path."""
    world, rank, device = _start_rank(cfg)
    out = Path(cfg.run.out)
    out.mkdir(parents=True, exist_ok=True)
    data = TrainingData.load(cfg)
    mcfg, skeleton, o = data.mcfg, data.dataset.skeleton, cfg.optim
    rng = np.random.default_rng(cfg.run.seed)
    make = lambda n, c: BatchMaker(mcfg, cfg.model.coordinates, n, cfg.model.heading, skeleton, cfg.model.target, c,
                                   data.lengths)
    norm, cond_norm = compute_normalisation(make(Normalisation.identity(mcfg.features), None), data.sampler, cfg,
                                            skeleton, mcfg.features, rng)
    schedule = NoiseSchedule(mcfg.diffusion_steps, mcfg.schedule)
    m = _build_model(cfg, data, norm, cond_norm, device, out / "state.pt" if resume else None)
    maker = make(m.norm, m.cond_norm)
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(m.net, device_ids=[device.index] if device.type == "cuda"
                                                          else None)
    else:
        model = m.net
    rng = np.random.default_rng([cfg.run.seed, rank, m.start])  # each rank, each resume: its own stream
    gen = torch.Generator(device=device).manual_seed(int(rng.integers(2**62)))  # steps and noise, drawn there

    validate = None
    if data.val_set is not None and rank == 0:
        windows, _ = evaluation_windows(data.val_set, list(data.val_set.clips), mcfg.observed, mcfg.horizon)
        pick = np.random.default_rng(1234).permutation(len(windows))[: cfg.run.validation_windows]
        val_batch = tuple(x.to(device) for x in maker(windows[pick]))
        validate = lambda: validation_loss(m.ema.model, schedule, val_batch, mcfg.prediction)
    if rank == 0:
        log.info("model %s: %.2fM parameters; %d training windows, %d ranks", mcfg,
                 sum(p.numel() for p in m.net.parameters()) / 1e6, len(data.sampler), world)
    log_file = open(out / "train_log.jsonl", "a") if rank == 0 else None

    def batch_loss(it: int) -> torch.Tensor:
        m.net.train()
        windows = augment(data.sampler.sample(o.batch_size, rng), skeleton, rng, frames=mcfg.frames,
                          observed=mcfg.observed, **o.augmentation())
        x0, obs = maker(windows)
        return diffusion_loss(model, schedule, x0.to(device), obs.to(device), mcfg.prediction, o.condition_drop,
                              generator=gen)

    step = Step(m.net, m.opt, m.ema, batch_loss,
                lambda it: learning_rate(o.lr, it, o.iterations, o.lr_schedule, o.warmup, o.lr_decay, o.lr_decay_every),
                lambda it: o.ema if it >= o.ema_start else 0.0, o.grad_clip)
    # a resumed run gets its own time budget, not what is left
    loop = Loop(o.iterations, cfg.run.log_every, cfg.run.validate_every, cfg.run.checkpoint_every, log, log_file,
                start=m.start, elapsed_before=m.elapsed, budget_minutes=o.time_budget_minutes,
                budget_note=" (this run started at %(start)d); saved as it is", speed=True)
    loop.run(step, _saver(cfg, data, m, out, world, rank, device, loop), validate, _agree(world, device))
    if log_file:
        log_file.close()
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return out / "model.safetensors"


@torch.no_grad()
def validation_loss(net, schedule: NoiseSchedule, batch, prediction: str) -> float:
    """Loss of the EMA network on fixed held-out windows, with fixed steps and noise (comparable over time)."""
    x0, obs = batch
    gen = torch.Generator(device=x0.device).manual_seed(0)
    losses = [diffusion_loss(net, schedule, x0, obs, prediction, 0.0, generator=gen).item() for _ in range(4)]
    return float(np.mean(losses))
