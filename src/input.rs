//! The one input check of every `learn`, `predict` and `jacobian`, in process and over IPC:
//! dimensions, then finiteness, then magnitude ([`crate::params::MAX_ABS_VALUE`]). The IPC
//! client runs it before publishing, so a transport refuses exactly what the model refuses.

use crate::error::{InputError, Which};
use crate::params::MAX_ABS_VALUE;

fn check_values(which: Which, v: &[f64], expected: usize) -> Result<(), InputError> {
    if v.len() != expected {
        return Err(InputError::Dimension {
            which,
            expected,
            got: v.len(),
        });
    }
    if let Some((index, &value)) = v.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(InputError::NotFinite {
            which,
            index,
            value,
        });
    }
    if let Some((index, &value)) = v.iter().enumerate().find(|(_, v)| v.abs() > MAX_ABS_VALUE) {
        return Err(InputError::TooLarge {
            which,
            index,
            value,
        });
    }
    Ok(())
}

/// Check a query input: `input_dim` components, each finite and at most
/// [`crate::params::MAX_ABS_VALUE`] in magnitude.
pub fn check_input(x: &[f64], input_dim: usize) -> Result<(), InputError> {
    check_values(Which::Input, x, input_dim)
}

/// Check a sample: both lengths first (`x`, then `y`), then the values of `x`, then of `y`.
pub fn check_sample(
    x: &[f64],
    y: &[f64],
    input_dim: usize,
    output_dim: usize,
) -> Result<(), InputError> {
    let dims = [
        (Which::Input, x.len(), input_dim),
        (Which::Output, y.len(), output_dim),
    ];
    if let Some(&(which, got, expected)) = dims.iter().find(|(_, got, want)| got != want) {
        return Err(InputError::Dimension {
            which,
            expected,
            got,
        });
    }
    check_values(Which::Input, x, input_dim)?;
    check_values(Which::Output, y, output_dim)
}
