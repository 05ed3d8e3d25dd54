//! Latency statistics: fixed memory, no allocation per sample. The quantiles come from an
//! HdrHistogram (the `hdrhistogram` crate: 1 µs .. 100 s at 2 significant digits, one allocation
//! of about 22 KB when made, none per sample); count, mean and max are kept exactly beside it.

use super::*;

use hdrhistogram::Histogram;

/// Lowest discernible value, µs.
const HIST_LOWEST_US: u64 = 1;
/// Highest trackable value, µs (100 s; larger samples are recorded as this).
const HIST_HIGHEST_US: u64 = 100_000_000;
/// Significant decimal digits kept (value resolution better than 1 %).
const HIST_SIGFIG: u8 = 2;

/// Latency histogram of one stage: exact count, mean and max; percentiles to 2 significant
/// digits (the highest value equivalent to the quantile's bucket, clamped to the exact max).
#[derive(Clone)]
pub struct LatencyHistogram {
    hist: Histogram<u64>,
    count: u64,
    sum_ms: f64,
    max_ms: f64,
}

impl fmt::Debug for LatencyHistogram {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "LatencyHistogram({:?})", self.stats())
    }
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl LatencyHistogram {
    /// An empty histogram (its one allocation; made before flight).
    pub fn new() -> Self {
        LatencyHistogram {
            // Constant bounds that satisfy the crate's rules (1 <= low, 2 * low <= high, 0..=5 digits).
            hist: Histogram::new_with_bounds(HIST_LOWEST_US, HIST_HIGHEST_US, HIST_SIGFIG)
                .expect("1 µs .. 100 s at 2 digits is a valid HdrHistogram"),
            count: 0,
            sum_ms: 0.0,
            max_ms: 0.0,
        }
    }

    /// Adds one sample in ms (non-finite or negative samples are ignored; above 100 s counts as 100 s
    /// in the percentiles, exactly in the mean and max).
    pub fn record_ms(&mut self, ms: f64) {
        if !ms.is_finite() || ms < 0.0 {
            return;
        }
        let us = (ms * 1000.0).round().min(HIST_HIGHEST_US as f64) as u64;
        self.hist.saturating_record(us);
        self.count += 1;
        self.sum_ms += ms;
        self.max_ms = self.max_ms.max(ms);
    }

    /// The value below which a fraction `q` of the samples lie, ms (`None` when empty).
    pub fn quantile_ms(&self, q: f64) -> Option<f64> {
        if self.count == 0 {
            return None;
        }
        let us = self.hist.value_at_quantile(q.clamp(0.0, 1.0));
        Some((us as f64 / 1000.0).min(self.max_ms))
    }

    /// Count, mean, p50, p90, p99, max.
    pub fn stats(&self) -> LatencyStats {
        LatencyStats {
            count: self.count,
            mean_ms: if self.count > 0 {
                self.sum_ms / self.count as f64
            } else {
                f64::NAN
            },
            p50_ms: self.quantile_ms(0.50).unwrap_or(f64::NAN),
            p90_ms: self.quantile_ms(0.90).unwrap_or(f64::NAN),
            p99_ms: self.quantile_ms(0.99).unwrap_or(f64::NAN),
            max_ms: if self.count > 0 {
                self.max_ms
            } else {
                f64::NAN
            },
        }
    }
}

/// Latency figures of one stage, ms (NaN when no samples).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatencyStats {
    /// Samples.
    pub count: u64,
    /// Mean.
    pub mean_ms: f64,
    /// Median (resolution better than 1 %).
    pub p50_ms: f64,
    /// 90th percentile.
    pub p90_ms: f64,
    /// 99th percentile.
    pub p99_ms: f64,
    /// Largest sample (exact).
    pub max_ms: f64,
}

/// Latency per stage over a flight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StageSummary {
    /// `policy.infer` (wall time).
    pub infer: LatencyStats,
    /// Failsafe + mapping + safety gate + setpoint build (wall time).
    pub map: LatencyStats,
    /// Frame arrival on this computer to setpoint posted (wall time; includes inference).
    pub total: LatencyStats,
    /// Work per tick (everything but waiting for a frame), wall time.
    pub tick: LatencyStats,
}

