"""Model / training configs: JSON files in models/ shared by Python and Rust.

A config is a plain dict (exactly the JSON). `load_config("tiny")` reads models/tiny.json
(shipped inside the package as dap/configs/tiny.json: `models_dir`);
`load_config("/some/file.json")` reads a path.
Both are validated: every key the model, the losses and the trainer rely on must be
present with a sensible type, so a typo fails at load time, not mid-training.

Top-level keys (see models/paper.json for values and docs/CONVENTIONS.md for meaning):

    name, image_height, image_width, seq_len, imu_per_frame, offset_min, offset_max,
    use_dta, modalities ("VIG" | "VI"),
    visual   {channels[9], dropout, feature_dim}
    inertial {channels[3], dropout, feature_dim}
    gnss     {feature_dim, layers, heads, ff_dim, dropout}
    dta      {latent_dim, layers, heads, ff_dim, dropout, tau}
    bcf      {d_model, heads, ff_dim, fused_dim, dropout}
    decoder  {channels[], kernel_size, covariance: none|diagonal (optional),
              covariance_input: features|features+step_log_var (optional)}
    loss     {lambda1, lambda2, alpha, margin, rpmg_tau, rpmg_lambda}
    train    {lr, epochs, batch_size, weight_decay, restart_period, ...}

Keys starting with "_" (e.g. "_doc") are comments and ignored. Unknown extra keys are
allowed (other tools may add their own), missing or mistyped required keys are not.
"""

from __future__ import annotations

import copy
import importlib.resources
import json
import os
from pathlib import Path
from typing import Any

from .ins import START_MIN_PAIRS, camera_step_source
from .timing import index_of_shift

CONFIG_NAMES = ("paper", "small", "tiny", "tiny-nodta")
# What the covariance head reads (decoder.covariance_input): the fused features, or those and
# the log-variance the camera-step source states for each pair's step (model input
# gnss_cam_log_var; prior.camera_step "eskf").
STEP_LOG_VAR_INPUT = "features+step_log_var"
COVARIANCE_INPUTS = ("features", STEP_LOG_VAR_INPUT)

# (key, type or tuple of types) per section; bool is checked before int because
# isinstance(True, int) is True in Python.
_NUM = (int, float)
_TOP: dict[str, Any] = {
    "name": str,
    "image_height": int,
    "image_width": int,
    "seq_len": int,
    "imu_per_frame": int,
    "offset_min": int,
    "offset_max": int,
    "use_dta": bool,
    "modalities": str,
}
_SECTIONS: dict[str, dict[str, Any]] = {
    "visual": {"channels": list, "dropout": _NUM, "feature_dim": int},
    "inertial": {"channels": list, "dropout": _NUM, "feature_dim": int},
    "gnss": {"feature_dim": int, "layers": int, "heads": int, "ff_dim": int, "dropout": _NUM},
    "dta": {"latent_dim": int, "layers": int, "heads": int, "ff_dim": int, "dropout": _NUM, "tau": _NUM},
    "bcf": {"d_model": int, "heads": int, "ff_dim": int, "fused_dim": int, "dropout": _NUM},
    "decoder": {"channels": list, "kernel_size": int},
    "loss": {"lambda1": _NUM, "lambda2": _NUM, "alpha": _NUM, "margin": _NUM,
             "rpmg_tau": _NUM, "rpmg_lambda": _NUM},
    "train": {"lr": _NUM, "epochs": int, "batch_size": int, "weight_decay": _NUM,
              "restart_period": int},
}
# The FlowNetS encoder (docs/DESIGN.md section 3): (name, kernel, stride) of its nine convs;
# visual.channels gives their output widths. Here, at the bottom of the package, because
# the config is validated against it; dap.model.visual builds from it.
VISUAL_LAYOUT: tuple[tuple[str, int, int], ...] = (
    ("conv1", 7, 2),
    ("conv2", 5, 2),
    ("conv3", 5, 2),
    ("conv3_1", 3, 1),
    ("conv4", 3, 2),
    ("conv4_1", 3, 1),
    ("conv5", 3, 2),
    ("conv5_1", 3, 1),
    ("conv6", 3, 2),
)
VISUAL_LAYERS = tuple(name for name, _, _ in VISUAL_LAYOUT)


class ConfigError(ValueError):
    """A config file is missing a key or has an invalid value."""


# What the GNSS encoder reads per pair: "enu" (dx, dy, dz, norm) of consecutive fixes in ENU
# metres (the paper), or "camera": the same step turned into the pair's camera frame (the
# "gnss_step" prior's input gnss_cam) and its norm, zeros for a pair without a fix.
GNSS_FRAMES = ("enu", "camera")


def models_dir() -> Path:
    """The named configs' folder: the package's `configs` (in a checkout a link to the
    repository's models/, in a wheel real files: package data), so a config name resolves
    wherever the package is installed."""
    return Path(str(importlib.resources.files("dap") / "configs"))


def config_path(name: str) -> Path:
    """Path of a named config ('paper' | 'small' | 'tiny') in models/."""
    return models_dir() / f"{name}.json"


def _check_type(where: str, value: Any, typ: Any) -> None:
    types = typ if isinstance(typ, tuple) else (typ,)
    if isinstance(value, bool) and bool not in types:
        raise ConfigError(f"{where}: expected {typ}, got bool {value!r}")
    if not isinstance(value, types):
        raise ConfigError(f"{where}: expected {typ}, got {type(value).__name__} {value!r}")


def validate_config(cfg: dict[str, Any]) -> dict[str, Any]:
    """Check that every required key exists with the right type and consistent values.

    Returns the config unchanged; raises ConfigError naming the offending key.
    """
    if not isinstance(cfg, dict):
        raise ConfigError("config must be a JSON object")
    for key, typ in _TOP.items():
        if key not in cfg:
            raise ConfigError(f"missing key '{key}'")
        _check_type(key, cfg[key], typ)
    for section, keys in _SECTIONS.items():
        if not isinstance(cfg.get(section), dict):
            raise ConfigError(f"missing section '{section}' (an object)")
        for key, typ in keys.items():
            if key not in cfg[section]:
                raise ConfigError(f"missing key '{section}.{key}'")
            _check_type(f"{section}.{key}", cfg[section][key], typ)

    if cfg["modalities"] not in ("VIG", "VI"):
        raise ConfigError(f"modalities must be 'VIG' or 'VI', got {cfg['modalities']!r}")
    if cfg["seq_len"] < 2:
        raise ConfigError("seq_len must be >= 2 (at least one frame pair)")
    if cfg["imu_per_frame"] < 1:
        raise ConfigError("imu_per_frame must be >= 1")
    if not cfg["offset_min"] <= 0 <= cfg["offset_max"]:
        raise ConfigError("offset range must contain 0 (offset_min <= 0 <= offset_max)")
    if cfg["image_height"] < 1 or cfg["image_width"] < 1:
        raise ConfigError("image size must be positive")
    vis = cfg["visual"]["channels"]
    if len(vis) != len(VISUAL_LAYERS) or not all(isinstance(c, int) and c > 0 for c in vis):
        raise ConfigError(f"visual.channels must be {len(VISUAL_LAYERS)} positive ints "
                          f"(output widths of {', '.join(VISUAL_LAYERS)})")
    ine = cfg["inertial"]["channels"]
    if len(ine) < 1 or not all(isinstance(c, int) and c > 0 for c in ine):
        raise ConfigError("inertial.channels must be a non-empty list of positive ints")
    dec = cfg["decoder"]["channels"]
    if not all(isinstance(c, int) and c > 0 for c in dec):
        raise ConfigError("decoder.channels must be a list of positive ints")
    if cfg["decoder"]["kernel_size"] < 1:
        raise ConfigError("decoder.kernel_size must be >= 1")
    if cfg["decoder"].get("covariance", "none") not in ("none", "diagonal"):
        raise ConfigError(f"decoder.covariance must be 'none' or 'diagonal', got {cfg['decoder'].get('covariance')!r}")
    for section, dim_key in (("gnss", "feature_dim"), ("dta", "latent_dim"), ("bcf", "d_model")):
        dim, heads = cfg[section][dim_key], cfg[section]["heads"]
        if heads < 1 or dim % heads != 0:
            raise ConfigError(f"{section}.{dim_key}={dim} must be divisible by {section}.heads={heads}")
    if cfg["gnss"]["feature_dim"] % 2 != 0:
        raise ConfigError("gnss.feature_dim must be even (sin/cos position encoding)")
    frame = cfg["gnss"].get("frame", "enu")
    if frame not in GNSS_FRAMES:
        raise ConfigError(f"gnss.frame must be one of {', '.join(GNSS_FRAMES)}, got {frame!r}")
    if frame == "camera":
        # The encoder then reads the prior's camera-frame steps, which follow the DTA's
        # choice: only a model without a GNSS-side DTA (dta_g) can compute them first.
        if (cfg.get("prior") or {}).get("translation") != "gnss_step":
            raise ConfigError("gnss.frame 'camera' needs prior.translation 'gnss_step'")
        if cfg["use_dta"] and cfg["dta"].get("score", "cosine") == "cosine" and cfg["modalities"] == "VIG":
            raise ConfigError("gnss.frame 'camera' needs dta.score 'rotation' (no GNSS-side DTA) or use_dta false")
    try:
        camera_step = camera_step_source(cfg)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    covariance_input = cfg["decoder"].get("covariance_input", "features")
    if covariance_input not in COVARIANCE_INPUTS:
        raise ConfigError(f"decoder.covariance_input must be {' or '.join(repr(c) for c in COVARIANCE_INPUTS)}, "
                          f"got {covariance_input!r}")
    if covariance_input != "features":
        if cfg["decoder"].get("covariance", "none") != "diagonal":
            raise ConfigError("decoder.covariance_input 'features+step_log_var' needs decoder.covariance 'diagonal'")
        if camera_step != "eskf":
            raise ConfigError("decoder.covariance_input 'features+step_log_var' needs prior.camera_step 'eskf' "
                              "(the stream filter states the steps' variances)")
    if camera_step == "eskf":
        # the filter's steps replace GnssFrame's differenced fixes in the gnss_step prior
        if (cfg.get("prior") or {}).get("translation") != "gnss_step":
            raise ConfigError("prior.camera_step 'eskf' needs prior.translation 'gnss_step'")
        # a window that is its own stream (DAPPose.window_gnss_cam) takes GnssFrame's steps:
        # the filter never starts within START_MIN_PAIRS pairs
        if cfg["seq_len"] - 1 >= START_MIN_PAIRS:
            raise ConfigError(f"prior.camera_step 'eskf' needs seq_len - 1 < {START_MIN_PAIRS} (the filter's "
                              f"START_MIN_PAIRS), got seq_len {cfg['seq_len']}")
    if cfg["dta"]["tau"] <= 0:
        raise ConfigError("dta.tau must be > 0")
    for section in ("visual", "inertial", "gnss", "dta", "bcf"):
        if not 0.0 <= cfg[section]["dropout"] < 1.0:
            raise ConfigError(f"{section}.dropout must be in [0, 1)")
    return cfg


def load_config(name_or_path: str | os.PathLike[str]) -> dict[str, Any]:
    """Load and validate a config: a name in CONFIG_NAMES, or a path to a JSON file."""
    text = str(name_or_path)
    if text in CONFIG_NAMES or (os.sep not in text and not text.endswith(".json")):
        path = config_path(text)
        if not path.is_file():
            raise ConfigError(f"no config named {text!r} (looked for {path}); "
                              f"known: {', '.join(CONFIG_NAMES)}")
    else:
        path = Path(text)
    with open(path, encoding="utf-8") as f:
        cfg = json.load(f)
    return validate_config(cfg)


def config_from_json(text: str) -> dict[str, Any]:
    """Parse and validate a config from a JSON string (e.g. safetensors metadata)."""
    return validate_config(json.loads(text))


def config_to_json(cfg: dict[str, Any], indent: int | None = None) -> str:
    """Serialise a config to JSON (compact by default, as stored in safetensors metadata)."""
    if indent is None:
        return json.dumps(cfg, separators=(",", ":"), sort_keys=False)
    return json.dumps(cfg, indent=indent, sort_keys=False)


def copy_config(cfg: dict[str, Any], **overrides: Any) -> dict[str, Any]:
    """Deep copy with top-level or dotted overrides: copy_config(c, use_dta=False,
    **{"dta.tau": 0.5}). The result is validated."""
    out = copy.deepcopy(cfg)
    for key, value in overrides.items():
        parts = key.split(".")
        node = out
        for p in parts[:-1]:
            node = node[p]
        node[parts[-1]] = value
    return validate_config(out)


# Derived sizes, written once so Python modules and docs agree.
def n_pairs(cfg: dict[str, Any]) -> int:
    """N = S - 1 frame pairs per window."""
    return cfg["seq_len"] - 1


def n_candidates(cfg: dict[str, Any]) -> int:
    """J = offset_max - offset_min + 1 candidate shifts."""
    return cfg["offset_max"] - cfg["offset_min"] + 1


def imu_window(cfg: dict[str, Any]) -> int:
    """R + 1 IMU samples per pair window (shared end point)."""
    return cfg["imu_per_frame"] + 1


def zero_shift_index(cfg: dict[str, Any]) -> int:
    """Candidate index of shift 0 (used when use_dta is off)."""
    return index_of_shift(0, cfg["offset_min"])
