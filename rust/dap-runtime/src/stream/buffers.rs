//! Bounded buffers of the stream engine: a ring of recent items ([`Ring`]), a buffer of
//! timestamped items with the pruning and caps every sensor buffer shares
//! ([`StampedBuffer`]), the camera frame grid ([`FrameGrid`]) and the IMU sample buffer with
//! resampling onto that grid ([`ImuBuffer`]; the GNSS fix buffer is `super::gnss`).
//!
//! Times inside the engine are nanoseconds relative to the stream's first event (`i64`; as
//! `f64` for grid times, exact to far below a nanosecond for months of stream), so absolute
//! ROS stamps (~1.6e18 ns, beyond f64's 2^53) never lose precision.
//!
//! The grid (docs/DESIGN.md section 2, docs/STREAMS.md "Stamps"): IMU grid index m = R k + r
//! (r = 0..R-1) lies at t_k + (r (t_(k+1) - t_k)) / R, t_k the stamp of camera frame k. Beyond
//! the newest known frame (and before frame 0) the grid is extrapolated with the nearest known
//! frame interval. The IMU stream is read at grid times by linear interpolation between the
//! two observed samples around it; a grid time within [`GRID_SNAP_NS`] of an observed stamp
//! takes that sample as it is, so a converter recording (stamps on the grid) gives exactly
//! the trainer's numbers.

use std::collections::VecDeque;

/// A grid time this close (ns) to an observed stamp is that sample: absorbs the converter's
/// per-stamp rounding to whole nanoseconds.
pub const GRID_SNAP_NS: f64 = 1000.0;

/// A FIFO that keeps at most `cap` items (the oldest are dropped), with its peak length.
#[derive(Clone, Debug)]
pub struct Ring<T> {
    items: VecDeque<T>,
    cap: usize,
    peak: usize,
    evicted: u64,
}

impl<T> Ring<T> {
    /// A ring of at most `cap` items (at least 1).
    pub fn new(cap: usize) -> Self {
        let cap = cap.max(1);
        Self { items: VecDeque::with_capacity(cap.min(1024)), cap, peak: 0, evicted: 0 }
    }

    /// Append `item`; returns the evicted oldest item when the ring was full.
    pub fn push(&mut self, item: T) -> Option<T> {
        let out = if self.items.len() == self.cap {
            self.evicted += 1;
            self.items.pop_front()
        } else {
            None
        };
        self.items.push_back(item);
        self.peak = self.peak.max(self.items.len());
        out
    }

    pub fn len(&self) -> usize {
        self.items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    pub fn cap(&self) -> usize {
        self.cap
    }

    /// The largest length ever reached.
    pub fn peak(&self) -> usize {
        self.peak
    }

    /// Items dropped because the ring was full.
    pub fn evicted(&self) -> u64 {
        self.evicted
    }

    pub fn get(&self, i: usize) -> Option<&T> {
        self.items.get(i)
    }

    pub fn get_mut(&mut self, i: usize) -> Option<&mut T> {
        self.items.get_mut(i)
    }

    pub fn back(&self) -> Option<&T> {
        self.items.back()
    }

    pub fn back_mut(&mut self) -> Option<&mut T> {
        self.items.back_mut()
    }

    pub fn front(&self) -> Option<&T> {
        self.items.front()
    }

    pub fn pop_front(&mut self) -> Option<T> {
        self.items.pop_front()
    }

    pub fn iter(&self) -> impl DoubleEndedIterator<Item = &T> + ExactSizeIterator {
        self.items.iter()
    }

    pub fn iter_mut(&mut self) -> impl DoubleEndedIterator<Item = &mut T> + ExactSizeIterator {
        self.items.iter_mut()
    }

    pub fn clear(&mut self) {
        self.items.clear();
    }
}

/// An item with a stamp (relative ns).
pub trait Stamped {
    fn stamp(&self) -> i64;
}

/// Why [`StampedBuffer::push`] refused an item.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Refused {
    /// Same stamp as the newest item.
    Duplicate,
    /// Older than the newest item.
    OutOfOrder,
}

/// Items in strictly increasing stamp order, pruned from the front, with their peak length.
#[derive(Clone, Debug)]
pub struct StampedBuffer<T> {
    items: VecDeque<T>,
    peak: usize,
}

impl<T> Default for StampedBuffer<T> {
    fn default() -> Self {
        Self { items: VecDeque::new(), peak: 0 }
    }
}

impl<T: Stamped> StampedBuffer<T> {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn len(&self) -> usize {
        self.items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// The largest length ever reached.
    pub fn peak(&self) -> usize {
        self.peak
    }

    pub fn newest(&self) -> Option<&T> {
        self.items.back()
    }

    pub fn newest_stamp(&self) -> Option<i64> {
        self.items.back().map(Stamped::stamp)
    }

    pub fn get(&self, i: usize) -> Option<&T> {
        self.items.get(i)
    }

    /// Whether an item stamped `stamp` would be accepted (stamps strictly increase).
    pub fn check(&self, stamp: i64) -> Result<(), Refused> {
        match self.newest_stamp() {
            Some(last) if stamp == last => Err(Refused::Duplicate),
            Some(last) if stamp < last => Err(Refused::OutOfOrder),
            _ => Ok(()),
        }
    }

    /// Append `item` unless [`StampedBuffer::check`] refuses its stamp.
    pub fn push(&mut self, item: T) -> Result<(), Refused> {
        self.check(item.stamp())?;
        self.items.push_back(item);
        self.peak = self.peak.max(self.items.len());
        Ok(())
    }

    /// Index of the first item with `pred(item)` false (items ordered so that `pred` holds
    /// for a prefix).
    pub fn partition_point(&self, pred: impl FnMut(&T) -> bool) -> usize {
        self.items.partition_point(pred)
    }

    /// Drop what no reader at times >= `t` needs: keeps the last item at or before `t` and
    /// everything after it.
    pub fn prune_before(&mut self, t: i64) {
        while self.items.len() >= 2 && self.items.get(1).is_some_and(|x| x.stamp() <= t) {
            self.items.pop_front();
        }
    }

    /// Drop everything older than `keep_ns` before the newest item (bounds a sensor's buffer
    /// while no camera frame arrives).
    pub fn prune_older_than(&mut self, keep_ns: i64) {
        if let Some(newest) = self.newest_stamp() {
            self.prune_before(newest.saturating_sub(keep_ns));
        }
    }

    /// Keep at most the newest `max` items (at least 2); returns how many were dropped.
    pub fn cap_len(&mut self, max: usize) -> usize {
        let mut dropped = 0;
        while self.items.len() > max.max(2) {
            self.items.pop_front();
            dropped += 1;
        }
        dropped
    }
}

/// The camera frame stamps the grid needs (relative ns), frame indices counted from 0.
#[derive(Clone, Debug)]
pub struct FrameGrid {
    /// stamps[i] is frame `first + i`.
    stamps: VecDeque<i64>,
    first: usize,
    per_frame: i64,
    /// Frame interval assumed while only one frame is known (ns).
    nominal_interval_ns: f64,
    peak: usize,
}

impl FrameGrid {
    /// `per_frame` = R IMU samples per frame interval; `nominal_interval_ns` is used to
    /// extrapolate while a single frame is known.
    pub fn new(per_frame: usize, nominal_interval_ns: f64) -> Self {
        Self { stamps: VecDeque::new(), first: 0, per_frame: per_frame.max(1) as i64, nominal_interval_ns, peak: 0 }
    }

    /// Append the next frame's stamp (the caller keeps stamps increasing); its index.
    pub fn push(&mut self, stamp: i64) -> usize {
        self.stamps.push_back(stamp);
        self.peak = self.peak.max(self.stamps.len());
        self.first + self.stamps.len() - 1
    }

    /// Frames known so far (including pruned ones).
    pub fn count(&self) -> usize {
        self.first + self.stamps.len()
    }

    pub fn len(&self) -> usize {
        self.stamps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.stamps.is_empty()
    }

    pub fn peak(&self) -> usize {
        self.peak
    }

    /// Stamp of frame `k` if retained.
    pub fn stamp(&self, k: usize) -> Option<i64> {
        k.checked_sub(self.first).and_then(|i| self.stamps.get(i).copied())
    }

    /// Forget frames before index `k` (frames 0 and 1 are kept while k <= 1: the grid before
    /// frame 0 is extrapolated from them).
    pub fn prune_before(&mut self, k: usize) {
        while self.first < k && self.stamps.len() > 2 {
            self.stamps.pop_front();
            self.first += 1;
        }
    }

    fn interval(&self, a: usize) -> f64 {
        match (self.stamp(a), self.stamp(a + 1)) {
            (Some(x), Some(y)) => (y - x) as f64,
            _ => self.nominal_interval_ns,
        }
    }

    /// Time (relative ns) of grid index `m` and whether it is final: false when it depends on
    /// frames not seen yet (extrapolated past the newest frame, or while only frame 0 is
    /// known). None before any frame or for an index of pruned frames.
    pub fn time(&self, m: i64) -> Option<(f64, bool)> {
        let newest = self.count().checked_sub(1)?;
        let r_per = self.per_frame;
        let k = m.div_euclid(r_per);
        let r = m.rem_euclid(r_per);
        if k < 0 {
            let t0 = self.stamp(0)? as f64;
            let final_ = self.count() >= 2;
            // before frame 0: the first interval continued backwards
            return Some((t0 + (m as f64 * self.interval(0)) / r_per as f64, final_));
        }
        let k = k as usize;
        if k > newest || (k == newest && r > 0) {
            let tl = self.stamp(newest)? as f64;
            let dt = if newest >= 1 { self.interval(newest - 1) } else { self.nominal_interval_ns };
            let steps = m - r_per * newest as i64;
            return Some((tl + (steps as f64 * dt) / r_per as f64, false));
        }
        let tk = self.stamp(k)?;
        if r == 0 {
            return Some((tk as f64, true));
        }
        let tk1 = self.stamp(k + 1)?;
        // the converter's order of operations: t_k + (r (t_(k+1) - t_k)) / R
        Some((tk as f64 + (r as f64 * (tk1 - tk) as f64) / r_per as f64, true))
    }
}

/// One IMU sample: stamp (relative ns) and ax ay az wx wy wz.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImuSample {
    pub stamp: i64,
    pub values: [f64; 6],
}

impl Stamped for ImuSample {
    fn stamp(&self) -> i64 {
        self.stamp
    }
}

/// A hole in the IMU stream, found when the sample after it arrives.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImuGap {
    /// Stamps (relative ns) of the samples around the hole.
    pub from: i64,
    pub to: i64,
    /// Samples missing at the nominal rate.
    pub missing: usize,
    /// Small enough to interpolate across (grid samples inside stay valid).
    pub interpolated: bool,
}

/// What [`ImuBuffer::push`] did with a sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ImuPush {
    Accepted(Option<ImuGap>),
    /// Same stamp as the newest sample: dropped.
    Duplicate,
    /// Older than the newest sample: dropped.
    OutOfOrder,
    /// NaN or infinite value: dropped (the hole it leaves is a gap).
    NonFinite,
}

/// How a grid time was read from the buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Lookup {
    /// On an observed sample (within [`GRID_SNAP_NS`]).
    Exact,
    /// Between two samples at most the interpolation gap apart.
    Interpolated,
    /// Inside a gap larger than the interpolation limit (value interpolated anyway, finite).
    Gap,
    /// Before the first sample of the stream (value: the first sample).
    BeforeFirst,
    /// After the newest sample (value: the newest sample).
    AfterNewest,
    /// Older than what the buffer still holds (value: the oldest held; an engine bug if seen).
    Pruned,
    /// No sample yet (value: zeros).
    Empty,
}

impl Lookup {
    /// The trainer's validity: the grid time lies inside the observed stream and no large
    /// gap.
    pub fn is_valid(self) -> bool {
        matches!(self, Lookup::Exact | Lookup::Interpolated)
    }
}

/// IMU samples in stamp order, pruned from the front by the engine.
#[derive(Clone, Debug)]
pub struct ImuBuffer {
    samples: StampedBuffer<ImuSample>,
    first: Option<ImuSample>,
    period_ns: i64,
    /// Consecutive stamps further apart than this are a gap that is not interpolated.
    large_gap_ns: i64,
}

impl ImuBuffer {
    /// `period_ns`: nominal sample period; gaps of up to `max_missing` missing samples are
    /// interpolated (consecutive stamps up to (max_missing + 1.5) periods apart).
    pub fn new(period_ns: i64, max_missing: usize) -> Self {
        let period_ns = period_ns.max(1);
        let large_gap_ns = (max_missing as i64 + 1) * period_ns + period_ns / 2;
        Self { samples: StampedBuffer::new(), first: None, period_ns, large_gap_ns }
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    pub fn peak(&self) -> usize {
        self.samples.peak()
    }

    pub fn first_stamp(&self) -> Option<i64> {
        self.first.map(|s| s.stamp)
    }

    pub fn newest_stamp(&self) -> Option<i64> {
        self.samples.newest_stamp()
    }

    /// Largest interval (ns) between consecutive stamps that is still interpolated.
    pub fn large_gap_ns(&self) -> i64 {
        self.large_gap_ns
    }

    /// Add a sample (see [`ImuPush`]).
    pub fn push(&mut self, sample: ImuSample) -> ImuPush {
        if !sample.values.iter().all(|v| v.is_finite()) {
            return ImuPush::NonFinite;
        }
        match self.samples.check(sample.stamp) {
            Err(Refused::Duplicate) => return ImuPush::Duplicate,
            Err(Refused::OutOfOrder) => return ImuPush::OutOfOrder,
            Ok(()) => {}
        }
        let mut gap = None;
        if let Some(last) = self.samples.newest() {
            let dt = sample.stamp - last.stamp;
            if 2 * dt > 3 * self.period_ns {
                let missing = ((dt as f64 / self.period_ns as f64).round() as usize).saturating_sub(1).max(1);
                gap = Some(ImuGap { from: last.stamp, to: sample.stamp, missing, interpolated: dt <= self.large_gap_ns });
            }
        }
        if self.samples.push(sample).is_err() {
            // unreachable: the stamp was checked above
            return ImuPush::OutOfOrder;
        }
        if self.first.is_none() {
            self.first = Some(sample);
        }
        ImuPush::Accepted(gap)
    }

    /// Drop samples no grid time >= `t` needs: keeps the last sample at or before `t` and
    /// everything after it.
    pub fn prune_before(&mut self, t: f64) {
        // integer stamps: stamp <= t exactly when stamp <= floor(t)
        self.samples.prune_before(t.floor() as i64);
    }

    /// Keep at most the newest `max` samples (at least 2); returns how many were dropped.
    pub fn cap_len(&mut self, max: usize) -> usize {
        self.samples.cap_len(max)
    }

    /// Drop everything older than `keep_ns` before the newest sample (used before the grid
    /// exists, so that an IMU stream without camera frames stays bounded).
    pub fn prune_older_than(&mut self, keep_ns: i64) {
        self.samples.prune_older_than(keep_ns);
    }

    /// The stream's value at time `t` (relative ns) and how it was found; values outside the
    /// observed stream repeat the first / newest sample (the trainer's clamped index).
    pub fn lookup(&self, t: f64) -> ([f64; 6], Lookup) {
        let (Some(first), Some(newest)) = (self.first, self.samples.newest()) else {
            return ([0.0; 6], Lookup::Empty);
        };
        if t < first.stamp as f64 - GRID_SNAP_NS {
            return (first.values, Lookup::BeforeFirst);
        }
        if t > newest.stamp as f64 + GRID_SNAP_NS {
            return (newest.values, Lookup::AfterNewest);
        }
        let i = self.samples.partition_point(|s| (s.stamp as f64) < t - GRID_SNAP_NS);
        let Some(b) = self.samples.get(i) else {
            return (newest.values, Lookup::AfterNewest);
        };
        if (b.stamp as f64) <= t + GRID_SNAP_NS {
            return (b.values, Lookup::Exact);
        }
        if i == 0 {
            return (b.values, Lookup::Pruned);
        }
        let Some(&a) = self.samples.get(i - 1) else {
            return (b.values, Lookup::Pruned);
        };
        let span = (b.stamp - a.stamp) as f64;
        let w = ((t - a.stamp as f64) / span).clamp(0.0, 1.0);
        let mut v = [0.0; 6];
        for (c, out) in v.iter_mut().enumerate() {
            *out = a.values[c] + (b.values[c] - a.values[c]) * w;
        }
        let status = if b.stamp - a.stamp > self.large_gap_ns { Lookup::Gap } else { Lookup::Interpolated };
        (v, status)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(stamp: i64, v: f64) -> ImuSample {
        ImuSample { stamp, values: [v; 6] }
    }

    #[test]
    fn ring_is_bounded() {
        let mut r = Ring::new(3);
        for i in 0..10 {
            let ev = r.push(i);
            assert_eq!(ev, (i >= 3).then(|| i - 3));
        }
        assert_eq!(r.len(), 3);
        assert_eq!(r.peak(), 3);
        assert_eq!(r.evicted(), 7);
        assert_eq!(r.iter().copied().collect::<Vec<_>>(), vec![7, 8, 9]);
    }

    #[test]
    fn stamped_buffer_prunes_and_caps() {
        let mut b = StampedBuffer::new();
        for t in [0, 10, 20, 30, 40] {
            assert_eq!(b.push(s(t, 0.0)), Ok(()));
        }
        assert_eq!(b.push(s(40, 0.0)), Err(Refused::Duplicate));
        assert_eq!(b.push(s(35, 0.0)), Err(Refused::OutOfOrder));
        // keeps the last item at or before t: a reader at 25 still interpolates from 20
        b.prune_before(25);
        assert_eq!((b.get(0).map(|x| x.stamp), b.len()), (Some(20), 3));
        b.prune_before(20);
        assert_eq!(b.len(), 3);
        b.prune_older_than(5);
        assert_eq!((b.get(0).map(|x| x.stamp), b.len()), (Some(30), 2));
        // the newest item always stays
        b.prune_before(1_000_000_000);
        assert_eq!((b.get(0).map(|x| x.stamp), b.len()), (Some(40), 1));
        for t in [50, 60, 70] {
            b.push(s(t, 0.0)).unwrap();
        }
        assert_eq!(b.cap_len(3), 1);
        assert_eq!(b.get(0).map(|x| x.stamp), Some(50));
        // a cap keeps at least two
        assert_eq!(b.cap_len(0), 1);
        assert_eq!((b.len(), b.peak(), b.newest_stamp()), (2, 5, Some(70)));
    }

    #[test]
    fn grid_times() {
        let mut g = FrameGrid::new(10, 1e8);
        assert_eq!(g.time(0), None);
        g.push(1000);
        assert_eq!(g.time(0), Some((1000.0, true)));
        assert_eq!(g.time(5), Some((1000.0 + 5e7, false)));
        g.push(1000 + 100_000_000);
        g.push(1000 + 210_000_000);
        assert_eq!(g.time(10), Some((1000.0 + 1e8, true)));
        assert_eq!(g.time(13), Some((1000.0 + 1e8 + 3.3e7, true)));
        // beyond the newest frame: its last interval (110 ms) continued
        assert_eq!(g.time(25), Some((1000.0 + 2.1e8 + 5.5e7, false)));
        // before frame 0: the first interval backwards
        assert_eq!(g.time(-3), Some((1000.0 - 3e7, true)));
        g.prune_before(5);
        assert_eq!(g.len(), 2);
        assert_eq!(g.stamp(0), None);
        assert_eq!(g.time(10), Some((1000.0 + 1e8, true)));
    }

    #[test]
    fn imu_push_rules() {
        let mut b = ImuBuffer::new(10, 5);
        assert_eq!(b.push(s(0, 0.0)), ImuPush::Accepted(None));
        assert_eq!(b.push(s(10, 1.0)), ImuPush::Accepted(None));
        assert_eq!(b.push(s(10, 9.0)), ImuPush::Duplicate);
        assert_eq!(b.push(s(5, 9.0)), ImuPush::OutOfOrder);
        assert_eq!(b.push(ImuSample { stamp: 20, values: [f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0] }), ImuPush::NonFinite);
        assert_eq!(b.push(ImuSample { stamp: 20, values: [f64::INFINITY; 6] }), ImuPush::NonFinite);
        // 40 ns after 10: 3 missing, interpolated
        assert_eq!(b.push(s(50, 5.0)), ImuPush::Accepted(Some(ImuGap { from: 10, to: 50, missing: 3, interpolated: true })));
        // 6 missing (70 ns): too large
        assert_eq!(b.push(s(120, 12.0)), ImuPush::Accepted(Some(ImuGap { from: 50, to: 120, missing: 6, interpolated: false })));
        assert_eq!(b.len(), 4);
        assert_eq!(b.first_stamp(), Some(0));
        assert_eq!(b.newest_stamp(), Some(120));
    }

    #[test]
    fn imu_lookup() {
        let mut b = ImuBuffer::new(10_000_000, 5);
        assert_eq!(b.lookup(0.0).1, Lookup::Empty);
        for (t, v) in [(0, 0.0), (10_000_000, 1.0), (50_000_000, 5.0), (150_000_000, 15.0)] {
            b.push(s(t, v));
        }
        assert_eq!(b.lookup(10_000_000.0 + 500.0), ([1.0; 6], Lookup::Exact));
        let (v, st) = b.lookup(30_000_000.0);
        assert_eq!(st, Lookup::Interpolated);
        assert!((v[0] - 3.0).abs() < 1e-12);
        let (v, st) = b.lookup(100_000_000.0);
        assert_eq!(st, Lookup::Gap);
        assert!((v[0] - 10.0).abs() < 1e-12);
        assert_eq!(b.lookup(-20_000_000.0), ([0.0; 6], Lookup::BeforeFirst));
        assert_eq!(b.lookup(-900.0).1, Lookup::Exact);
        assert_eq!(b.lookup(160_000_000.0), ([15.0; 6], Lookup::AfterNewest));
        b.prune_before(60_000_000.0);
        assert_eq!(b.len(), 2);
        assert_eq!(b.lookup(20_000_000.0).1, Lookup::Pruned);
        // validity, clamping and the first sample survive pruning
        assert_eq!(b.lookup(-20_000_000.0), ([0.0; 6], Lookup::BeforeFirst));
    }
}
