"""Tests of the DAP-Pose model (dap.model) and its configs (dap.config).

Kept quick for CPU: the tiny config everywhere, one paper-config shape test at batch 1.
"""

from __future__ import annotations

import json

import pytest
import torch

from dap.config import (CONFIG_NAMES, models_dir, ConfigError, config_from_json, config_to_json, copy_config,
                        load_config, n_candidates, validate_config, zero_shift_index)
from dap.model import (DAPPose, DeepTemporalAlignment, count_parameters, sinusoidal_position_encoding,
                       visual_feature_map_size)


# The paper's DTA (learned target, cosine similarity, dta_v + dta_g) at tiny size: what most
# tests of the DTA mechanics use. models/tiny.json itself scores by the visual rotation.
COSINE_TINY = models_dir() / "ablations" / "tiny-cosine.json"


@pytest.fixture(scope="module")
def tiny() -> dict:
    return load_config(COSINE_TINY)


@pytest.fixture(scope="module")
def rot_tiny() -> dict:
    return load_config("tiny")


def make_inputs(cfg: dict, batch: int = 2, seed: int = 0, valid_frac: float | None = None) -> dict:
    """Random inputs of the right shapes; optionally random invalid candidates (never shift 0)."""
    g = torch.Generator().manual_seed(seed)
    s, h, w = cfg["seq_len"], cfg["image_height"], cfg["image_width"]
    n, j, l = s - 1, n_candidates(cfg), cfg["imu_per_frame"] + 1
    out = {
        "images": torch.rand(batch, s, 3, h, w, generator=g),
        "imu": torch.randn(batch, n, j, l, 6, generator=g),
        "gnss": torch.randn(batch, n, 4, generator=g),
        "imu_valid": torch.ones(batch, n, j, dtype=torch.bool),
    }
    if valid_frac is not None:
        valid = torch.rand(batch, n, j, generator=g) < valid_frac
        valid[..., zero_shift_index(cfg)] = True
        out["imu_valid"] = valid
    return out


def eval_model(cfg: dict, seed: int = 0) -> DAPPose:
    torch.manual_seed(seed)
    model = DAPPose(cfg).eval()
    # Non-trivial BN statistics, so eval mode is not an identity normalisation.
    with torch.no_grad():
        for mod in model.modules():
            if isinstance(mod, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                mod.running_mean.uniform_(-0.2, 0.2)
                mod.running_var.uniform_(0.5, 2.0)
    return model


# --- configs -----------------------------------------------------------------------------

@pytest.mark.parametrize("name", CONFIG_NAMES)
def test_load_named_configs(name: str) -> None:
    cfg = load_config(name)
    assert cfg["name"] == name
    assert cfg["seq_len"] == 11 and cfg["imu_per_frame"] == 10
    # tiny's rotation DTA covers +-0.2 s on top of the KITTI IMU's own ~6-sample lag
    half = 30 if name == "tiny" else 25
    assert (cfg["offset_min"], cfg["offset_max"]) == (-half, half)
    assert n_candidates(cfg) == 2 * half + 1 and zero_shift_index(cfg) == half
    assert cfg["loss"]["rpmg_tau"] == 0.25 and cfg["loss"]["rpmg_lambda"] == 0.01
    assert config_from_json(config_to_json(cfg)) == cfg


def test_paper_config_values() -> None:
    cfg = load_config("paper")
    assert (cfg["image_height"], cfg["image_width"]) == (256, 512)
    assert cfg["visual"]["channels"] == [64, 128, 256, 256, 512, 512, 512, 512, 1024]
    assert cfg["visual"]["feature_dim"] == 512 and cfg["inertial"]["feature_dim"] == 256
    assert cfg["inertial"]["channels"] == [64, 128, 256]
    assert cfg["gnss"]["feature_dim"] == 128 and cfg["bcf"]["fused_dim"] == 512
    t = cfg["train"]
    assert (t["lr"], t["epochs"], t["batch_size"], t["restart_period"]) == (1e-4, 200, 128, 25)
    assert visual_feature_map_size(256, 512) == (4, 8)


def test_load_config_from_path(tmp_path) -> None:
    cfg = load_config("tiny")
    cfg2 = copy_config(cfg, name="custom", **{"dta.tau": 0.5})
    path = tmp_path / "custom.json"
    path.write_text(config_to_json(cfg2, indent=2))
    loaded = load_config(path)
    assert loaded["name"] == "custom" and loaded["dta"]["tau"] == 0.5
    assert load_config(str(path)) == loaded


def test_config_validation_errors(tmp_path) -> None:
    cfg = load_config("tiny")
    bad = json.loads(config_to_json(cfg))
    del bad["dta"]["tau"]
    with pytest.raises(ConfigError, match="dta.tau"):
        validate_config(bad)
    with pytest.raises(ConfigError, match="modalities"):
        copy_config(cfg, modalities="VG")
    with pytest.raises(ConfigError, match="visual.channels"):
        copy_config(cfg, **{"visual.channels": [8, 16]})
    with pytest.raises(ConfigError, match="use_dta"):
        copy_config(cfg, use_dta=1)
    with pytest.raises(ConfigError, match="divisible"):
        copy_config(cfg, **{"bcf.heads": 3})
    with pytest.raises(ConfigError, match="no config named"):
        load_config("nonexistent")


# --- shapes ------------------------------------------------------------------------------

@pytest.mark.parametrize("train", [False, True])
def test_tiny_output_shapes(tiny: dict, train: bool) -> None:
    model = DAPPose(tiny).train(train)
    x = make_inputs(tiny, batch=2)
    out = model(**x, return_intermediates=True)
    j = n_candidates(tiny)
    assert out["pose"].shape == (2, 10, 6)
    for k in ("sim_v", "sim_g"):
        assert out[k].shape == (2, 10, j) and out[k].dtype == torch.float32
        assert out[k].abs().max() <= 1.0 + 1e-5  # cosine
    for k in ("shift_v", "shift_g"):
        assert out[k].shape == (2, 10) and out[k].dtype == torch.int64
    assert out["visual"].shape == (2, 10, tiny["visual"]["feature_dim"])
    assert out["inertial"].shape == (2, 10, j, tiny["inertial"]["feature_dim"])
    assert out["gnss"].shape == (2, 10, tiny["gnss"]["feature_dim"])
    assert out["align_v"].shape == out["align_g"].shape == (2, 10, tiny["inertial"]["feature_dim"])
    assert out["fused"].shape == (2, 10, tiny["bcf"]["fused_dim"])
    assert all(torch.isfinite(v.float()).all() for v in out.values())


def test_vi_variant(tiny: dict) -> None:
    cfg = copy_config(tiny, modalities="VI")
    model = eval_model(cfg)
    names = model.state_dict().keys()
    assert not any(k.startswith(("gnss.", "dta_g.")) for k in names)
    assert model.bcf.proj_g.in_features == cfg["visual"]["feature_dim"]
    x = make_inputs(cfg)
    out = model(x["images"], x["imu"], None, x["imu_valid"], return_intermediates=True)
    assert set(out) == {"pose", "sim_v", "shift_v", "visual", "inertial", "align_v", "fused", "prior"}
    assert out["pose"].shape == (2, 10, 6)
    # the gnss argument is ignored
    out2 = model(x["images"], x["imu"], x["gnss"], x["imu_valid"])
    torch.testing.assert_close(out["pose"], out2["pose"], rtol=0, atol=0)


@pytest.mark.parametrize("modalities", ["VIG", "VI"])
def test_use_dta_off(tiny: dict, modalities: str) -> None:
    cfg = copy_config(tiny, use_dta=False, modalities=modalities)
    model = eval_model(cfg)
    assert not any(k.startswith(("dta_v.", "dta_g.")) for k in model.state_dict())
    x = make_inputs(cfg)
    out = model(**x, return_intermediates=True)
    if modalities == "VIG":
        assert set(out) == {"pose", "visual", "inertial", "gnss", "align_v", "align_g", "fused", "prior"}
        torch.testing.assert_close(out["align_g"], out["align_v"], rtol=0, atol=0)
    else:
        assert set(out) == {"pose", "visual", "inertial", "align_v", "fused", "prior"}
    assert out["pose"].shape == (2, 10, 6)
    assert out["inertial"].shape[2] == 1
    # Both branches use the shift-0 candidate, and J = 1 input (just that window) is the same.
    i0 = zero_shift_index(cfg)
    ref = model.encode_inertial(x["imu"][:, :, i0:i0 + 1])[:, :, 0]
    torch.testing.assert_close(out["align_v"], ref)
    out1 = model(x["images"], x["imu"][:, :, i0:i0 + 1], x["gnss"])
    torch.testing.assert_close(out1["pose"], out["pose"], rtol=0, atol=0)
    model.train()
    assert model(**x)["pose"].shape == (2, 10, 6)


def test_bad_shapes_raise(tiny: dict) -> None:
    model = DAPPose(tiny).eval()
    x = make_inputs(tiny)
    with pytest.raises(ValueError):
        model(x["images"][..., :32, :], x["imu"], x["gnss"])
    with pytest.raises(ValueError):
        model(x["images"], x["imu"][:, :5], x["gnss"])
    with pytest.raises(ValueError):
        model(x["images"], x["imu"], x["gnss"], x["imu_valid"][..., :10])
    with pytest.raises(ValueError):
        model(x["images"], x["imu"], None)


# --- DTA selection -----------------------------------------------------------------------

def test_eval_shifts_are_argmax_of_masked_sims(tiny: dict) -> None:
    model = eval_model(tiny)
    x = make_inputs(tiny, batch=3, valid_frac=0.5)
    with torch.no_grad():
        out = model(**x, return_intermediates=True)
    valid = x["imu_valid"]
    j = n_candidates(tiny)
    for branch in ("v", "g"):
        sim, shift = out[f"sim_{branch}"], out[f"shift_{branch}"]
        assert shift.min() >= 0 and shift.max() < j
        expected = sim.masked_fill(~valid, float("-inf")).argmax(-1)
        assert torch.equal(shift, expected)
        # never an invalid candidate
        assert valid.gather(-1, shift.unsqueeze(-1)).all()
        # the aligned feature is exactly the selected candidate's feature
        picked = out["inertial"].gather(2, shift[..., None, None].expand(-1, -1, 1, out["inertial"].shape[-1]))
        torch.testing.assert_close(out[f"align_{branch}"], picked.squeeze(2), rtol=0, atol=0)


def test_invalid_candidates_never_selected_even_if_best(tiny: dict) -> None:
    """Make an invalid candidate the most similar one: it still must not be chosen."""
    dta = DeepTemporalAlignment(8, 8, tiny).eval()
    b, n, j = 2, 3, 51
    sim = torch.rand(b, n, j) * 0.5
    valid = torch.rand(b, n, j) < 0.5
    valid[..., 25] = True
    best_invalid = (~valid).float().argmax(-1)  # some invalid index (or 0 if row all valid)
    sim.scatter_(-1, best_invalid.unsqueeze(-1), 1.0)
    refs = torch.randn(b, n, j, 8)
    for mode in ("hard", "softmax", "gumbel"):
        al = dta.select(sim, refs, valid, mode)
        assert valid.gather(-1, al.shift.unsqueeze(-1)).all()
    # soft modes put exactly zero weight on invalid candidates: their refs do not matter
    refs2 = refs.clone()
    refs2[~valid] = 1e3
    for mode in ("hard", "softmax"):
        a1 = dta.select(sim, refs, valid, mode).aligned
        a2 = dta.select(sim, refs2, valid, mode).aligned
        torch.testing.assert_close(a1, a2, rtol=0, atol=0)


def test_invalid_candidate_contents_do_not_matter(tiny: dict) -> None:
    """Eval mode: invalid windows are masked out of the decoder memory and the argmax."""
    model = eval_model(tiny)
    x = make_inputs(tiny, valid_frac=0.6, seed=3)
    y = dict(x)
    y["imu"] = x["imu"].clone()
    y["imu"][~x["imu_valid"]] = torch.randn_like(y["imu"][~x["imu_valid"]]) * 10
    with torch.no_grad():
        a, b = model(**x), model(**y)
    for k in ("pose", "shift_v", "shift_g"):
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-5)
    valid = x["imu_valid"]
    for k in ("sim_v", "sim_g"):
        torch.testing.assert_close(a[k][valid], b[k][valid], rtol=1e-5, atol=1e-5)


def test_argmax_tie_goes_to_lowest_index(tiny: dict) -> None:
    # torch.argmax itself (documented: first maximal value)
    t = torch.tensor([[0.1, 0.7, 0.3, 0.7, 0.7], [0.5, 0.5, 0.5, 0.5, 0.5]])
    assert torch.argmax(t, dim=-1).tolist() == [1, 0]
    dta = DeepTemporalAlignment(4, 4, tiny).eval()
    sim = torch.zeros(1, 3, 51)
    sim[0, 0, [7, 30, 40]] = 0.9
    sim[0, 1, :] = 0.25  # all tied -> 0
    sim[0, 2, [3, 10]] = 0.5
    valid = torch.ones(1, 3, 51, dtype=torch.bool)
    valid[0, 2, 3] = False  # tie broken by validity -> 10
    refs = torch.randn(1, 3, 51, 4)
    al = dta.select(sim, refs, valid, "hard")
    assert al.shift.tolist() == [[7, 0, 10]]
    torch.testing.assert_close(al.aligned[0, 0], refs[0, 0, 7], rtol=0, atol=0)
    # an all-invalid row (never produced by the data) behaves as all-valid, no NaN
    valid[0, 1] = False
    al = dta.select(sim, refs, valid, "softmax")
    assert torch.isfinite(al.aligned).all() and al.shift[0, 1] == 0


def test_soft_modes(tiny: dict) -> None:
    model = eval_model(tiny)
    x = make_inputs(tiny)
    with torch.no_grad():
        s1 = model(**x, align_mode="softmax")["pose"]
        s2 = model(**x, align_mode="softmax")["pose"]
        hard = model(**x)["pose"]
        g1 = model(**x, align_mode="gumbel")["pose"]
    torch.testing.assert_close(s1, s2, rtol=0, atol=0)  # deterministic
    assert not torch.allclose(s1, hard)
    assert not torch.allclose(g1, s1)
    with pytest.raises(ValueError):
        model(**x, align_mode="nope")


# --- causality ---------------------------------------------------------------------------

@pytest.mark.parametrize("modalities", ["VIG", "VI"])
def test_causality(tiny: dict, modalities: str) -> None:
    """Pair k's outputs depend on frames <= k+1, imu/gnss of pairs <= k only (eval mode)."""
    cfg = copy_config(tiny, modalities=modalities)
    model = eval_model(cfg)
    x = make_inputs(cfg, valid_frac=0.7)
    k = 4
    y = {key: v.clone() for key, v in x.items()}
    y["images"][:, k + 2:] = torch.rand_like(y["images"][:, k + 2:])
    y["imu"][:, k + 1:] = torch.randn_like(y["imu"][:, k + 1:])
    y["gnss"][:, k + 1:] = torch.randn_like(y["gnss"][:, k + 1:]) * 5
    y["imu_valid"][:, k + 1:] = True
    with torch.no_grad():
        a = model(**x, return_intermediates=True)
        b = model(**y, return_intermediates=True)
    for key in a:
        torch.testing.assert_close(a[key][:, :k + 1], b[key][:, :k + 1], rtol=1e-5, atol=1e-5, msg=key)
    # and the future really changed (the test is not vacuous)
    assert not torch.allclose(a["pose"][:, k + 1:], b["pose"][:, k + 1:])


# --- gradients ---------------------------------------------------------------------------

def test_training_gradients_reach_every_module(tiny: dict) -> None:
    # every output channel counts, and a live head (the trainer starts it at zero, which
    # would stop every gradient upstream of it at the first step)
    model = DAPPose(copy_config(tiny, **{"prior.residual_scale": [1.0] * 6})).train()
    model.decoder.head.reset_parameters()
    x = make_inputs(tiny, valid_frac=0.8)
    out = model(**x)
    loss = out["pose"].square().mean() + out["sim_v"].mean() + out["sim_g"].mean()
    loss.backward()
    missing, zero = [], []
    for name, p in model.named_parameters():
        if p.grad is None:
            missing.append(name)
        elif not torch.isfinite(p.grad).all():
            raise AssertionError(f"non-finite gradient in {name}")
        elif p.grad.abs().max() == 0:
            zero.append(name)
    assert not missing, missing
    assert not zero, zero


def test_gumbel_gradient_reaches_dta_through_pose(tiny: dict) -> None:
    """The soft selection makes the pose loss alone train the DTA scoring."""
    model = DAPPose(tiny).train()
    model.decoder.head.reset_parameters()  # live residual (the trainer starts it at zero)
    out = model(**make_inputs(tiny))
    out["pose"].square().mean().backward()
    for branch in ("dta_v", "dta_g"):
        grad = getattr(model, branch).target_proj.weight.grad
        assert grad is not None and grad.abs().max() > 0


# --- weights / names ---------------------------------------------------------------------

def test_state_dict_names(tiny: dict) -> None:
    model = DAPPose(tiny)
    names = list(model.state_dict().keys())
    assert names == list(DAPPose(tiny).eval().state_dict().keys())  # stable, mode independent
    assert all(n.split(".")[0] in {"visual", "inertial", "gnss", "dta_v", "dta_g", "bcf", "decoder"} for n in names)
    assert not any("nested" in n or n.endswith(".pe") or "mask" in n for n in names)
    expected = [
        "visual.conv1.conv.weight", "visual.conv1.bn.weight", "visual.conv1.bn.bias",
        "visual.conv1.bn.running_mean", "visual.conv1.bn.running_var", "visual.conv1.bn.num_batches_tracked",
        "visual.conv3_1.conv.weight", "visual.conv6.bn.running_var", "visual.fc.weight", "visual.fc.bias",
        "inertial.block1.conv.weight", "inertial.block1.conv.bias", "inertial.block3.bn.running_mean",
        "inertial.fc.weight", "inertial.imu_mean", "inertial.imu_std",
        "gnss.input_proj.weight", "gnss.encoder.layers.0.self_attn.in_proj_weight",
        "gnss.encoder.layers.0.self_attn.out_proj.weight", "gnss.encoder.layers.0.linear1.weight",
        "gnss.encoder.layers.0.norm2.bias",
        "dta_v.target_proj.weight", "dta_v.ref_proj.weight", "dta_v.decoder.layers.0.self_attn.in_proj_weight",
        "dta_v.decoder.layers.0.multihead_attn.in_proj_weight", "dta_v.decoder.layers.0.norm3.weight",
        "dta_g.target_proj.weight",
        "bcf.proj_v.weight", "bcf.proj_i_v.weight", "bcf.proj_i_g.weight", "bcf.proj_g.weight",
        "bcf.self_v.self_attn.in_proj_weight", "bcf.self_i_v.linear2.weight", "bcf.self_i_g.norm1.weight",
        "bcf.self_g.norm2.bias", "bcf.cross_vi.in_proj_weight", "bcf.cross_vi.out_proj.weight",
        "bcf.mlp_vi.fc1.weight", "bcf.mlp_vi.fc2.bias", "bcf.norm_vi.weight", "bcf.cross_gi.in_proj_bias",
        "bcf.mlp_gi.fc1.weight", "bcf.norm_gi.bias", "bcf.cross_giv.in_proj_weight", "bcf.cross_vig.out_proj.bias",
        "bcf.mlp_fuse.fc1.weight", "bcf.mlp_fuse.fc2.weight", "bcf.norm_fuse.weight",
        "decoder.conv1.weight", "decoder.conv2.bias", "decoder.head.weight",
    ]
    missing = [n for n in expected if n not in names]
    assert not missing, missing
    assert not any(n.startswith("visual.conv1.conv.bias") for n in names)  # conv before BN: no bias
    # same structure for every config (only shapes and the number of transformer layers differ)
    import re
    def structure(ns: list[str]) -> set[str]:
        return {re.sub(r"\.layers\.\d+\.", ".layers.*.", n) for n in ns}
    # (tiny also normalises the IMU: paper.json is the paper's network as published)
    assert structure(list(DAPPose(load_config("paper")).state_dict().keys())) == \
        structure(names) - {"inertial.imu_mean", "inertial.imu_std"}
    assert list(DAPPose(load_config("small")).state_dict().keys()) == list(DAPPose(load_config("paper")).state_dict().keys())
    # load back strictly
    DAPPose(tiny).load_state_dict(model.state_dict(), strict=True)


def test_position_encoding_is_not_persistent(tiny: dict) -> None:
    model = DAPPose(tiny)
    assert "gnss.pe" not in model.state_dict()
    pe = model.gnss.pe
    d = tiny["gnss"]["feature_dim"]
    n, i = 3, 2
    torch.testing.assert_close(pe[n, 2 * i], torch.tensor(float(torch.sin(torch.tensor(n / 10000 ** (2 * i / d))))))
    torch.testing.assert_close(pe[n, 2 * i + 1], torch.tensor(float(torch.cos(torch.tensor(n / 10000 ** (2 * i / d))))))
    torch.testing.assert_close(pe[:5], sinusoidal_position_encoding(5, d))


def test_stages_compose_to_forward(tiny: dict) -> None:
    model = eval_model(tiny)
    x = make_inputs(tiny, valid_frac=0.7)
    with torch.no_grad():
        out = model(**x, return_intermediates=True)
        f_v = model.encode_visual(x["images"])
        pairs = torch.cat([x["images"][:, :-1], x["images"][:, 1:]], dim=2)
        torch.testing.assert_close(model.encode_visual_pairs(pairs), f_v, rtol=0, atol=0)
        f_i = model.encode_inertial(x["imu"])
        f_g = model.encode_gnss(x["gnss"])
        al = model.align(f_v, f_i, f_g, x["imu_valid"])
        fused = model.fuse(f_v, al["align_v"], al["align_g"], f_g)
        pose = model.decode(fused)
        pose = pose + model.prior_pose(x["imu"], model.default_pair_dt(*pose.shape[:2]), al["weights_v"], x["gnss"])
    for key, val in (("visual", f_v), ("inertial", f_i), ("gnss", f_g), ("fused", fused), ("pose", pose),
                     ("sim_v", al["sim_v"]), ("shift_g", al["shift_g"])):
        torch.testing.assert_close(out[key], val, rtol=0, atol=0, msg=key)


# --- the rotation-scored DTA (models/tiny.json) ------------------------------------------

def test_rotation_dta_scores_and_stream_context(rot_tiny: dict) -> None:
    from dap.model.dta import ROTATION_HEAD_SCALE, stream_context
    from dap.model.motion_prior import candidate_rotvecs

    model = eval_model(rot_tiny)
    assert model.dta_score == "rotation" and not hasattr(model, "dta_g") and not model.has_dta_g
    assert not any(k.startswith("dta_g.") or "target_proj" in k for k in model.state_dict())
    x = make_inputs(rot_tiny, batch=2, valid_frac=0.6)
    x["imu"][..., 3:] *= 0.3  # gyro rates of a vehicle
    pair_dt = torch.full((2, 10), 0.0965)
    with torch.no_grad():
        out = model(**x, pair_dt=pair_dt, return_intermediates=True)
    assert set(out) >= {"visual_rotation", "sim_v", "shift_v", "align_g"} and "sim_g" not in out
    # each candidate scores -|100 (its integrated gyro - the visual rotation)|^2 ...
    g = candidate_rotvecs(x["imu"], pair_dt)
    v = out["visual_rotation"].double()
    raw = -(ROTATION_HEAD_SCALE * (g - v[:, :, None])).square().sum(-1)
    # ... and the selection sees their decayed running mean over the stream (the window)
    valid = x["imu_valid"]
    gamma = 1 - 1 / rot_tiny["dta"]["memory_pairs"]
    ok = valid.double()
    for k in range(10):
        w = gamma ** torch.arange(k, -1, -1, dtype=torch.float64)  # weight of pairs 0..k
        count = (w[None, :, None] * ok[:, :k + 1]).sum(1)
        want = (w[None, :, None] * raw[:, :k + 1] * ok[:, :k + 1]).sum(1) / count.clamp(min=1e-300)
        want = torch.where(count > 0, want, torch.zeros_like(want))  # never valid yet: 0
        torch.testing.assert_close(out["sim_v"][:, k].double(), want, rtol=1e-6, atol=1e-4)
    assert torch.equal(out["shift_v"], out["sim_v"].masked_fill(~valid, float("-inf")).argmax(-1))
    torch.testing.assert_close(out["align_g"], out["align_v"], rtol=0, atol=0)
    # the prior's rotation is the selected candidate's gyro
    sel = g.gather(2, out["shift_v"][..., None, None].expand(-1, -1, 1, 3))[:, :, 0]
    from dap import geometry
    euler = geometry.matrix_to_euler(geometry.so3_exp(sel).to(torch.float32))
    torch.testing.assert_close(out["prior"][..., :3], euler, rtol=0, atol=1e-6)
    # a stream continued from a state equals the stream over the whole sequence
    sim = torch.randn(1, 25, 5, dtype=torch.float32)
    mask = torch.rand(1, 25, 5) < 0.8
    whole, _ = stream_context(sim, mask, 7)
    first, state = stream_context(sim[:, :12], mask[:, :12], 7)
    rest, _ = stream_context(sim[:, 12:], mask[:, 12:], 7, state)
    torch.testing.assert_close(torch.cat([first, rest], 1), whole, rtol=0, atol=0)


def test_rotation_dta_learns_from_its_target(rot_tiny: dict) -> None:
    """The head's own loss (and, through the soft selection, the pose loss) trains it."""
    from dap.losses import total_loss

    model = DAPPose(rot_tiny).train()
    x = make_inputs(rot_tiny)
    out = model(**x)
    batch = {"rel_trans": torch.zeros(2, 10, 3), "rel_rot": torch.eye(3).expand(2, 10, 3, 3),
             "shift_index": torch.zeros(2, 10, dtype=torch.int64), "imu_valid": x["imu_valid"]}
    loss, parts = total_loss(out, batch, rot_tiny["loss"])
    assert parts["visual_rotation"] > 0 and parts["align"] == 0  # no triplet on squared errors
    loss.backward()
    assert model.dta_v.rotation_head[0].weight.grad.abs().max() > 0
    assert model.visual.conv1.conv.weight.grad.abs().max() > 0


def test_parameter_counts() -> None:
    counts = {name: count_parameters(DAPPose(load_config(name))) for name in CONFIG_NAMES}
    assert counts["tiny"] < 1_000_000 < counts["small"] < 10_000_000 < counts["paper"] < 60_000_000
    assert count_parameters(DAPPose(load_config("tiny")), trainable_only=True) == counts["tiny"]


def test_paper_forward_backward_batch1() -> None:
    """Shape test of the full-size model (batch 1, a full window; a few seconds on CPU)."""
    cfg = load_config("paper")
    torch.manual_seed(0)
    model = DAPPose(cfg).train()
    x = make_inputs(cfg, batch=1)
    # BatchNorm in training mode needs > 1 value per channel: the 10 pairs of one window
    # give that for the visual encoder (conv6 is 4 x 8 per pair anyway).
    out = model(**x)
    assert out["pose"].shape == (1, 10, 6)
    assert out["sim_v"].shape == out["sim_g"].shape == (1, 10, 51)
    (out["pose"].sum() + out["sim_v"].sum() + out["sim_g"].sum()).backward()
    assert model.visual.conv1.conv.weight.grad is not None
    assert model.decoder.head.weight.grad is not None
