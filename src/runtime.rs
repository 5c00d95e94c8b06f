//! ONNX Runtime provisioning: finds `libonnxruntime` and initialises the `ort`
//! environment once per process (the crate is built with `load-dynamic`, so no
//! binary is ever downloaded).

use std::path::{Path, PathBuf};

use thiserror::Error;

/// The ONNX Runtime version this build is written against (PyPI `onnxruntime==1.31.1`).
pub const ORT_VERSION: &str = "1.31.1";
/// The command that provisions the library into [`DEFAULT_ORT_DIR`].
pub const SETUP_COMMAND: &str = "scripts/setup-ort.sh";
/// Default folder (relative to the repository root) that `scripts/setup-ort.sh` fills.
pub const DEFAULT_ORT_DIR: &str = "third_party/onnxruntime";
/// Environment variable understood by `ort` itself, honoured after ours.
const ORT_DYLIB_ENV: &str = "ORT_DYLIB_PATH";
/// System-wide location used by the Docker image.
const SYSTEM_ORT_DIR: &str = "/usr/local/lib/upose3d";

#[derive(Debug, Error)]
pub enum RuntimeError {
    #[error(
        "ONNX Runtime library not found (looked for {}); run `{SETUP_COMMAND}` to fetch \
         libonnxruntime.so.{ORT_VERSION} from the PyPI wheel, or pass --ort-lib / set \
         UPOSE3D_ORT_LIB",
        .searched.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
    )]
    NotFound { searched: Vec<PathBuf> },
    #[error("ONNX Runtime library {path} (from {source_name}) does not exist; run `{SETUP_COMMAND}` or fix the path")]
    MissingFile {
        path: PathBuf,
        source_name: &'static str,
    },
    #[error("failed to load ONNX Runtime from {path}: {message}")]
    Load { path: PathBuf, message: String },
}

/// Where a library path came from, for error messages and logs.
#[derive(Debug, Clone)]
pub struct OrtLibrary {
    pub path: PathBuf,
    pub source_name: &'static str,
}

/// Resolves the library: `--ort-lib` / `UPOSE3D_ORT_LIB` (both arrive as `explicit`),
/// then `ORT_DYLIB_PATH`, then the default folders.
pub fn locate_ort_library(explicit: Option<&Path>) -> Result<OrtLibrary, RuntimeError> {
    if let Some(path) = explicit {
        return existing(path.to_path_buf(), "--ort-lib / UPOSE3D_ORT_LIB");
    }
    if let Some(path) = std::env::var_os(ORT_DYLIB_ENV).filter(|v| !v.is_empty()) {
        return existing(PathBuf::from(path), ORT_DYLIB_ENV);
    }
    let searched = default_candidates();
    searched
        .iter()
        .find(|p| p.is_file())
        .map(|p| OrtLibrary {
            path: p.clone(),
            source_name: "default folder",
        })
        .ok_or(RuntimeError::NotFound { searched })
}

fn existing(path: PathBuf, source_name: &'static str) -> Result<OrtLibrary, RuntimeError> {
    if path.is_file() {
        Ok(OrtLibrary { path, source_name })
    } else {
        Err(RuntimeError::MissingFile { path, source_name })
    }
}

/// The default folder relative to the working directory, to the executable's
/// ancestors (so `target/release/upose3d` finds the repository's copy), and the
/// system folder of the container image.
fn default_candidates() -> Vec<PathBuf> {
    let file_name = format!("libonnxruntime.so.{ORT_VERSION}");
    let mut roots: Vec<PathBuf> = Vec::new();
    if let Ok(cwd) = std::env::current_dir() {
        roots.push(cwd);
    }
    if let Ok(exe) = std::env::current_exe() {
        roots.extend(exe.ancestors().skip(1).take(4).map(Path::to_path_buf));
    }
    let mut candidates: Vec<PathBuf> = roots
        .iter()
        .map(|root| root.join(DEFAULT_ORT_DIR).join(&file_name))
        .collect();
    candidates.push(Path::new(SYSTEM_ORT_DIR).join(&file_name));
    candidates.dedup();
    candidates
}

/// Loads the library and builds the process-wide `ort` environment. Call once,
/// before any session is built; sessions are created from the returned environment.
pub fn init_ort(library: &OrtLibrary) -> Result<ort::environment::Environment, RuntimeError> {
    let load_error = |message: String| RuntimeError::Load {
        path: library.path.clone(),
        message,
    };
    let builder = ort::init_from(&library.path).map_err(|e| load_error(e.to_string()))?;
    builder
        .with_name("upose3d")
        .build()
        .map_err(|e| load_error(e.to_string()))
}
