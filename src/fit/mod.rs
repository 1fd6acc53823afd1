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
//! one factorisation. The starts run on a prefix of the subset
//! ([`FitSettings::coarse_points`]), and the best is refined on all of it, so most
//! evaluations cost `O(m³)` with `m ≪ n`.
//!
//! The subset: at most [`FitSettings::max_points`] samples, drawn at random or by farthest-
//! point sampling in the inputs standardised per dimension ([`Subset`]).

mod likelihood;
mod subset;

use std::cell::{Cell, RefCell};
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use argmin::core::{CostFunction, Executor, Gradient, State};
use argmin::solver::linesearch::MoreThuenteLineSearch;
use argmin::solver::quasinewton::LBFGS;

use crate::error::InputError;
use crate::params::{Params, Precision};

pub use likelihood::Likelihood;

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
    /// Threads the noise groups are computed on (each one factorisation per evaluation): 1,
    /// the default, keeps the fit on the caller's thread (what the service's helper thread
    /// wants beside its learning thread); an offline fit may use every core. At least 1.
    pub threads: usize,
    /// Lower bound of each fitted noise level, as a share of its outputs' standard deviation
    /// over the subset (0: only the absolute bound 1e-5). Without it, a likelihood that an
    /// output's kernel does not quite fit can send that output's noise to zero: on the arm's
    /// exploration stream (noise 0.01 on every output) one output's fitted noise went to
    /// 1.5e-5, and the exact GP on 10⁴ samples with it was 4× worse than with the preset. At
    /// least 0, below 1. Default 0.01 (GPyTorch's default noise floor, 10⁻⁴ of a
    /// standardised output's variance).
    pub noise_floor: f64,
    /// The starts run on the first this many samples of the subset, and the best is refined
    /// on the whole subset (one search). At least 2; at or above `max_points` every start runs
    /// on the whole subset.
    pub coarse_points: usize,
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
            coarse_points: 250,
            noise_floor: 0.01,
            threads: 1,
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
        got: f64,
    },
    /// The inputs and the outputs differ in number.
    #[error("{inputs} inputs but {outputs} outputs")]
    LengthMismatch {
        /// Inputs given.
        inputs: usize,
        /// Outputs given.
        outputs: usize,
    },
    /// The fit was cancelled ([`fit_cancellable`]).
    #[error("cancelled")]
    Cancelled,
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
    /// L-BFGS iterations over all starts and the refinement.
    pub iterations: u64,
    /// Likelihood evaluations over all starts and the refinement.
    pub evaluations: u64,
    /// Of the iterations, the refinement's on the whole subset (0 without one).
    pub refine_iterations: u64,
    /// Of the evaluations, the refinement's on the whole subset (0 without one).
    pub refine_evaluations: u64,
    /// Samples in the subset.
    pub points: usize,
    /// Wall time of the fit.
    pub elapsed: Duration,
}

impl FitSettings {
    /// An upper bound of the memory [`fit`] holds at once on `samples` samples of `dx` inputs
    /// and `dy` outputs, in bytes: the copies of the samples and of the subset, and the
    /// likelihood's `n × n` matrices for `n = min(samples, max_points)`: the kernel and the
    /// gradient weights, plus for each noise group in flight (one per thread) `K + σ² I`, its
    /// Cholesky factor, its inverse and the factorisation's scratch (counted as two), and on
    /// a helper thread its own weights. Measured on one thread (tests/fit.rs), a fit peaks at
    /// about six `n × n` matrices; the bound counts seven. A caller that must not run out of
    /// memory checks it before the fit starts: `max_points` 1000 on one thread needs about
    /// 56 MB, 5000 about 1.4 GB.
    pub fn peak_bytes(&self, samples: usize, dx: usize, dy: usize) -> u64 {
        let n = samples.min(self.max_points) as u64;
        let threads = self.threads.max(1) as u64;
        let per_thread = if threads > 1 { 6 } else { 5 };
        let matrices = (2 + per_thread * threads)
            .saturating_mul(n)
            .saturating_mul(n)
            .saturating_mul(8);
        // Each row is its own `Vec`: its values and a 24-byte header.
        let row = (dx + dy) as u64 * 8 + 2 * 24;
        let rows = (samples as u64).saturating_add(n).saturating_mul(row);
        matrices.saturating_add(rows)
    }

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
            return bad("max_points", "at least 2", self.max_points as f64);
        }
        if self.restarts == 0 {
            return bad("restarts", "at least 1", 0.0);
        }
        if !(0.0..1.0).contains(&self.noise_floor) {
            return bad("noise_floor", "in [0, 1)", self.noise_floor);
        }
        if self.threads == 0 {
            return bad("threads", "at least 1", 0.0);
        }
        if self.coarse_points < 2 {
            return bad("coarse_points", "at least 2", self.coarse_points as f64);
        }
        if self.max_iters == 0 {
            return bad("max_iters", "at least 1", 0.0);
        }
        Ok(self)
    }
}

/// Bounds of the log parameters: precision (length-scales from 1e-2 to 1e3), signal variance,
/// noise variance.
const LOG_P: (f64, f64) = (-13.815_510_557_964_274, 9.210_340_371_976_184);
const LOG_S2: (f64, f64) = (-13.815_510_557_964_274, 13.815_510_557_964_274);
const LOG_N2: (f64, f64) = (-23.025_850_929_940_457, 9.210_340_371_976_184);

/// The starts' L-BFGS stops when the cost per sample and output changes by less than this
/// between iterations, or the gradient's norm falls below [`GRAD_TOLERANCE`]. Tight: a start
/// from an isotropic guess crosses plateaus (with 1e-6 a 21-input fit stopped on one, every
/// length-scale 1.15 and the likelihood 5400 nats short), and on the coarse prefix it is cheap.
const COARSE_TOLERANCE: f64 = 1e-9;
/// The refinement's, from the best start, near the optimum: 1e-6 per sample and output
/// (3e-3 nats over 1000 samples of 3 outputs). Measured on 1000 samples of 7 and 21 inputs, it
/// ends within 1e-3 nats of a search run to 1e-7 in a fifth of the evaluations.
const REFINE_TOLERANCE: f64 = 1e-6;
/// The error text of a cancelled search.
const CANCELLED: &str = "cancelled";
/// See [`COARSE_TOLERANCE`].
const GRAD_TOLERANCE: f64 = 1e-6;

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
    /// `1 / (n d_y)`: the cost is per sample and output, so steps and tolerances do not
    /// depend on the subset's size.
    scale: f64,
    last: RefCell<Option<Evaluation>>,
    evaluations: Rc<Cell<u64>>,
    /// Whether any evaluation was finite (the sentinel of the others is a cost, not a result).
    /// Shared, as the counter: a failed line search does not hand the problem back.
    finite: Rc<Cell<bool>>,
    /// Set from another thread to stop the search at the next evaluation.
    cancel: &'a AtomicBool,
}

impl Objective<'_> {
    fn eval(&self, u: &[f64]) -> Result<(f64, Vec<f64>), argmin::core::Error> {
        if self.cancel.load(Ordering::Relaxed) {
            return Err(argmin::core::Error::msg(CANCELLED));
        }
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
            Some(r) => {
                self.finite.set(true);
                r
            }
            // Not positive definite: a large cost with no slope; the line search backs off.
            None => (-1e300, vec![0.0; u.len()]),
        };
        let cost = -v * self.scale;
        let grad: Vec<f64> = g
            .iter()
            .zip(&dtheta)
            .map(|(gi, di)| -gi * di * self.scale)
            .collect();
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

/// A search's outcome (the best cost and unbounded parameters, or why it failed), its
/// iterations and its evaluations.
type Searched = (Result<(f64, Vec<f64>), String>, u64, u64);

/// One L-BFGS search from `u0` on `lik`: the best unbounded parameters and their cost (per
/// sample and output), the iterations and the evaluations, or the optimiser's error.
fn search(
    lik: &Likelihood,
    bounds: &[(f64, f64)],
    u0: Vec<f64>,
    max_iters: u64,
    tolerance: f64,
    cancel: &AtomicBool,
) -> Searched {
    let counter = Rc::new(Cell::new(0));
    let any_finite = Rc::new(Cell::new(false));
    let obj = Objective {
        lik,
        bounds: bounds.to_vec(),
        scale: 1.0 / (lik.points() * lik.outputs().max(1)) as f64,
        last: RefCell::new(None),
        evaluations: counter.clone(),
        finite: any_finite.clone(),
        cancel,
    };
    let solver = MoreThuenteLineSearch::new()
        .with_c(1e-4, 0.9)
        .map(|ls| LBFGS::new(ls, 10))
        .and_then(|s| s.with_tolerance_grad(GRAD_TOLERANCE))
        .and_then(|s| s.with_tolerance_cost(tolerance));
    let solver = match solver {
        Ok(s) => s,
        Err(e) => return (Err(e.to_string()), 0, 0),
    };
    let run = Executor::new(obj, solver)
        .configure(|s| s.param(u0).max_iters(max_iters))
        .run();
    let evaluations = counter.get();
    match run {
        Ok(res) => {
            let st = res.state();
            let iterations = st.get_iter();
            let finite = any_finite.get();
            match st.get_best_param() {
                Some(u) if finite && st.get_best_cost().is_finite() => {
                    (Ok((st.get_best_cost(), u.clone())), iterations, evaluations)
                }
                _ => (
                    Err("the likelihood was never finite".into()),
                    iterations,
                    evaluations,
                ),
            }
        }
        Err(e) => (Err(e.to_string()), 0, evaluations),
    }
}

/// Fit the precision, signal variance and noise of `base` to the samples `(x[i], y[i])` by
/// maximum marginal likelihood (module docs). The other fields of `base` are kept; its
/// dimensions must match the samples. The result's parameters pass [`Params::check`].
///
/// Two stages: every start runs on the first [`FitSettings::coarse_points`] samples of the
/// subset (cheap, `O(m³)`), and the best of them is refined on the whole subset.
pub fn fit<X: AsRef<[f64]>, Y: AsRef<[f64]>>(
    base: &Params,
    x: &[X],
    y: &[Y],
    settings: &FitSettings,
) -> Result<Fitted, FitError> {
    fit_cancellable(base, x, y, settings, &AtomicBool::new(false))
}

/// [`fit`], stopped with [`FitError::Cancelled`] at the next likelihood evaluation once
/// `cancel` is set (from another thread: the service abandons a refit this way).
pub fn fit_cancellable<X: AsRef<[f64]>, Y: AsRef<[f64]>>(
    base: &Params,
    x: &[X],
    y: &[Y],
    settings: &FitSettings,
    cancel: &AtomicBool,
) -> Result<Fitted, FitError> {
    let t0 = Instant::now();
    settings.check()?;
    let (dx, dy) = (base.input_dim, base.output_dim);
    let need = 2;
    if y.len() != x.len() {
        return Err(FitError::LengthMismatch {
            inputs: x.len(),
            outputs: y.len(),
        });
    }
    if x.len() < need {
        return Err(FitError::TooFewPoints { got: x.len(), need });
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
    let idx = subset::choose(&all, settings.max_points, settings.subset);
    let xs: Vec<Vec<f64>> = idx.iter().map(|&i| all[i].clone()).collect();
    let ys: Vec<Vec<f64>> = idx.iter().map(|&i| y[i].as_ref().to_vec()).collect();
    let lik = Likelihood::new(xs, &ys, settings.ard, settings.noise_per_output)
        .with_threads(settings.threads);
    let coarse =
        (settings.coarse_points < lik.points()).then(|| lik.prefix(settings.coarse_points));
    let q = if settings.ard { dx } else { 1 };
    let g = if settings.noise_per_output { dy } else { 1 };
    // The first start from the data: length-scales the inputs' spreads, the signal the
    // outputs' variance, the noise a tenth of it.
    let xvar: Vec<f64> = (0..dx)
        .map(|d| subset::mean_var(lik.input(d).iter().copied()).1.max(1e-12))
        .collect();
    let yvar: Vec<f64> = (0..dy)
        .map(|j| {
            subset::mean_var(lik.output(j).iter().copied())
                .1
                .max(1e-300)
        })
        .collect();
    let ymean_var = yvar.iter().sum::<f64>() / dy as f64;
    // Each noise level at least `noise_floor` of its outputs' standard deviation.
    let noise_bounds = |v: f64| {
        let lo = (settings.noise_floor * settings.noise_floor * v)
            .max(LOG_N2.0.exp())
            .ln();
        (lo, LOG_N2.1.max(lo + 1.0))
    };
    let bounds: Vec<(f64, f64)> = std::iter::repeat_n(LOG_P, q)
        .chain([LOG_S2])
        .chain(if settings.noise_per_output {
            yvar.iter().map(|&v| noise_bounds(v)).collect::<Vec<_>>()
        } else {
            vec![noise_bounds(ymean_var)]
        })
        .collect();
    debug_assert_eq!(bounds.len(), q + 1 + g);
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
    // The coarse stage shares one noise among the outputs (one factorisation per evaluation
    // instead of d_y); the refinement starts every output's noise from the shared one.
    let share = coarse.is_some() && settings.noise_per_output && dy > 1;
    let coarse = coarse.map(|c| if share { c.with_shared_noise() } else { c });
    let (first_bounds, first_start) = if share {
        let mut b = bounds[..=q].to_vec();
        b.push(noise_bounds(ymean_var));
        let mut s0 = start[..=q].to_vec();
        s0.push((0.1 * ymean_var).ln());
        (b, s0)
    } else {
        (bounds.clone(), start.clone())
    };
    let first_stage = coarse.as_ref().unwrap_or(&lik);
    let mut rng = settings.seed;
    let (mut best, mut iterations, mut evaluations, mut last_err) = (None, 0u64, 0u64, None);
    for restart in 0..settings.restarts {
        let u0: Vec<f64> = first_start
            .iter()
            .zip(&first_bounds)
            .map(|(&t, &(lo, hi))| {
                let jitter = if restart == 0 {
                    0.0
                } else {
                    3.0 * (subset::uniform(&mut rng) - 0.5)
                };
                unbounded((t + jitter).clamp(lo + 1e-6, hi - 1e-6), (lo, hi))
            })
            .collect();
        let (res, it, ev) = search(
            first_stage,
            &first_bounds,
            u0,
            settings.max_iters,
            COARSE_TOLERANCE,
            cancel,
        );
        iterations += it;
        evaluations += ev;
        match res {
            Ok((cost, u))
                if best
                    .as_ref()
                    .is_none_or(|(c, _): &(f64, Vec<f64>)| cost < *c) =>
            {
                best = Some((cost, u));
            }
            Ok(_) => {}
            Err(e) => last_err = Some(e),
        }
    }
    if cancel.load(Ordering::Relaxed) {
        return Err(FitError::Cancelled);
    }
    let Some((_, u_first)) = best else {
        return Err(FitError::NoConvergence(
            last_err.unwrap_or_else(|| "the likelihood was never finite".into()),
        ));
    };
    let mut u = if share {
        let theta: Vec<f64> = u_first
            .iter()
            .zip(&first_bounds)
            .map(|(&ui, &b)| bounded(ui, b).0)
            .collect();
        (0..bounds.len())
            .map(|k| {
                let (lo, hi) = bounds[k];
                let t = theta[k.min(q + 1)];
                unbounded(t.clamp(lo + 1e-6, hi - 1e-6), (lo, hi))
            })
            .collect()
    } else {
        u_first
    };
    let (mut refine_iterations, mut refine_evaluations) = (0, 0);
    if coarse.is_some() {
        let (res, it, ev) = search(
            &lik,
            &bounds,
            u.clone(),
            settings.max_iters,
            REFINE_TOLERANCE,
            cancel,
        );
        (refine_iterations, refine_evaluations) = (it, ev);
        iterations += it;
        evaluations += ev;
        // A refinement that fails keeps the coarse stage's answer.
        if let Ok((_, refined)) = res {
            u = refined;
        }
        if cancel.load(Ordering::Relaxed) {
            return Err(FitError::Cancelled);
        }
    }
    let theta: Vec<f64> = u
        .iter()
        .zip(&bounds)
        .map(|(&ui, &b)| bounded(ui, b).0)
        .collect();
    let Some((log_likelihood, _)) = lik.value_and_gradient(&theta) else {
        return Err(FitError::NoConvergence(
            "the fitted kernel is not positive definite on the whole subset".into(),
        ));
    };
    evaluations += 1;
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
        log_likelihood,
        iterations,
        evaluations,
        refine_iterations,
        refine_evaluations,
        points: lik.points(),
        elapsed: t0.elapsed(),
    })
}

/// Indices of a [`Subset`] of `x` of at most `max` samples, in the order they were drawn
/// (exposed for measuring which choice fits better).
pub fn subset_indices<X: AsRef<[f64]>>(x: &[X], max: usize, how: Subset) -> Vec<usize> {
    let all: Vec<Vec<f64>> = x.iter().map(|r| r.as_ref().to_vec()).collect();
    subset::choose(&all, max, how)
}
