//! The sessions of one server: created, looked up (which keeps them alive),
//! deleted, and expired when idle; their number is capped. Sessions live in
//! this process's memory only: a restart loses them (and the frames in flight).
//! Behind a load balancer each replica has an id (`--replica-id`) that starts
//! the ids of the sessions it creates (`<replica>.<uuid>`): the balancer routes
//! a session's requests by that prefix, and a replica asked for a session of
//! another one answers [`SessionError::Elsewhere`] naming the owner.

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
    /// This replica's id, the prefix of its sessions' ids (none: a lone server).
    replica: Option<String>,
}

/// Separates the replica id from the rest of a session id.
const REPLICA_SEPARATOR: char = '.';
/// Longest replica id (a DNS label, so a pod name fits).
pub const MAX_REPLICA_ID_LEN: usize = 63;

/// Whether `id` can be a replica id: 1 to 63 ASCII letters, digits or '-', not
/// starting or ending with '-' (a DNS label, as Kubernetes pod names are).
pub fn valid_replica_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= MAX_REPLICA_ID_LEN
        && !id.starts_with('-')
        && !id.ends_with('-')
        && id.chars().all(|c| c.is_ascii_alphanumeric() || c == '-')
}

/// The replica a session id names, if it names one.
pub fn owner_of(session_id: &str) -> Option<&str> {
    session_id
        .split_once(REPLICA_SEPARATOR)
        .map(|(owner, _)| owner)
        .filter(|owner| valid_replica_id(owner))
}

impl SessionStore {
    pub fn new(limits: SessionLimits) -> Self {
        Self {
            limits,
            sessions: Mutex::new(HashMap::new()),
            replica: None,
        }
    }

    /// The store of replica `replica` (its sessions' ids start with it).
    pub fn for_replica(limits: SessionLimits, replica: Option<String>) -> Self {
        Self {
            replica,
            ..Self::new(limits)
        }
    }

    /// A new session id: `<replica>.<uuid>`, or the uuid alone for a lone server.
    pub fn new_id(&self) -> String {
        let uuid = uuid::Uuid::new_v4().simple().to_string();
        match &self.replica {
            Some(replica) => format!("{replica}{REPLICA_SEPARATOR}{uuid}"),
            None => uuid,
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

    /// The error for a session this store does not hold: another replica's,
    /// or unknown here.
    fn not_found(&self, id: &str) -> SessionError {
        match (owner_of(id), &self.replica) {
            (Some(owner), Some(replica)) if owner != replica => SessionError::Elsewhere {
                id: id.to_string(),
                owner: owner.to_string(),
                replica: replica.clone(),
            },
            _ => SessionError::NotFound {
                id: id.to_string(),
                idle_s: self.limits.idle.as_secs_f64(),
            },
        }
    }
}

fn sweep(sessions: &mut HashMap<String, Entry>, now: Instant, idle: Duration) -> usize {
    let before = sessions.len();
    sessions.retain(|_, entry| now.duration_since(entry.touched) <= idle);
    before - sessions.len()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_replica_names_its_sessions_and_points_at_the_owner_of_another_replicas() {
        let store = SessionStore::for_replica(SessionLimits::default(), Some("upose3d-1".into()));
        let id = store.new_id();
        assert_eq!(owner_of(&id), Some("upose3d-1"), "{id}");
        assert!(matches!(
            store.get("upose3d-0.0123abcd"),
            Err(SessionError::Elsewhere { owner, replica, .. }) if owner == "upose3d-0" && replica == "upose3d-1"
        ));
        assert!(matches!(
            store.remove("upose3d-0.0123abcd"),
            Err(SessionError::Elsewhere { .. })
        ));
        // Its own id that it no longer holds (expired, deleted): unknown, not elsewhere.
        assert!(matches!(store.get(&id), Err(SessionError::NotFound { .. })));

        let lone = SessionStore::new(SessionLimits::default());
        let id = lone.new_id();
        assert_eq!(
            owner_of(&id),
            None,
            "a lone server's ids name no replica: {id}"
        );
        assert!(matches!(
            lone.get("upose3d-0.0123abcd"),
            Err(SessionError::NotFound { .. })
        ));
    }

    #[test]
    fn replica_ids_are_dns_labels() {
        for good in ["a", "upose3d-0", "Stage2", &"x".repeat(63)] {
            assert!(valid_replica_id(good), "{good:?} refused");
        }
        for bad in ["", "-a", "a-", "a.b", "a_b", "a/b", &"x".repeat(64)] {
            assert!(!valid_replica_id(bad), "{bad:?} accepted");
        }
    }
}
