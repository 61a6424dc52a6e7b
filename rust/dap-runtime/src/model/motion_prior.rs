//! Motion prior: the learning-free pose of every pair, twin of
//! python/dap/model/motion_prior.py (and of `integrate_gyro` / `so3_exp` / `so3_log` in
//! python/dap/geometry.py). No weights. Computed in f64 with the same formulas and the same
//! order of operations as the Python code, then rounded to f32 and added to the decoder's
//! residual.
//!
//! - rotation "gyro": R = C exp(phi_1) ... exp(phi_{L-1}) C^T, phi_i = the midpoint gyro rate
//!   of samples i-1, i times pair_dt / (L - 1), C = the camera-from-IMU rotation; the
//!   selected candidate's rotation vector (or the selection-weighted mean of the candidates').
//! - translation "gnss_speed": s exp(phi / 2) e_z with s = |mean of the valid GNSS steps of
//!   pairs 0..k of the window| (a GNSS row is an outage when its norm is exactly 0).

use nalgebra::{Matrix3, Vector3};

use crate::{Error, Result};

/// Below this |phi| (rad) exp / log use their Taylor series (geometry.SMALL_ANGLE).
pub const SMALL_ANGLE: f64 = 1e-6;

/// p_cam = R_CAM_IMU p_imu: x_cam = -y_imu, y_cam = -z_imu, z_cam = x_imu (geometry.R_CAM_IMU).
pub fn r_cam_imu() -> Matrix3<f64> {
    Matrix3::new(0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0)
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RotationPrior {
    None,
    Gyro,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TranslationPrior {
    None,
    GnssSpeed,
    /// The pair's GNSS step in its first camera frame (input `gnss_cam`, from the stream's
    /// orientation and a causal heading fit: stream/gnss_frame.rs).
    GnssStep,
}

/// prior.residual_form: how the decoder's translation enters the pose (python
/// motion_prior.RESIDUAL_FORMS). `Differenced`: it is a position correction c_k of frame
/// k+1 in camera k's frame, and t_k = prior_k + c_k - Rrel_(k-1)^T c_(k-1), so corrections
/// cancel along the track ([`differenced_translation`]). `DifferencedFixes`: the same only
/// across consecutive pairs that both have a GNSS fix; a pair without one adds the
/// decoder's translation to the held prior step directly and the pair after it takes
/// nothing back.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ResidualForm {
    Direct,
    Differenced,
    DifferencedFixes,
}

impl ResidualForm {
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "direct" => Ok(Self::Direct),
            "differenced" => Ok(Self::Differenced),
            "differenced_fixes" => Ok(Self::DifferencedFixes),
            other => Err(Error::Config(format!(
                "prior.residual_form must be 'direct', 'differenced' or 'differenced_fixes', got '{other}'"
            ))),
        }
    }

    /// The decoder's translation is a position correction a stream carries across windows.
    pub fn is_differenced(self) -> bool {
        matches!(self, Self::Differenced | Self::DifferencedFixes)
    }
}

/// In place on one window's poses (N rows of (rx, ry, rz, tx, ty, tz) = residual + prior)
/// with `correction` the decoder's (scaled) translation per pair: t_k -= Rrel_(k-1)^T
/// c_(k-1), Rrel from row k-1's own Euler angles (python `differenced_translation`, f32
/// there; the rotation here is formed in f64 and the product rounded to f32 once).
/// `fixes` (one per row, "differenced_fixes"): only where rows k-1 and k both have a fix.
pub fn differenced_translation(pose: &mut [f32], correction: &[[f32; 3]], fixes: Option<&[bool]>) {
    let rows = pose.len() / 6;
    // back to front: row k needs row k-1's rotation, which this loop never changes
    for k in (1..rows.min(correction.len())).rev() {
        if let Some(f) = fixes {
            if !(f.get(k).copied().unwrap_or(false) && f.get(k - 1).copied().unwrap_or(false)) {
                continue;
            }
        }
        let prev = &pose[(k - 1) * 6..(k - 1) * 6 + 3];
        let rot = crate::pose::euler_to_rotation(prev[0] as f64, prev[1] as f64, prev[2] as f64);
        let c = Vector3::new(correction[k - 1][0] as f64, correction[k - 1][1] as f64, correction[k - 1][2] as f64);
        let carried = rot.transpose() * c;
        for (i, v) in carried.iter().enumerate() {
            pose[k * 6 + 3 + i] -= *v as f32;
        }
    }
}

impl RotationPrior {
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "none" => Ok(Self::None),
            "gyro" => Ok(Self::Gyro),
            other => Err(Error::Config(format!("prior.rotation must be 'none' or 'gyro', got '{other}'"))),
        }
    }
}

impl TranslationPrior {
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "none" => Ok(Self::None),
            "gnss_speed" => Ok(Self::GnssSpeed),
            "gnss_step" => Ok(Self::GnssStep),
            other => Err(Error::Config(format!(
                "prior.translation must be 'none', 'gnss_speed' or 'gnss_step', got '{other}'"
            ))),
        }
    }
}

/// Skew-symmetric matrix of phi (K with K v = phi x v); model::ins's filter uses it too.
pub fn hat(phi: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -phi.z, phi.y, phi.z, 0.0, -phi.x, -phi.y, phi.x, 0.0)
}

/// Rodrigues: I + a K + b K^2 (a = sin t / t, b = (1 - cos t) / t^2; Taylor below SMALL_ANGLE).
pub fn so3_exp(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = phi.x * phi.x + phi.y * phi.y + phi.z * phi.z;
    let theta = theta2.sqrt();
    let (a, b) = if theta < SMALL_ANGLE {
        (1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0)
    } else {
        (theta.sin() / theta, (1.0 - theta.cos()) / (theta * theta))
    };
    let k = hat(phi);
    Matrix3::identity() + k * a + (k * k) * b
}

/// Rotation vector of a rotation matrix (angles below pi), python's `rotation_log`:
/// theta = atan2(|vee| / 2, (trace - 1) / 2) with the atan2 in f32 (ONNX Runtime has no
/// double Atan, so the exported graph and PyTorch both take this step in f32).
pub fn so3_log(r: &Matrix3<f64>) -> Vector3<f64> {
    let vee = Vector3::new(r[(2, 1)] - r[(1, 2)], r[(0, 2)] - r[(2, 0)], r[(1, 0)] - r[(0, 1)]);
    let sin = 0.5 * vee.norm();
    let cos = 0.5 * (r[(0, 0)] + r[(1, 1)] + r[(2, 2)] - 1.0);
    let theta = (sin as f32).atan2(cos as f32) as f64;
    let scale = if theta < SMALL_ANGLE { 0.5 + theta * theta / 12.0 } else { theta / (2.0 * sin) };
    vee * scale
}

/// Euler angles (rx, ry, rz) of a rotation, in f32 like python's
/// `matrix_to_euler(R.to(float32))` (pose::rotation_to_euler's formulas).
pub fn euler_f32(r: &Matrix3<f64>) -> [f32; 3] {
    let m = |i: usize, j: usize| r[(i, j)] as f32;
    let rx = m(2, 1).atan2(m(2, 2));
    let ry = (-m(2, 0)).atan2((m(0, 0) * m(0, 0) + m(1, 0) * m(1, 0)).sqrt());
    let rz = m(1, 0).atan2(m(0, 0));
    [rx, ry, rz]
}

/// Camera-frame rotation of one IMU window (`window`: L samples x 6 channels, row-major)
/// spanning one frame interval of `pair_dt` seconds.
pub fn integrate_gyro(window: &[f32], pair_dt: f32, rot_cam_imu: &Matrix3<f64>) -> Result<Matrix3<f64>> {
    if window.len() < 12 || !window.len().is_multiple_of(6) {
        return Err(Error::shape("motion_prior", format!("an IMU window needs >= 2 samples of 6 channels, got {} values", window.len())));
    }
    let samples = window.len() / 6;
    let intervals = (samples - 1) as f64;
    let dt = pair_dt as f64 / intervals;
    let rate = |i: usize, c: usize| window[i * 6 + 3 + c] as f64;
    let mut rot = Matrix3::identity();
    for i in 0..samples - 1 {
        let omega = Vector3::new(
            0.5 * (rate(i, 0) + rate(i + 1, 0)),
            0.5 * (rate(i, 1) + rate(i + 1, 1)),
            0.5 * (rate(i, 2) + rate(i + 1, 2)),
        );
        let step = so3_exp(&(omega * dt));
        rot = if i == 0 { step } else { rot * step };
    }
    Ok(rot_cam_imu * rot * rot_cam_imu.transpose())
}

/// Rotation vectors of every candidate of one pair: `candidates` is J windows of L x 6.
pub fn candidate_rotvecs(candidates: &[f32], num_candidates: usize, pair_dt: f32) -> Result<Vec<Vector3<f64>>> {
    if num_candidates == 0 || !candidates.len().is_multiple_of(num_candidates) {
        return Err(Error::shape("motion_prior", format!(
            "{} IMU values do not split into {num_candidates} candidate windows",
            candidates.len()
        )));
    }
    let per = candidates.len() / num_candidates;
    let c = r_cam_imu();
    candidates.chunks_exact(per).map(|w| integrate_gyro(w, pair_dt, &c).map(|r| so3_log(&r))).collect()
}

/// Causal mean GNSS step length of every pair of a window: `gnss` rows (dx, dy, dz, norm).
pub fn gnss_speeds(gnss: &[[f32; 4]]) -> Vec<f64> {
    let mut total = Vector3::zeros();
    let mut count = 0.0f64;
    gnss.iter()
        .map(|row| {
            if row[3] > 0.0 {
                total += Vector3::new(row[0] as f64, row[1] as f64, row[2] as f64);
                count += 1.0;
            }
            (total / count.max(1.0)).norm()
        })
        .collect()
}

/// The prior settings of a model (config section "prior").
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MotionPrior {
    pub rotation: RotationPrior,
    pub translation: TranslationPrior,
}

impl MotionPrior {
    pub const NONE: MotionPrior = MotionPrior { rotation: RotationPrior::None, translation: TranslationPrior::None };

    pub fn enabled(&self) -> bool {
        self.rotation != RotationPrior::None || self.translation != TranslationPrior::None
    }

    /// The selected rotation vector of a pair: the candidate `weights` (one-hot in hard
    /// mode) applied to the candidates' rotation vectors, or the single candidate.
    pub fn selected_rotvec(rotvecs: &[Vector3<f64>], weights: Option<&[f64]>) -> Result<Vector3<f64>> {
        match weights {
            None => rotvecs
                .first()
                .copied()
                .ok_or_else(|| Error::shape("motion_prior", "no IMU candidate for the rotation prior")),
            Some(w) => {
                if w.len() != rotvecs.len() {
                    return Err(Error::shape("motion_prior", format!("{} weights for {} candidates", w.len(), rotvecs.len())));
                }
                Ok(rotvecs.iter().zip(w).filter(|(_, &p)| p > 0.0).fold(Vector3::zeros(), |acc, (r, &p)| acc + r * p))
            }
        }
    }

    /// Prior pose (rx, ry, rz, tx, ty, tz) of one pair from its selected rotation vector
    /// (ignored unless the rotation prior is on), its causal GNSS speed and its camera-frame
    /// GNSS step (the one the translation prior uses).
    pub fn pose(&self, rotvec: Vector3<f64>, speed: f64, gnss_cam: [f32; 3]) -> [f32; 6] {
        let phi = if self.rotation == RotationPrior::Gyro { rotvec } else { Vector3::zeros() };
        let euler = if self.rotation == RotationPrior::Gyro { euler_f32(&so3_exp(&phi)) } else { [0.0; 3] };
        let trans = match self.translation {
            TranslationPrior::GnssSpeed => so3_exp(&(phi * 0.5)) * Vector3::new(0.0, 0.0, 1.0) * speed,
            TranslationPrior::GnssStep => Vector3::new(gnss_cam[0] as f64, gnss_cam[1] as f64, gnss_cam[2] as f64),
            TranslationPrior::None => Vector3::zeros(),
        };
        [euler[0], euler[1], euler[2], trans.x as f32, trans.y as f32, trans.z as f32]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_log_round_trip_and_orthonormal() {
        for phi in [Vector3::new(0.3, -0.2, 0.1), Vector3::new(1e-9, 0.0, -2e-9), Vector3::new(0.0, 0.0, 3.0)] {
            let r = so3_exp(&phi);
            assert!((r * r.transpose() - Matrix3::identity()).abs().max() < 1e-14);
            // the angle goes through an f32 atan2: relative 1e-7
            assert!((so3_log(&r) - phi).abs().max() < 1e-7 * phi.norm().max(1e-9), "{phi:?}");
        }
    }

    #[test]
    fn constant_yaw_rate_integrates_to_rate_times_interval() {
        // 0.2 rad/s about the IMU z (up) axis for 0.1 s: the camera turns -0.02 rad about its y.
        let window: Vec<f32> = (0..11).flat_map(|_| [0.0, 0.0, 9.81, 0.0, 0.0, 0.2]).collect();
        let rot = integrate_gyro(&window, 0.1, &r_cam_imu()).unwrap();
        let phi = so3_log(&rot);
        assert!((phi.y + 0.02).abs() < 1e-8 && phi.x.abs() < 1e-12 && phi.z.abs() < 1e-12, "{phi:?}");
    }

    #[test]
    fn gnss_speed_is_the_causal_mean_of_valid_steps() {
        let rows = [[1.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0], [3.0, 0.0, 0.0, 3.0]];
        let s = gnss_speeds(&rows);
        assert_eq!(s, vec![1.0, 1.0, 2.0]);
    }

    #[test]
    fn bad_shapes_are_errors() {
        assert!(integrate_gyro(&[0.0; 6], 0.1, &r_cam_imu()).is_err());
        assert!(candidate_rotvecs(&[0.0; 66], 4, 0.1).is_err());
        assert!(MotionPrior::selected_rotvec(&[Vector3::zeros()], Some(&[0.5, 0.5])).is_err());
        assert!(MotionPrior::selected_rotvec(&[], None).is_err());
    }
}
