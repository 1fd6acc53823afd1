//! Typed errors, one enum per operation. Every variant carries the offending value so that a
//! caller (or a log line) can say exactly what was wrong without re-deriving it.

use thiserror::Error;

/// Why [`crate::Params::check`] refused a parameter set.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum ParamError {
    /// An input or output dimension of zero.
    #[error("{which} dimension must be at least 1, got {got}")]
    ZeroDimension {
        /// `"input"` or `"output"`.
        which: &'static str,
        /// The value given.
        got: usize,
    },
    /// A scalar parameter that must be finite and strictly positive was not.
    #[error("parameter `{name}` must be finite and > 0, got {value}")]
    NotPositive {
        /// Parameter name.
        name: &'static str,
        /// The value given.
        value: f64,
    },
    /// A scalar parameter that must be finite and non-negative was not.
    #[error("parameter `{name}` must be finite and >= 0, got {value}")]
    Negative {
        /// Parameter name.
        name: &'static str,
        /// The value given.
        value: f64,
    },
    /// A vector parameter has the wrong number of entries.
    #[error("parameter `{name}` has {got} entries, expected {expected}")]
    Length {
        /// Parameter name.
        name: &'static str,
        /// Expected number of entries.
        expected: usize,
        /// Number given.
        got: usize,
    },
    /// An entry of the precision matrix is NaN or infinite.
    #[error("precision entry {index} is not finite: {value}")]
    PrecisionNotFinite {
        /// Flat (row-major) index of the entry.
        index: usize,
        /// The value given.
        value: f64,
    },
    /// The full precision matrix is not symmetric.
    #[error("precision matrix is not symmetric: P[{row}][{col}] = {a} but P[{col}][{row}] = {b}")]
    PrecisionNotSymmetric {
        /// Row of the offending entry.
        row: usize,
        /// Column of the offending entry.
        col: usize,
        /// `P[row][col]`.
        a: f64,
        /// `P[col][row]`.
        b: f64,
    },
    /// The precision matrix has a negative direction (is not positive semi-definite).
    #[error("precision matrix is not positive semi-definite: pivot {pivot} is {value}")]
    PrecisionNotPsd {
        /// Elimination step at which a negative pivot appeared.
        pivot: usize,
        /// The pivot value.
        value: f64,
    },
    /// A real parameter is outside its allowed interval.
    #[error("parameter `{name}` must be in {interval}, got {value}")]
    Interval {
        /// Parameter name.
        name: &'static str,
        /// The allowed interval, e.g. `(0, 1)`.
        interval: &'static str,
        /// The value given.
        value: f64,
    },
    /// The matrices of one local model at `r_max` would exceed the per-leaf memory limit.
    #[error("one local model would need {bytes} bytes at r_max (limit {limit})")]
    LeafTooLarge {
        /// Bytes `(1 + n_Ω)·(r_max+1)²·8` (plus the repair buffers) needed.
        bytes: u64,
        /// The limit, [`crate::params::MAX_LEAF_BYTES`].
        limit: u64,
    },
    /// A memory budget smaller than one full leaf.
    #[error(
        "max-basis-points = {max_basis_points} is below one full leaf (r-max = {r_max}); give at \
         least r-max, or 0 for no budget"
    )]
    BudgetTooSmall {
        /// The budget given.
        max_basis_points: usize,
        /// The leaf size it must hold.
        r_max: usize,
    },
    /// A memory budget for the paper's tree, which has no rule to make room.
    #[error(
        "max-basis-points = {max_basis_points} needs topology = \"split\" or \"single\": the \
         paper's tree (topology = \"tree\") has no rule to make room at a budget"
    )]
    BudgetTopology {
        /// The budget given.
        max_basis_points: usize,
    },
    /// An integer structural parameter is out of its allowed range.
    #[error("parameter `{name}` must be in {min}..={max}, got {got}")]
    OutOfRange {
        /// Parameter name.
        name: &'static str,
        /// Smallest allowed value.
        min: usize,
        /// Largest allowed value.
        max: usize,
        /// The value given.
        got: usize,
    },
}

/// Which value of a sample or query an [`InputError`] is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Which {
    /// The input `x` (control input).
    Input,
    /// The output `y` (observed output).
    Output,
}

impl std::fmt::Display for Which {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Which::Input => "input",
            Which::Output => "output",
        })
    }
}

/// What is wrong with an `x` or `y` given to `learn`, `predict` or `jacobian`: the one input
/// check ([`crate::check_input`], [`crate::check_sample`]), shared by the model, the in-process learner and
/// the IPC client, so every transport refuses the same values with the same error.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum InputError {
    /// `x` or `y` has the wrong length.
    #[error("{which} has {got} components, the model expects {expected}")]
    Dimension {
        /// `x` or `y`.
        which: Which,
        /// The model's dimension.
        expected: usize,
        /// The given length.
        got: usize,
    },
    /// A component is NaN or infinite.
    #[error("{which} component {index} is not finite: {value}")]
    NotFinite {
        /// `x` or `y`.
        which: Which,
        /// Index of the component.
        index: usize,
        /// Its value.
        value: f64,
    },
    /// A component exceeds [`crate::params::MAX_ABS_VALUE`] in magnitude, or (for `x`) is so
    /// large that its metric coordinate `(W x)_d` exceeds 1e150, where squared distances would
    /// overflow.
    #[error("{which} component {index} is too large: {value}")]
    TooLarge {
        /// `x` or `y`.
        which: Which,
        /// Index of the component.
        index: usize,
        /// Its value.
        value: f64,
    },
}

impl InputError {
    /// Which value the error is about.
    pub fn which(&self) -> Which {
        match self {
            InputError::Dimension { which, .. }
            | InputError::NotFinite { which, .. }
            | InputError::TooLarge { which, .. } => *which,
        }
    }
}

/// Why a sample was refused by `learn`. The model is untouched when this is returned.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum LearnError {
    /// `x` or `y` failed the input check.
    #[error(transparent)]
    Input(#[from] InputError),
}

/// Why a prediction or Jacobian query was refused. Nothing is written to the outputs then.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum PredictError {
    /// `x` failed the input check.
    #[error(transparent)]
    Input(#[from] InputError),
    /// An output buffer has the wrong length.
    #[error("output buffer `{name}` has {got} entries, expected {expected}")]
    OutputBuffer {
        /// Which buffer (`mean`, `var`, `jacobian`, `var_grad`).
        name: &'static str,
        /// Required length.
        expected: usize,
        /// Length given.
        got: usize,
    },
    /// The [`crate::Workspace`] was made for a model with other dimensions or settings.
    #[error("workspace was made for another model (its capacity {has}, the model needs {needed}, or other dimensions)")]
    Workspace {
        /// Capacity the model needs.
        needed: usize,
        /// Capacity the workspace has.
        has: usize,
    },
    /// The caller asked to wait for a sequence number the learner has not issued. In
    /// process, learning is synchronous, so this means the number was never issued.
    #[error("sequence number {requested} has not been learned (learned up to {learned})")]
    SequenceAhead {
        /// The requested `min_learned_seq`.
        requested: u64,
        /// The last sequence number learned.
        learned: u64,
    },
}

/// Why a snapshot could not be restored.
#[cfg(feature = "serde")]
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum RestoreError {
    /// The bytes are not a snapshot of this library (bad magic or undecodable).
    #[error("not an lsogp snapshot: {0}")]
    Format(String),
    /// The snapshot was written by an incompatible format version.
    #[error("snapshot format version {got} is not supported (this build reads {expected})")]
    Version {
        /// The version this build reads.
        expected: u32,
        /// The version found in the snapshot.
        got: u32,
    },
    /// The snapshot's model has other dimensions than the caller expects.
    #[error("snapshot has dimensions {got:?} (input, output), expected {expected:?}")]
    DimensionMismatch {
        /// `(input_dim, output_dim)` the caller expects.
        expected: (usize, usize),
        /// `(input_dim, output_dim)` in the snapshot.
        got: (usize, usize),
    },
    /// The parameters stored in the snapshot do not validate.
    #[error("snapshot parameters are invalid: {0}")]
    Params(#[from] ParamError),
    /// The snapshot decodes but its contents are inconsistent.
    #[error("snapshot is corrupt: {0}")]
    Corrupt(&'static str),
}
