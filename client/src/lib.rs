//! # lsogp-client — talk to an `lsogp-service` over iceoryx2 shared memory
//!
//! The wire protocol ([`wire`], documented in client/PROTOCOL.md) and [`Client`], which
//! implements [`lsogp::Learner`] so a control loop written for the in-process model runs
//! unchanged against a learner service in another process.
//!
//! - `learn` publishes a [`wire::Sample`] on `N/samples` (loaned in shared memory, written in
//!   place) and returns its sequence number;
//! - `predict` / `jacobian` send a [`wire::Request`] on `N/query`, optionally naming the
//!   stream and a `min_learned_seq`, and poll for the [`wire::Response`] until the call's
//!   timeout. iceoryx2 does not tell a client that its server died, so the timeout is what
//!   turns a dead service into [`ClientError::Timeout`] instead of a hang.
//!
//! ```no_run
//! use lsogp::{Estimate, Learner};
//! use lsogp_client::Client;
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let mut c = Client::connect("lsogp", std::time::Duration::from_secs(1))?;
//! let seq = c.learn(&[0.1, 0.2, 0.0, -0.1], &[0.05, 0.0, 0.01])?;
//! let mut est = Estimate::new(4, 3);
//! c.jacobian(&[0.1, 0.2, 0.0, -0.1], Some(seq), &mut est)?;
//! # Ok(()) }
//! ```

mod ingest;
mod services;
pub mod wire;

pub use ingest::{IngestReport, INGEST_ATTEMPTS};
use services::ipc;
pub use services::{
    cleanup_dead_nodes, open_batch, open_ingest, open_query, open_samples, open_wake,
    quiet_iceoryx2_logs, service_exists, Access, BatchFactory, IngestFactory, QueryFactory,
    SamplesFactory, WakeFactory,
};

/// The repository README's examples, compiled and run as doc tests here (they use this crate
/// and the core; the core itself has no IPC dependency, not even to test its README).
#[cfg(doctest)]
#[doc = include_str!("../../README.md")]
pub struct ReadmeDoctests;

use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use lsogp::{Estimate, Learner};
use wire::{
    BatchHeader, IngestHeader, Kind, Request, Response, Sample, Status, WireStats, MAX_BATCH,
    MAX_DX, MAX_DY, PROTOCOL_VERSION,
};

/// Why a client call failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ClientError {
    /// No service of that name appeared within the timeout.
    #[error("no lsogp service named {name:?} (is lsogp-service running with --name {name}?)")]
    ServiceNotFound {
        /// The model name.
        name: String,
    },
    /// No answer within the call's timeout (the service is gone, restarting or overloaded).
    #[error("no answer from the service within {0:?}")]
    Timeout(Duration),
    /// The input or output has the wrong length for the running model.
    #[error("{what} has {got} components, the running model expects {expected}")]
    DimensionMismatch {
        /// `x` or `y`.
        what: &'static str,
        /// The model's dimension.
        expected: usize,
        /// The given length.
        got: usize,
    },
    /// The service refused the request.
    #[error("the service refused the request: {reason:?}")]
    Rejected {
        /// The status it answered with.
        reason: Status,
    },
    /// An iceoryx2 operation failed.
    #[error("iceoryx2: {0}")]
    Ipc(String),
    /// SIGINT or SIGTERM arrived while [`Client::connect`] was waiting for the service.
    #[error("interrupted while waiting for the service")]
    Interrupted,
    /// The service is at one of its capacity limits (`lsogp-service --max-clients`): close
    /// another client or start the service with a higher limit. A control connection
    /// ([`Client::connect_control`], used by `lsogp-service ctl`) has slots of its own.
    #[error(
        "the service accepts at most {max} {what}, and all are taken (close a client, or \
         start lsogp-service with a higher --max-clients)"
    )]
    CapacityExceeded {
        /// Which limit: `publishers on N/samples`, `clients on N/query`, ….
        what: &'static str,
        /// The limit (0 when the service could not be asked).
        max: usize,
    },
    /// [`Client::learn_batch`] stopped before every request was acknowledged: `report`
    /// covers the requests acknowledged before (`report.rows` rows, from the first), `cause`
    /// is why the next one failed ([`ClientError::Timeout`] after [`INGEST_ATTEMPTS`]
    /// attempts, an IPC error, a refusal). The failed request's seqs are not spent: call
    /// `learn_batch` again on the same client with the rows from `report.rows` on, and
    /// whatever of them the service did learn is not learned twice. (The next call reuses
    /// those seqs whatever rows it carries: rows other than the failed ones may then be
    /// taken for duplicates of rows the service learned unacknowledged.)
    #[error("learn_batch: {cause}; the first {} rows were acknowledged", report.rows)]
    IngestIncomplete {
        /// What the acknowledged requests did.
        report: IngestReport,
        /// Why the next request failed.
        cause: Box<ClientError>,
    },
    /// A control connection ([`Client::connect_control`]) publishes no samples and makes no
    /// batch predictions; it learns through [`Client::learn_batch`] only.
    #[error("{0} is not available on a control connection (use Client::connect)")]
    ControlConnection(&'static str),
}

type Pub = iceoryx2::port::publisher::Publisher<ipc::Service, Sample, ()>;
type Notifier = iceoryx2::port::notifier::Notifier<ipc::Service>;
type BatchClient =
    iceoryx2::port::client::Client<ipc::Service, [f64], BatchHeader, [f64], BatchHeader>;
type ReqClient = iceoryx2::port::client::Client<ipc::Service, Request, (), Response, ()>;
type IngestClient =
    iceoryx2::port::client::Client<ipc::Service, [f64], IngestHeader, IngestHeader, ()>;

/// A connection to one learner service. Not `Send` (iceoryx2 ports are not).
pub struct Client {
    name: String,
    timeout: Duration,
    _node: Node<ipc::Service>,
    /// `None` on a control connection.
    publisher: Option<Pub>,
    client: ReqClient,
    stream_id: u64,
    seq: u64,
    /// The stream of [`Client::learn_batch`]'s rows, apart from the published samples' (an
    /// acknowledged row must not overtake a published sample still queued, which the
    /// duplicate rule would then drop).
    ingest_stream_id: u64,
    /// The last seq of the ingest stream handed out.
    ingest_seq: u64,
    dims: (usize, usize),
    last: Response,
    /// Set when the service waits on events: every sample and request is followed by a
    /// notification on `N/wake`.
    wake: Option<Notifier>,
    /// `None` on a control connection.
    batch: Option<BatchClient>,
    /// Created at the first [`Client::learn_batch`].
    ingest: Option<IngestClient>,
    /// Origin of the samples' monotonic timestamps.
    epoch: Instant,
    /// The two services, kept to see whether the learner's ports are present.
    samples: SamplesFactory,
    query: QueryFactory,
}

impl std::fmt::Debug for Client {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Client")
            .field("name", &self.name)
            .field("stream_id", &self.stream_id)
            .field("seq", &self.seq)
            .field("dims", &self.dims)
            .finish()
    }
}

/// splitmix64's output function, never 0.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    (z ^ (z >> 31)).max(1)
}

fn random_stream_id() -> u64 {
    // Process id, time and an address mixed through splitmix64: unique enough per client.
    let t = Instant::now();
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    mix(nanos ^ (u64::from(std::process::id()) << 32) ^ (&t as *const _ as u64))
}

/// Poll `receive` until it yields a value, or `Ok(None)` once `deadline` has passed; spins
/// briefly, then yields the core between polls.
fn poll_until<T>(
    deadline: Instant,
    mut receive: impl FnMut() -> Result<Option<T>, ClientError>,
) -> Result<Option<T>, ClientError> {
    let backoff = crossbeam_utils::Backoff::new();
    loop {
        if let Some(v) = receive()? {
            return Ok(Some(v));
        }
        if Instant::now() >= deadline {
            return Ok(None);
        }
        if backoff.is_completed() {
            std::thread::yield_now();
        } else {
            backoff.snooze();
        }
    }
}

/// The error of creating a port: a full service is [`ClientError::CapacityExceeded`].
fn port_error<E: std::fmt::Debug>(e: E, full: bool, what: &'static str, max: usize) -> ClientError {
    if full {
        ClientError::CapacityExceeded { what, max }
    } else {
        ipc(e)
    }
}

impl Client {
    /// Connect to the service `name`, waiting up to `timeout` for it to appear; `timeout` is
    /// also the default per-call timeout. Takes one of the service's `--max-clients` slots
    /// (a publisher on `N/samples` and a client on `N/query` and `N/batch`); with every slot
    /// taken it fails at once with [`ClientError::CapacityExceeded`].
    pub fn connect(name: &str, timeout: Duration) -> Result<Self, ClientError> {
        Self::open(name, timeout, false)
    }

    /// Connect without publishing: a client on `N/query` from the slots the service keeps
    /// for control connections ([`wire::settings::CONTROL_CONNECTIONS`], beyond
    /// `--max-clients`), so an operator's `lsogp-service ctl` works while every client slot
    /// is taken. It predicts, answers stats, snapshot and reset, and learns through
    /// [`Client::learn_batch`]; [`Learner::learn`] and [`Client::predict_batch`] fail with
    /// [`ClientError::ControlConnection`].
    pub fn connect_control(name: &str, timeout: Duration) -> Result<Self, ClientError> {
        Self::open(name, timeout, true)
    }

    fn open(name: &str, timeout: Duration, control: bool) -> Result<Self, ClientError> {
        let node = NodeBuilder::new().create::<ipc::Service>().map_err(ipc)?;
        let deadline = Instant::now() + timeout;
        let (samples, query, batch) = loop {
            let opened = (
                open_samples(&node, name, Access::Open),
                open_query(&node, name, Access::Open),
                if control {
                    Ok(None)
                } else {
                    open_batch(&node, name, Access::Open).map(Some)
                },
            );
            match opened {
                (Ok(s), Ok(q), Ok(b)) => break (s, q, b),
                (Err(e @ ClientError::CapacityExceeded { .. }), _, _)
                | (_, Err(e @ ClientError::CapacityExceeded { .. }), _)
                | (_, _, Err(e @ ClientError::CapacityExceeded { .. })) => return Err(e),
                _ if Instant::now() >= deadline => {
                    return Err(ClientError::ServiceNotFound {
                        name: name.to_string(),
                    })
                }
                // The node installed iceoryx2's SIGINT/SIGTERM handlers: honour them here.
                _ => {
                    if matches!(
                        node.wait(Duration::from_millis(5)),
                        Err(iceoryx2::node::NodeWaitFailure::TerminationRequest)
                    ) {
                        return Err(ClientError::Interrupted);
                    }
                }
            }
        };
        // The publisher first: it is what `--max-clients` counts, so a client past the limit
        // fails here without taking one of the control connections' query slots.
        let (publisher, batch) = match batch {
            None => (None, None),
            Some(batch) => {
                use iceoryx2::port::publisher::PublisherCreateError as P;
                use iceoryx2::service::port_factory::client::ClientCreateError as C;
                let max = samples.static_config().max_publishers();
                let publisher = samples.publisher_builder().create().map_err(|e| {
                    let full = matches!(e, P::ExceedsMaxSupportedPublishers);
                    port_error(e, full, "publishers on N/samples", max)
                })?;
                let max = batch.static_config().max_clients();
                let batch = batch
                    .client_builder()
                    .initial_max_slice_len(MAX_BATCH * MAX_DX)
                    .create()
                    .map_err(|e| {
                        let full = matches!(e, C::ExceedsMaxSupportedClients);
                        port_error(e, full, "clients on N/batch", max)
                    })?;
                (Some(publisher), Some(batch))
            }
        };
        let client = {
            use iceoryx2::service::port_factory::client::ClientCreateError as C;
            let max = query.static_config().max_clients();
            query.client_builder().create().map_err(|e| {
                let full = matches!(e, C::ExceedsMaxSupportedClients);
                port_error(e, full, "clients on N/query", max)
            })?
        };
        // A request sent before the server port exists reaches no one, and a sample published
        // before the subscriber exists is lost: wait until the service's ports are up.
        while query.dynamic_config().number_of_servers() == 0
            || samples.dynamic_config().number_of_subscribers() == 0
        {
            if Instant::now() >= deadline {
                return Err(ClientError::ServiceNotFound {
                    name: name.to_string(),
                });
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        let stream_id = random_stream_id();
        let mut c = Self {
            samples,
            query,
            name: name.to_string(),
            timeout,
            _node: node,
            publisher,
            client,
            stream_id,
            seq: 0,
            ingest_stream_id: mix(stream_id ^ 0x696e_6765_7374),
            ingest_seq: 0,
            dims: (0, 0),
            last: Response::default(),
            wake: None,
            batch,
            ingest: None,
            epoch: Instant::now(),
        };
        // An event-mode service wakes at least every 10 ms, so this first call is answered
        // even before the client knows it must notify.
        let s = c.stats()?;
        c.dims = (s.input_dim as usize, s.output_dim as usize);
        if s.wait_mode == 1 {
            c.wake = Some(c.notifier()?);
        }
        Ok(c)
    }

    /// A notifier on `N/wake`.
    fn notifier(&self) -> Result<Notifier, ClientError> {
        use iceoryx2::port::notifier::NotifierCreateError as N;
        let wake = open_wake(&self._node, &self.name, Access::Open)?;
        let max = wake.static_config().max_notifiers();
        wake.notifier_builder().create().map_err(|e| {
            let full = matches!(e, N::ExceedsMaxSupportedNotifiers);
            port_error(e, full, "notifiers on N/wake", max)
        })
    }

    /// The model name this client talks to.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// `(input_dim, output_dim)` of the running model.
    pub fn dims(&self) -> (usize, usize) {
        self.dims
    }

    /// This client's stream id.
    pub fn stream_id(&self) -> u64 {
        self.stream_id
    }

    /// The last response received (status, counters, server time).
    pub fn last_response(&self) -> &Response {
        &self.last
    }

    /// Whether a learner is attached: a subscriber on `N/samples` and a server on `N/query`.
    /// A service that was killed (`kill -9`) stays attached until its dead node's resources
    /// are removed, by [`cleanup_dead_nodes`] or by the next service's start; a restarted
    /// service attaches to this client's existing ports, so calls succeed again without
    /// reconnecting.
    pub fn service_available(&self) -> bool {
        self.query.dynamic_config().number_of_servers() > 0
            && self.samples.dynamic_config().number_of_subscribers() > 0
    }

    /// Whether this process received SIGINT or SIGTERM. Creating an iceoryx2 node (as
    /// [`Client::connect`] does) installs iceoryx2's termination handlers, so Ctrl-C no longer
    /// ends the process by itself: a long-running loop polls this and returns.
    pub fn termination_requested(&self) -> bool {
        matches!(
            self._node.wait(Duration::ZERO),
            Err(iceoryx2::node::NodeWaitFailure::TerminationRequest)
        )
    }

    /// The part of a query's round trip `rtt` spent waiting for this client's sample to be
    /// learned, from the last response (PROTOCOL.md: `min(max(held_ns, learn_ns), rtt)`).
    pub fn wait_for_learned(&self, rtt: Duration) -> Duration {
        Duration::from_nanos(self.last.held_ns.max(self.last.learn_ns)).min(rtt)
    }

    /// Set the per-call timeout.
    pub fn set_timeout(&mut self, timeout: Duration) {
        self.timeout = timeout;
    }

    /// Service statistics.
    pub fn stats(&mut self) -> Result<WireStats, ClientError> {
        self.call(Kind::Stats, &[], None)?;
        Ok(self.last.stats)
    }

    /// Ask the service to write a snapshot now, once every sample this client sent has been
    /// processed (the file is written from a copy on a service thread shortly after).
    pub fn snapshot(&mut self) -> Result<(), ClientError> {
        let seq = self.seq;
        self.call(Kind::Snapshot, &[], (seq > 0).then_some(seq))
            .map(|_| ())
    }

    /// Ask the service to forget everything learned, once every sample this client sent has
    /// been processed (so none of them lands in the fresh model).
    pub fn reset(&mut self) -> Result<(), ClientError> {
        let seq = self.seq;
        self.call(Kind::Reset, &[], (seq > 0).then_some(seq))
            .map(|_| ())
    }

    /// Re-read the service's dimensions and wait mode (after a restart, the new service may
    /// wait differently): creates or drops the `N/wake` notifier to match.
    pub fn resync(&mut self) -> Result<(), ClientError> {
        let s = self.stats()?;
        self.dims = (s.input_dim as usize, s.output_dim as usize);
        if s.wait_mode == 1 && self.wake.is_none() {
            self.wake = Some(self.notifier()?);
        } else if s.wait_mode != 1 {
            self.wake = None;
        }
        Ok(())
    }

    /// The per-call timeout.
    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    fn call(
        &mut self,
        kind: Kind,
        x: &[f64],
        after: Option<u64>,
    ) -> Result<&Response, ClientError> {
        if x.len() > MAX_DX {
            return Err(ClientError::DimensionMismatch {
                what: "x",
                expected: self.dims.0,
                got: x.len(),
            });
        }
        let start = Instant::now();
        // Loaned in shared memory (default-initialised) and filled in place.
        let mut req = self.client.loan().map_err(ipc)?;
        let r = req.payload_mut();
        r.kind = kind as u32;
        r.dx = x.len() as u32;
        r.wait_ns = self.timeout.as_nanos().min(u128::from(u64::MAX)) as u64;
        r.x[..x.len()].copy_from_slice(x);
        if let Some(seq) = after {
            r.stream_id = self.stream_id;
            r.min_learned_seq = seq;
        }
        let pending = req.send().map_err(ipc)?;
        self.notify(wire::EVENT_REQUEST);
        match poll_until(start + self.timeout, || pending.receive().map_err(ipc))? {
            Some(resp) => self.last = *resp.payload(),
            None => return Err(ClientError::Timeout(self.timeout)),
        }
        match Status::from_u32(self.last.status) {
            Some(Status::Ok) => Ok(&self.last),
            Some(Status::DimensionMismatch) => Err(ClientError::DimensionMismatch {
                what: "x",
                expected: self.last.dx as usize,
                got: x.len(),
            }),
            Some(Status::Timeout) => Err(ClientError::Timeout(self.timeout)),
            Some(reason) => Err(ClientError::Rejected { reason }),
            None => Err(ClientError::Rejected {
                reason: Status::Failed,
            }),
        }
    }

    /// Predict `n = xs.len() / d_x` points (`xs` row-major, `n ≤ 1024`) in one request on
    /// `N/batch`: `means` and `vars` receive `n × d_y` values, row-major.
    pub fn predict_batch(
        &mut self,
        xs: &[f64],
        means: &mut [f64],
        vars: &mut [f64],
    ) -> Result<(), ClientError> {
        let (dx, dy) = self.dims;
        if dx == 0 || xs.len() % dx != 0 || xs.len() / dx > MAX_BATCH {
            return Err(ClientError::DimensionMismatch {
                what: "xs",
                expected: dx,
                got: xs.len(),
            });
        }
        let n = xs.len() / dx;
        if means.len() != n * dy || vars.len() != n * dy {
            return Err(ClientError::DimensionMismatch {
                what: "means/vars",
                expected: n * dy,
                got: means.len().min(vars.len()),
            });
        }
        let Some(batch) = &self.batch else {
            return Err(ClientError::ControlConnection("predict_batch"));
        };
        let start = Instant::now();
        let mut req = batch.loan_slice_uninit(xs.len()).map_err(ipc)?;
        *req.user_header_mut() = BatchHeader {
            version: PROTOCOL_VERSION,
            n: n as u32,
            dx: dx as u32,
            ..BatchHeader::default()
        };
        let pending = req.write_from_slice(xs).send().map_err(ipc)?;
        self.notify(wire::EVENT_REQUEST);
        let Some(resp) = poll_until(start + self.timeout, || pending.receive().map_err(ipc))?
        else {
            return Err(ClientError::Timeout(self.timeout));
        };
        let h = *resp.user_header();
        match Status::from_u32(h.status) {
            Some(Status::Ok) => {}
            Some(reason) => return Err(ClientError::Rejected { reason }),
            None => {
                return Err(ClientError::Rejected {
                    reason: Status::Failed,
                })
            }
        }
        let p = resp.payload();
        if p.len() != n * 2 * dy {
            return Err(ClientError::Ipc(format!(
                "batch response has {} values, expected {}",
                p.len(),
                n * 2 * dy
            )));
        }
        for i in 0..n {
            means[i * dy..(i + 1) * dy].copy_from_slice(&p[i * 2 * dy..i * 2 * dy + dy]);
            vars[i * dy..(i + 1) * dy].copy_from_slice(&p[i * 2 * dy + dy..(i + 1) * 2 * dy]);
        }
        Ok(())
    }

    fn notify(&self, id: usize) {
        if let Some(n) = &self.wake {
            // A failed wake-up only delays the answer to the service's next 10 ms tick.
            let _ = n.notify_with_custom_event_id(EventId::new(id));
        }
    }

    fn fill(&self, out: &mut Estimate, grads: bool) {
        let (dx, dy) = (self.last.dx as usize, self.last.dy as usize);
        let r = &self.last;
        for j in 0..dy.min(out.mean.len()) {
            out.mean[j] = r.mean[j];
            out.var[j] = r.var[j];
        }
        if grads {
            let n = (dx * dy).min(out.jacobian.len());
            out.jacobian[..n].copy_from_slice(&r.jacobian[..n]);
            out.var_grad[..n].copy_from_slice(&r.var_grad[..n]);
        }
    }

    fn query(
        &mut self,
        kind: Kind,
        x: &[f64],
        after: Option<u64>,
        out: &mut Estimate,
    ) -> Result<(), ClientError> {
        if x.len() != self.dims.0 {
            return Err(ClientError::DimensionMismatch {
                what: "x",
                expected: self.dims.0,
                got: x.len(),
            });
        }
        self.call(kind, x, after)?;
        self.fill(out, kind == Kind::Jacobian);
        Ok(())
    }
}

impl Learner for Client {
    type LearnError = ClientError;
    type QueryError = ClientError;

    fn input_dim(&self) -> usize {
        self.dims.0
    }

    fn output_dim(&self) -> usize {
        self.dims.1
    }

    fn learn(&mut self, x: &[f64], y: &[f64]) -> Result<u64, ClientError> {
        let (dx, dy) = self.dims;
        if x.len() != dx {
            return Err(ClientError::DimensionMismatch {
                what: "x",
                expected: dx,
                got: x.len(),
            });
        }
        if y.len() != dy || dy > MAX_DY {
            return Err(ClientError::DimensionMismatch {
                what: "y",
                expected: dy,
                got: y.len(),
            });
        }
        let Some(publisher) = &self.publisher else {
            return Err(ClientError::ControlConnection("learn"));
        };
        // Loaned in shared memory (default-initialised) and filled in place.
        let mut sample = publisher.loan().map_err(ipc)?;
        let s = sample.payload_mut();
        s.version = PROTOCOL_VERSION;
        s.dx = dx as u32;
        s.dy = dy as u32;
        s.stream_id = self.stream_id;
        s.seq = self.seq + 1;
        s.timestamp_ns = self.epoch.elapsed().as_nanos() as u64;
        s.x[..dx].copy_from_slice(x);
        s.y[..dy].copy_from_slice(y);
        sample.send().map_err(ipc)?;
        self.notify(wire::EVENT_SAMPLE);
        self.seq += 1;
        Ok(self.seq)
    }

    fn predict(
        &mut self,
        x: &[f64],
        min_learned_seq: Option<u64>,
        out: &mut Estimate,
    ) -> Result<(), ClientError> {
        self.query(Kind::Predict, x, min_learned_seq, out)
    }

    fn jacobian(
        &mut self,
        x: &[f64],
        min_learned_seq: Option<u64>,
        out: &mut Estimate,
    ) -> Result<(), ClientError> {
        self.query(Kind::Jacobian, x, min_learned_seq, out)
    }
}
