//! The samples CSV format of `ctl learn --data` and `lsogp-bench replay`, read once, with the
//! `csv` crate: a header row naming the columns `x0 … x{d-1}` then `y0 … y{m-1}`, then one
//! sample per row. Fields are trimmed and blank lines skipped; every error names the file and
//! the line.

use std::path::{Path, PathBuf};

/// Why a samples CSV could not be read.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DatasetError {
    /// The file could not be read.
    #[error("cannot read {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not valid CSV (or not UTF-8).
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
    reader: csv::Reader<std::io::Cursor<Vec<u8>>>,
    record: csv::StringRecord,
    /// Newlines before byte `scanned` of the file: the line numbers of errors, counted here
    /// since the csv crate's record positions point before the empty lines it skips.
    newlines: u64,
    scanned: usize,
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
        let bytes = std::fs::read(path).map_err(|source| DatasetError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut reader = csv::ReaderBuilder::new()
            .trim(csv::Trim::All)
            // Rows of another length are reported by line below, not as a parse error.
            .flexible(true)
            .from_reader(std::io::Cursor::new(bytes));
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
            newlines: 0,
            scanned: 0,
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
            // A line of only spaces is one empty field (the empty lines the csv crate skips).
            if !(self.record.len() == 1 && self.record[0].is_empty()) {
                break;
            }
        }
        let line = self.line_of_last_record();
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

impl SamplesCsv {
    /// The line the record just read ends on (from 1).
    fn line_of_last_record(&mut self) -> u64 {
        let data = self.reader.get_ref().get_ref();
        // The reader stands after the record's line end (or at the end of the file).
        let end = usize::try_from(self.reader.position().byte()).unwrap_or(data.len());
        let upto = end.min(data.len()).saturating_sub(1).max(self.scanned);
        self.newlines += data[self.scanned..upto]
            .iter()
            .filter(|&&b| b == b'\n')
            .count() as u64;
        self.scanned = upto;
        self.newlines + 1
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

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::panic)]
    use super::*;

    fn file(text: &str) -> (tempfile::TempDir, PathBuf) {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("s.csv");
        std::fs::write(&p, text).unwrap();
        (d, p)
    }

    #[test]
    fn empty_and_blank_lines_are_skipped_and_errors_name_the_right_line() {
        let (_d, p) = file("x0,x1,y0\n1,2,3\n\n   \n4, 5 ,6\n\n1,abc,3\n");
        let mut r = SamplesCsv::open(&p, true).unwrap();
        let (mut xs, mut ys) = (Vec::new(), Vec::new());
        assert!(r.next_row(&mut xs, &mut ys).unwrap());
        assert!(r.next_row(&mut xs, &mut ys).unwrap());
        assert_eq!((xs, ys), (vec![1.0, 2.0, 4.0, 5.0], vec![3.0, 6.0]));
        let e = r.next_row(&mut Vec::new(), &mut Vec::new()).unwrap_err();
        assert!(
            matches!(
                e,
                DatasetError::Field {
                    line: 7,
                    field: 2,
                    ..
                }
            ),
            "{e}"
        );
        // The same at the end of a file without a final newline.
        let (_d, p) = file("x0,y0\n\n1,2\n3,x");
        let mut r = SamplesCsv::open(&p, true).unwrap();
        assert!(r.next_row(&mut Vec::new(), &mut Vec::new()).unwrap());
        let e = r.next_row(&mut Vec::new(), &mut Vec::new()).unwrap_err();
        assert!(matches!(e, DatasetError::Field { line: 4, .. }), "{e}");
    }

    #[test]
    fn a_row_of_empty_fields_is_an_error_not_a_blank_line() {
        let (_d, p) = file("x0,x1,y0\n,,\n");
        let e = read(&p).unwrap_err();
        assert!(
            matches!(
                e,
                DatasetError::Field {
                    line: 2,
                    field: 1,
                    ..
                }
            ),
            "{e}"
        );
        let (_d, p) = file("x0,y0\n1,2\n3\n");
        let e = read(&p).unwrap_err();
        assert!(
            matches!(
                e,
                DatasetError::Ragged {
                    line: 3,
                    expected: 2,
                    got: 1,
                    ..
                }
            ),
            "{e}"
        );
        let (_d, p) = file("x0,y0\n");
        assert!(matches!(read(&p), Err(DatasetError::Empty { .. })));
        let (_d, p) = file("x0,y0\n1,inf\n");
        assert!(matches!(
            read(&p),
            Err(DatasetError::Field { finite: true, .. })
        ));
    }
}
