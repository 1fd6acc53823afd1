//! Plant changes: a robot that changes under the learner. A run may change its
//! plant once, at a given iteration ([`crate::runner::Plan::change`]); the goal in force is
//! then replaced by a new one, and the run reports how the learner coped with it
//! ([`AfterChange`]).

use std::str::FromStr;

/// A change of the plant.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[serde(tag = "kind", content = "value", rename_all = "kebab-case")]
pub enum PlantChange {
    /// Arm: every link's length times this factor, at least 1 (a replaced, longer link set;
    /// goals are drawn within the nominal arm's reach).
    LinkScale(f64),
    /// Arm: joints 1, 2 and 3 (the first three) recalibrated: this many radians added to
    /// their zero.
    JointOffset(f64),
    /// Mecanum: every wheel's radius times this factor (the body velocity scales with it).
    WheelRadius(f64),
}

/// Why a plant change was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ChangeError {
    /// Not `KIND:VALUE` with a known kind and a finite value in range.
    #[error("--change: expected link-scale:F (F ≥ 1: goals are drawn for the nominal arm), joint-offset:RAD or wheel-radius:F (F > 0), finite, got {0:?}")]
    Syntax(String),
    /// The plant has no such part (a mecanum robot has no links, an arm no wheels).
    #[error("the {plant} plant cannot take the change {change:?}")]
    Unsupported {
        /// The plant.
        plant: &'static str,
        /// The change asked for.
        change: PlantChange,
    },
}

impl FromStr for PlantChange {
    type Err = ChangeError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || ChangeError::Syntax(s.to_string());
        let (kind, value) = s.split_once(':').ok_or_else(bad)?;
        let v: f64 = value.trim().parse().map_err(|_| bad())?;
        if !v.is_finite() {
            return Err(bad());
        }
        match kind.trim() {
            // Goals are drawn within the nominal arm's reach: a shorter arm could not reach them.
            "link-scale" if v >= 1.0 => Ok(Self::LinkScale(v)),
            "joint-offset" => Ok(Self::JointOffset(v)),
            "wheel-radius" if v > 0.0 => Ok(Self::WheelRadius(v)),
            _ => Err(bad()),
        }
    }
}

impl PlantChange {
    /// Apply the change to an arm (what the arm task's [`crate::control::Task::change`] does);
    /// `wheel-radius` is refused.
    pub fn apply_to_arm(self, arm: &mut crate::plants::SpiralArm) -> Result<(), ChangeError> {
        match self {
            Self::LinkScale(f) => arm.links.iter_mut().for_each(|l| *l *= f),
            Self::JointOffset(rad) => arm.bend[..3].iter_mut().for_each(|b| *b += rad),
            Self::WheelRadius(_) => {
                return Err(ChangeError::Unsupported {
                    plant: "arm",
                    change: self,
                })
            }
        }
        Ok(())
    }
}

/// How a run went after its plant changed, for the goal that followed the change.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AfterChange {
    /// The iteration the plant changed at (0-based).
    pub at: usize,
    /// Whether that goal was reached.
    pub reached: bool,
    /// Iterations from the change to reaching it (all the iterations after the change if it
    /// was not).
    pub iterations: usize,
    /// Mean relative Frobenius error of the learned Jacobian against the changed plant's, over
    /// that goal's answered iterations (`None`: none was answered).
    pub jacobian_error: Option<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn changes_parse_and_bad_ones_are_refused_with_the_text() {
        assert_eq!("link-scale:1.3".parse(), Ok(PlantChange::LinkScale(1.3)));
        assert_eq!(
            "joint-offset:-0.4".parse(),
            Ok(PlantChange::JointOffset(-0.4))
        );
        assert_eq!(
            "wheel-radius: 0.8".parse(),
            Ok(PlantChange::WheelRadius(0.8))
        );
        assert!("link-scale:0.9".parse::<PlantChange>().is_err());
        for bad in [
            "link-scale",
            "link-scale:0",
            "wheel-radius:-1",
            "twist:1",
            "link-scale:nan",
            "joint-offset:inf",
        ] {
            assert_eq!(
                bad.parse::<PlantChange>(),
                Err(ChangeError::Syntax(bad.into())),
                "{bad}"
            );
        }
    }
}
