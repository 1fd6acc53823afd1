//! The service state's share of a refit (module `crate::refit`): every learned sample into
//! the reservoir and onto the backlog, `--fit-after`, starting, polling and ending refits, and
//! the parameters' JSON that `Params` requests page through.

use lsogp::Lsogp;
use lsogp_client::wire::{Response, PARAMS_PAGE};

use super::State;
use crate::refit::{Progress, Refit, RefitError};

/// The parameters of `model` as JSON with the TOML's keys, plus `"fitted"`.
pub(crate) fn params_json(model: &Lsogp, fitted: bool) -> String {
    let mut v = serde_json::to_value(model.params().params()).unwrap_or_default();
    if let Some(o) = v.as_object_mut() {
        o.insert("fitted".into(), fitted.into());
    }
    v.to_string()
}

impl State {
    /// A sample the model learned: into the reservoir, onto the backlog of a refit in flight;
    /// `--fit-after` starts its fit here.
    pub(super) fn keep(&mut self, x: &[f64], y: &[f64]) {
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
                match self.start_refit() {
                    Ok(()) => self.auto_fit_started = true,
                    // A fit asked for by a client runs or just ran: tried again with a
                    // later sample (one that swaps in sets `fitted`, and this one is moot).
                    Err(RefitError::Running | RefitError::TooSoon { .. }) => {}
                    Err(e) => {
                        self.auto_fit_started = true;
                        tracing::warn!(error = %e, "--fit-after: the fit did not start");
                    }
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
        // One start a second at most: a client asking for fit after fit on a small reservoir
        // would otherwise start (and log) hundreds a second.
        let now = std::time::Instant::now();
        let wait = self.limits.fit_wait(now);
        if !wait.is_zero() {
            return Err(RefitError::TooSoon {
                wait_ms: wait.as_millis() as u64,
            });
        }
        let unseen = self.model.learned() > self.reservoir.seen();
        if unseen && self.limits.reservoir_gap.allow(now).is_some() {
            tracing::warn!(
                model = self.model.learned(),
                reservoir = self.reservoir.seen(),
                "the model has learned samples the reservoir never saw (restored from a snapshot without one, or learned before a reset of the reservoir): the rebuilt model learns only the reservoir's"
            );
        }
        let r = match Refit::start(
            &self.reservoir,
            self.model.params().params().clone(),
            self.fit.settings.clone(),
            self.model.stats().heap_bytes,
        ) {
            Ok(r) => r,
            Err(e) => {
                // A fit refused for memory counts as started for the rate limit: a flood of
                // requests then reads the memory limits once a second, not once a request.
                if matches!(e, RefitError::Memory { .. }) {
                    self.limits.fit_started = Some(now);
                }
                return Err(e);
            }
        };
        tracing::info!(
            samples = self.reservoir.len(),
            max_points = self.fit.settings.max_points,
            "fitting the hyperparameters on a helper thread (the model in force keeps serving)"
        );
        self.refit = Some(r);
        self.limits.fit_started = Some(now);
        Ok(())
    }

    /// End the refit in flight, keeping its thread to join later. The thread an earlier
    /// refit left is joined if it has ended, else let go (an abandoned fit cannot be cut
    /// short: it ends with its current search), so this never blocks the loop.
    pub(super) fn end_refit(&mut self) {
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
                    length_scales = ?f.params.precision.length_scales(),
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
                // The journal cannot replay a swap: a snapshot of the new model, as soon as
                // the writer is free, becomes the journal's base.
                self.snapshot_due = self.writer.is_some();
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

    /// Whether `offset` is a byte offset into the parameters' text: a whole number from 0
    /// to its length (checked before a params request is held, and again when answered).
    pub(super) fn params_offset_ok(&self, offset: f64) -> bool {
        offset >= 0.0 && offset.fract() == 0.0 && offset <= self.params_json.len() as f64
    }

    /// Write page `offset` of the parameters' JSON into `resp`; `false` if the offset is
    /// not a whole number of bytes within the text.
    pub(super) fn params_page(&self, offset: f64, resp: &mut Response) -> bool {
        let text = self.params_json.as_bytes();
        if !self.params_offset_ok(offset) {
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
}
