//! One pass over the service's ports, and what it keeps between passes.
//!
//! A pass takes at most one sample or one ingest row, sends the ingest acknowledgements the
//! journal has made true, answers the held requests whose stream has caught up (or whose
//! wait ran out) and every query waiting, then predicts up to four points of a batch, and
//! polls the Zenoh ports (feature `zenoh`). So a query never waits longer than one
//! local-model update and a few predictions, and a long batch or ingest never stalls a
//! sample stream. The requests waiting on `N/batch` and `N/ingest` are served round-robin by
//! client ([`Fair`]). Every queue is allocated when the ports open, from the ports' own limits
//! (an existing service keeps those it was created with), so a pass never allocates.

use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use lsogp_client::wire::{self, BatchHeader, IngestHeader, Request, Response, Sample};
use lsogp_client::wire::{MAX_BATCH, MAX_DY};
use lsogp_client::{Access, BatchFactory, IngestFactory, QueryFactory, SamplesFactory};

use crate::batch::{self, BatchJob};
use crate::fair::Fair;
use crate::ingest::{self, IngestJob};
use crate::state::{self, ActiveReq, State};
use crate::{hold_limit, ipc, opening, ServiceError};

type Subscriber = iceoryx2::port::subscriber::Subscriber<ipc::Service, Sample, ()>;
type QueryServer = iceoryx2::port::server::Server<ipc::Service, Request, (), Response, ()>;
type BatchServer =
    iceoryx2::port::server::Server<ipc::Service, [f64], BatchHeader, [f64], BatchHeader>;
type IngestServer =
    iceoryx2::port::server::Server<ipc::Service, [f64], IngestHeader, IngestHeader, ()>;

/// A request held for its stream: it, when it arrived, its deadline, what it waits for.
type Held = (ActiveReq, Instant, Instant, state::Wait);

/// The iceoryx2 ports the service serves (the factories kept beside their ports).
struct Ports {
    subscriber: Subscriber,
    server: QueryServer,
    batch_server: BatchServer,
    ingest_server: IngestServer,
    _factories: (SamplesFactory, QueryFactory, BatchFactory, IngestFactory),
}

/// The ports and the queues of one service (see the module docs).
pub(crate) struct Pump {
    ports: Ports,
    /// Requests held for their stream: room for every request the query port's clients may
    /// have in flight, twice over (a client that gave up frees its slot before the service's
    /// deadline for it passes).
    deferred: Vec<Held>,
    /// The queries waiting when a pass begins, all answered in it.
    query_q: Vec<ActiveReq>,
    batch_q: Fair<batch::ActiveBatch>,
    ingest_q: Fair<ingest::ActiveIngest>,
    port_errors: u64,
    /// The ingest request being learned.
    job: Option<IngestJob>,
    /// Ingests learned whose acknowledgement waits for the journal to make them durable.
    acks: Vec<IngestJob>,
    /// The batch being predicted, and the scratch of its answer.
    batch_job: Option<BatchJob<batch::ActiveBatch>>,
    batch_out: Vec<f64>,
    /// Passes so far (every 8th learns an ingest row before a sample).
    pass: u32,
    /// The Zenoh ports, polled in the same pass.
    #[cfg(feature = "zenoh")]
    pub(crate) zenoh: Option<crate::zenoh::ZenohPorts>,
    /// How Zenoh's threads wake an event-mode service: the socket pair whose other end its
    /// WaitSet watches.
    #[cfg(feature = "zenoh")]
    pub(crate) zenoh_wake: Option<(
        std::sync::Arc<crate::wake::Waker>,
        iceoryx2_bb_posix::socket_pair::StreamingSocket,
    )>,
}

impl Pump {
    /// Open (or create, with `access`'s limits) the ports of service `name` for a model of
    /// `dy` outputs, and allocate the queues.
    pub(crate) fn open(
        node: &Node<ipc::Service>,
        name: &str,
        access: Access,
        dy: usize,
    ) -> Result<Self, ServiceError> {
        let samples =
            lsogp_client::open_samples(node, name, access).map_err(opening(name, "samples"))?;
        let query = lsogp_client::open_query(node, name, access).map_err(opening(name, "query"))?;
        let subscriber = samples
            .subscriber_builder()
            .buffer_size(wire::settings::SAMPLES_BUFFER)
            .create()
            .map_err(ipc)?;
        let server = query.server_builder().create().map_err(ipc)?;
        let batch = lsogp_client::open_batch(node, name, access).map_err(opening(name, "batch"))?;
        let batch_server = batch
            .server_builder()
            .initial_max_slice_len(MAX_BATCH * 2 * MAX_DY)
            .create()
            .map_err(ipc)?;
        let ingest =
            lsogp_client::open_ingest(node, name, access).map_err(opening(name, "ingest"))?;
        let ingest_server = ingest.server_builder().create().map_err(ipc)?;
        let per_port = |c: &iceoryx2::service::static_config::request_response::StaticConfig| {
            c.max_clients() * c.max_active_requests_per_client()
        };
        let held =
            2 * query.static_config().max_clients() * wire::settings::QUERY_MAX_ACTIVE_REQUESTS;
        Ok(Self {
            deferred: Vec::with_capacity(held),
            query_q: Vec::with_capacity(per_port(query.static_config())),
            batch_q: Fair::with_capacity(per_port(batch.static_config())),
            ingest_q: Fair::with_capacity(per_port(ingest.static_config())),
            port_errors: 0,
            job: None,
            acks: Vec::with_capacity(64),
            batch_job: None,
            batch_out: vec![0.0; MAX_BATCH * 2 * dy],
            pass: 0,
            #[cfg(feature = "zenoh")]
            zenoh: None,
            #[cfg(feature = "zenoh")]
            zenoh_wake: None,
            ports: Ports {
                subscriber,
                server,
                batch_server,
                ingest_server,
                _factories: (samples, query, batch, ingest),
            },
        })
    }

    /// Serve over Zenoh too, on `endpoints`, for model `name` of `dy` outputs (an
    /// event-mode service, `event`, is woken by Zenoh's threads).
    #[cfg(feature = "zenoh")]
    pub(crate) fn open_zenoh(
        &mut self,
        name: &str,
        endpoints: &lsogp_client::Endpoints,
        dy: usize,
        event: bool,
    ) -> Result<(), ServiceError> {
        self.zenoh_wake = if event {
            Some(crate::wake::Waker::pair()?)
        } else {
            None
        };
        let waker = self
            .zenoh_wake
            .as_ref()
            .map(|(w, _)| std::sync::Arc::clone(w));
        self.zenoh = Some(crate::zenoh::ZenohPorts::open(name, endpoints, dy, waker)?);
        tracing::info!(listen = ?endpoints.listen, connect = ?endpoints.connect, "serving over zenoh too");
        Ok(())
    }

    /// One pass (see the module docs). Returns whether anything was done.
    pub(crate) fn pass(&mut self, st: &mut State) -> bool {
        let mut busy = self.start_ingest(st);
        let learned_one = self.learn_one(st);
        busy |= self.send_acks(st);
        busy |= st.poll_snapshots();
        busy |= learned_one;
        // A refit's catch-up: at most one local update of the new model per pass.
        busy |= st.poll_refit();
        busy |= self.answer_held(st);
        busy |= self.answer_queries(st);
        busy |= self.predict_batch(st);
        #[cfg(feature = "zenoh")]
        if let Some(z) = self.zenoh.as_mut() {
            busy |= z.pump(st);
        }
        // The journal's records go to disk in one write per pass; while an ingest request
        // is being learned and no answer waits, in one write per request (or per 64 KiB).
        if self.job.is_none() || !self.deferred.is_empty() {
            st.journal_write_out();
        }
        busy
    }

    /// With no ingest being learned, start the next client's.
    fn start_ingest(&mut self, st: &mut State) -> bool {
        if self.job.is_some() {
            return false;
        }
        let (server, errors) = (&self.ports.ingest_server, &mut self.port_errors);
        fill(
            &mut self.ingest_q,
            || take(server.receive(), errors, "ingest"),
            |a| a.origin().value(),
        );
        match pop_connected(&mut self.ingest_q, |a| a.is_connected(), st) {
            Some(active) => {
                self.job = IngestJob::start(active, st);
                true
            }
            None => false,
        }
    }

    /// Learn one sample, or one ingest row. Port errors (a peer that died mid-operation, a
    /// connection being torn down) must not stop the service: they are counted. A waiting
    /// sample comes first (`N/samples` is the path that loses data when it falls behind; an
    /// ingest's client waits for its answer), but every 8th pass learns an ingest row, so an
    /// ingest is never starved.
    fn learn_one(&mut self, st: &mut State) -> bool {
        self.pass = self.pass.wrapping_add(1);
        let ingest_first = self.job.is_some() && self.pass % 8 == 0;
        if !ingest_first {
            let sample = take(
                self.ports.subscriber.receive(),
                &mut self.port_errors,
                "samples",
            );
            if let Some(sample) = sample {
                st.on_sample(sample.payload());
                return true;
            }
        }
        // While a refit's new model catches up, ingest rows wait (samples do not): each pass
        // then shrinks the backlog by one.
        if st.catching_up() {
            return false;
        }
        let Some(j) = self.job.as_mut() else {
            return false;
        };
        if j.step(st) {
            if let Some(done) = self.job.take() {
                // Acknowledged once its rows are durable in the journal.
                if st.durable_through(done.mark()) {
                    done.finish(st);
                } else {
                    self.acks.push(done);
                }
            }
        }
        true
    }

    /// Ingest acknowledgements the journal has made true (or, after a journal failure,
    /// failures: learned, but never durable, so not acknowledged as if they were).
    fn send_acks(&mut self, st: &mut State) -> bool {
        let mut busy = false;
        let mut k = 0;
        while k < self.acks.len() {
            if st.durable_through(self.acks[k].mark()) {
                self.acks.swap_remove(k).finish(st);
                busy = true;
            } else if st.journal_failed() {
                self.acks.swap_remove(k).fail(st);
                busy = true;
            } else {
                k += 1;
            }
        }
        busy
    }

    /// Held requests whose stream has caught up, or whose wait ran out.
    fn answer_held(&mut self, st: &mut State) -> bool {
        let mut busy = false;
        let mut i = 0;
        while i < self.deferred.len() {
            let now = Instant::now();
            let req = *self.deferred[i].0.payload();
            let mut snap = self.deferred[i].3;
            if !self.deferred[i].0.is_connected() {
                // Its client gave up or died: nobody waits for the answer. Counted as the
                // timed-out request it is, so every request received is counted once.
                let _ = self.deferred.swap_remove(i);
                st.counters.requests = st.counters.requests.saturating_add(1);
                st.counters.bad_requests = st.counters.bad_requests.saturating_add(1);
            } else if !st.hold(&req, &mut snap) {
                let (a, t0, _, _) = self.deferred.swap_remove(i);
                st.reply(a, &req, t0, now - t0, false, snap.snapshot);
                busy = true;
            } else if now >= self.deferred[i].2 {
                let (a, t0, _, _) = self.deferred.swap_remove(i);
                st.reply(a, &req, t0, now - t0, true, snap.snapshot);
            } else {
                self.deferred[i].3 = snap;
                i += 1;
            }
        }
        busy
    }

    /// Every query waiting now, all answered in this pass (those that arrive meanwhile wait
    /// for the next), so one client's queries cannot keep another's out of a pass; one held
    /// for its stream joins the held requests.
    fn answer_queries(&mut self, st: &mut State) -> bool {
        while self.query_q.len() < self.query_q.capacity() {
            match take(self.ports.server.receive(), &mut self.port_errors, "query") {
                Some(active) => self.query_q.push(active),
                None => break,
            }
        }
        let busy = !self.query_q.is_empty();
        for active in self.query_q.drain(..) {
            let t0 = Instant::now();
            let req = *active.payload();
            let mut snap = state::Wait::default();
            if !st.hold(&req, &mut snap) {
                st.reply(active, &req, t0, Duration::ZERO, false, snap.snapshot);
            } else {
                self.deferred
                    .push((active, t0, t0 + hold_limit(&req), snap));
            }
        }
        busy
    }

    /// Start the next client's batch if none is being predicted, then predict a few of its
    /// points.
    fn predict_batch(&mut self, st: &mut State) -> bool {
        let mut busy = false;
        if self.batch_job.is_none() {
            let (server, errors) = (&self.ports.batch_server, &mut self.port_errors);
            fill(
                &mut self.batch_q,
                || take(server.receive(), errors, "batch"),
                |a| a.origin().value(),
            );
            if let Some(active) = pop_connected(&mut self.batch_q, |a| a.is_connected(), st) {
                self.batch_job = BatchJob::start(active, st, &mut self.batch_out);
                busy = true;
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

    /// At exit, once the final snapshot is durable (`durable`): the ingest acknowledgements
    /// still waiting for the journal go out (their rows are in the snapshot), and every
    /// request still held is answered as it stands (a snapshot request `Ok` once the final
    /// snapshot covers it; a request whose stream never got as far `Timeout`), so no client
    /// is left waiting for its own timeout.
    pub(crate) fn finish(&mut self, st: &mut State, durable: bool) {
        if durable {
            for a in self.acks.drain(..) {
                a.finish(st);
            }
            st.poll_snapshots();
        }
        let now = Instant::now();
        for (a, t0, _, mut snap) in self.deferred.drain(..) {
            let req = *a.payload();
            if a.is_connected() {
                let held = st.hold_at_exit(&req, &mut snap);
                st.reply(a, &req, t0, now - t0, held, snap.snapshot);
            }
        }
        #[cfg(feature = "zenoh")]
        if let Some(z) = self.zenoh.as_mut() {
            z.answer_held_at_exit(st);
        }
    }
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
