//! The learners LSOGP is compared with, behind one small interface ([`Baseline`]), all with the
//! learner's kernel (`s² exp(−½‖x − x'‖²)`, `P = I`), noise and a zero prior mean:
//!
//! - [`ExactRefit`]: the exact GP ([`ExactGp`]) refitted on all data at every update
//!   (Cholesky of `K + σ²I` with faer, `O(T³)` per update, `O(T²)` memory).
//! - [`FullOgp`]: the online GP of Section II without sparsification (every sample kept):
//!   the inverse `C = (K + σ²I)⁻¹` and `α = C y` updated by the block-inverse (Schur
//!   complement) step, `O(T²)` per update and `O(T²)` memory; it equals the exact GP.
//! - [`Friedrich`]: the `friedrich` crate, one single-output GP per output, hyperparameter
//!   fitting off, updated with its incremental `add_samples` (an `O(T²)` Cholesky row insert).
//!
//! The batch learners start from a state built in batch at `T` (streaming them sample by
//! sample to large `T` takes hours), then take further samples one by one.

use anyhow::{anyhow, Result};
use faer::linalg::solvers::DenseSolveCore;
use faer::{Mat, Side};
use lsogp::Kernel;

use crate::exact::ExactGp;

/// A learner under benchmark.
pub trait Baseline {
    /// Take one sample.
    fn update(&mut self, x: &[f64; 7], y: &[f64; 3]) -> Result<()>;
    /// Posterior mean (and, for the timing, the latent variance) at `x`.
    fn predict(&mut self, x: &[f64; 7]) -> Result<([f64; 3], f64)>;
    /// Heap bytes of the learner's state (matrices and data).
    fn bytes(&self) -> usize;
    /// Posterior means at many points (for the error on a held-out set); the default asks
    /// [`Baseline::predict`] point by point.
    fn means(&mut self, xs: &[[f64; 7]]) -> Result<Vec<[f64; 3]>> {
        xs.iter().map(|x| self.predict(x).map(|p| p.0)).collect()
    }
}

fn mean_at(
    kernel: &Kernel,
    x: &[[f64; 7]],
    alpha: impl Fn(usize, usize) -> f64,
    q: &[f64; 7],
) -> [f64; 3] {
    let mut m = [0.0; 3];
    for (i, xi) in x.iter().enumerate() {
        let k = kernel.eval(xi, q);
        for (j, mj) in m.iter_mut().enumerate() {
            *mj += k * alpha(i, j);
        }
    }
    m
}

/// Metric coordinates `z = W x` of an input (the learner's kernel works on them; converting
/// each point once keeps allocation out of the kernel loops).
fn metric(kernel: &Kernel, x: &[f64; 7]) -> [f64; 7] {
    let mut z = [0.0; 7];
    kernel.to_metric(x, &mut z);
    z
}

fn faer_err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("faer: {e:?}")
}

/// The exact GP ([`ExactGp`], the one exact GP of the benchmarks), refitted from scratch at
/// every update.
pub struct ExactRefit {
    kernel: Kernel,
    noise_var: f64,
    x: Vec<Vec<f64>>,
    y: Vec<Vec<f64>>,
    gp: Option<ExactGp>,
}

impl ExactRefit {
    /// Fit on `(x, y)`.
    pub fn fit(kernel: Kernel, noise_var: f64, x: &[[f64; 7]], y: &[[f64; 3]]) -> Result<Self> {
        let mut s = Self {
            kernel,
            noise_var,
            x: x.iter().map(|p| p.to_vec()).collect(),
            y: y.iter().map(|p| p.to_vec()).collect(),
            gp: None,
        };
        s.refit()?;
        Ok(s)
    }

    fn refit(&mut self) -> Result<()> {
        // The previous factor goes before the new Gram matrix is built (peak 2 n² doubles).
        self.gp = None;
        let nv = [self.noise_var; 3];
        self.gp = Some(ExactGp::fit(self.kernel.clone(), &self.x, &self.y, &nv)?);
        Ok(())
    }

    fn gp(&self) -> Result<&ExactGp> {
        self.gp.as_ref().ok_or_else(|| anyhow!("not fitted"))
    }
}

impl Baseline for ExactRefit {
    fn update(&mut self, x: &[f64; 7], y: &[f64; 3]) -> Result<()> {
        self.x.push(x.to_vec());
        self.y.push(y.to_vec());
        self.refit()
    }

    fn predict(&mut self, q: &[f64; 7]) -> Result<([f64; 3], f64)> {
        let (mut mean, mut var) = ([0.0; 3], [0.0; 3]);
        self.gp()?.predict(q, &mut mean, &mut var);
        Ok((mean, var[0]))
    }

    fn means(&mut self, xs: &[[f64; 7]]) -> Result<Vec<[f64; 3]>> {
        let gp = self.gp()?;
        Ok(xs
            .iter()
            .map(|q| {
                let mut m = [0.0; 3];
                gp.mean(q, &mut m);
                m
            })
            .collect())
    }

    fn bytes(&self) -> usize {
        let n = self.x.len();
        // The factor, and the Gram matrix each refit builds.
        2 * n * n * 8 + n * (7 + 3 + 3) * 8
    }
}

/// The online GP of Section II without sparsification.
pub struct FullOgp {
    kernel: Kernel,
    noise_var: f64,
    /// The inputs in metric coordinates.
    x: Vec<[f64; 7]>,
    /// `C = (K + σ²I)⁻¹`, row-major with row stride `cap`.
    c: Vec<f64>,
    cap: usize,
    /// `α = C y`, `n × 3`.
    alpha: Vec<[f64; 3]>,
    k: Vec<f64>,
    q: Vec<f64>,
}

impl FullOgp {
    /// Build the state for `(x, y)` in batch (Cholesky inverse), with room for `extra`
    /// further samples.
    pub fn fit(
        kernel: Kernel,
        noise_var: f64,
        x: &[[f64; 7]],
        y: &[[f64; 3]],
        extra: usize,
    ) -> Result<Self> {
        let n = x.len();
        let cap = n + extra;
        let z: Vec<[f64; 7]> = x.iter().map(|p| metric(&kernel, p)).collect();
        let gram = Mat::<f64>::from_fn(n, n, |i, j| {
            if j > i {
                0.0
            } else {
                kernel.eval_metric(&z[i], &z[j]) + if i == j { noise_var } else { 0.0 }
            }
        });
        let llt = gram.llt(Side::Lower).map_err(faer_err)?;
        drop(gram);
        let inv = llt.inverse();
        drop(llt);
        let mut c = vec![0.0; cap * cap];
        for i in 0..n {
            for j in 0..n {
                c[i * cap + j] = inv[(i, j)];
            }
        }
        drop(inv);
        let mut alpha = vec![[0.0; 3]; n];
        for i in 0..n {
            let row = &c[i * cap..i * cap + n];
            for j in 0..3 {
                alpha[i][j] = row.iter().zip(y).map(|(a, b)| a * b[j]).sum();
            }
        }
        Ok(Self {
            kernel,
            noise_var,
            x: z,
            c,
            cap,
            alpha,
            k: vec![0.0; cap],
            q: vec![0.0; cap],
        })
    }

    /// `q = C k` for the first `n` entries of `self.k`.
    fn c_times_k(&mut self, n: usize) {
        for i in 0..n {
            let row = &self.c[i * self.cap..i * self.cap + n];
            self.q[i] = row.iter().zip(&self.k[..n]).map(|(a, b)| a * b).sum();
        }
    }
}

impl Baseline for FullOgp {
    fn update(&mut self, x: &[f64; 7], y: &[f64; 3]) -> Result<()> {
        let n = self.x.len();
        if n >= self.cap {
            return Err(anyhow!("FullOgp: capacity {} reached", self.cap));
        }
        let zx = metric(&self.kernel, x);
        for i in 0..n {
            self.k[i] = self.kernel.eval_metric(&self.x[i], &zx);
        }
        self.c_times_k(n);
        let kq: f64 = self.k[..n]
            .iter()
            .zip(&self.q[..n])
            .map(|(a, b)| a * b)
            .sum();
        let gamma = self.kernel.signal_var() + self.noise_var - kq;
        if gamma.is_nan() || gamma <= 0.0 {
            return Err(anyhow!("FullOgp: non-positive Schur complement {gamma}"));
        }
        // C ← [[C + q qᵀ/γ, −q/γ], [−qᵀ/γ, 1/γ]].
        let cap = self.cap;
        for i in 0..n {
            let qi = self.q[i] / gamma;
            let row = &mut self.c[i * cap..i * cap + n];
            for (cij, qj) in row.iter_mut().zip(&self.q[..n]) {
                *cij += qi * qj;
            }
            self.c[i * cap + n] = -qi;
            self.c[n * cap + i] = -qi;
        }
        self.c[n * cap + n] = 1.0 / gamma;
        // α ← [α − q e/γ, e/γ] with e = y − kᵀα.
        let mut e = *y;
        for (j, ej) in e.iter_mut().enumerate() {
            *ej -= (0..n).map(|i| self.k[i] * self.alpha[i][j]).sum::<f64>();
        }
        for i in 0..n {
            for j in 0..3 {
                self.alpha[i][j] -= self.q[i] * e[j] / gamma;
            }
        }
        self.alpha.push([e[0] / gamma, e[1] / gamma, e[2] / gamma]);
        self.x.push(zx);
        Ok(())
    }

    fn predict(&mut self, q: &[f64; 7]) -> Result<([f64; 3], f64)> {
        let n = self.x.len();
        let zq = metric(&self.kernel, q);
        for i in 0..n {
            self.k[i] = self.kernel.eval_metric(&self.x[i], &zq);
        }
        let mut mean = [0.0; 3];
        for (j, m) in mean.iter_mut().enumerate() {
            *m = (0..n).map(|i| self.k[i] * self.alpha[i][j]).sum();
        }
        self.c_times_k(n);
        let v: f64 = self.k[..n]
            .iter()
            .zip(&self.q[..n])
            .map(|(a, b)| a * b)
            .sum();
        Ok((mean, (self.kernel.signal_var() - v).max(0.0)))
    }

    fn means(&mut self, xs: &[[f64; 7]]) -> Result<Vec<[f64; 3]>> {
        let a = &self.alpha;
        Ok(xs
            .iter()
            .map(|q| mean_at(&self.kernel, &self.x, |i, j| a[i][j], q))
            .collect())
    }

    fn bytes(&self) -> usize {
        self.cap * self.cap * 8 + self.cap * (7 + 3 + 2) * 8
    }
}

type FGp = friedrich::gaussian_process::GaussianProcess<
    friedrich::kernel::Gaussian,
    friedrich::prior::ConstantPrior,
>;

/// `friedrich`: one single-output GP per output.
pub struct Friedrich {
    gps: Vec<FGp>,
    n: usize,
}

impl Friedrich {
    /// Train on `(x, y)`: squared-exponential kernel with length scale 1 and amplitude `s²`
    /// (the learner's kernel for `P = I`, the presets' precision), noise `σ`, zero prior, no
    /// fitting.
    pub fn fit(signal_var: f64, noise_std: f64, x: &[[f64; 7]], y: &[[f64; 3]]) -> Self {
        let inputs: Vec<Vec<f64>> = x.iter().map(|q| q.to_vec()).collect();
        let gps = (0..3)
            .map(|j| {
                let out: Vec<f64> = y.iter().map(|r| r[j]).collect();
                FGp::builder(inputs.clone(), out)
                    .set_kernel(friedrich::kernel::Gaussian::new(1.0, signal_var))
                    .set_prior(friedrich::prior::ConstantPrior::new(0.0))
                    .set_noise(noise_std)
                    .train()
            })
            .collect();
        Self { gps, n: x.len() }
    }
}

impl Baseline for Friedrich {
    fn update(&mut self, x: &[f64; 7], y: &[f64; 3]) -> Result<()> {
        let input = vec![x.to_vec()];
        for (j, gp) in self.gps.iter_mut().enumerate() {
            gp.add_samples(&input, &vec![y[j]]);
        }
        self.n += 1;
        Ok(())
    }

    fn predict(&mut self, x: &[f64; 7]) -> Result<([f64; 3], f64)> {
        let input = vec![x.to_vec()];
        let mut mean = [0.0; 3];
        let mut var = 0.0;
        for (j, gp) in self.gps.iter().enumerate() {
            let (m, v) = gp.predict_mean_variance(&input);
            mean[j] = m[0];
            var = v[0];
        }
        Ok((mean, var))
    }

    fn means(&mut self, xs: &[[f64; 7]]) -> Result<Vec<[f64; 3]>> {
        let inputs: Vec<Vec<f64>> = xs.iter().map(|q| q.to_vec()).collect();
        let mut out = vec![[0.0; 3]; xs.len()];
        for (j, gp) in self.gps.iter().enumerate() {
            for (o, m) in out.iter_mut().zip(gp.predict(&inputs)) {
                o[j] = m;
            }
        }
        Ok(out)
    }

    fn bytes(&self) -> usize {
        // Per output: the Cholesky factor (n × n), the inputs (n × 7) and outputs.
        3 * (self.n * self.n * 8 + self.n * 8 * 8)
    }
}

/// Bytes the state of each batch learner needs at `n` samples (to skip what would not fit).
pub fn state_bytes(n: usize) -> [(&'static str, usize); 3] {
    [
        ("exact GP (refit)", 2 * n * n * 8),
        ("OGP (full)", 3 * n * n * 8), // Gram, factor and inverse while building
        // Three factors, and one copy while a column is inserted (the GPs update in turn).
        ("friedrich", 4 * n * n * 8),
    ]
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;
    use crate::data::{Inputs, Source, Target};

    fn data(n: usize, seed: u64) -> (Vec<[f64; 7]>, Vec<[f64; 3]>) {
        let mut s = Source::new(Target::Arm, Inputs::Exploration, seed);
        (0..n).map(|_| s.next_sample()).unzip()
    }

    fn kernel() -> Kernel {
        lsogp::Params::arm().check().unwrap().kernel().clone()
    }

    #[test]
    fn online_gp_and_friedrich_equal_the_exact_gp() {
        let nv = 1e-4;
        for seed in 0..3 {
            let (x, y) = data(90, seed);
            let exact = ExactRefit::fit(kernel(), nv, &x, &y).unwrap();
            // OGP built on 60 in batch, then 30 updates; friedrich on 70, then 20.
            let mut ogp = FullOgp::fit(kernel(), nv, &x[..60], &y[..60], 30).unwrap();
            for i in 60..90 {
                ogp.update(&x[i], &y[i]).unwrap();
            }
            let mut fr = Friedrich::fit(1.0, nv.sqrt(), &x[..70], &y[..70]);
            for i in 70..90 {
                fr.update(&x[i], &y[i]).unwrap();
            }
            let mut exact = exact;
            let (q, _) = data(20, seed + 100);
            let me = exact.means(&q).unwrap();
            let mo = ogp.means(&q).unwrap();
            let mf = fr.means(&q).unwrap();
            for i in 0..q.len() {
                let (pe, ve) = exact.predict(&q[i]).unwrap();
                let (po, vo) = ogp.predict(&q[i]).unwrap();
                assert!((ve - vo).abs() < 1e-8, "variance {ve} vs {vo}");
                for j in 0..3 {
                    assert!(
                        (me[i][j] - mo[i][j]).abs() < 1e-7,
                        "OGP {} vs {}",
                        mo[i][j],
                        me[i][j]
                    );
                    assert!(
                        (me[i][j] - mf[i][j]).abs() < 1e-7,
                        "friedrich {} vs {}",
                        mf[i][j],
                        me[i][j]
                    );
                    assert_eq!(pe[j].to_bits(), me[i][j].to_bits());
                    assert!((po[j] - mo[i][j]).abs() < 1e-12);
                }
            }
        }
    }

    #[test]
    fn exact_refit_update_equals_a_fit_on_all_data() {
        let (x, y) = data(40, 7);
        let mut a = ExactRefit::fit(kernel(), 1e-4, &x[..30], &y[..30]).unwrap();
        for i in 30..40 {
            a.update(&x[i], &y[i]).unwrap();
        }
        let mut b = ExactRefit::fit(kernel(), 1e-4, &x, &y).unwrap();
        let (q, _) = data(10, 8);
        for p in &q {
            let (ma, va) = a.predict(p).unwrap();
            let (mb, vb) = b.predict(p).unwrap();
            assert!((va - vb).abs() < 1e-12);
            for j in 0..3 {
                assert!((ma[j] - mb[j]).abs() < 1e-12);
            }
        }
        assert!(a.bytes() > 0);
    }
}
