//! The strapdown error-state Kalman filter (15 states) and `EskfFrame`, the "eskf"
//! camera-step source of the "gnss_step" prior (config `prior.camera_step`): the twin of
//! python's `dap.ins` (`Eskf`, `EskfFrame`, the constants, `TUNED`). python's module
//! docstring is the reference for the filter (Sola 2017; Groves 2013, ch. 14); this file
//! takes the same steps in the same order, f64 throughout, so the two agree to rounding
//! (numpy's BLAS sums in its own order: ~1e-12 relative over a long stream).
//!
//! Filter: nominal state p, v, R = R_N_IMU (N = ENU here), gyro bias b_g, accelerometer bias
//! b_a; error state dp, dv, dtheta (body frame), db_g, db_a. Propagation at the IMU rate,
//! midpoint rule, F = I + A dt; updates: the land-vehicle non-holonomic constraint, then a
//! GNSS position fix when there is one; Joseph-form covariance updates. A singular
//! innovation covariance (python: `np.linalg.solve` raising LinAlgError) is reported as a
//! failed update, which `EskfFrame` treats as lost, as python does.
//!
//! `EskfFrame`: until [`START_MIN_PAIRS`] pairs have passed and a fix lies
//! [`START_DISTANCE_M`] from the stream's first one, a pair's step is `GnssFrame`'s (which
//! steps on every pair all along, fed [`FixSmoother`]'s smoothed fixes); then the filter starts from GnssFrame's orientation and
//! heading, the newest fix and the mean of the last steps, and each later pair propagates
//! over its IMU window, applies the constraint and frame k+1's fix; the step is the
//! filter's position change in camera k's frame. A lost filter (a fix [`LOST_INNOVATION_M`]
//! off its prediction, a failed solve, non-finite arithmetic) starts again from GnssFrame's
//! state (`restarts`).

use nalgebra::{Const, DimMin, Matrix2, Matrix3, SMatrix, SVector, Vector2, Vector3};

use crate::error::{Error, Result};
use crate::model::gnss_frame::GnssFrame;
use crate::model::motion_prior::{hat, r_cam_imu};

pub const STATE_DIM: usize = 15;
/// Offsets of the error state's blocks: dp, dv, dtheta, db_g, db_a (python P_, V_, ...).
const P: usize = 0;
const V: usize = 3;
const TH: usize = 6;
const BG: usize = 9;
const BA: usize = 12;

type Mat15 = SMatrix<f64, STATE_DIM, STATE_DIM>;

/// The filter's noise model, one sigma each (python `EskfParams`; its comments say what
/// each is).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EskfParams {
    pub accel_noise: f64,
    pub gyro_noise: f64,
    pub accel_bias_walk: f64,
    pub gyro_bias_walk: f64,
    pub gnss_sigma_h: f64,
    pub gnss_sigma_v: f64,
    pub gnss_stated_scale_h: f64,
    pub gnss_stated_scale_v: f64,
    pub nhc_sigma: f64,
    pub init_accel_bias: f64,
    pub init_gyro_bias: f64,
    pub init_attitude_deg: f64,
    pub init_velocity: f64,
    pub init_position: f64,
    pub vehicle_pitch_deg: f64,
    pub nhc_lever_m: f64,
}

impl Default for EskfParams {
    /// python's `EskfParams()` defaults.
    fn default() -> Self {
        Self {
            accel_noise: 0.02,
            gyro_noise: 2e-4,
            accel_bias_walk: 1e-3,
            gyro_bias_walk: 2e-5,
            gnss_sigma_h: 0.6,
            gnss_sigma_v: 1.2,
            gnss_stated_scale_h: 1.029,
            gnss_stated_scale_v: 1.029,
            nhc_sigma: 0.1,
            init_accel_bias: 0.1,
            init_gyro_bias: 1e-3,
            init_attitude_deg: 0.2,
            init_velocity: 0.1,
            init_position: 0.3,
            vehicle_pitch_deg: 0.0,
            nhc_lever_m: 0.0,
        }
    }
}

/// python `dap.ins.TUNED` (how it was tuned: its comment there).
pub const TUNED: EskfParams = EskfParams {
    accel_noise: 0.005,
    gyro_noise: 0.0008,
    accel_bias_walk: 0.00025,
    gyro_bias_walk: 6.25e-07,
    gnss_sigma_h: 0.851,
    gnss_sigma_v: 2.4,
    gnss_stated_scale_h: 1.46,
    gnss_stated_scale_v: 2.06,
    nhc_sigma: 0.2,
    init_accel_bias: 0.0125,
    init_gyro_bias: 3.92e-06,
    init_attitude_deg: 0.2,
    init_velocity: 0.1,
    init_position: 0.212,
    vehicle_pitch_deg: 1.12,
    nhc_lever_m: 0.835,
};

/// Gravity in ENU (m/s^2).
pub const GRAVITY_ENU: [f64; 3] = [0.0, 0.0, -9.81];
/// Horizontal distance (m) of a fix from the stream's first fix before the filter starts.
pub const START_DISTANCE_M: f64 = 50.0;
/// Pairs since the stream's start (or restart) before the filter may start: longer than
/// any window (config.rs checks seq_len - 1 < it), so the filter never runs in a window
/// that is a stream of its own (`DapPose::window_gnss_cam`, which takes GnssFrame's raw
/// steps: a window's inputs carry no stated variances for [`FixSmoother`]).
pub const START_MIN_PAIRS: usize = 30;
/// Pairs with a fix whose mean camera-frame step gives the start velocity.
pub const START_VELOCITY_PAIRS: usize = 10;
/// Start attitude sigma (deg per axis): camera 0 taken as level, the heading a fit.
pub const START_ATTITUDE_DEG: f64 = 5.0;
/// Start velocity sigma (m/s per axis).
pub const START_VELOCITY: f64 = 2.0;
/// A fix this far (m, horizontal) from the filter's prediction means the filter is lost.
pub const LOST_INNOVATION_M: f64 = 50.0;
/// White acceleration (m/s^2 per axis: east, north, up) of [`FixSmoother`]'s
/// constant-velocity model (python `SMOOTHER_ACCEL`).
pub const SMOOTHER_ACCEL: [f64; 3] = [1.0, 1.0, 0.3];
/// [`FixSmoother`]'s velocity sigma at its first fix (m/s per axis).
pub const SMOOTHER_START_VELOCITY: f64 = 10.0;
/// The step log-variance stated for a window that is a stream of its own (python
/// `WINDOW_STEP_LOG_VAR`; its steps are GnssFrame's raw differenced fixes): the trace of two
/// fixes' covariances at the tuned sigmas, log(2 (2 sigma_h^2 + sigma_v^2)).
pub fn window_step_log_var() -> f64 {
    (2.0 * (2.0 * TUNED.gnss_sigma_h * TUNED.gnss_sigma_h + TUNED.gnss_sigma_v * TUNED.gnss_sigma_v)).ln()
}

/// The step log-variance [`EskfFrame`] states before its smoother has a fix (python
/// `NO_FIX_STEP_LOG_VAR`): log(3 * 10^2 * 0.1^2) = log 3.
pub const NO_FIX_STEP_LOG_VAR: f64 = 1.0986122886681098;

type Mat6 = SMatrix<f64, 6, 6>;

/// A constant-velocity Kalman filter on the fixes alone (state ENU position and velocity):
/// what `EskfFrame` gives GnssFrame instead of the raw differenced fixes (python
/// `dap.ins.FixSmoother`, whose docstring says why). It starts at its first fix with zero
/// velocity, and starts again at a fix [`LOST_INNOVATION_M`] off its prediction or when its
/// arithmetic goes non-finite.
#[derive(Clone, Debug, Default)]
pub struct FixSmoother {
    state: Option<(SVector<f64, 6>, Mat6)>,
}

impl FixSmoother {
    /// The trace of its velocity covariance (None before its first fix).
    pub fn velocity_cov_trace(&self) -> Option<f64> {
        self.state.as_ref().map(|(_, p)| p[(3, 3)] + p[(4, 4)] + p[(5, 5)])
    }

    fn started(fix: &Vector3<f64>, fix_cov: &Matrix3<f64>) -> (SVector<f64, 6>, Mat6) {
        let mut state = SVector::<f64, 6>::zeros();
        state.fixed_rows_mut::<3>(0).copy_from(fix);
        let mut cov = Mat6::zeros();
        cov.fixed_view_mut::<3, 3>(0, 0).copy_from(fix_cov);
        for i in 3..6 {
            cov[(i, i)] = SMOOTHER_START_VELOCITY * SMOOTHER_START_VELOCITY;
        }
        (state, cov)
    }

    /// Predict over dt (s), update with the fix (ENU, None in an outage) -> the smoothed
    /// position change, None when there is none (before its first fix, at a restart).
    pub fn step(&mut self, fix: Option<&Vector3<f64>>, fix_cov: &Matrix3<f64>, dt: f64) -> Option<[f64; 3]> {
        let Some((x, p)) = self.state.as_ref() else {
            self.state = fix.map(|f| Self::started(f, fix_cov));
            return None;
        };
        let mut f = Mat6::identity();
        let mut g = SMatrix::<f64, 6, 3>::zeros();
        for i in 0..3 {
            f[(i, i + 3)] = dt;
            g[(i, i)] = 0.5 * dt * dt;
            g[(i + 3, i)] = dt;
        }
        let before = x.fixed_rows::<3>(0).into_owned();
        let mut state = f * x;
        let q = Matrix3::from_diagonal(&Vector3::from(SMOOTHER_ACCEL.map(|a| a * a)));
        let mut cov = f * p * f.transpose() + (g * q) * g.transpose();
        if let Some(fix) = fix {
            let innovation = fix - state.fixed_rows::<3>(0);
            if !(innovation[0].hypot(innovation[1]) <= LOST_INNOVATION_M) {
                self.state = Some(Self::started(fix, fix_cov));
                return None;
            }
            let s = cov.fixed_view::<3, 3>(0, 0) + fix_cov;
            let Some(solved) = s.lu().solve(&cov.fixed_view::<3, 6>(0, 0).into_owned()) else {
                self.state = None;
                return None;
            };
            let gain = solved.transpose(); // (6, 3): P H^T S^-1
            state += gain * innovation;
            let mut ikh = Mat6::identity();
            ikh.fixed_view_mut::<6, 3>(0, 0).copy_from(&(Matrix3::identity().insert_rows(3, 3, 0.0) - gain));
            cov = ikh * cov * ikh.transpose() + gain * fix_cov * gain.transpose();
        }
        if !(state.iter().all(|v| v.is_finite()) && cov.iter().all(|v| v.is_finite())) {
            self.state = None;
            return None;
        }
        let change = state.fixed_rows::<3>(0) - before;
        self.state = Some((state, cov));
        Some([change.x, change.y, change.z])
    }
}

/// Where the "gnss_step" prior's camera-frame steps come from (config `prior.camera_step`;
/// python `dap.model.motion_prior.camera_step_source`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum CameraStepSource {
    /// The differenced fixes turned into the camera frame ([`GnssFrame`], the default).
    #[default]
    Gnss,
    /// The stream's own GNSS/INS filter ([`EskfFrame`]).
    Eskf,
}

impl CameraStepSource {
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "gnss" => Ok(Self::Gnss),
            "eskf" => Ok(Self::Eskf),
            other => Err(Error::Config(format!("prior.camera_step must be one of gnss, eskf, got '{other}'"))),
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Self::Gnss => "gnss",
            Self::Eskf => "eskf",
        }
    }
}

/// python `dap.ins.so3_exp` (its own small-angle branch below 1e-8 rad, not the motion
/// prior's).
pub fn so3_exp(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta = phi.dot(phi).sqrt();
    let k = hat(phi);
    if theta < 1e-8 {
        return Matrix3::identity() + k + (k * k) * 0.5;
    }
    Matrix3::identity() + k * (theta.sin() / theta) + (k * k) * ((1.0 - theta.cos()) / (theta * theta))
}

/// (2, 3) rows in the IMU frame orthogonal to the vehicle's forward axis (lateral,
/// vertical): the non-holonomic constraint says they see no velocity.
pub fn vehicle_constraint_rows(rot_cam_imu: &Matrix3<f64>, pitch_deg: f64) -> SMatrix<f64, 2, 3> {
    let a = pitch_deg.to_radians();
    let forward_cam = Vector3::new(0.0, -a.sin(), a.cos()); // camera y is down: up = -y
    let u = rot_cam_imu.transpose() * forward_cam;
    let lateral = Vector3::new(0.0, 0.0, 1.0).cross(&u); // IMU z is up
    let lateral = lateral / lateral.norm();
    let vertical = u.cross(&lateral);
    SMatrix::<f64, 2, 3>::from_rows(&[lateral.transpose(), vertical.transpose()])
}

/// The filter's state and its three steps. Everything f64, in the navigation frame whose
/// gravity vector is given.
#[derive(Clone, Debug)]
pub struct Eskf {
    params: EskfParams,
    c: Matrix3<f64>,
    /// R_N_IMU.
    pub rot: Matrix3<f64>,
    pub pos: Vector3<f64>,
    pub vel: Vector3<f64>,
    pub bg: Vector3<f64>,
    pub ba: Vector3<f64>,
    g: Vector3<f64>,
    pub cov: Mat15,
    nhc_rows: SMatrix<f64, 2, 3>,
    nhc_cov: Matrix2<f64>,
}

impl Eskf {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        rotation_imu: Matrix3<f64>,
        position: Vector3<f64>,
        velocity: Vector3<f64>,
        gravity: Vector3<f64>,
        rot_cam_imu: Matrix3<f64>,
        params: EskfParams,
        sigma_position: f64,
        sigma_velocity: f64,
        sigma_attitude_deg: f64,
    ) -> Self {
        let mut cov = Mat15::zeros();
        let attitude = sigma_attitude_deg.to_radians();
        for i in 0..3 {
            cov[(P + i, P + i)] = sigma_position * sigma_position;
            cov[(V + i, V + i)] = sigma_velocity * sigma_velocity;
            cov[(TH + i, TH + i)] = attitude * attitude;
            cov[(BG + i, BG + i)] = params.init_gyro_bias * params.init_gyro_bias;
            cov[(BA + i, BA + i)] = params.init_accel_bias * params.init_accel_bias;
        }
        Self {
            params,
            c: rot_cam_imu,
            rot: rotation_imu,
            pos: position,
            vel: velocity,
            bg: Vector3::zeros(),
            ba: Vector3::zeros(),
            g: gravity,
            cov,
            nhc_rows: vehicle_constraint_rows(&rot_cam_imu, params.vehicle_pitch_deg),
            nhc_cov: Matrix2::identity() * (params.nhc_sigma * params.nhc_sigma),
        }
    }

    /// imu: n+1 samples of 6 channels (ax ay az wx wy wz, row-major) bounding n intervals of
    /// lengths dt.
    pub fn propagate(&mut self, imu: &[f64], dt: &[f64]) -> Result<()> {
        if imu.len() != (dt.len() + 1) * 6 {
            return Err(Error::shape("ins", format!("{} IMU values for {} intervals of 6 channels", imu.len(), dt.len())));
        }
        let p = self.params;
        let sample = |i: usize, c: usize| Vector3::new(imu[i * 6 + c], imu[i * 6 + c + 1], imu[i * 6 + c + 2]);
        let eye3 = Matrix3::<f64>::identity();
        for (i, &h) in dt.iter().enumerate() {
            let w = (sample(i, 3) + sample(i + 1, 3)) * 0.5 - self.bg;
            let a = (sample(i, 0) + sample(i + 1, 0)) * 0.5 - self.ba;
            let step = so3_exp(&(w * h));
            let rot_mid = self.rot * so3_exp(&(w * (0.5 * h)));
            let acc = rot_mid * a + self.g;
            self.pos = self.pos + self.vel * h + acc * (0.5 * h * h);
            self.vel += acc * h;
            self.rot *= step;
            // error-state transition F = I + A dt (Sola 2017, eq. 269)
            let mut f = Mat15::identity();
            f.fixed_view_mut::<3, 3>(P, V).copy_from(&(eye3 * h));
            f.fixed_view_mut::<3, 3>(V, TH).copy_from(&((-rot_mid) * hat(&a) * h));
            f.fixed_view_mut::<3, 3>(V, BA).copy_from(&((-rot_mid) * h));
            f.fixed_view_mut::<3, 3>(TH, TH).copy_from(&step.transpose());
            f.fixed_view_mut::<3, 3>(TH, BG).copy_from(&((-eye3) * h));
            let mut q = [0.0; STATE_DIM];
            for j in 0..3 {
                q[V + j] = p.accel_noise * p.accel_noise * h;
                q[TH + j] = p.gyro_noise * p.gyro_noise * h;
                q[BG + j] = p.gyro_bias_walk * p.gyro_bias_walk * h;
                q[BA + j] = p.accel_bias_walk * p.accel_bias_walk * h;
            }
            self.cov = f * self.cov * f.transpose();
            for (j, qj) in q.iter().enumerate() {
                self.cov[(j, j)] += qj;
            }
        }
        Ok(())
    }

    /// One Kalman update, Joseph form. false: the innovation covariance is singular (the
    /// state is left as it was; python's solve raises LinAlgError there).
    pub fn update<const M: usize>(
        &mut self,
        h: &SMatrix<f64, M, STATE_DIM>,
        residual: &SVector<f64, M>,
        noise: &SMatrix<f64, M, M>,
    ) -> bool
    where
        Const<M>: DimMin<Const<M>, Output = Const<M>>,
    {
        let ph = self.cov * h.transpose();
        let s = h * ph + noise;
        let Some(solved) = s.lu().solve(&ph.transpose()) else {
            return false;
        };
        let gain = solved.transpose();
        let dx = gain * residual;
        let ikh = Mat15::identity() - gain * h;
        self.cov = ikh * self.cov * ikh.transpose() + gain * noise * gain.transpose();
        self.pos += dx.fixed_rows::<3>(P);
        self.vel += dx.fixed_rows::<3>(V);
        self.rot *= so3_exp(&dx.fixed_rows::<3>(TH).into_owned());
        self.bg += dx.fixed_rows::<3>(BG);
        self.ba += dx.fixed_rows::<3>(BA);
        true
    }

    /// Non-holonomic constraint: no vertical velocity in the vehicle frame, and a lateral one
    /// only from the yaw rate (the gyro's z, bias removed) about the rear axle, nhc_lever_m
    /// behind the camera. false: a singular solve.
    pub fn constrain(&mut self, yaw_rate_measured: f64) -> bool {
        let v_body = self.rot.transpose() * self.vel;
        let yaw_rate = yaw_rate_measured - self.bg[2];
        let mut h = SMatrix::<f64, 2, STATE_DIM>::zeros();
        h.fixed_view_mut::<2, 3>(0, V).copy_from(&(self.nhc_rows * self.rot.transpose()));
        h.fixed_view_mut::<2, 3>(0, TH).copy_from(&(self.nhc_rows * hat(&v_body)));
        let expected = Vector2::new(yaw_rate * self.params.nhc_lever_m, 0.0);
        let residual = expected - self.nhc_rows * v_body;
        let noise = self.nhc_cov;
        self.update(&h, &residual, &noise)
    }

    /// A GNSS position fix with its (3, 3) covariance. false: a singular solve.
    pub fn fix(&mut self, position: &Vector3<f64>, cov: &Matrix3<f64>) -> bool {
        let mut h = SMatrix::<f64, 3, STATE_DIM>::zeros();
        h.fixed_view_mut::<3, 3>(0, P).copy_from(&Matrix3::identity());
        self.update(&h, &(position - self.pos), cov)
    }

    /// R_N_cam = R_N_IMU C^T.
    pub fn camera_rotation(&self) -> Matrix3<f64> {
        self.rot * self.c.transpose()
    }
}

/// Causal camera-frame steps of a stream from its own GNSS/INS filter (python
/// `dap.ins.EskfFrame`; the module doc above).
#[derive(Clone, Debug)]
pub struct EskfFrame {
    gnss: GnssFrame,
    smoother: FixSmoother,
    params: EskfParams,
    c: Matrix3<f64>,
    filter: Option<Box<Eskf>>,
    first_fix: Option<Vector3<f64>>,
    pairs: usize,
    restarts: u64,
    step_log_var: f64,
}

impl Default for EskfFrame {
    fn default() -> Self {
        Self::new(Matrix3::identity())
    }
}

impl EskfFrame {
    /// A stream started at `start_rotation` (world from camera 0), the TUNED parameters and
    /// R_CAM_IMU.
    pub fn new(start_rotation: Matrix3<f64>) -> Self {
        Self::with_params(start_rotation, TUNED, r_cam_imu())
    }

    pub fn with_params(start_rotation: Matrix3<f64>, params: EskfParams, rot_cam_imu: Matrix3<f64>) -> Self {
        Self { gnss: GnssFrame::new(start_rotation), smoother: FixSmoother::default(), step_log_var: NO_FIX_STEP_LOG_VAR, params, c: rot_cam_imu, filter: None, first_fix: None, pairs: 0, restarts: 0 }
    }

    /// How often the filter was lost and started again.
    pub fn restarts(&self) -> u64 {
        self.restarts
    }

    /// The log-variance (m^2) the frame states for the step it gave last (python
    /// `EskfFrame.step_log_var`): the pair interval squared times the trace of the velocity
    /// covariance of the running ESKF, or of the smoother before the start;
    /// [`NO_FIX_STEP_LOG_VAR`] before the smoother has a fix or where the value is not a
    /// finite positive variance.
    pub fn step_log_var(&self) -> f64 {
        self.step_log_var
    }

    fn state_step_log_var(&self, pair_dt: f64) -> f64 {
        let trace = match self.filter.as_deref() {
            Some(f) => f.cov[(V, V)] + f.cov[(V + 1, V + 1)] + f.cov[(V + 2, V + 2)],
            None => match self.smoother.velocity_cov_trace() {
                Some(t) => t,
                None => return NO_FIX_STEP_LOG_VAR,
            },
        };
        let var = trace * pair_dt * pair_dt;
        if var.is_finite() && var > 0.0 { var.ln() } else { NO_FIX_STEP_LOG_VAR }
    }

    /// Whether the filter runs (false: the steps are GnssFrame's).
    pub fn running(&self) -> bool {
        self.filter.is_some()
    }

    /// The running filter's state.
    pub fn filter(&self) -> Option<&Eskf> {
        self.filter.as_deref()
    }

    /// (3, 3) ENU covariance of a fix from its stated (horizontal per axis, vertical)
    /// variances (m^2; NavSatFix position_covariance[0] and [8]) times the tuned factors
    /// squared, or the tuned sigmas squared when it states none (None or non-finite).
    pub fn fix_covariance(&self, stated: Option<[f64; 2]>) -> Matrix3<f64> {
        let p = &self.params;
        let (h2, v2) = match stated {
            // not positive (or not finite) states nothing usable: the tuned sigmas (python: the same)
            Some([h, v]) if h.is_finite() && v.is_finite() && h > 0.0 && v > 0.0 => {
                (h * (p.gnss_stated_scale_h * p.gnss_stated_scale_h), v * (p.gnss_stated_scale_v * p.gnss_stated_scale_v))
            }
            _ => (p.gnss_sigma_h * p.gnss_sigma_h, p.gnss_sigma_v * p.gnss_sigma_v),
        };
        Matrix3::from_diagonal(&Vector3::new(h2, h2, v2))
    }

    /// Pair k: its prior rotation (camera k -> k+1), ENU step and whether both frames have a
    /// fix (GnssFrame's inputs), its IMU window (imu_per_frame + 1 samples of 6 channels,
    /// row-major), its length (s), and frame k+1's fix (ENU; None or non-finite in an
    /// outage) with its stated variances -> its camera-frame step. Err only for an IMU
    /// window that is not >= 2 samples of 6 channels (nothing has stepped then).
    #[allow(clippy::too_many_arguments)]
    pub fn step(
        &mut self,
        relative_rotation: &Matrix3<f64>,
        enu_step: [f64; 3],
        valid: bool,
        imu: &[f64],
        pair_dt: f64,
        fix: Option<[f64; 3]>,
        stated: Option<[f64; 2]>,
    ) -> Result<[f64; 3]> {
        if imu.len() < 12 || !imu.len().is_multiple_of(6) {
            return Err(Error::shape("ins", format!("an IMU window needs >= 2 samples of 6 channels, got {} values", imu.len())));
        }
        let fix = fix.filter(|f| f.iter().all(|x| x.is_finite())).map(Vector3::from);
        let smoothed = self.smoother.step(fix.as_ref(), &self.fix_covariance(stated), pair_dt);
        let enu_step = match smoothed {
            Some(d) if valid => d,
            _ => enu_step,
        };
        // GnssFrame runs all along, on the smoothed steps: it holds the orientation and
        // heading a (re)start needs, and its steps are the pair's until the filter runs
        let held = self.gnss.step_f64(relative_rotation, enu_step, valid);
        let out = if self.filter.is_some() {
            self.running_pair(held, imu, pair_dt, fix.as_ref(), stated)
        } else {
            self.waiting_pair(held, fix, stated, pair_dt)
        };
        self.step_log_var = self.state_step_log_var(pair_dt);
        Ok(out)
    }

    /// A pair of the running filter: its step, or when it is lost GnssFrame's `held` (and
    /// the start conditions count again from zero).
    fn running_pair(&mut self, held: [f64; 3], imu: &[f64], pair_dt: f64, fix: Option<&Vector3<f64>>, stated: Option<[f64; 2]>) -> [f64; 3] {
        if let Some(out) = self.filter_step(imu, pair_dt, fix, stated) {
            return out;
        }
        // lost (a fix far off its prediction, or arithmetic gone non-finite): start again
        self.filter = None;
        self.first_fix = None;
        self.pairs = 0;
        self.restarts += 1;
        held
    }

    /// A pair before the filter runs: GnssFrame's `held` step; the filter starts once the
    /// start rules hold.
    fn waiting_pair(&mut self, held: [f64; 3], fix: Option<Vector3<f64>>, stated: Option<[f64; 2]>, pair_dt: f64) -> [f64; 3] {
        self.pairs += 1;
        if let Some(fix) = fix {
            match self.first_fix {
                None => self.first_fix = Some(fix),
                Some(first) => {
                    let d = fix - first;
                    if self.pairs >= START_MIN_PAIRS && !self.gnss.recent().is_empty() && d[0].hypot(d[1]) >= START_DISTANCE_M {
                        self.start(fix, stated, pair_dt);
                    }
                }
            }
        }
        held
    }

    /// One pair of the running filter -> its camera-frame step, None when it is lost.
    fn filter_step(&mut self, imu: &[f64], pair_dt: f64, fix: Option<&Vector3<f64>>, stated: Option<[f64; 2]>) -> Option<[f64; 3]> {
        let cov = self.fix_covariance(stated);
        let f = self.filter.as_mut()?;
        let (rot_cam, before) = (f.camera_rotation(), f.pos);
        let intervals = imu.len() / 6 - 1;
        let dt = vec![pair_dt / intervals as f64; intervals];
        f.propagate(imu, &dt).ok()?;
        if !f.constrain(imu[imu.len() - 1]) {
            return None;
        }
        if let Some(fix) = fix {
            let d = fix - f.pos;
            if d[0].hypot(d[1]) > LOST_INNOVATION_M {
                return None;
            }
            if !f.fix(fix, &cov) {
                return None;
            }
        }
        let step = rot_cam.transpose() * (f.pos - before);
        let finite = step.iter().all(|x| x.is_finite())
            && f.vel.iter().all(|x| x.is_finite())
            && f.rot.iter().all(|x| x.is_finite())
            && f.cov.iter().all(|x| x.is_finite());
        finite.then_some([step.x, step.y, step.z])
    }

    fn start(&mut self, fix: Vector3<f64>, stated: Option<[f64; 2]>, pair_dt: f64) {
        let g = &self.gnss;
        let rot_cam = g.enu_from_world() * g.rotation(); // R_ENU_cam of the newest frame
        let recent = g.recent();
        let mut total = Vector3::zeros();
        let used = recent.len().min(START_VELOCITY_PAIRS);
        for v in recent.iter().skip(recent.len() - used) {
            total += v; // oldest first, as numpy sums axis 0
        }
        let velocity = rot_cam * (total / used as f64) / pair_dt;
        let sigma_fix = self.fix_covariance(stated)[(0, 0)].sqrt();
        self.filter = Some(Box::new(Eskf::new(
            rot_cam * self.c,
            fix,
            velocity,
            Vector3::from(GRAVITY_ENU),
            self.c,
            self.params,
            sigma_fix,
            START_VELOCITY,
            START_ATTITUDE_DEG,
        )));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 0.1;
    const L: usize = 11;

    /// A vehicle at `speed` m/s on a constant-curvature arc (yaw rate `omega`), heading
    /// `psi0` from east, in the IMU's terms (x forward, y left, z up): per pair the prior
    /// rotation, the ENU positions at both frames and the IMU window.
    struct Drive {
        speed: f64,
        omega: f64,
        psi0: f64,
    }

    impl Drive {
        fn position(&self, t: f64) -> [f64; 3] {
            if self.omega == 0.0 {
                return [self.speed * t * self.psi0.cos(), self.speed * t * self.psi0.sin(), 0.0];
            }
            let r = self.speed / self.omega;
            let psi = self.psi0 + self.omega * t;
            [r * (psi.sin() - self.psi0.sin()), -r * (psi.cos() - self.psi0.cos()), 0.0]
        }

        fn rel(&self) -> Matrix3<f64> {
            let c = r_cam_imu();
            let (s, co) = (self.omega * DT).sin_cos();
            c * Matrix3::new(co, -s, 0.0, s, co, 0.0, 0.0, 0.0, 1.0) * c.transpose()
        }

        fn imu(&self) -> Vec<f64> {
            // f = R^T (a - g): the centripetal acceleration to the left, gravity up
            (0..L).flat_map(|_| [0.0, self.speed * self.omega, 9.81, 0.0, 0.0, self.omega]).collect()
        }

        fn pair(&self, frame: &mut EskfFrame, k: usize, fix_ok: bool) -> [f64; 3] {
            let (a, b) = (self.position(k as f64 * DT), self.position((k + 1) as f64 * DT));
            let step = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let fix = fix_ok.then_some(b);
            frame.step(&self.rel(), if fix_ok { step } else { [0.0; 3] }, fix_ok, &self.imu(), DT, fix, None).expect("step")
        }
    }

    fn running_frame(d: &Drive) -> (EskfFrame, usize) {
        let mut frame = EskfFrame::default();
        let mut k = 0;
        while !frame.running() {
            d.pair(&mut frame, k, true);
            k += 1;
            assert!(k < 1000, "never started");
        }
        (frame, k)
    }

    #[test]
    fn so3_exp_is_a_rotation_and_has_a_small_angle_branch() {
        for phi in [Vector3::new(0.3, -0.2, 0.5), Vector3::new(1e-9, 0.0, -2e-9)] {
            let r = so3_exp(&phi);
            assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-14);
            assert!((r * phi - phi).norm() < 1e-15, "the axis stays");
        }
    }

    #[test]
    fn no_start_before_the_min_pairs_or_the_distance() {
        // 20 m/s: 50 m after 25 pairs, but the filter waits for START_MIN_PAIRS
        let fast = Drive { speed: 20.0, omega: 0.0, psi0: 0.4 };
        let mut frame = EskfFrame::default();
        let mut gnss = GnssFrame::default();
        let mut smoother = FixSmoother::default();
        let cov = frame.fix_covariance(None);
        for k in 0..START_MIN_PAIRS - 1 {
            let step = fast.pair(&mut frame, k, true);
            assert!(!frame.running(), "started at pair {k}");
            let (a, b) = (fast.position(k as f64 * DT), fast.position((k + 1) as f64 * DT));
            let smoothed = smoother.step(Some(&Vector3::from(b)), &cov, DT);
            assert_eq!(smoothed.is_none(), k == 0, "the smoother's first change is on pair 1");
            let held = gnss.step_f64(&fast.rel(), smoothed.unwrap_or([b[0] - a[0], b[1] - a[1], b[2] - a[2]]), true);
            assert_eq!(step, held, "before the start a step is GnssFrame's on the smoothed fixes");
        }
        fast.pair(&mut frame, START_MIN_PAIRS - 1, true);
        assert!(frame.running(), "started at START_MIN_PAIRS");
        // 1 m/s: 100 pairs, 10 m from the first fix, no start
        let slow = Drive { speed: 1.0, omega: 0.0, psi0: 0.0 };
        let mut frame = EskfFrame::default();
        for k in 0..100 {
            slow.pair(&mut frame, k, true);
        }
        assert!(!frame.running());
        // without fixes (an outage from the start) it never starts either
        let mut frame = EskfFrame::default();
        for k in 0..100 {
            fast.pair(&mut frame, k, false);
        }
        assert!(!frame.running());
    }

    #[test]
    fn the_stated_constants_are_python_s() {
        // python: math.log(3.0 * SMOOTHER_START_VELOCITY ** 2 * 0.01), the same double as log 3
        let no_fix = (3.0 * SMOOTHER_START_VELOCITY * SMOOTHER_START_VELOCITY * 0.01f64).ln();
        assert_eq!(NO_FIX_STEP_LOG_VAR.to_bits(), no_fix.to_bits());
        assert_eq!(NO_FIX_STEP_LOG_VAR.to_bits(), 3.0f64.ln().to_bits());
        assert!((window_step_log_var() - (2.0f64 * (2.0 * 0.851 * 0.851 + 2.4 * 2.4)).ln()).abs() < 1e-15);
    }

    #[test]
    fn the_fix_smoother_follows_coasts_restarts_and_survives_hostile_input() {
        let cov = Matrix3::identity() * 0.25;
        let mut s = FixSmoother::default();
        assert_eq!(s.step(None, &cov, DT), None, "no fix yet");
        assert_eq!(s.step(Some(&Vector3::zeros()), &cov, DT), None, "its first fix: no change yet");
        let mut change = None;
        for k in 1..50 {
            change = s.step(Some(&Vector3::new(0.8 * k as f64, 0.0, 0.0)), &cov, DT);
        }
        let c = change.expect("a change");
        assert!((c[0] - 0.8).abs() < 0.05 && c[1].abs() < 0.05, "{c:?}");
        let coast = s.step(None, &cov, DT).expect("an outage predicts on the velocity");
        assert!((coast[0] - 0.8).abs() < 0.05, "{coast:?}");
        assert_eq!(s.step(Some(&Vector3::new(340.0, 0.0, 0.0)), &cov, DT), None, "300 m off: starts again there");
        assert!(s.step(Some(&Vector3::new(340.8, 0.0, 0.0)), &cov, DT).is_some());
        let fix = Vector3::new(341.0, 0.0, 0.0);
        for dt in [f64::NAN, f64::INFINITY, 1e300] {
            assert_eq!(s.step(Some(&fix), &cov, dt), None, "{dt}");
            s.step(Some(&fix), &cov, DT);
            let after = s.step(Some(&fix), &cov, DT).expect("going on");
            assert!(after.iter().all(|x| x.abs() < 1.0), "{dt}: {after:?}");
        }
        assert_eq!(s.step(Some(&Vector3::new(1e300, 0.0, 0.0)), &cov, DT), None);
        if let Some(c) = s.step(Some(&Vector3::new(1e300, 0.0, 0.0)), &cov, DT) {
            assert!(c.iter().all(|x| x.is_finite()));
        }
    }

    #[test]
    fn a_running_filter_tracks_an_arc_and_dead_reckons_an_outage() {
        let d = Drive { speed: 8.0, omega: 0.05, psi0: 1.0 };
        let (mut frame, mut k) = running_frame(&d);
        // 8 m/s: the fix of frame 64 (pair 63) is the first 50 m from frame 1's (the chord of
        // the 50.4 m arc)
        assert_eq!(k, 64);
        // the camera-frame steps of the true motion: 0.8 m forward (z), turning
        for _ in 0..100 {
            let s = d.pair(&mut frame, k, true);
            k += 1;
            assert!(s[0].abs() < 0.1 && (s[2] - 0.8).abs() < 0.05, "pair {k}: {s:?}");
        }
        // a 10 s outage: dead reckoning keeps the speed
        for _ in 0..100 {
            let s = d.pair(&mut frame, k, false);
            k += 1;
            assert!((s[2] - 0.8).abs() < 0.05, "outage pair {k}: {s:?}");
        }
        assert!(frame.running() && frame.restarts() == 0);
    }

    #[test]
    fn a_lost_filter_restarts_from_gnss_frame() {
        let d = Drive { speed: 8.0, omega: 0.0, psi0: 0.0 };
        let (mut frame, k) = running_frame(&d);
        // a fix 100 m off its prediction: lost, the step is GnssFrame's, and the start
        // conditions count again from zero
        let (a, b) = (d.position(k as f64 * DT), d.position((k + 1) as f64 * DT));
        let off = [b[0] + 100.0, b[1], b[2]];
        let mut twin = frame.gnss.clone();
        let held = twin.step_f64(&d.rel(), [off[0] - a[0], off[1] - a[1], 0.0], true);
        let s = frame.step(&d.rel(), [off[0] - a[0], off[1] - a[1], 0.0], true, &d.imu(), DT, Some(off), None).expect("step");
        assert_eq!(s, held);
        assert!(!frame.running() && frame.restarts() == 1);
        let mut j = k + 1;
        while !frame.running() {
            d.pair(&mut frame, j, true);
            j += 1;
        }
        assert!(j - (k + 1) >= START_MIN_PAIRS, "restarted after {} pairs", j - k - 1);
    }

    #[test]
    fn non_finite_imu_or_fixes_do_not_panic_and_restart() {
        let d = Drive { speed: 8.0, omega: 0.02, psi0: 0.0 };
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e300] {
            let (mut frame, k) = running_frame(&d);
            let mut imu = d.imu();
            imu[5 * 6 + 5] = bad;
            let (a, b) = (d.position(k as f64 * DT), d.position((k + 1) as f64 * DT));
            let s = frame.step(&d.rel(), [b[0] - a[0], b[1] - a[1], 0.0], true, &imu, DT, Some(b), None).expect("step");
            assert!(s.iter().all(|x| x.is_finite()), "{bad}: {s:?}");
            assert_eq!(frame.restarts(), 1, "{bad}");
            assert!(!frame.running());
        }
        // a non-finite fix is an outage; a non-finite stated variance the tuned sigma
        let (mut frame, k) = running_frame(&d);
        let (a, b) = (d.position(k as f64 * DT), d.position((k + 1) as f64 * DT));
        let step = [b[0] - a[0], b[1] - a[1], 0.0];
        frame.step(&d.rel(), step, true, &d.imu(), DT, Some([f64::NAN, 0.0, 0.0]), Some([f64::INFINITY, 1.0])).expect("step");
        assert!(frame.running() && frame.restarts() == 0);
        for unusable in [[f64::NAN, 1.0], [0.0, 1.0], [0.25, -1.0]] {
            let tuned = frame.fix_covariance(Some(unusable));
            assert_eq!(tuned[(0, 0)], TUNED.gnss_sigma_h * TUNED.gnss_sigma_h);
            assert_eq!(tuned[(2, 2)], TUNED.gnss_sigma_v * TUNED.gnss_sigma_v);
        }
        assert_eq!(frame.fix_covariance(Some([0.25, 1.0]))[(2, 2)], 2.06 * 2.06);
        // a window that is not samples of 6 channels is an error, before anything steps
        assert!(frame.step(&d.rel(), step, true, &[0.0; 7], DT, None, None).is_err());
        assert!(frame.step(&d.rel(), step, true, &[0.0; 6], DT, None, None).is_err());
    }

    #[test]
    fn a_singular_update_is_refused() {
        let mut f = Eskf::new(
            Matrix3::identity(),
            Vector3::zeros(),
            Vector3::zeros(),
            Vector3::from(GRAVITY_ENU),
            r_cam_imu(),
            TUNED,
            0.0,
            1.0,
            1.0,
        );
        // no position uncertainty and a noiseless fix: S = 0
        assert!(!f.fix(&Vector3::new(1.0, 2.0, 3.0), &Matrix3::zeros()));
        assert_eq!(f.pos, Vector3::zeros());
        assert!(f.fix(&Vector3::new(1.0, 2.0, 3.0), &Matrix3::identity()));
    }

    #[test]
    fn camera_step_source_names() {
        assert_eq!(CameraStepSource::parse("gnss").unwrap(), CameraStepSource::Gnss);
        assert_eq!(CameraStepSource::parse("eskf").unwrap().as_str(), "eskf");
        let e = CameraStepSource::parse("ins").unwrap_err().to_string();
        assert!(e.contains("prior.camera_step") && e.contains("'ins'"), "{e}");
    }
}
