//! The samples CSV format of `ctl learn --data` and `lsogp-bench replay`, read once, with the
//! `csv` crate: a header row naming the columns `x0 … x{d-1}` then `y0 … y{m-1}`, then one
//! sample per row. Fields are trimmed and blank lines skipped; every error names the file and
//! the line.

use std::path::{Path, PathBuf};

/// Why a samples CSV could not be read.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DatasetError {
    /// The file could not be opened or read, or is not valid CSV.
    #[error("{}: {source}", path.display())]
    Csv {
        /// The file.
        path: PathBuf,
        /// The csv crate's error (I/O, UTF-8, …).
        #[source]
        source: csv::Error,
    },
    /// The header does not name `x0 … x{d-1}` then `y0 … y{m-1}`.
    #[error("{}:1: the header must be x0,…,x{{d-1}},y0,…,y{{m-1}}, not {header:?}", path.display())]
    Header {
        /// The file.
        path: PathBuf,
        /// The header as read.
        header: String,
    },
    /// A row has another number of fields than the header.
    #[error("{}:{line}: {got} fields, the header has {expected}", path.display())]
    Ragged {
        /// The file.
        path: PathBuf,
        /// Line number (the header is line 1).
        line: u64,
        /// Fields in the header.
        expected: usize,
        /// Fields in the row.
        got: usize,
    },
    /// A field is not a number (or, where finite values are required, not finite).
    #[error("{}:{line}: field {field} is not a {}number: {text:?}", path.display(), if *.finite { "finite " } else { "" })]
    Field {
        /// The file.
        path: PathBuf,
        /// Line number.
        line: u64,
        /// Field number, from 1.
        field: usize,
        /// The text of the field.
        text: String,
        /// Whether finite values were required.
        finite: bool,
    },
    /// No data row after the header.
    #[error("{}: no data rows after the header", path.display())]
    Empty {
        /// The file.
        path: PathBuf,
    },
}

/// A samples CSV being read row by row.
pub struct SamplesCsv {
    path: PathBuf,
    reader: csv::Reader<std::fs::File>,
    record: csv::StringRecord,
    dx: usize,
    dy: usize,
    finite: bool,
}

impl SamplesCsv {
    /// Open `path` and read its header. With `finite`, a NaN or ±Inf field is an error
    /// (otherwise it is passed on, for the model to refuse and count).
    pub fn open(path: &Path, finite: bool) -> Result<Self, DatasetError> {
        let csv_err = |source| DatasetError::Csv {
            path: path.to_path_buf(),
            source,
        };
        let mut reader = csv::ReaderBuilder::new()
            .trim(csv::Trim::All)
            // Rows of another length are reported by line below, not as a parse error.
            .flexible(true)
            .from_path(path)
            .map_err(csv_err)?;
        let header = reader.headers().map_err(csv_err)?.clone();
        let dx = header.iter().take_while(|c| c.starts_with('x')).count();
        let dy = header.len() - dx;
        let names = (0..dx)
            .map(|i| format!("x{i}"))
            .chain((0..dy).map(|j| format!("y{j}")));
        if dx == 0 || dy == 0 || !header.iter().zip(names).all(|(c, want)| c == want) {
            return Err(DatasetError::Header {
                path: path.to_path_buf(),
                header: header.iter().collect::<Vec<_>>().join(","),
            });
        }
        Ok(Self {
            path: path.to_path_buf(),
            reader,
            record: csv::StringRecord::new(),
            dx,
            dy,
            finite,
        })
    }

    /// `(d_x, d_y)` from the header.
    pub fn dims(&self) -> (usize, usize) {
        (self.dx, self.dy)
    }

    /// Append the next row's inputs to `xs` and outputs to `ys`; `false` at the end. Lines
    /// that are empty or only whitespace are skipped.
    pub fn next_row(&mut self, xs: &mut Vec<f64>, ys: &mut Vec<f64>) -> Result<bool, DatasetError> {
        loop {
            let more = self
                .reader
                .read_record(&mut self.record)
                .map_err(|source| DatasetError::Csv {
                    path: self.path.clone(),
                    source,
                })?;
            if !more {
                return Ok(false);
            }
            if self.record.iter().any(|f| !f.is_empty()) {
                break;
            }
        }
        let line = self.record.position().map_or(0, |p| p.line());
        if self.record.len() != self.dx + self.dy {
            return Err(DatasetError::Ragged {
                path: self.path.clone(),
                line,
                expected: self.dx + self.dy,
                got: self.record.len(),
            });
        }
        for (i, f) in self.record.iter().enumerate() {
            let v = f
                .parse::<f64>()
                .ok()
                .filter(|v| !self.finite || v.is_finite())
                .ok_or_else(|| DatasetError::Field {
                    path: self.path.clone(),
                    line,
                    field: i + 1,
                    text: f.to_string(),
                    finite: self.finite,
                })?;
            if i < self.dx {
                xs.push(v);
            } else {
                ys.push(v);
            }
        }
        Ok(true)
    }
}

/// A whole samples CSV in memory.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    /// Input dimension `d_x`.
    pub dx: usize,
    /// Output dimension `d_y`.
    pub dy: usize,
    /// Inputs, one row each.
    pub x: Vec<Vec<f64>>,
    /// Outputs, one row each.
    pub y: Vec<Vec<f64>>,
}

/// Read all of `path`; every value must be finite and there must be at least one row.
pub fn read(path: &Path) -> Result<Dataset, DatasetError> {
    let mut r = SamplesCsv::open(path, true)?;
    let (dx, dy) = r.dims();
    let (mut x, mut y) = (Vec::new(), Vec::new());
    let (mut xs, mut ys) = (Vec::with_capacity(dx), Vec::with_capacity(dy));
    while r.next_row(&mut xs, &mut ys)? {
        x.push(std::mem::replace(&mut xs, Vec::with_capacity(dx)));
        y.push(std::mem::replace(&mut ys, Vec::with_capacity(dy)));
    }
    if x.is_empty() {
        return Err(DatasetError::Empty {
            path: path.to_path_buf(),
        });
    }
    Ok(Dataset { dx, dy, x, y })
}
