//! The journal's flushing thread: `fdatasync` on the segments written since its last call,
//! as the policy says, and the LSN below which every record is durable.
//!
//! Group commit: a flush covers every record appended before it started (the learning
//! thread goes on appending meanwhile), so under `always` at 1 kHz one `fdatasync` covers
//! the samples of its own duration, not one each.

use std::fs::File;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::Fsync;
use crate::wake::Waker;

/// What the flushing thread has to do, under its lock.
struct Pending {
    /// The LSN after the last record appended.
    appended: u64,
    /// The segment being appended to.
    current: Arc<File>,
    /// Segments rotated away from, not yet flushed since their last records.
    retired: Vec<Arc<File>>,
    /// Told when `durable` advances.
    waker: Option<Arc<Waker>>,
    /// A segment was created since the last flush: the folder is flushed too.
    new_segment: bool,
    /// Segments a durable snapshot covers, to delete.
    to_delete: Vec<std::path::PathBuf>,
}

/// Shared between the learning thread and the flushing thread.
struct Shared {
    /// The journal's folder (flushed after a segment is created).
    dir: std::path::PathBuf,
    pending: Mutex<Pending>,
    work: Condvar,
    durable: AtomicU64,
    stop: AtomicBool,
    /// Flushes, and their durations (ns) in a histogram (allocated once).
    fsyncs: AtomicU64,
    fsync_ns: Mutex<hdrhistogram::Histogram<u64>>,
    /// When the last flush ended, µs since the journal opened.
    last_fsync_us: AtomicU64,
    failed: AtomicBool,
}

/// The flushing thread and its shared state.
pub(super) struct Syncer {
    shared: Arc<Shared>,
    policy: Fsync,
    started: Instant,
    thread: Option<JoinHandle<()>>,
}

/// The flushing figures (`ctl stats`).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Stats {
    /// Flushes done.
    pub(crate) fsyncs: u64,
    /// Their 99th percentile, ns.
    pub(crate) fsync_p99_ns: u64,
    /// Time since the last flush ended, ns (`u64::MAX`: none yet).
    pub(crate) since_last_fsync_ns: u64,
}

impl Syncer {
    /// Start flushing `file` (records from `next` on) under `policy`.
    pub(super) fn start(
        file: Arc<File>,
        dir: &std::path::Path,
        next: u64,
        policy: Fsync,
    ) -> std::io::Result<Self> {
        let shared = Arc::new(Shared {
            dir: dir.to_path_buf(),
            pending: Mutex::new(Pending {
                appended: next,
                current: file,
                retired: Vec::with_capacity(4),
                waker: None,
                new_segment: false,
                to_delete: Vec::with_capacity(4),
            }),
            work: Condvar::new(),
            durable: AtomicU64::new(next),
            stop: AtomicBool::new(false),
            fsyncs: AtomicU64::new(0),
            fsync_ns: Mutex::new(
                hdrhistogram::Histogram::new_with_bounds(1, 600_000_000_000, 3)
                    .map_err(|e| std::io::Error::other(e.to_string()))?,
            ),
            last_fsync_us: AtomicU64::new(u64::MAX),
            failed: AtomicBool::new(false),
        });
        let started = Instant::now();
        let thread = match policy {
            Fsync::Never => None,
            Fsync::Always | Fsync::Interval(_) => {
                let s = Arc::clone(&shared);
                Some(
                    std::thread::Builder::new()
                        .name("lsogp-journal".into())
                        .spawn(move || flush_loop(&s, policy, started))?,
                )
            }
        };
        Ok(Self {
            shared,
            policy,
            started,
            thread,
        })
    }

    /// Records below `next` have been written.
    pub(super) fn appended(&self, next: u64) {
        if self.policy == Fsync::Never {
            self.shared.durable.store(next, Ordering::Release);
            return;
        }
        let mut p = lock(&self.shared.pending);
        p.appended = next;
        drop(p);
        if self.policy == Fsync::Always {
            self.shared.work.notify_one();
        }
    }

    /// Appending goes on in `file` from now on.
    pub(super) fn rotate(&self, file: Arc<File>) {
        let mut p = lock(&self.shared.pending);
        let old = std::mem::replace(&mut p.current, file);
        if self.policy != Fsync::Never {
            p.retired.push(old);
            p.new_segment = true;
        }
    }

    /// Delete the segment `path` (covered by a durable snapshot): on the flushing thread, or
    /// here under `never`, which has none.
    pub(super) fn delete(&self, path: std::path::PathBuf) {
        if self.thread.is_none() {
            remove(&path);
            return;
        }
        lock(&self.shared.pending).to_delete.push(path);
        self.shared.work.notify_one();
    }

    /// Every record below this LSN is durable.
    pub(super) fn durable(&self) -> u64 {
        self.shared.durable.load(Ordering::Acquire)
    }

    /// Whether a flush failed (durability stops advancing).
    pub(super) fn failed(&self) -> bool {
        self.shared.failed.load(Ordering::Acquire)
    }

    pub(super) fn set_waker(&self, w: Arc<Waker>) {
        lock(&self.shared.pending).waker = Some(w);
    }

    pub(super) fn stats(&self) -> Stats {
        let h = lock(&self.shared.fsync_ns);
        let last = self.shared.last_fsync_us.load(Ordering::Acquire);
        let now_us = self.started.elapsed().as_micros() as u64;
        Stats {
            fsyncs: self.shared.fsyncs.load(Ordering::Acquire),
            fsync_p99_ns: h.value_at_quantile(0.99),
            since_last_fsync_ns: if last == u64::MAX {
                u64::MAX
            } else {
                now_us.saturating_sub(last).saturating_mul(1000)
            },
        }
    }
}

impl Drop for Syncer {
    fn drop(&mut self) {
        // Under the lock, so the thread cannot miss it between its check and its wait.
        let p = lock(&self.shared.pending);
        self.shared.stop.store(true, Ordering::Release);
        self.shared.work.notify_one();
        drop(p);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn remove(path: &std::path::Path) {
    if let Err(e) = std::fs::remove_file(path) {
        tracing::warn!(path = %path.display(), error = %e, "cannot delete a journal segment a snapshot covers");
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// Flush until stopped (a last flush at the stop, so a clean shutdown leaves all durable).
fn flush_loop(s: &Shared, policy: Fsync, started: Instant) {
    loop {
        let stopping = s.stop.load(Ordering::Acquire);
        let (target, current, retired, waker, new_segment, to_delete) = {
            let mut p = lock(&s.pending);
            if !stopping {
                match policy {
                    Fsync::Always => {
                        // Nothing new to flush (or flushing failed for good): wait.
                        while (p.appended <= s.durable.load(Ordering::Acquire)
                            || s.failed.load(Ordering::Acquire))
                            && p.to_delete.is_empty()
                            && !s.stop.load(Ordering::Acquire)
                        {
                            p = s
                                .work
                                .wait_timeout(p, Duration::from_millis(100))
                                .unwrap_or_else(PoisonError::into_inner)
                                .0;
                        }
                    }
                    Fsync::Interval(d) => {
                        // Checked under the lock, as the stop is signalled under it: a stop
                        // between the first look and the wait must not wait a whole period.
                        if !s.stop.load(Ordering::Acquire) {
                            p = s
                                .work
                                .wait_timeout(p, d)
                                .unwrap_or_else(PoisonError::into_inner)
                                .0;
                        }
                    }
                    Fsync::Never => return,
                }
            }
            (
                p.appended,
                Arc::clone(&p.current),
                std::mem::take(&mut p.retired),
                p.waker.clone(),
                std::mem::take(&mut p.new_segment),
                std::mem::take(&mut p.to_delete),
            )
        };
        for path in &to_delete {
            remove(path);
        }
        if target > s.durable.load(Ordering::Acquire) && !s.failed.load(Ordering::Acquire) {
            let t0 = Instant::now();
            let flushed = |r: std::io::Result<()>| match r {
                Ok(()) => true,
                Err(e) => {
                    tracing::error!(error = %e, "journal fdatasync failed: nothing appended from now on is acknowledged");
                    false
                }
            };
            // A new segment's name is durable with its folder (its file with its data).
            let ok = retired
                .iter()
                .chain(std::iter::once(&current))
                .all(|f| flushed(f.sync_data()))
                && (!new_segment || flushed(File::open(&s.dir).and_then(|d| d.sync_all())));
            if ok {
                let ns = t0.elapsed().as_nanos() as u64;
                lock(&s.fsync_ns).saturating_record(ns.max(1));
                s.fsyncs.fetch_add(1, Ordering::AcqRel);
                s.last_fsync_us
                    .store(started.elapsed().as_micros() as u64, Ordering::Release);
                s.durable.store(target, Ordering::Release);
                if let Some(w) = waker {
                    w.wake();
                }
            } else {
                s.failed.store(true, Ordering::Release);
            }
        } else if new_segment {
            // Nothing to flush yet: the folder is flushed with the segment's first records.
            lock(&s.pending).new_segment = true;
        }
        if stopping {
            return;
        }
    }
}
