//! The exact batch GP, the reference the online learners are compared with: a blocked
//! Cholesky (faer) of `K(X,X) + σ_ε² I` on all training data, one factor per distinct noise
//! level, with the same kernel as the learner and any input and output dimension.

use anyhow::{anyhow, Result};
use faer::linalg::solvers::Solve;
use faer::{Mat, Par, Side};
use lsogp::Kernel;

/// A fitted exact GP.
pub struct ExactGp {
    kernel: Kernel,
    /// Training inputs in metric coordinates.
    z: Vec<Vec<f64>>,
    /// Per output: `(K + σ²I)⁻¹ y` (a column of `alpha`) and the index of its factor.
    factor_of: Vec<usize>,
    alpha: Mat<f64>,
    llts: Vec<faer::linalg::solvers::Llt<f64>>,
}

impl ExactGp {
    /// Fit on `(x, y)` with per-output noise variances `noise_var` (one entry per output).
    pub fn fit(kernel: Kernel, x: &[Vec<f64>], y: &[Vec<f64>], noise_var: &[f64]) -> Result<Self> {
        let n = x.len();
        let dy = noise_var.len();
        let z: Vec<Vec<f64>> = x
            .iter()
            .map(|p| {
                let mut z = vec![0.0; p.len()];
                kernel.to_metric(p, &mut z);
                z
            })
            .collect();
        let mut levels: Vec<u64> = Vec::new();
        let mut llts = Vec::new();
        let mut factor_of = Vec::with_capacity(dy);
        for &nv in noise_var {
            let idx = match levels.iter().position(|&b| b == nv.to_bits()) {
                Some(i) => i,
                None => {
                    let k = Mat::<f64>::from_fn(n, n, |i, j| {
                        if j > i {
                            0.0 // only the lower triangle is read
                        } else {
                            kernel.eval_metric(&z[i], &z[j]) + if i == j { nv } else { 0.0 }
                        }
                    });
                    let llt = k
                        .llt(Side::Lower)
                        .map_err(|e| anyhow!("K + σ²I is not positive definite: {e:?}"))?;
                    levels.push(nv.to_bits());
                    llts.push(llt);
                    llts.len() - 1
                }
            };
            factor_of.push(idx);
        }
        let mut alpha = Mat::<f64>::zeros(n, dy);
        for (j, &f) in factor_of.iter().enumerate() {
            let yj = Mat::<f64>::from_fn(n, 1, |i, _| y[i][j]);
            let a = llts[f].solve(&yj);
            for i in 0..n {
                alpha[(i, j)] = a[(i, 0)];
            }
        }
        Ok(Self {
            kernel,
            z,
            factor_of,
            alpha,
            llts,
        })
    }

    fn metric(&self, q: &[f64]) -> Vec<f64> {
        let mut zq = vec![0.0; q.len()];
        self.kernel.to_metric(q, &mut zq);
        zq
    }

    /// Posterior mean per output at `q`.
    pub fn mean(&self, q: &[f64], mean: &mut [f64]) {
        let zq = self.metric(q);
        mean.fill(0.0);
        for (i, zi) in self.z.iter().enumerate() {
            let k = self.kernel.eval_metric(zi, &zq);
            for (j, m) in mean.iter_mut().enumerate() {
                *m += k * self.alpha[(i, j)];
            }
        }
    }

    /// Posterior means at many points, one row per point.
    pub fn means(&self, xs: &[Vec<f64>]) -> Vec<Vec<f64>> {
        xs.iter()
            .map(|q| {
                let mut m = vec![0.0; self.factor_of.len()];
                self.mean(q, &mut m);
                m
            })
            .collect()
    }

    /// Posterior mean and latent variance per output at `q`.
    pub fn predict(&self, q: &[f64], mean: &mut [f64], var: &mut [f64]) {
        self.mean(q, mean);
        let zq = self.metric(q);
        let n = self.z.len();
        let prior = self.kernel.signal_var();
        let mut cache: Vec<Option<f64>> = vec![None; self.llts.len()];
        for (j, &f) in self.factor_of.iter().enumerate() {
            let v = *cache[f].get_or_insert_with(|| {
                let mut k =
                    Mat::<f64>::from_fn(n, 1, |i, _| self.kernel.eval_metric(&self.z[i], &zq));
                faer::linalg::triangular_solve::solve_lower_triangular_in_place(
                    self.llts[f].L(),
                    k.as_mut(),
                    Par::Seq,
                );
                prior - (0..n).map(|i| k[(i, 0)] * k[(i, 0)]).sum::<f64>()
            });
            var[j] = v.clamp(0.0, prior);
        }
    }
}
