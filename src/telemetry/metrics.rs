//! Prometheus metrics, rendered in the text exposition format (version 0.0.4).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::{Mutex, PoisonError};
use std::time::Duration;

/// Histogram buckets in seconds: 0.5 ms to 30 s, covering a DLT call and a long clip.
pub const DURATION_BUCKETS_S: [f64; 16] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 20.0,
    30.0,
];

#[derive(Debug, Clone, Default)]
struct Histogram {
    /// Non-cumulative counts per bucket; the last slot is +Inf.
    counts: [u64; DURATION_BUCKETS_S.len() + 1],
    sum: f64,
    count: u64,
}

impl Histogram {
    fn observe(&mut self, seconds: f64) {
        let slot = DURATION_BUCKETS_S
            .iter()
            .position(|&b| seconds <= b)
            .unwrap_or(DURATION_BUCKETS_S.len());
        self.counts[slot] += 1;
        self.sum += seconds;
        self.count += 1;
    }

    fn render(&self, out: &mut String, name: &str, labels: &str) {
        let mut cumulative = 0;
        for (bound, count) in DURATION_BUCKETS_S.iter().zip(self.counts.iter()) {
            cumulative += count;
            let _ = writeln!(out, "{name}_bucket{{{labels},le=\"{bound}\"}} {cumulative}");
        }
        let _ = writeln!(out, "{name}_bucket{{{labels},le=\"+Inf\"}} {}", self.count);
        let _ = writeln!(out, "{name}_sum{{{labels}}} {}", self.sum);
        let _ = writeln!(out, "{name}_count{{{labels}}} {}", self.count);
    }
}

/// Counters and histograms of the service.
#[derive(Default)]
pub struct Metrics {
    requests: Mutex<BTreeMap<(String, u16), Histogram>>,
    stages: Mutex<BTreeMap<String, Histogram>>,
    errors: Mutex<BTreeMap<String, u64>>,
    in_flight: AtomicI64,
}

/// Keeps the in-flight gauge up to date for as long as it lives.
pub struct InFlightGuard<'a>(&'a AtomicI64);

impl Drop for InFlightGuard<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

fn escape_label(value: &str) -> String {
    value
        .replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

impl Metrics {
    pub fn observe_request(&self, route: &str, status: u16, elapsed: Duration) {
        let mut requests = self.requests.lock().unwrap_or_else(PoisonError::into_inner);
        requests
            .entry((route.to_string(), status))
            .or_default()
            .observe(elapsed.as_secs_f64());
    }

    pub fn observe_stage(&self, stage: &str, elapsed: Duration) {
        let mut stages = self.stages.lock().unwrap_or_else(PoisonError::into_inner);
        stages
            .entry(stage.to_string())
            .or_default()
            .observe(elapsed.as_secs_f64());
    }

    /// Counts one error response by its code (`bad_request`, `overloaded`, ...).
    pub fn count_error(&self, code: &str) {
        *self
            .errors
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .entry(code.to_string())
            .or_default() += 1;
    }

    pub fn track_in_flight(&self) -> InFlightGuard<'_> {
        self.in_flight.fetch_add(1, Ordering::Relaxed);
        InFlightGuard(&self.in_flight)
    }

    /// The Prometheus text exposition of every metric.
    pub fn render(&self) -> String {
        let mut out = String::new();
        out.push_str(
            "# HELP upose3d_request_duration_seconds HTTP request latency by route and status.\n",
        );
        out.push_str("# TYPE upose3d_request_duration_seconds histogram\n");
        for ((route, status), hist) in self
            .requests
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .iter()
        {
            let labels = format!("route=\"{}\",status=\"{status}\"", escape_label(route));
            hist.render(&mut out, "upose3d_request_duration_seconds", &labels);
        }
        out.push_str("# HELP upose3d_stage_duration_seconds Pipeline stage latency by stage.\n");
        out.push_str("# TYPE upose3d_stage_duration_seconds histogram\n");
        for (stage, hist) in self
            .stages
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .iter()
        {
            hist.render(
                &mut out,
                "upose3d_stage_duration_seconds",
                &format!("stage=\"{}\"", escape_label(stage)),
            );
        }
        out.push_str("# HELP upose3d_requests_in_flight Requests being served now.\n");
        out.push_str("# TYPE upose3d_requests_in_flight gauge\n");
        let _ = writeln!(
            out,
            "upose3d_requests_in_flight {}",
            self.in_flight.load(Ordering::Relaxed)
        );
        out.push_str("# HELP upose3d_errors_total Error responses by error code.\n");
        out.push_str("# TYPE upose3d_errors_total counter\n");
        for (code, count) in self
            .errors
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .iter()
        {
            let _ = writeln!(
                out,
                "upose3d_errors_total{{code=\"{}\"}} {count}",
                escape_label(code)
            );
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_are_cumulative_and_end_with_the_count() {
        let metrics = Metrics::default();
        metrics.observe_request("/v1/x", 200, Duration::from_millis(2));
        metrics.observe_request("/v1/x", 200, Duration::from_secs(100));
        let text = metrics.render();
        assert!(text.contains("upose3d_request_duration_seconds_bucket{route=\"/v1/x\",status=\"200\",le=\"0.0025\"} 1"));
        assert!(text.contains(
            "upose3d_request_duration_seconds_bucket{route=\"/v1/x\",status=\"200\",le=\"30\"} 1"
        ));
        assert!(text.contains(
            "upose3d_request_duration_seconds_bucket{route=\"/v1/x\",status=\"200\",le=\"+Inf\"} 2"
        ));
        assert!(text
            .contains("upose3d_request_duration_seconds_count{route=\"/v1/x\",status=\"200\"} 2"));
    }

    #[test]
    fn in_flight_gauge_follows_guards() {
        let metrics = Metrics::default();
        let guard = metrics.track_in_flight();
        assert!(metrics.render().contains("upose3d_requests_in_flight 1"));
        drop(guard);
        assert!(metrics.render().contains("upose3d_requests_in_flight 0"));
    }
}
