//! What one client can make the service do per second, bounded: log lines about refused
//! requests (at most one a second per kind, with the count of the others), fits started on
//! request (at most one a second), and snapshots written on request (a token bucket: a few
//! at once, then one every [`SNAPSHOT_REQUEST_PERIOD`]). A flood of requests then costs the
//! log, the disk and the learning thread a bounded amount, whatever its rate.

use std::time::{Duration, Instant};

/// Snapshots that requests may start back to back before the rate limit applies.
pub(crate) const SNAPSHOT_REQUEST_BURST: f64 = 3.0;
/// One more snapshot may be started on request per this period once the burst is spent.
pub(crate) const SNAPSHOT_REQUEST_PERIOD: Duration = Duration::from_secs(2);
/// The shortest time between two fits started on request.
pub(crate) const FIT_REQUEST_PERIOD: Duration = Duration::from_secs(1);

/// The limits, kept in the service state.
#[derive(Debug)]
pub(crate) struct Limits {
    /// "fit request refused" lines: for want of memory (so that line, which says how much
    /// was needed, is never hidden behind the others), and for any other reason.
    pub(crate) fit_no_memory: RateLog,
    pub(crate) fit_refused: RateLog,
    /// "the model has learned samples the reservoir never saw", said as a fit is tried.
    pub(crate) reservoir_gap: RateLog,
    /// When the last fit started (on request or by `--fit-after`).
    pub(crate) fit_started: Option<Instant>,
    /// Snapshots requests may start.
    pub(crate) snapshot_requests: TokenBucket,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            fit_no_memory: RateLog::default(),
            fit_refused: RateLog::default(),
            reservoir_gap: RateLog::default(),
            fit_started: None,
            snapshot_requests: TokenBucket::new(SNAPSHOT_REQUEST_BURST, SNAPSHOT_REQUEST_PERIOD),
        }
    }
}

impl Limits {
    /// Time left before a fit may start on request (zero: it may now).
    pub(crate) fn fit_wait(&self, now: Instant) -> Duration {
        self.fit_started.map_or(Duration::ZERO, |t| {
            FIT_REQUEST_PERIOD.saturating_sub(now.saturating_duration_since(t))
        })
    }
}

/// A log line allowed at most once a second; the events in between are counted and the
/// count goes with the next line.
#[derive(Debug, Default)]
pub(crate) struct RateLog {
    last: Option<Instant>,
    suppressed: u64,
}

impl RateLog {
    /// An event to log at `now`: `Some(n)` if a line may be written, `n` the events not
    /// logged since the last line; `None` if this one is only counted.
    pub(crate) fn allow(&mut self, now: Instant) -> Option<u64> {
        if self
            .last
            .is_some_and(|t| now.saturating_duration_since(t) < Duration::from_secs(1))
        {
            self.suppressed = self.suppressed.saturating_add(1);
            return None;
        }
        self.last = Some(now);
        Some(std::mem::take(&mut self.suppressed))
    }

    /// Move the last line `by` into the past (tests: a second passing without waiting).
    #[cfg(test)]
    pub(crate) fn age(&mut self, by: Duration) {
        self.last = self.last.and_then(|t| t.checked_sub(by));
    }
}

/// A token bucket: up to `burst` tokens, one more every `period`.
#[derive(Debug)]
pub(crate) struct TokenBucket {
    tokens: f64,
    burst: f64,
    period: Duration,
    at: Option<Instant>,
}

impl TokenBucket {
    /// A full bucket.
    pub(crate) fn new(burst: f64, period: Duration) -> Self {
        Self {
            tokens: burst,
            burst,
            period,
            at: None,
        }
    }

    fn refill(&mut self, now: Instant) {
        if let Some(t) = self.at {
            let earned = now.saturating_duration_since(t).as_secs_f64() / self.period.as_secs_f64();
            self.tokens = (self.tokens + earned).min(self.burst);
        }
        self.at = Some(now);
    }

    /// Whether a token is there at `now`, without taking it.
    pub(crate) fn ready(&mut self, now: Instant) -> bool {
        self.refill(now);
        self.tokens >= 1.0
    }

    /// Take a token at `now` if there is one.
    pub(crate) fn take(&mut self, now: Instant) -> bool {
        if self.ready(now) {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rate_log_writes_one_line_a_second_with_the_count() {
        let t0 = Instant::now();
        let mut log = RateLog::default();
        assert_eq!(log.allow(t0), Some(0));
        for i in 1..1000 {
            assert_eq!(log.allow(t0 + Duration::from_micros(i)), None);
        }
        assert_eq!(log.allow(t0 + Duration::from_millis(1000)), Some(999));
        assert_eq!(log.allow(t0 + Duration::from_millis(1500)), None);
        assert_eq!(log.allow(t0 + Duration::from_millis(2100)), Some(1));
    }

    #[test]
    fn a_token_bucket_allows_its_burst_then_one_a_period() {
        let t0 = Instant::now();
        let mut b = TokenBucket::new(3.0, Duration::from_secs(2));
        // A flood of 10 000 requests over 10 s: the burst, then one each 2 s.
        let taken = (0..10_000)
            .filter(|&i| b.take(t0 + Duration::from_millis(i)))
            .count();
        assert_eq!(taken, 3 + 4, "{taken} taken in 10 s");
        // Idle long enough, the bucket is full again, never fuller.
        let later = t0 + Duration::from_secs(100);
        assert_eq!((0..10).filter(|_| b.take(later)).count(), 3);
    }

    #[test]
    fn a_fit_waits_a_period_after_the_last() {
        let t0 = Instant::now();
        let mut l = Limits::default();
        assert_eq!(l.fit_wait(t0), Duration::ZERO);
        l.fit_started = Some(t0);
        assert_eq!(
            l.fit_wait(t0 + Duration::from_millis(400)),
            Duration::from_millis(600)
        );
        assert_eq!(l.fit_wait(t0 + FIT_REQUEST_PERIOD), Duration::ZERO);
    }
}
