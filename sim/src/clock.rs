//! Time for the loops: the fixed-rate [`Scheduler`] (absolute deadlines `t₀ + k·T`, no
//! drift), and the [`Clock`] a closed loop runs on: immediate (in process, as fast as it
//! goes) or the scheduler (a real-time stream). The benchmarks' paced loads use the same
//! scheduler.
//!
//! The scheduler sleeps until shortly before each deadline and yields for the rest, since the
//! learner shares the cores. An iteration that starts more than one period after its
//! scheduled time is a *deadline miss*; by default the slots it overran are skipped, not
//! bunched up ([`Overrun`]).

use std::time::{Duration, Instant};

use anyhow::{bail, Result};

/// The paper's per-iteration time (Section IV), 20 ms.
pub const PAPER_BOUND: Duration = Duration::from_millis(20);

/// Absolute-deadline scheduler at a fixed period.
#[derive(Debug)]
pub struct Scheduler {
    start: Instant,
    period: Duration,
    next: u64,
    misses: u64,
    skipped: u64,
    spin: Duration,
    overrun: Overrun,
}

/// What a [`Scheduler`] does with the slots an iteration overran.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Overrun {
    /// Skip them: the next slot is the first one still in the future (a control loop: a
    /// command computed late is not sent twice). The default.
    #[default]
    Skip,
    /// Run them at once, one after the other, until the schedule is caught up (a load
    /// generator that must send every sample of its rate).
    CatchUp,
}

impl Scheduler {
    /// Slots at `now + k·period`, `k = 0, 1, …` (a period under 1 µs is raised to 1 µs). The
    /// last `spin` before each deadline is spent yielding instead of sleeping (the sleep's
    /// wake-up is not precise).
    pub fn new(period: Duration, spin: Duration) -> Self {
        Self {
            start: Instant::now(),
            period: period.max(Duration::from_micros(1)),
            next: 0,
            misses: 0,
            skipped: 0,
            spin,
            overrun: Overrun::Skip,
        }
    }

    /// The same schedule with another [`Overrun`] rule.
    pub fn with_overrun(mut self, overrun: Overrun) -> Self {
        self.overrun = overrun;
        self
    }

    /// The period.
    pub fn period(&self) -> Duration {
        self.period
    }

    /// Deadline misses so far: iterations that started more than a period late.
    pub fn misses(&self) -> u64 {
        self.misses
    }

    /// Slots skipped so far because an iteration overran them (no iteration ran in them).
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    /// The next slot's scheduled time.
    pub fn next_deadline(&self) -> Instant {
        self.start + self.slot_offset(self.next)
    }

    fn slot_offset(&self, k: u64) -> Duration {
        Duration::from_nanos((self.period.as_nanos() as u64).saturating_mul(k))
    }

    /// Wait for the next slot and return how late it starts. More than one period late
    /// counts as a miss; with [`Overrun::Skip`] the next slot is then the first one still in
    /// the future, with [`Overrun::CatchUp`] the next one in order.
    pub fn wait(&mut self) -> Duration {
        let due = self.next_deadline();
        let now = Instant::now();
        if due > now + self.spin {
            std::thread::sleep(due - now - self.spin);
        }
        while Instant::now() < due {
            std::thread::yield_now();
        }
        let now = Instant::now();
        let late = now - due;
        if late > self.period && self.overrun == Overrun::Skip {
            self.misses += 1;
            let elapsed = (now - self.start).as_nanos() as u64;
            let next = elapsed / (self.period.as_nanos() as u64).max(1) + 1;
            self.skipped += next.saturating_sub(self.next + 1);
            self.next = next;
        } else {
            if late > self.period {
                self.misses += 1;
            }
            self.next += 1;
        }
        late
    }
}

/// The period of a rate, checked.
pub fn period_of(rate_hz: f64) -> Result<Duration> {
    if !(rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= 100_000.0) {
        bail!("--rate-hz must be in (0, 100000], got {rate_hz}");
    }
    Ok(Duration::from_secs_f64(1.0 / rate_hz))
}

/// Default margin: yield for the last 100 µs before a deadline, since a sleep on this VM
/// wakes 60–100 µs late (`lsogp-sim timer --spin-us 0` against the default shows it). At
/// 1 kHz that costs about 7 % of a core in `sched_yield` (300 µs: 24 %, measured with `time`);
/// `--spin-us` trades it against
/// start-time jitter.
pub const SPIN_MARGIN: Duration = Duration::from_micros(100);

/// What drives a closed loop's iterations.
#[derive(Debug)]
pub enum Clock {
    /// The next iteration starts when the last one ends (in process; nothing is late).
    Immediate,
    /// At the scheduler's slots.
    Fixed(Scheduler),
}

impl Clock {
    /// Wait for the next iteration's start; returns how late it starts.
    pub fn wait(&mut self) -> Duration {
        match self {
            Clock::Immediate => Duration::ZERO,
            Clock::Fixed(s) => s.wait(),
        }
    }

    /// Whether the next iteration would start at or after `end`.
    pub fn next_at_or_after(&self, end: Instant) -> bool {
        match self {
            Clock::Immediate => Instant::now() >= end,
            Clock::Fixed(s) => s.next_deadline() >= end,
        }
    }

    /// `(deadline misses, skipped slots)` so far (zero for [`Clock::Immediate`]).
    pub fn misses(&self) -> (u64, u64) {
        match self {
            Clock::Immediate => (0, 0),
            Clock::Fixed(s) => (s.misses(), s.skipped()),
        }
    }
}
