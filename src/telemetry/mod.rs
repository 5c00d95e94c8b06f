//! What the service measures about itself: Prometheus metrics (`/metrics`),
//! sliding-window latency percentiles (`/v1/stats`) and logging set-up.

mod logging;
mod metrics;
mod stats;

pub use logging::{init_logging, LogFormat};
pub use metrics::{Metrics, DURATION_BUCKETS_S};
pub use stats::{LatencyStats, StatsSnapshot, WindowSummary};

use std::time::Duration;

/// Everything the handlers and stages record into, shared by the app state.
#[derive(Default)]
pub struct Telemetry {
    pub metrics: Metrics,
    pub stats: LatencyStats,
}

impl Telemetry {
    /// Records one finished request.
    pub fn record_request(&self, route: &str, status: u16, elapsed: Duration) {
        self.metrics.observe_request(route, status, elapsed);
        self.stats.record(stats::Series::Route, route, elapsed);
    }

    /// Records one pipeline stage (`decode`, `estimator2d`, `compiler`, `mle`, ...).
    pub fn record_stage(&self, stage: &str, elapsed: Duration) {
        self.metrics.observe_stage(stage, elapsed);
        self.stats.record(stats::Series::Stage, stage, elapsed);
    }
}
