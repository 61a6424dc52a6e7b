//! Pose maths shared with `python/dap/geometry.py`: Euler angles (R = Rz Ry Rx),
//! composition of relative poses into a trajectory, and the first-order propagation of
//! pose covariances along it (`python/dap/uncertainty.py`).

use nalgebra::{Isometry3, Matrix3, Matrix6, Rotation3, Translation3, UnitQuaternion, Vector3};

/// (rx, ry, rz) in radians -> R = Rz(rz) Ry(ry) Rx(rx).
pub fn euler_to_rotation(rx: f64, ry: f64, rz: f64) -> Rotation3<f64> {
    // nalgebra's roll-pitch-yaw is exactly Rz(yaw) Ry(pitch) Rx(roll).
    Rotation3::from_euler_angles(rx, ry, rz)
}

/// Inverse of [`euler_to_rotation`], with the formulas of docs/DESIGN.md section 3.
pub fn rotation_to_euler(r: &Matrix3<f64>) -> [f64; 3] {
    let rx = r[(2, 1)].atan2(r[(2, 2)]);
    let ry = (-r[(2, 0)]).atan2((r[(0, 0)].powi(2) + r[(1, 0)].powi(2)).sqrt());
    let rz = r[(1, 0)].atan2(r[(0, 0)]);
    [rx, ry, rz]
}

/// A relative pose from the decoder's output (rx, ry, rz, tx, ty, tz).
pub fn pose_from_output(out: &[f32; 6]) -> Isometry3<f64> {
    let rot = euler_to_rotation(out[0] as f64, out[1] as f64, out[2] as f64);
    Isometry3::from_parts(
        Translation3::new(out[3] as f64, out[4] as f64, out[5] as f64),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// Compose relative poses T_k = inv(T_world_k) T_world_(k+1) into absolute poses from identity.
pub fn compose(relative: &[Isometry3<f64>]) -> Vec<Isometry3<f64>> {
    let mut out = Vec::with_capacity(relative.len() + 1);
    let mut current = Isometry3::identity();
    out.push(current);
    for rel in relative {
        current *= rel;
        out.push(current);
    }
    out
}

/// The 12 numbers of a KITTI poses line (row-major 3x4).
pub fn kitti_row(pose: &Isometry3<f64>) -> [f64; 12] {
    let m = pose.to_homogeneous();
    let mut row = [0.0; 12];
    for i in 0..3 {
        for j in 0..4 {
            row[i * 4 + j] = m[(i, j)];
        }
    }
    row
}

/// Translation as a vector, for summaries.
pub fn position(pose: &Isometry3<f64>) -> Vector3<f64> {
    pose.translation.vector
}

/// (6, 6) adjoint of a pose in (phi, rho) order: T Exp(xi) T^-1 = Exp(Ad(T) xi)
/// (python `uncertainty.adjoint`).
pub fn adjoint(pose: &Isometry3<f64>) -> Matrix6<f64> {
    let rot = pose.rotation.to_rotation_matrix().into_inner();
    let t = pose.translation.vector;
    let mut out = Matrix6::zeros();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&rot);
    out.fixed_view_mut::<3, 3>(3, 3).copy_from(&rot);
    out.fixed_view_mut::<3, 3>(3, 0).copy_from(&(t.cross_matrix() * rot));
    out
}

/// One step of the covariance propagation (python `uncertainty.propagate`): the absolute
/// pose's error covariance `cov` (right perturbation, (phi, rho) order, in the axes of the
/// frame it belongs to) after appending the relative pose `step` whose own error has the
/// diagonal log-variances `log_var` (decoder order rx ry rz tx ty tz = phi, rho).
pub fn propagate_covariance(cov: &Matrix6<f64>, step: &Isometry3<f64>, log_var: &[f32; 6]) -> Matrix6<f64> {
    let a = adjoint(&step.inverse());
    let mut next = a * cov * a.transpose();
    for (i, v) in log_var.iter().enumerate() {
        next[(i, i)] += (*v as f64).exp();
    }
    next
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rx(a: f64) -> Matrix3<f64> {
        Matrix3::new(1.0, 0.0, 0.0, 0.0, a.cos(), -a.sin(), 0.0, a.sin(), a.cos())
    }
    fn ry(a: f64) -> Matrix3<f64> {
        Matrix3::new(a.cos(), 0.0, a.sin(), 0.0, 1.0, 0.0, -a.sin(), 0.0, a.cos())
    }
    fn rz(a: f64) -> Matrix3<f64> {
        Matrix3::new(a.cos(), -a.sin(), 0.0, a.sin(), a.cos(), 0.0, 0.0, 0.0, 1.0)
    }

    #[test]
    fn euler_matches_design_order_and_round_trips() {
        for &(a, b, c) in &[(0.1, -0.2, 0.3), (-1.2, 0.7, 2.9), (0.0, 1.5, -3.0)] {
            let expected = rz(c) * ry(b) * rx(a);
            let got = euler_to_rotation(a, b, c);
            assert!((got.matrix() - expected).abs().max() < 1e-12);
            let back = rotation_to_euler(got.matrix());
            assert!((back[0] - a).abs() < 1e-9 && (back[1] - b).abs() < 1e-9 && (back[2] - c).abs() < 1e-9);
        }
    }

    #[test]
    fn covariance_moves_a_heading_error_into_lateral_position() {
        // a rotation error about x before a 1 m step along z becomes a y error of the
        // next frame: rho_y = -phi_x (python uncertainty.propagate, hand-derived)
        let mut cov = Matrix6::zeros();
        cov[(0, 0)] = 1e-4;
        let step = Isometry3::translation(0.0, 0.0, 1.0);
        let tiny = [-60.0f32; 6]; // exp(-60): no error of its own
        let next = propagate_covariance(&cov, &step, &tiny);
        assert!((next[(0, 0)] - 1e-4).abs() < 1e-12);
        assert!((next[(4, 4)] - 1e-4).abs() < 1e-12, "{next}");
        assert!((next[(4, 0)] + 1e-4).abs() < 1e-12 && (next[(0, 4)] + 1e-4).abs() < 1e-12);
        // identity steps add the pair variances up
        let mut c = Matrix6::zeros();
        for _ in 0..3 {
            c = propagate_covariance(&c, &Isometry3::identity(), &[0.0; 6]);
        }
        assert!((c - Matrix6::identity() * 3.0).abs().max() < 1e-12);
    }

    #[test]
    fn compose_accumulates_in_order() {
        // Drive 1 m forward (z), turn 90 degrees about y, drive 1 m forward again.
        let step = Isometry3::translation(0.0, 0.0, 1.0);
        let turn = pose_from_output(&[0.0, std::f32::consts::FRAC_PI_2, 0.0, 0.0, 0.0, 0.0]);
        let traj = compose(&[step, turn, step]);
        assert_eq!(traj.len(), 4);
        let end = position(&traj[3]);
        assert!((end - Vector3::new(1.0, 0.0, 1.0)).norm() < 1e-6, "end = {end}");
        let row = kitti_row(&traj[1]);
        assert_eq!(row[11], 1.0);
    }
}
