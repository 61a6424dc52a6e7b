//! Pointwise activations and the numerically stable softmax.

use crate::tensor::Tensor;

/// The slope DAP-Pose uses everywhere (FlowNetS / inertial encoder), as in `nn.LeakyReLU(0.1)`.
pub const LEAKY_SLOPE: f32 = 0.1;

/// An activation that conv/linear layers can fuse into their output pass.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Activation {
    Identity,
    Relu,
    LeakyRelu(f32),
}

impl Activation {
    #[inline(always)]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Activation::Identity => x,
            Activation::Relu => x.max(0.0),
            // `x * slope` only for negatives, exactly as torch (NaN passes through).
            Activation::LeakyRelu(s) => if x < 0.0 { x * s } else { x },
        }
    }

    /// Applies in place; the match is hoisted out of the loop so each arm vectorises.
    pub fn apply_slice(self, xs: &mut [f32]) {
        match self {
            Activation::Identity => {}
            Activation::Relu => xs.iter_mut().for_each(|x| *x = x.max(0.0)),
            Activation::LeakyRelu(s) => xs.iter_mut().for_each(|x| {
                if *x < 0.0 {
                    *x *= s
                }
            }),
        }
    }
}

pub fn relu(x: &Tensor) -> Tensor {
    x.map(|v| v.max(0.0))
}

pub fn leaky_relu(x: &Tensor, slope: f32) -> Tensor {
    x.map(|v| if v < 0.0 { v * slope } else { v })
}

/// Stable softmax of one row in place: subtract the max, exponentiate, normalise.
///
/// `-inf` entries (masked) get probability 0. A row that is entirely `-inf` becomes all
/// zeros (torch would give NaN); attention uses that to make a fully masked query attend
/// to nothing instead of poisoning the output.
pub fn softmax_in_place(row: &mut [f32]) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if max == f32::NEG_INFINITY {
        row.fill(0.0);
        return;
    }
    let mut sum = 0.0f32;
    for v in row.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    let inv = 1.0 / sum;
    row.iter_mut().for_each(|v| *v *= inv);
}

/// Softmax over the last dimension.
pub fn softmax_last(x: &Tensor) -> Tensor {
    let mut out = x.clone();
    let d = x.last_dim().max(1);
    out.data_mut().chunks_exact_mut(d).for_each(softmax_in_place);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn softmax_is_stable_and_masks() {
        let mut r = [1000.0, 1000.0, f32::NEG_INFINITY];
        softmax_in_place(&mut r);
        assert_eq!(r, [0.5, 0.5, 0.0]);
        let mut all = [f32::NEG_INFINITY; 3];
        softmax_in_place(&mut all);
        assert_eq!(all, [0.0; 3]);
    }

    #[test]
    fn leaky_matches_definition() {
        let x = Tensor::from_slice(&[-2.0, 0.0, 3.0]);
        assert_eq!(leaky_relu(&x, 0.1).data(), &[-0.2, 0.0, 3.0]);
        let mut v = [-2.0, 3.0];
        Activation::LeakyRelu(0.1).apply_slice(&mut v);
        assert_eq!(v, [-0.2, 3.0]);
    }
}
