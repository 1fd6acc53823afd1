//! # lsogp — Localized Sparse Online Gaussian Process
//!
//! An online model learner for learning-based robot control, after *Learning-Based Robot
//! Control with Localized Sparse Online Gaussian Process* (LSOGP). A robot streams samples
//! `(x, y)` (control input, noisy observed output); the learner builds the unknown model at a
//! bounded cost per sample and answers predictions and Jacobians, which a controller uses for a
//! damped-least-squares step (Eqs. 21–22).
//!
//! ## Design
//! - [`sogp`] — one local model, the sparse online GP of Algorithm 1: a basis set of at most
//!   `r_max` points with coefficients `α`, covariance correction `Ω` and `Q = K⁻¹`, all updated
//!   in `O(R²)` per sample (add, project, prune). Multi-output: the basis set is shared by all
//!   outputs, `α` has a column per output, and one `Ω` serves all outputs with equal noise.
//! - [`tree`] — the tree of local models. [`Topology::Tree`] is the paper's Algorithm 2
//!   (data route to the nearest local model in the kernel metric; a significant datum at a
//!   full leaf spawns a sibling or splits the leaf). [`Topology::Split`] splits a full leaf at
//!   the median of its points' spread into two children that inherit what it learned, built
//!   a few `O(R²)` operations per sample, with smooth gates across each cut. Prediction by the
//!   nearest leaf (the paper), a product of nearby experts, or the gate blend.
//! - [`kernel`] — the RBF kernel (Eq. 8) with a diagonal or full precision `P`; the model works
//!   in metric coordinates `z = W x` so every kernel entry is `O(d_x)`.
//! - [`params`] — unchecked [`Params`] → [`Params::check`] → [`ValidParams`]; only valid
//!   parameters build a model. Table I presets [`Params::mecanum`] and [`Params::arm`].
//! - [`learner`] — the [`Learner`] trait a control loop is written against, the whole seam
//!   between a loop and a transport (learn, predict, jacobian, and as default methods the
//!   query timing, the model size, availability, resync, stop and the per-call timeout);
//!   errors say what they mean through [`LearnerError::kind`]. [`LocalLearner`] implements
//!   it in process, the IPC client (crate `lsogp-client`) remotely, and the conformance
//!   suite (crate `lsogp-testkit`) holds them to the same answers and errors.
//! - [`check_sample`] / [`check_input`] — the one input check ([`InputError`]), run by the
//!   model, by `LocalLearner` and by the IPC client before it sends anything.
//! - [`prior`] — a prior mean `m(x)` with its Jacobian: [`WithPrior`] wraps any [`Learner`]
//!   to learn the residual `y − m(x)` and answer `m(x)` plus it (in process, or around a
//!   transport's client, which then subtracts and adds the prior on the robot's side).
//! - [`fit`] — hyperparameters from data: the precision (ARD or isotropic), signal variance
//!   and noise that maximise the exact GP's log marginal likelihood on a subset, with the
//!   analytic gradient, L-BFGS (`argmin`) from several starts and faer's Cholesky.
//! - `persist` (feature `serde`) — snapshot and restore of the whole tree, compact binary or
//!   JSON, bit-exact.
//!
//! This crate does no I/O and has no IPC dependency. `learn`, `predict` and `jacobian` do not
//! allocate once a leaf has reached its working size: matrices grow geometrically up to
//! `r_max + 1` and query scratch lives in a caller-owned [`Workspace`].
//!
//! Bad input (wrong dimensions, NaN/±Inf) returns a typed error and leaves the model untouched.
//!
//! ```
//! use lsogp::{Lsogp, Params, Workspace};
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let mut model = Lsogp::new(Params::arm().check()?);
//! for t in 0..200 {
//!     let q: Vec<f64> = (0..7).map(|i| ((t * 7 + i) as f64 * 0.37).sin()).collect();
//!     let y = [q[0].cos(), q[1].sin(), q[2] * 0.5];
//!     model.learn(&q, &y)?;
//! }
//! let mut ws = Workspace::new(&model);
//! let (mut mean, mut var) = ([0.0; 3], [0.0; 3]);
//! model.predict(&[0.1; 7], &mut ws, &mut mean, &mut var)?;
//! assert!(var.iter().all(|v| (0.0..=1.0).contains(v)));
//! # Ok(()) }
//! ```
#![warn(missing_docs)]
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

#[cfg(feature = "toml")]
pub mod config;
pub mod error;
pub mod fit;
mod input;
pub mod kernel;
pub mod learner;
pub(crate) mod linalg;
pub mod params;
#[cfg(feature = "serde")]
mod persist;
pub mod prior;
mod repair;
pub mod sogp;
mod surprise;
pub mod tree;

#[cfg(feature = "serde")]
pub use error::RestoreError;
pub use error::{InputError, LearnError, ParamError, PredictError, Which};
pub use input::{check_input, check_sample};
pub use kernel::Kernel;
pub use learner::{
    ErrorKind, Estimate, Learner, LearnerError, LocalLearner, ModelSize, QueryTiming,
};
pub use params::{
    ChildInit, Forgetting, Params, Precision, PredictionMode, Reclaim, SplitDirection, Topology,
    ValidParams,
};
pub use prior::{FnPrior, PriorMean, WithPrior};
pub use sogp::LeafCounters;
pub use tree::{Budget, Cut, LeafView, LearnOutcome, Lsogp, Stats, Surprise, Workspace};

#[doc(hidden)]
pub mod __bench {
    //! Internals exposed for the criterion benchmarks only; not a stable API.
    pub use crate::linalg::{dot, symv, syr, syr2};
}
