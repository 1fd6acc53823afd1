//! The "fresh model" baseline of a plant change: an in-process learner that forgets everything
//! when the plant changes, so that it learns the changed plant from its own samples only
//! (`lsogp-sim run --change-at N --fresh-at-change`). Forgetting (`Params::forgetting`) is
//! measured against it.

use lsogp::{Estimate, LearnError, Learner, LocalLearner, ModelSize, PredictError, Surprise};

/// A [`LocalLearner`] whose model is reset right before it learns sample number `at + 1`,
/// the first sample of iteration `at` (0-based), which a change at iteration `at` makes the
/// first sample of the changed plant (the loop learns one sample per iteration).
#[derive(Debug)]
pub struct FreshAt {
    inner: LocalLearner,
    at: usize,
    learned: usize,
}

impl FreshAt {
    /// Wrap `inner`; its model is reset before the sample of iteration `at`.
    pub fn new(inner: LocalLearner, at: usize) -> Self {
        Self {
            inner,
            at,
            learned: 0,
        }
    }

    /// The learner inside.
    pub fn inner(&self) -> &LocalLearner {
        &self.inner
    }
}

impl Learner for FreshAt {
    type LearnError = LearnError;
    type QueryError = PredictError;

    fn input_dim(&self) -> usize {
        self.inner.input_dim()
    }

    fn output_dim(&self) -> usize {
        self.inner.output_dim()
    }

    fn learn(&mut self, x: &[f64], y: &[f64]) -> Result<u64, LearnError> {
        if self.learned == self.at {
            self.inner.model_mut().reset();
        }
        let seq = self.inner.learn(x, y)?;
        self.learned += 1;
        Ok(seq)
    }

    fn predict(
        &mut self,
        x: &[f64],
        min_learned_seq: Option<u64>,
        out: &mut Estimate,
    ) -> Result<(), PredictError> {
        self.inner.predict(x, min_learned_seq, out)
    }

    fn jacobian(
        &mut self,
        x: &[f64],
        min_learned_seq: Option<u64>,
        out: &mut Estimate,
    ) -> Result<(), PredictError> {
        self.inner.jacobian(x, min_learned_seq, out)
    }

    fn model_size(&self) -> Option<ModelSize> {
        self.inner.model_size()
    }

    fn surprise(&mut self) -> Result<Option<Surprise>, PredictError> {
        self.inner.surprise()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_model_is_reset_right_before_sample_at_plus_one() -> Result<(), Box<dyn std::error::Error>>
    {
        let mut f = FreshAt::new(LocalLearner::new(lsogp::Params::new(1, 1).check()?), 3);
        let mut seqs = Vec::new();
        for i in 0..5 {
            seqs.push(f.learn(&[f64::from(i)], &[0.1])?);
            let want = if i < 3 { i + 1 } else { i - 2 };
            assert_eq!(
                f.inner().model().learned(),
                want as u64,
                "after sample {}",
                i + 1
            );
        }
        // Sequence numbers go on counting: queries naming them still work.
        assert_eq!(seqs, [1, 2, 3, 4, 5]);
        let mut e = Estimate::new(1, 1);
        f.predict(&[0.0], Some(5), &mut e)?;
        Ok(())
    }
}
