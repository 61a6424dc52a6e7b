"""Safetensors files: the byte-stable writer, the reader, and the DAP-Pose weights format.

The Python twin of rust/dap-runtime/src/weights.rs. A weights file (`model.safetensors`,
docs/EXPORT.md) holds the eval-mode state_dict, every tensor F32 and contiguous, named
exactly as in PyTorch, minus BatchNorm's `num_batches_tracked` counters (integers that
inference never reads); `__metadata__` = format "dap-pose", version "1", config (the
model config as compact JSON), source, and git_commit when known.

Every safetensors file of the project (weights, goldens, the op goldens of
scripts/make_op_golden.py, benchmark inputs) is written by `write_safetensors`, which
fixes the byte layout: safetensors.torch.save_file serialises `__metadata__` from a hash
map, so its key order and hence the bytes change from run to run, and committed fixtures
must regenerate byte-identically.
"""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .config import config_from_json, config_to_json

WEIGHTS_FORMAT = "dap-pose"
FORMAT_VERSION = "1"  # major version of every dap-pose safetensors format (weights, goldens)


class WeightsError(ValueError):
    """A safetensors file is not what the reader expects (format, version, config)."""


_ST_DTYPES = {torch.float32: "F32", torch.float64: "F64", torch.int64: "I64", torch.int32: "I32",
              torch.uint8: "U8", torch.bool: "BOOL"}


def write_safetensors(path: str | Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> None:
    """Write a safetensors file with a fixed byte layout (same inputs -> same bytes).

    Layout: u64 little-endian header length, JSON header {"__metadata__": {sorted keys},
    tensors in data order}, padded with spaces to a multiple of 8, then the raw
    little-endian C-order data. Tensors are ordered by (larger element size first, name), so
    every tensor starts at a multiple of its element size (the order safetensors itself uses).
    """
    if sys.byteorder != "little":
        raise WeightsError("writing safetensors needs a little-endian host")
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
    """(tensors, metadata) of a safetensors file; WeightsError naming the file if it is not one."""
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = dict(f.metadata() or {})
            tensors = {name: f.get_tensor(name) for name in f.keys()}
    except (SafetensorError, OSError) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise WeightsError(f"{path}: cannot be read as safetensors ({reason})") from exc
    return tensors, metadata


def is_dropped_key(name: str) -> bool:
    """State-dict entries left out of the weights file: BatchNorm's step counters."""
    return name.endswith("num_batches_tracked")


def load_weights_into(model: nn.Module, tensors: dict[str, torch.Tensor]) -> None:
    """A weights file's tensors into `model`, strictly (every name and shape must match;
    RuntimeError otherwise); the dropped counters come back as 0, which eval mode never reads."""
    state = dict(tensors)
    for name, value in model.state_dict().items():
        if is_dropped_key(name) and name not in state:
            state[name] = torch.zeros_like(value)
    model.load_state_dict(state, strict=True)


def export_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """The eval-mode state_dict as the weights file holds it: F32, contiguous, own storage."""
    out: dict[str, torch.Tensor] = {}
    for name, value in model.state_dict().items():
        if is_dropped_key(name):
            continue
        if not value.is_floating_point():
            raise WeightsError(f"state_dict entry {name!r} has dtype {value.dtype}; the weights format is F32 only")
        out[name] = value.detach().to("cpu", torch.float32).contiguous().clone()
    return out


def weights_metadata(cfg: dict[str, Any], source: str, commit: str | None = None) -> dict[str, str]:
    meta = {"format": WEIGHTS_FORMAT, "version": FORMAT_VERSION, "config": config_to_json(cfg), "source": source}
    if commit:
        meta["git_commit"] = commit
    return meta


def save_weights(model: nn.Module, path: str | Path, source: str, commit: str | None = None) -> Path:
    """Write model.safetensors (see the module doc); `model.config` is the model config."""
    path = Path(path)
    write_safetensors(path, export_state_dict(model), weights_metadata(model.config, source, commit))
    return path


def check_format(path: Path, metadata: dict[str, str], expected: str) -> None:
    if metadata.get("format") != expected:
        raise WeightsError(f"{path}: not a {expected} file (metadata format = {metadata.get('format')!r})")
    version = metadata.get("version", "")
    if version.split(".")[0] != FORMAT_VERSION:
        raise WeightsError(f"{path}: unsupported {expected} version {version!r} (this code reads {FORMAT_VERSION}.x)")


def read_weights(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any], dict[str, str]]:
    """(tensors, model config, metadata) of a weights file, format-checked (Rust: Weights::load)."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"weights file not found: {path}")
    tensors, metadata = read_safetensors(path)
    check_format(path, metadata, WEIGHTS_FORMAT)
    try:
        cfg = config_from_json(metadata["config"])
    except (KeyError, ValueError) as exc:
        raise WeightsError(f"{path}: missing or invalid config metadata: {exc}") from exc
    return tensors, cfg, metadata

