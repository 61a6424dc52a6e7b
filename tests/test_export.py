"""Tests of dap.export: weights round trip, ONNX parity, golden tensors, committed fixtures.

The tiny config (random weights) is exported once per module through the CLI; everything
else uses the much smaller fixture architectures so the suite stays quick on a shared CPU.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from dap import export as E
from dap import golden as G
from dap import weights as W
from dap.checkpoint import CheckpointError, load_checkpoint_model
from dap.config import config_from_json, config_to_json, load_config, n_candidates
from dap.geometry import euler_trans_to_pose
from dap.model import DAPPose


@pytest.fixture(scope="module")
def tiny_export(tmp_path_factory) -> Path:
    """`python -m dap.export --config tiny --seed 3 --golden` into a temp folder."""
    out = tmp_path_factory.mktemp("tiny_export")
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert E.main(["--config", "tiny", "--seed", "3", "--out", str(out), "--golden"]) == 0
    finally:
        torch.set_num_threads(old)
    return out


def fixture_config_file(tmp_path: Path, name: str = "tiny_vig") -> Path:
    path = tmp_path / f"{name}.json"
    path.write_text(config_to_json(G.fixture_config(name), indent=2))
    return path


# ----------------------------------------------------------------------------- weights


def test_weights_round_trip(tiny_export: Path) -> None:
    reference = G.random_model(load_config("tiny"), 3)
    tensors, meta = W.read_safetensors(tiny_export / "model.safetensors")
    expected = {k: v for k, v in reference.state_dict().items() if not k.endswith("num_batches_tracked")}
    assert set(tensors) == set(expected)
    assert any(k.endswith("num_batches_tracked") for k in reference.state_dict())  # there was something to drop
    for name, value in expected.items():
        assert tensors[name].dtype == torch.float32 and tensors[name].is_contiguous()
        assert torch.equal(tensors[name], value), name

    assert meta["format"] == "dap-pose" and meta["version"] == "1"
    assert meta["source"] == "random-seed-3"
    assert config_from_json(meta["config"]) == load_config("tiny")
    assert meta["config"] == config_to_json(load_config("tiny"))  # compact form

    model, cfg = E.load_exported(tiny_export / "model.safetensors")
    assert cfg == load_config("tiny") and not model.training
    for name, value in reference.state_dict().items():
        if not name.endswith("num_batches_tracked"):
            assert torch.equal(model.state_dict()[name], value), name


def test_weights_header_is_standard_and_aligned(tiny_export: Path) -> None:
    """The raw layout docs/DESIGN.md section 6 promises: u64 LE length, JSON, data offsets aligned."""
    raw = (tiny_export / "model.safetensors").read_bytes()
    n = int.from_bytes(raw[:8], "little")
    assert n % 8 == 0
    header = json.loads(raw[8:8 + n])
    assert list(header)[0] == "__metadata__"
    end = 0
    for name, info in header.items():
        if name == "__metadata__":
            continue
        assert info["dtype"] == "F32"
        start, stop = info["data_offsets"]
        assert start == end and start % 4 == 0
        assert stop - start == 4 * int(np.prod(info["shape"], dtype=np.int64))
        end = stop
    assert 8 + n + end == len(raw)


def test_write_safetensors_is_deterministic(tmp_path: Path) -> None:
    tensors = {"b": torch.arange(3, dtype=torch.float32), "a": torch.tensor([1, 2], dtype=torch.int64),
               "c": torch.tensor([1, 0], dtype=torch.uint8), "d": torch.eye(2, dtype=torch.float64)}
    meta = {"z": "1", "a": "2", "format": "x"}
    W.write_safetensors(tmp_path / "1.safetensors", tensors, meta)
    W.write_safetensors(tmp_path / "2.safetensors", tensors, dict(reversed(list(meta.items()))))
    assert (tmp_path / "1.safetensors").read_bytes() == (tmp_path / "2.safetensors").read_bytes()
    back, back_meta = W.read_safetensors(tmp_path / "1.safetensors")
    assert back_meta == meta
    for k, v in tensors.items():
        assert back[k].dtype == v.dtype and torch.equal(back[k], v)


def test_load_exported_rejects_other_files(tiny_export: Path, tmp_path: Path) -> None:
    with pytest.raises(E.ExportError, match="not a dap-pose file"):
        E.load_exported(tiny_export / "golden.safetensors")
    with pytest.raises(E.ExportError, match="not found"):
        E.load_exported(tmp_path / "missing.safetensors")
    tensors, meta = W.read_safetensors(tiny_export / "model.safetensors")
    W.write_safetensors(tmp_path / "v2.safetensors", tensors, {**meta, "version": "2"})
    with pytest.raises(E.ExportError, match="unsupported dap-pose version"):
        E.load_exported(tmp_path / "v2.safetensors")
    raw = (tiny_export / "model.safetensors").read_bytes()
    (tmp_path / "truncated.safetensors").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(E.ExportError, match="truncated.safetensors: cannot be read as safetensors"):
        E.load_exported(tmp_path / "truncated.safetensors")
    del tensors["decoder.head.bias"]
    W.write_safetensors(tmp_path / "cut.safetensors", tensors, meta)
    with pytest.raises(E.ExportError, match="decoder.head.bias"):
        E.load_exported(tmp_path / "cut.safetensors")


# ----------------------------------------------------------------------------- ONNX


def test_onnx_graph_and_parity_at_other_batches(tiny_export: Path) -> None:
    path = tiny_export / "model.onnx"
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto)
    assert proto.opset_import[0].version >= 17
    assert [i.name for i in proto.graph.input] == ["images", "imu", "gnss", "imu_valid", "pair_dt", "gnss_cam"]
    # tiny's one rotation-scored DTA: no dta_g, so no shift_g (the paper's DTA: tiny_vig)
    assert [o.name for o in proto.graph.output] == ["pose", "shift_v"]
    pose_dims = [d.dim_param or d.dim_value for d in proto.graph.output[0].type.tensor_type.shape.dim]
    assert pose_dims == ["batch", 10, 6]
    props = {p.key: p.value for p in proto.metadata_props}
    assert props["format"] == "dap-pose" and config_from_json(props["config"]) == load_config("tiny")

    model, _ = E.load_exported(tiny_export / "model.safetensors")
    for batch in (1, 3):
        check = E.check_onnx(model, path, batch=batch, seed=batch)
        assert check.shifts_equal and check.pose_max_abs_diff <= 1e-4, check


@pytest.mark.parametrize("name", ["tiny_vi", "tiny_nodta"])
def test_onnx_variants(name: str, tmp_path: Path) -> None:
    """VI has no gnss input / shift_g; without DTA there is no imu_valid and no shift at all."""
    model = G.random_model(G.fixture_config(name), 0)
    path = E.export_onnx(model, tmp_path / "model.onnx")
    inputs, outputs = E.onnx_io_names(model.config)
    proto = onnx.load(str(path))
    assert [i.name for i in proto.graph.input] == inputs
    assert [o.name for o in proto.graph.output] == outputs
    if name == "tiny_vi":
        assert inputs == ["images", "imu", "imu_valid", "pair_dt"] and outputs == ["pose", "shift_v"]
    else:
        assert inputs == ["images", "imu", "gnss", "pair_dt"] and outputs == ["pose"]
    assert E.check_onnx(model, path, batch=3).pose_max_abs_diff <= 1e-4


def test_onnx_mismatch_fails_the_export(tmp_path: Path, monkeypatch, capsys) -> None:
    real_run = E.run_onnx

    def perturbed(path, inputs):
        out = real_run(path, inputs)
        out["pose"] = out["pose"] + 1e-3
        return out

    monkeypatch.setattr(E, "run_onnx", perturbed)
    cfg = fixture_config_file(tmp_path)
    assert E.main(["--config", str(cfg), "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert "above the tolerance" in err and "0.0001" in err
    # a looser tolerance accepts the same difference
    assert E.main(["--config", str(cfg), "--out", str(tmp_path / "out"), "--onnx-tolerance", "1e-2"]) == 0


def test_onnx_shift_mismatch_raises(tmp_path: Path, monkeypatch) -> None:
    model = G.random_model(G.fixture_config("tiny_vig"), 0)
    path = E.export_onnx(model, tmp_path / "model.onnx")
    real_run = E.run_onnx

    def shifted(path, inputs):
        out = real_run(path, inputs)
        out["shift_g"] = (out["shift_g"] + 1) % n_candidates(model.config)
        return out

    monkeypatch.setattr(E, "run_onnx", shifted)
    with pytest.raises(E.OnnxMismatchError, match="shift_g"):
        E.check_onnx(model, path)


def test_cli_rejects_bad_options(tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as exc:
        E.main(["--config", "tiny", "--out", str(tmp_path), "--onnx-tolerance", "-1"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit):
        E.main(["--config", "tiny", "--checkpoint", "x.pt", "--out", str(tmp_path)])  # one source only
    with pytest.raises(SystemExit):
        E.main(["--config", "tiny"])  # no --out


# ----------------------------------------------------------------------------- golden


def test_golden_matches_a_fresh_forward(tiny_export: Path) -> None:
    golden, meta = G.load_golden(tiny_export / "golden.safetensors")
    assert meta["seed"] == "0" and meta["batch"] == "1" and meta["align_mode"] == "hard"
    assert config_from_json(meta["config"]) == load_config("tiny")

    model, _ = E.load_exported(tiny_export / "model.safetensors")
    again = G.golden_tensors(model, G.golden_inputs(golden))
    assert set(again) == set(golden)
    for name, value in golden.items():
        # Written from the in-memory model, recomputed from the reloaded file: the weights'
        # round trip through safetensors is exact.
        assert again[name].dtype == value.dtype and torch.equal(again[name], value), name
    # Independent of the golden writer: the model's plain forward (fast attention path
    # allowed, no hooks) gives the same pose, and "poses" is the product of the pair poses.
    inputs = G.golden_inputs(golden)
    with torch.no_grad():
        plain = model.eval()(inputs["images"], inputs["imu"], inputs.get("gnss"), inputs["imu_valid"],
                             align_mode="hard", pair_dt=inputs.get("pair_dt"), gnss_cam=inputs.get("gnss_cam"))
    torch.testing.assert_close(plain["pose"], golden["decoder.pose"], rtol=1e-5, atol=1e-6)
    pair = golden["decoder.pose"][0].double().numpy()
    absolute = [np.eye(4)]
    for k in range(pair.shape[0]):
        absolute.append(absolute[-1] @ euler_trans_to_pose(pair[k, :3], pair[k, 3:]))
    np.testing.assert_allclose(golden["poses"][0].numpy(), np.stack(absolute), atol=1e-6)

    # names, shapes and dtypes of docs/EXPORT.md
    b, n, j = 1, 10, 61
    shapes = {"input.images": (b, 11, 3, 64, 128), "input.imu": (b, n, j, 11, 6), "input.gnss": (b, n, 4),
              "input.imu_valid": (b, n, j), "input.pair_dt": (b, n), "visual": (b, n, 128), "inertial": (b, n, j, 64),
              "gnss": (b, n, 32), "dta_v.sim": (b, n, j), "dta_v.argmax": (b, n), "dta_v.visual_rotation": (b, n, 3),
              "align_v": (b, n, 64), "align_g": (b, n, 64), "bcf.fused": (b, n, 128), "decoder.pose": (b, n, 6),
              "poses": (b, n + 1, 4, 4)}
    for name, shape in shapes.items():
        assert tuple(golden[name].shape) == shape, name
    assert golden["input.imu_valid"].dtype == torch.uint8
    assert golden["dta_v.argmax"].dtype == torch.int64 and golden["poses"].dtype == torch.float64
    assert not any(k.startswith("dta_g.") for k in golden)


def test_golden_semantics(tiny_export: Path) -> None:
    golden, meta = G.load_golden(tiny_export / "golden.safetensors")
    valid = golden["input.imu_valid"].bool()
    assert not valid.all() and not valid[0, 0, 0]        # a sequence start: most negative shift invalid
    assert valid[..., 30].all()                          # shift 0 (index -offset_min) always valid
    for branch in ("v",):
        idx = golden[f"dta_{branch}.argmax"]
        assert valid.gather(-1, idx[..., None]).all()    # never selects an invalid candidate
        sim = golden[f"dta_{branch}.sim"].masked_fill(~valid, -np.inf)
        top = sim.topk(2, dim=-1).values
        assert (top[..., 0] - top[..., 1] >= G.DEFAULT_ARGMAX_MARGIN).all()  # no near tie
        assert torch.equal(sim.argmax(-1), idx)
        aligned = golden["inertial"].gather(2, idx[..., None, None].expand(-1, -1, 1, 64)).squeeze(2)
        assert torch.equal(aligned, golden[f"align_{branch}"])
    if json.loads(meta["config"])["dta"].get("context", "pair") == "pair":
        # masking changed at least one choice (with the window context an invalid
        # candidate's mean only covers the pairs where it is valid, so it rarely tops the
        # raw ranking: the per-pair fixture tiny_vi keeps that case)
        assert int(meta["mask_changed_argmax"]) >= 1
    assert float(meta["argmax_margin"]) >= G.DEFAULT_ARGMAX_MARGIN

    poses, rel = golden["poses"].numpy(), golden["decoder.pose"].numpy().astype(np.float64)
    np.testing.assert_array_equal(poses[:, 0], np.eye(4)[None])
    for k in range(rel.shape[1]):
        step = euler_trans_to_pose(rel[0, k, :3], rel[0, k, 3:])
        np.testing.assert_allclose(poses[0, k + 1], poses[0, k] @ step, rtol=0, atol=1e-12)


def test_edge_validity_rules() -> None:
    cfg = G.fixture_config("tiny_vig")           # shifts -7..5, N = 5, R = 10
    valid = G.edge_validity(cfg, 3)
    assert valid[0, 0].tolist() == [False] * 7 + [True] * 6       # pair 0 at a sequence start
    assert valid[0, 1:].all()
    assert valid[1, -1].tolist() == [True] * 8 + [False] * 5      # last pair at the stream end
    assert valid[1, :-1].all() and valid[2].all()


# ----------------------------------------------------------------------------- fixtures


FIXTURE_NAMES = list(G.FIXTURES)


def test_committed_fixtures_exist_and_are_small() -> None:
    files = [p for name in FIXTURE_NAMES for p in G.fixture_paths(name)]
    for path in files:
        assert path.is_file(), f"{path} missing: run python -m dap.export --write-test-fixtures"
    # 840 KiB: the tiny_fuse fixture (gnss.frame "camera", ~68 KB at its smallest sizes)
    # took the total from 744 KiB to ~812 KiB
    assert sum(p.stat().st_size for p in files) < 840 * 1024


# Golden metadata computed from float outputs (machine-dependent in the last bits).
FLOAT_METADATA = frozenset({"argmax_margin"})


def test_fixtures_regenerate_to_the_committed_content(tmp_path: Path) -> None:
    """Weights and inputs must match bit for bit; outputs to float round-off (the last bits of
    a float sum depend on the CPU's SIMD kernels, so another machine may differ there)."""
    G.write_fixtures(tmp_path)
    for name in FIXTURE_NAMES:
        for committed, fresh in zip(G.fixture_paths(name), G.fixture_paths(name, tmp_path)):
            a, meta_a = W.read_safetensors(committed)
            b, meta_b = W.read_safetensors(fresh)
            assert set(meta_a) == set(meta_b), committed
            for key in meta_a:
                if key in FLOAT_METADATA:
                    # Computed from the float outputs: same tolerance as the output tensors
                    # (measured: 6e-8 between Sapphire Rapids and Zen 4 on a 4.8e-4 margin).
                    assert math.isclose(float(meta_a[key]), float(meta_b[key]), rel_tol=1e-5, abs_tol=1e-6), (
                        committed, key, meta_a[key], meta_b[key])
                else:
                    assert meta_a[key] == meta_b[key], (committed, key)
            assert set(a) == set(b), committed
            for key in a:
                exact = committed.name.startswith("model_") or key.startswith("input.") or not a[key].is_floating_point()
                if exact:
                    assert torch.equal(a[key], b[key]), f"{committed.name}: {key}"
                else:
                    torch.testing.assert_close(b[key], a[key], rtol=1e-5, atol=1e-6, msg=f"{committed.name}: {key}")
    # Same machine, same bytes.
    G.write_fixtures(tmp_path / "again")
    for name in FIXTURE_NAMES:
        for first, second in zip(G.fixture_paths(name, tmp_path), G.fixture_paths(name, tmp_path / "again")):
            assert first.read_bytes() == second.read_bytes(), first.name


@pytest.mark.parametrize("name", FIXTURE_NAMES)
def test_committed_golden_matches_committed_weights(name: str) -> None:
    """What the Rust parity suite relies on: golden_<name> is the forward of model_<name>."""
    weights, golden_path = G.fixture_paths(name)
    model, cfg = E.load_exported(weights)
    golden, meta = G.load_golden(golden_path)
    assert cfg["name"].startswith("tiny-fixture") and config_from_json(meta["config"]) == cfg
    again = G.golden_tensors(model, G.golden_inputs(golden))
    assert set(again) == set(golden)
    for key, value in golden.items():
        if value.is_floating_point():
            torch.testing.assert_close(again[key], value, rtol=1e-5, atol=1e-6, msg=key)
        else:
            assert torch.equal(again[key], value), key
    if model.use_dta:
        assert not golden["input.imu_valid"].bool().all() and int(meta["mask_changed_argmax"]) >= 1
        assert float(meta["argmax_margin"]) >= G.FIXTURE_ARGMAX_MARGIN


# ----------------------------------------------------------------------------- checkpoints


def write_checkpoint(path: Path, model: DAPPose) -> None:
    """A checkpoint in dap.train's layout (the fields export reads, plus some it ignores)."""
    torch.save({"format": "dap-pose-checkpoint", "version": 1, "config": model.config, "run": {"seed": 0},
                "model": model.state_dict(), "optimizer": {}, "epoch": 3}, path)


def test_export_from_checkpoint(tmp_path: Path, capsys) -> None:
    model = G.random_model(G.fixture_config("tiny_vig"), 7)
    run = tmp_path / "run"
    run.mkdir()
    write_checkpoint(run / "best.pt", model)
    out = tmp_path / "out"
    assert E.main(["--checkpoint", str(run / "best.pt"), "--out", str(out), "--golden", "--golden-batch", "2"]) == 0
    printed = capsys.readouterr().out
    assert "pose max abs diff" in printed and "shifts identical" in printed

    loaded, cfg = E.load_exported(out / "model.safetensors")
    assert cfg == model.config
    for key, value in model.state_dict().items():
        if not key.endswith("num_batches_tracked"):
            assert torch.equal(loaded.state_dict()[key], value), key
    meta = W.read_safetensors(out / "model.safetensors")[1]
    assert meta["source"] == str(run / "best.pt")
    golden, gmeta = G.load_golden(out / "golden.safetensors")
    assert golden["input.images"].shape[0] == 2 and gmeta["batch"] == "2"
    assert (out / "model.onnx").is_file()

    # a run folder means its best.pt
    assert E.main(["--checkpoint", str(run), "--out", str(tmp_path / "out2"), "--no-onnx"]) == 0
    assert not (tmp_path / "out2" / "model.onnx").exists()


def test_checkpoint_errors(tmp_path: Path, capsys) -> None:
    assert E.main(["--checkpoint", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "o")]) == 1
    assert "checkpoint not found" in capsys.readouterr().err

    torch.save({"model": {}}, tmp_path / "other.pt")
    assert E.main(["--checkpoint", str(tmp_path / "other.pt"), "--out", str(tmp_path / "o")]) == 1
    assert "not a dap-pose training checkpoint" in capsys.readouterr().err

    (tmp_path / "garbage.pt").write_bytes(b"this is not a checkpoint")
    assert E.main(["--checkpoint", str(tmp_path / "garbage.pt"), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "cannot be read as a PyTorch checkpoint" in err and str(tmp_path / "garbage.pt") in err
    assert len(err.strip().splitlines()) == 1

    model = G.random_model(G.fixture_config("tiny_vig"), 0)
    state = {"format": "dap-pose-checkpoint", "version": 1, "config": G.fixture_config("tiny_vi"),
             "model": model.state_dict()}
    torch.save(state, tmp_path / "mismatch.pt")
    with pytest.raises(CheckpointError, match="do not match"):
        load_checkpoint_model(tmp_path / "mismatch.pt")
    torch.save({**state, "config": {"name": "broken"}}, tmp_path / "badcfg.pt")
    with pytest.raises(CheckpointError, match="invalid model config"):
        load_checkpoint_model(tmp_path / "badcfg.pt")
