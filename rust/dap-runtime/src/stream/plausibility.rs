//! Plausibility of sensor input, in one place (docs/STREAMS.md, "Plausibility"): what a
//! sample or fix must satisfy before it enters the stream engine's buffers, and the
//! containment of a non-finite model output.
//!
//! - [`Limits`]: the limits (defaults and what `dap-pose run` sets from its options).
//! - Pure checks, one per rule: [`imu_violation`] (per-axis range, f32 representability),
//!   [`gnss_violation`] (latitude, longitude, altitude), [`jump_allowance`] (the implied-speed
//!   rule), [`MotionStats`] (does the IMU show motion).
//! - [`Gate`]: the stateful filter that applies them to a stream of [`Event`]s: stuck /
//!   saturated IMU channels (a run of identical values), GNSS speed outliers (with the return
//!   to a track that jumped and stayed), GNSS that does not move while the IMU does. Rejected
//!   events never reach the engine: an IMU sample is then what a missing sample is, a fix
//!   what a missing fix is. Every rejection is a [`Warning`].
//! - [`Guarded`]: an [`Engine`] behind a [`Gate`], which also keeps every emitted pose finite:
//!   a non-finite relative pose is replaced by the last finite one (reported with the input
//!   of its window), and the absolute poses are composed here from the steps, exactly as the
//!   engine composes them, so one bad window does not make every later pose NaN.
//!
//! Each IMU sample waits for the next one (one sample period, 10 ms at 100 Hz: it may be the
//! first of a run), and the samples of a run of identical values wait (at most
//! `stuck_samples` of them) until the run either ends (they are released, in order) or grows
//! past `stuck_samples` (they are all rejected, its first sample included): no sample of a
//! stuck run reaches the engine, and input without runs reaches it unchanged, in order, one
//! sample late. With `stuck_samples` 0 the rule is off and nothing waits.

use std::collections::{BTreeMap, VecDeque};
use std::fmt;

use nalgebra::Isometry3;

use super::engine::Engine;
use super::containment::secs;
pub use super::containment::{contain_step, non_finite_message, WindowInput};
use super::gnss::Mercator;
use super::types::{BufferLens, EngineOptions, EngineStats, FrameOutput, StreamResult, Warning, WarningKind};
use crate::input::{Event, GnssCovariance, GNSS_STATUS_FIX};
use crate::model::{DapPose, IMU_PERIOD_NS};
use crate::pose;

/// Default gyro full scale (rad/s per axis): 35 rad/s is just above 2000 deg/s (34.9 rad/s),
/// the largest full-scale setting of common MEMS gyros (and far above any road vehicle's
/// rates, which stay under ~2 rad/s); a reading beyond it cannot come from such a sensor.
pub const DEFAULT_GYRO_RANGE: f64 = 35.0;
/// Default accelerometer full scale (m/s^2 per axis): 160 m/s^2 = 16.3 g, just above the
/// +-16 g setting of common MEMS accelerometers (a car rarely sees 2 g outside a crash).
pub const DEFAULT_ACCEL_RANGE: f64 = 160.0;
/// A channel holding exactly the same value for more than this many consecutive samples is
/// stuck or saturated (0.2 s at 100 Hz; a live MEMS channel's noise changes its reading
/// every sample or two, KITTI's OXTS stream never repeats a value).
pub const DEFAULT_STUCK_SAMPLES: usize = 20;
/// Default speed limit of the GNSS track (m/s): 360 km/h, above any road vehicle.
pub const DEFAULT_GNSS_MAX_SPEED: f64 = 100.0;
/// Default altitude range (m): below the lowest land (-430 m) and mines' roads, above any
/// road or airfield (aircraft need a larger range).
pub const DEFAULT_ALTITUDE_RANGE: (f64, f64) = (-1000.0, 20000.0);
/// Default still radius (m): fixes within this distance of the first fix of their span
/// count as not moving. A live receiver's fix changes by centimetres or more from one report
/// to the next; a frozen output (or a "static hold" filter) repeats it to the last digit.
pub const DEFAULT_GNSS_STATIC_RADIUS: f64 = 0.02;
/// Largest sensor range a user may set: anything accepted stays far inside f32 (3.4e38) and
/// the model's products of it stay finite.
pub const MAX_SENSOR_RANGE: f64 = 1e6;
/// Largest speed limit a user may set (m/s; 1e6 covers orbits).
pub const MAX_GNSS_SPEED: f64 = 1e6;
/// IMU channel names, in the order of an [`ImuSample`](super::buffers::ImuSample)'s values.
pub const IMU_CHANNELS: [&str; 6] = ["accel_x", "accel_y", "accel_z", "gyro_x", "gyro_y", "gyro_z"];

/// Plausibility limits (defaults in brackets; docs/STREAMS.md, "Plausibility").
#[derive(Clone, Debug, PartialEq)]
pub struct Limits {
    /// |gyro| per axis, rad/s [35].
    pub gyro_range: f64,
    /// |accel| per axis, m/s^2 [160].
    pub accel_range: f64,
    /// More identical consecutive values on a channel = stuck; 0 switches the rule off [20].
    pub stuck_samples: usize,
    /// Altitude range of a fix, m [-1000, 20000]. Latitude must be within +-90 degrees,
    /// longitude within +-180.
    pub altitude_min: f64,
    pub altitude_max: f64,
    /// Speed implied by a fix and the previous accepted one, m/s [100] ...
    pub gnss_max_speed: f64,
    /// ... plus this much distance for noise, m [10] ...
    pub gnss_jump_margin_m: f64,
    /// ... plus this many times the two fixes' stated 1-sigma (3D: sqrt of the covariance
    /// trace, combined) [5].
    pub gnss_sigma_factor: f64,
    /// Fixes rejected as outliers that form a consistent track of their own for this long
    /// become the new track (the receiver jumped and stayed) [3 s]. Longer than the engine's
    /// GNSS interpolation limit, so the pair across the jump is an outage.
    pub gnss_reacquire_ns: i64,
    /// Still radius, m; 0 switches the static rule off [0.02].
    pub gnss_static_radius: f64,
    /// The IMU shows motion when, over the still span (at most the last `motion_window_ns`
    /// [1 s], at least `motion_min_samples` [10] samples), the mean |gyro| exceeds
    /// `motion_gyro` [0.05 rad/s] or an accelerometer axis' standard deviation exceeds
    /// `motion_accel_std` [0.5 m/s^2]; a span found frozen stays so until both fall to a
    /// fifth of that (at rest) or a fix moves.
    pub motion_window_ns: i64,
    pub motion_min_samples: usize,
    pub motion_gyro: f64,
    pub motion_accel_std: f64,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            gyro_range: DEFAULT_GYRO_RANGE,
            accel_range: DEFAULT_ACCEL_RANGE,
            stuck_samples: DEFAULT_STUCK_SAMPLES,
            altitude_min: DEFAULT_ALTITUDE_RANGE.0,
            altitude_max: DEFAULT_ALTITUDE_RANGE.1,
            gnss_max_speed: DEFAULT_GNSS_MAX_SPEED,
            gnss_jump_margin_m: 10.0,
            gnss_sigma_factor: 5.0,
            gnss_reacquire_ns: 3_000_000_000,
            gnss_static_radius: DEFAULT_GNSS_STATIC_RADIUS,
            motion_window_ns: 1_000_000_000,
            motion_min_samples: 10,
            motion_gyro: 0.05,
            motion_accel_std: 0.5,
        }
    }
}

impl Limits {
    /// Ok when every limit is usable; the error names the first that is not.
    pub fn validate(&self) -> Result<(), String> {
        let range = |name: &str, v: f64, max: f64| {
            if v.is_finite() && v > 0.0 && v <= max {
                Ok(())
            } else {
                Err(format!("{name} must be a number in (0, {max:e}], got {v}"))
            }
        };
        range("gyro range", self.gyro_range, MAX_SENSOR_RANGE)?;
        range("accel range", self.accel_range, MAX_SENSOR_RANGE)?;
        range("GNSS speed limit", self.gnss_max_speed, MAX_GNSS_SPEED)?;
        if self.stuck_samples > 100_000 {
            return Err(format!("stuck samples must be at most 100000 (0 = off), got {}", self.stuck_samples));
        }
        let (lo, hi) = (self.altitude_min, self.altitude_max);
        if !(lo.is_finite() && hi.is_finite() && lo < hi && lo >= -1e7 && hi <= 1e8) {
            return Err(format!("altitude range must be finite with MIN < MAX within [-1e7, 1e8] m, got {lo} .. {hi}"));
        }
        let nonneg = |name: &str, v: f64, max: f64| {
            if v.is_finite() && (0.0..=max).contains(&v) {
                Ok(())
            } else {
                Err(format!("{name} must be a number in [0, {max}], got {v}"))
            }
        };
        nonneg("GNSS still radius", self.gnss_static_radius, 1e3)?;
        nonneg("GNSS jump margin", self.gnss_jump_margin_m, 1e7)?;
        nonneg("GNSS sigma factor", self.gnss_sigma_factor, 1e3)?;
        nonneg("motion gyro threshold", self.motion_gyro, MAX_SENSOR_RANGE)?;
        nonneg("motion accel threshold", self.motion_accel_std, MAX_SENSOR_RANGE)?;
        if self.gnss_reacquire_ns <= 0 || self.motion_window_ns <= 0 {
            return Err("GNSS reacquire span and motion window must be positive".into());
        }
        Ok(())
    }
}

/// True when `v` is finite as an f64 and still finite as the f32 the model computes in.
pub fn fits_f32(v: f64) -> bool {
    v.is_finite() && (v as f32).is_finite()
}

/// Why an IMU sample is out of range.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImuViolation {
    /// Index into [`IMU_CHANNELS`].
    pub channel: usize,
    pub value: f64,
    /// The range it exceeds (per axis).
    pub limit: f64,
}

impl fmt::Display for ImuViolation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let unit = if self.channel < 3 { "m/s^2" } else { "rad/s" };
        let what = if fits_f32(self.value) { "" } else { ", not representable in f32" };
        write!(
            f,
            "{} = {:e} {unit} is outside the sensor range +-{} {unit}{what}",
            IMU_CHANNELS[self.channel], self.value, self.limit
        )
    }
}

/// The first channel of (accel, gyro) that is out of range (|v| > range, NaN and infinities
/// are the engine's `imu_non_finite` and pass here), or that f32 cannot hold.
pub fn imu_violation(accel: &[f64; 3], gyro: &[f64; 3], limits: &Limits) -> Option<ImuViolation> {
    let channels = accel.iter().map(|&v| (v, limits.accel_range)).chain(gyro.iter().map(|&v| (v, limits.gyro_range)));
    for (channel, (value, limit)) in channels.enumerate() {
        if value.is_nan() || value.is_infinite() {
            continue;
        }
        if value.abs() > limit || !fits_f32(value) {
            return Some(ImuViolation { channel, value, limit });
        }
    }
    None
}

/// Why a fix's coordinates are out of range.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GnssViolation {
    pub field: &'static str,
    pub value: f64,
    pub min: f64,
    pub max: f64,
}

impl fmt::Display for GnssViolation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let unit = if self.field == "altitude" { " m" } else { " degrees" };
        write!(f, "{} {:e}{unit} is outside [{}, {}]{unit}", self.field, self.value, self.min, self.max)
    }
}

/// The first of latitude (|lat| <= 90), longitude (|lon| <= 180) and altitude (within the
/// limits) that is out of range. Non-finite values are outages (the engine's rule) and pass.
pub fn gnss_violation(lat: f64, lon: f64, alt: f64, limits: &Limits) -> Option<GnssViolation> {
    [("latitude", lat, -90.0, 90.0), ("longitude", lon, -180.0, 180.0), ("altitude", alt, limits.altitude_min, limits.altitude_max)]
        .into_iter()
        .find(|&(_, v, lo, hi)| v.is_finite() && !(lo..=hi).contains(&v))
        .map(|(field, value, min, max)| GnssViolation { field, value, min, max })
}

/// 3D 1-sigma (m) of a stated covariance: sqrt of its trace; 0 when none is stated.
pub fn sigma_3d(c: Option<&GnssCovariance>) -> f64 {
    c.map_or(0.0, |c| c.variances().iter().sum::<f64>().max(0.0).sqrt())
}

/// Largest distance (m) a fix may lie from the previous accepted one `dt_ns` earlier:
/// `max_speed * dt + margin + sigma_factor * hypot(sigma_a, sigma_b)`.
pub fn jump_allowance(dt_ns: i64, sigma_a: f64, sigma_b: f64, limits: &Limits) -> f64 {
    limits.gnss_max_speed * (dt_ns.max(0) as f64 * 1e-9) + limits.gnss_jump_margin_m + limits.gnss_sigma_factor * sigma_a.hypot(sigma_b)
}

fn distance(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// IMU motion over a span: samples, mean |gyro| (rad/s) and the largest accelerometer axis
/// standard deviation (m/s^2).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MotionStats {
    pub samples: usize,
    pub mean_gyro: f64,
    pub accel_std: f64,
}

impl MotionStats {
    /// Statistics of `samples` (ax ay az wx wy wz).
    pub fn of<'a>(samples: impl IntoIterator<Item = &'a [f64; 6]>) -> Self {
        let (mut n, mut gyro) = (0usize, 0.0f64);
        let (mut sum, mut sq) = ([0.0f64; 3], [0.0f64; 3]);
        for v in samples {
            n += 1;
            gyro += (v[3] * v[3] + v[4] * v[4] + v[5] * v[5]).sqrt();
            for c in 0..3 {
                sum[c] += v[c];
                sq[c] += v[c] * v[c];
            }
        }
        if n == 0 {
            return Self::default();
        }
        let nf = n as f64;
        let accel_std = (0..3).map(|c| (sq[c] / nf - (sum[c] / nf).powi(2)).max(0.0).sqrt()).fold(0.0, f64::max);
        Self { samples: n, mean_gyro: gyro / nf, accel_std }
    }

    /// Enough samples, and the gyro or the accelerometer above its rest threshold.
    pub fn shows_motion(&self, limits: &Limits) -> bool {
        self.samples >= limits.motion_min_samples.max(1)
            && (self.mean_gyro > limits.motion_gyro || self.accel_std > limits.motion_accel_std)
    }

    /// Clearly at rest: both below a fifth of their motion thresholds (the hysteresis that
    /// ends a frozen span without a new fix: a vehicle that stopped).
    pub fn shows_rest(&self, limits: &Limits) -> bool {
        self.samples >= limits.motion_min_samples.max(1)
            && self.mean_gyro <= 0.2 * limits.motion_gyro
            && self.accel_std <= 0.2 * limits.motion_accel_std
    }
}

/// Run lengths of identical values per IMU channel.
#[derive(Clone, Debug, Default)]
pub struct StuckTracker {
    last: Option<[f64; 6]>,
    /// Length of the current run per channel (1 = the value just changed).
    pub run: [usize; 6],
    /// Sample index where each channel's current run started.
    pub start: [u64; 6],
}

impl StuckTracker {
    /// Record sample `index` with `values`.
    pub fn push(&mut self, index: u64, values: &[f64; 6]) {
        for c in 0..6 {
            if self.last.is_some_and(|l| l[c] == values[c]) {
                self.run[c] += 1;
            } else {
                self.run[c] = 1;
                self.start[c] = index;
            }
        }
        self.last = Some(*values);
    }

    /// The channel with the longest run over `n` (the first of equals; none when n = 0: the
    /// rule is off).
    pub fn stuck(&self, n: usize) -> Option<usize> {
        (n > 0).then(|| (0..6).rev().filter(|&c| self.run[c] > n).max_by_key(|&c| self.run[c])).flatten()
    }

    /// Where the earliest current run of two or more equal values started: samples before
    /// it are not part of any run that may still become stuck.
    pub fn run_start(&self) -> Option<u64> {
        (0..6).filter(|&c| self.run[c] >= 2).map(|c| self.start[c]).min()
    }
}

/// What [`Gate::admit`] decided about an event.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// Push it (after the released samples).
    Pass,
    /// An IMU sample held back while a run of identical values is checked.
    Hold,
    /// Rejected (a warning says why).
    Reject,
}

#[derive(Clone, Copy, Debug, PartialEq)]
struct FixRef {
    stamp: i64,
    enu: [f64; 3],
    sigma: f64,
}

/// The stateful plausibility filter in front of the engine (module docs).
#[derive(Clone, Debug)]
pub struct Gate {
    limits: Limits,
    // IMU
    index: u64,
    newest_imu: Option<i64>,
    tracker: StuckTracker,
    held: VecDeque<(u64, Event)>,
    /// The stuck run already reported (channel, start index).
    reported_run: Option<(usize, u64)>,
    motion: VecDeque<(i64, [f64; 6])>,
    // GNSS
    projection: Option<Mercator>,
    reference: Option<FixRef>,
    /// Rejected outliers that are consistent with each other: (first, last).
    candidate: Option<(FixRef, FixRef)>,
    /// First fix of the current still span, and whether the span was found frozen.
    anchor: Option<FixRef>,
    frozen: bool,
    warnings: Vec<Warning>,
    counts: BTreeMap<WarningKind, u64>,
}

impl Gate {
    pub fn new(limits: Limits) -> Self {
        Self {
            limits,
            index: 0,
            newest_imu: None,
            tracker: StuckTracker::default(),
            held: VecDeque::new(),
            reported_run: None,
            motion: VecDeque::new(),
            projection: None,
            reference: None,
            candidate: None,
            anchor: None,
            frozen: false,
            warnings: Vec::new(),
            counts: BTreeMap::new(),
        }
    }

    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Warnings per kind so far (the gate's kinds only).
    pub fn counts(&self) -> &BTreeMap<WarningKind, u64> {
        &self.counts
    }

    /// How many events of `kind` were rejected (or, for `GnssTrackReset`, reported).
    pub fn count(&self, kind: WarningKind) -> u64 {
        self.counts.get(&kind).copied().unwrap_or(0)
    }

    /// IMU samples held back now.
    pub fn held(&self) -> usize {
        self.held.len()
    }

    /// The warnings since the last call, oldest first.
    pub fn take_warnings(&mut self) -> Vec<Warning> {
        std::mem::take(&mut self.warnings)
    }

    fn warn(&mut self, kind: WarningKind, stamp_ns: i64, message: String) {
        *self.counts.entry(kind).or_default() += 1;
        self.warnings.push(Warning { kind, stamp_ns, message });
    }

    /// Decide about `event`; IMU samples the decision releases from the hold are appended to
    /// `released` (oldest first) and go to the engine before `event` (when it passes).
    pub fn admit(&mut self, event: &Event, released: &mut Vec<Event>) -> Verdict {
        match event {
            Event::Imu { stamp_ns, accel, gyro } => self.admit_imu(event, *stamp_ns, accel, gyro, released),
            Event::Gnss { stamp_ns, lat, lon, alt, status, covariance } => {
                self.admit_gnss(*stamp_ns, *lat, *lon, *alt, *status, covariance.as_ref())
            }
            Event::Image { .. } => Verdict::Pass,
        }
    }

    /// End of stream: release what is held (a run that never grew past the limit).
    pub fn flush(&mut self, released: &mut Vec<Event>) {
        while let Some((_, e)) = self.held.pop_front() {
            self.accepted_imu(&e);
            released.push(e);
        }
    }

    fn accepted_imu(&mut self, e: &Event) {
        if let Event::Imu { stamp_ns, accel, gyro } = e {
            self.motion.push_back((*stamp_ns, [accel[0], accel[1], accel[2], gyro[0], gyro[1], gyro[2]]));
            let keep = self.limits.motion_window_ns;
            while self.motion.len() > 4096 || self.motion.front().is_some_and(|(t, _)| *t < stamp_ns.saturating_sub(keep)) {
                self.motion.pop_front();
            }
        }
    }

    fn release_before(&mut self, limit: Option<u64>, released: &mut Vec<Event>) {
        while self.held.front().is_some_and(|(i, _)| limit.is_none_or(|l| *i < l)) {
            if let Some((_, e)) = self.held.pop_front() {
                self.accepted_imu(&e);
                released.push(e);
            }
        }
    }

    fn admit_imu(&mut self, event: &Event, stamp: i64, accel: &[f64; 3], gyro: &[f64; 3], released: &mut Vec<Event>) -> Verdict {
        if let Some(v) = imu_violation(accel, gyro, &self.limits) {
            let msg = format!("IMU sample at {}: {v}: rejected (a missing sample)", secs(stamp));
            self.warn(WarningKind::ImuOutOfRange, stamp, msg);
            return Verdict::Reject;
        }
        let values = [accel[0], accel[1], accel[2], gyro[0], gyro[1], gyro[2]];
        let non_finite = !values.iter().all(|v| v.is_finite());
        if non_finite || self.newest_imu.is_some_and(|n| stamp <= n) {
            // the engine drops it (imu_non_finite / imu_duplicate / imu_out_of_order); with
            // samples waiting it would drop it behind them, so it is dropped here, as it would be
            if self.held.is_empty() {
                return Verdict::Pass;
            }
            let newest = self.newest_imu.unwrap_or(stamp);
            let (kind, why) = if non_finite {
                (WarningKind::ImuNonFinite, format!("has a NaN or infinite value {values:?}: dropped (a gap)"))
            } else if stamp == newest {
                (WarningKind::ImuDuplicate, "repeats the previous stamp: dropped".to_string())
            } else {
                (WarningKind::ImuOutOfOrder, format!("is {:.1} ms older than the newest one: dropped", (newest - stamp) as f64 * 1e-6))
            };
            self.warn(kind, stamp, format!("IMU sample at {} {why}", secs(stamp)));
            return Verdict::Reject;
        }
        self.newest_imu = Some(stamp);
        let index = self.index;
        self.index += 1;
        self.tracker.push(index, &values);
        let n = self.limits.stuck_samples;
        if let Some(c) = self.tracker.stuck(n) {
            let start = self.tracker.start[c];
            // the run: its samples still held (its first one included) and this one
            let mut rejected = Vec::new();
            while self.held.back().is_some_and(|(i, _)| *i >= start) {
                if let Some((_, e)) = self.held.pop_back() {
                    rejected.push(e.stamp_ns());
                }
            }
            rejected.reverse();
            rejected.push(stamp);
            let run = self.tracker.run[c];
            if self.reported_run != Some((c, start)) {
                self.reported_run = Some((c, start));
                let value = values[c];
                let msg = format!(
                    "IMU {} has held exactly {value:e} for {run} samples (more than the {n} allowed): stuck or saturated; \
                     the run's samples are rejected until it changes (missing samples; a channel that is constant on \
                     this hardware needs a larger stuck-samples limit, or 0 to switch the rule off)",
                    IMU_CHANNELS[c]
                );
                self.warn(WarningKind::ImuStuck, rejected[0], msg);
                for &t in &rejected[1..] {
                    self.warn(WarningKind::ImuStuck, t, format!("IMU sample at {}: {} still stuck: rejected", secs(t), IMU_CHANNELS[c]));
                }
            } else {
                for &t in &rejected {
                    self.warn(WarningKind::ImuStuck, t, format!("IMU sample at {}: {} still stuck: rejected", secs(t), IMU_CHANNELS[c]));
                }
            }
            self.release_before(self.tracker.run_start(), released);
            return Verdict::Reject;
        }
        if n == 0 {
            self.accepted_imu(event);
            return Verdict::Pass;
        }
        // every sample waits for the next one (it may start a run); a run's samples wait
        // until it ends or is found stuck
        self.held.push_back((index, event.clone()));
        let limit = self.tracker.run_start().map_or(index, |r| r.min(index));
        self.release_before(Some(limit), released);
        Verdict::Hold
    }

    fn admit_gnss(&mut self, stamp: i64, lat: f64, lon: f64, alt: f64, status: i8, covariance: Option<&GnssCovariance>) -> Verdict {
        if let Some(v) = gnss_violation(lat, lon, alt, &self.limits) {
            let msg = format!("GNSS fix at {}: {v}: rejected (a missing fix)", secs(stamp));
            self.warn(WarningKind::GnssOutOfRange, stamp, msg);
            return Verdict::Reject;
        }
        let outage = status < GNSS_STATUS_FIX || !(lat.is_finite() && lon.is_finite() && alt.is_finite());
        // outages, fixes the engine drops for their covariance, and stale stamps: the engine's
        if outage || covariance.is_some_and(|c| c.check().is_err()) || self.reference.is_some_and(|r| stamp <= r.stamp) {
            return Verdict::Pass;
        }
        let proj = *self.projection.get_or_insert_with(|| Mercator::new(lat, lon, alt));
        let enu = proj.enu(lat, lon, alt);
        if !enu.iter().all(|v| fits_f32(*v)) {
            let msg = format!("GNSS fix at {}: latitude {lat} does not project to finite metres: rejected", secs(stamp));
            self.warn(WarningKind::GnssOutOfRange, stamp, msg);
            return Verdict::Reject;
        }
        let fix = FixRef { stamp, enu, sigma: sigma_3d(covariance) };
        let Some(reference) = self.reference else {
            self.accept_fix(fix);
            return Verdict::Pass;
        };
        let dt = stamp - reference.stamp;
        let d = distance(&enu, &reference.enu);
        let allowance = jump_allowance(dt, reference.sigma, fix.sigma, &self.limits);
        if d > allowance {
            return self.outlier(fix, reference, d, allowance);
        }
        self.candidate = None;
        if let Some(anchor) = self.anchor.filter(|a| self.limits.gnss_static_radius > 0.0 && distance(&a.enu, &enu) <= self.limits.gnss_static_radius) {
            let from = anchor.stamp.max(stamp.saturating_sub(self.limits.motion_window_ns));
            let stats = MotionStats::of(self.motion.iter().filter(|(t, _)| *t >= from && *t <= stamp).map(|(_, v)| v));
            // frozen once the IMU shows motion, until it is clearly at rest (or the fix moves)
            self.frozen = if self.frozen { !stats.shows_rest(&self.limits) } else { stats.shows_motion(&self.limits) };
            if self.frozen {
                let msg = format!(
                    "GNSS fix at {} has not moved more than {} m from the fix at {} ({:.1} s earlier) while the IMU shows \
                     motion (mean |gyro| {:.3} rad/s, accel std {:.3} m/s^2 over {} samples): frozen; rejected (a missing fix)",
                    secs(stamp),
                    self.limits.gnss_static_radius,
                    secs(anchor.stamp),
                    (stamp - anchor.stamp) as f64 * 1e-9,
                    stats.mean_gyro,
                    stats.accel_std,
                    stats.samples
                );
                self.warn(WarningKind::GnssStatic, stamp, msg);
                return Verdict::Reject;
            }
            // standing still: a fix, but the still span keeps its first fix
            self.reference = Some(fix);
            return Verdict::Pass;
        }
        self.accept_fix(fix);
        Verdict::Pass
    }

    fn accept_fix(&mut self, fix: FixRef) {
        self.reference = Some(fix);
        self.anchor = Some(fix);
        self.frozen = false;
        self.candidate = None;
    }

    fn outlier(&mut self, fix: FixRef, reference: FixRef, d: f64, allowance: f64) -> Verdict {
        let consistent = self.candidate.is_some_and(|(_, last)| {
            distance(&fix.enu, &last.enu) <= jump_allowance(fix.stamp - last.stamp, last.sigma, fix.sigma, &self.limits)
        });
        let first = match self.candidate {
            Some((first, _)) if consistent => first,
            _ => fix,
        };
        self.candidate = Some((first, fix));
        let span = fix.stamp - first.stamp;
        if span >= self.limits.gnss_reacquire_ns {
            let msg = format!(
                "GNSS track jumped {d:.1} m at {} and has stayed consistent there for {:.1} s: accepted as the new track \
                 (the pairs across the jump have no GNSS)",
                secs(first.stamp),
                span as f64 * 1e-9
            );
            self.warn(WarningKind::GnssTrackReset, fix.stamp, msg);
            self.accept_fix(fix);
            return Verdict::Pass;
        }
        let dt = (fix.stamp - reference.stamp) as f64 * 1e-9;
        let msg = format!(
            "GNSS fix at {} lies {d:.1} m from the last accepted fix ({dt:.2} s earlier): {:.0} m/s, over the limit of {} m/s \
             (allowed {allowance:.1} m with the noise margin): rejected (a missing fix)",
            secs(fix.stamp),
            d / dt.max(1e-9),
            self.limits.gnss_max_speed
        );
        self.warn(WarningKind::GnssSpeedOutlier, fix.stamp, msg);
        Verdict::Reject
    }
}



/// One IMU sample as the containment remembers it, for the report of a non-finite pose.
#[derive(Clone, Copy, Debug)]
struct ImuSeen {
    stamp: i64,
    gyro: f64,
    accel: f64,
}

/// Keeps the emitted poses finite: composes the absolute poses from the relative ones as
/// the engine does (bit for bit while they are finite), replaces a non-finite relative pose
/// by the last finite one and reports it with the input its window read (what it
/// [`note`](Self::note)d of the events that reached the engine).
#[derive(Clone, Debug)]
pub struct Containment {
    /// The model's candidate shifts (samples), to bound a window's IMU span.
    offsets: (i64, i64),
    pose: Isometry3<f64>,
    last_step: Option<[f32; 6]>,
    contained: u64,
    finite: u64,
    frames: VecDeque<(usize, i64)>,
    recent_imu: VecDeque<ImuSeen>,
    recent_gnss: VecDeque<i64>,
}

impl Containment {
    /// `offset_min`, `offset_max`: the model's candidate shifts in IMU samples.
    pub fn new(offset_min: i64, offset_max: i64) -> Self {
        Self {
            offsets: (offset_min.min(0), offset_max.max(0)),
            pose: Isometry3::identity(),
            last_step: None,
            contained: 0,
            finite: 0,
            frames: VecDeque::new(),
            recent_imu: VecDeque::new(),
            recent_gnss: VecDeque::new(),
        }
    }

    /// Frames whose non-finite model output was replaced.
    pub fn contained(&self) -> u64 {
        self.contained
    }

    /// Frames after frame 0 whose model output was finite.
    pub fn finite(&self) -> u64 {
        self.finite
    }

    /// An event that reached the engine (the reports name the input a window read).
    pub fn note(&mut self, e: &Event) {
        match e {
            Event::Imu { stamp_ns, accel, gyro } => {
                let m = |v: &[f64; 3]| v.iter().fold(0.0f64, |a, x| a.max(x.abs()));
                self.recent_imu.push_back(ImuSeen { stamp: *stamp_ns, gyro: m(gyro), accel: m(accel) });
                while self.recent_imu.len() > 4096 {
                    self.recent_imu.pop_front();
                }
            }
            Event::Gnss { stamp_ns, .. } if !e.is_gnss_outage() => {
                self.recent_gnss.push_back(*stamp_ns);
                while self.recent_gnss.len() > 512 {
                    self.recent_gnss.pop_front();
                }
            }
            _ => {}
        }
    }

    /// Make the poses of `out` finite (module docs); one warning per replaced pose.
    pub fn apply(&mut self, out: &mut [FrameOutput]) -> Vec<Warning> {
        let mut warnings = Vec::new();
        for f in out.iter_mut() {
            self.frames.push_back((f.frame, f.stamp_ns));
            while self.frames.len() > 256 {
                self.frames.pop_front();
            }
            let Some(rel) = f.relative else {
                self.pose = Isometry3::identity();
                f.pose = self.pose;
                continue;
            };
            let (step, finite) = contain_step(&rel, &mut self.last_step);
            if finite {
                self.finite += 1;
            } else {
                self.contained += 1;
                warnings.push(Warning { kind: WarningKind::NonFinitePose, stamp_ns: f.stamp_ns, message: self.report(f, &rel) });
                f.relative = Some(step);
            }
            self.pose *= pose::pose_from_output(&step);
            f.pose = self.pose;
        }
        warnings
    }

    /// The non-finite pose of frame `f` with the input of its window.
    fn report(&self, f: &FrameOutput, rel: &[f32; 6]) -> String {
        let stamp_of = |k: usize| self.frames.iter().find(|(i, _)| *i == k).map(|(_, s)| *s);
        let t_first = stamp_of(f.window_start).unwrap_or(f.stamp_ns);
        let lo = t_first + self.offsets.0 * IMU_PERIOD_NS;
        let hi = f.stamp_ns + self.offsets.1 * IMU_PERIOD_NS;
        let in_span = || self.recent_imu.iter().filter(|s| s.stamp >= lo && s.stamp <= hi);
        let g = in_span().max_by(|a, b| a.gyro.total_cmp(&b.gyro));
        let input = WindowInput {
            imu_samples: in_span().count(),
            max_gyro: g.map_or(0.0, |g| g.gyro),
            max_gyro_stamp_ns: g.map(|g| g.stamp),
            max_accel: in_span().map(|s| s.accel).fold(0.0f64, f64::max),
            gnss: self.recent_gnss.iter().filter(|&&t| t >= t_first && t <= f.stamp_ns).count(),
            pairs: None,
            span_ns: Some((lo, hi)),
        };
        non_finite_message(f.frame, f.stamp_ns, rel, self.last_step.is_some(), f.window_start, &input)
    }
}

/// An [`Engine`] behind a [`Gate`], with finite poses ([`Containment`]). Same calls as the
/// engine; warnings and counts include the gate's and `non_finite_pose`.
pub struct Guarded<'m> {
    engine: Engine<'m>,
    gate: Gate,
    containment: Containment,
    warnings: VecDeque<Warning>,
    counts: BTreeMap<WarningKind, u64>,
    released: Vec<Event>,
}

impl<'m> Guarded<'m> {
    /// Fails when a limit is unusable ([`Limits::validate`]).
    pub fn new(model: &'m DapPose, opts: EngineOptions, mut limits: Limits) -> Result<Self, String> {
        limits.validate()?;
        // a track that jumped is taken back only after a silence the engine does not interpolate across
        limits.gnss_reacquire_ns = limits.gnss_reacquire_ns.max(opts.gnss_max_interval_ns.saturating_mul(2));
        let c = &model.config;
        Ok(Self {
            containment: Containment::new(c.offset_min, c.offset_max),
            engine: Engine::new(model, opts),
            gate: Gate::new(limits),
            warnings: VecDeque::new(),
            counts: BTreeMap::new(),
            released: Vec::new(),
        })
    }

    pub fn engine(&self) -> &Engine<'m> {
        &self.engine
    }

    pub fn gate(&self) -> &Gate {
        &self.gate
    }

    pub fn model(&self) -> &DapPose {
        self.engine.model()
    }

    /// Frames whose non-finite model output was replaced by the last finite step (here, or
    /// by the engine when it contains its own steps: its `non_finite_pose` warnings).
    pub fn contained_poses(&self) -> u64 {
        self.containment.contained() + self.engine_contained()
    }

    /// Frames after frame 0 whose model output was finite.
    pub fn finite_poses(&self) -> u64 {
        self.containment.finite().saturating_sub(self.engine_contained())
    }

    fn engine_contained(&self) -> u64 {
        self.engine.warning_counts().get(&WarningKind::NonFinitePose).copied().unwrap_or(0)
    }

    /// The engine's counters, with the gate's rejections counted as input and as dropped.
    pub fn stats(&self) -> EngineStats {
        let mut s = self.engine.stats().clone();
        let g = &self.gate;
        let imu = g.count(WarningKind::ImuOutOfRange)
            + g.count(WarningKind::ImuStuck)
            + g.count(WarningKind::ImuNonFinite)
            + g.count(WarningKind::ImuDuplicate)
            + g.count(WarningKind::ImuOutOfOrder);
        let gnss = g.count(WarningKind::GnssOutOfRange) + g.count(WarningKind::GnssSpeedOutlier) + g.count(WarningKind::GnssStatic);
        s.imu_in += imu;
        s.imu_dropped += imu;
        s.gnss_in += gnss;
        s.gnss_dropped += gnss;
        s
    }

    /// Warnings per kind so far: the engine's, the gate's and the contained poses.
    pub fn warning_counts(&self) -> BTreeMap<WarningKind, u64> {
        let mut all = self.engine.warning_counts().clone();
        for (k, v) in self.gate.counts().iter().chain(self.counts.iter()) {
            *all.entry(*k).or_default() += v;
        }
        all
    }

    /// The queued warnings (oldest first), emptying the queue.
    pub fn take_warnings(&mut self) -> Vec<Warning> {
        self.warnings.drain(..).collect()
    }

    pub fn buffer_lens(&self) -> BufferLens {
        self.engine.buffer_lens()
    }

    pub fn robust_offsets(&self) -> (Option<f64>, Option<f64>) {
        self.engine.robust_offsets()
    }

    pub fn lookahead_ns(&self) -> i64 {
        self.engine.lookahead_ns()
    }

    fn queue(&mut self, w: impl IntoIterator<Item = Warning>) {
        self.warnings.extend(w);
        while self.warnings.len() > self.engine.options().max_queued_warnings.max(1) {
            self.warnings.pop_front();
        }
    }

    fn forward(&mut self, e: &Event, out: &mut Vec<FrameOutput>) -> StreamResult<()> {
        self.containment.note(e);
        let r = self.engine.push(e);
        let w = self.engine.take_warnings();
        self.queue(w);
        out.extend(r?);
        Ok(())
    }

    fn contain(&mut self, out: &mut [FrameOutput]) {
        let w = self.containment.apply(out);
        *self.counts.entry(WarningKind::NonFinitePose).or_default() += w.len() as u64;
        self.queue(w);
    }

    /// Feed one event; returns the frames whose poses became available.
    pub fn push(&mut self, event: &Event) -> StreamResult<Vec<FrameOutput>> {
        let mut released = std::mem::take(&mut self.released);
        let verdict = self.gate.admit(event, &mut released);
        let w = self.gate.take_warnings();
        self.queue(w);
        let mut out = Vec::new();
        let mut result = Ok(());
        for e in released.drain(..) {
            if result.is_ok() {
                result = self.forward(&e, &mut out);
            }
        }
        self.released = released;
        result?;
        if verdict == Verdict::Pass {
            self.forward(event, &mut out)?;
        }
        self.contain(&mut out);
        Ok(out)
    }

    /// End of stream: the held samples, then the engine's [`Engine::finish`].
    pub fn finish(&mut self) -> StreamResult<Vec<FrameOutput>> {
        let mut released = Vec::new();
        self.gate.flush(&mut released);
        let mut out = Vec::new();
        for e in &released {
            self.forward(e, &mut out)?;
        }
        let r = self.engine.finish();
        let w = self.engine.take_warnings();
        self.queue(w);
        out.extend(r?);
        self.contain(&mut out);
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::input::{GNSS_STATUS_NO_FIX, COVARIANCE_TYPE_DIAGONAL_KNOWN};

    const MS: i64 = 1_000_000;
    const LAT0: f64 = 49.0;
    const LON0: f64 = 8.4;

    fn imu(stamp_ms: i64, v: [f64; 6]) -> Event {
        Event::Imu { stamp_ns: stamp_ms * MS, accel: [v[0], v[1], v[2]], gyro: [v[3], v[4], v[5]] }
    }

    /// A moving, never-repeating IMU sample n (a turn at ~0.1 rad/s with vibration).
    fn moving(n: i64) -> [f64; 6] {
        let t = n as f64;
        [0.3 * (0.7 * t).sin(), 0.2 * (1.3 * t).cos(), 9.81 + 0.1 * (0.9 * t).sin(), 0.01 * (0.2 * t).sin(), 0.02 * t.cos(), 0.1 + 1e-4 * t]
    }

    /// At rest: tiny noise (never repeating).
    fn resting(n: i64) -> [f64; 6] {
        let t = n as f64;
        [1e-3 * (0.7 * t).sin(), 1e-3 * (1.3 * t).cos(), 9.81 + 1e-3 * (0.9 * t).sin(), 1e-4 * (0.2 * t).sin(), 1e-4 * t.cos(), 1e-4 * (0.3 * t).sin()]
    }

    /// A fix `east_m` metres east of the origin (small-angle, exact enough here).
    fn fix(stamp_ms: i64, east_m: f64) -> Event {
        let lon = LON0 + (east_m / (6_378_137.0 * LAT0.to_radians().cos())).to_degrees();
        Event::Gnss { stamp_ns: stamp_ms * MS, lat: LAT0, lon, alt: 100.0, status: GNSS_STATUS_FIX, covariance: None }
    }

    fn gnss(stamp_ms: i64, lat: f64, lon: f64, alt: f64) -> Event {
        Event::Gnss { stamp_ns: stamp_ms * MS, lat, lon, alt, status: GNSS_STATUS_FIX, covariance: None }
    }

    /// Run events through a gate: what reaches the engine (stamps in ms) and the verdicts.
    fn through(gate: &mut Gate, events: &[Event]) -> (Vec<i64>, Vec<Verdict>) {
        let (mut passed, mut verdicts) = (Vec::new(), Vec::new());
        for e in events {
            let mut rel = Vec::new();
            let v = gate.admit(e, &mut rel);
            passed.extend(rel.iter().map(|e| e.stamp_ns() / MS));
            if v == Verdict::Pass {
                passed.push(e.stamp_ns() / MS);
            }
            verdicts.push(v);
        }
        let mut rel = Vec::new();
        gate.flush(&mut rel);
        passed.extend(rel.iter().map(|e| e.stamp_ns() / MS));
        (passed, verdicts)
    }

    #[test]
    fn default_limits_are_valid_and_bad_ones_are_named() {
        Limits::default().validate().unwrap();
        let bad = [
            (Limits { gyro_range: -1.0, ..Default::default() }, "gyro range"),
            (Limits { gyro_range: f64::NAN, ..Default::default() }, "gyro range"),
            (Limits { accel_range: 1e40, ..Default::default() }, "accel range"),
            (Limits { gnss_max_speed: 0.0, ..Default::default() }, "speed"),
            (Limits { altitude_min: 10.0, altitude_max: 5.0, ..Default::default() }, "altitude"),
            (Limits { altitude_max: f64::INFINITY, ..Default::default() }, "altitude"),
            (Limits { gnss_static_radius: -0.1, ..Default::default() }, "still radius"),
            (Limits { stuck_samples: 1_000_000, ..Default::default() }, "stuck"),
        ];
        for (l, needle) in bad {
            let e = l.validate().unwrap_err();
            assert!(e.contains(needle), "{e}");
        }
    }

    #[test]
    fn imu_range_table() {
        let l = Limits::default();
        let rest = ([0.0, 0.0, 9.81], [0.0; 3]);
        assert_eq!(imu_violation(&rest.0, &rest.1, &l), None);
        // every channel, at, just above and far beyond its limit, both signs
        for c in 0..6 {
            let limit = if c < 3 { l.accel_range } else { l.gyro_range };
            for (value, bad) in [
                (limit, false),
                (-limit, false),
                (limit * (1.0 + 1e-12), true),
                (-limit * 1.5, true),
                (1e30, true),
                (-1e300, true),
                (f64::MAX, true),
                (f64::NAN, false),
                (f64::INFINITY, false),
            ] {
                let mut v = [0.0, 0.0, 9.81, 0.0, 0.0, 0.0];
                v[c] = value;
                let got = imu_violation(&[v[0], v[1], v[2]], &[v[3], v[4], v[5]], &l);
                assert_eq!(got.is_some(), bad, "channel {c} value {value}");
                if let Some(g) = got {
                    assert_eq!((g.channel, g.value, g.limit), (c, value, limit));
                    assert!(g.to_string().contains(IMU_CHANNELS[c]), "{g}");
                }
            }
        }
        // the first offending channel is named; f32 overflow is said
        let g = imu_violation(&[0.0, 200.0, 0.0], &[1e300, 0.0, 0.0], &l).unwrap();
        assert_eq!(g.channel, 1);
        let g = imu_violation(&[0.0; 3], &[1e300, 0.0, 0.0], &l).unwrap();
        assert!(g.to_string().contains("not representable in f32"), "{g}");
        // a user range up to the cap: still finite in f32
        let wide = Limits { gyro_range: MAX_SENSOR_RANGE, ..Default::default() };
        assert_eq!(imu_violation(&[0.0; 3], &[9e5, 0.0, 0.0], &wide), None);
        assert!(imu_violation(&[0.0; 3], &[1.1e6, 0.0, 0.0], &wide).is_some());
    }

    #[test]
    fn f32_representability() {
        for (v, ok) in [(0.0, true), (3.4e38, true), (3.5e38, false), (-1e39, false), (1e300, false), (f64::NAN, false), (f64::INFINITY, false)] {
            assert_eq!(fits_f32(v), ok, "{v}");
        }
    }

    #[test]
    fn gnss_range_table() {
        let l = Limits::default();
        for (lat, lon, alt, bad) in [
            (49.0, 8.4, 100.0, None),
            (90.0, 180.0, 20000.0, None),
            (-90.0, -180.0, -1000.0, None),
            (90.0001, 8.4, 100.0, Some("latitude")),
            (-91.0, 8.4, 100.0, Some("latitude")),
            (58.0, 8.4, 100.0, None),
            (49.0, 180.5, 100.0, Some("longitude")),
            (49.0, -1e300, 100.0, Some("longitude")),
            (49.0, 8.4, 1e300, Some("altitude")),
            (49.0, 8.4, -1000.5, Some("altitude")),
            (49.0, 8.4, 20001.0, Some("altitude")),
            (f64::NAN, 8.4, 1e300, Some("altitude")),
            (f64::NAN, f64::NAN, f64::NAN, None),
            (49.0, 8.4, f64::INFINITY, None),
        ] {
            assert_eq!(gnss_violation(lat, lon, alt, &l).map(|v| v.field), bad, "{lat} {lon} {alt}");
        }
        let air = Limits { altitude_max: 1e5, ..Default::default() };
        assert_eq!(gnss_violation(49.0, 8.4, 50_000.0, &air), None);
    }

    #[test]
    fn jump_allowance_grows_with_time_and_noise() {
        let l = Limits::default();
        assert!((jump_allowance(100 * MS, 0.0, 0.0, &l) - 20.0).abs() < 1e-9);
        assert!((jump_allowance(1_000 * MS, 3.0, 4.0, &l) - (100.0 + 10.0 + 25.0)).abs() < 1e-9);
        assert!((jump_allowance(-5, 0.0, 0.0, &l) - 10.0).abs() < 1e-9);
        let c = GnssCovariance::diagonal(1.0, 2.0);
        assert!((sigma_3d(Some(&c)) - 6.0f64.sqrt()).abs() < 1e-12);
        assert_eq!(sigma_3d(None), 0.0);
    }

    #[test]
    fn motion_statistics() {
        let l = Limits::default();
        let rest: Vec<[f64; 6]> = (0..100).map(resting).collect();
        let s = MotionStats::of(&rest);
        assert_eq!(s.samples, 100);
        assert!(!s.shows_motion(&l), "{s:?}");
        let turn: Vec<[f64; 6]> = (0..100).map(moving).collect();
        assert!(MotionStats::of(&turn).shows_motion(&l));
        // vibration without rotation
        let shake: Vec<[f64; 6]> = (0..100).map(|n| [0.0, if n % 2 == 0 { 1.0 } else { -1.0 }, 9.81, 0.0, 0.0, 0.0]).collect();
        let s = MotionStats::of(&shake);
        assert!((s.accel_std - 1.0).abs() < 1e-9 && s.shows_motion(&l), "{s:?}");
        // too few samples to tell
        assert!(!MotionStats::of(&turn[..5]).shows_motion(&l));
        assert_eq!(MotionStats::of(&[]), MotionStats::default());
    }

    #[test]
    fn stuck_tracker_runs() {
        let mut t = StuckTracker::default();
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        t.push(0, &a);
        assert_eq!((t.run, t.run_start()), ([1; 6], None));
        let mut b = a;
        b[4] = 7.0;
        t.push(1, &b);
        assert_eq!(t.run, [2, 2, 2, 2, 1, 2]);
        assert_eq!(t.run_start(), Some(0));
        for i in 2..5 {
            b[0] = i as f64;
            t.push(i, &b);
        }
        assert_eq!(t.run, [1, 5, 5, 5, 4, 5]);
        assert_eq!(t.stuck(4), Some(1));
        assert_eq!(t.stuck(5), None);
        assert_eq!(t.stuck(0), None, "0 switches the rule off");
    }

    #[test]
    fn out_of_range_imu_is_rejected_and_the_rest_passes_unchanged() {
        let mut g = Gate::new(Limits::default());
        let mut ev: Vec<Event> = (0..30).map(|n| imu(n * 10, moving(n))).collect();
        ev[5] = imu(50, [1e30; 6]);
        ev[6] = imu(60, { let mut v = moving(6); v[3] = 1e300; v });
        ev[7] = imu(70, { let mut v = moving(7); v[2] = -161.0; v });
        let (passed, verdicts) = through(&mut g, &ev);
        let expect: Vec<i64> = (0..30).filter(|n| !(5..8).contains(n)).map(|n| n * 10).collect();
        assert_eq!(passed, expect);
        assert_eq!(verdicts.iter().filter(|v| **v == Verdict::Reject).count(), 3);
        assert_eq!(g.count(WarningKind::ImuOutOfRange), 3);
        let w = g.take_warnings();
        assert!(w[1].message.contains("gyro_x") && w[1].message.contains("f32"), "{}", w[1].message);
        assert!(w[2].message.contains("accel_z"), "{}", w[2].message);
        assert_eq!(w[0].stamp_ns, 50 * MS);
    }

    #[test]
    fn a_stuck_channel_is_held_then_rejected_and_a_short_run_released() {
        let l = Limits { stuck_samples: 5, ..Default::default() };
        // a run of 4 repeats of gyro_x (5 equal values): held, then released when it changes
        let mut g = Gate::new(l.clone());
        let mut ev: Vec<Event> = (0..20).map(|n| imu(n * 10, moving(n))).collect();
        for (n, e) in ev.iter_mut().enumerate().take(10).skip(5) {
            let mut v = moving(n as i64);
            v[3] = 0.5;
            *e = imu(n as i64 * 10, v);
        }
        let mut held_seen = 0;
        let mut passed = Vec::new();
        for e in &ev {
            let mut rel = Vec::new();
            let v = g.admit(e, &mut rel);
            held_seen = held_seen.max(g.held());
            passed.extend(rel.iter().map(|e| e.stamp_ns() / MS));
            if v == Verdict::Pass {
                passed.push(e.stamp_ns() / MS);
            }
        }
        let mut rel = Vec::new();
        g.flush(&mut rel);
        passed.extend(rel.iter().map(|e| e.stamp_ns() / MS));
        assert_eq!(held_seen, 5, "the run (its first sample included) waits");
        assert_eq!(passed, (0..20).map(|n| n * 10).collect::<Vec<_>>(), "released in order, none lost");
        assert_eq!(g.count(WarningKind::ImuStuck), 0);

        // a run of 12 equal values: all rejected
        let mut g = Gate::new(l.clone());
        let mut ev: Vec<Event> = (0..30).map(|n| imu(n * 10, moving(n))).collect();
        for (n, e) in ev.iter_mut().enumerate().take(17).skip(5) {
            let mut v = moving(n as i64);
            v[5] = 30.0;
            *e = imu(n as i64 * 10, v);
        }
        let (passed, _) = through(&mut g, &ev);
        let expect: Vec<i64> = (0..30).filter(|n| !(5..17).contains(n)).map(|n| n * 10).collect();
        assert_eq!(passed, expect);
        assert_eq!(g.count(WarningKind::ImuStuck), 12);
        let w = g.take_warnings();
        assert!(w[0].message.contains("gyro_z") && w[0].message.contains("stuck or saturated"), "{}", w[0].message);
        assert_eq!(w.iter().map(|w| w.stamp_ns / MS).collect::<Vec<_>>(), (5..17).map(|n| n * 10).collect::<Vec<_>>());

        // every sample stuck: none passes; with the rule off, all pass (and none waits)
        let all: Vec<Event> = (0..50).map(|n| imu(n * 10, { let mut v = moving(n); v[3] = 30.0; v })).collect();
        let (passed, _) = through(&mut Gate::new(l.clone()), &all);
        assert!(passed.is_empty());
        let (passed, verdicts) = through(&mut Gate::new(Limits { stuck_samples: 0, ..l.clone() }), &all);
        assert_eq!(passed.len(), 50);
        assert!(verdicts.iter().all(|v| *v == Verdict::Pass));

        // a run still short at the end of the stream is released by flush
        let tail: Vec<Event> = (0..8).map(|n| imu(n * 10, { let mut v = moving(n); if n >= 5 { v[0] = 1.0; } v })).collect();
        let (passed, _) = through(&mut Gate::new(l), &tail);
        assert_eq!(passed, (0..8).map(|n| n * 10).collect::<Vec<_>>());
    }

    #[test]
    fn stale_or_nan_samples_behind_the_hold_are_dropped_as_the_engine_would() {
        let l = Limits { stuck_samples: 5, ..Default::default() };
        let mut g = Gate::new(l);
        let mut ev: Vec<Event> = (0..6).map(|n| imu(n * 10, { let mut v = moving(n); if n >= 3 { v[1] = 2.0; } v })).collect();
        ev.push(imu(45, moving(9))); // older than the newest
        ev.push(imu(50, moving(10))); // the newest's stamp
        ev.push(imu(55, [f64::NAN; 6]));
        ev.push(imu(60, moving(6)));
        let (passed, _) = through(&mut g, &ev);
        assert_eq!(passed, vec![0, 10, 20, 30, 40, 50, 60]);
        let kinds: Vec<WarningKind> = g.take_warnings().iter().map(|w| w.kind).collect();
        assert_eq!(kinds, vec![WarningKind::ImuOutOfOrder, WarningKind::ImuDuplicate, WarningKind::ImuNonFinite]);
        // with nothing waiting they go on to the engine; a flood of them holds nothing
        let mut g = Gate::new(Limits::default());
        let mut ev = vec![imu(0, moving(0)), imu(10, moving(1))];
        ev.extend((0..10_000).map(|_| imu(10, moving(2))));
        through(&mut g, &ev);
        assert!(g.held() <= 1);
    }

    #[test]
    fn a_teleported_fix_is_rejected_and_the_track_continues() {
        let mut g = Gate::new(Limits::default());
        let mut ev: Vec<Event> = (0..20).map(|k| fix(k * 100, k as f64 * 1.0)).collect();
        ev[8] = gnss(800, LAT0 + 9.0, LON0, 100.0);
        let (passed, _) = through(&mut g, &ev);
        assert_eq!(passed.len(), 19);
        assert!(!passed.contains(&800));
        assert_eq!(g.count(WarningKind::GnssSpeedOutlier), 1);
        let w = g.take_warnings();
        assert!(w[0].message.contains("m/s"), "{}", w[0].message);
        // a fast but possible track passes: 90 m/s
        let fast: Vec<Event> = (0..20).map(|k| fix(k * 100, k as f64 * 9.0)).collect();
        assert_eq!(through(&mut Gate::new(Limits::default()), &fast).0.len(), 20);
        // noisy fixes with a stated sigma: the allowance grows with it
        let sigma = 5.0;
        let noisy: Vec<Event> = (0..20)
            .map(|k| {
                let mut e = fix(k * 100, k as f64 + if k % 2 == 0 { 20.0 } else { -20.0 });
                if let Event::Gnss { covariance, .. } = &mut e {
                    *covariance = Some(GnssCovariance::diagonal(sigma, sigma));
                }
                e
            })
            .collect();
        assert_eq!(through(&mut Gate::new(Limits::default()), &noisy).0.len(), 20);
        let unstated: Vec<Event> = (0..20).map(|k| fix(k * 100, k as f64 + if k % 2 == 0 { 20.0 } else { -20.0 })).collect();
        assert!(through(&mut Gate::new(Limits::default()), &unstated).0.len() < 20);
    }

    #[test]
    fn a_track_that_jumps_and_stays_is_taken_back_after_the_reacquire_span() {
        let mut g = Gate::new(Limits::default());
        // from fix 10 on the receiver reports 5 km further east (and keeps moving 1 m per fix)
        let ev: Vec<Event> = (0..60).map(|k| fix(k * 100, k as f64 + if k >= 10 { 5000.0 } else { 0.0 })).collect();
        let (passed, _) = through(&mut g, &ev);
        // fixes 10..39 rejected (3 s of consistent outliers), 40 accepted as the new track
        let expect: Vec<i64> = (0..60).filter(|k| !(10..40).contains(k)).map(|k| k * 100).collect();
        assert_eq!(passed, expect);
        assert_eq!((g.count(WarningKind::GnssSpeedOutlier), g.count(WarningKind::GnssTrackReset)), (30, 1));
        // a bad first fix: the good track takes over after the same span
        let mut ev: Vec<Event> = (0..50).map(|k| fix(k * 100, k as f64)).collect();
        ev[0] = gnss(0, LAT0 - 9.0, LON0, 100.0);
        let mut g = Gate::new(Limits::default());
        let (passed, _) = through(&mut g, &ev);
        assert_eq!(passed[0], 0);
        assert_eq!(passed[1], 3100, "{passed:?}");
        assert_eq!(g.count(WarningKind::GnssTrackReset), 1);
    }

    #[test]
    fn gnss_out_of_range_outages_and_covariance_problems() {
        let mut g = Gate::new(Limits::default());
        let bad_cov = GnssCovariance { covariance: [-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], covariance_type: COVARIANCE_TYPE_DIAGONAL_KNOWN };
        let ev = vec![
            fix(0, 0.0),
            gnss(100, LAT0, LON0, 1e300),
            gnss(200, 91.0, LON0, 100.0),
            gnss(300, LAT0, 200.0, 100.0),
            Event::Gnss { stamp_ns: 400 * MS, lat: f64::NAN, lon: f64::NAN, alt: f64::NAN, status: GNSS_STATUS_NO_FIX, covariance: None },
            Event::Gnss { stamp_ns: 500 * MS, lat: LAT0, lon: LON0, alt: 100.0, status: GNSS_STATUS_FIX, covariance: Some(bad_cov) },
            fix(600, 6.0),
            fix(600, 6.0),
        ];
        let (passed, _) = through(&mut g, &ev);
        // outages, bad covariances and stale stamps are the engine's to handle
        assert_eq!(passed, vec![0, 400, 500, 600, 600]);
        assert_eq!(g.count(WarningKind::GnssOutOfRange), 3);
    }

    #[test]
    fn frozen_gnss_is_rejected_while_the_imu_moves_and_kept_at_rest() {
        for (imu_of, frozen) in [(moving as fn(i64) -> [f64; 6], true), (resting as fn(i64) -> [f64; 6], false)] {
            let mut g = Gate::new(Limits::default());
            let mut ev = Vec::new();
            for n in 0..300 {
                ev.push(imu(n * 10, imu_of(n)));
                if n % 10 == 0 {
                    ev.push(fix(n * 10, 0.0));
                }
            }
            let (passed, _) = through(&mut g, &ev);
            let fixes = passed.len() - 300;
            if frozen {
                assert_eq!(fixes, 1, "only the first fix of the still span");
                assert_eq!(g.count(WarningKind::GnssStatic), 29);
                let w = g.take_warnings();
                assert!(w[0].message.contains("IMU shows motion"), "{}", w[0].message);
            } else {
                assert_eq!((fixes, g.count(WarningKind::GnssStatic)), (30, 0));
            }
        }
        // frozen while moving, kept again once the vehicle has clearly stopped; a calm stretch
        // of motion (gyro between the thresholds) stays frozen
        let mut g = Gate::new(Limits::default());
        let mut ev = Vec::new();
        for n in 0..600 {
            let v = match n {
                0..=199 => moving(n),
                200..=399 => { let mut v = resting(n); v[5] = 0.03 + 1e-6 * n as f64; v }
                _ => resting(n),
            };
            ev.push(imu(n * 10, v));
            if n % 10 == 0 {
                ev.push(fix(n * 10, 0.0));
            }
        }
        let (_, verdicts) = through(&mut g, &ev);
        let fixes: Vec<Verdict> = ev.iter().zip(&verdicts).filter(|(e, _)| matches!(e, Event::Gnss { .. })).map(|(_, v)| *v).collect();
        assert_eq!(fixes[0], Verdict::Pass);
        assert!(fixes[1..40].iter().all(|v| *v == Verdict::Reject), "moving and calm: frozen");
        assert!(fixes[50..].iter().all(|v| *v == Verdict::Pass), "at rest for a second: kept");
        // a moving receiver is never still; the rule off keeps frozen fixes
        let mut ev = Vec::new();
        for n in 0..300 {
            ev.push(imu(n * 10, moving(n)));
            if n % 10 == 0 {
                ev.push(fix(n * 10, n as f64 * 0.08));
            }
        }
        assert_eq!(through(&mut Gate::new(Limits::default()), &ev).0.len(), 330);
        let frozen: Vec<Event> = ev.iter().map(|e| if let Event::Gnss { stamp_ns, .. } = e { fix(stamp_ns / MS, 0.0) } else { e.clone() }).collect();
        assert_eq!(through(&mut Gate::new(Limits { gnss_static_radius: 0.0, ..Default::default() }), &frozen).0.len(), 330);
    }

    fn frame(frame: usize, relative: Option<[f32; 6]>, window_start: usize) -> FrameOutput {
        FrameOutput {
            gnss_valid: true,
            window_start,
            ran_window: true,
            ..FrameOutput::bare(frame, frame as i64 * 100 * MS, Isometry3::identity(), relative)
        }
    }

    #[test]
    fn containment_composes_like_the_engine_and_recovers_after_non_finite_steps() {
        let step = |k: usize| [0.001 * k as f32, -0.002, 0.01, 1.0 + 0.01 * k as f32, 0.02, -0.01];
        let mut engine_pose = Isometry3::identity();
        let mut c = Containment::new(-25, 25);
        for n in 0..3000 {
            // a 20 rad/s burst reaches the engine around frames 10-12
            let g = if (1000..1030).contains(&n) { 20.0 } else { 0.1 };
            c.note(&imu(n, [0.0, 0.0, 9.81, g, 0.0, 0.0]));
        }
        let mut out = vec![frame(0, None, 0)];
        out.extend((1..=10).map(|k| frame(k, Some(step(k)), 0)));
        assert!(c.apply(&mut out).is_empty());
        for f in &out[1..] {
            engine_pose *= pose::pose_from_output(&step(f.frame));
            assert_eq!(f.pose, engine_pose, "bit for bit as the engine composes");
        }
        // frames 11-13 come out NaN / inf, 14 on finite again
        let mut later: Vec<FrameOutput> = (11..=20)
            .map(|k| {
                let mut r = step(k);
                if (11..=13).contains(&k) {
                    r[k % 6] = if k == 12 { f32::INFINITY } else { f32::NAN };
                }
                frame(k, Some(r), k - 10)
            })
            .collect();
        let w = c.apply(&mut later);
        assert_eq!((w.len(), c.contained(), c.finite()), (3, 3, 17));
        assert!(w.iter().all(|w| w.kind == WarningKind::NonFinitePose));
        assert!(w[0].message.contains("frame 11") && w[0].message.contains("20.000 rad/s"), "{}", w[0].message);
        assert!(w[0].message.contains("last finite step") && !w[0].message.contains("check the weights"), "{}", w[0].message);
        for f in &later {
            let held = (11..=13).contains(&f.frame);
            assert_eq!(f.relative, Some(if held { step(10) } else { step(f.frame) }));
            engine_pose *= pose::pose_from_output(&f.relative.unwrap());
            assert_eq!(f.pose, engine_pose);
            assert!(f.pose.translation.vector.iter().all(|v| v.is_finite()));
        }
        // nothing finite before: zero motion
        let mut c = Containment::new(0, 0);
        let mut out = vec![frame(0, None, 0), frame(1, Some([f32::NAN; 6]), 0)];
        let w = c.apply(&mut out);
        assert!(w[0].message.contains("zero motion") && w[0].message.contains("no IMU samples"), "{}", w[0].message);
        assert_eq!(out[1].pose, Isometry3::identity());
    }

    #[test]
    fn window_input_of_cached_pairs_names_the_extremes() {
        let mut a = vec![0.0f32; 2 * 11 * 6];
        a[6 * 3 + 4] = -20.0; // gyro y of a sample
        a[6 * 5 + 2] = 9.9;
        let b = vec![0.1f32; 11 * 6];
        let w = WindowInput::of_pairs([a.as_slice(), b.as_slice()], [true, false, true]);
        assert_eq!((w.imu_samples, w.gnss), (33, 2));
        assert!((w.max_gyro - 20.0).abs() < 1e-6 && (w.max_accel - 9.9).abs() < 1e-6, "{w:?}");
        let m = non_finite_message(7, 1_000_000_000, &[0.0, f32::NAN, 0.0, 0.0, 0.0, f32::INFINITY], true, 1, &w);
        assert!(m.contains("frame 7 at 1.000 s") && m.contains("(ry tz)") && m.contains("|gyro| up to 20.000 rad/s"), "{m}");
        assert!(m.contains("the IMU windows of its 2 pairs") && m.contains("2 pairs with a GNSS fix"), "{m}");
        assert!(m.contains("within the plausibility limits"), "{m}");
        let mut inf = b.clone();
        inf[3] = f32::INFINITY;
        let m = non_finite_message(7, 0, &[f32::NAN; 6], false, 1, &WindowInput::of_pairs([inf.as_slice()], []));
        assert!(m.contains("held non-finite values") && m.contains("zero motion"), "{m}");
    }

    #[test]
    fn contain_step_holds_the_last_finite_step() {
        let mut last = None;
        assert_eq!(contain_step(&[f32::NAN; 6], &mut last), ([0.0; 6], false));
        let a = [0.01, 0.0, 0.0, 1.0, 0.0, 0.0];
        assert_eq!(contain_step(&a, &mut last), (a, true));
        let mut b = a;
        b[4] = f32::INFINITY;
        assert_eq!(contain_step(&b, &mut last), (a, false));
        assert_eq!(last, Some(a));
    }

    /// Property: for random streams, the gate never lets through a sample outside the
    /// limits, never reorders what it passes, and loses nothing without a warning.
    #[test]
    fn random_streams_keep_order_and_account_for_every_sample() {
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut rnd = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        for case in 0..200 {
            let l = Limits { stuck_samples: (rnd() % 8) as usize, ..Default::default() };
            let mut g = Gate::new(l.clone());
            let mut ev = Vec::new();
            let mut prev = moving(0);
            for n in 0..150i64 {
                let r = rnd();
                let mut v = moving(n + case);
                match r % 10 {
                    0 => v[(r as usize / 10) % 6] = [1e30, -1e300, 36.0, 161.0, f64::MAX][(r as usize / 60) % 5],
                    1..=4 => v[(r as usize / 10) % 6] = prev[(r as usize / 10) % 6],
                    5 => v = prev,
                    _ => {}
                }
                prev = v;
                ev.push(imu(n * 10, v));
            }
            let (passed, _) = through(&mut g, &ev);
            assert!(passed.windows(2).all(|w| w[0] < w[1]), "order, case {case}");
            let rejected = g.count(WarningKind::ImuOutOfRange) + g.count(WarningKind::ImuStuck);
            assert_eq!(passed.len() as u64 + rejected, 150, "case {case}");
            for e in &ev {
                if passed.contains(&(e.stamp_ns() / MS)) {
                    if let Event::Imu { accel, gyro, .. } = e {
                        assert!(imu_violation(accel, gyro, &l).is_none());
                    }
                }
            }
            assert_eq!(g.held(), 0);
        }
    }
}
