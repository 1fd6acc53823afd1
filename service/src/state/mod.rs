//! The service's state: the model, the per-stream progress and the counters, and what a
//! sample, an ingest row or a request does to them (the ports and the loop are in lib.rs).

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use lsogp::{Lsogp, Workspace};
use lsogp_client::wire::{Kind, Request, Response, Sample, Status, WireStats, PROTOCOL_VERSION};

use crate::journal::Journal;
use crate::refit::{FitConfig, Refit, Reservoir};
use crate::snapshot::stream_pairs;
use crate::writer::{Job, Writer};

mod fitting;
pub(crate) mod limits;

pub(crate) use fitting::params_json;

/// Counters of a running service.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Counters {
    pub(crate) received: u64,
    pub(crate) learned: u64,
    pub(crate) rejected: u64,
    pub(crate) dropped: u64,
    pub(crate) requests: u64,
    pub(crate) bad_requests: u64,
    pub(crate) duplicates: u64,
    pub(crate) evicted_streams: u64,
}

/// What became of one sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Row {
    /// Learned.
    Learned,
    /// Refused: a bad header, or values the model does not take.
    Rejected,
    /// Its stream had already processed its seq: not learned.
    Duplicate,
}

/// Progress of one client stream.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Stream {
    /// The highest seq processed (learned, rejected or found missing).
    pub(crate) seq: u64,
    /// Service time spent learning its last processed sample, ns (not in snapshots).
    pub(crate) learn_ns: u64,
    /// `received` when the stream last sent (the eviction order; not in snapshots).
    pub(crate) last: u64,
    /// The journal position after its last record (0: nothing of it to wait for; not in
    /// snapshots): an answer that acknowledges its samples waits until this is durable.
    pub(crate) lsn: u64,
}

/// A request on `N/query` being answered (or held for its stream).
pub(crate) type ActiveReq = iceoryx2::active_request::ActiveRequest<
    iceoryx2::prelude::ipc::Service,
    Request,
    (),
    Response,
    (),
>;

/// The service state: model, workspace, stream progress, counters.
pub(crate) struct State {
    pub(crate) model: Lsogp,
    pub(crate) ws: Workspace,
    pub(crate) streams: HashMap<u64, Stream>,
    pub(crate) counters: Counters,
    pub(crate) started: Instant,
    pub(crate) snapshot: Option<PathBuf>,
    /// The snapshot writer thread (with a snapshot path).
    pub(crate) writer: Option<Writer>,
    /// The learning thread's work per snapshot, ns (allocated once).
    pub(crate) snapshot_stall_ns: hdrhistogram::Histogram<u64>,
    /// Service-side request times, ns (allocated once; recording does not allocate).
    pub(crate) request_ns: hdrhistogram::Histogram<u64>,
    /// 0 spin, 1 event (reported to clients).
    pub(crate) wait_mode: u64,
    /// Rate limit of the "samples missing" warnings.
    pub(crate) gap_log: GapLog,
    /// [`Config::max_streams`].
    pub(crate) max_streams: usize,
    /// The fitting settings (`--fit-after`, `--reservoir`, …).
    pub(crate) fit: FitConfig,
    /// Raw samples kept for refits.
    pub(crate) reservoir: Reservoir,
    /// The refit in flight.
    pub(crate) refit: Option<Refit>,
    /// Whether the parameters in force came from a fit (kept in snapshots).
    pub(crate) fitted: bool,
    /// Whether `--fit-after` has started its fit.
    pub(crate) auto_fit_started: bool,
    /// Helper threads of ended refits, joined at shutdown (or when the next one ends).
    pub(crate) ended: Option<std::thread::JoinHandle<()>>,
    /// The parameters in force as JSON (what `Params` requests page through), rebuilt when
    /// they change.
    pub(crate) params_json: String,
    /// The sample journal (with `--journal` or a snapshot path).
    pub(crate) journal: Option<Journal>,
    /// Replaying the journal at start: nothing is appended to it.
    pub(crate) replaying: bool,
    /// The journal position after the last record appended (0: none).
    pub(crate) last_lsn: u64,
    /// A snapshot request waits for a snapshot not started yet (the writer was busy, or the
    /// requests' rate limit held it back).
    pub(crate) snapshot_wanted: bool,
    /// A snapshot must be taken as soon as the writer is free, whatever the requests' rate
    /// limit: the journal's new base after a refit's swap or a model rebuilt under --config
    /// (the journal cannot replay those).
    pub(crate) snapshot_due: bool,
    /// The final snapshot's job, once it is durable (at exit).
    pub(crate) exit_snapshot: Option<u64>,
    /// What requests may make the service do per second ([`limits`]).
    pub(crate) limits: limits::Limits,
}

/// Warnings about gaps in streams, at most one a second: a flood of dropped samples writes one
/// line per second with the gaps summed, not one per gap.
#[derive(Debug, Default)]
pub(crate) struct GapLog {
    pub(crate) rate: limits::RateLog,
    /// Gaps and missing samples since the last line.
    pub(crate) gaps: u64,
    pub(crate) missing: u64,
}

impl GapLog {
    /// Count a gap of `missing` samples in `stream`; log if a second has passed since the
    /// last line. Returns whether it logged.
    pub(crate) fn note(&mut self, stream: u64, missing: u64) -> bool {
        self.gaps = self.gaps.saturating_add(1);
        self.missing = self.missing.saturating_add(missing);
        if self.rate.allow(Instant::now()).is_none() {
            return false;
        }
        tracing::warn!(
            last_stream = stream,
            gaps = self.gaps,
            missing = self.missing,
            "samples missing from streams (buffer overflow, or samples sent to a killed service after its last snapshot); at most one such line a second"
        );
        self.gaps = 0;
        self.missing = 0;
        true
    }

    /// Log the gaps counted since the last line, if any (at shutdown).
    pub(crate) fn flush(&mut self) {
        if self.gaps > 0 {
            tracing::warn!(
                gaps = self.gaps,
                missing = self.missing,
                "samples missing from streams since the last such line"
            );
            self.gaps = 0;
            self.missing = 0;
        }
    }
}

/// What a held request waits for, kept with it from pass to pass.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct Wait {
    /// The writer's job whose snapshot answers it (0: none asked for yet).
    pub(crate) snapshot: u64,
    /// The journal position (the LSN after a record) that must be durable before it is
    /// answered (0: none pinned yet).
    pub(crate) mark: u64,
}

impl State {
    /// Snapshot the model as it is now: a copy-on-write copy of it, the stream table and a
    /// view of the reservoir go to the writer thread, which encodes and writes them (see
    /// [`crate::writer`]), so learning does not stall on the encoding or the disk. With
    /// `wait`, returns once the file is durable (shutdown). Returns `false` when no snapshot
    /// path is configured or the snapshot failed; `true` when one was written (`wait`), is
    /// being written or was skipped because the previous one still is.
    pub(crate) fn snapshot(&mut self, wait: bool) -> bool {
        let Some(writer) = &self.writer else {
            return false;
        };
        if writer.busy() && !wait {
            return true; // the previous one is still being written
        }
        self.snapshot_wanted = false;
        self.snapshot_due = false;
        let t0 = Instant::now();
        let cpu0 = crate::writer::thread_cpu_ns();
        // The journal goes on in a new segment from here: the snapshot covers every record
        // before it, and once it is durable the older segments are deleted.
        let journal_lsn = self.journal.as_mut().map(Journal::rotate);
        let (done, result) = if wait {
            let (tx, rx) = crossbeam_channel::bounded(1);
            (Some(tx), Some(rx))
        } else {
            (None, None)
        };
        let job = Job {
            model: self.model.clone(),
            streams: stream_pairs(&self.streams),
            fitted: self.fitted,
            reservoir: Some(self.reservoir.view()),
            journal_lsn,
            done,
        };
        // The stall: the copies above (at shutdown, waiting for a write in progress is not).
        let ns = t0.elapsed().as_nanos() as u64;
        let Some(writer) = self.writer.as_mut() else {
            return false;
        };
        if wait {
            // The final snapshot covers what the one being written does and more: that one
            // is abandoned rather than waited for.
            writer.abandon();
            writer.wait_idle();
        }
        let t1 = Instant::now();
        let submitted = writer.submit(job);
        let ns = ns + t1.elapsed().as_nanos() as u64;
        self.snapshot_stall_ns.saturating_record(ns.max(1));
        // Wall time counts the time this thread was preempted too; its CPU time is the work.
        let cpu_ns = crate::writer::thread_cpu_ns().saturating_sub(cpu0);
        tracing::info!(
            stall_us = ns / 1000,
            cpu_us = cpu_ns / 1000,
            "snapshot handed to the writer"
        );
        match (result, submitted) {
            (Some(rx), Some(n)) => {
                let ok = rx.recv().unwrap_or(false);
                self.exit_snapshot = ok.then_some(n);
                ok
            }
            (None, n) => n.is_some(),
            (Some(_), None) => false,
        }
    }

    /// A snapshot request arrived: the number of the writer's job that will cover it (one is
    /// started now if the writer is free; else the next one, started as soon as it is, which
    /// covers every request that arrives meanwhile). 0 without a snapshot path.
    pub(crate) fn snapshot_request(&mut self) -> u64 {
        let Some(writer) = &self.writer else {
            return 0;
        };
        let next = writer.next_job();
        if writer.busy() || !self.limits.snapshot_requests.take(Instant::now()) {
            self.snapshot_wanted = true;
        } else {
            self.snapshot(false);
        }
        next
    }

    /// Start the snapshot a request waits for once the writer is free, and delete the
    /// journal segments a durable snapshot covers. Returns whether it started one.
    pub(crate) fn poll_snapshots(&mut self) -> bool {
        let Some(writer) = &self.writer else {
            return false;
        };
        let covered = writer.durable_lsn();
        if let Some(j) = self.journal.as_mut() {
            if covered > 0 {
                j.drop_before(covered);
            }
        }
        if !writer.busy()
            && (self.snapshot_due
                || (self.snapshot_wanted && self.limits.snapshot_requests.take(Instant::now())))
        {
            self.snapshot(false);
            return true;
        }
        false
    }

    /// Whether request `r` is still held, on arrival and at each pass while it is: until
    /// its stream is processed up to `min_learned_seq` (and durable in the journal); then, for
    /// a snapshot request, until the writer's job that covers it has ended. `w` is what the
    /// request waits for, kept with it between passes (see [`Wait`]): the snapshot job is
    /// asked for here once the stream has caught up, so the snapshot holds the requester's
    /// samples.
    pub(crate) fn hold(&mut self, r: &Request, w: &mut Wait) -> bool {
        if self.must_wait(r, w) {
            return true;
        }
        let wants = r.version == PROTOCOL_VERSION
            && Kind::from_u32(r.kind) == Some(Kind::Snapshot)
            && self.writer.is_some();
        if w.snapshot == 0 && wants {
            w.snapshot = self.snapshot_request();
            return self.snapshot_pending(w.snapshot);
        }
        false
    }

    /// [`State::hold`] at exit, after the final snapshot: whether `r` must still wait (it is
    /// then answered `Timeout`). A snapshot request not yet given a job is covered by the
    /// final snapshot, if it was written; a request whose stream has caught up is durable in
    /// it. A reset or a fit is not done at exit (the model is not saved again): `Timeout`.
    pub(crate) fn hold_at_exit(&mut self, r: &Request, w: &mut Wait) -> bool {
        let kind = (r.version == PROTOCOL_VERSION)
            .then(|| Kind::from_u32(r.kind))
            .flatten();
        match kind {
            Some(Kind::Reset | Kind::Fit) => return true,
            Some(Kind::Snapshot) if w.snapshot == 0 => {
                w.snapshot = self.exit_snapshot.unwrap_or(0);
            }
            _ => {}
        }
        if self.snapshot_pending(w.snapshot) {
            return true;
        }
        let caught_up = r.stream_id == 0
            || r.min_learned_seq == 0
            || self.refused_at_once(r)
            || self.stream_seq(r) >= r.min_learned_seq;
        if !caught_up {
            return true;
        }
        self.exit_snapshot.is_none() && self.must_wait(r, w)
    }

    /// Whether snapshot job `target` (0: none) has ended; its answer is then `Ok` if it or a
    /// later one was written.
    fn snapshot_pending(&self, target: u64) -> bool {
        target > 0 && self.writer.as_ref().is_some_and(|w| !w.done(target))
    }

    /// Write the journal's buffered records to its segment (see `Journal::write_out`): what
    /// a held answer waits for must be written before it can be flushed.
    pub(crate) fn journal_write_out(&mut self) {
        if let Some(j) = self.journal.as_mut() {
            j.write_out();
        }
    }

    /// Whether a journal write or flush failed (nothing since is acknowledged).
    pub(crate) fn journal_failed(&self) -> bool {
        self.journal.as_ref().is_some_and(Journal::failed)
    }

    /// Whether every journal record up to position `mark` is durable (true without a
    /// journal; never after a journal write failed).
    pub(crate) fn durable_through(&self, mark: u64) -> bool {
        match &self.journal {
            None => true,
            Some(j) => !j.failed() && (mark == 0 || j.durable() >= mark),
        }
    }

    /// Learn the journal's records after the restored snapshot, through the same path and
    /// with the same duplicate rules as when they arrived (a restart then equals an
    /// uninterrupted run), without journaling them again.
    pub(crate) fn replay_journal(&mut self, records: crate::journal::Replay) {
        let (dx, n) = (self.model.input_dim(), records.len());
        let (mut learned, mut resets) = (0u64, 0u64);
        let (first, last) = (records.first().map(|r| r.0), records.last().map(|r| r.0));
        self.replaying = true;
        for (_, record) in records {
            match record {
                crate::journal::segment::Record::Sample {
                    stream,
                    seq,
                    values,
                } => {
                    if self.learn_row(stream, seq, Some(values.split_at(dx))) == Row::Learned {
                        learned += 1;
                    }
                }
                crate::journal::segment::Record::Reset => {
                    self.model.reset();
                    self.end_refit();
                    self.reservoir.clear();
                    resets += 1;
                }
            }
        }
        self.replaying = false;
        if n > 0 {
            tracing::info!(
                records = n,
                learned,
                resets,
                first_lsn = first,
                last_lsn = last,
                model_learned = self.model.learned(),
                "replayed the journal after the snapshot"
            );
        }
    }

    /// The service counters without the model's (which cost a walk over the tree): what every
    /// response other than `Stats` carries.
    pub(crate) fn counters_only(&self) -> WireStats {
        let c = self.counters;
        WireStats {
            received: c.received,
            learned: c.learned,
            rejected: c.rejected,
            dropped: c.dropped,
            requests: c.requests,
            bad_requests: c.bad_requests,
            uptime_ns: self.started.elapsed().as_nanos() as u64,
            input_dim: self.model.input_dim() as u64,
            output_dim: self.model.output_dim() as u64,
            wait_mode: self.wait_mode,
            duplicates: c.duplicates,
            evicted_streams: c.evicted_streams,
            max_basis_points: self.model.params().params().max_basis_points as u64,
            snapshots: self.writer.as_ref().map_or(0, Writer::written),
            journal_bytes: self.journal.as_ref().map_or(0, Journal::bytes),
            journal_records: self
                .journal
                .as_ref()
                .map_or(0, Journal::records_since_snapshot),
            ..WireStats::default()
        }
    }

    /// Everything, for a `Stats` request: the counters plus the model and request figures.
    pub(crate) fn stats(&self) -> WireStats {
        let st = self.model.stats();
        let js = self
            .journal
            .as_ref()
            .map(Journal::stats)
            .unwrap_or(crate::journal::Stats {
                since_last_fsync_ns: u64::MAX,
                ..Default::default()
            });
        WireStats {
            leaves: st.leaves as u64,
            basis_points: st.basis_points as u64,
            depth: st.depth as u64,
            request_p50_ns: self.request_ns.value_at_quantile(0.5),
            request_p99_ns: self.request_ns.value_at_quantile(0.99),
            request_max_ns: self.request_ns.max(),
            surprise_recent: st.surprise.recent,
            surprise_long: st.surprise.long,
            surprise_last: st.surprise.last,
            surprise_worst_leaf: st.surprise.worst_leaf,
            surprised_leaves: st.surprise.surprised_leaves as u64,
            forgetting_steps: st.surprise.forgetting_steps,
            model_forgets: st.surprise.model_forgets,
            reclaimed: st.budget.reclaimed,
            reclaimed_points: st.budget.reclaimed_points,
            snapshot_stall_p50_ns: self.snapshot_stall_ns.value_at_quantile(0.5),
            snapshot_stall_p99_ns: self.snapshot_stall_ns.value_at_quantile(0.99),
            snapshot_stall_max_ns: self.snapshot_stall_ns.max(),
            journal_fsyncs: js.fsyncs,
            journal_fsync_p99_ns: js.fsync_p99_ns,
            journal_since_fsync_ns: js.since_last_fsync_ns,
            ..self.counters_only()
        }
    }

    /// A sample from `N/samples`: learned, refused or counted as a duplicate.
    pub(crate) fn on_sample(&mut self, s: &Sample) {
        let (dx, dy) = (self.model.input_dim(), self.model.output_dim());
        let ok_shape = s.version == PROTOCOL_VERSION && s.dx as usize == dx && s.dy as usize == dy;
        let (x, y) = (&s.x[..dx], &s.y[..dy]);
        self.learn_row(s.stream_id, s.seq, ok_shape.then_some((x, y)));
    }

    /// One sample of stream `stream_id` (0: none) with sequence number `seq`: `row` is its
    /// input and output, or `None` if its header was already refused (version, dimensions).
    /// Counters saturate: a stream that jumps to seq 2⁶⁴−1 pins `dropped`, never wraps it.
    pub(crate) fn learn_row(
        &mut self,
        stream_id: u64,
        seq: u64,
        row: Option<(&[f64], &[f64])>,
    ) -> Row {
        self.counters.received = self.counters.received.saturating_add(1);
        // A named stream's seq only rises: a repeat, a step back or 0 is a duplicate, counted
        // and not learned (its stream's progress and learn time stay as they were).
        if stream_id != 0 && self.streams.get(&stream_id).map_or(0, |st| st.seq) >= seq {
            self.counters.duplicates = self.counters.duplicates.saturating_add(1);
            return Row::Duplicate;
        }
        // A row the model's input check refuses is never learned. One of a named stream is
        // journaled all the same, since it advances its stream (a restart must restore that
        // progress); one without a stream changes nothing, so it is not journaled, and a flood
        // of such samples costs the disk nothing.
        let (dx, dy) = (self.model.input_dim(), self.model.output_dim());
        let row = row.filter(|(x, y)| stream_id != 0 || lsogp::check_sample(x, y, dx, dy).is_ok());
        // Journaled before it is learned (not while the journal itself is replayed).
        let mut lsn = 0;
        if let (Some(j), Some((x, y)), false) = (self.journal.as_mut(), row, self.replaying) {
            lsn = j
                .append_sample(stream_id, seq, x, y)
                .map_or(u64::MAX, |l| l + 1);
            self.last_lsn = lsn;
        }
        let t0 = Instant::now();
        let learned = row.is_some_and(|(x, y)| self.model.learn(x, y).is_ok());
        let ns = t0.elapsed().as_nanos() as u64;
        if let (true, Some((x, y))) = (learned, row) {
            self.keep(x, y);
        }
        if learned {
            self.counters.learned = self.counters.learned.saturating_add(1);
        } else {
            self.counters.rejected = self.counters.rejected.saturating_add(1);
        }
        if stream_id != 0 {
            self.advance(stream_id, seq, ns);
            if let Some(st) = self.streams.get_mut(&stream_id) {
                st.lsn = st.lsn.max(lsn);
            }
        }
        if learned {
            Row::Learned
        } else {
            Row::Rejected
        }
    }

    /// Record that `stream_id` has been processed up to `seq` (which is above its last),
    /// counting the seqs skipped as dropped; the table stays within `max_streams`.
    pub(crate) fn advance(&mut self, stream_id: u64, seq: u64, learn_ns: u64) {
        if !self.streams.contains_key(&stream_id) && self.streams.len() >= self.max_streams {
            // Evict the stream that sent least recently (a scan, only when a new stream
            // arrives at the cap).
            if let Some(old) = self
                .streams
                .iter()
                .min_by_key(|(_, st)| st.last)
                .map(|(&k, _)| k)
            {
                self.streams.remove(&old);
                self.counters.evicted_streams = self.counters.evicted_streams.saturating_add(1);
            }
        }
        let now = self.counters.received;
        // Once streams have been evicted, a stream first seen may be one of them resuming:
        // its first seq is taken as it comes, without counting the earlier ones missing.
        let fresh = !self.streams.contains_key(&stream_id);
        let baseline = fresh && self.counters.evicted_streams > 0;
        let st = self.streams.entry(stream_id).or_default();
        st.last = now;
        if baseline {
            st.seq = seq.saturating_sub(1);
        }
        if seq > st.seq.saturating_add(1) {
            let gap = seq - st.seq - 1;
            self.counters.dropped = self.counters.dropped.saturating_add(gap);
            self.gap_log.note(stream_id, gap);
        }
        st.seq = st.seq.max(seq);
        st.learn_ns = learn_ns;
    }

    pub(crate) fn stream_seq(&self, r: &Request) -> u64 {
        if r.stream_id == 0 {
            0
        } else {
            self.streams.get(&r.stream_id).map_or(0, |st| st.seq)
        }
    }

    /// Whether a request must be held: until its stream has been processed up to
    /// `min_learned_seq` and those samples are durable in the journal, or, for a snapshot
    /// request, until `snapshot` (the writer's job that covers it) has ended.
    ///
    /// The journal position the request waits for is pinned in `w.mark` the first time the
    /// stream is seen processed up to `min_learned_seq`: the stream's last record then, at
    /// or after the one of that seq. Pinned, it does not move on with the samples the stream
    /// sends meanwhile, so a stream that never pauses is answered at the first flush that
    /// covers it (compared with the stream's latest record at each pass, it would wait until
    /// a flush happened to end with no sample of the stream after it).
    pub(crate) fn must_wait(&self, r: &Request, w: &mut Wait) -> bool {
        if self.snapshot_pending(w.snapshot) {
            return true;
        }
        if r.stream_id == 0 || r.min_learned_seq == 0 || self.refused_at_once(r) {
            return false;
        }
        if self.stream_seq(r) < r.min_learned_seq {
            return true;
        }
        if w.mark == 0 {
            w.mark = self.streams.get(&r.stream_id).map_or(0, |st| st.lsn);
        }
        !self.durable_through(w.mark)
    }

    /// Whether `r` is answered with an error whatever the stream's progress (a bad version,
    /// an unknown kind, wrong dimensions, a non-finite or too large input, a snapshot request
    /// without a snapshot path): such a request is answered at once, never held for its
    /// stream.
    pub(crate) fn refused_at_once(&self, r: &Request) -> bool {
        let dx = self.model.input_dim();
        r.version != PROTOCOL_VERSION
            || match Kind::from_u32(r.kind) {
                None => true,
                Some(Kind::Predict | Kind::Jacobian) => {
                    r.dx as usize != dx
                        || r.x[..dx]
                            .iter()
                            .any(|v| !v.is_finite() || v.abs() > lsogp::params::MAX_ABS_VALUE)
                }
                // Without a snapshot path the answer is `Failed` whenever it comes.
                Some(Kind::Snapshot) => self.snapshot.is_none(),
                Some(Kind::Params) => !self.params_offset_ok(r.x[0]),
                Some(_) => false,
            }
    }

    /// Answer `r` into `resp`, the response loaned in shared memory (default-initialised), in
    /// place.
    ///
    /// `snapshot` is the writer's job that covers a snapshot request ([`State::snapshot_request`]):
    /// the answer is `Ok` only if it (or a later one) was written, so the file is durable.
    pub(crate) fn answer(&mut self, r: &Request, snapshot: u64, resp: &mut Response) {
        let (dx, dy) = (self.model.input_dim(), self.model.output_dim());
        let stream_seq = self.stream_seq(r);
        let kind = Kind::from_u32(r.kind);
        let snapshot_ok = r.version == PROTOCOL_VERSION
            && kind == Some(Kind::Snapshot)
            && snapshot > 0
            && self.writer.as_ref().is_some_and(|w| w.succeeded(snapshot));
        resp.version = PROTOCOL_VERSION;
        resp.kind = r.kind;
        resp.dx = dx as u32;
        resp.dy = dy as u32;
        resp.stream_seq = stream_seq;
        let status = if r.version != PROTOCOL_VERSION {
            Status::BadVersion
        } else {
            match kind {
                None => Status::UnknownKind,
                Some(Kind::Predict | Kind::Jacobian) if r.dx as usize != dx => {
                    Status::DimensionMismatch
                }
                Some(Kind::Predict) => Status::of_answer(self.model.predict(
                    &r.x[..dx],
                    &mut self.ws,
                    &mut resp.mean[..dy],
                    &mut resp.var[..dy],
                )),
                Some(Kind::Jacobian) => Status::of_answer(self.model.jacobian(
                    &r.x[..dx],
                    &mut self.ws,
                    &mut resp.mean[..dy],
                    &mut resp.var[..dy],
                    &mut resp.jacobian[..dx * dy],
                    &mut resp.var_grad[..dx * dy],
                )),
                Some(Kind::Stats) => Status::Ok,
                // A model that has learned nothing since its start or its last reset, with no
                // reservoir and no refit, is what a reset makes: nothing to do or journal (a
                // flood of resets then costs the journal nothing).
                Some(Kind::Reset)
                    if self.model.learned() == 0
                        && self.reservoir.seen() == 0
                        && self.refit.is_none() =>
                {
                    Status::Ok
                }
                Some(Kind::Reset) => {
                    // Journaled, so a replay resets where the service did.
                    if let (Some(j), false) = (self.journal.as_mut(), self.replaying) {
                        self.last_lsn = j.append_reset().map_or(u64::MAX, |l| l + 1);
                    }
                    self.model.reset();
                    // Nothing learned before the reset may come back with a refit.
                    self.end_refit();
                    self.reservoir.clear();
                    Status::Ok
                }
                Some(Kind::Fit) => match self.start_refit() {
                    Ok(()) => Status::Ok,
                    Err(e) => {
                        let log = match e {
                            crate::refit::RefitError::Memory { .. } => {
                                &mut self.limits.fit_no_memory
                            }
                            _ => &mut self.limits.fit_refused,
                        };
                        if let Some(n) = log.allow(Instant::now()) {
                            tracing::warn!(error = %e, refused_since_last_line = n, "fit request refused (at most one such line a second)");
                        }
                        Status::Failed
                    }
                },
                Some(Kind::Params) => {
                    if self.params_page(r.x[0], resp) {
                        Status::Ok
                    } else {
                        Status::BadInput
                    }
                }
                Some(Kind::Snapshot) => {
                    if snapshot_ok {
                        Status::Ok
                    } else {
                        Status::Failed
                    }
                }
            }
        };
        resp.status = status as u32;
        self.counters.requests = self.counters.requests.saturating_add(1);
        if status != Status::Ok {
            self.counters.bad_requests = self.counters.bad_requests.saturating_add(1);
        }
        resp.learned_total = self.model.learned();
        resp.stats = if kind == Some(Kind::Stats) {
            self.stats()
        } else {
            self.counters_only()
        };
    }

    /// A held request whose wait ran out: a `Timeout` status.
    pub(crate) fn timeout_into(&mut self, r: &Request, resp: &mut Response) {
        resp.version = PROTOCOL_VERSION;
        resp.kind = r.kind;
        resp.status = Status::Timeout as u32;
        resp.dx = self.model.input_dim() as u32;
        resp.dy = self.model.output_dim() as u32;
        resp.stream_seq = self.stream_seq(r);
        resp.learned_total = self.model.learned();
        self.counters.requests = self.counters.requests.saturating_add(1);
        self.counters.bad_requests = self.counters.bad_requests.saturating_add(1);
        resp.stats = self.counters_only();
    }

    /// Loan the response in shared memory, write it in place, send it. A client that died
    /// mid-request leaves a broken connection: the loan or send fails and is ignored.
    /// `held` is how long the request waited for its stream (zero if answered on arrival);
    /// `snapshot` the writer's job that covers a snapshot request (0: none).
    pub(crate) fn reply(
        &mut self,
        active: ActiveReq,
        r: &Request,
        received: Instant,
        held: Duration,
        timed_out: bool,
        snapshot: u64,
    ) {
        if let Ok(mut slot) = active.loan() {
            self.fill_reply(r, received, held, timed_out, snapshot, slot.payload_mut());
            let _ = slot.send();
        }
    }

    /// The answer to `r` (received at `received`, held for `held`; a timeout answer if
    /// `timed_out`; `snapshot` as for [`State::answer`]) into `out`, whatever the transport
    /// carries it.
    pub(crate) fn fill_reply(
        &mut self,
        r: &Request,
        received: Instant,
        held: Duration,
        timed_out: bool,
        snapshot: u64,
        out: &mut Response,
    ) {
        out.held_ns = held.as_nanos() as u64;
        out.learn_ns = self.streams.get(&r.stream_id).map_or(0, |st| st.learn_ns);
        if timed_out {
            self.timeout_into(r, out);
        } else {
            self.answer(r, snapshot, out);
        }
        let ns = received.elapsed().as_nanos() as u64;
        out.server_ns = ns;
        self.request_ns.saturating_record(ns.max(1));
    }
}

#[cfg(test)]
mod tests;
