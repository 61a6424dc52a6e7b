//! Containment of a non-finite model output, below both the engine (which composes the
//! last finite step instead and warns) and `plausibility::Guarded` (which does the same for
//! engines it wraps): the step rule and the warning text naming the window's input.

/// A stream stamp in the warnings' form, "12.345 s".
pub(crate) fn secs(stamp_ns: i64) -> String {
    format!("{:.3} s", stamp_ns as f64 * 1e-9)
}

/// The step to compose for a relative pose: itself when finite (it becomes `last`), else the
/// last finite step (zero motion before any) and `false`.
pub fn contain_step(relative: &[f32; 6], last: &mut Option<[f32; 6]>) -> ([f32; 6], bool) {
    if relative.iter().all(|v| v.is_finite()) {
        *last = Some(*relative);
        (*relative, true)
    } else {
        (last.unwrap_or([0.0; 6]), false)
    }
}

/// What a window of input held, for the report of a non-finite pose.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct WindowInput {
    /// IMU samples the window read, and the largest |gyro| / |accel| axis value among them
    /// (with the stamp of the gyro's, ns; None when the samples' stamps are not known).
    pub imu_samples: usize,
    pub max_gyro: f64,
    pub max_gyro_stamp_ns: Option<i64>,
    pub max_accel: f64,
    /// GNSS fixes in the window (pairs with a fix when `pairs` is set).
    pub gnss: usize,
    /// Set when the numbers come from the window's cached pairs (their candidate IMU
    /// windows), not from the samples themselves: how many pairs.
    pub pairs: Option<usize>,
    /// Stream time the window spans (ns).
    pub span_ns: Option<(i64, i64)>,
}

impl WindowInput {
    /// From the raw IMU windows the pairs cached ((J', L, 6) f32 each: ax ay az wx wy wz)
    /// and the pairs' GNSS flags: what the engine can say about a window.
    pub fn of_pairs<'a>(imu_windows: impl IntoIterator<Item = &'a [f32]>, gnss_valid: impl IntoIterator<Item = bool>) -> Self {
        let mut w = WindowInput { pairs: Some(0), ..Default::default() };
        for window in imu_windows {
            w.pairs = w.pairs.map(|n| n + 1);
            for v in window.chunks_exact(6) {
                w.imu_samples += 1;
                let g = v[3..].iter().fold(0.0f64, |a, x| a.max((*x as f64).abs()));
                let a = v[..3].iter().fold(0.0f64, |a, x| a.max((*x as f64).abs()));
                if g > w.max_gyro || !g.is_finite() {
                    w.max_gyro = g;
                }
                w.max_accel = if a.is_finite() { w.max_accel.max(a) } else { a };
            }
        }
        w.gnss = gnss_valid.into_iter().filter(|v| *v).count();
        w
    }
}

/// The `non_finite_pose` warning text: frame `frame` at `stamp_ns` came out `relative`
/// (some component NaN or infinite), the pose holds the last finite step (`had_finite`) or
/// zero motion, and what its window's input was (`window_start`: its first pair).
pub fn non_finite_message(frame: usize, stamp_ns: i64, relative: &[f32; 6], had_finite: bool, window_start: usize, input: &WindowInput) -> String {
    let what: Vec<&str> =
        ["rx", "ry", "rz", "tx", "ty", "tz"].iter().zip(relative).filter(|(_, v)| !v.is_finite()).map(|(n, _)| *n).collect();
    let finite_input = input.max_gyro.is_finite() && input.max_accel.is_finite();
    let imu = if input.imu_samples == 0 {
        "no IMU samples".to_string()
    } else {
        let at = input.max_gyro_stamp_ns.map(|t| format!(" (at {})", secs(t))).unwrap_or_default();
        let what = match input.pairs {
            Some(n) => format!("the IMU windows of its {n} pairs"),
            None => format!("{} IMU samples", input.imu_samples),
        };
        format!("{what}, |gyro| up to {:.3} rad/s{at}, |accel| up to {:.2} m/s^2", input.max_gyro, input.max_accel)
    };
    let gnss = match input.pairs {
        Some(_) => format!("{} pairs with a GNSS fix", input.gnss),
        None => format!("{} GNSS fixes", input.gnss),
    };
    let span = input.span_ns.map(|(a, b)| format!(", {} .. {}", secs(a), secs(b))).unwrap_or_default();
    let held = if had_finite { "the last finite step" } else { "zero motion (no finite step yet)" };
    let verdict = if finite_input {
        "was finite and within the plausibility limits: "
    } else {
        "held non-finite values: "
    };
    let tail = if finite_input { "; the model's arithmetic overflowed on it" } else { "" };
    format!(
        "frame {frame} at {}: the model's output is NaN or infinite ({}); the pose holds {held}. The input of its window \
         (frames {window_start}..{frame}{span}) {verdict}{imu}, {gnss}{tail}",
        secs(stamp_ns),
        what.join(" "),
    )
}
