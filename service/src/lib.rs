//! # lsogp-service — the learner process
//!
//! Owns one [`lsogp::Lsogp`] model and serves it over iceoryx2 (protocol in
//! client/PROTOCOL.md): it subscribes to `N/samples` and learns every sample, and answers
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
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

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
}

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

/// Write `bytes` to `path` atomically: a temporary file in the same folder, fsync, rename,
/// fsync of the folder. A crash leaves either the old or the new file, never a torn one.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// The snapshot file's content: the model (binary format) and the per-stream progress, so a
/// restarted service keeps answering read-your-writes queries of the clients it had.
fn encode_snapshot(model: &Lsogp, streams: &HashMap<u64, Stream>) -> Vec<u8> {
    let m = model.to_bytes();
    let mut out = Vec::with_capacity(16 + m.len() + streams.len() * 16);
    out.extend_from_slice(b"LSOGPSV1");
    out.extend_from_slice(&(m.len() as u64).to_le_bytes());
    out.extend_from_slice(&m);
    out.extend_from_slice(&(streams.len() as u64).to_le_bytes());
    for (id, st) in streams {
        out.extend_from_slice(&id.to_le_bytes());
        out.extend_from_slice(&st.seq.to_le_bytes());
    }
    out
}

fn decode_snapshot(
    b: &[u8],
    dx: usize,
    dy: usize,
) -> Result<(Lsogp, HashMap<u64, Stream>), String> {
    let u64_at = |o: usize| -> Result<u64, String> {
        b.get(o..o + 8)
            .and_then(|s| s.try_into().ok())
            .map(u64::from_le_bytes)
            .ok_or_else(|| "truncated".to_string())
    };
    if b.get(..8) != Some(b"LSOGPSV1".as_slice()) {
        return Err("not an lsogp-service snapshot".into());
    }
    let n = u64_at(8)? as usize;
    let model_bytes = b.get(16..16 + n).ok_or("truncated model")?;
    let model = Lsogp::from_bytes_expecting(model_bytes, dx, dy).map_err(|e| e.to_string())?;
    let k = u64_at(16 + n)? as usize;
    let mut streams = HashMap::with_capacity(k);
    for i in 0..k {
        let o = 24 + n + 16 * i;
        let seq = u64_at(o + 8)?;
        streams.insert(u64_at(o)?, Stream { seq, learn_ns: 0 });
    }
    Ok((model, streams))
}

/// Restore a snapshot for a model of dimensions `(dx, dy)`.
pub fn read_snapshot(path: &Path, dx: usize, dy: usize) -> Result<Lsogp, ServiceError> {
    let b = std::fs::read(path).map_err(|e| ServiceError::Snapshot {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    decode_snapshot(&b, dx, dy)
        .map(|(m, _)| m)
        .map_err(|reason| ServiceError::Snapshot {
            path: path.to_path_buf(),
            reason,
        })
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
}

/// Progress of one client stream.
#[derive(Debug, Clone, Copy, Default)]
struct Stream {
    /// The highest seq processed (learned, rejected or found missing).
    seq: u64,
    /// Service time spent learning its last processed sample, ns (not in snapshots).
    learn_ns: u64,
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
        self.counters.received += 1;
        let (dx, dy) = (self.model.input_dim(), self.model.output_dim());
        let ok_shape = s.version == PROTOCOL_VERSION && s.dx as usize == dx && s.dy as usize == dy;
        let t0 = Instant::now();
        let learned = ok_shape && self.model.learn(&s.x[..dx], &s.y[..dy]).is_ok();
        let ns = t0.elapsed().as_nanos() as u64;
        if learned {
            self.counters.learned += 1;
        } else {
            self.counters.rejected += 1;
        }
        if s.stream_id != 0 {
            let st = self.streams.entry(s.stream_id).or_default();
            if s.seq > st.seq + 1 {
                let gap = s.seq - st.seq - 1;
                self.counters.dropped += gap;
                tracing::warn!(
                    stream = s.stream_id,
                    gap,
                    "samples missing from stream (overflow)"
                );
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
        r.stream_id != 0 && self.stream_seq(r) < r.min_learned_seq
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
        self.counters.requests += 1;
        if status != Status::Ok {
            self.counters.bad_requests += 1;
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
        self.counters.requests += 1;
        self.counters.bad_requests += 1;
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
    *count += 1;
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
    let (model, streams) = match &cfg.snapshot {
        Some(path) if path.exists() => {
            let b = std::fs::read(path).map_err(|e| ServiceError::Snapshot {
                path: path.clone(),
                reason: e.to_string(),
            })?;
            let (m, s) = decode_snapshot(&b, dx, dy).map_err(|reason| ServiceError::Snapshot {
                path: path.clone(),
                reason,
            })?;
            tracing::info!(path = %path.display(), learned = m.learned(), leaves = m.leaf_count(), "restored snapshot");
            (m, s)
        }
        _ => (Lsogp::new(cfg.params.clone()), HashMap::new()),
    };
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
    };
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
            st.counters.requests += 1;
            if status != Status::Ok {
                st.counters.bad_requests += 1;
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
            while !stop.load(Ordering::Relaxed) {
                tick = tick.wrapping_add(1);
                if tick % 4096 == 0 {
                    if node.wait(Duration::ZERO).is_err() {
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
            while !stop.load(Ordering::Relaxed) {
                // Sleep until a client notifies, or 10 ms pass (held requests' timeouts,
                // snapshots, signals).
                let r = waitset
                    .wait_and_process_once_with_timeout(
                        |_| CallbackProgression::Continue,
                        Duration::from_millis(10),
                    )
                    .map_err(ipc)?;
                if matches!(
                    r,
                    iceoryx2::waitset::WaitSetRunResult::TerminationRequest
                        | iceoryx2::waitset::WaitSetRunResult::Interrupt
                ) {
                    tracing::info!("termination requested");
                    break;
                }
                let _ = listener.try_wait(|_| {});
                while pump(&mut st, &mut deferred) {}
                housekeeping(&mut st);
            }
        }
    }
    st.snapshot(true);
    let c = st.counters;
    tracing::info!(
        received = c.received,
        learned = c.learned,
        rejected = c.rejected,
        dropped = c.dropped,
        requests = c.requests,
        "lsogp-service stopped"
    );
    Ok(())
}
