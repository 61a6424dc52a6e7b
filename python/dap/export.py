"""Export a DAP-Pose model for the Rust runtime: safetensors weights, ONNX, golden tensors.

    python -m dap.export --checkpoint RUN/best.pt --out DIR [--golden] [--no-onnx]
    python -m dap.export --config tiny|small|paper|PATH --seed N --out DIR [--golden]
    python -m dap.export --write-test-fixtures [--out DIR]

Files (docs/EXPORT.md is the reference; docs/DESIGN.md section 6):

- `model.safetensors`: the weights file (dap.weights describes the format).
- `model.onnx`: the inference graph (eval mode, hard-argmax DTA) with a dynamic batch
  axis, checked here against PyTorch with onnxruntime at another batch size.
- `golden.safetensors` (--golden): seeded inputs and the output of every module for
  them (dap.golden), for the Rust parity tests.
- `--write-test-fixtures`: the small committed fixtures tests/fixtures/{model,golden}_*.

Checkpoints are read by dap.checkpoint (weights_only, never unpickling code).
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from .checkpoint import git_commit, load_checkpoint_model
from .cli import UserError, add_debug_flag, command
from .config import ConfigError, load_config, n_pairs, validate_config
from .ins import CAMERA_STEP_SOURCES
from .golden import (FIXTURES_DIR, draw_inputs, forward_reference, random_inputs, random_model,
                     reference_mode, write_fixtures, write_golden)
from .model import DAPPose, needs_gnss_cam, needs_gnss_cam_log_var, needs_pair_dt
from .weights import WeightsError, load_weights_into, read_weights, save_weights, weights_metadata

ONNX_OPSET = 17
DEFAULT_ONNX_TOLERANCE = 1e-4
ONNX_EXPORT_BATCH = 1  # traced at 1 ...
ONNX_CHECK_BATCH = 2   # ... checked at 2, which proves the batch axis really is dynamic
ONNX_CHECK_SEED = 12345


class ExportError(UserError, RuntimeError):
    """Export failed for a reason the user can act on (bad weights file, ONNX mismatch, ...)."""


class OnnxMismatchError(ExportError):
    """onnxruntime disagrees with PyTorch beyond the tolerance."""



# ----------------------------------------------------------------------------- weights


def load_exported(path: str | Path) -> tuple[DAPPose, dict[str, Any]]:
    """Rebuild the PyTorch model from model.safetensors (strict: every name and shape must match).

    The dropped num_batches_tracked counters come back as 0; eval mode never reads them.
    """
    try:
        tensors, cfg, _ = read_weights(path)
    except WeightsError as exc:
        raise ExportError(str(exc)) from exc
    model = DAPPose(cfg)
    try:
        load_weights_into(model, tensors)
    except RuntimeError as exc:
        raise ExportError(f"{path}: weights do not match the stored config: {exc}") from exc
    return model.eval(), cfg


# ----------------------------------------------------------------------------- ONNX


def onnx_io_names(cfg: dict[str, Any]) -> tuple[list[str], list[str]]:
    """Graph input and output names for a config, in order (docs/EXPORT.md)."""
    use_dta, vig = bool(cfg["use_dta"]), cfg["modalities"] == "VIG"
    rotation_dta = use_dta and cfg["dta"].get("score", "cosine") == "rotation"
    inputs = ["images", "imu"] + (["gnss"] if vig else []) + (["imu_valid"] if use_dta else [])
    inputs += ["pair_dt"] if needs_pair_dt(cfg) else []
    inputs += ["gnss_cam"] if needs_gnss_cam(cfg) else []
    inputs += ["gnss_cam_log_var"] if needs_gnss_cam_log_var(cfg) else []
    outputs = ["pose"] + (["shift_v"] if use_dta else []) + (["shift_g"] if use_dta and vig and not rotation_dta else [])
    outputs += ["log_var"] if cfg["decoder"].get("covariance", "none") == "diagonal" else []
    return inputs, outputs


class InferenceGraph(nn.Module):
    """DAPPose with positional inputs and tuple outputs, the form torch.onnx traces."""

    def __init__(self, model: DAPPose) -> None:
        super().__init__()
        self.model = model
        self.input_names, self.output_names = onnx_io_names(model.config)

    def forward(self, *args: torch.Tensor) -> tuple[torch.Tensor, ...]:
        named = dict(zip(self.input_names, args))
        out = self.model(named["images"], named["imu"], named.get("gnss"), named.get("imu_valid"), align_mode="hard",
                         pair_dt=named.get("pair_dt"), gnss_cam=named.get("gnss_cam"),
                         gnss_cam_log_var=named.get("gnss_cam_log_var"))
        return tuple(out[k] for k in self.output_names)


def export_onnx(model: DAPPose, path: str | Path, metadata: dict[str, str] | None = None) -> Path:
    """Trace the hard-argmax inference graph to ONNX (opset 17, dynamic batch axis 0)."""
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    graph = InferenceGraph(model)
    inputs = random_inputs(model.config, ONNX_EXPORT_BATCH, torch.Generator().manual_seed(0))
    args = tuple(inputs[k] for k in graph.input_names)
    dynamic = {name: {0: "batch"} for name in graph.input_names + graph.output_names}
    # The exporter restores the *wrapper's* training flag afterwards, recursively: a fresh
    # wrapper (training=True) would flip the model into training mode. Make it eval first.
    with reference_mode(model), warnings.catch_warnings():
        graph.eval()
        # Shape checks in the model become constants of the trace: expected, and the
        # tracer's warnings about them would only hide real messages.
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", message=".*dynamo.*")
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", category=UserWarning)
        torch.onnx.export(graph, args, str(path), input_names=graph.input_names, output_names=graph.output_names,
                          dynamic_axes=dynamic, opset_version=ONNX_OPSET, do_constant_folding=True, dynamo=False)
    proto = onnx.load(str(path))
    _declare_output_shapes(proto, model.config)
    for key, value in sorted((metadata or {}).items()):
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))
    return path


def _declare_output_shapes(proto: Any, cfg: dict[str, Any]) -> None:
    """Write the exact output shapes into the graph: (batch, N, 6) and (batch, N).

    The tracer cannot tell the pair axis from the batch axis after the decoder's transposes
    and declares pose as (batch, batch, 6); consumers that trust declared shapes would be misled.
    """
    n = n_pairs(cfg)
    for output in proto.graph.output:
        dims = output.type.tensor_type.shape.dim
        want: list[int | str] = ["batch", n, 6] if output.name == "pose" else ["batch", n]
        del dims[:]
        for value in want:
            d = dims.add()
            if isinstance(value, str):
                d.dim_param = value
            else:
                d.dim_value = value


def run_onnx(path: str | Path, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Run an exported graph with onnxruntime on CPU -> outputs by name."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = max(1, torch.get_num_threads())  # follow the caller's thread budget
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]
    return dict(zip(names, session.run(names, inputs)))


@dataclass
class OnnxCheck:
    batch: int
    pose_max_abs_diff: float
    shifts_equal: bool
    tolerance: float


def check_onnx(model: DAPPose, path: str | Path, batch: int = ONNX_CHECK_BATCH, seed: int = ONNX_CHECK_SEED,
               tolerance: float = DEFAULT_ONNX_TOLERANCE) -> OnnxCheck:
    """Compare onnxruntime with PyTorch on seeded random inputs; raise OnnxMismatchError if
    the pose differs by more than `tolerance` (max abs) or any shift differs."""
    import onnx

    onnx.checker.check_model(str(path))
    draw = draw_inputs(model, batch, seed)
    in_names, out_names = onnx_io_names(model.config)
    with reference_mode(model):
        ref = forward_reference(model, draw.inputs)
    got = run_onnx(path, {k: draw.inputs[k].numpy() for k in in_names})
    missing = [k for k in out_names if k not in got]
    if missing:
        raise OnnxMismatchError(f"{path}: ONNX graph lacks outputs {missing}")
    diff = float(np.abs(got["pose"].astype(np.float64) - ref["pose"].numpy().astype(np.float64)).max())
    shifts_equal = all(np.array_equal(got[k], ref[k].numpy()) for k in out_names if k.startswith("shift"))
    result = OnnxCheck(batch, diff, shifts_equal, tolerance)
    if not shifts_equal:
        bad = [k for k in out_names if k.startswith("shift") and not np.array_equal(got[k], ref[k].numpy())]
        raise OnnxMismatchError(f"{path}: onnxruntime selects other DTA shifts than PyTorch ({', '.join(bad)}) "
                                f"at batch {batch}; pose max abs diff {diff:.3g}")
    if not diff <= tolerance:  # written so a NaN diff fails too
        raise OnnxMismatchError(f"{path}: onnxruntime pose differs from PyTorch by {diff:.3g} (max abs) "
                                f"at batch {batch}, above the tolerance {tolerance:g}")
    return result


# ----------------------------------------------------------------------------- driver


@dataclass
class ExportReport:
    files: list[Path] = field(default_factory=list)
    onnx_check: OnnxCheck | None = None


def export_model(model: DAPPose, out_dir: str | Path, source: str, *, onnx: bool = True, golden: bool = False,
                 onnx_tolerance: float = DEFAULT_ONNX_TOLERANCE, golden_batch: int = 1, golden_seed: int = 0,
                 commit: str | None = None) -> ExportReport:
    """Write model.safetensors, model.onnx (checked) and optionally golden.safetensors."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    model.eval()
    report = ExportReport()
    report.files.append(save_weights(model, out_dir / "model.safetensors", source, commit))
    if onnx:
        meta = weights_metadata(model.config, source, commit)
        onnx_path = export_onnx(model, out_dir / "model.onnx", meta)
        report.files.append(onnx_path)
        report.onnx_check = check_onnx(model, onnx_path, tolerance=onnx_tolerance)
    if golden:
        report.files.append(write_golden(model, out_dir / "golden.safetensors", golden_seed, golden_batch, source))
    return report


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dap.export", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path, help="dap.train checkpoint (e.g. RUN/best.pt, or the RUN folder)")
    src.add_argument("--config", help="tiny | small | paper | PATH: random weights (tests, Rust parity)")
    src.add_argument("--write-test-fixtures", action="store_true",
                     help="regenerate tests/fixtures/{model,golden}_*.safetensors (or into --out)")
    p.add_argument("--seed", type=int, default=0, help="weights seed with --config (default 0)")
    p.add_argument("--camera-step", choices=CAMERA_STEP_SOURCES, default=None,
                   help="set the exported config's prior.camera_step (where the gnss_step prior's camera-frame "
                        "steps come from; computed outside the network, so the weights and graph are unchanged)")
    p.add_argument("--out", type=Path, help="output folder (required unless --write-test-fixtures)")
    p.add_argument("--golden", action="store_true", help="also write golden.safetensors")
    p.add_argument("--golden-batch", type=int, default=1, help="batch size of the golden inputs (default 1)")
    p.add_argument("--golden-seed", type=int, default=0, help="seed of the golden inputs (default 0)")
    p.add_argument("--no-onnx", action="store_true", help="skip model.onnx")
    p.add_argument("--onnx-tolerance", type=float, default=DEFAULT_ONNX_TOLERANCE,
                   help=f"max abs pose difference onnxruntime vs PyTorch (default {DEFAULT_ONNX_TOLERANCE:g})")
    return add_debug_flag(p)


def _size(path: Path) -> str:
    return f"{path.stat().st_size / 1024:.1f} KiB"


@command
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.onnx_tolerance < 0 or math.isnan(args.onnx_tolerance):
        parser.error("--onnx-tolerance must be >= 0")
    if args.golden_batch < 1:
        parser.error("--golden-batch must be >= 1")
    if args.write_test_fixtures:
        for path in write_fixtures(args.out or FIXTURES_DIR):
            print(f"wrote {path} ({_size(path)})")
        return 0
    if args.out is None:
        parser.error("--out is required")
    if args.checkpoint is not None:
        model, _, _ = load_checkpoint_model(args.checkpoint)
        source = str(args.checkpoint)
    else:
        try:
            cfg = load_config(args.config)
        except (ConfigError, OSError, ValueError) as exc:
            raise ExportError(f"config {args.config!r}: {exc}") from exc
        model = random_model(cfg, args.seed)
        source = f"random-seed-{args.seed}"
    if args.camera_step is not None:
        model.config.setdefault("prior", {})["camera_step"] = args.camera_step
        try:
            validate_config(model.config)  # the rules of an eskf source (dap.config)
        except ConfigError as exc:
            parser.error(f"--camera-step {args.camera_step}: {exc}")
        source += f" (prior.camera_step {args.camera_step})"
    # errors of the input (checkpoint, weights, golden, ONNX check) end in one line (dap.cli)
    report = export_model(model, args.out, source, onnx=not args.no_onnx, golden=args.golden,
                          onnx_tolerance=args.onnx_tolerance, golden_batch=args.golden_batch,
                          golden_seed=args.golden_seed, commit=git_commit())
    for path in report.files:
        print(f"wrote {path} ({_size(path)})")
    if report.onnx_check is not None:
        c = report.onnx_check
        print(f"onnx check (onnxruntime vs PyTorch, batch {c.batch}): pose max abs diff {c.pose_max_abs_diff:.3g} "
              f"(tolerance {c.tolerance:g}), shifts identical")
    return 0


if __name__ == "__main__":
    sys.exit(main())
