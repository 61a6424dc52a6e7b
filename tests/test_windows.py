"""Training windows (docs/CONVENTIONS.md, "A training window")."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from dap import geometry
from dap.data.kitti import gnss_enu, load_image, load_sequence
from dap.data.windows import (
    WindowDataset,
    eval_window_starts,
    split_frame_range,
    train_val_split,
    window_starts,
)

FRAMES, H, W = 40, 16, 24
S, N, R = 11, 10, 10
OMIN, OMAX = -25, 25
J = OMAX - OMIN + 1


@pytest.fixture
def seq(kitti_factory):
    root = kitti_factory("00", frames=FRAMES, height=H, width=W, gnss_outages=(4, 30))
    return load_sequence(root, "00")


def make(seq, **kwargs) -> WindowDataset:
    return WindowDataset([seq], height=H, width=W, **kwargs)


def true_window(seq, f: int, k: int, start: int) -> np.ndarray:
    """True IMU samples 10(f+k)+start .. 10(f+k)+start+10 (rows must exist)."""
    first = 10 * (f + k) + start
    return seq.imu[first : first + R + 1].astype(np.float32)


def Rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def Ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def Rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# -- item layout ----------------------------------------------------------------------------


def test_item_keys_shapes_dtypes(seq):
    item = make(seq, delay=3)[5]
    expected = {
        "images": (torch.float32, (S, 3, H, W)),
        "imu": (torch.float32, (N, J, R + 1, 6)),
        "imu_valid": (torch.bool, (N, J)),
        "gnss": (torch.float32, (N, 4)),
        "gnss_valid": (torch.bool, (N,)),
        "rel_euler": (torch.float32, (N, 3)),
        "rel_trans": (torch.float32, (N, 3)),
        "rel_rot": (torch.float32, (N, 3, 3)),
        "pair_dt": (torch.float32, (N,)),
        "gnss_cam": (torch.float32, (N, 3)),
        "gnss_cam_log_var": (torch.float32, (N,)),
        "correction_start": (torch.float32, (3,)),
        "shift_index": (torch.int64, (N,)),
        "delay": (torch.int64, ()),
        "frame_index": (torch.int64, ()),
    }
    assert set(item) == set(expected) | {"sequence"}
    for key, (dtype, shape) in expected.items():
        assert item[key].dtype == dtype and tuple(item[key].shape) == shape, key
    assert item["sequence"] == "00"
    assert int(item["delay"]) == 3 and int(item["frame_index"]) == 5
    assert torch.all(item["shift_index"] == 3 - OMIN)


def test_custom_sizes(kitti_factory):
    root = kitti_factory("01", frames=20, height=H, width=W)
    ds = WindowDataset(root=root, names=["01"], seq_len=6, offset_min=-3, offset_max=5, height=8, width=12)
    item = ds[0]
    assert item["imu"].shape == (5, 9, 11, 6) and item["images"].shape == (6, 3, 8, 12)
    assert len(ds) == 20 - 6 + 1


def test_images_match_loader(seq):
    ds = make(seq)
    item = ds[7]
    expected = np.stack([load_image(seq.image_paths[i], H, W) for i in range(7, 7 + S)])
    expected = torch.from_numpy(expected).permute(0, 3, 1, 2).float().div(255)  # to_tensor
    assert torch.equal(item["images"], expected)
    assert 0.0 <= item["images"].min() and item["images"].max() <= 1.0
    uncached = make(seq, cache_images=False)[7]
    assert torch.equal(uncached["images"], item["images"])
    assert torch.equal(ds[7]["images"], item["images"])  # served from the cache


def test_images_resized(kitti_factory):
    root = kitti_factory("02", frames=12, height=32, width=48)
    seq = load_sequence(root, "02")
    item = WindowDataset([seq], height=16, width=24)[0]
    assert item["images"].shape == (S, 3, 16, 24)


# -- ground truth ---------------------------------------------------------------------------


def test_euler_matches_design_formulas(seq):
    item = make(seq)[3]
    for k in range(N):
        rx, ry, rz = item["rel_euler"][k].double().tolist()
        np.testing.assert_allclose(Rz(rz) @ Ry(ry) @ Rx(rx), item["rel_rot"][k].double(), atol=1e-6)
    rng = np.random.default_rng(1)
    for _ in range(20):
        angles = rng.uniform([-math.pi, -1.5, -math.pi], [math.pi, 1.5, math.pi])
        rot = Rz(angles[2]) @ Ry(angles[1]) @ Rx(angles[0])
        np.testing.assert_allclose(geometry.matrix_to_euler(rot), angles, atol=1e-9)
        np.testing.assert_allclose(geometry.euler_to_matrix(angles), rot, atol=1e-12)


def test_relative_poses_compose_back(seq):
    ds = make(seq)
    for index in (0, 13, len(ds) - 1):
        item = ds[index]
        f = int(item["frame_index"])
        rel = geometry.make_pose(item["rel_rot"].double().numpy(), item["rel_trans"].double().numpy())
        composed = geometry.compose_poses(rel)
        expected = geometry.invert_pose(seq.poses[f]) @ seq.poses[f : f + S]
        np.testing.assert_allclose(composed, expected, atol=1e-5)
        from_euler = geometry.euler_trans_to_pose(item["rel_euler"].double().numpy(), item["rel_trans"].double().numpy())
        np.testing.assert_allclose(from_euler, rel, atol=1e-5)


# -- candidates and delay -------------------------------------------------------------------


@pytest.mark.parametrize("d", [0, 7, -13, 25, -25])
def test_positive_candidate_is_undelayed_window(seq, d):
    ds = make(seq, delay=d)
    for index in range(len(ds)):  # every window, including both ends
        item = ds[index]
        f = int(item["frame_index"])
        p = d - OMIN
        assert torch.all(item["shift_index"] == p) and int(item["delay"]) == d
        assert bool(item["imu_valid"][:, p].all())
        for k in range(N):
            assert np.array_equal(item["imu"][k, p].numpy(), true_window(seq, f, k, 0))


@pytest.mark.parametrize("d", [0, 9, -18])
def test_candidates_follow_delay_model(seq, d):
    ds = make(seq, delay=d)
    L = seq.imu.shape[0]
    for index in (0, 1, 12, len(ds) - 2, len(ds) - 1):
        item = ds[index]
        f = int(item["frame_index"])
        for k in range(N):
            for i, j in enumerate(range(OMIN, OMAX + 1)):
                first_true = 10 * (f + k) + j - d  # true sample under stamp 10(f+k)+j
                valid = first_true >= 0 and first_true + R <= L - 1
                assert bool(item["imu_valid"][k, i]) == valid, (index, k, j)
                rows = np.clip(np.arange(first_true, first_true + R + 1), 0, L - 1)
                assert np.array_equal(item["imu"][k, i].numpy(), seq.imu[rows].astype(np.float32))
    assert torch.isfinite(item["imu"]).all()


def test_first_window_negative_shifts_clamp_to_start(seq):
    item = make(seq)[0]
    assert int(item["frame_index"]) == 0
    valid = item["imu_valid"].numpy()
    # pair k, shift j valid iff 10k + j >= 0 (and the far end stays far from the sequence end)
    expected = np.array([[10 * k + j >= 0 for j in range(OMIN, OMAX + 1)] for k in range(N)])
    assert np.array_equal(valid, expected)
    imu = item["imu"].numpy()
    assert np.isfinite(imu).all()
    start = seq.imu[0].astype(np.float32)
    end = seq.imu[-1].astype(np.float32)
    # j = -25 of pair 0 reaches stamps -25..-15: every row is the clamped first sample
    assert np.array_equal(imu[0, 0], np.tile(start, (R + 1, 1)))
    assert not np.any(np.all(imu[0, 0] == end, axis=1))  # nothing wrapped from the other end
    # j = -5 of pair 0: 5 rows clamped to sample 0, then samples 1..5
    i = -5 - OMIN
    assert np.array_equal(imu[0, i, :6], np.tile(start, (6, 1)))
    assert np.array_equal(imu[0, i, 6:], seq.imu[1:6].astype(np.float32))


def test_last_window_positive_shifts_clamp_to_end(seq):
    ds = make(seq)
    item = ds[len(ds) - 1]
    f = int(item["frame_index"])
    assert f == FRAMES - S
    L = seq.imu.shape[0]
    valid = item["imu_valid"].numpy()
    expected = np.array([[10 * (f + k) + j + R <= L - 1 for j in range(OMIN, OMAX + 1)] for k in range(N)])
    assert np.array_equal(valid, expected)
    assert valid[N - 1].sum() == 1 - OMIN  # last pair: only j <= 0 fit
    imu = item["imu"].numpy()
    assert np.isfinite(imu).all()
    end = seq.imu[-1].astype(np.float32)
    start = seq.imu[0].astype(np.float32)
    assert np.array_equal(imu[N - 1, J - 1], np.tile(end, (R + 1, 1)))
    assert not np.any(np.all(imu[N - 1, J - 1] == start, axis=1))
    # j = +4 of the last pair: samples L-7..L-1, then 4 copies of the last one
    i = 4 - OMIN
    assert np.array_equal(imu[N - 1, i, :7], seq.imu[L - 7 :].astype(np.float32))
    assert np.array_equal(imu[N - 1, i, 7:], np.tile(end, (4, 1)))


def test_random_delay_deterministic_and_covering(seq):
    ds = make(seq, random_delay=True, seed=5)
    other = make(seq, random_delay=True, seed=5)
    draws = [ds.delay_for(i) for i in range(2000)]
    assert draws == [other.delay_for(i) for i in range(2000)]
    assert set(draws) == set(range(OMIN, OMAX + 1))
    ds.set_epoch(1)
    epoch1 = [ds.delay_for(i) for i in range(2000)]
    assert epoch1 != draws
    ds.set_epoch(0)
    assert [ds.delay_for(i) for i in range(2000)] == draws
    seed6 = make(seq, random_delay=True, seed=6)
    assert [seed6.delay_for(i) for i in range(50)] != draws[:50]
    for index in (0, 9, len(ds) - 1):
        item = ds[index]
        d = int(item["delay"])
        assert d == draws[index] and torch.all(item["shift_index"] == d - OMIN)
        f = int(item["frame_index"])
        for k in range(N):
            assert np.array_equal(item["imu"][k, d - OMIN].numpy(), true_window(seq, f, k, 0))
        again = ds[index]
        assert torch.equal(again["imu"], item["imu"])


# -- GNSS -----------------------------------------------------------------------------------


def test_gnss_pairs_and_outages(seq):
    ds = make(seq)
    enu = gnss_enu(seq)
    item = ds[0]  # pairs 0..9; frame 4 is an outage -> pairs 3 and 4 invalid
    valid = item["gnss_valid"].numpy()
    assert np.array_equal(valid, [k not in (3, 4) for k in range(N)])
    gnss = item["gnss"].numpy()
    assert np.all(gnss[~valid] == 0)
    delta = enu[1:S] - enu[: S - 1]
    np.testing.assert_allclose(gnss[valid, :3], delta[valid], atol=1e-5)
    np.testing.assert_allclose(gnss[valid, 3], np.linalg.norm(delta[valid], axis=1), atol=1e-5)
    late = ds[25]["gnss_valid"].numpy()  # frames 25..35, outage at 30 -> pairs 4 and 5
    assert np.array_equal(late, [k not in (4, 5) for k in range(N)])


def test_no_gnss_file(kitti_factory):
    root = kitti_factory("07", frames=15, height=H, width=W, with_gnss=False)
    item = WindowDataset(root=root, names=["07"], height=H, width=W)[0]
    assert not item["gnss_valid"].any() and torch.all(item["gnss"] == 0)


# -- window sets, stride, split -------------------------------------------------------------


def test_stride_and_multiple_sequences(kitti_factory):
    root = kitti_factory("00", frames=30, height=H, width=W)
    kitti_factory("01", frames=16, height=H, width=W, seed=1)
    seqs = [load_sequence(root, "00"), load_sequence(root, "01")]
    ds = WindowDataset(seqs, height=H, width=W, stride=4)
    starts0 = list(range(0, 30 - S + 1, 4))
    starts1 = list(range(0, 16 - S + 1, 4))
    assert len(ds) == len(starts0) + len(starts1)
    got = [(ds[i]["sequence"], int(ds[i]["frame_index"])) for i in range(len(ds))]
    assert got == [("00", f) for f in starts0] + [("01", f) for f in starts1]
    assert ds.locate(-1) == (1, starts1[-1])
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_window_starts():
    assert window_starts(20, 11, 1).tolist() == list(range(10))
    assert window_starts(20, 11, 3).tolist() == [0, 3, 6, 9]
    assert window_starts(20, 11, 1, start=5, stop=18).tolist() == [5, 6, 7]
    assert window_starts(10, 11).tolist() == []
    starts = eval_window_starts(FRAMES)
    # first window gives pairs 0..9, each later window its last pair: every pair once
    pairs = list(range(N)) + [f + N - 1 for f in starts[1:]]
    assert pairs == list(range(FRAMES - 1))


def test_train_val_split_never_crosses(seq):
    assert split_frame_range(FRAMES, 0.25) == ((0, 30), (30, 40))
    assert split_frame_range(4541, 0.1) == ((0, 4086), (4086, 4541))
    # train_val_split keeps at least one window (seq_len frames) for validation
    (t0, cut), (v0, v1) = split_frame_range(FRAMES, 0.25, min_frames=S)
    assert (t0, cut, v0, v1) == (0, 29, 29, 40)
    train, val = train_val_split(seq, val_fraction=0.25, height=H, width=W)
    train_frames = [int(train[i]["frame_index"]) for i in range(len(train))]
    val_frames = [int(val[i]["frame_index"]) for i in range(len(val))]
    assert train_frames == list(range(0, cut - S + 1))
    assert val_frames == list(range(cut, FRAMES - S + 1))
    # candidates stay inside their side of the split: clamped at frame cut-1 / cut
    last_train = train[len(train) - 1]
    boundary = seq.imu[10 * (cut - 1)].astype(np.float32)
    assert not last_train["imu_valid"][N - 1, J - 1]
    assert np.array_equal(last_train["imu"][N - 1, J - 1].numpy(), np.tile(boundary, (R + 1, 1)))
    first_val = val[0]
    boundary = seq.imu[10 * cut].astype(np.float32)
    assert not first_val["imu_valid"][0, 0]
    assert np.array_equal(first_val["imu"][0, 0].numpy(), np.tile(boundary, (R + 1, 1)))
    # the positive candidate is still the true window
    for item in (last_train, first_val):
        f = int(item["frame_index"])
        assert np.array_equal(item["imu"][N - 1, -OMIN].numpy(), true_window(seq, f, N - 1, 0))


def test_frame_range_mapping(kitti_factory):
    root = kitti_factory("00", frames=30, height=H, width=W)
    kitti_factory("01", frames=25, height=H, width=W, seed=1)
    seqs = [load_sequence(root, "00"), load_sequence(root, "01")]
    ds = WindowDataset(seqs, height=H, width=W, frame_range={"00": (5, 20), "01": (10, None)})
    got = [(ds[i]["sequence"], int(ds[i]["frame_index"])) for i in range(len(ds))]
    assert got == [("00", f) for f in range(5, 10)] + [("01", f) for f in range(10, 15)]
    with pytest.raises(ValueError, match="no entry for sequence 01"):
        WindowDataset(seqs, height=H, width=W, frame_range={"00": (0, 20)})


def test_dataloader_collates(seq):
    batch = next(iter(DataLoader(make(seq, random_delay=True), batch_size=3)))
    assert batch["imu"].shape == (3, N, J, R + 1, 6) and batch["images"].shape == (3, S, 3, H, W)
    assert batch["delay"].shape == (3,) and batch["sequence"] == ["00"] * 3


# -- errors ---------------------------------------------------------------------------------


def test_invalid_arguments(seq, kitti_factory):
    with pytest.raises(ValueError, match="delay 26 outside"):
        make(seq, delay=26)
    with pytest.raises(ValueError, match="not both"):
        make(seq, delay=1, random_delay=True)
    with pytest.raises(ValueError, match="edge policy"):
        make(seq, edge="wrap")
    with pytest.raises(ValueError, match="frame range"):
        make(seq, frame_range=(10, 50))
    with pytest.raises(ValueError, match="no window"):
        make(seq, frame_range=(0, 8))
    root = kitti_factory("09", frames=15, height=H, width=W, with_imu=False)
    with pytest.raises(ValueError, match="09 has no IMU"):
        WindowDataset([load_sequence(root, "09", require_imu=False)], height=H, width=W)


def test_imu_lag_moves_the_target_and_the_random_delays(seq):
    """With the IMU's own lag L the true shift of an item is d + L: shift_index points
    there, and random delays are drawn so that d + L covers the candidate range."""
    ds = WindowDataset([seq], offset_min=-4, offset_max=4, random_delay=True, seed=3, imu_lag={seq.name: 2},
                       height=32, width=64)
    totals = []
    for i in range(len(ds)):
        item = ds[i]
        d = int(item["delay"])
        assert int(item["shift_index"][0]) == d + 2 + 4
        totals.append(d + 2)
    assert min(totals) >= -4 and max(totals) <= 4
    fixed = WindowDataset([seq], offset_min=-4, offset_max=4, delay=3, imu_lag=2, height=32, width=64)
    assert int(fixed[0]["shift_index"][0]) == 8  # 3 + 2 clamped to offset_max 4 -> index 8
