"""Training checkpoints: the one writer and the one reader (train --resume, evaluate, export).

A checkpoint is a `torch.save` dict:

    format "dap-pose-checkpoint", version 2, config (the model config, JSON types),
    run (run.json's dict), model / optimizer / scheduler state_dicts, epoch, batches_done,
    global_step, best_val, epoch_sums / epoch_count (the partial epoch's loss sums),
    rng (one entry per rank: see `rng_state`)

Everything in it is a tensor or a JSON type (dict, list, str, int, float, bool, None), so
it is read with `torch.load(..., weights_only=True)`: a crafted file cannot run code, it
is refused before any object is built. Version 1 (written before) also held numpy's RNG
key array as a numpy object; for those files, and only the globals that rebuild a numpy
array from its bytes are added to torch's allow-list (torch's documented route), so they
still load, evaluate, export and resume.

Writes are atomic (temp file in the same folder, fsync, rename), so a kill mid-write
leaves the previous checkpoint whole.
"""

from __future__ import annotations

import os
import pickle
import pickletools
import random
import re
import subprocess
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .config import ConfigError, validate_config
from .model import DAPPose

REPO_ROOT = Path(__file__).resolve().parents[2]

CHECKPOINT_FORMAT = "dap-pose-checkpoint"
CHECKPOINT_VERSION = 2
# What a resume needs beyond the model itself.
TRAINING_KEYS = ("run", "optimizer", "scheduler", "epoch", "batches_done", "global_step", "best_val", "rng")
_MAX_MESSAGE = 300  # characters of a library's exception text kept in our one-line errors


class CheckpointError(ValueError):
    """A checkpoint cannot be used; the message is one line and names the file."""


def git_commit() -> str | None:
    """HEAD of the repository this package lives in (with -dirty), or None outside git or
    when installed (site-packages may sit inside some other repository)."""
    if not (REPO_ROOT / "pyproject.toml").is_file() or not (REPO_ROOT / "python" / "dap").is_dir():
        return None
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=REPO_ROOT, capture_output=True, text=True,
                               timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


# ----------------------------------------------------------------------------- RNG state


def rng_state() -> dict[str, Any]:
    """Python, numpy and torch (and CUDA, when in use) generator states as tensors + JSON types."""
    version, internal, gauss_next = random.getstate()
    bit_generator, keys, pos, has_gauss, cached_gaussian = np.random.get_state()
    state: dict[str, Any] = {
        "python": {"version": int(version), "state": torch.tensor(internal, dtype=torch.int64),
                   "gauss_next": gauss_next},
        "numpy": {"bit_generator": str(bit_generator), "keys": torch.from_numpy(keys.astype(np.int64)),
                  "pos": int(pos), "has_gauss": int(has_gauss), "cached_gaussian": float(cached_gaussian)},
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Inverse of `rng_state` (also takes version 1's raw getstate() tuples)."""
    py = state["python"]
    if isinstance(py, dict):
        random.setstate((py["version"], tuple(int(x) for x in py["state"].tolist()), py["gauss_next"]))
    else:
        random.setstate(py)
    npy = state["numpy"]
    if isinstance(npy, dict):
        np.random.set_state((npy["bit_generator"], npy["keys"].numpy().astype(np.uint32), npy["pos"],
                             npy["has_gauss"], npy["cached_gaussian"]))
    else:
        np.random.set_state(npy)
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# ----------------------------------------------------------------------------- write / read


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> None:
    """Write `state` plus format and version atomically: a kill never leaves half a file."""
    path = Path(path)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **state}, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _numpy_array_globals() -> list[Any]:
    """What pickling version 1's uint32 RNG key array names: the reconstructor, ndarray, dtype
    and the uint32 dtype class. They build an array from bytes and call nothing else."""
    try:
        from numpy._core import multiarray  # numpy >= 2
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core import multiarray
    return [multiarray._reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32))]


# What a torch.save of tensors and plain data names: torch's own rebuild functions, storage
# and dtype classes, OrderedDict, the bytes codec of protocol 2, and (version 1 files only)
# numpy's array reconstructor. The scan below refuses any other global by name, before
# torch reads the file, so the message does not depend on torch's wording; torch.load's
# weights_only unpickler still enforces its own allow-list after it.
_ALLOWED_GLOBAL_PREFIXES = ("torch.", "numpy.core.multiarray.", "numpy._core.multiarray.")
_ALLOWED_GLOBALS = frozenset({"collections.OrderedDict", "_codecs.encode", "numpy.ndarray", "numpy.dtype",
                              "builtins.set", "builtins.frozenset", "builtins.bytearray", "builtins.complex",
                              "builtins.slice"})
_NUMPY_DTYPE_CLASS = re.compile(r"numpy(\._core|\.core)?\.dtypes?\.\w+DType$|numpy\.dtypes\.\w+$")
_MAX_PICKLE_SCAN = 1 << 28  # bytes of one pickle scanned: a checkpoint's data.pkl is far smaller
_STRING_OPS = frozenset({"SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE", "SHORT_BINSTRING",
                         "BINSTRING", "STRING"})


def _global_allowed(name: str) -> bool:
    return (name in _ALLOWED_GLOBALS or name.startswith(_ALLOWED_GLOBAL_PREFIXES)
            or bool(_NUMPY_DTYPE_CLASS.match(name)))


def pickle_globals(data: bytes) -> list[str]:
    """Every global ("module.name") a pickle names, read from its opcodes without building
    anything. A STACK_GLOBAL whose operands are not literal strings is "<computed>".
    Raises ValueError on a malformed pickle."""
    names: list[str] = []
    memo: dict[int, str | None] = {}
    pushed: list[str | None] = []  # the values of the recent pushes (None: not a string)
    try:
        for op, arg, _ in pickletools.genops(data):
            if op.name in ("GLOBAL", "INST"):
                module, _, attr = str(arg).partition(" ")
                names.append(f"{module}.{attr}")
                pushed.append(None)
            elif op.name == "STACK_GLOBAL":
                module, attr = (pushed[-2], pushed[-1]) if len(pushed) >= 2 else (None, None)
                names.append(f"{module}.{attr}" if module is not None and attr is not None else "<computed>")
                pushed.append(None)
            elif op.name in _STRING_OPS:
                pushed.append(arg.decode("latin-1") if isinstance(arg, bytes) else str(arg))
            elif op.name in ("BINPUT", "LONG_BINPUT", "PUT"):
                memo[int(arg)] = pushed[-1] if pushed else None
            elif op.name == "MEMOIZE":
                memo[len(memo)] = pushed[-1] if pushed else None
            elif op.name in ("BINGET", "LONG_BINGET", "GET"):
                pushed.append(memo.get(int(arg)))
            elif op.name not in ("FRAME", "PROTO"):
                pushed.append(None)
            del pushed[:-2]
    except Exception as exc:  # noqa: BLE001 - pickletools raises ValueError and others on garbage
        raise ValueError(str(exc)) from exc
    return names


def refused_global(path: Path) -> str | None:
    """The first global outside the checkpoint allow-list that the file's pickles name
    (torch's zip container: each *.pkl member; otherwise the file as one pickle), or None.
    Files that are not pickles at all are left to torch.load's own error."""
    pickles: list[bytes] = []
    if zipfile.is_zipfile(path):
        try:
            with zipfile.ZipFile(path) as archive:
                for info in archive.infolist():
                    if info.filename.endswith(".pkl") and info.file_size <= _MAX_PICKLE_SCAN:
                        with archive.open(info) as member:
                            pickles.append(member.read(_MAX_PICKLE_SCAN))
        except (zipfile.BadZipFile, OSError, ValueError, RuntimeError, EOFError):
            return None
    else:
        with open(path, "rb") as f:
            pickles.append(f.read(_MAX_PICKLE_SCAN))
    for data in pickles:
        try:
            names = pickle_globals(data)
        except ValueError:
            continue
        for name in names:
            if not _global_allowed(name):
                return name
    return None


def _named_global(exc: BaseException) -> str | None:
    # torch names the object either as "GLOBAL module.name" or as "but got <class '...'>".
    found = re.search(r"GLOBAL ([\w.]+)|but got <class '([\w.]+)'>", str(exc))
    return (found.group(1) or found.group(2)) if found else None


def _load_weights_only(path: Path, map_location: str | torch.device) -> Any:
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        name = _named_global(exc)
        if name is None or not name.startswith("numpy."):
            raise
    # A version-1 checkpoint (numpy RNG state): still weights_only, with numpy arrays allowed.
    with torch.serialization.safe_globals(_numpy_array_globals()):
        return torch.load(path, map_location=map_location, weights_only=True)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    text = text if len(text) <= _MAX_MESSAGE else text[: _MAX_MESSAGE - 3] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def resolve_checkpoint(path: str | Path, in_run_folder: str = "best.pt") -> Path:
    """A checkpoint file, or a run folder meaning its `in_run_folder` file."""
    path = Path(path)
    return path / in_run_folder if path.is_dir() else path


def load_checkpoint(path: str | Path, require: tuple[str, ...] = ("config", "model"),
                    map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The checkpoint dict, read with weights_only=True and checked; CheckpointError otherwise.

    `require`: entries that must be present (TRAINING_KEYS too for a resume).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path}: empty file, not a checkpoint")
    refused = refused_global(path)
    if refused is not None:
        raise CheckpointError(f"{path}: refused: the file names {refused}, not a tensor or plain data "
                              "(a crafted file or another program's checkpoint); nothing in it was run")
    try:
        state = _load_weights_only(path, map_location)
    except pickle.UnpicklingError as exc:
        # The weights-only unpickler refuses any global outside its allow-list before
        # building it, so nothing in the file ran. torch's own text advises weights_only=False;
        # keep only the reason.
        name = _named_global(exc)
        if name:
            raise CheckpointError(f"{path}: refused: the file names {name}, not a tensor or plain data "
                                  "(a crafted file or another program's checkpoint); nothing in it was run") from exc
        opcode = re.search(r"Unsupported operand (\d+)", str(exc))
        reason = f"pickle opcode {opcode.group(1)} not accepted" if opcode else _one_line(exc)
        raise CheckpointError(f"{path}: cannot be read as a PyTorch checkpoint ({reason})") from exc
    except Exception as exc:  # noqa: BLE001 - torch raises many types for a truncated or foreign file
        raise CheckpointError(f"{path}: cannot be read as a PyTorch checkpoint, truncated or corrupt "
                              f"({_one_line(exc)})") from exc
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"{path}: not a dap-pose training checkpoint "
                              f"(expected format {CHECKPOINT_FORMAT!r}, found {found!r})")
    version = state.get("version")
    if not isinstance(version, int) or not 1 <= version <= CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: unsupported checkpoint version {version!r} "
                              f"(this code reads 1..{CHECKPOINT_VERSION})")
    missing = [key for key in require if key not in state]
    if missing:
        raise CheckpointError(f"{path}: checkpoint has no {', '.join(repr(k) for k in missing)} entry")
    if "config" in require:
        try:
            validate_config(state["config"])
        except ConfigError as exc:
            raise CheckpointError(f"{path}: invalid model config in checkpoint: {exc}") from exc
    return state


def model_from_state(path: str | Path, state: dict[str, Any], device: str | torch.device = "cpu") -> DAPPose:
    """DAPPose (eval mode) built from a loaded checkpoint's config and weights."""
    model = DAPPose(state["config"])
    try:
        model.load_state_dict(state["model"], strict=True)
    except (RuntimeError, TypeError, AttributeError) as exc:
        raise CheckpointError(f"{path}: weights do not match the checkpoint's config ({_one_line(exc)})") from exc
    return model.to(device).eval()


def load_checkpoint_model(path: str | Path, device: str | torch.device = "cpu"
                          ) -> tuple[DAPPose, dict[str, Any], dict[str, Any]]:
    """(model in eval mode, config, run info) of a checkpoint file or run folder (its best.pt)."""
    path = resolve_checkpoint(path)
    state = load_checkpoint(path)
    run = state.get("run", {})
    return model_from_state(path, state, device), state["config"], run if isinstance(run, dict) else {}
