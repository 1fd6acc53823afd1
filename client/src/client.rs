//! [`Client`]: a connection to one learner service, its request/response calls and batch
//! predictions.

use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use lsogp::Estimate;

use crate::error::{ipc, port_error, ClientError};
use crate::services::{
    open_batch, open_query, open_samples, open_wake, Access, QueryFactory, SamplesFactory,
};
use crate::wire::{
    self, BatchHeader, IngestHeader, Kind, Request, Response, Sample, Status, WaitMode, WireStats,
    MAX_BATCH, MAX_DX, MAX_DY, PARAMS_PAGE, PROTOCOL_VERSION,
};

pub(crate) type Pub = iceoryx2::port::publisher::Publisher<ipc::Service, Sample, ()>;
pub(crate) type Notifier = iceoryx2::port::notifier::Notifier<ipc::Service>;
pub(crate) type BatchClient =
    iceoryx2::port::client::Client<ipc::Service, [f64], BatchHeader, [f64], BatchHeader>;
pub(crate) type ReqClient = iceoryx2::port::client::Client<ipc::Service, Request, (), Response, ()>;
pub(crate) type IngestClient =
    iceoryx2::port::client::Client<ipc::Service, [f64], IngestHeader, IngestHeader, ()>;

/// A connection to one learner service. Not `Send` (iceoryx2 ports are not).
pub struct Client {
    pub(crate) name: String,
    pub(crate) timeout: Duration,
    pub(crate) _node: Node<ipc::Service>,
    /// `None` on a control connection.
    pub(crate) publisher: Option<Pub>,
    pub(crate) client: ReqClient,
    pub(crate) stream_id: u64,
    pub(crate) seq: u64,
    /// The stream of [`Client::learn_batch`]'s rows, apart from the published samples' (an
    /// acknowledged row must not overtake a published sample still queued, which the
    /// duplicate rule would then drop).
    pub(crate) ingest_stream_id: u64,
    /// The last seq of the ingest stream handed out.
    pub(crate) ingest_seq: u64,
    pub(crate) dims: (usize, usize),
    pub(crate) last: Response,
    /// Set when the service waits on events: every sample and request is followed by a
    /// notification on `N/wake`.
    pub(crate) wake: Option<Notifier>,
    /// `None` on a control connection.
    pub(crate) batch: Option<BatchClient>,
    /// Created at the first [`Client::learn_batch`].
    pub(crate) ingest: Option<IngestClient>,
    /// Origin of the samples' monotonic timestamps.
    pub(crate) epoch: Instant,
    /// The two services, kept to see whether the learner's ports are present.
    pub(crate) samples: SamplesFactory,
    pub(crate) query: QueryFactory,
    /// When a call last got an answer, whether a call timed out since, and when dead nodes
    /// were last removed ([`lsogp::Learner::available`]).
    pub(crate) last_answer: Instant,
    pub(crate) timed_out: bool,
    pub(crate) last_cleanup: Option<Instant>,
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
pub(crate) fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    (z ^ (z >> 31)).max(1)
}

pub(crate) fn random_stream_id() -> u64 {
    // Process id, time and an address mixed through splitmix64: unique enough per client.
    let t = Instant::now();
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    mix(nanos ^ (u64::from(std::process::id()) << 32) ^ (&t as *const _ as u64))
}

/// The model's dimensions from a `stats` answer, refused beyond the wire's limits (a sample
/// or request could not carry them).
pub(crate) fn wire_dims(s: &WireStats) -> Result<(usize, usize), ClientError> {
    let (dx, dy) = (s.input_dim as usize, s.output_dim as usize);
    if dx > MAX_DX || dy > MAX_DY {
        return Err(ClientError::Protocol(format!(
            "the service reports a model with d_x = {dx}, d_y = {dy}, beyond the wire's \
             {MAX_DX} and {MAX_DY}"
        )));
    }
    Ok((dx, dy))
}

/// Poll `receive` until it yields a value, or `Ok(None)` once `deadline` has passed; spins
/// briefly, then yields the core between polls.
pub(crate) fn poll_until<T>(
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
    /// [`Client::learn_batch`]; [`lsogp::Learner::learn`] and [`Client::predict_batch`] fail with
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
            last_answer: Instant::now(),
            timed_out: false,
            last_cleanup: None,
        };
        // An event-mode service wakes at least every 10 ms, so this first call is answered
        // even before the client knows it must notify.
        let s = c.stats()?;
        c.dims = wire_dims(&s)?;
        if WaitMode::from_wire(s.wait_mode) == Some(WaitMode::Event) {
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
    /// are removed, by [`crate::cleanup_dead_nodes`] or by the next service's start; a restarted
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
        lsogp::Learner::last_timing(self).wait_within(rtt)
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
    /// processed (and, with the service's journal, is durable there). `Ok` means the file is
    /// durable: written, fsynced and renamed; a write that fails is
    /// [`ClientError::Rejected`] with [`Status::Failed`]. The call's timeout must cover the
    /// write (a model of hundreds of MB takes seconds).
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

    /// Ask the service to refit its hyperparameters on its reservoir of samples, once every
    /// sample this client sent has been processed. `Ok` means the fit started on the
    /// service's helper thread; [`Client::params_json`] says when the fitted parameters are
    /// in force (`"fitted": true`). A refit already running, or a reservoir of fewer than 2
    /// samples, is [`ClientError::Rejected`] with [`Status::Failed`] (the service logs why).
    pub fn fit(&mut self) -> Result<(), ClientError> {
        let seq = self.seq;
        self.call(Kind::Fit, &[], (seq > 0).then_some(seq))
            .map(|_| ())
    }

    /// The parameters in force as JSON text: every key of the learner's TOML (kebab-case,
    /// as `lsogp::Params` serialises), plus `"fitted": true|false`. Read page by page
    /// ([`crate::wire::PARAMS_PAGE`] bytes each; a text that changes length between pages, a
    /// swap, is read again; a fit never turns a one-page text into a longer one of the same
    /// length, since fitted precisions are diagonal); parse it with `serde_json` into
    /// `lsogp::Params` (the extra key is ignored) if you need the values.
    pub fn params_json(&mut self) -> Result<String, ClientError> {
        let mut text: Vec<u8> = Vec::new();
        // The length of the text being read: a swap between two pages changes it, and the
        // read starts again (a few times at most).
        let (mut total_seen, mut restarts) = (None, 0);
        loop {
            let offset = text.len();
            let r = self.call(Kind::Params, &[offset as f64], None)?;
            let total = r.text_len as usize;
            if total_seen.is_some_and(|t| t != total) {
                if restarts == 3 {
                    return Err(ClientError::Protocol(
                        "the parameters changed while they were read, three times".into(),
                    ));
                }
                (text, total_seen, restarts) = (Vec::new(), None, restarts + 1);
                continue;
            }
            total_seen = Some(total);
            let page = (total.saturating_sub(offset)).min(PARAMS_PAGE);
            let bytes = r
                .jacobian
                .iter()
                .chain(r.var_grad.iter())
                .flat_map(|w| w.to_le_bytes());
            text.extend(bytes.take(page));
            if text.len() >= total || page == 0 {
                break;
            }
        }
        String::from_utf8(text)
            .map_err(|_| ClientError::Protocol("params text is not UTF-8".into()))
    }

    /// Re-read the service's dimensions and wait mode (after a restart, the new service may
    /// wait differently): creates or drops the `N/wake` notifier to match.
    pub fn resync(&mut self) -> Result<(), ClientError> {
        let s = self.stats()?;
        self.dims = wire_dims(&s)?;
        let event = WaitMode::from_wire(s.wait_mode) == Some(WaitMode::Event);
        if event && self.wake.is_none() {
            self.wake = Some(self.notifier()?);
        } else if !event {
            self.wake = None;
        }
        Ok(())
    }

    /// The per-call timeout.
    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    pub(crate) fn call(
        &mut self,
        kind: Kind,
        x: &[f64],
        after: Option<u64>,
    ) -> Result<&Response, ClientError> {
        if x.len() > MAX_DX {
            return Err(ClientError::Input(lsogp::InputError::Dimension {
                which: lsogp::Which::Input,
                expected: self.dims.0,
                got: x.len(),
            }));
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
        let answer = poll_until(start + self.timeout, || pending.receive().map_err(ipc))?;
        self.note_answer(answer.is_some());
        match answer {
            Some(resp) => self.last = *resp.payload(),
            None => return Err(ClientError::Timeout(self.timeout)),
        }
        status_of(&self.last, x.len(), self.timeout)?;
        Ok(&self.last)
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
        let n = batch_shape(self.dims, xs, means, vars)?;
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
        let resp = poll_until(start + self.timeout, || pending.receive().map_err(ipc))?;
        self.note_answer(resp.is_some());
        let Some(resp) = resp else {
            return Err(ClientError::Timeout(self.timeout));
        };
        batch_status(resp.user_header())?;
        unpack_batch(resp.payload(), n, dy, means, vars)
    }

    /// Keep the timeout bookkeeping of [`lsogp::Learner::available`]: when a call was last
    /// answered, and whether one timed out since.
    pub(crate) fn note_answer(&mut self, answered: bool) {
        if answered {
            self.last_answer = Instant::now();
            self.timed_out = false;
        } else {
            self.timed_out = true;
        }
    }

    pub(crate) fn notify(&self, id: usize) {
        if let Some(n) = &self.wake {
            // A failed wake-up only delays the answer to the service's next 10 ms tick.
            let _ = n.notify_with_custom_event_id(EventId::new(id));
        }
    }

    pub(crate) fn query(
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
        self.call(kind, x, after)?;
        fill(&self.last, out, kind == Kind::Jacobian);
        Ok(())
    }
}

/// A response's status as the result of the call that sent `x_len` inputs, with the call's
/// `timeout` for [`ClientError::Timeout`] (one mapping for every transport).
pub(crate) fn status_of(r: &Response, x_len: usize, timeout: Duration) -> Result<(), ClientError> {
    match Status::from_u32(r.status) {
        Some(Status::Ok) => Ok(()),
        // A service restarted with another model: the input check against its dimensions.
        Some(Status::DimensionMismatch) => Err(ClientError::Input(lsogp::InputError::Dimension {
            which: lsogp::Which::Input,
            expected: r.dx as usize,
            got: x_len,
        })),
        Some(Status::Timeout) => Err(ClientError::Timeout(timeout)),
        Some(reason) => Err(ClientError::Rejected { reason }),
        None => Err(ClientError::Rejected {
            reason: Status::Failed,
        }),
    }
}

/// Copy a response's answer into `out` (with the gradients for a Jacobian).
pub(crate) fn fill(r: &Response, out: &mut Estimate, grads: bool) {
    let (dx, dy) = (r.dx as usize, r.dy as usize);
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

/// The number of points of a batch request, checked: `xs` whole rows of `d_x` (at most
/// [`MAX_BATCH`]), `means` and `vars` `n · d_y` values each.
pub(crate) fn batch_shape(
    (dx, dy): (usize, usize),
    xs: &[f64],
    means: &[f64],
    vars: &[f64],
) -> Result<usize, ClientError> {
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
    Ok(n)
}

/// A batch reply's status as a result.
pub(crate) fn batch_status(h: &BatchHeader) -> Result<(), ClientError> {
    match Status::from_u32(h.status) {
        Some(Status::Ok) => Ok(()),
        Some(reason) => Err(ClientError::Rejected { reason }),
        None => Err(ClientError::Rejected {
            reason: Status::Failed,
        }),
    }
}

/// Split a batch reply's `n · 2·d_y` values (per point: means, then variances) into `means`
/// and `vars`.
pub(crate) fn unpack_batch(
    p: &[f64],
    n: usize,
    dy: usize,
    means: &mut [f64],
    vars: &mut [f64],
) -> Result<(), ClientError> {
    if p.len() != n * 2 * dy {
        return Err(ClientError::Protocol(format!(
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
