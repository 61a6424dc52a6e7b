//! `GnssFrame`: causal camera-frame GNSS steps of a stream, twin of python's
//! `dap.geometry.GnssFrame` (the input of the "gnss_step" translation prior).
//!
//! Pair k's ENU step d_k in camera k's frame is c_k = R_k^T A^T d_k: R_k is the
//! world-from-camera-k orientation composed from the pairs' prior rotations since the
//! stream's start (world = camera 0, taken as level), A = Rz(psi) WORLD_TO_ENU_LEVEL, and the
//! heading psi is the causal least-squares angle turning the camera's forward axes (each
//! weighted by its step's length) onto the GNSS steps so far. A pair without a fix holds the
//! mean camera-frame step of the last GNSS_HOLD_PAIRS pairs with a fix (zero before the
//! first fix; python's docstring says why). f64 throughout, the same steps and summation
//! order as python.

use std::collections::VecDeque;

use nalgebra::{Matrix3, Vector3};

/// Pairs with a fix whose mean camera-frame step an outage holds (python GNSS_HOLD_PAIRS).
pub const GNSS_HOLD_PAIRS: usize = 30;

/// World (camera 0: x right, y down, z forward) -> level ENU: east = x, north = z, up = -y.
pub fn world_to_enu_level() -> Matrix3<f64> {
    Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, -1.0, 0.0)
}

#[derive(Clone, Debug)]
pub struct GnssFrame {
    rotation: Matrix3<f64>,
    cross: f64,
    dot: f64,
    last: Vector3<f64>,
    recent: VecDeque<Vector3<f64>>,
}

impl Default for GnssFrame {
    fn default() -> Self {
        Self::new(Matrix3::identity())
    }
}

impl GnssFrame {
    pub fn new(start_rotation: Matrix3<f64>) -> Self {
        Self { rotation: start_rotation, cross: 0.0, dot: 0.0, last: Vector3::zeros(), recent: VecDeque::new() }
    }

    /// Pair k: its rotation (camera k -> k+1), ENU step and fix flag -> its camera-frame step.
    pub fn step(&mut self, relative_rotation: &Matrix3<f64>, enu_step: [f64; 3], valid: bool) -> [f32; 3] {
        let c = self.step_f64(relative_rotation, enu_step, valid);
        [c[0] as f32, c[1] as f32, c[2] as f32]
    }

    /// [`step`](Self::step) before its f32 rounding (python's float64 step; `EskfFrame`
    /// returns it while its filter has not started).
    pub fn step_f64(&mut self, relative_rotation: &Matrix3<f64>, enu_step: [f64; 3], valid: bool) -> [f64; 3] {
        if valid {
            let d = Vector3::new(enu_step[0], enu_step[1], enu_step[2]);
            let forward = world_to_enu_level() * self.rotation.column(2) * d.dot(&d).sqrt();
            self.cross += forward[0] * d[1] - forward[1] * d[0];
            self.dot += forward[0] * d[0] + forward[1] * d[1];
            let step = self.rotation.transpose() * (self.enu_from_world().transpose() * d);
            if self.recent.len() == GNSS_HOLD_PAIRS {
                self.recent.pop_front();
            }
            self.recent.push_back(step);
            let mut total = Vector3::zeros();
            for v in &self.recent {
                total += v; // oldest first, as python sums
            }
            self.last = total / self.recent.len() as f64;
            self.rotation *= relative_rotation;
            return [step.x, step.y, step.z];
        }
        let out = [self.last.x, self.last.y, self.last.z];
        self.rotation *= relative_rotation;
        out
    }

    /// A = Rz(psi) WORLD_TO_ENU_LEVEL with the heading psi fitted so far (python computes it
    /// from `cross` and `dot` the same way in GnssFrame.step and EskfFrame._start).
    pub fn enu_from_world(&self) -> Matrix3<f64> {
        let psi = self.cross.atan2(self.dot);
        let (s, c) = psi.sin_cos();
        Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0) * world_to_enu_level()
    }

    /// R_k: world (camera 0) from the newest frame's camera (every pair so far composed).
    pub fn rotation(&self) -> &Matrix3<f64> {
        &self.rotation
    }

    /// The camera-frame steps of the last GNSS_HOLD_PAIRS pairs with a fix, oldest first.
    pub fn recent(&self) -> &VecDeque<Vector3<f64>> {
        &self.recent
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_straight_drive_at_any_heading_moves_along_the_camera_axis() {
        let psi = 0.5f64;
        let mut f = GnssFrame::default();
        for _ in 0..5 {
            let c = f.step(&Matrix3::identity(), [psi.sin() * 2.0, psi.cos() * 2.0, 0.0], true);
            assert!((c[0].abs() + c[1].abs()) < 1e-6 && (c[2] - 2.0).abs() < 1e-6, "{c:?}");
        }
        // an outage holds the mean step of the fixes before it
        assert_eq!(f.step(&Matrix3::identity(), [0.0; 3], false), [0.0, 0.0, 2.0]);
    }

    #[test]
    fn an_outage_holds_the_mean_of_the_last_hold_pairs_steps() {
        let mut f = GnssFrame::default();
        // 10 old steps of 5 m, then GNSS_HOLD_PAIRS steps alternating 0.5 / 1.5 m (noise)
        for _ in 0..10 {
            f.step(&Matrix3::identity(), [0.0, 5.0, 0.0], true);
        }
        for i in 0..GNSS_HOLD_PAIRS {
            let north = if i % 2 == 0 { 0.5 } else { 1.5 };
            assert!((f.step(&Matrix3::identity(), [0.0, north, 0.0], true)[2] - north as f32).abs() < 1e-6);
        }
        let held = f.step(&Matrix3::identity(), [0.0; 3], false);
        assert!((held[2] - 1.0).abs() < 1e-6 && held[0].abs() < 1e-6, "{held:?}");
    }

    #[test]
    fn no_fix_yet_gives_zero() {
        let mut f = GnssFrame::default();
        assert_eq!(f.step(&Matrix3::identity(), [1.0, 1.0, 0.0], false), [0.0; 3]);
    }
}
