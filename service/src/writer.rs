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
//! One job at a time: a periodic snapshot asked for while the previous one is still being
//! written is skipped (the next period takes one).

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

use crossbeam_channel::{bounded, Receiver, Sender};
use lsogp::Lsogp;

use crate::refit::ReservoirView;
use crate::snapshot::{encode_snapshot, write_atomically};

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
    /// Told whether the snapshot was written, once it is durable (or has failed).
    pub(crate) done: Option<Sender<bool>>,
}

/// The writer thread and what the learning thread sees of it.
pub(crate) struct Writer {
    jobs: Option<Sender<Job>>,
    busy: Arc<AtomicBool>,
    written: Arc<AtomicU64>,
    thread: Option<JoinHandle<()>>,
}

impl Writer {
    /// Start the writer thread for snapshots at `path`.
    pub(crate) fn start(path: PathBuf) -> std::io::Result<Self> {
        let (jobs, rx) = bounded::<Job>(1);
        let busy = Arc::new(AtomicBool::new(false));
        let written = Arc::new(AtomicU64::new(0));
        let (b, w) = (Arc::clone(&busy), Arc::clone(&written));
        let thread = std::thread::Builder::new()
            .name("lsogp-snapshot".into())
            .spawn(move || write_loop(&path, &rx, &b, &w))?;
        Ok(Self {
            jobs: Some(jobs),
            busy,
            written,
            thread: Some(thread),
        })
    }

    /// Whether a snapshot is being encoded or written.
    pub(crate) fn busy(&self) -> bool {
        self.busy.load(Ordering::Acquire)
    }

    /// Snapshots written so far (durable on disk).
    pub(crate) fn written(&self) -> u64 {
        self.written.load(Ordering::Acquire)
    }

    /// Hand `job` to the writer; `false` if it is still busy with the previous one (the job
    /// is dropped) or has ended.
    pub(crate) fn submit(&self, job: Job) -> bool {
        let Some(jobs) = &self.jobs else {
            return false;
        };
        if self.busy.swap(true, Ordering::AcqRel) {
            return false;
        }
        if jobs.try_send(job).is_err() {
            self.busy.store(false, Ordering::Release);
            return false;
        }
        true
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

fn write_loop(path: &std::path::Path, rx: &Receiver<Job>, busy: &AtomicBool, written: &AtomicU64) {
    while let Ok(job) = rx.recv() {
        let saved = job.reservoir.as_ref().map(ReservoirView::to_saved);
        let result = encode_snapshot(&job.model, &job.streams, job.fitted, saved.as_ref())
            .and_then(|bytes| {
                write_atomically(path, &bytes)?;
                Ok(bytes.len())
            });
        let ok = match result {
            Ok(bytes) => {
                written.fetch_add(1, Ordering::AcqRel);
                tracing::info!(path = %path.display(), bytes, learned = job.model.learned(), "snapshot written");
                true
            }
            Err(e) => {
                tracing::error!(path = %path.display(), error = %e, "snapshot failed");
                false
            }
        };
        // The copy goes here, off the learning thread.
        let done = job.done;
        drop((job.model, job.reservoir, saved));
        busy.store(false, Ordering::Release);
        if let Some(done) = done {
            let _ = done.send(ok);
        }
    }
}
