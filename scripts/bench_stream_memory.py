"""Peak RSS of `dap-pose run` on long MCAP streams (docs/BENCHMARKS.md, "Memory on long streams").

    .venv/bin/python scripts/bench_stream_memory.py --minutes 10 120 \
        [--weights models/tiny-semireal.safetensors] [--binary target/release/dap-pose] \
        [--dir /tmp/dap-stream-memory] [--keep] [--json OUT.json]

For each length it writes a synthetic ROS 2 recording with the official mcap-ros2 writer
(the converter's schemas and message layout, `dap.data.to_mcap`): camera 10 Hz
CompressedImage PNG at 64x128 (256 distinct textured frames, ~15 KB each, cycled), IMU
100 Hz, GNSS NavSatFix with every frame; zstd chunks of 1 MiB, so 2 h are 72,000 frames
and ~1.1 GB. Then it runs `/usr/bin/time -v dap-pose run ... --threads 2 --quiet` on it,
samples the child's /proc/PID/status every 0.2 s (RssAnon, RssFile) and reports the
maximum resident set size of `time -v` beside the sampled peaks. The recordings are
deleted at the end unless --keep.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "python"))

from dap.data import to_mcap as tm  # noqa: E402

FPS = 10


def _frames_png(height: int = 64, width: int = 128, count: int = 256, seed: int = 0) -> list[bytes]:
    import cv2

    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width]
    out = []
    for k in range(count):
        base = np.stack([(2 * x + y + 5 * k) % 256, (4 * y + 3 * k) % 256, (x + 3 * y + 7 * k) % 256], -1)
        img = (base + rng.integers(0, 20, (height, width, 3))).clip(0, 255).astype(np.uint8)
        ok, buf = cv2.imencode(".png", img)
        assert ok
        out.append(buf.tobytes())
    return out


def write_stream(path: Path, minutes: float) -> dict:
    """A synthetic recording of `minutes` (see the module docs); returns its counts."""
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer

    frames = int(round(minutes * 60 * FPS))
    pngs = _frames_png()
    base = tm.BASE_EPOCH_NS
    frame_dt = 1_000_000_000 // FPS
    imu_dt = frame_dt // tm.IMU_PER_FRAME
    tmp = path.with_name(path.name + ".partial")
    counts = {"frames": frames, "imu": 0, "gnss": 0}
    with open(tmp, "wb") as fh:
        w = Writer(fh, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        s_img = w.register_msgdef("sensor_msgs/msg/CompressedImage", tm.COMPRESSED_IMAGE_DEF)
        s_imu = w.register_msgdef("sensor_msgs/msg/Imu", tm.IMU_DEF)
        s_gnss = w.register_msgdef("sensor_msgs/msg/NavSatFix", tm.NAVSATFIX_DEF)
        for k in range(frames):
            t = base + k * frame_dt
            first = 0 if k == 0 else (k - 1) * tm.IMU_PER_FRAME + 1
            for n in range(first, k * tm.IMU_PER_FRAME + 1):
                x = n * 0.01
                row = np.array([0.3 * math.sin(x), 0.2 * math.cos(0.7 * x), 9.81, 0.0, 0.01 * math.cos(x), 0.05 * math.sin(0.3 * x)])
                ns = base + n * imu_dt
                w.write_message(tm.TOPIC_IMU, s_imu, tm._imu_message(ns, row), log_time=ns, publish_time=ns, sequence=n)
                counts["imu"] += 1
            sec = k / FPS
            lla = np.array([49.0 + 7e-5 * sec, 8.4 + 1e-4 * sec, 110.0])
            w.write_message(tm.TOPIC_GNSS, s_gnss, tm._gnss_message(t, lla, np.array([0.5, 1.0])), log_time=t, publish_time=t, sequence=k)
            counts["gnss"] += 1
            msg = {"header": tm._header(t, tm.FRAME_CAMERA), "format": "png", "data": pngs[k % len(pngs)]}
            w.write_message(tm.TOPIC_IMAGE_COMPRESSED, s_img, msg, log_time=t, publish_time=t, sequence=k)
        w.finish()
    tmp.replace(path)
    counts["bytes"] = path.stat().st_size
    return counts


def _status(pid: int) -> dict[str, int]:
    out = {}
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return out
    for key in ("VmRSS", "RssAnon", "RssFile", "VmHWM"):
        m = re.search(rf"^{key}:\s+(\d+) kB", text, re.M)
        if m:
            out[key] = int(m.group(1))
    return out


def _child(pid: int) -> int | None:
    try:
        kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return None
    return int(kids[0]) if kids else None


def measure(binary: Path, weights: Path, mcap: Path, out_dir: Path) -> dict:
    """One `/usr/bin/time -v dap-pose run`; peak RSS (KiB) and the sampled RssAnon / RssFile peaks."""
    cmd = ["/usr/bin/time", "-v", str(binary), "run", "--weights", str(weights), "--input", str(mcap),
           "--output", str(out_dir / "poses.txt"), "--threads", "2", "--quiet"]
    start = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    peaks = {"RssAnon": 0, "RssFile": 0}
    child = None
    while proc.poll() is None:
        child = child or _child(proc.pid)
        if child:
            st = _status(child)
            for k in peaks:
                peaks[k] = max(peaks[k], st.get(k, 0))
        time.sleep(0.2)
    wall = time.monotonic() - start
    err = proc.stderr.read()
    m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", err)
    if proc.returncode != 0 or not m:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{err[-3000:]}")
    poses = sum(1 for _ in open(out_dir / "poses.txt"))
    user, system = (float(re.search(rf"{k} time \(seconds\): ([\d.]+)", err).group(1)) for k in ("User", "System"))
    faults = int(re.search(r"Minor \(reclaiming a frame\) page faults: (\d+)", err).group(1))
    return {"max_rss_kib": int(m.group(1)), "user_s": user, "sys_s": system, "minor_faults": faults, "peak_rss_anon_kib": peaks["RssAnon"],
            "peak_rss_file_kib": peaks["RssFile"], "wall_s": round(wall, 1), "poses": poses,
            "command": " ".join(cmd[2:])}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, nargs="+", default=[10, 120])
    p.add_argument("--weights", type=Path, default=ROOT / "models/tiny-semireal.safetensors")
    p.add_argument("--binary", type=Path, default=ROOT / "target/release/dap-pose")
    p.add_argument("--dir", type=Path, default=Path("/tmp/dap-stream-memory"))
    p.add_argument("--keep", action="store_true", help="keep the recordings (reused by a later run)")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    args.dir.mkdir(parents=True, exist_ok=True)
    rows = []
    try:
        for minutes in args.minutes:
            mcap = args.dir / f"stream-{minutes:g}min.mcap"
            if mcap.exists():
                counts = {"bytes": mcap.stat().st_size}
            else:
                t0 = time.monotonic()
                counts = write_stream(mcap, minutes)
                print(f"wrote {mcap} in {time.monotonic() - t0:.0f} s: {counts}", file=sys.stderr)
            r = measure(args.binary, args.weights, mcap, args.dir)
            r.update(minutes=minutes, mcap_bytes=counts["bytes"])
            print(json.dumps(r), file=sys.stderr)
            rows.append(r)
    finally:
        if not args.keep:
            for f in args.dir.glob("stream-*.mcap*"):
                f.unlink()
    print("| stream | MCAP | poses | peak RSS (time -v) | peak RssAnon | peak RssFile | wall | user / sys CPU | minor faults |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['minutes']:g} min | {r['mcap_bytes'] / 1e6:,.0f} MB | {r['poses']:,} | {r['max_rss_kib']:,} KiB | "
              f"{r['peak_rss_anon_kib']:,} KiB | {r['peak_rss_file_kib']:,} KiB | {r['wall_s']} s | {r['user_s']} / {r['sys_s']} s | "
              f"{r['minor_faults']:,} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
