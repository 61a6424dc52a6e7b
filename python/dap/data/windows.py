"""Training / evaluation windows over KITTI-layout sequences (docs/CONVENTIONS.md).

One item is a window of S = seq_len frames starting at frame f: the S images, N = S - 1
frame pairs of ground truth and GNSS, and for every pair the J = offset_max - offset_min + 1
candidate IMU windows that Deep Temporal Alignment chooses from.

Delay model (docs/DESIGN.md section 2): the IMU really measured samples 0..L-1; under a delay
of d samples they carry stamps d..L-1+d. Candidate j of pair k covers stamps
10(f+k)+j .. 10(f+k)+10+j, i.e. true samples 10(f+k)+j-d .. 10(f+k)+10+j-d. It is valid when
all of those lie in 0..L-1; otherwise the sample index is clamped to that range (the nearest
stamped sample is repeated, values stay finite) and `imu_valid` is False ("mask" edge
policy). The positive candidate j = d is the undelayed window and always valid.

A frame range (start, stop) turns a sequence into a sub-sequence of its own: windows,
IMU samples and hence candidate validity all stay inside frames start..stop-1, so a
train / validation split by frame range never lets a window (or a candidate) see data of
the other side.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from dap import geometry
from dap.data.imu_lag import measure_imu_lag
from dap.data.kitti import KittiSequence, gnss_enu, load_image, load_sequence
from dap.ins import CAMERA_STEP_SOURCES, camera_step_source, eskf_camera_steps
from dap.timing import IMU_PER_FRAME, index_of_shift, shift_of_index

FrameRange = tuple[int, int | None]
EDGE_POLICIES = ("mask",)


def window_starts(
    num_frames: int, seq_len: int = 11, stride: int = 1, start: int = 0, stop: int | None = None
) -> np.ndarray:
    """First frames of the windows of `seq_len` frames inside frames start..stop-1."""
    if seq_len < 2:
        raise ValueError(f"seq_len must be >= 2, got {seq_len}")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    stop = num_frames if stop is None else stop
    return np.arange(start, stop - seq_len + 1, stride, dtype=np.int64)


def eval_window_starts(num_frames: int, seq_len: int = 11) -> np.ndarray:
    """Evaluation protocol (docs/DESIGN.md section 7): stride 1 over the whole sequence.

    The first window contributes its N poses, every later one its last pose, so these
    starts cover every frame pair of the sequence exactly once.
    """
    return window_starts(num_frames, seq_len, stride=1)


def split_frame_range(
    num_frames: int, val_fraction: float = 0.1, min_frames: int = 0
) -> tuple[FrameRange, FrameRange]:
    """(train, val) frame ranges: the last max(ceil(val_fraction * F), min_frames) frames
    are validation (min_frames = seq_len guarantees at least one validation window)."""
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    val = min(max(math.ceil(val_fraction * num_frames), min_frames), num_frames)
    cut = num_frames - val
    return (0, cut), (cut, num_frames)


def sequence_camera_steps(seq: KittiSequence, source: str, rotations: np.ndarray, enu_steps: np.ndarray,
                          valid: np.ndarray, imu: np.ndarray | None,
                          pair_dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) float32 camera-frame steps of a whole sequence (the "gnss_step" prior's input)
    and (P,) float32 the log-variance (m^2) the source states for each (eskf: EskfFrame's
    step_log_var; gnss: NaN, it states none)
    from the prior.camera_step `source`, started at the sequence's first ground-truth pose:
    "gnss" GnssFrame's differenced fixes (dap.geometry.gnss_camera_steps), "eskf" the
    stream's own filter (dap.ins.eskf_camera_steps) fed `imu` (P, L, 6), each pair's IMU
    window, with the fixes' stated variances as a NavSatFix states them. rotations (P, 3,
    3) orient the stream; enu_steps (P, 3) and valid (P,) are the GNSS pairs; pair_dt (P,) s.
    The evaluator (its chosen candidates) and the training windows (the ground truth and the
    lag) both call this."""
    start = seq.poses[0, :3, :3]
    pairs = len(rotations)
    if source == "gnss":
        return (geometry.gnss_camera_steps(rotations, enu_steps, valid, start).astype(np.float32),
                np.full(pairs, np.nan, dtype=np.float32))
    if imu is None:
        raise ValueError('prior.camera_step "eskf" needs the pairs\' IMU windows')
    fixes = gnss_enu(seq)
    if fixes is None:
        raise ValueError(f'sequence {seq.name}: prior.camera_step "eskf" needs GNSS fixes')
    steps, log_var = eskf_camera_steps(rotations, enu_steps, valid, imu, pair_dt, fixes,
                                       seq.gnss_sigma * seq.gnss_sigma, start)
    return steps.astype(np.float32).reshape(pairs, 3), log_var.astype(np.float32)


@dataclass(frozen=True)
class _Segment:
    """Precomputed per-(sequence, frame range) arrays; frame indices are the sequence's."""

    seq: KittiSequence
    start: int
    stop: int
    starts: np.ndarray  # (W,) window first frames
    imu: np.ndarray  # (L, 6) float64 true IMU samples of frames start..stop-1
    gnss: np.ndarray  # (F-1, 4) float32 per pair of the whole sequence
    gnss_valid: np.ndarray  # (F-1,) bool
    rel_euler: np.ndarray  # (F-1, 3) float32
    rel_trans: np.ndarray  # (F-1, 3) float32
    rel_rot: np.ndarray  # (F-1, 3, 3) float32
    pair_dt: np.ndarray  # (F-1,) float32 frame intervals (s) from times.txt
    # (F-1, 3) float32 GNSS steps in each pair's first camera frame, oriented with the
    # ground-truth rotations (training input of the "gnss_step" prior; dap.geometry.GnssFrame)
    gnss_cam: np.ndarray
    # (F-1,) float32 the log-variance (m^2) the camera-step source states for each step
    # (prior.camera_step "eskf": EskfFrame.step_log_var; "gnss": NaN)
    gnss_cam_log_var: np.ndarray
    # (F, 3) float32 per frame f: the fast part of what moves the prior's track onto the
    # truth, in camera f's frame (track_corrections): the correction a stream has carried
    # into a window that starts at f (training input `correction_start`, "differenced")
    track_correction: np.ndarray


# Frames either side of the centred mean that splits the track's error into the slow part
# (heading fit, GNSS bias: seconds to minutes, harmless over a KITTI segment, and not
# observable from one window) and the fast part a window can see (the fixes' white noise).
TRACK_CORRECTION_HALF_WINDOW = 50


def track_corrections(poses: np.ndarray, gnss_cam: np.ndarray,
                      half_window: int = TRACK_CORRECTION_HALF_WINDOW) -> np.ndarray:
    """(F, 4, 4) ground-truth poses, (F-1, 3) camera-frame prior steps -> (F, 3) float64
    R_f^T (d_f - mean(d over f +- half_window)), d = P_true - P_track, with the prior's
    track P_track = P_true_0 + sum_{i<f} R_i gnss_cam_i (the mean's window is clipped at
    the ends of the sequence)."""
    rot, true = poses[:, :3, :3], poses[:, :3, 3]
    world_steps = np.einsum("fij,fj->fi", rot[:-1], gnss_cam.astype(np.float64))
    track = true[0] + np.concatenate([np.zeros((1, 3)), np.cumsum(world_steps, axis=0)])
    d = true - track
    total = np.concatenate([np.zeros((1, 3)), np.cumsum(d, axis=0)])
    idx = np.arange(len(d))
    lo, hi = np.maximum(idx - half_window, 0), np.minimum(idx + half_window + 1, len(d))
    slow = (total[hi] - total[lo]) / (hi - lo)[:, None]
    return np.einsum("fji,fj->fi", rot, d - slow)


def gnss_pairs(seq: KittiSequence) -> tuple[np.ndarray, np.ndarray]:
    """(F-1, 4) (dx, dy, dz, norm) of consecutive ENU fixes and (F-1,) validity."""
    pairs = seq.num_frames - 1
    enu = gnss_enu(seq)
    if enu is None:
        return np.zeros((pairs, 4), np.float32), np.zeros(pairs, bool)
    delta = enu[1:] - enu[:-1]
    valid = np.isfinite(delta).all(axis=1)
    feats = np.zeros((pairs, 4), np.float64)
    feats[valid, :3] = delta[valid]
    feats[valid, 3] = np.linalg.norm(delta[valid], axis=1)
    return feats.astype(np.float32), valid


class _ImageCache:
    """Decoded uint8 (F, H, W, 3) frames of one sequence, filled lazily frame by frame."""

    def __init__(self, paths: list[Path], height: int, width: int, keep: bool):
        self.paths = paths
        self.height = height
        self.width = width
        self.keep = keep
        self.frames: np.ndarray | None = None
        self.loaded: np.ndarray | None = None

    def get(self, indices: np.ndarray) -> np.ndarray:
        if not self.keep:
            return np.stack([load_image(self.paths[i], self.height, self.width) for i in indices])
        if self.frames is None:
            self.frames = np.zeros((len(self.paths), self.height, self.width, 3), np.uint8)
            self.loaded = np.zeros(len(self.paths), bool)
        for i in indices:
            if not self.loaded[i]:
                self.frames[i] = load_image(self.paths[i], self.height, self.width)
                self.loaded[i] = True
        return self.frames[indices]


class WindowDataset(Dataset):
    """Windows of `seq_len` frames with candidate IMU windows, per docs/CONVENTIONS.md.

    sequences: loaded KittiSequence objects, or pass root + names to load them here.
    imu_lag: the IMU's own lag behind the images in samples (per sequence name, or one
        value), e.g. ~6 for the deep-VIO KITTI IMU files (measured against the ground truth
        with dap.data.import_kitti.gyro_pose_lag). The true shift of an item is then
        d + imu_lag: `shift_index` points there (clamped to the candidates), and random
        delays are drawn so that d + imu_lag covers the candidate range uniformly.
    delay: fixed injected IMU delay d (samples; default 0). random_delay: draw d uniformly
        from [offset_min, offset_max] per item, deterministically from (seed, epoch, index);
        call set_epoch() each epoch for fresh draws.
    frame_range: (start, stop) frames applied to every sequence, or {name: (start, stop)};
        stop is exclusive, None = end of sequence; a mapping must name every sequence.
    cache_images: keep decoded frames in memory (uint8, per sequence, filled lazily).
        With DataLoader workers each worker fills its own copy; call preload_images()
        before creating the loader to share one copy-on-write.
    """

    def __init__(
        self,
        sequences: Sequence[KittiSequence] | KittiSequence | None = None,
        *,
        root: Path | str | None = None,
        names: Sequence[str] | None = None,
        seq_len: int = 11,
        imu_per_frame: int = IMU_PER_FRAME,
        offset_min: int = -25,
        offset_max: int = 25,
        height: int = 64,
        width: int = 128,
        stride: int = 1,
        delay: int | None = None,
        random_delay: bool = False,
        imu_lag: int | Mapping[str, int] = 0,
        seed: int = 0,
        edge: str = "mask",
        cache_images: bool = True,
        frame_range: FrameRange | Mapping[str, FrameRange] | None = None,
        camera_step: str = "gnss",
    ):
        if camera_step not in CAMERA_STEP_SOURCES:
            raise ValueError(f"camera_step must be one of {CAMERA_STEP_SOURCES}, got {camera_step!r}")
        self.camera_step = camera_step
        self.sequences = _resolve_sequences(sequences, root, names)
        if offset_min > offset_max:
            raise ValueError(f"offset_min {offset_min} > offset_max {offset_max}")
        if edge not in EDGE_POLICIES:
            raise ValueError(f"edge policy {edge!r} not supported; choose from {EDGE_POLICIES}")
        if random_delay and delay is not None:
            raise ValueError("give either a fixed delay or random_delay=True, not both")
        self.fixed_delay = 0 if delay is None else int(delay)
        if not random_delay and not offset_min <= self.fixed_delay <= offset_max:
            raise ValueError(
                f"delay {self.fixed_delay} outside the candidate shifts [{offset_min}, {offset_max}]"
            )
        self.seq_len = seq_len
        self.imu_per_frame = imu_per_frame
        self.offset_min = offset_min
        self.offset_max = offset_max
        self.height = height
        self.width = width
        self.stride = stride
        self.random_delay = random_delay
        self.imu_lag = imu_lag
        self.seed = seed
        self.epoch = 0
        self.edge = edge

        self.segments = [self._segment(s, _range_for(frame_range, s)) for s in self.sequences]
        self._caches = [
            _ImageCache(s.image_paths, height, width, cache_images) for s in self.sequences
        ]
        counts = np.array([len(seg.starts) for seg in self.segments], dtype=np.int64)
        self._cum = np.concatenate([[0], np.cumsum(counts)])
        if self._cum[-1] == 0:
            raise ValueError(
                f"no window of {seq_len} frames fits in sequences "
                f"{[s.name for s in self.sequences]} with frame range {frame_range}"
            )
        # Stamp offsets of every (pair k, candidate j, sample r) relative to the window's
        # first IMU sample: 10k + j + r. Per item only a scalar is added (vectorised gather).
        pairs = seq_len - 1
        k = np.arange(pairs)[:, None, None] * imu_per_frame
        j = self.shifts[None, :, None]
        r = np.arange(imu_per_frame + 1)[None, None, :]
        self._stamp_offsets = (k + j + r).astype(np.int64)

    @classmethod
    def from_config(cls, sequences: Sequence[KittiSequence], cfg: Mapping, **kwargs) -> "WindowDataset":
        """Windows shaped for a model config (sequence length, shift range, image size)."""
        return cls(
            sequences,
            seq_len=cfg["seq_len"],
            imu_per_frame=cfg["imu_per_frame"],
            offset_min=cfg["offset_min"],
            offset_max=cfg["offset_max"],
            height=cfg["image_height"],
            width=cfg["image_width"],
            camera_step=camera_step_source(cfg),
            **kwargs,
        )

    # -- set-up ------------------------------------------------------------------------

    @property
    def shifts(self) -> np.ndarray:
        """Candidate shifts j; candidate index i stands for j = offset_min + i."""
        return shift_of_index(np.arange(self.offset_max - self.offset_min + 1, dtype=np.int64), self.offset_min)

    def _segment(self, seq: KittiSequence, frame_range: FrameRange | None) -> _Segment:
        if seq.imu is None:
            raise ValueError(f"sequence {seq.name} has no IMU data; windows need IMU")
        if not seq.has_images:
            raise ValueError(f"sequence {seq.name} has no images; windows need images")
        frames = seq.num_frames
        start, stop = (0, frames) if frame_range is None else frame_range
        stop = frames if stop is None else stop
        if not 0 <= start < stop <= frames:
            raise ValueError(f"frame range ({start}, {stop}) invalid for {seq.name} with {frames} frames")
        expected = (frames - 1) * self.imu_per_frame + 1
        if seq.imu.shape[0] != expected:
            raise ValueError(
                f"sequence {seq.name}: {seq.imu.shape[0]} IMU rows, expected {expected} "
                f"for imu_per_frame={self.imu_per_frame}"
            )
        imu = seq.imu[start * self.imu_per_frame : (stop - 1) * self.imu_per_frame + 1]
        rel = geometry.relative_poses(seq.poses)
        gnss, gnss_valid = gnss_pairs(seq)
        cam, cam_log_var = self._camera_steps(seq, rel[:, :3, :3], gnss, gnss_valid)
        return _Segment(
            seq=seq,
            start=start,
            stop=stop,
            starts=window_starts(frames, self.seq_len, self.stride, start, stop),
            imu=imu,
            gnss=gnss,
            gnss_valid=gnss_valid,
            rel_euler=geometry.matrix_to_euler(rel[:, :3, :3]).astype(np.float32),
            rel_trans=rel[:, :3, 3].astype(np.float32),
            rel_rot=rel[:, :3, :3].astype(np.float32),
            pair_dt=np.diff(seq.times).astype(np.float32),
            gnss_cam=cam,
            gnss_cam_log_var=cam_log_var,
            track_correction=track_corrections(seq.poses, cam).astype(np.float32),
        )

    def _camera_steps(self, seq: KittiSequence, rotations: np.ndarray, gnss: np.ndarray,
                      gnss_valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(F-1, 3) float32 training input gnss_cam and its (F-1,) stated log-variances
        gnss_cam_log_var: the camera-frame steps of the whole
        sequence oriented by the ground-truth rotations (sequence_camera_steps), the eskf
        source's filter fed the IMU windows at the sequence's own lag (the candidate a
        trained DTA picks)."""
        imu = None
        if self.camera_step == "eskf":
            windows, _ = pair_candidate_imu(seq.imu, seq.num_frames - 1, np.array([measure_imu_lag(seq)]),
                                            self.imu_per_frame, 0)
            imu = windows[:, 0]
        return sequence_camera_steps(seq, self.camera_step, rotations, gnss[:, :3], gnss_valid, imu,
                                     np.diff(seq.times).astype(np.float32))

    def set_epoch(self, epoch: int) -> None:
        """Select the random delays of this epoch (random_delay=True)."""
        self.epoch = int(epoch)

    def preload_images(self) -> None:
        """Decode every frame into the cache now (e.g. before forking DataLoader workers)."""
        for cache, seg in zip(self._caches, self.segments):
            cache.get(np.arange(seg.start, seg.stop))

    # -- items ---------------------------------------------------------------------------

    def __len__(self) -> int:
        return int(self._cum[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """Dataset index -> (segment / sequence position, first frame of the window)."""
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(f"window {index} out of range for {len(self)} windows")
        s = int(np.searchsorted(self._cum, index, side="right")) - 1
        return s, int(self.segments[s].starts[index - self._cum[s]])

    def delay_for(self, index: int) -> int:
        """Injected delay of item `index`: fixed, or drawn from (seed, epoch, index)."""
        if not self.random_delay:
            return self.fixed_delay
        rng = np.random.default_rng([self.seed, self.epoch, index])
        lag = self.lag_of(self.segments[self.locate(index)[0]].seq.name) if isinstance(self.imu_lag, Mapping) \
            else int(self.imu_lag)
        return int(rng.integers(self.offset_min, self.offset_max + 1)) - lag

    def lag_of(self, name: str) -> int:
        """The IMU's own lag (samples) of sequence `name` (0 unless given)."""
        if isinstance(self.imu_lag, Mapping):
            return int(self.imu_lag.get(name, 0))
        return int(self.imu_lag)

    def candidate_imu(self, segment: int, frame: int, delay: int) -> tuple[np.ndarray, np.ndarray]:
        """(N, J, R+1, 6) float32 candidate windows and (N, J) validity under `delay`."""
        seg = self.segments[segment]
        first = (frame - seg.start) * self.imu_per_frame
        true = self._stamp_offsets + (first - delay)  # true sample index of each stamp
        last = seg.imu.shape[0] - 1
        valid = (true[..., 0] >= 0) & (true[..., -1] <= last)
        imu = seg.imu[np.clip(true, 0, last)]
        return imu.astype(np.float32), valid

    def pair_candidates(self, segment: int, delay: int) -> tuple[np.ndarray, np.ndarray]:
        """(P, J, R+1, 6) float32 candidate windows and (P, J) validity of every pair of a
        segment (frames start..stop-1) under `delay`: pair p's candidates are the same in
        every window that holds it, so a sequence needs them once (fast evaluation)."""
        seg = self.segments[segment]
        return pair_candidate_imu(seg.imu, seg.stop - 1 - seg.start, self.shifts, self.imu_per_frame, delay)

    def __getitem__(self, index: int) -> dict:
        s, f = self.locate(index)
        if index < 0:
            index += len(self)
        seg = self.segments[s]
        d = self.delay_for(index)
        imu, imu_valid = self.candidate_imu(s, f, d)
        frames = np.arange(f, f + self.seq_len)
        images = self._caches[s].get(frames)  # (S, H, W, 3) uint8
        images = images.transpose(0, 3, 1, 2).astype(np.float32) / 255.0
        pairs = slice(f, f + self.seq_len - 1)
        return {
            "images": torch.from_numpy(np.ascontiguousarray(images)),
            "imu": torch.from_numpy(imu),
            "imu_valid": torch.from_numpy(imu_valid),
            "gnss": torch.from_numpy(seg.gnss[pairs].copy()),
            "gnss_valid": torch.from_numpy(seg.gnss_valid[pairs].copy()),
            "rel_euler": torch.from_numpy(seg.rel_euler[pairs].copy()),
            "rel_trans": torch.from_numpy(seg.rel_trans[pairs].copy()),
            "rel_rot": torch.from_numpy(seg.rel_rot[pairs].copy()),
            "pair_dt": torch.from_numpy(seg.pair_dt[pairs].copy()),
            "gnss_cam": torch.from_numpy(seg.gnss_cam[pairs].copy()),
            "gnss_cam_log_var": torch.from_numpy(seg.gnss_cam_log_var[pairs].copy()),
            "correction_start": torch.from_numpy(seg.track_correction[f].copy()),
            "shift_index": torch.full(
                (self.seq_len - 1,),
                index_of_shift(int(np.clip(d + self.lag_of(seg.seq.name), self.offset_min, self.offset_max)),
                               self.offset_min),
                dtype=torch.int64,
            ),
            "delay": torch.tensor(d, dtype=torch.int64),
            "frame_index": torch.tensor(f, dtype=torch.int64),
            "sequence": seg.seq.name,
        }


def pair_candidate_imu(
    imu: np.ndarray, pairs: int, shifts: np.ndarray, imu_per_frame: int, delay: int
) -> tuple[np.ndarray, np.ndarray]:
    """(P, J, R+1, 6) float32 candidate windows of P consecutive pairs and (P, J) validity.

    imu: the true samples (pairs * R + 1, 6) of the frames; candidate j of pair p covers
    the stamps R p + j .. R p + R + j, i.e. true samples R p + j - d .. (module doc)."""
    stamps = np.arange(pairs)[:, None, None] * imu_per_frame + shifts[None, :, None]
    true = stamps + np.arange(imu_per_frame + 1)[None, None, :] - delay
    last = imu.shape[0] - 1
    valid = (true[..., 0] >= 0) & (true[..., -1] <= last)
    return imu[np.clip(true, 0, last)].astype(np.float32), valid


def imu_channel_statistics(
    sequences: Sequence[KittiSequence], frame_range: Mapping[str, FrameRange] | None = None,
    imu_per_frame: int = IMU_PER_FRAME,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and std (6,) float32 of the IMU samples of the given frame ranges
    (the training split: validation frames never shape the input normalisation)."""
    parts = []
    for seq in sequences:
        if seq.imu is None:
            continue
        start, stop = (0, None) if frame_range is None else frame_range[seq.name]
        stop = seq.num_frames if stop is None else stop
        parts.append(seq.imu[start * imu_per_frame:(stop - 1) * imu_per_frame + 1])
    if not parts:
        raise ValueError("no IMU samples to compute the normalisation statistics from")
    samples = np.concatenate(parts).astype(np.float64)
    return samples.mean(0).astype(np.float32), samples.std(0).astype(np.float32)


def _resolve_sequences(
    sequences: Sequence[KittiSequence] | KittiSequence | None,
    root: Path | str | None,
    names: Sequence[str] | None,
) -> list[KittiSequence]:
    if sequences is not None and (root is not None or names is not None):
        raise ValueError("give either sequences or root + names, not both")
    if sequences is None:
        if root is None or names is None:
            raise ValueError("give sequences, or root and names to load")
        return [load_sequence(root, n) for n in names]
    if isinstance(sequences, KittiSequence):
        return [sequences]
    out = list(sequences)
    if not out:
        raise ValueError("no sequences given")
    return out


def _range_for(
    frame_range: FrameRange | Mapping[str, FrameRange] | None, seq: KittiSequence
) -> FrameRange | None:
    if frame_range is None:
        return None
    if isinstance(frame_range, Mapping):
        # A sequence missing from the mapping is an error rather than "whole sequence":
        # silently using all frames could put validation frames into training.
        if seq.name not in frame_range:
            raise ValueError(f"frame_range has no entry for sequence {seq.name}")
        return frame_range[seq.name]
    return frame_range


def train_val_split(
    sequences: Sequence[KittiSequence] | KittiSequence,
    val_fraction: float = 0.1,
    **dataset_kwargs,
) -> tuple[WindowDataset, WindowDataset]:
    """(train, val) datasets: the last val_fraction of each sequence's frames is validation.

    Each sequence gives validation at least seq_len frames (one window) so that short
    sequences are represented on both sides.

    Both datasets are built from the same sequences with disjoint frame ranges, so no
    window (nor any of its IMU candidates) crosses the split. dataset_kwargs go to both
    WindowDatasets (delay, sizes, ...); pass e.g. random_delay only where wanted by
    building the datasets yourself from split_frame_range().
    """
    seqs = [sequences] if isinstance(sequences, KittiSequence) else list(sequences)
    names = [s.name for s in seqs]
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate sequence names {names}: frame ranges are keyed by name")
    train_ranges: dict[str, FrameRange] = {}
    val_ranges: dict[str, FrameRange] = {}
    if "frame_range" in dataset_kwargs:
        raise ValueError("train_val_split sets frame_range itself")
    seq_len = dataset_kwargs.get("seq_len", 11)
    for seq in seqs:
        train_ranges[seq.name], val_ranges[seq.name] = split_frame_range(
            seq.num_frames, val_fraction, min_frames=seq_len
        )
    train = WindowDataset(seqs, frame_range=train_ranges, **dataset_kwargs)
    val = WindowDataset(seqs, frame_range=val_ranges, **dataset_kwargs)
    return train, val


def drop_gnss(batch: dict[str, Any], prob: float, generator: torch.Generator) -> dict[str, Any]:
    """GNSS outage augmentation of a training batch (train.gnss_dropout = prob).

    Each window, with probability `prob`, loses its fixes on a random run of pairs (start
    and length uniform; a quarter of the drops take the whole window): their GNSS rows
    become zeros, as an outage's are, and their camera-frame steps `gnss_cam` hold the
    mean of the window's steps before the run, as a stream's GnssFrame holds the mean of
    its last fixes (the first step after the run when the run opens the window; for a
    whole window its first step or, half of the time, zeros: a stream that never had a
    fix)."""
    if prob <= 0 or "gnss" not in batch:
        return batch
    gnss = batch["gnss"].clone()
    cam = batch["gnss_cam"].clone() if "gnss_cam" in batch else None
    b, n = gnss.shape[:2]
    drop = torch.rand(b, generator=generator) < prob
    whole = torch.rand(b, generator=generator) < 0.25
    hold_whole = torch.rand(b, generator=generator) < 0.5
    starts = torch.randint(0, n, (b,), generator=generator)
    lengths = torch.randint(1, n + 1, (b,), generator=generator)
    for w in torch.nonzero(drop).flatten().tolist():
        a, e = (0, n) if whole[w] else (int(starts[w]), min(n, int(starts[w] + lengths[w])))
        gnss[w, a:e] = 0
        if cam is not None:
            if a > 0:
                held = cam[w, :a].mean(0)
            elif e < n:
                held = cam[w, e]
            else:  # the whole window: an older step held (its first as a stand-in), or none yet
                held = cam[w, 0] if hold_whole[w] else torch.zeros_like(cam[w, 0])
            cam[w, a:e] = held
    out = dict(batch)
    out["gnss"] = gnss
    if cam is not None:
        out["gnss_cam"] = cam
    if "gnss_valid" in out:
        out["gnss_valid"] = out["gnss_valid"] & (gnss[..., 3] > 0)
    return out


def add_gnss_noise(batch: dict[str, Any], prob: float, sigma_max: Sequence[float],
                   generator: torch.Generator) -> dict[str, Any]:
    """GNSS noise augmentation of a training batch (train.gnss_noise_prob, gnss_noise_sigma).

    Each window, with probability `prob`, gets extra white noise on its fixes, as a worse
    receiver or a city gives it: frame f's fix moves by m_f (camera frame of the window's
    first frame; sigma_h, sigma_v drawn uniform in [0, sigma_max] per window, vertical on
    the camera's y axis), so each step with a fix becomes gnss_cam_k + W_k^T (m_(k+1) - m_k)
    (W_k: camera k's orientation in the window, from the ground-truth rel_rot) and the
    carried correction of the first frame `correction_start` takes m_0 back, as the fast
    track error of a real noisy fix would (windows.track_corrections). Outage rows (norm 0)
    keep their steps. Apply before drop_gnss, which then holds the noisy steps."""
    if prob <= 0 or "gnss_cam" not in batch:
        return batch
    cam = batch["gnss_cam"].clone()
    b, n = cam.shape[:2]
    pick = torch.rand(b, generator=generator) < prob
    sigma = torch.rand(b, 2, generator=generator) * torch.tensor([float(sigma_max[0]), float(sigma_max[1])])
    noise = torch.randn(b, n + 1, 3, generator=generator)
    scale = torch.stack([sigma[:, 0], sigma[:, 1], sigma[:, 0]], -1) * pick[:, None].to(sigma.dtype)
    m = noise * scale[:, None, :]  # (B, N+1, 3) per frame, window-start camera frame
    rot = batch["rel_rot"].to(torch.float64)
    frame = torch.eye(3, dtype=torch.float64).expand(b, 3, 3)
    valid = batch["gnss"][..., 3] > 0
    for k in range(n):
        step = (frame.transpose(-1, -2) @ (m[:, k + 1] - m[:, k]).to(torch.float64)[..., None])[..., 0]
        cam[:, k] = cam[:, k] + (step * valid[:, k, None]).to(cam.dtype)
        frame = frame @ rot[:, k]
    out = dict(batch)
    out["gnss_cam"] = cam
    if "correction_start" in out:
        out["correction_start"] = out["correction_start"] - m[:, 0].to(out["correction_start"].dtype)
    return out
