//! The snapshot writer: one helper thread that encodes and writes the snapshots the learning
//! thread hands it, so a snapshot costs the learning thread only copies of pointers.
//!
//! The learning thread takes a [`Job`]: a clone of the model (its leaves are copy-on-write,
//! so the clone is O(leaves) pointer copies plus the tree's small arrays), the stream table
//! and a view of the reservoir (one pointer copy per chunk of rows). The writer encodes it
//! (`Lsogp::to_bytes`, the service framing and its CRC), writes it with
//! [`write_atomically`] (temporary file, fsync, rename, fsync of the folder) and drops the
//! copy there, so the leaves and chunks it shared are freed off the learning thread too. A
//! leaf or chunk the learning thread writes while a job holds it is copied once, on that
//! write. A kill at any moment leaves the previous complete snapshot in place.
//!
//! One job at a time, numbered from 1: the learning thread knows which job covers what it
//! asked for, and [`Writer::done`] and [`Writer::succeeded`] tell it when that job is
//! durable (a snapshot request is answered only then). A periodic snapshot asked for while
//! the previous one is still being written is skipped (the next period takes one); a
//! snapshot request then waits for the next job, started as soon as the writer is free, so
//! concurrent requests are coalesced into one write. At shutdown the job in hand is abandoned
//! at its next check ([`Writer::abandon`]: after the encoding, every 4 MiB, before the fsync)
//! and the final snapshot, which covers more, is written at once instead of after it.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

use crossbeam_channel::{bounded, Receiver, Sender};
use lsogp::Lsogp;

use crate::refit::ReservoirView;
use crate::snapshot::{encode_snapshot, write_atomically_unless};

/// What one snapshot writes, taken on the learning thread.
pub(crate) struct Job {
    /// The model at the moment the snapshot was asked for (a copy-on-write copy).
    pub(crate) model: Lsogp,
    /// `(stream_id, highest seq processed)` per stream.
    pub(crate) streams: Vec<(u64, u64)>,
    /// Whether the parameters were fitted.
    pub(crate) fitted: bool,
    /// The refits' reservoir.
    pub(crate) reservoir: Option<ReservoirView>,
    /// The journal position the snapshot covers (every record below it is in the model).
    pub(crate) journal_lsn: Option<u64>,
    /// Told whether the snapshot was written, once it is durable (or has failed).
    pub(crate) done: Option<Sender<bool>>,
}

/// The writer thread and what the learning thread sees of it.
pub(crate) struct Writer {
    jobs: Option<Sender<(u64, Job)>>,
    progress: Arc<Progress>,
    /// Jobs handed over so far (the last one's number).
    submitted: u64,
    thread: Option<JoinHandle<()>>,
}

/// What the writer thread reports.
#[derive(Default)]
struct Progress {
    busy: AtomicBool,
    /// Snapshots written (durable).
    written: AtomicU64,
    /// The number of the last job ended, and of the last one written.
    done: AtomicU64,
    ok: AtomicU64,
    /// The journal position the last written snapshot covers (0: none).
    ok_lsn: AtomicU64,
    /// Jobs up to this number are abandoned where they are (see [`Writer::abandon`]).
    abandon_to: AtomicU64,
}

impl Writer {
    /// Start the writer thread for snapshots at `path`.
    pub(crate) fn start(path: PathBuf) -> std::io::Result<Self> {
        let (jobs, rx) = bounded::<(u64, Job)>(1);
        let progress = Arc::new(Progress::default());
        let p = Arc::clone(&progress);
        let thread = std::thread::Builder::new()
            .name("lsogp-snapshot".into())
            .spawn(move || {
                // Waking the writer must not preempt the learning thread (on two cores the
                // scheduler otherwise runs the woken encoder in its place for a time slice).
                crate::refit::lower_priority();
                write_loop(&path, &rx, &p)
            })?;
        Ok(Self {
            jobs: Some(jobs),
            progress,
            submitted: 0,
            thread: Some(thread),
        })
    }

    /// Whether a snapshot is being encoded or written.
    pub(crate) fn busy(&self) -> bool {
        self.progress.busy.load(Ordering::Acquire) && self.alive()
    }

    /// Whether the writer thread still runs (a panic in it would end it: snapshots then
    /// fail, and are answered so, instead of waiting for it for ever).
    fn alive(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }

    /// Snapshots written so far (durable on disk).
    pub(crate) fn written(&self) -> u64 {
        self.progress.written.load(Ordering::Acquire)
    }

    /// The number the next job will get.
    pub(crate) fn next_job(&self) -> u64 {
        self.submitted + 1
    }

    /// Whether job `n` has ended (written or failed; every job has once the thread is gone).
    pub(crate) fn done(&self, n: u64) -> bool {
        self.progress.done.load(Ordering::Acquire) >= n || !self.alive()
    }

    /// Whether job `n`, or a later one, was written (it is then durable).
    pub(crate) fn succeeded(&self, n: u64) -> bool {
        self.progress.ok.load(Ordering::Acquire) >= n
    }

    /// The journal position the last written snapshot covers (0: none yet).
    pub(crate) fn durable_lsn(&self) -> u64 {
        self.progress.ok_lsn.load(Ordering::Acquire)
    }

    /// Hand `job` to the writer; its number, or `None` if the writer is still busy with the
    /// previous one (the job is dropped) or has ended.
    pub(crate) fn submit(&mut self, job: Job) -> Option<u64> {
        let jobs = self.jobs.as_ref()?;
        if !self.alive() || self.progress.busy.swap(true, Ordering::AcqRel) {
            return None;
        }
        let n = self.submitted + 1;
        if jobs.try_send((n, job)).is_err() {
            self.progress.busy.store(false, Ordering::Release);
            return None;
        }
        self.submitted = n;
        Some(n)
    }

    /// Abandon the job in hand, if any, at its next check (after the encoding, before each
    /// 4 MiB written and before the fsync): the file keeps the previous snapshot, and the job
    /// ends as failed. At shutdown the final snapshot, which covers more, is written at once
    /// instead of after it.
    pub(crate) fn abandon(&self) {
        self.progress
            .abandon_to
            .fetch_max(self.submitted, Ordering::AcqRel);
    }

    /// Wait until the job in hand, if any, is written.
    pub(crate) fn wait_idle(&self) {
        while self.busy() {
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
    }
}

impl Drop for Writer {
    fn drop(&mut self) {
        // Closing the channel ends the thread once the job in hand is written.
        self.jobs = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn write_loop(path: &std::path::Path, rx: &Receiver<(u64, Job)>, p: &Progress) {
    while let Ok((n, job)) = rx.recv() {
        let t0 = std::time::Instant::now();
        let saved = job.reservoir.as_ref().map(ReservoirView::to_saved);
        let abandoned = || p.abandon_to.load(Ordering::Acquire) >= n;
        let result = encode_snapshot(
            &job.model,
            &job.streams,
            job.fitted,
            saved.as_ref(),
            job.journal_lsn,
        )
        .and_then(|bytes| {
            let encoded = t0.elapsed();
            write_atomically_unless(path, &bytes, abandoned)?;
            Ok((bytes.len(), encoded))
        });
        let ok = match result {
            Ok((bytes, encoded)) => {
                p.written.fetch_add(1, Ordering::AcqRel);
                if let Some(lsn) = job.journal_lsn {
                    p.ok_lsn.store(lsn, Ordering::Release);
                }
                p.ok.store(n, Ordering::Release);
                tracing::info!(
                    path = %path.display(),
                    bytes,
                    learned = job.model.learned(),
                    encode_ms = encoded.as_millis() as u64,
                    write_ms = (t0.elapsed() - encoded).as_millis() as u64,
                    "snapshot written"
                );
                true
            }
            Err(crate::snapshot::SnapshotError::Io(e)) if crate::snapshot::is_abandoned(&e) => {
                tracing::info!(
                    after_ms = t0.elapsed().as_millis() as u64,
                    "snapshot write abandoned for the final one"
                );
                false
            }
            Err(e) => {
                tracing::error!(path = %path.display(), error = %e, "snapshot failed");
                false
            }
        };
        // The copy goes here, off the learning thread.
        let done = job.done;
        drop((job.model, job.reservoir, saved));
        p.done.store(n, Ordering::Release);
        p.busy.store(false, Ordering::Release);
        if let Some(done) = done {
            let _ = done.send(ok);
        }
    }
}

/// CPU time the calling thread has used, ns (0 where the clock is unavailable): the learning
/// thread's work for a snapshot, apart from the time it was preempted.
pub(crate) fn thread_cpu_ns() -> u64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec into `t`, which lives for the call.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) };
    if rc != 0 {
        return 0;
    }
    (t.tv_sec as u64).saturating_mul(1_000_000_000) + t.tv_nsec as u64
}
