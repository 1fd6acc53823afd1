//! The RBF kernel of Eq. 8, `K(x,x') = s² exp(-½ (x-x')ᵀ P (x-x'))`, with `P = WᵀW` symmetric
//! positive semi-definite.
//!
//! The model never works in raw input space. Every input is mapped once to `z = W x`, where `W`
//! is the transpose of a Cholesky factor of `P` (or `diag(√p)` for a diagonal `P`), so that
//! `(x-x')ᵀ P (x-x') = |z - z'|²`: a kernel entry costs `O(d_x)` even for a full `P`, and the
//! tree's routing distance in the kernel metric is a plain Euclidean distance in `z`. Gradients
//! are computed with respect to `z` and pulled back with `∂f/∂x = (∂f/∂z) W`.

use crate::error::ParamError;
use crate::linalg::sqdist;

/// The kernel's precision matrix `P` in `K(x,x') = s² exp(-½ (x-x')ᵀ P (x-x'))` (Eq. 8, where
/// `P = WᵀW`).
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "kebab-case"))]
pub enum Precision {
    /// `P = I`, the paper's choice (Table I).
    Identity,
    /// `P = p·I`.
    Isotropic(f64),
    /// `P = diag(p)`: one precision (1 / length-scale²) per input dimension.
    Diagonal(Vec<f64>),
    /// A full symmetric positive semi-definite matrix, row-major, `input_dim²` entries.
    Full(Vec<f64>),
}

impl Precision {
    /// Length-scales `1/√p`: one for `Identity` (1) and `Isotropic`, one per input for
    /// `Diagonal`, none for `Full` (no per-input length-scale).
    pub fn length_scales(&self) -> Vec<f64> {
        match self {
            Precision::Identity => vec![1.0],
            Precision::Isotropic(p) => vec![1.0 / p.sqrt()],
            Precision::Diagonal(d) => d.iter().map(|p| 1.0 / p.sqrt()).collect(),
            Precision::Full(_) => Vec::new(),
        }
    }
}

/// A validated RBF kernel with its metric factor `W`.
#[derive(Debug, Clone, PartialEq)]
pub struct Kernel {
    dim: usize,
    signal_var: f64,
    /// `Some(√p)` when `P` is diagonal; then `W = diag(√p)`.
    diag: Option<Vec<f64>>,
    /// `W`, row-major `dim × dim` (only used when `diag` is `None`).
    w: Vec<f64>,
}

impl Kernel {
    /// Validate `P` (finite, symmetric, PSD) and `s² > 0`, and factor `P = WᵀW`.
    pub fn new(dim: usize, precision: &Precision, signal_var: f64) -> Result<Self, ParamError> {
        if !(signal_var.is_finite() && signal_var > 0.0) {
            return Err(ParamError::NotPositive {
                name: "signal-var",
                value: signal_var,
            });
        }
        let diag_of = |p: &[f64]| -> Result<Vec<f64>, ParamError> {
            p.iter()
                .enumerate()
                .map(|(i, &v)| {
                    if !v.is_finite() {
                        Err(ParamError::PrecisionNotFinite { index: i, value: v })
                    } else if v < 0.0 {
                        Err(ParamError::PrecisionNotPsd { pivot: i, value: v })
                    } else {
                        Ok(v.sqrt())
                    }
                })
                .collect()
        };
        let (diag, w) = match precision {
            Precision::Identity => (Some(vec![1.0; dim]), Vec::new()),
            Precision::Isotropic(p) => (Some(diag_of(&vec![*p; dim])?), Vec::new()),
            Precision::Diagonal(p) => {
                if p.len() != dim {
                    return Err(ParamError::Length {
                        name: "precision",
                        expected: dim,
                        got: p.len(),
                    });
                }
                (Some(diag_of(p)?), Vec::new())
            }
            Precision::Full(p) => (None, factor_psd(dim, p)?),
        };
        Ok(Self {
            dim,
            signal_var,
            diag,
            w,
        })
    }

    /// Input dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Signal variance `s²`, which is also the prior variance `K(x,x)`.
    pub fn signal_var(&self) -> f64 {
        self.signal_var
    }

    /// Map an input to metric coordinates, `z = W x`. `x` and `z` have length `dim`.
    #[inline]
    pub fn to_metric(&self, x: &[f64], z: &mut [f64]) {
        match &self.diag {
            Some(d) => {
                for ((zi, &xi), &di) in z.iter_mut().zip(x).zip(d) {
                    *zi = di * xi;
                }
            }
            None => {
                for (i, zi) in z.iter_mut().enumerate().take(self.dim) {
                    let row = &self.w[i * self.dim..(i + 1) * self.dim];
                    *zi = row.iter().zip(x).map(|(a, b)| a * b).sum();
                }
            }
        }
    }

    /// Pull a gradient back from metric to input coordinates: `g_x = g_zᵀ W`.
    #[inline]
    pub fn pullback(&self, gz: &[f64], gx: &mut [f64]) {
        match &self.diag {
            Some(d) => {
                for ((gxi, &gzi), &di) in gx.iter_mut().zip(gz).zip(d) {
                    *gxi = gzi * di;
                }
            }
            None => {
                for (c, gxc) in gx.iter_mut().enumerate().take(self.dim) {
                    let mut s = 0.0;
                    for (i, &g) in gz.iter().enumerate().take(self.dim) {
                        s += g * self.w[i * self.dim + c];
                    }
                    *gxc = s;
                }
            }
        }
    }

    /// The kernel between two points given in metric coordinates.
    #[inline]
    pub fn eval_metric(&self, za: &[f64], zb: &[f64]) -> f64 {
        self.signal_var * (-0.5 * sqdist(za, zb)).exp()
    }

    /// The kernel between two raw inputs (convenience; the model uses metric coordinates).
    pub fn eval(&self, xa: &[f64], xb: &[f64]) -> f64 {
        let mut za = vec![0.0; self.dim];
        let mut zb = vec![0.0; self.dim];
        self.to_metric(xa, &mut za);
        self.to_metric(xb, &mut zb);
        self.eval_metric(&za, &zb)
    }
}

/// Factor a symmetric PSD `P = L Lᵀ` (Cholesky without pivoting that tolerates zero pivots, as
/// a PSD matrix allows) and return `W = Lᵀ` row-major.
fn factor_psd(n: usize, p: &[f64]) -> Result<Vec<f64>, ParamError> {
    if p.len() != n * n {
        return Err(ParamError::Length {
            name: "precision",
            expected: n * n,
            got: p.len(),
        });
    }
    if let Some((i, &v)) = p.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(ParamError::PrecisionNotFinite { index: i, value: v });
    }
    let scale = (0..n)
        .map(|i| p[i * n + i].abs())
        .fold(0.0_f64, f64::max)
        .max(1e-300);
    let sym_tol = 1e-12 * scale;
    for r in 0..n {
        for c in (r + 1)..n {
            let (a, b) = (p[r * n + c], p[c * n + r]);
            if (a - b).abs() > sym_tol {
                return Err(ParamError::PrecisionNotSymmetric {
                    row: r,
                    col: c,
                    a,
                    b,
                });
            }
        }
    }
    let tol = 1e-12 * scale * n as f64;
    let mut l = vec![0.0; n * n];
    for j in 0..n {
        let d = p[j * n + j] - (0..j).map(|k| l[j * n + k] * l[j * n + k]).sum::<f64>();
        if d < -tol {
            return Err(ParamError::PrecisionNotPsd { pivot: j, value: d });
        }
        if d <= tol {
            // Zero pivot: for a PSD matrix the rest of the column must vanish too.
            for i in (j + 1)..n {
                let v = p[i * n + j] - (0..j).map(|k| l[i * n + k] * l[j * n + k]).sum::<f64>();
                if v.abs() > tol.sqrt() * scale.sqrt() {
                    return Err(ParamError::PrecisionNotPsd { pivot: j, value: d });
                }
            }
            continue;
        }
        let ljj = d.sqrt();
        l[j * n + j] = ljj;
        for i in (j + 1)..n {
            let v = p[i * n + j] - (0..j).map(|k| l[i * n + k] * l[j * n + k]).sum::<f64>();
            l[i * n + j] = v / ljj;
        }
    }
    let mut w = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            w[i * n + j] = l[j * n + i];
        }
    }
    Ok(w)
}

#[cfg(test)]
mod unit {
    use super::*;

    #[test]
    fn full_precision_matches_quadratic_form() {
        let p = [2.0, 0.5, 0.0, 0.5, 1.0, 0.3, 0.0, 0.3, 0.7];
        let k = Kernel::new(3, &Precision::Full(p.to_vec()), 1.5).unwrap();
        let (a, b) = ([0.1, -0.4, 0.9], [0.3, 0.2, -0.5]);
        let d: Vec<f64> = a.iter().zip(&b).map(|(x, y)| x - y).collect();
        let mut q = 0.0;
        for i in 0..3 {
            for j in 0..3 {
                q += d[i] * p[i * 3 + j] * d[j];
            }
        }
        let want = 1.5 * (-0.5 * q).exp();
        assert!((k.eval(&a, &b) - want).abs() < 1e-15);
    }

    #[test]
    fn rejects_indefinite_and_asymmetric() {
        let bad = Precision::Full(vec![1.0, 2.0, 2.0, 1.0]);
        assert!(matches!(
            Kernel::new(2, &bad, 1.0),
            Err(ParamError::PrecisionNotPsd { .. })
        ));
        let asym = Precision::Full(vec![1.0, 0.1, 0.2, 1.0]);
        assert!(matches!(
            Kernel::new(2, &asym, 1.0),
            Err(ParamError::PrecisionNotSymmetric { .. })
        ));
        let semi = Precision::Full(vec![1.0, 1.0, 1.0, 1.0]);
        assert!(Kernel::new(2, &semi, 1.0).is_ok());
    }
}
