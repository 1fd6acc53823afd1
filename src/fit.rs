//! Hyperparameters from data (the paper's first future-work item, Section V): the kernel's
//! precision `P` (ARD diagonal or isotropic), the signal variance `s²` and the noise `σ_ε`
//! (shared or one per output) that maximise the exact GP's log marginal likelihood on a
//! subset of the samples.
//!
//! For outputs `j` sharing the kernel `K(x,x') = s² exp(-½ Σ_d p_d (x_d - x'_d)²)` (Eq. 8
//! with `P = diag(p)`) and independent noise, with zero prior mean as the model has,
//!
//! `log p(Y) = Σ_j [ -½ y_jᵀ K_j⁻¹ y_j - ½ log |K_j| - n/2 log 2π ]`, `K_j = K + σ_j² I`,
//!
//! and, for any hyperparameter `θ`, `∂/∂θ = Σ_j ½ tr((α_j α_jᵀ - K_j⁻¹) ∂K_j/∂θ)` with
//! `α_j = K_j⁻¹ y_j` (Rasmussen & Williams, Eq. 5.9). The parameters are searched in log
//! space, each within bounds through a logistic map, by L-BFGS (`argmin`) from several
//! starts; the Cholesky factors and inverses are faer's. Outputs with the same noise share
//! one factorisation.
//!
//! The subset: at most [`FitSettings::max_points`] samples, drawn at random or by farthest-
//! point sampling in the inputs standardised per dimension ([`Subset`]).

use std::cell::{Cell, RefCell};
use std::rc::Rc;

use argmin::core::{CostFunction, Executor, Gradient, State};
use argmin::solver::linesearch::MoreThuenteLineSearch;
use argmin::solver::quasinewton::LBFGS;
use faer::linalg::solvers::{DenseSolveCore, Solve};
use faer::{Mat, Side};

use crate::error::InputError;
use crate::params::{Params, Precision};

/// How the subset of samples the likelihood is computed on is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Subset {
    /// Uniformly at random without replacement (seeded).
    Random {
        /// Seed of the draw.
        seed: u64,
    },
    /// Farthest-point sampling in the inputs standardised per dimension: each next point is
    /// the one farthest from those chosen (spreads the subset over the visited region).
    Farthest,
}

/// Settings of [`fit`], unchecked; [`FitSettings::check`] validates them.
#[derive(Debug, Clone, PartialEq)]
pub struct FitSettings {
    /// Largest subset the likelihood is computed on (`O(n³)` per evaluation). At least 2.
    pub max_points: usize,
    /// How the subset is chosen when there are more samples.
    pub subset: Subset,
    /// One precision per input dimension (ARD) or one for all (isotropic).
    pub ard: bool,
    /// One noise level per output, or one shared by all.
    pub noise_per_output: bool,
    /// Starts of the search (the first from the data's scales, the others perturbed). At
    /// least 1.
    pub restarts: usize,
    /// L-BFGS iterations per start. At least 1.
    pub max_iters: u64,
    /// Seed of the perturbed starts.
    pub seed: u64,
}

impl Default for FitSettings {
    fn default() -> Self {
        Self {
            max_points: 1000,
            subset: Subset::Random { seed: 1 },
            ard: true,
            noise_per_output: true,
            restarts: 3,
            max_iters: 100,
            seed: 7,
        }
    }
}

/// Why [`fit`] refused its input or failed. Nothing is returned then.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum FitError {
    /// Fewer samples than the fit needs.
    #[error("{got} samples, a fit needs at least {need}")]
    TooFewPoints {
        /// Samples given.
        got: usize,
        /// Samples needed.
        need: usize,
    },
    /// Sample `row` has the wrong length or a non-finite or too large value.
    #[error("sample {row}: {source}")]
    Input {
        /// Row, from 0.
        row: usize,
        /// What is wrong with it.
        #[source]
        source: InputError,
    },
    /// An output is the same in every sample: its noise and scale cannot be told apart.
    #[error("output {output} is constant ({value}) over the samples")]
    ConstantOutput {
        /// The output.
        output: usize,
        /// Its value.
        value: f64,
    },
    /// A setting is out of range.
    #[error("fit setting `{name}` must be {expected}, got {got}")]
    Setting {
        /// The setting.
        name: &'static str,
        /// What it must be.
        expected: &'static str,
        /// The value given.
        got: u64,
    },
    /// Every start of the search failed (the Gram matrix was never positive definite, or the
    /// optimiser stopped with an error).
    #[error("no start of the search converged: {0}")]
    NoConvergence(String),
}

/// The outcome of [`fit`].
#[derive(Debug, Clone, PartialEq)]
pub struct Fitted {
    /// The base parameters with the fitted precision, signal variance and noise.
    pub params: Params,
    /// The log marginal likelihood at the fitted parameters, on the subset.
    pub log_likelihood: f64,
    /// L-BFGS iterations over all starts.
    pub iterations: u64,
    /// Likelihood evaluations over all starts.
    pub evaluations: u64,
    /// Samples in the subset.
    pub points: usize,
}

impl FitSettings {
    /// Validate the settings.
    pub fn check(&self) -> Result<&Self, FitError> {
        let bad = |name, expected, got| {
            Err(FitError::Setting {
                name,
                expected,
                got,
            })
        };
        if self.max_points < 2 {
            return bad("max_points", "at least 2", self.max_points as u64);
        }
        if self.restarts == 0 {
            return bad("restarts", "at least 1", 0);
        }
        if self.max_iters == 0 {
            return bad("max_iters", "at least 1", 0);
        }
        Ok(self)
    }
}

/// Bounds of the log parameters: precision (length-scales from 1e-2 to 1e3), signal variance,
/// noise variance.
const LOG_P: (f64, f64) = (-13.815_510_557_964_274, 9.210_340_371_976_184);
const LOG_S2: (f64, f64) = (-13.815_510_557_964_274, 13.815_510_557_964_274);
const LOG_N2: (f64, f64) = (-23.025_850_929_940_457, 9.210_340_371_976_184);

/// The likelihood on a subset, as a function of the log parameters
/// `[log p_1 … log p_q, log s², log σ²_1 … log σ²_g]` (`q` = `d_x` with ARD, else 1; `g` =
/// `d_y` with one noise per output, else 1).
#[derive(Debug, Clone)]
pub struct Likelihood {
    x: Vec<Vec<f64>>,
    /// Per output, its values over the subset.
    y: Vec<Vec<f64>>,
    ard: bool,
    noise_per_output: bool,
}

impl Likelihood {
    /// The likelihood of `y` (rows of `d_y`) at `x` (rows of `d_x`).
    pub fn new(x: Vec<Vec<f64>>, y: &[Vec<f64>], ard: bool, noise_per_output: bool) -> Self {
        let dy = y.first().map_or(0, Vec::len);
        let cols = (0..dy).map(|j| y.iter().map(|r| r[j]).collect()).collect();
        Self {
            x,
            y: cols,
            ard,
            noise_per_output,
        }
    }

    fn dx(&self) -> usize {
        self.x.first().map_or(0, Vec::len)
    }

    /// Number of log parameters.
    pub fn dim(&self) -> usize {
        let q = if self.ard { self.dx() } else { 1 };
        let g = if self.noise_per_output {
            self.y.len()
        } else {
            1
        };
        q + 1 + g
    }

    /// The log marginal likelihood and its gradient with respect to the log parameters
    /// (module docs), or `None` where `K + σ² I` is not numerically positive definite.
    pub fn value_and_gradient(&self, theta: &[f64]) -> Option<(f64, Vec<f64>)> {
        let (n, dx, dy) = (self.x.len(), self.dx(), self.y.len());
        let q = if self.ard { dx } else { 1 };
        let p: Vec<f64> = (0..dx)
            .map(|d| theta[if self.ard { d } else { 0 }].exp())
            .collect();
        let s2 = theta[q].exp();
        let kf = Mat::<f64>::from_fn(n, n, |i, k| {
            let r: f64 = (0..dx)
                .map(|d| p[d] * (self.x[i][d] - self.x[k][d]).powi(2))
                .sum();
            s2 * (-0.5 * r).exp()
        });
        let groups: Vec<Vec<usize>> = if self.noise_per_output {
            (0..dy).map(|j| vec![j]).collect()
        } else {
            vec![(0..dy).collect()]
        };
        let mut value = 0.0;
        let mut grad = vec![0.0; theta.len()];
        for (g, outputs) in groups.iter().enumerate() {
            let noise = theta[q + 1 + g].exp();
            let k = Mat::<f64>::from_fn(n, n, |i, c| kf[(i, c)] + if i == c { noise } else { 0.0 });
            let llt = k.llt(Side::Lower).ok()?;
            let l = llt.L();
            let logdet: f64 = (0..n).map(|i| 2.0 * l[(i, i)].ln()).sum();
            let inv = llt.inverse();
            // W = Σ_j α_j α_jᵀ - m K⁻¹ over this group's m outputs.
            let mut w = Mat::<f64>::from_fn(n, n, |i, c| -(outputs.len() as f64) * inv[(i, c)]);
            for &j in outputs {
                let yj = Mat::<f64>::from_fn(n, 1, |i, _| self.y[j][i]);
                let a = llt.solve(&yj);
                let fit: f64 = (0..n).map(|i| self.y[j][i] * a[(i, 0)]).sum();
                value +=
                    -0.5 * fit - 0.5 * logdet - 0.5 * n as f64 * (2.0 * std::f64::consts::PI).ln();
                for i in 0..n {
                    for c in 0..n {
                        w[(i, c)] += a[(i, 0)] * a[(c, 0)];
                    }
                }
            }
            // ½ tr(W ∂K/∂θ): ∂K/∂log s² = K_f, ∂K/∂log p_d = K_f ∘ (-½ p_d Δ_d²),
            // ∂K/∂log σ² = σ² I.
            for i in 0..n {
                for c in 0..n {
                    let wk = 0.5 * w[(i, c)] * kf[(i, c)];
                    grad[q] += wk;
                    for d in 0..dx {
                        let t = -0.5 * p[d] * (self.x[i][d] - self.x[c][d]).powi(2);
                        grad[if self.ard { d } else { 0 }] += wk * t;
                    }
                }
            }
            grad[q + 1 + g] += 0.5 * noise * (0..n).map(|i| w[(i, i)]).sum::<f64>();
        }
        Some((value, grad))
    }
}

/// The bounded log parameters from unbounded ones (a logistic map onto each interval), and
/// the map's derivative.
fn bounded(u: f64, (lo, hi): (f64, f64)) -> (f64, f64) {
    let s = 1.0 / (1.0 + (-u).exp());
    (lo + (hi - lo) * s, (hi - lo) * s * (1.0 - s))
}

fn unbounded(theta: f64, (lo, hi): (f64, f64)) -> f64 {
    let s = ((theta - lo) / (hi - lo)).clamp(1e-12, 1.0 - 1e-12);
    (s / (1.0 - s)).ln()
}

/// One evaluation: the parameters' bits, the cost and its gradient.
type Evaluation = (Vec<u64>, f64, Vec<f64>);

/// The negative likelihood over unbounded parameters, for argmin (the last evaluation is kept,
/// since argmin asks the cost and the gradient at the same point separately).
struct Objective<'a> {
    lik: &'a Likelihood,
    bounds: Vec<(f64, f64)>,
    last: RefCell<Option<Evaluation>>,
    evaluations: Rc<Cell<u64>>,
}

impl Objective<'_> {
    fn eval(&self, u: &[f64]) -> Result<(f64, Vec<f64>), argmin::core::Error> {
        let key: Vec<u64> = u.iter().map(|v| v.to_bits()).collect();
        if let Some((k, v, g)) = self.last.borrow().as_ref() {
            if *k == key {
                return Ok((*v, g.clone()));
            }
        }
        let (theta, dtheta): (Vec<f64>, Vec<f64>) = u
            .iter()
            .zip(&self.bounds)
            .map(|(&ui, &b)| bounded(ui, b))
            .unzip();
        self.evaluations.set(self.evaluations.get() + 1);
        let (v, g) = match self.lik.value_and_gradient(&theta) {
            Some(r) => r,
            // Not positive definite: a large cost with no slope; the line search backs off.
            None => (-1e300, vec![0.0; u.len()]),
        };
        let cost = -v;
        let grad: Vec<f64> = g.iter().zip(&dtheta).map(|(gi, di)| -gi * di).collect();
        *self.last.borrow_mut() = Some((key, cost, grad.clone()));
        Ok((cost, grad))
    }
}

impl CostFunction for Objective<'_> {
    type Param = Vec<f64>;
    type Output = f64;

    fn cost(&self, u: &Vec<f64>) -> Result<f64, argmin::core::Error> {
        self.eval(u).map(|r| r.0)
    }
}

impl Gradient for Objective<'_> {
    type Param = Vec<f64>;
    type Gradient = Vec<f64>;

    fn gradient(&self, u: &Vec<f64>) -> Result<Vec<f64>, argmin::core::Error> {
        self.eval(u).map(|r| r.1)
    }
}

/// splitmix64, for the subset and the perturbed starts (no random-number crate in the core).
fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn uniform(state: &mut u64) -> f64 {
    (splitmix(state) >> 11) as f64 / (1u64 << 53) as f64
}

fn mean_var(v: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let n = v.clone().count().max(1) as f64;
    let m = v.clone().sum::<f64>() / n;
    (m, v.map(|a| (a - m) * (a - m)).sum::<f64>() / n)
}

/// The indices of the subset (all of them when there are at most `max` samples).
fn choose(x: &[Vec<f64>], max: usize, how: Subset) -> Vec<usize> {
    let n = x.len();
    if n <= max {
        return (0..n).collect();
    }
    match how {
        Subset::Random { seed } => {
            // A partial Fisher–Yates shuffle.
            let mut idx: Vec<usize> = (0..n).collect();
            let mut s = seed;
            for i in 0..max {
                let j = i + (splitmix(&mut s) % (n - i) as u64) as usize;
                idx.swap(i, j);
            }
            idx.truncate(max);
            idx
        }
        Subset::Farthest => {
            let dx = x[0].len();
            let scale: Vec<f64> = (0..dx)
                .map(|d| mean_var(x.iter().map(|r| r[d])).1.sqrt().max(1e-12))
                .collect();
            let dist = |a: &[f64], b: &[f64]| -> f64 {
                (0..dx).map(|d| ((a[d] - b[d]) / scale[d]).powi(2)).sum()
            };
            let mut chosen = vec![0usize];
            let mut near: Vec<f64> = x.iter().map(|r| dist(r, &x[0])).collect();
            while chosen.len() < max {
                let (far, _) =
                    near.iter()
                        .enumerate()
                        .fold((0, -1.0), |b, (i, &v)| if v > b.1 { (i, v) } else { b });
                chosen.push(far);
                for (i, r) in x.iter().enumerate() {
                    near[i] = near[i].min(dist(r, &x[far]));
                }
            }
            chosen
        }
    }
}

/// Fit the precision, signal variance and noise of `base` to the samples `(x[i], y[i])` by
/// maximum marginal likelihood (module docs). The other fields of `base` are kept; its
/// dimensions must match the samples. The result's parameters pass [`Params::check`].
pub fn fit<X: AsRef<[f64]>, Y: AsRef<[f64]>>(
    base: &Params,
    x: &[X],
    y: &[Y],
    settings: &FitSettings,
) -> Result<Fitted, FitError> {
    settings.check()?;
    let (dx, dy) = (base.input_dim, base.output_dim);
    let need = 2;
    if x.len() < need || y.len() != x.len() {
        return Err(FitError::TooFewPoints {
            got: x.len().min(y.len()),
            need,
        });
    }
    for (row, (xi, yi)) in x.iter().zip(y).enumerate() {
        crate::check_sample(xi.as_ref(), yi.as_ref(), dx, dy)
            .map_err(|source| FitError::Input { row, source })?;
    }
    for j in 0..dy {
        let first = y[0].as_ref()[j];
        if y.iter().all(|r| r.as_ref()[j] == first) {
            return Err(FitError::ConstantOutput {
                output: j,
                value: first,
            });
        }
    }
    let all: Vec<Vec<f64>> = x.iter().map(|r| r.as_ref().to_vec()).collect();
    let idx = choose(&all, settings.max_points, settings.subset);
    let xs: Vec<Vec<f64>> = idx.iter().map(|&i| all[i].clone()).collect();
    let ys: Vec<Vec<f64>> = idx.iter().map(|&i| y[i].as_ref().to_vec()).collect();
    let lik = Likelihood::new(xs, &ys, settings.ard, settings.noise_per_output);
    let q = if settings.ard { dx } else { 1 };
    let g = if settings.noise_per_output { dy } else { 1 };
    let bounds: Vec<(f64, f64)> = std::iter::repeat_n(LOG_P, q)
        .chain([LOG_S2])
        .chain(std::iter::repeat_n(LOG_N2, g))
        .collect();
    // The first start from the data: length-scales the inputs' spreads, the signal the
    // outputs' variance, the noise a tenth of it.
    let xvar: Vec<f64> = (0..dx)
        .map(|d| mean_var(lik.x.iter().map(|r| r[d])).1.max(1e-12))
        .collect();
    let yvar: Vec<f64> = lik
        .y
        .iter()
        .map(|c| mean_var(c.iter().copied()).1)
        .collect();
    let ymean_var = yvar.iter().sum::<f64>() / dy as f64;
    let mut start = Vec::with_capacity(bounds.len());
    if settings.ard {
        start.extend(xvar.iter().map(|v| -v.ln()));
    } else {
        start.push(-(xvar.iter().sum::<f64>() / dx as f64).ln());
    }
    start.push(ymean_var.ln());
    if settings.noise_per_output {
        start.extend(yvar.iter().map(|v| (0.1 * v).ln()));
    } else {
        start.push((0.1 * ymean_var).ln());
    }
    let mut rng = settings.seed;
    let (mut best, mut iterations, mut evaluations, mut last_err) = (None, 0u64, 0u64, None);
    for restart in 0..settings.restarts {
        let theta0: Vec<f64> = start
            .iter()
            .zip(&bounds)
            .map(|(&t, &(lo, hi))| {
                let jitter = if restart == 0 {
                    0.0
                } else {
                    3.0 * (uniform(&mut rng) - 0.5)
                };
                (t + jitter).clamp(lo + 1e-6, hi - 1e-6)
            })
            .collect();
        let u0: Vec<f64> = theta0
            .iter()
            .zip(&bounds)
            .map(|(&t, &b)| unbounded(t, b))
            .collect();
        let counter = Rc::new(Cell::new(0));
        let obj = Objective {
            lik: &lik,
            bounds: bounds.clone(),
            last: RefCell::new(None),
            evaluations: counter.clone(),
        };
        let solver = MoreThuenteLineSearch::new()
            .with_c(1e-4, 0.9)
            .map(|ls| LBFGS::new(ls, 10));
        let solver = match solver.and_then(|s| s.with_tolerance_grad(1e-6)) {
            Ok(s) => s,
            Err(e) => {
                last_err = Some(e.to_string());
                continue;
            }
        };
        let run = Executor::new(obj, solver)
            .configure(|s| s.param(u0).max_iters(settings.max_iters))
            .run();
        evaluations += counter.get();
        match run {
            Ok(res) => {
                let st = res.state();
                iterations += st.get_iter();
                let (Some(u), cost) = (st.get_best_param(), st.get_best_cost()) else {
                    continue;
                };
                if cost.is_finite()
                    && best
                        .as_ref()
                        .is_none_or(|(c, _): &(f64, Vec<f64>)| cost < *c)
                {
                    best = Some((cost, u.clone()));
                }
            }
            Err(e) => last_err = Some(e.to_string()),
        }
    }
    let Some((cost, u)) = best.filter(|(c, _)| *c < 1e299) else {
        return Err(FitError::NoConvergence(
            last_err.unwrap_or_else(|| "the likelihood was never finite".into()),
        ));
    };
    let theta: Vec<f64> = u
        .iter()
        .zip(&bounds)
        .map(|(&ui, &b)| bounded(ui, b).0)
        .collect();
    let precision = if settings.ard {
        Precision::Diagonal(theta[..dx].iter().map(|t| t.exp()).collect())
    } else {
        Precision::Isotropic(theta[0].exp())
    };
    let noise_std = theta[q + 1..].iter().map(|t| (t.exp()).sqrt()).collect();
    Ok(Fitted {
        params: Params {
            precision,
            signal_var: theta[q].exp(),
            noise_std,
            ..base.clone()
        },
        log_likelihood: -cost,
        iterations,
        evaluations,
        points: lik.x.len(),
    })
}

/// Indices of a [`Subset`] of `x` of at most `max` samples (exposed for measuring which choice
/// fits better).
pub fn subset_indices<X: AsRef<[f64]>>(x: &[X], max: usize, how: Subset) -> Vec<usize> {
    let all: Vec<Vec<f64>> = x.iter().map(|r| r.as_ref().to_vec()).collect();
    choose(&all, max, how)
}
