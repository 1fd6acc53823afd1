//! Prior means for the plants: a rough model the learner starts from
//! ([`lsogp::WithPrior`]). [`NominalArm`] is the spiral arm's forward kinematics with
//! deliberately wrong link lengths, what a robot's datasheet gives before calibration.

use crate::plants::SpiralArm;

/// The arm's nominal kinematics as a prior: [`SpiralArm::standard`] with every link's length
/// off by ±`error` (alternately longer and shorter, starting longer), so the prior is close
/// but wrong everywhere.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NominalArm {
    /// The arm the prior computes with.
    pub arm: SpiralArm,
}

impl NominalArm {
    /// Links off by ±`error` (0.1: ±10 %).
    pub fn with_link_error(error: f64) -> Self {
        let mut arm = SpiralArm::standard();
        for (k, l) in arm.links.iter_mut().enumerate() {
            *l *= if k % 2 == 0 { 1.0 + error } else { 1.0 - error };
        }
        Self { arm }
    }
}

/// `x` must have 7 entries (what [`lsogp::WithPrior`] guarantees); a shorter one panics.
impl lsogp::PriorMean for NominalArm {
    fn input_dim(&self) -> usize {
        7
    }
    fn output_dim(&self) -> usize {
        3
    }
    fn mean(&self, x: &[f64], mean: &mut [f64]) {
        let q: [f64; 7] = std::array::from_fn(|i| x[i]);
        mean.copy_from_slice(&self.arm.fk(&q).to_array());
    }
    fn jacobian(&self, x: &[f64], jacobian: &mut [f64]) {
        let q: [f64; 7] = std::array::from_fn(|i| x[i]);
        jacobian.copy_from_slice(&self.arm.jacobian(&q));
    }
}
