//! The snapshot file of the service: written atomically and owner-only, framed with a
//! CRC-32 so a corrupt file is refused at restore (format in service/README.md).

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use lsogp::Lsogp;

use crate::state::Stream;
use crate::ServiceError;

/// Write `bytes` to `path` atomically and owner-only: a fresh temporary file in the same
/// folder, created exclusively (`O_EXCL`, so a symlink or file already at any name is never
/// followed or truncated) with mode 0600 (the `tempfile` crate), written, fsynced, renamed
/// over `path`, then the folder fsynced. A crash leaves either the old or the new file, never a
/// torn one, and no other user can read the learned data.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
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
    tmp.write_all(bytes)?;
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

/// Magic of the service's snapshot file, version 2 (version 1, `LSOGPSV1`, had no checksum).
const SNAPSHOT_MAGIC: &[u8; 8] = b"LSOGPSV2";

/// The snapshot file's content: `LSOGPSV2`, the CRC-32 (IEEE) of everything after these 12
/// bytes (little-endian u32), then the model (binary format) and the per-stream progress, so a
/// restarted service keeps answering read-your-writes queries of the clients it had.
pub(crate) fn encode_snapshot(model: &Lsogp, streams: &HashMap<u64, Stream>) -> Vec<u8> {
    let m = model.to_bytes();
    let mut out = Vec::with_capacity(20 + m.len() + streams.len() * 16);
    out.extend_from_slice(SNAPSHOT_MAGIC);
    out.extend_from_slice(&[0; 4]);
    out.extend_from_slice(&(m.len() as u64).to_le_bytes());
    out.extend_from_slice(&m);
    out.extend_from_slice(&(streams.len() as u64).to_le_bytes());
    for (id, st) in streams {
        out.extend_from_slice(&id.to_le_bytes());
        out.extend_from_slice(&st.seq.to_le_bytes());
    }
    let crc = crc32fast::hash(&out[12..]);
    out[8..12].copy_from_slice(&crc.to_le_bytes());
    out
}

pub(crate) fn decode_snapshot(
    b: &[u8],
    dx: usize,
    dy: usize,
) -> Result<(Lsogp, HashMap<u64, Stream>), String> {
    let b = if b.get(..8) == Some(b"LSOGPSV1".as_slice()) {
        // Written before snapshots carried a checksum: restored unchecked (the next snapshot
        // is written as version 2).
        tracing::warn!("restoring a version 1 snapshot, which has no checksum");
        &b[8..]
    } else if b.get(..8) == Some(SNAPSHOT_MAGIC.as_slice()) {
        let stored = b
            .get(8..12)
            .and_then(|s| s.try_into().ok())
            .map(u32::from_le_bytes)
            .ok_or("truncated header")?;
        let computed = crc32fast::hash(&b[12..]);
        if stored != computed {
            return Err(format!(
                "checksum mismatch (stored {stored:#010x}, computed {computed:#010x}): the file \
                 is corrupt"
            ));
        }
        &b[12..]
    } else {
        return Err("not an lsogp-service snapshot".into());
    };
    let u64_at = |o: usize| -> Result<u64, String> {
        b.get(o..o + 8)
            .and_then(|s| s.try_into().ok())
            .map(u64::from_le_bytes)
            .ok_or_else(|| "truncated".to_string())
    };
    let n = usize::try_from(u64_at(0)?).map_err(|_| "model length")?;
    let model_bytes = b
        .get(8..8usize.saturating_add(n))
        .ok_or("truncated model")?;
    let model = Lsogp::from_bytes_expecting(model_bytes, dx, dy).map_err(|e| e.to_string())?;
    let k = usize::try_from(u64_at(8 + n)?).map_err(|_| "stream count")?;
    if k > (b.len() - 16 - n) / 16 {
        return Err("truncated stream table".into());
    }
    let mut streams = HashMap::with_capacity(k);
    for i in 0..k {
        let o = 16 + n + 16 * i;
        let seq = u64_at(o + 8)?;
        streams.insert(
            u64_at(o)?,
            Stream {
                seq,
                learn_ns: 0,
                last: 0,
            },
        );
    }
    Ok((model, streams))
}

/// Restore a snapshot for a model of dimensions `(dx, dy)`.
pub fn read_snapshot(path: &Path, dx: usize, dy: usize) -> Result<Lsogp, ServiceError> {
    read_with_streams(path, dx, dy).map(|(m, _)| m)
}

/// The model of the snapshot at `path` and each stream's progress in it: `(stream_id, the
/// highest seq processed)`, what a restored service resumes from (a soak harness compares
/// the first sample after a restart with it).
pub fn read_snapshot_with_streams(
    path: &Path,
    dx: usize,
    dy: usize,
) -> Result<(Lsogp, Vec<(u64, u64)>), ServiceError> {
    read_with_streams(path, dx, dy).map(|(m, s)| (m, s.iter().map(|(k, v)| (*k, v.seq)).collect()))
}

/// The model and the per-stream progress of the snapshot at `path`; errors name the file.
pub(crate) fn read_with_streams(
    path: &Path,
    dx: usize,
    dy: usize,
) -> Result<(Lsogp, HashMap<u64, Stream>), ServiceError> {
    let err = |reason: String| ServiceError::Snapshot {
        path: path.to_path_buf(),
        reason,
    };
    let b = std::fs::read(path).map_err(|e| err(e.to_string()))?;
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
        let streams = [(7u64, 30u64), (9, 4)]
            .into_iter()
            .map(|(id, seq)| {
                (
                    id,
                    Stream {
                        seq,
                        learn_ns: 0,
                        last: 0,
                    },
                )
            })
            .collect();
        (m, streams)
    }

    #[test]
    fn a_snapshot_round_trips() {
        let (m, s) = small();
        let (m2, s2) = decode_snapshot(&encode_snapshot(&m, &s), 2, 1).unwrap();
        assert!(m2 == m);
        assert_eq!(s2.len(), 2);
        assert_eq!(s2[&7].seq, 30);
        assert_eq!(s2[&9].seq, 4);
    }

    #[test]
    fn a_flipped_bit_or_byte_anywhere_is_refused() {
        let (m, s) = small();
        let good = encode_snapshot(&m, &s);
        for i in 0..good.len() {
            for mask in [0x01u8, 0x80, 0xFF] {
                let mut bad = good.clone();
                bad[i] ^= mask;
                let r = decode_snapshot(&bad, 2, 1);
                assert!(r.is_err(), "byte {i} ^ {mask:#04x} was accepted");
                if i >= 12 || (8..12).contains(&i) {
                    let e = r.err().unwrap();
                    assert!(e.contains("checksum"), "byte {i}: {e}");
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

    #[test]
    fn a_version_1_snapshot_still_restores() {
        let (m, s) = small();
        let v2 = encode_snapshot(&m, &s);
        let mut v1 = b"LSOGPSV1".to_vec();
        v1.extend_from_slice(&v2[12..]);
        let (m1, s1) = decode_snapshot(&v1, 2, 1).unwrap();
        assert!(m1 == m);
        assert_eq!(s1.len(), 2);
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
}
