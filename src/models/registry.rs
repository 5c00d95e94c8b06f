//! Loads every `*.onnx` in the model directory, validates it, builds its
//! session pool and warms every session up with one inference.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use ndarray::ArrayD;
use ort::environment::Environment;
use ort::session::{builder::GraphOptimizationLevel, Session};
use rayon::prelude::*;
use serde::Serialize;
use utoipa::ToSchema;

use super::metadata::{ModelKind, ModelMetadata, TensorSpec};
use super::pool::{NamedTensor, SessionPool};
use super::ModelError;

const MODEL_EXTENSION: &str = "onnx";

/// How sessions are built.
#[derive(Debug, Clone)]
pub struct RegistryOptions {
    /// Intra-op threads per session.
    pub intra_threads: usize,
    /// Sessions per model.
    pub pool_size: usize,
}

/// One loaded model.
#[derive(Serialize, ToSchema)]
pub struct LoadedModel {
    /// File stem: `models/compiler-coco17-t9.onnx` is `compiler-coco17-t9`.
    pub name: String,
    #[schema(value_type = String)]
    pub path: PathBuf,
    pub metadata: ModelMetadata,
    pub inputs: Vec<TensorSpec>,
    pub outputs: Vec<TensorSpec>,
    pub pool_size: usize,
    /// Milliseconds the warm-up inference took (first session).
    pub warm_up_ms: f64,
    #[serde(skip)]
    #[schema(ignore)]
    pub pool: Arc<SessionPool>,
}

impl LoadedModel {
    /// The path of the model's flow file (metadata `flow`, beside the model), if any.
    pub fn flow_path(&self) -> Option<PathBuf> {
        self.metadata
            .flow
            .as_ref()
            .map(|flow| self.path.parent().unwrap_or(Path::new(".")).join(flow))
    }
}

/// Every model of the model directory, by name.
#[derive(Default)]
pub struct ModelRegistry {
    models: BTreeMap<String, Arc<LoadedModel>>,
}

impl ModelRegistry {
    /// Loads and warms up every model in `dir`. Any failure stops the load: a
    /// server that silently lacks a model is worse than one that does not start.
    pub fn load_dir(
        env: &Environment,
        dir: &Path,
        options: &RegistryOptions,
    ) -> Result<Self, ModelError> {
        let files = model_files(dir)?;
        // Models (and each model's sessions) are built in parallel: session creation
        // (graph optimization) is most of the start-up time. Errors and logs keep file order.
        let loaded: Vec<Result<LoadedModel, ModelError>> = files
            .par_iter()
            .map(|path| load_model(env, path, options))
            .collect();
        let mut models = BTreeMap::new();
        for model in loaded {
            let model = model?;
            tracing::info!(
                model = %model.name,
                kind = ?model.metadata.kind,
                joints = model.metadata.joint_names.len(),
                sessions = model.pool_size,
                warm_up_ms = model.warm_up_ms,
                "model loaded"
            );
            models.insert(model.name.clone(), Arc::new(model));
        }
        Ok(Self { models })
    }

    /// Every model of several folders (the default set and extra ones); a model name
    /// in two folders is an error.
    pub fn load_dirs(
        env: &Environment,
        dirs: &[PathBuf],
        options: &RegistryOptions,
    ) -> Result<Self, ModelError> {
        let mut models: BTreeMap<String, Arc<LoadedModel>> = BTreeMap::new();
        let mut origin: BTreeMap<String, PathBuf> = BTreeMap::new();
        for dir in dirs {
            for (name, model) in Self::load_dir(env, dir, options)?.models {
                if let Some(first) = origin.get(&name) {
                    return Err(ModelError::Duplicate {
                        model: name,
                        first: first.clone(),
                        second: dir.clone(),
                    });
                }
                origin.insert(name.clone(), dir.clone());
                models.insert(name, model);
            }
        }
        Ok(Self { models })
    }

    pub fn models(&self) -> impl Iterator<Item = &Arc<LoadedModel>> {
        self.models.values()
    }

    pub fn get(&self, name: &str) -> Option<&Arc<LoadedModel>> {
        self.models.get(name)
    }

    /// The first model of a kind (in name order), for the defaults.
    pub fn first_of_kind(&self, kind: ModelKind) -> Option<&Arc<LoadedModel>> {
        self.models.values().find(|m| m.metadata.kind == kind)
    }

    pub fn len(&self) -> usize {
        self.models.len()
    }

    pub fn is_empty(&self) -> bool {
        self.models.is_empty()
    }
}

fn model_files(dir: &Path) -> Result<Vec<PathBuf>, ModelError> {
    let read_error = |e: std::io::Error| ModelError::ReadDir {
        path: dir.to_path_buf(),
        message: e.to_string(),
    };
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(read_error)?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && p.extension().is_some_and(|e| e == MODEL_EXTENSION))
        .collect();
    files.sort();
    Ok(files)
}

fn model_name(path: &Path) -> String {
    path.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn load_model(
    env: &Environment,
    path: &Path,
    options: &RegistryOptions,
) -> Result<LoadedModel, ModelError> {
    let name = model_name(path);
    let sessions = (0..options.pool_size.max(1))
        .into_par_iter()
        .map(|_| build_session(env, &name, path, options.intra_threads))
        .collect::<Result<Vec<_>, _>>()?;
    let first = &sessions[0];
    let metadata = ModelMetadata::parse(&name, read_metadata(&name, first)?)?;
    let inputs: Vec<TensorSpec> = first.inputs().iter().map(tensor_spec).collect();
    let outputs: Vec<TensorSpec> = first.outputs().iter().map(tensor_spec).collect();
    metadata.check_signature(&name, &inputs, &outputs)?;
    check_flow_file(&name, path, &metadata)?;

    let pool_size = sessions.len();
    let pool = Arc::new(SessionPool::new(name.clone(), sessions));
    let warm_up_inputs = warm_up_inputs(&metadata, &inputs);
    let started = std::time::Instant::now();
    pool.run_on_every_session(&warm_up_inputs)
        .map_err(|e| ModelError::WarmUp {
            model: name.clone(),
            message: e.to_string(),
        })?;
    let warm_up_ms = started.elapsed().as_secs_f64() * 1e3 / pool_size as f64;
    Ok(LoadedModel {
        name,
        path: path.to_path_buf(),
        metadata,
        inputs,
        outputs,
        pool_size,
        warm_up_ms,
        pool,
    })
}

/// One ONNX Runtime session for `path`, built as the pool builds its sessions
/// (all graph optimizations, `intra_threads` threads).
pub fn build_session(
    env: &Environment,
    name: &str,
    path: &Path,
    intra_threads: usize,
) -> Result<Session, ModelError> {
    let fail = |message: String| ModelError::Load {
        model: name.to_string(),
        message,
    };
    Session::builder(env)
        .map_err(|e| fail(e.to_string()))?
        .with_optimization_level(GraphOptimizationLevel::Level3)
        .map_err(|e| fail(e.to_string()))?
        .with_intra_threads(intra_threads.max(1))
        .map_err(|e| fail(e.to_string()))?
        .commit_from_file(path)
        .map_err(|e| fail(e.to_string()))
}

fn read_metadata(name: &str, session: &Session) -> Result<BTreeMap<String, String>, ModelError> {
    let fail = |message: String| ModelError::Load {
        model: name.to_string(),
        message,
    };
    let metadata = session.metadata().map_err(|e| fail(e.to_string()))?;
    let keys = metadata.custom_keys().map_err(|e| fail(e.to_string()))?;
    Ok(keys
        .into_iter()
        .filter_map(|k| metadata.custom(&k).map(|v| (k, v)))
        .collect())
}

fn tensor_spec(outlet: &ort::value::Outlet) -> TensorSpec {
    let dtype = outlet.dtype();
    TensorSpec {
        name: outlet.name().to_string(),
        shape: dtype
            .tensor_shape()
            .map(|s| s.iter().copied().collect())
            .unwrap_or_default(),
        element_type: dtype
            .tensor_type()
            .map(|t| t.to_string())
            .unwrap_or_else(|| "non-tensor".to_string()),
    }
}

fn check_flow_file(name: &str, path: &Path, metadata: &ModelMetadata) -> Result<(), ModelError> {
    let Some(flow) = &metadata.flow else {
        return Ok(());
    };
    let flow_path = path.parent().unwrap_or(Path::new(".")).join(flow);
    if flow_path.is_file() {
        Ok(())
    } else {
        Err(ModelError::MissingFlow {
            model: name.to_string(),
            path: flow_path,
        })
    }
}

/// Zero inputs of the warm-up shape; the compiler's mask is all valid so the
/// forward pass exercises the attention paths.
fn warm_up_inputs(metadata: &ModelMetadata, inputs: &[TensorSpec]) -> Vec<NamedTensor> {
    inputs
        .iter()
        .map(|spec| {
            let shape = metadata.warm_up_shape(spec);
            let array = if spec.name == "mask" {
                ArrayD::ones(shape)
            } else {
                ArrayD::zeros(shape)
            };
            (spec.name.clone(), array)
        })
        .collect()
}
