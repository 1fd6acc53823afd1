//! Minimal numeric CSV reading with errors that name the file and line.
//!
//! Format: a header row naming columns `x0 … x{d-1}` then `y0 … y{m-1}` (in that order),
//! then one sample per row, comma separated. Blank lines are skipped.

use anyhow::{bail, Context, Result};
use std::path::Path;

/// A numeric data set read from CSV.
pub struct Data {
    /// Input dimension `d`.
    pub dx: usize,
    /// Output dimension `m`.
    pub dy: usize,
    /// Inputs, one row each.
    pub x: Vec<Vec<f64>>,
    /// Outputs, one row each.
    pub y: Vec<Vec<f64>>,
}

fn parse_header(path: &Path, line: &str) -> Result<(usize, usize)> {
    let cols: Vec<&str> = line.split(',').map(str::trim).collect();
    let dx = cols.iter().take_while(|c| c.starts_with('x')).count();
    let dy = cols.len() - dx;
    for (i, c) in cols.iter().enumerate() {
        let want = if i < dx {
            format!("x{i}")
        } else {
            format!("y{}", i - dx)
        };
        if *c != want {
            bail!(
                "{}:1: header column {} is {c:?}, expected {want:?} (columns must be x0…x{{d-1}} then y0…y{{m-1}})",
                path.display(),
                i + 1
            );
        }
    }
    if dx == 0 {
        bail!("{}:1: header has no x columns", path.display());
    }
    if dy == 0 {
        bail!("{}:1: header has no y columns", path.display());
    }
    Ok((dx, dy))
}

/// Read a data file.
pub fn read(path: &Path) -> Result<Data> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let Some((_, header)) = lines.next() else {
        bail!("{}: file is empty (expected a header row)", path.display());
    };
    let (dx, dy) = parse_header(path, header)?;
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for (i, line) in lines {
        let lineno = i + 1;
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() != dx + dy {
            bail!(
                "{}:{lineno}: row has {} fields, the header has {}",
                path.display(),
                fields.len(),
                dx + dy
            );
        }
        let mut row = Vec::with_capacity(dx + dy);
        for (c, f) in fields.iter().enumerate() {
            let v: f64 = f.parse().map_err(|_| {
                anyhow::anyhow!(
                    "{}:{lineno}: field {} is not a number: {f:?}",
                    path.display(),
                    c + 1
                )
            })?;
            if !v.is_finite() {
                bail!(
                    "{}:{lineno}: field {} is not finite: {f}",
                    path.display(),
                    c + 1
                );
            }
            row.push(v);
        }
        y.push(row.split_off(dx));
        x.push(row);
    }
    if x.is_empty() {
        bail!("{}: no data rows after the header", path.display());
    }
    Ok(Data { dx, dy, x, y })
}
