//! A deliberately small tensor: one contiguous row-major `Vec<f32>` plus its shape.
//!
//! The model is a fixed pipeline of a few dozen ops, so a strided/lazy tensor would buy
//! nothing but complexity: every op reads contiguous input and writes a fresh contiguous
//! output, and the few layout changes (head split, transpose, concat) copy explicitly.

use std::fmt;

use crate::error::{Error, Result};

#[derive(Clone, PartialEq)]
pub struct Tensor {
    data: Vec<f32>,
    shape: Vec<usize>,
}

impl fmt::Debug for Tensor {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // Printing a whole feature map is never what one wants in a test failure.
        let head: Vec<f32> = self.data.iter().take(8).copied().collect();
        write!(f, "Tensor(shape={:?}, data[..8]={:?})", self.shape, head)
    }
}

fn numel_of(shape: &[usize]) -> usize {
    shape.iter().product()
}

impl Tensor {
    /// Wraps `data` with `shape`; errors when the element count does not match.
    pub fn new(data: Vec<f32>, shape: &[usize]) -> Result<Self> {
        if data.len() != numel_of(shape) {
            return Err(Error::shape(
                "Tensor::new",
                format!("{} elements cannot have shape {:?}", data.len(), shape),
            ));
        }
        Ok(Self { data, shape: shape.to_vec() })
    }

    pub fn zeros(shape: &[usize]) -> Self {
        Self { data: vec![0.0; numel_of(shape)], shape: shape.to_vec() }
    }

    pub fn full(shape: &[usize], value: f32) -> Self {
        Self { data: vec![value; numel_of(shape)], shape: shape.to_vec() }
    }

    /// Element `i` (row-major flat index) is `f(i)`.
    pub fn from_fn(shape: &[usize], f: impl FnMut(usize) -> f32) -> Self {
        Self { data: (0..numel_of(shape)).map(f).collect(), shape: shape.to_vec() }
    }

    /// A 1-D tensor.
    pub fn from_slice(data: &[f32]) -> Self {
        Self { data: data.to_vec(), shape: vec![data.len()] }
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }
    pub fn rank(&self) -> usize {
        self.shape.len()
    }
    pub fn numel(&self) -> usize {
        self.data.len()
    }
    /// Size of dimension `d`; negative counts from the end (-1 = last). Errors if out of range.
    pub fn dim(&self, d: isize) -> Result<usize> {
        let r = self.rank() as isize;
        let i = if d < 0 { r + d } else { d };
        if i < 0 || i >= r {
            return Err(Error::shape("Tensor::dim", format!("dim {d} of a rank-{r} tensor")));
        }
        Ok(self.shape[i as usize])
    }
    /// Size of the last dimension (1 for a scalar).
    pub fn last_dim(&self) -> usize {
        self.shape.last().copied().unwrap_or(1)
    }
    pub fn data(&self) -> &[f32] {
        &self.data
    }
    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }
    pub fn into_data(self) -> Vec<f32> {
        self.data
    }

    /// Errors unless the shape is exactly `expected`; used at op entry points.
    pub fn expect_shape(&self, op: &'static str, expected: &[usize]) -> Result<()> {
        if self.shape != expected {
            return Err(Error::shape(op, format!("expected {:?}, got {:?}", expected, self.shape)));
        }
        Ok(())
    }

    /// Errors unless the rank is `rank`; returns the shape for destructuring.
    pub fn expect_rank(&self, op: &'static str, rank: usize) -> Result<&[usize]> {
        if self.rank() != rank {
            return Err(Error::shape(op, format!("expected rank {rank}, got shape {:?}", self.shape)));
        }
        Ok(&self.shape)
    }

    /// Same data, new shape (no copy). One dimension may be `usize::MAX` meaning "infer".
    pub fn reshape(self, shape: &[usize]) -> Result<Self> {
        let shape = self.resolve_shape(shape)?;
        Ok(Self { data: self.data, shape })
    }

    /// As [`Tensor::reshape`] but keeps `self` (copies the data).
    pub fn reshaped(&self, shape: &[usize]) -> Result<Self> {
        let shape = self.resolve_shape(shape)?;
        Ok(Self { data: self.data.clone(), shape })
    }

    fn resolve_shape(&self, shape: &[usize]) -> Result<Vec<usize>> {
        let mut out = shape.to_vec();
        let infer: Vec<usize> = (0..out.len()).filter(|&i| out[i] == usize::MAX).collect();
        if infer.len() > 1 {
            return Err(Error::shape("Tensor::reshape", "more than one inferred dimension"));
        }
        if let Some(&i) = infer.first() {
            let known: usize = out.iter().enumerate().filter(|&(j, _)| j != i).map(|(_, &s)| s).product();
            if known == 0 || !self.numel().is_multiple_of(known) {
                return Err(Error::shape(
                    "Tensor::reshape",
                    format!("cannot infer a dimension of {:?} for {} elements", shape, self.numel()),
                ));
            }
            out[i] = self.numel() / known;
        }
        if numel_of(&out) != self.numel() {
            return Err(Error::shape(
                "Tensor::reshape",
                format!("cannot reshape {:?} ({} elements) to {:?}", self.shape, self.numel(), shape),
            ));
        }
        Ok(out)
    }

    /// Number of rows when viewed as (rows, last_dim).
    pub fn num_rows(&self) -> usize {
        let d = self.last_dim();
        self.numel().checked_div(d).unwrap_or(0)
    }

    /// Row `i` of the (rows, last_dim) view.
    pub fn row(&self, i: usize) -> Result<&[f32]> {
        let d = self.last_dim();
        if i >= self.num_rows() {
            return Err(Error::shape("Tensor::row", format!("row {i} of {} rows", self.num_rows())));
        }
        Ok(&self.data[i * d..(i + 1) * d])
    }

    /// Iterator over rows of the (rows, last_dim) view.
    pub fn rows(&self) -> std::slice::ChunksExact<'_, f32> {
        self.data.chunks_exact(self.last_dim().max(1))
    }

    /// Sub-tensor `i` along the first axis, as a slice (shape `shape[1..]`).
    pub fn index0(&self, i: usize) -> Result<&[f32]> {
        let n = *self.shape.first().ok_or_else(|| Error::shape("Tensor::index0", "scalar tensor"))?;
        if i >= n {
            return Err(Error::shape("Tensor::index0", format!("index {i} of {n}")));
        }
        let inner = numel_of(&self.shape[1..]);
        Ok(&self.data[i * inner..(i + 1) * inner])
    }

    /// Sub-tensor `i` along the first axis, copied into an owned tensor.
    pub fn get0(&self, i: usize) -> Result<Tensor> {
        let s = self.index0(i)?;
        Ok(Tensor { data: s.to_vec(), shape: self.shape[1..].to_vec() })
    }

    /// `len` entries of dimension `dim` starting at `start` (copy).
    pub fn narrow(&self, dim: usize, start: usize, len: usize) -> Result<Tensor> {
        if dim >= self.rank() || start + len > self.shape[dim] {
            return Err(Error::shape(
                "Tensor::narrow",
                format!("dim {dim} range {start}..{} of shape {:?}", start + len, self.shape),
            ));
        }
        let outer = numel_of(&self.shape[..dim]);
        let inner = numel_of(&self.shape[dim + 1..]);
        let n = self.shape[dim];
        let mut data = Vec::with_capacity(outer * len * inner);
        for o in 0..outer {
            let base = (o * n + start) * inner;
            data.extend_from_slice(&self.data[base..base + len * inner]);
        }
        let mut shape = self.shape.clone();
        shape[dim] = len;
        Ok(Tensor { data, shape })
    }

    /// Concatenation along `dim`; all other dimensions must agree.
    pub fn cat(tensors: &[&Tensor], dim: usize) -> Result<Tensor> {
        let first = tensors.first().ok_or_else(|| Error::shape("Tensor::cat", "no tensors"))?;
        if dim >= first.rank() {
            return Err(Error::shape("Tensor::cat", format!("dim {dim} of shape {:?}", first.shape)));
        }
        let mut total = 0;
        for t in tensors {
            let same_rank = t.rank() == first.rank();
            let same_other = same_rank
                && t.shape.iter().zip(&first.shape).enumerate().all(|(i, (a, b))| i == dim || a == b);
            if !same_other {
                return Err(Error::shape(
                    "Tensor::cat",
                    format!("shapes {:?} and {:?} differ outside dim {dim}", first.shape, t.shape),
                ));
            }
            total += t.shape[dim];
        }
        let outer = numel_of(&first.shape[..dim]);
        let inner = numel_of(&first.shape[dim + 1..]);
        let mut data = Vec::with_capacity(outer * total * inner);
        for o in 0..outer {
            for t in tensors {
                let block = t.shape[dim] * inner;
                data.extend_from_slice(&t.data[o * block..(o + 1) * block]);
            }
        }
        let mut shape = first.shape.clone();
        shape[dim] = total;
        Ok(Tensor { data, shape })
    }

    /// Stacks equal-shape tensors along a new first axis.
    pub fn stack0(tensors: &[&Tensor]) -> Result<Tensor> {
        let first = tensors.first().ok_or_else(|| Error::shape("Tensor::stack0", "no tensors"))?;
        let mut data = Vec::with_capacity(first.numel() * tensors.len());
        for t in tensors {
            if t.shape != first.shape {
                return Err(Error::shape(
                    "Tensor::stack0",
                    format!("shapes {:?} and {:?} differ", first.shape, t.shape),
                ));
            }
            data.extend_from_slice(&t.data);
        }
        let mut shape = vec![tensors.len()];
        shape.extend_from_slice(&first.shape);
        Ok(Tensor { data, shape })
    }

    /// Swaps dimensions `a` and `b` (copy).
    pub fn transpose(&self, a: usize, b: usize) -> Result<Tensor> {
        let r = self.rank();
        if a >= r || b >= r {
            return Err(Error::shape("Tensor::transpose", format!("dims {a},{b} of rank {r}")));
        }
        if a == b {
            return Ok(self.clone());
        }
        let mut perm: Vec<usize> = (0..r).collect();
        perm.swap(a, b);
        self.permute(&perm)
    }

    /// General permutation of dimensions (copy): output dim i is input dim `perm[i]`.
    pub fn permute(&self, perm: &[usize]) -> Result<Tensor> {
        let r = self.rank();
        let mut seen = vec![false; r];
        if perm.len() != r || perm.iter().any(|&p| p >= r || std::mem::replace(&mut seen[p], true)) {
            return Err(Error::shape("Tensor::permute", format!("{perm:?} is not a permutation of rank {r}")));
        }
        let in_strides = strides(&self.shape);
        let out_shape: Vec<usize> = perm.iter().map(|&p| self.shape[p]).collect();
        let src_strides: Vec<usize> = perm.iter().map(|&p| in_strides[p]).collect();
        let mut data = Vec::with_capacity(self.numel());
        if self.numel() > 0 {
            // Odometer over the output index; the innermost dimension is a strided copy.
            let inner = *out_shape.last().unwrap_or(&1);
            let inner_stride = *src_strides.last().unwrap_or(&1);
            let mut idx = vec![0usize; r.saturating_sub(1)];
            loop {
                let base: usize = idx.iter().zip(&src_strides).map(|(i, s)| i * s).sum();
                data.extend((0..inner).map(|j| self.data[base + j * inner_stride]));
                let mut d = idx.len();
                loop {
                    if d == 0 {
                        return Ok(Tensor { data, shape: out_shape });
                    }
                    d -= 1;
                    idx[d] += 1;
                    if idx[d] < out_shape[d] {
                        break;
                    }
                    idx[d] = 0;
                }
            }
        }
        Ok(Tensor { data, shape: out_shape })
    }

    /// Elementwise sum of two equal-shape tensors.
    pub fn add(&self, other: &Tensor) -> Result<Tensor> {
        if self.shape != other.shape {
            return Err(Error::shape("Tensor::add", format!("{:?} + {:?}", self.shape, other.shape)));
        }
        let data = self.data.iter().zip(&other.data).map(|(a, b)| a + b).collect();
        Ok(Tensor { data, shape: self.shape.clone() })
    }

    /// In-place `self += other` for equal shapes (residual connections).
    pub fn add_assign(&mut self, other: &Tensor) -> Result<()> {
        if self.shape != other.shape {
            return Err(Error::shape("Tensor::add_assign", format!("{:?} += {:?}", self.shape, other.shape)));
        }
        self.data.iter_mut().zip(&other.data).for_each(|(a, b)| *a += b);
        Ok(())
    }

    /// Elementwise map into a new tensor.
    pub fn map(&self, f: impl Fn(f32) -> f32) -> Tensor {
        Tensor { data: self.data.iter().map(|&x| f(x)).collect(), shape: self.shape.clone() }
    }

    /// Largest absolute elementwise difference; errors when shapes differ. For tests/parity.
    pub fn max_abs_diff(&self, other: &Tensor) -> Result<f32> {
        if self.shape != other.shape {
            return Err(Error::shape("Tensor::max_abs_diff", format!("{:?} vs {:?}", self.shape, other.shape)));
        }
        let mut worst = 0.0f32;
        for (&a, &b) in self.data.iter().zip(&other.data) {
            // Equal values (including equal infinities) and NaN against NaN agree.
            if a == b || (a.is_nan() && b.is_nan()) {
                continue;
            }
            let d = (a - b).abs();
            if d.is_nan() {
                return Ok(f32::NAN);
            }
            worst = worst.max(d);
        }
        Ok(worst)
    }
}

/// Row-major strides of `shape` (in elements).
pub fn strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1usize; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1] * shape[i + 1];
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(shape: &[usize]) -> Tensor {
        Tensor::from_fn(shape, |i| i as f32)
    }

    #[test]
    fn reshape_checks_count_and_infers() {
        let x = t(&[2, 3, 4]);
        assert_eq!(x.reshaped(&[6, usize::MAX]).unwrap().shape(), &[6, 4]);
        assert!(x.reshaped(&[5, 5]).is_err());
        assert!(Tensor::new(vec![0.0; 5], &[2, 3]).is_err());
    }

    #[test]
    fn permute_matches_manual_transpose() {
        let x = t(&[2, 3, 4]);
        let y = x.permute(&[2, 0, 1]).unwrap();
        assert_eq!(y.shape(), &[4, 2, 3]);
        for a in 0..2 {
            for b in 0..3 {
                for c in 0..4 {
                    assert_eq!(y.data()[c * 6 + a * 3 + b], x.data()[a * 12 + b * 4 + c]);
                }
            }
        }
        assert!(x.permute(&[0, 0, 1]).is_err());
    }

    #[test]
    fn narrow_and_cat_round_trip() {
        let x = t(&[2, 5, 3]);
        let a = x.narrow(1, 0, 2).unwrap();
        let b = x.narrow(1, 2, 3).unwrap();
        assert_eq!(Tensor::cat(&[&a, &b], 1).unwrap(), x);
        assert!(x.narrow(1, 4, 2).is_err());
        assert!(Tensor::cat(&[&a, &x.narrow(0, 0, 1).unwrap()], 1).is_err());
    }

    #[test]
    fn rows_and_index() {
        let x = t(&[2, 3]);
        assert_eq!(x.row(1).unwrap(), &[3.0, 4.0, 5.0]);
        assert!(x.row(2).is_err());
        assert_eq!(x.rows().count(), 2);
        assert_eq!(x.get0(1).unwrap().shape(), &[3]);
        assert_eq!(Tensor::stack0(&[&x, &x]).unwrap().shape(), &[2, 2, 3]);
    }
}
