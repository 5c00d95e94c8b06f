//! A fixed pool of ONNX Runtime sessions for one model. `Session::run` needs
//! `&mut self`, so each inference checks a session out, runs it on the blocking
//! thread pool (never on the async workers) and puts it back, also on panic.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, PoisonError};

use ndarray::ArrayD;
use ort::session::Session;
use ort::value::Tensor;
use tokio::sync::Semaphore;

use super::ModelError;

/// A named f32 input tensor.
pub type NamedTensor = (String, ArrayD<f32>);
/// The f32 outputs of one inference, by output name.
pub type TensorMap = HashMap<String, ArrayD<f32>>;

pub struct SessionPool {
    model: String,
    idle: Mutex<Vec<Session>>,
    permits: Semaphore,
    size: usize,
    usage: Mutex<PoolUsage>,
}

/// What the pool's sessions have done since start: inferences and the seconds
/// spent inside `Session::run` (with tensor conversion), for `/metrics`.
#[derive(Debug, Clone, Copy, Default)]
pub struct PoolUsage {
    pub inferences: u64,
    pub seconds: f64,
}

/// Returns its session to the pool when dropped.
struct CheckedOut<'a> {
    pool: &'a SessionPool,
    session: Option<Session>,
}

impl Drop for CheckedOut<'_> {
    fn drop(&mut self) {
        if let Some(session) = self.session.take() {
            self.pool
                .idle
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .push(session);
        }
    }
}

impl SessionPool {
    pub fn new(model: impl Into<String>, sessions: Vec<Session>) -> Self {
        let size = sessions.len();
        Self {
            model: model.into(),
            idle: Mutex::new(sessions),
            permits: Semaphore::new(size),
            size,
            usage: Mutex::new(PoolUsage::default()),
        }
    }

    pub fn size(&self) -> usize {
        self.size
    }

    pub fn model(&self) -> &str {
        &self.model
    }

    /// Inferences run and seconds spent in them so far.
    pub fn usage(&self) -> PoolUsage {
        *self.usage.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Runs one inference without blocking an async worker: waits for a free
    /// session, then runs it on tokio's blocking pool.
    pub async fn run(self: &Arc<Self>, inputs: Vec<NamedTensor>) -> Result<TensorMap, ModelError> {
        let _permit = self.permits.acquire().await.map_err(|_| self.closed())?;
        let pool = Arc::clone(self);
        tokio::task::spawn_blocking(move || pool.run_now(inputs))
            .await
            .map_err(|e| ModelError::Inference {
                model: self.model.clone(),
                message: e.to_string(),
            })?
    }

    /// Runs one inference on the calling thread, on whichever session is idle.
    /// Callers hold a permit (see [`SessionPool::run`]) or run before serving
    /// starts (warm-up), so a session is always free.
    pub fn run_now(&self, inputs: Vec<NamedTensor>) -> Result<TensorMap, ModelError> {
        let session = self
            .idle
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .pop()
            .ok_or_else(|| self.closed())?;
        let mut checked_out = CheckedOut {
            pool: self,
            session: Some(session),
        };
        let session = checked_out.session.as_mut().ok_or_else(|| self.closed())?;
        let started = std::time::Instant::now();
        let result = run_session(&self.model, session, inputs);
        let elapsed = started.elapsed().as_secs_f64();
        let mut usage = self.usage.lock().unwrap_or_else(PoisonError::into_inner);
        usage.inferences += 1;
        usage.seconds += elapsed;
        result
    }

    /// Runs `inputs` once on every session of the pool (the warm-up check).
    pub fn run_on_every_session(&self, inputs: &[NamedTensor]) -> Result<(), ModelError> {
        let mut sessions =
            std::mem::take(&mut *self.idle.lock().unwrap_or_else(PoisonError::into_inner));
        let result = sessions
            .iter_mut()
            .try_for_each(|s| run_session(&self.model, s, inputs.to_vec()).map(drop));
        self.idle
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .append(&mut sessions);
        result
    }

    fn closed(&self) -> ModelError {
        ModelError::PoolClosed {
            model: self.model.clone(),
        }
    }
}

fn run_session(
    model: &str,
    session: &mut Session,
    inputs: Vec<NamedTensor>,
) -> Result<TensorMap, ModelError> {
    let fail = |message: String| ModelError::Inference {
        model: model.to_string(),
        message,
    };
    let values = inputs
        .into_iter()
        .map(|(name, array)| Tensor::from_array(array).map(|t| (name, t)))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| fail(e.to_string()))?;
    let outputs = session.run(values).map_err(|e| fail(e.to_string()))?;
    let mut map = TensorMap::new();
    for (name, value) in outputs.iter() {
        let array = value
            .try_extract_array::<f32>()
            .map_err(|e| fail(format!("output `{name}`: {e}")))?;
        map.insert(name.to_string(), array.to_owned());
    }
    Ok(map)
}
