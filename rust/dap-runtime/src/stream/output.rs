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
//!   little-endian, header.stamp = log time = publish time = the frame's stamp. For a model
//!   with the uncertainty head (decoder.covariance) two more channels
//!   ([`PoseMcapWriter::add_covariance_topics`]): geometry_msgs/msg/PoseWithCovarianceStamped
//!   and nav_msgs/msg/Odometry, their covariances converted to ROS's order and axes by
//!   [`ros_pose_covariance`] and [`ros_twist`] (docs/CONVENTIONS.md "Pose uncertainty").
//! - Covariance text ([`CovarianceWriter`]): per frame its index, stamp and the 36 values of
//!   the absolute covariance in the engine's convention.

use std::collections::BTreeMap;
use std::io::{Seek, Write};

use nalgebra::{Isometry3, Matrix6, Vector3};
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
/// timings_ms {decode, visual, inertial, dta_v, gnss, bcf, decoder, total},
/// log_var [rx ry rz tx ty tz] | null (the pair's predicted log-variances; null at frame 0
/// and for a model without decoder.covariance), pair_variance (exp of log_var: rad^2, m^2),
/// covariance_diag (the absolute pose covariance's diagonal, (phi, rho) order, this frame's
/// camera axes; zeros at frame 0; null without the head)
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
        "log_var": f.log_var.map_or(Value::Null, |lv| json!(lv.iter().map(|&v| v as f64).collect::<Vec<f64>>())),
        "pair_variance": f.log_var.map_or(Value::Null, |lv| json!(lv.iter().map(|&v| (v as f64).exp()).collect::<Vec<f64>>())),
        "covariance_diag": f.covariance.map_or(Value::Null, |c| json!((0..6).map(|i| c[i * 7]).collect::<Vec<f64>>())),
    })
}

// The ros2msg texts rosbag2 stores: the message's own fields, then each dependency after a
// separator line, fully qualified. Built from literal pieces so that the three schemas
// share them.
macro_rules! msg_sep {
    () => {
        "================================================================================\n"
    };
}
macro_rules! header_defs {
    () => {
        concat!(
            msg_sep!(),
            "MSG: std_msgs/Header\n",
            "builtin_interfaces/Time stamp\n",
            "string frame_id\n",
            msg_sep!(),
            "MSG: builtin_interfaces/Time\n",
            "int32 sec\n",
            "uint32 nanosec\n"
        )
    };
}
macro_rules! pose_defs {
    () => {
        concat!(
            msg_sep!(),
            "MSG: geometry_msgs/Pose\n",
            "geometry_msgs/Point position\n",
            "geometry_msgs/Quaternion orientation\n",
            msg_sep!(),
            "MSG: geometry_msgs/Point\n",
            "float64 x\n",
            "float64 y\n",
            "float64 z\n",
            msg_sep!(),
            "MSG: geometry_msgs/Quaternion\n",
            "float64 x 0\n",
            "float64 y 0\n",
            "float64 z 0\n",
            "float64 w 1\n"
        )
    };
}
macro_rules! pose_with_covariance_def {
    () => {
        concat!(msg_sep!(), "MSG: geometry_msgs/PoseWithCovariance\n", "geometry_msgs/Pose pose\n", "float64[36] covariance\n")
    };
}

/// geometry_msgs/msg/PoseStamped in the ros2msg text rosbag2 stores (dependencies after
/// separator lines).
pub const POSE_STAMPED_DEF: &str = concat!("std_msgs/Header header\n", "geometry_msgs/Pose pose\n", header_defs!(), pose_defs!());

/// geometry_msgs/msg/PoseWithCovarianceStamped (ros2msg).
pub const POSE_WITH_COVARIANCE_STAMPED_DEF: &str = concat!(
    "std_msgs/Header header\n",
    "geometry_msgs/PoseWithCovariance pose\n",
    header_defs!(),
    pose_with_covariance_def!(),
    pose_defs!()
);

/// nav_msgs/msg/Odometry (ros2msg).
pub const ODOMETRY_DEF: &str = concat!(
    "std_msgs/Header header\n",
    "string child_frame_id\n",
    "geometry_msgs/PoseWithCovariance pose\n",
    "geometry_msgs/TwistWithCovariance twist\n",
    header_defs!(),
    pose_with_covariance_def!(),
    pose_defs!(),
    msg_sep!(),
    "MSG: geometry_msgs/TwistWithCovariance\n",
    "geometry_msgs/Twist twist\n",
    "float64[36] covariance\n",
    msg_sep!(),
    "MSG: geometry_msgs/Twist\n",
    "geometry_msgs/Vector3 linear\n",
    "geometry_msgs/Vector3 angular\n",
    msg_sep!(),
    "MSG: geometry_msgs/Vector3\n",
    "float64 x\n",
    "float64 y\n",
    "float64 z\n"
);

/// ROS 2 time of a nanosecond stamp: (sec, nanosec), or None if sec does not fit int32.
pub fn ros_time(ns: i64) -> Option<(i32, u32)> {
    let sec = ns.div_euclid(1_000_000_000);
    let nsec = ns.rem_euclid(1_000_000_000) as u32;
    i32::try_from(sec).ok().map(|s| (s, nsec))
}

/// A ROS frame id as CDR can carry it: no NUL byte inside.
pub fn check_frame_id(id: &str) -> Result<(), String> {
    if id.contains('\0') {
        Err(format!("frame id {id:?} contains a NUL byte"))
    } else {
        Ok(())
    }
}

/// A little-endian CDR (XCDR1) payload being written: each primitive aligned to its size
/// relative to the payload start, after the 4-byte encapsulation header.
struct CdrOut(Vec<u8>);

impl CdrOut {
    fn new() -> Self {
        CdrOut(vec![0x00, 0x01, 0x00, 0x00])
    }

    fn align(&mut self, size: usize) {
        while (self.0.len() - 4) % size != 0 {
            self.0.push(0);
        }
    }

    fn u32(&mut self, v: u32) {
        self.align(4);
        self.0.extend_from_slice(&v.to_le_bytes());
    }

    fn f64(&mut self, v: f64) {
        self.align(8);
        self.0.extend_from_slice(&v.to_le_bytes());
    }

    fn f64s(&mut self, v: &[f64]) {
        for &x in v {
            self.f64(x);
        }
    }

    fn string(&mut self, s: &str) -> Result<(), String> {
        check_frame_id(s)?;
        let len = u32::try_from(s.len() + 1).map_err(|_| "frame_id too long".to_string())?;
        self.u32(len);
        self.0.extend_from_slice(s.as_bytes());
        self.0.push(0);
        Ok(())
    }

    /// std_msgs/Header.
    fn header(&mut self, stamp_ns: i64, frame_id: &str) -> Result<(), String> {
        let (sec, nsec) = ros_time(stamp_ns).ok_or_else(|| format!("stamp {stamp_ns} ns does not fit ROS 2 time (int32 seconds)"))?;
        self.align(4);
        self.0.extend_from_slice(&sec.to_le_bytes());
        self.u32(nsec);
        self.string(frame_id)
    }

    /// geometry_msgs/Pose: position, then the orientation (x y z w, w >= 0).
    fn pose(&mut self, p: &Isometry3<f64>) {
        let t = p.translation.vector;
        let q = quaternion_xyzw(p);
        self.f64s(&[t.x, t.y, t.z, q[0], q[1], q[2], q[3]]);
    }
}

/// CDR (little-endian) bytes of a PoseStamped.
pub fn encode_pose_stamped(stamp_ns: i64, frame_id: &str, p: &Isometry3<f64>) -> Result<Vec<u8>, String> {
    let mut b = CdrOut::new();
    b.header(stamp_ns, frame_id)?;
    b.pose(p);
    Ok(b.0)
}

/// CDR bytes of a PoseWithCovarianceStamped; `covariance` in ROS order and axes
/// ([`ros_pose_covariance`]).
pub fn encode_pose_with_covariance_stamped(
    stamp_ns: i64,
    frame_id: &str,
    p: &Isometry3<f64>,
    covariance: &[f64; 36],
) -> Result<Vec<u8>, String> {
    let mut b = CdrOut::new();
    b.header(stamp_ns, frame_id)?;
    b.pose(p);
    b.f64s(covariance);
    Ok(b.0)
}

/// A twist with its covariance, ROS order (linear x y z, angular x y z), in the child frame's
/// axes ([`ros_twist`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RosTwist {
    pub linear: [f64; 3],
    pub angular: [f64; 3],
    pub covariance: [f64; 36],
}

/// CDR bytes of a nav_msgs/Odometry: the pose (in `frame_id`) with its ROS covariance, the
/// twist (in `child_frame_id`) with its own.
pub fn encode_odometry(
    stamp_ns: i64,
    frame_id: &str,
    child_frame_id: &str,
    p: &Isometry3<f64>,
    pose_covariance: &[f64; 36],
    twist: &RosTwist,
) -> Result<Vec<u8>, String> {
    let mut b = CdrOut::new();
    b.header(stamp_ns, frame_id)?;
    b.string(child_frame_id)?;
    b.pose(p);
    b.f64s(pose_covariance);
    b.f64s(&twist.linear);
    b.f64s(&twist.angular);
    b.f64s(&twist.covariance);
    Ok(b.0)
}

/// The engine's absolute covariance (`FrameOutput.covariance`: 6x6 row-major, (phi, rho)
/// order, the right perturbation T_true = T Exp(xi) in the frame's own camera axes) as a ROS
/// PoseWithCovariance.covariance: 6x6 row-major in the order (x, y, z, rotX, rotY, rotZ), both
/// blocks in the parent (header.frame_id) axes: Sigma = B P C P^T B^T, P the reorder to
/// (rho, phi), B = blockdiag(R, R), R the pose's rotation. With t_true - t = R rho and
/// R_true = Exp(R phi) R (the ROS rotation error as a rotation vector about the parent's
/// fixed axes), B P maps the error vector exactly; the approximation is the first-order one
/// of the covariance itself (docs/CONVENTIONS.md "Pose uncertainty"). The result is
/// symmetrised ((S + S^T) / 2) against round-off.
pub fn ros_pose_covariance(pose: &Isometry3<f64>, covariance: &[f64; 36]) -> [f64; 36] {
    let r = pose.rotation.to_rotation_matrix().into_inner();
    let c = Matrix6::from_row_slice(covariance);
    // B P: ROS rows (x y z) read rho (our columns 3..6), rows (rotX..) read phi (0..3)
    let mut bp = Matrix6::zeros();
    bp.fixed_view_mut::<3, 3>(0, 3).copy_from(&r);
    bp.fixed_view_mut::<3, 3>(3, 0).copy_from(&r);
    let s = bp * c * bp.transpose();
    let s = (s + s.transpose()) * 0.5;
    let mut out = [0.0; 36];
    for (k, v) in out.iter_mut().enumerate() {
        *v = s[(k / 6, k % 6)];
    }
    out
}

/// The Odometry twist of a pair (`FrameOutput.relative` = (rx ry rz tx ty tz), pose T = (R, t)
/// of frame k+1 in camera k) over its interval `dt_s`, in the child frame's (camera k+1)
/// axes: linear = R^T t / dt (the pair's mean velocity), angular = log(R) / dt (the rotation
/// vector, the same in either camera's axes). Covariance = diag(exp(log_var)) / dt^2 in ROS
/// order (tx ty tz, rx ry rz): rho = R^T (t_true - t) is exactly the error of R^T t in the
/// estimated child axes; log(R Exp(phi)) = log(R) + J_r^-1 phi, taken with J_r = I (relative
/// error about half the pair's rotation angle).
pub fn ros_twist(relative: &[f32; 6], log_var: &[f32; 6], dt_s: f64) -> RosTwist {
    let step = pose::pose_from_output(relative);
    let linear: Vector3<f64> = step.rotation.inverse() * step.translation.vector / dt_s;
    let angular = step.rotation.scaled_axis() / dt_s;
    let mut covariance = [0.0; 36];
    for i in 0..6 {
        let ours = (i + 3) % 6; // ROS (x y z rotX rotY rotZ) <- ours (tx ty tz rx ry rz)
        covariance[i * 7] = (log_var[ours] as f64).exp() / (dt_s * dt_s);
    }
    RosTwist { linear: [linear.x, linear.y, linear.z], angular: [angular.x, angular.y, angular.z], covariance }
}

/// Topics and the child frame of the covariance channels of [`PoseMcapWriter`].
#[derive(Clone, Debug)]
pub struct CovarianceTopics {
    /// geometry_msgs/msg/PoseWithCovarianceStamped (default `/dap/pose_with_covariance`).
    pub pose: String,
    /// nav_msgs/msg/Odometry (default `/dap/odometry`).
    pub odometry: String,
    /// Odometry.child_frame_id (default `camera`).
    pub child_frame_id: String,
}

struct CovarianceChannels {
    pose: u16,
    odometry: u16,
    child_frame_id: String,
    pose_sequence: u32,
    odometry_sequence: u32,
    /// (frame, stamp_ns) of the last frame written: the start of the next pair.
    previous: Option<(usize, i64)>,
}

/// An MCAP file of PoseStamped messages, and for a model with the uncertainty head
/// PoseWithCovarianceStamped and Odometry ([`Self::add_covariance_topics`]).
pub struct PoseMcapWriter<W: Write + Seek> {
    writer: mcap::Writer<W>,
    channel: u16,
    topic: String,
    sequence: u32,
    frame_id: String,
    covariance: Option<CovarianceChannels>,
}

impl<W: Write + Seek> PoseMcapWriter<W> {
    pub fn new(out: W, topic: &str, frame_id: &str) -> Result<Self, String> {
        check_frame_id(frame_id)?;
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
        Ok(Self { writer, channel, topic: topic.to_string(), sequence: 0, frame_id: frame_id.to_string(), covariance: None })
    }

    /// Add the PoseWithCovarianceStamped and Odometry channels; [`Self::write_frame`] fills
    /// them from frames that carry a covariance.
    pub fn add_covariance_topics(&mut self, topics: &CovarianceTopics) -> Result<(), String> {
        check_frame_id(&topics.child_frame_id)?;
        let names = [&self.topic, &topics.pose, &topics.odometry];
        if names.iter().any(|t| t.is_empty()) || names[0] == names[1] || names[0] == names[2] || names[1] == names[2] {
            return Err(format!("the pose, pose-with-covariance and odometry topics must be three names, got {names:?}"));
        }
        let w = &mut self.writer;
        let mut channel = |name: &str, def: &str, topic: &str| -> Result<u16, String> {
            let schema = w.add_schema(name, "ros2msg", def.as_bytes()).map_err(|e| format!("MCAP schema: {e}"))?;
            w.add_channel(schema, topic, "cdr", &BTreeMap::new()).map_err(|e| format!("MCAP channel: {e}"))
        };
        let pose = channel("geometry_msgs/msg/PoseWithCovarianceStamped", POSE_WITH_COVARIANCE_STAMPED_DEF, &topics.pose)?;
        let odometry = channel("nav_msgs/msg/Odometry", ODOMETRY_DEF, &topics.odometry)?;
        self.covariance = Some(CovarianceChannels {
            pose,
            odometry,
            child_frame_id: topics.child_frame_id.clone(),
            pose_sequence: 0,
            odometry_sequence: 0,
            previous: None,
        });
        Ok(())
    }

    fn put(&mut self, channel: u16, sequence: u32, stamp_ns: i64, data: &[u8]) -> Result<(), String> {
        let time = u64::try_from(stamp_ns).map_err(|_| format!("negative stamp {stamp_ns} ns cannot be an MCAP log time"))?;
        let header = mcap::records::MessageHeader { channel_id: channel, sequence, log_time: time, publish_time: time };
        self.writer.write_to_known_channel(&header, data).map_err(|e| format!("MCAP write: {e}"))
    }

    /// One PoseStamped.
    pub fn write(&mut self, stamp_ns: i64, p: &Isometry3<f64>) -> Result<(), String> {
        let data = encode_pose_stamped(stamp_ns, &self.frame_id, p)?;
        self.put(self.channel, self.sequence, stamp_ns, &data)?;
        self.sequence = self.sequence.wrapping_add(1);
        Ok(())
    }

    /// A frame: its PoseStamped, and with the covariance channels its
    /// PoseWithCovarianceStamped (every frame with a covariance; zeros at frame 0) and its
    /// Odometry (frames 1.. whose pair has log-variances and follows the frame written
    /// before, dt = the stamp difference).
    pub fn write_frame(&mut self, f: &FrameOutput) -> Result<(), String> {
        self.write(f.stamp_ns, &f.pose)?;
        let Some(ch) = self.covariance.as_mut() else { return Ok(()) };
        let previous = ch.previous.replace((f.frame, f.stamp_ns));
        let Some(cov) = &f.covariance else { return Ok(()) };
        let ros_cov = ros_pose_covariance(&f.pose, cov);
        let data = encode_pose_with_covariance_stamped(f.stamp_ns, &self.frame_id, &f.pose, &ros_cov)?;
        let (pose_ch, pose_seq) = (ch.pose, ch.pose_sequence);
        ch.pose_sequence = ch.pose_sequence.wrapping_add(1);
        let odometry = match (previous, &f.relative, &f.log_var) {
            (Some((frame, stamp)), Some(rel), Some(lv)) if frame + 1 == f.frame && f.stamp_ns > stamp => {
                let twist = ros_twist(rel, lv, (f.stamp_ns - stamp) as f64 * 1e-9);
                let odom = encode_odometry(f.stamp_ns, &self.frame_id, &ch.child_frame_id, &f.pose, &ros_cov, &twist)?;
                let seq = ch.odometry_sequence;
                ch.odometry_sequence = ch.odometry_sequence.wrapping_add(1);
                Some((ch.odometry, seq, odom))
            }
            _ => None,
        };
        self.put(pose_ch, pose_seq, f.stamp_ns, &data)?;
        if let Some((channel, seq, odom)) = odometry {
            self.put(channel, seq, f.stamp_ns, &odom)?;
        }
        Ok(())
    }

    /// Write the summary and footer; the file is complete only after this.
    pub fn finish(mut self) -> Result<W, String> {
        self.writer.finish().map_err(|e| format!("MCAP finish: {e}"))?;
        Ok(self.writer.into_inner())
    }
}

/// Shortest text that reads back as the same f64 (`{:e}`), "nan" / "inf" / "-inf" otherwise.
fn exact_e(v: f64) -> String {
    if v.is_finite() {
        format!("{v:e}")
    } else {
        format_e(v, 0)
    }
}

/// The `--covariance` text file: a `#` header line, then per frame with a covariance
/// `frame stamp c00 c01 .. c55`: the frame index, the stamp in seconds (nine decimals) and
/// the absolute covariance's 36 values, row-major, in the engine's convention ((phi, rho)
/// right perturbation in the frame's camera axes; rad^2, rad m, m^2), each written as the
/// shortest decimal that reads back as the same f64. `numpy.loadtxt` reads it as (F, 38).
pub struct CovarianceWriter<W: Write> {
    out: W,
    started: bool,
}

/// The header line of [`CovarianceWriter`] (no newline).
pub fn covariance_header() -> String {
    let names: Vec<String> = (0..36).map(|k| format!("c{}{}", k / 6, k % 6)).collect();
    format!(
        "# frame stamp {} (absolute pose covariance, row-major 6x6, order rx ry rz tx ty tz, right perturbation in the \
         frame's camera axes: docs/CONVENTIONS.md \"Pose uncertainty\")",
        names.join(" ")
    )
}

impl<W: Write> CovarianceWriter<W> {
    pub fn new(out: W) -> Self {
        Self { out, started: false }
    }

    /// One line for a frame with a covariance; nothing for one without.
    pub fn write(&mut self, f: &FrameOutput) -> std::io::Result<()> {
        if !self.started {
            writeln!(self.out, "{}", covariance_header())?;
            self.started = true;
        }
        let Some(c) = &f.covariance else { return Ok(()) };
        let values: Vec<String> = c.iter().map(|&v| exact_e(v)).collect();
        writeln!(self.out, "{} {} {}", f.frame, stamp_seconds(f.stamp_ns), values.join(" "))
    }

    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }

    pub fn into_inner(self) -> W {
        self.out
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

    fn frame_out(frame: usize, stamp_ns: i64, pose: Isometry3<f64>, relative: Option<[f32; 6]>, head: bool) -> FrameOutput {
        FrameOutput {
            gnss_valid: true,
            ran_window: true,
            log_var: (head && relative.is_some()).then_some([-1.0, -2.0, -3.0, -4.0, -5.0, -6.0]),
            covariance: head.then(|| {
                let mut c = [0.0; 36];
                if frame > 0 {
                    for (k, v) in c.iter_mut().enumerate() {
                        // symmetric, positive definite (diagonally dominant), distinct entries
                        let (i, j) = (k / 6, k % 6);
                        *v = if i == j { 10.0 + i as f64 } else { 0.1 * (i + j) as f64 + 0.01 * (i * j) as f64 };
                    }
                }
                c
            }),
            ..FrameOutput::bare(frame, stamp_ns, pose, relative)
        }
    }

    fn so3_exp(phi: Vector3<f64>) -> UnitQuaternion<f64> {
        UnitQuaternion::from_scaled_axis(phi)
    }

    #[test]
    fn ros_pose_covariance_is_the_error_map_of_the_convention() {
        // identity pose: a pure reorder (rho, phi)
        let c: [f64; 36] = frame_out(1, 0, Isometry3::identity(), None, true).covariance.unwrap();
        let s = ros_pose_covariance(&Isometry3::identity(), &c);
        let perm = [3, 4, 5, 0, 1, 2];
        for i in 0..6 {
            for j in 0..6 {
                assert_eq!(s[i * 6 + j], c[perm[i] * 6 + perm[j]], "({i}, {j})");
            }
        }
        // a rotated pose: the ROS error (t_true - t, log(R_true R^T)) of a perturbed pose
        // T_true = (R Exp(phi), t + R rho) is B P xi; a rank-one covariance xi xi^T becomes e e^T
        let pose = Isometry3::from_parts(
            Translation3::new(3.0, -1.0, 20.0),
            UnitQuaternion::from_rotation_matrix(&pose::euler_to_rotation(0.3, -0.2, 1.1)),
        );
        let phi = Vector3::new(2e-3, -1e-3, 3e-3);
        let rho = Vector3::new(0.1, 0.05, -0.2);
        let r = pose.rotation;
        let rot_true = r * so3_exp(phi);
        let e_pos = (pose.translation.vector + r * rho) - pose.translation.vector;
        let e_rot = (rot_true * r.inverse()).scaled_axis();
        let e = [e_pos.x, e_pos.y, e_pos.z, e_rot.x, e_rot.y, e_rot.z];
        let xi = [phi.x, phi.y, phi.z, rho.x, rho.y, rho.z];
        let mut rank_one = [0.0; 36];
        for k in 0..36 {
            rank_one[k] = xi[k / 6] * xi[k % 6];
        }
        let s = ros_pose_covariance(&pose, &rank_one);
        for k in 0..36 {
            let want = e[k / 6] * e[k % 6];
            assert!((s[k] - want).abs() <= 1e-12 * (1e-2 + want.abs()), "{k}: {} vs {want}", s[k]);
        }
        // symmetric, and the trace of each block is kept (a rotation)
        let s = ros_pose_covariance(&pose, &c);
        for i in 0..6 {
            for j in 0..6 {
                assert_eq!(s[i * 6 + j], s[j * 6 + i]);
            }
        }
        let tr = |m: &[f64; 36], o: usize| (0..3).map(|i| m[(o + i) * 7]).sum::<f64>();
        assert!((tr(&s, 0) - tr(&c, 3)).abs() < 1e-12 && (tr(&s, 3) - tr(&c, 0)).abs() < 1e-12);
    }

    #[test]
    fn twist_of_a_pair() {
        let (a, dt) = (0.1f64, 0.1);
        let rel = [0.0, a as f32, 0.0, 0.05, 0.0, 1.0];
        let lv = [-1.0f32, -2.0, -3.0, -4.0, -5.0, -6.0];
        let tw = ros_twist(&rel, &lv, dt);
        let ra = (a as f32) as f64;
        let (c, s) = (ra.cos(), ra.sin());
        let (tx, tz) = (0.05f32 as f64, 1.0);
        // R = Ry(a): R^T t = (c tx - s tz, 0, s tx + c tz)
        let want = [(c * tx - s * tz) / dt, 0.0, (s * tx + c * tz) / dt];
        for i in 0..3 {
            assert!((tw.linear[i] - want[i]).abs() < 1e-12, "{:?} vs {want:?}", tw.linear);
        }
        assert!((tw.angular[0]).abs() < 1e-12 && (tw.angular[1] - ra / dt).abs() < 1e-12 && tw.angular[2].abs() < 1e-12);
        let diag = [-4.0f64, -5.0, -6.0, -1.0, -2.0, -3.0];
        for i in 0..6 {
            for j in 0..6 {
                let want = if i == j { diag[i].exp() / (dt * dt) } else { 0.0 };
                assert!((tw.covariance[i * 6 + j] - want).abs() <= 1e-15 * want.abs().max(1.0), "({i}, {j})");
            }
        }
    }

    #[test]
    fn covariance_messages_cdr() {
        use crate::input::cdr::CdrReader;
        let pose = Isometry3::from_parts(Translation3::new(1.0, 2.0, 3.0), so3_exp(Vector3::new(0.1, 0.2, 0.3)));
        let cov: [f64; 36] = std::array::from_fn(|k| k as f64 * 0.5);
        let b = encode_pose_with_covariance_stamped(1_600_000_000_250_000_000, "odom", &pose, &cov).unwrap();
        // header 4 | sec nsec 8 | len 4 + "odom\0" 5 -> 21, padded to 24 | pose 56 | cov 288
        assert_eq!(b.len(), 4 + 24 + 56 + 288);
        let mut r = CdrReader::new(&b, "PoseWithCovarianceStamped").unwrap();
        let h = r.header().unwrap();
        assert_eq!((h.stamp.sec, h.stamp.nanosec, h.frame_id.as_str()), (1_600_000_000, 250_000_000, "odom"));
        let p: [f64; 7] = r.f64_array("pose").unwrap();
        let q = quaternion_xyzw(&pose);
        assert_eq!(p, [1.0, 2.0, 3.0, q[0], q[1], q[2], q[3]]);
        assert_eq!(r.f64_array::<36>("covariance").unwrap(), cov);
        assert_eq!(r.remaining(), 0);
        // the PoseStamped prefix is the same bytes
        assert_eq!(&b[..b.len() - 288], &encode_pose_stamped(1_600_000_000_250_000_000, "odom", &pose).unwrap()[..]);

        let twist = RosTwist { linear: [4.0, 5.0, 6.0], angular: [7.0, 8.0, 9.0], covariance: std::array::from_fn(|k| -(k as f64)) };
        let b = encode_odometry(5, "map", "camera", &pose, &cov, &twist).unwrap();
        let mut r = CdrReader::new(&b, "Odometry").unwrap();
        assert_eq!(r.header().unwrap().frame_id, "map");
        assert_eq!(r.string("child_frame_id").unwrap(), "camera");
        // "map\0" ends at 16, child len at 16, "camera\0" 20..27, pose from 32
        assert_eq!(r.position(), 27);
        assert_eq!(r.f64_array::<7>("pose").unwrap()[..3], [1.0, 2.0, 3.0]);
        assert_eq!(r.f64_array::<36>("pose.covariance").unwrap(), cov);
        assert_eq!(r.f64_array::<3>("linear").unwrap(), twist.linear);
        assert_eq!(r.f64_array::<3>("angular").unwrap(), twist.angular);
        assert_eq!(r.f64_array::<36>("twist.covariance").unwrap(), twist.covariance);
        assert_eq!(r.remaining(), 0);
        assert_eq!(b.len(), 4 + 32 + 56 + 288 + 48 + 288);
        assert!(encode_odometry(5, "map", "cam\0era", &pose, &cov, &twist).is_err());
        assert!(PoseMcapWriter::new(std::io::Cursor::new(Vec::new()), "/p", "m\0").is_err());
        let mut w = PoseMcapWriter::new(std::io::Cursor::new(Vec::new()), "/p", "m").unwrap();
        let same = CovarianceTopics { pose: "/p".into(), odometry: "/o".into(), child_frame_id: "c".into() };
        assert!(w.add_covariance_topics(&same).is_err());
    }

    #[test]
    fn mcap_covariance_channels_and_text() {
        let step = pose::pose_from_output(&[0.01, 0.02, -0.03, 0.1, 0.0, 1.0]);
        let frames: Vec<FrameOutput> = (0..4)
            .map(|k| {
                let rel = (k > 0).then_some([0.01, 0.02, -0.03, 0.1, 0.0, 1.0]);
                let mut pose = Isometry3::identity();
                for _ in 0..k {
                    pose *= step;
                }
                frame_out(k, 1_000_000_000 + 100_000_000 * k as i64, pose, rel, true)
            })
            .collect();
        let mut w = PoseMcapWriter::new(std::io::Cursor::new(Vec::new()), "/dap/pose", "odom").unwrap();
        let topics = CovarianceTopics { pose: "/pc".into(), odometry: "/odom".into(), child_frame_id: "cam".into() };
        w.add_covariance_topics(&topics).unwrap();
        for f in &frames {
            w.write_frame(f).unwrap();
        }
        let bytes = w.finish().unwrap().into_inner();
        let mut counts = BTreeMap::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            let schema = m.channel.schema.as_ref().unwrap();
            *counts.entry((m.channel.topic.clone(), schema.name.clone())).or_insert(0) += 1;
            if m.channel.topic == "/odom" {
                assert_eq!(&schema.data[..], ODOMETRY_DEF.as_bytes());
                let k = ((m.log_time - 1_000_000_000) / 100_000_000) as usize;
                let f = &frames[k];
                let want = encode_odometry(
                    f.stamp_ns,
                    "odom",
                    "cam",
                    &f.pose,
                    &ros_pose_covariance(&f.pose, f.covariance.as_ref().unwrap()),
                    &ros_twist(f.relative.as_ref().unwrap(), f.log_var.as_ref().unwrap(), 0.1),
                )
                .unwrap();
                assert_eq!(&m.data[..], &want[..]);
            }
        }
        let n = |t: &str, s: &str| counts.get(&(t.to_string(), s.to_string())).copied().unwrap_or(0);
        assert_eq!(n("/dap/pose", "geometry_msgs/msg/PoseStamped"), 4);
        assert_eq!(n("/pc", "geometry_msgs/msg/PoseWithCovarianceStamped"), 4);
        assert_eq!(n("/odom", "nav_msgs/msg/Odometry"), 3); // from the first pair on
        // frames without a covariance (a model without the head): PoseStamped only
        let mut w = PoseMcapWriter::new(std::io::Cursor::new(Vec::new()), "/dap/pose", "odom").unwrap();
        w.add_covariance_topics(&topics).unwrap();
        for k in 0..3 {
            w.write_frame(&frame_out(k, 1 + k as i64, Isometry3::identity(), (k > 0).then_some([0.0; 6]), false)).unwrap();
        }
        let bytes = w.finish().unwrap().into_inner();
        assert!(mcap::MessageStream::new(&bytes).unwrap().all(|m| m.unwrap().channel.topic == "/dap/pose"));

        // the text file: header, one line per frame, exact values
        let mut t = CovarianceWriter::new(Vec::new());
        for f in &frames {
            t.write(f).unwrap();
        }
        t.write(&frame_out(9, 0, Isometry3::identity(), None, false)).unwrap(); // no covariance: no line
        let text = String::from_utf8(t.into_inner()).unwrap();
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some(covariance_header().as_str()));
        let rows: Vec<Vec<&str>> = lines.map(|l| l.split(' ').collect()).collect();
        assert_eq!(rows.len(), 4);
        for (row, f) in rows.iter().zip(&frames) {
            assert_eq!(row.len(), 38);
            assert_eq!(row[0], f.frame.to_string());
            assert_eq!(row[1], stamp_seconds(f.stamp_ns));
            let back: Vec<f64> = row[2..].iter().map(|v| v.parse().unwrap()).collect();
            assert_eq!(&back[..], &f.covariance.unwrap()[..]);
        }
        assert_eq!(exact_e(0.1), "1e-1");
        assert_eq!(exact_e(f64::NAN), "nan");
        // the JSON-lines fields
        let rec = frame_record(&frames[2]);
        assert_eq!(rec["log_var"][3].as_f64(), Some(-4.0));
        assert_eq!(rec["pair_variance"][0].as_f64(), Some((-1.0f64).exp()));
        assert_eq!(rec["covariance_diag"][5].as_f64(), Some(15.0));
        assert!(frame_record(&frames[0])["log_var"].is_null());
        let rec = frame_record(&frame_out(2, 0, Isometry3::identity(), Some([0.0; 6]), false));
        assert!(rec["log_var"].is_null() && rec["pair_variance"].is_null() && rec["covariance_diag"].is_null());
    }
}
