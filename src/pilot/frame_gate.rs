//! Which received camera frames the loop flies, and whether the camera keeps its rate. Pure: no
//! IO, no clock (times are passed in), no allocation.
//!
//! A frame is judged against the last one flown, by its capture stamp (`X-Timestamp`, or the
//! source's own clock) and sequence number:
//!
//! | received frame | verdict | the loop |
//! |---|---|---|
//! | same sequence number and same stamp | [`Verdict::Duplicate`] | not new: ignored, counted (a resent part must not make a frozen camera look fresh) |
//! | stamped earlier, while the last flown frame is still fresh (age <= `failsafe.stale_frame_s`) | [`Verdict::OutOfOrder`] | not flown, counted: a late or replayed frame would fly an older view of the world |
//! | stamped earlier, once the last flown frame is stale | [`Verdict::ClockReset`] | flown: the camera's clock ran back (a camera restart); the loop follows its new time, counted and said once per reset |
//! | anything else (newer stamp; a repeated sequence number with a newer stamp) | [`Verdict::New`] | flown |
//!
//! A camera whose clock runs back thus costs at most `stale_frame_s` of frames: the stale-frame
//! failsafe holds the vehicle level meanwhile, and the policy flies again when the frames are
//! accepted (one of the flight's `max_recoveries`).
//!
//! [`RateMonitor`] measures the rate of flown frames over windows of [`RATE_WINDOW_S`]; below
//! `1 / stale_frame_s` every frame is stale before the next arrives, so the failsafe holds in
//! every period, and the pilot says why (at most every [`RATE_WARN_EVERY_S`]).

/// What the loop does with a received frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict {
    /// Fly it.
    New,
    /// The last flown frame again (same sequence number and stamp): ignore it.
    Duplicate,
    /// Stamped earlier than the last flown frame, which is still fresh: do not fly it.
    OutOfOrder {
        /// How much earlier, s.
        back_s: f64,
    },
    /// Stamped earlier than the last flown frame, which is stale: the camera's clock ran back;
    /// fly it and follow the new time.
    ClockReset {
        /// How far the clock ran back, s.
        back_s: f64,
    },
}

/// Judges a received frame (`seq`, `capture_s`) against the last flown one (`last_seq`,
/// `last_capture_s`), whose age is `last_age_s` (the failsafe's frame age); `stale_frame_s` is
/// the failsafe's limit. See the module docs.
pub fn judge(last_seq: u64, last_capture_s: f64, seq: u64, capture_s: f64, last_age_s: f64, stale_frame_s: f64) -> Verdict {
    if seq == last_seq && capture_s == last_capture_s {
        return Verdict::Duplicate;
    }
    // Compared so that a NaN stamp on either side is never "earlier" (it is flown and judged by
    // its arrival, as the failsafe judges age in real time).
    if capture_s < last_capture_s {
        let back_s = last_capture_s - capture_s;
        return if last_age_s <= stale_frame_s { Verdict::OutOfOrder { back_s } } else { Verdict::ClockReset { back_s } };
    }
    Verdict::New
}

/// Length of a rate measurement window, s.
pub const RATE_WINDOW_S: f64 = 2.0;
/// Least time between two low-rate warnings, s.
pub const RATE_WARN_EVERY_S: f64 = 10.0;

/// Frame-rate watch: see the module docs.
#[derive(Debug, Clone)]
pub struct RateMonitor {
    min_rate_hz: f64,
    window_start_s: Option<f64>,
    frames: u32,
    last_warn_s: Option<f64>,
    /// The last complete window's rate, frames/s.
    pub last_rate_hz: Option<f64>,
    /// Low-rate warnings given.
    pub warnings: u64,
}

impl RateMonitor {
    /// Warns below `min_rate_hz` (the loop uses `1 / failsafe.stale_frame_s`).
    pub fn new(min_rate_hz: f64) -> RateMonitor {
        RateMonitor { min_rate_hz, window_start_s: None, frames: 0, last_warn_s: None, last_rate_hz: None, warnings: 0 }
    }

    /// The warning threshold, frames/s.
    pub fn min_rate_hz(&self) -> f64 {
        self.min_rate_hz
    }

    /// A flown frame at `now_s`. Returns the measured rate when a window closes below the
    /// threshold and no warning was given in the last [`RATE_WARN_EVERY_S`].
    pub fn on_frame(&mut self, now_s: f64) -> Option<f64> {
        let Some(t0) = self.window_start_s else {
            self.window_start_s = Some(now_s);
            self.frames = 0;
            return None;
        };
        self.frames += 1;
        let span = now_s - t0;
        if !(span >= RATE_WINDOW_S) {
            // Also a clock that ran back (span < 0): the window waits for the new time.
            if span < 0.0 {
                self.window_start_s = Some(now_s);
                self.frames = 0;
            }
            return None;
        }
        let rate = f64::from(self.frames) / span;
        self.last_rate_hz = Some(rate);
        self.window_start_s = Some(now_s);
        self.frames = 0;
        if rate < self.min_rate_hz && self.last_warn_s.is_none_or(|w| now_s - w >= RATE_WARN_EVERY_S) {
            self.last_warn_s = Some(now_s);
            self.warnings += 1;
            Some(rate)
        } else {
            None
        }
    }

    /// Drops the open window: the next frame starts a new one (the loop calls it when the
    /// camera's clock runs back, so no window spans two timelines).
    pub fn restart(&mut self) {
        self.window_start_s = None;
        self.frames = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const STALE: f64 = 0.3;

    #[test]
    fn a_resent_frame_is_a_duplicate_and_a_newer_one_is_new() {
        assert_eq!(judge(7, 1.0, 7, 1.0, 0.1, STALE), Verdict::Duplicate);
        assert_eq!(judge(7, 1.0, 8, 1.0667, 0.1, STALE), Verdict::New);
        // A camera that does not count frames: the stamp decides.
        assert_eq!(judge(7, 1.0, 7, 1.0667, 0.1, STALE), Verdict::New);
        // The same stamp with another number (a coarse clock): new.
        assert_eq!(judge(7, 1.0, 8, 1.0, 0.1, STALE), Verdict::New);
    }

    #[test]
    fn an_earlier_stamp_is_dropped_while_fresh_and_followed_once_stale() {
        match judge(9, 5.0, 10, 4.5, 0.1, STALE) {
            Verdict::OutOfOrder { back_s } => assert!((back_s - 0.5).abs() < 1e-12),
            v => panic!("{v:?}"),
        }
        // At the limit the frame is still fresh (the failsafe's rule: age <= stale_frame_s).
        assert!(matches!(judge(9, 5.0, 10, 4.5, STALE, STALE), Verdict::OutOfOrder { .. }));
        match judge(9, 5.0, 10, 0.2, 0.31, STALE) {
            Verdict::ClockReset { back_s } => assert!((back_s - 4.8).abs() < 1e-12),
            v => panic!("{v:?}"),
        }
    }

    #[test]
    fn a_nan_stamp_is_never_earlier() {
        assert_eq!(judge(1, f64::NAN, 2, 3.0, 0.1, STALE), Verdict::New);
        assert_eq!(judge(1, 3.0, 2, f64::NAN, 0.1, STALE), Verdict::New);
    }

    #[test]
    fn rate_monitor_warns_below_the_threshold_at_most_every_ten_seconds() {
        let mut m = RateMonitor::new(1.0 / STALE);
        // 15 frames/s for 4 s: no warning.
        let mut warned = 0;
        for k in 0..60 {
            warned += m.on_frame(k as f64 / 15.0).is_some() as u32;
        }
        assert_eq!(warned, 0);
        assert!((m.last_rate_hz.unwrap() - 15.0).abs() < 0.6, "{:?}", m.last_rate_hz);
        // Then 2 frames/s for 30 s: one warning per 10 s, the rate measured.
        let t0 = 4.0;
        let mut rates = Vec::new();
        for k in 0..60 {
            if let Some(r) = m.on_frame(t0 + k as f64 * 0.5) {
                rates.push(r);
            }
        }
        assert_eq!(rates.len(), 3, "{rates:?}");
        assert!(rates.iter().skip(1).all(|r| (r - 2.0).abs() < 1e-9), "{rates:?}");
        assert_eq!(m.warnings, 3);
    }

    #[test]
    fn rate_monitor_restarts_its_window_on_a_clock_that_runs_back() {
        let mut m = RateMonitor::new(5.0);
        m.on_frame(10.0);
        m.on_frame(10.5);
        // The camera's clock ran back: no window of negative length, no warning.
        assert_eq!(m.on_frame(1.0), None);
        for k in 1..=40 {
            assert_eq!(m.on_frame(1.0 + k as f64 / 15.0), None);
        }
        assert!(m.last_rate_hz.unwrap() > 14.0);
    }
}
