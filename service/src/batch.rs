//! Batch predictions on `N/batch`: up to `MAX_BATCH` points per request, predicted a few per
//! pass of the service's loop, between samples and queries (like an ingest), so a long batch
//! neither stalls a sample stream (which would overflow its buffer and drop samples) nor
//! delays a query by more than a few predictions. One batch per transport is predicted at a
//! time; the others wait in their port's queue. Under a stream, later points of a batch may see samples
//! learned after its first points. The same job serves `lsogp/N/batch` over Zenoh
//! ([`BatchPort`] is what a transport gives it).

use std::time::Instant;

use iceoryx2::prelude::ipc;
use lsogp_client::wire::{BatchHeader, Status, MAX_BATCH, PROTOCOL_VERSION};

use crate::state::State;

/// A request on `N/batch`.
pub(crate) type ActiveBatch =
    iceoryx2::active_request::ActiveRequest<ipc::Service, [f64], BatchHeader, [f64], BatchHeader>;

/// A batch request as a transport received it: its header and inputs, whether its client
/// still waits, and how its answer goes back.
pub(crate) trait BatchPort {
    /// The request's header.
    fn header(&self) -> BatchHeader;
    /// The request's inputs, `n · d_x` values.
    fn xs(&self) -> &[f64];
    /// Whether the client still waits for the answer.
    fn connected(&self) -> bool;
    /// Send the answer: the header and its values (a client that gave up is ignored).
    fn send(self, header: BatchHeader, values: &[f64]);
}

impl BatchPort for ActiveBatch {
    fn header(&self) -> BatchHeader {
        *self.user_header()
    }

    fn xs(&self) -> &[f64] {
        self.payload()
    }

    fn connected(&self) -> bool {
        self.is_connected()
    }

    fn send(self, header: BatchHeader, values: &[f64]) {
        // A client that gave up has gone: the loan or send fails and is ignored.
        if let Ok(mut slot) = self.loan_slice_uninit(values.len()) {
            *slot.user_header_mut() = header;
            let _ = slot.write_from_slice(values).send();
        }
    }
}

/// Points predicted per pass: about one local-model update's worth of work.
const POINTS_PER_PASS: usize = 4;

/// One batch request being predicted.
pub(crate) struct BatchJob<P: BatchPort> {
    active: P,
    next: usize,
    n: usize,
    status: Status,
    received: Instant,
}

impl<P: BatchPort> BatchJob<P> {
    /// Take a request just received: a job to predict, or `None` after answering an invalid
    /// one at once (bad version, a `dx` other than the model's, more than `MAX_BATCH` points,
    /// a payload that is not `n · dx` values).
    pub(crate) fn start(active: P, st: &mut State, out: &mut [f64]) -> Option<Self> {
        let received = Instant::now();
        let h = active.header();
        let dx = st.model.input_dim();
        let n = h.n as usize;
        let status = if h.version != PROTOCOL_VERSION {
            Status::BadVersion
        } else if h.dx as usize != dx || n > MAX_BATCH || active.xs().len() != n * dx {
            Status::DimensionMismatch
        } else {
            Status::Ok
        };
        let job = Self {
            active,
            next: 0,
            n,
            status,
            received,
        };
        if status == Status::Ok {
            Some(job)
        } else {
            job.finish(st, out);
            None
        }
    }

    /// Predict the next few points into `out` (`MAX_BATCH · 2 · d_y` values). Returns `true`
    /// when the batch is done (every point predicted, or one failed): then call
    /// [`BatchJob::finish`].
    pub(crate) fn step(&mut self, st: &mut State, out: &mut [f64]) -> bool {
        let (dx, dy) = (st.model.input_dim(), st.model.output_dim());
        // A client that gave up (timed out, or died) is not waiting for the rest.
        if !self.active.connected() {
            return true;
        }
        let end = (self.next + POINTS_PER_PASS).min(self.n);
        let xs = self.active.xs();
        for i in self.next..end {
            let (m, v) = out[i * 2 * dy..(i + 1) * 2 * dy].split_at_mut(dy);
            if let Err(e) = st
                .model
                .predict(&xs[i * dx..(i + 1) * dx], &mut st.ws, m, v)
            {
                // The first failing point's status answers the whole batch.
                self.status = Status::of_predict_error(&e);
                return true;
            }
        }
        self.next = end;
        self.next >= self.n
    }

    /// Send the answer: the header and, if every point was predicted, `n · 2 · d_y` values.
    pub(crate) fn finish(self, st: &mut State, out: &[f64]) {
        let (dx, dy) = (st.model.input_dim(), st.model.output_dim());
        st.counters.requests = st.counters.requests.saturating_add(1);
        if self.status != Status::Ok {
            st.counters.bad_requests = st.counters.bad_requests.saturating_add(1);
        }
        let len = if self.status == Status::Ok {
            self.n * 2 * dy
        } else {
            0
        };
        let header = BatchHeader {
            version: PROTOCOL_VERSION,
            status: self.status as u32,
            n: self.active.header().n,
            dx: dx as u32,
            dy: dy as u32,
            reserved: 0,
            learned_total: st.model.learned(),
            server_ns: self.received.elapsed().as_nanos() as u64,
        };
        self.active.send(header, &out[..len]);
        st.request_ns
            .saturating_record(self.received.elapsed().as_nanos().max(1) as u64);
    }
}
