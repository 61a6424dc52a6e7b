"""Module ablation of a trained fusion model at inference: each of the visual encoder,
inertial encoder, GNSS encoder, BCF and decoder in turn has its output replaced by zeros
where it enters the fusion, and the model is scored as dap.evaluate scores it
(docs/RESULTS.md "Module ablation"). Nothing is retrained: the table says what each
module contributes to this model's output, not what a model trained without it reaches.

    visual    f_v into BCF = 0 (the DTA still reads the images: the alignment stays)
    inertial  the DTA-aligned inertial features into BCF (align_v, align_g) = 0
    gnss      the GNSS encoder's features into BCF = 0 (the prior's GNSS steps stay)
    bcf       BCF's fused output = 0 (the decoder sees only its biases)
    decoder   the decoder's output not used: the motion prior alone

Usage:
    python scripts/ablate_modules.py --weights models/tiny-semireal.safetensors \
        --data data/semireal-64x128-seed7 --sequences 05 07 10 [--imu-delay 0]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Callable

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

from dap.data.kitti import load_sequence  # noqa: E402
from dap.evaluate import evaluate_sequences, prior_only_model  # noqa: E402
from dap.export import load_exported  # noqa: E402
from dap.timing import IMU_RATE_HZ  # noqa: E402

MODULES = ("visual", "inertial", "gnss", "bcf", "decoder")


def ablated(model: torch.nn.Module, module: str) -> torch.nn.Module:
    """`model` with `module`'s contribution zeroed (module doc); the weights are shared."""
    if module == "decoder":
        return prior_only_model(model)
    fuse: Callable[..., torch.Tensor] = model.fuse

    def zeroed(f_v: torch.Tensor, align_v: torch.Tensor, align_g: torch.Tensor, f_g: Any) -> torch.Tensor:
        if module == "visual":
            f_v = torch.zeros_like(f_v)
        elif module == "inertial":
            align_v, align_g = torch.zeros_like(align_v), torch.zeros_like(align_g)
        elif module == "gnss" and f_g is not None:
            f_g = torch.zeros_like(f_g)
        out = fuse(f_v, align_v, align_g, f_g)
        return torch.zeros_like(out) if module == "bcf" else out

    model.fuse = zeroed  # type: ignore[method-assign]
    return model


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--sequences", nargs="+", default=["05", "07", "10"])
    parser.add_argument("--imu-delay", type=float, default=0.0, help="seconds")
    args = parser.parse_args(argv)
    seqs = [load_sequence(args.data, name) for name in args.sequences]
    delay = int(round(args.imu_delay * IMU_RATE_HZ))
    rows = []
    for module in ("none", *MODULES):
        model, cfg = load_exported(args.weights)
        model.eval()
        if module != "none":
            model = ablated(model, module)
        s = evaluate_sequences(model, seqs, cfg, delay=delay, progress=False)
        rows.append((module, s))
        print(f"{module:9s} t_rel {s['mean_t_rel']:7.3f} %  r_rel {s['mean_r_rel']:6.3f}  "
              f"RPE(1) {s['mean_rpe1_t']:.3f} m  RPE(10) {s['mean_rpe10_t']:.3f} m", flush=True)
    base = rows[0][1]
    print(f"\n| removed ({args.data.name}, delay {args.imu_delay:+.1f} s) | t_rel % | r_rel deg/100m | RPE(1) m | RPE(10) m | t_rel change | RPE(1) change |")
    print("|---|---|---|---|---|---|---|")
    for module, s in rows:
        dt = (s["mean_t_rel"] / base["mean_t_rel"] - 1) * 100
        dr = (s["mean_rpe1_t"] / base["mean_rpe1_t"] - 1) * 100
        print(f"| {module} | {s['mean_t_rel']:.3f} | {s['mean_r_rel']:.3f} | {s['mean_rpe1_t']:.3f} | "
              f"{s['mean_rpe10_t']:.3f} | {dt:+.1f} % | {dr:+.1f} % |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
