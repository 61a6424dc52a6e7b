//! Reductions used by DTA: cosine similarity and argmax.

use crate::error::{Error, Result};
use crate::tensor::Tensor;

/// `torch.nn.functional.cosine_similarity`'s default eps.
pub const COSINE_EPS: f32 = 1e-8;

/// Cosine similarity with torch's current formula: each norm is clamped separately,
/// `sum((x / max(|x|, eps)) * (y / max(|y|, eps)))` (torch >= 1.12; not the older
/// `x.y / max(|x||y|, eps)`). A zero vector thus has similarity 0 with anything.
/// Sums accumulate in f64, so the result is at least as accurate as torch's.
pub fn cosine_similarity(x: &[f32], y: &[f32], eps: f32) -> Result<f32> {
    if x.len() != y.len() {
        return Err(Error::shape("cosine_similarity", format!("lengths {} and {}", x.len(), y.len())));
    }
    let (mut xy, mut xx, mut yy) = (0.0f64, 0.0f64, 0.0f64);
    for (&a, &b) in x.iter().zip(y) {
        let (a, b) = (a as f64, b as f64);
        xy += a * b;
        xx += a * a;
        yy += b * b;
    }
    let eps = eps as f64;
    Ok((xy / (xx.sqrt().max(eps) * yy.sqrt().max(eps))) as f32)
}

/// Similarity of `target` (D) with every row of `refs` (J, D) -> J values (DTA's
/// `Similarity_j`).
pub fn cosine_similarity_rows(target: &[f32], refs: &Tensor) -> Result<Vec<f32>> {
    if refs.rank() != 2 || refs.last_dim() != target.len() {
        return Err(Error::shape("cosine_similarity_rows", format!("target {} vs refs {:?}", target.len(), refs.shape())));
    }
    refs.rows().map(|r| cosine_similarity(target, r, COSINE_EPS)).collect()
}

/// Index of the largest value; ties go to the lowest index. NaN counts as larger than
/// every number (the first NaN wins), which is what `torch.argmax` does, so a NaN
/// similarity surfaces as a shift instead of being silently skipped. `None` if empty.
pub fn argmax(values: &[f32]) -> Option<usize> {
    first_max(values.iter().copied().enumerate())
}

/// The shared rule of [`argmax`] and [`argmax_masked`]: first maximum, NaN wins.
fn first_max(entries: impl Iterator<Item = (usize, f32)>) -> Option<usize> {
    let mut best: Option<(usize, f32)> = None;
    for (i, v) in entries {
        match best {
            None => best = Some((i, v)),
            Some((_, b)) if b.is_nan() => break,
            Some((_, b)) if v.is_nan() || v > b => best = Some((i, v)),
            _ => {}
        }
    }
    best.map(|(i, _)| i)
}

/// [`argmax`] over the entries where `valid` is true (DTA skips candidates that reach
/// outside the IMU stream). `None` if none is valid or the lengths differ.
pub fn argmax_masked(values: &[f32], valid: &[bool]) -> Option<usize> {
    if values.len() != valid.len() {
        return None;
    }
    first_max(values.iter().copied().enumerate().filter(|&(i, _)| valid[i]))
}

/// [`argmax`] of every row of the (rows, last_dim) view.
pub fn argmax_last(x: &Tensor) -> Result<Vec<usize>> {
    if x.rank() == 0 || x.last_dim() == 0 {
        return Err(Error::shape("argmax", format!("input {:?} has an empty last dimension", x.shape())));
    }
    Ok(x.rows().map(|r| argmax(r).unwrap_or(0)).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn argmax_ties_and_nan() {
        assert_eq!(argmax(&[1.0, 3.0, 3.0, 2.0]), Some(1));
        assert_eq!(argmax(&[1.0, f32::NAN, 5.0, f32::NAN]), Some(1));
        assert_eq!(argmax(&[f32::NEG_INFINITY, f32::NEG_INFINITY]), Some(0));
        assert_eq!(argmax(&[]), None);
        assert_eq!(argmax_masked(&[9.0, 1.0, 2.0, 2.0], &[false, true, true, true]), Some(2));
        assert_eq!(argmax_masked(&[9.0], &[false]), None);
    }

    #[test]
    fn cosine_clamps_each_norm() {
        assert!((cosine_similarity(&[1e-5, 0.0], &[1e-5, 0.0], COSINE_EPS).unwrap() - 1.0).abs() < 1e-6);
        assert_eq!(cosine_similarity(&[0.0, 0.0], &[1.0, 0.0], COSINE_EPS).unwrap(), 0.0);
        assert!((cosine_similarity(&[1.0, 0.0], &[1.0, 1.0], COSINE_EPS).unwrap() - 0.5f32.sqrt()).abs() < 1e-6);
        assert!(cosine_similarity(&[1.0], &[1.0, 2.0], COSINE_EPS).is_err());
    }
}
