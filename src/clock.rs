//! Time sources for the pilot loop.
//!
//! In flight the pilot runs on [`MonotonicClock`] (never jumps, unaffected by NTP). In lockstep
//! SITL it runs on [`SimClock`], which the link and the camera advance from the flight stack's
//! `time_boot_ms` and the frames' `X-Timestamp`, so the whole pilot sees simulated time and a
//! rollout is deterministic however fast the host is.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

/// A source of seconds since an arbitrary, fixed origin. Never goes backwards.
pub trait Clock: Send + Sync {
    /// Seconds since the clock's origin.
    fn now_s(&self) -> f64;
}

impl<C: Clock + ?Sized> Clock for Arc<C> {
    fn now_s(&self) -> f64 {
        (**self).now_s()
    }
}

impl<C: Clock + ?Sized> Clock for &C {
    fn now_s(&self) -> f64 {
        (**self).now_s()
    }
}

/// Wall-time monotonic clock (`std::time::Instant`), origin at construction.
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock {
    origin: Instant,
}

impl MonotonicClock {
    /// A clock reading 0 now.
    pub fn new() -> Self {
        MonotonicClock {
            origin: Instant::now(),
        }
    }
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for MonotonicClock {
    fn now_s(&self) -> f64 {
        self.origin.elapsed().as_secs_f64()
    }
}

/// Lockstep clock: microseconds of simulated time, advanced by whoever observes the simulation's
/// time (telemetry `time_boot_ms`, frame capture stamps). Advancing is monotonic: a stamp older
/// than the current time is ignored, so late or reordered packets cannot move time backwards.
/// Shared between threads as `Arc<SimClock>`; lock-free.
#[derive(Debug, Default)]
pub struct SimClock {
    us: AtomicU64,
}

impl SimClock {
    /// A clock at t = 0.
    pub fn new() -> Self {
        SimClock {
            us: AtomicU64::new(0),
        }
    }

    /// Advances to `ms` milliseconds (a MAVLink `time_boot_ms`), never backwards.
    pub fn advance_to_ms(&self, ms: u32) {
        self.advance_to_us(u64::from(ms) * 1000);
    }

    /// Advances to `us` microseconds, never backwards.
    pub fn advance_to_us(&self, us: u64) {
        self.us.fetch_max(us, Ordering::AcqRel);
    }

    /// Advances to `t_s` seconds (e.g. a frame's `X-Timestamp`); negative or non-finite stamps
    /// are ignored.
    pub fn advance_to_s(&self, t_s: f64) {
        if t_s.is_finite() && t_s >= 0.0 {
            // Round to the nearest microsecond; saturates at u64::MAX for absurd stamps.
            self.advance_to_us((t_s * 1e6).round() as u64);
        }
    }

    /// Current time in microseconds.
    pub fn now_us(&self) -> u64 {
        self.us.load(Ordering::Acquire)
    }

    /// Current time as a MAVLink `time_boot_ms` (wraps after 49.7 days like the field itself).
    pub fn now_ms_u32(&self) -> u32 {
        (self.now_us() / 1000) as u32
    }
}

impl Clock for SimClock {
    fn now_s(&self) -> f64 {
        self.now_us() as f64 * 1e-6
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_clock_starts_near_zero_and_never_decreases() {
        let c = MonotonicClock::new();
        let mut last = c.now_s();
        assert!((0.0..1.0).contains(&last));
        for _ in 0..1000 {
            let t = c.now_s();
            assert!(t >= last);
            last = t;
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
        assert!(c.now_s() >= last + 0.004);
    }

    #[test]
    fn sim_clock_advances_and_never_goes_back() {
        let c = SimClock::new();
        assert_eq!(c.now_s(), 0.0);
        c.advance_to_ms(1500);
        assert_eq!(c.now_us(), 1_500_000);
        assert_eq!(c.now_s(), 1.5);
        c.advance_to_ms(1000); // late packet
        assert_eq!(c.now_s(), 1.5);
        c.advance_to_s(1.2345678);
        assert_eq!(c.now_us(), 1_500_000);
        c.advance_to_s(2.0000015);
        assert_eq!(c.now_us(), 2_000_002); // rounded to the nearest microsecond
        c.advance_to_s(f64::NAN);
        c.advance_to_s(-5.0);
        c.advance_to_s(f64::NEG_INFINITY);
        assert_eq!(c.now_us(), 2_000_002);
        assert_eq!(c.now_ms_u32(), 2000);
        c.advance_to_ms(u32::MAX);
        assert_eq!(c.now_us(), u64::from(u32::MAX) * 1000);
    }

    #[test]
    fn sim_clock_shared_between_threads_is_monotonic() {
        let c = Arc::new(SimClock::new());
        let writers: Vec<_> = (0..4u32)
            .map(|k| {
                let c = Arc::clone(&c);
                std::thread::spawn(move || {
                    for i in 0..10_000u32 {
                        // Interleaved, partly out-of-order stamps from four sources.
                        c.advance_to_ms(i * 4 + (3 - k));
                    }
                })
            })
            .collect();
        let reader = {
            let c = Arc::clone(&c);
            std::thread::spawn(move || {
                let mut last = 0.0;
                for _ in 0..20_000 {
                    let t = c.now_s();
                    assert!(t >= last);
                    last = t;
                }
            })
        };
        for w in writers {
            w.join().unwrap();
        }
        reader.join().unwrap();
        assert_eq!(c.now_ms_u32(), 9_999 * 4 + 3);
        let dynclock: Arc<dyn Clock> = c;
        assert!((dynclock.now_s() - 39.999).abs() < 1e-9);
    }
}
