//! The journal's files: segments of CRC-framed records, and reading them back.
//!
//! A segment is named by the log sequence number (LSN) of its first record,
//! `{lsn:020}.seg`, and holds:
//! - a 24-byte header: the magic `LSOGPJ01`, `d_x` and `d_y` (u32 little-endian each) and
//!   the first LSN (u64 little-endian);
//! - records, each `[u32 len][u32 crc][payload]` (little-endian; `crc` is the CRC-32 (IEEE)
//!   of the payload, `len` its length), the payload being one byte of kind and then:
//!   - kind 1, a sample: stream id and seq (u64 each), then `d_x + d_y` f64 (x, then y);
//!   - kind 2, a reset of the model (nothing more).
//!
//! Records are numbered by LSN, consecutively across segments.

use std::path::{Path, PathBuf};

/// The segment header's magic.
pub(crate) const MAGIC: &[u8; 8] = b"LSOGPJ01";
/// Header bytes.
pub(crate) const HEADER: usize = 24;
/// Bytes of a record's framing (`len`, `crc`).
pub(crate) const FRAME: usize = 8;
/// A sample record.
pub(crate) const KIND_SAMPLE: u8 = 1;
/// A reset record.
pub(crate) const KIND_RESET: u8 = 2;

/// What a record holds.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Record {
    /// A sample of stream `stream` (0: none) with sequence number `seq`.
    Sample {
        /// Stream id.
        stream: u64,
        /// Sequence number.
        seq: u64,
        /// `x` then `y`.
        values: Vec<f64>,
    },
    /// The model was reset.
    Reset,
}

/// The file name of the segment whose first record has `lsn`.
pub(crate) fn file_name(lsn: u64) -> String {
    format!("{lsn:020}.seg")
}

/// The first LSN a segment's file name gives, if it is one.
pub(crate) fn lsn_of(name: &str) -> Option<u64> {
    let stem = name.strip_suffix(".seg")?;
    (stem.len() == 20 && stem.bytes().all(|b| b.is_ascii_digit()))
        .then(|| stem.parse().ok())
        .flatten()
}

/// The header of a segment of `d_x`, `d_y` starting at `lsn`.
pub(crate) fn header(dx: usize, dy: usize, lsn: u64) -> [u8; HEADER] {
    let mut h = [0u8; HEADER];
    h[..8].copy_from_slice(MAGIC);
    h[8..12].copy_from_slice(&(dx as u32).to_le_bytes());
    h[12..16].copy_from_slice(&(dy as u32).to_le_bytes());
    h[16..24].copy_from_slice(&lsn.to_le_bytes());
    h
}

/// Encode a sample record into `out` (cleared first; its capacity is reused).
pub(crate) fn encode_sample(out: &mut Vec<u8>, stream: u64, seq: u64, x: &[f64], y: &[f64]) {
    out.clear();
    out.extend_from_slice(&[0u8; FRAME]);
    out.push(KIND_SAMPLE);
    out.extend_from_slice(&stream.to_le_bytes());
    out.extend_from_slice(&seq.to_le_bytes());
    for v in x.iter().chain(y) {
        out.extend_from_slice(&v.to_le_bytes());
    }
    frame(out);
}

/// Encode a reset record into `out`.
pub(crate) fn encode_reset(out: &mut Vec<u8>) {
    out.clear();
    out.extend_from_slice(&[0u8; FRAME]);
    out.push(KIND_RESET);
    frame(out);
}

/// Fill in the framing of the record in `out` (payload after the first `FRAME` bytes).
fn frame(out: &mut [u8]) {
    let len = (out.len() - FRAME) as u32;
    let crc = crc32fast::hash(&out[FRAME..]);
    out[..4].copy_from_slice(&len.to_le_bytes());
    out[4..8].copy_from_slice(&crc.to_le_bytes());
}

/// What reading a segment found wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SegmentError {
    /// The header is missing, of another format, or of other dimensions or LSN than the
    /// file name and the model say.
    #[error("{}: bad segment header ({what})", path.display())]
    Header {
        /// The segment.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
    /// A record whose checksum or contents are wrong, with records after it.
    #[error("{}: corrupt record at byte offset {offset} ({what})", path.display())]
    Corrupt {
        /// The segment.
        path: PathBuf,
        /// Where the bad record starts.
        offset: u64,
        /// What is wrong.
        what: &'static str,
    },
}

/// A segment read back.
#[derive(Debug)]
pub(crate) struct Scan {
    /// Its records, in order.
    pub(crate) records: Vec<Record>,
    /// Bytes of the valid prefix (header and whole records).
    pub(crate) valid: u64,
    /// Where the file ends after the valid prefix: a torn last record (a write cut short)
    /// or, with [`Scan::corrupt`], a bad one with more after it.
    pub(crate) torn: Option<u64>,
    /// The first bad record when records follow it (set only when reading tolerantly).
    pub(crate) corrupt: Option<SegmentError>,
}

/// Read segment `bytes` (the file `path`) of `d_x`, `d_y`, whose first record has `lsn`.
///
/// A record cut short by the end of the file, or the file's last record with a bad
/// checksum, is a torn tail (`Scan::torn`: the offset to truncate at). A bad record with
/// more bytes after it is corruption: an error, or with `tolerant` the valid prefix and the
/// error in `Scan::corrupt`.
pub(crate) fn scan(
    path: &Path,
    bytes: &[u8],
    dx: usize,
    dy: usize,
    lsn: u64,
    tolerant: bool,
) -> Result<Scan, SegmentError> {
    let header_err = |what: String| SegmentError::Header {
        path: path.to_path_buf(),
        what,
    };
    if bytes.len() < HEADER {
        // A segment created at the moment of a crash, before its header was complete.
        return Ok(Scan {
            records: Vec::new(),
            valid: 0,
            torn: Some(0),
            corrupt: None,
        });
    }
    if &bytes[..8] != MAGIC {
        return Err(header_err("not a journal segment".into()));
    }
    let u32_at =
        |i: usize| u32::from_le_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
    let (hdx, hdy) = (u32_at(8) as usize, u32_at(12) as usize);
    if (hdx, hdy) != (dx, dy) {
        return Err(header_err(format!(
            "dimensions ({hdx}, {hdy}), the model's are ({dx}, {dy})"
        )));
    }
    let mut first = [0u8; 8];
    first.copy_from_slice(&bytes[16..24]);
    if u64::from_le_bytes(first) != lsn {
        return Err(header_err(format!(
            "first LSN {}, the file name says {lsn}",
            u64::from_le_bytes(first)
        )));
    }
    let sample_len = 1 + 16 + 8 * (dx + dy);
    let mut records = Vec::new();
    let mut at = HEADER;
    loop {
        if at == bytes.len() {
            return Ok(Scan {
                records,
                valid: at as u64,
                torn: None,
                corrupt: None,
            });
        }
        let bad = |what: &'static str| SegmentError::Corrupt {
            path: path.to_path_buf(),
            offset: at as u64,
            what,
        };
        let rest = bytes.len() - at;
        if rest < FRAME {
            return Ok(torn(records, at));
        }
        let len = u32_at(at) as usize;
        let crc = u32_at(at + 4);
        if len == 0 && bytes[at..].iter().all(|&b| b == 0) {
            // Zeros to the end: space the file system gave a write that a crash cut short.
            return Ok(torn(records, at));
        }
        if len > sample_len.max(1) || len == 0 {
            // A length no record has: garbage, torn if nothing whole could follow.
            if rest < FRAME + sample_len {
                return Ok(torn(records, at));
            }
            return corrupt(records, at, bad("impossible length"), tolerant);
        }
        if rest < FRAME + len {
            return Ok(torn(records, at));
        }
        let payload = &bytes[at + FRAME..at + FRAME + len];
        let end = at + FRAME + len;
        if crc32fast::hash(payload) != crc {
            if end == bytes.len() {
                return Ok(torn(records, at));
            }
            return corrupt(records, at, bad("checksum mismatch"), tolerant);
        }
        let record = match (payload[0], len) {
            (KIND_RESET, 1) => Record::Reset,
            (KIND_SAMPLE, l) if l == sample_len => {
                let u64_at = |i: usize| {
                    let mut b = [0u8; 8];
                    b.copy_from_slice(&payload[i..i + 8]);
                    u64::from_le_bytes(b)
                };
                Record::Sample {
                    stream: u64_at(1),
                    seq: u64_at(9),
                    values: (0..dx + dy)
                        .map(|k| f64::from_bits(u64_at(17 + 8 * k)))
                        .collect(),
                }
            }
            _ => return corrupt(records, at, bad("unknown kind or length"), tolerant),
        };
        records.push(record);
        at = end;
    }
}

fn torn(records: Vec<Record>, at: usize) -> Scan {
    Scan {
        records,
        valid: at as u64,
        torn: Some(at as u64),
        corrupt: None,
    }
}

fn corrupt(
    records: Vec<Record>,
    at: usize,
    e: SegmentError,
    tolerant: bool,
) -> Result<Scan, SegmentError> {
    if !tolerant {
        return Err(e);
    }
    Ok(Scan {
        records,
        valid: at as u64,
        torn: Some(at as u64),
        corrupt: Some(e),
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
    use super::*;

    fn segment(n: usize) -> (Vec<u8>, Vec<Record>) {
        let mut bytes = header(2, 1, 40).to_vec();
        let mut want = Vec::new();
        let mut buf = Vec::new();
        for i in 0..n {
            if i == 3 {
                encode_reset(&mut buf);
                want.push(Record::Reset);
            } else {
                let (x, y) = ([i as f64, -0.5], [f64::from_bits(0x7ff8_0000_0000_0001)]);
                encode_sample(&mut buf, 9, i as u64 + 1, &x, &y);
                want.push(Record::Sample {
                    stream: 9,
                    seq: i as u64 + 1,
                    values: vec![x[0], x[1], y[0]],
                });
            }
            bytes.extend_from_slice(&buf);
        }
        (bytes, want)
    }

    fn same(a: &[Record], b: &[Record]) -> bool {
        let bits = |r: &Record| match r {
            Record::Sample {
                stream,
                seq,
                values,
            } => {
                let mut v = vec![*stream, *seq];
                v.extend(values.iter().map(|f| f.to_bits()));
                v
            }
            Record::Reset => vec![u64::MAX],
        };
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| bits(x) == bits(y))
    }

    #[test]
    fn records_read_back_bit_for_bit() {
        let (bytes, want) = segment(6);
        let s = scan(Path::new("s"), &bytes, 2, 1, 40, false).unwrap();
        assert!(same(&s.records, &want));
        assert_eq!((s.valid, s.torn), (bytes.len() as u64, None));
        assert_eq!(lsn_of(&file_name(40)), Some(40));
        assert_eq!(lsn_of("00000000000000000040.seg.bad"), None);
    }

    #[test]
    fn a_file_cut_at_any_byte_of_its_last_record_is_a_torn_tail() {
        let (bytes, want) = segment(6);
        let last = bytes.len() - (FRAME + 1 + 16 + 24);
        let s = scan(Path::new("s"), &bytes[..last], 2, 1, 40, false).unwrap();
        assert_eq!(
            (s.records.len(), s.torn),
            (5, None),
            "a cut between records"
        );
        for cut in last + 1..bytes.len() {
            let s = scan(Path::new("s"), &bytes[..cut], 2, 1, 40, false).unwrap();
            assert!(same(&s.records, &want[..5]), "cut at {cut}");
            assert_eq!(s.torn, Some(last as u64), "cut at {cut}");
        }
        // A header cut short: no records, truncated to nothing.
        for cut in 0..HEADER {
            let s = scan(Path::new("s"), &bytes[..cut], 2, 1, 40, false).unwrap();
            assert_eq!((s.records.len(), s.torn), (0, Some(0)));
        }
    }

    #[test]
    fn a_bad_record_before_the_last_is_refused_with_its_offset_or_kept_apart() {
        let (mut bytes, want) = segment(6);
        let second = HEADER + FRAME + 1 + 16 + 24;
        bytes[second + FRAME + 3] ^= 0x10;
        let e = scan(Path::new("s"), &bytes, 2, 1, 40, false).unwrap_err();
        assert_eq!(
            e,
            SegmentError::Corrupt {
                path: "s".into(),
                offset: second as u64,
                what: "checksum mismatch"
            }
        );
        let s = scan(Path::new("s"), &bytes, 2, 1, 40, true).unwrap();
        assert!(same(&s.records, &want[..1]));
        assert_eq!(s.torn, Some(second as u64));
        assert!(s.corrupt.is_some());
        // Other dimensions or another first LSN are refused by the header.
        assert!(scan(Path::new("s"), &bytes, 3, 1, 40, true).is_err());
        assert!(scan(Path::new("s"), &bytes, 2, 1, 41, true).is_err());
    }
}
