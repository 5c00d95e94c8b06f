//! The benchmark report: per-set scores, the aniposelib side by side and the load test
//! (read from the JSON their own commands write), the Markdown headline tables the
//! README copies, and the PNG charts.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::Serialize;
use serde_json::Value;

use super::plot::{bar_chart, line_chart, Series};
use super::score::MethodScore;
use super::set::BenchSet;
use super::{EvalError, EvalMethod};

/// The scores of every method on one set.
#[derive(Clone, Debug, Serialize)]
pub struct SetReport {
    pub file: String,
    pub samples: usize,
    pub views: usize,
    pub joints: usize,
    pub generator: Value,
    pub methods: Vec<MethodScore>,
}

impl SetReport {
    pub fn new(set: &BenchSet, methods: Vec<MethodScore>) -> Self {
        SetReport {
            file: set.path.display().to_string(),
            samples: set.samples.len(),
            views: set.views(),
            joints: set.joints.len(),
            generator: set.generator.clone(),
            methods,
        }
    }

    fn method(&self, method: EvalMethod) -> Option<&MethodScore> {
        self.methods.iter().find(|m| m.method == method)
    }
}

/// One row of the aniposelib side by side (from `aniposelib_comparison.json`).
#[derive(Clone, Debug, Serialize)]
pub struct ComparisonRow {
    pub method: String,
    pub mpjpe_mean_mm: Option<f64>,
    pub mpjpe_median_mm: Option<f64>,
    pub pa_mpjpe_mean_mm: Option<f64>,
    pub pck50: Option<f64>,
    pub own_coverage: Option<f64>,
    /// The whole path per frame (aniposelib `optim*`: ransac included; server: `timing_ms.total`).
    pub ms_per_frame: Option<f64>,
}

/// The aniposelib side by side: its command and rows.
#[derive(Clone, Debug, Serialize)]
pub struct Comparison {
    pub file: String,
    pub command: Option<String>,
    pub date_utc: Option<String>,
    pub best_aniposelib: Option<String>,
    pub rows: Vec<ComparisonRow>,
}

/// The whole `upose3d eval` report.
#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub command: String,
    pub git_head: Option<String>,
    pub unix_time: u64,
    pub rayon_threads: usize,
    /// 1-minute load average of the machine at the start and at the end (`/proc/loadavg`).
    pub load_average: [Option<f64>; 2],
    pub models: Vec<String>,
    pub main: SetReport,
    pub scaling: Vec<SetReport>,
    pub aniposelib: Option<Comparison>,
    /// The load test's JSON (`cargo bench --bench http_load`), as written.
    pub load: Option<Value>,
}

/// The rows of the aniposelib charts, with their short labels.
const CHART_COMPARISON_ROWS: [(&str, &str); 10] = [
    ("srv.dlt", "dlt"),
    ("srv.ransac", "ransac"),
    ("srv.mle", "mle"),
    ("srv.upose3d", "upose3d"),
    ("srv.mle_temporal", "mle+T"),
    ("srv.upose3d_temporal", "upose3d+T"),
    ("ani.dlt", "ani dlt"),
    ("ani.ransac", "ani ransac"),
    ("ani.optim", "ani CLI"),
    ("ani.optim_picked_scored", "ani best"),
];

fn number(v: &Value, path: &[&str]) -> Option<f64> {
    path.iter().try_fold(v, |v, key| v.get(key))?.as_f64()
}

/// Reads `aniposelib_comparison.json` (`training/scripts/bench_aniposelib.py`).
pub fn read_comparison(path: &Path) -> Result<Comparison, EvalError> {
    let doc = read_json(path)?;
    let methods = doc
        .get("methods")
        .and_then(Value::as_object)
        .ok_or_else(|| EvalError::invalid(path, "no `methods` object"))?;
    let rows = methods
        .iter()
        .map(|(name, m)| {
            let timing = m.get("timing").cloned().unwrap_or(Value::Null);
            let ms_per_frame = number(
                &timing,
                &["pipeline_ransac_plus_optim", "per_frame_ms_mean"],
            )
            .or_else(|| number(&timing, &["call", "per_frame_ms_mean"]))
            .or_else(|| number(&timing, &["per_frame_ms_mean_server"]));
            ComparisonRow {
                method: name.clone(),
                mpjpe_mean_mm: number(m, &["mpjpe_mm", "mean"]),
                mpjpe_median_mm: number(m, &["mpjpe_mm", "median"]),
                pa_mpjpe_mean_mm: number(m, &["pa_mpjpe_mm", "mean"]),
                pck50: number(m, &["pck50"]),
                own_coverage: number(m, &["own_coverage"]),
                ms_per_frame,
            }
        })
        .collect();
    let text = |key: &str| doc.get(key).and_then(Value::as_str).map(str::to_string);
    Ok(Comparison {
        file: path.display().to_string(),
        command: text("command"),
        date_utc: text("date_utc"),
        best_aniposelib: text("best_aniposelib_by_mpjpe"),
        rows,
    })
}

/// Reads any JSON file.
pub fn read_json(path: &Path) -> Result<Value, EvalError> {
    let bytes = std::fs::read(path).map_err(|source| EvalError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_slice(&bytes).map_err(|e| EvalError::invalid(path, e.to_string()))
}

fn cell(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "–".to_string(), |v| format!("{v:.digits$}"))
}

fn percent(v: Option<f64>) -> String {
    v.map_or_else(|| "–".to_string(), |v| format!("{:.1} %", 100.0 * v))
}

impl EvalReport {
    /// The Markdown tables the README shows.
    pub fn headline(&self) -> String {
        let mut md = String::new();
        let main = &self.main;
        let _ = writeln!(
            md,
            "Held-out synthetic benchmark: {} samples, {} views, {} joints, scored on the {} joints every method answered; `{}`.\n",
            main.samples,
            main.views,
            main.joints,
            main.methods.first().map_or(0, |m| m.all.common_joints),
            self.command
        );
        md.push_str("| method | MPJPE mm mean / median | PA-MPJPE mm | PCK@50 | own coverage | ms / frame (median) |\n|---|---|---|---|---|---|\n");
        for m in &main.methods {
            let _ = writeln!(
                md,
                "| {} | {} / {} | {} | {} | {} | {} |",
                m.method.name(),
                cell(m.all.mpjpe_mm.mean, 1),
                cell(m.all.mpjpe_mm.median, 1),
                cell(m.all.pa_mpjpe_mm.mean, 1),
                percent(m.all.pck50),
                percent(m.all.own_coverage),
                cell(m.ms_per_frame.median, 3)
            );
        }
        let groups: Vec<String> = main
            .methods
            .first()
            .map(|m| m.per_corruption.keys().cloned().collect())
            .unwrap_or_default();
        md.push_str("\nMPJPE mean (mm) per corruption type, common set:\n\n| group | joints |");
        for m in &main.methods {
            let _ = write!(md, " {} |", m.method.name());
        }
        md.push_str("\n|---|---|");
        md.push_str(&"---|".repeat(main.methods.len()));
        md.push('\n');
        for g in &groups {
            let joints = main
                .methods
                .first()
                .and_then(|m| m.per_corruption.get(g))
                .map_or(0, |s| s.common_joints);
            let _ = write!(md, "| {g} | {joints} |");
            for m in &main.methods {
                let _ = write!(
                    md,
                    " {} |",
                    cell(m.per_corruption.get(g).and_then(|s| s.mpjpe_mm.mean), 1)
                );
            }
            md.push('\n');
        }
        if !self.scaling.is_empty() {
            md.push_str("\nCamera scaling: MPJPE mean (mm) / solve ms per frame (mean), per view count:\n\n| method |");
            for s in &self.scaling {
                let _ = write!(md, " {} views |", s.views);
            }
            md.push_str("\n|---|");
            md.push_str(&"---|".repeat(self.scaling.len()));
            md.push('\n');
            for method in self.scaling_methods() {
                let _ = write!(md, "| {} |", method.name());
                for s in &self.scaling {
                    let m = s.method(method);
                    let _ = write!(
                        md,
                        " {} / {} |",
                        cell(m.and_then(|m| m.all.mpjpe_mm.mean), 1),
                        cell(m.and_then(|m| m.ms_per_frame.mean), 2)
                    );
                }
                md.push('\n');
            }
        }
        if let Some(c) = &self.aniposelib {
            let _ = writeln!(
                md,
                "\naniposelib side by side (same 2D input; `{}`, {}):\n\n| method | MPJPE mm mean / median | PA-MPJPE mm | PCK@50 | ms / frame |\n|---|---|---|---|---|",
                c.command.as_deref().unwrap_or("?"),
                c.date_utc.as_deref().unwrap_or("?")
            );
            for r in &c.rows {
                let _ = writeln!(
                    md,
                    "| {} | {} / {} | {} | {} | {} |",
                    r.method,
                    cell(r.mpjpe_mean_mm, 1),
                    cell(r.mpjpe_median_mm, 1),
                    cell(r.pa_mpjpe_mean_mm, 1),
                    percent(r.pck50),
                    cell(r.ms_per_frame, 2)
                );
            }
        }
        if let Some(rows) = self
            .load
            .as_ref()
            .and_then(|l| l.get("scenarios"))
            .and_then(Value::as_array)
        {
            md.push_str("\nLoad test (loopback):\n\n| scenario | concurrency | requests ok | req/s | frames/s | p50 ms | p99 ms |\n|---|---|---|---|---|---|---|\n");
            for r in rows {
                let _ = writeln!(
                    md,
                    "| {} | {} | {} | {} | {} | {} | {} |",
                    r.get("name").and_then(Value::as_str).unwrap_or("?"),
                    cell(number(r, &["concurrency"]), 0),
                    cell(number(r, &["ok"]), 0),
                    cell(number(r, &["requests_per_s"]), 1),
                    cell(number(r, &["frames_per_s"]), 1),
                    cell(number(r, &["latency_ms", "p50"]), 2),
                    cell(number(r, &["latency_ms", "p99"]), 2)
                );
            }
            if let Some(rss) = self
                .load
                .as_ref()
                .and_then(|l| number(l, &["server_peak_rss_mib"]))
            {
                let _ = writeln!(md, "\nServer peak RSS over the load test: {rss:.1} MiB.");
            }
        }
        md
    }

    fn scaling_methods(&self) -> Vec<EvalMethod> {
        let mut methods: Vec<EvalMethod> = self
            .scaling
            .iter()
            .flat_map(|s| s.methods.iter().map(|m| m.method))
            .collect();
        methods.sort();
        methods.dedup();
        methods
    }

    /// Writes the charts into `dir`; returns their paths.
    pub fn write_charts(&self, dir: &Path) -> Result<Vec<PathBuf>, EvalError> {
        let mut written = Vec::new();
        let main = &self.main;
        let groups: Vec<String> = std::iter::once("all".to_string())
            .chain(
                main.methods
                    .first()
                    .map(|m| {
                        m.per_corruption
                            .iter()
                            .filter(|(_, g)| g.common_joints > 0)
                            .map(|(name, _)| name.clone())
                            .collect::<Vec<_>>()
                    })
                    .unwrap_or_default(),
            )
            .collect();
        let series: Vec<Series> = main
            .methods
            .iter()
            .map(|m| Series {
                name: m.method.name().to_string(),
                values: groups
                    .iter()
                    .map(|g| {
                        if g == "all" {
                            m.all.mpjpe_mm.mean
                        } else {
                            m.per_corruption.get(g).and_then(|s| s.mpjpe_mm.mean)
                        }
                    })
                    .collect(),
            })
            .collect();
        let labels: Vec<String> = groups
            .iter()
            .map(|g| g.replace("occluded_", "occl_"))
            .collect();
        let path = dir.join("eval_mpjpe_by_corruption.png");
        bar_chart(
            &path,
            &format!(
                "MPJPE per corruption type ({} views, {} samples)",
                main.views, main.samples
            ),
            "MPJPE mean, mm (log)",
            &labels,
            &series,
            true,
        )?;
        written.push(path);

        if !self.scaling.is_empty() {
            let xs: Vec<f64> = self.scaling.iter().map(|s| s.views as f64).collect();
            let per_method = |f: &dyn Fn(&MethodScore) -> Option<f64>| -> Vec<Series> {
                self.scaling_methods()
                    .into_iter()
                    .map(|method| Series {
                        name: method.name().to_string(),
                        values: self
                            .scaling
                            .iter()
                            .map(|s| s.method(method).and_then(f))
                            .collect(),
                    })
                    .collect()
            };
            let path = dir.join("eval_scaling_mpjpe.png");
            line_chart(
                &path,
                "Camera scaling: error",
                "views",
                "MPJPE mean, mm (log)",
                &xs,
                &per_method(&|m| m.all.mpjpe_mm.mean),
                true,
            )?;
            written.push(path);
            let path = dir.join("eval_scaling_time.png");
            line_chart(
                &path,
                "Camera scaling: solve time per frame (mean)",
                "views",
                "ms per frame (log)",
                &xs,
                &per_method(&|m| m.ms_per_frame.mean),
                true,
            )?;
            written.push(path);
        }

        if let Some(c) = &self.aniposelib {
            let rows: Vec<&ComparisonRow> = CHART_COMPARISON_ROWS
                .iter()
                .filter_map(|(name, _)| c.rows.iter().find(|r| r.method == *name))
                .collect();
            let short: Vec<String> = rows
                .iter()
                .map(|r| {
                    CHART_COMPARISON_ROWS
                        .iter()
                        .find(|(n, _)| *n == r.method)
                        .map_or(r.method.clone(), |(_, s)| s.to_string())
                })
                .collect();
            let path = dir.join("aniposelib_mpjpe.png");
            bar_chart(
                &path,
                "Same 2D input: upose3d (srv.*) and aniposelib (a.*)",
                "mm",
                &short,
                &[
                    Series {
                        name: "MPJPE mean".into(),
                        values: rows.iter().map(|r| r.mpjpe_mean_mm).collect(),
                    },
                    Series {
                        name: "MPJPE median".into(),
                        values: rows.iter().map(|r| r.mpjpe_median_mm).collect(),
                    },
                ],
                true,
            )?;
            written.push(path);
            let path = dir.join("aniposelib_time.png");
            bar_chart(
                &path,
                "Same 2D input: time per frame (aniposelib optim*: ransac included)",
                "ms per frame (log)",
                &short,
                &[Series {
                    name: "ms / frame".into(),
                    values: rows.iter().map(|r| r.ms_per_frame).collect(),
                }],
                true,
            )?;
            written.push(path);
        }

        if let Some(rows) = self
            .load
            .as_ref()
            .and_then(|l| l.get("scenarios"))
            .and_then(Value::as_array)
        {
            let names: Vec<String> = rows
                .iter()
                .map(|r| {
                    let name = r.get("name").and_then(Value::as_str).unwrap_or("?");
                    let short = name
                        .replace("triangulate ", "")
                        .replace("poses 4v JPEG T=1", "poses")
                        .replace("T=", "T");
                    format!("{short} c{}", number(r, &["concurrency"]).unwrap_or(0.0))
                })
                .collect();
            let column = |key: &str| {
                rows.iter()
                    .map(|r| number(r, &["latency_ms", key]))
                    .collect()
            };
            let path = dir.join("load_latency.png");
            bar_chart(
                &path,
                "Loopback load test: latency",
                "ms (log)",
                &names,
                &[
                    Series {
                        name: "p50".into(),
                        values: column("p50"),
                    },
                    Series {
                        name: "p99".into(),
                        values: column("p99"),
                    },
                ],
                true,
            )?;
            written.push(path);
        }
        Ok(written)
    }
}

/// The machine's 1-minute load average, where the OS tells it.
pub fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// Model file names of a folder, for the report.
pub fn model_files(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map(|entries| {
            entries
                .flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.ends_with(".onnx") || n.ends_with(".json"))
                .collect()
        })
        .unwrap_or_default();
    names.sort();
    names
}

/// Every scaling file in a folder (`scaling_v1_views{N}.json`), by view count.
pub fn scaling_files(dir: &Path) -> Vec<PathBuf> {
    let mut files: BTreeMap<usize, PathBuf> = BTreeMap::new();
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let views = name
                .strip_prefix("scaling_v1_views")
                .and_then(|r| r.strip_suffix(".json"))
                .and_then(|n| n.parse().ok());
            if let Some(views) = views {
                files.insert(views, e.path());
            }
        }
    }
    files.into_values().collect()
}
