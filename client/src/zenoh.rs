//! The learner over the network (feature `zenoh`): the same wire structs as bytes on Zenoh key
//! expressions, and (with the feature) `ZenohClient`, which implements [`lsogp::Learner`] like
//! [`crate::Client`].
//!
//! Keys, for a service named `N`:
//! - `lsogp/N/samples`: [`crate::wire::Sample`]s, put reliably (Zenoh's default) with congestion control
//!   `Block`, so none is dropped (a subscriber in the service);
//! - `lsogp/N/query`: a queryable; the query's payload is a [`crate::wire::Request`], the
//!   reply a [`crate::wire::Response`] (or an error reply with a short text for bytes that are
//!   no request).
//!
//! Payloads are the `#[repr(C)]` structs of [`crate::wire`] as their bytes (little-endian: the
//! supported platforms are; checked at compile time), the protocol version in their first
//! field. Semantics are those of the iceoryx2 path: per-stream read-your-writes through
//! `(stream_id, min_learned_seq)`, the same statuses and counters, one model.
//!
//! Both sides are Zenoh peers with multicast and gossip scouting off; a client's session
//! listens on nothing unless told to (it only connects), so nothing is found or announced
//! beyond the endpoints given ([`Endpoints`]); or either is configured in full from a JSON5
//! file.
//!
//! Without the feature only the keys and [`Endpoints`] are here (so that configurations name
//! them alike); the Zenoh code is not compiled at all.

#[cfg(all(feature = "zenoh", target_endian = "big"))]
compile_error!("the Zenoh payloads are the wire structs' little-endian bytes");

#[cfg(feature = "zenoh")]
use std::time::{Duration, Instant};

#[cfg(feature = "zenoh")]
use lsogp::{Estimate, Learner, ModelSize, QueryTiming};
#[cfg(feature = "zenoh")]
use zenoh::Wait;

#[cfg(feature = "zenoh")]
use crate::client::{fill, status_of, wire_dims};
#[cfg(feature = "zenoh")]
use crate::error::ClientError;
#[cfg(feature = "zenoh")]
use crate::wire::{Kind, Request, Response, Sample, WireStats, MAX_DX, PROTOCOL_VERSION};

/// `lsogp/<name>/samples`.
pub fn samples_key(name: &str) -> String {
    format!("lsogp/{name}/samples")
}

/// `lsogp/<name>/query`.
pub fn query_key(name: &str) -> String {
    format!("lsogp/{name}/query")
}

/// How a Zenoh session is set up: endpoints to listen on and to connect to (`tcp/HOST:PORT`),
/// or a full Zenoh configuration file (JSON5), which then decides everything, scouting
/// included; endpoints given as well replace the file's.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Endpoints {
    /// `listen/endpoints`.
    pub listen: Vec<String>,
    /// `connect/endpoints`.
    pub connect: Vec<String>,
    /// A Zenoh configuration file; `listen` and `connect`, when given, replace its own.
    pub config: Option<std::path::PathBuf>,
}

impl Endpoints {
    /// Connect to one endpoint.
    pub fn connect(endpoint: &str) -> Self {
        Self {
            connect: vec![endpoint.to_string()],
            ..Self::default()
        }
    }

    /// Whether nothing is set (no endpoint, no file).
    pub fn is_empty(&self) -> bool {
        self.listen.is_empty() && self.connect.is_empty() && self.config.is_none()
    }

    /// The Zenoh configuration of a peer, scouting (multicast and gossip) off unless the file
    /// turns it on; unless `listens` (the service), a session given no `listen` endpoint
    /// listens on nothing (Zenoh's default would be every interface).
    #[cfg(feature = "zenoh")]
    pub fn to_config(&self, listens: bool) -> Result<zenoh::Config, ClientError> {
        let mut c = match &self.config {
            Some(path) => zenoh::Config::from_file(path).map_err(ClientError::Zenoh)?,
            None => {
                let mut c = zenoh::Config::default();
                insert(&mut c, "mode", "\"peer\"")?;
                insert(&mut c, "scouting/multicast/enabled", "false")?;
                insert(&mut c, "scouting/gossip/enabled", "false")?;
                if !listens {
                    insert(&mut c, "listen/endpoints", "[]")?;
                }
                c
            }
        };
        let list = |v: &[String]| {
            let quoted: Vec<String> = v.iter().map(|e| format!("{e:?}")).collect();
            format!("[{}]", quoted.join(","))
        };
        if !self.listen.is_empty() {
            insert(&mut c, "listen/endpoints", &list(&self.listen))?;
        }
        if !self.connect.is_empty() {
            insert(&mut c, "connect/endpoints", &list(&self.connect))?;
        }
        Ok(c)
    }

    /// Open a session with [`Endpoints::to_config`].
    #[cfg(feature = "zenoh")]
    pub fn open(&self, listens: bool) -> Result<zenoh::Session, ClientError> {
        zenoh::open(self.to_config(listens)?)
            .wait()
            .map_err(ClientError::Zenoh)
    }
}

#[cfg(feature = "zenoh")]
fn insert(c: &mut zenoh::Config, key: &str, json5: &str) -> Result<(), ClientError> {
    c.insert_json5(key, json5)
        .map_err(|e| ClientError::Zenoh(format!("zenoh config {key} = {json5}: {e}").into()))
}

/// The `zenoh` crate this module is built on (for callers that declare more on a session).
#[cfg(feature = "zenoh")]
pub use ::zenoh as lib;

/// A wire struct's bytes, as they go on a key.
#[cfg(feature = "zenoh")]
pub fn encode<T: bytemuck::Pod>(v: &T) -> Vec<u8> {
    bytemuck::bytes_of(v).to_vec()
}

/// A wire struct from exactly its bytes (`None` for any other length).
#[cfg(feature = "zenoh")]
pub fn decode<T: bytemuck::Pod>(bytes: &[u8]) -> Option<T> {
    (bytes.len() == std::mem::size_of::<T>()).then(|| bytemuck::pod_read_unaligned(bytes))
}

/// A learner service reached over Zenoh.
#[cfg(feature = "zenoh")]
pub struct ZenohClient {
    name: String,
    session: zenoh::Session,
    publisher: zenoh::pubsub::Publisher<'static>,
    query: zenoh::key_expr::KeyExpr<'static>,
    timeout: Duration,
    stream_id: u64,
    seq: u64,
    dims: (usize, usize),
    last: Box<Response>,
    epoch: Instant,
}

#[cfg(feature = "zenoh")]
impl std::fmt::Debug for ZenohClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ZenohClient")
            .field("name", &self.name)
            .field("stream_id", &self.stream_id)
            .field("seq", &self.seq)
            .field("dims", &self.dims)
            .finish()
    }
}

#[cfg(feature = "zenoh")]
impl ZenohClient {
    /// Open a session with `endpoints` and reach the service `name` on it, asking its stats
    /// until one answers or `timeout` passes ([`ClientError::ServiceNotFound`]); `timeout` is
    /// also the per-call timeout.
    pub fn connect(
        name: &str,
        endpoints: &Endpoints,
        timeout: Duration,
    ) -> Result<Self, ClientError> {
        let session = endpoints.open(false)?;
        let publisher = session
            .declare_publisher(samples_key(name))
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(ClientError::Zenoh)?;
        let query = zenoh::key_expr::KeyExpr::new(query_key(name)).map_err(ClientError::Zenoh)?;
        let mut c = Self {
            name: name.to_string(),
            session,
            publisher,
            query,
            timeout,
            stream_id: crate::client::random_stream_id(),
            seq: 0,
            dims: (0, 0),
            last: Box::new(Response::default()),
            epoch: Instant::now(),
        };
        let deadline = Instant::now() + timeout;
        loop {
            let started = Instant::now();
            let step = deadline
                .saturating_duration_since(started)
                .clamp(Duration::from_millis(10), Duration::from_millis(200));
            match c.call_within(Kind::Stats, &[], None, step) {
                Ok(()) => break,
                Err(ClientError::Timeout(_)) if Instant::now() < deadline => {
                    // No queryable matched yet (the link is still coming up): Zenoh ends
                    // such a query at once, so wait out the step before asking again.
                    std::thread::sleep(step.saturating_sub(started.elapsed()));
                }
                Err(ClientError::Timeout(_)) => {
                    return Err(ClientError::ServiceNotFound {
                        name: name.to_string(),
                    })
                }
                Err(e) => return Err(e),
            }
        }
        c.dims = wire_dims(&c.last.stats)?;
        Ok(c)
    }

    /// The service name.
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

    /// The last response received.
    pub fn last_response(&self) -> &Response {
        &self.last
    }

    /// Service statistics.
    pub fn stats(&mut self) -> Result<WireStats, ClientError> {
        self.call_within(Kind::Stats, &[], None, self.timeout)?;
        Ok(self.last.stats)
    }

    /// Ask the service to forget everything, once every sample this client sent is learned.
    pub fn reset(&mut self) -> Result<(), ClientError> {
        let seq = self.seq;
        self.call_within(Kind::Reset, &[], (seq > 0).then_some(seq), self.timeout)
    }

    /// Ask the service to write a snapshot, once every sample this client sent is learned.
    pub fn snapshot(&mut self) -> Result<(), ClientError> {
        let seq = self.seq;
        self.call_within(Kind::Snapshot, &[], (seq > 0).then_some(seq), self.timeout)
    }

    /// The session (for a caller that wants to declare more on it).
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// One request and its reply within `timeout`; the answer is in `self.last`.
    fn call_within(
        &mut self,
        kind: Kind,
        x: &[f64],
        after: Option<u64>,
        timeout: Duration,
    ) -> Result<(), ClientError> {
        if x.len() > MAX_DX {
            return Err(ClientError::Input(lsogp::InputError::Dimension {
                which: lsogp::Which::Input,
                expected: self.dims.0,
                got: x.len(),
            }));
        }
        let mut r = Request {
            kind: kind as u32,
            dx: x.len() as u32,
            wait_ns: timeout.as_nanos().min(u128::from(u64::MAX)) as u64,
            ..Request::default()
        };
        r.x[..x.len()].copy_from_slice(x);
        if let Some(seq) = after {
            r.stream_id = self.stream_id;
            r.min_learned_seq = seq;
        }
        let replies = self
            .session
            .get(&self.query)
            .payload(bytemuck::bytes_of(&r).to_vec())
            // The reply as soon as it comes, not buffered until the query ends.
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(timeout)
            .wait()
            .map_err(ClientError::Zenoh)?;
        // The first reply, or none within the timeout (no queryable matched: no service).
        let reply = match replies.recv_timeout(timeout) {
            Ok(Some(reply)) => reply,
            Ok(None) | Err(_) => return Err(ClientError::Timeout(timeout)),
        };
        match reply.result() {
            Ok(sample) => {
                let bytes = sample.payload().to_bytes();
                let resp: Response = decode(&bytes).ok_or_else(|| {
                    ClientError::Protocol(format!(
                        "a reply of {} bytes, not a {}-byte response",
                        bytes.len(),
                        std::mem::size_of::<Response>()
                    ))
                })?;
                if resp.version != PROTOCOL_VERSION {
                    return Err(ClientError::Protocol(format!(
                        "a reply of protocol version {}, not {PROTOCOL_VERSION}",
                        resp.version
                    )));
                }
                *self.last = resp;
            }
            Err(e) => {
                return Err(ClientError::Protocol(format!(
                    "the service replied with an error: {}",
                    String::from_utf8_lossy(&e.payload().to_bytes())
                )))
            }
        }
        status_of(&self.last, x.len(), timeout)
    }

    fn query(
        &mut self,
        kind: Kind,
        x: &[f64],
        after: Option<u64>,
        out: &mut Estimate,
    ) -> Result<(), ClientError> {
        // In the in-process learner's order: the sequence number, then the input.
        if let Some(requested) = after.filter(|&s| s > self.seq) {
            return Err(ClientError::SequenceAhead {
                requested,
                issued: self.seq,
            });
        }
        lsogp::check_input(x, self.dims.0)?;
        self.call_within(kind, x, after, self.timeout)?;
        fill(&self.last, out, kind == Kind::Jacobian);
        Ok(())
    }

    /// A `stats` call with the per-call timeout raised to at least a second.
    fn slow_stats(&mut self) -> Result<WireStats, ClientError> {
        let t = self.timeout.max(Duration::from_secs(1));
        self.call_within(Kind::Stats, &[], None, t)?;
        Ok(self.last.stats)
    }
}

#[cfg(feature = "zenoh")]
impl Learner for ZenohClient {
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
        lsogp::check_sample(x, y, dx, dy)?;
        let mut s = Sample {
            version: PROTOCOL_VERSION,
            dx: dx as u32,
            dy: dy as u32,
            stream_id: self.stream_id,
            seq: self.seq + 1,
            timestamp_ns: self.epoch.elapsed().as_nanos() as u64,
            ..Sample::default()
        };
        s.x[..dx].copy_from_slice(x);
        s.y[..dy].copy_from_slice(y);
        self.publisher
            .put(bytemuck::bytes_of(&s).to_vec())
            .wait()
            .map_err(ClientError::Zenoh)?;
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

    fn last_timing(&self) -> QueryTiming {
        QueryTiming {
            held: Duration::from_nanos(self.last.held_ns),
            learn: Duration::from_nanos(self.last.learn_ns),
        }
    }

    fn fetch_model_size(&mut self) -> Result<Option<ModelSize>, ClientError> {
        let s = self.slow_stats()?;
        Ok(Some(ModelSize {
            leaves: s.leaves as usize,
            basis_points: s.basis_points as usize,
        }))
    }

    fn surprise(&mut self) -> Result<Option<lsogp::Surprise>, ClientError> {
        let s = self.slow_stats()?;
        Ok(Some(crate::learner::surprise_of(&s)))
    }

    /// Whether the service answers a `stats` query within the per-call timeout.
    fn available(&mut self) -> bool {
        self.stats().is_ok()
    }

    /// Re-read the service's dimensions (a restarted service may run another model).
    fn resync(&mut self) -> Result<(), ClientError> {
        let s = self.stats()?;
        self.dims = wire_dims(&s)?;
        Ok(())
    }

    fn call_timeout(&self) -> Option<Duration> {
        Some(self.timeout)
    }

    fn set_call_timeout(&mut self, timeout: Duration) {
        self.timeout = timeout;
    }
}
