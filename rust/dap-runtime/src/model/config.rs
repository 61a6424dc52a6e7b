//! The model config (models/*.json; the same JSON sits in a weights file's
//! `__metadata__["config"]`), parsed with serde_json and validated like
//! `python/dap/config.py`'s `validate_config`, so a config Python rejects fails here or
//! (the count of `visual.channels`, below) when `DapPose` is built, with a message naming
//! the key.
//!
//! Only what the forward pass needs is read: the top-level sizes and the `visual`,
//! `inertial`, `gnss`, `dta`, `bcf`, `decoder` and (optional) `prior` sections. The
//! trainer-only `loss` and `train` sections, comment keys (`_doc*`) and unknown extra keys
//! are ignored. The original JSON text is kept ([`ModelConfig::json`]) so tools can show it
//! verbatim.
//!
//! The FlowNetS layer table ([`VISUAL_LAYOUT`], the twin of `dap.config`'s) is here, not in
//! visual.rs: the activation-size limits below walk it. The count of `visual.channels`
//! against it is checked by `visual::check_config` when the model is built. Of the model
//! modules this file uses only `motion_prior` (the prior kinds it parses) and `ins` (the
//! camera-step sources and the filter's start rule `prior.camera_step` is checked against), and below
//! `model` only `error` and `ops::ConvGeom` (docs/ARCHITECTURE.md, "Rust layers").
//!
//! The shift vocabulary (one place for every conversion, the twin of python's `dap.timing`):
//! candidate index `i` <-> shift `offset_min + i` IMU samples ([`CandidateShifts`],
//! [`ModelConfig::shift_of_index`], [`ModelConfig::index_of_shift`]) <-> seconds
//! ([`ModelConfig::seconds_of_shift`], at [`IMU_RATE_HZ`]).

use serde_json::{Map, Value};

use crate::error::{Error, Result};
use crate::model::ins::{CameraStepSource, START_MIN_PAIRS};
use crate::model::motion_prior::{MotionPrior, ResidualForm, RotationPrior, TranslationPrior};
use crate::ops::ConvGeom;

/// The IMU rate the model is trained at (docs/DESIGN.md section 2): one shift step is one
/// sample.
pub const IMU_RATE_HZ: f64 = 100.0;
/// One IMU sample period in ns (the stream engine's nominal rate).
pub const IMU_PERIOD_NS: i64 = (1e9 / IMU_RATE_HZ) as i64;

/// One FlowNetS layer: weight name, kernel, stride (padding (kernel - 1) / 2).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layer {
    pub name: &'static str,
    pub kernel: usize,
    pub stride: usize,
}

impl Layer {
    const fn new(name: &'static str, kernel: usize, stride: usize) -> Self {
        Self { name, kernel, stride }
    }

    pub fn padding(self) -> usize {
        (self.kernel - 1) / 2
    }

    pub fn geom(self) -> ConvGeom {
        let (k, s, p) = (self.kernel, self.stride, self.padding());
        ConvGeom { kernel: [k, k], stride: [s, s], padding: [p, p] }
    }
}

/// The FlowNetS layers in order (`visual.channels` gives their output widths).
pub const VISUAL_LAYOUT: [Layer; 9] = [
    Layer::new("conv1", 7, 2),
    Layer::new("conv2", 5, 2),
    Layer::new("conv3", 5, 2),
    Layer::new("conv3_1", 3, 1),
    Layer::new("conv4", 3, 2),
    Layer::new("conv4_1", 3, 1),
    Layer::new("conv5", 3, 2),
    Layer::new("conv5_1", 3, 1),
    Layer::new("conv6", 3, 2),
];

/// A contiguous range of candidate shifts (IMU samples): candidate index `i` is shift
/// `min + i` (python's `dap.config` vocabulary: index 0 is `offset_min`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CandidateShifts {
    pub min: i64,
    pub max: i64,
}

impl CandidateShifts {
    /// Number of candidates (0 for an empty range).
    pub fn len(self) -> usize {
        usize::try_from(self.max.saturating_sub(self.min).saturating_add(1)).unwrap_or(0)
    }

    pub fn is_empty(self) -> bool {
        self.len() == 0
    }

    /// The shift (samples) of candidate `index`.
    pub fn shift(self, index: usize) -> i64 {
        self.min.saturating_add(index as i64)
    }

    /// The candidate index of `shift`, None outside the range.
    pub fn index(self, shift: i64) -> Option<usize> {
        (self.min..=self.max).contains(&shift).then(|| (shift - self.min) as usize)
    }
}

/// `modalities`: "VIG" (visual + inertial + GNSS) or "VI" (Ours-VI, no GNSS branch).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Modalities {
    Vig,
    Vi,
}

impl Modalities {
    pub fn as_str(self) -> &'static str {
        match self {
            Modalities::Vig => "VIG",
            Modalities::Vi => "VI",
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct VisualConfig {
    /// Output widths of conv1 .. conv6 (9 entries).
    pub channels: Vec<usize>,
    pub dropout: f64,
    pub feature_dim: usize,
}

#[derive(Clone, Debug, PartialEq)]
pub struct InertialConfig {
    /// Per-channel standardisation with the exported inertial.imu_mean / imu_std
    /// (optional key, default false).
    pub normalize: bool,
    pub channels: Vec<usize>,
    pub dropout: f64,
    pub feature_dim: usize,
}

#[derive(Clone, Debug, PartialEq)]
pub struct GnssConfig {
    pub feature_dim: usize,
    pub layers: usize,
    pub heads: usize,
    pub ff_dim: usize,
    pub dropout: f64,
    /// `gnss.frame` (optional, default "enu"): what the GNSS encoder reads.
    pub frame: GnssInputFrame,
}

/// What the GNSS encoder reads per pair (python `config.GNSS_FRAMES`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GnssInputFrame {
    /// The GNSS rows (dx, dy, dz, norm) of consecutive fixes in ENU metres (the paper).
    Enu,
    /// (cx, cy, cz, |c|) of the pair's camera-frame GNSS step (the "gnss_step" prior's
    /// input), zeros for a pair without a fix (GNSS row norm 0); needs prior.translation
    /// "gnss_step" and no GNSS-side DTA (the steps follow the V-I alignment's choice).
    Camera,
}

impl GnssInputFrame {
    pub fn as_str(self) -> &'static str {
        match self {
            GnssInputFrame::Enu => "enu",
            GnssInputFrame::Camera => "camera",
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct DtaConfig {
    pub latent_dim: usize,
    pub layers: usize,
    pub heads: usize,
    pub ff_dim: usize,
    pub dropout: f64,
    pub tau: f64,
    /// `dta.context` (optional, default "pair").
    pub context: DtaContext,
    /// `dta.score` (optional, default "cosine").
    pub score: DtaScore,
}

/// How a DTA scores a pair's candidates (python dta.SCORES).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DtaScore {
    /// The paper: cosine of the decoded target against the projected candidates.
    Cosine,
    /// A head regresses the pair's rotation from its visual feature; each candidate scores
    /// minus the squared error of its integrated gyro (one DTA, no dta_g).
    Rotation,
}

/// Which pairs' scores a selection sees (python dta.CONTEXTS).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DtaContext {
    /// Each pair alone.
    Pair,
    /// The causal running mean over the window (python `window_context`).
    Window,
    /// The decayed causal running mean over the whole stream (python `stream_context`),
    /// weight (1 - 1/memory_pairs)^age; a window forward is a stream of its own.
    Stream { memory_pairs: usize },
}

#[derive(Clone, Debug, PartialEq)]
pub struct BcfConfig {
    pub d_model: usize,
    pub heads: usize,
    pub ff_dim: usize,
    pub fused_dim: usize,
    pub dropout: f64,
}

#[derive(Clone, Debug, PartialEq)]
pub struct DecoderConfig {
    pub channels: Vec<usize>,
    pub kernel_size: usize,
    /// decoder.covariance "diagonal": the uncertainty head (6 log-variances per pair).
    pub covariance: bool,
    /// decoder.covariance_input "features+step_log_var": the head also reads the camera
    /// step's log-variance the stream filter states (model input `gnss_cam_log_var`).
    pub step_log_var: bool,
}

/// A validated model config.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelConfig {
    pub name: String,
    pub image_height: usize,
    pub image_width: usize,
    pub seq_len: usize,
    pub imu_per_frame: usize,
    pub offset_min: i64,
    pub offset_max: i64,
    pub use_dta: bool,
    pub modalities: Modalities,
    pub visual: VisualConfig,
    pub inertial: InertialConfig,
    pub gnss: GnssConfig,
    pub dta: DtaConfig,
    pub bcf: BcfConfig,
    pub decoder: DecoderConfig,
    /// The optional "prior" section (absent: no prior, the decoder gives the pose).
    pub prior: MotionPrior,
    /// prior.residual_scale: what the decoder's residual counts per output channel.
    pub residual_scale: [f32; 6],
    /// prior.residual_form: how the decoder's translation enters the pose.
    pub residual_form: ResidualForm,
    /// prior.camera_step: where a stream's camera-frame steps (`gnss_cam`) come from.
    pub camera_step: CameraStepSource,
    json: String,
}

fn err(msg: impl Into<String>) -> Error {
    Error::Config(msg.into())
}

/// Typed access to one JSON object, with `where` (e.g. "visual.") in messages.
struct Section<'a> {
    map: &'a Map<String, Value>,
    prefix: &'a str,
}

impl Section<'_> {
    fn value(&self, key: &str) -> Result<&Value> {
        self.map.get(key).ok_or_else(|| err(format!("missing key '{}{key}'", self.prefix)))
    }

    fn type_err(&self, key: &str, want: &str, v: &Value) -> Error {
        err(format!("{}{key}: expected {want}, got {v}", self.prefix))
    }

    /// A JSON integer (not a float like 64.0, not a bool), as Python's `isinstance(v, int)`.
    fn int(&self, key: &str) -> Result<i64> {
        let v = self.value(key)?;
        v.as_i64().ok_or_else(|| self.type_err(key, "an integer", v))
    }

    /// A non-negative integer size.
    fn size(&self, key: &str) -> Result<usize> {
        let i = self.int(key)?;
        usize::try_from(i).map_err(|_| err(format!("{}{key} must be >= 0, got {i}", self.prefix)))
    }

    /// A positive integer size (a width or count the model cannot build with 0).
    fn positive(&self, key: &str) -> Result<usize> {
        let n = self.size(key)?;
        if n == 0 {
            return Err(err(format!("{}{key} must be > 0", self.prefix)));
        }
        Ok(n)
    }

    fn number(&self, key: &str) -> Result<f64> {
        let v = self.value(key)?;
        if v.is_boolean() {
            return Err(self.type_err(key, "a number", v));
        }
        v.as_f64().ok_or_else(|| self.type_err(key, "a number", v))
    }

    fn boolean(&self, key: &str) -> Result<bool> {
        let v = self.value(key)?;
        v.as_bool().ok_or_else(|| self.type_err(key, "true or false", v))
    }

    /// An optional key: None when absent.
    fn has(&self, key: &str) -> bool {
        self.map.contains_key(key)
    }

    fn string(&self, key: &str) -> Result<&str> {
        let v = self.value(key)?;
        v.as_str().ok_or_else(|| self.type_err(key, "a string", v))
    }

    fn positive_list(&self, key: &str) -> Result<Vec<usize>> {
        let v = self.value(key)?;
        let arr = v.as_array().ok_or_else(|| self.type_err(key, "a list", v))?;
        arr.iter()
            .map(|x| match x.as_u64() {
                Some(n) if n > 0 => Ok(n as usize),
                _ => Err(err(format!("{}{key} must be a list of positive ints, got {v}", self.prefix))),
            })
            .collect()
    }

    fn section<'s>(&'s self, key: &str, prefix: &'s str) -> Result<Section<'s>> {
        match self.map.get(key) {
            Some(Value::Object(map)) => Ok(Section { map, prefix }),
            _ => Err(err(format!("missing section '{key}' (an object)"))),
        }
    }

    fn dropout(&self) -> Result<f64> {
        let p = self.number("dropout")?;
        if !(0.0..1.0).contains(&p) {
            return Err(err(format!("{}dropout must be in [0, 1)", self.prefix)));
        }
        Ok(p)
    }
}

impl ModelConfig {
    /// Parses and validates a config from JSON text.
    pub fn from_json(text: &str) -> Result<Self> {
        let value: Value = serde_json::from_str(text).map_err(|e| err(format!("not valid JSON: {e}")))?;
        Self::from_value(&value, text.to_string())
    }

    /// Reads and validates a config file (e.g. models/tiny.json).
    pub fn from_file(path: impl AsRef<std::path::Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| err(format!("cannot read {}: {e}", path.display())))?;
        Self::from_json(&text).map_err(|e| match e {
            Error::Config(m) => err(format!("{}: {m}", path.display())),
            other => other,
        })
    }

    fn from_value(value: &Value, json: String) -> Result<Self> {
        let map = value.as_object().ok_or_else(|| err("config must be a JSON object"))?;
        let top = Section { map, prefix: "" };
        let modalities = match top.string("modalities")? {
            "VIG" => Modalities::Vig,
            "VI" => Modalities::Vi,
            other => return Err(err(format!("modalities must be 'VIG' or 'VI', got '{other}'"))),
        };

        let v = top.section("visual", "visual.")?;
        // the count of visual.channels is the FlowNetS table's: checked by visual::check_config
        let visual = VisualConfig { channels: v.positive_list("channels")?, dropout: v.dropout()?, feature_dim: v.positive("feature_dim")? };
        let i = top.section("inertial", "inertial.")?;
        let inertial = InertialConfig {
            channels: i.positive_list("channels")?,
            dropout: i.dropout()?,
            feature_dim: i.positive("feature_dim")?,
            normalize: if i.has("normalize") { i.boolean("normalize")? } else { false },
        };
        if inertial.channels.is_empty() {
            return Err(err("inertial.channels must be a non-empty list of positive ints"));
        }
        let g = top.section("gnss", "gnss.")?;
        let gnss = GnssConfig {
            feature_dim: g.positive("feature_dim")?,
            layers: g.size("layers")?,
            heads: g.positive("heads")?,
            ff_dim: g.positive("ff_dim")?,
            dropout: g.dropout()?,
            frame: match if g.has("frame") { g.string("frame")? } else { "enu" } {
                "enu" => GnssInputFrame::Enu,
                "camera" => GnssInputFrame::Camera,
                other => return Err(err(format!("gnss.frame must be one of enu, camera, got '{other}'"))),
            },
        };
        let d = top.section("dta", "dta.")?;
        let dta = DtaConfig {
            latent_dim: d.positive("latent_dim")?,
            layers: d.size("layers")?,
            heads: d.positive("heads")?,
            ff_dim: d.positive("ff_dim")?,
            dropout: d.dropout()?,
            tau: d.number("tau")?,
            context: match if d.has("context") { d.string("context")? } else { "pair" } {
                "pair" => DtaContext::Pair,
                "window" => DtaContext::Window,
                "stream" => {
                    let memory_pairs = if d.has("memory_pairs") { d.size("memory_pairs")? } else { 0 };
                    if memory_pairs < 1 {
                        return Err(err("dta.context 'stream' needs dta.memory_pairs >= 1"));
                    }
                    DtaContext::Stream { memory_pairs }
                }
                other => return Err(err(format!("dta.context must be 'pair', 'window' or 'stream', got '{other}'"))),
            },
            score: match if d.has("score") { d.string("score")? } else { "cosine" } {
                "cosine" => DtaScore::Cosine,
                "rotation" => DtaScore::Rotation,
                other => return Err(err(format!("dta.score must be 'cosine' or 'rotation', got '{other}'"))),
            },
        };
        let b = top.section("bcf", "bcf.")?;
        let bcf = BcfConfig {
            d_model: b.positive("d_model")?,
            heads: b.positive("heads")?,
            ff_dim: b.positive("ff_dim")?,
            fused_dim: b.positive("fused_dim")?,
            dropout: b.dropout()?,
        };
        let dc = top.section("decoder", "decoder.")?;
        let covariance = match if dc.has("covariance") { dc.string("covariance")? } else { "none" } {
            "none" => false,
            "diagonal" => true,
            other => return Err(Error::Config(format!("decoder.covariance must be 'none' or 'diagonal', got '{other}'"))),
        };
        let step_log_var = match if dc.has("covariance_input") { dc.string("covariance_input")? } else { "features" } {
            "features" => false,
            "features+step_log_var" => true,
            other => {
                return Err(Error::Config(format!(
                    "decoder.covariance_input must be 'features' or 'features+step_log_var', got '{other}'"
                )))
            }
        };
        let decoder = DecoderConfig {
            channels: dc.positive_list("channels")?,
            kernel_size: dc.positive("kernel_size")?,
            covariance,
            step_log_var,
        };
        // python checks prior.translation as written (before the VI variant turns it off)
        let mut gnss_step_written = false;
        let mut camera_step = CameraStepSource::Gnss;
        let (prior, residual_scale, residual_form) = if top.has("prior") {
            let p = top.section("prior", "prior.")?;
            let rotation = RotationPrior::parse(if p.has("rotation") { p.string("rotation")? } else { "none" })?;
            let translation = TranslationPrior::parse(if p.has("translation") { p.string("translation")? } else { "none" })?;
            let mut scale = [1.0f32; 6];
            if p.has("residual_scale") {
                let v = p.value("residual_scale")?;
                let arr = v.as_array().filter(|a| a.len() == 6).ok_or_else(|| p.type_err("residual_scale", "a list of 6 numbers", v))?;
                for (dst, x) in scale.iter_mut().zip(arr) {
                    let f = x.as_f64().filter(|f| f.is_finite()).ok_or_else(|| p.type_err("residual_scale", "a list of 6 numbers", v))?;
                    *dst = f as f32;
                }
            }
            gnss_step_written = translation == TranslationPrior::GnssStep;
            if p.has("camera_step") {
                camera_step = CameraStepSource::parse(p.string("camera_step")?)?;
            }
            // the VI variant has no GNSS: its translation prior is off (python MotionPrior)
            let translation = if modalities == Modalities::Vig { translation } else { TranslationPrior::None };
            if translation == TranslationPrior::GnssStep && rotation != RotationPrior::Gyro {
                return Err(err("prior.translation 'gnss_step' needs prior.rotation 'gyro'"));
            }
            let form = ResidualForm::parse(if p.has("residual_form") { p.string("residual_form")? } else { "direct" })?;
            (MotionPrior { rotation, translation }, scale, form)
        } else {
            (MotionPrior::NONE, [1.0; 6], ResidualForm::Direct)
        };

        let cfg = ModelConfig {
            name: top.string("name")?.to_string(),
            image_height: top.positive("image_height")?,
            image_width: top.positive("image_width")?,
            seq_len: top.size("seq_len")?,
            imu_per_frame: top.positive("imu_per_frame")?,
            offset_min: top.int("offset_min")?,
            offset_max: top.int("offset_max")?,
            use_dta: top.boolean("use_dta")?,
            modalities,
            visual,
            inertial,
            gnss,
            dta,
            bcf,
            decoder,
            prior,
            residual_scale,
            residual_form,
            camera_step,
            json,
        };
        cfg.check_values()?;
        if cfg.gnss.frame == GnssInputFrame::Camera {
            // the encoder then reads the prior's camera-frame steps, which follow the DTA's
            // choice: only a model without a GNSS-side DTA (dta_g) can compute them first
            if !gnss_step_written {
                return Err(err("gnss.frame 'camera' needs prior.translation 'gnss_step'"));
            }
            if cfg.has_dta_g() {
                return Err(err("gnss.frame 'camera' needs dta.score 'rotation' (no GNSS-side DTA) or use_dta false"));
            }
        }
        if cfg.decoder.step_log_var {
            if !cfg.decoder.covariance {
                return Err(err("decoder.covariance_input 'features+step_log_var' needs decoder.covariance 'diagonal'"));
            }
            if camera_step != CameraStepSource::Eskf {
                return Err(err(
                    "decoder.covariance_input 'features+step_log_var' needs prior.camera_step 'eskf' (the stream filter states the steps' variances)",
                ));
            }
        }
        if camera_step == CameraStepSource::Eskf {
            // the filter's steps replace GnssFrame's differenced fixes in the gnss_step prior
            if !gnss_step_written {
                return Err(err("prior.camera_step 'eskf' needs prior.translation 'gnss_step'"));
            }
            // a window that is its own stream (DapPose::window_gnss_cam) takes GnssFrame's
            // steps: the filter never starts within START_MIN_PAIRS pairs
            if cfg.n_pairs() >= START_MIN_PAIRS {
                return Err(err(format!(
                    "prior.camera_step 'eskf' needs seq_len - 1 < {START_MIN_PAIRS} (the filter's START_MIN_PAIRS), got seq_len {}",
                    cfg.seq_len
                )));
            }
        }
        if cfg.needs_gnss_cam() && cfg.use_dta && cfg.dta.context == DtaContext::Window {
            // the stream's orientation needs each pair's choice before its window runs
            return Err(err("prior.translation 'gnss_step' needs per-pair DTA choices: dta.context 'pair' or 'stream'"));
        }
        Ok(cfg)
    }

    fn check_values(&self) -> Result<()> {
        if self.seq_len < 2 {
            return Err(err("seq_len must be >= 2 (at least one frame pair)"));
        }
        if !(self.offset_min <= 0 && 0 <= self.offset_max) {
            return Err(err("offset range must contain 0 (offset_min <= 0 <= offset_max)"));
        }
        for (section, key, dim, heads) in [
            ("gnss", "feature_dim", self.gnss.feature_dim, self.gnss.heads),
            ("dta", "latent_dim", self.dta.latent_dim, self.dta.heads),
            ("bcf", "d_model", self.bcf.d_model, self.bcf.heads),
        ] {
            if !dim.is_multiple_of(heads) {
                return Err(err(format!("{section}.{key}={dim} must be divisible by {section}.heads={heads}")));
            }
        }
        if !self.gnss.feature_dim.is_multiple_of(2) {
            return Err(err("gnss.feature_dim must be even (sin/cos position encoding)"));
        }
        if self.dta.tau <= 0.0 || self.dta.tau.is_nan() {
            return Err(err("dta.tau must be > 0"));
        }
        self.check_bounds()
    }

    /// Upper bounds on every size, far above any trained model (paper: 256x512, widths
    /// <= 1024) but low enough that a hostile config cannot make the runtime allocate
    /// without bound (the sizes are checked against the weights' tensors afterwards).
    fn check_bounds(&self) -> Result<()> {
        const MAX_IMAGE: usize = 4096;
        const MAX_WIDTH: usize = 8192;
        const MAX_FF: usize = 32768;
        const MAX_LAYERS: usize = 64;
        const MAX_OFFSET: i64 = 10_000;
        /// values of one visual activation per frame pair (paper conv1: 64 x 128 x 256 = 2.1M)
        const MAX_ACTIVATION: usize = 1 << 25;
        let over = |key: &str, v: usize, max: usize| -> Result<()> {
            if v > max {
                return Err(err(format!("{key}={v} is over this runtime's limit of {max}")));
            }
            Ok(())
        };
        over("image_height", self.image_height, MAX_IMAGE)?;
        over("image_width", self.image_width, MAX_IMAGE)?;
        over("seq_len", self.seq_len, 1024)?;
        over("imu_per_frame", self.imu_per_frame, 1000)?;
        if self.offset_min < -MAX_OFFSET || self.offset_max > MAX_OFFSET {
            return Err(err(format!(
                "offset range {}..{} is outside this runtime's limit of -{MAX_OFFSET}..{MAX_OFFSET}",
                self.offset_min, self.offset_max
            )));
        }
        for (key, list) in [("visual.channels", &self.visual.channels), ("inertial.channels", &self.inertial.channels), ("decoder.channels", &self.decoder.channels)] {
            over(&format!("{key} length"), list.len(), MAX_LAYERS)?;
            for &c in list {
                over(key, c, MAX_WIDTH)?;
            }
        }
        for (key, v) in [
            ("visual.feature_dim", self.visual.feature_dim),
            ("inertial.feature_dim", self.inertial.feature_dim),
            ("gnss.feature_dim", self.gnss.feature_dim),
            ("dta.latent_dim", self.dta.latent_dim),
            ("bcf.d_model", self.bcf.d_model),
            ("bcf.fused_dim", self.bcf.fused_dim),
        ] {
            over(key, v, MAX_WIDTH)?;
        }
        for (key, v) in [("gnss.ff_dim", self.gnss.ff_dim), ("dta.ff_dim", self.dta.ff_dim), ("bcf.ff_dim", self.bcf.ff_dim)] {
            over(key, v, MAX_FF)?;
        }
        over("gnss.layers", self.gnss.layers, MAX_LAYERS)?;
        over("dta.layers", self.dta.layers, MAX_LAYERS)?;
        over("decoder.kernel_size", self.decoder.kernel_size, 31)?;
        let (mut h, mut w) = (self.image_height, self.image_width);
        for (i, (layer, &c)) in VISUAL_LAYOUT.iter().zip(&self.visual.channels).enumerate() {
            // a size the convs cannot take is the visual module's error (check_config)
            let Ok(hw) = layer.geom().output_hw(h, w) else { break };
            (h, w) = hw;
            if c * h * w > MAX_ACTIVATION {
                return Err(err(format!(
                    "visual.channels[{i}]={c} at {h}x{w} makes a {}-value activation per frame pair, over this \
                     runtime's limit of {MAX_ACTIVATION}",
                    c * h * w
                )));
            }
        }
        Ok(())
    }

    /// The JSON text this config was parsed from (comments and trainer sections included).
    pub fn json(&self) -> &str {
        &self.json
    }

    /// N = S - 1 frame pairs per window.
    pub fn n_pairs(&self) -> usize {
        self.seq_len - 1
    }

    /// The candidate shifts offset_min..=offset_max.
    pub fn candidates(&self) -> CandidateShifts {
        CandidateShifts { min: self.offset_min, max: self.offset_max }
    }

    /// J = offset_max - offset_min + 1 candidate shifts.
    pub fn n_candidates(&self) -> usize {
        self.candidates().len()
    }

    /// R + 1 IMU samples per pair window.
    pub fn imu_window(&self) -> usize {
        self.imu_per_frame + 1
    }

    /// The frame interval (s) of imu_per_frame IMU samples, where no stamps give one: python's
    /// `dap.timing.nominal_pair_dt` double rounded once to f32, as torch rounds it (an f32
    /// product `n as f32 * 0.01` rounds twice: 0.099999994 for 10 samples, not 0.1).
    pub fn nominal_pair_dt(&self) -> f32 {
        (self.imu_per_frame as f64 / IMU_RATE_HZ) as f32
    }

    /// Candidate index of shift 0 (the window used when `use_dta` is off).
    pub fn zero_shift_index(&self) -> usize {
        // the range contains 0 (checked at parse)
        self.candidates().index(0).unwrap_or(0)
    }

    /// The shift in IMU samples of candidate index `i` (offset_min + i).
    pub fn shift_of_index(&self, i: usize) -> i64 {
        self.candidates().shift(i)
    }

    /// The candidate index of a shift in IMU samples (None outside the offset range).
    pub fn index_of_shift(&self, shift: i64) -> Option<usize> {
        self.candidates().index(shift)
    }

    /// Seconds of a shift in IMU samples (fractional for a running median); python's
    /// `dap.timing.seconds_of_shift`.
    pub fn seconds_of_shift(shift: f64) -> f64 {
        // times the period rather than / IMU_RATE_HZ: the numbers the stream log always had
        // (1.0 / 100.0 is the double of the literal 0.01); python's division may differ by 1 ulp
        shift * (1.0 / IMU_RATE_HZ)
    }

    pub fn has_gnss(&self) -> bool {
        self.modalities == Modalities::Vig
    }

    /// The model has a GNSS-targeted DTA (python `has_dta_g`): DTA on, VIG, cosine score
    /// (a rotation-scored DTA serves both branches with one selection).
    pub fn has_dta_g(&self) -> bool {
        self.use_dta && self.has_gnss() && self.dta.score == DtaScore::Cosine
    }

    /// The GNSS encoder reads the camera-frame steps (python `gnss_in_camera_frame`):
    /// VIG with gnss.frame "camera".
    pub fn gnss_in_camera_frame(&self) -> bool {
        self.has_gnss() && self.gnss.frame == GnssInputFrame::Camera
    }

    /// The model reads the camera-frame GNSS steps (python `needs_gnss_cam`): prior
    /// translation "gnss_step".
    pub fn needs_gnss_cam(&self) -> bool {
        self.prior.translation == TranslationPrior::GnssStep
    }

    /// The model reads the camera steps' stated log-variances (python
    /// `needs_gnss_cam_log_var`): decoder.covariance_input "features+step_log_var".
    pub fn needs_gnss_cam_log_var(&self) -> bool {
        self.decoder.covariance && self.decoder.step_log_var
    }

    /// The model reads the pairs' frame intervals (python `needs_pair_dt`): its prior or a
    /// rotation-scored DTA integrates the gyro over them.
    pub fn needs_pair_dt(&self) -> bool {
        self.prior.enabled() || (self.use_dta && self.dta.score == DtaScore::Rotation)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn models_dir() -> std::path::PathBuf {
        std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models")
    }

    #[test]
    fn shipped_configs_parse() {
        for name in ["paper", "small", "tiny", "tiny-nodta"] {
            let cfg = ModelConfig::from_file(models_dir().join(format!("{name}.json"))).unwrap();
            assert_eq!(cfg.name, name);
            // shift 0 sits in the middle of the candidate range
            assert_eq!(cfg.zero_shift_index() * 2 + 1, cfg.n_candidates());
        }
        // tiny: the rotation-scored DTA with the stream context over -30..30 samples
        let tiny = ModelConfig::from_file(models_dir().join("tiny.json")).unwrap();
        assert_eq!((tiny.n_candidates(), tiny.dta.score), (61, DtaScore::Rotation));
        assert_eq!(tiny.dta.context, DtaContext::Stream { memory_pairs: 600 });
        assert!(!tiny.has_dta_g() && tiny.needs_pair_dt());
        let paper = ModelConfig::from_file(models_dir().join("paper.json")).unwrap();
        assert_eq!((paper.n_candidates(), paper.dta.score, paper.dta.context), (51, DtaScore::Cosine, DtaContext::Pair));
        assert!(paper.has_dta_g());
    }

    #[test]
    fn shift_vocabulary() {
        let cfg = ModelConfig::from_file(models_dir().join("tiny.json")).unwrap();
        let c = cfg.candidates();
        assert_eq!(c.len(), cfg.n_candidates());
        for i in 0..c.len() {
            assert_eq!(cfg.index_of_shift(cfg.shift_of_index(i)), Some(i));
        }
        assert_eq!(cfg.shift_of_index(0), cfg.offset_min);
        assert_eq!(cfg.shift_of_index(cfg.zero_shift_index()), 0);
        assert_eq!(cfg.index_of_shift(cfg.offset_max + 1), None);
        assert_eq!(cfg.index_of_shift(cfg.offset_min - 1), None);
        // the literal the stream log used before the helper existed, bit for bit
        assert_eq!(IMU_PERIOD_NS, 10_000_000);
        for s in [-25i64, -7, -1, 0, 1, 3, 25] {
            assert_eq!(ModelConfig::seconds_of_shift(s as f64).to_bits(), (s as f64 * 0.01).to_bits());
        }
        assert!((ModelConfig::seconds_of_shift(2.5) - 0.025).abs() < 1e-15);
        // python's torch.full(.., 10 / 100.0, dtype=float32), bit for bit
        assert_eq!(cfg.nominal_pair_dt().to_bits(), 0.1f32.to_bits());
        assert_ne!((10.0f32 * 0.01f32).to_bits(), 0.1f32.to_bits(), "the double rounding it replaced");
        let empty = CandidateShifts { min: 1, max: 0 };
        assert!(empty.is_empty());
        assert_eq!(empty.index(0), None);
    }

    fn tiny_value() -> Value {
        serde_json::from_str(&std::fs::read_to_string(models_dir().join("tiny.json")).unwrap()).unwrap()
    }

    fn reject(edit: impl FnOnce(&mut Value), needle: &str) {
        let mut v = tiny_value();
        edit(&mut v);
        let e = ModelConfig::from_json(&v.to_string()).unwrap_err().to_string();
        assert!(e.contains(needle), "{e:?} lacks {needle:?}");
    }

    #[test]
    fn invalid_configs_name_the_key() {
        reject(|v| drop(v.as_object_mut().unwrap().remove("seq_len")), "missing key 'seq_len'");
        reject(|v| v["visual"]["feature_dim"] = serde_json::json!(64.0), "visual.feature_dim: expected an integer");
        reject(|v| v["use_dta"] = serde_json::json!(1), "use_dta: expected true or false");
        reject(|v| v["modalities"] = serde_json::json!("VG"), "modalities must be 'VIG' or 'VI'");
        reject(|v| v["bcf"]["heads"] = serde_json::json!(3), "bcf.d_model=64 must be divisible by bcf.heads=3");
        reject(|v| v["offset_min"] = serde_json::json!(1), "offset range must contain 0");
        reject(|v| v["dta"]["tau"] = serde_json::json!(0), "dta.tau must be > 0");
        reject(|v| drop(v.as_object_mut().unwrap().remove("dta")), "missing section 'dta'");
        reject(|v| v["gnss"]["dropout"] = serde_json::json!(1.0), "gnss.dropout must be in [0, 1)");
        reject(|v| v["gnss"]["frame"] = serde_json::json!("body"), "gnss.frame must be one of enu, camera, got 'body'");
        assert!(ModelConfig::from_json("[1]").is_err());
        assert!(ModelConfig::from_json("{").unwrap_err().to_string().contains("not valid JSON"));
    }

    #[test]
    fn camera_step_source_and_its_rules() {
        // absent: "gnss" (tiny); the shipped tiny-fusion takes the filter's steps
        for (name, source) in [("tiny", CameraStepSource::Gnss), ("tiny-fusion", CameraStepSource::Eskf)] {
            assert_eq!(ModelConfig::from_file(models_dir().join(format!("{name}.json"))).unwrap().camera_step, source);
        }
        let with = |source: &str| {
            let mut v = tiny_value();
            v["prior"]["camera_step"] = serde_json::json!(source);
            v
        };
        assert_eq!(ModelConfig::from_json(&with("eskf").to_string()).unwrap().camera_step, CameraStepSource::Eskf);
        assert_eq!(ModelConfig::from_json(&with("gnss").to_string()).unwrap().camera_step, CameraStepSource::Gnss);
        reject(|v| v["prior"]["camera_step"] = serde_json::json!("ins"), "prior.camera_step must be one of gnss, eskf, got 'ins'");
        reject(|v| v["prior"]["camera_step"] = serde_json::json!(1), "prior.camera_step: expected a string");
        reject(
            |v| {
                v["prior"]["camera_step"] = serde_json::json!("eskf");
                v["prior"]["translation"] = serde_json::json!("gnss_speed");
            },
            "prior.camera_step 'eskf' needs prior.translation 'gnss_step'",
        );
        reject(
            |v| {
                v["prior"]["camera_step"] = serde_json::json!("eskf");
                v["seq_len"] = serde_json::json!(START_MIN_PAIRS + 1);
            },
            "prior.camera_step 'eskf' needs seq_len - 1 < 30",
        );
        // one pair less is allowed
        let mut v = with("eskf");
        v["seq_len"] = serde_json::json!(START_MIN_PAIRS);
        assert!(ModelConfig::from_json(&v.to_string()).is_ok());
        // "gnss" has neither rule
        let mut v = with("gnss");
        v["seq_len"] = serde_json::json!(START_MIN_PAIRS + 1);
        v["prior"]["translation"] = serde_json::json!("gnss_speed");
        assert!(ModelConfig::from_json(&v.to_string()).is_ok());
    }

    #[test]
    fn covariance_input_and_its_rules() {
        // the twin of tests/test_uncertainty.py's config test
        let step = |v: &mut serde_json::Value| {
            v["prior"]["camera_step"] = serde_json::json!("eskf");
            v["decoder"]["covariance"] = serde_json::json!("diagonal");
            v["decoder"]["covariance_input"] = serde_json::json!("features+step_log_var");
        };
        let mut v = tiny_value();
        step(&mut v);
        let cfg = ModelConfig::from_json(&v.to_string()).unwrap();
        assert!(cfg.decoder.step_log_var && cfg.needs_gnss_cam_log_var());
        assert!(ModelConfig::from_file(models_dir().join("tiny-fusion.json")).unwrap().needs_gnss_cam_log_var());
        for (section, key, value, message) in [
            ("decoder", "covariance_input", "features+anything", "decoder.covariance_input must be 'features' or 'features+step_log_var', got 'features+anything'"),
            ("decoder", "covariance", "none", "decoder.covariance_input 'features+step_log_var' needs decoder.covariance 'diagonal'"),
            ("prior", "camera_step", "gnss", "decoder.covariance_input 'features+step_log_var' needs prior.camera_step 'eskf'"),
        ] {
            reject(
                |v| {
                    step(v);
                    v[section][key] = serde_json::json!(value);
                },
                message,
            );
        }
    }

    #[test]
    fn gnss_frame_camera_and_its_rules() {
        // default enu, unchanged for the shipped configs
        assert_eq!(ModelConfig::from_file(models_dir().join("tiny.json")).unwrap().gnss.frame, GnssInputFrame::Enu);
        let fusion = ModelConfig::from_file(models_dir().join("tiny-fusion.json")).unwrap();
        assert_eq!(fusion.gnss.frame, GnssInputFrame::Camera);
        assert!(fusion.gnss_in_camera_frame() && fusion.needs_gnss_cam() && !fusion.has_dta_g());
        assert_eq!(fusion.residual_scale, [0.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
        let camera = |v: &mut Value| v["gnss"]["frame"] = serde_json::json!("camera");
        reject(
            |v| {
                camera(v);
                v["prior"]["translation"] = serde_json::json!("gnss_speed");
            },
            "gnss.frame 'camera' needs prior.translation 'gnss_step'",
        );
        reject(
            |v| {
                camera(v);
                v["prior"]["translation"] = serde_json::json!("gnss_step");
                v["dta"]["score"] = serde_json::json!("cosine");
                v["dta"]["context"] = serde_json::json!("pair");
            },
            "gnss.frame 'camera' needs dta.score 'rotation' (no GNSS-side DTA) or use_dta false",
        );
        // the cosine DTA without dta (use_dta false) or without GNSS (VI) has no GNSS-side DTA
        for edit in [("use_dta", serde_json::json!(false)), ("modalities", serde_json::json!("VI"))] {
            let mut v = tiny_value();
            camera(&mut v);
            v["prior"]["translation"] = serde_json::json!("gnss_step");
            v["dta"]["score"] = serde_json::json!("cosine");
            v["dta"]["context"] = serde_json::json!("pair");
            v[edit.0] = edit.1;
            let cfg = ModelConfig::from_json(&v.to_string()).unwrap();
            assert_eq!(cfg.gnss_in_camera_frame(), cfg.has_gnss());
        }
    }
}
