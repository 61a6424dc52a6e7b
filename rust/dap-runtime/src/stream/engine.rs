//! The stream engine: sensor [`Event`]s in, one pose per camera frame out, with the numbers
//! of the offline stride-1 protocol (`python/dap/evaluate.py`) in `--offset-mode argmax`.
//!
//! The engine schedules, the model computes: the network's steps are [`DapPose`] methods
//! (`encode_visual_pair`, `encode_imu_candidates`, `align_pair`, `align_gnss`, `select`,
//! `fuse`, `decode_parts`); the engine owns the buffering, the caching, the choice of
//! candidate (argmax or robust) and what only a stream has: the DTA's stream context, the
//! camera-frame GNSS steps (`GnssFrame`, or with prior.camera_step "eskf" the stream's own
//! GNSS/INS filter `EskfFrame`, fed the chosen candidate's IMU window and each frame's fix
//! with its stated variances), the correction carried across windows, the pose
//! composition with the containment of a non-finite step (`containment`), and the
//! propagated covariance (`pose::propagate_covariance`).
//!
//! Per accepted camera frame f (index from 0, in arrival order):
//! 1. on arrival: decode, INTER_AREA resize to the model input, encode the visual pair
//!    (f-1, f) (cached);
//! 2. once the IMU look-ahead is there (see [`Lookahead`]): resample the J candidate IMU
//!    windows of pair f-1 from the grid (candidate j reads grid indices R(f-1)+j ..
//!    R(f-1)+R+j), their validity, the inertial features, `dta_v` (per pair: its target is
//!    the pair's visual feature) and the pair's GNSS input; all cached for the last N pairs;
//! 3. from frame S-1 on, per frame: the GNSS encoder and `dta_g` over the window (the causal
//!    GNSS transformer's features depend on the window start; with gnss.frame "camera" the
//!    encoder reads the cached pairs' camera-frame steps, zeros where a pair has no fix:
//!    `DapPose::gnss_encoder_input`), BCF and the decoder over the last N pairs; the first
//!    window emits frame 0 (identity) and all N poses, every later
//!    window the newest pair's pose, composed into absolute poses from identity at frame 0.
//!
//! Memory is bounded: the previous frame's image, the frames waiting for look-ahead
//! (at most [`EngineOptions::max_pending_frames`]), N cached pairs, IMU samples from the
//! oldest grid time still needed, GNSS fixes from the last resolved frame, the offset window.

use std::collections::{BTreeMap, VecDeque};
use std::time::Instant;

use nalgebra::Isometry3;

use super::buffers::{FrameGrid, ImuBuffer, ImuGap, ImuPush, ImuSample, Lookup, Ring, GRID_SNAP_NS};
use super::gnss::{pair_feature, GnssAt, GnssBuffer, GnssPush};
use super::offset::{nearest_candidate, RunningMedian};
use super::types::{
    BufferLens, EngineOptions, EngineStats, FrameOutput, Lookahead, OffsetMode, StageTimes, StreamError, StreamResult, Warning,
    WarningKind,
};
use crate::error::Error;
use crate::input::image::{self, ImageError};
use crate::input::{Event, GnssCovariance};
use crate::model::motion_prior::ResidualForm;
use crate::model::{CandidateShifts, DapPose, Window};
use crate::model::config::DtaContext;
use crate::model::dta::{guard_valid, StreamContext};
use crate::model::motion_prior;
use crate::model::gnss_frame::GnssFrame;
use crate::model::ins::{CameraStepSource, EskfFrame};
use crate::pose;
use crate::tensor::Tensor;

/// Nominal camera frame interval (docs/DESIGN.md section 2: ~10 Hz).
pub const NOMINAL_FRAME_NS: i64 = 100_000_000;

/// The source of the camera-frame GNSS steps (config prior.camera_step).
enum CameraSteps {
    Gnss(GnssFrame),
    Eskf(Box<EskfFrame>),
}


struct PendingFrame {
    index: usize,
    stamp: i64,
    visual: Tensor,
    times: StageTimes,
}

struct PairState {
    /// Pair k = frames (k, k+1).
    index: usize,
    /// Stamp (relative) of frame k+1.
    stamp: i64,
    visual: Vec<f32>,
    /// (J', L, 6) raw IMU windows of the encoded candidates.
    imu: Vec<f32>,
    /// (J', D_I) inertial features of the encoded candidates.
    inertial: Vec<f32>,
    valid: Vec<bool>,
    /// dta_v's choice (candidate index); with dta.context "window" the choice of the
    /// latest window that held the pair (set in run_window).
    shift_v: Option<usize>,
    /// (J') dta_v's raw per-pair similarities (what the window context averages).
    sim_v: Vec<f32>,
    /// Frame interval of the pair (s), for the motion prior.
    pair_dt: f32,
    robust_v: Option<f64>,
    robust_sel_v: Option<usize>,
    robust_g: Option<f64>,
    robust_sel_g: Option<usize>,
    gnss: [f32; 4],
    gnss_valid: bool,
    /// Stated covariance of the positions at frames k and k+1 (`GnssBuffer::accuracy_at`).
    gnss_accuracy: [Option<GnssCovariance>; 2],
    /// The GNSS step in camera k's frame (prior translation "gnss_step"; else zeros).
    gnss_cam: [f32; 3],
    /// The log-variance its source states (prior.camera_step "eskf": EskfFrame; else NaN).
    gnss_cam_log_var: f32,
    times: StageTimes,
}

/// A window's inputs gathered from the cached pairs (`StreamEngine::gather_window`).
struct WindowInputs {
    f_v: Tensor,
    f_i: Tensor,
    imu: Tensor,
    gnss: Tensor,
    valid: Vec<bool>,
    pair_dt: Vec<f32>,
    gnss_cam: Vec<f32>,
    gnss_cam_log_var: Vec<f32>,
}

/// The candidates a window's pairs use: dta_g's argmax (if any) and each branch's selection.
struct Selected<'s> {
    shift_g: Option<&'s [usize]>,
    sel_v: &'s [usize],
    sel_g: Option<&'s [usize]>,
}

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}

/// The stream engine for one model (see the module docs).
pub struct Engine<'m> {
    model: &'m DapPose,
    opts: EngineOptions,
    per_frame: usize,
    n_pairs: usize,
    /// Candidate shifts encoded per pair (only 0 without DTA): index i is shift min + i.
    shifts: CandidateShifts,
    height: usize,
    width: usize,
    origin: Option<i64>,
    newest_event: Option<i64>,
    ended: bool,
    grid: FrameGrid,
    imu: ImuBuffer,
    gnss: GnssBuffer,
    last_frame_stamp: Option<i64>,
    frame0_stamp: Option<i64>,
    prev_image: Option<Tensor>,
    pending: VecDeque<PendingFrame>,
    pairs: Ring<PairState>,
    /// (frame index, position, its stated covariance) of the frame whose GNSS position was
    /// resolved last.
    last_position: Option<(usize, Option<[f64; 3]>, Option<GnssCovariance>)>,
    history_v: RunningMedian,
    history_g: RunningMedian,
    /// dta.context "stream": dta_v's decayed score sums over every pair so far.
    stream_v: Option<StreamContext>,
    /// prior translation "gnss_step": the stream's orientation and heading fit (and with
    /// prior.camera_step "eskf" its GNSS/INS filter).
    gnss_frame: Option<CameraSteps>,
    /// The latest medians of history_v / history_g.
    robust_now: (Option<f64>, Option<f64>),
    pose: Isometry3<f64>,
    /// The absolute pose's error covariance (decoder.covariance models; pose::propagate_covariance).
    covariance: nalgebra::Matrix6<f64>,
    emitted_window: bool,
    /// prior.residual_form "differenced": the correction emitted with the newest pair and
    /// that pair's Euler angles.
    carried_correction: Option<([f32; 3], [f32; 3])>,
    /// The last finite relative pose composed (a non-finite one is replaced by it:
    /// stream::containment::contain_step).
    last_finite_step: Option<[f32; 6]>,
    warnings: VecDeque<Warning>,
    counts: BTreeMap<WarningKind, u64>,
    stats: EngineStats,
}

impl<'m> Engine<'m> {
    pub fn new(model: &'m DapPose, opts: EngineOptions) -> Self {
        let c = &model.config;
        let per_frame = c.imu_per_frame;
        Self {
            model,
            per_frame,
            n_pairs: c.n_pairs(),
            shifts: model.encoded_shifts(),
            height: c.image_height,
            width: c.image_width,
            origin: None,
            newest_event: None,
            ended: false,
            grid: FrameGrid::new(per_frame, NOMINAL_FRAME_NS as f64),
            imu: ImuBuffer::new(opts.imu_period_ns, opts.max_interpolated_gap),
            gnss: GnssBuffer::new(opts.gnss_max_interval_ns),
            last_frame_stamp: None,
            frame0_stamp: None,
            prev_image: None,
            pending: VecDeque::new(),
            pairs: Ring::new(c.n_pairs()),
            last_position: None,
            history_v: RunningMedian::new(opts.offset_window),
            history_g: RunningMedian::new(opts.offset_window),
            stream_v: match model.dta_v.as_ref().map(|d| d.context) {
                Some(DtaContext::Stream { memory_pairs }) => Some(StreamContext::new(memory_pairs, model.encoded_shifts().len())),
                _ => None,
            },
            gnss_frame: model.config.needs_gnss_cam().then(|| match model.config.camera_step {
                CameraStepSource::Gnss => CameraSteps::Gnss(GnssFrame::default()),
                CameraStepSource::Eskf => CameraSteps::Eskf(Box::default()),
            }),
            robust_now: (None, None),
            pose: Isometry3::identity(),
            covariance: nalgebra::Matrix6::zeros(),
            emitted_window: false,
            carried_correction: None,
            last_finite_step: None,
            warnings: VecDeque::new(),
            counts: BTreeMap::new(),
            stats: EngineStats::default(),
            opts,
        }
    }

    pub fn model(&self) -> &DapPose {
        self.model
    }

    pub fn options(&self) -> &EngineOptions {
        &self.opts
    }

    pub fn stats(&self) -> &EngineStats {
        &self.stats
    }

    /// Warnings per kind so far.
    pub fn warning_counts(&self) -> &BTreeMap<WarningKind, u64> {
        &self.counts
    }

    /// The queued warnings (oldest first), emptying the queue.
    pub fn take_warnings(&mut self) -> Vec<Warning> {
        self.warnings.drain(..).collect()
    }

    /// Current buffer lengths.
    pub fn buffer_lens(&self) -> BufferLens {
        BufferLens {
            imu: self.imu.len(),
            gnss: self.gnss.len(),
            pending_frames: self.pending.len(),
            pairs: self.pairs.len(),
            grid_frames: self.grid.len(),
            offset_window: self.history_v.len().max(self.history_g.len()),
        }
    }

    /// Current running offset estimates (samples) of dta_v and dta_g (None before the first
    /// pair / window, or when the head does not exist).
    pub fn robust_offsets(&self) -> (Option<f64>, Option<f64>) {
        (self.robust_now.0, self.robust_now.1)
    }

    /// Stream time of the IMU look-ahead a frame waits for (offset_max samples; `Exact`
    /// waits for the frame that fixes those grid times, up to one frame more).
    pub fn lookahead_ns(&self) -> i64 {
        self.shifts.max.max(0) * self.opts.imu_period_ns
    }

    fn warn(&mut self, kind: WarningKind, rel_stamp: i64, message: String) {
        *self.counts.entry(kind).or_default() += 1;
        if self.warnings.len() >= self.opts.max_queued_warnings.max(1) {
            self.warnings.pop_front();
        }
        let stamp_ns = self.origin.unwrap_or(0).saturating_add(rel_stamp);
        self.warnings.push_back(Warning { kind, stamp_ns, message });
    }

    fn abs(&self, rel: i64) -> i64 {
        self.origin.unwrap_or(0).saturating_add(rel)
    }

    fn secs(&self, rel: i64) -> String {
        format!("{:.3} s", self.abs(rel) as f64 * 1e-9)
    }

    /// Feed one event; returns the frames whose poses became available.
    pub fn push(&mut self, event: &Event) -> StreamResult<Vec<FrameOutput>> {
        if self.ended {
            return Err(StreamError::Finished);
        }
        let stamp = event.stamp_ns();
        let origin = *self.origin.get_or_insert(stamp);
        let t = stamp.saturating_sub(origin);
        match event {
            Event::Imu { accel, gyro, .. } => self.on_imu(t, [accel[0], accel[1], accel[2], gyro[0], gyro[1], gyro[2]]),
            Event::Gnss { lat, lon, alt, covariance, .. } => {
                self.on_gnss(t, *lat, *lon, *alt, event.is_gnss_outage(), *covariance)
            }
            Event::Image { width, height, encoding, step, data, .. } => {
                self.on_image(t, stamp, *encoding, *width, *height, *step, data)?
            }
        }
        self.newest_event = Some(self.newest_event.map_or(t, |n| n.max(t)));
        let out = self.advance()?;
        self.stats.peak = self.stats.peak.max(self.buffer_lens());
        Ok(out)
    }

    /// End of stream: complete the waiting frames with the candidates masked as at a sequence
    /// end (grid times past the last IMU sample are invalid), emit their poses.
    pub fn finish(&mut self) -> StreamResult<Vec<FrameOutput>> {
        if self.ended {
            return Ok(Vec::new());
        }
        self.ended = true;
        let out = self.advance()?;
        let frames = self.grid.count();
        if !self.emitted_window && frames > 0 {
            let msg = format!(
                "the stream ended after {frames} camera frame(s); a window needs {} frames, so no pose was produced",
                self.n_pairs + 1
            );
            self.warn(WarningKind::ShortStream, self.last_frame_stamp.unwrap_or(0), msg);
        }
        self.stats.peak = self.stats.peak.max(self.buffer_lens());
        Ok(out)
    }

    fn on_imu(&mut self, t: i64, values: [f64; 6]) {
        self.stats.imu_in += 1;
        match self.imu.push(ImuSample { stamp: t, values }) {
            ImuPush::Accepted(gap) => {
                self.stats.imu_accepted += 1;
                if let Some(g) = gap {
                    self.report_gap(g);
                }
            }
            ImuPush::Duplicate => {
                self.stats.imu_dropped += 1;
                self.warn(WarningKind::ImuDuplicate, t, format!("IMU sample at {} repeats the previous stamp: dropped", self.secs(t)));
            }
            ImuPush::OutOfOrder => {
                self.stats.imu_dropped += 1;
                let newest = self.imu.newest_stamp().unwrap_or(t);
                let msg = format!(
                    "IMU sample at {} is {:.1} ms older than the newest one: dropped",
                    self.secs(t),
                    (newest - t) as f64 * 1e-6
                );
                self.warn(WarningKind::ImuOutOfOrder, t, msg);
            }
            ImuPush::NonFinite => {
                self.stats.imu_dropped += 1;
                let msg = format!("IMU sample at {} has a NaN or infinite value {values:?}: dropped (a gap)", self.secs(t));
                self.warn(WarningKind::ImuNonFinite, t, msg);
            }
        }
        if self.grid.is_empty() {
            // no frame yet: keep what the first pair's most negative candidates may need
            let keep = (self.shifts.min.abs() + 2 * self.per_frame as i64 + 2) * 2 * self.opts.imu_period_ns;
            self.imu.prune_older_than(keep);
        }
        self.imu.cap_len(self.opts.max_imu_samples);
    }

    fn report_gap(&mut self, g: ImuGap) {
        let span_ms = (g.to - g.from) as f64 * 1e-6;
        if g.interpolated {
            let msg = format!(
                "IMU gap of {} sample(s) ({span_ms:.1} ms between stamps) after {}: interpolated",
                g.missing,
                self.secs(g.from)
            );
            self.warn(WarningKind::ImuGapInterpolated, g.to, msg);
        } else {
            let msg = format!(
                "IMU gap of {} samples ({span_ms:.1} ms between stamps) after {}: candidate windows reaching into it are \
                 invalid",
                g.missing,
                self.secs(g.from)
            );
            self.warn(WarningKind::ImuGap, g.to, msg);
        }
    }

    fn on_gnss(&mut self, t: i64, lat: f64, lon: f64, alt: f64, outage: bool, covariance: Option<GnssCovariance>) {
        self.stats.gnss_in += 1;
        // a fix's stated covariance must be usable; an outage's is ignored
        let covariance = if outage { None } else { covariance };
        if let Some(Err(why)) = covariance.map(|c| c.check()) {
            self.stats.gnss_dropped += 1;
            self.warn(WarningKind::GnssBadCovariance, t, format!("GNSS fix at {}: {why}: dropped", self.secs(t)));
            return;
        }
        match self.gnss.push_with_accuracy(t, lat, lon, alt, outage, covariance) {
            GnssPush::Accepted => {}
            GnssPush::Duplicate => {
                self.stats.gnss_dropped += 1;
                self.warn(WarningKind::GnssDuplicate, t, format!("GNSS fix at {} repeats the previous stamp: dropped", self.secs(t)));
            }
            GnssPush::OutOfOrder => {
                self.stats.gnss_dropped += 1;
                self.warn(WarningKind::GnssOutOfOrder, t, format!("GNSS fix at {} is older than the newest one: dropped", self.secs(t)));
            }
        }
        if self.grid.is_empty() {
            self.gnss.prune_older_than(2 * self.opts.gnss_max_interval_ns);
        }
        self.gnss.cap_len(self.opts.max_gnss_fixes);
    }

    #[allow(clippy::too_many_arguments)]
    fn on_image(
        &mut self,
        t: i64,
        abs_stamp: i64,
        encoding: crate::input::ImageEncoding,
        width: u32,
        height: u32,
        step: u32,
        data: &[u8],
    ) -> StreamResult<()> {
        self.stats.frames_in += 1;
        if let Some(last) = self.last_frame_stamp {
            if t <= last {
                self.stats.frames_dropped += 1;
                let what = if t == last { "repeats the previous frame's stamp" } else { "is older than the previous frame" };
                self.warn(WarningKind::FrameOutOfOrder, t, format!("camera frame at {} {what}: dropped", self.secs(t)));
                return Ok(());
            }
        }
        let start = Instant::now();
        let img = match image::prepare(encoding, width, height, step, data, self.height, self.width) {
            Ok(img) => img,
            Err(e @ ImageError::Upscale { .. }) => return Err(StreamError::Image { stamp_ns: abs_stamp, source: e }),
            Err(e) => {
                self.stats.frames_dropped += 1;
                self.warn(WarningKind::FrameUndecodable, t, format!("camera frame at {}: {e}: dropped", self.secs(t)));
                return Ok(());
            }
        };
        let frame = Tensor::new(image::to_chw_f32(&img), &[3, self.height, self.width])?;
        let mut times = StageTimes { decode_ms: ms(start), ..Default::default() };
        let index = self.grid.push(t);
        self.last_frame_stamp = Some(t);
        if let Some(prev) = self.prev_image.take() {
            let start = Instant::now();
            let visual = self.model.encode_visual_pair(&prev, &frame)?;
            times.visual_ms = ms(start);
            self.pending.push_back(PendingFrame { index, stamp: t, visual, times });
        } else {
            self.frame0_stamp = Some(t);
        }
        self.prev_image = Some(frame);
        Ok(())
    }

    /// Is pending frame `f` complete? Some(forced) when it is.
    fn ready(&self, f: usize) -> Option<bool> {
        if self.ended {
            return Some(false);
        }
        let m = (self.per_frame * f) as i64 + self.shifts.max;
        let (t, exact) = self.grid.time(m)?;
        let covered = self.imu.newest_stamp().is_some_and(|s| s as f64 >= t - GRID_SNAP_NS);
        if covered && (exact || self.opts.lookahead == Lookahead::Extrapolate) {
            return Some(false);
        }
        let newest = self.newest_event.unwrap_or(i64::MIN) as f64;
        (newest > t + self.opts.input_timeout_ns as f64).then_some(true)
    }

    fn advance(&mut self) -> StreamResult<Vec<FrameOutput>> {
        let mut out = Vec::new();
        while let Some(front) = self.pending.front() {
            let overflow = self.pending.len() > self.opts.max_pending_frames.max(1);
            let forced = match self.ready(front.index) {
                Some(forced) => forced,
                None if overflow => true,
                None => break,
            };
            let Some(frame) = self.pending.pop_front() else { break };
            if forced {
                self.stats.forced_completions += 1;
                if overflow {
                    let msg = format!(
                        "more than {} frames wait for IMU look-ahead: frame {} completed with the IMU there is",
                        self.opts.max_pending_frames, frame.index
                    );
                    self.warn(WarningKind::PendingOverflow, frame.stamp, msg);
                }
            }
            out.extend(self.complete(frame, forced)?);
        }
        Ok(out)
    }

    fn grid_time(&self, m: i64) -> StreamResult<f64> {
        self.grid
            .time(m)
            .map(|(t, _)| t)
            .ok_or_else(|| StreamError::Model(Error::invalid("stream", format!("IMU grid index {m} outside the retained frames"))))
    }

    /// Candidate windows of pair k: ((J', L, 6) values, validity, any large-gap sample per
    /// candidate).
    fn candidates(&self, k: usize) -> StreamResult<(Vec<f32>, Vec<bool>, Vec<bool>)> {
        let r = self.per_frame as i64;
        let base = r * k as i64;
        let (lo, hi) = (base + self.shifts.min, base + r + self.shifts.max);
        let mut samples = Vec::with_capacity((hi - lo + 1) as usize);
        for m in lo..=hi {
            samples.push(self.imu.lookup(self.grid_time(m)?));
        }
        let jn = self.shifts.len();
        let l = self.model.config.imu_window();
        let mut data = Vec::with_capacity(jn * l * 6);
        let mut valid = vec![true; jn];
        let mut in_gap = vec![false; jn];
        for i in 0..jn {
            for &(v, status) in &samples[i..i + l] {
                data.extend(v.iter().map(|&x| x as f32));
                valid[i] &= status.is_valid();
                in_gap[i] |= status == Lookup::Gap;
            }
        }
        Ok((data, valid, in_gap))
    }

    fn position(&self, rel_stamp: i64) -> Option<[f64; 3]> {
        match self.gnss.at(rel_stamp) {
            GnssAt::Fix(p) | GnssAt::Interpolated(p) => Some(p),
            GnssAt::Outage => None,
        }
    }

    fn complete(&mut self, frame: PendingFrame, forced: bool) -> StreamResult<Vec<FrameOutput>> {
        let k = frame.index - 1;
        let mut times = frame.times;
        let start = Instant::now();
        let (imu, valid, in_gap) = self.candidates(k)?;
        let jn = valid.len();
        let imu = Tensor::new(imu, &[jn, self.model.config.imu_window(), 6])?;
        let inertial = self.model.encode_imu_candidates(&imu)?;
        times.inertial_ms = ms(start);
        let n_valid = valid.iter().filter(|&&v| v).count();
        if forced && n_valid < jn {
            let msg = format!(
                "frame {} at {}: the IMU did not arrive in time; {} of {jn} candidate windows are missing",
                frame.index,
                self.secs(frame.stamp),
                jn - n_valid
            );
            self.warn(WarningKind::ImuLate, frame.stamp, msg);
        }

        // the pair's frame interval (the prior and a rotation-scored DTA integrate over it)
        let t_prev_frame = self.grid.stamp(k).or(if k == 0 { self.frame0_stamp } else { None });
        let pair_dt = match t_prev_frame {
            Some(t0) if frame.stamp > t0 => ((frame.stamp - t0) as f64 * 1e-9) as f32,
            _ => self.model.config.nominal_pair_dt(),
        };

        // dta_v: its target is the pair's own visual feature, so it runs once per pair
        let start = Instant::now();
        let rotvecs = if self.model.rotation_dta() {
            Some(crate::model::motion_prior::candidate_rotvecs(imu.data(), jn, pair_dt)?)
        } else {
            None
        };
        let pair_alignment = self.model.align_pair(&frame.visual, &inertial, &valid, rotvecs.as_deref())?;
        let sim_v = pair_alignment.as_ref().map(|a| a.sim.data().to_vec()).unwrap_or_default();
        let own_choice = pair_alignment.and_then(|a| a.shift.first().copied());
        let shift_v = self.choose_v(&sim_v, &valid, own_choice)?;
        times.dta_v_ms = ms(start);
        self.warn_missing_candidates(k, &frame, &in_gap, n_valid);

        let (robust_v, robust_sel_v) = match shift_v {
            Some(a) => {
                let med = self.history_v.push(self.shifts.shift(a));
                self.robust_now.0 = Some(med);
                (Some(med), Some(nearest_candidate(med, self.shifts, &valid)))
            }
            None => (None, None),
        };

        let (gnss, gnss_valid, prev_accuracy, cur, cur_accuracy) = self.pair_gnss(k, &frame);
        let robust = self.opts.offset_mode == OffsetMode::Robust;
        let chosen = if robust { robust_sel_v.or(shift_v) } else { shift_v }.unwrap_or(0);
        let (gnss_cam, gnss_cam_log_var) =
            self.camera_step(&imu, rotvecs.as_deref(), chosen, pair_dt, &gnss, gnss_valid, cur, cur_accuracy)?;

        self.pairs.push(PairState {
            index: k,
            stamp: frame.stamp,
            visual: frame.visual.into_data(),
            imu: imu.into_data(),
            inertial: inertial.into_data(),
            valid,
            shift_v,
            sim_v,
            pair_dt,
            robust_v,
            robust_sel_v,
            robust_g: None,
            robust_sel_g: None,
            gnss,
            gnss_valid,
            gnss_accuracy: [prev_accuracy, cur_accuracy],
            gnss_cam,
            gnss_cam_log_var,
            times,
        });
        self.stats.pairs += 1;

        // what the next pair needs: grid indices from R (k+1) + shifts.min, positions after this frame
        let next_lo = (self.per_frame * (k + 1)) as i64 + self.shifts.min;
        let t_next = self.grid_time(next_lo)?;
        self.imu.prune_before(t_next - GRID_SNAP_NS);
        self.grid.prune_before(next_lo.div_euclid(self.per_frame as i64).max(0) as usize);
        self.gnss.prune_before(frame.stamp);

        if self.pairs.len() == self.n_pairs {
            self.run_window()
        } else {
            Ok(Vec::new())
        }
    }

    /// dta_v's choice of a pair as soon as it is known: None with the window context (the
    /// window makes it, run_window), the stream context's argmax once the pair's scores
    /// joined the stream's sums, else the pair's own (`own_choice`).
    fn choose_v(&mut self, sim_v: &[f32], valid: &[bool], own_choice: Option<usize>) -> StreamResult<Option<usize>> {
        let jn = valid.len();
        let context = self.model.dta_v.as_ref().map(|d| d.context);
        Ok(match (context, self.stream_v.as_mut(), self.model.dta_v.as_ref()) {
            (Some(DtaContext::Window), _, _) => None,
            (Some(DtaContext::Stream { memory_pairs }), Some(ctx), Some(dta_v)) => {
                let guarded = guard_valid(valid, jn);
                let mut scores = ctx.push(sim_v, &guarded)?;
                if !scores.iter().all(|v| v.is_finite()) {
                    // a non-finite score would stay in the decayed sums for good: start afresh
                    *ctx = StreamContext::new(memory_pairs, jn);
                    scores = vec![0.0; jn];
                }
                dta_v.select(&Tensor::new(scores, &[1, 1, jn])?, Some(valid))?.first().copied()
            }
            _ => own_choice,
        })
    }

    /// Warnings for the candidates the IMU could not supply: a large gap over the expected
    /// one, or no valid candidate at all.
    fn warn_missing_candidates(&mut self, k: usize, frame: &PendingFrame, in_gap: &[bool], n_valid: usize) {
        let jn = in_gap.len();
        if in_gap.iter().any(|&g| g) {
            self.stats.pairs_with_gap += 1;
            let expected = self.robust_now.0.or(self.robust_now.1).unwrap_or(0.0);
            let ei = nearest_candidate(expected, self.shifts, &vec![true; jn]);
            if in_gap[ei] {
                let msg = format!(
                    "pair {k} (frame {}): a large IMU gap covers the expected candidate (shift {}); the pose uses the {n_valid} \
                     valid candidate(s)",
                    frame.index,
                    self.shifts.shift(ei)
                );
                self.warn(WarningKind::CandidateInGap, frame.stamp, msg);
            }
        }
        if n_valid == 0 && self.model.use_dta() {
            let msg = format!(
                "pair {k} (frame {}): no valid IMU candidate; DTA chooses among all of them (as the model does)",
                frame.index
            );
            self.warn(WarningKind::NoValidCandidate, frame.stamp, msg);
        }
    }

    /// The GNSS input of pair k: its row and validity from the positions at both frame
    /// stamps, their stated accuracies, and frame k+1's position.
    #[allow(clippy::type_complexity)]
    fn pair_gnss(
        &mut self,
        k: usize,
        frame: &PendingFrame,
    ) -> ([f32; 4], bool, Option<GnssCovariance>, Option<[f64; 3]>, Option<GnssCovariance>) {
        let (prev, prev_accuracy) = match self.last_position {
            Some((i, p, a)) if i == k => (p, a),
            _ => {
                let t_prev = self.grid.stamp(k).or(if k == 0 { self.frame0_stamp } else { None });
                let p = t_prev.and_then(|t| self.position(t));
                (p, t_prev.and_then(|t| p.and(self.gnss.accuracy_at(t))))
            }
        };
        let cur = self.position(frame.stamp);
        let cur_accuracy = cur.and(self.gnss.accuracy_at(frame.stamp));
        self.last_position = Some((frame.index, cur, cur_accuracy));
        let (gnss, gnss_valid) = pair_feature(prev, cur);
        if !gnss_valid {
            self.stats.gnss_outage_pairs += 1;
        }
        (gnss, gnss_valid, prev_accuracy, cur, cur_accuracy)
    }

    /// The pair's camera-frame GNSS step and the log-variance its source states (zeros and
    /// NaN without a "gnss_step" prior): the orientation so far turns it; then the pair's
    /// prior rotation (candidate `chosen`, the one its prior will use) joins the orientation.
    #[allow(clippy::too_many_arguments)]
    fn camera_step(
        &mut self,
        imu: &Tensor,
        rotvecs: Option<&[nalgebra::Vector3<f64>]>,
        chosen: usize,
        pair_dt: f32,
        gnss: &[f32; 4],
        gnss_valid: bool,
        cur: Option<[f64; 3]>,
        cur_accuracy: Option<GnssCovariance>,
    ) -> StreamResult<([f32; 3], f32)> {
        let l6 = self.model.config.imu_window() * 6;
        let Some(frame) = self.gnss_frame.as_mut() else {
            return Ok(([0.0; 3], f32::NAN));
        };
        let outside = || StreamError::Model(Error::shape("stream", format!("candidate {chosen} outside the pair's windows")));
        let window = imu.data().get(chosen * l6..(chosen + 1) * l6).ok_or_else(outside)?;
        // a rotation-scored DTA integrated every candidate already
        let rotvec = match rotvecs {
            Some(r) => *r.get(chosen).ok_or_else(outside)?,
            None => motion_prior::so3_log(&motion_prior::integrate_gyro(window, pair_dt, &motion_prior::r_cam_imu())?),
        };
        let rel = motion_prior::so3_exp(&rotvec);
        let enu_step = [gnss[0] as f64, gnss[1] as f64, gnss[2] as f64];
        Ok(match frame {
            CameraSteps::Gnss(frame) => (frame.step(&rel, enu_step, gnss_valid), f32::NAN),
            CameraSteps::Eskf(frame) => {
                // python's evaluator (sequence_gnss_cam): the chosen candidate's window, the
                // pair's interval, frame k+1's fix and its stated horizontal / vertical variances
                let window: Vec<f64> = window.iter().map(|&x| x as f64).collect();
                let stated = cur_accuracy.map(|a| [a.covariance[0], a.covariance[8]]);
                let c = frame.step(&rel, enu_step, gnss_valid, &window, pair_dt as f64, cur, stated)?;
                self.stats.eskf_restarts = frame.restarts();
                ([c[0] as f32, c[1] as f32, c[2] as f32], frame.step_log_var() as f32)
            }
        })
    }

    /// The pairs whose outputs this window emits from: all of the first window's, the
    /// newest one of every later window.
    fn first_new_pair(&self, first_window: bool) -> usize {
        if first_window { 0 } else { self.pairs.len().saturating_sub(1) }
    }

    /// The cached pairs gathered into the window's tensors.
    fn gather_window(&self) -> StreamResult<WindowInputs> {
        let model = self.model;
        let n = self.pairs.len();
        let (jn, l) = (self.shifts.len(), model.config.imu_window());
        // the cached features' widths (the model checks them in its steps)
        let (dv, di) = self.pairs.front().map_or((0, 0), |p| (p.visual.len(), p.inertial.len() / jn.max(1)));
        let mut f_v = Vec::with_capacity(n * dv);
        let mut f_i = Vec::with_capacity(n * jn * di);
        let mut imu = Vec::with_capacity(n * jn * l * 6);
        let mut valid = Vec::with_capacity(n * jn);
        let mut gnss = Vec::with_capacity(n * 4);
        for p in self.pairs.iter() {
            f_v.extend_from_slice(&p.visual);
            f_i.extend_from_slice(&p.inertial);
            imu.extend_from_slice(&p.imu);
            valid.extend_from_slice(&p.valid);
            gnss.extend_from_slice(&p.gnss);
        }
        Ok(WindowInputs {
            f_v: Tensor::new(f_v, &[1, n, dv])?,
            f_i: Tensor::new(f_i, &[1, n, jn, di])?,
            imu: Tensor::new(imu, &[1, n, jn, l, 6])?,
            gnss: Tensor::new(gnss, &[1, n, 4])?,
            valid,
            pair_dt: self.pairs.iter().map(|p| p.pair_dt).collect(),
            gnss_cam: self.pairs.iter().flat_map(|p| p.gnss_cam).collect(),
            gnss_cam_log_var: self.pairs.iter().map(|p| p.gnss_cam_log_var).collect(),
        })
    }

    /// dta_g's choices of the window's new pairs into the running median (robust offsets).
    fn record_gnss_shifts(&mut self, shift_g: &[usize], first_window: bool) {
        let from = self.first_new_pair(first_window);
        for (i, &a) in shift_g.iter().enumerate().skip(from) {
            let med = self.history_g.push(self.shifts.shift(a));
            self.robust_now.1 = Some(med);
            if let Some(p) = self.pairs.get_mut(i) {
                p.robust_g = Some(med);
                p.robust_sel_g = Some(nearest_candidate(med, self.shifts, &p.valid));
            }
        }
    }

    /// dta.context "window": pair i's choice is the argmax of the running mean of the cached
    /// pair similarities 0..=i of this window (python dta.window_context); the new pairs'
    /// choices go into the running median.
    fn window_context_choices(&mut self, valid: &[bool], first_window: bool) -> StreamResult<()> {
        let model = self.model;
        let Some(dta_v) = model.dta_v.as_ref().filter(|d| d.context == DtaContext::Window) else {
            return Ok(());
        };
        let (n, jn) = (self.pairs.len(), self.shifts.len());
        let sims: Vec<f32> = self.pairs.iter().flat_map(|p| p.sim_v.iter().copied()).collect();
        let ctx = crate::model::dta::window_context(&Tensor::new(sims, &[1, n, jn])?, Some(valid))?;
        let chosen = dta_v.select(&ctx, Some(valid))?;
        let from = self.first_new_pair(first_window);
        for (i, &c) in chosen.iter().enumerate() {
            let Some(p) = self.pairs.get_mut(i) else { continue };
            p.shift_v = Some(c);
            if i >= from {
                let med = self.history_v.push(self.shifts.shift(c));
                self.robust_now.0 = Some(med);
                p.robust_v = Some(med);
                p.robust_sel_v = Some(nearest_candidate(med, self.shifts, &p.valid));
            }
        }
        Ok(())
    }

    fn run_window(&mut self) -> StreamResult<Vec<FrameOutput>> {
        let model = self.model;
        let n = self.pairs.len();
        let first_window = !self.emitted_window;
        let WindowInputs { f_v, f_i, imu, gnss, valid, pair_dt, gnss_cam, gnss_cam_log_var } = self.gather_window()?;

        // GNSS features and dta_g: per window; with gnss.frame "camera" the encoder reads
        // the pairs' camera-frame steps (zeros where a pair has no fix), not the ENU rows
        let start = Instant::now();
        let camera_rows = if model.gnss_in_camera_frame() { Some(model.gnss_encoder_input(&gnss, Some(&gnss_cam))?) } else { None };
        let branch = model.align_gnss(&f_i, camera_rows.as_ref().unwrap_or(&gnss), Some(&valid))?;
        let gnss_ms = ms(start);
        let shift_g = branch.alignment.as_ref().map(|a| a.shift.as_slice());
        if let Some(am) = shift_g {
            self.record_gnss_shifts(am, first_window);
        }
        self.window_context_choices(&valid, first_window)?;

        // the candidate each branch uses: the model's argmax, or the running median's
        let robust = self.opts.offset_mode == OffsetMode::Robust;
        let sel_v: Vec<usize> = self
            .pairs
            .iter()
            .map(|p| if robust { p.robust_sel_v.or(p.shift_v) } else { p.shift_v }.unwrap_or(0))
            .collect();
        let sel_g: Option<Vec<usize>> = shift_g
            .map(|am| self.pairs.iter().zip(am).map(|(p, &a)| if robust { p.robust_sel_g.unwrap_or(a) } else { a }).collect());
        let start = Instant::now();
        let selection = model.select(&f_i, &imu, &sel_v, sel_g.as_deref())?;
        let window = Window {
            visual: &f_v,
            gnss_features: branch.features.as_ref(),
            align_v: &selection.align_v,
            align_g: selection.align_g.as_ref().unwrap_or(&selection.align_v),
            imu: &selection.imu,
            gnss: model.has_gnss().then_some(&gnss),
            pair_dt: Some(&pair_dt),
            gnss_cam: model.config.needs_gnss_cam().then_some(gnss_cam.as_slice()),
            gnss_cam_log_var: model.config.needs_gnss_cam_log_var().then_some(gnss_cam_log_var.as_slice()),
        };
        let bcf = model.fuse(&window)?;
        let bcf_ms = ms(start);
        let start = Instant::now();
        let decoded = model.decode_parts(&window, &bcf.fused)?;
        let decoder_ms = ms(start);
        let mut rel = decoded.pose.data().to_vec();
        if rel.len() != n * 6 {
            return Err(StreamError::Model(Error::shape("stream", format!("decoder output {:?}", decoded.pose.shape()))));
        }
        if model.config.residual_form.is_differenced() && decoded.correction.len() == n {
            let both_fixes = model.config.residual_form == ResidualForm::DifferencedFixes;
            self.carry_correction(&mut rel, &decoded.correction, first_window, both_fixes);
        }
        let selected = Selected { shift_g, sel_v: &sel_v, sel_g: sel_g.as_deref() };
        let out = self.emit_window(&rel, decoded.log_var.as_ref(), &selected, first_window, [gnss_ms, bcf_ms, decoder_ms]);
        self.emitted_window = true;
        self.stats.windows += 1;
        self.stats.poses_out += out.len() as u64;
        Ok(out)
    }

    /// The window's new pairs composed onto the stream's pose and covariance, as outputs
    /// (frame 0 too in the first window); `times_ms` (GNSS, BCF, decoder) go to the newest.
    fn emit_window(
        &mut self,
        rel: &[f32],
        log_vars: Option<&Tensor>,
        selected: &Selected<'_>,
        first_window: bool,
        times_ms: [f64; 3],
    ) -> Vec<FrameOutput> {
        let model = self.model;
        let n = self.pairs.len();
        let mut out = Vec::new();
        let window_start = self.pairs.front().map_or(0, |p| p.index);
        if first_window {
            let stamp = self.abs(self.frame0_stamp.unwrap_or(0));
            out.push(FrameOutput {
                window_start,
                covariance: log_vars.map(|_| [0.0; 36]),
                ..FrameOutput::bare(0, stamp, Isometry3::identity(), None)
            });
        }
        let from = self.first_new_pair(first_window);
        let use_dta = model.use_dta();
        let mut contained = Vec::new();
        for i in from..n {
            let Some(p) = self.pairs.get(i) else { continue };
            let raw = [rel[i * 6], rel[i * 6 + 1], rel[i * 6 + 2], rel[i * 6 + 3], rel[i * 6 + 4], rel[i * 6 + 5]];
            // a non-finite step is not composed: the last finite one stands in (warned below)
            let had_finite = self.last_finite_step.is_some();
            let (r, finite) = super::containment::contain_step(&raw, &mut self.last_finite_step);
            if !finite {
                let input = super::containment::WindowInput::of_pairs(
                    self.pairs.iter().map(|q| q.imu.as_slice()),
                    self.pairs.iter().map(|q| q.gnss_valid),
                );
                let stamp = self.origin.unwrap_or(0).saturating_add(p.stamp);
                let msg = super::containment::non_finite_message(p.index + 1, stamp, &raw, had_finite, window_start, &input);
                contained.push((p.stamp, msg));
            }
            let step = pose::pose_from_output(&r);
            self.pose *= step;
            let log_var = log_vars.and_then(|lv| lv.data().get(i * 6..i * 6 + 6)).map(|v| {
                let mut a = [0.0f32; 6];
                a.copy_from_slice(v);
                a
            });
            if let Some(lv) = log_var.as_ref().filter(|lv| finite && lv.iter().all(|v| v.is_finite())) {
                self.covariance = pose::propagate_covariance(&self.covariance, &step, lv);
            }
            let covariance = log_var.map(|_| {
                let mut c = [0.0f64; 36];
                for (k, v) in c.iter_mut().enumerate() {
                    *v = self.covariance[(k / 6, k % 6)];
                }
                c
            });
            let mut times = p.times;
            let last = i == n - 1;
            if last {
                [times.gnss_ms, times.bcf_ms, times.decoder_ms] = times_ms;
            }
            let shift = |idx: usize| self.shifts.shift(idx);
            out.push(FrameOutput {
                frame: p.index + 1,
                stamp_ns: self.origin.unwrap_or(0).saturating_add(p.stamp),
                pose: self.pose,
                relative: Some(r),
                shift_v: p.shift_v.map(shift),
                shift_g: selected.shift_g.map(|am| shift(am[i])),
                selected_v: use_dta.then(|| shift(selected.sel_v[i])),
                selected_g: selected.sel_g.map(|sg| shift(sg[i])),
                robust_v: p.robust_v,
                robust_g: p.robust_g,
                gnss_valid: p.gnss_valid,
                gnss_accuracy: p.gnss_accuracy,
                valid_candidates: p.valid.iter().filter(|&&v| v).count(),
                window_start,
                times,
                ran_window: last,
                log_var,
                covariance,
            });
        }
        for (t, msg) in contained {
            self.warn(WarningKind::NonFinitePose, t, msg);
        }
        out
    }

    /// prior.residual_form "differenced": the newest pair of a later window takes back the
    /// correction emitted for the pair before it (in the previous window), not this
    /// window's own, when it has a GNSS fix, so the emitted corrections cancel along the
    /// whole stream; in an outage the window's own step stands (python
    /// dap.evaluate.carry_corrections). `both_fixes` ("differenced_fixes"): only when the
    /// pair before it has a fix too. Keeps the newest emitted correction.
    fn carry_correction(&mut self, rel: &mut [f32], correction: &[[f32; 3]], first_window: bool, both_fixes: bool) {
        let n = correction.len();
        if !first_window && n >= 2 {
            let fix = |i: usize| self.pairs.get(i).is_some_and(|p| p.gnss[3] > 0.0);
            let has_fix = fix(n - 1) && (!both_fixes || fix(n - 2));
            if let (true, Some((carried, prev))) = (has_fix, self.carried_correction) {
                // the previous pair's rotation as it was emitted
                let rot = pose::euler_to_rotation(prev[0] as f64, prev[1] as f64, prev[2] as f64);
                let own = correction[n - 2];
                let delta = nalgebra::Vector3::new(
                    own[0] as f64 - carried[0] as f64,
                    own[1] as f64 - carried[1] as f64,
                    own[2] as f64 - carried[2] as f64,
                );
                let step = rot.transpose() * delta;
                for (i, v) in step.iter().enumerate() {
                    rel[(n - 1) * 6 + 3 + i] = (rel[(n - 1) * 6 + 3 + i] as f64 + v) as f32;
                }
            }
        }
        if let Some(&c) = correction.last() {
            let last = (n - 1) * 6;
            let euler = [rel[last], rel[last + 1], rel[last + 2]];
            // a non-finite correction is not carried: the next window stands on its own
            self.carried_correction = c.iter().chain(&euler).all(|v| v.is_finite()).then_some((c, euler));
        }
    }
}
