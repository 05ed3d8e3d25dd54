//! Latency statistics: fixed memory, no allocation per sample.

use super::*;


const HIST_BINS: usize = 1024;
const HIST_BINS_PER_DECADE: f64 = 128.0;
/// Lowest bin edge, ms (1 µs).
const HIST_MIN_LOG10_MS: f64 = -3.0;

/// Log-spaced latency histogram: 1 µs .. 100 s in 1024 bins (1.8 % wide), exact count, mean and
/// max. Percentiles are bin centres (clamped to the exact max).
#[derive(Clone)]
pub struct LatencyHistogram {
    bins: Box<[u32; HIST_BINS]>,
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
    /// An empty histogram (its one allocation).
    pub fn new() -> Self {
        LatencyHistogram {
            bins: Box::new([0; HIST_BINS]),
            count: 0,
            sum_ms: 0.0,
            max_ms: 0.0,
        }
    }

    /// Adds one sample in ms (non-finite or negative samples are ignored).
    pub fn record_ms(&mut self, ms: f64) {
        if !ms.is_finite() || ms < 0.0 {
            return;
        }
        let b = ((ms.max(1e-12).log10() - HIST_MIN_LOG10_MS) * HIST_BINS_PER_DECADE).floor();
        let b = if b.is_finite() {
            b.clamp(0.0, (HIST_BINS - 1) as f64) as usize
        } else {
            0
        };
        self.bins[b] = self.bins[b].saturating_add(1);
        self.count += 1;
        self.sum_ms += ms;
        self.max_ms = self.max_ms.max(ms);
    }

    /// The value below which a fraction `q` of the samples lie, ms (`None` when empty).
    pub fn quantile_ms(&self, q: f64) -> Option<f64> {
        if self.count == 0 {
            return None;
        }
        let rank = ((q.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).max(1);
        let mut acc = 0u64;
        for (i, &n) in self.bins.iter().enumerate() {
            acc += u64::from(n);
            if acc >= rank {
                let centre =
                    10f64.powf((i as f64 + 0.5) / HIST_BINS_PER_DECADE + HIST_MIN_LOG10_MS);
                return Some(centre.min(self.max_ms));
            }
        }
        Some(self.max_ms)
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
    /// Median (bin resolution 1.8 %).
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

