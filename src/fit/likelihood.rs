//! The exact GP's log marginal likelihood and its analytic gradient (module docs of
//! [`crate::fit`]), in the log parameters.
//!
//! One evaluation costs one Cholesky factorisation and inverse of `n × n` per noise group
//! (faer, `O(n³)`), plus two passes of `O(n² d_x)` over the lower triangle: one builds the
//! kernel matrix, one contracts `W ∘ K` with the squared input differences for the precision's
//! gradient. The inputs are stored centred, one contiguous column per dimension, so both
//! passes stream over memory.

use faer::linalg::solvers::{DenseSolveCore, Solve};
use faer::{Mat, Side};

/// The likelihood on a subset, as a function of the log parameters
/// `[log p_1 … log p_q, log s², log σ²_1 … log σ²_g]` (`q` = `d_x` with ARD, else 1; `g` =
/// `d_y` with one noise per output, else 1).
#[derive(Debug, Clone)]
pub struct Likelihood {
    n: usize,
    dx: usize,
    /// Inputs, centred per dimension; dimension `d` is `x[d n .. (d + 1) n]`.
    x: Vec<f64>,
    /// Per output, its values over the subset.
    y: Vec<Vec<f64>>,
    ard: bool,
    noise_per_output: bool,
    threads: usize,
}

/// One worker's share of the noise groups: their log likelihood, `(group, ∂/∂log σ²)` per
/// group, and their part of `W`.
type GroupPart = (f64, Vec<(usize, f64)>, Vec<f64>);

/// `Σ_i m_i (x_i - c)²`, four lanes at a time.
fn weighted_sq_diff(m: &[f64], x: &[f64], c: f64) -> f64 {
    let mut acc = [0.0; 4];
    let (mc, xc) = (m.chunks_exact(4), x.chunks_exact(4));
    let (mr, xr) = (mc.remainder(), xc.remainder());
    for (a, b) in mc.zip(xc) {
        for k in 0..4 {
            let t = b[k] - c;
            acc[k] += a[k] * t * t;
        }
    }
    let tail: f64 = mr.iter().zip(xr).map(|(a, b)| a * (b - c) * (b - c)).sum();
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

impl Likelihood {
    /// The likelihood of `y` (rows of `d_y`) at `x` (rows of `d_x`).
    pub fn new(x: Vec<Vec<f64>>, y: &[Vec<f64>], ard: bool, noise_per_output: bool) -> Self {
        let (n, dx) = (x.len(), x.first().map_or(0, Vec::len));
        let dy = y.first().map_or(0, Vec::len);
        let mut cols = Vec::with_capacity(n * dx);
        for d in 0..dx {
            // A ragged row reads as NaN: the likelihood is then never finite (`None`).
            let at = |r: &Vec<f64>| r.get(d).copied().unwrap_or(f64::NAN);
            let mean = x.iter().map(at).sum::<f64>() / n.max(1) as f64;
            cols.extend(x.iter().map(|r| at(r) - mean));
        }
        Self {
            n,
            dx,
            x: cols,
            // A missing output row reads as NaN too.
            y: (0..dy)
                .map(|j| {
                    (0..n)
                        .map(|i| y.get(i).and_then(|r| r.get(j)).copied().unwrap_or(f64::NAN))
                        .collect()
                })
                .collect(),
            ard,
            noise_per_output,
            threads: 1,
        }
    }

    /// The first `m` samples only (the coarse stage of [`crate::fit::fit`]).
    pub(crate) fn prefix(&self, m: usize) -> Self {
        let m = m.min(self.n);
        let rows = |d: usize| self.x[d * self.n..d * self.n + m].iter();
        let mut x = Vec::with_capacity(m * self.dx);
        for d in 0..self.dx {
            let mean = rows(d).sum::<f64>() / m.max(1) as f64;
            x.extend(rows(d).map(|v| v - mean));
        }
        Self {
            n: m,
            dx: self.dx,
            x,
            y: self.y.iter().map(|c| c[..m].to_vec()).collect(),
            ard: self.ard,
            noise_per_output: self.noise_per_output,
            threads: self.threads,
        }
    }

    /// The same samples with one noise shared by every output (the coarse stage).
    pub(crate) fn with_shared_noise(mut self) -> Self {
        self.noise_per_output = false;
        self
    }

    /// Samples in the subset.
    pub fn points(&self) -> usize {
        self.n
    }

    /// Outputs.
    pub fn outputs(&self) -> usize {
        self.y.len()
    }

    /// Input dimension `d`'s values, centred.
    pub(crate) fn input(&self, d: usize) -> &[f64] {
        &self.x[d * self.n..(d + 1) * self.n]
    }

    /// Output `j`'s values.
    pub(crate) fn output(&self, j: usize) -> &[f64] {
        &self.y[j]
    }

    /// Number of log parameters.
    pub fn dim(&self) -> usize {
        let q = if self.ard { self.dx } else { 1 };
        let g = if self.noise_per_output {
            self.y.len()
        } else {
            1
        };
        q + 1 + g
    }

    /// One noise group's terms: its outputs' log likelihood, the gradient with respect to its
    /// log noise variance, and its `Σ_j α_j α_jᵀ - m K⁻¹` added to `w` (lower triangle).
    fn group(
        &self,
        kf: &[f64],
        noise: f64,
        outputs: &[usize],
        w: &mut [f64],
    ) -> Option<(f64, f64)> {
        let n = self.n;
        let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
        let k = Mat::<f64>::from_fn(n, n, |i, c| {
            let (a, b) = if i >= c { (i, c) } else { (c, i) };
            kf[b * n + a] + if i == c { noise } else { 0.0 }
        });
        let llt = k.llt(Side::Lower).ok()?;
        let l = llt.L();
        let logdet: f64 = (0..n).map(|i| 2.0 * l[(i, i)].ln()).sum();
        let inv = llt.inverse();
        let m = outputs.len() as f64;
        let (mut value, mut trace) = (0.0, 0.0);
        for c in 0..n {
            let col = inv.col(c);
            for (i, wi) in w[c * n + c..(c + 1) * n].iter_mut().enumerate() {
                *wi -= m * col[c + i];
            }
            trace -= m * col[c];
        }
        for &j in outputs {
            let yj = Mat::<f64>::from_fn(n, 1, |i, _| self.y[j][i]);
            let sol = llt.solve(&yj);
            let a: Vec<f64> = (0..n).map(|i| sol[(i, 0)]).collect();
            let fit: f64 = self.y[j].iter().zip(&a).map(|(y, a)| y * a).sum();
            value += -0.5 * fit - 0.5 * logdet - n as f64 * half_log_2pi;
            for c in 0..n {
                let ac = a[c];
                for (wi, &ai) in w[c * n + c..(c + 1) * n].iter_mut().zip(&a[c..]) {
                    *wi += ai * ac;
                }
            }
            trace += a.iter().map(|v| v * v).sum::<f64>();
        }
        // ∂K/∂log σ² = σ² I.
        Some((value, 0.5 * noise * trace))
    }

    /// Compute the noise groups on `threads` threads (1: on the caller's). Each extra thread
    /// holds its own `n × n` buffer; the result is the same up to the order of summation.
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = threads.max(1);
        self
    }

    /// The log marginal likelihood and its gradient with respect to the log parameters
    /// (module docs), or `None` where `K + σ² I` is not numerically positive definite (or the
    /// result is not finite).
    /// `None` too when `theta` does not have [`Likelihood::dim`] entries.
    pub fn value_and_gradient(&self, theta: &[f64]) -> Option<(f64, Vec<f64>)> {
        if theta.len() != self.dim() {
            return None;
        }
        let (n, dx, dy) = (self.n, self.dx, self.y.len());
        let q = if self.ard { dx } else { 1 };
        let slot = |d: usize| if self.ard { d } else { 0 };
        let p: Vec<f64> = (0..dx).map(|d| theta[slot(d)].exp()).collect();
        let s2 = theta[q].exp();
        // K_f = s² exp(-½ Σ_d p_d Δ_d²), lower triangle, column c at kf[c n + c .. (c + 1) n].
        let mut kf = vec![0.0; n * n];
        for c in 0..n {
            let col = &mut kf[c * n + c..(c + 1) * n];
            for (d, &pd) in p.iter().enumerate() {
                let xd = &self.input(d)[c..];
                let xc = xd[0];
                for (r, &xi) in col.iter_mut().zip(xd) {
                    let t = xi - xc;
                    *r += pd * t * t;
                }
            }
            for r in col.iter_mut() {
                *r = s2 * (-0.5 * *r).exp();
            }
        }
        let groups: Vec<Vec<usize>> = if self.noise_per_output {
            (0..dy).map(|j| vec![j]).collect()
        } else {
            vec![(0..dy).collect()]
        };
        let mut value = 0.0;
        let mut grad = vec![0.0; theta.len()];
        // W = Σ_j (α_j α_jᵀ - K_j⁻¹) over every output, lower triangle.
        let mut w = vec![0.0; n * n];
        let noise_of = |g: usize| theta[q + 1 + g].exp();
        let workers = self.threads.clamp(1, groups.len().max(1));
        if workers == 1 {
            for (g, outputs) in groups.iter().enumerate() {
                let (v, dn) = self.group(&kf, noise_of(g), outputs, &mut w)?;
                value += v;
                grad[q + 1 + g] += dn;
            }
        } else {
            // The groups dealt round-robin to the workers, each with its own W.
            let parts: Vec<Option<GroupPart>> = std::thread::scope(|s| {
                let handles: Vec<_> = (0..workers)
                    .map(|t| {
                        let (kf, groups) = (&kf, &groups);
                        s.spawn(move || {
                            let mut wt = vec![0.0; n * n];
                            let (mut v, mut dn) = (0.0, Vec::new());
                            for g in (t..groups.len()).step_by(workers) {
                                let (vg, dg) = self.group(kf, noise_of(g), &groups[g], &mut wt)?;
                                v += vg;
                                dn.push((g, dg));
                            }
                            Some((v, dn, wt))
                        })
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|h| h.join().ok().flatten())
                    .collect()
            });
            for part in parts {
                let (v, dn, wt) = part?;
                value += v;
                for (g, d) in dn {
                    grad[q + 1 + g] += d;
                }
                for (a, b) in w.iter_mut().zip(&wt) {
                    *a += b;
                }
            }
        }
        // ½ tr(W ∂K/∂θ) with M = W ∘ K_f: ∂K/∂log s² = K_f, ∂K/∂log p_d = K_f ∘ (-½ p_d Δ_d²).
        // Each off-diagonal entry stands for two.
        let mut dp = vec![0.0; dx];
        for c in 0..n {
            let mcol = &mut w[c * n + c..(c + 1) * n];
            for (i, (mi, &ki)) in mcol.iter_mut().zip(&kf[c * n + c..(c + 1) * n]).enumerate() {
                *mi *= ki * if i == 0 { 1.0 } else { 2.0 };
            }
            grad[q] += 0.5 * mcol.iter().sum::<f64>();
            for (d, acc) in dp.iter_mut().enumerate() {
                let xd = &self.input(d)[c..];
                *acc += weighted_sq_diff(mcol, xd, xd[0]);
            }
        }
        for (d, acc) in dp.iter().enumerate() {
            grad[slot(d)] += -0.25 * p[d] * acc;
        }
        // A factorisation that succeeded on a matrix this close to singular can still give
        // an infinite log determinant: treated as not positive definite.
        (value.is_finite() && grad.iter().all(|g| g.is_finite())).then_some((value, grad))
    }
}
