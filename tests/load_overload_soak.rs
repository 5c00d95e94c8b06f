//! Bounded loopback load tests of the real server on `/v1/triangulate` (17 joints,
//! 4 views, `mle`):
//! - overload: 4× the concurrency limit for `UPOSE3D_OVERLOAD_SECONDS` (default 30):
//!   no 5xx, 429 for the excess, p99 of the accepted requests reported, RSS bounded,
//!   normal service right after;
//! - soak: a steady rate for `UPOSE3D_SOAK_SECONDS` (default 20 here; 600 for the
//!   documented run): no error, RSS and open file descriptors stay within a bound.
//!
//! Figures are printed (`cargo test --test load_overload_soak -- --nocapture`).

mod common;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::{ring_cameras, views_of, Server, ServerOptions};
use serde_json::{json, Value};

const CONCURRENCY_LIMIT: usize = 4;
const OVERLOAD_FACTOR: usize = 4;
/// The server's resident memory may not exceed this during the overload.
const RSS_BOUND_MIB: f64 = 1024.0;
/// Soak: growth of resident memory between the first and the last quarter.
const SOAK_RSS_GROWTH_MIB: f64 = 64.0;
/// Soak: growth of open file descriptors.
const SOAK_FD_GROWTH: i64 = 16;
const SOAK_RATE_PER_S: f64 = 40.0;
const JOINTS: usize = 17;

fn seconds_from_env(name: &str, default: f64) -> Duration {
    let value = std::env::var(name)
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
        .unwrap_or(default);
    Duration::from_secs_f64(value)
}

fn request() -> Value {
    let cameras = ring_cameras(4);
    let points: Vec<[f64; 3]> = (0..JOINTS)
        .map(|j| {
            let a = j as f64 * 0.37;
            [300.0 * a.cos(), 900.0 - 100.0 * j as f64, 250.0 * a.sin()]
        })
        .collect();
    let views = views_of(&cameras, &points);
    let joints: Vec<String> = (0..JOINTS).map(|j| format!("joint_{j}")).collect();
    json!({"cameras": cameras, "joints": joints, "frames": [{"views": views}],
           "options": {"method": "mle"}})
}

/// Resident memory of `pid` in MiB, from /proc.
fn rss_mib(pid: u32) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|kb| kb.parse::<f64>().ok())
        .map_or(0.0, |kb| kb / 1024.0)
}

fn open_fds(pid: u32) -> i64 {
    std::fs::read_dir(format!("/proc/{pid}/fd")).map_or(0, |d| d.count() as i64)
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// Samples the server's RSS every 100 ms until `stop`; returns the samples.
fn sample_rss(pid: u32, stop: Arc<AtomicBool>) -> std::thread::JoinHandle<Vec<f64>> {
    std::thread::spawn(move || {
        let mut samples = Vec::new();
        while !stop.load(Ordering::Relaxed) {
            samples.push(rss_mib(pid));
            std::thread::sleep(Duration::from_millis(100));
        }
        samples
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn four_times_the_concurrency_limit_gets_429s_and_no_5xx() {
    let duration = seconds_from_env("UPOSE3D_OVERLOAD_SECONDS", 30.0);
    let server = Server::start_with(
        ServerOptions::default().arg("--max-concurrent", &CONCURRENCY_LIMIT.to_string()),
    );
    server.wait_ready().await;
    let pid = server.child.id();
    let body = Arc::new(request());
    let url = server.url("/v1/triangulate");
    let client = reqwest::Client::new();
    let stop = Arc::new(AtomicBool::new(false));
    let sampler = sample_rss(pid, Arc::clone(&stop));
    let results: Arc<Mutex<Vec<(u16, f64)>>> = Arc::default();
    let deadline = Instant::now() + duration;
    let workers: Vec<_> = (0..CONCURRENCY_LIMIT * OVERLOAD_FACTOR)
        .map(|_| {
            let (client, url, body, results) = (
                client.clone(),
                url.clone(),
                Arc::clone(&body),
                Arc::clone(&results),
            );
            tokio::spawn(async move {
                while Instant::now() < deadline {
                    let started = Instant::now();
                    let status = match client.post(&url).json(&*body).send().await {
                        Ok(r) => r.status().as_u16(),
                        Err(_) => 0,
                    };
                    let ms = started.elapsed().as_secs_f64() * 1e3;
                    results.lock().expect("results").push((status, ms));
                }
            })
        })
        .collect();
    for w in workers {
        w.await.expect("worker");
    }
    stop.store(true, Ordering::Relaxed);
    let rss = sampler.join().expect("sampler");
    let results = results.lock().expect("results").clone();
    let count = |s: u16| results.iter().filter(|r| r.0 == s).count();
    let failed = results.iter().filter(|r| r.0 >= 500 || r.0 == 0).count();
    let mut accepted: Vec<f64> = results.iter().filter(|r| r.0 == 200).map(|r| r.1).collect();
    accepted.sort_by(f64::total_cmp);
    let peak = rss.iter().copied().fold(0.0, f64::max);
    println!(
        "overload {:.0} s, {} clients on a limit of {CONCURRENCY_LIMIT}: {} requests, {} × 200 \
         ({:.0}/s, p50 {:.1} ms, p99 {:.1} ms), {} × 429, {failed} × 5xx or transport errors; \
         RSS {:.1} → peak {:.1} MiB",
        duration.as_secs_f64(),
        CONCURRENCY_LIMIT * OVERLOAD_FACTOR,
        results.len(),
        accepted.len(),
        accepted.len() as f64 / duration.as_secs_f64(),
        percentile(&accepted, 0.5),
        percentile(&accepted, 0.99),
        count(429),
        rss.first().copied().unwrap_or(0.0),
        peak
    );
    assert_eq!(failed, 0, "no 5xx and no dropped connection under overload");
    assert!(count(429) > 0, "the excess is answered 429");
    assert!(!accepted.is_empty(), "accepted requests are served");
    assert_eq!(results.len(), count(200) + count(429), "only 200 and 429");
    assert!(peak < RSS_BOUND_MIB, "RSS peaked at {peak} MiB");
    // Right after the burst, normal service.
    let response = client.post(&url).json(&*body).send().await.expect("after");
    assert_eq!(response.status(), 200);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_steady_soak_keeps_memory_and_descriptors_flat() {
    let duration = seconds_from_env("UPOSE3D_SOAK_SECONDS", 20.0);
    let server = Server::start();
    server.wait_ready().await;
    let pid = server.child.id();
    let body = request();
    let url = server.url("/v1/triangulate");
    let client = reqwest::Client::new();
    let interval = Duration::from_secs_f64(1.0 / SOAK_RATE_PER_S);
    let started = Instant::now();
    let (mut samples, mut errors, mut sent) = (Vec::new(), 0usize, 0usize);
    let mut next_sample = started;
    while started.elapsed() < duration {
        let tick = Instant::now();
        let response = client.post(&url).json(&body).send().await;
        sent += 1;
        if !response.is_ok_and(|r| r.status() == 200) {
            errors += 1;
        }
        if Instant::now() >= next_sample {
            samples.push((started.elapsed().as_secs_f64(), rss_mib(pid), open_fds(pid)));
            next_sample += Duration::from_secs(1);
        }
        if let Some(rest) = interval.checked_sub(tick.elapsed()) {
            tokio::time::sleep(rest).await;
        }
    }
    let quarter = (samples.len() / 4).max(1);
    let mean = |s: &[(f64, f64, i64)]| s.iter().map(|x| x.1).sum::<f64>() / s.len() as f64;
    let (first, last) = (&samples[..quarter], &samples[samples.len() - quarter..]);
    let rss_growth = mean(last) - mean(first);
    let fd_growth =
        last.iter().map(|x| x.2).max().unwrap_or(0) - first.iter().map(|x| x.2).min().unwrap_or(0);
    println!(
        "soak {:.0} s at {SOAK_RATE_PER_S}/s: {sent} requests, {errors} errors; RSS first quarter {:.1} MiB, \
         last quarter {:.1} MiB (growth {rss_growth:+.1} MiB); fds {} → {} (growth {fd_growth:+})",
        duration.as_secs_f64(),
        mean(first),
        mean(last),
        first[0].2,
        last[last.len() - 1].2
    );
    assert_eq!(errors, 0, "no error during the soak");
    assert!(
        rss_growth < SOAK_RSS_GROWTH_MIB,
        "RSS grew by {rss_growth} MiB"
    );
    assert!(
        fd_growth <= SOAK_FD_GROWTH,
        "file descriptors grew by {fd_growth}"
    );
}
