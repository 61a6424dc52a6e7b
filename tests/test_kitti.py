"""KITTI-layout loader: the real ground truth in ../shared/kitti and fabricated sequences."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.io import loadmat, savemat

from dap import geometry
from dap.data import kitti
from dap.data.kitti import KittiFormatError, gnss_enu, list_sequences, load_image, load_sequence
from conftest import SHARED_KITTI

# frames per sequence, from ../shared/kitti/README.md
REAL_FRAMES = {
    "00": 4541, "01": 1101, "02": 4661, "03": 801, "04": 271, "05": 2761,
    "06": 1101, "07": 1101, "08": 4071, "09": 1591, "10": 1201,
}


@pytest.fixture(scope="module")
def real_root() -> Path:
    if not (SHARED_KITTI / "poses").is_dir():
        pytest.skip(f"real KITTI ground truth: {SHARED_KITTI} not present (set DAP_KITTI_ROOT)")
    return SHARED_KITTI


# -- real data ------------------------------------------------------------------------------


def test_real_sequences_listed(real_root):
    assert list_sequences(real_root) == sorted(REAL_FRAMES)


@pytest.mark.parametrize("name", sorted(REAL_FRAMES))
def test_real_sequence_loads(real_root, name):
    seq = load_sequence(real_root, name, require_images=False, require_imu=name != "03")
    frames = REAL_FRAMES[name]
    assert seq.num_frames == frames
    assert seq.times.shape == (frames,) and seq.poses.shape == (frames, 4, 4)
    assert seq.image_paths == [] and seq.gnss_lla is None
    np.testing.assert_allclose(seq.poses[0], np.eye(4), atol=1e-6)  # world = camera 0 of frame 0
    if name == "03":
        assert seq.imu is None
    else:
        assert seq.imu.shape == ((frames - 1) * 10 + 1, 6) and seq.imu.dtype == np.float64
        # gravity included, body z up: az ~ +9.8 on average
        assert 9.0 < seq.imu[:, 2].mean() < 10.5


def test_real_03_requires_imu(real_root):
    with pytest.raises(KittiFormatError, match=r"imus/03\.mat: missing IMU file.*require_imu=False"):
        load_sequence(real_root, "03", require_images=False)


def test_real_images_required_by_default(real_root):
    with pytest.raises(KittiFormatError, match=r"04/image_2: missing image directory"):
        load_sequence(real_root, "04")


# -- fabricated sequence --------------------------------------------------------------------


def test_fabricated_sequence_loads(kitti_factory):
    root = kitti_factory("00", frames=25, height=24, width=40, gnss_outages=(3,))
    seq = load_sequence(root, "00")
    assert seq.name == "00" and seq.root == root and seq.num_frames == 25
    assert seq.imu.shape == (241, 6)
    assert seq.gnss_lla.shape == (25, 3)
    assert np.isnan(seq.gnss_lla[3]).all() and np.isfinite(np.delete(seq.gnss_lla, 3, 0)).all()
    assert [p.name for p in seq.image_paths] == [f"{i:06d}.png" for i in range(25)]
    assert list_sequences(root) == ["00"]
    # positions in the file round-trip through the KITTI pose rows
    np.testing.assert_allclose(seq.poses[0], np.eye(4), atol=1e-9)


def test_optional_parts_absent(kitti_factory):
    root = kitti_factory("05", frames=15, with_gnss=False, with_images=False, with_imu=False)
    seq = load_sequence(root, "05", require_images=False, require_imu=False)
    assert seq.imu is None and seq.gnss_lla is None and seq.image_paths == []
    assert gnss_enu(seq) is None


def test_load_image_rgb_and_resize(tmp_path):
    bgr = np.zeros((20, 30, 3), np.uint8)
    bgr[..., 0] = 200  # blue channel in OpenCV order
    bgr[:, :15, 2] = 50
    path = tmp_path / "img.png"
    cv2.imwrite(str(path), bgr)
    same = load_image(path, 20, 30)
    assert same.dtype == np.uint8 and same.shape == (20, 30, 3)
    assert np.array_equal(same, bgr[..., ::-1])
    small = load_image(path, 10, 12)
    expected = cv2.resize(bgr, (12, 10), interpolation=cv2.INTER_AREA)[..., ::-1]
    assert small.shape == (10, 12, 3) and np.array_equal(small, expected)


def test_load_image_unreadable(tmp_path):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(KittiFormatError, match=r"bad\.png: not a decodable image"):
        load_image(bad, 8, 8)
    with pytest.raises(KittiFormatError, match=r"missing\.png: cannot read image"):
        load_image(tmp_path / "missing.png", 8, 8)


def test_gnss_enu_outages_and_origin(kitti_factory):
    root = kitti_factory("00", frames=12, gnss_outages=(0, 4))
    seq = load_sequence(root, "00")
    enu = gnss_enu(seq)
    assert np.isnan(enu[[0, 4]]).all()
    np.testing.assert_array_equal(enu[1], 0.0)  # origin = first valid fix
    valid = np.isfinite(seq.gnss_lla).all(1)
    np.testing.assert_allclose(enu[valid], geometry.gnss_to_enu(seq.gnss_lla[valid]))
    # ~8 m/s at 10 Hz: consecutive fixes ~0.8 m apart
    steps = np.linalg.norm(np.diff(enu[5:], axis=0), axis=1)
    assert np.all((steps > 0.5) & (steps < 1.2))


# -- validation errors ----------------------------------------------------------------------


@pytest.fixture
def seq_root(kitti_factory) -> Path:
    return kitti_factory("00", frames=20, height=16, width=24)


def _rewrite_line(path: Path, line: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[line - 1] = text
    path.write_text("\n".join(lines) + "\n")


def test_truncated_poses(seq_root):
    path = kitti.poses_path(seq_root, "00")
    path.write_text("\n".join(path.read_text().splitlines()[:-1]) + "\n")
    with pytest.raises(KittiFormatError, match=r"poses/00\.txt: 19 poses but 20 frames in .*times\.txt"):
        load_sequence(seq_root, "00")


def test_pose_line_wrong_count(seq_root):
    path = kitti.poses_path(seq_root, "00")
    _rewrite_line(path, 3, " ".join(path.read_text().splitlines()[2].split()[:11]))
    with pytest.raises(KittiFormatError, match=r"poses/00\.txt:3: expected 12 numbers, found 11"):
        load_sequence(seq_root, "00")


def test_pose_non_finite(seq_root):
    path = kitti.poses_path(seq_root, "00")
    _rewrite_line(path, 7, "1 0 0 inf 0 1 0 0 0 0 1 0")
    with pytest.raises(KittiFormatError, match=r"poses/00\.txt:7: non-finite value"):
        load_sequence(seq_root, "00")


def test_pose_not_a_number(seq_root):
    path = kitti.poses_path(seq_root, "00")
    _rewrite_line(path, 2, "1 0 0 x 0 1 0 0 0 0 1 0")
    with pytest.raises(KittiFormatError, match=r"poses/00\.txt:2: not a number"):
        load_sequence(seq_root, "00")


def test_blank_line_inside_file(seq_root):
    path = kitti.times_path(seq_root, "00")
    _rewrite_line(path, 5, "")
    with pytest.raises(KittiFormatError, match=r"times\.txt:5: expected 1 numbers, found 0"):
        load_sequence(seq_root, "00")


def test_trailing_blank_lines_tolerated(seq_root):
    path = kitti.poses_path(seq_root, "00")
    path.write_text(path.read_text() + "\n\n")
    assert load_sequence(seq_root, "00").num_frames == 20


def test_imu_nan(seq_root):
    path = kitti.imu_path(seq_root, "00")
    imu = loadmat(str(path))["imu_data_interp"]
    imu[16, 3] = np.nan
    imu[40, 0] = np.nan
    savemat(path, {"imu_data_interp": imu})
    with pytest.raises(KittiFormatError, match=r"imus/00\.mat: non-finite IMU value nan at row 17 \(channel wx\)"):
        load_sequence(seq_root, "00")


def test_imu_wrong_rows(seq_root):
    path = kitti.imu_path(seq_root, "00")
    imu = loadmat(str(path))["imu_data_interp"]
    savemat(path, {"imu_data_interp": imu[:-3]})
    with pytest.raises(KittiFormatError, match=r"imus/00\.mat: 188 IMU rows, expected \(frames-1\)\*10\+1 = 191"):
        load_sequence(seq_root, "00")


def test_imu_wrong_columns(seq_root):
    path = kitti.imu_path(seq_root, "00")
    savemat(path, {"imu_data_interp": np.zeros((191, 7))})
    with pytest.raises(KittiFormatError, match=r"has shape \(191, 7\), expected \(M, 6\)"):
        load_sequence(seq_root, "00")


def test_imu_wrong_key(seq_root):
    path = kitti.imu_path(seq_root, "00")
    imu = loadmat(str(path))["imu_data_interp"]
    savemat(path, {"imu": imu, "other": np.zeros(2)})
    with pytest.raises(KittiFormatError, match=r"key 'imu_data_interp' not found; keys found: \['imu', 'other'\]"):
        load_sequence(seq_root, "00")


def test_imu_not_a_mat_file(seq_root):
    kitti.imu_path(seq_root, "00").write_bytes(b"garbage" * 20)
    with pytest.raises(KittiFormatError, match=r"imus/00\.mat: not a readable MATLAB file"):
        load_sequence(seq_root, "00")


def test_missing_image(seq_root):
    (kitti.image_dir(seq_root, "00") / "000005.png").unlink()
    with pytest.raises(KittiFormatError, match=r"000005\.png: missing image \(sequence has 20 frames\)"):
        load_sequence(seq_root, "00")


def test_extra_image(seq_root):
    shutil.copy(kitti.image_dir(seq_root, "00") / "000000.png", kitti.image_dir(seq_root, "00") / "000020.png")
    with pytest.raises(KittiFormatError, match=r"image_2: 21 images but 20 frames"):
        load_sequence(seq_root, "00")


def test_times_not_increasing(seq_root):
    path = kitti.times_path(seq_root, "00")
    times = np.loadtxt(path)
    _rewrite_line(path, 4, repr(float(times[2])))  # equal to line 3
    with pytest.raises(KittiFormatError, match=r"times\.txt:4: times must be strictly increasing"):
        load_sequence(seq_root, "00")


def test_times_nan(seq_root):
    _rewrite_line(kitti.times_path(seq_root, "00"), 9, "nan")
    with pytest.raises(KittiFormatError, match=r"times\.txt:9: non-finite value"):
        load_sequence(seq_root, "00")


@pytest.mark.parametrize("part", ["times", "poses", "imu"])
def test_missing_files(seq_root, part):
    path = {"times": kitti.times_path, "poses": kitti.poses_path, "imu": kitti.imu_path}[part](seq_root, "00")
    path.unlink()
    with pytest.raises(KittiFormatError, match=rf"{path.name}: missing"):
        load_sequence(seq_root, "00")


def test_missing_imu_allowed(seq_root):
    kitti.imu_path(seq_root, "00").unlink()
    assert load_sequence(seq_root, "00", require_imu=False).imu is None


def test_gnss_wrong_line_count(seq_root):
    path = kitti.gnss_path(seq_root, "00")
    path.write_text(path.read_text() + "49.0 8.4 110.0\n")
    with pytest.raises(KittiFormatError, match=r"gnss/00\.txt: 21 GNSS fixes but 20 frames"):
        load_sequence(seq_root, "00")


def test_gnss_partial_nan_rejected(seq_root):
    _rewrite_line(kitti.gnss_path(seq_root, "00"), 6, "49.0 nan 110.0")
    with pytest.raises(KittiFormatError, match=r"gnss/00\.txt:6: non-finite value"):
        load_sequence(seq_root, "00")


def test_list_sequences_missing_root(tmp_path):
    with pytest.raises(KittiFormatError, match="no sequences directory"):
        list_sequences(tmp_path)
