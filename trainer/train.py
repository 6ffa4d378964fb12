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
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from edge.files import atomic_write, sha256_of
from edge.model.checkpoint import Checkpoint, save_checkpoint
from edge.model.codec import MotionCodec
from edge.model.dct import to_dct
from edge.model.diffusion import NoiseSchedule, diffusion_loss
from edge.model.motion import Normalisation, canonicalise, feature_count, to_features
from edge.model.network import ModelConfig, TransFusion

from .config import TrainConfig
from .data.dataset import (DatasetError, MotionDataset, WindowSampler, augment, evaluation_windows, load_dataset,
                           window_frames)
from .optim import EMA, learning_rate, parameter_groups, pick_device, set_learning_rate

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
    if fraction <= 0 or len(long) < 2:
        return dataset, None
    every = max(int(round(1 / fraction)), 2)
    held = set(long[every // 2::every])
    train = {s: {c: x for c, x in dataset.clips[s].items() if (s, c) not in held} for s in subjects}
    val = {}
    for s, c in held:
        val.setdefault(s, {})[c] = dataset.clips[s][c]
    mk = lambda clips: MotionDataset(clips, dataset.skeleton, dataset.rate, {}, dataset.source)
    return mk(train), mk(val)


class BatchMaker:
    """Windows of positions -> (clean diffusion sample ``x0``, the network's condition), via the codec."""

    def __init__(self, mcfg: ModelConfig, coordinates: str, norm: Normalisation, heading: str = "none",
                 skeleton=None, target: str = "window", condition_norm: Normalisation | None = None):
        self.cfg, self.coordinates, self.heading, self.skeleton = mcfg, coordinates, heading, skeleton
        self.codec = MotionCodec(mcfg, norm, target, condition_norm)
        self.basis = self.codec.basis

    def features(self, windows: np.ndarray) -> torch.Tensor:
        w = torch.as_tensor(windows)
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
    windows = augment(sampler.sample(4096, rng), skeleton, rng, o.rotate, o.mirror, o.scale, o.speed,
                      maker.cfg.frames)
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
        from edge.typedconfig import ConfigError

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


def train(cfg: TrainConfig, resume: bool = True) -> Path:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    device = pick_device(cfg.run.device, cfg.source_file, "run.device")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if cfg.run.threads:
        torch.set_num_threads(cfg.run.threads)
    out = Path(cfg.run.out)
    out.mkdir(parents=True, exist_ok=True)

    data = cfg.data
    dataset = load_dataset(cfg.resolve(data.path), cfg.resolve(data.meta) if data.meta else None,
                           rate=cfg.model.rate, joints=data.joints)
    subjects = dataset.subjects(data.train_subjects or "train")
    mcfg = ModelConfig.of(cfg.model, feature_count(dataset.skeleton.joints, cfg.model.coordinates))
    try:
        train_set, val_set = split_validation(dataset, subjects, data.validation_fraction, mcfg.frames,
                                              data.validation_subjects)
    except DatasetError as exc:
        from edge.typedconfig import ConfigError

        raise ConfigError(cfg.source_file, "data.validation_subjects", str(exc)) from None
    sampled = window_frames(mcfg.frames, cfg.optim.speed)  # longer when the speed augmentation may play it faster
    sampler = WindowSampler(train_set, list(train_set.clips), sampled)
    # a fine-tune keeps the base model's validation clips out of the data it mixes in, so that they still
    # measure what it forgot (and its distillation keeps them out too)
    from edge.model.checkpoint import load_checkpoint

    base = load_checkpoint(cfg.resolve(cfg.run.init_from)) if cfg.run.init_from else None  # checked below
    base_held = list(base.info.get("validation_clips") or []) if base is not None and data.mix else []
    if data.mix:
        sampler = MixedSampler.of(sampler, data, dataset, sampled, cfg, exclude=base_held)
    rng = np.random.default_rng(cfg.run.seed)
    heading, skeleton, target = cfg.model.heading, dataset.skeleton, cfg.model.target
    norm, cond_norm = compute_normalisation(BatchMaker(mcfg, cfg.model.coordinates, Normalisation.identity(
        mcfg.features), heading, skeleton, target), sampler, cfg, skeleton, mcfg.features, rng)
    make = lambda n, c: BatchMaker(mcfg, cfg.model.coordinates, n, heading, skeleton, target, c)
    maker = make(norm, cond_norm)
    schedule = NoiseSchedule(mcfg.diffusion_steps, mcfg.schedule)

    torch.manual_seed(cfg.run.seed)  # same initial weights on every rank
    net = TransFusion(mcfg).to(device)
    if base is not None:
        from edge.typedconfig import ConfigError

        if base.info.get("distilled_by"):
            raise ConfigError(cfg.source_file, "run.init_from", f"{cfg.run.init_from} is a distilled one-step student "
                              f"(trainer distill, from {base.info.get('teacher')}): fine-tune its teacher (for the "
                              "shipped model: edge/assets/transfusion-cmu-teacher.safetensors), then distil the "
                              "result again")
        shape = lambda m: {k: v for k, v in m.to_dict().items() if k != "dropout"}
        if shape(base.model) != shape(mcfg) or base.coordinates != cfg.model.coordinates:
            raise ConfigError(cfg.source_file, "run.init_from", f"{cfg.run.init_from} holds a different model "
                              f"({base.model}, {base.coordinates}) than this configuration's model section")
        if base.target != target or base.heading != heading:
            raise ConfigError(cfg.source_file, "run.init_from", f"{cfg.run.init_from} was trained with target "
                              f"{base.target!r} and heading {base.heading!r}, not {target!r} and {heading!r}")
        net.load_state_dict(base.state)
        norm, cond_norm = base.normalisation, base.condition_normalisation
        maker = make(norm, cond_norm)
        log.info("fine-tuning from %s", cfg.run.init_from)
        provenance = {"checkpoint": str(cfg.run.init_from), "sha256": sha256_of(cfg.resolve(cfg.run.init_from)),
                      "trained_by": base.info.get("trained_by"), "dataset": base.info.get("dataset"),
                      "iterations": base.info.get("iterations")}
    else:
        provenance = None
    ema = EMA(net)
    opt = torch.optim.AdamW(parameter_groups(net, cfg.optim.weight_decay), lr=cfg.optim.lr)
    start, elapsed_before = 0, 0.0
    state_path = out / "state.pt"
    if resume and state_path.exists():
        state = torch.load(state_path, map_location=device, weights_only=True)
        net.load_state_dict(state["net"])
        ema.model.load_state_dict(state["ema"])
        opt.load_state_dict(state["opt"])
        norm = Normalisation(state["norm_mean"].cpu().numpy(), state["norm_std"].cpu().numpy())
        cond_norm = Normalisation(state["cond_mean"].cpu().numpy(), state["cond_std"].cpu().numpy())
        maker = make(norm, cond_norm)
        start, elapsed_before = int(state["iteration"]), float(state["elapsed"])
        log.info("resumed %s at iteration %d", state_path, start)
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda"
                                                          else None)
    else:
        model = net
    rng = np.random.default_rng([cfg.run.seed, rank, start])  # each rank, each resume: its own stream
    gen = torch.Generator(device=device).manual_seed(int(rng.integers(2**62)))  # steps and noise, drawn there

    val_batch = None
    if val_set is not None and rank == 0:
        windows, _ = evaluation_windows(val_set, list(val_set.clips), mcfg.observed, mcfg.horizon)
        pick = np.random.default_rng(1234).permutation(len(windows))[: cfg.run.validation_windows]
        val_batch = tuple(x.to(device) for x in maker(windows[pick]))
    n_params = sum(p.numel() for p in net.parameters())
    if rank == 0:
        log.info("model %s: %.2fM parameters; %d training windows, %d ranks", mcfg, n_params / 1e6, len(sampler),
                 world)
    log_file = open(out / "train_log.jsonl", "a") if rank == 0 else None
    last_metrics: dict = {}  # the last logged training and validation loss, for the checkpoint's provenance

    def save(it: int, elapsed: float) -> None:
        in_step = None
        if world > 1:  # all ranks must hold identical weights
            sums = [torch.zeros(1, dtype=torch.float64, device=device) for _ in range(world)]  # NCCL: on the GPU
            dist.all_gather(sums, _checksum(net))
            in_step = float(max(s.item() for s in sums) - min(s.item() for s in sums))
        if rank != 0:
            return
        info = {"trained_by": "trainer train", "config": cfg.source_file, "iterations": it, "minutes": elapsed / 60,
                "train_subjects": subjects, "dataset": str(data.path), "parameters": n_params,
                "config_values": asdict(cfg), "mix": [asdict(m) for m in data.mix],
                "metrics": dict(last_metrics),
                "sampling": asdict(cfg.sampling), "augment": {"rotate": cfg.optim.rotate, "mirror": cfg.optim.mirror,
                                                           "scale": cfg.optim.scale, "speed": cfg.optim.speed},
                "validation_clips": sorted(f"{s}/{c}" for s, v in (val_set.clips if val_set else {}).items() for c in v),
                "mix_validation_clips": sorted(base_held)}
        if provenance is not None:
            info["fine_tuned_from"] = provenance
        ckpt = Checkpoint(mcfg, dataset.skeleton, dataset.rate, cfg.model.coordinates, norm,
                          {k: v.cpu() for k, v in ema.model.state_dict().items()}, info, heading, target, cond_norm)
        save_checkpoint(out / "model.safetensors", ckpt)
        state = {"net": net.state_dict(), "ema": ema.model.state_dict(), "opt": opt.state_dict(),
                 "norm_mean": torch.as_tensor(norm.mean), "norm_std": torch.as_tensor(norm.std),
                 "cond_mean": torch.as_tensor(cond_norm.mean), "cond_std": torch.as_tensor(cond_norm.std),
                 "iteration": it, "elapsed": elapsed}
        atomic_write(state_path, lambda fh: torch.save(state, fh))
        record = {"iteration": it, "event": "checkpoint", "path": str(out / "model.safetensors")}
        if in_step is not None:
            record["rank_checksum_spread"] = in_step
        log_file.write(json.dumps(record) + "\n")
        log_file.flush()

    t0 = time.perf_counter()
    running, it = [], start
    budget = cfg.optim.time_budget_minutes  # this run's (a resumed run gets its own budget, not what is left)
    for it in range(start, cfg.optim.iterations):
        stop = torch.tensor([budget is not None and time.perf_counter() - t0 > budget * 60], dtype=torch.float32,
                            device=device)
        if world > 1:
            dist.broadcast(stop, 0)
        if stop.item():
            log.warning("time budget of %.1f min reached at iteration %d of %d (this run started at %d); saved as it "
                        "is", budget, it, cfg.optim.iterations, start)
            break
        net.train()
        o = cfg.optim
        lr = learning_rate(o.lr, it, o.iterations, o.lr_schedule, o.warmup, o.lr_decay, o.lr_decay_every)
        set_learning_rate(opt, lr)
        windows = augment(sampler.sample(o.batch_size, rng), dataset.skeleton, rng, o.rotate, o.mirror, o.scale,
                          o.speed, mcfg.frames)
        x0, obs = maker(windows)
        loss = diffusion_loss(model, schedule, x0.to(device), obs.to(device), mcfg.prediction,
                              cfg.optim.condition_drop, generator=gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.optim.grad_clip:
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.optim.grad_clip)
        opt.step()
        ema.update(net, cfg.optim.ema if it >= cfg.optim.ema_start else 0.0)
        running.append(loss.item())
        done = it + 1
        if rank == 0 and done % cfg.run.log_every == 0:
            rate = (done - start) / max(time.perf_counter() - t0, 1e-9)
            record = {"iteration": done, "loss": float(np.mean(running)), "lr": lr, "it_per_s": rate,
                      "minutes": (elapsed_before + time.perf_counter() - t0) / 60}
            running = []
            if val_batch is not None and done % cfg.run.validate_every == 0:
                record["val_loss"] = validation_loss(ema.model, schedule, val_batch, mcfg.prediction)
            last_metrics.update({k: record[k] for k in ("iteration", "loss", "val_loss") if k in record})
            log.info(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in record.items()))
            log_file.write(json.dumps(record) + "\n")
            log_file.flush()
        if done % cfg.run.checkpoint_every == 0:
            save(done, elapsed_before + time.perf_counter() - t0)
    else:
        it = cfg.optim.iterations
    save(it, elapsed_before + time.perf_counter() - t0)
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
