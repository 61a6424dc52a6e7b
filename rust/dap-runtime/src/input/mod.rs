//! Stream input: sensor events from a recording (MCAP with ROS 2 messages) or a KITTI-layout
//! sequence folder, and the image preparation the model needs (docs/RUNTIME.md, "Stream
//! input"; the converter and stamp convention in docs/STREAMS.md).
//!
//! - [`mcap_reader::McapSource`]: an MCAP file, topics auto-detected by message type or given,
//!   messages streamed chunk by chunk in log-time order ([`cdr`] decodes the ROS 2 payloads).
//! - [`kitti_dir::KittiSource`]: `ROOT/sequences/XX` with times, PNGs, `imus/XX.mat`
//!   ([`mat`] reads it) and the optional `gnss/XX.txt`.
//! - [`image`]: raw / PNG / JPEG frames to RGB, OpenCV-exact `INTER_AREA` resize, model input.
//! - [`source::Source`]: either source behind one type (`dap-pose run` opens its input so).
//!
//! This file holds the vocabulary the readers share ([`Event`], [`InputError`], the GNSS
//! constants) and uses none of them: they use it (docs/ARCHITECTURE.md, "Rust layers").
//!
//! Both sources yield the same [`Event`]s in the same order; nothing here panics on bad input:
//! every problem is an [`InputError`] naming the file (and topic, line or field).

pub mod cdr;
pub mod image;
pub mod kitti_dir;
pub mod mat;
mod mcap_linear;
pub mod mcap_reader;
pub mod source;

use std::fmt;
use std::path::{Path, PathBuf};

pub use image::RgbImage;
pub use kitti_dir::{KittiOptions, KittiSource};
pub use mcap_reader::{ChannelInfo, McapSource, SelectedTopics, TopicOptions};
pub use source::Source;

/// The readers' regular-file check (defined in `crate::file`, below `weights` too).
pub use crate::file::require_regular_file;

/// Nanoseconds from the recording's epoch (ROS time for MCAP, the sequence clock of
/// times.txt for a KITTI folder).
pub type StampNs = i64;

/// The base epoch `python -m dap.data.to_mcap` adds to the sequence clock (1.6e9 s, i.e.
/// 2020-09-13T12:26:40Z): an MCAP stamp minus this is the KITTI folder's stamp.
pub const CONVERTER_BASE_EPOCH_NS: i64 = 1_600_000_000_000_000_000;

/// NavSatStatus.STATUS_NO_FIX: an outage (latitude, longitude and altitude are NaN).
pub const GNSS_STATUS_NO_FIX: i8 = -1;
/// NavSatStatus.STATUS_FIX.
pub const GNSS_STATUS_FIX: i8 = 0;

/// NavSatFix.position_covariance_type: no stated accuracy.
pub const COVARIANCE_TYPE_UNKNOWN: u8 = 0;
/// NavSatFix.position_covariance_type: an approximated full covariance.
pub const COVARIANCE_TYPE_APPROXIMATED: u8 = 1;
/// NavSatFix.position_covariance_type: only the diagonal (east, north, up variances) is known.
pub const COVARIANCE_TYPE_DIAGONAL_KNOWN: u8 = 2;
/// NavSatFix.position_covariance_type: the full covariance is known.
pub const COVARIANCE_TYPE_KNOWN: u8 = 3;
/// The largest position variance accepted (m^2): a stated 1-sigma of 10 km. Larger values,
/// like negative or non-finite ones, are hostile ([`GnssCovariance::check`]).
pub const MAX_GNSS_VARIANCE_M2: f64 = 1e8;

/// A fix's stated position covariance: ENU (east, north, up) in m^2, row-major, as
/// NavSatFix.position_covariance, with its covariance type (APPROXIMATED, DIAGONAL_KNOWN or
/// KNOWN; a fix of type UNKNOWN has none). Sources pass it on unvalidated (a hostile value
/// must not end a stream); the stream engine checks it ([`GnssCovariance::check`]) and drops a
/// fix whose covariance fails.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GnssCovariance {
    pub covariance: [f64; 9],
    pub covariance_type: u8,
}

impl GnssCovariance {
    /// diag(sigma_h^2, sigma_h^2, sigma_v^2), DIAGONAL_KNOWN: a 1-sigma of `sigma_h` (m) per
    /// horizontal axis and `sigma_v` vertically.
    pub fn diagonal(sigma_h: f64, sigma_v: f64) -> Self {
        let (h, v) = (sigma_h * sigma_h, sigma_v * sigma_v);
        Self { covariance: [h, 0.0, 0.0, 0.0, h, 0.0, 0.0, 0.0, v], covariance_type: COVARIANCE_TYPE_DIAGONAL_KNOWN }
    }

    /// From NavSatFix's fields: None for COVARIANCE_TYPE_UNKNOWN; for DIAGONAL_KNOWN the
    /// off-diagonal entries are taken as 0 (only the diagonal is known); other types keep all
    /// nine (an undefined type is kept too, for [`check`](Self::check) to refuse).
    pub fn from_nav_sat_fix(covariance: [f64; 9], covariance_type: u8) -> Option<Self> {
        match covariance_type {
            COVARIANCE_TYPE_UNKNOWN => None,
            COVARIANCE_TYPE_DIAGONAL_KNOWN => {
                let mut c = [0.0; 9];
                for i in [0, 4, 8] {
                    c[i] = covariance[i];
                }
                Some(Self { covariance: c, covariance_type })
            }
            _ => Some(Self { covariance, covariance_type }),
        }
    }

    /// East, north and up variances (m^2).
    pub fn variances(&self) -> [f64; 3] {
        [self.covariance[0], self.covariance[4], self.covariance[8]]
    }

    /// Stated 1-sigma per horizontal axis (m): sqrt of the mean of the east and north variances.
    pub fn sigma_h(&self) -> f64 {
        (0.5 * (self.covariance[0] + self.covariance[4])).sqrt()
    }

    /// Stated 1-sigma vertically (m).
    pub fn sigma_v(&self) -> f64 {
        self.covariance[8].sqrt()
    }

    /// Ok for a usable covariance: a defined type (1-3), every entry finite, variances in
    /// [0, MAX_GNSS_VARIANCE_M2], symmetric and positive semi-definite (to a relative 1e-6).
    /// The error says what is wrong.
    pub fn check(&self) -> Result<(), String> {
        let c = &self.covariance;
        if !(COVARIANCE_TYPE_APPROXIMATED..=COVARIANCE_TYPE_KNOWN).contains(&self.covariance_type) {
            return Err(format!("undefined position_covariance_type {}", self.covariance_type));
        }
        if let Some(v) = c.iter().find(|v| !v.is_finite()) {
            return Err(format!("non-finite position covariance entry {v}"));
        }
        let d = self.variances();
        if let Some(v) = d.iter().find(|&&v| !(0.0..=MAX_GNSS_VARIANCE_M2).contains(&v)) {
            return Err(format!("position variance {v} m^2 outside [0, {MAX_GNSS_VARIANCE_M2:e}]"));
        }
        let scale = d.iter().fold(0.0f64, |a, &b| a.max(b));
        let tol = 1e-6 * scale;
        for (i, j) in [(0, 1), (0, 2), (1, 2)] {
            let (a, b) = (c[3 * i + j], c[3 * j + i]);
            if (a - b).abs() > tol {
                return Err(format!("position covariance not symmetric ({a} vs {b} at ({i}, {j}))"));
            }
            if a * a > d[i] * d[j] + tol * scale {
                return Err(format!("position covariance not positive semi-definite (entry ({i}, {j}) = {a})"));
            }
        }
        let det = c[0] * (c[4] * c[8] - c[5] * c[7]) - c[1] * (c[3] * c[8] - c[5] * c[6]) + c[2] * (c[3] * c[7] - c[4] * c[6]);
        if det < -tol * scale * scale {
            return Err(format!("position covariance not positive semi-definite (determinant {det})"));
        }
        Ok(())
    }
}

/// How the bytes of an [`Event::Image`] are encoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageEncoding {
    /// sensor_msgs/Image "rgb8" ("8UC3" is rejected: its channel order is not defined).
    Rgb8,
    /// sensor_msgs/Image "bgr8".
    Bgr8,
    /// sensor_msgs/Image "mono8" / "8UC1".
    Mono8,
    /// sensor_msgs/Image "rgba8" (alpha dropped).
    Rgba8,
    /// sensor_msgs/Image "bgra8" (alpha dropped).
    Bgra8,
    /// A PNG file (CompressedImage format "png", or a KITTI image_2 file).
    Png,
    /// A JPEG file (CompressedImage format "jpeg" / "jpg").
    Jpeg,
}

impl ImageEncoding {
    /// Parse a sensor_msgs/Image `encoding` string.
    pub fn from_raw_encoding(s: &str) -> Option<Self> {
        match s {
            "rgb8" => Some(Self::Rgb8),
            "bgr8" => Some(Self::Bgr8),
            "mono8" | "8UC1" => Some(Self::Mono8),
            "rgba8" => Some(Self::Rgba8),
            "bgra8" => Some(Self::Bgra8),
            _ => None,
        }
    }

    /// Parse a sensor_msgs/CompressedImage `format` string: "png", "jpeg", "jpg", and the
    /// image_transport form "rgb8; png compressed bgr8" (the part after ';' names the codec).
    pub fn from_compressed_format(s: &str) -> Option<Self> {
        let lower = s.to_ascii_lowercase();
        let codec = match lower.split_once(';') {
            Some((_, rest)) => rest.to_string(),
            None => lower,
        };
        let first = codec.split_whitespace().next().unwrap_or("");
        match first {
            "png" => Some(Self::Png),
            "jpeg" | "jpg" => Some(Self::Jpeg),
            _ => None,
        }
    }

    /// Bytes per pixel of a raw encoding (None for compressed ones).
    pub fn raw_channels(self) -> Option<usize> {
        match self {
            Self::Mono8 => Some(1),
            Self::Rgb8 | Self::Bgr8 => Some(3),
            Self::Rgba8 | Self::Bgra8 => Some(4),
            Self::Png | Self::Jpeg => None,
        }
    }

    pub fn is_compressed(self) -> bool {
        matches!(self, Self::Png | Self::Jpeg)
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Rgb8 => "rgb8",
            Self::Bgr8 => "bgr8",
            Self::Mono8 => "mono8",
            Self::Rgba8 => "rgba8",
            Self::Bgra8 => "bgra8",
            Self::Png => "png",
            Self::Jpeg => "jpeg",
        }
    }
}

impl fmt::Display for ImageEncoding {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// One sensor event. Stamps are the messages' header stamps (MCAP) or the KITTI clock; both
/// sources yield events in stamp order with ties ordered IMU, GNSS, image.
#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    /// A camera frame. For raw encodings `width`, `height` and `step` (bytes per row) describe
    /// `data`; for PNG / JPEG they are 0 (known once decoded, see [`image::decode_event`]).
    Image { stamp_ns: StampNs, width: u32, height: u32, encoding: ImageEncoding, step: u32, data: Vec<u8> },
    /// One IMU sample: specific force (m/s^2, gravity included) and body rates (rad/s), body
    /// frame x forward, y left, z up (docs/DESIGN.md section 2).
    Imu { stamp_ns: StampNs, accel: [f64; 3], gyro: [f64; 3] },
    /// One GNSS fix (degrees, degrees, metres). `status` < 0 (NO_FIX) or non-finite values
    /// mark an outage; see [`Event::is_gnss_outage`]. `covariance`: the stated position
    /// covariance (None: not stated, NavSatFix type UNKNOWN or a 3-column gnss file), not
    /// validated yet.
    Gnss { stamp_ns: StampNs, lat: f64, lon: f64, alt: f64, status: i8, covariance: Option<GnssCovariance> },
}

/// The kind of an [`Event`] (and the order of kinds at equal stamps).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum EventKind {
    Imu,
    Gnss,
    Image,
}

impl Event {
    pub fn stamp_ns(&self) -> StampNs {
        match self {
            Event::Image { stamp_ns, .. } | Event::Imu { stamp_ns, .. } | Event::Gnss { stamp_ns, .. } => *stamp_ns,
        }
    }

    pub fn kind(&self) -> EventKind {
        match self {
            Event::Image { .. } => EventKind::Image,
            Event::Imu { .. } => EventKind::Imu,
            Event::Gnss { .. } => EventKind::Gnss,
        }
    }

    /// True for a GNSS event without a usable fix (status NO_FIX or a non-finite coordinate).
    pub fn is_gnss_outage(&self) -> bool {
        match self {
            Event::Gnss { lat, lon, alt, status, .. } => {
                *status < GNSS_STATUS_FIX || !(lat.is_finite() && lon.is_finite() && alt.is_finite())
            }
            _ => false,
        }
    }
}

/// Everything that can go wrong reading input. Messages name the file and, where it applies,
/// the topic, line, field or message.
#[derive(Debug)]
pub enum InputError {
    /// A file could not be opened or read.
    Io { path: PathBuf, source: std::io::Error },
    /// Not an MCAP file, truncated, or a record / chunk that does not parse.
    Mcap { path: PathBuf, detail: String },
    /// A topic flag names no channel, a required topic is missing, or several candidates exist.
    Topic { path: PathBuf, detail: String },
    /// A message payload that does not decode.
    Message { path: PathBuf, topic: String, log_time: u64, detail: String },
    /// A KITTI-layout file that is missing or malformed (line is 1-based).
    Kitti { path: PathBuf, line: Option<usize>, detail: String },
    /// An image that does not decode.
    Image { what: String, source: ImageError },
}

impl InputError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        InputError::Io { path: path.to_path_buf(), source }
    }

    pub(crate) fn kitti(path: &Path, line: Option<usize>, detail: impl Into<String>) -> Self {
        InputError::Kitti { path: path.to_path_buf(), line, detail: detail.into() }
    }
}

impl fmt::Display for InputError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            InputError::Io { path, source } => write!(f, "{}: {source}", path.display()),
            InputError::Mcap { path, detail } => write!(f, "{}: {detail}", path.display()),
            InputError::Topic { path, detail } => write!(f, "{}: {detail}", path.display()),
            InputError::Message { path, topic, log_time, detail } => {
                write!(f, "{}: message on {topic} at log time {log_time} ns: {detail}", path.display())
            }
            InputError::Kitti { path, line: Some(line), detail } => write!(f, "{}:{line}: {detail}", path.display()),
            InputError::Kitti { path, line: None, detail } => write!(f, "{}: {detail}", path.display()),
            InputError::Image { what, source } => write!(f, "{what}: {source}"),
        }
    }
}

impl std::error::Error for InputError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            InputError::Io { source, .. } => Some(source),
            InputError::Image { source, .. } => Some(source),
            _ => None,
        }
    }
}

pub type InputResult<T> = std::result::Result<T, InputError>;

/// Why an image could not be decoded or resized.
#[derive(Debug)]
pub enum ImageError {
    /// Sizes, step or buffer lengths that do not fit together.
    Invalid(String),
    Png(String),
    Jpeg(String),
    /// A target larger than the source on some axis.
    Upscale { src: (usize, usize), dst: (usize, usize) },
}

impl fmt::Display for ImageError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ImageError::Invalid(s) => write!(f, "invalid image: {s}"),
            ImageError::Png(s) => write!(f, "PNG decoding failed: {s}"),
            ImageError::Jpeg(s) => write!(f, "JPEG decoding failed: {s}"),
            ImageError::Upscale { src, dst } => write!(
                f,
                "cannot resize {}x{} (HxW) to {}x{}: INTER_AREA upscaling is not implemented (the model input \
                 must not be larger than the camera image on either axis)",
                src.0, src.1, dst.0, dst.1
            ),
        }
    }
}

impl std::error::Error for ImageError {}
