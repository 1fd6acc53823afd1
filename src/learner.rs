//! The [`Learner`] trait: the one interface a control loop is written against, implemented by
//! the in-process model ([`LocalLearner`]) here and by the IPC client in `lsogp-client`, so
//! the same loop runs in one process or next to a learner service.
//!
//! There is no `Send` bound: iceoryx2 ports are not `Send`, and a control loop owns its learner.

use crate::error::{LearnError, PredictError};
use crate::tree::{Lsogp, Workspace};

/// Caller-owned answer buffers for [`Learner::predict`] and [`Learner::jacobian`], allocated
/// once (see [`Estimate::new`]) and reused every iteration.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    /// Posterior mean per output, `d_y`.
    pub mean: Vec<f64>,
    /// Latent (noise-free) posterior variance per output, `d_y`.
    pub var: Vec<f64>,
    /// Jacobian of the mean, `d_y × d_x` row-major: `jacobian[j·d_x + i] = ∂μⱼ/∂xᵢ`.
    pub jacobian: Vec<f64>,
    /// Gradient of each output's variance, `d_y × d_x` row-major.
    pub var_grad: Vec<f64>,
}

impl Estimate {
    /// Zeroed buffers for a model with `input_dim` inputs and `output_dim` outputs.
    pub fn new(input_dim: usize, output_dim: usize) -> Self {
        Self {
            mean: vec![0.0; output_dim],
            var: vec![0.0; output_dim],
            jacobian: vec![0.0; input_dim * output_dim],
            var_grad: vec![0.0; input_dim * output_dim],
        }
    }
}

/// An online model learner, in process or remote.
///
/// `learn` returns the sample's sequence number (counting from 1). A query may name a
/// `min_learned_seq`: it is answered only once that sample has been learned, which is how a
/// control loop asks for the gradient after its last sample, as in the paper's iteration.
pub trait Learner {
    /// Error of [`Learner::learn`].
    type LearnError: std::error::Error + 'static;
    /// Error of [`Learner::predict`] and [`Learner::jacobian`].
    type QueryError: std::error::Error + 'static;

    /// Input dimension `d_x`.
    fn input_dim(&self) -> usize;
    /// Output dimension `d_y`.
    fn output_dim(&self) -> usize;
    /// Learn (or, remotely, submit) one sample; returns its sequence number.
    fn learn(&mut self, x: &[f64], y: &[f64]) -> Result<u64, Self::LearnError>;
    /// Fill `out.mean` and `out.var` at `x`.
    fn predict(
        &mut self,
        x: &[f64],
        min_learned_seq: Option<u64>,
        out: &mut Estimate,
    ) -> Result<(), Self::QueryError>;
    /// Fill all of `out` at `x`: mean, variance, Jacobian and variance gradient.
    fn jacobian(
        &mut self,
        x: &[f64],
        min_learned_seq: Option<u64>,
        out: &mut Estimate,
    ) -> Result<(), Self::QueryError>;
}

/// The in-process learner: an [`Lsogp`] with its query [`Workspace`] and a sequence counter.
///
/// Learning is synchronous, so every issued sequence number is already learned when a query
/// arrives; naming a larger one is an error ([`PredictError::SequenceAhead`]).
///
/// ```
/// use lsogp::{Estimate, Learner, LocalLearner, Params};
/// # fn main() -> Result<(), Box<dyn std::error::Error>> {
/// let mut learner = LocalLearner::new(Params::mecanum().check()?);
/// let seq = learner.learn(&[0.1, 0.2, 0.0, -0.1], &[0.05, 0.0, 0.01])?;
/// let mut est = Estimate::new(4, 3);
/// learner.jacobian(&[0.1, 0.2, 0.0, -0.1], Some(seq), &mut est)?;
/// assert_eq!(est.jacobian.len(), 12);
/// # Ok(()) }
/// ```
#[derive(Debug, Clone)]
pub struct LocalLearner {
    model: Lsogp,
    ws: Workspace,
    seq: u64,
}

impl LocalLearner {
    /// A learner over a new, empty model.
    pub fn new(params: crate::ValidParams) -> Self {
        Self::from_model(Lsogp::new(params))
    }

    /// Wrap an existing model (for instance one restored from a snapshot).
    pub fn from_model(model: Lsogp) -> Self {
        let ws = Workspace::new(&model);
        let seq = model.learned();
        Self { model, ws, seq }
    }

    /// The model.
    pub fn model(&self) -> &Lsogp {
        &self.model
    }

    /// The model, mutably (for `rebuild`, `reset`, …).
    pub fn model_mut(&mut self) -> &mut Lsogp {
        &mut self.model
    }

    /// The last sequence number issued. It counts the samples this learner accepted and keeps
    /// counting across `model_mut().reset()`, so numbers are never reused.
    pub fn seq(&self) -> u64 {
        self.seq
    }

    fn check_seq(&self, after: Option<u64>) -> Result<(), PredictError> {
        match after {
            Some(s) if s > self.seq => Err(PredictError::SequenceAhead {
                requested: s,
                learned: self.seq,
            }),
            _ => Ok(()),
        }
    }
}

impl Learner for LocalLearner {
    type LearnError = LearnError;
    type QueryError = PredictError;

    fn input_dim(&self) -> usize {
        self.model.input_dim()
    }

    fn output_dim(&self) -> usize {
        self.model.output_dim()
    }

    fn learn(&mut self, x: &[f64], y: &[f64]) -> Result<u64, LearnError> {
        self.model.learn(x, y)?;
        self.seq += 1;
        Ok(self.seq)
    }

    fn predict(
        &mut self,
        x: &[f64],
        min_learned_seq: Option<u64>,
        out: &mut Estimate,
    ) -> Result<(), PredictError> {
        self.check_seq(min_learned_seq)?;
        self.model
            .predict(x, &mut self.ws, &mut out.mean, &mut out.var)
    }

    fn jacobian(
        &mut self,
        x: &[f64],
        min_learned_seq: Option<u64>,
        out: &mut Estimate,
    ) -> Result<(), PredictError> {
        self.check_seq(min_learned_seq)?;
        self.model.jacobian(
            x,
            &mut self.ws,
            &mut out.mean,
            &mut out.var,
            &mut out.jacobian,
            &mut out.var_grad,
        )
    }
}
