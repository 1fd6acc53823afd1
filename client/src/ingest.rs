//! [`Client::learn_batch`]: acknowledged, lossless learning over `N/ingest`.
//!
//! `learn` publishes on `N/samples`, which never blocks the sender: a publisher faster than
//! the learner overflows the service's 4096-sample buffer and the oldest samples are lost
//! (counted as `dropped`). A recorded log must be learned whole, so `learn_batch` sends up
//! to [`MAX_BATCH`] rows per request and waits for the service's answer, which comes once
//! every row is processed. The rows form a stream of their own (`ingest_stream_id`, seqs
//! from 1), so a request sent again after a lost answer is not learned twice: the service
//! counts its already processed rows as duplicates.

use std::time::Instant;

use iceoryx2::prelude::*;

use crate::client::poll_until;
use crate::error::{ipc, port_error};
use crate::wire::{self, IngestHeader, Status, MAX_BATCH, PROTOCOL_VERSION};
use crate::{open_ingest, Access, Client, ClientError};

/// How often one request of [`Client::learn_batch`] is sent before the call gives up with
/// [`ClientError::IngestIncomplete`] (each attempt waits the client's timeout).
pub const INGEST_ATTEMPTS: u32 = 3;

/// What [`Client::learn_batch`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct IngestReport {
    /// Rows acknowledged (all of them when `learn_batch` returns `Ok`).
    pub rows: u64,
    /// Rows learned.
    pub learned: u64,
    /// Rows the model refused (non-finite or too large values).
    pub rejected: u64,
    /// Rows the service had already processed: those of a request sent again after its
    /// answer was lost (learned or rejected by the first attempt), never learned twice.
    pub duplicates: u64,
    /// Requests sent again because an answer did not come within the timeout (a request
    /// still queued when its client gives up is discarded by iceoryx2; one being learned is
    /// finished, and its resend then reports the rows as duplicates).
    pub resent: u64,
    /// Samples the model had learned in total after the last row.
    pub learned_total: u64,
}

impl IngestReport {
    fn add(&mut self, rows: u64, h: &IngestHeader) {
        self.rows = self.rows.saturating_add(rows);
        self.learned = self.learned.saturating_add(h.learned);
        self.rejected = self.rejected.saturating_add(h.rejected);
        self.duplicates = self.duplicates.saturating_add(h.duplicates);
        self.learned_total = h.learned_total;
    }
}

impl Client {
    /// Learn `n = xs.len() / d_x` samples (`xs` row-major `n × d_x`, `ys` row-major
    /// `n × d_y`), acknowledged: it returns once the service has processed every row, so
    /// nothing is dropped and a query made afterwards sees them all. Requests carry up to
    /// [`MAX_BATCH`] rows; each waits the client's timeout for its answer (set it above the
    /// time the service takes to learn that many rows: about 30 µs a row at `r_max = 200`,
    /// more during splits) and is sent again (the same rows, the same seqs: never learned
    /// twice) up to [`INGEST_ATTEMPTS`] times; any failure returns
    /// [`ClientError::IngestIncomplete`], which says how far it got. The service learns one row between two looks at its request ports, so
    /// queries are answered while a batch is being learned.
    ///
    /// Acknowledged means durable under the service's journal policy (`--journal-fsync`):
    /// each request is answered once its rows are in the journal and, with `always` or
    /// `interval:MS`, flushed to disk, so a killed service restarts with them. A service
    /// run with `--no-journal` (or without `--snapshot`) answers once the rows are learned,
    /// and loses those after its last snapshot when it is killed. The rule that stops a row
    /// being learned twice lives in the service's stream table: if the ingest stream was
    /// evicted from it (`--max-streams` newer streams since), a resent request would be
    /// learned again.
    pub fn learn_batch(&mut self, xs: &[f64], ys: &[f64]) -> Result<IngestReport, ClientError> {
        let (dx, dy) = self.dims;
        if dx == 0 || xs.len() % dx != 0 {
            return Err(ClientError::DimensionMismatch {
                what: "xs",
                expected: dx,
                got: xs.len(),
            });
        }
        let n = xs.len() / dx;
        if ys.len() != n * dy {
            return Err(ClientError::DimensionMismatch {
                what: "ys",
                expected: n * dy,
                got: ys.len(),
            });
        }
        if self.ingest.is_none() {
            use iceoryx2::service::port_factory::client::ClientCreateError as C;
            let f = open_ingest(&self._node, &self.name, Access::Open)?;
            let max = f.static_config().max_clients();
            let port = f
                .client_builder()
                .initial_max_slice_len(MAX_BATCH * (dx + dy))
                .create()
                .map_err(|e| {
                    let full = matches!(e, C::ExceedsMaxSupportedClients);
                    port_error(e, full, "clients on N/ingest", max)
                })?;
            self.ingest = Some(port);
        }
        let mut report = IngestReport::default();
        for start in (0..n).step_by(MAX_BATCH) {
            let m = (n - start).min(MAX_BATCH);
            let header = IngestHeader {
                version: PROTOCOL_VERSION,
                n: m as u32,
                dx: dx as u32,
                dy: dy as u32,
                stream_id: self.ingest_stream_id,
                first_seq: self.ingest_seq + 1,
                ..IngestHeader::default()
            };
            // The seqs are spent once the request is acknowledged; if no answer comes, the
            // next call sends these rows (the caller resumes from `report.rows`) with them.
            let spent = self.ingest_seq;
            self.ingest_seq += m as u64;
            let (rows_x, rows_y) = (
                &xs[start * dx..(start + m) * dx],
                &ys[start * dy..(start + m) * dy],
            );
            match self.ingest_request(&header, rows_x, rows_y, &mut report) {
                Ok(h) => report.add(m as u64, &h),
                Err(cause) => {
                    self.ingest_seq = spent;
                    return Err(ClientError::IngestIncomplete {
                        report,
                        cause: Box::new(cause),
                    });
                }
            }
        }
        Ok(report)
    }

    /// One request, sent up to [`INGEST_ATTEMPTS`] times until answered: its answer if the
    /// service learned it, else why not.
    fn ingest_request(
        &mut self,
        header: &IngestHeader,
        xs: &[f64],
        ys: &[f64],
        report: &mut IngestReport,
    ) -> Result<IngestHeader, ClientError> {
        for attempt in 0..INGEST_ATTEMPTS {
            if attempt > 0 {
                report.resent += 1;
            }
            let Some(h) = self.ingest_once(header, xs, ys)? else {
                continue;
            };
            return match Status::from_u32(h.status) {
                Some(Status::Ok) => Ok(h),
                Some(Status::DimensionMismatch) => Err(ClientError::DimensionMismatch {
                    what: "rows (inputs + outputs)",
                    expected: (h.dx + h.dy) as usize,
                    got: (header.dx + header.dy) as usize,
                }),
                Some(reason) => Err(ClientError::Rejected { reason }),
                None => Err(ClientError::Rejected {
                    reason: Status::Failed,
                }),
            };
        }
        Err(ClientError::Timeout(self.timeout))
    }

    /// Send one ingest request and wait the client's timeout for its answer (`None` if none
    /// came).
    fn ingest_once(
        &mut self,
        header: &IngestHeader,
        xs: &[f64],
        ys: &[f64],
    ) -> Result<Option<IngestHeader>, ClientError> {
        let Some(port) = &self.ingest else {
            return Err(ClientError::Protocol("the ingest port is not open".into()));
        };
        let (dx, dy) = (header.dx as usize, header.dy as usize);
        let row = dx + dy;
        let start = Instant::now();
        let mut req = port
            .loan_slice_uninit(header.n as usize * row)
            .map_err(ipc)?;
        *req.user_header_mut() = *header;
        let req = req.write_from_fn(|i| {
            let (r, c) = (i / row, i % row);
            if c < dx {
                xs[r * dx + c]
            } else {
                ys[r * dy + c - dx]
            }
        });
        let pending = req.send().map_err(ipc)?;
        self.notify(wire::EVENT_REQUEST);
        let answer = poll_until(start + self.timeout, || pending.receive().map_err(ipc))?;
        let answer = answer.map(|r| *r.payload());
        self.note_answer(answer.is_some());
        Ok(answer)
    }
}
