//! A prior mean (the paper's future work, item 3): a rough model `m(x)` of the plant, with its
//! Jacobian, that the learner starts from. [`WithPrior`] wraps any [`Learner`]: it learns the
//! residual `y − m(x)`, and answers `μ(x) = m(x) + μ_r(x)` with the Jacobian
//! `∂μ/∂x = ∂m/∂x + ∂μ_r/∂x`; the variance is the residual model's (the prior is taken as
//! exact). Around the in-process learner the prior runs in process; around a transport's
//! client (`lsogp_client::Client`) the wrapper, on the robot's side, subtracts it before the
//! client publishes and adds it back to the answers, so the service only ever sees residuals
//! (and its `ctl predict` answers the residual).
//!
//! No allocation after construction: the prior's mean and Jacobian go into buffers made once.

use std::time::Duration;

use crate::learner::{Estimate, Learner, ModelSize, QueryTiming};

/// A prior mean function `m(x)` (`input_dim → output_dim`) with its Jacobian.
pub trait PriorMean {
    /// Input dimension `d_x`.
    fn input_dim(&self) -> usize;
    /// Output dimension `d_y`.
    fn output_dim(&self) -> usize;
    /// `m(x)` into `mean` (`d_y`); `x` has `d_x` entries.
    fn mean(&self, x: &[f64], mean: &mut [f64]);
    /// `∂m/∂x` into `jacobian` (`d_y × d_x` row-major, `[j·d_x + i] = ∂m_j/∂x_i`).
    fn jacobian(&self, x: &[f64], jacobian: &mut [f64]);
}

/// A prior from two closures: the mean and its Jacobian (see [`PriorMean`]).
pub struct FnPrior<M, J> {
    dims: (usize, usize),
    mean: M,
    jacobian: J,
}

impl<M, J> FnPrior<M, J>
where
    M: Fn(&[f64], &mut [f64]),
    J: Fn(&[f64], &mut [f64]),
{
    /// The prior `mean` of `input_dim → output_dim`, with its `jacobian`.
    pub fn new(input_dim: usize, output_dim: usize, mean: M, jacobian: J) -> Self {
        Self {
            dims: (input_dim, output_dim),
            mean,
            jacobian,
        }
    }
}

impl<M, J> PriorMean for FnPrior<M, J>
where
    M: Fn(&[f64], &mut [f64]),
    J: Fn(&[f64], &mut [f64]),
{
    fn input_dim(&self) -> usize {
        self.dims.0
    }
    fn output_dim(&self) -> usize {
        self.dims.1
    }
    fn mean(&self, x: &[f64], mean: &mut [f64]) {
        (self.mean)(x, mean)
    }
    fn jacobian(&self, x: &[f64], jacobian: &mut [f64]) {
        (self.jacobian)(x, jacobian)
    }
}

/// A learner of the residual `y − m(x)` that answers `m(x)` plus it (module docs).
pub struct WithPrior<L, P> {
    inner: L,
    prior: P,
    /// `m(x)`, then the residual sample.
    m: Vec<f64>,
    residual: Vec<f64>,
    /// `∂m/∂x`.
    jac: Vec<f64>,
}

impl<L: Learner, P: PriorMean> WithPrior<L, P> {
    /// Wrap `inner` with `prior`; `None` if their dimensions differ.
    pub fn new(inner: L, prior: P) -> Option<Self> {
        let (dx, dy) = (inner.input_dim(), inner.output_dim());
        if (prior.input_dim(), prior.output_dim()) != (dx, dy) {
            return None;
        }
        Some(Self {
            inner,
            prior,
            m: vec![0.0; dy],
            residual: vec![0.0; dy],
            jac: vec![0.0; dx * dy],
        })
    }

    /// The residual learner.
    pub fn inner(&self) -> &L {
        &self.inner
    }

    /// The residual learner, mutably (to reset it, for instance).
    pub fn inner_mut(&mut self) -> &mut L {
        &mut self.inner
    }

    /// The prior.
    pub fn prior(&self) -> &P {
        &self.prior
    }

    /// Whether `x` fits the prior and the inner learner still has the prior's dimensions (a
    /// transport's learner may come back with others after a restart): else the call goes to
    /// the inner learner as it is, which refuses it with its own typed error, or answers
    /// without the prior, consistently for every call.
    fn fits(&self, x: &[f64]) -> bool {
        x.len() == self.prior.input_dim()
            && self.inner.input_dim() == self.prior.input_dim()
            && self.inner.output_dim() == self.prior.output_dim()
    }
}

impl<L: Learner, P: PriorMean> Learner for WithPrior<L, P> {
    type LearnError = L::LearnError;
    type QueryError = L::QueryError;

    fn input_dim(&self) -> usize {
        self.inner.input_dim()
    }
    fn output_dim(&self) -> usize {
        self.inner.output_dim()
    }

    /// Learn the residual `y − m(x)`.
    fn learn(&mut self, x: &[f64], y: &[f64]) -> Result<u64, Self::LearnError> {
        if !self.fits(x) || y.len() != self.m.len() {
            return self.inner.learn(x, y);
        }
        self.prior.mean(x, &mut self.m);
        for ((r, &yj), &mj) in self.residual.iter_mut().zip(y).zip(&self.m) {
            *r = yj - mj;
        }
        self.inner.learn(x, &self.residual)
    }

    /// `m(x)` plus the residual's mean; the residual's variance.
    fn predict(
        &mut self,
        x: &[f64],
        min_learned_seq: Option<u64>,
        out: &mut Estimate,
    ) -> Result<(), Self::QueryError> {
        self.inner.predict(x, min_learned_seq, out)?;
        if self.fits(x) {
            self.prior.mean(x, &mut self.m);
            for (o, m) in out.mean.iter_mut().zip(&self.m) {
                *o += m;
            }
        }
        Ok(())
    }

    /// As [`Learner::predict`], and the Jacobian `∂m/∂x + ∂μ_r/∂x`; the variance gradient is
    /// the residual's.
    fn jacobian(
        &mut self,
        x: &[f64],
        min_learned_seq: Option<u64>,
        out: &mut Estimate,
    ) -> Result<(), Self::QueryError> {
        self.inner.jacobian(x, min_learned_seq, out)?;
        if self.fits(x) {
            self.prior.mean(x, &mut self.m);
            self.prior.jacobian(x, &mut self.jac);
            for (o, m) in out.mean.iter_mut().zip(&self.m) {
                *o += m;
            }
            for (o, j) in out.jacobian.iter_mut().zip(&self.jac) {
                *o += j;
            }
        }
        Ok(())
    }

    fn last_timing(&self) -> QueryTiming {
        self.inner.last_timing()
    }
    fn model_size(&self) -> Option<ModelSize> {
        self.inner.model_size()
    }
    fn fetch_model_size(&mut self) -> Result<Option<ModelSize>, Self::QueryError> {
        self.inner.fetch_model_size()
    }
    /// The residual model's gauge: its surprise at `y − m(x)`, which is the surprise at `y`.
    fn surprise(&mut self) -> Result<Option<crate::Surprise>, Self::QueryError> {
        self.inner.surprise()
    }
    fn available(&mut self) -> bool {
        self.inner.available()
    }
    fn resync(&mut self) -> Result<(), Self::QueryError> {
        self.inner.resync()
    }
    fn stop_requested(&self) -> bool {
        self.inner.stop_requested()
    }
    fn call_timeout(&self) -> Option<Duration> {
        self.inner.call_timeout()
    }
    fn set_call_timeout(&mut self, timeout: Duration) {
        self.inner.set_call_timeout(timeout)
    }
}
