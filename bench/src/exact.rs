//! The exact batch GP, the reference the online learners are compared with: Cholesky of
//! `K(X,X) + σ_ε² I` on all training data (nalgebra), with the same kernel as the learner.

use anyhow::{anyhow, Result};
use lsogp::Kernel;
use nalgebra::{DMatrix, DVector};

/// A fitted exact GP, one Cholesky factor per distinct noise level.
pub struct ExactGp {
    kernel: Kernel,
    x: Vec<Vec<f64>>,
    /// Per output: `(K + σ²I)⁻¹ y`, and the index of its factor in `chols`.
    alpha: Vec<(DVector<f64>, usize)>,
    chols: Vec<nalgebra::Cholesky<f64, nalgebra::Dyn>>,
}

impl ExactGp {
    /// Fit on `(x, y)` with per-output noise variances `noise_var`.
    pub fn fit(kernel: Kernel, x: &[Vec<f64>], y: &[Vec<f64>], noise_var: &[f64]) -> Result<Self> {
        let n = x.len();
        let mut k = DMatrix::zeros(n, n);
        for i in 0..n {
            for j in 0..=i {
                let v = kernel.eval(&x[i], &x[j]);
                k[(i, j)] = v;
                k[(j, i)] = v;
            }
        }
        let mut chols: Vec<(u64, nalgebra::Cholesky<f64, nalgebra::Dyn>)> = Vec::new();
        let mut alpha = Vec::new();
        for (j, &nv) in noise_var.iter().enumerate() {
            let idx = match chols.iter().position(|(b, _)| *b == nv.to_bits()) {
                Some(i) => i,
                None => {
                    let mut kn = k.clone();
                    for i in 0..n {
                        kn[(i, i)] += nv;
                    }
                    let c = kn
                        .cholesky()
                        .ok_or_else(|| anyhow!("K + σ²I is not positive definite"))?;
                    chols.push((nv.to_bits(), c));
                    chols.len() - 1
                }
            };
            let yj = DVector::from_iterator(n, y.iter().map(|r| r[j]));
            alpha.push((chols[idx].1.solve(&yj), idx));
        }
        Ok(Self {
            kernel,
            x: x.to_vec(),
            alpha,
            chols: chols.into_iter().map(|(_, c)| c).collect(),
        })
    }

    /// Posterior mean and latent variance per output at `q`.
    pub fn predict(&self, q: &[f64], mean: &mut [f64], var: &mut [f64]) {
        let ks =
            DVector::from_iterator(self.x.len(), self.x.iter().map(|x| self.kernel.eval(q, x)));
        let prior = self.kernel.signal_var();
        let mut cache: Vec<Option<f64>> = vec![None; self.chols.len()];
        for (j, (a, idx)) in self.alpha.iter().enumerate() {
            mean[j] = ks.dot(a);
            let v =
                *cache[*idx].get_or_insert_with(|| prior - ks.dot(&self.chols[*idx].solve(&ks)));
            var[j] = v.clamp(0.0, prior);
        }
    }
}
