"""The paper's Table I and Table II with one command: `python -m dap.experiments`.

    python -m dap.experiments --table all --data data/semireal-64x128 --out experiments/ \
        --seeds 0 1 --epochs 4 --stride 6 --threads 1
    python -m dap.experiments --quick --out /tmp/exp          # minutes-long smoke version

Table I (modalities, no injected delay): DAP-Pose VIG (config `tiny-nodta`, DTA off), the
same config with modalities "VI" (no GNSS), and the learning-free fusions the evaluator
computes (gyro integration; gyro + GNSS steps, dap.baselines). Table II (IMU delays): VIG
without DTA (`tiny-nodta`) and with DTA (`tiny`), each evaluated at IMU delays 0, +0.1,
+0.2, -0.1 and -0.2 s, with the DTA's stream-level offset estimate against the true offset
(the injected delay plus the data set's own IMU lag). Columns: the test sequences
(05 / 07 / 10 on KITTI-layout data) and their mean, t_rel % / r_rel deg per 100 m. The
paper's numbers are printed beside ours and labelled: theirs are real KITTI, ours are
whatever --data holds (the semi-real set: rendered images along real KITTI trajectories,
real KITTI IMU, simulated GNSS).

Every (model, seed) is trained once: its run folder OUT/runs/<model>-seed<k>-<hash> is named
by a hash of the config JSON, the data path and a cheap fingerprint of its files (names,
sizes and mtimes of times.txt / poses / imus / gnss / calib and the image counts), the seed
and the training arguments (epochs, stride, splits; not --threads or the device). A rerun
reuses finished runs, resumes partial ones from their last.pt (`dap.train --resume`) and
reads each finished evaluation from its JSON cache next to the run (runs/.../experiments-eval/).

Outputs in OUT: tables.md (both tables, generated, with the command, data, seeds and the
wall time of each training), results.json (every number), table1.png / table2.png (grouped
bar charts), manifest.json (per trained model: config, data, seed, git commit, run folder,
scores, exported weights). `--docs FILE` copies tables.md (and the charts) there;
`--export-models DIR` writes every trained best checkpoint as DIR/<model>-seed<k>.safetensors.
"""

from __future__ import annotations

import argparse
import gc
import hashlib
import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from dap.checkpoint import git_commit, load_checkpoint_model
from dap.cli import UserError, add_debug_flag, command
from dap.config import config_to_json, copy_config, load_config
from dap.data.kitti import KittiSequence, gnss_path, image_dir, imu_path, load_sequence, poses_path, times_path
from dap.evaluate import evaluate_sequences, learning_free_errors
from dap.timing import IMU_RATE_HZ
from dap.train import KITTI_TEST, KITTI_TRAIN

# ----------------------------------------------------------------------------- what is run

PAPER_LABEL = "paper (real KITTI)"
OURS_LABEL = "ours"


@dataclass(frozen=True)
class ModelSpec:
    """A trained model of the tables: a config name plus top-level overrides."""

    key: str                       # run-folder and export name
    label: str                     # row label in the tables
    config: str                    # a dap.config name
    overrides: tuple[tuple[str, Any], ...] = ()

    def build_config(self) -> dict[str, Any]:
        cfg = load_config(self.config)
        return copy_config(cfg, **dict(self.overrides)) if self.overrides else cfg


MODELS: dict[str, ModelSpec] = {
    "vig-nodta": ModelSpec("vig-nodta", "VIG (the paper's DAP-Pose; DTA off)", "tiny-nodta"),
    # The VI variant of the same config: the motion prior's GNSS translation is off
    # (dap.model.motion_prior), the BCF's G branch takes the visual features.
    "vi-nodta": ModelSpec("vi-nodta", "VI (the paper's Ours-VI; DTA off)", "tiny-nodta",
                          (("modalities", "VI"), ("name", "tiny-nodta-VI"))),
    "vig-dta": ModelSpec("vig-dta", "VIG w/ DTA", "tiny"),
}
# Table rows -> model keys (Table I's VIG and Table II's "w/o DTA" are the same training).
TABLE1_MODELS = ("vig-nodta", "vi-nodta")
TABLE2_MODELS = ("vig-nodta", "vig-dta")
TABLE2_LABELS = {"vig-nodta": "VIG w/o DTA", "vig-dta": "VIG w/ DTA"}
BASELINE_ROWS = {"gyro": "gyro integration (learning-free; translation = ground truth)",
                 "gyro_gnss": "gyro + GNSS steps (learning-free)"}
TABLE2_DELAYS = (0.0, 0.1, 0.2, -0.1, -0.2)  # seconds; the paper's three first

# The paper's numbers (real KITTI 05/07/10 means), printed beside ours.
PAPER_TABLE1: dict[str, tuple[float, float]] = {
    "vig-nodta": (1.31, 0.46),   # DAP-Pose (VIG)
    "vi-nodta": (1.90, 0.54),    # Ours-VI
}
PAPER_VIFT = (1.99, 0.85)        # VIFT, another method (not run here)
PAPER_TABLE2: dict[str, dict[float, float]] = {  # t_rel % by delay
    "vig-nodta": {0.0: 1.31, 0.1: 1.81, 0.2: 2.55},
    "vig-dta": {0.1: 1.39, 0.2: 1.37},
}
DTA_TOLERANCE = 1.10  # "with DTA t_rel at 0.1/0.2 s within 1.10x of zero delay"

# --quick: a small procedural data set and one short epoch per model.
QUICK_TRAIN = ["00", "01"]
QUICK_TEST = ["05", "07", "10"]
QUICK_FRAMES = 130   # ~13 s at 10 Hz: every test sequence has a 100 m KITTI segment
QUICK_EPOCHS = 1
QUICK_STRIDE = 8

EVAL_DIR = "experiments-eval"   # per-run evaluation cache
DONE_FILE = "experiment.json"   # written when a training has finished


# ----------------------------------------------------------------------------- hashing


def data_fingerprint(root: Path, sequences: list[str]) -> dict[str, Any]:
    """Names, sizes and mtimes of the small files of the used sequences, and their image
    counts: cheap (no image is read) and it changes when a data set is regenerated."""
    files: dict[str, list[int]] = {}
    images: dict[str, int] = {}
    for name in sorted(set(sequences)):
        paths = [times_path(root, name), poses_path(root, name), imu_path(root, name), gnss_path(root, name),
                 times_path(root, name).parent / "calib_imu.txt"]
        for path in paths:
            if path.is_file():
                st = path.stat()
                files[str(path.relative_to(root))] = [st.st_size, st.st_mtime_ns]
        folder = image_dir(root, name)
        images[name] = sum(1 for _ in os.scandir(folder)) if folder.is_dir() else 0
    return {"files": files, "images": images}


def short_hash(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


@dataclass
class TrainingJob:
    """One (model, seed) training: what goes into its hash, and where it lives."""

    spec: ModelSpec
    seed: int
    cfg: dict[str, Any]
    data: Path
    fingerprint: dict[str, Any]
    train_args: dict[str, Any]   # epochs, stride, splits, val_fraction
    out: Path                    # OUT of the experiments command
    wall_s: float | None = None
    status: str = ""             # "trained" | "resumed" | "reused"

    @property
    def hash_inputs(self) -> dict[str, Any]:
        return {"config": json.loads(config_to_json(self.cfg)), "data": str(self.data.resolve()),
                "data_fingerprint": self.fingerprint, "seed": self.seed, "train": self.train_args}

    @property
    def hash(self) -> str:
        return short_hash(self.hash_inputs)

    @property
    def name(self) -> str:
        return f"{self.spec.key}-seed{self.seed}"

    @property
    def dir(self) -> Path:
        return self.out / "runs" / f"{self.name}-{self.hash}"

    def train_argv(self, threads: int, device: str, quiet: bool) -> list[str]:
        """dap.train's command line for a fresh start."""
        a = self.train_args
        argv = ["--config", str(self.dir / "input-config.json"), "--data", str(self.data),
                "--train-sequences", *a["train_sequences"], "--test-sequences", *a["test_sequences"],
                "--val-fraction", str(a["val_fraction"]), "--stride", str(a["stride"]), "--seed", str(self.seed),
                "--out", str(self.dir), "--device", device, "--no-eval", "--checkpoint-every", "200"]
        if a["epochs"] is not None:
            argv += ["--epochs", str(a["epochs"])]
        if threads:
            argv += ["--threads", str(threads)]
        return argv + (["--quiet"] if quiet else [])


def training_state(run_dir: Path) -> str:
    """'done' (finished: best.pt and the experiments' marker), 'partial' (a last.pt to resume
    from) or 'new' (nothing usable: a best.pt alone is the untrained prior's epoch-0
    candidate, which a fresh start rewrites)."""
    if (run_dir / DONE_FILE).is_file() and (run_dir / "best.pt").is_file():
        return "done"
    if (run_dir / "last.pt").is_file():
        return "partial"
    return "new"


def run_training(job: TrainingJob, threads: int, device: str, quiet: bool) -> None:
    """Train (or resume, or reuse) the job's run folder, in this process via dap.train.main."""
    from dap.train import main as train_main

    state = training_state(job.dir)
    if state == "done":
        marker = json.loads((job.dir / DONE_FILE).read_text())
        job.wall_s, job.status = marker.get("wall_s"), "reused"
        print(f"  {job.name}: reused {job.dir} (trained in {_fmt_s(job.wall_s)})", flush=True)
        return
    job.dir.mkdir(parents=True, exist_ok=True)
    previous = 0.0
    attempts_file = job.dir / "experiment-attempts.json"
    if attempts_file.is_file():
        previous = float(json.loads(attempts_file.read_text()).get("seconds", 0.0))
    if state == "partial":
        print(f"  {job.name}: resuming the partial run {job.dir}", flush=True)
        argv = ["--resume", str(job.dir), "--no-eval", "--checkpoint-every", "200", "--device", device]
        argv += (["--threads", str(threads)] if threads else []) + (["--quiet"] if quiet else [])
    else:
        for stale in ("best.pt", "metrics.csv"):
            (job.dir / stale).unlink(missing_ok=True)
        (job.dir / "input-config.json").write_text(config_to_json(job.cfg, indent=2))
        (job.dir / "experiment-inputs.json").write_text(json.dumps(job.hash_inputs, indent=2))
        print(f"  {job.name}: training into {job.dir}", flush=True)
        argv = job.train_argv(threads, device, quiet)
    start = time.time()
    try:
        code = train_main(argv)
    finally:
        # Time spent in killed attempts still counts towards the training's wall time.
        attempts_file.write_text(json.dumps({"seconds": previous + time.time() - start}))
    if code != 0 or not (job.dir / "best.pt").is_file():
        raise UserError(f"training {job.name} failed (dap.train exit {code}); see {job.dir}")
    job.wall_s = previous + time.time() - start
    job.status = "resumed" if state == "partial" else "trained"
    marker = {"model": job.spec.key, "seed": job.seed, "hash": job.hash, "wall_s": job.wall_s,
              "finished": time.strftime("%Y-%m-%d %H:%M:%S"), "dap_train_argv": argv, "status": job.status}
    (job.dir / DONE_FILE).write_text(json.dumps(marker, indent=2))


# ----------------------------------------------------------------------------- evaluation


def delay_samples(delay_s: float) -> int:
    return int(round(delay_s * IMU_RATE_HZ))


def _file_key(path: Path) -> list[int]:
    st = path.stat()
    return [st.st_size, st.st_mtime_ns]


def evaluate_job(job: TrainingJob, sequences: list[KittiSequence], delays: list[float], device: str,
                 write_poses: bool) -> dict[float, dict[str, Any]]:
    """Evaluator summaries of the job's best.pt at each delay, from the cache where the
    same checkpoint and data were scored before; the images are encoded once for all delays."""
    cache_dir = job.dir / EVAL_DIR
    cache_dir.mkdir(exist_ok=True)
    best = job.dir / "best.pt"
    names = [s.name for s in sequences]
    results: dict[float, dict[str, Any]] = {}
    missing: list[float] = []
    for delay_s in delays:
        key = {"best_pt": _file_key(best), "sequences": names, "delay_samples": delay_samples(delay_s),
               "data_fingerprint": short_hash(job.fingerprint)}
        path = cache_dir / f"delay{delay_samples(delay_s):+d}.json"
        if path.is_file():
            cached = json.loads(path.read_text())
            if cached.get("key") == key:
                results[delay_s] = cached["summary"]
                continue
        missing.append(delay_s)
    if not missing:
        return results
    model, cfg, _ = load_checkpoint_model(best, device=device)
    visual_cache: dict[str, torch.Tensor] = {}  # the images do not depend on the delay
    for delay_s in missing:
        d = delay_samples(delay_s)
        if not cfg["offset_min"] <= d <= cfg["offset_max"]:
            raise UserError(f"delay {delay_s} s = {d} samples is outside {job.name}'s shift range")
        start = time.time()
        summary = evaluate_sequences(model, sequences, cfg, delay=d, device=device, progress=False,
                                     out_dir=job.dir / "eval" if write_poses else None, tag=f"_delay{d}",
                                     visual_cache=visual_cache)
        summary["delay_seconds"] = delay_s
        summary["seconds"] = time.time() - start
        key = {"best_pt": _file_key(best), "sequences": names, "delay_samples": d,
               "data_fingerprint": short_hash(job.fingerprint)}
        _write_json(cache_dir / f"delay{d:+d}.json", {"key": key, "summary": summary})
        results[delay_s] = summary
        tqdm.write(f"  evaluated {job.name} at {delay_s:+.1f} s: t_rel {summary['mean_t_rel']:.2f} % / r_rel "
                   f"{summary['mean_r_rel']:.2f} deg/100 m ({summary['seconds']:.0f} s)")
    return results


def baseline_errors(out: Path, data_hash: str, cfg: dict[str, Any], sequences: list[KittiSequence],
                    delays: list[float]) -> dict[float, dict[str, Any]]:
    """The learning-free fusions at each delay, cached in OUT/baselines (they depend only on
    the data, the IMU window length and the delay)."""
    folder = out / "baselines"
    folder.mkdir(parents=True, exist_ok=True)
    results: dict[float, dict[str, Any]] = {}
    for delay_s in delays:
        d = delay_samples(delay_s)
        key = {"data": data_hash, "sequences": [s.name for s in sequences], "delay_samples": d,
               "imu_per_frame": cfg["imu_per_frame"]}
        path = folder / f"{short_hash(key)}.json"
        if path.is_file():
            results[delay_s] = json.loads(path.read_text())["baselines"]
            continue
        base = learning_free_errors(sequences, cfg, d)
        _write_json(path, {"key": key, "baselines": base})
        results[delay_s] = base
    return results


# ----------------------------------------------------------------------------- aggregation


def spread(values: list[float]) -> float:
    """Half the range over seeds (0 with one seed)."""
    finite = [v for v in values if math.isfinite(v)]
    return (max(finite) - min(finite)) / 2 if finite else math.nan


def nanmean(values: list[float]) -> float:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(finite)) if finite else math.nan


def cell(summaries: list[dict[str, Any]], seq_names: list[str]) -> dict[str, Any]:
    """One row's numbers from the per-seed evaluator summaries: per sequence (mean over
    seeds) and the mean over sequences (mean over seeds +- half the range)."""
    per_seq = {name: {"t_rel": nanmean([s["sequences"][name]["t_rel"] for s in summaries]),
                      "r_rel": nanmean([s["sequences"][name]["r_rel"] for s in summaries])}
               for name in seq_names}
    t = [s["mean_t_rel"] for s in summaries]
    r = [s["mean_r_rel"] for s in summaries]
    return {"sequences": per_seq, "mean_t_rel": nanmean(t), "spread_t_rel": spread(t), "mean_r_rel": nanmean(r),
            "spread_r_rel": spread(r), "per_seed_t_rel": t, "per_seed_r_rel": r}


def dta_cell(summaries: list[dict[str, Any]], seq_names: list[str], delay: int) -> dict[str, Any]:
    """The DTA's offset estimate per sequence (mean over seeds): the stream-level median after
    30 s (10 s where the sequence is shorter), the true offset (delay + the IMU's own lag),
    per-frame accuracy within one sample and the mean absolute error."""
    out: dict[str, Any] = {}
    for name in seq_names:
        rows = [s["sequences"][name] for s in summaries]
        est30 = [r.get("shift_v_stream_30s", math.nan) for r in rows]
        window = "30s" if all(math.isfinite(v) for v in est30) else "10s"
        out[name] = {
            "estimate": nanmean([r.get(f"shift_v_stream_{window}", math.nan) for r in rows]),
            "estimate_after": window,
            "true": nanmean([delay + r.get("imu_lag", 0) for r in rows]),
            "acc": nanmean([r.get("shift_v_acc", math.nan) for r in rows]),
            "mae": nanmean([r.get("shift_v_mae", math.nan) for r in rows]),
        }
    return out


def ordering_checks(table1: dict[str, Any] | None, table2: dict[str, Any] | None) -> list[dict[str, Any]]:
    """The orderings the paper claims, read off our numbers."""
    checks: list[dict[str, Any]] = []
    if table1:
        vig, vi = table1["rows"]["vig-nodta"], table1["rows"]["vi-nodta"]
        ok = vig["mean_t_rel"] < vi["mean_t_rel"] and vig["mean_r_rel"] <= vi["mean_r_rel"]
        checks.append({"claim": "VIG better than VI", "holds": bool(ok),
                       "detail": f"t_rel {vig['mean_t_rel']:.2f} vs {vi['mean_t_rel']:.2f} %, "
                                 f"r_rel {vig['mean_r_rel']:.2f} vs {vi['mean_r_rel']:.2f} deg/100 m"})
    if table2:
        no = table2["rows"]["vig-nodta"]
        t = [no[_dkey(d)]["mean_t_rel"] for d in (0.0, 0.1, 0.2)]
        checks.append({"claim": "without DTA t_rel degrades with the delay", "holds": bool(t[0] < t[1] < t[2]),
                       "detail": f"t_rel {t[0]:.2f} (0 s) -> {t[1]:.2f} (0.1 s) -> {t[2]:.2f} (0.2 s) %"})
        w = table2["rows"]["vig-dta"]
        t = [w[_dkey(d)]["mean_t_rel"] for d in (0.0, 0.1, 0.2)]
        ratios = [t[1] / t[0], t[2] / t[0]]
        checks.append({"claim": f"with DTA t_rel at 0.1/0.2 s within {DTA_TOLERANCE:.2f}x of zero delay",
                       "holds": bool(max(ratios) <= DTA_TOLERANCE),
                       "detail": f"t_rel {t[0]:.2f} (0 s), {t[1]:.2f} (0.1 s, x{ratios[0]:.2f}), "
                                 f"{t[2]:.2f} (0.2 s, x{ratios[1]:.2f}) %"})
    return checks


def _dkey(delay_s: float) -> str:
    return f"{delay_s:+.1f}"


# ----------------------------------------------------------------------------- formatting


def _fmt_s(seconds: float | None) -> str:
    if seconds is None:
        return "?"
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


def _f(v: float, digits: int = 2) -> str:
    return "nan" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _pm(mean: float, sp: float, seeds: int) -> str:
    return _f(mean) if seeds == 1 else f"{_f(mean)} ± {_f(sp)}"


def table1_markdown(t1: dict[str, Any], seq_names: list[str], n_seeds: int) -> list[str]:
    head = "| row | " + " | ".join(f"{n} t_rel / r_rel" for n in seq_names) + \
        f" | mean t_rel % | mean r_rel deg/100 m | {PAPER_LABEL} t_rel / r_rel |"
    lines = [head, "|" + "---|" * (len(seq_names) + 4)]
    for key, row in t1["rows"].items():
        paper = PAPER_TABLE1.get(key)
        per = " | ".join(f"{_f(row['sequences'][n]['t_rel'])} / {_f(row['sequences'][n]['r_rel'])}" for n in seq_names)
        lines.append(f"| {OURS_LABEL}: {row['label']} | {per} | {_pm(row['mean_t_rel'], row['spread_t_rel'], n_seeds)} | "
                     f"{_pm(row['mean_r_rel'], row['spread_r_rel'], n_seeds)} | "
                     f"{f'{paper[0]:.2f} / {paper[1]:.2f}' if paper else '(not in the paper)'} |")
    for key, row in t1["baselines"].items():
        paren = key == "gyro"  # its t_rel uses the ground-truth translation: not an estimate
        per = " | ".join(
            f"{'(' if paren else ''}{_f(row['sequences'][n]['t_rel'])}{')' if paren else ''} / {_f(row['sequences'][n]['r_rel'])}"
            for n in seq_names)
        t = f"({_f(row['mean_t_rel'])})" if paren else _f(row["mean_t_rel"])
        lines.append(f"| {OURS_LABEL}: {BASELINE_ROWS[key]} | {per} | {t} | {_f(row['mean_r_rel'])} | (not in the paper) |")
    lines.append("")
    lines.append(f"VIFT, {PAPER_LABEL}: t_rel {PAPER_VIFT[0]:.2f} % / r_rel {PAPER_VIFT[1]:.2f} deg/100 m "
                 "(another method, not run here).")
    return lines


def table2_markdown(t2: dict[str, Any], seq_names: list[str], n_seeds: int) -> list[str]:
    head = "| row | IMU delay | " + " | ".join(f"{n} t_rel / r_rel" for n in seq_names) + \
        f" | mean t_rel % | mean r_rel deg/100 m | {PAPER_LABEL} t_rel |"
    lines = [head, "|" + "---|" * (len(seq_names) + 5)]
    for key, by_delay in t2["rows"].items():
        for delay_s in TABLE2_DELAYS:
            row = by_delay[_dkey(delay_s)]
            per = " | ".join(f"{_f(row['sequences'][n]['t_rel'])} / {_f(row['sequences'][n]['r_rel'])}" for n in seq_names)
            paper = PAPER_TABLE2.get(key, {}).get(delay_s)
            lines.append(f"| {OURS_LABEL}: {TABLE2_LABELS[key]} | {delay_s:+.1f} s | {per} | "
                         f"{_pm(row['mean_t_rel'], row['spread_t_rel'], n_seeds)} | "
                         f"{_pm(row['mean_r_rel'], row['spread_r_rel'], n_seeds)} | "
                         f"{_f(paper) if paper is not None else '(not in the paper)'} |")
    for delay_s in TABLE2_DELAYS:
        row = t2["baselines"][_dkey(delay_s)]["gyro_gnss"]
        per = " | ".join(f"{_f(row['sequences'][n]['t_rel'])} / {_f(row['sequences'][n]['r_rel'])}" for n in seq_names)
        lines.append(f"| {OURS_LABEL}: {BASELINE_ROWS['gyro_gnss']} | {delay_s:+.1f} s | {per} | "
                     f"{_f(row['mean_t_rel'])} | {_f(row['mean_r_rel'])} | (not in the paper) |")
    lines += ["", "DTA offset estimate (VIG w/ DTA, samples of 10 ms; mean over seeds): the stream-level median "
              "of the last 50 per-frame shifts after 30 s of the sequence (after 10 s, marked †, where the "
              "sequence is shorter), the true offset (injected delay + the IMU's own lag), the per-frame "
              "accuracy within one sample and the mean absolute error.", ""]
    lines.append("| IMU delay | " + " | ".join(f"{n} estimate (true) | {n} acc. / MAE" for n in seq_names) + " |")
    lines.append("|" + "---|" * (2 * len(seq_names) + 1))
    for delay_s in TABLE2_DELAYS:
        dta = t2["dta"][_dkey(delay_s)]
        cells = []
        for n in seq_names:
            c = dta[n]
            mark = "†" if c["estimate_after"] == "10s" else ""
            cells.append(f"{_f(c['estimate'], 1)}{mark} ({_f(c['true'], 0)}) | {_f(c['acc'])} / {_f(c['mae'], 1)}")
        lines.append(f"| {delay_s:+.1f} s | " + " | ".join(cells) + " |")
    return lines


def _bars(ax: Any, groups: list[str], series: list[tuple[str, list[float], list[float], list[float | None]]]) -> None:
    """Grouped bars (one colour per series, error bar = the seeds' spread) with the paper's
    numbers as black crosses on the bars they belong to."""
    width = 0.8 / len(series)
    x = np.arange(len(groups))
    labelled = False
    for i, (label, values, errors, paper) in enumerate(series):
        offset = (i - (len(series) - 1) / 2) * width
        ax.bar(x + offset, values, width, yerr=errors, label=label)
        px = [x[j] + offset for j, v in enumerate(paper) if v is not None]
        if px:
            ax.plot(px, [v for v in paper if v is not None], "kx", ms=7, mew=2,
                    label=None if labelled else f"{PAPER_LABEL}, as published")
            labelled = True
    ax.set_xticks(x, groups)
    values = [v for _, vals, _, _ in series for v in vals if math.isfinite(v) and v > 0]
    if values and max(values) / min(values) > 30:
        ax.set_yscale("log")  # one untrained-looking row must not flatten the others
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)


def plot_table1(t1: dict[str, Any], seq_names: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = []
    for key, row in t1["rows"].items():
        paper = PAPER_TABLE1.get(key)
        series.append((row["label"], [row["sequences"][n]["t_rel"] for n in seq_names] + [row["mean_t_rel"]],
                       [0.0] * len(seq_names) + [row["spread_t_rel"]],
                       [None] * len(seq_names) + [paper[0] if paper else None]))
    for key, row in t1["baselines"].items():
        label = BASELINE_ROWS[key].replace("translation = ground truth", "GT translation")
        series.append((label, [row["sequences"][n]["t_rel"] for n in seq_names] + [row["mean_t_rel"]],
                       [0.0] * (len(seq_names) + 1), [None] * (len(seq_names) + 1)))
    fig, ax = plt.subplots(figsize=(8, 4))
    _bars(ax, seq_names + ["mean"], series)
    ax.set_ylabel("t_rel %")
    ax.set_title("Table I, no injected delay (bars: ours; x: paper, real KITTI)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_table2(t2: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    delays = sorted(TABLE2_DELAYS)
    series = []
    for key, by_delay in t2["rows"].items():
        cells = [by_delay[_dkey(d)] for d in delays]
        series.append((TABLE2_LABELS[key], [c["mean_t_rel"] for c in cells], [c["spread_t_rel"] for c in cells],
                       [PAPER_TABLE2.get(key, {}).get(d) for d in delays]))
    base = [t2["baselines"][_dkey(d)]["gyro_gnss"] for d in delays]
    series.append((BASELINE_ROWS["gyro_gnss"], [c["mean_t_rel"] for c in base], [0.0] * len(delays),
                   [None] * len(delays)))
    fig, ax = plt.subplots(figsize=(8, 4))
    _bars(ax, [f"{d:+.1f} s" for d in delays], series)
    ax.set_xlabel("injected IMU delay")
    ax.set_ylabel("mean t_rel %")
    ax.set_title("Table II, t_rel vs IMU delay (bars: ours; x: paper, real KITTI)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ----------------------------------------------------------------------------- main


def _write_json(path: Path, obj: Any) -> None:
    """Atomic JSON write (a kill never leaves half a cache file)."""
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=2, default=float))
    os.replace(tmp, path)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dap.experiments", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--table", choices=("1", "2", "all"), default="all")
    p.add_argument("--data", type=Path, default=None, help="KITTI-layout data root (with --quick: generated into OUT)")
    p.add_argument("--out", type=Path, required=True, help="output folder (runs, tables, charts, manifest)")
    p.add_argument("--quick", action="store_true",
                   help=f"smoke version: a small procedural data set, {QUICK_EPOCHS} epoch, stride {QUICK_STRIDE}")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="training seeds (default 0 1)")
    p.add_argument("--epochs", type=int, default=None, help="epochs per training (default: the config's)")
    p.add_argument("--stride", type=int, default=None, help="training window stride (default 1; --quick 8)")
    p.add_argument("--threads", type=int, default=1, help="torch threads for training and evaluation (default 1)")
    p.add_argument("--train-sequences", nargs="+", default=None)
    p.add_argument("--test-sequences", nargs="+", default=None)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--docs", type=Path, default=None, help="also copy tables.md to this file (e.g. docs/EXPERIMENTS.md)")
    p.add_argument("--export-models", type=Path, default=None,
                   help="write each trained best checkpoint as DIR/<model>-seed<k>.safetensors")
    p.add_argument("--quiet", action="store_true", help="no training progress bars")
    return add_debug_flag(p)


def ensure_quick_data(out: Path, cfg: dict[str, Any]) -> Path:
    """The --quick data set, generated once into OUT (procedural: no ../shared, no network)."""
    from dap.data.generate import generate_dataset

    root = out / "quick-data"
    if not (root / "summary.json").is_file():  # written last by the generator
        print(f"generating the quick data set into {root}", flush=True)
        generate_dataset(out=root, sequences=QUICK_TRAIN + QUICK_TEST, seed=0, height=cfg["image_height"],
                         width=cfg["image_width"], frames=QUICK_FRAMES, supersample=1, quiet=True)
    return root


def export_models(jobs: list[TrainingJob], folder: Path) -> dict[str, str]:
    """DIR/<model>-seed<k>.safetensors of every trained best checkpoint (dap.export, weights only)."""
    from dap.export import export_model

    folder.mkdir(parents=True, exist_ok=True)
    written: dict[str, str] = {}
    for job in jobs:
        model, _, _ = load_checkpoint_model(job.dir / "best.pt")
        staging = folder / f".{job.name}.tmp"
        report = export_model(model, staging, str(job.dir / "best.pt"), onnx=False, commit=git_commit())
        target = folder / f"{job.name}.safetensors"
        os.replace(report.files[0], target)
        shutil.rmtree(staging, ignore_errors=True)
        written[job.name] = str(target)
        print(f"  exported {target}")
    return written


@command
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.quick and args.data is None:
        parser.error("--data is required (or --quick)")
    for name in ("epochs", "stride"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1")
    if args.threads < 0:
        parser.error("--threads must be >= 0")
    started = time.time()
    torch.set_num_threads(max(1, args.threads))
    command = " ".join(["python -m dap.experiments", *(argv if argv is not None else sys.argv[1:])])
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    tables = ("1", "2") if args.table == "all" else (args.table,)
    keys = list(dict.fromkeys([*(TABLE1_MODELS if "1" in tables else ()), *(TABLE2_MODELS if "2" in tables else ())]))
    seeds = args.seeds if args.seeds is not None else [0, 1]
    specs = {k: MODELS[k] for k in keys}
    cfgs = {k: spec.build_config() for k, spec in specs.items()}

    if args.quick:
        data = args.data or ensure_quick_data(out, cfgs[keys[0]])
        train_seqs, test_seqs = args.train_sequences or QUICK_TRAIN, args.test_sequences or QUICK_TEST
        epochs, stride = args.epochs or QUICK_EPOCHS, args.stride or QUICK_STRIDE
    else:
        data = args.data
        train_seqs, test_seqs = args.train_sequences or KITTI_TRAIN, args.test_sequences or KITTI_TEST
        epochs, stride = args.epochs, args.stride or 1
    missing = [n for n in dict.fromkeys([*train_seqs, *test_seqs]) if not times_path(data, n).is_file()]
    if missing:
        raise UserError(f"--data {data}: no sequence {', '.join(missing)} ({times_path(data, missing[0])} "
                        "not found)")
    fingerprint = data_fingerprint(data, train_seqs + test_seqs)
    data_hash = short_hash(fingerprint)
    train_args = {"epochs": epochs, "stride": stride, "train_sequences": list(train_seqs),
                  "test_sequences": list(test_seqs), "val_fraction": 0.1}

    jobs = [TrainingJob(specs[k], seed, cfgs[k], data, fingerprint, train_args, out) for k in keys for seed in seeds]
    print(f"dap.experiments: tables {', '.join(tables)}; data {data}; seeds {seeds}; {len(jobs)} trainings; "
          f"out {out}", flush=True)
    for i, job in enumerate(jobs, 1):
        print(f"[{i}/{len(jobs)}] {job.spec.label}, seed {job.seed}", flush=True)
        run_training(job, args.threads, args.device, args.quiet)
        gc.collect()  # the training's image cache goes before the next one loads its own

    sequences = [load_sequence(data, name) for name in test_seqs]
    delays_of = {k: sorted({*((0.0,) if "1" in tables and k in TABLE1_MODELS else ()),
                            *(TABLE2_DELAYS if "2" in tables and k in TABLE2_MODELS else ())}) for k in keys}
    evals: dict[str, dict[int, dict[float, dict[str, Any]]]] = {k: {} for k in keys}
    bar = tqdm(jobs, desc="evaluate", disable=args.quiet)
    for job in bar:
        bar.set_postfix_str(job.name)
        evals[job.spec.key][job.seed] = evaluate_job(job, sequences, delays_of[job.spec.key], args.device,
                                                     write_poses=not args.quick)
    bar.close()
    all_delays = sorted({d for ds in delays_of.values() for d in ds})
    baselines = baseline_errors(out, data_hash, cfgs[keys[0]], sequences, all_delays)

    # Aggregate over seeds.
    table1 = table2 = None
    if "1" in tables:
        table1 = {"rows": {k: {"label": specs[k].label, **cell([evals[k][s][0.0] for s in seeds], test_seqs)}
                           for k in TABLE1_MODELS},
                  "baselines": {b: baselines[0.0][b] for b in BASELINE_ROWS if b in baselines[0.0]}}
    if "2" in tables:
        table2 = {
            "rows": {k: {_dkey(d): {"delay_samples": delay_samples(d),
                                    **cell([evals[k][s][d] for s in seeds], test_seqs)} for d in TABLE2_DELAYS}
                     for k in TABLE2_MODELS},
            "dta": {_dkey(d): dta_cell([evals["vig-dta"][s][d] for s in seeds], test_seqs, delay_samples(d))
                    for d in TABLE2_DELAYS},
            "baselines": {_dkey(d): baselines[d] for d in TABLE2_DELAYS},
        }
    checks = ordering_checks(table1, table2)
    exported = export_models(jobs, args.export_models) if args.export_models else {}

    commit = git_commit() or "unknown"
    wall = time.time() - started
    results = {
        "command": command, "data": str(data), "data_fingerprint": fingerprint, "seeds": seeds, "quick": args.quick,
        "train_args": train_args, "git_commit": commit, "spread": "half the range over seeds (max - min) / 2",
        "paper": {"label": PAPER_LABEL, "table1": PAPER_TABLE1, "vift": PAPER_VIFT,
                  "table2": {k: {_dkey(d): v for d, v in by.items()} for k, by in PAPER_TABLE2.items()}},
        "table1": table1, "table2": table2, "checks": checks,
        "runs": {job.name: {"model": job.spec.key, "seed": job.seed, "run_dir": str(job.dir), "hash": job.hash,
                            "status": job.status, "wall_s": job.wall_s,
                            "evaluations": {_dkey(d): s for d, s in evals[job.spec.key][job.seed].items()}}
                 for job in jobs},
        "baselines": {_dkey(d): b for d, b in baselines.items()},
        "wall_s": wall,
    }
    _write_json(out / "results.json", results)
    manifest = {"git_commit": commit, "command": command, "models": [
        {"name": job.name, "model": job.spec.key, "label": job.spec.label, "config": job.spec.config,
         "config_overrides": dict(job.spec.overrides), "config_file": str(job.dir / "input-config.json"),
         "data": str(data), "data_fingerprint_hash": data_hash, "seed": job.seed,
         "git_commit": _run_commit(job.dir) or commit, "run_dir": str(job.dir), "hash": job.hash,
         "train_args": train_args, "wall_s": job.wall_s, "status": job.status,
         "scores": {_dkey(d): {"mean_t_rel": s["mean_t_rel"], "mean_r_rel": s["mean_r_rel"]}
                    for d, s in evals[job.spec.key][job.seed].items()},
         **({"export": exported[job.name]} if job.name in exported else {})}
        for job in jobs]}
    _write_json(out / "manifest.json", manifest)

    if table1:
        plot_table1(table1, test_seqs, out / "table1.png")
    if table2:
        plot_table2(table2, out / "table2.png")
    text = tables_markdown(results, jobs, test_seqs, tables)
    (out / "tables.md").write_text(text)
    if args.docs:
        copy_to_docs(out, args.docs, text, command, tables)
    print(text)
    print(f"wrote {out / 'tables.md'}, results.json, manifest.json and the charts ({_fmt_s(wall)})")
    return 0


def _run_commit(run_dir: Path) -> str | None:
    """The commit the run was trained at (its run.json)."""
    try:
        return json.loads((run_dir / "run.json").read_text()).get("git_commit")
    except (OSError, ValueError):
        return None


def tables_markdown(results: dict[str, Any], jobs: list[TrainingJob], seq_names: list[str],
                    tables: tuple[str, ...]) -> str:
    n = len(results["seeds"])
    a = results["train_args"]
    lines = ["# DAP-Pose: the paper's Table I and Table II, reproduced", "",
             f"Generated by `{results['command']}` (git {results['git_commit']}); do not edit by hand.", "",
             f"- data: `{results['data']}`" + (" (the --quick procedural set)" if results["quick"] else ""),
             f"- seeds: {' '.join(map(str, results['seeds']))}; headline means are mean ± half the range over "
             "seeds" if n > 1 else f"- seed: {results['seeds'][0]} (one seed: no spread)",
             f"- training: {a['epochs'] if a['epochs'] is not None else 'the config default of'} epoch(s), stride "
             f"{a['stride']}, train {' '.join(a['train_sequences'])}, test {' '.join(a['test_sequences'])} "
             f"(validation: the last {a['val_fraction']:.0%} of each training sequence)",
             f"- {OURS_LABEL}: this data set, not KITTI images. The semi-real set has rendered images along real "
             "KITTI trajectories with the real KITTI IMU and simulated GNSS; the procedural set is synthetic "
             "throughout. {PAPER_LABEL}: the published numbers on real KITTI.".replace("{PAPER_LABEL}", PAPER_LABEL),
             "- units: t_rel % / r_rel deg per 100 m, KITTI devkit segments 100-800 m; per-sequence cells are "
             "means over seeds", ""]
    if "1" in tables:
        lines += ["## Table I: modalities (no injected delay)", "", *table1_markdown(results["table1"], seq_names, n),
                  "", "Gyro integration's t_rel (in parentheses) uses the ground-truth translation: it is not an "
                  "estimate, it isolates the rotation.", "", "![Table I](table1.png)", ""]
    if "2" in tables:
        lines += ["## Table II: IMU delays", "",
                  "The delay is injected on top of the IMU's own lag behind the images.", "",
                  *table2_markdown(results["table2"], seq_names, n), "", "![Table II](table2.png)", ""]
    lines += ["## The paper's orderings, on our numbers", ""]
    lines += [f"- {c['claim']}: {'yes' if c['holds'] else 'no'} ({c['detail']})" for c in results["checks"]]
    lines += ["", "## Trainings", "", "| model | seed | run folder | wall time | this command |", "|---|---|---|---|---|"]
    for job in jobs:
        lines.append(f"| {job.spec.label} (`{job.spec.config}`"
                     f"{', ' + ', '.join(f'{k}={v}' for k, v in job.spec.overrides) if job.spec.overrides else ''}) | "
                     f"{job.seed} | `{job.dir}` | {_fmt_s(job.wall_s)} | {job.status} |")
    lines += ["", f"Whole command: {_fmt_s(results['wall_s'])} (reused trainings and cached evaluations cost nothing).",
              ""]
    return "\n".join(lines)


def copy_to_docs(out: Path, docs: Path, text: str, command: str, tables: tuple[str, ...]) -> None:
    """tables.md as a generated docs page; the charts go beside it as <stem>-tableN.png."""
    docs.parent.mkdir(parents=True, exist_ok=True)
    for t in tables:
        target = docs.parent / f"{docs.stem}-table{t}.png"
        shutil.copyfile(out / f"table{t}.png", target)
        text = text.replace(f"(table{t}.png)", f"({target.name})")
    header = (f"<!-- Generated by `{command}` from {out / 'tables.md'}; do not edit: rerun the command. -->\n\n")
    docs.write_text(header + text)
    print(f"wrote {docs}")


if __name__ == "__main__":
    raise SystemExit(main())
