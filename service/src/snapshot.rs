//! The snapshot file of the service: written atomically and owner-only, framed with a
//! CRC-32 so a corrupt file is refused at restore (format in service/README.md).

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use lsogp::Lsogp;

use crate::refit::SavedReservoir;

use crate::state::Stream;
use crate::ServiceError;

/// Write `bytes` to `path` atomically and owner-only: a fresh temporary file in the same
/// folder, created exclusively (`O_EXCL`, so a symlink or file already at any name is never
/// followed or truncated) with mode 0600 (the `tempfile` crate), written, fsynced, renamed
/// over `path`, then the folder fsynced. A crash leaves either the old or the new file, never a
/// torn one, and no other user can read the learned data.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_atomically_unless(path, bytes, || false)
}

/// The error inside the one [`write_atomically_unless`] returns when it was abandoned.
#[derive(Debug, thiserror::Error)]
#[error("snapshot write abandoned for a later one")]
pub(crate) struct Abandoned;

/// Whether `e` is an abandoned write's (not a failure of the disk, even one of kind
/// `Interrupted`).
pub(crate) fn is_abandoned(e: &std::io::Error) -> bool {
    e.get_ref().is_some_and(|inner| inner.is::<Abandoned>())
}

/// Bytes written between two checks of [`write_atomically_unless`]'s `abandon`.
const WRITE_CHUNK: usize = 4 << 20;

/// [`write_atomically`], abandoned as soon as `abandon` returns true (checked before each
/// 4 MiB and before the fsync): the temporary file is removed, `path` keeps its previous file,
/// and the error carries [`Abandoned`] ([`is_abandoned`]).
pub(crate) fn write_atomically_unless(
    path: &Path,
    bytes: &[u8],
    abandon: impl Fn() -> bool,
) -> std::io::Result<()> {
    let interrupted = || std::io::Error::other(Abandoned);
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let stem = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut tmp = tempfile::Builder::new()
        .prefix(&format!(".{stem}."))
        .suffix(".tmp")
        .tempfile_in(dir)?;
    for chunk in bytes.chunks(WRITE_CHUNK) {
        if abandon() {
            return Err(interrupted());
        }
        tmp.write_all(chunk)?;
    }
    if abandon() {
        return Err(interrupted());
    }
    tmp.as_file().sync_all()?;
    // On failure the temporary file is removed when the error's handle drops.
    tmp.persist(path).map_err(|e| e.error)?;
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Remove the temporary files [`write_atomically`] leaves for `path` when the process dies
/// mid-write (`.NAME.*.tmp` regular files beside it); returns how many. Called at start.
pub fn remove_stale_temporaries(path: &Path) -> usize {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let Some(stem) = path.file_name().map(|n| n.to_string_lossy().into_owned()) else {
        return 0;
    };
    let prefix = format!(".{stem}.");
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .flatten()
        .filter(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.starts_with(&prefix)
                && name.ends_with(".tmp")
                && e.file_type().is_ok_and(|t| t.is_file())
        })
        .filter(|e| std::fs::remove_file(e.path()).is_ok())
        .count()
}

/// Why a snapshot file was refused.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SnapshotError {
    /// The file could not be read.
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// The file does not start with a snapshot magic (`LSOGPSV1` … `LSOGPSV5`).
    #[error("not an lsogp-service snapshot")]
    NotASnapshot,
    /// The CRC-32 stored in the file is not the CRC-32 of its contents.
    #[error(
        "checksum mismatch (stored {stored:#010x}, computed {computed:#010x}): the file is corrupt"
    )]
    Checksum {
        /// The CRC-32 in the header.
        stored: u32,
        /// The CRC-32 of the contents.
        computed: u32,
    },
    /// The file ends inside a field.
    #[error("truncated ({0})")]
    Truncated(&'static str),
    /// The contents (versions 3 and 4) do not decode.
    #[error("the contents do not decode: {0}")]
    Framing(#[source] postcard::Error),
    /// The model inside does not restore (other dimensions, another format version, …).
    #[error("{0}")]
    Model(#[source] lsogp::RestoreError),
    /// A row of the refits' reservoir is not a sample the service would have kept: a value
    /// that is NaN, ±Inf or above `1e100` in magnitude, or rows that are not whole.
    #[error("reservoir row {row}: value {value} (index {index}) is no sample the service keeps")]
    Reservoir {
        /// The row (from 0).
        row: usize,
        /// The index of the value in the row (`d_x` inputs, then `d_y` outputs); for rows that
        /// are not whole, the number of values left over.
        index: usize,
        /// The bad value (NaN for rows that are not whole).
        value: f64,
    },
}

/// Refuse a reservoir whose rows are not what the service keeps (checked like live samples,
/// so a crafted file cannot make the next fit fail).
fn checked_reservoir(
    r: Option<SavedReservoir>,
    width: usize,
) -> Result<Option<SavedReservoir>, SnapshotError> {
    let Some(r) = r else {
        return Ok(None);
    };
    let width = width.max(1);
    if r.rows.len() % width != 0 {
        return Err(SnapshotError::Reservoir {
            row: r.rows.len() / width,
            index: r.rows.len() % width,
            value: f64::NAN,
        });
    }
    let bad = r
        .rows
        .iter()
        .position(|v| !v.is_finite() || v.abs() > lsogp::params::MAX_ABS_VALUE);
    match bad {
        Some(i) => Err(SnapshotError::Reservoir {
            row: i / width,
            index: i % width,
            value: r.rows[i],
        }),
        None => Ok(Some(r)),
    }
}

/// Magic of the service's snapshot file, version 5 (serde framing, with the `fitted` flag,
/// the reservoir and the journal position). Version 4 (`LSOGPSV4`) had no journal
/// position; version 3 (`LSOGPSV3`) the same framing without the flag and the reservoir;
/// version 2 (`LSOGPSV2`) the same checksum over a hand-written layout; version 1 no
/// checksum.
const SNAPSHOT_MAGIC: &[u8; 8] = b"LSOGPSV5";

/// What a snapshot file holds after its magic and checksum (postcard, through serde).
#[derive(serde::Serialize, serde::Deserialize)]
struct Contents<'a> {
    /// The model, in the core's own binary format (`Lsogp::to_bytes`: its magic and
    /// version inside; its parameters, fitted or not, are part of it).
    #[serde(borrow)]
    model: std::borrow::Cow<'a, [u8]>,
    /// `(stream_id, highest seq processed)` per stream.
    streams: Vec<(u64, u64)>,
    /// Whether the model's parameters came from a fit (`--fit-after`, `ctl fit`).
    fitted: bool,
    /// The reservoir of raw samples refits rebuild from (none when it is turned off).
    reservoir: Option<SavedReservoir>,
    /// The journal position the snapshot covers: every journal record below it is in the
    /// model (none: written without a journal).
    journal_lsn: Option<u64>,
}

/// Version 4's contents (read only).
#[derive(serde::Deserialize)]
struct ContentsV4<'a> {
    #[serde(borrow)]
    model: std::borrow::Cow<'a, [u8]>,
    streams: Vec<(u64, u64)>,
    fitted: bool,
    reservoir: Option<SavedReservoir>,
}

/// Version 3's contents (read only).
#[derive(serde::Deserialize)]
struct ContentsV3<'a> {
    #[serde(borrow)]
    model: std::borrow::Cow<'a, [u8]>,
    streams: Vec<(u64, u64)>,
}

/// A restored snapshot.
pub(crate) struct Restored {
    /// The model.
    pub(crate) model: Lsogp,
    /// The per-stream progress.
    pub(crate) streams: HashMap<u64, Stream>,
    /// Whether the parameters were fitted.
    pub(crate) fitted: bool,
    /// The refits' reservoir (versions 4 and 5).
    pub(crate) reservoir: Option<SavedReservoir>,
    /// The journal position it covers (version 5, written with a journal).
    pub(crate) journal_lsn: Option<u64>,
}

/// The snapshot file's content: `LSOGPSV5`, the CRC-32 (IEEE) of everything after these 12
/// bytes (little-endian u32), then [`Contents`] (the model, the per-stream progress, so a
/// restarted service keeps answering read-your-writes queries of the clients it had, and the
/// `fitted` flag and the reservoir) in postcard.
pub(crate) fn encode_snapshot(
    model: &Lsogp,
    streams: &[(u64, u64)],
    fitted: bool,
    reservoir: Option<&SavedReservoir>,
    journal_lsn: Option<u64>,
) -> Result<Vec<u8>, SnapshotError> {
    let contents = Contents {
        model: std::borrow::Cow::Owned(model.to_bytes()),
        streams: streams.to_vec(),
        fitted,
        reservoir: reservoir.cloned(),
        journal_lsn,
    };
    let mut header = SNAPSHOT_MAGIC.to_vec();
    header.extend_from_slice(&[0; 4]);
    let mut out = postcard::to_extend(&contents, header).map_err(SnapshotError::Framing)?;
    let crc = crc32fast::hash(&out[12..]);
    out[8..12].copy_from_slice(&crc.to_le_bytes());
    Ok(out)
}

/// `(stream_id, highest seq processed)` per stream: what a snapshot keeps of the table.
pub(crate) fn stream_pairs(streams: &HashMap<u64, Stream>) -> Vec<(u64, u64)> {
    streams.iter().map(|(id, st)| (*id, st.seq)).collect()
}

fn stream_table(pairs: impl IntoIterator<Item = (u64, u64)>) -> HashMap<u64, Stream> {
    pairs
        .into_iter()
        .map(|(id, seq)| {
            (
                id,
                Stream {
                    seq,
                    ..Stream::default()
                },
            )
        })
        .collect()
}

/// The contents after a verified checksum.
fn checked(b: &[u8]) -> Result<&[u8], SnapshotError> {
    let stored = b
        .get(8..12)
        .and_then(|s| s.try_into().ok())
        .map(u32::from_le_bytes)
        .ok_or(SnapshotError::Truncated("header"))?;
    let computed = crc32fast::hash(&b[12..]);
    if stored != computed {
        return Err(SnapshotError::Checksum { stored, computed });
    }
    Ok(&b[12..])
}

/// All of `b` as postcard `T`.
fn whole<'a, T: serde::Deserialize<'a>>(b: &'a [u8]) -> Result<T, SnapshotError> {
    let (c, rest) = postcard::take_from_bytes(b).map_err(SnapshotError::Framing)?;
    if !rest.is_empty() {
        return Err(SnapshotError::Framing(
            postcard::Error::DeserializeBadEncoding,
        ));
    }
    Ok(c)
}

pub(crate) fn decode_snapshot(b: &[u8], dx: usize, dy: usize) -> Result<Restored, SnapshotError> {
    let model = |m: &[u8]| Lsogp::from_bytes_expecting(m, dx, dy).map_err(SnapshotError::Model);
    let unfitted = |(model, streams): (Lsogp, HashMap<u64, Stream>)| Restored {
        model,
        streams,
        fitted: false,
        reservoir: None,
        journal_lsn: None,
    };
    match b.get(..8) {
        Some(magic) if magic == SNAPSHOT_MAGIC.as_slice() => {
            let c: Contents<'_> = whole(checked(b)?)?;
            Ok(Restored {
                model: model(&c.model)?,
                streams: stream_table(c.streams),
                fitted: c.fitted,
                reservoir: checked_reservoir(c.reservoir, dx + dy)?,
                journal_lsn: c.journal_lsn,
            })
        }
        Some(b"LSOGPSV4") => {
            let c: ContentsV4<'_> = whole(checked(b)?)?;
            Ok(Restored {
                model: model(&c.model)?,
                streams: stream_table(c.streams),
                fitted: c.fitted,
                reservoir: checked_reservoir(c.reservoir, dx + dy)?,
                journal_lsn: None,
            })
        }
        Some(b"LSOGPSV3") => {
            let c: ContentsV3<'_> = whole(checked(b)?)?;
            Ok(unfitted((model(&c.model)?, stream_table(c.streams))))
        }
        Some(b"LSOGPSV2") => legacy(checked(b)?, model).map(unfitted),
        // Written before snapshots carried a checksum: restored unchecked (the next snapshot
        // is written as version 5).
        Some(b"LSOGPSV1") => {
            tracing::warn!("restoring a version 1 snapshot, which has no checksum");
            legacy(&b[8..], model).map(unfitted)
        }
        _ => Err(SnapshotError::NotASnapshot),
    }
}

/// The layout of versions 1 and 2 (read only): the model's length (u64 LE) and bytes, the
/// number of streams (u64 LE), then `(stream_id, seq)` as u64 LE pairs.
fn legacy(
    b: &[u8],
    model: impl Fn(&[u8]) -> Result<Lsogp, SnapshotError>,
) -> Result<(Lsogp, HashMap<u64, Stream>), SnapshotError> {
    let u64_at = |o: usize, what| -> Result<u64, SnapshotError> {
        b.get(o..o.saturating_add(8))
            .and_then(|s| s.try_into().ok())
            .map(u64::from_le_bytes)
            .ok_or(SnapshotError::Truncated(what))
    };
    let n = usize::try_from(u64_at(0, "model length")?)
        .map_err(|_| SnapshotError::Truncated("model length"))?;
    let m = model(
        b.get(8..8usize.saturating_add(n))
            .ok_or(SnapshotError::Truncated("model"))?,
    )?;
    let k = usize::try_from(u64_at(8 + n, "stream count")?)
        .map_err(|_| SnapshotError::Truncated("stream count"))?;
    if k > (b.len() - 16 - n) / 16 {
        return Err(SnapshotError::Truncated("stream table"));
    }
    let pairs = (0..k)
        .map(|i| {
            let o = 16 + n + 16 * i;
            Ok((u64_at(o, "stream table")?, u64_at(o + 8, "stream table")?))
        })
        .collect::<Result<Vec<_>, SnapshotError>>()?;
    Ok((m, stream_table(pairs)))
}

/// Restore a snapshot for a model of dimensions `(dx, dy)`.
pub fn read_snapshot(path: &Path, dx: usize, dy: usize) -> Result<Lsogp, ServiceError> {
    read_with_streams(path, dx, dy).map(|r| r.model)
}

/// The model of the snapshot at `path` and each stream's progress in it: `(stream_id, the
/// highest seq processed)`, what a restored service resumes from (a soak harness compares
/// the first sample after a restart with it).
pub fn read_snapshot_with_streams(
    path: &Path,
    dx: usize,
    dy: usize,
) -> Result<(Lsogp, Vec<(u64, u64)>), ServiceError> {
    read_with_streams(path, dx, dy).map(|r| {
        let streams = r.streams.iter().map(|(k, v)| (*k, v.seq)).collect();
        (r.model, streams)
    })
}

/// The model, the per-stream progress and the `fitted` flag of the snapshot at `path`; errors
/// name the file.
pub(crate) fn read_with_streams(
    path: &Path,
    dx: usize,
    dy: usize,
) -> Result<Restored, ServiceError> {
    let err = |source: SnapshotError| ServiceError::Snapshot {
        path: path.to_path_buf(),
        source,
    };
    let b = std::fs::read(path).map_err(|e| err(e.into()))?;
    decode_snapshot(&b, dx, dy).map_err(err)
}

#[cfg(test)]
pub(crate) mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
    use super::*;

    pub(crate) fn small() -> (Lsogp, HashMap<u64, Stream>) {
        let p = lsogp::Params {
            r_max: 8,
            ..lsogp::Params::new(2, 1)
        };
        let mut m = Lsogp::new(p.check().unwrap());
        for i in 0..30 {
            let x = [(i as f64 * 0.37).sin() * 2.0, (i as f64 * 0.91).cos() * 2.0];
            m.learn(&x, &[x[0] * x[1]]).unwrap();
        }
        let streams = stream_table([(7u64, 30u64), (9, 4)]);
        (m, streams)
    }

    #[test]
    fn a_snapshot_round_trips_with_its_fitted_flag() {
        let (m, s) = small();
        let saved = SavedReservoir {
            rows: vec![0.5, -1.0, 2.0, 0.25, 0.75, 1.5],
            seen: 9,
            rng: 77,
        };
        for (fitted, reservoir, lsn) in [(false, None, None), (true, Some(&saved), Some(1234))] {
            let r = decode_snapshot(
                &encode_snapshot(&m, &stream_pairs(&s), fitted, reservoir, lsn).unwrap(),
                2,
                1,
            )
            .unwrap();
            assert_eq!(r.journal_lsn, lsn);
            assert!(r.model == m);
            assert_eq!(r.streams.len(), 2);
            assert_eq!(r.streams[&7].seq, 30);
            assert_eq!(r.streams[&9].seq, 4);
            assert_eq!(r.fitted, fitted);
            assert_eq!(r.reservoir.as_ref(), reservoir);
        }
    }

    #[test]
    fn a_reservoir_with_a_bad_row_is_refused_naming_row_index_and_value() {
        let (m, s) = small();
        for (rows, row, index) in [
            (vec![0.5, -1.0, 2.0, 0.25, f64::NAN, 1.5], 1, 1),
            (vec![0.5, -1.0, f64::INFINITY], 0, 2),
            (vec![0.5, -1.0, 2.0, 1e300, 0.75, 1.5], 1, 0),
            (vec![0.5, -1.0, 2.0, 0.25], 1, 1),
        ] {
            let saved = SavedReservoir {
                rows,
                seen: 9,
                rng: 77,
            };
            let bytes = encode_snapshot(&m, &stream_pairs(&s), true, Some(&saved), None).unwrap();
            let e = decode_snapshot(&bytes, 2, 1).err().unwrap();
            assert!(
                matches!(e, SnapshotError::Reservoir { row: r, index: i, .. } if (r, i) == (row, index)),
                "{e}"
            );
            assert!(
                e.to_string().contains(&format!("reservoir row {row}")),
                "{e}"
            );
        }
    }

    #[test]
    fn a_version_3_snapshot_restores_as_not_fitted() {
        #[derive(serde::Serialize)]
        struct V3<'a> {
            model: &'a [u8],
            streams: Vec<(u64, u64)>,
        }
        let (m, s) = small();
        let bytes = m.to_bytes();
        let body = postcard::to_allocvec(&V3 {
            model: &bytes,
            streams: vec![(7, 30), (9, 4)],
        })
        .unwrap();
        let mut file = b"LSOGPSV3".to_vec();
        file.extend_from_slice(&crc32fast::hash(&body).to_le_bytes());
        file.extend_from_slice(&body);
        let r = decode_snapshot(&file, 2, 1).unwrap();
        assert!(r.model == m && !r.fitted && r.reservoir.is_none());
        assert_eq!((r.streams.len(), r.streams[&7].seq), (s.len(), 30));
    }

    #[test]
    fn a_version_4_snapshot_restores_without_a_journal_position() {
        #[derive(serde::Serialize)]
        struct V4<'a> {
            model: &'a [u8],
            streams: Vec<(u64, u64)>,
            fitted: bool,
            reservoir: Option<SavedReservoir>,
        }
        let (m, _) = small();
        let bytes = m.to_bytes();
        let saved = SavedReservoir {
            rows: vec![0.5, 1.0, 2.0],
            seen: 1,
            rng: 3,
        };
        let body = postcard::to_allocvec(&V4 {
            model: &bytes,
            streams: vec![(7, 30)],
            fitted: true,
            reservoir: Some(saved.clone()),
        })
        .unwrap();
        let mut file = b"LSOGPSV4".to_vec();
        file.extend_from_slice(&crc32fast::hash(&body).to_le_bytes());
        file.extend_from_slice(&body);
        let r = decode_snapshot(&file, 2, 1).unwrap();
        assert!(r.model == m && r.fitted && r.journal_lsn.is_none());
        assert_eq!(r.reservoir, Some(saved));
    }

    #[test]
    fn a_flipped_bit_or_byte_anywhere_is_refused() {
        let (m, s) = small();
        let saved = SavedReservoir {
            rows: vec![1.0; 6],
            seen: 3,
            rng: 5,
        };
        let good = encode_snapshot(&m, &stream_pairs(&s), true, Some(&saved), Some(77)).unwrap();
        for i in 0..good.len() {
            for mask in [0x01u8, 0x80, 0xFF] {
                let mut bad = good.clone();
                bad[i] ^= mask;
                let r = decode_snapshot(&bad, 2, 1);
                assert!(r.is_err(), "byte {i} ^ {mask:#04x} was accepted");
                if i >= 8 {
                    let e = r.err().unwrap();
                    assert!(matches!(e, SnapshotError::Checksum { .. }), "byte {i}: {e}");
                }
            }
        }
        // Truncation anywhere is refused too.
        for n in 0..good.len() {
            assert!(
                decode_snapshot(&good[..n], 2, 1).is_err(),
                "truncated to {n}"
            );
        }
    }

    /// The layout versions 1 and 2 wrote (a copy of the old encoder, for the tests).
    fn legacy_body(m: &Lsogp, s: &HashMap<u64, Stream>) -> Vec<u8> {
        let mb = m.to_bytes();
        let mut out = (mb.len() as u64).to_le_bytes().to_vec();
        out.extend_from_slice(&mb);
        out.extend_from_slice(&(s.len() as u64).to_le_bytes());
        for (id, st) in s {
            out.extend_from_slice(&id.to_le_bytes());
            out.extend_from_slice(&st.seq.to_le_bytes());
        }
        out
    }

    #[test]
    fn version_1_and_2_snapshots_still_restore() {
        let (m, s) = small();
        let body = legacy_body(&m, &s);
        let mut v1 = b"LSOGPSV1".to_vec();
        v1.extend_from_slice(&body);
        let mut v2 = b"LSOGPSV2".to_vec();
        v2.extend_from_slice(&crc32fast::hash(&body).to_le_bytes());
        v2.extend_from_slice(&body);
        for file in [v1, v2] {
            let r = decode_snapshot(&file, 2, 1).unwrap();
            let (m1, s1) = (r.model, r.streams);
            assert!(m1 == m && !r.fitted);
            assert_eq!((s1.len(), s1[&7].seq, s1[&9].seq), (2, 30, 4));
        }
        // A version 2 file with a flipped bit is refused by its checksum.
        let mut bad = b"LSOGPSV2".to_vec();
        bad.extend_from_slice(&crc32fast::hash(&body).to_le_bytes());
        bad.extend_from_slice(&body);
        bad[40] ^= 1;
        assert!(matches!(
            decode_snapshot(&bad, 2, 1),
            Err(SnapshotError::Checksum { .. })
        ));
    }

    #[test]
    fn snapshots_are_written_owner_only_and_never_through_a_symlink() {
        use std::os::unix::fs::{symlink, PermissionsExt};
        let dir = tempfile::tempdir().unwrap();
        let victim = dir.path().join("victim");
        std::fs::write(&victim, "precious").unwrap();
        let path = dir.path().join("m.snap");
        // The fixed temporary name earlier versions used, and a guess at a random one.
        symlink(&victim, dir.path().join("m.tmp")).unwrap();
        symlink(&victim, dir.path().join("m.snap.tmp")).unwrap();
        write_atomically(&path, b"first").unwrap();
        write_atomically(&path, b"second").unwrap();
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
        assert_eq!(std::fs::read(&path).unwrap(), b"second");
        let meta = std::fs::symlink_metadata(&path).unwrap();
        assert!(meta.file_type().is_file());
        assert_eq!(meta.permissions().mode() & 0o777, 0o600);
        // Nothing else is left in the folder.
        let mut names: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(names, ["m.snap", "m.snap.tmp", "m.tmp", "victim"]);
        // What a write killed midway leaves is removed at the next start, and nothing else.
        std::fs::write(dir.path().join(".m.snap.AbC123.tmp"), "torn").unwrap();
        assert_eq!(remove_stale_temporaries(&path), 1);
        assert_eq!(std::fs::read(&path).unwrap(), b"second");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 4);
    }

    #[test]
    fn an_abandoned_write_keeps_the_previous_file_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.snap");
        write_atomically(&path, b"kept").unwrap();
        // Abandoned after the first of three chunks, and before the fsync.
        let big = vec![7u8; 2 * WRITE_CHUNK + 1];
        for after in [1, 3] {
            let checks = std::cell::Cell::new(0);
            let e = write_atomically_unless(&path, &big, || {
                checks.set(checks.get() + 1);
                checks.get() > after
            })
            .unwrap_err();
            assert!(is_abandoned(&e), "{e:?}");
            assert!(!is_abandoned(&std::io::ErrorKind::Interrupted.into()));
            assert_eq!(checks.get(), after + 1);
            assert_eq!(std::fs::read(&path).unwrap(), b"kept");
            assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        }
        write_atomically_unless(&path, &big, || false).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), big);
    }
}
