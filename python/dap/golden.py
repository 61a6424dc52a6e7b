"""Golden tensors and fixtures: seeded inputs, the output of every module, random models.

- `random_model`: deterministic random weights with non-trivial normalisation layers.
- `random_inputs` / `draw_inputs`: plausible model inputs, re-drawn until every DTA
  selection is unambiguous (so float differences between implementations cannot flip it).
- `golden.safetensors` (`write_golden`): those inputs and every module's output under fixed
  names (docs/EXPORT.md), for the Rust parity tests.
- `write_fixtures`: the small committed fixtures tests/fixtures/{model,golden}_*.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from . import geometry
from .config import config_to_json, copy_config, load_config, n_candidates, n_pairs
from .model import DAPPose, needs_gnss_cam, needs_gnss_cam_log_var, needs_pair_dt
from .weights import FORMAT_VERSION, check_format, read_safetensors, save_weights, write_safetensors

REPO_ROOT = Path(__file__).resolve().parents[2]
FIXTURES_DIR = REPO_ROOT / "tests" / "fixtures"
GOLDEN_FORMAT = "dap-pose-golden"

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


class GoldenError(ValueError):
    """No usable golden input draw, or a bad golden request."""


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
    if needs_pair_dt(cfg):
        # KITTI's frame clock: ~0.0965 s intervals with jitter
        out["pair_dt"] = 0.09 + 0.02 * torch.rand(batch, n, generator=generator)
    if needs_gnss_cam(cfg):
        # camera-frame GNSS steps: about a metre forward
        out["gnss_cam"] = torch.randn(batch, n, 3, generator=generator) * 0.2 + torch.tensor([0.0, 0.0, 1.0])
    if needs_gnss_cam_log_var(cfg):
        # stated step log-variances: from a running filter's (~1 cm) to a smoother's (~1 m)
        out["gnss_cam_log_var"] = -9.0 + 9.0 * torch.rand(batch, n, generator=generator)
    return out


def _dta_keys(model: DAPPose) -> list[tuple[str, str]]:
    """(similarity, shift) output keys of the DTAs the model has."""
    if not model.use_dta:
        return []
    return [("sim_v", "shift_v")] + ([("sim_g", "shift_g")] if model.has_dta_g else [])


def argmax_margin(sim: torch.Tensor, valid: torch.Tensor) -> float:
    """Smallest lead of the best valid candidate over the second best, over all pairs."""
    if sim.shape[-1] < 2:
        return math.inf
    masked = sim.masked_fill(~valid, -math.inf)
    top = masked.topk(2, dim=-1).values
    gap = top[..., 0] - top[..., 1]
    gap = torch.where(torch.isinf(top[..., 1]), torch.full_like(gap, math.inf), gap)  # one valid candidate
    return float(gap.min())


def forward_reference(model: DAPPose, inputs: dict[str, torch.Tensor], intermediates: bool = False) -> dict[str, torch.Tensor]:
    return model(inputs["images"], inputs["imu"], inputs.get("gnss"), inputs["imu_valid"],
                 align_mode="hard", return_intermediates=intermediates, pair_dt=inputs.get("pair_dt"),
                 gnss_cam=inputs.get("gnss_cam"), gnss_cam_log_var=inputs.get("gnss_cam_log_var"))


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
            out = forward_reference(model, inputs)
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
    raise GoldenError(f"no input draw in {MAX_INPUT_DRAWS} met the DTA argmax margin {min_margin}; "
                      "lower the margin or change the seed")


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
            out = forward_reference(model, inputs, intermediates=True)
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
    if "gnss_cam" in inputs:
        g["input.gnss_cam"] = inputs["gnss_cam"]
    if "gnss_cam_log_var" in inputs:
        g["input.gnss_cam_log_var"] = inputs["gnss_cam_log_var"]
    g["visual"] = out["visual"]
    g["inertial"] = out["inertial"]
    if "gnss" in out:
        g["gnss"] = out["gnss"]
    for branch in ("v", "g"):
        if f"sim_{branch}" in out:
            g[f"dta_{branch}.sim"] = out[f"sim_{branch}"]
            g[f"dta_{branch}.argmax"] = out[f"shift_{branch}"].to(torch.int64)
    if "visual_rotation" in out:
        g["dta_v.visual_rotation"] = out["visual_rotation"]
    g["align_v"] = out["align_v"]
    if "align_g" in out:
        g["align_g"] = out["align_g"]
    g["bcf.fused"] = out["fused"]
    if "prior" in out:
        g["prior"] = out["prior"]
    g["decoder.pose"] = out["pose"]
    if "log_var" in out:
        g["decoder.log_var"] = out["log_var"]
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
        raise GoldenError("golden batch must be >= 1")
    draw = draw_inputs(model, batch, seed, min_margin, require_mask_effect)
    path = Path(path)
    write_safetensors(path, golden_tensors(model, draw.inputs), golden_metadata(model, seed, batch, draw, source))
    return path


def load_golden(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """(tensors, metadata) of a golden file, format-checked."""
    path = Path(path)
    tensors, metadata = read_safetensors(path)
    check_format(path, metadata, GOLDEN_FORMAT)
    return tensors, metadata


def golden_inputs(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The model inputs stored in a golden file, in DAPPose.forward's types."""
    out = {"images": tensors["input.images"], "imu": tensors["input.imu"],
           "imu_valid": tensors["input.imu_valid"].to(torch.bool)}
    if "input.gnss" in tensors:
        out["gnss"] = tensors["input.gnss"]
    if "input.pair_dt" in tensors:
        out["pair_dt"] = tensors["input.pair_dt"]
    if "input.gnss_cam" in tensors:
        out["gnss_cam"] = tensors["input.gnss_cam"]
    if "input.gnss_cam_log_var" in tensors:
        out["gnss_cam_log_var"] = tensors["input.gnss_cam_log_var"]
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
    # the paper's DTA unless a fixture says otherwise (tiny.json's default may differ)
    "dta.score": "cosine",
    "dta.context": "window",
    "prior.translation": "gnss_speed",
    "prior.residual_scale": [0.0, 0.0, 0.0, 1.0, 1.0, 1.0],
}
FIXTURES: dict[str, dict[str, Any]] = {
    # VIG with both DTAs: 20x36 images (odd intermediate sizes: 20 -> 10 -> 5 -> 3 -> 2 -> 1,
    # 36 -> 18 -> 9 -> 5 -> 3 -> 2 -> 1), 6 frames (N = 5), shifts -7..5 (J = 13, shift 0 at index 7).
    "tiny_vig": {**_FIXTURE_COMMON, "name": "tiny-fixture", "image_height": 20, "image_width": 36,
                 "seq_len": 6, "offset_min": -7, "offset_max": 5, "dta.layers": 1},
    # Ours-VI: no GNSS branch, dta_v only with 2 decoder layers; the standard N = 10.
    # The per-pair DTA context of the paper, and a gyro-only prior (no GNSS for its speed).
    "tiny_vi": {**_FIXTURE_COMMON, "name": "tiny-fixture-vi", "modalities": "VI", "image_height": 16,
                "image_width": 32, "seq_len": 11, "offset_min": -3, "offset_max": 4, "dta.layers": 2,
                "dta.context": "pair", "prior.translation": "none"},
    # VIG without DTA (synchronised data): both branches use the shift-0 window; raw IMU in,
    # the full residual (every output channel) on the prior.
    "tiny_nodta": {**_FIXTURE_COMMON, "name": "tiny-fixture-nodta", "use_dta": False, "image_height": 16,
                   "image_width": 24, "seq_len": 5, "offset_min": -4, "offset_max": 2,
                   "inertial.normalize": False, "prior.residual_scale": [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]},
    # The rotation-scored DTA (one DTA, no dta_g) with the stream context; a short memory
    # so the decay shows within N = 7 pairs; shifts -6..9 (J = 16).
    "tiny_rot": {**_FIXTURE_COMMON, "name": "tiny-fixture-rot", "image_height": 16, "image_width": 28,
                 "seq_len": 8, "offset_min": -6, "offset_max": 9, "dta.layers": 1, "dta.score": "rotation",
                 "dta.context": "stream", "dta.memory_pairs": 3, "prior.translation": "gnss_step"},
    # gnss.frame "camera" (models/tiny-fusion.json): the GNSS encoder reads the camera-frame
    # steps gnss_cam, zeroed on the outage pair 2 (which "differenced_fixes" bridges directly);
    # the translation residual is on (common residual_scale) with a non-zero decoder head
    # (random_model). Smaller than the others
    # (8x16 images, 4-wide convs, d_model 4, one GNSS layer) to keep the fixtures' total small.
    "tiny_fuse": {**_FIXTURE_COMMON, "name": "tiny-fixture-fuse", "image_height": 8, "image_width": 16,
                  "seq_len": 5, "offset_min": -2, "offset_max": 3, "visual.channels": [4] * 9,
                  "inertial.channels": [4, 4, 4], "gnss.layers": 1, "dta.layers": 1, "dta.score": "rotation",
                  "dta.context": "stream", "dta.memory_pairs": 3, "prior.translation": "gnss_step",
                  "gnss.frame": "camera", "prior.residual_form": "differenced_fixes", "decoder.covariance": "diagonal",
                  "bcf.d_model": 4, "bcf.ff_dim": 8, "bcf.fused_dim": 8,
                  "decoder.channels": [4, 4]},
}
FIXTURE_SEEDS = {"tiny_vig": 101, "tiny_vi": 202, "tiny_nodta": 303, "tiny_rot": 404,
                 "tiny_fuse": 505}  # weights seed; inputs use seed + 1
FIXTURE_BATCH = {"tiny_vig": 2, "tiny_vi": 1, "tiny_nodta": 1, "tiny_rot": 1, "tiny_fuse": 1}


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

