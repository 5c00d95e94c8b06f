//! Sliding-window latency percentiles per route and per stage, for `/v1/stats`:
//! over the last 60 s and over the last 1000 samples.

use std::collections::{BTreeMap, VecDeque};
use std::sync::{Mutex, PoisonError};
use std::time::{Duration, Instant};

use serde::Serialize;
use utoipa::ToSchema;

/// The time window of `last_60s`.
pub const TIME_WINDOW: Duration = Duration::from_secs(60);
/// The sample window of `last_1000`.
pub const COUNT_WINDOW: usize = 1000;
/// Hard cap on retained samples per series, so memory stays bounded under any load.
const MAX_SAMPLES: usize = 100_000;

#[derive(Debug, Clone, Copy)]
pub(crate) enum Series {
    Route,
    Stage,
}

#[derive(Default)]
struct Samples {
    /// (when, milliseconds), oldest first.
    samples: VecDeque<(Instant, f64)>,
}

impl Samples {
    fn push(&mut self, now: Instant, ms: f64) {
        self.samples.push_back((now, ms));
        while let Some(&(when, _)) = self.samples.front() {
            let expired =
                now.duration_since(when) > TIME_WINDOW && self.samples.len() > COUNT_WINDOW;
            if expired || self.samples.len() > MAX_SAMPLES {
                self.samples.pop_front();
            } else {
                break;
            }
        }
    }

    fn summary(&self, now: Instant) -> SeriesSummary {
        let recent: Vec<f64> = self
            .samples
            .iter()
            .filter(|(when, _)| now.duration_since(*when) <= TIME_WINDOW)
            .map(|&(_, ms)| ms)
            .collect();
        let last: Vec<f64> = self
            .samples
            .iter()
            .rev()
            .take(COUNT_WINDOW)
            .map(|&(_, ms)| ms)
            .collect();
        SeriesSummary {
            last_60s: WindowSummary::of(recent),
            last_1000: WindowSummary::of(last),
        }
    }
}

/// Count and percentiles (milliseconds) of one window; percentiles are null when empty.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct WindowSummary {
    pub count: usize,
    pub p50_ms: Option<f64>,
    pub p90_ms: Option<f64>,
    pub p99_ms: Option<f64>,
}

impl WindowSummary {
    fn of(mut values: Vec<f64>) -> Self {
        values.sort_by(f64::total_cmp);
        Self {
            count: values.len(),
            p50_ms: percentile(&values, 0.50),
            p90_ms: percentile(&values, 0.90),
            p99_ms: percentile(&values, 0.99),
        }
    }
}

/// Nearest-rank percentile of sorted values.
fn percentile(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    Some(sorted[rank.clamp(1, sorted.len()) - 1])
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct SeriesSummary {
    pub last_60s: WindowSummary,
    pub last_1000: WindowSummary,
}

/// The `/v1/stats` body.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct StatsSnapshot {
    pub routes: BTreeMap<String, SeriesSummary>,
    pub stages: BTreeMap<String, SeriesSummary>,
}

#[derive(Default)]
pub struct LatencyStats {
    routes: Mutex<BTreeMap<String, Samples>>,
    stages: Mutex<BTreeMap<String, Samples>>,
}

impl LatencyStats {
    pub(crate) fn record(&self, series: Series, name: &str, elapsed: Duration) {
        let map = match series {
            Series::Route => &self.routes,
            Series::Stage => &self.stages,
        };
        let mut map = map.lock().unwrap_or_else(PoisonError::into_inner);
        map.entry(name.to_string())
            .or_default()
            .push(Instant::now(), elapsed.as_secs_f64() * 1e3);
    }

    pub fn snapshot(&self) -> StatsSnapshot {
        let now = Instant::now();
        let summarize = |map: &Mutex<BTreeMap<String, Samples>>| {
            map.lock()
                .unwrap_or_else(PoisonError::into_inner)
                .iter()
                .map(|(name, samples)| (name.clone(), samples.summary(now)))
                .collect()
        };
        StatsSnapshot {
            routes: summarize(&self.routes),
            stages: summarize(&self.stages),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let values: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&values, 0.5), Some(50.0));
        assert_eq!(percentile(&values, 0.99), Some(99.0));
        assert_eq!(percentile(&[], 0.5), None);
    }

    #[test]
    fn count_window_keeps_only_the_last_thousand() {
        let stats = LatencyStats::default();
        for i in 0..1500 {
            stats.record(Series::Route, "/r", Duration::from_millis(i));
        }
        let snap = stats.snapshot();
        let route = &snap.routes["/r"];
        assert_eq!(route.last_1000.count, COUNT_WINDOW);
        assert_eq!(route.last_60s.count, 1500);
        assert!(route.last_1000.p50_ms.unwrap_or(0.0) >= 999.0);
    }
}
