//! [`ZenohClient`]: the learner service over Zenoh as an [`lsogp::Learner`], with the
//! service's statistics, reset, snapshot and batch predictions beside it (the module docs of
//! [`crate::zenoh`] have the keys and payloads).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use lsogp::{Estimate, Learner, ModelSize, QueryTiming};
use zenoh::Wait;

use super::{batch_key, decode, query_key, samples_key, Endpoints};
use crate::client::{batch_shape, batch_status, fill, status_of, unpack_batch, wire_dims};
use crate::error::ClientError;
use crate::wire::{
    BatchHeader, Kind, Request, Response, Sample, WireStats, MAX_DX, PROTOCOL_VERSION,
};

/// A learner service reached over Zenoh.
pub struct ZenohClient {
    name: String,
    session: zenoh::Session,
    publisher: zenoh::pubsub::Publisher<'static>,
    query: zenoh::key_expr::KeyExpr<'static>,
    batch: zenoh::key_expr::KeyExpr<'static>,
    timeout: Duration,
    stop: Option<Arc<AtomicBool>>,
    stream_id: u64,
    seq: u64,
    dims: (usize, usize),
    last: Box<Response>,
    epoch: Instant,
    /// Attached to every query: the service gives batches turns by it (its session's Zenoh id).
    client_id: [u8; 16],
}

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
        let batch = zenoh::key_expr::KeyExpr::new(batch_key(name)).map_err(ClientError::Zenoh)?;
        let client_id = session.zid().to_le_bytes();
        let mut c = Self {
            name: name.to_string(),
            session,
            publisher,
            query,
            batch,
            timeout,
            stop: None,
            stream_id: crate::client::random_stream_id(),
            seq: 0,
            dims: (0, 0),
            last: Box::new(Response::default()),
            epoch: Instant::now(),
            client_id,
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

    /// Report [`Learner::stop_requested`] from `flag` (for example one that SIGINT and SIGTERM
    /// set, with `signal_hook::flag::register`): unlike an iceoryx2 node, a Zenoh session
    /// installs no signal handlers, so a loop that must stop cleanly on Ctrl-C names its flag.
    pub fn stop_on(mut self, flag: Arc<AtomicBool>) -> Self {
        self.stop = Some(flag);
        self
    }

    /// Predict `n = xs.len() / d_x` points (`xs` row-major, `n ≤ 1024`) in one query on
    /// `lsogp/N/batch`: `means` and `vars` receive `n × d_y` values, row-major (as
    /// [`crate::Client::predict_batch`]).
    pub fn predict_batch(
        &mut self,
        xs: &[f64],
        means: &mut [f64],
        vars: &mut [f64],
    ) -> Result<(), ClientError> {
        let (dx, dy) = self.dims;
        let n = batch_shape(self.dims, xs, means, vars)?;
        let h = BatchHeader {
            version: PROTOCOL_VERSION,
            n: n as u32,
            dx: dx as u32,
            ..BatchHeader::default()
        };
        let bytes = self.get(&self.batch, super::encode_batch(&h, xs), self.timeout)?;
        let mut values = Vec::with_capacity(n * 2 * dy);
        let Some(h) = super::decode_batch(&bytes, &mut values) else {
            return Err(ClientError::Protocol(format!(
                "a batch reply of {} bytes, not a header and whole values",
                bytes.len()
            )));
        };
        if h.version != PROTOCOL_VERSION {
            return Err(ClientError::Protocol(format!(
                "a batch reply of protocol version {}, not {PROTOCOL_VERSION}",
                h.version
            )));
        }
        batch_status(&h)?;
        unpack_batch(&values, n, dy, means, vars)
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
        let bytes = self.get(&self.query, bytemuck::bytes_of(&r).to_vec(), timeout)?;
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
        status_of(&self.last, x.len(), timeout)
    }

    /// One query on `key` with `payload` and the bytes of its first reply within `timeout`
    /// (none: [`ClientError::Timeout`]; an error reply: [`ClientError::Protocol`] with its text).
    fn get(
        &self,
        key: &zenoh::key_expr::KeyExpr<'static>,
        payload: Vec<u8>,
        timeout: Duration,
    ) -> Result<Vec<u8>, ClientError> {
        let replies = self
            .session
            .get(key)
            .payload(payload)
            .attachment(self.client_id.to_vec())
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
            Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
            Err(e) => Err(ClientError::Protocol(format!(
                "the service replied with an error: {}",
                String::from_utf8_lossy(&e.payload().to_bytes())
            ))),
        }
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

    fn stop_requested(&self) -> bool {
        self.stop
            .as_ref()
            .is_some_and(|f| f.load(Ordering::Relaxed))
    }

    fn call_timeout(&self) -> Option<Duration> {
        Some(self.timeout)
    }

    fn set_call_timeout(&mut self, timeout: Duration) {
        self.timeout = timeout;
    }
}
