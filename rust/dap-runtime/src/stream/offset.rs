//! The running time-offset estimate: a windowed median of the per-frame DTA shifts, and the
//! candidate it selects in `--offset-mode robust`.
//!
//! Per frame each DTA head gives the argmax shift of the newest pair (in IMU samples, 10 ms
//! each at `model::IMU_RATE_HZ`). [`RunningMedian`] keeps the last `window` of them (default 50 frames, 5 s at
//! 10 Hz): the median is robust to single-frame outliers, which the per-frame argmax of an
//! untrained or uncertain head has plenty of. For an even count it is the mean of the two
//! middle values (so it may end in .5).

use super::buffers::Ring;
use crate::model::CandidateShifts;

/// Median of the last `window` values pushed.
#[derive(Clone, Debug)]
pub struct RunningMedian {
    values: Ring<i64>,
    scratch: Vec<i64>,
}

impl RunningMedian {
    pub fn new(window: usize) -> Self {
        Self { values: Ring::new(window.max(1)), scratch: Vec::new() }
    }

    pub fn window(&self) -> usize {
        self.values.cap()
    }

    pub fn len(&self) -> usize {
        self.values.len()
    }

    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// Add a value and return the median of the window.
    pub fn push(&mut self, v: i64) -> f64 {
        self.values.push(v);
        self.median().unwrap_or(v as f64)
    }

    /// The median of the values held (None when empty).
    pub fn median(&mut self) -> Option<f64> {
        if self.values.is_empty() {
            return None;
        }
        self.scratch.clear();
        self.scratch.extend(self.values.iter().copied());
        self.scratch.sort_unstable();
        let n = self.scratch.len();
        Some(if n % 2 == 1 {
            self.scratch[n / 2] as f64
        } else {
            (self.scratch[n / 2 - 1] as f64 + self.scratch[n / 2] as f64) / 2.0
        })
    }
}

/// The candidate index nearest to shift `target` (samples) among the valid ones
/// (`valid[i]` for shift `shifts.shift(i)`); ties go to the smaller shift. When no candidate
/// is valid all count (as DTA treats such a pair).
pub fn nearest_candidate(target: f64, shifts: CandidateShifts, valid: &[bool]) -> usize {
    let any = valid.iter().any(|&v| v);
    let mut best: Option<(f64, usize)> = None;
    for (i, &ok) in valid.iter().enumerate() {
        if any && !ok {
            continue;
        }
        let d = (shifts.shift(i) as f64 - target).abs();
        if best.is_none_or(|(bd, _)| d < bd) {
            best = Some((d, i));
        }
    }
    best.map_or(0, |(_, i)| i)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_window() {
        let mut m = RunningMedian::new(4);
        assert_eq!(m.median(), None);
        assert_eq!(m.push(5), 5.0);
        assert_eq!(m.push(1), 3.0);
        assert_eq!(m.push(9), 5.0);
        assert_eq!(m.push(7), 6.0);
        // window of 4: 1 9 7 -> then 5 drops out
        assert_eq!(m.push(-20), 4.0);
        assert_eq!(m.len(), 4);
        // one outlier does not move a steady estimate
        let mut s = RunningMedian::new(50);
        for i in 0..50 {
            s.push(if i % 10 == 3 { 25 } else { 10 });
        }
        assert_eq!(s.median(), Some(10.0));
    }

    #[test]
    fn nearest() {
        let all = [true; 5];
        let s = CandidateShifts { min: -2, max: 2 };
        assert_eq!(nearest_candidate(0.0, s, &all), 2);
        assert_eq!(nearest_candidate(0.5, s, &all), 2); // tie -> smaller shift
        assert_eq!(nearest_candidate(0.6, s, &all), 3);
        assert_eq!(nearest_candidate(9.0, s, &all), 4);
        assert_eq!(nearest_candidate(1.0, s, &[true, true, true, false, false]), 2);
        assert_eq!(nearest_candidate(1.0, s, &[false; 5]), 3);
    }
}
