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
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, DistributedSampler
from tqdm import tqdm

from dap.config import load_config
from dap.baselines import measure_imu_lag
from dap.data.kitti import KittiSequence, load_sequence
from dap.data.windows import WindowDataset, imu_channel_statistics, split_frame_range
from dap.losses import total_loss
from dap.model import DAPPose, count_parameters

REPO_ROOT = Path(__file__).resolve().parents[2]
CHECKPOINT_VERSION = 1

# The embedded default: procedural sequences, tiny config, a few minutes on 2 CPU cores.
DEFAULT_DATA_DIR = REPO_ROOT / "data" / "synthetic-default"
DEFAULT_TRAIN = ["00", "01", "02", "03"]
DEFAULT_TEST = ["04", "05"]
DEFAULT_FRAMES = 400

# The KITTI odometry protocol (DESIGN.md section 5).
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


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10)
        return out.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def ensure_default_data(cfg: dict[str, Any], quiet: bool) -> Path:
    """Generate the embedded default data set once; later runs reuse it."""
    from dap.data.generate import generate_dataset

    out = DEFAULT_DATA_DIR.with_name(f"{DEFAULT_DATA_DIR.name}-{cfg['image_height']}x{cfg['image_width']}")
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


# ----------------------------------------------------------------------------- checkpoints


def save_checkpoint_atomic(path: Path, state: dict[str, Any]) -> None:
    """Write to a temp file in the same folder, fsync, then rename: a kill never leaves half a file."""
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_checkpoint_model(path: Path, device: str = "cpu") -> tuple[DAPPose, dict[str, Any], dict[str, Any]]:
    """Model (eval mode), config and run info from a checkpoint written by this module."""
    state = torch.load(path, map_location=device, weights_only=False)
    if state.get("format") != "dap-pose-checkpoint":
        raise ValueError(f"{path}: not a dap-pose training checkpoint")
    cfg = state["config"]
    model = DAPPose(cfg).to(device)
    model.load_state_dict(state["model"])
    model.eval()
    return model, cfg, state.get("run", {})


def rng_state() -> dict[str, Any]:
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}


def set_rng_state(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])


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
    out = model(batch["images"], batch["imu"], batch["gnss"], imu_valid=batch["imu_valid"], pair_dt=batch.get("pair_dt"))
    loss, parts = total_loss(out, batch, cfg["loss"])
    return loss, {k: float(v) for k, v in parts.items()}


@torch.no_grad()
def validation_loss(model: torch.nn.Module, loader: DataLoader, cfg: dict[str, Any], device: str) -> dict[str, float]:
    """Mean loss over the validation windows, in eval mode (hard-argmax DTA)."""
    model.eval()
    sums: dict[str, float] = {}
    count = 0
    for batch in loader:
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
    p.add_argument("--config", default=None, help="tiny | small | paper | PATH to a JSON config (default tiny)")
    p.add_argument("--data", type=Path, default=None, help="KITTI-layout data root (default: embedded synthetic set)")
    p.add_argument("--train-sequences", nargs="+", default=None)
    p.add_argument("--test-sequences", nargs="+", default=None)
    p.add_argument("--val-fraction", type=float, default=0.1, help="tail of each training sequence held out for validation")
    p.add_argument("--stride", type=int, default=1, help="training window stride in frames (1 = every window)")
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None, help="global batch size (split over ranks)")
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/<config>-<time>)")
    p.add_argument("--resume", type=Path, default=None, help="run folder to continue from its last checkpoint")
    p.add_argument("--checkpoint-every", type=int, default=0, help="also checkpoint every N steps (0: per epoch only)")
    p.add_argument("--max-steps", type=int, default=0, help="stop after N optimizer steps in total (0: no limit)")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    p.add_argument("--no-eval", action="store_true", help="skip the test-set evaluation at the end")
    p.add_argument("--dry-run", action="store_true", help="print the parameter count, run one forward+backward, exit")
    p.add_argument("--quiet", action="store_true")
    return p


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


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    resume_state: dict[str, Any] | None = None
    if args.resume is not None:
        ckpt = args.resume / "last.pt"
        if not ckpt.exists():
            raise SystemExit(f"--resume {args.resume}: no last.pt there")
        resume_state = torch.load(ckpt, map_location="cpu", weights_only=False)
        run_info = resume_state["run"]
        cfg = resume_state["config"]
        run_dir = args.resume
    else:
        cfg = load_config(args.config or "tiny")
        tcfg = cfg["train"]
        for key, value in (("epochs", args.epochs), ("batch_size", args.batch_size), ("lr", args.lr)):
            if value is not None:
                tcfg[key] = value
        embedded = args.data is None
        run_info = {
            "seed": args.seed,
            "git_commit": git_commit(),
            "data": None if embedded else str(args.data),
            "embedded_default": embedded,
            "train_sequences": args.train_sequences or (DEFAULT_TRAIN if embedded else KITTI_TRAIN),
            "test_sequences": args.test_sequences or (DEFAULT_TEST if embedded else KITTI_TEST),
            "val_fraction": args.val_fraction,
            "stride": args.stride,
            "device": args.device,
            "command": " ".join([Path(sys.executable).name, "-m", "dap.train", *(argv if argv is not None else sys.argv[1:])]),
            "started": time.strftime("%Y-%m-%d %H:%M:%S"),
        }
        run_dir = args.out or REPO_ROOT / "runs" / f"{cfg['name']}-{time.strftime('%Y%m%d-%H%M%S')}"

    if args.dry_run:
        return dry_run(cfg, args.batch_size or 1, args.device)

    ddp = init_distributed(args.device)
    device = f"cuda:{ddp.local_rank}" if args.device.startswith("cuda") else args.device
    tcfg = cfg["train"]
    seed = run_info["seed"]
    seed_everything(seed)

    data_root = Path(run_info["data"]) if run_info["data"] else ensure_default_data(cfg, args.quiet or not ddp.main)
    if run_info["data"] is None:
        run_info["data_generated"] = str(data_root)
    train_seqs = [load_sequence(data_root, n) for n in run_info["train_sequences"]]
    random_delay = bool(cfg["use_dta"])
    # Validation = the tail of every training sequence; the test sequences select nothing.
    ranges = {s.name: split_frame_range(s.num_frames, run_info["val_fraction"], cfg["seq_len"]) for s in train_seqs}
    delays = {"random_delay": True} if random_delay else {"delay": 0}
    if random_delay:
        # The DTA's target is the IMU's real offset: the injected delay plus the lag the
        # data set's IMU already has (measured on the training frames' ground truth).
        if "imu_lag" not in run_info:
            run_info["imu_lag"] = {s.name: measure_imu_lag(s, ranges[s.name][0]) for s in train_seqs}
        delays["imu_lag"] = run_info["imu_lag"]
    train_set = WindowDataset.from_config(train_seqs, cfg, frame_range={n: r[0] for n, r in ranges.items()},
                                          stride=run_info.get("stride", 1), seed=seed, **delays)
    val_set = WindowDataset.from_config(train_seqs, cfg, frame_range={n: r[1] for n, r in ranges.items()},
                                        seed=seed + 1, **delays)

    if ddp.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(json.dumps(cfg, indent=2))
        (run_dir / "run.json").write_text(json.dumps(run_info, indent=2))

    model = DAPPose(cfg).to(device)
    if model.inertial.normalize and resume_state is None:
        mean, std = imu_channel_statistics(train_seqs, {n: r[0] for n, r in ranges.items()})
        model.inertial.set_statistics(torch.from_numpy(mean), torch.from_numpy(std))
        run_info["imu_statistics"] = {"mean": mean.tolist(), "std": std.tolist()}
    optimizer = torch.optim.AdamW(model.parameters(), lr=tcfg["lr"], weight_decay=tcfg.get("weight_decay", 0.01))
    scheduler = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(optimizer, T_0=tcfg["restart_period"])
    start_epoch, skip_batches, global_step, best_val = 0, 0, 0, math.inf
    resumed_sums: tuple[dict[str, float], int] = ({}, 0)
    if resume_state is not None:
        model.load_state_dict(resume_state["model"])
        optimizer.load_state_dict(resume_state["optimizer"])
        scheduler.load_state_dict(resume_state["scheduler"])
        start_epoch, skip_batches = resume_state["epoch"], resume_state["batches_done"]
        resumed_sums = (dict(resume_state.get("epoch_sums", {})), int(resume_state.get("epoch_count", 0)))
        global_step, best_val = resume_state["global_step"], resume_state["best_val"]
        set_rng_state(resume_state["rng"][ddp.rank] if ddp.world > 1 else resume_state["rng"][0])
        if ddp.main:
            print(f"resuming {run_dir} at epoch {start_epoch}, batch {skip_batches}, step {global_step}")
    net: torch.nn.Module = model
    if ddp.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[ddp.local_rank] if device.startswith("cuda") else None)

    per_rank_batch = max(1, tcfg["batch_size"] // ddp.world)
    sampler = DistributedSampler(train_set, num_replicas=ddp.world, rank=ddp.rank, shuffle=True, seed=seed, drop_last=True)
    val_loader = DataLoader(val_set, batch_size=per_rank_batch, shuffle=False, num_workers=args.workers,
                            generator=torch.Generator().manual_seed(seed))
    steps_per_epoch = len(sampler) // per_rank_batch + (1 if len(sampler) % per_rank_batch else 0)
    metrics_csv = run_dir / "metrics.csv"
    if ddp.main:
        print(
            f"config {cfg['name']} ({count_parameters(model):,} parameters), data {data_root}, "
            f"{len(train_set)} train / {len(val_set)} val windows, {ddp.world} process(es), run folder {run_dir}"
        )

    def checkpoint(epoch: int, batches_done: int, name: str = "last.pt", running: tuple[dict, int] = ({}, 0)) -> None:
        # Every rank's RNG state is gathered so a resumed DDP run continues each rank exactly.
        states = [rng_state()]
        if ddp.world > 1:
            states = [None] * ddp.world
            dist.all_gather_object(states, rng_state())
        if ddp.main:
            save_checkpoint_atomic(
                run_dir / name,
                {
                    "format": "dap-pose-checkpoint",
                    "version": CHECKPOINT_VERSION,
                    "config": cfg,
                    "run": run_info,
                    "model": model.state_dict(),
                    "optimizer": optimizer.state_dict(),
                    "scheduler": scheduler.state_dict(),
                    "epoch": epoch,
                    "batches_done": batches_done,
                    "global_step": global_step,
                    "best_val": best_val,
                    "rng": states,
                    # The partial epoch's loss sums, so a resumed epoch logs the same means.
                    "epoch_sums": running[0],
                    "epoch_count": running[1],
                },
            )

    stopped = False
    for epoch in range(start_epoch, tcfg["epochs"]):
        epoch_start = time.time()
        train_set.set_epoch(epoch)
        batches = epoch_batches(sampler, per_rank_batch, epoch, skip_batches)
        done_before = skip_batches
        skip_batches = 0
        # A private generator: creating a DataLoader iterator draws a seed from the global
        # RNG otherwise, which would shift dropout / Gumbel noise after a mid-epoch resume.
        loader = DataLoader(train_set, batch_sampler=batches, num_workers=args.workers,
                            generator=torch.Generator().manual_seed(seed + epoch))
        net.train()
        sums, count = resumed_sums
        resumed_sums = ({}, 0)
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{tcfg['epochs']}", disable=args.quiet or not ddp.main, initial=done_before, total=steps_per_epoch)
        for i, batch in enumerate(bar, start=done_before):
            batch = to_device(batch, device)
            loss, parts = forward_loss(net, batch, cfg)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.get("grad_clip", 5.0))
            optimizer.step()
            scheduler.step(epoch + (i + 1) / steps_per_epoch)
            global_step += 1
            for k, v in {"loss": float(loss.detach()), **parts}.items():
                sums[k] = sums.get(k, 0.0) + v
            count += 1
            bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
            if args.checkpoint_every and global_step % args.checkpoint_every == 0:
                checkpoint(epoch, i + 1, running=(sums, count))
            if args.max_steps and global_step >= args.max_steps:
                stopped = True
                checkpoint(epoch, i + 1, running=(sums, count))
                break
        if stopped:
            break
        val = validation_loss(model, val_loader, cfg, device)
        net.train()
        row = {"epoch": epoch + 1, "lr": optimizer.param_groups[0]["lr"], "seconds": round(time.time() - epoch_start, 2)}
        row.update({f"train_{k}": v / max(count, 1) for k, v in sums.items()})
        row.update({f"val_{k}": v for k, v in val.items()})
        if val["loss"] < best_val:
            best_val = val["loss"]
            checkpoint(epoch + 1, 0, "best.pt")
        checkpoint(epoch + 1, 0)
        if ddp.main:
            new = not metrics_csv.exists() or epoch == 0
            with open(metrics_csv, "w" if epoch == 0 else "a", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=list(row))
                if new:
                    writer.writeheader()
                writer.writerow(row)
            plot_curves(metrics_csv, run_dir / "curves.png")
            print(f"epoch {epoch + 1}: train {row['train_loss']:.4f}  val {val['loss']:.4f}  ({row['seconds']} s)")

    if ddp.world > 1:
        # Sanity check that DDP kept every rank's weights identical.
        sums_all = [None] * ddp.world
        dist.all_gather_object(sums_all, parameter_checksum(model))
        if ddp.main:
            (run_dir / "ddp_check.json").write_text(json.dumps({"parameter_checksums": sums_all}))
            if len(set(sums_all)) != 1:
                raise RuntimeError(f"DDP ranks diverged: parameter checksums {sums_all}")
        dist.barrier()
        dist.destroy_process_group()

    if stopped or args.no_eval or not ddp.main:
        return 0
    from dap.evaluate import add_baselines, evaluate_sequences, format_summary

    best_model, _, _ = load_checkpoint_model(run_dir / "best.pt", device=device)
    test_seqs = [load_sequence(data_root, n) for n in run_info["test_sequences"]]
    summary = evaluate_sequences(best_model, test_seqs, cfg, delay=0, out_dir=run_dir / "eval", device=device, progress=not args.quiet)
    add_baselines(summary, cfg, test_seqs, train_seqs, seed, device)
    (run_dir / "eval" / "metrics.json").write_text(json.dumps(summary, indent=2))
    print("held-out test sequences (best checkpoint by validation loss):")
    print(format_summary(summary))
    print(f"run folder: {run_dir}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
