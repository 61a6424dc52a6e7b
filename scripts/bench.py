#!/usr/bin/env python3
"""Benchmark harness: the Rust runtime vs PyTorch eager vs ONNX Runtime (docs/BENCHMARKS.md).

    .venv/bin/python scripts/bench.py --configs paper tiny --runs 20 --threads 2 \\
        --out docs/bench-results.json

For each config: random weights (`python -m dap.export --config C --seed 0`, cached in
--work-dir), one seeded random input window (batch 1), then one worker process per runtime,
all alive at once and asked in turn for one timed run each, so that load from other
processes on a shared machine hits every runtime alike (rounds rotate the order; a pause
of --gap-ms after each run lets spinning worker threads go to sleep):

    rust      the runtime's bench example (rust/dap-runtime/examples/bench.rs) on the
              safetensors export: no Python in the process
    rust_direct the same with DAP_WINOGRAD=off: every fp32 conv direct (im2col packing +
              GEMM), i.e. without the Winograd F(2x2, 3x3) path of the 3x3 stride-1 convs
    rust_gemm the same with DAP_SGEMM=gemm: the runtime's fallback path without its
              AVX-512 kernels (im2col + the gemm crate, AVX2/FMA), i.e. the runtime as it
              was before them
    rust_bf16 the same with --precision bf16: bf16 visual convs and visual.fc, fp32
              accumulation (AMX or AVX512-BF16); left out, with a note, on a CPU without
              AVX512-BF16
    bindings  the dap_runtime Python module (Model.forward on numpy arrays): the same Rust
              code plus the numpy copies in and the dict of numpy arrays out
    torch     PyTorch eager: eval(), torch.inference_mode(), hard DTA argmax
    torch_bf16 the same under torch.autocast("cpu", dtype=torch.bfloat16)
    ort       onnxruntime (CPU EP) on the exported model.onnx

Threads: RAYON_NUM_THREADS=T for the Rust processes; torch.set_num_threads(T),
set_num_interop_threads(1); onnxruntime intra_op_num_threads=T, inter_op_num_threads=1,
session.intra_op.allow_spinning=0. Tasks (see examples/bench.rs for the Rust side):

    window           full forward of the window (S frames, N = S-1 pairs, every candidate)
    step             stream step: the new pair's visual features, its J IMU candidates,
                     GNSS over the window, both DTA heads for the new pair, BCF + decoder
                     over the window, the older pairs' features cached
    visual_pair / visual_window / inertial_pair / inertial_window / gnss / dta_pair /
    dta_window / bcf / decoder       one module (pair = the newest pair only)

Reported per task and runtime: median, p90, min over --runs timed runs (after --warmup
untimed ones), ratios of medians rust / peer, the visual encoder's GFLOP/s against the
measured fp32 peak (best of the runtime's own AVX-512 SGEMM, the gemm crate and
torch.matmul on an N^3 product, N = --sgemm-size), peak RSS (VmHWM) and model load time
of each worker, and the CPU time other processes used during the run.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
BENCH_EXAMPLE = ROOT / "target" / "release" / "examples" / "bench"
RUNTIMES = ("rust", "rust_direct", "rust_gemm", "rust_bf16", "bindings", "torch", "torch_bf16", "ort")
# Extra ratio columns besides rust/<peer>: (numerator, denominator).
EXTRA_RATIOS = [("rust_bf16", "torch_bf16"), ("rust_bf16", "torch"), ("rust_bf16", "rust")]
TASKS = ("window", "step", "visual_pair", "visual_window", "inertial_pair", "inertial_window",
         "gnss", "dta_pair", "dta_window", "bcf", "decoder")


# ----------------------------------------------------------------------------- shared helpers


def parse_variant(spec: str, specs: dict[str, Any]) -> tuple[str, str, dict[str, str]]:
    """`NAME=BASE:VAR=VALUE[,VAR=VALUE]` -> (NAME, BASE, {VAR: VALUE}); BASE must be a runtime."""
    try:
        name, rest = spec.split("=", 1)
        base, assigns = rest.split(":", 1)
        env = dict(a.split("=", 1) for a in assigns.split(",") if a)
    except ValueError:
        raise SystemExit(f"--variant {spec!r}: expected NAME=BASE:VAR=VALUE[,VAR=VALUE]")
    if base not in specs:
        raise SystemExit(f"--variant {spec!r}: unknown base runtime {base!r} (one of {', '.join(specs)})")
    if not name or name in specs:
        raise SystemExit(f"--variant {spec!r}: the name must be new")
    return name, base, env


def status_kib(key: str) -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def rss() -> dict[str, int | None]:
    return {"vm_hwm_kib": status_kib("VmHWM:"), "vm_rss_kib": status_kib("VmRSS:")}


def cpu_seconds() -> float:
    """CPU seconds used so far by every thread of this process (schedstat, nanoseconds)."""
    total = 0
    for task in Path("/proc/self/task").iterdir():
        try:
            total += int((task / "schedstat").read_text().split()[0])
        except (OSError, ValueError, IndexError):
            pass
    return total * 1e-9


def read_inputs(path: Path) -> dict[str, Any]:
    """The inputs file as numpy arrays (no torch import: the bindings worker stays lean)."""
    from safetensors.numpy import load_file

    return load_file(str(path))


def serve(handlers: dict[str, Any], info: dict[str, Any]) -> None:
    """The worker loop: one command per stdin line, one JSON reply per stdout line."""
    out = sys.stdout
    for line in sys.stdin:
        parts = line.split()
        if not parts:
            continue
        cmd = parts[0]
        if cmd == "quit":
            break
        if cmd == "info":
            reply: Any = info
        elif cmd == "run":
            task, reps = parts[1], int(parts[2])
            fn = handlers[task]
            times, cpu = [], []
            for _ in range(reps):
                c = cpu_seconds()
                t = time.perf_counter()
                fn()
                times.append(time.perf_counter() - t)
                cpu.append(cpu_seconds() - c)
            reply = {"task": task, "times": times, "cpu": cpu}
        elif cmd == "rss":
            reply = rss()
        elif cmd in handlers:  # pose, sgemm
            reply = handlers[cmd](*parts[1:])
        else:
            reply = {"error": f"unknown command {line!r}"}
        out.write(json.dumps(reply) + "\n")
        out.flush()


# ----------------------------------------------------------------------------- workers


def worker_torch(model_path: Path, inputs_path: Path, threads: int, bf16: bool = False) -> None:
    import contextlib

    import torch

    torch.set_num_threads(threads)
    torch.set_num_interop_threads(1)
    from dap.export import load_exported

    t0 = time.perf_counter()
    model, _cfg = load_exported(model_path)
    model.eval()
    load_s = time.perf_counter() - t0
    rss_after_load = rss()
    raw = read_inputs(inputs_path)
    images = torch.from_numpy(raw["images"])
    imu = torch.from_numpy(raw["imu"])
    gnss = torch.from_numpy(raw["gnss"]) if "gnss" in raw else None
    valid = torch.from_numpy(raw["imu_valid"].astype(bool))
    n = imu.shape[1]
    k = n - 1
    torch.set_grad_enabled(False)

    def precision() -> Any:
        return torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()

    with torch.inference_mode(), precision():
        full = model(images, imu, gnss, valid, align_mode="hard", return_intermediates=True)
    f_v, f_i, f_g = full["visual"], full["inertial"], full.get("gnss")
    align_v = full["align_v"]
    align_g = full.get("align_g", align_v)
    fused = full["fused"]

    def window() -> torch.Tensor:
        return model(images, imu, gnss, valid, align_mode="hard")["pose"]

    def step() -> torch.Tensor:
        pair = torch.cat([images[:, k], images[:, k + 1]], dim=1)[:, None]     # (1, 1, 6, H, W)
        fv_new = model.encode_visual_pairs(pair)
        fi_new = model.encode_inertial(imu[:, k:k + 1])
        fg = model.encode_gnss(gnss) if gnss is not None else None
        # a rotation-scored DTA compares against the candidates' gyro (None otherwise)
        rotvecs = model.prior_rotvecs(imu[:, k:k + 1], model.default_pair_dt(imu.shape[0], 1))
        al = model.align(fv_new, fi_new, fg[:, k:k + 1] if fg is not None else None, valid[:, k:k + 1], mode="hard", rotvecs=rotvecs)
        fv = torch.cat([f_v[:, 1:], fv_new], dim=1)
        av = torch.cat([align_v[:, 1:], al["align_v"]], dim=1)
        ag = torch.cat([align_g[:, 1:], al["align_g"]], dim=1)
        return model.decode(model.fuse(fv, av, ag, fg))

    def inference(fn):
        def run():
            with torch.inference_mode(), precision():
                return fn()
        return run

    handlers = {
        "window": window,
        "step": step,
        "visual_pair": lambda: model.encode_visual_pairs(torch.cat([images[:, k], images[:, k + 1]], dim=1)[:, None]),
        "visual_window": lambda: model.encode_visual(images),
        "inertial_pair": lambda: model.encode_inertial(imu[:, k:k + 1]),
        "inertial_window": lambda: model.encode_inertial(imu),
        "gnss": lambda: model.encode_gnss(gnss) if gnss is not None else None,
        "dta_pair": lambda: model.align(f_v[:, k:k + 1], f_i[:, k:k + 1], f_g[:, k:k + 1] if f_g is not None else None,
                                        valid[:, k:k + 1], mode="hard",
                                        rotvecs=model.prior_rotvecs(imu[:, k:k + 1], model.default_pair_dt(imu.shape[0], 1))),
        "dta_window": lambda: model.align(f_v, f_i, f_g, valid, mode="hard",
                                          rotvecs=model.prior_rotvecs(imu, model.default_pair_dt(imu.shape[0], n))),
        "bcf": lambda: model.fuse(f_v, align_v, align_g, f_g),
        "decoder": lambda: model.decode(fused),
    }
    handlers = {name: inference(fn) for name, fn in handlers.items()}

    def pose() -> dict[str, Any]:
        return {"window": handlers["window"]().float().flatten().tolist(), "step": handlers["step"]().float().flatten().tolist()}

    def sgemm(size: str = "2048", reps: str = "5") -> dict[str, Any]:
        nn_ = int(size)
        a, b = torch.randn(nn_, nn_), torch.randn(nn_, nn_)
        torch.matmul(a, b)
        best = min(_timed(lambda: torch.matmul(a, b)) for _ in range(int(reps)))
        return {"n": nn_, "torch_matmul_gflops": 2 * nn_ ** 3 / best / 1e9}

    handlers.update(pose=pose, sgemm=sgemm)
    info = {"runtime": "torch_bf16" if bf16 else "torch", "torch": torch.__version__, "load_s": load_s, "threads": torch.get_num_threads(),
            "interop_threads": torch.get_num_interop_threads(), "tasks": list(TASKS), "rss_after_load": rss_after_load,
            "cpu_capability": torch.backends.cpu.get_cpu_capability()}
    serve(handlers, info)


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def worker_ort(onnx_path: Path, inputs_path: Path, threads: int) -> None:
    import numpy as np
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    t0 = time.perf_counter()
    sess = ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])
    load_s = time.perf_counter() - t0
    rss_after_load = rss()
    raw = read_inputs(inputs_path)
    names = [i.name for i in sess.get_inputs()]
    feeds = {name: (raw[name].astype(bool) if name == "imu_valid" else np.ascontiguousarray(raw[name])) for name in names}

    def window() -> Any:
        return sess.run(["pose"], feeds)[0]

    handlers = {"window": window, "pose": lambda: {"window": window().flatten().tolist()}}
    info = {"runtime": "ort", "onnxruntime": ort.__version__, "load_s": load_s, "threads": threads, "tasks": ["window"],
            "rss_after_load": rss_after_load}
    serve(handlers, info)


def worker_bindings(model_path: Path, inputs_path: Path, threads: int) -> None:
    import numpy as np

    import dap_runtime

    dap_runtime.set_num_threads(threads)
    t0 = time.perf_counter()
    m = dap_runtime.Model(str(model_path))
    load_s = time.perf_counter() - t0
    rss_after_load = rss()
    raw = read_inputs(inputs_path)
    images, imu = raw["images"], raw["imu"]
    gnss = raw.get("gnss")
    valid = raw["imu_valid"].astype(bool)

    def window() -> Any:
        return m.forward(images, imu, gnss, valid)["pose"]

    handlers = {"window": window, "pose": lambda: {"window": np.asarray(window()).flatten().tolist()}}
    info = {"runtime": "bindings", "load_s": load_s, "threads": dap_runtime.num_threads(), "tasks": ["window"],
            "rss_after_load": rss_after_load}
    serve(handlers, info)


# ----------------------------------------------------------------------------- orchestration


class Worker:
    def __init__(self, name: str, argv: list[str], env: dict[str, str]) -> None:
        self.name = name
        self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, text=True, bufsize=1)
        self.info: dict[str, Any] = {}

    def ask(self, cmd: str) -> Any:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker {self.name} exited (status {self.proc.poll()}) on {cmd!r}")
        reply = json.loads(line)
        if isinstance(reply, dict) and "error" in reply:
            raise RuntimeError(f"worker {self.name}: {reply['error']}")
        return reply

    def cpu_seconds(self) -> float:
        """utime + stime of the worker process (all its threads) so far."""
        try:
            fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            return 0.0

    def close(self) -> None:
        try:
            if self.proc.poll() is None:
                self.ask_quit()
        finally:
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()

    def ask_quit(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write("quit\n")
        self.proc.stdin.flush()


def cpu_busy_seconds() -> tuple[float, float]:
    """(busy, steal) CPU seconds of the whole machine since boot, from /proc/stat."""
    fields = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    user, nice, system, idle, iowait, irq, softirq, steal = (fields + [0] * 8)[:8]
    hz = os.sysconf("SC_CLK_TCK")
    return (user + nice + system + irq + softirq) / hz, steal / hz


def top_processes(limit: int = 6) -> list[str]:
    out = subprocess.run(["ps", "-eo", "pcpu,rss,etime,comm", "--sort=-pcpu"], capture_output=True, text=True).stdout
    return [line.strip() for line in out.splitlines()[1:limit + 1]]


def machine_info() -> dict[str, Any]:
    lscpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    fields = {}
    for line in lscpu.splitlines():
        if ":" in line:
            key, value = line.split(":", 1)
            fields[key.strip()] = value.strip()
    flags = fields.get("Flags", "").split()
    of_note = [f for f in flags if f.startswith(("avx", "amx", "fma")) or f in ("f16c",)]
    return {
        "model_name": fields.get("Model name"),
        "cpus": fields.get("CPU(s)"),
        "threads_per_core": fields.get("Thread(s) per core"),
        "hypervisor": fields.get("Hypervisor vendor"),
        "caches": {k: fields.get(k) for k in ("L1d cache", "L2 cache", "L3 cache")},
        "flags_of_note": of_note,
        "avx512_bf16": "avx512_bf16" in flags,
        "amx": any(f.startswith("amx") for f in flags),
        "kernel": os.uname().release,
    }


def git_state() -> str:
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "rust", "scripts"], cwd=ROOT,
                               capture_output=True, text=True).stdout.strip()
        return commit + ("-dirty" if dirty else "")
    except OSError:
        return "unknown"


def ensure_export(config: str, work: Path, reexport: bool) -> Path:
    out = work / config
    if reexport or not (out / "model.safetensors").is_file() or not (out / "model.onnx").is_file():
        print(f"== exporting {config} (random weights, seed 0) to {out}", file=sys.stderr)
        subprocess.run([sys.executable, "-m", "dap.export", "--config", config, "--seed", "0", "--out", str(out)],
                       cwd=ROOT, check=True)
    return out


def ensure_inputs(config: str, out: Path, seed: int) -> Path:
    path = out / f"inputs-seed{seed}.safetensors"
    if not path.is_file():
        import torch

        from dap.config import load_config
        from dap.golden import random_inputs
        from dap.weights import write_safetensors

        cfg = load_config(config)
        tensors = random_inputs(cfg, 1, torch.Generator().manual_seed(seed))
        tensors["imu_valid"] = tensors["imu_valid"].to(torch.uint8)
        write_safetensors(path, tensors, {"format": "dap-pose-bench-inputs", "seed": str(seed)})
    return path


def visual_flops(cfg: dict[str, Any]) -> dict[str, Any]:
    """Multiply-add FLOPs (2 per MAC) of the visual encoder for one pair, per layer."""
    from dap.config import VISUAL_LAYOUT
    from dap.model.layers import conv_out_size

    h, w, cin = int(cfg["image_height"]), int(cfg["image_width"]), 6
    layers = {}
    for (name, k, s), cout in zip(VISUAL_LAYOUT, cfg["visual"]["channels"]):
        h, w = conv_out_size(h, k, s), conv_out_size(w, k, s)
        layers[name] = 2 * cout * cin * k * k * h * w
        cin = cout
    layers["fc"] = 2 * cin * h * w * int(cfg["visual"]["feature_dim"])
    return {"per_layer": layers, "total": sum(layers.values())}


def summarize(times: list[float]) -> dict[str, Any]:
    s = sorted(times)
    p90 = s[min(len(s) - 1, max(0, int(round(0.9 * (len(s) - 1)))))]
    return {"n": len(s), "median_ms": statistics.median(s) * 1e3, "p90_ms": p90 * 1e3, "min_ms": s[0] * 1e3,
            "times_ms": [round(t * 1e3, 4) for t in times]}


def bench_config(config: str, args: argparse.Namespace) -> dict[str, Any]:
    from dap.config import load_config

    cfg = load_config(config)
    out = ensure_export(config, args.work_dir, args.reexport)
    inputs = ensure_inputs(config, out, args.input_seed)
    model, onnx = out / "model.safetensors", out / "model.onnx"
    base_env = dict(os.environ)
    base_env["PYTHONPATH"] = str(ROOT / "python") + os.pathsep + base_env.get("PYTHONPATH", "")
    rust_env = dict(base_env, RAYON_NUM_THREADS=str(args.threads))
    torch_env = dict(base_env, OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
    me = [sys.executable, str(Path(__file__).resolve())]
    common = ["--threads", str(args.threads)]
    specs = {
        "rust": ([str(BENCH_EXAMPLE), str(model), str(inputs)], rust_env),
        "rust_direct": ([str(BENCH_EXAMPLE), str(model), str(inputs)], dict(rust_env, DAP_WINOGRAD="off")),
        "rust_gemm": ([str(BENCH_EXAMPLE), str(model), str(inputs)], dict(rust_env, DAP_SGEMM="gemm")),
        "rust_bf16": ([str(BENCH_EXAMPLE), str(model), str(inputs), "--precision", "bf16"], rust_env),
        "bindings": (me + ["--worker", "bindings", str(model), str(inputs)] + common, rust_env),
        "torch": (me + ["--worker", "torch", str(model), str(inputs)] + common, torch_env),
        "torch_bf16": (me + ["--worker", "torch_bf16", str(model), str(inputs)] + common, torch_env),
        "ort": (me + ["--worker", "ort", str(onnx), str(inputs)] + common, base_env),
    }
    runtimes = [r for r in RUNTIMES if r in args.runtimes]
    # --variant NAME=BASE:VAR=VALUE[,VAR=VALUE]: BASE's worker with extra environment
    for spec in args.variant:
        name, base, env_extra = parse_variant(spec, specs)
        argv, env = specs[base]
        specs[name] = (argv, dict(env, **env_extra))
        runtimes.append(name)
        if (name, base) not in EXTRA_RATIOS:
            EXTRA_RATIOS.append((name, base))
    if "rust_bf16" in runtimes and not machine_info()["avx512_bf16"]:
        print("== rust_bf16 left out: this CPU has no AVX512-BF16 (the runtime refuses --precision bf16)", file=sys.stderr)
        runtimes.remove("rust_bf16")
    runs = args.runs if config != "paper" or args.paper_runs is None else args.paper_runs
    workers: dict[str, Worker] = {}
    try:
        for name in runtimes:
            argv, env = specs[name]
            workers[name] = Worker(name, argv, env)
        for name, w in workers.items():  # loading happens at start-up, one process at a time
            w.info = w.ask("info")
            print(f"== {config}: {name} loaded in {w.info['load_s']:.2f} s", file=sys.stderr)
        tasks = [t for t in args.tasks if any(t in w.info["tasks"] for w in workers.values())]
        gap = args.gap_ms / 1e3
        for task in tasks:  # warm-up, not timed
            for w in workers.values():
                if task in w.info["tasks"]:
                    w.ask(f"run {task} {args.warmup}")
                    time.sleep(gap)
        times: dict[str, dict[str, list[float]]] = {t: {} for t in tasks}
        cpus: dict[str, dict[str, list[float]]] = {t: {} for t in tasks}
        busy0, steal0 = cpu_busy_seconds()
        cpu0 = {n: w.cpu_seconds() for n, w in workers.items()}
        wall0 = time.perf_counter()
        load_samples = []
        names = list(workers)
        for r in range(runs):
            order = names[r % len(names):] + names[:r % len(names)]
            for task in tasks:
                for name in order:
                    w = workers[name]
                    if task not in w.info["tasks"]:
                        continue
                    reply = w.ask(f"run {task} 1")
                    times[task].setdefault(name, []).extend(reply["times"])
                    cpus[task].setdefault(name, []).extend(reply.get("cpu", []))
                    time.sleep(gap)
            load_samples.append(os.getloadavg()[0])
            print(f"== {config}: round {r + 1}/{runs}", file=sys.stderr)
        wall = time.perf_counter() - wall0
        busy1, steal1 = cpu_busy_seconds()
        ours = sum(w.cpu_seconds() - cpu0[n] for n, w in workers.items())
        other_cpu = max(0.0, (busy1 - busy0) - ours)
        rss_end = {n: w.ask("rss") for n, w in workers.items()}  # before the SGEMM's buffers
        # measured peak: N^3 SGEMM in the Rust worker (own kernel + gemm crate) and torch
        peak: dict[str, Any] = {}
        if "rust" in workers:
            peak.update(workers["rust"].ask(f"sgemm {args.sgemm_size} 5"))
        if "torch" in workers:
            peak.update(workers["torch"].ask(f"sgemm {args.sgemm_size} 5"))
        poses = {n: w.ask("pose") for n, w in workers.items()}
    finally:
        for w in workers.values():
            w.close()

    result: dict[str, Any] = {"config": config, "runs": runs, "warmup": args.warmup, "model": str(model),
                              "inputs": str(inputs), "tasks": {}}
    for task, per in times.items():
        result["tasks"][task] = {name: summarize(ts) for name, ts in per.items()}
        for name, cs in cpus[task].items():
            if cs:
                result["tasks"][task][name]["cpu_median_ms"] = statistics.median(cs) * 1e3
        med = {name: s["median_ms"] for name, s in result["tasks"][task].items()}
        ratios = {f"rust/{p}": med["rust"] / med[p] for p in med if p != "rust"} if "rust" in med else {}
        ratios.update({f"{a}/{b}": med[a] / med[b] for a, b in EXTRA_RATIOS if a in med and b in med})
        if ratios:
            result["tasks"][task]["ratios"] = ratios
    result["runtimes"] = {n: {**w.info, "rss_end": rss_end[n]} for n, w in workers.items()}
    result["load_s"] = {n: w.info["load_s"] for n, w in workers.items()}
    result["peak_rss_mib"] = {n: (rss_end[n]["vm_hwm_kib"] or 0) / 1024 for n in workers}
    # fp32 peak (the visual GFLOP/s below are fp32 work); the bf16 kernel's rate is reported apart
    peak_vals = [v for k, v in peak.items() if k.endswith("gflops") and v and "bf16" not in k]
    peak["measured_peak_gflops"] = max(peak_vals) if peak_vals else None
    result["sgemm_peak"] = peak
    vf = visual_flops(cfg)
    result["visual_flops"] = vf
    eff: dict[str, Any] = {}
    for task, pairs in (("visual_pair", 1), ("visual_window", int(cfg["seq_len"]) - 1)):
        for name, s in result["tasks"].get(task, {}).items():
            if name == "ratios":
                continue
            gf = pairs * vf["total"] / (s["median_ms"] / 1e3) / 1e9
            eff.setdefault(task, {})[name] = {"gflops": gf, "of_peak": gf / peak["measured_peak_gflops"] if peak["measured_peak_gflops"] else None}
    result["visual_gflops"] = eff
    ref = poses.get("torch")
    parity = {}
    if ref is not None:
        import numpy as np

        # With a motion prior (tiny) the Rust step's decode adds the prior of the cached
        # window, the torch step's does not: only the window forward is comparable there.
        kinds = ("window", "step") if (cfg.get("prior") or {}).get("rotation") in (None, "none") else ("window",)
        if len(kinds) == 1:
            print(f"== {config}: step poses not compared (motion prior: the workers' step decodes differ)", file=sys.stderr)
        for n, p in poses.items():
            for kind in kinds:
                if kind in p and kind in ref:
                    parity[f"{n}.{kind}"] = float(np.max(np.abs(np.asarray(p[kind]) - np.asarray(ref[kind]))))
    result["pose_max_abs_diff_vs_torch"] = parity
    result["load"] = {"wall_s": wall, "other_processes_cpu_s": other_cpu,
                      "other_processes_cpus": other_cpu / wall if wall else None, "steal_s": steal1 - steal0,
                      "loadavg_1min_samples": load_samples}
    return result


def cpu_line(m: dict[str, Any]) -> str:
    """The machine in one line: CPU model, cores, the SIMD / AMX flags that pick kernels."""
    return (f"CPU: {m.get('model_name')}, {m.get('cpus')} CPUs ({m.get('threads_per_core')} thread(s) per core), "
            f"hypervisor {m.get('hypervisor') or 'none'}, Linux {m.get('kernel')}; flags: {' '.join(m.get('flags_of_note', []))}; "
            f"AVX512-BF16 {'yes' if m.get('avx512_bf16') else 'no'}, AMX {'yes' if m.get('amx') else 'no'}")


def markdown(results: dict[str, Any]) -> str:
    lines = [cpu_line(results["machine"]), ""]
    for config, res in results["configs"].items():
        rts = [r for r in RUNTIMES if r in res["runtimes"]] + [r for r in res["runtimes"] if r not in RUNTIMES]
        ratio_names = [f"rust/{r}" for r in rts if r != "rust"] + [f"{a}/{b}" for a, b in EXTRA_RATIOS if a in rts and b in rts]
        ratio_names = [n for n in ratio_names if any(n in t.get("ratios", {}) for t in res["tasks"].values())]
        lines.append(f"### {config} ({res['runs']} timed runs per cell, median / p90 ms)\n")
        lines.append("| task | " + " | ".join(rts) + " | " + " | ".join(ratio_names) + " |")
        lines.append("|---" * (len(rts) + len(ratio_names) + 1) + "|")
        for task, per in res["tasks"].items():
            cells = []
            for r in rts:
                s = per.get(r)
                cells.append(f"{s['median_ms']:.2f} / {s['p90_ms']:.2f}" if s else "")
            ratios = per.get("ratios", {})
            rcells = [f"{ratios[n]:.2f}" if n in ratios else "" for n in ratio_names]
            lines.append(f"| {task} | " + " | ".join(cells) + " | " + " | ".join(rcells) + " |")
        lines.append("")
        lines.append("| runtime | load s | peak RSS MiB |")
        lines.append("|---|---|---|")
        for r in rts:
            lines.append(f"| {r} | {res['load_s'][r]:.2f} | {res['peak_rss_mib'][r]:.0f} |")
        lines.append("")
        pk = res["sgemm_peak"]
        lines.append(f"SGEMM {pk.get('n')}^3: " + ", ".join(f"{k} {v:.1f}" for k, v in pk.items() if k.endswith("gflops") and v))
        for task, per in res["visual_gflops"].items():
            lines.append(f"visual GFLOP/s ({task}, {res['visual_flops']['total'] / 1e9:.2f} GFLOP per pair): " +
                         ", ".join(f"{r} {v['gflops']:.1f}" + (f" ({100 * v['of_peak']:.0f} % of peak)" if v.get("of_peak") is not None else "")
                                   for r, v in per.items()))
        ld = res["load"]
        lines.append(f"other processes: {ld['other_processes_cpus']:.2f} CPUs on average over {ld['wall_s']:.0f} s, "
                     f"steal {ld['steal_s']:.1f} s; pose max |diff| vs torch: " +
                     ", ".join(f"{k} {v:.1e}" for k, v in res["pose_max_abs_diff_vs_torch"].items()))
        lines.append("")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", nargs="+", default=["paper", "tiny"], help="config names (models/NAME.json)")
    p.add_argument("--runs", type=int, default=20, help="timed runs per task and runtime")
    p.add_argument("--paper-runs", type=int, default=None, help="timed runs for the paper config (default --runs)")
    p.add_argument("--warmup", type=int, default=2, help="untimed runs per task and runtime first")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runtimes", nargs="+", default=list(RUNTIMES), choices=RUNTIMES)
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    p.add_argument("--variant", action="append", default=[], metavar="NAME=BASE:VAR=VALUE[,VAR=VALUE]",
                   help="one more runtime: BASE's worker with these environment variables, interleaved with the "
                        "others (A/B of a tuning knob, e.g. rust_kc512=rust_bf16:DAP_BF16_KC=512); repeatable")
    p.add_argument("--gap-ms", type=float, default=20.0, help="pause after each timed run")
    p.add_argument("--input-seed", type=int, default=0)
    p.add_argument("--sgemm-size", type=int, default=2048)
    p.add_argument("--work-dir", type=Path, default=Path(os.environ.get("TMPDIR", "/tmp")) / "dap-bench",
                   help="exports and inputs (reused between runs)")
    p.add_argument("--reexport", action="store_true", help="export the models again")
    p.add_argument("--no-build", action="store_true", help="do not run cargo build for the Rust worker")
    p.add_argument("--out", type=Path, default=None, help="results JSON (a .md with the tables is written next to it)")
    p.add_argument("--worker", choices=("torch", "torch_bf16", "ort", "bindings"), help=argparse.SUPPRESS)
    p.add_argument("worker_args", nargs="*", help=argparse.SUPPRESS)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.worker:
        model, inputs = (Path(a) for a in args.worker_args)
        workers = {"torch": worker_torch, "torch_bf16": lambda m, i, t: worker_torch(m, i, t, bf16=True), "ort": worker_ort,
                   "bindings": worker_bindings}
        workers[args.worker](model, inputs, args.threads)
        return 0
    sys.path.insert(0, str(ROOT / "python"))
    if not args.no_build:
        subprocess.run(["cargo", "build", "--release", "--quiet", "-p", "dap-runtime", "--example", "bench"], cwd=ROOT, check=True)
    args.work_dir.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {
        "command": " ".join(shlex.quote(a) for a in [Path(sys.executable).name, "scripts/bench.py"] + (argv or sys.argv[1:])),
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "git": git_state(),
        "machine": machine_info(),
        "threads": args.threads,
        "loadavg_start": os.getloadavg(),
        "top_processes_start": top_processes(),
        "configs": {},
    }
    print("== " + cpu_line(results["machine"]), file=sys.stderr)
    for config in args.configs:
        results["configs"][config] = bench_config(config, args)
    results["loadavg_end"] = os.getloadavg()
    results["top_processes_end"] = top_processes()
    text = markdown(results)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1) + "\n")
        args.out.with_suffix(".md").write_text(f"<!-- {results['command']} ({results['date']}, {results['git']}) -->\n\n" + text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
