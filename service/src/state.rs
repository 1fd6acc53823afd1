//! The service's state: the model, the per-stream progress and the counters, and what a
//! sample, an ingest row or a request does to them (the ports and the loop are in lib.rs).

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use lsogp::{Lsogp, Workspace};
use lsogp_client::wire::{
    Kind, Request, Response, Sample, Status, WireStats, PARAMS_PAGE, PROTOCOL_VERSION,
};

use crate::refit::{FitConfig, Progress, Refit, RefitError, Reservoir};
use crate::snapshot::{encode_snapshot, write_atomically};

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
    pub(crate) writer: Option<std::thread::JoinHandle<()>>,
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
}

/// The parameters of `model` as JSON with the TOML's keys, plus `"fitted"`.
pub(crate) fn params_json(model: &Lsogp, fitted: bool) -> String {
    let mut v = serde_json::to_value(model.params().params()).unwrap_or_default();
    if let Some(o) = v.as_object_mut() {
        o.insert("fitted".into(), fitted.into());
    }
    v.to_string()
}

/// Warnings about gaps in streams, at most one a second: a flood of dropped samples writes one
/// line per second with the gaps summed, not one per gap.
#[derive(Debug, Default)]
pub(crate) struct GapLog {
    pub(crate) last: Option<Instant>,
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
        let now = Instant::now();
        if self
            .last
            .is_some_and(|t| now.duration_since(t) < Duration::from_secs(1))
        {
            return false;
        }
        tracing::warn!(
            last_stream = stream,
            gaps = self.gaps,
            missing = self.missing,
            "samples missing from streams (buffer overflow, or samples sent to a killed service after its last snapshot); at most one such line a second"
        );
        self.last = Some(now);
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

impl State {
    /// Snapshot from a copy of the model: the copy is taken here (a memory copy), encoding and
    /// the atomic write happen on a helper thread, so learning does not stall on the disk.
    /// Returns `false` when no snapshot path is configured.
    pub(crate) fn snapshot(&mut self, wait: bool) -> bool {
        let Some(path) = self.snapshot.clone() else {
            return false;
        };
        if let Some(w) = self.writer.take() {
            if !w.is_finished() && !wait {
                self.writer = Some(w);
                return true; // the previous one is still being written
            }
            let _ = w.join();
        }
        let model = self.model.clone();
        let streams = self.streams.clone();
        let fitted = self.fitted;
        let reservoir = self.reservoir.to_saved();
        let handle = std::thread::spawn(move || {
            let written =
                encode_snapshot(&model, &streams, fitted, Some(&reservoir)).and_then(|bytes| {
                    write_atomically(&path, &bytes)?;
                    Ok(bytes.len())
                });
            match written {
                Ok(bytes) => {
                    tracing::info!(path = %path.display(), bytes, learned = model.learned(), "snapshot written")
                }
                Err(e) => tracing::error!(path = %path.display(), error = %e, "snapshot failed"),
            }
        });
        if wait {
            let _ = handle.join();
        } else {
            self.writer = Some(handle);
        }
        true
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
            ..WireStats::default()
        }
    }

    /// Everything, for a `Stats` request: the counters plus the model and request figures.
    pub(crate) fn stats(&self) -> WireStats {
        let st = self.model.stats();
        WireStats {
            leaves: st.leaves as u64,
            basis_points: st.basis_points as u64,
            depth: st.depth as u64,
            request_p50_ns: self.request_ns.value_at_quantile(0.5),
            request_p99_ns: self.request_ns.value_at_quantile(0.99),
            request_max_ns: self.request_ns.max(),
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
        }
        if learned {
            Row::Learned
        } else {
            Row::Rejected
        }
    }

    /// A sample the model learned: into the reservoir, onto the backlog of a refit in flight;
    /// `--fit-after` starts its fit here.
    fn keep(&mut self, x: &[f64], y: &[f64]) {
        self.reservoir.offer(x, y);
        if let Some(r) = &self.refit {
            if !r.queue(x, y) {
                tracing::warn!(
                    backlog = crate::refit::BACKLOG,
                    "refit abandoned: the rebuild fell a full backlog behind the stream (the old model stays)"
                );
                self.end_refit();
            }
        }
        if let Some(after) = self.fit.after {
            if !self.auto_fit_started && !self.fitted && self.reservoir.seen() >= after {
                self.auto_fit_started = true;
                if let Err(e) = self.start_refit() {
                    tracing::warn!(error = %e, "--fit-after: the fit did not start");
                }
            }
        }
    }

    /// Start a refit on the reservoir with the parameters in force.
    pub(crate) fn start_refit(&mut self) -> Result<(), RefitError> {
        // One fit at a time: also while an abandoned one is still winding down.
        if self.refit.is_some() || self.ended.as_ref().is_some_and(|t| !t.is_finished()) {
            return Err(RefitError::Running);
        }
        if self.model.learned() > self.reservoir.seen() {
            tracing::warn!(
                model = self.model.learned(),
                reservoir = self.reservoir.seen(),
                "the model has learned samples the reservoir never saw (restored from a snapshot without one, or learned before a reset of the reservoir): the rebuilt model learns only the reservoir's"
            );
        }
        let r = Refit::start(
            &self.reservoir,
            self.model.params().params().clone(),
            self.fit.settings.clone(),
        )?;
        tracing::info!(
            samples = self.reservoir.len(),
            max_points = self.fit.settings.max_points,
            "fitting the hyperparameters on a helper thread (the model in force keeps serving)"
        );
        self.refit = Some(r);
        Ok(())
    }

    /// End the refit in flight, keeping its thread to join later. The thread an earlier
    /// refit left is joined if it has ended, else let go (an abandoned fit cannot be cut
    /// short: it ends with its current search), so this never blocks the loop.
    fn end_refit(&mut self) {
        if let Some(r) = self.refit.take() {
            let thread = r.end();
            if let Some(old) = self.ended.replace(thread) {
                if old.is_finished() {
                    let _ = old.join();
                }
            }
        }
    }

    /// The main loop's share of a refit: take its result, catch up one backlog row, or
    /// swap. Returns whether it did work.
    pub(crate) fn poll_refit(&mut self) -> bool {
        let Some(r) = self.refit.as_mut() else {
            return false;
        };
        if r.stalled() {
            tracing::warn!(
                limit_s = crate::refit::CATCH_UP_LIMIT.as_secs(),
                "refit abandoned: the stream kept the learning thread too busy for the new model to catch up (the old model stays; ask again when the stream is slower)"
            );
            self.end_refit();
            return false;
        }
        match r.poll(&mut self.model, &mut self.ws) {
            Progress::Idle => false,
            Progress::CaughtUp => true,
            Progress::Swapped(f, json) => {
                let secs = r.age_s();
                self.fitted = true;
                self.params_json = json;
                tracing::info!(
                    length_scales = ?crate::refit::length_scales(&f.params.precision),
                    signal_var = f.params.signal_var,
                    noise_std = ?f.params.noise_std,
                    log_likelihood = f.log_likelihood,
                    points = f.points,
                    fit_s = f.elapsed.as_secs_f64(),
                    total_s = secs,
                    learned = self.model.learned(),
                    "fitted hyperparameters in force (the model was rebuilt from the reservoir and swapped in)"
                );
                self.end_refit();
                true
            }
            Progress::Failed(e) => {
                tracing::warn!(error = %e, "refit failed; the parameters in force stay");
                self.end_refit();
                false
            }
        }
    }

    /// Whether a refit's new model is catching up on the backlog (ingest rows wait then).
    pub(crate) fn catching_up(&self) -> bool {
        self.refit.as_ref().is_some_and(Refit::catching_up)
    }

    /// Shut down: abandon a refit in flight; join a helper thread that has ended, let go of
    /// one still working (the process is ending; it cannot be cut short mid-search).
    pub(crate) fn stop_refits(&mut self) {
        self.end_refit();
        if let Some(t) = self.ended.take() {
            if t.is_finished() {
                let _ = t.join();
            }
        }
    }

    /// Write page `offset` of the parameters' JSON into `resp`; `false` if the offset is
    /// not a whole number of bytes within the text.
    fn params_page(&self, offset: f64, resp: &mut Response) -> bool {
        let text = self.params_json.as_bytes();
        if !(offset >= 0.0 && offset.fract() == 0.0 && offset <= text.len() as f64) {
            return false;
        }
        let page = &text[offset as usize..text.len().min(offset as usize + PARAMS_PAGE)];
        let words = resp.jacobian.iter_mut().chain(resp.var_grad.iter_mut());
        for (w, chunk) in words.zip(page.chunks(8)) {
            let mut b = [0u8; 8];
            b[..chunk.len()].copy_from_slice(chunk);
            *w = f64::from_le_bytes(b);
        }
        resp.text_len = text.len() as u32;
        true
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

    /// Whether a request must be held until its stream has been processed further.
    pub(crate) fn must_wait(&self, r: &Request) -> bool {
        r.stream_id != 0 && self.stream_seq(r) < r.min_learned_seq && !self.refused_at_once(r)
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
                Some(_) => false,
            }
    }

    /// Answer `r` into `resp`, the response loaned in shared memory (default-initialised), in
    /// place.
    pub(crate) fn answer(&mut self, r: &Request, resp: &mut Response) {
        let (dx, dy) = (self.model.input_dim(), self.model.output_dim());
        let stream_seq = self.stream_seq(r);
        let kind = Kind::from_u32(r.kind);
        let snapshot_ok =
            r.version == PROTOCOL_VERSION && kind == Some(Kind::Snapshot) && self.snapshot(false);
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
                Some(Kind::Reset) => {
                    self.model.reset();
                    // Nothing learned before the reset may come back with a refit.
                    self.end_refit();
                    self.reservoir.clear();
                    Status::Ok
                }
                Some(Kind::Fit) => match self.start_refit() {
                    Ok(()) => Status::Ok,
                    Err(e) => {
                        tracing::warn!(error = %e, "fit request refused");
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
    /// `held` is how long the request waited for its stream (zero if answered on arrival).
    pub(crate) fn reply(
        &mut self,
        active: ActiveReq,
        r: &Request,
        received: Instant,
        held: Duration,
        timed_out: bool,
    ) {
        if let Ok(mut slot) = active.loan() {
            let out = slot.payload_mut();
            out.held_ns = held.as_nanos() as u64;
            out.learn_ns = self.streams.get(&r.stream_id).map_or(0, |st| st.learn_ns);
            if timed_out {
                self.timeout_into(r, out);
            } else {
                self.answer(r, out);
            }
            let ns = received.elapsed().as_nanos() as u64;
            out.server_ns = ns;
            self.request_ns.saturating_record(ns.max(1));
            let _ = slot.send();
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
    use super::*;

    use crate::snapshot::tests::small;

    fn state() -> State {
        let (model, _) = small();
        State {
            ws: Workspace::new(&model),
            model,
            streams: HashMap::new(),
            counters: Counters::default(),
            started: Instant::now(),
            snapshot: None,
            writer: None,
            request_ns: hdrhistogram::Histogram::new_with_bounds(1, 60_000_000_000, 3).unwrap(),
            wait_mode: 0,
            gap_log: GapLog::default(),
            max_streams: 3,
            fit: FitConfig::default(),
            reservoir: Reservoir::new(2, 1, 100),
            refit: None,
            fitted: false,
            auto_fit_started: false,
            ended: None,
            params_json: String::new(),
        }
    }

    fn sample(stream_id: u64, seq: u64) -> Sample {
        let mut s = Sample {
            version: PROTOCOL_VERSION,
            dx: 2,
            dy: 1,
            stream_id,
            seq,
            ..Sample::default()
        };
        s.x[0] = 0.3;
        s
    }

    #[test]
    fn stream_counters_saturate_instead_of_wrapping() {
        let mut st = state();
        st.on_sample(&sample(5, 1));
        st.on_sample(&sample(5, u64::MAX));
        assert_eq!(st.counters.dropped, u64::MAX - 2);
        assert_eq!(st.streams[&5].seq, u64::MAX);
        // Past the end: no gap can be computed, nothing wraps or panics.
        st.on_sample(&sample(5, u64::MAX));
        st.on_sample(&sample(5, 3));
        st.on_sample(&sample(6, u64::MAX));
        assert_eq!(st.counters.dropped, u64::MAX);
        assert_eq!(st.counters.received, 5);
    }

    #[test]
    fn duplicates_are_counted_and_not_learned() {
        let mut st = state();
        let learned0 = st.model.learned();
        for seq in [1u64, 2, 2, 1, 0, 3, 3] {
            st.on_sample(&sample(5, seq));
        }
        assert_eq!(st.counters.duplicates, 4);
        assert_eq!(st.counters.learned, 3);
        assert_eq!(st.model.learned(), learned0 + 3);
        assert_eq!(st.streams[&5].seq, 3);
        assert_eq!(st.counters.dropped, 0);
        // Stream 0 names no stream: any order is learned.
        for seq in [0u64, 0, 7, 1] {
            st.on_sample(&sample(0, seq));
        }
        assert_eq!((st.counters.duplicates, st.counters.learned), (4, 7));
        assert_eq!(st.counters.received, 11);
        assert_eq!(st.counters_only().duplicates, 4);
    }

    #[test]
    fn the_stream_table_keeps_the_most_recent_streams_within_its_cap() {
        // `state()` caps the table at 3 streams.
        let mut st = state();
        for id in 1..=3u64 {
            st.on_sample(&sample(id, 1));
        }
        st.on_sample(&sample(1, 2)); // stream 1 is now the most recent
        st.on_sample(&sample(4, 1)); // evicts stream 2, the least recent
        assert_eq!(st.streams.len(), 3);
        assert!(!st.streams.contains_key(&2));
        assert_eq!(st.counters.evicted_streams, 1);
        for id in 5..1005u64 {
            st.on_sample(&sample(id, 1));
        }
        assert_eq!(st.streams.len(), 3);
        assert_eq!(st.counters.evicted_streams, 1001);
        let mut kept: Vec<u64> = st.streams.keys().copied().collect();
        kept.sort_unstable();
        assert_eq!(kept, [1002, 1003, 1004]);
        // An evicted stream that sends again starts afresh: not a duplicate, and the samples
        // it sent before its eviction are not counted missing.
        st.on_sample(&sample(2, 1));
        st.on_sample(&sample(1, 9));
        assert_eq!(st.counters.duplicates, 0);
        assert_eq!(st.counters.dropped, 0);
        assert_eq!(st.counters_only().evicted_streams, 1003);
    }

    /// Allocations are counted per thread (lsogp-testkit), so tests running in parallel do
    /// not disturb each other.
    #[global_allocator]
    static GLOBAL: lsogp_testkit::alloc::Counting = lsogp_testkit::alloc::Counting;

    fn row(i: usize) -> ([f64; 2], [f64; 1]) {
        let x = [(i as f64 * 0.61).sin() * 2.0, (i as f64 * 1.37).cos() * 2.0];
        (
            x,
            [(x[0] * 1.3).sin() + 0.5 * x[1] + 0.01 * (i as f64 * 7.7).sin()],
        )
    }

    /// Poll until the refit swaps or fails (30 s at most).
    fn until_done(st: &mut State) {
        let end = Instant::now() + Duration::from_secs(30);
        while st.refit.is_some() {
            st.poll_refit();
            assert!(Instant::now() < end, "the refit did not finish");
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    #[test]
    fn a_refit_swaps_in_the_model_a_direct_build_with_the_fitted_parameters_gives() {
        let mut st = state();
        st.model = Lsogp::new(
            lsogp::Params {
                r_max: 12,
                precision: lsogp::Precision::Isotropic(30.0),
                ..lsogp::Params::new(2, 1)
            }
            .check()
            .unwrap(),
        );
        st.ws = Workspace::new(&st.model);
        st.fit.settings.restarts = 1;
        let rows: Vec<_> = (0..160).map(row).collect();
        for (i, (x, y)) in rows[..80].iter().enumerate() {
            st.learn_row(1, i as u64 + 1, Some((x, y)));
        }
        st.start_refit().unwrap();
        assert_eq!(st.start_refit(), Err(RefitError::Running));
        // Samples that arrive during the refit are learned by both models.
        for (i, (x, y)) in rows[80..].iter().enumerate() {
            st.learn_row(1, i as u64 + 81, Some((x, y)));
            st.poll_refit();
        }
        until_done(&mut st);
        assert!(st.fitted, "the refit did not swap");
        let fitted: serde_json::Value = serde_json::from_str(&st.params_json).unwrap();
        assert_eq!(fitted["fitted"], true);
        let params: lsogp::Params = serde_json::from_value(fitted).unwrap();
        assert_ne!(params.precision, lsogp::Precision::Isotropic(30.0));
        let mut direct = Lsogp::new(params.check().unwrap());
        for (x, y) in &rows {
            direct.learn(x, y).unwrap();
        }
        assert_eq!(st.model.learned(), 160);
        let mut ws = Workspace::new(&direct);
        for i in 0..25 {
            let q = [(i as f64 * 0.3).sin() * 2.0, (i as f64 * 0.7).cos()];
            let (mut a, mut av, mut b, mut bv) = ([0.0], [0.0], [0.0], [0.0]);
            st.model.predict(&q, &mut st.ws, &mut a, &mut av).unwrap();
            direct.predict(&q, &mut ws, &mut b, &mut bv).unwrap();
            assert_eq!(
                (a[0].to_bits(), av[0].to_bits()),
                (b[0].to_bits(), bv[0].to_bits())
            );
        }
        st.stop_refits();
    }

    #[test]
    fn a_reset_abandons_a_refit_and_empties_the_reservoir() {
        let mut st = state();
        for i in 0..60 {
            let (x, y) = row(i);
            st.learn_row(0, 0, Some((&x, &y)));
        }
        let before = st.model.params().params().clone();
        st.start_refit().unwrap();
        let mut resp = Response::default();
        let reset = Request {
            kind: Kind::Reset as u32,
            ..Request::default()
        };
        st.answer(&reset, &mut resp);
        assert_eq!(resp.status, Status::Ok as u32);
        assert!(st.refit.is_none() && st.reservoir.len() == 0);
        assert_eq!(st.model.params().params(), &before);
        // Nothing to fit on now: refused, as a `Fit` request.
        let fit = Request {
            kind: Kind::Fit as u32,
            ..Request::default()
        };
        st.answer(&fit, &mut resp);
        assert_eq!(resp.status, Status::Failed as u32);
        assert!(!st.fitted);
        st.stop_refits();
    }

    #[test]
    fn params_pages_carry_the_json_and_bad_offsets_are_refused() {
        let mut st = state();
        st.params_json = params_json(&st.model, false);
        let mut got = Vec::new();
        let mut resp = Response::default();
        loop {
            let req = Request {
                kind: Kind::Params as u32,
                x: std::array::from_fn(|i| if i == 0 { got.len() as f64 } else { 0.0 }),
                ..Request::default()
            };
            st.answer(&req, &mut resp);
            assert_eq!(resp.status, Status::Ok as u32);
            let total = resp.text_len as usize;
            let n = (total - got.len()).min(PARAMS_PAGE);
            let bytes: Vec<u8> = resp
                .jacobian
                .iter()
                .chain(resp.var_grad.iter())
                .flat_map(|w| w.to_le_bytes())
                .take(n)
                .collect();
            got.extend(bytes);
            if got.len() >= total {
                break;
            }
        }
        let v: serde_json::Value = serde_json::from_slice(&got).unwrap();
        assert_eq!(
            (v["input-dim"].as_u64(), v["fitted"].as_bool()),
            (Some(2), Some(false))
        );
        for bad in [-1.0, 0.5, f64::NAN, 1e12] {
            let req = Request {
                kind: Kind::Params as u32,
                x: std::array::from_fn(|i| if i == 0 { bad } else { 0.0 }),
                ..Request::default()
            };
            st.answer(&req, &mut resp);
            assert_eq!(resp.status, Status::BadInput as u32, "offset {bad}");
        }
    }

    #[test]
    fn keeping_samples_for_a_refit_does_not_allocate() {
        let mut st = state();
        for i in 0..200 {
            let (x, y) = row(i);
            st.learn_row(0, 0, Some((&x, &y)));
        }
        st.start_refit().unwrap();
        let before = lsogp_testkit::alloc::allocs();
        for i in 200..1200 {
            let (x, y) = row(i);
            st.keep(&x, &y);
        }
        assert_eq!(
            lsogp_testkit::alloc::allocs() - before,
            0,
            "reservoir and backlog allocated"
        );
        st.stop_refits();
    }

    #[test]
    fn gap_warnings_are_at_most_one_a_second() {
        let mut log = GapLog::default();
        let logged = (0..100_000u64).filter(|&i| log.note(1, i % 7 + 1)).count();
        assert_eq!(logged, 1, "a flood within a second logs one line");
        assert!(
            log.gaps > 0 && log.missing > 0,
            "the rest is summed for the next line"
        );
        log.last = log.last.map(|t| t - Duration::from_secs(2));
        assert!(log.note(1, 1));
        assert_eq!((log.gaps, log.missing), (0, 0));
    }
}
