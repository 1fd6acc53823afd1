//! The surprise a local model keeps of the samples it learns (see [`crate::sogp`], "Surprise
//! and forgetting"): two exponential averages of each sample's squared standardised residual
//! and the change detector of [`crate::Forgetting::Auto`] on them.

/// A leaf's surprise at the samples it learns: exponential averages of the squared
/// standardised residual `z² = (1/d_y) Σⱼ (yⱼ − μⱼ)²/(σⱼ² + σ_εⱼ²)` of each sample it assessed,
/// before learning it (1 on average for a calibrated model). See the module docs.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "kebab-case"))]
pub(crate) struct Surprise {
    /// Average `z²` over the last `surprise_window` samples since the last back-to-prior step
    /// (exponential).
    pub recent: f64,
    /// Average `z²` over the last `surprise_reference` samples (exponential).
    pub long: f64,
    /// `z²` of the last sample assessed.
    pub last: f64,
    /// Samples observed.
    pub seen: u64,
    /// Samples observed since the last back-to-prior step (the recent average restarts there).
    pub since: u64,
    /// Back-to-prior steps taken.
    pub forgets: u64,
}

impl Surprise {
    /// Take one sample's `z²` into the averages (a non-finite one is ignored). The first
    /// samples are averaged evenly, so an average starts at its data, not at 0.
    pub fn observe(&mut self, z2: f64, window: u32, reference: u32) {
        if !z2.is_finite() {
            return;
        }
        self.seen += 1;
        self.since += 1;
        self.recent += (z2 - self.recent) / (self.since as f64).min(f64::from(window));
        self.long += (z2 - self.long) / (self.seen as f64).min(f64::from(reference));
        self.last = z2;
    }

    /// [`crate::Forgetting::Auto`]'s change detector: a full window since the last step, and
    /// a recent average above `threshold` times the long-run level. The level is the leaf's
    /// own, not 1 (see [`crate::Params::surprise_threshold`]).
    pub fn fires(&self, threshold: f64, window: u32) -> bool {
        self.since >= u64::from(window) && self.high(threshold)
    }

    /// Whether the recent average exceeds `threshold` times the long-run level now.
    pub fn high(&self, threshold: f64) -> bool {
        self.seen > 0 && self.recent > threshold * self.long
    }
}
