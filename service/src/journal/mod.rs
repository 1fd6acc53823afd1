//! The sample journal: every sample the service accepts is appended here before it is
//! learned, so a crash loses nothing that was acknowledged, and a restart that replays the
//! journal after the last snapshot equals an uninterrupted run (the learner is
//! deterministic: the same samples in the same order give the same model, bit for bit).
//!
//! - **Files.** A folder (`--journal PATH`, by default `SNAPSHOT.journal` beside the
//!   snapshot) of segments, each named by the log sequence number (LSN) of its first record
//!   (format in `segment.rs`). Records are numbered consecutively from the journal's creation.
//! - **Appending** (the learning thread): each sample's record is encoded into a buffer
//!   before the sample is learned, and the buffer goes to the current segment in one `write`
//!   (`Journal::write_out`): when the service loop asks for it (after each pass, except
//!   while an ingest request is being learned with nobody else waiting, so a 256-row request
//!   is one `write`, not 256), when the buffer is full (`OUT_BYTES`), and before a rotation.
//!   It never waits for the disk. A record still in the buffer is not durable, so nothing
//!   acknowledged is lost when a crash loses the buffer.
//! - **Durability** ([`Fsync`], `--journal-fsync`): a helper thread calls `fdatasync` on the
//!   segments written since its last call: at once after each append with `always` (group
//!   commit: one call covers every record appended before it started), every `MS` with
//!   `interval:MS`, never with `never`. `Journal::durable` is the LSN below which every
//!   record is on disk (with `never`: handed to the kernel). Acknowledgements wait for it.
//! - **Snapshots.** A snapshot records the LSN it covers (`Journal::rotate` starts a new
//!   segment there); once the snapshot is durable, `Journal::drop_before` deletes the
//!   segments it covers, so the disk holds one snapshot plus the samples since.
//! - **Restart** (`Journal::open`): the segments are read back; a record cut short at the
//!   end of a segment (a torn write) is truncated with a warning naming the offset (and, if
//!   that segment is not the last, the later ones, never acknowledged, are moved aside); a
//!   bad record anywhere else refuses the start (the files are left untouched) unless
//!   `recover` is set, which keeps the valid prefix and moves the rest aside into
//!   `NAME.corrupt-OFFSET`, never deleting it. The records after the snapshot's LSN are
//!   handed back for replay; appending continues in a fresh segment.

pub(crate) mod segment;
mod sync;

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

pub use segment::SegmentError;
use segment::{Record, Scan};
pub(crate) use sync::Stats;

/// When the journal's records are flushed to disk (`--journal-fsync`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fsync {
    /// After every append (group commit): an acknowledgement means the sample is on disk;
    /// a crash of the machine loses nothing acknowledged.
    Always,
    /// Every so often: an acknowledgement waits for the next flush (up to this long plus the
    /// flush's own time); a crash of the machine loses nothing acknowledged either, and a
    /// sample not yet acknowledged may be lost with up to this much of the stream.
    Interval(Duration),
    /// Never (the kernel writes when it likes): an acknowledgement is sent once the record is
    /// written to the kernel. A crash of the service loses nothing acknowledged; a crash of
    /// the machine loses what the kernel had not written yet.
    Never,
}

/// The default of `--journal-fsync`: `interval:100`.
pub const DEFAULT_FSYNC: Fsync = Fsync::Interval(Duration::from_millis(100));

impl std::str::FromStr for Fsync {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "always" => Ok(Self::Always),
            "never" => Ok(Self::Never),
            _ => {
                let ms = s.strip_prefix("interval:").ok_or_else(|| {
                    format!("journal fsync policy {s:?}: expected always, interval:MS or never")
                })?;
                match ms.parse::<u64>() {
                    Ok(v) if (1..=60_000).contains(&v) => {
                        Ok(Self::Interval(Duration::from_millis(v)))
                    }
                    _ => Err(format!(
                        "journal fsync interval {ms:?}: expected 1 to 60000 milliseconds"
                    )),
                }
            }
        }
    }
}

impl std::fmt::Display for Fsync {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Always => f.write_str("always"),
            Self::Interval(d) => write!(f, "interval:{}", d.as_millis()),
            Self::Never => f.write_str("never"),
        }
    }
}

/// Why the journal could not be opened.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum JournalError {
    /// A file or the folder could not be read, created or written.
    #[error("journal {}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
    /// A segment is corrupt before its end (start with `--journal-recover` to keep the valid
    /// prefix and move the rest aside).
    #[error("{0} (the journal was left as it is; --journal-recover keeps the records before it and moves the rest aside)")]
    Segment(#[source] SegmentError),
    /// The restored snapshot was written without a journal (`--no-journal`, or an older
    /// version) but the journal folder holds segments: replaying them onto it could learn
    /// samples twice.
    #[error("journal {}: the snapshot was written without a journal position, but the folder holds segments of an earlier journal; move the folder aside (or start with --no-journal)", dir.display())]
    Stale {
        /// The journal folder.
        dir: PathBuf,
    },
    /// The segments do not follow each other (one is missing, or two overlap).
    #[error("journal {}: segment {name} starts at record {got}, the one before ends at {want}", dir.display())]
    Gap {
        /// The journal folder.
        dir: PathBuf,
        /// The segment.
        name: String,
        /// Its first LSN.
        got: u64,
        /// The LSN the previous segment ended at.
        want: u64,
    },
}

/// Bytes of records the journal buffers before it writes them out on its own (a 256-row
/// ingest request of the arm preset, `d_x + d_y = 10`, is about 29 KiB).
pub(crate) const OUT_BYTES: usize = 64 * 1024;

/// A record read back at start: its LSN and contents.
pub(crate) type Replay = Vec<(u64, Record)>;

/// The journal as the learning thread holds it.
pub(crate) struct Journal {
    dir: PathBuf,
    dx: usize,
    dy: usize,
    /// The segment being appended to, and its first LSN.
    file: Arc<File>,
    segment: u64,
    /// The LSN the next record gets.
    next: u64,
    /// Encoding scratch (one record; allocated once).
    buf: Vec<u8>,
    /// Records encoded but not yet written to the segment (at most [`OUT_BYTES`] and one
    /// record; allocated once), and the LSN after the last record written.
    out: Vec<u8>,
    written: u64,
    /// Live segments (first LSN, bytes), oldest first.
    segments: Vec<(u64, u64)>,
    /// The LSN the last snapshot covers.
    snapshot_lsn: u64,
    /// A write failed: nothing appended since is acknowledged.
    failed: bool,
    sync: sync::Syncer,
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> JournalError + '_ {
    move |source| JournalError::Io {
        path: path.to_path_buf(),
        source,
    }
}

impl Journal {
    /// Open (or create) the journal in `dir` for a model of `d_x`, `d_y`, read back what it
    /// holds and hand back the records from `from` on (the LSN the restored snapshot covers;
    /// 0 without one), then start a fresh segment for appending.
    ///
    /// `from` is `None` when a snapshot was restored that records no journal position: a
    /// journal with segments is then refused ([`JournalError::Stale`]).
    pub(crate) fn open(
        dir: &Path,
        dx: usize,
        dy: usize,
        from: Option<u64>,
        policy: Fsync,
        recover: bool,
    ) -> Result<(Self, Replay), JournalError> {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        restrict(dir);
        // The folder's own entry must be durable too, or a crash of the machine could lose
        // it with every segment in it.
        if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
            File::open(parent)
                .and_then(|d| d.sync_all())
                .map_err(io_err(parent))?;
        }
        let mut names: Vec<(u64, String)> = std::fs::read_dir(dir)
            .map_err(io_err(dir))?
            .flatten()
            .filter_map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                segment::lsn_of(&name).map(|l| (l, name))
            })
            .collect();
        names.sort();
        let Some(from) = from.or(names.is_empty().then_some(0)) else {
            return Err(JournalError::Stale {
                dir: dir.to_path_buf(),
            });
        };
        // Segments wholly below `from` (the next one starts at or below it) are covered by
        // the snapshot: not read, deleted once the journal is open (a crash may have left
        // them after the snapshot became durable).
        let covered = names.windows(2).take_while(|w| w[1].0 <= from).count();
        let stale: Vec<PathBuf> = names[..covered].iter().map(|n| dir.join(&n.1)).collect();
        let names = &names[covered..];
        if let Some((first, name)) = names.first() {
            if *first > from {
                return Err(JournalError::Gap {
                    dir: dir.to_path_buf(),
                    name: name.clone(),
                    got: *first,
                    want: from,
                });
            }
        }
        let (replay, mut segments, next) = read_back(dir, names, (dx, dy), from, recover)?;
        let end = next.unwrap_or(from);
        if end < from {
            tracing::warn!(
                journal_end = end,
                snapshot = from,
                "the snapshot covers records the journal does not hold: its segments are all covered"
            );
        }
        let next = end.max(from);
        // A last segment already starting there (no records) is appended to.
        if segments.last().is_some_and(|s| s.0 == next) {
            segments.pop();
        }
        let (file, bytes) = create_segment(dir, dx, dy, next, true)?;
        segments.push((next, bytes));
        let sync =
            sync::Syncer::start(Arc::clone(&file), dir, next, policy).map_err(io_err(dir))?;
        let mut journal = Self {
            dir: dir.to_path_buf(),
            dx,
            dy,
            file,
            segment: next,
            next,
            buf: Vec::with_capacity(segment::FRAME + 17 + 8 * (dx + dy)),
            out: Vec::with_capacity(OUT_BYTES + segment::FRAME + 17 + 8 * (dx + dy)),
            written: next,
            segments,
            snapshot_lsn: from,
            failed: false,
            sync,
        };
        // Segments the restored snapshot covers wholly are not needed any more.
        journal.drop_before(from);
        for path in stale {
            if let Err(e) = std::fs::remove_file(&path) {
                tracing::warn!(path = %path.display(), error = %e, "cannot delete a journal segment the snapshot covers");
            }
        }
        Ok((journal, replay))
    }

    /// Append a sample of stream `stream` (0: none) with `seq`; returns its LSN, or `None`
    /// if the write failed (logged; nothing appended from then on is acknowledged).
    pub(crate) fn append_sample(
        &mut self,
        stream: u64,
        seq: u64,
        x: &[f64],
        y: &[f64],
    ) -> Option<u64> {
        segment::encode_sample(&mut self.buf, stream, seq, x, y);
        self.write()
    }

    /// Append a reset of the model.
    pub(crate) fn append_reset(&mut self) -> Option<u64> {
        segment::encode_reset(&mut self.buf);
        self.write()
    }

    /// Buffer the encoded record; returns its LSN.
    fn write(&mut self) -> Option<u64> {
        if self.failed {
            return None;
        }
        if self.out.len() + self.buf.len() > OUT_BYTES {
            self.write_out();
        }
        self.out.extend_from_slice(&self.buf);
        let lsn = self.next;
        self.next += 1;
        Some(lsn)
    }

    /// Write the buffered records to the segment, in one `write`, and tell the flushing
    /// thread (under `never` they count as durable from here). A failed write is logged;
    /// nothing appended from then on is acknowledged.
    pub(crate) fn write_out(&mut self) {
        if self.out.is_empty() {
            return;
        }
        if !self.failed {
            if let Err(e) = (&*self.file).write_all(&self.out) {
                tracing::error!(dir = %self.dir.display(), error = %e, "journal write failed: samples from now on are learned but never acknowledged");
                self.failed = true;
            } else {
                if let Some(s) = self.segments.last_mut() {
                    s.1 += self.out.len() as u64;
                }
                self.written = self.next;
                self.sync.appended(self.written);
            }
        }
        self.out.clear();
    }

    /// Every record below this LSN is durable under the policy.
    pub(crate) fn durable(&self) -> u64 {
        self.sync.durable()
    }

    /// Whether a write failed (nothing appended since is acknowledged: the samples are
    /// learned, the requests waiting for them time out).
    pub(crate) fn failed(&self) -> bool {
        self.failed || self.sync.failed()
    }

    /// The LSN the next record gets.
    pub(crate) fn next_lsn(&self) -> u64 {
        self.next
    }

    /// Start a new segment at the next LSN (a snapshot is being taken there); returns that
    /// LSN. The old segment is flushed by the helper before it reports anything after it.
    pub(crate) fn rotate(&mut self) -> u64 {
        // The old segment's records go to it first.
        self.write_out();
        if self.failed || self.segment == self.next {
            return self.next;
        }
        match create_segment(&self.dir, self.dx, self.dy, self.next, false) {
            Ok((file, bytes)) => {
                self.file = Arc::clone(&file);
                self.segment = self.next;
                self.segments.push((self.next, bytes));
                self.sync.rotate(file);
            }
            Err(e) => {
                // Appending goes on in the old segment; the snapshot still records its LSN,
                // and dropping before it keeps the segment it is in.
                tracing::warn!(error = %e, "cannot start a new journal segment");
            }
        }
        self.next
    }

    /// A snapshot covering every record below `lsn` is durable: delete the segments wholly
    /// below it. Returns how many were deleted.
    pub(crate) fn drop_before(&mut self, lsn: u64) -> usize {
        self.snapshot_lsn = self.snapshot_lsn.max(lsn);
        let mut gone = 0;
        while self.segments.len() > 1 && self.segments[1].0 <= lsn {
            let (first, _) = self.segments.remove(0);
            // Deleted by the flushing thread (an unlink of a large file takes time).
            self.sync.delete(self.dir.join(segment::file_name(first)));
            gone += 1;
        }
        gone
    }

    /// Bytes of the live segments.
    pub(crate) fn bytes(&self) -> u64 {
        self.segments.iter().map(|s| s.1).sum()
    }

    /// Records appended since the LSN the last durable snapshot covers.
    pub(crate) fn records_since_snapshot(&self) -> u64 {
        self.next.saturating_sub(self.snapshot_lsn)
    }

    /// The helper's fsync figures.
    pub(crate) fn stats(&self) -> Stats {
        self.sync.stats()
    }

    /// A waker the helper pokes when [`Journal::durable`] advances (for an event-mode
    /// service sleeping with acknowledgements held).
    pub(crate) fn set_waker(&mut self, w: Arc<crate::wake::Waker>) {
        self.sync.set_waker(w);
    }
}

impl Drop for Journal {
    /// What is buffered is written out (a service that stops cleanly leaves every record
    /// it learned in its journal; its flushing thread flushes them as it stops).
    fn drop(&mut self) {
        self.write_out();
    }
}

/// The model a service restarted now from snapshot `snapshot` and journal `dir` would hold,
/// computed here without touching either (for harnesses that check restarts: the records
/// after the snapshot's position are learned with the service's duplicate rule, a named
/// stream's seq only rising). A torn last record is skipped, as the service truncates it.
pub fn recovered_model(
    snapshot: &Path,
    dir: &Path,
    dx: usize,
    dy: usize,
) -> Result<lsogp::Lsogp, crate::ServiceError> {
    let r = crate::snapshot::read_with_streams(snapshot, dx, dy)?;
    let (mut model, from) = (r.model, r.journal_lsn.unwrap_or(0));
    let mut streams: std::collections::HashMap<u64, u64> =
        r.streams.iter().map(|(k, v)| (*k, v.seq)).collect();
    let mut names: Vec<(u64, String)> = std::fs::read_dir(dir)
        .map_err(io_err(dir))
        .map_err(crate::ServiceError::from)?
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            segment::lsn_of(&name).map(|l| (l, name))
        })
        .collect();
    names.sort();
    for (lsn, name) in names {
        let path = dir.join(&name);
        let bytes = std::fs::read(&path)
            .map_err(io_err(&path))
            .map_err(crate::ServiceError::from)?;
        let s = segment::scan(&path, &bytes, dx, dy, lsn, false)
            .map_err(|e| crate::ServiceError::from(JournalError::Segment(e)))?;
        for (k, record) in s.records.into_iter().enumerate() {
            if lsn + (k as u64) < from {
                continue;
            }
            match record {
                Record::Sample {
                    stream,
                    seq,
                    values,
                } => {
                    if stream != 0 {
                        let last = streams.entry(stream).or_insert(0);
                        if *last >= seq {
                            continue;
                        }
                        *last = seq;
                    }
                    let (x, y) = values.split_at(dx);
                    let _ = model.learn(x, y);
                }
                Record::Reset => model.reset(),
            }
        }
    }
    Ok(model)
}

/// What [`read_back`] found: the records to replay, each segment's first LSN and valid
/// bytes, and the LSN after the last record.
type ReadBack = (Replay, Vec<(u64, u64)>, Option<u64>);

/// Read the segments `names` (sorted by first LSN, the first at or below `from`) back, in
/// order: the records from `from` on, each segment's first LSN and valid bytes, and the LSN
/// after the last record (`None`: no segments).
///
/// A segment whose last record is torn is truncated there, whichever segment it is. If it
/// is not the last, the machine went down after a rotation before the flush that covers
/// the old segment's tail; the flushing thread reports nothing of a newer segment durable
/// before the older ones are flushed, so nothing after the torn record was acknowledged,
/// and the later segments are moved aside (`NAME.after-torn`, never deleted). Records
/// missing between two segments refuse the start ([`JournalError::Gap`]) unless
/// `recover`, which moves the later segments aside the same way.
fn read_back(
    dir: &Path,
    names: &[(u64, String)],
    (dx, dy): (usize, usize),
    from: u64,
    recover: bool,
) -> Result<ReadBack, JournalError> {
    let mut replay = Vec::new();
    let mut segments = Vec::new();
    let mut next: Option<u64> = None;
    for (i, (lsn, name)) in names.iter().enumerate() {
        let path = dir.join(name);
        if let Some(want) = next {
            if want != *lsn {
                if recover && want < *lsn {
                    set_aside(dir, &names[i..])?;
                    break;
                }
                return Err(JournalError::Gap {
                    dir: dir.to_path_buf(),
                    name: name.clone(),
                    got: *lsn,
                    want,
                });
            }
        }
        let bytes = std::fs::read(&path).map_err(io_err(&path))?;
        let s =
            segment::scan(&path, &bytes, dx, dy, *lsn, recover).map_err(JournalError::Segment)?;
        let torn_early = i + 1 < names.len() && s.torn.is_some() && s.corrupt.is_none();
        let s = settle(&path, &bytes, s)?;
        // What was read back may still be only in the page cache (a kill leaves it
        // there): durable before anything it holds is acknowledged again.
        std::fs::File::open(&path)
            .and_then(|f| f.sync_data())
            .map_err(io_err(&path))?;
        let (n, valid) = (s.records.len() as u64, s.valid);
        for (k, r) in s.records.into_iter().enumerate() {
            let at = lsn + k as u64;
            if at >= from {
                replay.push((at, r));
            }
        }
        next = Some(lsn + n);
        segments.push((*lsn, valid));
        if torn_early {
            set_aside(dir, &names[i + 1..])?;
            break;
        }
    }
    Ok((replay, segments, next))
}

/// Move the segments `names` aside (`NAME.after-torn`): kept, never read again.
fn set_aside(dir: &Path, names: &[(u64, String)]) -> Result<(), JournalError> {
    for (_, name) in names {
        let path = dir.join(name);
        let aside = dir.join(format!("{name}.after-torn"));
        std::fs::rename(&path, &aside).map_err(io_err(&path))?;
        tracing::warn!(segment = %path.display(), aside = %aside.display(), "journal: a segment after a torn or missing record was moved aside (none of its records was acknowledged)");
    }
    Ok(())
}

/// Apply what a scan found: truncate a torn tail and move a corrupt rest aside.
fn settle(path: &Path, bytes: &[u8], s: Scan) -> Result<Scan, JournalError> {
    let Some(cut) = s.torn else {
        return Ok(s);
    };
    if let Some(e) = &s.corrupt {
        let aside = path.with_extension(format!("seg.corrupt-{cut}"));
        std::fs::write(&aside, &bytes[cut as usize..]).map_err(io_err(&aside))?;
        tracing::warn!(error = %e, aside = %aside.display(), "journal recovery: the records from the corrupt one on were moved aside");
    } else {
        tracing::warn!(path = %path.display(), offset = cut, bytes = bytes.len() as u64 - cut, "journal: a torn last record (a write cut short by a crash) was truncated");
    }
    let f = std::fs::OpenOptions::new()
        .write(true)
        .open(path)
        .map_err(io_err(path))?;
    f.set_len(cut).map_err(io_err(path))?;
    f.sync_all().map_err(io_err(path))?;
    Ok(s)
}

/// Create segment `lsn` (owner-only) and write its header; with `sync`, make it and the
/// folder entry durable now (at start; at a rotation the flushing thread does it before it
/// reports any record of the segment durable).
fn create_segment(
    dir: &Path,
    dx: usize,
    dy: usize,
    lsn: u64,
    sync: bool,
) -> Result<(Arc<File>, u64), JournalError> {
    let path = dir.join(segment::file_name(lsn));
    let mut opts = std::fs::OpenOptions::new();
    opts.append(true).create(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut opts, 0o600);
    let mut f = opts.open(&path).map_err(io_err(&path))?;
    let made = (|| {
        if f.metadata()?.len() == 0 {
            f.write_all(&segment::header(dx, dy, lsn))?;
        }
        if sync {
            f.sync_all()?;
            if let Ok(d) = File::open(dir) {
                let _ = d.sync_all();
            }
        }
        f.metadata().map(|m| m.len())
    })();
    match made {
        Ok(len) => Ok((Arc::new(f), len)),
        Err(e) => {
            // No half-made segment is left behind for the next start to trip on (at start
            // the segment may hold records: only a new one is removed).
            if !sync {
                let _ = std::fs::remove_file(&path);
            }
            Err(io_err(&path)(e))
        }
    }
}

/// Owner-only folder (the samples are the robot's data).
fn restrict(dir: &Path) {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let _ = std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700));
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
    use super::*;

    fn dir(test: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("lsogp-journal-{}-{test}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn sample(i: u64) -> ([f64; 2], [f64; 1]) {
        ([i as f64 * 0.5, -(i as f64)], [i as f64 * 0.25])
    }

    /// A journal of `n` samples of stream 7 (seqs 1..=n), closed (flushed).
    fn written(d: &Path, n: u64, policy: Fsync) {
        let (mut j, replay) = Journal::open(d, 2, 1, Some(0), policy, false).unwrap();
        assert!(replay.is_empty());
        for i in 1..=n {
            let (x, y) = sample(i);
            assert_eq!(j.append_sample(7, i, &x, &y), Some(i - 1));
        }
    }

    fn seqs(r: &Replay) -> Vec<u64> {
        r.iter()
            .map(|(_, rec)| match rec {
                Record::Sample { seq, .. } => *seq,
                Record::Reset => 0,
            })
            .collect()
    }

    #[test]
    fn records_come_back_after_the_snapshot_position_and_appending_goes_on() {
        for policy in [Fsync::Always, DEFAULT_FSYNC, Fsync::Never] {
            let d = dir("replay");
            written(&d, 10, policy);
            let (mut j, replay) = Journal::open(&d, 2, 1, Some(4), policy, false).unwrap();
            assert_eq!(seqs(&replay), (5..=10).collect::<Vec<_>>(), "{policy}");
            assert_eq!(replay[0].0, 4);
            let (x, y) = sample(11);
            assert_eq!(j.append_sample(7, 11, &x, &y), Some(10));
            j.append_reset();
            drop(j);
            let (_, replay) = Journal::open(&d, 2, 1, Some(0), policy, false).unwrap();
            assert_eq!(
                seqs(&replay),
                [(1..=11).collect::<Vec<_>>(), vec![0]].concat()
            );
            let _ = std::fs::remove_dir_all(&d);
        }
    }

    #[test]
    fn records_are_buffered_and_durable_only_once_written_out() {
        let d = dir("buffer");
        let (mut j, _) = Journal::open(&d, 2, 1, Some(0), Fsync::Never, false).unwrap();
        let seg = d.join(segment::file_name(0));
        let len = || std::fs::metadata(&seg).unwrap().len();
        let (empty, rec) = (len(), (segment::FRAME + 17 + 24) as u64);
        for i in 1..=3 {
            let (x, y) = sample(i);
            j.append_sample(7, i, &x, &y).unwrap();
        }
        assert_eq!((j.durable(), len()), (0, empty), "buffered, not written");
        j.write_out();
        assert_eq!((j.durable(), len()), (3, empty + 3 * rec));
        assert_eq!(j.bytes(), empty + 3 * rec);
        // A full buffer is written out on its own, whole records only.
        let n = OUT_BYTES as u64 / rec + 1;
        for i in 4..4 + n {
            let (x, y) = sample(i);
            j.append_sample(7, i, &x, &y).unwrap();
        }
        let durable = j.durable();
        assert!(durable > 3 && durable < 3 + n, "{durable}");
        assert_eq!(len(), empty + durable * rec);
        // Dropped (a clean stop), the rest is written too.
        drop(j);
        let (_, replay) = Journal::open(&d, 2, 1, Some(0), Fsync::Never, false).unwrap();
        assert_eq!(seqs(&replay), (1..4 + n).collect::<Vec<_>>());
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_record_cut_at_any_byte_is_truncated_and_the_rest_replays() {
        let d = dir("torn");
        written(&d, 5, Fsync::Always);
        let seg = d.join(segment::file_name(0));
        let whole = std::fs::read(&seg).unwrap();
        let last = whole.len() - (segment::FRAME + 17 + 24);
        for cut in last + 1..whole.len() {
            std::fs::write(&seg, &whole[..cut]).unwrap();
            // Remove the segment the previous open started.
            let _ = std::fs::remove_file(d.join(segment::file_name(4)));
            let (j, replay) = Journal::open(&d, 2, 1, Some(0), Fsync::Never, false).unwrap();
            assert_eq!(seqs(&replay), vec![1, 2, 3, 4], "cut at {cut}");
            assert_eq!(j.next_lsn(), 4);
            drop(j);
            assert_eq!(std::fs::metadata(&seg).unwrap().len(), last as u64);
        }
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_torn_segment_before_the_last_keeps_its_prefix_and_moves_the_later_ones_aside() {
        let rec = segment::FRAME + 17 + 24;
        for (cut, recover) in [(3, false), (rec, false), (rec, true)] {
            let d = dir("torn-early");
            // Segments 0 (records 0..5) and 5 (records 5..8), as a rotation leaves them.
            let (mut j, _) = Journal::open(&d, 2, 1, Some(0), Fsync::Never, false).unwrap();
            for i in 1..=8 {
                let (x, y) = sample(i);
                j.append_sample(7, i, &x, &y).unwrap();
                if i == 5 {
                    assert_eq!(j.rotate(), 5);
                }
            }
            drop(j);
            // The machine went down before the old segment's tail was flushed: its last
            // record is cut (3 bytes short: torn), or lost whole (a gap before segment 5).
            let seg0 = d.join(segment::file_name(0));
            let whole = std::fs::read(&seg0).unwrap();
            std::fs::write(&seg0, &whole[..whole.len() - cut]).unwrap();
            let aside = d.join(format!("{}.after-torn", segment::file_name(5)));
            let opened = Journal::open(&d, 2, 1, Some(0), Fsync::Never, recover);
            if cut == rec && !recover {
                let e = opened.err().unwrap();
                assert!(
                    matches!(
                        e,
                        JournalError::Gap {
                            got: 5,
                            want: 4,
                            ..
                        }
                    ),
                    "{e}"
                );
                assert!(!aside.exists(), "left as it was");
            } else {
                let (j, replay) = opened.unwrap();
                assert_eq!(seqs(&replay), vec![1, 2, 3, 4], "cut {cut}");
                assert_eq!(j.next_lsn(), 4);
                assert!(aside.exists(), "moved aside, not deleted");
                drop(j);
                // Started again, it reads the same.
                let (_, replay) = Journal::open(&d, 2, 1, Some(0), Fsync::Never, false).unwrap();
                assert_eq!(seqs(&replay), vec![1, 2, 3, 4]);
            }
            let _ = std::fs::remove_dir_all(&d);
        }
    }

    #[test]
    fn a_corrupt_record_refuses_the_start_unless_recovering_which_keeps_the_rest_aside() {
        let d = dir("corrupt");
        written(&d, 5, Fsync::Always);
        let seg = d.join(segment::file_name(0));
        let mut bytes = std::fs::read(&seg).unwrap();
        let second = segment::HEADER + segment::FRAME + 17 + 24;
        bytes[second + segment::FRAME + 5] ^= 1;
        std::fs::write(&seg, &bytes).unwrap();
        let e = Journal::open(&d, 2, 1, Some(0), Fsync::Never, false)
            .err()
            .unwrap();
        let msg = e.to_string();
        assert!(msg.contains(&format!("byte offset {second}")), "{msg}");
        assert_eq!(std::fs::read(&seg).unwrap(), bytes, "left as it was");
        let (_, replay) = Journal::open(&d, 2, 1, Some(0), Fsync::Never, true).unwrap();
        assert_eq!(seqs(&replay), vec![1]);
        let aside = d.join(format!("{}.corrupt-{second}", segment::file_name(0)));
        assert_eq!(std::fs::read(&aside).unwrap(), bytes[second..].to_vec());
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_durable_snapshot_drops_the_segments_it_covers() {
        let d = dir("rotate");
        let (mut j, _) = Journal::open(&d, 2, 1, Some(0), Fsync::Always, false).unwrap();
        let mut at = Vec::new();
        for round in 0..4u64 {
            for i in 0..50 {
                let (x, y) = sample(round * 50 + i + 1);
                j.append_sample(7, round * 50 + i + 1, &x, &y).unwrap();
            }
            at.push(j.rotate());
        }
        assert_eq!(at, vec![50, 100, 150, 200]);
        let segments = |d: &Path| std::fs::read_dir(d).unwrap().count();
        assert_eq!(segments(&d), 5);
        // The snapshot at 150 is durable: the segments of records 0..150 go (deleted by the
        // flushing thread).
        assert_eq!(j.drop_before(150), 3);
        let end = std::time::Instant::now() + Duration::from_secs(10);
        while segments(&d) != 2 {
            assert!(std::time::Instant::now() < end, "{} segments", segments(&d));
            std::thread::sleep(Duration::from_millis(1));
        }
        assert_eq!(j.records_since_snapshot(), 50);
        // Everything appended is durable once the flushing thread has caught up.
        let end = std::time::Instant::now() + Duration::from_secs(10);
        while j.durable() < 200 {
            assert!(std::time::Instant::now() < end, "never flushed");
            std::thread::sleep(Duration::from_millis(1));
        }
        assert!(j.stats().fsyncs >= 1);
        drop(j);
        let (_, replay) = Journal::open(&d, 2, 1, Some(150), Fsync::Never, false).unwrap();
        assert_eq!(seqs(&replay), (151..=200).collect::<Vec<_>>());
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_snapshot_without_a_journal_position_refuses_an_earlier_journal() {
        let d = dir("stale");
        written(&d, 3, Fsync::Never);
        let e = Journal::open(&d, 2, 1, None, Fsync::Never, false)
            .err()
            .unwrap();
        assert!(matches!(e, JournalError::Stale { .. }), "{e}");
        let _ = std::fs::remove_dir_all(&d);
        // An empty folder is a fresh journal.
        let (j, replay) = Journal::open(&d, 2, 1, None, Fsync::Never, false).unwrap();
        assert!(replay.is_empty() && j.next_lsn() == 0);
        drop(j);
        // A snapshot ahead of every segment (the journal ended before it): the segments are
        // covered, appending starts at the snapshot's position.
        let (j, replay) = Journal::open(&d, 2, 1, Some(40), Fsync::Never, false).unwrap();
        assert!(replay.is_empty());
        assert_eq!(j.next_lsn(), 40);
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn fsync_policies_parse_and_refuse_bad_values_by_name() {
        assert_eq!("always".parse::<Fsync>(), Ok(Fsync::Always));
        assert_eq!("never".parse::<Fsync>(), Ok(Fsync::Never));
        assert_eq!(
            "interval:250".parse::<Fsync>(),
            Ok(Fsync::Interval(Duration::from_millis(250)))
        );
        assert_eq!(DEFAULT_FSYNC.to_string(), "interval:100");
        for bad in ["sometimes", "interval:0", "interval:x", "interval:60001"] {
            let e = bad.parse::<Fsync>().unwrap_err();
            assert!(e.contains(bad.trim_start_matches("interval:")), "{e}");
        }
    }
}
