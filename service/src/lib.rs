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
//! Modules, one job each: this file has the settings, the errors and [`run`], which goes
//! through the phases; `start` restores the state a service starts from; `pump` is one pass
//! over the ports and the queues it keeps; `serve` the loop around it (signals, the periodic
//! snapshot, spinning or waiting on events); `state` holds the
//! model, the stream table and the counters and answers requests; `batch` and `ingest` the
//! interleaved batch and ingest jobs; [`refit`] the hyperparameters fitted while serving
//! (`--fit-after`, `ctl fit`: a reservoir, a helper thread, the swap); `snapshot` the snapshot file (written atomically,
//! framed through serde under a CRC-32, [`SnapshotError`] when refused); [`dataset`] the
//! samples CSV format `ctl learn --data` and `lsogp-bench replay` read; `zenoh` (feature
//! `zenoh`) the same ports over Zenoh, polled in the same pass. Errors keep their
//! sources ([`ServiceError`]: iceoryx2's, the client library's, the snapshot's).

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

mod batch;
pub mod dataset;
pub(crate) mod fair;
mod ingest;
pub mod journal;
mod memory;
mod pump;
pub mod refit;
mod restore;
mod serve;
mod snapshot;
mod start;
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

use iceoryx2::prelude::*;
use lsogp::ValidParams;
use lsogp_client::wire::{settings::Capacity, MAX_DX, MAX_DY};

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
    /// [`lsogp_client::wire::settings::CONTROL_CONNECTIONS`] slots beyond them.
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

/// How the service waits for samples and requests (the wire's [`lsogp_client::wire::WaitMode`]).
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
///
/// In phases: the settings checked, the ports opened (or created), the state restored
/// (`start`), then the loop (`serve`) around one pass over the ports (`pump`), and at the
/// end the final snapshot and the answers still owed.
pub fn run(cfg: &Config, stop: &AtomicBool) -> Result<(), ServiceError> {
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
    let signals = serve::Signals::register(&node);
    // The protocol's service settings are defined once, in the client crate.
    let access = lsogp_client::Access::OpenOrCreate(cfg.capacity);
    let mut pump = pump::Pump::open(&node, &cfg.name, access, dy)?;
    let mut st = start::state(cfg, dx, dy)?;
    #[cfg(feature = "zenoh")]
    if let Some(e) = &cfg.zenoh {
        pump.open_zenoh(&cfg.name, e, dy, cfg.wait == Wait::Event)?;
    }
    tracing::info!(name = %cfg.name, dx, dy, "lsogp-service ready");
    serve::serve(cfg, &node, access, (&mut pump, &mut st), &signals, stop)?;
    if signals.terminated() {
        tracing::info!("termination requested");
    }
    drop(signals);
    st.gap_log.flush();
    st.stop_refits();
    // The last snapshot covers every sample learned: the acknowledgements still waiting for
    // the journal are true once it is durable.
    let durable = st.snapshot(true);
    pump.finish(&mut st, durable);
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
