//! Parameters: an unchecked [`Params`] that a user fills in (or loads from a config file), and
//! [`ValidParams`], the only thing a model can be built from, obtained through [`Params::check`].

use crate::error::ParamError;
use crate::kernel::Kernel;
pub use crate::kernel::Precision;

/// Largest input dimension the library accepts.
pub const MAX_INPUT_DIM: usize = 256;
/// Largest output dimension the library accepts.
pub const MAX_OUTPUT_DIM: usize = 64;
/// Largest `r_max` the library accepts. (The memory of a leaf at `r_max` is bounded separately
/// by [`MAX_LEAF_BYTES`].)
pub const MAX_R_MAX: usize = 4096;
/// Largest memory one local model may need at `r_max`: `(1 + n_Ω)` matrices of
/// `(r_max+1)²` f64 (`Q` and the `Ω`s), 2 GiB.
pub const MAX_LEAF_BYTES: u64 = 2 << 30;
/// Largest magnitude accepted for an input or output component (so that kernel distances and
/// coefficients cannot overflow).
pub const MAX_ABS_VALUE: f64 = 1e100;
/// Largest number of experts in [`PredictionMode::Mixture`].
pub const MAX_MIXTURE_K: usize = 16;

/// How a prediction is formed from the tree's local models.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "kebab-case"))]
pub enum PredictionMode {
    /// The paper's rule (Algorithm 2, step 3): the local model the query routes to.
    Nearest,
    /// The paper's future work 5: the `k` nearest leaves among the routed leaf and its siblings,
    /// combined as a generalised product of experts (see [`crate::tree`]).
    Mixture {
        /// Number of experts, `1..=16`.
        k: usize,
    },
    /// [`Topology::Split`]: every leaf whose gate weight at the query is positive (the product
    /// of the smooth gates on its path), combined as a product of experts weighted by gate
    /// weight over variance, so a leaf counts as much as its gate admits and its data inform
    /// the query (see [`crate::tree`]); the mean is continuously differentiable across every
    /// cut. The other topologies have no gates: there
    /// it answers as [`PredictionMode::Nearest`].
    Blend,
}

impl std::str::FromStr for PredictionMode {
    type Err = String;

    /// `nearest`, `blend` or `mixture:K` (the command-line spelling).
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "nearest" => Ok(Self::Nearest),
            "blend" => Ok(Self::Blend),
            _ => match s.strip_prefix("mixture:").map(str::parse::<usize>) {
                Some(Ok(k)) => Ok(Self::Mixture { k }),
                _ => Err(format!(
                    "expected `nearest`, `blend` or `mixture:K`, got {s:?}"
                )),
            },
        }
    }
}

impl PredictionMode {
    /// Expert slots a query needs in its [`crate::Workspace`]: `k` for a mixture, else 1.
    pub(crate) fn slots(self) -> usize {
        match self {
            Self::Mixture { k } => k,
            Self::Nearest | Self::Blend => 1,
        }
    }
}

/// Whether the model is a tree of local models or one local model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "kebab-case"))]
pub enum Topology {
    /// LSOGP, Algorithm 2: a significant datum at a full leaf spawns a new local model.
    Tree,
    /// SOGP, Algorithm 1 alone: one local model; when it would exceed `r_max` it removes its
    /// least significant point even if that point's score is above `ν`, so `R ≤ r_max` always.
    Single,
    /// A binary tree of local models that splits a full leaf into two children along a
    /// direction of its points' spread, at their median. Each child inherits its half of the
    /// parent's basis points and what the parent learned there; an overlap region around
    /// each boundary is learned by both children, and predictions blend across it with
    /// smooth weights (see [`crate::tree`]).
    Split,
}

impl std::str::FromStr for Topology {
    type Err = String;

    /// `tree`, `split` or `single` (the command-line spelling).
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "tree" => Ok(Self::Tree),
            "split" => Ok(Self::Split),
            "single" => Ok(Self::Single),
            _ => Err(format!("expected `tree`, `split` or `single`, got {s:?}")),
        }
    }
}

/// [`Topology::Split`]: the direction along which a full leaf is cut.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "kebab-case"))]
pub enum SplitDirection {
    /// The metric coordinate (`z = W x`) along which the leaf's points vary most: routing is
    /// one comparison per level.
    Widest,
    /// The principal axis of the leaf's points (power iteration on their covariance):
    /// routing is one `d_x` dot product per level.
    Principal,
}

/// [`Topology::Split`]: what a child of a split leaf starts from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "kebab-case"))]
pub enum ChildInit {
    /// The parent's posterior projected onto the child's basis: a copy of the parent from
    /// which the other side's points are removed one at a time by Eqs. 13–19, so what the
    /// removed points and the projected samples taught stays.
    Project,
    /// The exact GP on the child's own points, rebuilt by adding them one at a time with the
    /// targets each leaf stores for its basis points; samples the parent only projected are
    /// lost.
    Rebuild,
}

/// How a local model forgets old data when the plant changes under it (the paper's future work,
/// item 2). See [`crate::sogp`] ("Surprise and forgetting").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "kebab-case"))]
pub enum Forgetting {
    /// Never (the paper's behaviour, the default).
    #[default]
    None,
    /// A change detector per leaf and one for the model: when the recent squared
    /// standardised residuals of a leaf exceed [`Params::surprise_threshold`] times their
    /// long-run level, the leaf takes one back-to-prior step (KRLS-T's forgetting, Van
    /// Vaerenbergh et al. 2012) by [`Params::forget_step`]; when the model's do, every leaf
    /// does. Each then waits a window before it judges again, and a leaf that forgot within
    /// the last [`Params::surprise_reference`] samples replaces its least significant point
    /// instead of splitting. A model whose old data still predict as well as they did never
    /// forgets, so a stationary stream is left as it is.
    Auto,
    /// KRLS-T's back-to-prior forgetting on every sample a leaf learns, by
    /// [`Params::forget_lambda`]: the leaf remembers about `1/(1 − λ)` of its samples, also on
    /// a stationary stream.
    BackToPrior,
}

impl std::fmt::Display for Forgetting {
    /// The command-line and TOML spelling ([`std::str::FromStr`] reads it back).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::None => "none",
            Self::Auto => "auto",
            Self::BackToPrior => "back-to-prior",
        })
    }
}

impl std::str::FromStr for Forgetting {
    type Err = String;

    /// `none`, `auto` or `back-to-prior` (the command-line and TOML spelling).
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "none" => Ok(Self::None),
            "auto" => Ok(Self::Auto),
            "back-to-prior" => Ok(Self::BackToPrior),
            _ => Err(format!(
                "expected `none`, `auto` or `back-to-prior`, got {s:?}"
            )),
        }
    }
}

/// How a model at its memory budget ([`Params::max_basis_points`]) makes room for new
/// regions. See [`crate::tree`] ("The memory budget").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "kebab-case"))]
pub enum Reclaim {
    /// Merge the coldest leaf `D` (the one whose last sample is oldest) into its sibling `S`
    /// across the cut above it (a leaf or a whole subtree): `D` gives up its least
    /// significant point by Eqs. 13–19, one per sample learned (so it keeps answering, with
    /// what the point taught projected onto what is left), and the leaf of `S` the point
    /// routes to learns it with `D`'s posterior mean there as its target; samples reaching
    /// `D` meanwhile go to `S`. Once `D` is empty the cut goes and `S` takes its parent's
    /// place: the region stays known, more coarsely. The default.
    #[default]
    Merge,
    /// Drop the coldest leaf and its cut at once: its sibling answers for its region from
    /// then on, with what it knows from the overlap.
    Evict,
}

impl std::fmt::Display for Reclaim {
    /// The command-line and TOML spelling.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Merge => "merge",
            Self::Evict => "evict",
        })
    }
}

impl std::str::FromStr for Reclaim {
    type Err = String;

    /// `merge` or `evict`.
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "merge" => Ok(Self::Merge),
            "evict" => Ok(Self::Evict),
            _ => Err(format!("expected `merge` or `evict`, got {s:?}")),
        }
    }
}

/// Unchecked learner parameters. Fill in, then call [`Params::check`].
///
/// Defaults (via [`Params::new`]) follow the paper's Table I: `P = I`, `s² = 1`, `ν = 0.01`,
/// `r_max = 200`, `max_children = r_max`, pruning only above 100 points; the topology is the
/// split tree ([`Topology::Split`], with [`PredictionMode::Blend`]), measured more accurate
/// than the paper's tree at the same `r_max` (bench/README.md). `topology: Topology::Tree`
/// with `prediction: PredictionMode::Nearest` is the paper's Algorithm 2 exactly.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(default, rename_all = "kebab-case"))]
pub struct Params {
    /// Input dimension `d_x`.
    pub input_dim: usize,
    /// Output dimension `d_y`.
    pub output_dim: usize,
    /// Kernel precision `P` (Eq. 8).
    pub precision: Precision,
    /// Kernel signal variance `s²` (the paper uses 1).
    pub signal_var: f64,
    /// Observation noise standard deviation `σ_ε`: one entry for all outputs, or one per output.
    pub noise_std: Vec<f64>,
    /// Significance threshold `ν` for adding (Eq. 12) and pruning (Eq. 13).
    pub nu: f64,
    /// Maximum basis points per local model, `R_max`.
    pub r_max: usize,
    /// Maximum children of a tree node; 0 (the default) means `r_max`, as in the paper.
    pub max_children: usize,
    /// Pruning runs only while a local model holds more than this many points (paper: 100).
    pub prune_after: usize,
    /// Prediction rule. Default [`PredictionMode::Blend`].
    pub prediction: PredictionMode,
    /// The split tree (the default), the paper's tree (LSOGP, Algorithm 2) or a single local
    /// model (SOGP).
    pub topology: Topology,
    /// Numerical floor on the projection residual `γ = K(x,x) − kᵀQk`, relative to `K(x,x)`:
    /// a datum with `γ < min_residual · K(x,x)` is always projected, whatever `ν`, because adding
    /// it would make `K(X_R,X_R)` numerically singular. Default `1e-3`: on densely sampled
    /// trajectories (the inverse-dynamics stream of bench/README.md; `tests/drift.rs`) floors
    /// of `1e-9` to `1e-4` let `K(X_R,X_R)` reach condition numbers where the incremental `Q`
    /// loses every digit, and the model answers NaN. The paper has no floor; `1e-9` reproduces this
    /// library's earlier default.
    pub min_residual: f64,
    /// Check one column of `Q = K(X_R,X_R)⁻¹` for drift every this many updates of a leaf
    /// (`O(R²)`); 0 disables the check. Default 4. See [`crate::sogp`].
    pub health_every: u32,
    /// A checked column residual above this rebuilds the leaf's `Q` from scratch. Default 1e-6.
    pub rebuild_drift: f64,
    /// [`Topology::Split`]: the direction a full leaf is cut along. Default
    /// [`SplitDirection::Widest`].
    pub split_direction: SplitDirection,
    /// [`Topology::Split`]: what the children start from. Default [`ChildInit::Project`].
    pub child_init: ChildInit,
    /// [`Topology::Split`]: the share of a splitting leaf's points that lie in the overlap
    /// region around the cut, in `(0, 0.5]`. Both children start with the parent's points
    /// there, a later sample there is learned by one of them drawn with probability equal to
    /// its gate weight, and predictions blend across it. Default 0.2.
    pub overlap: f64,
    /// [`Topology::Split`]: the work one `learn` call may spend, in `O(r_max²)` operations
    /// (an assessment, an add, a projection or a removal on a leaf of `r` points counts
    /// `(r / r_max)²` of one), the learner's own included. A split being built gets what the
    /// learner leaves, and at least one operation per call. Default 3.
    pub split_budget: usize,
    /// How leaves forget old data. Default [`Forgetting::None`].
    pub forgetting: Forgetting,
    /// [`Forgetting::Auto`]: the factor `λ` in `[0, 1]` of the back-to-prior step a leaf takes
    /// when its detector fires (`α ← √λ α`, `Ω ← λ Ω`; 0 discards what the leaf learned and
    /// keeps its basis), and the model takes on every leaf when the model-wide one does.
    /// Default 0.8 (bench/README.md, "A plant that changes").
    pub forget_step: f64,
    /// [`Forgetting::BackToPrior`]: the factor `λ` in `[0, 1]` of the back-to-prior step
    /// taken after every sample a leaf learns, `α ← √λ α`, `Ω ← λ Ω` (the posterior mean
    /// shrinks towards 0, the covariance grows towards the prior); a leaf then remembers about
    /// `1/(1 − λ)` of its samples. Default 0.999.
    pub forget_lambda: f64,
    /// [`Forgetting::Auto`]: a leaf's detector fires when its recent surprise exceeds this
    /// many times its long-run level (`> 1`). The level is the leaf's own, not 1: with the
    /// paper's preset kernel a model is far more uncertain than it is wrong (`z²` about 0.02
    /// on the arm) and its surprise after a change rises 40-fold while staying below 1.
    /// Default 4.
    pub surprise_threshold: f64,
    /// Samples over which a leaf's recent surprise (its squared standardised residual
    /// `(y − μ)²/(σ² + σ_ε²)`, 1 for a calibrated model) and its evidence for forgetting are
    /// averaged, exponentially; also the samples between two back-to-prior steps of
    /// [`Forgetting::Auto`]. Default 20.
    pub surprise_window: u32,
    /// Samples over which the long-run surprise is averaged (at least `surprise_window`).
    /// Default 1000.
    pub surprise_reference: u32,
    /// The memory budget: the most basis points the whole model may hold, over all its
    /// leaves and a split being built ([`Topology::Split`] and [`Topology::Single`]); 0 (the
    /// default) bounds nothing but `r_max` per leaf. At the budget the model keeps learning
    /// new regions by making room as [`Params::reclaim`] says, and it also keeps its leaves at
    /// most `max(1, 2·max_basis_points / r_max)`, so its memory is bounded by the budget:
    /// [`crate::Lsogp::memory_bound`] gives the bytes. At least `r_max` (one full leaf);
    /// below `3·r_max + 2` a model never splits (a split reserves room for two children).
    /// The library's default is unbounded, as the paper's model is: a model learned for a
    /// bounded time or in a bounded space needs none, and a budget is a trade of accuracy
    /// for memory that only the user can size; `lsogp-service` sets one by default.
    pub max_basis_points: usize,
    /// How the model makes room at [`Params::max_basis_points`]. Default [`Reclaim::Merge`].
    pub reclaim: Reclaim,
}

impl Default for Params {
    fn default() -> Self {
        Self::new(1, 1)
    }
}

impl Params {
    /// Table I defaults for the given dimensions, `σ_ε = 0.05`, the split tree.
    pub fn new(input_dim: usize, output_dim: usize) -> Self {
        Self {
            input_dim,
            output_dim,
            precision: Precision::Identity,
            signal_var: 1.0,
            noise_std: vec![0.05],
            nu: 0.01,
            r_max: 200,
            max_children: 0,
            prune_after: 100,
            prediction: PredictionMode::Blend,
            topology: Topology::Split,
            min_residual: 1e-3,
            health_every: 4,
            rebuild_drift: 1e-6,
            split_direction: SplitDirection::Widest,
            child_init: ChildInit::Project,
            overlap: 0.2,
            split_budget: 3,
            forgetting: Forgetting::None,
            forget_step: 0.8,
            forget_lambda: 0.999,
            surprise_threshold: 4.0,
            surprise_window: 20,
            surprise_reference: 1000,
            max_basis_points: 0,
            reclaim: Reclaim::Merge,
        }
    }

    /// Table I, mecanum-wheeled robot: `d_x = 4` wheel velocities, `d_y = 3` body velocities,
    /// `P = I₄`, `σ_ε = 0.05`, `ν = 0.01`, `R_max = 200`.
    pub fn mecanum() -> Self {
        Self::new(4, 3)
    }

    /// Table I, 7-DOF spiral manipulator: `d_x = 7` joint angles, `d_y = 3` end-effector
    /// position, `P = I₇`, `σ_ε = 0.01`, `ν = 0.01`, `R_max = 200`.
    pub fn arm() -> Self {
        Self {
            noise_std: vec![0.01],
            ..Self::new(7, 3)
        }
    }

    /// Validate every field and precompute what the model needs (the metric factor `W`).
    pub fn check(&self) -> Result<ValidParams, ParamError> {
        let p = self;
        if p.input_dim == 0 {
            return Err(ParamError::ZeroDimension {
                which: "input",
                got: 0,
            });
        }
        if p.output_dim == 0 {
            return Err(ParamError::ZeroDimension {
                which: "output",
                got: 0,
            });
        }
        range("input-dim", p.input_dim, 1, MAX_INPUT_DIM)?;
        range("output-dim", p.output_dim, 1, MAX_OUTPUT_DIM)?;
        positive("signal-var", p.signal_var)?;
        if p.noise_std.len() != 1 && p.noise_std.len() != p.output_dim {
            return Err(ParamError::Length {
                name: "noise-std",
                expected: p.output_dim,
                got: p.noise_std.len(),
            });
        }
        for &s in &p.noise_std {
            positive("noise-std", s)?;
        }
        non_negative("nu", p.nu)?;
        range("r-max", p.r_max, 1, MAX_R_MAX)?;
        let max_children = if p.max_children == 0 {
            p.r_max.max(2)
        } else {
            p.max_children
        };
        range("max-children", max_children, 2, u32::MAX as usize)?;
        range("prune-after", p.prune_after, 0, usize::MAX)?;
        if let PredictionMode::Mixture { k } = p.prediction {
            range("prediction mixture k", k, 1, MAX_MIXTURE_K)?;
        }
        if p.topology == Topology::Split {
            // A cut at the median gives each child at least two points.
            range("r-max (split topology)", p.r_max, 4, MAX_R_MAX)?;
        }
        if !(p.overlap.is_finite() && p.overlap > 0.0 && p.overlap <= 0.5) {
            return Err(ParamError::Interval {
                name: "overlap",
                interval: "(0, 0.5]",
                value: p.overlap,
            });
        }
        range("split-budget", p.split_budget, 1, MAX_R_MAX)?;
        if !(p.min_residual.is_finite() && p.min_residual > 0.0 && p.min_residual < 1.0) {
            return Err(ParamError::Interval {
                name: "min-residual",
                interval: "(0, 1)",
                value: p.min_residual,
            });
        }
        positive("rebuild-drift", p.rebuild_drift)?;
        for (name, value) in [
            ("forget-step", p.forget_step),
            ("forget-lambda", p.forget_lambda),
        ] {
            if !(0.0..=1.0).contains(&value) {
                return Err(ParamError::Interval {
                    name,
                    interval: "[0, 1]",
                    value,
                });
            }
        }
        range("surprise-window", p.surprise_window as usize, 1, 1 << 24)?;
        range(
            "surprise-reference",
            p.surprise_reference as usize,
            p.surprise_window as usize,
            1 << 24,
        )?;
        if !(p.surprise_threshold.is_finite() && p.surprise_threshold > 1.0) {
            return Err(ParamError::Interval {
                name: "surprise-threshold",
                interval: "(1, ∞)",
                value: p.surprise_threshold,
            });
        }
        if p.max_basis_points > 0 {
            if p.max_basis_points < p.r_max {
                return Err(ParamError::BudgetTooSmall {
                    max_basis_points: p.max_basis_points,
                    r_max: p.r_max,
                });
            }
            if p.topology == Topology::Tree {
                return Err(ParamError::BudgetTopology {
                    max_basis_points: p.max_basis_points,
                });
            }
        }
        let kernel = Kernel::new(p.input_dim, &p.precision, p.signal_var)?;
        let noise_var: Vec<f64> = (0..p.output_dim)
            .map(|j| {
                let s = if p.noise_std.len() == 1 {
                    p.noise_std[0]
                } else {
                    p.noise_std[j]
                };
                s * s
            })
            .collect();
        for &v in &noise_var {
            // σ_ε itself passed; its square must not underflow to 0 or overflow.
            positive("noise-std²", v)?;
        }
        let shared_omega = noise_var
            .iter()
            .all(|&v| v.to_bits() == noise_var[0].to_bits());
        let n_omega = if shared_omega { 1 } else { p.output_dim };
        let cap = (p.r_max + 1) as u64;
        let bytes = (1 + n_omega as u64) * cap * cap * 8;
        if bytes > MAX_LEAF_BYTES {
            return Err(ParamError::LeafTooLarge {
                bytes,
                limit: MAX_LEAF_BYTES,
            });
        }
        Ok(ValidParams {
            params: p.clone(),
            kernel,
            noise_var,
            n_omega,
            max_children,
        })
    }
}

fn positive(name: &'static str, value: f64) -> Result<(), ParamError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(ParamError::NotPositive { name, value })
    }
}

fn non_negative(name: &'static str, value: f64) -> Result<(), ParamError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(ParamError::Negative { name, value })
    }
}

fn range(name: &'static str, got: usize, min: usize, max: usize) -> Result<(), ParamError> {
    if (min..=max).contains(&got) {
        Ok(())
    } else {
        Err(ParamError::OutOfRange {
            name,
            min,
            max,
            got,
        })
    }
}

/// Parameters that passed [`Params::check`], with derived quantities. Only these build a model.
#[derive(Debug, Clone, PartialEq)]
pub struct ValidParams {
    params: Params,
    pub(crate) kernel: Kernel,
    /// `σ_ε²` per output.
    pub(crate) noise_var: Vec<f64>,
    /// Number of `Ω` matrices per leaf: 1 when all outputs share one noise level, else `d_y`.
    pub(crate) n_omega: usize,
    /// `max_children` with 0 resolved to `r_max`.
    pub(crate) max_children: usize,
}

impl ValidParams {
    /// The parameters as given.
    pub fn params(&self) -> &Params {
        &self.params
    }
    /// Input dimension `d_x`.
    pub fn input_dim(&self) -> usize {
        self.params.input_dim
    }
    /// Output dimension `d_y`.
    pub fn output_dim(&self) -> usize {
        self.params.output_dim
    }
    /// The kernel.
    pub fn kernel(&self) -> &Kernel {
        &self.kernel
    }
    /// Observation noise variance `σ_ε²` of output `j` (`None` past the last output).
    pub fn noise_var(&self, j: usize) -> Option<f64> {
        self.noise_var.get(j).copied()
    }
    /// Maximum children of a tree node (`max_children`, with 0 resolved to `r_max`).
    pub fn max_children(&self) -> usize {
        self.max_children
    }
    /// Whether all outputs share one `Ω` (equal noise on every output).
    pub fn shared_omega(&self) -> bool {
        self.n_omega == 1
    }
}

#[cfg(test)]
mod unit {
    use super::*;

    #[test]
    fn topology_parses_its_command_line_spelling() {
        assert_eq!("tree".parse(), Ok(Topology::Tree));
        assert_eq!("split".parse(), Ok(Topology::Split));
        assert_eq!("single".parse(), Ok(Topology::Single));
        assert!("Split".parse::<Topology>().is_err());
    }

    #[test]
    fn prediction_mode_parses_its_command_line_spelling() {
        assert_eq!("nearest".parse(), Ok(PredictionMode::Nearest));
        assert_eq!("blend".parse(), Ok(PredictionMode::Blend));
        assert_eq!("mixture:4".parse(), Ok(PredictionMode::Mixture { k: 4 }));
        for bad in ["", "mixture", "mixture:x", "Nearest"] {
            assert!(bad.parse::<PredictionMode>().is_err(), "{bad}");
        }
    }
}
