//! Hyperparameters fitted while the service runs (`--fit-after N`, `ctl fit`): a bounded
//! reservoir of raw samples, the fit and the rebuild on a helper thread, and the swap.
//!
//! One refit:
//! 1. **Start** (the main loop, once): a view of the reservoir's rows (one pointer copy per
//!    chunk of rows; the rows are gathered on the helper) is handed to a helper thread with the parameters in force. From then on every sample the
//!    model learns is also queued on a bounded backlog (a channel allocated with the
//!    reservoir when the service starts, so a refit's start touches no new memory; `try_send`,
//!    never blocking).
//! 2. **Helper**: [`lsogp::fit::fit`] on the rows; a new model with the fitted parameters
//!    learns the rows, then the backlog until it is empty, and is handed back with its
//!    workspace.
//! 3. **Catch-up and swap** (the main loop, each pass): the helper hands the model over once
//!    the backlog is at most 64 rows (or after 2 s of draining); the new model then learns one
//!    backlog row per pass, so a request waits for at most one local update more than it would
//!    anyway (ingest rows are held back meanwhile, samples are not); once the backlog is empty
//!    the two models are swapped (a move) and the old one goes back to the helper thread,
//!    which frees it there.
//!
//! The old model learns and answers everything until the swap. A backlog that fills up (the
//! helper fell [`BACKLOG`] samples behind), a failed fit or a reset abandons the refit and
//! the old model stays (the helper stops at its next likelihood evaluation or local update);
//! a new refit can be asked for once the abandoned helper has ended.
//!
//! The new model is built from the reservoir, not from the whole history: with more samples
//! seen than the reservoir holds, it has learned a uniform sample of them (Vitter's
//! Algorithm R) plus every sample since the refit started, and its `learned` count says so.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use crossbeam_channel::{bounded, Receiver, Sender, TryRecvError, TrySendError};
use lsogp::fit::{FitSettings, Fitted};
use lsogp::{Lsogp, Params, Workspace};
use lsogp_client::wire::{MAX_DX, MAX_DY};

/// Samples the backlog holds: a refit that falls this far behind the stream is abandoned
/// (33 s of a 1 kHz stream; 10 MiB, allocated with the reservoir at start). Allocating it at
/// each refit's start instead stalled the learning thread for about 10 ms while the fresh
/// pages were first touched.
pub const BACKLOG: usize = 1 << 15;

/// Longest a new model may take to catch up on the backlog before its refit is abandoned.
pub const CATCH_UP_LIMIT: std::time::Duration = std::time::Duration::from_secs(10);

/// Default of [`FitConfig::reservoir`].
pub const DEFAULT_RESERVOIR: usize = 10_000;

/// The service's fitting settings.
#[derive(Debug, Clone, PartialEq)]
pub struct FitConfig {
    /// Fit once, automatically, when this many samples have been learned since the start
    /// (`--fit-after`), unless the model in force was already fitted (a restored snapshot).
    pub after: Option<u64>,
    /// Raw samples kept for refits (`--reservoir`; 0: none, and no refit is possible).
    pub reservoir: usize,
    /// How the fit runs (`max_points`, ARD or isotropic, shared or per-output noise, …).
    pub settings: FitSettings,
}

impl Default for FitConfig {
    fn default() -> Self {
        Self {
            after: None,
            reservoir: DEFAULT_RESERVOIR,
            settings: FitSettings::default(),
        }
    }
}

/// Rows per copy-on-write chunk of a [`Reservoir`] (at `d_x + d_y = 10`, 20 KiB).
const CHUNK_ROWS: usize = 256;

/// A bounded uniform sample of the raw samples learned: the first `cap` are kept, then the
/// `k`-th replaces a random kept one with probability `cap / k` (Algorithm R). Allocated once;
/// offering a sample copies it and allocates nothing unless a snapshot or a refit starting
/// still holds the chunk it goes into.
///
/// The rows live in reference-counted chunks of [`CHUNK_ROWS`], so a snapshot or a refit's
/// start takes a [`ReservoirView`] (one pointer copy per chunk) instead of copying the rows
/// on the learning thread; a chunk written while a view holds it is copied once, on that
/// write.
#[derive(Debug)]
pub(crate) struct Reservoir {
    dx: usize,
    dy: usize,
    cap: usize,
    chunks: Vec<Arc<Vec<f64>>>,
    len: usize,
    seen: u64,
    rng: u64,
    /// The refits' backlog, allocated once (none without a reservoir).
    backlog: Option<(Sender<Row>, Receiver<Row>)>,
}

impl Reservoir {
    pub(crate) fn new(dx: usize, dy: usize, cap: usize) -> Self {
        let w = dx + dy;
        let chunks = (0..cap.div_ceil(CHUNK_ROWS))
            .map(|c| Arc::new(vec![0.0; (cap - c * CHUNK_ROWS).min(CHUNK_ROWS) * w]))
            .collect();
        Self {
            dx,
            dy,
            cap,
            chunks,
            len: 0,
            seen: 0,
            rng: 0x853c_49e6_748f_ea9b,
            backlog: (cap > 0).then(|| bounded(BACKLOG)),
        }
    }

    /// Keep `(x, y)` if the draw says so.
    pub(crate) fn offer(&mut self, x: &[f64], y: &[f64]) {
        self.seen = self.seen.saturating_add(1);
        let slot = if self.len < self.cap {
            self.len += 1;
            self.len - 1
        } else if self.cap == 0 {
            return;
        } else {
            let j = next_random(&mut self.rng) % self.seen;
            if j >= self.cap as u64 {
                return;
            }
            j as usize
        };
        let w = self.dx + self.dy;
        let Some(chunk) = self.chunks.get_mut(slot / CHUNK_ROWS) else {
            return;
        };
        let i = slot % CHUNK_ROWS;
        let row = &mut Arc::make_mut(chunk)[i * w..(i + 1) * w];
        row[..self.dx].copy_from_slice(x);
        row[self.dx..].copy_from_slice(y);
    }

    /// Rows kept.
    pub(crate) fn len(&self) -> usize {
        self.len
    }

    /// Samples offered since the start or the last [`Reservoir::clear`].
    pub(crate) fn seen(&self) -> u64 {
        self.seen
    }

    pub(crate) fn clear(&mut self) {
        self.len = 0;
        self.seen = 0;
    }

    /// The rows kept as they are now, in O(chunks) pointer copies (what a snapshot and a
    /// refit's start take on the learning thread; the rows are read on their own threads).
    pub(crate) fn view(&self) -> ReservoirView {
        ReservoirView {
            chunks: self.chunks[..self.len.div_ceil(CHUNK_ROWS)].to_vec(),
            len: self.len,
            width: self.dx + self.dy,
            seen: self.seen,
            rng: self.rng,
        }
    }

    /// Chunks a view still shares (written next, each is copied once).
    #[cfg(test)]
    pub(crate) fn shared_chunks(&self) -> usize {
        self.chunks
            .iter()
            .filter(|c| Arc::strong_count(c) > 1)
            .count()
    }

    /// Take back what a snapshot kept (rows beyond this reservoir's capacity are dropped).
    pub(crate) fn restore(&mut self, saved: &SavedReservoir) {
        let w = self.dx + self.dy;
        let n = (saved.rows.len() / w.max(1)).min(self.cap);
        for (c, chunk) in self.chunks.iter_mut().enumerate() {
            let first = c * CHUNK_ROWS;
            if first >= n {
                break;
            }
            let rows = (n - first).min(CHUNK_ROWS);
            Arc::make_mut(chunk)[..rows * w]
                .copy_from_slice(&saved.rows[first * w..(first + rows) * w]);
        }
        self.len = n;
        self.seen = saved.seen.max(n as u64);
        self.rng = saved.rng;
    }
}

/// The rows of a [`Reservoir`] at one moment, sharing its chunks (see [`Reservoir::view`]).
#[derive(Debug, Clone)]
pub(crate) struct ReservoirView {
    chunks: Vec<Arc<Vec<f64>>>,
    len: usize,
    width: usize,
    seen: u64,
    rng: u64,
}

impl ReservoirView {
    /// The rows kept, `d_x + d_y` values each, in one vector (a copy: call it off the
    /// learning thread).
    pub(crate) fn rows(&self) -> Vec<f64> {
        let mut out = Vec::with_capacity(self.len * self.width);
        let mut left = self.len;
        for chunk in &self.chunks {
            let take = left.min(CHUNK_ROWS);
            out.extend_from_slice(&chunk[..take * self.width]);
            left -= take;
        }
        out
    }

    /// What a snapshot keeps: the rows kept, the samples offered and the draw's state.
    pub(crate) fn to_saved(&self) -> SavedReservoir {
        SavedReservoir {
            rows: self.rows(),
            seen: self.seen,
            rng: self.rng,
        }
    }
}

/// A reservoir as a snapshot stores it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub(crate) struct SavedReservoir {
    /// The rows kept, `dx + dy` values each.
    pub(crate) rows: Vec<f64>,
    /// Samples offered so far.
    pub(crate) seen: u64,
    /// The draw's state.
    pub(crate) rng: u64,
}

/// splitmix64: the reservoir's draws (seeded, so a run is reproducible).
fn next_random(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// One sample queued for the model being rebuilt.
#[derive(Debug, Clone, Copy)]
struct Row {
    x: [f64; MAX_DX],
    y: [f64; MAX_DY],
}

/// The helper thread's result: the new model, its workspace and what the fit gave.
pub(crate) struct Rebuilt {
    model: Lsogp,
    ws: Workspace,
    fitted: Fitted,
    /// The new parameters' JSON (`Params` requests), made here rather than on the loop.
    json: String,
}

/// A refit in flight.
pub(crate) struct Refit {
    backlog: Sender<Row>,
    backlog_rx: Receiver<Row>,
    result: Receiver<Result<Box<Rebuilt>, String>>,
    retire: Sender<Box<Rebuilt>>,
    incoming: Option<Box<Rebuilt>>,
    /// When the new model came back (the catch-up's start).
    catching_since: Option<Instant>,
    abort: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<()>,
    started: Instant,
}

/// What [`Refit::poll`] did.
pub(crate) enum Progress {
    /// Nothing (the helper is still working).
    Idle,
    /// The new model learned one backlog row.
    CaughtUp,
    /// The models were swapped: `model` now holds the fitted one; its parameters' JSON.
    Swapped(Box<Fitted>, String),
    /// The refit failed; the old model stays.
    Failed(String),
}

/// Why a refit did not start.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum RefitError {
    /// One is already running, or the previous one's helper is still ending.
    #[error("a refit is running, or the previous one's helper thread has not ended yet")]
    Running,
    /// The last fit started less than a second ago (fits are started at most once a second).
    #[error("the last fit started less than a second ago: ask again in {wait_ms} ms")]
    TooSoon {
        /// Milliseconds until a fit may start.
        wait_ms: u64,
    },
    /// The reservoir holds too few samples (or is disabled with `--reservoir 0`).
    #[error("the reservoir holds {got} samples, a fit needs at least {need}")]
    TooFewSamples {
        /// Samples kept.
        got: usize,
        /// Samples needed.
        need: usize,
    },
    /// The helper thread could not be started.
    #[error("cannot start the fitting thread: {0}")]
    Thread(String),
    /// The fit would need more memory than the process may still allocate
    /// (`crate::memory::available_bytes`): refused rather than let the allocator abort the
    /// service. Lower `--fit-points` or `--reservoir`, or give the service more memory.
    #[error("a fit on {points} points needs about {need} bytes, only {available} are available (lower --fit-points)")]
    Memory {
        /// Points of the fit's subset.
        points: usize,
        /// Bytes the fit and the rebuilt model need at most.
        need: u64,
        /// Bytes the process may still allocate.
        available: u64,
    },
}

/// The largest `--fit-points`: a fit's time grows with the cube of its points and its memory
/// with the square (about 1.4 GB at 5000, [`FitSettings::peak_bytes`]).
pub const MAX_FIT_POINTS: usize = 5000;

/// The share of the memory available a fit may take: the learning thread, the writer and
/// the allocator's own overhead keep the rest.
const FIT_MEMORY_SHARE: f64 = 0.5;

/// Whether a fit that needs `need` bytes may start when `available` bytes can still be
/// allocated (unknown: it may).
fn memory_allows(need: u64, available: Option<u64>) -> bool {
    available.is_none_or(|a| need as f64 <= FIT_MEMORY_SHARE * a as f64)
}

impl Refit {
    /// Start a refit on the reservoir's rows with `base` (the parameters in force).
    /// `model_bytes` is the heap of the model in force: the rebuilt model is about as
    /// large, and is counted with the fit's matrices and the rows it copies against the
    /// memory available before anything is allocated.
    pub(crate) fn start(
        reservoir: &Reservoir,
        base: Params,
        settings: FitSettings,
        model_bytes: usize,
    ) -> Result<Self, RefitError> {
        if reservoir.len() < 2 {
            return Err(RefitError::TooFewSamples {
                got: reservoir.len(),
                need: 2,
            });
        }
        let (n, w) = (reservoir.len(), reservoir.dx + reservoir.dy);
        let need = settings
            .peak_bytes(n, reservoir.dx, reservoir.dy)
            .saturating_add((n * w * 8) as u64)
            .saturating_add(model_bytes as u64);
        let available = crate::memory::available_bytes();
        if !memory_allows(need, available) {
            return Err(RefitError::Memory {
                points: n.min(settings.max_points),
                need,
                available: available.unwrap_or(0),
            });
        }
        let Some((backlog, backlog_rx)) = reservoir.backlog.clone() else {
            return Err(RefitError::TooFewSamples { got: 0, need: 2 });
        };
        // What an abandoned refit left queued.
        while backlog_rx.try_recv().is_ok() {}
        let (dx, dy) = (reservoir.dx, reservoir.dy);
        // The rows are gathered on the helper thread: the learning thread copies pointers.
        let view = reservoir.view();
        let (result_tx, result) = bounded(1);
        let (retire, retire_rx) = bounded::<Box<Rebuilt>>(1);
        let abort = Arc::new(AtomicBool::new(false));
        let (stop, queue) = (Arc::clone(&abort), backlog_rx.clone());
        let thread = std::thread::Builder::new()
            .name("lsogp-fit".into())
            .spawn(move || {
                lower_priority();
                let rows = view.rows();
                drop(view); // the reservoir's chunks are its own again
                let out = rebuild(&rows, dx, dy, &base, &settings, &queue, &stop);
                let ok = out.is_ok();
                if result_tx.send(out).is_ok() && ok {
                    // The model it replaced comes back to be freed here, off the service's
                    // thread (or the sender goes away with an abandoned refit).
                    drop(retire_rx.recv());
                }
            })
            .map_err(|e| RefitError::Thread(e.to_string()))?;
        Ok(Self {
            backlog,
            backlog_rx,
            result,
            retire,
            incoming: None,
            catching_since: None,
            abort,
            thread,
            started: Instant::now(),
        })
    }

    /// Queue a sample the model in force just learned, for the new model. Returns `false`
    /// when the backlog is full: the refit must then be abandoned.
    pub(crate) fn queue(&self, x: &[f64], y: &[f64]) -> bool {
        let mut row = Row {
            x: [0.0; MAX_DX],
            y: [0.0; MAX_DY],
        };
        row.x[..x.len()].copy_from_slice(x);
        row.y[..y.len()].copy_from_slice(y);
        !matches!(self.backlog.try_send(row), Err(TrySendError::Full(_)))
    }

    /// One step of the main loop's part: take the helper's result, learn one backlog row
    /// into the new model, or swap it with `model` once it has caught up.
    pub(crate) fn poll(&mut self, model: &mut Lsogp, ws: &mut Workspace) -> Progress {
        if self.incoming.is_none() {
            match self.result.try_recv() {
                Ok(Ok(b)) => self.incoming = Some(b),
                Ok(Err(e)) => return Progress::Failed(e),
                Err(TryRecvError::Empty) => return Progress::Idle,
                Err(TryRecvError::Disconnected) => {
                    return Progress::Failed("the fitting thread ended without a result".into())
                }
            }
        }
        let Some(mut b) = self.incoming.take() else {
            return Progress::Idle;
        };
        self.catching_since.get_or_insert_with(Instant::now);
        let (dx, dy) = (model.input_dim(), model.output_dim());
        if let Ok(row) = self.backlog_rx.try_recv() {
            // Refused rows were refused by the old model too (same checks): no error here.
            let _ = b.model.learn(&row.x[..dx], &row.y[..dy]);
            self.incoming = Some(b);
            return Progress::CaughtUp;
        }
        std::mem::swap(model, &mut b.model);
        std::mem::swap(ws, &mut b.ws);
        let fitted = Box::new(b.fitted.clone());
        let json = std::mem::take(&mut b.json);
        // The helper waits for it; if it is gone, the old model is freed here instead.
        let _ = self.retire.send(b);
        Progress::Swapped(fitted, json)
    }

    /// Whether the new model is back and catching up on the backlog (the loop then holds
    /// ingest rows back, so the backlog shrinks even under a long ingest).
    pub(crate) fn catching_up(&self) -> bool {
        self.incoming.is_some() && !self.backlog_rx.is_empty()
    }

    /// Seconds since the refit started.
    pub(crate) fn age_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    /// End the refit (after a swap, or to abandon it: a reset, a full backlog, shutdown): the
    /// helper is told to stop and its thread is returned, to be joined when convenient. An
    /// abandoned helper stops at its next check: its next likelihood evaluation (0.1–0.5 s at
    /// 1000 points with one thread, longer with many outputs) or local update.
    pub(crate) fn end(mut self) -> std::thread::JoinHandle<()> {
        self.abort.store(true, Ordering::Relaxed);
        // A new model abandoned while catching up is freed on the helper, not here.
        if let Some(b) = self.incoming.take() {
            let _ = self.retire.send(b);
        }
        self.thread
    }

    /// Whether the new model has been catching up for longer than [`CATCH_UP_LIMIT`]: a
    /// stream that keeps the learning thread saturated never lets the backlog shrink, and the
    /// refit is then abandoned.
    pub(crate) fn stalled(&self) -> bool {
        self.catching_since
            .is_some_and(|t| t.elapsed() > CATCH_UP_LIMIT)
    }
}

/// Put the calling thread at the lowest scheduling priority (nice 19): a fit (or a snapshot's
/// encoding) keeps a core busy for seconds, and on a machine with few cores the learning
/// thread's wake-ups would otherwise wait behind it. Best effort: a failure leaves the
/// priority as it was.
pub(crate) fn lower_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: setpriority with `who = 0` changes the calling thread's nice value on Linux (each
    // thread has its own); it reads and writes no memory of ours.
    unsafe {
        let _ = libc::setpriority(libc::PRIO_PROCESS, 0, 19);
    }
}

/// The helper hands the new model over once the backlog is this short (the learning thread
/// learns the rest, one row per pass), or after [`HANDOFF_AFTER`] of draining.
const HANDOFF_ROWS: usize = 64;
/// See [`HANDOFF_ROWS`]: a stream as fast as the helper's own learning never leaves the
/// backlog that short.
const HANDOFF_AFTER: std::time::Duration = std::time::Duration::from_secs(2);

/// The helper's work: fit on `rows` (`dx + dy` per row), build a model with the fitted
/// parameters from them, then learn the backlog until it is [`HANDOFF_ROWS`] short.
fn rebuild(
    rows: &[f64],
    dx: usize,
    dy: usize,
    base: &Params,
    settings: &FitSettings,
    queue: &Receiver<Row>,
    stop: &AtomicBool,
) -> Result<Box<Rebuilt>, String> {
    let w = dx + dy;
    let xs: Vec<&[f64]> = rows.chunks_exact(w).map(|r| &r[..dx]).collect();
    let ys: Vec<&[f64]> = rows.chunks_exact(w).map(|r| &r[dx..]).collect();
    let fitted =
        lsogp::fit::fit_cancellable(base, &xs, &ys, settings, stop).map_err(|e| e.to_string())?;
    let valid = fitted.params.clone().check().map_err(|e| e.to_string())?;
    let mut model = Lsogp::new(valid);
    let abandoned = || "abandoned".to_string();
    for (x, y) in xs.iter().zip(&ys) {
        if stop.load(Ordering::Relaxed) {
            return Err(abandoned());
        }
        let _ = model.learn(x, y);
    }
    let draining = Instant::now();
    while queue.len() > HANDOFF_ROWS && draining.elapsed() < HANDOFF_AFTER {
        if stop.load(Ordering::Relaxed) {
            return Err(abandoned());
        }
        match queue.try_recv() {
            Ok(row) => {
                let _ = model.learn(&row.x[..dx], &row.y[..dy]);
            }
            Err(TryRecvError::Empty) => break,
            Err(TryRecvError::Disconnected) => return Err(abandoned()),
        }
    }
    let ws = Workspace::new(&model);
    let json = crate::state::params_json(&model, true);
    Ok(Box::new(Rebuilt {
        model,
        ws,
        fitted,
        json,
    }))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
    use super::*;

    #[test]
    fn a_fit_that_needs_more_than_half_the_memory_left_is_refused() {
        assert!(memory_allows(1_000, Some(2_000)));
        assert!(!memory_allows(1_001, Some(2_000)));
        assert!(memory_allows(u64::MAX, None), "nothing known: go ahead");
        // 5000 points on 10⁶ reservoir rows of the arm (7 + 3) need about 1.5 GB: refused
        // with 1 GiB left, allowed with 8.
        let s = FitSettings {
            max_points: 5000,
            ..FitSettings::default()
        };
        let need = s.peak_bytes(1_000_000, 7, 3);
        assert!((1_300_000_000..1_600_000_000).contains(&need), "{need}");
        assert!(!memory_allows(need, Some(1 << 30)));
        assert!(memory_allows(need, Some(8 << 30)));
    }

    #[test]
    fn the_reservoir_keeps_the_first_samples_then_a_uniform_sample() {
        let mut r = Reservoir::new(1, 1, 100);
        for i in 0..100 {
            r.offer(&[i as f64], &[0.0]);
        }
        assert_eq!((r.len(), r.seen()), (100, 100));
        let kept: Vec<f64> = r.view().rows().chunks(2).map(|c| c[0]).collect();
        assert_eq!(kept, (0..100).map(f64::from).collect::<Vec<_>>());
        for i in 100..10_000 {
            r.offer(&[i as f64], &[0.0]);
        }
        assert_eq!((r.len(), r.seen()), (100, 10_000));
        // A uniform sample of 0..10⁴: about 10 % below 1000, and its mean near 5000.
        let kept: Vec<f64> = r.view().rows().chunks(2).map(|c| c[0]).collect();
        let early = kept.iter().filter(|&&v| v < 1000.0).count();
        let mean = kept.iter().sum::<f64>() / kept.len() as f64;
        assert!((2..=25).contains(&early), "{early} of 100 below 1000");
        assert!((3500.0..6500.0).contains(&mean), "mean {mean}");
        r.clear();
        assert_eq!((r.len(), r.seen()), (0, 0));
        let mut none = Reservoir::new(1, 1, 0);
        none.offer(&[1.0], &[1.0]);
        assert_eq!((none.len(), none.seen()), (0, 1));
    }

    #[test]
    fn a_view_keeps_the_rows_of_its_moment_while_the_reservoir_goes_on() {
        // 1000 rows span four chunks, the last one partly.
        let mut r = Reservoir::new(2, 1, 1000);
        for i in 0..700 {
            r.offer(&[i as f64, -(i as f64)], &[0.5 * i as f64]);
        }
        let view = r.view();
        let then = view.rows();
        assert_eq!(then.len(), 700 * 3);
        assert_eq!(&then[699 * 3..], &[699.0, -699.0, 349.5]);
        for i in 700..50_000 {
            r.offer(&[i as f64, 0.0], &[1.0]);
        }
        assert_eq!(view.rows(), then, "a view changed under later offers");
        let saved = view.to_saved();
        assert_eq!((saved.seen, saved.rows.len()), (700, 2100));
        // Restoring the saved rows gives the same rows back, in a reservoir of any capacity.
        let mut back = Reservoir::new(2, 1, 1000);
        back.restore(&saved);
        assert_eq!(back.view().rows(), then);
        let mut small = Reservoir::new(2, 1, 300);
        small.restore(&saved);
        assert_eq!(small.view().rows(), then[..900].to_vec());
    }
}
