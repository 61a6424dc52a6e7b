//! `dap-pose run`: a recording or KITTI sequence through the stream engine
//! (dap_runtime::stream), poses to a file, optional JSON-lines log and PoseStamped MCAP.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::builder::TypedValueParser as _;
use clap::{Args, ValueEnum};
use dap_runtime::input::{Event, KittiOptions, KittiSource, McapSource, Source, TopicOptions};
use dap_runtime::stream::output::{frame_record, stamp_seconds, CovarianceTopics, CovarianceWriter};
use dap_runtime::stream::plausibility::{self, Guarded, Limits};
use dap_runtime::stream::{
    EngineOptions, FrameOutput, LatencyStats, Lookahead, OffsetMode, PoseFormat, PoseMcapWriter, PoseWriter, Warning, WarningKind,
};
use dap_runtime::DapPose;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde_json::json;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum FormatArg {
    /// 12 numbers a line (row-major 3x4), as the KITTI devkit and evo read.
    Kitti,
    /// `t x y z qx qy qz qw`, t in seconds.
    Tum,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum)]
pub enum OffsetModeArg {
    /// Per-frame DTA argmax (equals the offline evaluation protocol).
    #[default]
    Argmax,
    /// The running median of the per-frame shifts selects the IMU candidate.
    Robust,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum)]
pub enum LookaheadArg {
    /// Wait for the frames that fix the IMU grid of the newest pair (offline-exact on any
    /// frame timing; up to one frame more latency).
    #[default]
    Exact,
    /// offset_max x 10 ms of IMU look-ahead, grid extrapolated past the newest frame (exact
    /// for a constant frame rate).
    Extrapolate,
}

#[derive(Args, Debug)]
pub struct RunArgs {
    /// Weights file written by `python -m dap.export` (model.safetensors).
    #[arg(long, value_name = "MODEL.safetensors")]
    pub weights: PathBuf,
    /// An MCAP recording, or a KITTI sequence folder ROOT/sequences/XX (or ROOT with
    /// --sequence XX).
    #[arg(long, value_name = "FILE.mcap|DIR")]
    pub input: PathBuf,
    /// Sequence name when --input is a KITTI data root.
    #[arg(long, value_name = "XX")]
    pub sequence: Option<String>,
    /// Poses out, one line per camera frame (frame 0 = identity).
    #[arg(long, value_name = "POSES.txt")]
    pub output: PathBuf,
    #[arg(long, value_enum, default_value_t = FormatArg::Kitti)]
    pub format: FormatArg,
    /// JSON-lines log, one record per frame (pose, relative pose, shifts, offsets, timings).
    #[arg(long, value_name = "FRAMES.jsonl")]
    pub log: Option<PathBuf>,
    /// Also write the poses as geometry_msgs/msg/PoseStamped to an MCAP file.
    #[arg(long, value_name = "OUT.mcap")]
    pub pose_mcap: Option<PathBuf>,
    /// Topic of --pose-mcap.
    #[arg(long, default_value = "/dap/pose")]
    pub pose_topic: String,
    /// header.frame_id of --pose-mcap (the parent frame: camera 0 of frame 0).
    #[arg(long, default_value = "map")]
    pub frame_id: String,
    /// Odometry.child_frame_id of --pose-mcap (the camera; its twist's axes).
    #[arg(long, default_value = "camera")]
    pub child_frame_id: String,
    /// --pose-mcap topic of geometry_msgs/msg/PoseWithCovarianceStamped (models with
    /// decoder.covariance only).
    #[arg(long, default_value = "/dap/pose_with_covariance")]
    pub pose_covariance_topic: String,
    /// --pose-mcap topic of nav_msgs/msg/Odometry (models with decoder.covariance only).
    #[arg(long, default_value = "/dap/odometry")]
    pub odometry_topic: String,
    /// The absolute pose covariance per frame as text: frame, stamp, 36 values (row-major,
    /// rx ry rz tx ty tz right perturbation in the camera's axes; docs/STREAMS.md). Needs a
    /// model with decoder.covariance.
    #[arg(long, value_name = "COVARIANCE.txt")]
    pub covariance: Option<PathBuf>,
    /// Camera topic (MCAP; auto-detected when the file has exactly one).
    #[arg(long, value_name = "T")]
    pub image_topic: Option<String>,
    /// IMU topic (MCAP).
    #[arg(long, value_name = "T")]
    pub imu_topic: Option<String>,
    /// GNSS topic (MCAP).
    #[arg(long, value_name = "T")]
    pub gnss_topic: Option<String>,
    /// Run a VIG model on input without GNSS, feeding zeros (every pair an outage).
    #[arg(long)]
    pub allow_no_gnss: bool,
    /// KITTI folder input only: shift every IMU stamp by this many seconds (as
    /// `python -m dap.data.to_mcap --imu-delay`).
    #[arg(long, value_name = "SECONDS", allow_hyphen_values = true)]
    pub imu_delay: Option<f64>,
    /// KITTI folder input only: use the first N frames.
    #[arg(long, value_name = "N")]
    pub max_frames: Option<usize>,
    /// Worker threads (rayon pool; default: all cores).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Precision of the convolutions and the large Linear layers: fp32 (default) or bf16
    /// (bf16 weights and activations, fp32 accumulation; needs a CPU with AVX512-BF16,
    /// uses AMX where present; refused with an error elsewhere). docs/RUNTIME.md, "bf16".
    #[arg(long, default_value = "fp32", value_name = "fp32|bf16")]
    pub precision: String,
    #[arg(long, value_enum, default_value_t = OffsetModeArg::Argmax)]
    pub offset_mode: OffsetModeArg,
    /// Frames in the running offset median.
    #[arg(long, default_value_t = 50, value_name = "N")]
    pub offset_window: usize,
    #[arg(long, value_enum, default_value_t = LookaheadArg::Exact)]
    pub lookahead: LookaheadArg,
    /// Gyro full scale per axis (rad/s): a sample beyond it is rejected (a missing sample).
    /// Default just above 2000 deg/s, the largest common MEMS setting (docs/STREAMS.md,
    /// "Plausibility").
    #[arg(long, allow_negative_numbers = true, value_name = "RAD_S", default_value_t = plausibility::DEFAULT_GYRO_RANGE, value_parser = sensor_range)]
    pub gyro_range: f64,
    /// Accelerometer full scale per axis (m/s^2): beyond it a sample is rejected. Default
    /// 16.3 g, just above the common +-16 g setting.
    #[arg(long, allow_negative_numbers = true, value_name = "M_S2", default_value_t = plausibility::DEFAULT_ACCEL_RANGE, value_parser = sensor_range)]
    pub accel_range: f64,
    /// An IMU channel repeating exactly one value for more than N consecutive samples is stuck
    /// or saturated: the whole run is rejected (each sample waits one sample period for the
    /// next). 0 switches the rule and the wait off (a channel that is constant on this
    /// hardware).
    #[arg(long, allow_negative_numbers = true, value_name = "N", default_value_t = plausibility::DEFAULT_STUCK_SAMPLES,
          value_parser = clap::value_parser!(u64).range(0..=100_000).map(|v| v as usize))]
    pub stuck_samples: usize,
    /// Largest speed (m/s) a GNSS fix may imply from the previous accepted fix (plus a noise
    /// margin); a faster fix is an outlier and rejected.
    #[arg(long, allow_negative_numbers = true, value_name = "M_S", default_value_t = plausibility::DEFAULT_GNSS_MAX_SPEED, value_parser = speed_limit)]
    pub gnss_max_speed: f64,
    /// Altitude range of a plausible GNSS fix (m), MIN MAX.
    #[arg(long, value_name = "M", num_args = 2, allow_negative_numbers = true,
          default_values_t = [plausibility::DEFAULT_ALTITUDE_RANGE.0, plausibility::DEFAULT_ALTITUDE_RANGE.1])]
    pub gnss_altitude_range: Vec<f64>,
    /// GNSS fixes within this distance (m) of the first fix of their span count as not
    /// moving; while the IMU shows motion they are rejected as frozen. 0 switches it off.
    #[arg(long, allow_negative_numbers = true, value_name = "M", default_value_t = plausibility::DEFAULT_GNSS_STATIC_RADIUS)]
    pub gnss_static_radius: f64,
    /// Write the final summary as JSON.
    #[arg(long, value_name = "SUMMARY.json")]
    pub summary_json: Option<PathBuf>,
    /// No progress bar and no summary (warnings and errors still go to stderr).
    #[arg(long)]
    pub quiet: bool,
}

fn sensor_range(s: &str) -> Result<f64, String> {
    positive(s, plausibility::MAX_SENSOR_RANGE)
}

fn speed_limit(s: &str) -> Result<f64, String> {
    positive(s, plausibility::MAX_GNSS_SPEED)
}

fn positive(s: &str, max: f64) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|e| format!("{e}"))?;
    if v.is_finite() && v > 0.0 && v <= max {
        Ok(v)
    } else {
        Err(format!("must be a number in (0, {max:e}]"))
    }
}

impl RunArgs {
    /// The plausibility limits the options set (the rest at their defaults).
    pub fn limits(&self) -> Limits {
        let (lo, hi) = match self.gnss_altitude_range.as_slice() {
            [lo, hi] => (*lo, *hi),
            _ => plausibility::DEFAULT_ALTITUDE_RANGE,
        };
        Limits {
            gyro_range: self.gyro_range,
            accel_range: self.accel_range,
            stuck_samples: self.stuck_samples,
            gnss_max_speed: self.gnss_max_speed,
            altitude_min: lo,
            altitude_max: hi,
            gnss_static_radius: self.gnss_static_radius,
            ..Limits::default()
        }
    }
}

/// Shows the first few warnings of each kind, then says that the rest are only counted.
struct WarningPrinter {
    shown: HashMap<WarningKind, u64>,
    limit: u64,
}

impl WarningPrinter {
    fn print(&mut self, w: &Warning, pb: &ProgressBar) {
        let n = self.shown.entry(w.kind).or_default();
        *n += 1;
        if *n <= self.limit {
            pb.suspend(|| tell!("warning: [{}] {} (stamp {} s)", w.kind, w.message, stamp_seconds(w.stamp_ns)));
        } else if *n == self.limit + 1 {
            pb.suspend(|| tell!("warning: [{}] further warnings of this kind are not shown (counted in the summary)", w.kind));
        }
    }
}

struct Outputs {
    poses: PoseWriter<BufWriter<File>>,
    log: Option<BufWriter<File>>,
    mcap: Option<PoseMcapWriter<BufWriter<File>>>,
    covariance: Option<CovarianceWriter<BufWriter<File>>>,
}

fn create(path: &Path, what: &str) -> Result<BufWriter<File>, String> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| format!("cannot create {}: {e}", parent.display()))?;
    }
    File::create(path).map(BufWriter::new).map_err(|e| format!("cannot create {what} {}: {e}", path.display()))
}

impl Outputs {
    fn write(&mut self, f: &FrameOutput, args: &RunArgs) -> Result<(), String> {
        self.poses.write(f).map_err(|e| format!("writing {}: {e}", args.output.display()))?;
        if let Some(log) = &mut self.log {
            writeln!(log, "{}", frame_record(f)).map_err(|e| format!("writing the log: {e}"))?;
        }
        if let Some(m) = &mut self.mcap {
            m.write_frame(f)?;
        }
        if let Some(c) = &mut self.covariance {
            c.write(f).map_err(|e| format!("writing the covariance file: {e}"))?;
        }
        Ok(())
    }

    fn finish(self) -> Result<(), String> {
        let mut poses = self.poses;
        poses.flush().map_err(|e| format!("writing poses: {e}"))?;
        if let Some(mut log) = self.log {
            log.flush().map_err(|e| format!("writing the log: {e}"))?;
        }
        if let Some(m) = self.mcap {
            m.finish()?.flush().map_err(|e| format!("writing the pose MCAP: {e}"))?;
        }
        if let Some(mut c) = self.covariance {
            c.flush().map_err(|e| format!("writing the covariance file: {e}"))?;
        }
        Ok(())
    }
}

/// The --pose-mcap writer: PoseStamped, and with the head the covariance topics.
fn pose_mcap(out: BufWriter<File>, args: &RunArgs, head: bool) -> Result<PoseMcapWriter<BufWriter<File>>, String> {
    let mut m = PoseMcapWriter::new(out, &args.pose_topic, &args.frame_id)?;
    if head {
        let topics = CovarianceTopics {
            pose: args.pose_covariance_topic.clone(),
            odometry: args.odometry_topic.clone(),
            child_frame_id: args.child_frame_id.clone(),
        };
        m.add_covariance_topics(&topics)?;
    } else if !args.quiet {
        tell!("note: the model has no uncertainty head (decoder.covariance): --pose-mcap holds {} only", args.pose_topic);
    }
    Ok(m)
}

fn open_source(args: &RunArgs) -> Result<(Source, Option<u64>, bool), String> {
    let topics = TopicOptions { image: args.image_topic.clone(), imu: args.imu_topic.clone(), gnss: args.gnss_topic.clone() };
    if args.input.is_dir() {
        let delay_ns = match args.imu_delay {
            Some(d) if !d.is_finite() => return Err(format!("--imu-delay must be finite, got {d}")),
            Some(d) => (d * 1e9).round_ties_even() as i64,
            None => 0,
        };
        if args.image_topic.is_some() || args.imu_topic.is_some() || args.gnss_topic.is_some() {
            return Err("--image-topic / --imu-topic / --gnss-topic apply to MCAP input, not a KITTI folder".into());
        }
        let opts = KittiOptions { imu_delay_ns: delay_ns, max_frames: args.max_frames };
        let src = match &args.sequence {
            Some(name) => KittiSource::open(&args.input, name, &opts).map_err(|e| e.to_string()),
            None => KittiSource::open_sequence_dir(&args.input, &opts).map_err(|e| {
                if args.input.join("sequences").is_dir() {
                    format!("{e}; {} looks like a KITTI data root: name the sequence with --sequence XX", args.input.display())
                } else {
                    e.to_string()
                }
            }),
        }?;
        let frames = src.num_frames() as u64;
        let gnss = src.gnss.is_some();
        Ok((Source::Kitti(src), Some(frames), gnss))
    } else {
        if args.sequence.is_some() {
            return Err("--sequence needs a KITTI data root as --input".into());
        }
        if args.imu_delay.is_some() || args.max_frames.is_some() {
            return Err("--imu-delay and --max-frames apply to KITTI folder input only".into());
        }
        let src = McapSource::open(&args.input, &topics).map_err(|e| e.to_string())?;
        let frames = src.message_count(&src.topics().image);
        let gnss = src.topics().gnss.is_some();
        Ok((Source::Mcap(src), frames, gnss))
    }
}

fn progress(total: Option<u64>, quiet: bool) -> ProgressBar {
    if quiet || !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let pb = match total {
        Some(n) => ProgressBar::with_draw_target(Some(n), ProgressDrawTarget::stderr()),
        None => ProgressBar::with_draw_target(None, ProgressDrawTarget::stderr()),
    };
    let template = if total.is_some() {
        "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} frames (ETA {eta}) {msg}"
    } else {
        "{spinner} [{elapsed_precise}] {pos} frames {msg}"
    };
    pb.set_style(ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar()));
    pb
}

pub fn run(args: &RunArgs) -> ExitCode {
    // limits clap cannot check alone (a range's order, the still radius): bad arguments, exit 2
    if let Err(e) = args.limits().validate() {
        tell!("error: plausibility limits: {e}");
        return ExitCode::from(2);
    }
    match run_inner(args) {
        Ok(code) => code,
        Err(msg) => {
            tell!("error: {msg}");
            ExitCode::FAILURE
        }
    }
}

fn run_inner(args: &RunArgs) -> Result<ExitCode, String> {
    if let Some(n) = args.threads {
        if n == 0 {
            return Err("--threads must be at least 1".into());
        }
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global().map_err(|e| format!("--threads: {e}"))?;
    }
    if args.offset_window == 0 {
        return Err("--offset-window must be at least 1".into());
    }
    let precision = dap_runtime::ops::gemm::Precision::parse(&args.precision).map_err(|e| format!("--precision {}: {e}", args.precision))?;
    let model = dap_runtime::ops::gemm::with_precision(precision, || DapPose::load(&args.weights)).map_err(|e| format!("{}: {e}", args.weights.display()))?;
    let (source, total_frames, has_gnss_input) = open_source(args)?;
    let cfg = &model.config;
    if model.has_gnss() && !has_gnss_input && !args.allow_no_gnss {
        return Err(format!(
            "{}: the model ({} {}) needs GNSS but the input has none ({}); pass --allow-no-gnss to feed zeros \
             (every pair counts as a GNSS outage)",
            args.input.display(),
            cfg.name,
            cfg.modalities.as_str(),
            source.describe()
        ));
    }
    let opts = EngineOptions {
        offset_mode: match args.offset_mode {
            OffsetModeArg::Argmax => OffsetMode::Argmax,
            OffsetModeArg::Robust => OffsetMode::Robust,
        },
        offset_window: args.offset_window,
        lookahead: match args.lookahead {
            LookaheadArg::Exact => Lookahead::Exact,
            LookaheadArg::Extrapolate => Lookahead::Extrapolate,
        },
        ..EngineOptions::default()
    };
    let limits = args.limits();
    let mut engine = Guarded::new(&model, opts, limits.clone()).map_err(|e| format!("plausibility limits: {e}"))?;
    let format = match args.format {
        FormatArg::Kitti => PoseFormat::Kitti,
        FormatArg::Tum => PoseFormat::Tum,
    };
    // the covariance outputs need the uncertainty head (docs/STREAMS.md, "Pose uncertainty outputs")
    let head = cfg.decoder.covariance;
    if args.covariance.is_some() && !head {
        return Err(format!("--covariance: the model {} has no uncertainty head (decoder.covariance)", args.weights.display()));
    }
    let mut outputs = Outputs {
        poses: PoseWriter::new(create(&args.output, "poses file")?, format),
        log: args.log.as_deref().map(|p| create(p, "log")).transpose()?,
        mcap: match &args.pose_mcap {
            Some(p) => Some(pose_mcap(create(p, "pose MCAP")?, args, head)?),
            None => None,
        },
        covariance: args.covariance.as_deref().map(|p| create(p, "covariance file").map(CovarianceWriter::new)).transpose()?,
    };
    if model.has_gnss() && !has_gnss_input {
        tell!("warning: no GNSS input: the model's GNSS branch gets zeros (--allow-no-gnss)");
    }
    let pb = progress(total_frames, args.quiet);
    let mut printer = WarningPrinter { shown: HashMap::new(), limit: 5 };
    let mut latency = LatencyStats::default();
    let mut latency_all = LatencyStats::default();
    let wall = Instant::now();
    let skip_gnss = !model.has_gnss();

    // a NaN / Inf model output is replaced by the last finite step (warning non_finite_pose,
    // from the engine wrapper, naming the window's input); the poses written stay finite
    let mut handle = |outs: Vec<FrameOutput>, outputs: &mut Outputs| -> Result<(), String> {
        for f in outs {
            outputs.write(&f, args)?;
            if f.ran_window {
                latency.push(f.times.total_ms());
            }
            if f.frame > 0 {
                latency_all.push(f.times.total_ms());
            }
        }
        Ok(())
    };

    let mut failure: Option<String> = None;
    for event in source.events() {
        let event = match event {
            Ok(e) => e,
            Err(e) => {
                failure = Some(e.to_string());
                break;
            }
        };
        if skip_gnss && matches!(event, Event::Gnss { .. }) {
            continue;
        }
        let is_image = matches!(event, Event::Image { .. });
        match engine.push(&event) {
            Ok(outs) => {
                if let Err(e) = handle(outs, &mut outputs) {
                    failure = Some(e);
                    break;
                }
            }
            Err(e) => {
                failure = Some(e.to_string());
                break;
            }
        }
        for w in engine.take_warnings() {
            printer.print(&w, &pb);
        }
        if is_image {
            pb.set_position(engine.engine().stats().frames_in);
        }
    }
    if failure.is_none() {
        match engine.finish() {
            Ok(outs) => {
                if let Err(e) = handle(outs, &mut outputs) {
                    failure = Some(e);
                }
            }
            Err(e) => failure = Some(e.to_string()),
        }
        for w in engine.take_warnings() {
            printer.print(&w, &pb);
        }
    }
    pb.finish_and_clear();
    // close the files even after a failure, so that what was written is readable
    let closed = outputs.finish();
    if let Some(msg) = failure {
        return Err(msg);
    }
    closed?;

    let wall_s = wall.elapsed().as_secs_f64();
    let summary = summary_json(&engine, &latency, &latency_all, wall_s, source.describe(), args, &limits);
    if let Some(p) = &args.summary_json {
        let mut f = create(p, "summary")?;
        writeln!(f, "{}", serde_json::to_string_pretty(&summary).unwrap_or_default())
            .and_then(|_| f.flush())
            .map_err(|e| format!("writing {}: {e}", p.display()))?;
    }
    if !args.quiet {
        tell_raw!("{}", summary_text(&summary));
    }
    let stats = engine.stats();
    if stats.poses_out == 0 {
        let why = if stats.frames_in == 0 {
            format!("the input has no camera frames ({})", source.describe())
        } else {
            format!("all {} camera frames were dropped (see the warnings above)", stats.frames_in)
        };
        return Err(format!("{}: no poses: {why}; {} is empty", args.input.display(), args.output.display()));
    }
    let contained = engine.contained_poses();
    if contained > 0 && engine.finite_poses() == 0 {
        // not one finite output on input within the plausibility limits: the model, not the input
        return Err(format!(
            "{contained} of {} poses are NaN or infinite: every window's output was, on input within the plausibility \
             limits (written to {} as zero motion); the model's output is not usable: check the weights \
             (`dap-pose inspect`)",
            stats.poses_out,
            args.output.display()
        ));
    }
    Ok(ExitCode::SUCCESS)
}

fn round3(v: Option<f64>) -> serde_json::Value {
    v.filter(|x| x.is_finite()).map_or(serde_json::Value::Null, |x| json!((x * 1000.0).round() / 1000.0))
}

fn summary_json(
    engine: &Guarded<'_>,
    latency: &LatencyStats,
    latency_all: &LatencyStats,
    wall_s: f64,
    source: String,
    args: &RunArgs,
    limits: &Limits,
) -> serde_json::Value {
    let s = engine.stats();
    let counts = engine.warning_counts();
    let count = |k: WarningKind| counts.get(&k).copied().unwrap_or(0);
    let model = engine.model();
    let c = &model.config;
    let mut warnings = BTreeMap::new();
    for k in WarningKind::ALL {
        warnings.insert(k.name().to_string(), count(k));
    }
    let (rv, rg) = engine.robust_offsets();
    let lookahead_s = engine.lookahead_ns() as f64 * 1e-9;
    json!({
        "input": source,
        "weights": args.weights.display().to_string(),
        "model": {
            "name": c.name, "modalities": c.modalities.as_str(), "height": c.image_height, "width": c.image_width,
            "seq_len": c.seq_len, "offset_min": c.offset_min, "offset_max": c.offset_max, "use_dta": c.use_dta,
        },
        // what the heavy products ran with (the flag was checked against the CPU at load)
        "precision": args.precision.to_ascii_lowercase(),
        "kernel": if args.precision.eq_ignore_ascii_case("bf16") {
            dap_runtime::ops::gemm::bf16::kernel().map_or("none", |k| k.name())
        } else if dap_runtime::ops::gemm::enabled() {
            "avx512"
        } else {
            "gemm crate"
        },
        "offset_mode": format!("{:?}", args.offset_mode).to_lowercase(),
        "lookahead": format!("{:?}", args.lookahead).to_lowercase(),
        "lookahead_imu_s": lookahead_s,
        "frames_in": s.frames_in,
        "frames_dropped": s.frames_dropped,
        "poses": s.poses_out,
        "windows": s.windows,
        "imu_samples": s.imu_in,
        "imu_dropped": s.imu_dropped,
        "gnss_fixes": s.gnss_in,
        "gnss_dropped": s.gnss_dropped,
        "gnss_outage_pairs": s.gnss_outage_pairs,
        "pairs_with_imu_gap": s.pairs_with_gap,
        "forced_completions": s.forced_completions,
        // prior.camera_step "eskf": how often the stream's GNSS/INS filter was lost
        "eskf_restarts": s.eskf_restarts,
        "latency_ms": {
            "frames": latency.count(),
            "mean": round3(latency.mean()),
            "p99": round3(latency.quantile(0.99)),
            "max": round3(latency.max()),
            "all_frames_mean": round3(latency_all.mean()),
        },
        "wall_s": (wall_s * 1000.0).round() / 1000.0,
        "offset_robust_v_samples": rv,
        "offset_robust_g_samples": rg,
        "offset_robust_v_ms": rv.map(|v| v * 10.0),
        "offset_robust_g_ms": rg.map(|v| v * 10.0),
        "offset_window": args.offset_window,
        "warnings": warnings,
        "non_finite_poses": engine.contained_poses(),
        // docs/STREAMS.md "Plausibility": the limits and what each rule rejected
        "plausibility": {
            "limits": {
                "gyro_range_rad_s": limits.gyro_range, "accel_range_m_s2": limits.accel_range,
                "stuck_samples": limits.stuck_samples, "gnss_max_speed_m_s": limits.gnss_max_speed,
                "gnss_altitude_range_m": [limits.altitude_min, limits.altitude_max],
                "gnss_static_radius_m": limits.gnss_static_radius,
            },
            "imu_out_of_range": count(WarningKind::ImuOutOfRange),
            "imu_stuck": count(WarningKind::ImuStuck),
            "gnss_out_of_range": count(WarningKind::GnssOutOfRange),
            "gnss_speed_outlier": count(WarningKind::GnssSpeedOutlier),
            "gnss_static": count(WarningKind::GnssStatic),
            "gnss_track_reset": count(WarningKind::GnssTrackReset),
            "non_finite_poses_contained": engine.contained_poses(),
        },
        "peak_buffers": {
            "imu_samples": s.peak.imu, "gnss_fixes": s.peak.gnss, "pending_frames": s.peak.pending_frames,
            "pairs": s.peak.pairs, "grid_frames": s.peak.grid_frames,
        },
    })
}

fn summary_text(s: &serde_json::Value) -> String {
    let num = |v: &serde_json::Value| v.as_f64().map_or("-".to_string(), |x| format!("{x:.2}"));
    let mut out = String::new();
    out.push_str(&format!("dap-pose run: {}\n", s["input"].as_str().unwrap_or("")));
    let m = &s["model"];
    out.push_str(&format!(
        "  model {} {} {}x{}, {} ({} kernels), offset mode {}, lookahead {} (IMU look-ahead {:.2} s)\n",
        m["name"].as_str().unwrap_or("?"),
        m["modalities"].as_str().unwrap_or("?"),
        m["height"],
        m["width"],
        s["precision"].as_str().unwrap_or("?"),
        s["kernel"].as_str().unwrap_or("?"),
        s["offset_mode"].as_str().unwrap_or("?"),
        s["lookahead"].as_str().unwrap_or("?"),
        s["lookahead_imu_s"].as_f64().unwrap_or(0.0)
    ));
    let fps = match (s["frames_in"].as_f64(), s["wall_s"].as_f64()) {
        (Some(f), Some(w)) if w > 0.0 => format!("{:.1}", f / w),
        _ => "-".into(),
    };
    out.push_str(&format!(
        "  frames {} in, {} dropped, {} poses; wall {} s ({fps} frames/s)\n",
        s["frames_in"], s["frames_dropped"], s["poses"], num(&s["wall_s"])
    ));
    let l = &s["latency_ms"];
    out.push_str(&format!(
        "  per-frame latency (compute, {} frames): mean {} ms, p99 {} ms, max {} ms\n",
        l["frames"],
        num(&l["mean"]),
        num(&l["p99"]),
        num(&l["max"])
    ));
    let off = |k: &str| match s[k].as_f64() {
        Some(v) => format!("{:+.1} ms ({:+} samples)", v, v / 10.0),
        None => "-".into(),
    };
    out.push_str(&format!(
        "  estimated IMU offset (median of the last {} frames): dta_v {}, dta_g {}\n",
        s["offset_window"],
        off("offset_robust_v_ms"),
        off("offset_robust_g_ms")
    ));
    out.push_str(&format!(
        "  IMU {} samples ({} dropped, {} pairs with a large gap); GNSS {} fixes ({} dropped), {} pairs without GNSS\n",
        s["imu_samples"], s["imu_dropped"], s["pairs_with_imu_gap"], s["gnss_fixes"], s["gnss_dropped"], s["gnss_outage_pairs"]
    ));
    let p = &s["plausibility"];
    let pl = &p["limits"];
    out.push_str(&format!(
        "  plausibility: IMU {} out of range (+-{} rad/s, +-{} m/s^2), {} stuck (> {} equal samples); GNSS {} out of range, \
         {} speed outliers (> {} m/s), {} frozen, {} track resets; {} non-finite poses held\n",
        p["imu_out_of_range"],
        pl["gyro_range_rad_s"],
        pl["accel_range_m_s2"],
        p["imu_stuck"],
        pl["stuck_samples"],
        p["gnss_out_of_range"],
        p["gnss_speed_outlier"],
        pl["gnss_max_speed_m_s"],
        p["gnss_static"],
        p["gnss_track_reset"],
        p["non_finite_poses_contained"]
    ));
    let warns: Vec<String> = s["warnings"]
        .as_object()
        .map(|m| m.iter().filter(|(_, v)| v.as_u64().unwrap_or(0) > 0).map(|(k, v)| format!("{k} {v}")).collect())
        .unwrap_or_default();
    out.push_str(&format!("  warnings: {}\n", if warns.is_empty() { "none".to_string() } else { warns.join(", ") }));
    out
}
