//! `impl Learner for Client`: samples and queries through the client's ports, and the seam's
//! optional parts: the last query's timing from the service's answer, the model size from
//! `stats`, attachment (with the dead-node clean-up after timeouts), resync and SIGINT/SIGTERM.

use std::time::{Duration, Instant};

use lsogp::{Estimate, Learner, ModelSize, QueryTiming};

use crate::error::{ipc, ClientError};
use crate::wire::{self, Kind, PROTOCOL_VERSION};
use crate::Client;

impl Learner for Client {
    type LearnError = ClientError;
    type QueryError = ClientError;

    fn input_dim(&self) -> usize {
        self.dims.0
    }

    fn output_dim(&self) -> usize {
        self.dims.1
    }

    fn learn(&mut self, x: &[f64], y: &[f64]) -> Result<u64, ClientError> {
        let (dx, dy) = self.dims;
        // The model's own check, so the client refuses what the model would (a refused
        // sample takes no sequence number, as in process).
        // (The dimensions are within the wire limits: checked at connect and resync.)
        lsogp::check_sample(x, y, dx, dy)?;
        let Some(publisher) = &self.publisher else {
            return Err(ClientError::ControlConnection("learn"));
        };
        // Loaned in shared memory (default-initialised) and filled in place.
        let mut sample = publisher.loan().map_err(ipc)?;
        let s = sample.payload_mut();
        s.version = PROTOCOL_VERSION;
        s.dx = dx as u32;
        s.dy = dy as u32;
        s.stream_id = self.stream_id;
        s.seq = self.seq + 1;
        s.timestamp_ns = self.epoch.elapsed().as_nanos() as u64;
        s.x[..dx].copy_from_slice(x);
        s.y[..dy].copy_from_slice(y);
        sample.send().map_err(ipc)?;
        self.notify(wire::EVENT_SAMPLE);
        self.seq += 1;
        Ok(self.seq)
    }

    fn predict(
        &mut self,
        x: &[f64],
        min_learned_seq: Option<u64>,
        out: &mut Estimate,
    ) -> Result<(), ClientError> {
        self.query(Kind::Predict, x, min_learned_seq, out)
    }

    fn jacobian(
        &mut self,
        x: &[f64],
        min_learned_seq: Option<u64>,
        out: &mut Estimate,
    ) -> Result<(), ClientError> {
        self.query(Kind::Jacobian, x, min_learned_seq, out)
    }

    /// From the last response: how long the service held the query, and how long it took to
    /// learn the sample the query waited for.
    fn last_timing(&self) -> QueryTiming {
        QueryTiming {
            held: Duration::from_nanos(self.last.held_ns),
            learn: Duration::from_nanos(self.last.learn_ns),
        }
    }

    /// A `stats` round trip, with the per-call timeout raised to at least a second for it.
    fn fetch_model_size(&mut self) -> Result<Option<ModelSize>, ClientError> {
        let s = self.slow_stats()?;
        Ok(Some(ModelSize {
            leaves: s.leaves as usize,
            basis_points: s.basis_points as usize,
        }))
    }

    /// From a `stats` round trip (the per-call timeout raised to at least a second for it).
    fn surprise(&mut self) -> Result<Option<lsogp::Surprise>, ClientError> {
        let s = self.slow_stats()?;
        Ok(Some(surprise_of(&s)))
    }

    /// [`Client::service_available`]; after calls that timed out for 100 ms without an
    /// answer, first removes dead nodes ([`crate::cleanup_dead_nodes`], once per episode of
    /// timeouts and at most once a second: it scans every node), so that a learner killed
    /// with `kill -9` is seen as gone.
    fn available(&mut self) -> bool {
        let now = Instant::now();
        if self.timed_out
            && now.duration_since(self.last_answer) >= Duration::from_millis(100)
            && self
                .last_cleanup
                .is_none_or(|c| now.duration_since(c) >= Duration::from_secs(1))
        {
            // Once per episode of timeouts: a loop that waits for a service to come back calls
            // this every tick, and the next service's start removes dead nodes itself.
            self.last_cleanup = Some(now);
            self.timed_out = false;
            crate::cleanup_dead_nodes();
        }
        self.service_available()
    }

    fn resync(&mut self) -> Result<(), ClientError> {
        Client::resync(self)
    }

    fn stop_requested(&self) -> bool {
        self.termination_requested()
    }

    fn call_timeout(&self) -> Option<Duration> {
        Some(self.timeout)
    }

    fn set_call_timeout(&mut self, timeout: Duration) {
        self.timeout = timeout;
    }
}

impl Client {
    /// [`Client::stats`] with the per-call timeout raised to at least a second (a stats
    /// answer walks the tree).
    fn slow_stats(&mut self) -> Result<crate::wire::WireStats, ClientError> {
        let saved = self.timeout;
        self.timeout = saved.max(Duration::from_secs(1));
        let stats = self.stats();
        self.timeout = saved;
        stats
    }
}

/// The model's surprise gauge from a `stats` answer (every transport).
pub(crate) fn surprise_of(s: &crate::wire::WireStats) -> lsogp::Surprise {
    lsogp::Surprise {
        recent: s.surprise_recent,
        long: s.surprise_long,
        last: s.surprise_last,
        worst_leaf: s.surprise_worst_leaf,
        surprised_leaves: s.surprised_leaves as usize,
        forgetting_steps: s.forgetting_steps,
        model_forgets: s.model_forgets,
    }
}
