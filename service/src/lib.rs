//! # lsogp-service — the learner process
//!
//! Owns one [`lsogp::Lsogp`] model and serves it over iceoryx2 (protocol in
//! client/PROTOCOL.md): it subscribes to `N/samples` and learns every sample (a named
//! stream's repeated or out-of-order seq excepted: counted as a duplicate), answers `N/query`
//! requests (predict, jacobian, stats, snapshot, reset), predicts `N/batch` requests and
//! learns `N/ingest` requests (acknowledged; module `ingest`).
//!
//! Design: one thread polls the ports and learns inline. Each pass takes at most one sample
//! or one ingest row and predicts at most four points of a batch, between two looks at the
//! query port, so a query never waits longer than one local-model update and a few
//! predictions (tens of µs at `r_max = 200`), and a long batch or ingest never stalls a
//! sample stream. A request naming `(stream_id,
//! min_learned_seq)` is held until that stream has been processed that far (learned,
//! rejected, or found missing all count), or answered with `Timeout` after its `wait_ns`.
//! Gaps in a stream's `seq` (iceoryx2's safe overflow drops the oldest samples silently) are
//! counted as `dropped` and logged. Bad input over IPC is answered with an error status and
//! counted; the model is untouched.
//!
//! Waiting: `Spin` (busy poll with exponential backoff, then yielding), for a dedicated core;
//! `Event` (an iceoryx2 WaitSet on the `N/wake` event service, which clients notify, and,
//! with Zenoh, on a socket pair that Zenoh's threads write to), near 0 % CPU when idle.
//!
//! Modules, one job each: this file opens the ports and runs the loop; `state` holds the
//! model, the stream table and the counters and answers requests; `batch` and `ingest` the
//! interleaved batch and ingest jobs; [`refit`] the hyperparameters fitted while serving
//! (`--fit-after`, `ctl fit`: a reservoir, a helper thread, the swap); `snapshot` the snapshot file (written atomically,
//! framed through serde under a CRC-32, [`SnapshotError`] when refused); [`dataset`] the
//! samples CSV format `ctl learn --data` and `lsogp-bench replay` read; `zenoh` (feature
//! `zenoh`) the same ports over Zenoh, polled in the same pass. Errors keep their
//! sources ([`ServiceError`]: iceoryx2's, the client library's, the snapshot's).

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

mod batch;
pub mod dataset;
pub(crate) mod fair;
mod ingest;
pub mod journal;
mod memory;
pub mod refit;
mod restore;
mod snapshot;
mod state;
mod wake;
mod writer;
#[cfg(feature = "zenoh")]
mod zenoh;

pub use refit::{FitConfig, RefitError};
pub use restore::{ConfigMismatch, OnMismatch};

pub use snapshot::{
    read_snapshot, read_snapshot_with_streams, remove_stale_temporaries, write_atomically,
    SnapshotError,
};

use batch::BatchJob;
use fair::Fair;
use iceoryx2::prelude::*;
use ingest::IngestJob;
use lsogp::{Lsogp, ValidParams, Workspace};
use lsogp_client::wire::{self, settings::Capacity, MAX_BATCH, MAX_DX, MAX_DY};
use state::{ActiveReq, Counters, GapLog, State};

/// Service settings.
#[derive(Debug, Clone)]
pub struct Config {
    /// Model name `N`: services `N/samples`, `N/query`, `N/batch`, `N/ingest` and `N/wake`.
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
    /// Clients that may stream and query at once (`--max-clients`): the maxima the services
    /// are created with. Control connections (`ctl`) have
    /// [`wire::settings::CONTROL_CONNECTIONS`] slots beyond them.
    pub capacity: Capacity,
    /// Hyperparameter fitting while serving (module [`refit`]).
    pub fit: FitConfig,
    /// Serve over Zenoh too (feature `zenoh`): `lsogp/N/samples`, `lsogp/N/query` and
    /// `lsogp/N/batch` on a session with these endpoints; `None`, iceoryx2 only (a build without the feature
    /// refuses `Some` at start).
    pub zenoh: Option<lsogp_client::Endpoints>,
    /// The sample journal (module [`journal`]); `None`: none.
    pub journal: Option<JournalConfig>,
    /// With parameters from a `--config` file: what to do when a restored snapshot's differ
    /// (`None`: parameters from a preset; the snapshot's stay).
    pub on_mismatch: Option<OnMismatch>,
}

/// Where and how the service journals its samples (`--journal`, `--journal-fsync`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JournalConfig {
    /// The journal's folder (by default `SNAPSHOT.journal` beside the snapshot).
    pub dir: PathBuf,
    /// When records are flushed to disk, and so when acknowledgements are sent.
    pub fsync: journal::Fsync,
    /// Keep the valid prefix of a corrupt journal and move the rest aside instead of refusing
    /// to start (`--journal-recover`).
    pub recover: bool,
}

impl JournalConfig {
    /// The default journal beside snapshot `path`: `PATH.journal`, `interval:100`.
    pub fn beside(path: &std::path::Path) -> Self {
        let mut dir = path.as_os_str().to_owned();
        dir.push(".journal");
        Self {
            dir: dir.into(),
            fsync: journal::DEFAULT_FSYNC,
            recover: false,
        }
    }
}

/// The service's default memory budget (`--max-basis-points`): 35 000 basis points. At
/// `r_max = 200` a model keeps at most `2 · 35 000 / 200 = 350` leaves, each at most a buffer
/// of 667 320 bytes for the arm preset (`d_x = 7`, `d_y = 3`), so the model stays under
/// 235 million bytes, 224 MiB (`Lsogp::memory_bound`, with a spare leaf and the tree's
/// arrays); the library's own default is unbounded.
pub const DEFAULT_MAX_BASIS_POINTS: usize = 35_000;

/// Default of [`Config::max_streams`]: 4096 streams, 64 KiB of table.
pub const DEFAULT_MAX_STREAMS: usize = 4096;

/// How the service waits for samples and requests (the wire's [`wire::WaitMode`]).
pub use lsogp_client::wire::WaitMode as Wait;

/// Why the service could not start or stopped.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServiceError {
    /// A setting of [`Config`] out of its range, or a snapshot path that is no regular file.
    #[error("{setting} {value}: {why}")]
    Setting {
        /// The setting, as the command line spells it.
        setting: &'static str,
        /// The value given.
        value: String,
        /// What it must be.
        why: &'static str,
    },
    /// The model does not fit the wire format.
    #[error("model dimensions ({dx}, {dy}) exceed the wire limits ({MAX_DX}, {MAX_DY})")]
    TooLarge {
        /// Input dimension.
        dx: usize,
        /// Output dimension.
        dy: usize,
    },
    /// An iceoryx2 operation failed; the source is iceoryx2's own error.
    #[error("iceoryx2: {0}")]
    Ipc(#[source] Box<dyn std::error::Error + Send + Sync>),
    /// A service port (`N/samples`, `N/query`, …) could not be opened or created.
    #[error(
        "cannot open or create {name}/{part}: {source} (if clients of an earlier service still \
         hold it, it keeps the limits it was created with: close them, or start with the \
         earlier --max-clients)"
    )]
    Open {
        /// The model name.
        name: String,
        /// Which service.
        part: &'static str,
        /// The client library's error (iceoryx2's inside).
        #[source]
        source: lsogp_client::ClientError,
    },
    /// The snapshot file could not be read or does not fit the configured model.
    #[error("snapshot {}: {source}", path.display())]
    Snapshot {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        #[source]
        source: SnapshotError,
    },
    /// The request-time histogram could not be made.
    #[error("request histogram: {0}")]
    Histogram(#[from] hdrhistogram::CreationError),
    /// The Zenoh session or its ports could not be opened, or Zenoh endpoints were given to
    /// a service built without the feature `zenoh`.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The restored snapshot's parameters differ from `--config`'s.
    #[error(transparent)]
    ConfigMismatch(#[from] ConfigMismatch),
    /// The journal could not be opened or read back.
    #[error("{0}")]
    Journal(#[from] journal::JournalError),
    /// A helper thread (the snapshot writer) could not be started.
    #[error("cannot start the {name} thread: {source}")]
    Thread {
        /// Which thread.
        name: &'static str,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
}

/// How long a request may be held: its own `wait_ns` (at most 60 s), or for a snapshot
/// request without one, 60 s (it is answered once the snapshot is durable).
pub(crate) fn hold_limit(r: &lsogp_client::wire::Request) -> Duration {
    let snapshot = r.kind == lsogp_client::wire::Kind::Snapshot as u32;
    let ns = if snapshot && r.wait_ns == 0 {
        60_000_000_000
    } else {
        r.wait_ns.min(60_000_000_000)
    };
    Duration::from_nanos(ns)
}

fn ipc<E: std::error::Error + Send + Sync + 'static>(e: E) -> ServiceError {
    ServiceError::Ipc(Box::new(e))
}

pub use lsogp_client::cleanup_dead_nodes;

/// The error of opening or creating `N/part`, with what usually causes it: clients of an
/// earlier service still hold the service, created with other limits (its limits stay until
/// every participant has closed it; a service with lower limits than asked for is refused).
fn opening<'a>(
    name: &'a str,
    part: &'static str,
) -> impl Fn(lsogp_client::ClientError) -> ServiceError + 'a {
    move |source| ServiceError::Open {
        name: name.to_string(),
        part,
        source,
    }
}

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

/// Move every request waiting on a port into its round-robin queue, as far as it has room
/// (the rest stay in the port for the next pass).
fn fill<T>(q: &mut Fair<T>, mut receive: impl FnMut() -> Option<T>, client: impl Fn(&T) -> u128) {
    while q.has_room() {
        let Some(active) = receive() else {
            return;
        };
        if q.push(client(&active), active).is_err() {
            return; // cannot happen: room was checked
        }
    }
}

/// The next request of `q` whose client still waits for it. One whose client gave up or died
/// while it queued is dropped unanswered and counted as the timed-out request it is (iceoryx2
/// itself skips such requests while they wait in the port).
fn pop_connected<T>(q: &mut Fair<T>, connected: impl Fn(&T) -> bool, st: &mut State) -> Option<T> {
    while let Some(a) = q.pop() {
        if connected(&a) {
            return Some(a);
        }
        st.counters.requests = st.counters.requests.saturating_add(1);
        st.counters.bad_requests = st.counters.bad_requests.saturating_add(1);
    }
    None
}

/// At exit, after the final snapshot: every request still held is answered as it stands (a
/// snapshot request `Ok` once the final snapshot covers it; a request whose stream never got
/// as far `Timeout`), so no client is left waiting for its own timeout.
fn answer_held_at_exit(
    st: &mut State,
    deferred: &mut Vec<(ActiveReq, Instant, Instant, state::Wait)>,
) {
    let now = Instant::now();
    for (a, t0, _, mut snap) in deferred.drain(..) {
        let req = *a.payload();
        if a.is_connected() {
            let held = st.hold_at_exit(&req, &mut snap);
            st.reply(a, &req, t0, now - t0, held, snap.snapshot);
        }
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

/// Refuse what `lsogp-service`'s flags refuse, for callers of [`run`] that build a [`Config`]
/// themselves: a fit of more than [`refit::MAX_FIT_POINTS`] points, a snapshot path that
/// exists and is no regular file (a FIFO would block the start on its first read).
fn check_config(cfg: &Config) -> Result<(), ServiceError> {
    let points = cfg.fit.settings.max_points;
    if !(2..=refit::MAX_FIT_POINTS).contains(&points) {
        return Err(ServiceError::Setting {
            setting: "--fit-points",
            value: points.to_string(),
            why: "must be from 2 to 5000 (a fit's memory grows with its square)",
        });
    }
    if let Some(p) = &cfg.snapshot {
        if std::fs::metadata(p).is_ok_and(|m| !m.is_file()) {
            return Err(ServiceError::Setting {
                setting: "--snapshot",
                value: p.display().to_string(),
                why: "not a regular file; give the path of a snapshot file, or one that does not exist yet",
            });
        }
    }
    Ok(())
}

/// Run the service until `stop` is set or the process receives SIGINT/SIGTERM.
pub fn run(cfg: &Config, stop: &AtomicBool) -> Result<(), ServiceError> {
    use wire::settings::*;
    let (dx, dy) = (cfg.params.input_dim(), cfg.params.output_dim());
    if dx > MAX_DX || dy > MAX_DY {
        return Err(ServiceError::TooLarge { dx, dy });
    }
    check_config(cfg)?;
    #[cfg(not(feature = "zenoh"))]
    if cfg.zenoh.is_some() {
        return Err(ServiceError::Zenoh(
            "this lsogp-service was built without the feature `zenoh`".into(),
        ));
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
    // SIGHUP (a closed terminal, a daemon manager's reload) would end the process with no
    // snapshot; the service has no log file to re-open and reads its configuration only at
    // start, so it logs the signal and goes on.
    let hup = Arc::new(AtomicBool::new(false));
    let hup_id = signal_hook::flag::register(signal_hook::consts::SIGHUP, Arc::clone(&hup)).ok();
    let running = || !stop.load(Ordering::Relaxed) && !term.load(Ordering::Relaxed);
    // The protocol's service settings are defined once, in the client crate.
    let access = lsogp_client::Access::OpenOrCreate(cfg.capacity);
    let samples = lsogp_client::open_samples(&node, &cfg.name, access)
        .map_err(opening(&cfg.name, "samples"))?;
    let query =
        lsogp_client::open_query(&node, &cfg.name, access).map_err(opening(&cfg.name, "query"))?;
    let subscriber = samples
        .subscriber_builder()
        .buffer_size(SAMPLES_BUFFER)
        .create()
        .map_err(ipc)?;
    let server = query.server_builder().create().map_err(ipc)?;
    let batch =
        lsogp_client::open_batch(&node, &cfg.name, access).map_err(opening(&cfg.name, "batch"))?;
    let batch_server = batch
        .server_builder()
        .initial_max_slice_len(MAX_BATCH * 2 * MAX_DY)
        .create()
        .map_err(ipc)?;
    let ingest = lsogp_client::open_ingest(&node, &cfg.name, access)
        .map_err(opening(&cfg.name, "ingest"))?;
    let ingest_server = ingest.server_builder().create().map_err(ipc)?;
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
    let mut reservoir = refit::Reservoir::new(dx, dy, cfg.fit.reservoir);
    // The journal position the restored snapshot covers: 0 without a snapshot, `None` for a
    // snapshot that records none.
    let (mut journal_from, mut rebuilt) = (Some(0), false);
    let (model, mut streams, fitted) = match &cfg.snapshot {
        Some(path) if path.exists() => {
            let mut r = snapshot::read_with_streams(path, dx, dy)?;
            if let Some(saved) = &r.reservoir {
                reservoir.restore(saved);
            }
            rebuilt = restore::reconcile(&mut r, &cfg.params, cfg.on_mismatch, &reservoir)?;
            tracing::info!(path = %path.display(), learned = r.model.learned(), leaves = r.model.leaf_count(), fitted = r.fitted, reservoir = reservoir.len(), "restored snapshot");
            journal_from = r.journal_lsn;
            (r.model, r.streams, r.fitted)
        }
        _ => (Lsogp::new(cfg.params.clone()), HashMap::new(), false),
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
    // The stream table's first 4096 entries allocated now, not on the learning path.
    streams.reserve(cap.min(DEFAULT_MAX_STREAMS).saturating_sub(streams.len()));
    let ws = Workspace::new(&model);
    let params_json = state::params_json(&model, fitted);
    let mut st = State {
        model,
        ws,
        streams,
        counters: Counters::default(),
        started: Instant::now(),
        snapshot: cfg.snapshot.clone(),
        writer: match &cfg.snapshot {
            Some(path) => Some(writer::Writer::start(path.clone()).map_err(|source| {
                ServiceError::Thread {
                    name: "snapshot writer",
                    source,
                }
            })?),
            None => None,
        },
        snapshot_stall_ns: hdrhistogram::Histogram::new_with_bounds(1, 60_000_000_000, 3)?,
        request_ns: hdrhistogram::Histogram::new_with_bounds(1, 60_000_000_000, 3)?,
        wait_mode: cfg.wait.to_wire(),
        gap_log: GapLog::default(),
        max_streams: cap,
        fit: cfg.fit.clone(),
        reservoir,
        refit: None,
        fitted,
        auto_fit_started: false,
        ended: None,
        params_json,
        journal: None,
        replaying: false,
        last_lsn: 0,
        snapshot_wanted: false,
        snapshot_due: false,
        exit_snapshot: None,
        limits: Default::default(),
    };
    st.counters.evicted_streams = evicted_at_restore;
    if let Some(jc) = &cfg.journal {
        let (journal, records) =
            journal::Journal::open(&jc.dir, dx, dy, journal_from, jc.fsync, jc.recover)?;
        st.replay_journal(records);
        tracing::info!(dir = %jc.dir.display(), fsync = %jc.fsync, next = journal.next_lsn(), "journal open");
        st.journal = Some(journal);
    }
    // A model rebuilt under --config becomes the journal's base at once.
    st.snapshot_due = rebuilt;
    let mut next_snapshot = cfg.snapshot_every.map(|d| Instant::now() + d);
    // Room for every request that can be held, twice over (a client that gave up frees its
    // slot before the service's deadline for it passes), from the service's own limits (an
    // existing service keeps those it was created with), so holding one never allocates.
    let mut deferred: Vec<(ActiveReq, Instant, Instant, state::Wait)> = Vec::with_capacity(
        2 * query.static_config().max_clients() * wire::settings::QUERY_MAX_ACTIVE_REQUESTS,
    );
    // The requests waiting on each port, served round-robin by client (`fair`): room for
    // every request the port's clients may have in flight.
    // (from the port's own limits: an existing service keeps those it was created with).
    // Queries are all answered in the pass that takes them, so theirs is a plain list.
    let per_port = |c: &iceoryx2::service::static_config::request_response::StaticConfig| {
        c.max_clients() * c.max_active_requests_per_client()
    };
    let mut query_q: Vec<ActiveReq> = Vec::with_capacity(per_port(query.static_config()));
    let mut batch_q: Fair<batch::ActiveBatch> =
        Fair::with_capacity(per_port(batch.static_config()));
    let mut ingest_q: Fair<ingest::ActiveIngest> =
        Fair::with_capacity(per_port(ingest.static_config()));
    let mut port_errors = 0u64;
    // The ingest request being learned, and the pass count (its share of the passes).
    let mut job: Option<IngestJob> = None;
    // Ingests learned whose acknowledgement waits for the journal to make them durable.
    let mut acks: Vec<IngestJob> = Vec::with_capacity(64);
    // The batch being predicted.
    let mut batch_job: Option<BatchJob<batch::ActiveBatch>> = None;
    let mut pass = 0u32;
    // Over Zenoh, an event-mode service is woken by Zenoh's threads through a socket pair
    // whose other end its WaitSet watches (`wake::Waker`).
    #[cfg(feature = "zenoh")]
    let zenoh_wake = match (&cfg.zenoh, cfg.wait) {
        (Some(_), Wait::Event) => Some(wake::Waker::pair()?),
        _ => None,
    };
    #[cfg(feature = "zenoh")]
    let mut zenoh_ports = match &cfg.zenoh {
        Some(e) => {
            let waker = zenoh_wake.as_ref().map(|(w, _)| std::sync::Arc::clone(w));
            let z = zenoh::ZenohPorts::open(&cfg.name, e, dy, waker)?;
            tracing::info!(listen = ?e.listen, connect = ?e.connect, "serving over zenoh too");
            Some(z)
        }
        None => None,
    };
    let idle = Duration::from_millis(10);
    tracing::info!(name = %cfg.name, dx, dy, "lsogp-service ready");
    // One pass over the ports: at most one sample or ingest row, then held and new requests,
    // then up to four points of a batch. Returns whether anything was done.
    let mut pump =
        |st: &mut State, deferred: &mut Vec<(ActiveReq, Instant, Instant, state::Wait)>| -> bool {
            let mut busy = false;
            if job.is_none() {
                fill(
                    &mut ingest_q,
                    || take(ingest_server.receive(), &mut port_errors, "ingest"),
                    |a| a.origin().value(),
                );
                if let Some(active) = pop_connected(&mut ingest_q, |a| a.is_connected(), st) {
                    job = IngestJob::start(active, st);
                    busy = true;
                }
            }
            // Port errors (a peer that died mid-operation, a connection being torn down) must not
            // stop the service: count them and go on. A waiting sample comes first (`N/samples`
            // is the path that loses data when it falls behind; an ingest's client waits for its
            // answer), but every 8th pass learns an ingest row, so an ingest is never starved.
            let mut learned_one = false;
            pass = pass.wrapping_add(1);
            let ingest_first = job.is_some() && pass % 8 == 0;
            if !ingest_first {
                if let Some(sample) = take(subscriber.receive(), &mut port_errors, "samples") {
                    st.on_sample(sample.payload());
                    learned_one = true;
                }
            }
            // While a refit's new model catches up, ingest rows wait (samples do not): each pass
            // then shrinks the backlog by one.
            if !learned_one && !st.catching_up() {
                if let Some(j) = job.as_mut() {
                    if j.step(st) {
                        if let Some(done) = job.take() {
                            // Acknowledged once its rows are durable in the journal.
                            if st.durable_through(done.mark()) {
                                done.finish(st);
                            } else {
                                acks.push(done);
                            }
                        }
                    }
                    learned_one = true;
                }
            }
            // Ingest acknowledgements waiting for the journal.
            let mut k = 0;
            while k < acks.len() {
                if st.durable_through(acks[k].mark()) {
                    acks.swap_remove(k).finish(st);
                    busy = true;
                } else if st.journal_failed() {
                    // Learned, but never durable: not acknowledged as if it were.
                    acks.swap_remove(k).fail(st);
                    busy = true;
                } else {
                    k += 1;
                }
            }
            busy |= st.poll_snapshots();
            busy |= learned_one;
            // A refit's catch-up: at most one local update of the new model per pass.
            busy |= st.poll_refit();
            // Held requests whose stream has caught up, or whose wait ran out.
            let mut i = 0;
            while i < deferred.len() {
                let now = Instant::now();
                let req = *deferred[i].0.payload();
                let mut snap = deferred[i].3;
                if !deferred[i].0.is_connected() {
                    // Its client gave up or died: nobody waits for the answer. Counted as the
                    // timed-out request it is, so every request received is counted once.
                    let _ = deferred.swap_remove(i);
                    st.counters.requests = st.counters.requests.saturating_add(1);
                    st.counters.bad_requests = st.counters.bad_requests.saturating_add(1);
                } else if !st.hold(&req, &mut snap) {
                    let (a, t0, _, _) = deferred.swap_remove(i);
                    st.reply(a, &req, t0, now - t0, false, snap.snapshot);
                    busy = true;
                } else if now >= deferred[i].2 {
                    let (a, t0, _, _) = deferred.swap_remove(i);
                    st.reply(a, &req, t0, now - t0, true, snap.snapshot);
                } else {
                    deferred[i].3 = snap;
                    i += 1;
                }
            }
            // Every query waiting now, all answered in this pass (those that arrive meanwhile
            // wait for the next), so one client's queries cannot keep another's out of a pass.
            while query_q.len() < query_q.capacity() {
                match take(server.receive(), &mut port_errors, "query") {
                    Some(active) => query_q.push(active),
                    None => break,
                }
            }
            for active in query_q.drain(..) {
                busy = true;
                let t0 = Instant::now();
                let req = *active.payload();
                let mut snap = state::Wait::default();
                if !st.hold(&req, &mut snap) {
                    st.reply(active, &req, t0, Duration::ZERO, false, snap.snapshot);
                } else {
                    deferred.push((active, t0, t0 + hold_limit(&req), snap));
                }
            }
            if batch_job.is_none() {
                fill(
                    &mut batch_q,
                    || take(batch_server.receive(), &mut port_errors, "batch"),
                    |a| a.origin().value(),
                );
                if let Some(active) = pop_connected(&mut batch_q, |a| a.is_connected(), st) {
                    batch_job = BatchJob::start(active, st, &mut batch_out);
                    busy = true;
                }
            }
            if let Some(j) = batch_job.as_mut() {
                busy = true;
                if j.step(st, &mut batch_out) {
                    if let Some(done) = batch_job.take() {
                        done.finish(st, &batch_out);
                    }
                }
            }
            #[cfg(feature = "zenoh")]
            if let Some(z) = zenoh_ports.as_mut() {
                busy |= z.pump(st);
            }
            // The journal's records go to disk in one write per pass; while an ingest request
            // is being learned and no answer waits, in one write per request (or per 64 KiB).
            if job.is_none() || !deferred.is_empty() {
                st.journal_write_out();
            }
            busy
        };
    let mut housekeeping = |st: &mut State| {
        if hup.swap(false, Ordering::Relaxed) {
            tracing::info!("SIGHUP received: ignored (no log file to re-open; the configuration is read only at start)");
        }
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
            let wake = lsogp_client::open_wake(&node, &cfg.name, access)
                .map_err(opening(&cfg.name, "wake"))?;
            let listener = wake.listener_builder().create().map_err(ipc)?;
            let waitset = WaitSetBuilder::new()
                .create::<ipc::Service>()
                .map_err(ipc)?;
            let _guard = waitset.attach_notification(&listener).map_err(ipc)?;
            // The journal's flushing thread wakes the loop when acknowledgements can go out.
            let journal_wake = match st.journal.as_mut() {
                Some(j) => {
                    let (w, rx) = wake::Waker::pair()?;
                    j.set_waker(Arc::clone(&w));
                    Some((w, rx))
                }
                None => None,
            };
            let _journal_guard = match &journal_wake {
                Some((_, rx)) => Some(waitset.attach_notification(rx).map_err(ipc)?),
                None => None,
            };
            #[cfg(feature = "zenoh")]
            let _zenoh_guard = match &zenoh_wake {
                Some((_, rx)) => Some(waitset.attach_notification(rx).map_err(ipc)?),
                None => None,
            };
            // Whether the last burst stopped with work left (then the next wait does not sleep).
            let mut more = false;
            while running() {
                // Sleep until a client notifies, or 10 ms pass (held requests' timeouts,
                // snapshots, signals).
                let r = waitset
                    .wait_and_process_once_with_timeout(
                        |_| CallbackProgression::Continue,
                        if more { Duration::ZERO } else { idle },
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
                if let Some((w, rx)) = &journal_wake {
                    w.drain(rx);
                }
                #[cfg(feature = "zenoh")]
                if let Some((w, rx)) = &zenoh_wake {
                    w.drain(rx);
                }
                // Work until idle, but look at signals and snapshots at least every 10 ms (a
                // client ingesting a log keeps the service busy for minutes).
                let burst_end = Instant::now() + Duration::from_millis(10);
                more = false;
                while pump(&mut st, &mut deferred) {
                    if Instant::now() >= burst_end {
                        more = true;
                        break;
                    }
                }
                housekeeping(&mut st);
            }
        }
    }
    if term.load(Ordering::Relaxed) {
        tracing::info!("termination requested");
    }
    for id in term_ids.into_iter().chain(hup_id) {
        signal_hook::low_level::unregister(id);
    }
    st.gap_log.flush();
    st.stop_refits();
    // The last snapshot covers every sample learned: the acknowledgements still waiting for
    // the journal are true once it is durable.
    if st.snapshot(true) {
        for a in acks.drain(..) {
            a.finish(&mut st);
        }
        st.poll_snapshots();
    }
    answer_held_at_exit(&mut st, &mut deferred);
    #[cfg(feature = "zenoh")]
    if let Some(z) = zenoh_ports.as_mut() {
        z.answer_held_at_exit(&mut st);
    }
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
