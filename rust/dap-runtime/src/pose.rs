//! Pose maths shared with `python/dap/geometry.py`: Euler angles (R = Rz Ry Rx) and
//! composition of relative poses into a trajectory.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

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
