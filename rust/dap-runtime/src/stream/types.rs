//! The stream engine's public types: options, warnings, per-frame outputs, counters and
//! errors ([`super::engine::Engine`] produces them; `output` writes them).

use std::fmt;

use nalgebra::Isometry3;

use crate::error::Error;
use crate::input::image::ImageError;
use crate::input::GnssCovariance;
use crate::model::IMU_PERIOD_NS;

/// Which IMU candidate each DTA head's branch uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OffsetMode {
    /// The per-pair hard argmax, as the model and the offline protocol do.
    Argmax,
    /// The candidate nearest to the running median of the per-frame shifts (per head),
    /// among the pair's valid candidates.
    Robust,
}

/// When a frame's IMU window counts as complete.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Lookahead {
    /// Wait until the grid times of the newest pair's most positive candidate are final
    /// (the frames defining them have arrived) and the IMU covers them: equals the offline
    /// protocol on any frame timing; latency ceil(offset_max / R) frames.
    Exact,
    /// Complete once the IMU covers offset_max samples past the frame, extrapolating the grid
    /// beyond the newest frame with its last interval: offset_max x 10 ms of latency, equal
    /// to the offline protocol when the camera runs at a constant rate.
    Extrapolate,
}

/// Engine settings (defaults in brackets).
#[derive(Clone, Debug)]
pub struct EngineOptions {
    /// [Argmax]
    pub offset_mode: OffsetMode,
    /// Frames in the running offset median [50].
    pub offset_window: usize,
    /// [Exact]
    pub lookahead: Lookahead,
    /// Nominal IMU sample period [10 ms]; sets the gap rule.
    pub imu_period_ns: i64,
    /// Gaps of up to this many missing IMU samples are interpolated [5].
    pub max_interpolated_gap: usize,
    /// GNSS fixes further apart are not interpolated [1 s].
    pub gnss_max_interval_ns: i64,
    /// A frame waits at most this long (stream time, past its look-ahead) for IMU / frames;
    /// then it completes with what is there, later samples counting as missing [1 s].
    pub input_timeout_ns: i64,
    /// At most this many frames wait for look-ahead; the oldest is completed beyond [64].
    pub max_pending_frames: usize,
    /// Warnings kept for [`super::Engine::take_warnings`] (older ones dropped; counts stay) [1024].
    pub max_queued_warnings: usize,
    /// Hard caps of the IMU and GNSS buffers (samples / fixes; the oldest go first). Only a
    /// stream whose camera stops while the other sensors go on reaches them [12000, 2400].
    pub max_imu_samples: usize,
    pub max_gnss_fixes: usize,
}

impl Default for EngineOptions {
    fn default() -> Self {
        Self {
            offset_mode: OffsetMode::Argmax,
            offset_window: 50,
            lookahead: Lookahead::Exact,
            imu_period_ns: IMU_PERIOD_NS,
            max_interpolated_gap: 5,
            gnss_max_interval_ns: 1_000_000_000,
            input_timeout_ns: 1_000_000_000,
            max_pending_frames: 64,
            max_queued_warnings: 1024,
            max_imu_samples: 12_000,
            max_gnss_fixes: 2_400,
        }
    }
}

/// Kinds of input problems the engine works around (each counted in [`EngineStats`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum WarningKind {
    ImuDuplicate,
    ImuOutOfOrder,
    ImuNonFinite,
    ImuGapInterpolated,
    ImuGap,
    ImuLate,
    CandidateInGap,
    NoValidCandidate,
    FrameOutOfOrder,
    FrameUndecodable,
    GnssDuplicate,
    GnssOutOfOrder,
    GnssBadCovariance,
    PendingOverflow,
    ShortStream,
    /// Plausibility (`super::plausibility`): an IMU value beyond the sensor range.
    ImuOutOfRange,
    /// A channel repeating one value for more than the stuck-samples limit.
    ImuStuck,
    /// Latitude, longitude or altitude out of range.
    GnssOutOfRange,
    /// A fix implying a speed over the limit from the previous accepted fix.
    GnssSpeedOutlier,
    /// A track that jumped and stayed, accepted after the reacquire span (not a rejection).
    GnssTrackReset,
    /// A fix that does not move while the IMU does.
    GnssStatic,
    /// A non-finite model output, replaced by the last finite step.
    NonFinitePose,
}

impl WarningKind {
    pub const ALL: [WarningKind; 22] = [
        WarningKind::ImuDuplicate,
        WarningKind::ImuOutOfOrder,
        WarningKind::ImuNonFinite,
        WarningKind::ImuGapInterpolated,
        WarningKind::ImuGap,
        WarningKind::ImuLate,
        WarningKind::CandidateInGap,
        WarningKind::NoValidCandidate,
        WarningKind::FrameOutOfOrder,
        WarningKind::FrameUndecodable,
        WarningKind::GnssDuplicate,
        WarningKind::GnssOutOfOrder,
        WarningKind::GnssBadCovariance,
        WarningKind::PendingOverflow,
        WarningKind::ShortStream,
        WarningKind::ImuOutOfRange,
        WarningKind::ImuStuck,
        WarningKind::GnssOutOfRange,
        WarningKind::GnssSpeedOutlier,
        WarningKind::GnssTrackReset,
        WarningKind::GnssStatic,
        WarningKind::NonFinitePose,
    ];

    /// Stable snake_case name (summary keys).
    pub fn name(self) -> &'static str {
        match self {
            WarningKind::ImuDuplicate => "imu_duplicate",
            WarningKind::ImuOutOfOrder => "imu_out_of_order",
            WarningKind::ImuNonFinite => "imu_non_finite",
            WarningKind::ImuGapInterpolated => "imu_gap_interpolated",
            WarningKind::ImuGap => "imu_gap",
            WarningKind::ImuLate => "imu_late",
            WarningKind::CandidateInGap => "candidate_in_gap",
            WarningKind::NoValidCandidate => "no_valid_candidate",
            WarningKind::FrameOutOfOrder => "frame_out_of_order",
            WarningKind::FrameUndecodable => "frame_undecodable",
            WarningKind::GnssDuplicate => "gnss_duplicate",
            WarningKind::GnssOutOfOrder => "gnss_out_of_order",
            WarningKind::GnssBadCovariance => "gnss_bad_covariance",
            WarningKind::PendingOverflow => "pending_overflow",
            WarningKind::ShortStream => "short_stream",
            WarningKind::ImuOutOfRange => "imu_out_of_range",
            WarningKind::ImuStuck => "imu_stuck",
            WarningKind::GnssOutOfRange => "gnss_out_of_range",
            WarningKind::GnssSpeedOutlier => "gnss_speed_outlier",
            WarningKind::GnssTrackReset => "gnss_track_reset",
            WarningKind::GnssStatic => "gnss_static",
            WarningKind::NonFinitePose => "non_finite_pose",
        }
    }
}

impl fmt::Display for WarningKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// One warning: what, at which (absolute) stamp, in words.
#[derive(Clone, Debug, PartialEq)]
pub struct Warning {
    pub kind: WarningKind,
    pub stamp_ns: i64,
    pub message: String,
}

/// Compute time per stage (ms) spent on one frame.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTimes {
    /// Image decode + resize + conversion.
    pub decode_ms: f64,
    /// Visual encoder of the pair ending at this frame.
    pub visual_ms: f64,
    /// IMU resampling + inertial encoder of the pair's J candidates.
    pub inertial_ms: f64,
    /// dta_v of the pair.
    pub dta_v_ms: f64,
    /// GNSS encoder + dta_g over the window.
    pub gnss_ms: f64,
    /// BCF over the window.
    pub bcf_ms: f64,
    /// Pose decoder over the window.
    pub decoder_ms: f64,
}

impl StageTimes {
    pub fn total_ms(&self) -> f64 {
        self.decode_ms + self.visual_ms + self.inertial_ms + self.dta_v_ms + self.gnss_ms + self.bcf_ms + self.decoder_ms
    }
}

/// The engine's result for one camera frame.
#[derive(Clone, Debug)]
pub struct FrameOutput {
    /// Frame index (accepted frames from 0).
    pub frame: usize,
    /// The frame's stamp as the input gave it (ns).
    pub stamp_ns: i64,
    /// Absolute pose: identity at frame 0, then the composed relative poses.
    pub pose: Isometry3<f64>,
    /// Pair (frame-1, frame) as the decoder gave it: (rx, ry, rz, tx, ty, tz); None at frame 0.
    pub relative: Option<[f32; 6]>,
    /// dta_v / dta_g argmax shift of this pair (IMU samples) in the window that emitted it.
    pub shift_v: Option<i64>,
    pub shift_g: Option<i64>,
    /// The shift whose candidate each branch used (= argmax in argmax mode).
    pub selected_v: Option<i64>,
    pub selected_g: Option<i64>,
    /// Running medians of the per-frame shifts (samples), as of this pair.
    pub robust_v: Option<f64>,
    pub robust_g: Option<f64>,
    /// False when the pair's GNSS input was zeros (outage at either end).
    pub gnss_valid: bool,
    /// Stated covariance of the pair's GNSS positions at frame-1 and at this frame
    /// (`GnssBuffer::accuracy_at`); None where no accuracy is stated or there is no position.
    /// Carried for a model input that may use it; the model does not read it.
    pub gnss_accuracy: [Option<GnssCovariance>; 2],
    /// Valid IMU candidates of the pair (of J).
    pub valid_candidates: usize,
    /// First pair of the emitting window.
    pub window_start: usize,
    /// Compute spent on this frame; the frame that runs a window carries its cost.
    pub times: StageTimes,
    /// Whether this frame ran the window (the pose's latency is `times.total_ms()`).
    pub ran_window: bool,
    /// decoder.covariance: the pair's predicted log-variances (rx ry rz tx ty tz, the right
    /// perturbation of the relative pose: docs/CONVENTIONS.md "Pose uncertainty").
    pub log_var: Option<[f32; 6]>,
    /// decoder.covariance: the absolute pose's error covariance, first order from the pair
    /// covariances (pose::propagate_covariance): 6x6 row-major, (phi, rho) order, in this
    /// frame's camera axes; zeros at frame 0.
    pub covariance: Option<[f64; 36]>,
}

impl FrameOutput {
    /// A frame with its index, stamp, pose and relative pose and nothing else known (no
    /// shifts, no GNSS, no window, no covariance): frame 0 of a stream starts from it, and
    /// tests fill in what they need.
    pub fn bare(frame: usize, stamp_ns: i64, pose: Isometry3<f64>, relative: Option<[f32; 6]>) -> Self {
        FrameOutput {
            frame,
            stamp_ns,
            pose,
            relative,
            shift_v: None,
            shift_g: None,
            selected_v: None,
            selected_g: None,
            robust_v: None,
            robust_g: None,
            gnss_valid: false,
            gnss_accuracy: [None, None],
            valid_candidates: 0,
            window_start: 0,
            times: StageTimes::default(),
            ran_window: false,
            log_var: None,
            covariance: None,
        }
    }
}

/// Current lengths of the engine's buffers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BufferLens {
    pub imu: usize,
    pub gnss: usize,
    pub pending_frames: usize,
    pub pairs: usize,
    pub grid_frames: usize,
    pub offset_window: usize,
}

impl BufferLens {
    /// Field-wise maximum (peaks).
    pub fn max(self, o: BufferLens) -> BufferLens {
        BufferLens {
            imu: self.imu.max(o.imu),
            gnss: self.gnss.max(o.gnss),
            pending_frames: self.pending_frames.max(o.pending_frames),
            pairs: self.pairs.max(o.pairs),
            grid_frames: self.grid_frames.max(o.grid_frames),
            offset_window: self.offset_window.max(o.offset_window),
        }
    }
}

/// Counters over the whole stream.
#[derive(Clone, Debug, Default)]
pub struct EngineStats {
    pub frames_in: u64,
    pub frames_dropped: u64,
    pub imu_in: u64,
    pub imu_accepted: u64,
    pub imu_dropped: u64,
    pub gnss_in: u64,
    pub gnss_dropped: u64,
    pub pairs: u64,
    pub windows: u64,
    pub poses_out: u64,
    /// Pairs whose GNSS input was zeros.
    pub gnss_outage_pairs: u64,
    /// Pairs with at least one candidate invalid because of a large IMU gap.
    pub pairs_with_gap: u64,
    /// Frames completed by the input timeout or the pending cap rather than by look-ahead.
    pub forced_completions: u64,
    /// prior.camera_step "eskf": how often the stream's GNSS/INS filter was lost and
    /// started again (`EskfFrame::restarts`).
    pub eskf_restarts: u64,
    /// Peak buffer lengths.
    pub peak: BufferLens,
}

/// What can stop the engine.
#[derive(Debug)]
pub enum StreamError {
    Model(Error),
    /// A frame that cannot be brought to the model's input size (smaller than the input:
    /// upscaling is not supported).
    Image { stamp_ns: i64, source: ImageError },
    /// `push` after `finish`.
    Finished,
}

impl fmt::Display for StreamError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StreamError::Model(e) => write!(f, "model: {e}"),
            StreamError::Image { stamp_ns, source } => write!(f, "camera frame at stamp {stamp_ns} ns: {source}"),
            StreamError::Finished => write!(f, "the stream has already been finished"),
        }
    }
}

impl std::error::Error for StreamError {}

impl From<Error> for StreamError {
    fn from(e: Error) -> Self {
        StreamError::Model(e)
    }
}

pub type StreamResult<T> = std::result::Result<T, StreamError>;
