//! Serving over Zenoh beside iceoryx2 (feature `zenoh`): a subscriber on `lsogp/N/samples`
//! and queryables on `lsogp/N/query` and `lsogp/N/batch` (client/src/zenoh.rs has the keys and
//! the payloads: the wire structs' bytes). The main loop polls them in the same pass as the
//! iceoryx2 ports, so samples from both land in the one model, a query is answered, held for
//! its stream and timed out exactly as on `N/query`, and a batch is predicted a few points per
//! pass as on `N/batch`; iceoryx2's path is unchanged.
//!
//! Zenoh delivers on its own threads: each port's callback queues what arrived (bounded; a
//! full sample or query queue holds Zenoh's thread back, so nothing is dropped; a full batch
//! queue refuses) and, for an event-mode service, wakes its iceoryx2 WaitSet through a
//! [`crate::wake::Waker`] (a byte on a socket pair whose other end the WaitSet watches), so a Zenoh
//! message is handled as soon as it comes, as an iceoryx2 one is after `N/wake`.
//!
//! Every query waiting is answered in the pass that takes it (at most [`QUERY_CHANNEL`] a
//! pass), so queries need no turns. Batches are predicted one at a time, so they take turns
//! by client as on iceoryx2 ([`Fair`]): a query's client is the 16 bytes of its attachment
//! (the Rust client attaches its session's Zenoh id; queries without one share one client).
//! Zenoh's thread admits a batch only while its client has fewer than [`BATCH_PER_CLIENT`]
//! waiting and fewer than [`BATCH_CHANNEL`] wait in all ([`Admission`]); one more is refused
//! at once as busy, so a client that floods refuses its own batches, not the others'. The
//! ids are the clients' word, not authenticated: on a network with hostile peers, Zenoh's
//! access control is what keeps them out. A batch payload larger than a full batch of the
//! widest input is refused on arrival, and the session takes no message larger than
//! [`MAX_MESSAGE`], so what waits is bounded in bytes too.
//!
//! Unlike the iceoryx2 path, Zenoh allocates for every message it carries (its buffers, a
//! reply's bytes); the model's work in between does not.

use std::time::{Duration, Instant};

use lsogp_client::wire::{BatchHeader, Request, Response, Sample, MAX_BATCH, MAX_DX};
use lsogp_client::zenoh::{
    batch_key, decode, decode_batch, encode_batch, query_key, samples_key, Endpoints,
};
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};

use zenoh::Wait;

use crate::batch::{BatchJob, BatchPort};
use crate::fair::Fair;
use crate::state::State;
use crate::wake::Waker;
use crate::ServiceError;

/// Samples waiting in the subscriber's queue; a full queue holds Zenoh's reception back (the
/// publishers block), so none is dropped.
const SAMPLES_CHANNEL: usize = 4096;
/// Queries waiting in the queryable's queue (a full one holds Zenoh's reception back); also the
/// most a pass takes.
pub(crate) const QUERY_CHANNEL: usize = 1024;
/// Batch queries waiting, all clients together (each up to 1024 points; one is predicted at a
/// time, a few points per pass). One more is refused at once with an error reply ("busy"),
/// counted as a bad request, rather than holding Zenoh's receiving thread (and so the link's
/// samples and queries) back.
pub(crate) const BATCH_CHANNEL: usize = 64;
/// Batch queries one client may have waiting besides the one being predicted; one more is
/// refused as busy.
pub(crate) const BATCH_PER_CLIENT: usize = 4;
/// The largest batch payload: a header and a full batch of the widest input.
const MAX_BATCH_BYTES: usize = std::mem::size_of::<BatchHeader>() + 8 * MAX_BATCH * MAX_DX;
/// The largest message the service's session receives (Zenoh's own default is 1 GiB): room for
/// the largest batch.
pub(crate) const MAX_MESSAGE: usize = 512 * 1024;

/// The batches waiting (queued for the main loop or in its [`Fair`] queue), per client and in
/// all: shared by Zenoh's thread, which admits, and the main loop, which releases a batch as
/// it starts predicting it.
#[derive(Debug, Default)]
pub(crate) struct Admission {
    total: usize,
    per_client: HashMap<u128, usize>,
}

impl Admission {
    /// Count a batch of `client` as waiting, or say why it is refused.
    fn admit(&mut self, client: u128) -> Result<(), String> {
        if self.total >= BATCH_CHANNEL {
            return Err(format!("busy: {BATCH_CHANNEL} batches are waiting"));
        }
        let n = self.per_client.entry(client).or_insert(0);
        if *n >= BATCH_PER_CLIENT {
            return Err(format!(
                "busy: this client has {BATCH_PER_CLIENT} batches waiting"
            ));
        }
        *n += 1;
        self.total += 1;
        Ok(())
    }

    /// A batch of `client` no longer waits (it is being predicted, or was refused).
    fn release(&mut self, client: u128) {
        if let Some(n) = self.per_client.get_mut(&client) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                self.per_client.remove(&client);
            }
            self.total = self.total.saturating_sub(1);
        }
    }
}

/// Release a batch of `client` (a poisoned lock is taken as it is: the counts stay usable).
fn release(a: &Mutex<Admission>, client: u128) {
    a.lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .release(client);
}
/// Queries held for their stream at most; one past this is answered `Timeout` at once.
const HELD_MAX: usize = 1024;

/// A held query: the query, its request, when it arrived, its deadline, and for a snapshot
/// request the writer's job that covers it (0: none).
type Held = (
    zenoh::query::Query,
    Request,
    Instant,
    Instant,
    crate::state::Wait,
);

/// A query on `lsogp/N/batch`, decoded.
pub(crate) struct ZenohBatch {
    query: zenoh::query::Query,
    header: BatchHeader,
    xs: Vec<f64>,
}

impl BatchPort for ZenohBatch {
    fn header(&self) -> BatchHeader {
        self.header
    }

    fn xs(&self) -> &[f64] {
        &self.xs
    }

    /// A Zenoh query does not say whether its client still waits: every batch accepted is
    /// predicted and answered (at most `BATCH_CHANNEL` wait; more are refused as busy).
    fn connected(&self) -> bool {
        true
    }

    fn send(self, header: BatchHeader, values: &[f64]) {
        let _ = self
            .query
            .reply(self.query.key_expr().clone(), encode_batch(&header, values))
            .wait();
    }
}

/// A port's callback: queue what arrived, blocking while the queue is full (the service is
/// behind: nothing is dropped, Zenoh's reception waits), then wake the service.
fn enqueue<T: Send + 'static>(
    tx: SyncSender<T>,
    wake: impl Fn() + Send + Sync + 'static,
) -> impl Fn(T) + Send + Sync + 'static {
    move |m| {
        if tx.send(m).is_ok() {
            wake();
        }
    }
}

/// The service's Zenoh session and ports, and the queries held for their stream.
///
/// Fields drop in this order: the held queries and the batch (their final replies go out
/// while the session is open), then the queues (a callback blocked on a full one returns),
/// then the ports, and the session last (its close waits for Zenoh's receiving tasks, which
/// a blocked callback would hold up).
pub(crate) struct ZenohPorts {
    held: Vec<Held>,
    batch_job: Option<BatchJob<ZenohBatch>>,
    /// Batch queries taken from the queue, waiting for their client's turn.
    batch_wait: Fair<zenoh::query::Query>,
    samples: Receiver<zenoh::sample::Sample>,
    queries: Receiver<zenoh::query::Query>,
    batches: Receiver<zenoh::query::Query>,
    _samples: zenoh::pubsub::Subscriber<()>,
    _query: zenoh::query::Queryable<()>,
    _batch: zenoh::query::Queryable<()>,
    _session: zenoh::Session,
    /// Batch queries refused by Zenoh's thread (busy, too large), not yet counted.
    busy: Arc<AtomicU64>,
    /// The batches waiting, per client.
    admission: Arc<Mutex<Admission>>,
    out: Box<Response>,
    /// One batch answer (`MAX_BATCH · 2 · d_y` values).
    batch_out: Vec<f64>,
}

fn zenoh_error(e: impl std::fmt::Display) -> ServiceError {
    ServiceError::Zenoh(e.to_string())
}

/// The client a query comes from: the 16 bytes of its attachment, or 0 without them.
fn client_of(q: &zenoh::query::Query) -> u128 {
    q.attachment()
        .and_then(|a| <[u8; 16]>::try_from(a.to_bytes().as_ref()).ok())
        .map_or(0, u128::from_le_bytes)
}

/// A query whose bytes are no request: an error reply with `why`, counted as a bad request.
fn refuse(st: &mut State, q: &zenoh::query::Query, why: String) {
    st.counters.requests = st.counters.requests.saturating_add(1);
    st.counters.bad_requests = st.counters.bad_requests.saturating_add(1);
    let _ = q.reply_err(why).wait();
}

impl ZenohPorts {
    /// Open the session and declare the service's ports for `name`, a model of `dy` outputs;
    /// every message that arrives wakes `waker` (an event-mode service's), if given.
    pub(crate) fn open(
        name: &str,
        endpoints: &Endpoints,
        dy: usize,
        waker: Option<Arc<Waker>>,
    ) -> Result<Self, ServiceError> {
        let mut config = endpoints.to_config(true).map_err(zenoh_error)?;
        // No message larger than the largest batch, whatever a --zenoh-config file says.
        let configured = config
            .get_json("transport/link/rx/max_message_size")
            .ok()
            .and_then(|v| v.parse::<usize>().ok())
            .unwrap_or(usize::MAX);
        config
            .insert_json5(
                "transport/link/rx/max_message_size",
                &configured.min(MAX_MESSAGE).to_string(),
            )
            .map_err(zenoh_error)?;
        let session = zenoh::open(config).wait().map_err(zenoh_error)?;
        let wake = move || {
            if let Some(w) = &waker {
                w.wake();
            }
        };
        let (tx, samples) = sync_channel(SAMPLES_CHANNEL);
        let samples_port = session
            .declare_subscriber(samples_key(name))
            .callback(enqueue(tx, wake.clone()))
            .wait()
            .map_err(zenoh_error)?;
        let (tx, queries) = sync_channel(QUERY_CHANNEL);
        let query = session
            .declare_queryable(query_key(name))
            .callback(enqueue(tx, wake.clone()))
            .wait()
            .map_err(zenoh_error)?;
        let (tx, batches) = sync_channel(BATCH_CHANNEL);
        let busy = Arc::new(AtomicU64::new(0));
        let admission = Arc::new(Mutex::new(Admission::default()));
        let (refused, admitted) = (Arc::clone(&busy), Arc::clone(&admission));
        let batch = session
            .declare_queryable(batch_key(name))
            .callback(move |q| {
                let client = client_of(&q);
                let size = q.payload().map_or(0, |p| p.len());
                let verdict = if size > MAX_BATCH_BYTES {
                    Err(format!(
                        "a batch payload of {size} bytes, above the largest ({MAX_BATCH_BYTES})"
                    ))
                } else {
                    admitted
                        .lock()
                        .unwrap_or_else(std::sync::PoisonError::into_inner)
                        .admit(client)
                };
                let refusal = match verdict {
                    Err(why) => Some((q, why)),
                    Ok(()) => match tx.try_send(q) {
                        Ok(()) => {
                            wake();
                            None
                        }
                        Err(TrySendError::Full(q)) => {
                            release(&admitted, client);
                            Some((q, format!("busy: {BATCH_CHANNEL} batches are waiting")))
                        }
                        Err(TrySendError::Disconnected(_)) => None,
                    },
                };
                if let Some((q, why)) = refusal {
                    refused.fetch_add(1, Ordering::Relaxed);
                    let _ = q.reply_err(why).wait();
                }
            })
            .wait()
            .map_err(zenoh_error)?;
        Ok(Self {
            _session: session,
            _samples: samples_port,
            samples,
            _query: query,
            queries,
            _batch: batch,
            batches,
            busy,
            admission,
            held: Vec::with_capacity(HELD_MAX),
            out: Box::new(Response::default()),
            batch_job: None,
            batch_wait: Fair::with_capacity(BATCH_CHANNEL),
            batch_out: vec![0.0; MAX_BATCH * 2 * dy],
        })
    }

    /// One pass: at most one sample, then held queries whose stream caught up or whose wait
    /// ran out, then every new query, then a few points of a batch. Returns whether anything
    /// was done.
    pub(crate) fn pump(&mut self, st: &mut State) -> bool {
        let mut busy = false;
        // Batches refused as busy since the last pass count before any query of this one.
        let refused = self.busy.swap(0, Ordering::Relaxed);
        if refused > 0 {
            st.counters.requests = st.counters.requests.saturating_add(refused);
            st.counters.bad_requests = st.counters.bad_requests.saturating_add(refused);
        }
        if let Ok(s) = self.samples.try_recv() {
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
        if !self.held.is_empty() {
            // Held answers may wait for records still in the journal's buffer.
            st.journal_write_out();
        }
        let mut i = 0;
        while i < self.held.len() {
            let now = Instant::now();
            let (req, deadline, mut snap) = (self.held[i].1, self.held[i].3, self.held[i].4);
            let held = st.hold(&req, &mut snap);
            self.held[i].4 = snap;
            if !held || now >= deadline {
                let (q, req, t0, _, snap) = self.held.swap_remove(i);
                self.answer(st, &q, &req, (t0, now - t0), held, snap.snapshot);
                busy = true;
            } else {
                i += 1;
            }
        }
        for _ in 0..QUERY_CHANNEL {
            let Ok(q) = self.queries.try_recv() else {
                break;
            };
            busy = true;
            let t0 = Instant::now();
            let Some(req) = q.payload().and_then(|p| decode::<Request>(&p.to_bytes())) else {
                refuse(
                    st,
                    &q,
                    format!(
                        "expected a {}-byte lsogp::Request",
                        std::mem::size_of::<Request>()
                    ),
                );
                continue;
            };
            let mut snap = crate::state::Wait::default();
            let held = st.hold(&req, &mut snap);
            if held && self.held.len() < HELD_MAX {
                let deadline = t0 + crate::hold_limit(&req);
                self.held.push((q, req, t0, deadline, snap));
            } else if held {
                // As many held as the service keeps room for: no more waiting.
                self.answer(st, &q, &req, (t0, Duration::ZERO), true, snap.snapshot);
            } else {
                self.answer(st, &q, &req, (t0, Duration::ZERO), false, snap.snapshot);
            }
        }
        busy |= self.pump_batch(st);
        busy
    }

    /// Take the batch queries queued into their clients' turns (Zenoh's thread admitted them:
    /// at most [`BATCH_PER_CLIENT`] a client, [`BATCH_CHANNEL`] in all, so they fit), start
    /// the next client's batch if none is being predicted (bytes that are no batch get an
    /// error reply and count as a bad request), then predict a few of its points.
    fn pump_batch(&mut self, st: &mut State) -> bool {
        let mut busy = false;
        for _ in 0..BATCH_CHANNEL {
            let Ok(q) = self.batches.try_recv() else {
                break;
            };
            busy = true;
            let client = client_of(&q);
            if let Err(q) = self.batch_wait.push(client, q) {
                // Cannot happen (admitted batches fit); refused rather than grown.
                release(&self.admission, client);
                refuse(st, &q, format!("busy: {BATCH_CHANNEL} batches are waiting"));
            }
        }
        if self.batch_job.is_none() {
            if let Some(q) = self.batch_wait.pop() {
                busy = true;
                // Its client may send another now.
                release(&self.admission, client_of(&q));
                // At most a full batch of the widest input, checked before the bytes are
                // gathered (a larger payload gets an error reply).
                let mut xs = Vec::new();
                let most = std::mem::size_of::<BatchHeader>() + 8 * MAX_BATCH * MAX_DX;
                let header = q
                    .payload()
                    .filter(|p| p.len() <= most)
                    .and_then(|p| decode_batch(&p.to_bytes(), &mut xs));
                match header {
                    Some(header) => {
                        let port = ZenohBatch {
                            query: q,
                            header,
                            xs,
                        };
                        self.batch_job = BatchJob::start(port, st, &mut self.batch_out);
                    }
                    None => refuse(
                        st,
                        &q,
                        format!(
                            "expected a {}-byte lsogp::BatchHeader and n · dx f64 inputs",
                            std::mem::size_of::<BatchHeader>()
                        ),
                    ),
                }
            }
        }
        if let Some(j) = self.batch_job.as_mut() {
            busy = true;
            if j.step(st, &mut self.batch_out) {
                if let Some(done) = self.batch_job.take() {
                    done.finish(st, &self.batch_out);
                }
            }
        }
        busy
    }

    /// At exit, after the final snapshot: every query still held is answered as it stands
    /// (see `answer_held_at_exit` of the iceoryx2 path).
    pub(crate) fn answer_held_at_exit(&mut self, st: &mut State) {
        let now = Instant::now();
        while let Some((q, req, t0, _, mut snap)) = self.held.pop() {
            let held = st.hold_at_exit(&req, &mut snap);
            self.answer(st, &q, &req, (t0, now - t0), held, snap.snapshot);
        }
    }

    fn answer(
        &mut self,
        st: &mut State,
        q: &zenoh::query::Query,
        req: &Request,
        (t0, held): (Instant, Duration),
        timed_out: bool,
        snapshot: u64,
    ) {
        *self.out = Response::default();
        st.fill_reply(req, t0, held, timed_out, snapshot, &mut self.out);
        let _ = q
            .reply(
                q.key_expr().clone(),
                bytemuck::bytes_of(&*self.out).to_vec(),
            )
            .wait();
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
    use super::*;

    #[test]
    fn a_client_is_admitted_up_to_its_share_and_all_up_to_the_queue() {
        let mut a = Admission::default();
        for _ in 0..BATCH_PER_CLIENT {
            a.admit(1).unwrap();
        }
        // The flooding client is refused; another is not.
        assert!(a.admit(1).unwrap_err().contains("this client"));
        a.admit(2).unwrap();
        // One of client 1's starts: it may send one more.
        a.release(1);
        a.admit(1).unwrap();
        // Past the queue, everyone is refused; releasing an unknown client changes nothing.
        let mut k = 10;
        while a.total < BATCH_CHANNEL {
            a.admit(k).unwrap();
            k += 1;
        }
        assert!(a
            .admit(u128::MAX)
            .unwrap_err()
            .contains("batches are waiting"));
        a.release(u128::MAX);
        assert_eq!(a.total, BATCH_CHANNEL);
        // Clients with nothing waiting leave no entry behind.
        for c in 0..k {
            while a.per_client.contains_key(&c) {
                a.release(c);
            }
        }
        assert_eq!((a.total, a.per_client.len()), (0, 0));
    }
}
