//! Dense linear algebra the baselines need: batched products through candle's gemm, and a
//! Cholesky factorisation / triangular inverse in plain f64 (d ≤ a few thousand).

use candle_core::{DType, Device, Tensor};

use crate::GovernorError;

/// Row-major `a (n×k) · b (k×m)` in f64 via candle.
pub(crate) fn matmul_f64(
    a: &[f64],
    n: usize,
    k: usize,
    b: &Tensor,
) -> Result<Vec<f64>, GovernorError> {
    let a = Tensor::from_slice(a, (n, k), &Device::Cpu)?;
    Ok(a.matmul(b)?.flatten_all()?.to_vec1::<f64>()?)
}

/// Row-major `a (n×k) · b (k×m)` in f32 via candle.
pub(crate) fn matmul_f32(
    a: &[f32],
    n: usize,
    k: usize,
    b: &Tensor,
) -> Result<Vec<f32>, GovernorError> {
    let a = Tensor::from_slice(a, (n, k), &Device::Cpu)?;
    Ok(a.matmul(b)?.flatten_all()?.to_vec1::<f32>()?)
}

/// `Σ_i x_i x_iᵀ` of the rows of `x` (n×d, f64) as a d×d tensor, accumulated in chunks.
pub(crate) fn gram(x: &[f64], d: usize) -> Result<Tensor, GovernorError> {
    let mut acc = Tensor::zeros((d, d), DType::F64, &Device::Cpu)?;
    for chunk in x.chunks(4096 * d) {
        let c = Tensor::from_slice(chunk, (chunk.len() / d, d), &Device::Cpu)?;
        acc = (acc + c.t()?.matmul(&c)?)?;
    }
    Ok(acc)
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    // Four accumulators let the compiler vectorise the reduction.
    let mut s = [0.0f64; 4];
    let (ac, bc) = (a.chunks_exact(4), b.chunks_exact(4));
    let tail: f64 = ac
        .remainder()
        .iter()
        .zip(bc.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ac.zip(bc) {
        for i in 0..4 {
            s[i] += x[i] * y[i];
        }
    }
    s.iter().sum::<f64>() + tail
}

/// Lower-triangular L with A = L Lᵀ (row-major d×d); `None` if A is not positive definite.
pub(crate) fn cholesky(a: &[f64], d: usize) -> Option<Vec<f64>> {
    let mut l = vec![0.0; d * d];
    for i in 0..d {
        for j in 0..=i {
            let s = dot(&l[i * d..i * d + j], &l[j * d..j * d + j]);
            let v = a[i * d + j] - s;
            if i == j {
                if v <= 0.0 || !v.is_finite() {
                    return None;
                }
                l[i * d + i] = v.sqrt();
            } else {
                l[i * d + j] = v / l[j * d + j];
            }
        }
    }
    Some(l)
}

/// Wᵀ where W = L⁻¹ (L lower triangular, row-major), so that `x · Wᵀ` whitens a row vector x.
pub(crate) fn lower_inverse_transposed(l: &[f64], d: usize) -> Vec<f64> {
    // wt[j*d + i] = W[i][j]; column j of W is solved by forward substitution.
    let mut wt = vec![0.0; d * d];
    for j in 0..d {
        wt[j * d + j] = 1.0 / l[j * d + j];
        for i in j + 1..d {
            let s = dot(&l[i * d + j..i * d + i], &wt[j * d + j..j * d + i]);
            wt[j * d + i] = -s / l[i * d + i];
        }
    }
    wt
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_and_inverse_by_hand() {
        // A = [[4, 2], [2, 3]] = L Lᵀ with L = [[2, 0], [1, √2]].
        let l = cholesky(&[4.0, 2.0, 2.0, 3.0], 2).unwrap();
        let want = [2.0, 0.0, 1.0, 2f64.sqrt()];
        for (a, b) in l.iter().zip(want) {
            assert!((a - b).abs() < 1e-12);
        }
        // L⁻¹ = [[1/2, 0], [-1/(2√2), 1/√2]]; stored transposed.
        let wt = lower_inverse_transposed(&l, 2);
        let s2 = 2f64.sqrt();
        let want_t = [0.5, -1.0 / (2.0 * s2), 0.0, 1.0 / s2];
        for (a, b) in wt.iter().zip(want_t) {
            assert!((a - b).abs() < 1e-12);
        }
        assert!(cholesky(&[1.0, 2.0, 2.0, 1.0], 2).is_none());
    }
}
