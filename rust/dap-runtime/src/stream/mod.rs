//! The stream runtime: sensor events ([`crate::input::Event`]) in, one pose per camera frame
//! out, with bounded memory (docs/STREAMS.md, "Stream engine").
//!
//! - [`engine::Engine`]: scheduling the model's steps ([`crate::model::DapPose`] computes),
//!   buffering, IMU resampling onto the frame grid, per-pair feature
//!   caching, the sliding window, pose composition, offset estimates, degradations.
//! - [`types`]: options, warnings, per-frame outputs, counters, errors.
//! - [`buffers`]: the bounded ring, the timestamped buffer, the frame grid, the IMU buffer
//!   and its resampling.
//! - [`gnss`]: KITTI Mercator, GNSS fixes, positions at camera stamps, the pair input.
//! - [`offset`]: the running (median) offset estimate.
//! - [`containment`]: a non-finite model output replaced by the last finite step, and the
//!   warning naming its window's input (used by the engine and by `Guarded`).
//! - [`plausibility`]: sensor plausibility limits, the gate in front of the engine and
//!   [`plausibility::Guarded`] (the engine behind the gate, with finite poses).
//! - [`output`]: KITTI / TUM pose files, the JSON-lines log, the covariance text, the pose
//!   MCAP writer (PoseStamped; PoseWithCovarianceStamped and Odometry with the head),
//!   latency statistics.

pub mod buffers;
pub mod containment;
pub mod engine;
pub mod gnss;
pub mod offset;
pub mod output;
pub mod plausibility;
pub mod types;

pub use engine::Engine;
pub use types::{
    BufferLens, EngineOptions, EngineStats, FrameOutput, Lookahead, OffsetMode, StageTimes, StreamError, StreamResult, Warning,
    WarningKind,
};
pub use output::{LatencyStats, PoseFormat, PoseMcapWriter, PoseWriter};
pub use plausibility::{Gate, Guarded, Limits};
