//! Wire types shared by the service and every client. Fixed-size `#[repr(C)]` structs written
//! in place into iceoryx2 shared memory; field by field layouts are in client/PROTOCOL.md and
//! are checked by the unit tests below (offsets and sizes).

use iceoryx2::prelude::*;

/// Protocol version carried by every message. A mismatch is answered with
/// [`Status::BadVersion`] (requests) or counted as rejected (samples); a client built for
/// another version whose payload sizes differ (version 2's `Response` was 4416 bytes, version
/// 3's 4432) cannot open the services at all (iceoryx2 compares the type details).
pub const PROTOCOL_VERSION: u32 = 5;
/// Largest input dimension on the wire.
pub const MAX_DX: usize = 32;
/// Largest output dimension on the wire.
pub const MAX_DY: usize = 8;

/// iceoryx2 service settings. The service creates the services with them; an opener's maxima
/// are lower bounds (iceoryx2 opens a service whose maxima are at least the ones asked for),
/// so clients ask for what one client needs, and booleans (safe overflow) must match.
pub mod settings {
    /// Default of `lsogp-service --max-clients`: clients that stream and query at once.
    pub const DEFAULT_MAX_CLIENTS: usize = 16;
    /// Query and ingest client slots the service keeps beyond `--max-clients` for control
    /// connections (`lsogp-service ctl`, [`crate::Client::connect_control`]), which publish
    /// nothing: with every client slot taken, `ctl` still connects.
    pub const CONTROL_CONNECTIONS: usize = 2;
    /// `N/samples`: subscribers (the service, plus monitors).
    pub const SAMPLES_MAX_SUBSCRIBERS: usize = 4;
    /// `N/samples`: subscriber buffer, samples. 4096 is 4 s of a 1 kHz stream.
    pub const SAMPLES_BUFFER: usize = 4096;
    /// `N/query`, `N/batch`, `N/ingest`: servers (the one learner).
    pub const QUERY_MAX_SERVERS: usize = 2;
    /// `N/query`, `N/batch`, `N/ingest`: requests in flight per client.
    pub const QUERY_MAX_ACTIVE_REQUESTS: usize = 4;
    /// `N/query`, `N/batch`, `N/ingest`: response buffer per pending response.
    pub const QUERY_RESPONSE_BUFFER: usize = 2;
    /// `N/wake`: listeners (the service).
    pub const WAKE_MAX_LISTENERS: usize = 2;

    /// The maxima the service creates for `max_clients` clients (`lsogp-service
    /// --max-clients`).
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub struct Capacity {
        /// Clients that stream: publishers on `N/samples`, clients on `N/batch`.
        pub max_clients: usize,
    }

    impl Default for Capacity {
        fn default() -> Self {
            Self {
                max_clients: DEFAULT_MAX_CLIENTS,
            }
        }
    }

    impl Capacity {
        /// `N/samples` publishers: one per client.
        pub fn publishers(self) -> usize {
            self.max_clients.max(1)
        }
        /// `N/batch` clients: one per client.
        pub fn batch_clients(self) -> usize {
            self.max_clients.max(1)
        }
        /// `N/query` and `N/ingest` clients: one per client, plus
        /// [`CONTROL_CONNECTIONS`].
        pub fn query_clients(self) -> usize {
            self.max_clients.max(1) + CONTROL_CONNECTIONS
        }
        /// `N/wake` notifiers: one per client or control connection, twice over (a client
        /// being replaced may hold one while its successor opens another).
        pub fn notifiers(self) -> usize {
            2 * self.query_clients()
        }
        /// Processes (iceoryx2 nodes) that may open each service: every client and control
        /// connection, the servers and the subscribers.
        pub fn nodes(self) -> usize {
            self.query_clients() + QUERY_MAX_SERVERS + SAMPLES_MAX_SUBSCRIBERS
        }
    }
}

/// Name of the sample stream service for model name `name`.
pub fn samples_service(name: &str) -> String {
    format!("{name}/samples")
}

/// Name of the wake-up event service for model name `name` (event mode).
pub fn wake_service(name: &str) -> String {
    format!("{name}/wake")
}

/// Name of the batch prediction service for model name `name`.
pub fn batch_service(name: &str) -> String {
    format!("{name}/batch")
}

/// Largest number of points in one batch request.
pub const MAX_BATCH: usize = 1024;

/// User header of both the request and the response on `N/batch` (request-response with
/// `[f64]` slice payloads). Request payload: `n × dx` inputs, row-major. Response payload:
/// `n × 2·dy`: for each point its `dy` means, then its `dy` latent variances.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("lsogp::BatchHeader")]
#[repr(C)]
#[cfg_attr(feature = "zenoh", derive(bytemuck::Pod, bytemuck::Zeroable))]
pub struct BatchHeader {
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// A [`Status`] (responses; 0 in requests).
    pub status: u32,
    /// Number of points.
    pub n: u32,
    /// Input dimension.
    pub dx: u32,
    /// Output dimension (responses).
    pub dy: u32,
    /// Reserved, 0.
    pub reserved: u32,
    /// Samples learned in total (responses).
    pub learned_total: u64,
    /// Service time, ns (responses).
    pub server_ns: u64,
}

/// Name of the acknowledged ingest service for model name `name`.
pub fn ingest_service(name: &str) -> String {
    format!("{name}/ingest")
}

/// The request's user header and the whole response on `N/ingest` (request-response, request
/// payload an `[f64]` slice of `n` rows of `dx` inputs then `dy` outputs, response payload
/// this struct). The service learns the rows in order, under the duplicate rule of
/// `N/samples` with row `i` taking seq `first_seq + i` of `stream_id` (so a request sent
/// again after a lost answer is not learned twice), and answers when every row is processed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("lsogp::IngestHeader")]
#[repr(C)]
#[cfg_attr(feature = "zenoh", derive(bytemuck::Pod, bytemuck::Zeroable))]
pub struct IngestHeader {
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// A [`Status`] (responses; 0 in requests).
    pub status: u32,
    /// Rows, at most [`MAX_BATCH`].
    pub n: u32,
    /// Input dimension.
    pub dx: u32,
    /// Output dimension.
    pub dy: u32,
    /// Reserved, 0.
    pub reserved: u32,
    /// The stream the rows belong to (non-zero: duplicates are detected; 0: none).
    pub stream_id: u64,
    /// Seq of the first row; row `i` has `first_seq + i`.
    pub first_seq: u64,
    /// Rows learned (responses).
    pub learned: u64,
    /// Rows refused by the model: non-finite or too large values (responses).
    pub rejected: u64,
    /// Rows whose seq the stream had already processed: not learned (responses).
    pub duplicates: u64,
    /// Samples learned in total after the last row (responses).
    pub learned_total: u64,
    /// Service time from receipt to answer, ns (responses).
    pub server_ns: u64,
}

/// Event id a client notifies after publishing a sample.
pub const EVENT_SAMPLE: usize = 1;
/// Event id a client notifies after sending a request (either query service).
pub const EVENT_REQUEST: usize = 2;

/// Name of the query service for model name `name`.
pub fn query_service(name: &str) -> String {
    format!("{name}/query")
}

/// One training sample, published on `N/samples`.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("lsogp::Sample")]
#[repr(C)]
#[cfg_attr(feature = "zenoh", derive(bytemuck::Pod, bytemuck::Zeroable))]
pub struct Sample {
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// Input dimension used in `x`.
    pub dx: u32,
    /// Output dimension used in `y`.
    pub dy: u32,
    /// Reserved, 0.
    pub reserved: u32,
    /// Random per client: identifies the stream for read-your-writes.
    pub stream_id: u64,
    /// Sequence number within the stream, from 1.
    pub seq: u64,
    /// Sender's monotonic clock, ns (the Rust client: since it connected; informational).
    pub timestamp_ns: u64,
    /// Input; entries past `dx` are ignored.
    pub x: [f64; MAX_DX],
    /// Observed output; entries past `dy` are ignored.
    pub y: [f64; MAX_DY],
}

impl Default for Sample {
    fn default() -> Self {
        Self {
            version: PROTOCOL_VERSION,
            dx: 0,
            dy: 0,
            reserved: 0,
            stream_id: 0,
            seq: 0,
            timestamp_ns: 0,
            x: [0.0; MAX_DX],
            y: [0.0; MAX_DY],
        }
    }
}

/// A `#[repr(u32)]` wire enum and its decoder `from_u32`, from one list of variants and
/// values (so the two cannot disagree).
macro_rules! wire_enum {
    ($(#[$meta:meta])* pub enum $name:ident { $($(#[$vmeta:meta])* $variant:ident = $value:literal,)+ }) => {
        $(#[$meta])*
        #[repr(u32)]
        #[derive(Debug, Clone, Copy, PartialEq, Eq)]
        pub enum $name {
            $($(#[$vmeta])* $variant = $value,)+
        }

        impl $name {
            /// Decode a wire value.
            pub fn from_u32(v: u32) -> Option<Self> {
                match v {
                    $($value => Some(Self::$variant),)+
                    _ => None,
                }
            }
        }
    };
}

wire_enum! {
    /// What a request asks for.
    pub enum Kind {
        /// Mean and variance per output.
        Predict = 1,
        /// Mean, variance, Jacobian of the mean, gradient of the variance.
        Jacobian = 2,
        /// Service statistics.
        Stats = 3,
        /// Write a snapshot now.
        Snapshot = 4,
        /// Forget everything learned.
        Reset = 5,
        /// Refit the hyperparameters on the service's reservoir of samples, on a helper
        /// thread (`Failed` if one is running or the reservoir holds fewer than 2 samples).
        /// `Ok` means it started; `Params` says when it is in force.
        Fit = 6,
        /// The parameters in force as JSON text (the TOML's kebab-case keys, plus
        /// `"fitted": true|false`), one page of at most [`PARAMS_PAGE`] bytes from the byte
        /// offset in `x[0]` ([`Response::text_len`] is the whole text's length).
        Params = 7,
    }
}

/// Bytes of JSON text one [`Kind::Params`] answer carries: the little-endian bytes of
/// [`Response::jacobian`] followed by those of [`Response::var_grad`].
pub const PARAMS_PAGE: usize = 2 * MAX_DX * MAX_DY * 8;

/// A query on `N/query`.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("lsogp::Request")]
#[repr(C)]
#[cfg_attr(feature = "zenoh", derive(bytemuck::Pod, bytemuck::Zeroable))]
pub struct Request {
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// A [`Kind`].
    pub kind: u32,
    /// Input dimension used in `x`.
    pub dx: u32,
    /// Reserved, 0.
    pub reserved: u32,
    /// Stream whose progress the request waits for (0: none).
    pub stream_id: u64,
    /// Answer only once `stream_id` has been processed up to this seq (0: do not wait).
    pub min_learned_seq: u64,
    /// Longest the service may hold the request waiting for `min_learned_seq`, ns.
    pub wait_ns: u64,
    /// Query input; entries past `dx` are ignored.
    pub x: [f64; MAX_DX],
}

impl Default for Request {
    fn default() -> Self {
        Self {
            version: PROTOCOL_VERSION,
            kind: 0,
            dx: 0,
            reserved: 0,
            stream_id: 0,
            min_learned_seq: 0,
            wait_ns: 0,
            x: [0.0; MAX_DX],
        }
    }
}

/// How a service waits for samples and requests (`lsogp-service --wait`; on the wire
/// [`WireStats::wait_mode`], 0 or 1). The one type for the service, the client, the
/// simulator and the benchmarks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum WaitMode {
    /// Busy-poll both ports (exponential backoff, then yielding): the lowest latency, for a
    /// dedicated core. Wire value 0.
    Spin,
    /// Sleep on an iceoryx2 WaitSet until a client notifies `N/wake` (clients do so after
    /// every sample and request when the service reports this mode): near 0 % CPU when idle,
    /// at the price of a cross-core wake-up per burst. Wire value 1.
    Event,
}

impl WaitMode {
    /// The value in [`WireStats::wait_mode`].
    pub fn to_wire(self) -> u64 {
        match self {
            WaitMode::Spin => 0,
            WaitMode::Event => 1,
        }
    }

    /// Decode [`WireStats::wait_mode`].
    pub fn from_wire(v: u64) -> Option<Self> {
        match v {
            0 => Some(WaitMode::Spin),
            1 => Some(WaitMode::Event),
            _ => None,
        }
    }

    /// The name on the command line and in summaries: `spin` or `event`.
    pub fn name(self) -> &'static str {
        match self {
            WaitMode::Spin => "spin",
            WaitMode::Event => "event",
        }
    }
}

impl std::fmt::Display for WaitMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for WaitMode {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "spin" => Ok(WaitMode::Spin),
            "event" => Ok(WaitMode::Event),
            _ => Err(format!("expected `spin` or `event`, got {s:?}")),
        }
    }
}

wire_enum! {
    /// Response status.
    pub enum Status {
        /// Answered.
        Ok = 0,
        /// `version` is not [`PROTOCOL_VERSION`].
        BadVersion = 1,
        /// Unknown `kind`.
        UnknownKind = 2,
        /// `dx` differs from the model's input dimension.
        DimensionMismatch = 3,
        /// `x` has a NaN, ±Inf or too large component.
        BadInput = 4,
        /// `min_learned_seq` was not reached within `wait_ns`.
        Timeout = 5,
        /// The operation failed in the service (e.g. no snapshot path configured).
        Failed = 6,
    }
}

impl Status {
    /// The status of a query the model answered (`Ok`) or refused ([`Status::of_predict_error`]).
    pub fn of_answer(r: Result<(), lsogp::PredictError>) -> Self {
        r.map_or_else(|e| Self::of_predict_error(&e), |()| Self::Ok)
    }

    /// The status a query the model refused is answered with: a wrong dimension is
    /// [`Status::DimensionMismatch`], a NaN, ±Inf or too large component [`Status::BadInput`],
    /// anything else [`Status::Failed`].
    pub fn of_predict_error(e: &lsogp::PredictError) -> Self {
        match e {
            lsogp::PredictError::Input(lsogp::InputError::Dimension { .. }) => {
                Self::DimensionMismatch
            }
            lsogp::PredictError::Input(_) => Self::BadInput,
            _ => Self::Failed,
        }
    }
}

/// Service counters carried by every response. Only a [`Kind::Stats`] response fills the
/// model fields (`leaves`, `basis_points`, `depth`) and the request percentiles; the others
/// leave them 0, since they cost a walk over the tree.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("lsogp::WireStats")]
#[repr(C)]
#[cfg_attr(feature = "zenoh", derive(bytemuck::Pod, bytemuck::Zeroable))]
pub struct WireStats {
    /// Samples received.
    pub received: u64,
    /// Samples learned.
    pub learned: u64,
    /// Samples rejected (bad dimensions, values or version).
    pub rejected: u64,
    /// Samples missing from a stream (gaps in `seq`).
    pub dropped: u64,
    /// Requests answered.
    pub requests: u64,
    /// Requests answered with an error status.
    pub bad_requests: u64,
    /// Leaves of the model.
    pub leaves: u64,
    /// Basis points of the model.
    pub basis_points: u64,
    /// Depth of the tree.
    pub depth: u64,
    /// Time since the service started, ns.
    pub uptime_ns: u64,
    /// Model input dimension.
    pub input_dim: u64,
    /// Model output dimension.
    pub output_dim: u64,
    /// Service-side request time (receive → answer), median over the requests so far, ns.
    pub request_p50_ns: u64,
    /// 99th percentile of the same, ns.
    pub request_p99_ns: u64,
    /// Maximum of the same, ns.
    pub request_max_ns: u64,
    /// How the service waits: 0 spin, 1 event (clients must then notify `N/wake`).
    pub wait_mode: u64,
    /// Samples of a named stream whose `seq` was not above the stream's last (repeated, out
    /// of order or 0): counted, not learned.
    pub duplicates: u64,
    /// Streams dropped from the service's table to keep it within `--max-streams` (the one
    /// that sent least recently goes first).
    pub evicted_streams: u64,
    /// The model's surprise gauge ([`lsogp::Surprise`], stats responses only): the mean
    /// squared standardised residual of the samples learned, over about the last
    /// `surprise_window` of them (1 for a calibrated model; high while the model is wrong).
    pub surprise_recent: f64,
    /// The same over about the last `surprise_reference` samples.
    pub surprise_long: f64,
    /// The same for the last sample learned.
    pub surprise_last: f64,
    /// The largest recent surprise of any leaf.
    pub surprise_worst_leaf: f64,
    /// Leaves whose recent surprise exceeds `surprise_threshold` times their long-run level
    /// now (the leaves the model is wrong in).
    pub surprised_leaves: u64,
    /// Back-to-prior steps of single leaves so far (a model-wide one counts one per leaf).
    pub forgetting_steps: u64,
    /// Model-wide back-to-prior steps so far.
    pub model_forgets: u64,
    /// The model's memory budget in basis points (`max-basis-points`; 0: unbounded).
    pub max_basis_points: u64,
    /// How many times the model made room at its budget (a cold leaf merged into its
    /// sibling or evicted; stats responses only).
    pub reclaimed: u64,
    /// Basis points given up to make room, in total (stats responses only).
    pub reclaimed_points: u64,
    /// Snapshots written (durable on disk) since the service started.
    pub snapshots: u64,
    /// The learning thread's work per snapshot (the copy-on-write copy of the model, the
    /// stream table and the reservoir; encoding and writing happen on a helper thread):
    /// median over the snapshots so far, ns (stats responses only, as the next two).
    pub snapshot_stall_p50_ns: u64,
    /// 99th percentile of the same, ns.
    pub snapshot_stall_p99_ns: u64,
    /// Maximum of the same, ns.
    pub snapshot_stall_max_ns: u64,
    /// Bytes of the sample journal's live segments (0: no journal).
    pub journal_bytes: u64,
    /// Journal records appended since the position the last durable snapshot covers.
    pub journal_records: u64,
    /// Journal flushes (`fdatasync`) so far (stats responses only).
    pub journal_fsyncs: u64,
    /// 99th percentile of the journal's flush time, ns (stats responses only).
    pub journal_fsync_p99_ns: u64,
    /// Time since the journal's last flush ended, ns (`u64::MAX`: none yet; stats responses
    /// only).
    pub journal_since_fsync_ns: u64,
}

/// The answer to a [`Request`].
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("lsogp::Response")]
#[repr(C)]
#[cfg_attr(feature = "zenoh", derive(bytemuck::Pod, bytemuck::Zeroable))]
pub struct Response {
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// A [`Status`].
    pub status: u32,
    /// The request's kind, echoed.
    pub kind: u32,
    /// Model input dimension.
    pub dx: u32,
    /// Model output dimension.
    pub dy: u32,
    /// [`Kind::Params`] answers: length in bytes of the whole JSON text; 0 otherwise.
    pub text_len: u32,
    /// Samples learned in total.
    pub learned_total: u64,
    /// Processed seq of the request's stream (0 if it named none).
    pub stream_seq: u64,
    /// Service time from receiving the request to answering it, ns.
    pub server_ns: u64,
    /// Mean per output.
    pub mean: [f64; MAX_DY],
    /// Latent variance per output.
    pub var: [f64; MAX_DY],
    /// Jacobian of the mean, `dy × dx` row-major (`jacobian[j·dx + i]`), for `Jacobian`.
    pub jacobian: [f64; MAX_DY * MAX_DX],
    /// Gradient of the variance, `dy × dx` row-major, for `Jacobian`.
    pub var_grad: [f64; MAX_DY * MAX_DX],
    /// Counters.
    pub stats: WireStats,
    /// How long the service held the request until its stream had been processed up to
    /// `min_learned_seq`, ns (0 when it was answerable on arrival).
    pub held_ns: u64,
    /// Service time spent learning the stream's sample `stream_seq` (the last one processed),
    /// ns; 0 for a request that names no stream.
    pub learn_ns: u64,
}

impl Default for Response {
    fn default() -> Self {
        Self {
            version: PROTOCOL_VERSION,
            status: Status::Ok as u32,
            kind: 0,
            dx: 0,
            dy: 0,
            text_len: 0,
            learned_total: 0,
            stream_seq: 0,
            server_ns: 0,
            mean: [0.0; MAX_DY],
            var: [0.0; MAX_DY],
            jacobian: [0.0; MAX_DY * MAX_DX],
            var_grad: [0.0; MAX_DY * MAX_DX],
            stats: WireStats::default(),
            held_ns: 0,
            learn_ns: 0,
        }
    }
}

#[cfg(test)]
mod layout {
    use super::*;
    use std::mem::{offset_of, size_of};

    #[test]
    fn layouts_match_protocol_md() {
        assert_eq!(offset_of!(Sample, stream_id), 16);
        assert_eq!(offset_of!(Sample, x), 40);
        assert_eq!(offset_of!(Sample, y), 40 + 8 * MAX_DX);
        assert_eq!(size_of::<Sample>(), 40 + 8 * (MAX_DX + MAX_DY));
        assert_eq!(offset_of!(Request, stream_id), 16);
        assert_eq!(offset_of!(Request, wait_ns), 32);
        assert_eq!(offset_of!(Request, x), 40);
        assert_eq!(size_of::<Request>(), 40 + 8 * MAX_DX);
        assert_eq!(offset_of!(Response, learned_total), 24);
        assert_eq!(offset_of!(Response, mean), 48);
        assert_eq!(offset_of!(Response, var), 48 + 8 * MAX_DY);
        assert_eq!(offset_of!(Response, jacobian), 48 + 16 * MAX_DY);
        assert_eq!(
            offset_of!(Response, var_grad),
            48 + 16 * MAX_DY + 8 * MAX_DX * MAX_DY
        );
        assert_eq!(
            offset_of!(Response, stats),
            48 + 16 * MAX_DY + 16 * MAX_DX * MAX_DY
        );
        assert_eq!(size_of::<WireStats>(), 37 * 8);
        assert_eq!(size_of::<BatchHeader>(), 40);
        assert_eq!(offset_of!(IngestHeader, stream_id), 24);
        assert_eq!(offset_of!(IngestHeader, first_seq), 32);
        assert_eq!(offset_of!(IngestHeader, learned), 40);
        assert_eq!(offset_of!(IngestHeader, server_ns), 72);
        assert_eq!(size_of::<IngestHeader>(), 80);
        assert_eq!(offset_of!(BatchHeader, learned_total), 24);
        assert_eq!(
            offset_of!(Response, held_ns),
            48 + 16 * MAX_DY + 16 * MAX_DX * MAX_DY + 37 * 8
        );
        assert_eq!(
            offset_of!(Response, learn_ns),
            48 + 16 * MAX_DY + 16 * MAX_DX * MAX_DY + 37 * 8 + 8
        );
        assert_eq!(
            size_of::<Response>(),
            48 + 16 * MAX_DY + 16 * MAX_DX * MAX_DY + 37 * 8 + 16
        );
    }
}
