"""The stream fixture of rust/dap-runtime/tests/stream_evaluator.rs: the offline evaluator's
outputs on a small fabricated sequence, so that a Rust test compares the stream engine with
the evaluator (python/dap/evaluate.py) instead of with a reference built from the engine's own
parts.

    .venv/bin/python scripts/make_stream_golden.py [NAME ...]     # default: every name in NAMES

Writes, for the committed fixture model tests/fixtures/model_tiny_rot.safetensors (VIG,
rotation-scored DTA with the stream context, GNSS-step prior):

    tests/fixtures/stream_tiny_rot/kitti/   a KITTI-layout sequence "00" (tests/conftest.py's
                                            make_kitti_sequence: FRAMES frames at the model's
                                            image size, GNSS outages at OUTAGES), read by both
                                            sides (dap.data.kitti.load_sequence here, the
                                            runtime's KittiSource there)
    tests/fixtures/stream_tiny_rot.safetensors
                                            dap.evaluate.predict_sequence on it (delay 0):
                                            relative (F-1, 6), poses (F, 4, 4), shift_v/shift_g
                                            and margin_v/margin_g (F-1,) (NaN / inf where a head
                                            is absent), gnss_cam (F-1, 3) when the prior uses it

The sequence is seeded; its .mat header carries a creation date, so the bytes differ between
runs but not the content. Regenerate after a change to the model, the data loader or the
evaluator, and say so in the commit.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import save_file

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO / "python"))

from conftest import make_kitti_sequence  # noqa: E402
from dap.data.kitti import load_sequence  # noqa: E402
from dap.evaluate import predict_sequence  # noqa: E402
from dap.export import load_exported  # noqa: E402

# tiny_fuse: the camera-frame GNSS input and the differenced corrections carried across windows;
# tiny_eskf: tiny_fuse's weights with prior.camera_step "eskf" and a covariance head that
# also reads the filter's stated step log-variance (decoder.covariance_input, its new
# decoder.uncertainty_step weights set to fixed values; written here as
# model_tiny_eskf.safetensors), on a sequence long enough for the stream's filter to start
# (dap.ins: 30 pairs and 50 m; ~8 m/s)
NAMES = ("tiny_rot", "tiny_fuse", "tiny_eskf")
NAME = NAMES[0]
FRAMES = 24
FRAMES_OF = {"tiny_eskf": 100}
DERIVED = {"tiny_eskf": ("tiny_fuse", {"prior": {"camera_step": "eskf"},
                                      "decoder": {"covariance_input": "features+step_log_var"}})}
# the weights a derived model has and its base has not: fixed, non-zero values
DERIVED_NEW_WEIGHTS = {"decoder.uncertainty_step.weight": torch.linspace(-0.5, 0.5, 6).reshape(6, 1, 1),
                       "decoder.uncertainty_step.bias": torch.full((6,), 0.1)}
SEED = 7
OUTAGES = [6, 15]
FIXTURES = REPO / "tests" / "fixtures"


def evaluator_outputs(root: Path, name: str = NAME) -> dict[str, np.ndarray]:
    """predict_sequence of the fixture model `name` on sequence 00 under `root`, as stored."""
    model, cfg = load_exported(FIXTURES / f"model_{name}.safetensors")
    model.eval()
    seq = load_sequence(root, "00")
    with torch.no_grad():
        pred = predict_sequence(model, seq, cfg, delay=0, progress=False)
    pairs = seq.num_frames - 1
    tensors = {
        "relative": np.ascontiguousarray(pred["relative"], dtype=np.float32),
        "poses": np.ascontiguousarray(pred["poses"], dtype=np.float64),
    }
    for key in ("shift_v", "shift_g"):
        tensors[key] = np.ascontiguousarray(pred.get(key, np.full(pairs, np.nan)), dtype=np.float64)
    for key in ("margin_v", "margin_g"):
        tensors[key] = np.ascontiguousarray(pred.get(key, np.full(pairs, np.inf)), dtype=np.float64)
    if "gnss_cam" in pred:
        tensors["gnss_cam"] = np.ascontiguousarray(pred["gnss_cam"], dtype=np.float64)
    if "log_var" in pred:
        # decoder.covariance: each pair's log-variances and the absolute poses' covariances
        # propagated along the emitted trajectory (dap.uncertainty.propagate), row-major
        from dap import geometry, uncertainty

        tensors["log_var"] = np.ascontiguousarray(pred["log_var"], dtype=np.float64)
        rel = geometry.relative_poses(pred["poses"])
        cov = uncertainty.propagate(rel, uncertainty.diagonal_covariance(pred["log_var"]))
        tensors["covariance"] = np.ascontiguousarray(cov.reshape(len(cov), 36), dtype=np.float64)
    for key, t in tensors.items():
        assert t.shape[0] == (pairs + 1 if key in ("poses", "covariance") else pairs), (key, t.shape)
    return tensors


def write_derived_model(name: str) -> None:
    """model_{name}.safetensors: a committed fixture model's weights with config keys set
    (and DERIVED_NEW_WEIGHTS for the tensors the changed config adds)."""
    import copy

    from dap.model import DAPPose
    from dap.weights import save_weights

    base, patch = DERIVED[name]
    base_model, _ = load_exported(FIXTURES / f"model_{base}.safetensors")
    cfg = copy.deepcopy(base_model.config)
    for section, values in patch.items():
        cfg[section].update(values)
    model = DAPPose(cfg).eval()
    state = {**base_model.state_dict(), **DERIVED_NEW_WEIGHTS}
    model.load_state_dict({k: state[k] for k in model.state_dict()})
    save_weights(model, FIXTURES / f"model_{name}.safetensors", f"model_{base}.safetensors with {patch}")


def write(name: str) -> None:
    if name in DERIVED:
        write_derived_model(name)
    _, cfg = load_exported(FIXTURES / f"model_{name}.safetensors")
    frames = FRAMES_OF.get(name, FRAMES)
    out_dir = FIXTURES / f"stream_{name}"
    shutil.rmtree(out_dir, ignore_errors=True)
    root = make_kitti_sequence(out_dir, "00", frames=frames, height=cfg["image_height"], width=cfg["image_width"],
                               seed=SEED, gnss_outages=OUTAGES)
    tensors = evaluator_outputs(root, name)
    meta = {"model": f"model_{name}.safetensors", "sequence": "00", "frames": str(frames), "seed": str(SEED),
            "gnss_outages": ",".join(map(str, OUTAGES)), "delay": "0", "made_by": "scripts/make_stream_golden.py"}
    path = FIXTURES / f"stream_{name}.safetensors"
    save_file(tensors, str(path), metadata=meta)
    size = path.stat().st_size + sum(p.stat().st_size for p in out_dir.rglob("*") if p.is_file())
    print(f"wrote {path} and {out_dir} ({size / 1024:.0f} KB); shifts v {tensors['shift_v'].tolist()}")


def main() -> int:
    for name in (sys.argv[1:] or NAMES):
        write(name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
