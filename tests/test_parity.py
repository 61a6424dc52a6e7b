"""Cross-language parity: the Rust runtime (through its pyo3 bindings, module `dap_runtime`)
against the PyTorch model, on random-weight exports of the `tiny` and `paper` configs.

Every intermediate of docs/EXPORT.md's golden naming (visual, inertial, gnss, dta_*.sim,
dta_*.argmax, align_*, bcf.fused, decoder.pose, poses, step.*) is compared: floats with
|rust - torch| <= 1e-4 * max(1, |torch|), argmax indices identical. PyTorch runs as
`dap.export.golden_tensors` does (eval, no grad, hard argmax, transformer fast path off).
Random inputs come from `dap.export.draw_inputs`, which redraws until every DTA argmax
leads the runner-up by >= 1e-5 (so float noise cannot flip a shift) and masking matters.
ONNX vs PyTorch is covered by tests/test_export.py.

The bindings are built by scripts/setup_env.sh. Without them these tests skip, except
under CI=true, where a missing module is a failure.

Speed is measured by scripts/bench.py (docs/BENCHMARKS.md), not here.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from dap.config import copy_config, load_config, models_dir, n_candidates, n_pairs
from dap.golden import draw_inputs, golden_tensors, random_model, reference_mode
from dap.model import DAPPose
from dap.weights import save_weights

try:
    import dap_runtime
    _IMPORT_ERROR: Exception | None = None
except ImportError as exc:  # pragma: no cover - depends on the set-up
    dap_runtime = None
    _IMPORT_ERROR = exc

TOL = 1e-4
MARGIN = 1e-5  # DTA argmax lead required of random inputs (dap.export's default)


@pytest.fixture(scope="module")
def rt() -> Any:
    """The dap_runtime module; skip if it is not built (fail under CI=true)."""
    if dap_runtime is None:
        msg = (f"the Rust runtime's Python module dap_runtime is not built ({_IMPORT_ERROR}); "
               "bash scripts/setup_env.sh builds it (maturin develop in rust/dap-py)")
        if os.environ.get("CI") == "true":
            pytest.fail(msg, pytrace=False)
        pytest.skip(msg)
    return dap_runtime


# ----------------------------------------------------------------------------- helpers


def export(model: DAPPose, tmp_path: Path, name: str = "model") -> Path:
    path = tmp_path / f"{name}.safetensors"
    save_weights(model, path, source="test_parity")
    return path


def torch_reference(model: DAPPose, inputs: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    """Every module output under its golden name (inputs left out)."""
    g = golden_tensors(model, inputs)
    return {k: v.numpy() for k, v in g.items() if not k.startswith("input.")}


def rust_forward(m: Any, inputs: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    return m.forward(inputs["images"].numpy(), inputs["imu"].numpy(),
                     inputs["gnss"].numpy() if "gnss" in inputs else None,
                     inputs["imu_valid"].numpy(),
                     inputs["pair_dt"].numpy() if "pair_dt" in inputs else None,
                     inputs["gnss_cam"].numpy() if "gnss_cam" in inputs else None,
                     inputs["gnss_cam_log_var"].numpy() if "gnss_cam_log_var" in inputs else None)


def compare(ref: dict[str, np.ndarray], got: dict[str, np.ndarray], label: str) -> dict[str, float]:
    """Assert parity of every reference tensor; return the worst relative diff per name."""
    worst: dict[str, float] = {}
    for name, want in ref.items():
        assert name in got, f"{label}: the runtime does not return {name}"
        have = got[name]
        assert have.shape == want.shape, f"{label}: {name} shape {have.shape} != {want.shape}"
        if name.endswith(".argmax"):
            assert have.dtype == np.int64, f"{label}: {name} dtype {have.dtype}"
            bad = np.argwhere(have != want)
            assert bad.size == 0, f"{label}: {name} differs at {bad.tolist()[:5]}: rust {have[tuple(bad[0])]} torch {want[tuple(bad[0])]}"
            worst[name] = 0.0
            continue
        assert have.dtype == want.dtype, f"{label}: {name} dtype {have.dtype} != {want.dtype}"
        w, h = want.astype(np.float64), have.astype(np.float64)
        rel = np.abs(h - w) / np.maximum(1.0, np.abs(w))
        d = float(rel.max()) if rel.size else 0.0
        worst[name] = d
        assert np.isfinite(h).all(), f"{label}: {name} has non-finite values"
        assert d <= TOL, f"{label}: {name} differs by {d:.3e} (> {TOL}, relative to max(1, |ref|))"
    print(f"\n{label}: worst diff per tensor")
    for name, d in worst.items():
        print(f"  {name:<22} {d:.2e}")
    return worst


def check_model(rt: Any, model: DAPPose, tmp_path: Path, batch: int, seed: int, label: str) -> dict[str, float]:
    inputs = draw_inputs(model, batch, seed, MARGIN, require_mask_effect=True).inputs
    path = export(model, tmp_path, label)
    try:
        m = rt.Model(str(path))
        assert json.loads(m.config) == model.config
        return compare(torch_reference(model, inputs), rust_forward(m, inputs), label)
    finally:
        path.unlink(missing_ok=True)  # paper exports are ~170 MB


def tiny(**overrides: Any) -> dict[str, Any]:
    """models/tiny.json: the rotation-scored DTA with the stream context."""
    return copy_config(load_config("tiny"), **overrides)


def cosine_tiny(**overrides: Any) -> dict[str, Any]:
    """The paper's DTA (learned target, cosine similarity, dta_v and dta_g) at tiny size."""
    return copy_config(load_config(models_dir() / "ablations" / "tiny-cosine.json"), **overrides)


# ----------------------------------------------------------------------------- random models


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tiny_random_weights(rt: Any, tmp_path: Path, seed: int) -> None:
    # batch 2: element 0 has the sequence-start mask, element 1 the stream-end mask
    check_model(rt, random_model(tiny(), seed), tmp_path, batch=2, seed=100 + seed, label=f"tiny-seed{seed}")


def test_gnss_step_prior(rt: Any, tmp_path: Path) -> None:
    """The translation prior from the camera-frame GNSS steps (input gnss_cam)."""
    model = random_model(tiny(**{"prior.translation": "gnss_step"}), 5)
    worst = check_model(rt, model, tmp_path, batch=2, seed=170, label="tiny-gnss_step")
    assert "prior" in worst
    # without gnss_cam a window is a stream of its own in both runtimes
    inputs = draw_inputs(model, 2, 171).inputs
    inputs.pop("gnss_cam")
    inputs.pop("gnss_cam_log_var", None)  # with its steps, a window's own stated variance
    m = rt.Model(str(export(model, tmp_path)))
    compare(torch_reference(model, inputs), rust_forward(m, inputs), "tiny-gnss_step-window")


def test_gnss_camera_frame(rt: Any, tmp_path: Path) -> None:
    """gnss.frame "camera" (models/tiny-fusion.json): the GNSS encoder reads the camera-frame
    steps, zeroed on the outage pair, and the decoder's translation residual is on; with
    gnss_cam given and, without it, the window's own steps in both runtimes."""
    model = random_model(load_config("tiny-fusion"), 6)
    assert model.gnss_in_camera_frame
    worst = check_model(rt, model, tmp_path, batch=2, seed=175, label="tiny-fusion")
    assert "gnss" in worst and "prior" in worst
    inputs = draw_inputs(model, 2, 176).inputs
    assert float(inputs["gnss"][0, 2, 3]) == 0.0  # the outage pair of element 0
    inputs.pop("gnss_cam")
    inputs.pop("gnss_cam_log_var", None)  # with its steps, a window's own stated variance
    m = rt.Model(str(export(model, tmp_path)))
    compare(torch_reference(model, inputs), rust_forward(m, inputs), "tiny-fusion-window")


@pytest.mark.parametrize("seed", [0, 1])
def test_cosine_tiny_random_weights(rt: Any, tmp_path: Path, seed: int) -> None:
    check_model(rt, random_model(cosine_tiny(), seed), tmp_path, batch=2, seed=150 + seed, label=f"cosine-seed{seed}")


@pytest.mark.parametrize("seed", [0, 1])
def test_paper_random_weights(rt: Any, tmp_path: Path, seed: int) -> None:
    check_model(rt, random_model(load_config("paper"), seed), tmp_path, batch=1, seed=200 + seed,
                label=f"paper-seed{seed}")


@pytest.mark.parametrize("variant", ["VI", "VIG-nodta", "VI-nodta"])
def test_variants(rt: Any, tmp_path: Path, variant: str) -> None:
    cfg = tiny(modalities=variant.split("-")[0], use_dta="nodta" not in variant)
    worst = check_model(rt, random_model(cfg, 7), tmp_path, batch=2, seed=300, label=f"tiny-{variant}")
    assert ("gnss" in worst) == variant.startswith("VIG")
    assert ("dta_v.argmax" in worst) == ("nodta" not in variant)
    assert "dta_g.argmax" not in worst or variant == "VIG"


def test_batch_of_three(rt: Any, tmp_path: Path) -> None:
    check_model(rt, random_model(tiny(), 11), tmp_path, batch=3, seed=400, label="tiny-batch3")


def test_nodta_accepts_the_shift0_window_only(rt: Any, tmp_path: Path) -> None:
    cfg = tiny(use_dta=False)
    model = random_model(cfg, 12)
    inputs = draw_inputs(model, 2, 500).inputs
    m = rt.Model(str(export(model, tmp_path)))
    full = rust_forward(m, inputs)
    z = -cfg["offset_min"]
    one = dict(inputs, imu=inputs["imu"][:, :, z:z + 1].contiguous())
    single = rust_forward(m, one)
    np.testing.assert_array_equal(single["decoder.pose"], full["decoder.pose"])
    compare(torch_reference(model, one), single, "tiny-nodta-J1")


# ----------------------------------------------------------------------------- edge cases


def _edge_layout(j: int) -> list[dict[str, Any]]:
    """Per pair: candidate indices holding the special window B (the rest hold one window A),
    the invalid indices, and the expected selection."""
    last = j - 1
    return [
        {"special": [0], "invalid": [], "expect": 0},                          # best at offset_min
        {"special": [last], "invalid": [], "expect": last},                    # best at offset_max
        {"special": [0], "invalid": list(range(5)), "expect": 5},              # best masked -> first valid A
        {"special": [last], "invalid": list(range(j - 5, j)), "expect": 0},    # best masked at the end
        {"special": [0], "invalid": list(range(j)), "expect": 0},              # no valid candidate = all valid
        {"special": [], "invalid": [], "expect": 0},                           # all J tied -> lowest index
        {"special": [], "invalid": [0, 1, 2], "expect": 3},                    # tie, lowest valid index
        {"special": [10, 20], "invalid": [], "expect": 10},                    # two identical best -> lowest
        {"special": [0, last], "invalid": [0], "expect": last},                # tied best, one masked
        None,                                                                  # an ordinary random pair
    ]


def _imu_window(gen: torch.Generator, length: int) -> torch.Tensor:
    scale = torch.tensor([1.0, 1.0, 1.0, 0.1, 0.1, 0.1])
    return torch.randn(length, 6, generator=gen) * scale + torch.tensor([0.0, 0.0, 9.81, 0.0, 0.0, 0.0])


def test_edge_shifts_masks_and_ties(rt: Any, tmp_path: Path) -> None:
    """Selections at both ends of the shift range, the masked best at either end, an
    all-invalid row, and exact ties (identical candidate windows), in both DTAs. Per-pair
    DTA context: the crafted window must win its own pair."""
    cfg = cosine_tiny(**{"dta.context": "pair"})
    model = random_model(cfg, 21)
    n, j, length = n_pairs(cfg), n_candidates(cfg), cfg["imu_per_frame"] + 1
    layout = _edge_layout(j)
    assert len(layout) == n
    inputs = draw_inputs(model, 1, 600).inputs
    gen = torch.Generator().manual_seed(601)
    valid = torch.ones(1, n, j, dtype=torch.bool)
    imu = inputs["imu"].clone()
    for k, case in enumerate(layout):
        if case is None:
            continue
        valid[0, k, case["invalid"]] = False
        imu[0, k] = _imu_window(gen, length)  # A everywhere
    inputs = dict(inputs, imu=imu, imu_valid=valid)

    # Redraw B per pair until it is the raw best in both DTAs (by more than float noise).
    pending = [k for k, c in enumerate(layout) if c is not None and c["special"]]
    for _ in range(200):
        for k in pending:
            b = _imu_window(gen, length)
            for i in layout[k]["special"]:
                inputs["imu"][0, k, i] = b
        with reference_mode(model):
            out = model(inputs["images"], inputs["imu"], inputs["gnss"], inputs["imu_valid"], align_mode="hard")
        still = []
        for k in pending:
            sp = layout[k]["special"]
            rest = [i for i in range(j) if i not in sp]
            ok = all(float(out[s][0, k, sp].min()) > float(out[s][0, k, rest].max()) + 1e-4 for s in ("sim_v", "sim_g"))
            if not ok:
                still.append(k)
        pending = still
        if not pending:
            break
    assert not pending, f"no special window became the best candidate for pairs {pending}"

    expect = np.array([[c["expect"] if c else -1 for c in layout]])
    ref = torch_reference(model, inputs)
    for s in ("dta_v.sim", "dta_g.sim"):
        for k, case in enumerate(layout):
            if case is None:
                continue
            ties = [i for i in range(j) if i not in case["special"]]
            assert len(set(ref[s][0, k, ties].tolist())) == 1, f"torch: {s} of the identical windows differ (pair {k})"
    for key in ("dta_v.argmax", "dta_g.argmax"):
        known = expect >= 0
        assert (ref[key][known] == expect[known]).all(), f"torch {key} {ref[key]} != constructed {expect}"

    m = rt.Model(str(export(model, tmp_path)))
    got = rust_forward(m, inputs)
    compare(ref, got, "tiny-edges")
    for s in ("dta_v.sim", "dta_g.sim"):
        for k, case in enumerate(layout):
            if case is None:
                continue
            ties = [i for i in range(j) if i not in case["special"]]
            assert len(set(got[s][0, k, ties].tolist())) == 1, f"rust: {s} of the identical windows differ (pair {k})"
    for key in ("dta_v.argmax", "dta_g.argmax"):
        known = expect >= 0
        assert (got[key][known] == expect[known]).all(), f"rust {key} {got[key]} != {expect}"


# ----------------------------------------------------------------------------- the binding itself


def test_binding_errors_are_value_errors(rt: Any, tmp_path: Path) -> None:
    cfg = cosine_tiny()
    model = random_model(cfg, 31)
    path = export(model, tmp_path)
    m = rt.Model(str(path))
    assert m.name == "tiny-cosine" and m.modalities == "VIG" and m.use_dta and m.num_candidates == n_candidates(cfg)
    assert (m.offset_min, m.offset_max) == (cfg["offset_min"], cfg["offset_max"])
    inputs = draw_inputs(model, 1, 700).inputs
    images, imu, gnss, valid = (inputs[k].numpy() for k in ("images", "imu", "gnss", "imu_valid"))
    out = m.forward(images, imu, gnss, valid)
    # python-style aliases of the golden names
    np.testing.assert_array_equal(out["pose"], out["decoder.pose"])
    np.testing.assert_array_equal(out["shift_g"], out["dta_g.argmax"])
    # float64 / lists are converted; imu_valid None = all valid
    out64 = m.forward(images.astype(np.float64), imu, gnss.tolist(), valid.astype(np.int8))
    np.testing.assert_allclose(out64["pose"], out["pose"], rtol=0, atol=1e-6)
    m.forward(images, imu, gnss, None)

    with pytest.raises(ValueError, match="visual"):
        m.forward(images[..., :-1], imu, gnss, valid)
    with pytest.raises(ValueError, match="candidates"):
        m.forward(images, imu[:, :, :3], gnss, valid)
    with pytest.raises(ValueError, match="imu_valid"):
        m.forward(images, imu, gnss, valid[:, :, :3])
    with pytest.raises(ValueError, match="gnss is required"):
        m.forward(images, imu, None, valid)
    with pytest.raises(ValueError, match="float32"):
        m.forward("not an array", imu, gnss, valid)
    with pytest.raises(ValueError, match="cannot read weights file"):
        rt.Model(str(tmp_path / "missing.safetensors"))
    broken = tmp_path / "broken.safetensors"
    broken.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(ValueError, match="broken.safetensors"):
        rt.Model(str(broken))


def test_config_mismatch_names_tensors(rt: Any, tmp_path: Path) -> None:
    # Weights of one width, the metadata config of another: the error lists the tensors.
    model = random_model(cosine_tiny(), 41)
    wrong = copy_config(model.config, **{"inertial.feature_dim": 32})
    model.config = wrong
    path = export(model, tmp_path)
    with pytest.raises(ValueError) as err:
        rt.Model(str(path))
    msg = str(err.value)
    for name in ("inertial.fc.weight", "dta_v.ref_proj.weight", "bcf.proj_i_v.weight"):
        assert name in msg, msg


def test_shipped_trained_model(rt: Any) -> None:
    """models/tiny-semireal.safetensors: trained weights (not random) agree across runtimes too."""
    from dap.export import load_exported

    path = Path(__file__).resolve().parents[1] / "models" / "tiny-semireal.safetensors"
    model, cfg = load_exported(path)
    assert cfg["name"] == "tiny-fusion" and cfg["modalities"] == "VIG" and cfg["use_dta"]
    assert (cfg["dta"]["score"], cfg["dta"]["context"]) == ("rotation", "stream")
    assert cfg["prior"]["rotation"] == "gyro" and cfg["prior"]["translation"] == "gnss_step" and cfg["inertial"]["normalize"]
    # the learned fusion is on: camera-frame GNSS input, differenced translation corrections
    # (held steps in outages), and the covariance head
    assert cfg["gnss"]["frame"] == "camera" and cfg["prior"]["residual_form"] == "differenced_fixes"
    assert cfg["decoder"]["covariance"] == "diagonal"
    assert cfg["decoder"]["covariance_input"] == "features+step_log_var"  # the head reads the filter's step variance
    assert cfg["prior"]["residual_scale"] == [0.0, 0.0, 0.0, 1.0, 1.0, 1.0]
    inputs = draw_inputs(model, 2, 0, MARGIN, require_mask_effect=False).inputs
    m = rt.Model(str(path))
    assert json.loads(m.config) == cfg
    compare(torch_reference(model, inputs), rust_forward(m, inputs), "shipped tiny-semireal")
