//! Sinusoidal position encoding (Vaswani et al.), as the usual PyTorch module computes it:
//! `pe[pos, 2i] = sin(pos * div_i)`, `pe[pos, 2i+1] = cos(pos * div_i)` with
//! `div_i = exp(2i * -ln(10000) / d)` = 1 / 10000^(2i/d).
//!
//! `div_i` and `pos * div_i` are rounded to f32 exactly as torch's float32 code rounds
//! them (`torch.exp(torch.arange(0, d, 2) * (-math.log(10000.0) / d))`), so the table
//! agrees with a torch-built buffer to an ulp rather than drifting with `pos`.

use crate::error::{Error, Result};
use crate::tensor::Tensor;

/// The (max_len, d) table. An odd `d` gets sines on its extra last column.
pub fn sinusoidal_table(max_len: usize, d: usize) -> Tensor {
    let coef = -(10000.0f32.ln()) / d as f32;
    let div: Vec<f32> = (0..d.div_ceil(2)).map(|i| ((2 * i) as f32 * coef).exp()).collect();
    let mut data = vec![0.0f32; max_len * d];
    for (pos, row) in data.chunks_exact_mut(d.max(1)).enumerate().take(max_len) {
        for (c, v) in row.iter_mut().enumerate() {
            let arg = (pos as f32 * div[c / 2]) as f64;
            *v = if c % 2 == 0 { arg.sin() as f32 } else { arg.cos() as f32 };
        }
    }
    Tensor::new(data, &[max_len, d]).unwrap_or_else(|_| Tensor::zeros(&[max_len, d]))
}

/// Adds positions `start..start + L` of the table to `x` (B, L, d) in place.
pub fn add_position_encoding(x: &mut Tensor, table: &Tensor, start: usize) -> Result<()> {
    let (l, d) = match *x.shape() {
        [_, l, d] => (l, d),
        _ => return Err(Error::shape("position encoding", format!("input {:?}, expected (B, L, d)", x.shape()))),
    };
    if table.rank() != 2 || table.shape()[1] != d || table.shape()[0] < start + l {
        return Err(Error::shape(
            "position encoding",
            format!("table {:?} cannot cover positions {start}..{} of width {d}", table.shape(), start + l),
        ));
    }
    let pe = &table.data()[start * d..(start + l) * d];
    for seq in x.data_mut().chunks_exact_mut((l * d).max(1)) {
        seq.iter_mut().zip(pe).for_each(|(a, &p)| *a += p);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_rows_are_known() {
        let t = sinusoidal_table(3, 4);
        assert_eq!(t.row(0).unwrap(), &[0.0, 1.0, 0.0, 1.0]);
        let r1 = t.row(1).unwrap();
        assert!((r1[0] - 1f32.sin()).abs() < 1e-7 && (r1[3] - 0.01f32.cos()).abs() < 1e-7);
        let mut x = Tensor::zeros(&[2, 2, 4]);
        add_position_encoding(&mut x, &t, 1).unwrap();
        assert_eq!(x.row(2).unwrap(), t.row(1).unwrap());
        assert!(add_position_encoding(&mut x, &t, 2).is_err());
    }
}
