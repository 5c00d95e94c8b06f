//! The `upose3d` binary: `serve` runs the HTTP server; `run` processes a
//! recorded take offline (videos or image sequences plus a calibration file);
//! `eval` runs the benchmark harness (`upose3d::eval`).

use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use clap::{Args, Parser, Subcommand};

use upose3d::calib::{self, CalibFormat};
use upose3d::camera::cameras_from_specs;
use upose3d::config::ServeConfig;
use upose3d::estimator::MirrorCheck;
use upose3d::eval::{plot, report, run_eval, BenchSet, EvalConfig, EvalMethod, EvalReport};
use upose3d::export::TrcAxes;
use upose3d::models::{ModelRegistry, RegistryOptions};
use upose3d::pipeline::{Models, Pipeline, MAX_PERSONS_PER_VIEW};
use upose3d::runtime::{init_ort, locate_ort_library};
use upose3d::schema::{Method, TriangulateOptions};
use upose3d::take::{self, FrameReader, FrameSource};
use upose3d::telemetry::init_logging;

#[derive(Parser)]
#[command(
    name = "upose3d",
    version,
    about = "Multi-view 3D human pose estimation with uncertainty (UPose3D)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the HTTP inference server (a flag given twice: the last one wins).
    #[command(args_override_self = true)]
    Serve(ServeConfig),
    /// Process a recorded take: one video or image folder per camera plus a
    /// calibration file in; `<name>.json`, `.trc`, `.c3d`, `.bvh` (fitted skeleton) and `.html` (viewer) out.
    Run(RunArgs),
    /// Benchmark: the held-out synthetic sets through the solve path of the server,
    /// per method and corruption type, the camera scaling, the aniposelib and load
    /// figures; a JSON report, Markdown headline and PNG charts.
    Eval(EvalArgs),
    /// Rig health and refinement from a take: each camera's verdict (ok, suspect,
    /// off) from the person in view, and a bundle adjustment of the extrinsics
    /// (optionally focal lengths) written as a calibration file.
    RefineRig(RefineRigArgs),
    /// Benchmark several people: the synthetic multi-person set through the
    /// multi-person `/v1/triangulate` path (association, ids, each person's
    /// solve) against solving each actor alone; a JSON report.
    EvalPersons(EvalPersonsArgs),
    /// The rig store: copy the rigs of a data folder into PostgreSQL.
    #[command(subcommand)]
    Rigs(RigsCommand),
}

#[derive(Subcommand)]
enum RigsCommand {
    /// Copy every rig of a file store (`--data-dir` of a server) into a
    /// PostgreSQL store, with its version number and kept versions. A rig already
    /// there with the same cameras is left alone; one with other cameras is
    /// reported as a conflict (exit 1) unless `--overwrite` writes the file's
    /// cameras as its next version. The file store is only read.
    Migrate(MigrateArgs),
}

#[derive(Args)]
struct MigrateArgs {
    /// The data folder (its `rigs/` subfolder is read).
    #[arg(long)]
    from: PathBuf,
    /// The target store, `postgres://user:password@host:port/db` (its schema is
    /// migrated first).
    #[arg(long, env = "UPOSE3D_RIG_STORE", hide_env_values = true)]
    to: String,
    /// Write a differing rig as the target's next version instead of reporting it.
    #[arg(long)]
    overwrite: bool,
}

#[derive(Args)]
struct EvalPersonsArgs {
    /// The set (`training/scripts/make_multiperson_set.py`).
    #[arg(long, default_value = "training/.cache/bench/multiperson_v1.json")]
    set: PathBuf,
    /// Methods (as `upose3d eval`: mle, upose3d, mle+temporal, …).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "mle,upose3d,mle+temporal"
    )]
    methods: Vec<String>,
    /// The temporal methods' acceleration prior.
    #[arg(long, default_value = "auto")]
    acceleration_sd: upose3d::schema::NumberOrAuto,
    /// Score only the first N clips.
    #[arg(long)]
    limit: Option<usize>,
    /// The report.
    #[arg(long, default_value = "docs/benchmarks/multiperson.json")]
    out: PathBuf,
    #[arg(long, default_value = "models")]
    models: PathBuf,
    #[arg(long, env = "UPOSE3D_ORT_LIB")]
    ort_lib: Option<PathBuf>,
    #[arg(long, default_value_t = 1)]
    intra_threads: usize,
}

/// The calibration file of an offline command.
#[derive(Args)]
struct CalibrationArgs {
    /// Calibration file: any format `PUT /v1/rigs` reads.
    #[arg(long)]
    calibration: PathBuf,
    /// Calibration format (native, pose2sim, anipose, qualisys, easymocap, opencv, panoptic); guessed when absent.
    #[arg(long)]
    format: Option<String>,
}

#[derive(Args)]
struct RefineRigArgs {
    /// A take folder (one video or image folder per camera, as `run` reads), a
    /// `upose3d run` result (`<name>.json`), or a `/v1/triangulate` request body.
    #[arg(long)]
    input: PathBuf,
    #[command(flatten)]
    calibration: CalibrationArgs,
    /// Where to write the refined calibration: `.toml` (anipose / Pose2Sim) or
    /// `.json` (native). Written only when the refinement lowers the robust cost.
    #[arg(long)]
    out: PathBuf,
    /// Cameras the refinement may move: `flagged` (off or suspect), `all`, or names
    /// separated by commas.
    #[arg(long, default_value = "flagged")]
    cameras: String,
    /// Also refine one focal-length scale per moving camera.
    #[arg(long)]
    focal: bool,
    /// Also write the whole report (health before and after, changes, costs) as JSON.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Take folders: stop after this many frames.
    #[arg(long)]
    max_frames: Option<usize>,
    #[arg(long, default_value = "models")]
    models: PathBuf,
    #[arg(long, env = "UPOSE3D_ORT_LIB")]
    ort_lib: Option<PathBuf>,
    #[arg(long, default_value_t = 2)]
    intra_threads: usize,
}

#[derive(Args)]
struct EvalArgs {
    /// The main held-out set (`training/scripts/make_bench_sets.py`).
    #[arg(long, default_value = "training/.cache/bench/synthetic_v1.json")]
    set: PathBuf,
    /// Folder of the camera-scaling sets (`scaling_v1_views{N}.json`); none: skipped.
    #[arg(long, default_value = "training/.cache/bench")]
    scaling_dir: PathBuf,
    /// Methods on the main set (dlt, ransac, exclusion, mle, upose3d, and
    /// mle+temporal, upose3d+temporal: the whole stored clip with the acceleration prior).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "dlt,ransac,exclusion,mle,upose3d,mle+temporal,upose3d+temporal"
    )]
    methods: Vec<String>,
    /// The temporal methods' acceleration prior: `auto` (from each clip) or mm per
    /// frame² per axis.
    #[arg(long, default_value = "auto")]
    acceleration_sd: upose3d::schema::NumberOrAuto,
    /// Methods on the scaling sets.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "dlt,ransac,exclusion,mle,upose3d"
    )]
    scaling_methods: Vec<String>,
    /// Score only the first N samples of every set (a quick check).
    #[arg(long)]
    limit: Option<usize>,
    /// The aniposelib side by side (`training/scripts/bench_aniposelib.py`), if present.
    #[arg(long, default_value = "docs/benchmarks/aniposelib_comparison.json")]
    aniposelib: PathBuf,
    /// The load test (`cargo bench --bench http_load`), if present.
    #[arg(long, default_value = "docs/benchmarks/load.json")]
    load: PathBuf,
    /// Output folder: eval.json, headline.md and the PNG charts.
    #[arg(long, default_value = "docs/benchmarks")]
    out: PathBuf,
    /// TrueType font of the charts (else UPOSE3D_FONT, else DejaVu Sans).
    #[arg(long)]
    font: Option<PathBuf>,
    /// Write the JSON and the headline only, no PNG charts.
    #[arg(long)]
    no_charts: bool,
    /// Override the loaded compiler's fusion temperature (its `<model>.fusion.json`):
    /// every compiler sigma times this in the MLE. For fitting that file.
    #[arg(long)]
    compiler_sigma_scale: Option<f64>,
    /// Override the loaded compiler's factor on the fused (`upose3d`) covariance
    /// (and on trajectories', unless the next is given).
    #[arg(long)]
    compiler_covariance_scale: Option<f64>,
    /// Override the factor on the fused covariance of trajectories (`upose3d+temporal`).
    #[arg(long)]
    compiler_temporal_covariance_scale: Option<f64>,
    /// Frames between the compiler's windows (default: its window length).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    compiler_stride: Option<u64>,
    /// Most source views per compiler point cloud (default 5).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    compiler_max_sources: Option<u64>,
    #[arg(long, default_value = "models")]
    models: PathBuf,
    #[arg(long, env = "UPOSE3D_ORT_LIB")]
    ort_lib: Option<PathBuf>,
    /// Intra-op threads per ONNX Runtime session.
    #[arg(long, default_value_t = 1)]
    intra_threads: usize,
}

#[derive(Args)]
struct RunArgs {
    /// Folder with one video (mp4, avi, mov, mkv, webm) or image folder per camera;
    /// matched to the calibration's cameras by name, by name without separators,
    /// or by the number in the name (cam_01 ↔ cam01.mp4).
    #[arg(long)]
    input: PathBuf,
    #[command(flatten)]
    calibration: CalibrationArgs,
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
    /// Output file stem (default: the input folder's name).
    #[arg(long)]
    name: Option<String>,
    #[arg(long, default_value = "models")]
    models: PathBuf,
    #[arg(long, value_enum, default_value_t = Method::Upose3d)]
    method: Method,
    /// Frame rate for the TRC file (default: the first video's, else 30).
    #[arg(long)]
    fps: Option<f64>,
    /// Stop after this many frames.
    #[arg(long)]
    max_frames: Option<usize>,
    /// Axes of the TRC and BVH files (the C3D keeps the world frame).
    #[arg(long, value_enum, default_value_t = TrcAxes::Opensim)]
    trc_axes: TrcAxes,
    /// Files to write, comma-separated (json, trc, c3d, bvh, html).
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = upose3d::export::ALL_FORMATS)]
    formats: Vec<upose3d::export::OutputFormat>,
    /// Path of libonnxruntime.so.1.31.1 (else UPOSE3D_ORT_LIB, ORT_DYLIB_PATH, third_party/onnxruntime).
    #[arg(long, env = "UPOSE3D_ORT_LIB")]
    ort_lib: Option<PathBuf>,
    /// Intra-op threads per ONNX Runtime session.
    #[arg(long, default_value_t = 2)]
    intra_threads: usize,
    /// Most people per view (1: one person, today's output; more: every person is
    /// associated across views and tracked, one TRC per person).
    #[arg(long, default_value_t = 1)]
    max_persons: usize,
    /// `auto`: find each camera's frame offset from the 2D motion (the offsets that
    /// make the views agree geometrically), report it with a confidence and apply it.
    #[arg(long, value_enum, default_value_t = SyncMode::None, conflicts_with = "offsets")]
    sync: SyncMode,
    /// Frame offsets by hand, `cam01=0,cam02=3,...` (camera cam02's frame f + 3 is
    /// the take's frame f); cameras not named keep 0.
    #[arg(long, value_delimiter = ',')]
    offsets: Vec<String>,
    /// Largest offset `--sync auto` searches, frames either way.
    #[arg(long, default_value_t = upose3d::sync::DEFAULT_MAX_OFFSET)]
    max_offset: usize,
    /// `mle`, `upose3d`: solve each joint's trajectory with an acceleration prior,
    /// `auto` (its strength from the take) or an sd in rig units per frame²; a
    /// take longer than one solve runs in overlapping windows of 48 frames.
    #[arg(long)]
    acceleration_sd: Option<upose3d::schema::NumberOrAuto>,
    /// `mle`, `upose3d`: the bone-length prior, `fit` (each bone's median length
    /// over the frames solved together).
    #[arg(long, value_enum)]
    bone_lengths: Option<BoneLengthsArg>,
}

/// `upose3d run --bone-lengths`.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
enum BoneLengthsArg {
    /// Each bone's median length over the frames solved together.
    Fit,
}

/// How `upose3d run` synchronizes the cameras.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum SyncMode {
    /// The videos are frame-aligned (or `--offsets` says how they are not).
    None,
    /// Offsets found from the 2D keypoints.
    Auto,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    match cli.command {
        Command::Serve(config) => {
            init_logging(config.log_format);
            runtime.block_on(upose3d::server::serve(config))?;
        }
        Command::Run(args) => runtime.block_on(run(args))?,
        Command::Eval(args) => runtime.block_on(eval(args))?,
        Command::RefineRig(args) => runtime.block_on(refine_rig(args))?,
        Command::EvalPersons(args) => runtime.block_on(eval_persons(args))?,
        Command::Rigs(RigsCommand::Migrate(args)) => runtime.block_on(migrate_rigs(args))?,
    }
    Ok(())
}

/// `upose3d rigs migrate`: one line per rig, then a summary; exit 1 on conflicts.
async fn migrate_rigs(args: MigrateArgs) -> anyhow::Result<()> {
    use upose3d::rigs::{migrate_files_to, FileRigStore, MigrationOutcome, RigStore, RigStoreSpec};
    let from = FileRigStore::open(&args.from)
        .with_context(|| format!("opening the file store in {}", args.from.display()))?;
    let spec = RigStoreSpec::parse(&args.to)?;
    if spec == RigStoreSpec::Files {
        bail!("--to: give the postgres://… URL of the target store");
    }
    let target = RigStore::open(&spec, &args.from).await?;
    target.check_ready().await?;
    let report = migrate_files_to(&from, &target, args.overwrite).await?;
    let mut conflicts = 0;
    for (id, outcome) in &report {
        let line = match outcome {
            MigrationOutcome::Copied { version, kept } => {
                format!("copied      {id} (version {version}, {kept} kept versions)")
            }
            MigrationOutcome::AlreadyThere { version } => {
                format!("unchanged   {id} (the same cameras, version {version})")
            }
            MigrationOutcome::Overwritten { version } => {
                format!("overwritten {id} (now version {version} there)")
            }
            MigrationOutcome::Conflict {
                from_version,
                to_version,
            } => {
                conflicts += 1;
                format!("CONFLICT    {id}: file version {from_version} differs from version {to_version} there (left as it is; --overwrite writes it)")
            }
        };
        println!("{line}");
    }
    println!(
        "{} rigs from {} to {}: {} conflicts",
        report.len(),
        from.folder().display(),
        target.describe(),
        conflicts
    );
    if conflicts > 0 {
        std::process::exit(1);
    }
    Ok(())
}

/// The calibration file's cameras (format given or guessed), with a warning when
/// it does not state its units.
fn read_calibration(
    path: &std::path::Path,
    format: Option<&str>,
) -> anyhow::Result<Vec<upose3d::camera::CameraSpec>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let file_name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let format = match format {
        Some(name) => CalibFormat::from_name(name)?,
        None => CalibFormat::guess(&file_name, &bytes)
            .context("cannot tell the calibration format; give --format")?,
    };
    let specs = calib::import(format, &[(file_name.as_str(), bytes.as_slice())])?;
    if specs.iter().all(|s| s.units.is_none()) {
        eprintln!(
            "warning: the {} calibration does not state its units; the output says `unknown` \
             (a Pose2Sim calibration is in metres: --format pose2sim)",
            format.name()
        );
    }
    Ok(specs)
}

/// A take folder's 2D: every camera matched to its video or image folder, BlazePose
/// with tracking over every frame, the mirror check; the frame rate (`fps`, else the
/// first video's, else 30); the stage's seconds in `timing_s`.
#[allow(clippy::too_many_arguments)]
async fn estimate_take_folder(
    input: &std::path::Path,
    specs: &[upose3d::camera::CameraSpec],
    pipeline: &Pipeline,
    models: &std::path::Path,
    max_frames: Option<usize>,
    max_persons: usize,
    fps: Option<f64>,
    timing_s: &mut BTreeMap<String, f64>,
) -> anyhow::Result<(
    std::sync::Arc<upose3d::estimator::BlazePose>,
    take::Take2d,
    f64,
)> {
    let cameras = cameras_from_specs(specs)?;
    let sources = take::match_sources(input, &cameras)?;
    for (camera, source) in cameras.iter().zip(&sources) {
        let what = match source {
            FrameSource::Video(p) => p.display().to_string(),
            FrameSource::Images(p) => format!("{} images", p.len()),
        };
        eprintln!("  {} ← {what}", camera.name());
    }
    let blazepose = pipeline.blazepose().flatten().cloned().with_context(|| {
        format!(
            "{} has no BlazePose detector and landmark model",
            models.display()
        )
    })?;
    let total = sources.iter().find_map(|s| match s {
        FrameSource::Video(p) => take::ffprobe_frames(p),
        FrameSource::Images(p) => Some(p.len()),
    });
    let total = match (total, max_frames) {
        (Some(t), Some(m)) => Some(t.min(m)),
        (t, m) => t.or(m),
    };
    let frame_rate = fps
        .or_else(|| {
            sources.iter().find_map(|s| match s {
                FrameSource::Video(p) => take::ffprobe_rate(p),
                FrameSource::Images(_) => None,
            })
        })
        .unwrap_or(30.0);
    let mut readers = sources
        .iter()
        .map(FrameReader::open)
        .collect::<Result<Vec<_>, _>>()?;
    let two_d_started = Instant::now();
    let mirror = MirrorCheck::new(&cameras, &blazepose.joints);
    let take_2d = take::estimate_take_2d(
        &blazepose,
        &mirror,
        &mut readers,
        max_frames,
        max_persons,
        |done| progress(done, total, two_d_started.elapsed().as_secs_f64()),
    )
    .await?;
    eprintln!();
    let relabelled: usize = take_2d.mirrored_views.iter().map(|(_, v)| v.len()).sum();
    if relabelled > 0 {
        eprintln!(
            "  {relabelled} view(s) in {} frame(s) had mirrored left/right labels and were relabelled",
            take_2d.mirrored_views.len()
        );
    }
    drop(readers);
    if take_2d.frames.is_empty() {
        bail!("no frame was read from {}", input.display());
    }
    timing_s.insert(
        "estimate_2d".to_string(),
        two_d_started.elapsed().as_secs_f64(),
    );
    Ok((blazepose, take_2d, frame_rate))
}

async fn run(args: RunArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let specs = read_calibration(
        &args.calibration.calibration,
        args.calibration.format.as_deref(),
    )?;
    let load_started = Instant::now();
    let pipeline = offline_pipeline(
        &args.models,
        args.ort_lib.as_deref(),
        args.intra_threads,
        (None, None, None),
        (None, None),
    )?;
    let mut timing_s = BTreeMap::new();
    timing_s.insert(
        "load_models".to_string(),
        load_started.elapsed().as_secs_f64(),
    );
    if !(1..=MAX_PERSONS_PER_VIEW).contains(&args.max_persons) {
        bail!("--max-persons must be 1 to {MAX_PERSONS_PER_VIEW}");
    }
    let cameras = cameras_from_specs(&specs)?;
    let manual_offsets = parse_offsets(&args.offsets, &cameras)?;
    let (blazepose, mut take_2d, frame_rate) = estimate_take_folder(
        &args.input,
        &specs,
        &pipeline,
        &args.models,
        args.max_frames,
        args.max_persons,
        args.fps,
        &mut timing_s,
    )
    .await?;
    let sync_started = Instant::now();
    let sync = match (args.sync, manual_offsets) {
        (SyncMode::Auto, _) => Some(auto_offsets(&cameras, &take_2d, args.max_offset)?),
        (SyncMode::None, Some(offsets)) => {
            Some(upose3d::sync::SyncReport::manual(&cameras, &offsets)?)
        }
        (SyncMode::None, None) => None,
    };
    if let Some(report) = &sync {
        print_offsets(report);
        timing_s.insert("sync".into(), sync_started.elapsed().as_secs_f64());
        let frames = std::mem::take(&mut take_2d.frames);
        take_2d.frames = upose3d::sync::apply_offsets(frames, &report.frame_offsets(), &Vec::new());
    }

    let name = args.name.clone().unwrap_or_else(|| {
        args.input
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "take".into())
    });
    let options = TriangulateOptions {
        method: args.method,
        acceleration_sd: args.acceleration_sd,
        bone_lengths: args.bone_lengths.map(|BoneLengthsArg::Fit| {
            upose3d::schema::BoneLengths::Fit(upose3d::schema::FitWord::Fit)
        }),
        ..Default::default()
    };
    let files = take::TakeFiles {
        out_dir: &args.out,
        name: &name,
        axes: args.trc_axes,
        formats: &args.formats,
        frame_rate,
    };
    if args.max_persons > 1 {
        let (output, written) = take::solve_persons_and_write(
            &pipeline,
            &specs,
            &blazepose.joints,
            take_2d.frames,
            &options,
            &files,
            sync,
            timing_s,
        )
        .await?;
        print_persons_summary(&output, started.elapsed().as_secs_f64());
        print_written(&written);
        return Ok(());
    }
    let (output, written) = take::solve_and_write(
        &pipeline,
        &specs,
        &blazepose,
        take_2d.single_person(),
        &options,
        &files,
        sync,
        timing_s,
    )
    .await?;
    let joints = output.joints.len();
    let answered: usize = output
        .frames
        .iter()
        .map(|f| f.keypoints3d.iter().filter(|p| p.is_some()).count())
        .sum();
    let errors: Vec<f64> = output
        .frames
        .iter()
        .flat_map(|f| f.reprojection_error_px.iter().flatten().copied())
        .collect();
    let mean_error = errors.iter().sum::<f64>() / errors.len().max(1) as f64;
    eprintln!(
        "{} frames, {joints} joints, {:.1} % of joint positions answered, mean reprojection error {mean_error:.2} px, {:.1} s in all",
        output.frames.len(),
        100.0 * answered as f64 / (output.frames.len() * joints).max(1) as f64,
        started.elapsed().as_secs_f64()
    );
    for health in output.rig_health.iter().filter(|h| h.is_flagged()) {
        eprintln!(
            "  camera {} looks {:?}: {:.1} px systematic ({:.1} sigma), pose error {:.2}°; try upose3d refine-rig",
            health.camera, health.verdict, health.systematic_px, health.ratio, health.pose_error.rotation_deg
        );
    }
    if let Some(fit) = &written.skeleton {
        // Millimetres where the rig is in metres: the distances are small.
        let (factor, units) = if output.units == "m" {
            (1000.0, "mm")
        } else {
            (1.0, output.units.as_str())
        };
        eprintln!(
            "skeleton fit: fitted keypoints {:.1} {units} from the solved ones on average (p95 {:.1} {units}, {} keypoints)",
            fit.mean * factor,
            fit.p95 * factor,
            fit.count,
        );
    }
    print_written(&written);
    Ok(())
}

/// `--offsets cam01=0,cam02=3` in camera order (unnamed cameras 0); `None` when empty.
fn parse_offsets(
    given: &[String],
    cameras: &[upose3d::camera::Camera],
) -> anyhow::Result<Option<Vec<i64>>> {
    if given.is_empty() {
        return Ok(None);
    }
    let mut offsets = vec![0i64; cameras.len()];
    for item in given {
        let (name, value) = item
            .split_once('=')
            .with_context(|| format!("--offsets: `{item}` is not camera=frames"))?;
        let c = cameras
            .iter()
            .position(|c| c.name() == name.trim())
            .with_context(|| {
                let names: Vec<&str> = cameras.iter().map(|c| c.name()).collect();
                format!(
                    "--offsets: no camera `{name}` in the calibration ({})",
                    names.join(", ")
                )
            })?;
        offsets[c] = value
            .trim()
            .parse()
            .with_context(|| format!("--offsets: `{value}` is not a whole number of frames"))?;
    }
    Ok(Some(offsets))
}

/// The offsets found from the take's 2D keypoints (score threshold applied).
fn auto_offsets(
    cameras: &[upose3d::camera::Camera],
    take_2d: &take::Take2d,
    max_offset: usize,
) -> anyhow::Result<upose3d::sync::SyncReport> {
    let keypoints = upose3d::pipeline::map_persons(&take_2d.frames, |p| {
        take::solve_keypoints(Some(p), p.len()).keypoints
    });
    Ok(upose3d::sync::Synchronizer::new(cameras, &keypoints, max_offset).offsets())
}

fn print_offsets(report: &upose3d::sync::SyncReport) {
    eprintln!("  frame offsets ({}):", report.mode);
    for o in &report.offsets {
        let cost = o
            .cost_px
            .map_or(String::new(), |c| format!(", epipolar {c:.1} px"));
        let confidence = o
            .confidence
            .map_or(String::new(), |c| format!(", confidence {c:.2}"));
        eprintln!("    {} {:+}{cost}{confidence}", o.camera, o.offset);
    }
}

fn print_persons_summary(output: &take::PersonsTakeOutput, seconds: f64) {
    eprintln!(
        "{} frames, {} people tracked, {:.1} s in all",
        output.frames.len(),
        output.tracks.len(),
        seconds
    );
    for track in &output.tracks {
        let mut errors: Vec<f64> = output
            .frames
            .iter()
            .flat_map(|f| f.persons.iter().filter(|p| p.id == track.id))
            .flat_map(|p| p.pose.reprojection_error_px.iter().flatten().copied())
            .collect();
        errors.sort_by(f64::total_cmp);
        let median = errors.get(errors.len() / 2).copied().unwrap_or(f64::NAN);
        eprintln!(
            "  person {}: frames {}–{}, found in {}, median reprojection error {median:.1} px",
            track.id, track.first_frame, track.last_frame, track.frames
        );
    }
}

fn print_written(written: &take::Written) {
    for path in &written.files {
        eprintln!("wrote {}", path.display());
    }
    for reason in &written.skipped {
        eprintln!("warning: not written: {reason}");
    }
}

async fn refine_rig(args: RefineRigArgs) -> anyhow::Result<()> {
    use upose3d::rigfit::{FreeCameras, RefineOptions};
    let started = Instant::now();
    let specs = read_calibration(
        &args.calibration.calibration,
        args.calibration.format.as_deref(),
    )?;
    let clip = if args.input.is_dir() {
        let pipeline = offline_pipeline(
            &args.models,
            args.ort_lib.as_deref(),
            args.intra_threads,
            (None, None, None),
            (None, None),
        )?;
        let mut timing_s = BTreeMap::new();
        let (blazepose, take_2d, _) = estimate_take_folder(
            &args.input,
            &specs,
            &pipeline,
            &args.models,
            args.max_frames,
            1,
            None,
            &mut timing_s,
        )
        .await?;
        take::take_clip(
            &specs,
            &blazepose.joints,
            &take_2d.single_person(),
            upose3d::triangulate::mle::Solver3d::Newton,
        )?
    } else {
        upose3d::rigfile::clip_from_json(&args.input, &specs)?
    };
    let free = match args.cameras.as_str() {
        "flagged" => FreeCameras::Flagged,
        "all" => FreeCameras::All,
        names => FreeCameras::Named(names.split(',').map(|n| n.trim().to_string()).collect()),
    };
    let options = RefineOptions {
        free,
        focal: args.focal,
    };
    let units = clip.units.clone();
    let refinement = upose3d::pipeline::refine_clip(clip, options).await?;
    eprintln!(
        "health before ({} frames, {} keypoints):",
        refinement.frames, refinement.observations
    );
    for line in
        upose3d::rigfile::summary_lines(&refinement.health_before, &refinement.changes, &units)
    {
        eprintln!("{line}");
    }
    let report = upose3d::rigfile::RefineReport::from_refinement(&refinement, &specs);
    if let Some(path) = &args.report {
        std::fs::write(path, serde_json::to_vec_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if !refinement.applied {
        eprintln!(
            "rig unchanged: {}; {} not written ({:.1} s)",
            refinement.reason.as_deref().unwrap_or("no improvement"),
            args.out.display(),
            started.elapsed().as_secs_f64()
        );
        return Ok(());
    }
    eprintln!("health after:");
    for line in
        upose3d::rigfile::summary_lines(&refinement.health_after, &refinement.changes, &units)
    {
        eprintln!("{line}");
    }
    upose3d::rigfile::write_calibration(&args.out, &report.cameras)?;
    eprintln!(
        "robust cost {:.1} → {:.1}, mean reprojection error {:.2} → {:.2} px; wrote {} ({:.1} s)",
        refinement.robust_cost_before,
        refinement.robust_cost_after,
        refinement.reprojection_px_before,
        refinement.reprojection_px_after,
        args.out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// The pipeline with every model of `models` loaded, for an offline command.
fn offline_pipeline(
    models: &std::path::Path,
    ort_lib: Option<&std::path::Path>,
    intra_threads: usize,
    (sigma_scale, covariance_scale, temporal_scale): (Option<f64>, Option<f64>, Option<f64>),
    (stride, max_sources): (Option<u64>, Option<u64>),
) -> anyhow::Result<Pipeline> {
    let library = locate_ort_library(ort_lib)?;
    let environment = init_ort(&library)?;
    let registry = ModelRegistry::load_dir(
        &environment,
        models,
        &RegistryOptions {
            intra_threads,
            pool_size: 1,
        },
    )?;
    let mut models = Models::from_registry(&registry)?;
    if let Some(compiler) = models.compiler.as_mut() {
        compiler.fusion.sigma_scale = sigma_scale.unwrap_or(compiler.fusion.sigma_scale);
        compiler.fusion.covariance_scale =
            covariance_scale.unwrap_or(compiler.fusion.covariance_scale);
        compiler.fusion.temporal_covariance_scale = temporal_scale
            .or(covariance_scale)
            .unwrap_or(compiler.fusion.temporal_covariance_scale);
        compiler.set_layout(stride, max_sources);
    }
    Ok(Pipeline::with_models(models))
}

fn eval_methods(names: &[String]) -> anyhow::Result<Vec<EvalMethod>> {
    names
        .iter()
        .map(|n| {
            EvalMethod::from_name(n.trim()).with_context(|| {
                format!("unknown method `{n}` (dlt, ransac, exclusion, mle, upose3d, mle+temporal, upose3d+temporal)")
            })
        })
        .collect()
}

async fn eval_persons(args: EvalPersonsArgs) -> anyhow::Result<()> {
    use upose3d::eval::persons::{evaluate_persons, PersonsEvalFile, PersonsSet};
    let methods = eval_methods(&args.methods)?;
    if !args.set.is_file() {
        bail!(
            "{} is missing: make it with `.venv/bin/python training/scripts/make_multiperson_set.py`",
            args.set.display()
        );
    }
    let mut set = PersonsSet::read(&args.set)?;
    if let Some(limit) = args.limit {
        set.clips.truncate(limit);
    }
    let pipeline = offline_pipeline(
        &args.models,
        args.ort_lib.as_deref(),
        args.intra_threads,
        (None, None, None),
        (None, None),
    )?;
    let mut reports = Vec::new();
    for method in methods {
        let started = Instant::now();
        let report = evaluate_persons(&pipeline, &set, method, args.acceleration_sd).await?;
        eprintln!(
            "{:<18} found {:>6.2} % ({}/{})  id switches {}  with bystander {}  mixed {}  split {}  MPJPE {:.1} mm vs alone {:.1} (x{:.3})  association {:.3} ms/frame  [{:.0} s]",
            report.method,
            100.0 * report.found_fraction,
            report.found,
            report.actor_frames,
            report.id_switches,
            report.persons_with_bystander,
            report.mixed_persons,
            report.split_persons,
            report.mpjpe_mm,
            report.solo_mpjpe_mm,
            report.mpjpe_ratio,
            report.association_ms_per_frame,
            started.elapsed().as_secs_f64()
        );
        reports.push(report);
    }
    let file = PersonsEvalFile {
        set: args.set.clone(),
        generator: set.generator.clone(),
        command: std::env::args().collect::<Vec<_>>().join(" "),
        git_head: git_head(),
        models: report::model_files(&args.models),
        reports,
    };
    let json = serde_json::to_string_pretty(&file)?;
    std::fs::write(&args.out, json + "\n")
        .with_context(|| format!("writing {}", args.out.display()))?;
    eprintln!("wrote {}", args.out.display());
    Ok(())
}

async fn eval(args: EvalArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let methods = eval_methods(&args.methods)?;
    let scaling_methods = eval_methods(&args.scaling_methods)?;
    if !args.set.is_file() {
        bail!(
            "{} is missing: make the sets with `.venv/bin/python training/scripts/make_bench_sets.py`",
            args.set.display()
        );
    }
    if !args.no_charts {
        plot::init_font(args.font.as_deref())?;
    }
    let load_average_start = report::load_average();
    for scale in [
        args.compiler_sigma_scale,
        args.compiler_covariance_scale,
        args.compiler_temporal_covariance_scale,
    ]
    .into_iter()
    .flatten()
    {
        anyhow::ensure!(
            scale.is_finite() && scale > 0.0,
            "--compiler-sigma-scale and the covariance scales take positive numbers"
        );
    }
    let pipeline = offline_pipeline(
        &args.models,
        args.ort_lib.as_deref(),
        args.intra_threads,
        (
            args.compiler_sigma_scale,
            args.compiler_covariance_scale,
            args.compiler_temporal_covariance_scale,
        ),
        (args.compiler_stride, args.compiler_max_sources),
    )?;
    let config = EvalConfig {
        main_set: args.set.clone(),
        methods,
        scaling_sets: report::scaling_files(&args.scaling_dir),
        scaling_methods,
        limit: args.limit,
        acceleration_sd: args.acceleration_sd,
    };
    eprintln!(
        "main set {}, {} scaling sets, {} rayon threads",
        config.main_set.display(),
        config.scaling_sets.len(),
        rayon::current_num_threads()
    );
    let mut progress = |set: &BenchSet, method: EvalMethod, p: &upose3d::eval::Predictions| {
        let total: f64 = p.ms_per_frame.iter().sum();
        eprintln!(
            "  {} views, {} samples: {} in {:.2} s ({:.1} s elapsed)",
            set.views(),
            set.samples.len(),
            method.name(),
            total * p.window as f64 / 1e3,
            started.elapsed().as_secs_f64()
        );
    };
    let (main, scaling) = run_eval(&pipeline, &config, &mut progress).await?;
    let aniposelib = args
        .aniposelib
        .is_file()
        .then(|| report::read_comparison(&args.aniposelib))
        .transpose()?;
    let load = args
        .load
        .is_file()
        .then(|| report::read_json(&args.load))
        .transpose()?;
    let report = EvalReport {
        command: std::iter::once("upose3d".to_string())
            .chain(std::env::args().skip(1))
            .collect::<Vec<_>>()
            .join(" "),
        git_head: git_head(),
        unix_time: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs()),
        rayon_threads: rayon::current_num_threads(),
        load_average: [load_average_start, report::load_average()],
        models: report::model_files(&args.models),
        main,
        scaling,
        aniposelib,
        load,
    };
    std::fs::create_dir_all(&args.out)?;
    let json_path = args.out.join("eval.json");
    std::fs::write(&json_path, serde_json::to_string_pretty(&report)? + "\n")?;
    let headline_path = args.out.join("headline.md");
    let headline = report.headline();
    std::fs::write(&headline_path, &headline)?;
    let charts = if args.no_charts {
        Vec::new()
    } else {
        report.write_charts(&args.out)?
    };
    println!("{headline}");
    eprintln!(
        "wrote {}, {} and {} charts in {:.1} s",
        json_path.display(),
        headline_path.display(),
        charts.len(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// The checkout's commit, when run inside one.
fn git_head() -> Option<String> {
    let out = std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn progress(done: usize, total: Option<usize>, seconds: f64) {
    const WIDTH: usize = 30;
    let rate = done as f64 / seconds.max(1e-9);
    let line = match total {
        Some(total) if total > 0 => {
            let filled = (WIDTH * done.min(total)) / total;
            format!(
                "\r  2D [{}{}] {done}/{total} frames, {rate:.1} frames/s",
                "#".repeat(filled),
                " ".repeat(WIDTH - filled)
            )
        }
        _ => format!("\r  2D {done} frames, {rate:.1} frames/s"),
    };
    let mut err = std::io::stderr();
    let _ = err.write_all(line.as_bytes());
    let _ = err.flush();
}
