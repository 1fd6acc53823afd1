//! # lsogp-service — the learner process
//!
//! Owns one [`lsogp::Lsogp`] model and serves it over iceoryx2 (protocol in
//! client/PROTOCOL.md): it subscribes to `N/samples` and learns every sample (a named
//! stream's repeated or out-of-order seq excepted: counted as a duplicate), and answers
//! `N/query` requests (predict, jacobian, stats, reset).
//!
//! Design (first increment): one thread polls both ports and learns inline. It takes at most
//! one sample between two looks at the request port, so a query never waits longer than one
//! local-model update (tens of µs at `r_max = 200`). A request naming `(stream_id,
//! min_learned_seq)` is held until that stream has been processed that far (learned,
//! rejected, or found missing all count), or answered with `Timeout` after its `wait_ns`.
//! Gaps in a stream's `seq` (iceoryx2's safe overflow drops the oldest samples silently) are
//! counted as `dropped` and logged. Bad input over IPC is answered with an error status and
//! counted; the model is untouched.
//!
//! Waiting: `Spin` (busy poll with exponential backoff, then yielding), for a dedicated core;
//! `Event` (an iceoryx2 WaitSet on the `N/wake` event service, which clients notify), near
//! 0 % CPU when idle.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

mod snapshot;

use snapshot::encode_snapshot;
pub use snapshot::{read_snapshot, remove_stale_temporaries, write_atomically};

use iceoryx2::prelude::*;
use lsogp::{Lsogp, PredictError, ValidParams, Workspace};
use lsogp_client::wire::{
    self, BatchHeader, Kind, Request, Response, Sample, Status, WireStats, MAX_BATCH, MAX_DX,
    MAX_DY, PROTOCOL_VERSION,
};

/// Service settings.
#[derive(Debug, Clone)]
pub struct Config {
    /// Model name `N`: services `N/samples` and `N/query`.
    pub name: String,
    /// Learner parameters.
    pub params: ValidParams,
    /// Snapshot file: restored at start if present, written every `snapshot_every`, on a
    /// snapshot request and on SIGINT/SIGTERM.
    pub snapshot: Option<PathBuf>,
    /// Period of the automatic snapshots (`None`: only on request and at exit).
    pub snapshot_every: Option<Duration>,
    /// How the service waits for work.
    pub wait: Wait,
    /// Streams whose progress the service keeps (for read-your-writes and gap counting); a
    /// new stream past this many evicts the one that sent least recently. At least 1.
    pub max_streams: usize,
}

/// Default of [`Config::max_streams`]: 4096 streams, 64 KiB of table.
pub const DEFAULT_MAX_STREAMS: usize = 4096;

/// How the service waits for samples and requests.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wait {
    /// Busy-poll both ports (exponential backoff, then yielding): the lowest latency, for a
    /// dedicated core.
    Spin,
    /// Sleep on an iceoryx2 WaitSet until a client notifies `N/wake` (clients do so after
    /// every sample and request when the service reports this mode): near 0 % CPU when idle,
    /// at the price of a cross-core wake-up per burst.
    Event,
}

/// Why the service could not start or stopped.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServiceError {
    /// The model does not fit the wire format.
    #[error("model dimensions ({dx}, {dy}) exceed the wire limits ({MAX_DX}, {MAX_DY})")]
    TooLarge {
        /// Input dimension.
        dx: usize,
        /// Output dimension.
        dy: usize,
    },
    /// An iceoryx2 operation failed.
    #[error("iceoryx2: {0}")]
    Ipc(String),
    /// The snapshot file could not be read or does not fit the configured model.
    #[error("snapshot {path}: {reason}")]
    Snapshot {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

fn ipc<E: std::fmt::Debug>(e: E) -> ServiceError {
    ServiceError::Ipc(format!("{e:?}"))
}

pub use lsogp_client::cleanup_dead_nodes;

/// Log the service's `tracing` events to stderr, at `info` unless `RUST_LOG` says otherwise
/// (what `lsogp-service` and `lsogp-sim serve` do before [`run`]).
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        // Colours only on a terminal, not in a log file (the demo's children log to files).
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}

/// Counters of a running service.
#[derive(Debug, Clone, Copy, Default)]
struct Counters {
    received: u64,
    learned: u64,
    rejected: u64,
    dropped: u64,
    requests: u64,
    bad_requests: u64,
    duplicates: u64,
    evicted_streams: u64,
}

/// Progress of one client stream.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Stream {
    /// The highest seq processed (learned, rejected or found missing).
    seq: u64,
    /// Service time spent learning its last processed sample, ns (not in snapshots).
    learn_ns: u64,
    /// `received` when the stream last sent (the eviction order; not in snapshots).
    last: u64,
}

type ActiveReq = iceoryx2::active_request::ActiveRequest<ipc::Service, Request, (), Response, ()>;

/// The service state: model, workspace, stream progress, counters.
struct State {
    model: Lsogp,
    ws: Workspace,
    streams: HashMap<u64, Stream>,
    counters: Counters,
    started: Instant,
    snapshot: Option<PathBuf>,
    writer: Option<std::thread::JoinHandle<()>>,
    /// Service-side request times, ns (allocated once; recording does not allocate).
    request_ns: hdrhistogram::Histogram<u64>,
    /// 0 spin, 1 event (reported to clients).
    wait_mode: u64,
    /// Rate limit of the "samples missing" warnings.
    gap_log: GapLog,
    /// [`Config::max_streams`].
    max_streams: usize,
}

/// Warnings about gaps in streams, at most one a second: a flood of dropped samples writes one
/// line per second with the gaps summed, not one per gap.
#[derive(Debug, Default)]
struct GapLog {
    last: Option<Instant>,
    /// Gaps and missing samples since the last line.
    gaps: u64,
    missing: u64,
}

impl GapLog {
    /// Count a gap of `missing` samples in `stream`; log if a second has passed since the
    /// last line. Returns whether it logged.
    fn note(&mut self, stream: u64, missing: u64) -> bool {
        self.gaps = self.gaps.saturating_add(1);
        self.missing = self.missing.saturating_add(missing);
        let now = Instant::now();
        if self
            .last
            .is_some_and(|t| now.duration_since(t) < Duration::from_secs(1))
        {
            return false;
        }
        tracing::warn!(
            last_stream = stream,
            gaps = self.gaps,
            missing = self.missing,
            "samples missing from streams (overflow); at most one such line a second"
        );
        self.last = Some(now);
        self.gaps = 0;
        self.missing = 0;
        true
    }

    /// Log the gaps counted since the last line, if any (at shutdown).
    fn flush(&mut self) {
        if self.gaps > 0 {
            tracing::warn!(
                gaps = self.gaps,
                missing = self.missing,
                "samples missing from streams (overflow) since the last such line"
            );
            self.gaps = 0;
            self.missing = 0;
        }
    }
}

impl State {
    /// Snapshot from a copy of the model: the copy is taken here (a memory copy), encoding and
    /// the atomic write happen on a helper thread, so learning does not stall on the disk.
    /// Returns `false` when no snapshot path is configured.
    fn snapshot(&mut self, wait: bool) -> bool {
        let Some(path) = self.snapshot.clone() else {
            return false;
        };
        if let Some(w) = self.writer.take() {
            if !w.is_finished() && !wait {
                self.writer = Some(w);
                return true; // the previous one is still being written
            }
            let _ = w.join();
        }
        let model = self.model.clone();
        let streams = self.streams.clone();
        let handle = std::thread::spawn(move || {
            let bytes = encode_snapshot(&model, &streams);
            match write_atomically(&path, &bytes) {
                Ok(()) => {
                    tracing::info!(path = %path.display(), bytes = bytes.len(), learned = model.learned(), "snapshot written")
                }
                Err(e) => tracing::error!(path = %path.display(), error = %e, "snapshot failed"),
            }
        });
        if wait {
            let _ = handle.join();
        } else {
            self.writer = Some(handle);
        }
        true
    }

    /// The service counters without the model's (which cost a walk over the tree): what every
    /// response other than `Stats` carries.
    fn counters_only(&self) -> WireStats {
        let c = self.counters;
        WireStats {
            received: c.received,
            learned: c.learned,
            rejected: c.rejected,
            dropped: c.dropped,
            requests: c.requests,
            bad_requests: c.bad_requests,
            uptime_ns: self.started.elapsed().as_nanos() as u64,
            input_dim: self.model.input_dim() as u64,
            output_dim: self.model.output_dim() as u64,
            wait_mode: self.wait_mode,
            duplicates: c.duplicates,
            evicted_streams: c.evicted_streams,
            ..WireStats::default()
        }
    }

    /// Everything, for a `Stats` request: the counters plus the model and request figures.
    fn stats(&self) -> WireStats {
        let st = self.model.stats();
        WireStats {
            leaves: st.leaves as u64,
            basis_points: st.basis_points as u64,
            depth: st.depth as u64,
            request_p50_ns: self.request_ns.value_at_quantile(0.5),
            request_p99_ns: self.request_ns.value_at_quantile(0.99),
            request_max_ns: self.request_ns.max(),
            ..self.counters_only()
        }
    }

    fn on_sample(&mut self, s: &Sample) {
        // Counters saturate: a stream that jumps to seq 2⁶⁴−1 pins `dropped`, never wraps it.
        self.counters.received = self.counters.received.saturating_add(1);
        // A named stream's seq only rises: a repeat, a step back or 0 is a duplicate, counted
        // and not learned (its stream's progress and learn time stay as they were).
        if s.stream_id != 0 && self.streams.get(&s.stream_id).map_or(0, |st| st.seq) >= s.seq {
            self.counters.duplicates = self.counters.duplicates.saturating_add(1);
            return;
        }
        let (dx, dy) = (self.model.input_dim(), self.model.output_dim());
        let ok_shape = s.version == PROTOCOL_VERSION && s.dx as usize == dx && s.dy as usize == dy;
        let t0 = Instant::now();
        let learned = ok_shape && self.model.learn(&s.x[..dx], &s.y[..dy]).is_ok();
        let ns = t0.elapsed().as_nanos() as u64;
        if learned {
            self.counters.learned = self.counters.learned.saturating_add(1);
        } else {
            self.counters.rejected = self.counters.rejected.saturating_add(1);
        }
        if s.stream_id != 0 {
            if !self.streams.contains_key(&s.stream_id) && self.streams.len() >= self.max_streams {
                // Evict the stream that sent least recently (a scan, only when a new stream
                // arrives at the cap).
                if let Some(old) = self
                    .streams
                    .iter()
                    .min_by_key(|(_, st)| st.last)
                    .map(|(&k, _)| k)
                {
                    self.streams.remove(&old);
                    self.counters.evicted_streams = self.counters.evicted_streams.saturating_add(1);
                }
            }
            let now = self.counters.received;
            // Once streams have been evicted, a stream first seen may be one of them resuming:
            // its first seq is taken as it comes, without counting the earlier ones missing.
            let fresh = !self.streams.contains_key(&s.stream_id);
            let baseline = fresh && self.counters.evicted_streams > 0;
            let st = self.streams.entry(s.stream_id).or_default();
            st.last = now;
            if baseline {
                st.seq = s.seq.saturating_sub(1);
            }
            if s.seq > st.seq.saturating_add(1) {
                let gap = s.seq - st.seq - 1;
                self.counters.dropped = self.counters.dropped.saturating_add(gap);
                self.gap_log.note(s.stream_id, gap);
            }
            st.seq = st.seq.max(s.seq);
            st.learn_ns = ns;
        }
    }

    fn stream_seq(&self, r: &Request) -> u64 {
        if r.stream_id == 0 {
            0
        } else {
            self.streams.get(&r.stream_id).map_or(0, |st| st.seq)
        }
    }

    /// Whether a request must be held until its stream has been processed further.
    fn must_wait(&self, r: &Request) -> bool {
        r.stream_id != 0 && self.stream_seq(r) < r.min_learned_seq && !self.refused_at_once(r)
    }

    /// Whether `r` is answered with an error whatever the stream's progress (a bad version,
    /// an unknown kind, wrong dimensions, a non-finite or too large input, a snapshot request
    /// without a snapshot path): such a request is answered at once, never held for its
    /// stream.
    fn refused_at_once(&self, r: &Request) -> bool {
        let dx = self.model.input_dim();
        r.version != PROTOCOL_VERSION
            || match Kind::from_u32(r.kind) {
                None => true,
                Some(Kind::Predict | Kind::Jacobian) => {
                    r.dx as usize != dx
                        || r.x[..dx]
                            .iter()
                            .any(|v| !v.is_finite() || v.abs() > lsogp::params::MAX_ABS_VALUE)
                }
                // Without a snapshot path the answer is `Failed` whenever it comes.
                Some(Kind::Snapshot) => self.snapshot.is_none(),
                Some(_) => false,
            }
    }

    /// Answer `r` into `resp`, the response loaned in shared memory (default-initialised), in
    /// place.
    fn answer(&mut self, r: &Request, resp: &mut Response) {
        let (dx, dy) = (self.model.input_dim(), self.model.output_dim());
        let stream_seq = self.stream_seq(r);
        let kind = Kind::from_u32(r.kind);
        let snapshot_ok =
            r.version == PROTOCOL_VERSION && kind == Some(Kind::Snapshot) && self.snapshot(false);
        resp.version = PROTOCOL_VERSION;
        resp.kind = r.kind;
        resp.dx = dx as u32;
        resp.dy = dy as u32;
        resp.stream_seq = stream_seq;
        let status = if r.version != PROTOCOL_VERSION {
            Status::BadVersion
        } else {
            match kind {
                None => Status::UnknownKind,
                Some(Kind::Predict | Kind::Jacobian) if r.dx as usize != dx => {
                    Status::DimensionMismatch
                }
                Some(Kind::Predict) => {
                    match self.model.predict(
                        &r.x[..dx],
                        &mut self.ws,
                        &mut resp.mean[..dy],
                        &mut resp.var[..dy],
                    ) {
                        Ok(()) => Status::Ok,
                        Err(e) => predict_status(&e),
                    }
                }
                Some(Kind::Jacobian) => {
                    match self.model.jacobian(
                        &r.x[..dx],
                        &mut self.ws,
                        &mut resp.mean[..dy],
                        &mut resp.var[..dy],
                        &mut resp.jacobian[..dx * dy],
                        &mut resp.var_grad[..dx * dy],
                    ) {
                        Ok(()) => Status::Ok,
                        Err(e) => predict_status(&e),
                    }
                }
                Some(Kind::Stats) => Status::Ok,
                Some(Kind::Reset) => {
                    self.model.reset();
                    Status::Ok
                }
                Some(Kind::Snapshot) => {
                    if snapshot_ok {
                        Status::Ok
                    } else {
                        Status::Failed
                    }
                }
            }
        };
        resp.status = status as u32;
        self.counters.requests = self.counters.requests.saturating_add(1);
        if status != Status::Ok {
            self.counters.bad_requests = self.counters.bad_requests.saturating_add(1);
        }
        resp.learned_total = self.model.learned();
        resp.stats = if kind == Some(Kind::Stats) {
            self.stats()
        } else {
            self.counters_only()
        };
    }

    /// A held request whose wait ran out: a `Timeout` status.
    fn timeout_into(&mut self, r: &Request, resp: &mut Response) {
        resp.version = PROTOCOL_VERSION;
        resp.kind = r.kind;
        resp.status = Status::Timeout as u32;
        resp.dx = self.model.input_dim() as u32;
        resp.dy = self.model.output_dim() as u32;
        resp.stream_seq = self.stream_seq(r);
        resp.learned_total = self.model.learned();
        self.counters.requests = self.counters.requests.saturating_add(1);
        self.counters.bad_requests = self.counters.bad_requests.saturating_add(1);
        resp.stats = self.counters_only();
    }

    /// Loan the response in shared memory, write it in place, send it. A client that died
    /// mid-request leaves a broken connection: the loan or send fails and is ignored.
    /// `held` is how long the request waited for its stream (zero if answered on arrival).
    fn reply(
        &mut self,
        active: ActiveReq,
        r: &Request,
        received: Instant,
        held: Duration,
        timed_out: bool,
    ) {
        if let Ok(mut slot) = active.loan() {
            let out = slot.payload_mut();
            out.held_ns = held.as_nanos() as u64;
            out.learn_ns = self.streams.get(&r.stream_id).map_or(0, |st| st.learn_ns);
            if timed_out {
                self.timeout_into(r, out);
            } else {
                self.answer(r, out);
            }
            let ns = received.elapsed().as_nanos() as u64;
            out.server_ns = ns;
            self.request_ns.saturating_record(ns.max(1));
            let _ = slot.send();
        }
    }
}

fn predict_status(e: &PredictError) -> Status {
    match e {
        PredictError::InputDimension { .. } => Status::DimensionMismatch,
        PredictError::InputNotFinite { .. } | PredictError::InputTooLarge { .. } => {
            Status::BadInput
        }
        _ => Status::Failed,
    }
}

/// The item a port's `receive` returned, or `None` after counting (and logging) its error.
fn take<T, E: std::fmt::Debug>(r: Result<Option<T>, E>, count: &mut u64, port: &str) -> Option<T> {
    match r {
        Ok(v) => v,
        Err(e) => {
            port_error(count, port, &e);
            None
        }
    }
}

fn port_error(count: &mut u64, port: &str, e: &dyn std::fmt::Debug) {
    *count = count.saturating_add(1);
    // Log the first few and then every 1000th, never per sample.
    if *count <= 5 || *count % 1000 == 0 {
        tracing::warn!(port, error = ?e, count = *count, "iceoryx2 port error (ignored)");
    }
}

/// Run the service until `stop` is set or the process receives SIGINT/SIGTERM.
pub fn run(cfg: &Config, stop: &AtomicBool) -> Result<(), ServiceError> {
    use wire::settings::*;
    let (dx, dy) = (cfg.params.input_dim(), cfg.params.output_dim());
    if dx > MAX_DX || dy > MAX_DY {
        return Err(ServiceError::TooLarge { dx, dy });
    }
    let removed = cleanup_dead_nodes();
    if removed > 0 {
        tracing::info!(removed, "removed resources of dead iceoryx2 nodes");
    }
    // iceoryx2's default signal handling records SIGINT/SIGTERM; the loop polls it.
    let node = NodeBuilder::new().create::<ipc::Service>().map_err(ipc)?;
    // SIGINT and SIGTERM also set a flag of our own, which no later signal clears: iceoryx2
    // keeps only the last signal it caught, so SIGTERM followed at once by SIGCONT (systemd,
    // `timeout`) would otherwise be forgotten. Registered after iceoryx2's own handlers,
    // which stay chained behind ours.
    // iceoryx2 installs its handlers lazily, at the first wait: make that happen now, so
    // ours chain to them instead of being replaced later.
    let _ = node.wait(Duration::ZERO);
    let term = Arc::new(AtomicBool::new(false));
    let term_ids: Vec<signal_hook::SigId> =
        [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM]
            .into_iter()
            .filter_map(|sig| signal_hook::flag::register(sig, Arc::clone(&term)).ok())
            .collect();
    let running = || !stop.load(Ordering::Relaxed) && !term.load(Ordering::Relaxed);
    // The protocol's service settings are defined once, in the client crate.
    let access = lsogp_client::Access::OpenOrCreate;
    let samples = lsogp_client::open_samples(&node, &cfg.name, access).map_err(ipc)?;
    let query = lsogp_client::open_query(&node, &cfg.name, access).map_err(ipc)?;
    let subscriber = samples
        .subscriber_builder()
        .buffer_size(SAMPLES_BUFFER)
        .create()
        .map_err(ipc)?;
    let server = query.server_builder().create().map_err(ipc)?;
    let batch = lsogp_client::open_batch(&node, &cfg.name, access).map_err(ipc)?;
    let batch_server = batch
        .server_builder()
        .initial_max_slice_len(MAX_BATCH * 2 * MAX_DY)
        .create()
        .map_err(ipc)?;
    // Scratch for one batch answer, allocated once.
    let mut batch_out = vec![0.0f64; MAX_BATCH * 2 * dy];
    if let Some(path) = &cfg.snapshot {
        let stale = remove_stale_temporaries(path);
        if stale > 0 {
            tracing::info!(
                stale,
                "removed temporary snapshot files of an interrupted write"
            );
        }
    }
    let mut evicted_at_restore = 0u64;
    let (model, mut streams) = match &cfg.snapshot {
        Some(path) if path.exists() => {
            let (m, s) = snapshot::read_with_streams(path, dx, dy)?;
            tracing::info!(path = %path.display(), learned = m.learned(), leaves = m.leaf_count(), "restored snapshot");
            (m, s)
        }
        _ => (Lsogp::new(cfg.params.clone()), HashMap::new()),
    };
    // A snapshot from a service with a larger table is trimmed to this one's cap.
    let cap = cfg.max_streams.max(1);
    if streams.len() > cap {
        let extra: Vec<u64> = streams.keys().copied().skip(cap).collect();
        for id in extra {
            streams.remove(&id);
            evicted_at_restore += 1;
        }
    }
    let ws = Workspace::new(&model);
    let mut st = State {
        model,
        ws,
        streams,
        counters: Counters::default(),
        started: Instant::now(),
        snapshot: cfg.snapshot.clone(),
        writer: None,
        request_ns: hdrhistogram::Histogram::new_with_bounds(1, 60_000_000_000, 3)
            .map_err(|e| ServiceError::Ipc(format!("histogram: {e}")))?,
        wait_mode: u64::from(cfg.wait == Wait::Event),
        gap_log: GapLog::default(),
        max_streams: cap,
    };
    st.counters.evicted_streams = evicted_at_restore;
    let mut next_snapshot = cfg.snapshot_every.map(|d| Instant::now() + d);
    tracing::info!(name = %cfg.name, dx, dy, "lsogp-service ready");
    let mut deferred: Vec<(ActiveReq, Instant, Instant)> = Vec::with_capacity(64);
    let mut port_errors = 0u64;
    // One pass over both ports: at most one sample, then held and new requests. Returns
    // whether anything was done.
    let mut pump = |st: &mut State, deferred: &mut Vec<(ActiveReq, Instant, Instant)>| -> bool {
        let mut busy = false;
        // Port errors (a peer that died mid-operation, a connection being torn down) must not
        // stop the service: count them and go on.
        if let Some(sample) = take(subscriber.receive(), &mut port_errors, "samples") {
            st.on_sample(sample.payload());
            busy = true;
        }
        // Held requests whose stream has caught up, or whose wait ran out.
        let mut i = 0;
        while i < deferred.len() {
            let now = Instant::now();
            let req = *deferred[i].0.payload();
            if !st.must_wait(&req) {
                let (a, t0, _) = deferred.swap_remove(i);
                st.reply(a, &req, t0, now - t0, false);
                busy = true;
            } else if now >= deferred[i].2 {
                let (a, t0, _) = deferred.swap_remove(i);
                st.reply(a, &req, t0, now - t0, true);
            } else {
                i += 1;
            }
        }
        while let Some(active) = take(server.receive(), &mut port_errors, "query") {
            busy = true;
            let t0 = Instant::now();
            let req = *active.payload();
            if !st.must_wait(&req) {
                st.reply(active, &req, t0, Duration::ZERO, false);
            } else {
                let wait = Duration::from_nanos(req.wait_ns.min(60_000_000_000));
                deferred.push((active, t0, t0 + wait));
            }
        }
        while let Some(active) = take(batch_server.receive(), &mut port_errors, "batch") {
            busy = true;
            let t0 = Instant::now();
            let h = *active.user_header();
            let xs = active.payload();
            let n = h.n as usize;
            let status = if h.version != PROTOCOL_VERSION {
                Status::BadVersion
            } else if h.dx as usize != dx || n > MAX_BATCH || xs.len() != n * dx {
                Status::DimensionMismatch
            } else {
                let mut status = Status::Ok;
                for i in 0..n {
                    let (m, v) = batch_out[i * 2 * dy..(i + 1) * 2 * dy].split_at_mut(dy);
                    if let Err(e) = st
                        .model
                        .predict(&xs[i * dx..(i + 1) * dx], &mut st.ws, m, v)
                    {
                        status = predict_status(&e);
                        break;
                    }
                }
                status
            };
            st.counters.requests = st.counters.requests.saturating_add(1);
            if status != Status::Ok {
                st.counters.bad_requests = st.counters.bad_requests.saturating_add(1);
            }
            let len = if status == Status::Ok { n * 2 * dy } else { 0 };
            if let Ok(mut slot) = active.loan_slice_uninit(len) {
                *slot.user_header_mut() = BatchHeader {
                    version: PROTOCOL_VERSION,
                    status: status as u32,
                    n: h.n,
                    dx: dx as u32,
                    dy: dy as u32,
                    reserved: 0,
                    learned_total: st.model.learned(),
                    server_ns: t0.elapsed().as_nanos() as u64,
                };
                let _ = slot.write_from_slice(&batch_out[..len]).send();
            }
            st.request_ns
                .saturating_record(t0.elapsed().as_nanos().max(1) as u64);
        }
        busy
    };
    let mut housekeeping = |st: &mut State| {
        if let (Some(t), Some(every)) = (next_snapshot, cfg.snapshot_every) {
            if Instant::now() >= t {
                st.snapshot(false);
                next_snapshot = Some(Instant::now() + every);
            }
        }
    };
    match cfg.wait {
        Wait::Spin => {
            let backoff = crossbeam_utils::Backoff::new();
            let mut tick = 0u32;
            while running() {
                tick = tick.wrapping_add(1);
                if tick % 4096 == 0 {
                    // Only SIGINT or SIGTERM stop the service; a wait cut short by any other
                    // signal (stop and continue, a debugger attaching, SIGURG, SIGWINCH, …)
                    // resumes the loop.
                    if matches!(
                        node.wait(Duration::ZERO),
                        Err(iceoryx2::node::NodeWaitFailure::TerminationRequest)
                    ) {
                        tracing::info!("termination requested");
                        break;
                    }
                    housekeeping(&mut st);
                }
                if pump(&mut st, &mut deferred) {
                    backoff.reset();
                } else if backoff.is_completed() {
                    std::thread::yield_now();
                } else {
                    backoff.snooze();
                }
            }
        }
        Wait::Event => {
            let wake = lsogp_client::open_wake(&node, &cfg.name, access).map_err(ipc)?;
            let listener = wake.listener_builder().create().map_err(ipc)?;
            let waitset = WaitSetBuilder::new()
                .create::<ipc::Service>()
                .map_err(ipc)?;
            let _guard = waitset.attach_notification(&listener).map_err(ipc)?;
            while running() {
                // Sleep until a client notifies, or 10 ms pass (held requests' timeouts,
                // snapshots, signals).
                let r = waitset
                    .wait_and_process_once_with_timeout(
                        |_| CallbackProgression::Continue,
                        Duration::from_millis(10),
                    )
                    .map_err(ipc)?;
                // `Interrupt` is a wait cut short by a signal: SIGINT and SIGTERM also set
                // iceoryx2's termination flag, which the next wait reports as
                // `TerminationRequest`; any other signal resumes the loop.
                if r == iceoryx2::waitset::WaitSetRunResult::TerminationRequest {
                    tracing::info!("termination requested");
                    break;
                }
                let _ = listener.try_wait(|_| {});
                while pump(&mut st, &mut deferred) {}
                housekeeping(&mut st);
            }
        }
    }
    if term.load(Ordering::Relaxed) {
        tracing::info!("termination requested");
    }
    for id in term_ids {
        signal_hook::low_level::unregister(id);
    }
    st.gap_log.flush();
    st.snapshot(true);
    let c = st.counters;
    tracing::info!(
        received = c.received,
        learned = c.learned,
        rejected = c.rejected,
        dropped = c.dropped,
        duplicates = c.duplicates,
        evicted_streams = c.evicted_streams,
        requests = c.requests,
        "lsogp-service stopped"
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
    use super::*;

    use crate::snapshot::tests::small;

    fn state() -> State {
        let (model, _) = small();
        State {
            ws: Workspace::new(&model),
            model,
            streams: HashMap::new(),
            counters: Counters::default(),
            started: Instant::now(),
            snapshot: None,
            writer: None,
            request_ns: hdrhistogram::Histogram::new_with_bounds(1, 60_000_000_000, 3).unwrap(),
            wait_mode: 0,
            gap_log: GapLog::default(),
            max_streams: 3,
        }
    }

    fn sample(stream_id: u64, seq: u64) -> Sample {
        let mut s = Sample {
            version: PROTOCOL_VERSION,
            dx: 2,
            dy: 1,
            stream_id,
            seq,
            ..Sample::default()
        };
        s.x[0] = 0.3;
        s
    }

    #[test]
    fn stream_counters_saturate_instead_of_wrapping() {
        let mut st = state();
        st.on_sample(&sample(5, 1));
        st.on_sample(&sample(5, u64::MAX));
        assert_eq!(st.counters.dropped, u64::MAX - 2);
        assert_eq!(st.streams[&5].seq, u64::MAX);
        // Past the end: no gap can be computed, nothing wraps or panics.
        st.on_sample(&sample(5, u64::MAX));
        st.on_sample(&sample(5, 3));
        st.on_sample(&sample(6, u64::MAX));
        assert_eq!(st.counters.dropped, u64::MAX);
        assert_eq!(st.counters.received, 5);
    }

    #[test]
    fn duplicates_are_counted_and_not_learned() {
        let mut st = state();
        let learned0 = st.model.learned();
        for seq in [1u64, 2, 2, 1, 0, 3, 3] {
            st.on_sample(&sample(5, seq));
        }
        assert_eq!(st.counters.duplicates, 4);
        assert_eq!(st.counters.learned, 3);
        assert_eq!(st.model.learned(), learned0 + 3);
        assert_eq!(st.streams[&5].seq, 3);
        assert_eq!(st.counters.dropped, 0);
        // Stream 0 names no stream: any order is learned.
        for seq in [0u64, 0, 7, 1] {
            st.on_sample(&sample(0, seq));
        }
        assert_eq!((st.counters.duplicates, st.counters.learned), (4, 7));
        assert_eq!(st.counters.received, 11);
        assert_eq!(st.counters_only().duplicates, 4);
    }

    #[test]
    fn the_stream_table_keeps_the_most_recent_streams_within_its_cap() {
        // `state()` caps the table at 3 streams.
        let mut st = state();
        for id in 1..=3u64 {
            st.on_sample(&sample(id, 1));
        }
        st.on_sample(&sample(1, 2)); // stream 1 is now the most recent
        st.on_sample(&sample(4, 1)); // evicts stream 2, the least recent
        assert_eq!(st.streams.len(), 3);
        assert!(!st.streams.contains_key(&2));
        assert_eq!(st.counters.evicted_streams, 1);
        for id in 5..1005u64 {
            st.on_sample(&sample(id, 1));
        }
        assert_eq!(st.streams.len(), 3);
        assert_eq!(st.counters.evicted_streams, 1001);
        let mut kept: Vec<u64> = st.streams.keys().copied().collect();
        kept.sort_unstable();
        assert_eq!(kept, [1002, 1003, 1004]);
        // An evicted stream that sends again starts afresh: not a duplicate, and the samples
        // it sent before its eviction are not counted missing.
        st.on_sample(&sample(2, 1));
        st.on_sample(&sample(1, 9));
        assert_eq!(st.counters.duplicates, 0);
        assert_eq!(st.counters.dropped, 0);
        assert_eq!(st.counters_only().evicted_streams, 1003);
    }

    #[test]
    fn gap_warnings_are_at_most_one_a_second() {
        let mut log = GapLog::default();
        let logged = (0..100_000u64).filter(|&i| log.note(1, i % 7 + 1)).count();
        assert_eq!(logged, 1, "a flood within a second logs one line");
        assert!(
            log.gaps > 0 && log.missing > 0,
            "the rest is summed for the next line"
        );
        log.last = log.last.map(|t| t - Duration::from_secs(2));
        assert!(log.note(1, 1));
        assert_eq!((log.gaps, log.missing), (0, 0));
    }
}
