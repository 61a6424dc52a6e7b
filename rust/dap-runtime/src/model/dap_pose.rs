//! `DapPose`: the assembled eval-mode model (python/dap/model/dap_pose.py), loaded from a
//! DAP-Pose safetensors export whose `__metadata__["config"]` gives the architecture.
//!
//! ```text
//! images (B, S, 3, H, W) in [0, 1]  --pairs (k, k+1)-->     visual   (B, N, D_V)
//! imu    (B, N, J, L, 6)            --every candidate-->    inertial (B, N, J, D_I)
//! gnss   (B, N, 4)                  --causal transformer--> gnss     (B, N, D_G)
//! dta_v(visual, inertial) -> align_v, dta_g(gnss, inertial) -> align_g (hard argmax)
//! bcf(visual, align_v, align_g, gnss) -> fused (B, N, F);  decoder(fused) -> pose (B, N, 6)
//! ```
//!
//! What the GNSS encoder reads is `gnss.frame` (python `DAPPose.gnss_encoder_input`):
//! "enu" (default) the GNSS rows (dx, dy, dz, norm) as given; "camera" (cx, cy, cz, |c|) of
//! the pairs' camera-frame steps `gnss_cam` (the "gnss_step" prior's input; a window run
//! without them uses its own, [`DapPose::window_gnss_cam`], from the selected candidates'
//! gyro), zeroed on pairs whose GNSS row has norm 0 (no fix). The camera steps follow the
//! V-I alignment's choice, so then the encoder runs after `align` (the config allows no
//! GNSS-side DTA with that frame).
//!
//! Variants as in python: `use_dta` off = no dta modules, both branches use the shift-0
//! candidate (imu may then carry J = 1 or all J windows); `modalities = "VI"` = no gnss /
//! dta_g, BCF's G branch takes the visual features and align_v.
//!
//! The stages are public one by one, under python's names (`encode_visual`,
//! `encode_inertial`, `encode_gnss`, `align`, `fuse`, `decode`), and so are the steps of a
//! stream (`stream::Engine` schedules them, the model computes them): per pair
//! `encode_visual_pair`, `encode_imu_candidates`, `align_pair`; per window `align_gnss`,
//! `select`, then `fuse` and `decode` on a [`Window`], the one struct both the window forward
//! and the stream hand to the fusion and decode steps.

use std::path::Path;

use crate::error::{Error, Result};
use crate::model::bcf::{BcfOutput, BiLevelCrossModalFusion};
use crate::model::config::{CandidateShifts, ModelConfig};
use crate::model::decoder::{PoseDecoder, POSE_DIM};
use crate::model::dta::{gather_candidates, Alignment, DeepTemporalAlignment};
use crate::model::gnss::GnssEncoder;
use crate::model::gnss_frame::GnssFrame;
use crate::model::inertial::InertialEncoder;
use crate::model::motion_prior::{self, ResidualForm, RotationPrior, TranslationPrior};
use crate::model::visual::VisualEncoder;
use crate::pose;
use crate::tensor::Tensor;
use crate::weights::{Weights, WeightsReport};

/// The model.
#[derive(Clone, Debug)]
pub struct DapPose {
    pub config: ModelConfig,
    pub visual: VisualEncoder,
    pub inertial: InertialEncoder,
    pub gnss: Option<GnssEncoder>,
    pub dta_v: Option<DeepTemporalAlignment>,
    pub dta_g: Option<DeepTemporalAlignment>,
    pub bcf: BiLevelCrossModalFusion,
    pub decoder: PoseDecoder,
}

/// What `align` produced for a window (python's `DAPPose.align` dict): the inertial
/// sequences of both BCF branches and each DTA's [`Alignment`] (`sim_*`, `shift_*`).
#[derive(Clone, Debug)]
pub struct WindowAlignment {
    /// (B, N, D_I) inertial sequence of the V-I branch.
    pub align_v: Tensor,
    /// (B, N, D_I) inertial sequence of the G-I branch; `None` in the VI variant, where
    /// that branch reuses `align_v` (see [`WindowAlignment::align_g_or_v`]).
    pub align_g: Option<Tensor>,
    pub dta_v: Option<Alignment>,
    pub dta_g: Option<Alignment>,
}

impl WindowAlignment {
    /// The sequence BCF's G-I branch reads.
    pub fn align_g_or_v(&self) -> &Tensor {
        self.align_g.as_ref().unwrap_or(&self.align_v)
    }
}

/// What [`DapPose::decode_parts`] computed for a window.
pub struct Decoded {
    /// (B, N, 6) relative poses.
    pub pose: Tensor,
    /// (B, N, 6) motion prior (None without one).
    pub prior: Option<Tensor>,
    /// B*N scaled translation residuals (empty without a prior).
    pub correction: Vec<[f32; 3]>,
    /// (B, N, 6) log-variances of each pose's error (decoder.covariance "diagonal").
    pub log_var: Option<Tensor>,
}

/// What [`DapPose::align_gnss`] produced for a window: the GNSS features and dta_g's
/// alignment (None in VI / without DTA).
#[derive(Clone, Debug)]
pub struct GnssBranch {
    /// (B, N, D_G), VIG only.
    pub features: Option<Tensor>,
    pub alignment: Option<Alignment>,
}

/// What [`DapPose::select`] gathered for chosen candidates.
#[derive(Clone, Debug)]
pub struct Selection {
    /// (B, N, D_I) the inertial features of the V-I branch's candidates.
    pub align_v: Tensor,
    /// (B, N, D_I) those of the G-I branch (None when it reuses `align_v`).
    pub align_g: Option<Tensor>,
    /// (B, N, L, 6) the raw IMU window of each pair's V-I candidate.
    pub imu: Tensor,
}

/// One window with every branch aligned: what the fusion and decode steps read. The window
/// forward and the stream engine both build it, so whatever those steps compute from the
/// window's inputs (features, or the raw aligned IMU and the GNSS rows) is computed once,
/// here in the model.
#[derive(Clone, Copy, Debug)]
pub struct Window<'a> {
    /// (B, N, D_V) visual features.
    pub visual: &'a Tensor,
    /// (B, N, D_G) GNSS features (VIG only; BCF's G branch takes `visual` in VI).
    pub gnss_features: Option<&'a Tensor>,
    /// (B, N, D_I) inertial sequences of BCF's V-I and G-I branches (the same tensor when the
    /// G-I branch reuses the V-I one).
    pub align_v: &'a Tensor,
    pub align_g: &'a Tensor,
    /// (B, N, L, 6) the raw IMU samples of each pair's V-I candidate.
    pub imu: &'a Tensor,
    /// (B, N, 4) the pairs' GNSS input rows (VIG only).
    pub gnss: Option<&'a Tensor>,
    /// B*N frame intervals (s) of the pairs, for the motion prior (None = the nominal
    /// imu_per_frame x 10 ms).
    pub pair_dt: Option<&'a [f32]>,
    /// B*N*3 GNSS steps in the pairs' camera frames (prior translation "gnss_step").
    pub gnss_cam: Option<&'a [f32]>,
    /// B*N log-variances the stream filter states for those steps (decoder.covariance_input
    /// "features+step_log_var", where they are required).
    pub gnss_cam_log_var: Option<&'a [f32]>,
}

/// A tensor of the golden naming scheme (docs/EXPORT.md), in its golden dtype.
#[derive(Clone, Debug, PartialEq)]
pub enum NamedTensor {
    F32(Tensor),
    I64(Vec<i64>, Vec<usize>),
    F64(Vec<f64>, Vec<usize>),
}

impl NamedTensor {
    pub fn shape(&self) -> &[usize] {
        match self {
            NamedTensor::F32(t) => t.shape(),
            NamedTensor::I64(_, s) | NamedTensor::F64(_, s) => s,
        }
    }
}

/// Every output of one window forward pass.
#[derive(Clone, Debug)]
pub struct Output {
    /// (B, N, D_V)
    pub visual: Tensor,
    /// (B, N, J, D_I), or (B, N, 1, D_I) without DTA.
    pub inertial: Tensor,
    /// (B, N, D_G), VIG only.
    pub gnss: Option<Tensor>,
    pub alignment: WindowAlignment,
    pub bcf: BcfOutput,
    /// (B, N, 6) = (rx, ry, rz, tx, ty, tz).
    pub pose: Tensor,
    /// (B, N, 6) the motion prior inside `pose` (models with a prior; golden `prior`).
    pub prior: Option<Tensor>,
    /// (B, N, 6) log-variances of the pose's error (decoder.covariance; golden `decoder.log_var`).
    pub log_var: Option<Tensor>,
    /// (B, N+1, 4, 4) absolute poses from identity, row-major homogeneous matrices.
    pub poses: Vec<f64>,
    /// The DTA is scored by the visual rotation (its golden names differ).
    pub rotation_dta: bool,
}

impl Output {
    pub fn batch(&self) -> usize {
        self.pose.shape()[0]
    }

    pub fn pairs(&self) -> usize {
        self.pose.shape()[1]
    }

    /// dta_v's selected candidate indices, (B * N) (use_dta only).
    pub fn shift_v(&self) -> Option<&[usize]> {
        self.alignment.dta_v.as_ref().map(|d| d.shift.as_slice())
    }

    /// dta_g's selected candidate indices, (B * N) (use_dta and VIG only).
    pub fn shift_g(&self) -> Option<&[usize]> {
        self.alignment.dta_g.as_ref().map(|d| d.shift.as_slice())
    }

    /// Every tensor under its golden name (docs/EXPORT.md "golden.safetensors"), only those
    /// the variant has: visual, inertial, gnss, dta_v.sim, dta_v.argmax, dta_g.*, align_v,
    /// align_g, bcf.fused, decoder.pose, poses, and the step.* tensors.
    pub fn named(&self) -> Vec<(String, NamedTensor)> {
        let (b, n) = (self.batch(), self.pairs());
        let mut out: Vec<(String, NamedTensor)> = Vec::new();
        let mut f32 = |name: &str, t: &Tensor| out.push((name.to_string(), NamedTensor::F32(t.clone())));
        f32("visual", &self.visual);
        f32("inertial", &self.inertial);
        if let Some(g) = &self.gnss {
            f32("gnss", g);
        }
        let mut dta = Vec::new();
        for (branch, d) in [("v", &self.alignment.dta_v), ("g", &self.alignment.dta_g)] {
            if let Some(d) = d {
                f32(&format!("dta_{branch}.sim"), &d.sim);
                // a rotation-scored DTA's "decoder" output is its visual rotation (B, N, 3)
                let step = if self.rotation_dta { format!("dta_{branch}.visual_rotation") } else { format!("step.dta_{branch}.decoder") };
                f32(&step, &d.decoder);
                dta.push((branch, d.shift.iter().map(|&i| i as i64).collect::<Vec<i64>>()));
            }
        }
        f32("align_v", &self.alignment.align_v);
        if let Some(g) = &self.alignment.align_g {
            f32("align_g", g);
        }
        f32("bcf.fused", &self.bcf.fused);
        f32("step.bcf.self_v", &self.bcf.self_v);
        f32("step.bcf.self_i_v", &self.bcf.self_i_v);
        f32("step.bcf.self_i_g", &self.bcf.self_i_g);
        f32("step.bcf.self_g", &self.bcf.self_g);
        f32("step.bcf.norm_vi", &self.bcf.norm_vi);
        f32("step.bcf.norm_gi", &self.bcf.norm_gi);
        if let Some(p) = &self.prior {
            f32("prior", p);
        }
        f32("decoder.pose", &self.pose);
        if let Some(v) = &self.log_var {
            f32("decoder.log_var", v);
        }
        for (branch, idx) in dta {
            // golden key of python's `shift_*` (docs/EXPORT.md)
            out.push((format!("dta_{branch}.argmax"), NamedTensor::I64(idx, vec![b, n])));
        }
        out.push(("poses".to_string(), NamedTensor::F64(self.poses.clone(), vec![b, n + 1, 4, 4])));
        out
    }
}

impl DapPose {
    /// Opens a DAP-Pose weights file, reads the config from its metadata and builds the
    /// model; every tensor is checked by name, shape and dtype against the config, and a
    /// mismatch lists every missing / unexpected / mis-shaped tensor by name.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let weights = Weights::open(path)?;
        Self::from_weights(&weights)
    }

    /// As [`DapPose::load`] from an opened file.
    pub fn from_weights(weights: &Weights) -> Result<Self> {
        let text = weights
            .metadata()
            .and_then(|m| m.get("config"))
            .ok_or_else(|| Error::Config(format!("weights file {}: no config in __metadata__", weights.path().display())))?;
        let config = ModelConfig::from_json(text).map_err(|e| match e {
            Error::Config(m) => Error::Config(format!("weights file {}: __metadata__ config: {m}", weights.path().display())),
            other => other,
        })?;
        Self::from_weights_with_config(weights, config)
    }

    /// Builds the model of `config` from `weights` (which must hold exactly its tensors).
    pub fn from_weights_with_config(weights: &Weights, config: ModelConfig) -> Result<Self> {
        let report = WeightsReport::new(weights);
        let built = Self::build(&report, config);
        // A file far off the config stops the build on an empty stand-in (weights.rs,
        // PLACEHOLDER_BUDGET): the report's problems then say why, not the constructor's.
        let had_problems = !report.problems().is_empty();
        let finished = report.finish();
        let model = match built {
            Ok(m) => m,
            Err(e) if had_problems => return Err(finished.err().map(Error::from).unwrap_or(e)),
            Err(e) => return Err(e),
        };
        finished?;
        Ok(model)
    }

    fn build(report: &WeightsReport, config: ModelConfig) -> Result<Self> {
        let cfg = &config;
        let visual = VisualEncoder::load(&report.pp("visual"), cfg)?;
        let inertial = InertialEncoder::load(&report.pp("inertial"), cfg)?;
        let (d_v, d_i, d_g) = (visual.feature_dim(), inertial.feature_dim(), cfg.gnss.feature_dim);
        let gnss = if cfg.has_gnss() { Some(GnssEncoder::load(&report.pp("gnss"), cfg)?) } else { None };
        let (dta_v, dta_g) = if cfg.use_dta {
            let v = DeepTemporalAlignment::load(&report.pp("dta_v"), d_v, d_i, cfg)?;
            let g = if cfg.has_dta_g() { Some(DeepTemporalAlignment::load(&report.pp("dta_g"), d_g, d_i, cfg)?) } else { None };
            (Some(v), g)
        } else {
            (None, None)
        };
        let bcf = BiLevelCrossModalFusion::load(&report.pp("bcf"), d_v, d_i, d_g, cfg)?;
        let decoder = PoseDecoder::load(&report.pp("decoder"), bcf.fused_dim(), cfg)?;
        Ok(Self { config, visual, inertial, gnss, dta_v, dta_g, bcf, decoder })
    }

    pub fn has_gnss(&self) -> bool {
        self.gnss.is_some()
    }

    pub fn use_dta(&self) -> bool {
        self.dta_v.is_some()
    }

    /// dta_v is scored by the visual rotation against the candidates' gyro.
    pub fn rotation_dta(&self) -> bool {
        self.dta_v.as_ref().is_some_and(|d| d.scores_rotation())
    }

    /// The integrated gyro of every candidate of every pair, B*N*J rotation vectors, for a
    /// rotation-scored DTA (None otherwise); imu (B, N, J, L, 6), `pair_dt` B*N seconds
    /// (None = nominal), checked as the prior checks them.
    pub fn dta_rotvecs(&self, imu: &Tensor, pair_dt: Option<&[f32]>) -> Result<Option<Vec<nalgebra::Vector3<f64>>>> {
        if !self.rotation_dta() {
            return Ok(None);
        }
        let (b, n, j) = match *imu.shape() {
            [b, n, j, _, 6] => (b, n, j),
            _ => return Err(Error::shape("dta", format!("imu {:?}, expected (B, N, J, L, 6)", imu.shape()))),
        };
        let dts = self.checked_pair_dt(pair_dt, b, n, "dta")?;
        let per = imu.numel() / (b * n).max(1);
        let mut out = Vec::with_capacity(b * n * j);
        for (p, dt) in dts.iter().enumerate() {
            out.extend(motion_prior::candidate_rotvecs(&imu.data()[p * per..(p + 1) * per], j, *dt)?);
        }
        Ok(Some(out))
    }

    /// B*N frame intervals: the given ones (finite, > 0) or the nominal one (ModelConfig::nominal_pair_dt).
    fn checked_pair_dt(&self, pair_dt: Option<&[f32]>, b: usize, n: usize, stage: &'static str) -> Result<Vec<f32>> {
        let nominal = self.config.nominal_pair_dt();
        match pair_dt {
            None => Ok(vec![nominal; b * n]),
            Some(dt) if dt.len() != b * n => Err(Error::shape(stage, format!("{} pair intervals for ({b}, {n}) pairs", dt.len()))),
            Some(dt) => match dt.iter().find(|v| !(v.is_finite() && **v > 0.0)) {
                Some(bad) => Err(Error::invalid(stage, format!("pair interval {bad} s: frame intervals must be finite and > 0"))),
                None => Ok(dt.to_vec()),
            },
        }
    }

    /// J, the candidate shifts a window's `imu` carries (with DTA).
    pub fn num_candidates(&self) -> usize {
        self.config.n_candidates()
    }

    /// The candidate shifts the inertial encoder sees per pair: all J with DTA, shift 0
    /// alone without (index i of a stream's per-pair candidates is shift `min + i`).
    pub fn encoded_shifts(&self) -> CandidateShifts {
        if self.use_dta() {
            self.config.candidates()
        } else {
            CandidateShifts { min: 0, max: 0 }
        }
    }

    // --- stages -----------------------------------------------------------------------

    /// (B, S, 3, H, W) frames in [0, 1] -> (B, S-1, D_V); pair k = [frame k, frame k+1] on
    /// channels. All B * (S-1) pairs go through the encoder as one batch.
    pub fn encode_visual(&self, images: &Tensor) -> Result<Tensor> {
        let (b, n) = match *images.shape() {
            [b, s, 3, _, _] if s >= 2 => (b, s - 1),
            _ => {
                return Err(Error::shape("encode_visual", format!("images {:?}, expected (B, S >= 2, 3, H, W)", images.shape())))
            }
        };
        self.visual.forward_frames(images)?.reshape(&[b, n, self.visual.feature_dim()])
    }

    /// (B, N, 6, H, W) pre-stacked pairs -> (B, N, D_V).
    pub fn encode_visual_pairs(&self, pairs: &Tensor) -> Result<Tensor> {
        let (b, n) = match *pairs.shape() {
            [b, n, 6, _, _] => (b, n),
            _ => return Err(Error::shape("encode_visual_pairs", format!("pairs {:?}, expected (B, N, 6, H, W)", pairs.shape()))),
        };
        let sh = pairs.shape();
        let flat = pairs.reshaped(&[b * n, 6, sh[3], sh[4]])?;
        self.visual.forward(&flat)?.reshape(&[b, n, self.visual.feature_dim()])
    }

    /// One pair: frames k and k+1, each (3, H, W) in [0, 1] -> (D_V,) (a stream encodes
    /// each new pair once and caches it).
    pub fn encode_visual_pair(&self, frame_a: &Tensor, frame_b: &Tensor) -> Result<Tensor> {
        if frame_a.rank() != 3 || frame_a.shape()[0] != 3 || frame_a.shape() != frame_b.shape() {
            return Err(Error::shape(
                "encode_visual_pair",
                format!("frames {:?} and {:?}, expected two (3, H, W)", frame_a.shape(), frame_b.shape()),
            ));
        }
        let sh = frame_a.shape();
        let pair = Tensor::cat(&[frame_a, frame_b], 0)?.reshape(&[1, 6, sh[1], sh[2]])?;
        self.visual.forward(&pair)?.reshape(&[self.visual.feature_dim()])
    }

    /// (..., L, 6) IMU windows -> (..., D_I); e.g. all candidates of a window
    /// (B, N, J, L, 6) or of one pair (J, L, 6).
    pub fn encode_inertial(&self, imu: &Tensor) -> Result<Tensor> {
        self.inertial.forward(imu)
    }

    /// A stream's inertial step: one pair's candidate windows (J', L, 6), J' =
    /// [`DapPose::encoded_shifts`]`.len()` -> (J', D_I).
    pub fn encode_imu_candidates(&self, imu: &Tensor) -> Result<Tensor> {
        let (jn, l) = (self.encoded_shifts().len(), self.config.imu_window());
        if imu.shape() != [jn, l, 6] {
            return Err(Error::shape("encode_imu_candidates", format!("imu {:?}, expected (J', L, 6) = ({jn}, {l}, 6)", imu.shape())));
        }
        self.inertial.forward(imu)
    }

    /// The shift-0 candidate windows (B, N, 1, L, 6) of `imu` with J candidates or J = 1.
    pub fn shift0_imu(&self, imu: &Tensor) -> Result<Tensor> {
        let j = match *imu.shape() {
            [_, _, j, _, _] => j,
            _ => return Err(Error::shape("shift0_imu", format!("imu {:?}, expected (B, N, J, L, 6)", imu.shape()))),
        };
        if j == 1 {
            return Ok(imu.clone());
        }
        if j != self.num_candidates() {
            return Err(Error::shape("shift0_imu", format!("imu has {j} candidates, config expects {} (or 1)", self.num_candidates())));
        }
        imu.narrow(2, self.config.zero_shift_index(), 1)
    }

    /// The GNSS encoder reads camera-frame steps (config gnss.frame "camera", VIG).
    pub fn gnss_in_camera_frame(&self) -> bool {
        self.has_gnss() && self.config.gnss_in_camera_frame()
    }

    /// What [`DapPose::encode_gnss`] reads (B, N, 4) (python `gnss_encoder_input`): the GNSS
    /// rows `gnss` (B, N, 4) as given (gnss.frame "enu"), or (cx, cy, cz, |c|) of the
    /// camera-frame steps `gnss_cam` (B*N*3), zero on pairs whose row has norm 0 (no fix;
    /// the prior holds an older step there) (gnss.frame "camera"). f32 as torch:
    /// c * valid, norm sqrt((x^2 + y^2) + z^2).
    pub fn gnss_encoder_input(&self, gnss: &Tensor, gnss_cam: Option<&[f32]>) -> Result<Tensor> {
        if !self.gnss_in_camera_frame() {
            return Ok(gnss.clone());
        }
        let (b, n) = match *gnss.shape() {
            [b, n, 4] => (b, n),
            _ => return Err(Error::shape("gnss_encoder_input", format!("gnss {:?}, expected (B, N, 4)", gnss.shape()))),
        };
        let cam = gnss_cam.ok_or_else(|| Error::invalid("gnss_encoder_input", "gnss.frame 'camera' needs the camera-frame GNSS steps"))?;
        if cam.len() != b * n * 3 {
            return Err(Error::shape("gnss_encoder_input", format!("{} gnss_cam values for ({b}, {n}, 3)", cam.len())));
        }
        let mut rows = Vec::with_capacity(b * n * 4);
        for (row, c) in gnss.data().chunks_exact(4).zip(cam.chunks_exact(3)) {
            // python: gnss_cam * (norm > 0) as a float (a NaN step stays NaN, as there)
            let valid = if row[3] > 0.0 { 1.0f32 } else { 0.0 };
            let (x, y, z) = (c[0] * valid, c[1] * valid, c[2] * valid);
            rows.extend_from_slice(&[x, y, z, ((x * x + y * y) + z * z).sqrt()]);
        }
        Tensor::new(rows, &[b, n, 4])
    }

    /// (B, N, 4) -> (B, N, D_G) (VIG only): the encoder on rows as
    /// [`DapPose::gnss_encoder_input`] gives them.
    pub fn encode_gnss(&self, gnss: &Tensor) -> Result<Tensor> {
        match &self.gnss {
            Some(g) => g.forward(gnss),
            None => Err(Error::invalid("encode_gnss", "this model has no GNSS branch (modalities 'VI')")),
        }
    }

    /// A stream's alignment step for one pair: dta_v of visual (D_V,) against the pair's
    /// candidate features (J', D_I) with J' validity flags (and, scored by rotation, the
    /// candidates' gyro rotation vectors); its target is the pair's own visual feature, so
    /// each pair is aligned once. None without DTA. The returned scores are the pair's own
    /// (a one-pair window); a stream applies its context to them.
    pub fn align_pair(
        &self,
        visual: &Tensor,
        inertial: &Tensor,
        valid: &[bool],
        rotvecs: Option<&[nalgebra::Vector3<f64>]>,
    ) -> Result<Option<Alignment>> {
        let Some(dta_v) = &self.dta_v else { return Ok(None) };
        let (dv, di) = (self.visual.feature_dim(), self.inertial.feature_dim());
        let jn = self.encoded_shifts().len();
        if visual.shape() != [dv] || inertial.shape() != [jn, di] || valid.len() != jn {
            return Err(Error::shape(
                "align_pair",
                format!(
                    "visual {:?}, inertial {:?}, {} flags; expected ({dv}), ({jn}, {di}), {jn}",
                    visual.shape(),
                    inertial.shape(),
                    valid.len()
                ),
            ));
        }
        let target = visual.reshaped(&[1, 1, dv])?;
        let refs = inertial.reshaped(&[1, 1, jn, di])?;
        dta_v.forward(&target, &refs, Some(valid), rotvecs).map(Some)
    }

    /// A stream's GNSS step over a window: the GNSS encoder on gnss (B, N, 4) (the encoder
    /// rows: [`DapPose::gnss_encoder_input`]) and dta_g of its features against inertial
    /// (B, N, J', D_I) (`valid`: B*N*J' flags). Per window, as the causal GNSS
    /// transformer's features depend on the window start.
    pub fn align_gnss(&self, inertial: &Tensor, gnss: &Tensor, valid: Option<&[bool]>) -> Result<GnssBranch> {
        if !self.has_gnss() {
            return Ok(GnssBranch { features: None, alignment: None });
        }
        let features = self.encode_gnss(gnss)?;
        let alignment = match &self.dta_g {
            Some(dta_g) => Some(dta_g.forward(&features, inertial, valid, None)?),
            None => None,
        };
        Ok(GnssBranch { features: Some(features), alignment })
    }

    /// The chosen candidate of every pair: inertial (B, N, J', D_I) and the raw windows imu
    /// (B, N, J', L, 6) at `index_v` (B*N indices), and the G-I branch's inertial features
    /// at `index_g` (None = it reuses the V-I branch's).
    pub fn select(&self, inertial: &Tensor, imu: &Tensor, index_v: &[usize], index_g: Option<&[usize]>) -> Result<Selection> {
        let align_v = gather_candidates(inertial, index_v)?;
        let align_g = index_g.map(|i| gather_candidates(inertial, i)).transpose()?;
        let imu = gather_candidates(imu, index_v)?;
        Ok(Selection { align_v, align_g, imu })
    }

    /// DTA on both branches (hard argmax). `f_i` is (B, N, J, D_I) with DTA, else
    /// (B, N, 1, D_I); `valid` holds B*N*J flags (None = all valid; ignored without DTA);
    /// `rotvecs` the candidates' gyro ([`DapPose::dta_rotvecs`]) for a rotation-scored DTA.
    pub fn align(
        &self,
        f_v: &Tensor,
        f_i: &Tensor,
        f_g: Option<&Tensor>,
        valid: Option<&[bool]>,
        rotvecs: Option<&[nalgebra::Vector3<f64>]>,
    ) -> Result<WindowAlignment> {
        let Some(dta_v) = &self.dta_v else {
            if f_i.rank() != 4 || f_i.shape()[2] != 1 {
                return Err(Error::shape("align", format!("inertial features {:?}, expected (B, N, 1, D_I) without DTA", f_i.shape())));
            }
            let (b, n, d) = (f_i.shape()[0], f_i.shape()[1], f_i.shape()[3]);
            let align_v = f_i.reshaped(&[b, n, d])?;
            let align_g = self.has_gnss().then(|| align_v.clone());
            return Ok(WindowAlignment { align_v, align_g, dta_v: None, dta_g: None });
        };
        if f_i.rank() != 4 || f_i.shape()[2] != self.num_candidates() {
            return Err(Error::shape(
                "align",
                format!("inertial features {:?}, expected (B, N, {}, D_I)", f_i.shape(), self.num_candidates()),
            ));
        }
        let v = dta_v.forward(f_v, f_i, valid, rotvecs)?;
        let g = match (&self.dta_g, f_g) {
            (Some(dta_g), Some(f_g)) => Some(dta_g.forward(f_g, f_i, valid, None)?),
            (Some(_), None) => return Err(Error::invalid("align", "gnss features are required for modalities 'VIG'")),
            (None, _) => None,
        };
        let align_v = v.aligned.clone();
        // one rotation-scored DTA serves both branches (python: align_g = align_v)
        let align_g = match &g {
            Some(g) => Some(g.aligned.clone()),
            None => self.has_gnss().then(|| align_v.clone()),
        };
        Ok(WindowAlignment { align_v, align_g, dta_v: Some(v), dta_g: g })
    }

    /// BCF over a window -> fused (B, N, fused_dim). In the VI variant the G branch gets
    /// the visual features (and `align_g` should be `align_v`).
    pub fn fuse(&self, window: &Window) -> Result<BcfOutput> {
        let g = if self.has_gnss() {
            window.gnss_features.ok_or_else(|| Error::invalid("fuse", "gnss features are required for modalities 'VIG'"))?
        } else {
            window.visual
        };
        self.bcf.forward(window.visual, window.align_v, window.align_g, g)
    }

    /// The pose of every pair of a window: the decoder on `fused` (B, N, fused_dim) ->
    /// (B, N, 6). The window is checked here as this step's input: the raw aligned IMU
    /// (B, N, L, 6) and, in VIG, the GNSS rows (B, N, 4).
    pub fn decode(&self, window: &Window, fused: &Tensor) -> Result<Tensor> {
        self.decode_with_prior(window, fused).map(|(pose, _)| pose)
    }

    /// [`DapPose::decode`] that also returns the motion prior (B, N, 6) it added.
    pub fn decode_with_prior(&self, window: &Window, fused: &Tensor) -> Result<(Tensor, Option<Tensor>)> {
        self.decode_parts(window, fused).map(|d| (d.pose, d.prior))
    }

    /// [`DapPose::decode`] with everything it computed: the pose, the prior and the
    /// decoder's scaled translation per pair (B*N corrections of prior.residual_form
    /// "differenced", which a stream carries across windows: stream::Engine).
    pub fn decode_parts(&self, window: &Window, fused: &Tensor) -> Result<Decoded> {
        let (b, n) = match *fused.shape() {
            [b, n, _] => (b, n),
            _ => return Err(Error::shape("decode", format!("fused {:?}, expected (B, N, F)", fused.shape()))),
        };
        let l = self.config.imu_window();
        if window.imu.shape() != [b, n, l, 6] {
            return Err(Error::shape("decode", format!("window imu {:?}, expected ({b}, {n}, {l}, 6)", window.imu.shape())));
        }
        match window.gnss {
            Some(g) if g.shape() != [b, n, 4] => {
                return Err(Error::shape("decode", format!("window gnss {:?}, expected ({b}, {n}, 4)", g.shape())))
            }
            None if self.has_gnss() => return Err(Error::invalid("decode", "gnss rows are required for modalities 'VIG'")),
            _ => {}
        }
        let (residual, log_var) = self.decoder.forward_parts(fused, window.gnss_cam_log_var)?;
        if !self.config.prior.enabled() {
            return Ok(Decoded { pose: residual, prior: None, correction: Vec::new(), log_var });
        }
        let prior = self.prior_pose(window, b, n)?;
        let scale = self.config.residual_scale;
        // "differenced_fixes": a GNSS row of norm 0 is an outage (shape checked above), whose
        // pair is the prior's held step alone
        let fixes: Option<Vec<bool>> = match (self.config.residual_form, window.gnss) {
            (ResidualForm::DifferencedFixes, Some(g)) => Some(g.data().chunks_exact(4).map(|r| r[3] > 0.0).collect()),
            (ResidualForm::DifferencedFixes, None) => {
                return Err(Error::invalid("decode", "prior.residual_form 'differenced_fixes' needs the gnss rows"))
            }
            _ => None,
        };
        let mut pose = residual.into_data();
        // the scaled translation residual of every pair (the corrections of the differenced form)
        let mut correction: Vec<[f32; 3]> = Vec::with_capacity(b * n);
        for (i, (row, p)) in pose.chunks_exact_mut(POSE_DIM).zip(prior.chunks_exact(POSE_DIM)).enumerate() {
            let used = fixes.as_ref().map_or(true, |f| f[i]);
            let mut t = [0.0f32; 3];
            for c in 0..POSE_DIM {
                // python: decoder(fused) * residual_scale (* fix), then + prior, all in f32
                let mut r = if scale == [1.0; POSE_DIM] { row[c] } else { row[c] * scale[c] };
                if c >= 3 {
                    if !used {
                        r *= 0.0; // python multiplies by the 0/1 mask (keeps a NaN a NaN)
                    }
                    t[c - 3] = r;
                }
                row[c] = r + p[c];
            }
            correction.push(t);
        }
        if self.config.residual_form.is_differenced() {
            for (w, (window, c)) in pose.chunks_exact_mut(n * POSE_DIM).zip(correction.chunks_exact(n.max(1))).enumerate() {
                let f = fixes.as_ref().map(|f| &f[w * n..(w + 1) * n]);
                motion_prior::differenced_translation(window, c, f);
            }
        }
        Ok(Decoded {
            pose: Tensor::new(pose, &[b, n, POSE_DIM])?,
            prior: Some(Tensor::new(prior, &[b, n, POSE_DIM])?),
            correction,
            log_var,
        })
    }

    /// The motion prior (motion_prior.rs) of every pair of a window, B*N*6 values: the
    /// gyro rotation of each pair's selected raw IMU window and the GNSS-speed chord or the
    /// camera-frame GNSS step (`window.gnss_cam`, else the window's own,
    /// [`DapPose::window_gnss_cam`]).
    pub fn prior_pose(&self, window: &Window, b: usize, n: usize) -> Result<Vec<f32>> {
        let dts = self.checked_pair_dt(window.pair_dt, b, n, "decode")?;
        let rotvecs = self.selected_rotvecs(window.imu, &dts, "decode")?;
        let own;
        let gnss_cam: Option<&[f32]> = match window.gnss_cam {
            Some(c) if c.len() == b * n * 3 => Some(c),
            Some(c) => return Err(Error::shape("decode", format!("{} gnss_cam values for ({b}, {n}, 3)", c.len()))),
            // without gnss_cam a window is a stream of its own (python DAPPose.window_gnss_cam)
            None if self.config.needs_gnss_cam() => match window.gnss {
                Some(g) => {
                    own = Self::gnss_cam_of_rotvecs(&rotvecs, g, b, n, "decode")?;
                    Some(own.as_slice())
                }
                None => None,
            },
            None => None,
        };
        let mut out = Vec::with_capacity(b * n * POSE_DIM);
        for bi in 0..b {
            let speeds = match window.gnss {
                Some(g) if self.config.prior.translation == TranslationPrior::GnssSpeed => {
                    let rows: Vec<[f32; 4]> = g
                        .data()
                        .get(bi * n * 4..(bi + 1) * n * 4)
                        .ok_or_else(|| Error::shape("decode", format!("window gnss {:?}, expected ({b}, {n}, 4)", g.shape())))?
                        .chunks_exact(4)
                        .map(|r| [r[0], r[1], r[2], r[3]])
                        .collect();
                    motion_prior::gnss_speeds(&rows)
                }
                _ => vec![0.0; n],
            };
            for k in 0..n {
                let p = bi * n + k;
                let cam = gnss_cam.map_or([0.0; 3], |c| [c[p * 3], c[p * 3 + 1], c[p * 3 + 2]]);
                out.extend_from_slice(&self.config.prior.pose(rotvecs[p], speeds[k], cam));
            }
        }
        Ok(out)
    }

    /// The rotation prior of each pair, B*N rotation vectors: the integrated gyro of its
    /// selected raw IMU window (imu (B, N, L, 6), `dts` B*N seconds) with prior.rotation
    /// "gyro", zeros otherwise.
    fn selected_rotvecs(&self, imu: &Tensor, dts: &[f32], stage: &'static str) -> Result<Vec<nalgebra::Vector3<f64>>> {
        if self.config.prior.rotation != RotationPrior::Gyro {
            return Ok(vec![nalgebra::Vector3::zeros(); dts.len()]);
        }
        let per = self.config.imu_window() * 6;
        if imu.numel() != dts.len() * per {
            return Err(Error::shape(stage, format!("window imu {:?} for {} pairs of {} samples", imu.shape(), dts.len(), per / 6)));
        }
        let rot_cam_imu = motion_prior::r_cam_imu();
        imu.data()
            .chunks_exact(per)
            .zip(dts)
            .map(|(w, &dt)| Ok(motion_prior::so3_log(&motion_prior::integrate_gyro(w, dt, &rot_cam_imu)?)))
            .collect()
    }

    /// B*N*3 camera-frame GNSS steps of windows that are streams of their own (python
    /// `DAPPose.window_gnss_cam`): per batch element a [`GnssFrame`] from identity at the
    /// window's first frame, oriented by the rotation prior of each pair's selected raw IMU
    /// window `imu` (B, N, L, 6) over `pair_dt` (B*N seconds, None = nominal); a GNSS row
    /// (B, N, 4) with norm 0 is an outage. The input of the "gnss_step" prior and, with
    /// gnss.frame "camera", of the GNSS encoder when a window is run without `gnss_cam`.
    /// GnssFrame's raw steps under either prior.camera_step: an `EskfFrame`'s filter cannot
    /// start within a window (config.rs: seq_len - 1 < ins::START_MIN_PAIRS), and its
    /// `FixSmoother` needs the fixes' stated variances, which a window's inputs do not hold.
    pub fn window_gnss_cam(&self, imu: &Tensor, pair_dt: Option<&[f32]>, gnss: &Tensor) -> Result<Vec<f32>> {
        let (b, n) = match *gnss.shape() {
            [b, n, 4] => (b, n),
            _ => return Err(Error::shape("window_gnss_cam", format!("gnss {:?}, expected (B, N, 4)", gnss.shape()))),
        };
        let dts = self.checked_pair_dt(pair_dt, b, n, "window_gnss_cam")?;
        let rotvecs = self.selected_rotvecs(imu, &dts, "window_gnss_cam")?;
        Self::gnss_cam_of_rotvecs(&rotvecs, gnss, b, n, "window_gnss_cam")
    }

    fn gnss_cam_of_rotvecs(
        rotvecs: &[nalgebra::Vector3<f64>],
        gnss: &Tensor,
        b: usize,
        n: usize,
        stage: &'static str,
    ) -> Result<Vec<f32>> {
        if gnss.numel() != b * n * 4 || rotvecs.len() != b * n {
            return Err(Error::shape(stage, format!("gnss {:?} and {} rotations for ({b}, {n}) pairs", gnss.shape(), rotvecs.len())));
        }
        let mut out = Vec::with_capacity(b * n * 3);
        for (rows, rots) in gnss.data().chunks_exact((n * 4).max(1)).zip(rotvecs.chunks_exact(n.max(1))).take(b) {
            let mut frame = GnssFrame::default();
            for (row, rotvec) in rows.chunks_exact(4).zip(rots) {
                let rel = motion_prior::so3_exp(rotvec);
                out.extend_from_slice(&frame.step(&rel, [row[0] as f64, row[1] as f64, row[2] as f64], row[3] > 0.0));
            }
        }
        Ok(out)
    }

    /// (B, N, 6) relative poses -> (B, N+1, 4, 4) absolute poses from identity (f64,
    /// row-major), composed with [`crate::pose`].
    pub fn compose_poses(pose: &Tensor) -> Result<Vec<f64>> {
        let (b, n) = match *pose.shape() {
            [b, n, POSE_DIM] => (b, n),
            _ => return Err(Error::shape("compose_poses", format!("pose {:?}, expected (B, N, 6)", pose.shape()))),
        };
        let mut out = Vec::with_capacity(b * (n + 1) * 16);
        for seq in pose.data().chunks_exact((n * POSE_DIM).max(1)).take(b) {
            let rel: Vec<_> = seq
                .chunks_exact(POSE_DIM)
                .map(|p| pose::pose_from_output(&[p[0], p[1], p[2], p[3], p[4], p[5]]))
                .collect();
            for abs in pose::compose(&rel) {
                let m = abs.to_homogeneous();
                for r in 0..4 {
                    for c in 0..4 {
                        out.push(m[(r, c)]);
                    }
                }
            }
        }
        Ok(out)
    }

    // --- the whole window -------------------------------------------------------------

    /// images (B, S, 3, H, W) in [0, 1], imu (B, N, J, L, 6), gnss (B, N, 4) (VIG; ignored
    /// in VI), imu_valid B*N*J flags of (B, N, J) (None = all valid; ignored without DTA).
    pub fn forward(&self, images: &Tensor, imu: &Tensor, gnss: Option<&Tensor>, imu_valid: Option<&[bool]>) -> Result<Output> {
        self.forward_timed(images, imu, gnss, imu_valid, None)
    }

    /// [`DapPose::forward`] with the pairs' frame intervals (B*N seconds) for the motion
    /// prior (None = nominal 10 ms per IMU sample).
    pub fn forward_timed(
        &self,
        images: &Tensor,
        imu: &Tensor,
        gnss: Option<&Tensor>,
        imu_valid: Option<&[bool]>,
        pair_dt: Option<&[f32]>,
    ) -> Result<Output> {
        self.forward_full(images, imu, gnss, imu_valid, pair_dt, None, None)
    }

    /// [`DapPose::forward_timed`] with the camera-frame GNSS steps (B*N*3, prior
    /// translation "gnss_step"; python's `gnss_cam`). Without them a "gnss_step" model
    /// computes the window's own ([`DapPose::window_gnss_cam`]) after the alignment; with
    /// gnss.frame "camera" the GNSS encoder reads them too ([`DapPose::gnss_encoder_input`]).
    /// `gnss_cam_log_var` (B*N): their stated log-variances, which a
    /// "features+step_log_var" covariance head requires (python's `gnss_cam_log_var`).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_full(
        &self,
        images: &Tensor,
        imu: &Tensor,
        gnss: Option<&Tensor>,
        imu_valid: Option<&[bool]>,
        pair_dt: Option<&[f32]>,
        gnss_cam: Option<&[f32]>,
        gnss_cam_log_var: Option<&[f32]>,
    ) -> Result<Output> {
        let (b, n) = match *images.shape() {
            [b, s, 3, _, _] if s >= 2 => (b, s - 1),
            _ => return Err(Error::shape("forward", format!("images {:?}, expected (B, S >= 2, 3, H, W)", images.shape()))),
        };
        if b == 0 {
            return Err(Error::shape("forward", "empty batch (B = 0)"));
        }
        let (l, j) = (self.config.imu_window(), self.num_candidates());
        match *imu.shape() {
            [ib, inn, ij, il, 6] if ib == b && inn == n && il == l => {
                if self.use_dta() && ij != j {
                    return Err(Error::shape("forward", format!("imu {:?} has {ij} candidates, the config expects J = {j}", imu.shape())));
                }
                if !self.use_dta() && ij != j && ij != 1 {
                    return Err(Error::shape("forward", format!("imu {:?} has {ij} candidates, expected J = {j} or 1", imu.shape())));
                }
            }
            _ => {
                return Err(Error::shape("forward", format!("imu {:?}, expected (B, N, J, L, 6) = ({b}, {n}, {j}, {l}, 6)", imu.shape())))
            }
        }
        let f_v = self.encode_visual(images)?;
        let shift0 = if self.use_dta() { None } else { Some(self.shift0_imu(imu)?) };
        let imu_enc = shift0.as_ref().unwrap_or(imu);
        let f_i = self.encode_inertial(imu_enc)?;
        let gnss = if self.has_gnss() {
            let g = gnss.ok_or_else(|| Error::invalid("forward", "gnss is required for modalities 'VIG'"))?;
            if g.shape() != [b, n, 4] {
                return Err(Error::shape("forward", format!("gnss {:?}, expected ({b}, {n}, 4)", g.shape())));
            }
            Some(g)
        } else {
            None
        };
        let camera = self.gnss_in_camera_frame();
        // gnss.frame "camera": the encoder runs after the alignment (below)
        let f_g_enu = match gnss {
            Some(g) if !camera => Some(self.encode_gnss(g)?),
            _ => None,
        };
        let valid = if self.use_dta() { imu_valid } else { None };
        if let Some(v) = valid {
            if v.len() != b * n * j {
                return Err(Error::shape("forward", format!("imu_valid has {} flags, expected (B, N, J) = ({b}, {n}, {j})", v.len())));
            }
        }
        let rotvecs = self.dta_rotvecs(imu, pair_dt)?;
        let alignment = self.align(&f_v, &f_i, f_g_enu.as_ref(), valid, rotvecs.as_deref())?;
        // the raw window of each pair's V-I candidate (the one shift-0 candidate without DTA)
        let shift0_index;
        let index_v: &[usize] = match &alignment.dta_v {
            Some(d) => &d.shift,
            None => {
                shift0_index = vec![0; b * n];
                &shift0_index
            }
        };
        let imu_sel = gather_candidates(imu_enc, index_v)?;
        // a step-reading covariance head: the given steps' stated log-variances, or for a
        // window that is a stream of its own (raw differenced fixes) python's WINDOW_STEP_LOG_VAR
        let own_log_var;
        let gnss_cam_log_var = match (gnss_cam_log_var, gnss_cam) {
            (None, None) if self.config.needs_gnss_cam_log_var() => {
                own_log_var = vec![crate::model::ins::window_step_log_var() as f32; b * n];
                Some(own_log_var.as_slice())
            }
            (None, Some(_)) if self.config.needs_gnss_cam_log_var() => {
                return Err(Error::invalid(
                    "forward",
                    "decoder.covariance_input 'features+step_log_var' needs gnss_cam_log_var with the given gnss_cam",
                ))
            }
            (given, _) => given,
        };
        // without gnss_cam a window is a stream of its own: its steps from the selected
        // candidates' gyro, for the prior and (gnss.frame "camera") the encoder
        let own_cam;
        let gnss_cam = match (gnss_cam, gnss) {
            (None, Some(g)) if self.config.needs_gnss_cam() => {
                own_cam = self.window_gnss_cam(&imu_sel, pair_dt, g)?;
                Some(own_cam.as_slice())
            }
            (c, _) => c,
        };
        let f_g = match gnss {
            // no GNSS-side DTA here (config check), so the alignment did not need f_g
            Some(g) if camera => Some(self.encode_gnss(&self.gnss_encoder_input(g, gnss_cam)?)?),
            _ => f_g_enu,
        };
        let window = Window {
            visual: &f_v,
            gnss_features: f_g.as_ref(),
            align_v: &alignment.align_v,
            align_g: alignment.align_g_or_v(),
            imu: &imu_sel,
            gnss,
            pair_dt,
            gnss_cam,
            gnss_cam_log_var,
        };
        let bcf = self.fuse(&window)?;
        let Decoded { pose, prior, log_var, .. } = self.decode_parts(&window, &bcf.fused)?;
        let poses = Self::compose_poses(&pose)?;
        let rotation_dta = self.rotation_dta();
        Ok(Output { visual: f_v, inertial: f_i, gnss: f_g, alignment, bcf, pose, prior, log_var, poses, rotation_dta })
    }
}
