//! The [`Learner`] trait: the one interface a control loop is written against, implemented by
//! the in-process model ([`LocalLearner`]) here and by the IPC client in `lsogp-client`, so
//! the same loop runs in one process or next to a learner service.
//!
//! The trait is the whole seam between a control loop and a transport. Beside the three calls
//! (`learn`, `predict`, `jacobian`) it carries, as default methods a transport overrides
//! where it has something to say (the way ripgrep's `Sink` does), what a loop around them
//! needs: the timing of the last query ([`Learner::last_timing`]), the model's size
//! ([`Learner::model_size`], [`Learner::fetch_model_size`]), whether a learner is attached
//! ([`Learner::available`]), a resync after a restart ([`Learner::resync`]), whether the
//! process was asked to stop ([`Learner::stop_requested`]) and the per-call timeout
//! ([`Learner::call_timeout`], [`Learner::set_call_timeout`]). Errors say what they mean the
//! same way on every transport through [`LearnerError::kind`], so a loop holds its command on
//! [`ErrorKind::Unavailable`] without knowing the transport's error type.
//!
//! There is no `Send` bound: iceoryx2 ports are not `Send`, and a control loop owns its learner.

use std::time::Duration;

use crate::error::{InputError, LearnError, PredictError};
use crate::tree::{Lsogp, Workspace};

/// What a learner's error means to a control loop, the same on every transport.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum ErrorKind {
    /// The caller's `x` or `y` was refused: it failed the input check
    /// ([`LearnerError::input`] says how, where the learner ran the check itself) or the
    /// model refused it: the loop has a bug or a bad sensor; retrying the same values fails
    /// again.
    Input,
    /// A query named a `min_learned_seq` this learner never issued.
    SequenceAhead,
    /// The model could not be reached or did not answer in time (a learner service that is
    /// gone, restarting or overloaded): hold the command and go on.
    Unavailable,
    /// Anything else: a request the learner refused for another reason than its input, a
    /// misuse of the learner, a broken answer.
    Other,
}

/// The error type of a [`Learner`]: any error, with its [`ErrorKind`].
pub trait LearnerError: std::error::Error + Send + Sync + 'static {
    /// What the error means to a control loop.
    fn kind(&self) -> ErrorKind;
    /// The input check's error, when [`ErrorKind::Input`].
    fn input(&self) -> Option<&InputError> {
        None
    }
}

impl LearnerError for LearnError {
    fn kind(&self) -> ErrorKind {
        ErrorKind::Input
    }

    fn input(&self) -> Option<&InputError> {
        match self {
            LearnError::Input(e) => Some(e),
        }
    }
}

impl LearnerError for PredictError {
    fn kind(&self) -> ErrorKind {
        match self {
            PredictError::Input(_) => ErrorKind::Input,
            PredictError::SequenceAhead { .. } => ErrorKind::SequenceAhead,
            _ => ErrorKind::Other,
        }
    }

    fn input(&self) -> Option<&InputError> {
        match self {
            PredictError::Input(e) => Some(e),
            _ => None,
        }
    }
}

/// Where the time of the last query went, as far as the learner knows (zero in process, where
/// `learn` returns after learning).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct QueryTiming {
    /// How long the query was held for its `min_learned_seq` to be learned.
    pub held: Duration,
    /// How long learning the sample it waited for took.
    pub learn: Duration,
}

impl QueryTiming {
    /// The part of a query's round trip `rtt` spent waiting for the sample to be learned:
    /// `min(max(held, learn), rtt)` (client/PROTOCOL.md).
    pub fn wait_within(&self, rtt: Duration) -> Duration {
        self.held.max(self.learn).min(rtt)
    }
}

/// The size of a model: leaves and basis points.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ModelSize {
    /// Local models.
    pub leaves: usize,
    /// Basis points over all local models.
    pub basis_points: usize,
}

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
    type LearnError: LearnerError;
    /// Error of [`Learner::predict`], [`Learner::jacobian`] and the calls that ask the model.
    type QueryError: LearnerError;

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

    /// Where the last query's time went (default: nothing known, zeros).
    fn last_timing(&self) -> QueryTiming {
        QueryTiming::default()
    }

    /// The model's size if the learner knows it without asking anyone: in process always,
    /// over a transport `None` (default: `None`).
    fn model_size(&self) -> Option<ModelSize> {
        None
    }

    /// Ask the model for its size; over a transport a round trip (at least a second's
    /// timeout), so a real-time loop calls it outside its deadlines (default:
    /// [`Learner::model_size`]).
    fn fetch_model_size(&mut self) -> Result<Option<ModelSize>, Self::QueryError> {
        Ok(self.model_size())
    }

    /// Whether a model is attached to answer (default: `true`). A transport checks whether
    /// its learner is there, and may tidy up after one that died (at a bounded rate).
    fn available(&mut self) -> bool {
        true
    }

    /// The model's surprise gauge ([`crate::Surprise`]: how well it predicted the samples it
    /// learned; high while the model is wrong, so a control loop can slow down), or `None` if
    /// the transport does not report it (the default). May cost a round trip.
    fn surprise(&mut self) -> Result<Option<crate::Surprise>, Self::QueryError> {
        Ok(None)
    }

    /// Pick up the settings of a learner that was restarted (default: nothing to do).
    fn resync(&mut self) -> Result<(), Self::QueryError> {
        Ok(())
    }

    /// Whether this process was asked to stop (SIGINT/SIGTERM) while the learner holds the
    /// signal handlers, as an iceoryx2 node does (default: `false`).
    fn stop_requested(&self) -> bool {
        false
    }

    /// The longest a call waits for the model before it fails with
    /// [`ErrorKind::Unavailable`], for a transport that has such a timeout (default: `None`,
    /// in process every call returns at once).
    fn call_timeout(&self) -> Option<Duration> {
        None
    }

    /// Set the per-call timeout of [`Learner::call_timeout`] (default: nothing to set). A
    /// real-time loop sets it to its period, so a late answer holds the command instead of
    /// stalling the loop.
    fn set_call_timeout(&mut self, _timeout: Duration) {}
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

    fn model_size(&self) -> Option<ModelSize> {
        Some(ModelSize {
            leaves: self.model.leaf_count(),
            basis_points: self.model.basis_points(),
        })
    }

    fn surprise(&mut self) -> Result<Option<crate::Surprise>, PredictError> {
        Ok(Some(self.model.surprise()))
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
