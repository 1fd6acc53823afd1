//! Small dense kernels over contiguous row-major storage.
//!
//! Why hand-written loops and not a linear-algebra crate: every per-sample operation is a
//! matrix-vector product or a symmetric rank-1/rank-2 update on an `R × R` block with `R ≤ 400`,
//! stored with a row stride equal to the leaf's capacity so that a leaf can grow without
//! re-laying out. These loops are written so the compiler vectorises them (reductions use eight
//! independent accumulators, since a plain float sum is a serial dependency chain), and the
//! summation order is fixed, so the same inputs give the same bits in every process: the IPC
//! service's answers equal the in-process model's bit for bit. The criterion benchmark
//! `bench/benches/kernels.rs` compares them with nalgebra at R = 50…400.
//!
//! Symmetric updates are written so that entry `(i,j)` and entry `(j,i)` are computed by the
//! same floating-point expression with commuted operands (`a·(uᵢuⱼ)`, `uᵢtⱼ + tᵢuⱼ`); IEEE
//! multiplication and addition commute exactly, so the matrices stay bitwise symmetric.

/// Dot product with eight independent accumulators. Only `min(a.len(), b.len())` entries.
#[inline]
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f64; 8];
    let mut ca = a.chunks_exact(8);
    let mut cb = b.chunks_exact(8);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let mut tail = 0.0;
    for (x, y) in ca.remainder().iter().zip(cb.remainder()) {
        tail += x * y;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

/// Squared Euclidean distance.
#[inline]
pub fn sqdist(a: &[f64], b: &[f64]) -> f64 {
    let mut s = 0.0;
    for (x, y) in a.iter().zip(b) {
        let d = x - y;
        s += d * d;
    }
    s
}

/// `out[i] = Σⱼ M[i,j] v[j]` for the leading `n × n` block of `m` (row stride `stride`).
#[inline]
pub fn matvec(m: &[f64], stride: usize, n: usize, v: &[f64], out: &mut [f64]) {
    let v = &v[..n];
    for (i, o) in out[..n].iter_mut().enumerate() {
        *o = dot(&m[i * stride..i * stride + n], v);
    }
}

/// `M += a·u uᵀ` on the leading `n × n` block, bitwise symmetric.
#[inline]
pub fn sym_rank1(m: &mut [f64], stride: usize, n: usize, a: f64, u: &[f64]) {
    let u = &u[..n];
    for (i, &ui) in u.iter().enumerate() {
        let row = &mut m[i * stride..i * stride + n];
        for (mij, &uj) in row.iter_mut().zip(u) {
            *mij += a * (ui * uj);
        }
    }
}

/// `M += u tᵀ + t uᵀ` on the leading `n × n` block, bitwise symmetric.
#[inline]
pub fn sym_rank2(m: &mut [f64], stride: usize, n: usize, u: &[f64], t: &[f64]) {
    let (u, t) = (&u[..n], &t[..n]);
    for i in 0..n {
        let (ui, ti) = (u[i], t[i]);
        let row = &mut m[i * stride..i * stride + n];
        for ((mij, &uj), &tj) in row.iter_mut().zip(u).zip(t) {
            *mij += ui * tj + ti * uj;
        }
    }
}

/// Swap rows and columns `i` and `j` of the leading `n × n` block (a symmetric permutation).
#[inline]
pub fn sym_swap(m: &mut [f64], stride: usize, n: usize, i: usize, j: usize) {
    if i == j {
        return;
    }
    for c in 0..n {
        m.swap(i * stride + c, j * stride + c);
    }
    for r in 0..n {
        m.swap(r * stride + i, r * stride + j);
    }
}

/// Invert the symmetric positive-definite leading `n × n` block of `a` into `out` (same
/// stride) by Cholesky, using `l` (at least `n²`) as scratch. `O(n³)`. Returns the index of the
/// first non-positive pivot if `a` is not numerically positive definite.
pub fn spd_inverse(
    a: &[f64],
    stride: usize,
    n: usize,
    out: &mut [f64],
    l: &mut [f64],
) -> Result<(), usize> {
    // Cholesky A = L Lᵀ, L lower, row-major n × n in `l`.
    for j in 0..n {
        let mut d = a[j * stride + j] - dot(&l[j * n..j * n + j], &l[j * n..j * n + j]);
        if d.is_nan() || d <= 0.0 {
            return Err(j);
        }
        d = d.sqrt();
        l[j * n + j] = d;
        for i in (j + 1)..n {
            let s = a[i * stride + j] - dot(&l[i * n..i * n + j], &l[j * n..j * n + j]);
            l[i * n + j] = s / d;
        }
        for c in (j + 1)..n {
            l[j * n + c] = 0.0;
        }
    }
    // Invert L in place (lower triangular): L⁻¹.
    for j in 0..n {
        l[j * n + j] = 1.0 / l[j * n + j];
        for i in (j + 1)..n {
            let mut s = 0.0;
            for k in j..i {
                s -= l[i * n + k] * l[k * n + j];
            }
            l[i * n + j] = s / l[i * n + i];
        }
    }
    // A⁻¹ = L⁻ᵀ L⁻¹: entry (i,j) = Σ_{k ≥ max(i,j)} L⁻¹[k,i] L⁻¹[k,j].
    for i in 0..n {
        for j in 0..=i {
            let mut s = 0.0;
            for k in i..n {
                s += l[k * n + i] * l[k * n + j];
            }
            out[i * stride + j] = s;
            out[j * stride + i] = s;
        }
    }
    Ok(())
}

#[cfg(test)]
mod unit {
    use super::*;

    #[test]
    fn dot_matches_naive() {
        for n in 0..40 {
            let a: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin()).collect();
            let b: Vec<f64> = (0..n).map(|i| (i as f64 * 0.11).cos()).collect();
            let naive: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
            assert!((dot(&a, &b) - naive).abs() < 1e-12);
        }
    }

    #[test]
    fn spd_inverse_inverts() {
        let n = 5;
        let stride = 7;
        let mut a = vec![0.0; stride * stride];
        for i in 0..n {
            for j in 0..n {
                a[i * stride + j] = (-0.5 * ((i as f64) - (j as f64)).powi(2)).exp();
            }
            a[i * stride + i] += 0.1;
        }
        let mut inv = vec![0.0; stride * stride];
        let mut l = vec![0.0; n * n];
        spd_inverse(&a, stride, n, &mut inv, &mut l).unwrap();
        for i in 0..n {
            for j in 0..n {
                let s: f64 = (0..n)
                    .map(|k| a[i * stride + k] * inv[k * stride + j])
                    .sum();
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((s - want).abs() < 1e-12, "{i} {j} {s}");
            }
        }
    }
}
