//! Serving over Zenoh beside iceoryx2 (feature `zenoh`): a subscriber on `lsogp/N/samples`
//! and a queryable on `lsogp/N/query` (client/src/zenoh.rs has the keys and the payloads: the
//! wire structs' bytes). The main loop polls them in the same pass as the iceoryx2 ports, so
//! samples from both land in the one model and a query is answered, held for its stream and
//! timed out exactly as on `N/query`; iceoryx2's path is unchanged.

use std::time::{Duration, Instant};

use lsogp_client::wire::{Request, Response, Sample};
use lsogp_client::zenoh::{decode, query_key, samples_key, Endpoints};
use zenoh::handlers::{FifoChannel, FifoChannelHandler};
use zenoh::Wait;

use crate::state::State;
use crate::ServiceError;

/// Samples waiting in the subscriber's channel; a full channel holds Zenoh's reception
/// back (the publishers block), so none is dropped.
const SAMPLES_CHANNEL: usize = 4096;
/// Queries waiting in the queryable's channel.
const QUERY_CHANNEL: usize = 1024;
/// Queries held for their stream at most; one past this is answered `Timeout` at once.
const HELD_MAX: usize = 1024;

type Held = (zenoh::query::Query, Request, Instant, Instant);

/// The service's Zenoh session and ports, and the queries held for their stream.
pub(crate) struct ZenohPorts {
    _session: zenoh::Session,
    samples: zenoh::pubsub::Subscriber<FifoChannelHandler<zenoh::sample::Sample>>,
    query: zenoh::query::Queryable<FifoChannelHandler<zenoh::query::Query>>,
    held: Vec<Held>,
    out: Box<Response>,
}

fn zenoh_error(e: impl std::fmt::Display) -> ServiceError {
    ServiceError::Zenoh(e.to_string())
}

impl ZenohPorts {
    /// Open the session and declare the service's ports for `name`.
    pub(crate) fn open(name: &str, endpoints: &Endpoints) -> Result<Self, ServiceError> {
        let session = endpoints.open(true).map_err(zenoh_error)?;
        let samples = session
            .declare_subscriber(samples_key(name))
            .with(FifoChannel::new(SAMPLES_CHANNEL))
            .wait()
            .map_err(zenoh_error)?;
        let query = session
            .declare_queryable(query_key(name))
            .with(FifoChannel::new(QUERY_CHANNEL))
            .wait()
            .map_err(zenoh_error)?;
        Ok(Self {
            _session: session,
            samples,
            query,
            held: Vec::with_capacity(HELD_MAX),
            out: Box::new(Response::default()),
        })
    }

    /// One pass: at most one sample, then held queries whose stream caught up or whose wait
    /// ran out, then every new query. Returns whether anything was done.
    pub(crate) fn pump(&mut self, st: &mut State) -> bool {
        let mut busy = false;
        if let Ok(Some(s)) = self.samples.try_recv() {
            busy = true;
            match decode::<Sample>(&s.payload().to_bytes()) {
                Some(sample) => st.on_sample(&sample),
                // Bytes that are no sample: counted as a received and rejected sample.
                None => {
                    st.counters.received = st.counters.received.saturating_add(1);
                    st.counters.rejected = st.counters.rejected.saturating_add(1);
                }
            }
        }
        let mut i = 0;
        while i < self.held.len() {
            let now = Instant::now();
            let (_, req, _, deadline) = &self.held[i];
            if !st.must_wait(req) || now >= *deadline {
                let timed_out = st.must_wait(req);
                let (q, req, t0, _) = self.held.swap_remove(i);
                self.answer(st, &q, &req, t0, now - t0, timed_out);
                busy = true;
            } else {
                i += 1;
            }
        }
        while let Ok(Some(q)) = self.query.try_recv() {
            busy = true;
            let t0 = Instant::now();
            let Some(req) = q.payload().and_then(|p| decode::<Request>(&p.to_bytes())) else {
                // Not a request: an error reply, counted as a bad request.
                st.counters.requests = st.counters.requests.saturating_add(1);
                st.counters.bad_requests = st.counters.bad_requests.saturating_add(1);
                let _ = q
                    .reply_err(format!(
                        "expected a {}-byte lsogp::Request",
                        std::mem::size_of::<Request>()
                    ))
                    .wait();
                continue;
            };
            if st.must_wait(&req) && self.held.len() < HELD_MAX {
                let wait = Duration::from_nanos(req.wait_ns.min(60_000_000_000));
                self.held.push((q, req, t0, t0 + wait));
            } else if st.must_wait(&req) {
                // As many held as the service keeps room for: no more waiting.
                self.answer(st, &q, &req, t0, Duration::ZERO, true);
            } else {
                self.answer(st, &q, &req, t0, Duration::ZERO, false);
            }
        }
        busy
    }

    fn answer(
        &mut self,
        st: &mut State,
        q: &zenoh::query::Query,
        req: &Request,
        t0: Instant,
        held: Duration,
        timed_out: bool,
    ) {
        *self.out = Response::default();
        st.fill_reply(req, t0, held, timed_out, &mut self.out);
        let _ = q
            .reply(
                q.key_expr().clone(),
                bytemuck::bytes_of(&*self.out).to_vec(),
            )
            .wait();
    }
}
