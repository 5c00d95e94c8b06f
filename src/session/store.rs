//! The sessions of one server: created, looked up (which keeps them alive),
//! deleted, and expired when idle; their number is capped. Sessions live in
//! this process's memory only: a restart loses them (and the frames in flight).

use std::collections::HashMap;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use super::{Session, SessionError};

/// Default most open sessions.
pub const DEFAULT_MAX_SESSIONS: usize = 128;
/// Default idle seconds before a session is deleted.
pub const DEFAULT_SESSION_IDLE_S: u64 = 300;

/// How many sessions, and how long an idle one lives.
#[derive(Debug, Clone, Copy)]
pub struct SessionLimits {
    pub max_sessions: usize,
    pub idle: Duration,
}

impl Default for SessionLimits {
    fn default() -> Self {
        Self {
            max_sessions: DEFAULT_MAX_SESSIONS,
            idle: Duration::from_secs(DEFAULT_SESSION_IDLE_S),
        }
    }
}

struct Entry {
    session: Arc<tokio::sync::Mutex<Session>>,
    touched: Instant,
}

/// The open sessions.
pub struct SessionStore {
    limits: SessionLimits,
    sessions: Mutex<HashMap<String, Entry>>,
}

impl SessionStore {
    pub fn new(limits: SessionLimits) -> Self {
        Self {
            limits,
            sessions: Mutex::new(HashMap::new()),
        }
    }

    pub fn limits(&self) -> SessionLimits {
        self.limits
    }

    fn locked(&self) -> std::sync::MutexGuard<'_, HashMap<String, Entry>> {
        self.sessions.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Opens a session (expired ones are swept first to make room).
    pub fn insert(
        &self,
        session: Session,
    ) -> Result<Arc<tokio::sync::Mutex<Session>>, SessionError> {
        let now = Instant::now();
        let mut sessions = self.locked();
        sweep(&mut sessions, now, self.limits.idle);
        if sessions.len() >= self.limits.max_sessions {
            return Err(SessionError::Full {
                max: self.limits.max_sessions,
            });
        }
        let id = session.id.clone();
        let session = Arc::new(tokio::sync::Mutex::new(session));
        sessions.insert(
            id,
            Entry {
                session: Arc::clone(&session),
                touched: now,
            },
        );
        Ok(session)
    }

    /// The session `id`, kept alive for another idle period.
    pub fn get(&self, id: &str) -> Result<Arc<tokio::sync::Mutex<Session>>, SessionError> {
        let now = Instant::now();
        let mut sessions = self.locked();
        match sessions.get_mut(id) {
            Some(entry) if now.duration_since(entry.touched) <= self.limits.idle => {
                entry.touched = now;
                Ok(Arc::clone(&entry.session))
            }
            Some(_) => {
                sessions.remove(id);
                Err(self.not_found(id))
            }
            None => Err(self.not_found(id)),
        }
    }

    /// Marks `id` used now (at the end of a long append).
    pub fn touch(&self, id: &str) {
        if let Some(entry) = self.locked().get_mut(id) {
            entry.touched = Instant::now();
        }
    }

    /// Seconds of idleness `id` has left.
    pub fn expires_in_s(&self, id: &str) -> f64 {
        self.locked().get(id).map_or(0.0, |entry| {
            self.limits
                .idle
                .saturating_sub(entry.touched.elapsed())
                .as_secs_f64()
        })
    }

    pub fn remove(&self, id: &str) -> Result<(), SessionError> {
        match self.locked().remove(id) {
            Some(_) => Ok(()),
            None => Err(self.not_found(id)),
        }
    }

    /// Deletes the sessions idle longer than the limit; returns how many.
    pub fn sweep(&self) -> usize {
        sweep(&mut self.locked(), Instant::now(), self.limits.idle)
    }

    pub fn len(&self) -> usize {
        self.locked().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn not_found(&self, id: &str) -> SessionError {
        SessionError::NotFound {
            id: id.to_string(),
            idle_s: self.limits.idle.as_secs_f64(),
        }
    }
}

fn sweep(sessions: &mut HashMap<String, Entry>, now: Instant, idle: Duration) -> usize {
    let before = sessions.len();
    sessions.retain(|_, entry| now.duration_since(entry.touched) <= idle);
    before - sessions.len()
}
