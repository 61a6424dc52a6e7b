"""Train DAP-Pose: `python -m dap.train [--data DIR] [--config tiny|small|paper|PATH]`.

With no arguments it runs the embedded default: a small procedural synthetic data set is
generated (or reused from data/), the `tiny` config trains on CPU for a few minutes, and
the held-out sequences are evaluated with the KITTI metrics. Everything lands in a run
folder: config, seed, git commit, per-epoch metrics (CSV), curves (PNG), checkpoints
(written atomically, with optimizer / scheduler / RNG state, so `--resume RUN` continues a
killed run exactly), and the evaluation (poses in KITTI + TUM format, trajectory plots).

Multi-GPU / multi-node: launch with torchrun; DistributedDataParallel with gloo on CPU and
nccl on GPU, one DistributedSampler shard per rank.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, DistributedSampler
from tqdm import tqdm

from dap.checkpoint import (TRAINING_KEYS, CheckpointError, git_commit, load_checkpoint,
                            load_checkpoint_model, rng_state, save_checkpoint, set_rng_state)
from dap.baselines import measure_imu_lag
from dap.cli import UserError, add_debug_flag, command
from dap.config import load_config
from dap.data.kitti import KittiSequence, list_sequences, load_sequence
from dap.ins import camera_step_source
from dap.data.windows import WindowDataset, add_gnss_noise, drop_gnss, imu_channel_statistics, split_frame_range
from dap.losses import total_loss
from dap.model import DAPPose, count_parameters
from dap.weights import load_weights_into, read_weights

# Where runs and generated data go: the working directory's runs/ and data/ (never the
# install location), or the folders named by these environment variables.
RUNS_DIR_ENV = "DAP_RUNS_DIR"
DATA_DIR_ENV = "DAP_DATA_DIR"


def runs_root() -> Path:
    return Path(os.environ.get(RUNS_DIR_ENV) or "runs")


def data_root() -> Path:
    return Path(os.environ.get(DATA_DIR_ENV) or "data")


# The embedded default: procedural sequences, tiny config, a few minutes on 2 CPU cores.
DEFAULT_DATA_NAME = "synthetic-default"
# The embedded default recipe: DTA off (the learned DTA does not find the offset yet,
# docs/RESULTS.md), motion prior on.
DEFAULT_CONFIG = "tiny-nodta"
DEFAULT_TRAIN = ["00", "01", "02", "03"]
DEFAULT_TEST = ["04", "05"]
DEFAULT_FRAMES = 400

# The KITTI odometry protocol (docs/DESIGN.md section 5).
KITTI_TRAIN = ["00", "01", "02", "04", "06", "08", "09"]
KITTI_TEST = ["05", "07", "10"]


# ----------------------------------------------------------------------------- set-up


@dataclass
class Dist:
    """Where this process sits in a torchrun job (world 1 when launched plainly)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str) -> Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    backend = "nccl" if device.startswith("cuda") else "gloo"
    dist.init_process_group(backend=backend)
    return Dist(rank=dist.get_rank(), world=dist.get_world_size(), local_rank=int(os.environ.get("LOCAL_RANK", 0)))


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def ensure_default_data(cfg: dict[str, Any], quiet: bool) -> Path:
    """Generate the embedded default data set once; later runs reuse it."""
    from dap.data.generate import generate_dataset

    out = (data_root() / f"{DEFAULT_DATA_NAME}-{cfg['image_height']}x{cfg['image_width']}").resolve()
    marker = out / "summary.json"
    if marker.exists():
        return out
    generate_dataset(
        out=out,
        sequences=DEFAULT_TRAIN + DEFAULT_TEST,
        seed=0,
        height=cfg["image_height"],
        width=cfg["image_width"],
        frames=DEFAULT_FRAMES,
        quiet=quiet,
    )
    return out


# ----------------------------------------------------------------------------- training


def epoch_batches(sampler: DistributedSampler, batch_size: int, epoch: int, skip: int) -> list[list[int]]:
    """This rank's batches of an epoch in a seed-and-epoch-determined order, minus the first `skip`."""
    sampler.set_epoch(epoch)
    indices = list(sampler)
    batches = [indices[i : i + batch_size] for i in range(0, len(indices), batch_size)]
    return batches[skip:]


def to_device(batch: dict[str, Any], device: str) -> dict[str, Any]:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def forward_loss(model: torch.nn.Module, batch: dict[str, Any], cfg: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
    out = model(batch["images"], batch["imu"], batch["gnss"], imu_valid=batch["imu_valid"], pair_dt=batch.get("pair_dt"),
                gnss_cam=batch.get("gnss_cam"), correction_start=batch.get("correction_start"),
                gnss_cam_log_var=batch.get("gnss_cam_log_var"))
    loss, parts = total_loss(out, batch, cfg["loss"])
    return loss, {k: float(v) for k, v in parts.items()}


def augment_gnss(batch: dict[str, Any], cfg: dict[str, Any], generator: torch.Generator) -> dict[str, Any]:
    """The config's GNSS augmentation of a batch: extra noise on the fixes
    (train.gnss_noise_prob / gnss_noise_sigma), then simulated outages (train.gnss_dropout)."""
    train = cfg["train"]
    noise_prob = float(train.get("gnss_noise_prob", 0.0))
    if noise_prob > 0:
        batch = add_gnss_noise(batch, noise_prob, train.get("gnss_noise_sigma", [1.0, 2.0]), generator)
    dropout = float(train.get("gnss_dropout", 0.0))
    if dropout > 0:
        batch = drop_gnss(batch, dropout, generator)
    return batch


def refuse_filter_step_augmentation(cfg: dict[str, Any]) -> None:
    """The batch GNSS augmentation moves each camera-frame step as differenced noisy fixes
    would (add_gnss_noise) and holds a mean step in simulated outages (drop_gnss). With
    prior.camera_step "eskf" the steps are the stream filter's, which neither describes, so
    training it that way teaches the network (and its covariance head) errors the
    runtime never sees: refused."""
    train = cfg["train"]
    if camera_step_source(cfg) == "eskf" and (float(train.get("gnss_noise_prob", 0.0)) > 0
                                              or float(train.get("gnss_dropout", 0.0)) > 0):
        raise UserError("prior.camera_step 'eskf' with train.gnss_noise_prob or train.gnss_dropout > 0: "
                         "the batch GNSS augmentation perturbs steps as differenced fixes would, not the filter's; "
                         "set both to 0 (models/tiny-fusion.json)")


# Validation windows get the training's GNSS augmentation, drawn the same way every epoch
# (a generator seeded by this and the batch's index): the loss that selects a checkpoint
# then also scores what the model is trained for (noisy fixes, outages it must bridge),
# not only clean open-sky windows, where bridging an outage changes nothing.
VALIDATION_AUGMENT_SEED = 7_000_003


@torch.no_grad()
def validation_loss(model: torch.nn.Module, loader: DataLoader, cfg: dict[str, Any], device: str) -> dict[str, float]:
    """Mean loss over the validation windows (augmented: VALIDATION_AUGMENT_SEED), in eval
    mode (hard-argmax DTA)."""
    model.eval()
    sums: dict[str, float] = {}
    count = 0
    for index, batch in enumerate(loader):
        batch = augment_gnss(batch, cfg, torch.Generator().manual_seed(VALIDATION_AUGMENT_SEED + index))
        batch = to_device(batch, device)
        loss, parts = forward_loss(model, batch, cfg)
        n = batch["images"].shape[0]
        for k, v in {"loss": float(loss), **parts}.items():
            sums[k] = sums.get(k, 0.0) + v * n
        count += n
    return {k: v / max(count, 1) for k, v in sums.items()}


def plot_curves(metrics_csv: Path, out_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(metrics_csv) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    epochs = [int(r["epoch"]) for r in rows]
    keys = [k for k in rows[0] if k not in ("epoch", "lr", "seconds")]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for key in keys:
        values = [float(r[key]) for r in rows]
        ax = axes[0] if key in ("train_loss", "val_loss") else axes[1]
        ax.plot(epochs, values, label=key)
    for ax, title in zip(axes, ("total loss", "loss parts")):
        ax.set_xlabel("epoch")
        ax.set_yscale("log")
        ax.set_title(title)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)


def parameter_checksum(model: torch.nn.Module) -> float:
    return float(sum(p.detach().double().sum() for p in model.parameters()))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dap.train", description=__doc__.split("\n")[0])
    p.add_argument("--config", default=None, help="tiny | tiny-nodta | small | paper | PATH to a JSON config (default tiny-nodta)")
    p.add_argument("--data", type=Path, default=None, help="KITTI-layout data root (default: embedded synthetic set)")
    p.add_argument("--train-sequences", nargs="+", default=None)
    p.add_argument("--test-sequences", nargs="+", default=None)
    p.add_argument("--val-fraction", type=float, default=0.1, help="tail of each training sequence held out for validation")
    p.add_argument("--stride", type=int, default=1, help="training window stride in frames (1 = every window)")
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None, help="global batch size (split over ranks)")
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/<config>-<time> in the working directory, or under $DAP_RUNS_DIR)")
    p.add_argument("--resume", type=Path, default=None, help="run folder to continue from its last checkpoint")
    p.add_argument("--init", type=Path, default=None,
                   help="start from these exported weights (a .safetensors of the same architecture) instead of a random init")
    p.add_argument("--train-only", nargs="+", default=None, metavar="PREFIX",
                   help="train only the parameters under these name prefixes (e.g. decoder.uncertainty: the "
                        "covariance head of an --init model); the rest is frozen and runs in eval mode")
    p.add_argument("--checkpoint-every", type=int, default=0, help="also checkpoint every N steps (0: per epoch only)")
    p.add_argument("--max-steps", type=int, default=0, help="stop after N optimizer steps in total (0: no limit)")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    p.add_argument("--no-eval", action="store_true", help="skip the test-set evaluation at the end")
    p.add_argument("--dry-run", action="store_true", help="print the parameter count, run one forward+backward, exit")
    p.add_argument("--quiet", action="store_true")
    return add_debug_flag(p)


def dry_run(cfg: dict[str, Any], batch_size: int, device: str) -> int:
    """One forward + backward on random inputs: shapes and the parameter count."""
    model = DAPPose(cfg).to(device).train()
    n_pairs, n_shifts = cfg["seq_len"] - 1, cfg["offset_max"] - cfg["offset_min"] + 1
    g = torch.Generator().manual_seed(0)
    images = torch.rand(batch_size, cfg["seq_len"], 3, cfg["image_height"], cfg["image_width"], generator=g)
    imu = torch.randn(batch_size, n_pairs, n_shifts, cfg["imu_per_frame"] + 1, 6, generator=g)
    gnss = torch.randn(batch_size, n_pairs, 4, generator=g)
    start = time.time()
    out = model(images.to(device), imu.to(device), gnss.to(device))
    out["pose"].square().mean().backward()
    print(f"config {cfg['name']}: {count_parameters(model):,} parameters")
    print(f"forward+backward of batch {batch_size}: {time.time() - start:.2f} s; pose {tuple(out['pose'].shape)}")
    return 0


# ----------------------------------------------------------------------------- the run's steps


@dataclass
class Run:
    """A run: its config, run.json's info, its folder, and the checkpoint it resumes from."""

    cfg: dict[str, Any]
    info: dict[str, Any]
    dir: Path
    resume: dict[str, Any] | None = None


@dataclass
class Data:
    root: Path
    train_seqs: list[KittiSequence]
    train_ranges: dict[str, tuple[int, int | None]]  # each training sequence's training frames
    train_set: WindowDataset
    val_set: WindowDataset


@dataclass
class Progress:
    """Where training stands; all of it goes into every checkpoint."""

    epoch: int = 0           # the epoch in progress
    batches_done: int = 0    # batches of that epoch already trained (a mid-epoch checkpoint)
    global_step: int = 0
    best_val: float = math.inf
    sums: dict[str, float] = field(default_factory=dict)  # the epoch's running loss sums ...
    count: int = 0                                         # ... over this many batches


@dataclass
class Training:
    model: DAPPose
    net: torch.nn.Module     # the model, or its DistributedDataParallel wrapper
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.CosineAnnealingWarmRestarts
    progress: Progress
    sampler: DistributedSampler
    val_loader: DataLoader
    per_rank_batch: int
    steps_per_epoch: int


def prepare_run(args: argparse.Namespace, argv: list[str] | None) -> Run:
    """A new run from the command line, or the run that --resume continues."""
    if args.resume is not None:
        ckpt = args.resume / "last.pt"
        if not ckpt.exists():
            raise SystemExit(f"--resume {args.resume}: no last.pt there")
        try:
            state = load_checkpoint(ckpt, require=("config", "model", *TRAINING_KEYS))
        except CheckpointError as exc:
            raise SystemExit(f"error: --resume: {exc}") from None
        return Run(state["config"], state["run"], args.resume, state)
    cfg = load_config(args.config or DEFAULT_CONFIG)
    refuse_filter_step_augmentation(cfg)
    for key, value in (("epochs", args.epochs), ("batch_size", args.batch_size), ("lr", args.lr)):
        if value is not None:
            cfg["train"][key] = value
    if args.train_only:
        cfg["train"]["train_only"] = list(args.train_only)
    embedded = args.data is None
    info = {
        "seed": args.seed,
        "git_commit": git_commit() or "unknown",
        "data": None if embedded else str(args.data),
        "embedded_default": embedded,
        "train_sequences": args.train_sequences or (DEFAULT_TRAIN if embedded else KITTI_TRAIN),
        "test_sequences": args.test_sequences or (DEFAULT_TEST if embedded else KITTI_TEST),
        "val_fraction": args.val_fraction,
        "stride": args.stride,
        "init": None if args.init is None else str(args.init),
        "device": args.device,
        "command": " ".join([Path(sys.executable).name, "-m", "dap.train", *(argv if argv is not None else sys.argv[1:])]),
        "started": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    run_dir = args.out or runs_root() / f"{cfg['name']}-{time.strftime('%Y%m%d-%H%M%S')}"
    return Run(cfg, info, run_dir)


def load_data(run: Run, quiet: bool) -> Data:
    """Training and validation windows; validation = the tail of every training sequence."""
    cfg, info = run.cfg, run.info
    root = Path(info["data"]) if info["data"] else ensure_default_data(cfg, quiet)
    if info["data"] is None:
        info["data_generated"] = str(root)
    train_seqs = [load_sequence(root, n) for n in info["train_sequences"]]
    ranges = {s.name: split_frame_range(s.num_frames, info["val_fraction"], cfg["seq_len"]) for s in train_seqs}
    delays: dict[str, Any] = {"random_delay": True} if cfg["use_dta"] else {"delay": 0}
    if cfg["use_dta"]:
        # The DTA's target is the IMU's real offset: the injected delay plus the lag the
        # data set's IMU already has (measured on the training frames' ground truth).
        if "imu_lag" not in info:
            info["imu_lag"] = {s.name: measure_imu_lag(s, ranges[s.name][0]) for s in train_seqs}
        delays["imu_lag"] = info["imu_lag"]
    seed = info["seed"]
    train_ranges = {n: r[0] for n, r in ranges.items()}
    train_set = WindowDataset.from_config(train_seqs, cfg, frame_range=train_ranges,
                                          stride=info.get("stride", 1), seed=seed, **delays)
    val_set = WindowDataset.from_config(train_seqs, cfg, frame_range={n: r[1] for n, r in ranges.items()},
                                        seed=seed + 1, **delays)
    return Data(root, train_seqs, train_ranges, train_set, val_set)


def write_run_files(run: Run) -> None:
    run.dir.mkdir(parents=True, exist_ok=True)
    (run.dir / "config.json").write_text(json.dumps(run.cfg, indent=2))
    (run.dir / "run.json").write_text(json.dumps(run.info, indent=2))


def init_from_weights(model: DAPPose, path: Path, fresh: Sequence[str] = ()) -> None:
    """Load an export's tensors into a fresh model (fine-tuning); every tensor must match,
    except that tensors under a `fresh` prefix the file does not have keep their new
    initialisation (train.train_only: a head added to a trained model)."""
    try:
        tensors, _, _ = read_weights(path)
    except (OSError, ValueError) as exc:
        raise SystemExit(f"error: --init {path}: {' '.join(str(exc).split())[:300]}") from None
    device = next(model.parameters()).device
    tensors = {k: v.to(device) for k, v in tensors.items()}
    for name, value in model.state_dict().items():
        if name not in tensors and any(name.startswith(prefix) for prefix in fresh):
            tensors[name] = value
    try:
        load_weights_into(model, tensors)
    except RuntimeError as exc:
        raise SystemExit(f"error: --init {path}: not this architecture ({' '.join(str(exc).split())[:300]})") from None


def trainable_prefixes(cfg: dict[str, Any]) -> tuple[str, ...]:
    """train.train_only: parameter-name prefixes (e.g. "decoder.uncertainty") that alone are
    trained; the rest of the model is frozen and runs in eval mode (no dropout, hard DTA),
    as it will at inference. Empty = everything trains."""
    value = cfg["train"].get("train_only", [])
    if not (isinstance(value, list) and all(isinstance(v, str) and v for v in value)):
        raise ValueError(f"train.train_only must be a list of parameter-name prefixes, got {value!r}")
    return tuple(value)


def set_train_mode(model: torch.nn.Module, cfg: dict[str, Any]) -> None:
    """Train mode, or with train.train_only eval mode throughout (the frozen modules run as
    at inference; the trained heads have no dropout or noise)."""
    model.train(not trainable_prefixes(cfg))


def build_training(run: Run, data: Data, device: str, ddp: Dist, workers: int) -> Training:
    """Model, optimizer, scheduler and samplers, restored from run.resume when resuming."""
    tcfg, seed = run.cfg["train"], run.info["seed"]
    model = DAPPose(run.cfg).to(device)
    if model.inertial.normalize and run.resume is None:
        # Input normalisation from the training frames only (a resume restores it).
        mean, std = imu_channel_statistics(data.train_seqs, data.train_ranges)
        model.inertial.set_statistics(torch.from_numpy(mean), torch.from_numpy(std))
        run.info["imu_statistics"] = {"mean": mean.tolist(), "std": std.tolist()}
    train_only = trainable_prefixes(run.cfg)
    if run.info.get("init") and run.resume is None:
        init_from_weights(model, Path(run.info["init"]), train_only)
    if train_only:
        for name, param in model.named_parameters():
            param.requires_grad_(any(name.startswith(prefix) for prefix in train_only))
    params = [param for param in model.parameters() if param.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=tcfg["lr"], weight_decay=tcfg.get("weight_decay", 0.01))
    scheduler = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(optimizer, T_0=tcfg["restart_period"])
    progress = Progress()
    if run.resume is not None:
        state = run.resume
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        progress = Progress(state["epoch"], state["batches_done"], state["global_step"], state["best_val"],
                            dict(state.get("epoch_sums", {})), int(state.get("epoch_count", 0)))
        set_rng_state(state["rng"][ddp.rank] if ddp.world > 1 else state["rng"][0])
        if ddp.main:
            print(f"resuming {run.dir} at epoch {progress.epoch}, batch {progress.batches_done}, "
                  f"step {progress.global_step}")
    net: torch.nn.Module = model
    if ddp.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[ddp.local_rank] if device.startswith("cuda") else None)
    per_rank_batch = max(1, tcfg["batch_size"] // ddp.world)
    sampler = DistributedSampler(data.train_set, num_replicas=ddp.world, rank=ddp.rank, shuffle=True, seed=seed,
                                 drop_last=True)
    val_loader = DataLoader(data.val_set, batch_size=per_rank_batch, shuffle=False, num_workers=workers,
                            generator=torch.Generator().manual_seed(seed))
    steps_per_epoch = math.ceil(len(sampler) / per_rank_batch)
    return Training(model, net, optimizer, scheduler, progress, sampler, val_loader, per_rank_batch, steps_per_epoch)


def save_training(run: Run, t: Training, ddp: Dist, name: str = "last.pt") -> None:
    """Checkpoint run.dir/name. Every rank's RNG state is gathered, so a resumed DDP run
    continues each rank exactly; collective, so every rank must call it."""
    states = [rng_state()]
    if ddp.world > 1:
        states = [None] * ddp.world
        dist.all_gather_object(states, rng_state())
    if not ddp.main:
        return
    p = t.progress
    save_checkpoint(run.dir / name, {
        "config": run.cfg, "run": run.info, "model": t.model.state_dict(), "optimizer": t.optimizer.state_dict(),
        "scheduler": t.scheduler.state_dict(), "epoch": p.epoch, "batches_done": p.batches_done,
        "global_step": p.global_step, "best_val": p.best_val, "rng": states,
        # The partial epoch's loss sums, so a resumed epoch logs the same means.
        "epoch_sums": p.sums, "epoch_count": p.count,
    })


def train_epoch(run: Run, t: Training, data: Data, ddp: Dist, device: str, args: argparse.Namespace) -> bool:
    """Train the rest of epoch t.progress.epoch; True when --max-steps stopped it."""
    p, cfg = t.progress, run.cfg
    data.train_set.set_epoch(p.epoch)
    batches = epoch_batches(t.sampler, t.per_rank_batch, p.epoch, p.batches_done)
    # A private generator: creating a DataLoader iterator draws a seed from the global
    # RNG otherwise, which would shift dropout / Gumbel noise after a mid-epoch resume.
    loader = DataLoader(data.train_set, batch_sampler=batches, num_workers=args.workers,
                        generator=torch.Generator().manual_seed(run.info["seed"] + p.epoch))
    set_train_mode(t.net, run.cfg)
    bar = tqdm(loader, desc=f"epoch {p.epoch + 1}/{cfg['train']['epochs']}", disable=args.quiet or not ddp.main,
               initial=p.batches_done, total=t.steps_per_epoch)
    for batch in bar:
        # seeded by the step, so a resumed run draws the same augmentation
        batch = augment_gnss(batch, cfg, torch.Generator().manual_seed(run.info["seed"] * 1_000_003 + p.global_step))
        loss, parts = forward_loss(t.net, to_device(batch, device), cfg)
        t.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(t.model.parameters(), cfg["train"].get("grad_clip", 5.0))
        t.optimizer.step()
        p.batches_done += 1
        t.scheduler.step(p.epoch + p.batches_done / t.steps_per_epoch)
        p.global_step += 1
        for k, v in {"loss": float(loss.detach()), **parts}.items():
            p.sums[k] = p.sums.get(k, 0.0) + v
        p.count += 1
        bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
        stop = bool(args.max_steps and p.global_step >= args.max_steps)
        if stop or (args.checkpoint_every and p.global_step % args.checkpoint_every == 0):
            save_training(run, t, ddp)
        if stop:
            return True
    return False


def finish_epoch(run: Run, t: Training, ddp: Dist, device: str, seconds: float) -> None:
    """Validation loss, best / last checkpoints, a metrics.csv row and the curves."""
    p = t.progress
    val = validation_loss(t.model, t.val_loader, run.cfg, device)
    set_train_mode(t.net, run.cfg)
    epoch = p.epoch
    row = {"epoch": epoch + 1, "lr": t.optimizer.param_groups[0]["lr"], "seconds": round(seconds, 2)}
    row.update({f"train_{k}": v / max(p.count, 1) for k, v in p.sums.items()})
    row.update({f"val_{k}": v for k, v in val.items()})
    p.epoch, p.batches_done, p.sums, p.count = epoch + 1, 0, {}, 0
    if val["loss"] < p.best_val:
        p.best_val = val["loss"]
        save_training(run, t, ddp, "best.pt")
    save_training(run, t, ddp)
    if not ddp.main:
        return
    metrics_csv = run.dir / "metrics.csv"
    with open(metrics_csv, "w" if epoch == 0 else "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        if epoch == 0 or f.tell() == 0:
            writer.writeheader()
        writer.writerow(row)
    plot_curves(metrics_csv, run.dir / "curves.png")
    print(f"epoch {epoch + 1}: train {row['train_loss']:.4f}  val {val['loss']:.4f}  ({row['seconds']} s)")


def check_ddp_replicas(run: Run, model: DAPPose, ddp: Dist) -> None:
    """Sanity check that DDP kept every rank's weights identical; ends the process group."""
    sums_all = [None] * ddp.world
    dist.all_gather_object(sums_all, parameter_checksum(model))
    if ddp.main:
        (run.dir / "ddp_check.json").write_text(json.dumps({"parameter_checksums": sums_all}))
        if len(set(sums_all)) != 1:
            raise RuntimeError(f"DDP ranks diverged: parameter checksums {sums_all}")
    dist.barrier()
    dist.destroy_process_group()


def evaluate_best(run: Run, data: Data, device: str, quiet: bool) -> None:
    """The held-out test sequences, scored with the best checkpoint by validation loss."""
    from dap.evaluate import add_baselines, evaluate_sequences, format_summary

    best_model, _, _ = load_checkpoint_model(run.dir / "best.pt", device=device)
    test_seqs = [load_sequence(data.root, n) for n in run.info["test_sequences"]]
    summary = evaluate_sequences(best_model, test_seqs, run.cfg, delay=0, out_dir=run.dir / "eval", device=device,
                                 progress=not quiet)
    add_baselines(summary, run.cfg, test_seqs, data.train_seqs, run.info["seed"], device)
    (run.dir / "eval" / "metrics.json").write_text(json.dumps(summary, indent=2))
    print("held-out test sequences (best checkpoint by validation loss):")
    print(format_summary(summary))
    print(f"run folder: {run.dir}")


# ----------------------------------------------------------------------------- main


def choose_split(args: argparse.Namespace) -> None:
    """--data without --train-sequences / --test-sequences: the KITTI protocol's sequences
    that the data set holds (a note says which it lacks); a UserError naming what is
    missing and how to pass the split when a side has none, or a named sequence is absent."""
    if args.data is None or args.resume is not None:
        return
    if not args.data.is_dir():
        raise UserError(f"--data {args.data}: {'not a directory' if args.data.exists() else 'no such directory'}")
    have = list_sequences(args.data)
    if not have:
        raise UserError(f"--data {args.data}: no sequence (no sequences/XX/times.txt)")
    for flag, names in (("--train-sequences", args.train_sequences), ("--test-sequences", args.test_sequences)):
        missing = [n for n in names or () if n not in have]
        if missing:
            raise UserError(f"{flag}: --data {args.data} has no sequence {' '.join(missing)} "
                            f"(it has {' '.join(have)})")
    example = (f"--train-sequences {' '.join(have[:-1]) or have[0]} --test-sequences {have[-1]}")
    lacking = []
    for side, protocol, other in (("train", KITTI_TRAIN, args.test_sequences), ("test", KITTI_TEST, args.train_sequences)):
        if getattr(args, f"{side}_sequences"):
            continue
        chosen = [n for n in protocol if n in have and n not in (other or ())]
        if not chosen:
            raise UserError(f"--data {args.data} has none of the KITTI {side} sequences {' '.join(protocol)} "
                            f"(it has {' '.join(have)}); pass the split, e.g. {example}")
        lacking += [n for n in protocol if n not in have]
        setattr(args, f"{side}_sequences", chosen)
    if lacking:
        print(f"note: --data {args.data} lacks KITTI sequence(s) {' '.join(lacking)}: training on "
              f"{' '.join(args.train_sequences)}, testing on {' '.join(args.test_sequences)} "
              "(--train-sequences / --test-sequences choose)", file=sys.stderr)


@command
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    choose_split(args)  # errors of the input end in one line `error: ...` (dap.cli)
    run = prepare_run(args, argv)
    if args.dry_run:
        return dry_run(run.cfg, args.batch_size or 1, args.device)

    ddp = init_distributed(args.device)
    device = f"cuda:{ddp.local_rank}" if args.device.startswith("cuda") else args.device
    seed_everything(run.info["seed"])
    data = load_data(run, quiet=args.quiet or not ddp.main)
    if ddp.main:
        write_run_files(run)
    t = build_training(run, data, device, ddp, args.workers)
    if ddp.main:
        print(f"config {run.cfg['name']} ({count_parameters(t.model):,} parameters), data {data.root}, "
              f"{len(data.train_set)} train / {len(data.val_set)} val windows, {ddp.world} process(es), "
              f"run folder {run.dir}")

    if t.model.prior.enabled and t.progress.global_step == 0 and not (run.dir / "best.pt").exists():
        # With the motion prior the untrained model is the learning-free fusion: it is a
        # checkpoint candidate too, so training is kept only where validation says it helps.
        val = validation_loss(t.model, t.val_loader, run.cfg, device)
        t.progress.best_val = val["loss"]
        save_training(run, t, ddp, "best.pt")
        if ddp.main:
            start_model = "the --init weights" if run.info.get("init") else "the prior alone"
            print(f"epoch 0 ({start_model}): val {val['loss']:.4f}")
    stopped = False
    while not stopped and t.progress.epoch < run.cfg["train"]["epochs"]:
        start = time.time()
        stopped = train_epoch(run, t, data, ddp, device, args)
        if not stopped:
            finish_epoch(run, t, ddp, device, time.time() - start)

    if ddp.world > 1:
        check_ddp_replicas(run, t.model, ddp)
    if not (stopped or args.no_eval or not ddp.main):
        evaluate_best(run, data, device, args.quiet)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
