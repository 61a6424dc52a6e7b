"""Export a DAP-Pose model for the Rust runtime: safetensors weights, ONNX, golden tensors.

    python -m dap.export --checkpoint RUN/best.pt --out DIR [--golden] [--no-onnx]
    python -m dap.export --config tiny|small|paper|PATH --seed N --out DIR [--golden]
    python -m dap.export --write-test-fixtures [--out DIR]

Files (docs/EXPORT.md is the reference; DESIGN.md section 6):

- `model.safetensors`: the eval-mode state_dict, every tensor F32 and contiguous, named
  exactly as in PyTorch, minus BatchNorm's `num_batches_tracked` counters (integers that
  inference never reads); `__metadata__` = format "dap-pose", version "1", config (the
  model config as compact JSON), source, and git_commit when known.
- `model.onnx`: the inference graph (eval mode, hard-argmax DTA) with a dynamic batch
  axis, checked here against PyTorch with onnxruntime at another batch size.
- `golden.safetensors` (--golden): seeded inputs and the output of every module for
  them, under fixed names (GOLDEN_* below), for the Rust parity tests.
- `--write-test-fixtures`: the small committed fixtures tests/fixtures/{model,golden}_*.

All safetensors files are written by `write_safetensors`, which fixes the byte layout
(safetensors.torch.save_file serialises `__metadata__` from a hash map, so its key order
and hence the bytes change from run to run; fixtures must regenerate byte-identically).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import struct
import sys
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from . import geometry
from .config import (ConfigError, config_from_json, config_to_json, copy_config, load_config, n_candidates,
                     n_pairs)
from .model import DAPPose
from .model.motion_prior import MotionPrior

REPO_ROOT = Path(__file__).resolve().parents[2]
FIXTURES_DIR = REPO_ROOT / "tests" / "fixtures"

WEIGHTS_FORMAT = "dap-pose"
GOLDEN_FORMAT = "dap-pose-golden"
FORMAT_VERSION = "1"
CHECKPOINT_FORMAT = "dap-pose-checkpoint"  # what dap.train writes

ONNX_OPSET = 17
DEFAULT_ONNX_TOLERANCE = 1e-4
ONNX_EXPORT_BATCH = 1  # traced at 1 ...
ONNX_CHECK_BATCH = 2   # ... checked at 2, which proves the batch axis really is dynamic
ONNX_CHECK_SEED = 12345

# Random inputs are re-drawn until every DTA argmax leads the runner-up (among valid
# candidates) by at least this much cosine similarity, so float differences between
# implementations (~1e-6) cannot flip a selected shift. Fixtures ask for more.
DEFAULT_ARGMAX_MARGIN = 1e-5
FIXTURE_ARGMAX_MARGIN = 1e-4
MAX_INPUT_DRAWS = 200
MASK_EFFECT_DRAWS = 20

# Step-by-step tensors captured by forward hooks (module name -> golden name), so a parity
# failure can be pinned to one block. Names that the model lacks are skipped.
GOLDEN_HOOKS = (
    "bcf.self_v", "bcf.self_i_v", "bcf.self_i_g", "bcf.self_g",
    "bcf.norm_vi", "bcf.norm_gi", "dta_v.decoder", "dta_g.decoder",
)


class ExportError(RuntimeError):
    """Export failed for a reason the user can act on (bad checkpoint, ONNX mismatch, ...)."""


class OnnxMismatchError(ExportError):
    """onnxruntime disagrees with PyTorch beyond the tolerance."""


# ----------------------------------------------------------------------------- models


def randomize_normalization(model: nn.Module, generator: torch.Generator) -> None:
    """Give BatchNorm / LayerNorm non-trivial parameters and running statistics.

    PyTorch initialises them to the identity (weight 1, bias 0, mean 0, var 1), so weights
    straight from the constructor would let a Rust runtime that ignored them pass parity.
    """
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, nn.modules.batchnorm._BatchNorm):
                c = module.num_features
                module.weight.copy_(torch.rand(c, generator=generator) + 0.5)         # [0.5, 1.5)
                module.bias.copy_(0.1 * torch.randn(c, generator=generator))
                module.running_mean.copy_(0.1 * torch.randn(c, generator=generator))
                module.running_var.copy_(torch.rand(c, generator=generator) * 1.5 + 0.5)  # [0.5, 2)
            elif isinstance(module, nn.LayerNorm) and module.elementwise_affine:
                shape = module.normalized_shape
                module.weight.copy_(torch.rand(shape, generator=generator) * 0.4 + 0.8)  # [0.8, 1.2)
                module.bias.copy_(0.1 * torch.randn(shape, generator=generator))


def random_model(cfg: dict[str, Any], seed: int) -> DAPPose:
    """Deterministic random weights: torch.manual_seed(seed), PyTorch's default init, then
    `randomize_normalization` from a generator seeded with `seed`. Eval mode."""
    torch.manual_seed(seed)
    model = DAPPose(cfg)
    generator = torch.Generator().manual_seed(seed)
    randomize_normalization(model, generator)
    with torch.no_grad():
        if model.prior.enabled:
            # The trainer starts the residual head at zero; parity must see the decoder.
            model.decoder.head.reset_parameters()
        if model.inertial.normalize:
            model.inertial.set_statistics(torch.randn(6, generator=generator) * 0.5,
                                          torch.rand(6, generator=generator) * 2.0 + 0.05)
    return model.eval()


def load_checkpoint(path: str | Path) -> tuple[DAPPose, dict[str, Any]]:
    """Model (eval) and config from a dap.train checkpoint (a run folder means its best.pt)."""
    path = Path(path)
    if path.is_dir():
        path = path / "best.pt"
    if not path.is_file():
        raise ExportError(f"checkpoint not found: {path}")
    try:
        # weights_only=False: the checkpoint also holds RNG states (numpy objects); it is
        # our own training output, read from a path the user named.
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - torch raises many types for a non-checkpoint
        raise ExportError(f"{path}: cannot be read as a PyTorch checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise ExportError(f"{path}: not a dap-pose training checkpoint "
                          f"(expected format {CHECKPOINT_FORMAT!r}, found {found!r})")
    for key in ("config", "model"):
        if key not in state:
            raise ExportError(f"{path}: checkpoint has no {key!r} entry")
    try:
        model = DAPPose(state["config"])
    except ConfigError as exc:
        raise ExportError(f"{path}: invalid model config in checkpoint: {exc}") from exc
    try:
        model.load_state_dict(state["model"], strict=True)
    except RuntimeError as exc:
        raise ExportError(f"{path}: weights do not match the checkpoint's config: {exc}") from exc
    return model.eval(), model.config


def git_commit() -> str | None:
    """HEAD of the repository (with -dirty), or None outside a git checkout."""
    from .train import git_commit as train_git_commit  # lazy: dap.train pulls in the data stack

    commit = train_git_commit()
    return None if commit == "unknown" else commit


# ----------------------------------------------------------------------------- safetensors

_ST_DTYPES = {torch.float32: "F32", torch.float64: "F64", torch.int64: "I64", torch.int32: "I32",
              torch.uint8: "U8"}


def write_safetensors(path: str | Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> None:
    """Write a safetensors file with a fixed byte layout (same inputs -> same bytes).

    Layout: u64 little-endian header length, JSON header {"__metadata__": {sorted keys},
    tensors in data order}, padded with spaces to a multiple of 8, then the raw
    little-endian C-order data. Tensors are ordered by (larger element size first, name), so
    every tensor starts at a multiple of its element size (the order safetensors itself uses).
    """
    if sys.byteorder != "little":
        raise ExportError("writing safetensors needs a little-endian host")
    for key, value in metadata.items():
        if not isinstance(value, str):
            raise TypeError(f"metadata {key!r} must be a string, got {type(value).__name__}")
    order = sorted(tensors, key=lambda k: (-tensors[k].element_size(), k))
    header: dict[str, Any] = {"__metadata__": dict(sorted(metadata.items()))}
    blobs: list[bytes] = []
    offset = 0
    for name in order:
        t = tensors[name].detach().cpu().contiguous()
        if t.dtype not in _ST_DTYPES:
            raise TypeError(f"tensor {name!r}: unsupported dtype {t.dtype}")
        raw = t.numpy().tobytes()
        header[name] = {"dtype": _ST_DTYPES[t.dtype], "shape": list(t.shape), "data_offsets": [offset, offset + len(raw)]}
        blobs.append(raw)
        offset += len(raw)
    text = json.dumps(header, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(text)))
        f.write(text)
        for raw in blobs:
            f.write(raw)


def read_safetensors(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """(tensors, metadata) of a safetensors file."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        metadata = dict(f.metadata() or {})
        tensors = {name: f.get_tensor(name) for name in f.keys()}
    return tensors, metadata


def is_dropped_key(name: str) -> bool:
    """State-dict entries left out of the weights file: BatchNorm's step counters."""
    return name.endswith("num_batches_tracked")


def export_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """The eval-mode state_dict as the weights file holds it: F32, contiguous, own storage."""
    out: dict[str, torch.Tensor] = {}
    for name, value in model.state_dict().items():
        if is_dropped_key(name):
            continue
        if not value.is_floating_point():
            raise ExportError(f"state_dict entry {name!r} has dtype {value.dtype}; the weights format is F32 only")
        out[name] = value.detach().to("cpu", torch.float32).contiguous().clone()
    return out


def weights_metadata(cfg: dict[str, Any], source: str, commit: str | None = None) -> dict[str, str]:
    meta = {"format": WEIGHTS_FORMAT, "version": FORMAT_VERSION, "config": config_to_json(cfg), "source": source}
    if commit:
        meta["git_commit"] = commit
    return meta


def save_weights(model: DAPPose, path: str | Path, source: str, commit: str | None = None) -> Path:
    """Write model.safetensors (see the module doc)."""
    path = Path(path)
    write_safetensors(path, export_state_dict(model), weights_metadata(model.config, source, commit))
    return path


def _check_format(path: Path, metadata: dict[str, str], expected: str) -> None:
    if metadata.get("format") != expected:
        raise ExportError(f"{path}: not a {expected} file (metadata format = {metadata.get('format')!r})")
    version = metadata.get("version", "")
    if version.split(".")[0] != FORMAT_VERSION:
        raise ExportError(f"{path}: unsupported {expected} version {version!r} (this code reads {FORMAT_VERSION}.x)")


def load_exported(path: str | Path) -> tuple[DAPPose, dict[str, Any]]:
    """Rebuild the PyTorch model from model.safetensors (strict: every name and shape must match).

    The dropped num_batches_tracked counters come back as 0; eval mode never reads them.
    """
    path = Path(path)
    if not path.is_file():
        raise ExportError(f"weights file not found: {path}")
    tensors, metadata = read_safetensors(path)
    _check_format(path, metadata, WEIGHTS_FORMAT)
    try:
        cfg = config_from_json(metadata["config"])
    except (KeyError, ValueError) as exc:
        raise ExportError(f"{path}: missing or invalid config metadata: {exc}") from exc
    model = DAPPose(cfg)
    state = dict(tensors)
    for name, value in model.state_dict().items():
        if is_dropped_key(name) and name not in state:
            state[name] = torch.zeros_like(value)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ExportError(f"{path}: weights do not match the stored config: {exc}") from exc
    return model.eval(), cfg


# ----------------------------------------------------------------------------- inputs


def edge_validity(cfg: dict[str, Any], batch: int) -> torch.Tensor:
    """(B, N, J) bool imu_valid as windows at the edges of a stream produce them (delay 0).

    With R = imu_per_frame: element 0 sits at a sequence start, candidate j of pair k
    starts at stamp R k + j, so j < -R k is invalid (the first pairs' most negative shifts).
    Element 1 sits at the end of the stream: windows ending past stamp R N are invalid (the
    last pairs' positive shifts).
    Later elements are all valid. Shift 0 is always valid (CONVENTIONS.md).
    """
    n, r = n_pairs(cfg), int(cfg["imu_per_frame"])
    shifts = torch.arange(cfg["offset_min"], cfg["offset_max"] + 1)        # (J,)
    start = r * torch.arange(n)[:, None] + shifts[None, :]                 # first stamp, (N, J)
    valid = torch.ones(batch, n, len(shifts), dtype=torch.bool)
    if batch > 0:
        valid[0] = start >= 0
    if batch > 1:
        valid[1] = start + r <= r * n
    return valid


def random_inputs(cfg: dict[str, Any], batch: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """One draw of plausible random model inputs (the keys DAPPose.forward takes).

    images in [0, 1]; IMU around gravity on z with small rates; GNSS (dx, dy, dz, norm)
    with a consistent norm and, for element 0, one outage pair (all zeros) when N > 2.
    """
    s, h, w = cfg["seq_len"], cfg["image_height"], cfg["image_width"]
    n, j, l = n_pairs(cfg), n_candidates(cfg), int(cfg["imu_per_frame"]) + 1
    images = torch.rand(batch, s, 3, h, w, generator=generator)
    scale = torch.tensor([1.0, 1.0, 1.0, 0.1, 0.1, 0.1])
    gravity = torch.tensor([0.0, 0.0, 9.81, 0.0, 0.0, 0.0])
    imu = torch.randn(batch, n, j, l, 6, generator=generator) * scale + gravity
    out = {"images": images, "imu": imu}
    if cfg["modalities"] == "VIG":
        d = torch.randn(batch, n, 3, generator=generator) * 0.5 + torch.tensor([0.0, 1.0, 0.0])
        gnss = torch.cat([d, d.norm(dim=-1, keepdim=True)], dim=-1)
        if n > 2:
            gnss[0, 2] = 0.0
        out["gnss"] = gnss
    out["imu_valid"] = edge_validity(cfg, batch)
    if MotionPrior(cfg).enabled:
        # KITTI's frame clock: ~0.0965 s intervals with jitter
        out["pair_dt"] = 0.09 + 0.02 * torch.rand(batch, n, generator=generator)
    return out


def _dta_keys(model: DAPPose) -> list[tuple[str, str]]:
    """(similarity, shift) output keys of the DTAs the model has."""
    if not model.use_dta:
        return []
    return [("sim_v", "shift_v")] + ([("sim_g", "shift_g")] if model.has_gnss else [])


def argmax_margin(sim: torch.Tensor, valid: torch.Tensor) -> float:
    """Smallest lead of the best valid candidate over the second best, over all pairs."""
    if sim.shape[-1] < 2:
        return math.inf
    masked = sim.masked_fill(~valid, -math.inf)
    top = masked.topk(2, dim=-1).values
    gap = top[..., 0] - top[..., 1]
    gap = torch.where(torch.isinf(top[..., 1]), torch.full_like(gap, math.inf), gap)  # one valid candidate
    return float(gap.min())


def _forward(model: DAPPose, inputs: dict[str, torch.Tensor], intermediates: bool = False) -> dict[str, torch.Tensor]:
    return model(inputs["images"], inputs["imu"], inputs.get("gnss"), inputs["imu_valid"],
                 align_mode="hard", return_intermediates=intermediates, pair_dt=inputs.get("pair_dt"))


@contextlib.contextmanager
def reference_mode(model: nn.Module) -> Iterator[None]:
    """Eval, no grad, and the plain (non-fused) attention path, restored afterwards.

    PyTorch's fused transformer "fast path" depends on the build and on grad mode; turning
    it off makes reference numbers the textbook maths that ONNX and Rust implement.
    """
    was_training = model.training
    fast = torch.backends.mha.get_fastpath_enabled()
    model.eval()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        with torch.no_grad():
            yield
    finally:
        torch.backends.mha.set_fastpath_enabled(fast)
        model.train(was_training)


@dataclass
class InputDraw:
    inputs: dict[str, torch.Tensor]
    draws: int               # how many draws it took
    margin: float            # smallest DTA argmax margin (inf without DTA)
    mask_changed: int        # pairs whose raw-similarity argmax is an invalid candidate


def draw_inputs(model: DAPPose, batch: int, seed: int, min_margin: float = DEFAULT_ARGMAX_MARGIN,
                require_mask_effect: bool = False) -> InputDraw:
    """Seeded random inputs whose DTA selections are unambiguous (margin >= min_margin).

    With require_mask_effect, also try to make masking matter: for at least one pair the
    best raw similarity belongs to an invalid candidate, so a runtime that forgot the mask
    picks another shift. A trained model may make that rare, so after MASK_EFFECT_DRAWS
    draws the first draw with a good margin is taken instead (mask_changed says which
    happened). Draws come one after another from one generator, so the result is a
    function of (model, batch, seed) only.
    """
    generator = torch.Generator().manual_seed(seed)
    cfg = model.config
    need_mask = require_mask_effect and model.use_dta
    fallback: InputDraw | None = None
    with reference_mode(model):
        for attempt in range(1, MAX_INPUT_DRAWS + 1):
            inputs = random_inputs(cfg, batch, generator)
            out = _forward(model, inputs)
            valid = inputs["imu_valid"]
            margin, changed = math.inf, 0
            for sim_key, shift_key in _dta_keys(model):
                margin = min(margin, argmax_margin(out[sim_key], valid))
                raw_best = out[sim_key].argmax(dim=-1)
                changed += int((raw_best != out[shift_key]).sum())
            if margin < min_margin:
                continue
            draw = InputDraw(inputs, attempt, margin, changed)
            if changed > 0 or not need_mask:
                return draw
            fallback = fallback or draw
            if attempt >= MASK_EFFECT_DRAWS:
                return fallback
    if fallback is not None:
        return fallback
    raise ExportError(f"no input draw in {MAX_INPUT_DRAWS} met the DTA argmax margin {min_margin}; "
                      "lower the margin or change the seed")


# ----------------------------------------------------------------------------- ONNX


def onnx_io_names(cfg: dict[str, Any]) -> tuple[list[str], list[str]]:
    """Graph input and output names for a config, in order (docs/EXPORT.md)."""
    use_dta, vig = bool(cfg["use_dta"]), cfg["modalities"] == "VIG"
    inputs = ["images", "imu"] + (["gnss"] if vig else []) + (["imu_valid"] if use_dta else [])
    inputs += ["pair_dt"] if MotionPrior(cfg).enabled else []
    outputs = ["pose"] + (["shift_v"] if use_dta else []) + (["shift_g"] if use_dta and vig else [])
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
                         pair_dt=named.get("pair_dt"))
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
        ref = _forward(model, draw.inputs)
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


# ----------------------------------------------------------------------------- golden tensors


def compose_batch_poses(pose: torch.Tensor) -> np.ndarray:
    """(B, N, 6) (rx, ry, rz, tx, ty, tz) -> (B, N+1, 4, 4) float64 absolute poses from identity."""
    p = pose.detach().cpu().numpy().astype(np.float64)
    return np.stack([geometry.compose_poses(geometry.euler_trans_to_pose(p[b, :, :3], p[b, :, 3:]))
                     for b in range(p.shape[0])])


def golden_tensors(model: DAPPose, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Inputs and every module's output under the golden names (docs/EXPORT.md)."""
    b, n = inputs["images"].shape[0], n_pairs(model.config)
    captured: dict[str, torch.Tensor] = {}
    modules = dict(model.named_modules())
    handles = []
    for name in GOLDEN_HOOKS:
        if name in modules:
            def hook(_m: nn.Module, _args: Any, output: Any, name: str = name) -> None:
                captured[name] = (output[0] if isinstance(output, tuple) else output).detach().clone()
            handles.append(modules[name].register_forward_hook(hook))
    try:
        with reference_mode(model):
            out = _forward(model, inputs, intermediates=True)
    finally:
        for h in handles:
            h.remove()

    g: dict[str, torch.Tensor] = {
        "input.images": inputs["images"],
        "input.imu": inputs["imu"],
        "input.imu_valid": inputs["imu_valid"].to(torch.uint8),
    }
    if "gnss" in inputs:
        g["input.gnss"] = inputs["gnss"]
    if "pair_dt" in inputs:
        g["input.pair_dt"] = inputs["pair_dt"]
    g["visual"] = out["visual"]
    g["inertial"] = out["inertial"]
    if "gnss" in out:
        g["gnss"] = out["gnss"]
    for branch in ("v", "g"):
        if f"sim_{branch}" in out:
            g[f"dta_{branch}.sim"] = out[f"sim_{branch}"]
            g[f"dta_{branch}.argmax"] = out[f"shift_{branch}"].to(torch.int64)
    g["align_v"] = out["align_v"]
    if "align_g" in out:
        g["align_g"] = out["align_g"]
    g["bcf.fused"] = out["fused"]
    if "prior" in out:
        g["prior"] = out["prior"]
    g["decoder.pose"] = out["pose"]
    g["poses"] = torch.from_numpy(compose_batch_poses(out["pose"]))
    for name, value in captured.items():
        # The DTA decoder runs on (B*N, 1, D_l) query tokens; store it per pair.
        g[f"step.{name}"] = value.reshape(b, n, -1) if name.endswith(".decoder") else value
    return {k: v.detach().cpu().contiguous() for k, v in g.items()}


def golden_metadata(model: DAPPose, seed: int, batch: int, draw: InputDraw, source: str) -> dict[str, str]:
    return {
        "format": GOLDEN_FORMAT,
        "version": FORMAT_VERSION,
        "config": config_to_json(model.config),
        "seed": str(seed),
        "batch": str(batch),
        "input_draws": str(draw.draws),
        "argmax_margin": repr(draw.margin),
        "mask_changed_argmax": str(draw.mask_changed),
        "align_mode": "hard",
        "source": source,
    }


def write_golden(model: DAPPose, path: str | Path, seed: int = 0, batch: int = 1, source: str = "",
                 min_margin: float = DEFAULT_ARGMAX_MARGIN, require_mask_effect: bool = True) -> Path:
    """Write golden.safetensors for seeded inputs (re-drawn until the argmax is unambiguous)."""
    if batch < 1:
        raise ExportError("golden batch must be >= 1")
    draw = draw_inputs(model, batch, seed, min_margin, require_mask_effect)
    path = Path(path)
    write_safetensors(path, golden_tensors(model, draw.inputs), golden_metadata(model, seed, batch, draw, source))
    return path


def load_golden(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """(tensors, metadata) of a golden file, format-checked."""
    path = Path(path)
    tensors, metadata = read_safetensors(path)
    _check_format(path, metadata, GOLDEN_FORMAT)
    return tensors, metadata


def golden_inputs(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The model inputs stored in a golden file, in DAPPose.forward's types."""
    out = {"images": tensors["input.images"], "imu": tensors["input.imu"],
           "imu_valid": tensors["input.imu_valid"].to(torch.bool)}
    if "input.gnss" in tensors:
        out["gnss"] = tensors["input.gnss"]
    if "input.pair_dt" in tensors:
        out["pair_dt"] = tensors["input.pair_dt"]
    return out


# ----------------------------------------------------------------------------- fixtures

# Small architectures derived from `tiny` for the committed parity fixtures. They differ
# from it (and from each other) on purpose: odd image sizes, asymmetric shift ranges,
# another N, several layers / heads, so the Rust side cannot lean on tiny's numbers.
_FIXTURE_COMMON: dict[str, Any] = {
    "visual.channels": [4, 8, 8, 8, 8, 8, 8, 8, 8],
    "visual.feature_dim": 16,
    "inertial.channels": [8, 8, 8],
    "inertial.feature_dim": 16,
    "gnss.feature_dim": 8,
    "gnss.layers": 2,
    "gnss.heads": 2,
    "gnss.ff_dim": 16,
    "dta.latent_dim": 8,
    "dta.heads": 4,
    "dta.ff_dim": 16,
    "bcf.d_model": 8,
    "bcf.heads": 2,
    "bcf.ff_dim": 16,
    "bcf.fused_dim": 16,
    "decoder.channels": [8, 8],
    "decoder.kernel_size": 3,
}
FIXTURES: dict[str, dict[str, Any]] = {
    # VIG with both DTAs: 20x36 images (odd intermediate sizes: 20 -> 10 -> 5 -> 3 -> 2 -> 1,
    # 36 -> 18 -> 9 -> 5 -> 3 -> 2 -> 1), 6 frames (N = 5), shifts -7..5 (J = 13, shift 0 at index 7).
    "tiny_vig": {**_FIXTURE_COMMON, "name": "tiny-fixture", "image_height": 20, "image_width": 36,
                 "seq_len": 6, "offset_min": -7, "offset_max": 5, "dta.layers": 1},
    # Ours-VI: no GNSS branch, dta_v only with 2 decoder layers; the standard N = 10.
    "tiny_vi": {**_FIXTURE_COMMON, "name": "tiny-fixture-vi", "modalities": "VI", "image_height": 16,
                "image_width": 32, "seq_len": 11, "offset_min": -3, "offset_max": 4, "dta.layers": 2},
    # VIG without DTA (synchronised data): both branches use the shift-0 window.
    "tiny_nodta": {**_FIXTURE_COMMON, "name": "tiny-fixture-nodta", "use_dta": False, "image_height": 16,
                   "image_width": 24, "seq_len": 5, "offset_min": -4, "offset_max": 2},
}
FIXTURE_SEEDS = {"tiny_vig": 101, "tiny_vi": 202, "tiny_nodta": 303}  # weights seed; inputs use seed + 1
FIXTURE_BATCH = {"tiny_vig": 2, "tiny_vi": 1, "tiny_nodta": 1}


def fixture_config(name: str) -> dict[str, Any]:
    """The config of a committed fixture: tiny.json with FIXTURES[name] applied."""
    return copy_config(load_config("tiny"), **FIXTURES[name])


def fixture_paths(name: str, out_dir: str | Path = FIXTURES_DIR) -> tuple[Path, Path]:
    out_dir = Path(out_dir)
    return out_dir / f"model_{name}.safetensors", out_dir / f"golden_{name}.safetensors"


def write_fixtures(out_dir: str | Path = FIXTURES_DIR) -> list[Path]:
    """Regenerate tests/fixtures/{model,golden}_<name>.safetensors deterministically.

    Single-threaded so that float reductions run in one fixed order; no git commit in the
    metadata, so rerunning gives the same bytes.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    written: list[Path] = []
    try:
        for name in FIXTURES:
            seed = FIXTURE_SEEDS[name]
            model = random_model(fixture_config(name), seed)
            source = f"random-seed-{seed}"
            weights_path, golden_path = fixture_paths(name, out_dir)
            written.append(save_weights(model, weights_path, source))
            written.append(write_golden(model, golden_path, seed=seed + 1, batch=FIXTURE_BATCH[name], source=source,
                                        min_margin=FIXTURE_ARGMAX_MARGIN, require_mask_effect=True))
    finally:
        torch.set_num_threads(threads)
    return written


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
    p.add_argument("--out", type=Path, help="output folder (required unless --write-test-fixtures)")
    p.add_argument("--golden", action="store_true", help="also write golden.safetensors")
    p.add_argument("--golden-batch", type=int, default=1, help="batch size of the golden inputs (default 1)")
    p.add_argument("--golden-seed", type=int, default=0, help="seed of the golden inputs (default 0)")
    p.add_argument("--no-onnx", action="store_true", help="skip model.onnx")
    p.add_argument("--onnx-tolerance", type=float, default=DEFAULT_ONNX_TOLERANCE,
                   help=f"max abs pose difference onnxruntime vs PyTorch (default {DEFAULT_ONNX_TOLERANCE:g})")
    return p


def _size(path: Path) -> str:
    return f"{path.stat().st_size / 1024:.1f} KiB"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.onnx_tolerance < 0 or math.isnan(args.onnx_tolerance):
        parser.error("--onnx-tolerance must be >= 0")
    if args.golden_batch < 1:
        parser.error("--golden-batch must be >= 1")
    try:
        if args.write_test_fixtures:
            for path in write_fixtures(args.out or FIXTURES_DIR):
                print(f"wrote {path} ({_size(path)})")
            return 0
        if args.out is None:
            parser.error("--out is required")
        if args.checkpoint is not None:
            model, _ = load_checkpoint(args.checkpoint)
            source = str(args.checkpoint)
        else:
            try:
                cfg = load_config(args.config)
            except (ConfigError, OSError, ValueError) as exc:
                raise ExportError(f"config {args.config!r}: {exc}") from exc
            model = random_model(cfg, args.seed)
            source = f"random-seed-{args.seed}"
        report = export_model(model, args.out, source, onnx=not args.no_onnx, golden=args.golden,
                              onnx_tolerance=args.onnx_tolerance, golden_batch=args.golden_batch,
                              golden_seed=args.golden_seed, commit=git_commit())
    except ExportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for path in report.files:
        print(f"wrote {path} ({_size(path)})")
    if report.onnx_check is not None:
        c = report.onnx_check
        print(f"onnx check (onnxruntime vs PyTorch, batch {c.batch}): pose max abs diff {c.pose_max_abs_diff:.3g} "
              f"(tolerance {c.tolerance:g}), shifts identical")
    return 0


if __name__ == "__main__":
    sys.exit(main())
