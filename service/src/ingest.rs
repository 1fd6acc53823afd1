//! The acknowledged ingest on `N/ingest` (`Client::learn_batch`): a request carries up to
//! `MAX_BATCH` rows of one stream; the service learns them one per pass of its loop (between
//! two looks at the query ports, like a sample from `N/samples`, so queries keep being
//! answered) and answers once the last row is processed. One request is learned at a time;
//! the others wait in the port's queue.

use std::time::Instant;

use iceoryx2::prelude::ipc;
use lsogp_client::wire::{IngestHeader, Status, MAX_BATCH, PROTOCOL_VERSION};

use crate::state::{Row, State};

/// A request on `N/ingest`.
pub(crate) type ActiveIngest =
    iceoryx2::active_request::ActiveRequest<ipc::Service, [f64], IngestHeader, IngestHeader, ()>;

/// One ingest request being learned.
pub(crate) struct IngestJob {
    active: ActiveIngest,
    /// The next row to learn.
    next: usize,
    /// The answer, filled as the rows are processed.
    answer: IngestHeader,
    received: Instant,
    /// The journal position after its last row: the answer waits until it is durable.
    mark: u64,
}

impl IngestJob {
    /// Take a request just received: a job to learn, or `None` after answering an invalid
    /// one at once (bad version, dimensions, more than `MAX_BATCH` rows, a payload that is
    /// not `n · (dx + dy)` values).
    pub(crate) fn start(active: ActiveIngest, st: &mut State) -> Option<Self> {
        let received = Instant::now();
        let h = *active.user_header();
        let (dx, dy) = (st.model.input_dim(), st.model.output_dim());
        let n = h.n as usize;
        let status = if h.version != PROTOCOL_VERSION {
            Status::BadVersion
        } else if h.dx as usize != dx
            || h.dy as usize != dy
            || n > MAX_BATCH
            || active.payload().len() != n * (dx + dy)
        {
            Status::DimensionMismatch
        } else {
            Status::Ok
        };
        let answer = IngestHeader {
            version: PROTOCOL_VERSION,
            status: status as u32,
            n: h.n,
            dx: dx as u32,
            dy: dy as u32,
            stream_id: h.stream_id,
            first_seq: h.first_seq,
            learned_total: st.model.learned(),
            ..IngestHeader::default()
        };
        let job = Self {
            active,
            next: 0,
            answer,
            received,
            mark: 0,
        };
        if status == Status::Ok {
            Some(job)
        } else {
            job.finish(st);
            None
        }
    }

    /// Learn the next row. Returns `true` when every row is processed (the answer is then
    /// sent, and the job is done).
    pub(crate) fn step(&mut self, st: &mut State) -> bool {
        let n = self.answer.n as usize;
        if self.next < n {
            let (dx, dy) = (self.answer.dx as usize, self.answer.dy as usize);
            let i = self.next;
            let row = &self.active.payload()[i * (dx + dy)..(i + 1) * (dx + dy)];
            let seq = self.answer.first_seq.saturating_add(i as u64);
            let out = st.learn_row(self.answer.stream_id, seq, Some(row.split_at(dx)));
            // Everything journaled up to this row (a duplicate's first copy included).
            self.mark = st.last_lsn;
            let a = &mut self.answer;
            match out {
                Row::Learned => a.learned += 1,
                Row::Rejected => a.rejected += 1,
                Row::Duplicate => a.duplicates += 1,
            }
            self.next += 1;
        }
        self.next >= n
    }

    /// The journal position its acknowledgement waits for (0: nothing).
    pub(crate) fn mark(&self) -> u64 {
        self.mark
    }

    /// Answer `Failed`: the rows were processed but the journal could not make them durable.
    pub(crate) fn fail(mut self, st: &mut State) {
        self.answer.status = Status::Failed as u32;
        self.finish(st);
    }

    /// Count the request and send the answer (a client that gave up has gone: the send fails
    /// and is ignored).
    pub(crate) fn finish(mut self, st: &mut State) {
        st.counters.requests = st.counters.requests.saturating_add(1);
        if self.answer.status != Status::Ok as u32 {
            st.counters.bad_requests = st.counters.bad_requests.saturating_add(1);
        }
        self.answer.learned_total = st.model.learned();
        self.answer.server_ns = self.received.elapsed().as_nanos() as u64;
        let _ = self.active.send_copy(self.answer);
    }
}
