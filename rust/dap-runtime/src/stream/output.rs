//! What the stream engine's results become: pose text files (KITTI, TUM), a JSON-lines log
//! per frame, an MCAP file of geometry_msgs/msg/PoseStamped (CDR), and latency statistics.
//!
//! - KITTI: one line per frame, the 12 numbers of the row-major 3x4 matrix, `%.10e` (what
//!   `dap.metrics.write_kitti_poses` writes; the devkit and evo read it).
//! - TUM: `# timestamp tx ty tz qx qy qz qw` header, then `t x y z qx qy qz qw` per frame,
//!   t in seconds with all nine decimals of the nanosecond stamp, qw >= 0
//!   (`dap.metrics.write_tum_poses`).
//! - JSONL: one object per frame ([`frame_record`]).
//! - MCAP: profile ros2, one channel (default `/dap/pose`) with schema
//!   geometry_msgs/msg/PoseStamped (encoding ros2msg, [`POSE_STAMPED_DEF`]), messages CDR
//!   little-endian, header.stamp = log time = publish time = the frame's stamp.

use std::collections::BTreeMap;
use std::io::{Seek, Write};

use nalgebra::Isometry3;
use serde_json::{json, Value};

use super::types::FrameOutput;
use crate::model::ModelConfig;
use crate::pose;

/// Pose text formats.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PoseFormat {
    Kitti,
    Tum,
}

/// C's `%.{prec}e`: mantissa with `prec` decimals, exponent with a sign and >= 2 digits.
pub fn format_e(v: f64, prec: usize) -> String {
    if !v.is_finite() {
        return if v.is_nan() { "nan".into() } else if v > 0.0 { "inf".into() } else { "-inf".into() };
    }
    let s = format!("{v:.prec$e}");
    match s.split_once('e') {
        Some((mant, exp)) => {
            let (sign, digits) = match exp.strip_prefix('-') {
                Some(d) => ('-', d),
                None => ('+', exp),
            };
            format!("{mant}e{sign}{digits:0>2}")
        }
        None => s,
    }
}

/// Stamp in seconds with nine decimals, exact for integer nanoseconds.
pub fn stamp_seconds(ns: i64) -> String {
    let sign = if ns < 0 { "-" } else { "" };
    let a = ns.unsigned_abs();
    format!("{sign}{}.{:09}", a / 1_000_000_000, a % 1_000_000_000)
}

/// (qx, qy, qz, qw) of the pose's rotation, qw >= 0.
pub fn quaternion_xyzw(p: &Isometry3<f64>) -> [f64; 4] {
    let q = p.rotation.quaternion();
    let (x, y, z, w) = (q.i, q.j, q.k, q.w);
    if w < 0.0 {
        [-x, -y, -z, -w]
    } else {
        [x, y, z, w]
    }
}

/// One KITTI poses line (no newline).
pub fn kitti_line(p: &Isometry3<f64>) -> String {
    pose::kitti_row(p).iter().map(|&v| format_e(v, 10)).collect::<Vec<_>>().join(" ")
}

/// One TUM line (no newline).
pub fn tum_line(stamp_ns: i64, p: &Isometry3<f64>) -> String {
    let t = p.translation.vector;
    let q = quaternion_xyzw(p);
    let nums: Vec<String> = [t.x, t.y, t.z, q[0], q[1], q[2], q[3]].iter().map(|&v| format_e(v, 10)).collect();
    format!("{} {}", stamp_seconds(stamp_ns), nums.join(" "))
}

/// Writes poses as they come.
pub struct PoseWriter<W: Write> {
    format: PoseFormat,
    out: W,
    started: bool,
}

impl<W: Write> PoseWriter<W> {
    pub fn new(out: W, format: PoseFormat) -> Self {
        Self { format, out, started: false }
    }

    pub fn write(&mut self, frame: &FrameOutput) -> std::io::Result<()> {
        if !self.started && self.format == PoseFormat::Tum {
            writeln!(self.out, "# timestamp tx ty tz qx qy qz qw")?;
        }
        self.started = true;
        match self.format {
            PoseFormat::Kitti => writeln!(self.out, "{}", kitti_line(&frame.pose)),
            PoseFormat::Tum => writeln!(self.out, "{}", tum_line(frame.stamp_ns, &frame.pose)),
        }
    }

    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }

    pub fn into_inner(self) -> W {
        self.out
    }
}

fn opt_f64(v: Option<f64>) -> Value {
    v.filter(|x| x.is_finite()).map_or(Value::Null, |x| json!(x))
}

/// The JSON-lines record of one frame:
///
/// ```text
/// frame, stamp_ns, stamp (s, float), pose (12 numbers, row-major 3x4), t [x y z],
/// q [qx qy qz qw], relative [rx ry rz tx ty tz] | null (frame 0),
/// shift_v, shift_g (argmax, samples | null), shift_v_s, shift_g_s (seconds),
/// selected_v, selected_g (the candidate used, samples), robust_v, robust_g (running medians,
/// samples), robust_v_s, robust_g_s, gnss_valid, valid_candidates, window_start, ran_window,
/// timings_ms {decode, visual, inertial, dta_v, gnss, bcf, decoder, total}
/// ```
pub fn frame_record(f: &FrameOutput) -> Value {
    let t = f.pose.translation.vector;
    let secs = |v: Option<i64>| v.map_or(Value::Null, |s| json!(ModelConfig::seconds_of_shift(s as f64)));
    let secs_f = |v: Option<f64>| opt_f64(v.map(ModelConfig::seconds_of_shift));
    let tm = &f.times;
    json!({
        "frame": f.frame,
        "stamp_ns": f.stamp_ns,
        "stamp": f.stamp_ns as f64 * 1e-9,
        "pose": pose::kitti_row(&f.pose).to_vec(),
        "t": [t.x, t.y, t.z],
        "q": quaternion_xyzw(&f.pose).to_vec(),
        "relative": f.relative.map_or(Value::Null, |r| json!(r.iter().map(|&v| v as f64).collect::<Vec<f64>>())),
        "shift_v": f.shift_v,
        "shift_g": f.shift_g,
        "shift_v_s": secs(f.shift_v),
        "shift_g_s": secs(f.shift_g),
        "selected_v": f.selected_v,
        "selected_g": f.selected_g,
        "robust_v": opt_f64(f.robust_v),
        "robust_g": opt_f64(f.robust_g),
        "robust_v_s": secs_f(f.robust_v),
        "robust_g_s": secs_f(f.robust_g),
        "gnss_valid": f.gnss_valid,
        "valid_candidates": f.valid_candidates,
        "window_start": f.window_start,
        "ran_window": f.ran_window,
        "timings_ms": {
            "decode": tm.decode_ms,
            "visual": tm.visual_ms,
            "inertial": tm.inertial_ms,
            "dta_v": tm.dta_v_ms,
            "gnss": tm.gnss_ms,
            "bcf": tm.bcf_ms,
            "decoder": tm.decoder_ms,
            "total": tm.total_ms(),
        },
    })
}

/// geometry_msgs/msg/PoseStamped in the ros2msg text rosbag2 stores (dependencies after
/// separator lines).
pub const POSE_STAMPED_DEF: &str = "std_msgs/Header header\n\
geometry_msgs/Pose pose\n\
================================================================================\n\
MSG: std_msgs/Header\n\
builtin_interfaces/Time stamp\n\
string frame_id\n\
================================================================================\n\
MSG: builtin_interfaces/Time\n\
int32 sec\n\
uint32 nanosec\n\
================================================================================\n\
MSG: geometry_msgs/Pose\n\
geometry_msgs/Point position\n\
geometry_msgs/Quaternion orientation\n\
================================================================================\n\
MSG: geometry_msgs/Point\n\
float64 x\n\
float64 y\n\
float64 z\n\
================================================================================\n\
MSG: geometry_msgs/Quaternion\n\
float64 x 0\n\
float64 y 0\n\
float64 z 0\n\
float64 w 1\n";

/// ROS 2 time of a nanosecond stamp: (sec, nanosec), or None if sec does not fit int32.
pub fn ros_time(ns: i64) -> Option<(i32, u32)> {
    let sec = ns.div_euclid(1_000_000_000);
    let nsec = ns.rem_euclid(1_000_000_000) as u32;
    i32::try_from(sec).ok().map(|s| (s, nsec))
}

/// CDR (little-endian) bytes of a PoseStamped.
pub fn encode_pose_stamped(stamp_ns: i64, frame_id: &str, p: &Isometry3<f64>) -> Result<Vec<u8>, String> {
    let (sec, nsec) = ros_time(stamp_ns).ok_or_else(|| format!("stamp {stamp_ns} ns does not fit ROS 2 time (int32 seconds)"))?;
    let mut b = vec![0x00, 0x01, 0x00, 0x00];
    b.extend_from_slice(&sec.to_le_bytes());
    b.extend_from_slice(&nsec.to_le_bytes());
    let id = frame_id.as_bytes();
    let len = u32::try_from(id.len() + 1).map_err(|_| "frame_id too long".to_string())?;
    b.extend_from_slice(&len.to_le_bytes());
    b.extend_from_slice(id);
    b.push(0);
    // align the f64 fields to 8 relative to the payload start (after the 4-byte header)
    while (b.len() - 4) % 8 != 0 {
        b.push(0);
    }
    let t = p.translation.vector;
    let q = quaternion_xyzw(p);
    for v in [t.x, t.y, t.z, q[0], q[1], q[2], q[3]] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    Ok(b)
}

/// An MCAP file of PoseStamped messages.
pub struct PoseMcapWriter<W: Write + Seek> {
    writer: mcap::Writer<W>,
    channel: u16,
    sequence: u32,
    frame_id: String,
}

impl<W: Write + Seek> PoseMcapWriter<W> {
    pub fn new(out: W, topic: &str, frame_id: &str) -> Result<Self, String> {
        let mut writer = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("dap-pose ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .create(out)
            .map_err(|e| format!("MCAP writer: {e}"))?;
        let schema = writer
            .add_schema("geometry_msgs/msg/PoseStamped", "ros2msg", POSE_STAMPED_DEF.as_bytes())
            .map_err(|e| format!("MCAP schema: {e}"))?;
        let channel = writer.add_channel(schema, topic, "cdr", &BTreeMap::new()).map_err(|e| format!("MCAP channel: {e}"))?;
        Ok(Self { writer, channel, sequence: 0, frame_id: frame_id.to_string() })
    }

    pub fn write(&mut self, stamp_ns: i64, p: &Isometry3<f64>) -> Result<(), String> {
        let data = encode_pose_stamped(stamp_ns, &self.frame_id, p)?;
        let time = u64::try_from(stamp_ns).map_err(|_| format!("negative stamp {stamp_ns} ns cannot be an MCAP log time"))?;
        let header = mcap::records::MessageHeader { channel_id: self.channel, sequence: self.sequence, log_time: time, publish_time: time };
        self.writer.write_to_known_channel(&header, &data).map_err(|e| format!("MCAP write: {e}"))?;
        self.sequence = self.sequence.wrapping_add(1);
        Ok(())
    }

    /// Write the summary and footer; the file is complete only after this.
    pub fn finish(mut self) -> Result<W, String> {
        self.writer.finish().map_err(|e| format!("MCAP finish: {e}"))?;
        Ok(self.writer.into_inner())
    }
}

/// Streaming latency statistics in constant memory: count, mean, max, and quantiles from a
/// log-spaced histogram (bins 0.5 % wide from 1 us to 100 s).
#[derive(Clone, Debug)]
pub struct LatencyStats {
    bins: Vec<u64>,
    count: u64,
    sum: f64,
    max: f64,
}

const LAT_MIN_MS: f64 = 1e-3;
const LAT_RATIO: f64 = 1.005;
const LAT_BINS: usize = 3700;

impl Default for LatencyStats {
    fn default() -> Self {
        Self { bins: vec![0; LAT_BINS], count: 0, sum: 0.0, max: 0.0 }
    }
}

impl LatencyStats {
    pub fn push(&mut self, v_ms: f64) {
        if !v_ms.is_finite() || v_ms < 0.0 {
            return;
        }
        let b = if v_ms <= LAT_MIN_MS { 0 } else { ((v_ms / LAT_MIN_MS).ln() / LAT_RATIO.ln()).ceil() as usize };
        self.bins[b.min(LAT_BINS - 1)] += 1;
        self.count += 1;
        self.sum += v_ms;
        self.max = self.max.max(v_ms);
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    pub fn mean(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum / self.count as f64)
    }

    pub fn max(&self) -> Option<f64> {
        (self.count > 0).then_some(self.max)
    }

    /// The q-quantile (nearest rank), to within 0.5 %.
    pub fn quantile(&self, q: f64) -> Option<f64> {
        if self.count == 0 {
            return None;
        }
        let rank = ((q.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (b, &n) in self.bins.iter().enumerate() {
            seen += n;
            if seen >= rank {
                // the bin's upper edge, never above the true maximum
                return Some((LAT_MIN_MS * LAT_RATIO.powi(b as i32)).min(self.max));
            }
        }
        Some(self.max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn c_style_exponents() {
        assert_eq!(format_e(1.0, 10), "1.0000000000e+00");
        assert_eq!(format_e(-0.000123, 3), "-1.230e-04");
        assert_eq!(format_e(1.5e123, 2), "1.50e+123");
        assert_eq!(format_e(0.0, 2), "0.00e+00");
        assert_eq!(stamp_seconds(1_600_000_000_123_456_789), "1600000000.123456789");
        assert_eq!(stamp_seconds(-1_500_000_000), "-1.500000000");
        assert_eq!(stamp_seconds(5), "0.000000005");
    }

    #[test]
    fn lines() {
        let p = Isometry3::from_parts(Translation3::new(1.0, 2.0, 3.0), UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::PI));
        let k = kitti_line(&Isometry3::identity());
        assert_eq!(k.split(' ').count(), 12);
        assert!(k.starts_with("1.0000000000e+00 0.0000000000e+00"));
        let t = tum_line(2_500_000_000, &p);
        let f: Vec<f64> = t.split(' ').map(|x| x.parse().unwrap()).collect();
        assert_eq!(f.len(), 8);
        assert_eq!(f[0], 2.5);
        assert_eq!(&f[1..4], &[1.0, 2.0, 3.0]);
        assert!(f[7] >= 0.0 && (f[6].abs() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn pose_stamped_cdr() {
        let p = Isometry3::translation(1.0, -2.0, 0.5);
        let b = encode_pose_stamped(3_000_000_007, "map", &p).unwrap();
        // header 4 + sec 4 + nsec 4 + len 4 + "map\0" 4 = 20 -> payload offset 16, aligned
        assert_eq!(&b[..4], &[0, 1, 0, 0]);
        assert_eq!(i32::from_le_bytes(b[4..8].try_into().unwrap()), 3);
        assert_eq!(u32::from_le_bytes(b[8..12].try_into().unwrap()), 7);
        assert_eq!(u32::from_le_bytes(b[12..16].try_into().unwrap()), 4);
        assert_eq!(&b[16..20], b"map\0");
        assert_eq!(b.len(), 20 + 7 * 8);
        assert_eq!(f64::from_le_bytes(b[20..28].try_into().unwrap()), 1.0);
        assert_eq!(f64::from_le_bytes(b[68..76].try_into().unwrap()), 1.0); // qw
        // "camera" + NUL ends at payload offset 19 -> 5 bytes of padding before position
        let b = encode_pose_stamped(0, "camera", &p).unwrap();
        assert_eq!(b.len(), 4 + 12 + 7 + 5 + 56);
        assert!(encode_pose_stamped(i64::MAX, "map", &p).is_err());
        assert_eq!(ros_time(-1), Some((-1, 999_999_999)));
    }

    #[test]
    fn latency_quantiles() {
        let mut s = LatencyStats::default();
        assert_eq!(s.quantile(0.99), None);
        for i in 1..=1000 {
            s.push(i as f64 / 10.0); // 0.1 .. 100 ms
        }
        assert_eq!(s.count(), 1000);
        assert!((s.mean().unwrap() - 50.05).abs() < 1e-9);
        let p99 = s.quantile(0.99).unwrap();
        assert!((p99 - 99.0).abs() / 99.0 < 0.006, "{p99}");
        let p50 = s.quantile(0.5).unwrap();
        assert!((p50 - 50.0).abs() / 50.0 < 0.006, "{p50}");
        assert_eq!(s.max(), Some(100.0));
    }
}
