//! Pure evaluation arithmetic: outcome classification of an episode report and the paper's
//! Table 1 statistics (per-start rates, then mean and standard error over the starts).

use gril_sim::server::EpisodeReport;

/// Outcome of one rollout, as the evaluation counts it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RolloutOutcome {
    /// Within the reach radius of the truck before the time limit.
    Reached,
    /// Hit something (`ground`, `tree`, `rock`, `truck`, or `unknown`).
    Collision(String),
    /// Time limit with neither.
    Timeout,
    /// The episode ended without an outcome (the server was stopped, e.g. the pilot quit).
    Aborted,
    /// The rollout could not be flown (the pilot failed to start); the text says why.
    Error(String),
}

impl RolloutOutcome {
    /// The word written to `results.csv`.
    pub fn as_str(&self) -> &'static str {
        match self {
            RolloutOutcome::Reached => "reached",
            RolloutOutcome::Collision(_) => "collision",
            RolloutOutcome::Timeout => "timeout",
            RolloutOutcome::Aborted => "aborted",
            RolloutOutcome::Error(_) => "error",
        }
    }
    /// Counts toward the task completion rate.
    pub fn is_reached(&self) -> bool {
        matches!(self, RolloutOutcome::Reached)
    }
    /// Counts toward the collision rate.
    pub fn is_collision(&self) -> bool {
        matches!(self, RolloutOutcome::Collision(_))
    }
}

/// Classifies a served episode report. Unknown outcome words are treated as aborted (not a
/// success, not a collision), never silently as a success.
pub fn classify(report: &EpisodeReport) -> RolloutOutcome {
    match report.outcome.as_str() {
        "reached" => RolloutOutcome::Reached,
        "collision" => {
            RolloutOutcome::Collision(report.hit.clone().unwrap_or_else(|| "unknown".into()))
        }
        "timeout" => RolloutOutcome::Timeout,
        _ => RolloutOutcome::Aborted,
    }
}

/// Time from the pilot taking control to reaching the truck, s (`None` unless reached).
pub fn time_to_reach_s(report: &EpisodeReport) -> Option<f64> {
    match classify(report) {
        RolloutOutcome::Reached => report.flight_time_s,
        _ => None,
    }
}

/// Mean and standard error of per-start values: SE = sample std (n-1) / sqrt(n); SE is 0 for
/// a single start and both are `None` for none.
pub fn mean_se(values: &[f64]) -> Option<(f64, f64)> {
    let n = values.len();
    if n == 0 {
        return None;
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    if n == 1 {
        return Some((mean, 0.0));
    }
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    Some((mean, var.sqrt() / (n as f64).sqrt()))
}

/// Table 1 cell: task completion rate and collision rate in %, mean ± SE over starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateStats {
    /// Number of starts.
    pub n_starts: usize,
    /// Number of rollouts in all.
    pub n_rollouts: usize,
    /// Mean TCR over starts, %.
    pub tcr_mean_pct: f64,
    /// Standard error of the TCR, %.
    pub tcr_se_pct: f64,
    /// Mean CR over starts, %.
    pub cr_mean_pct: f64,
    /// Standard error of the CR, %.
    pub cr_se_pct: f64,
}

/// Table 1 statistics from `(start, outcome)` pairs of one method and task: per start the rate
/// over its rollouts, then mean ± SE over the starts. `None` for no rollouts.
pub fn rate_stats<'a, I>(rollouts: I) -> Option<RateStats>
where
    I: IntoIterator<Item = (usize, &'a RolloutOutcome)>,
{
    // start -> (rollouts, reached, collisions)
    let mut per: std::collections::BTreeMap<usize, (usize, usize, usize)> = Default::default();
    for (start, o) in rollouts {
        let e = per.entry(start).or_default();
        e.0 += 1;
        e.1 += o.is_reached() as usize;
        e.2 += o.is_collision() as usize;
    }
    let tcr: Vec<f64> = per
        .values()
        .map(|&(n, r, _)| 100.0 * r as f64 / n as f64)
        .collect();
    let cr: Vec<f64> = per
        .values()
        .map(|&(n, _, c)| 100.0 * c as f64 / n as f64)
        .collect();
    let (tm, ts) = mean_se(&tcr)?;
    let (cm, cs) = mean_se(&cr)?;
    Some(RateStats {
        n_starts: per.len(),
        n_rollouts: per.values().map(|v| v.0).sum(),
        tcr_mean_pct: tm,
        tcr_se_pct: ts,
        cr_mean_pct: cm,
        cr_se_pct: cs,
    })
}
