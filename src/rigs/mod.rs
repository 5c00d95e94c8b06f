//! Registered rigs: named sets of calibrated cameras that requests refer to by id,
//! versioned (every write is a new version; the replaced ones are kept), and the
//! stores that hold them behind one interface:
//!
//! - [`FileRigStore`]: the default, embedded store of one server (`<data-dir>/rigs`);
//! - [`PostgresRigStore`]: one store shared by every replica (`--rig-store postgres://…`).
//!
//! Both give the same answers to the same calls: ids validated, cameras checked,
//! atomic writes, versions, the same limits. [`RigStore`] is what the HTTP and gRPC
//! layers hold; [`migrate_files_to`] copies a file store into another store.

mod file;
mod postgres;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use thiserror::Error;
use utoipa::ToSchema;

use crate::camera::{cameras_from_specs, CameraSpec};

pub use file::FileRigStore;
pub use postgres::{PostgresRigStore, OPERATION_TIMEOUT as POSTGRES_OPERATION_TIMEOUT};

/// Longest rig id.
pub const MAX_RIG_ID_LEN: usize = 64;
/// Most rigs one store holds.
pub const MAX_RIGS: usize = 1000;
/// Replaced versions kept per rig (older ones are removed).
pub const MAX_KEPT_VERSIONS: u64 = 100;
/// The `--rig-store` value of the file store in `--data-dir`.
pub const FILE_STORE: &str = "files";

#[derive(Debug, Error)]
pub enum RigError {
    #[error("invalid rig id `{id}`: use 1 to {MAX_RIG_ID_LEN} letters, digits, '-', '_' or '.', not starting with '.'")]
    InvalidId { id: String },
    #[error("no rig `{id}` is registered")]
    NotFound { id: String },
    #[error("rig `{id}` has no version {version} (current: {current}; the last {MAX_KEPT_VERSIONS} are kept)")]
    NoVersion {
        id: String,
        version: u64,
        current: u64,
    },
    #[error("{field}: {message}")]
    InvalidCameras { field: String, message: String },
    #[error("the server already stores {MAX_RIGS} rigs; delete one first")]
    Full,
    #[error("rig storage failed at {path}: {message}")]
    Io { path: PathBuf, message: String },
    /// The store cannot be reached now (a database that is down or refuses
    /// connections); the same call may succeed later.
    #[error("the rig store ({store}) is unavailable: {message}")]
    Unavailable { store: String, message: String },
    /// The store answered with an error that retrying will not fix.
    #[error("the rig store ({store}) failed: {message}")]
    Store { store: String, message: String },
    /// `--rig-store` names no store this server knows.
    #[error("--rig-store `{given}`: give `{FILE_STORE}` or a postgres://… URL")]
    UnknownStore { given: String },
}

/// A stored rig.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Rig {
    pub id: String,
    pub cameras: Vec<CameraSpec>,
    /// 1 for the first write, one more for each write since.
    #[serde(default = "first_version")]
    pub version: u64,
}

fn first_version() -> u64 {
    1
}

impl Rig {
    /// The error for a `version` of this (current) rig that is not kept.
    fn no_version(&self, version: u64) -> RigError {
        RigError::NoVersion {
            id: self.id.clone(),
            version,
            current: self.version,
        }
    }
}

/// Whether `id` is a safe rig id (also a safe file name: no separators, no `..`).
pub fn valid_rig_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= MAX_RIG_ID_LEN
        && !id.starts_with('.')
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

/// An error unless `id` is a valid rig id.
fn checked_id(id: &str) -> Result<(), RigError> {
    if valid_rig_id(id) {
        Ok(())
    } else {
        Err(RigError::InvalidId { id: id.to_string() })
    }
}

/// Checks that the cameras form a valid rig (unique names, every field valid).
pub fn check_cameras(cameras: &[CameraSpec]) -> Result<(), RigError> {
    if cameras.is_empty() {
        return Err(RigError::InvalidCameras {
            field: "cameras".into(),
            message: "a rig needs at least one camera".into(),
        });
    }
    cameras_from_specs(cameras)
        .map(drop)
        .map_err(|e| RigError::InvalidCameras {
            field: e.field().unwrap_or("cameras").to_string(),
            message: e.to_string(),
        })
}

/// Which store `--rig-store` names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RigStoreSpec {
    /// The file store in the data folder.
    Files,
    /// A PostgreSQL database (the connection URL, which may hold a password).
    Postgres(String),
}

impl RigStoreSpec {
    /// Parses a `--rig-store` value.
    pub fn parse(given: &str) -> Result<Self, RigError> {
        let given = given.trim();
        if given.is_empty() || given == FILE_STORE {
            Ok(Self::Files)
        } else if given.starts_with("postgres://") || given.starts_with("postgresql://") {
            Ok(Self::Postgres(given.to_string()))
        } else {
            Err(RigError::UnknownStore {
                given: postgres::redacted(given),
            })
        }
    }
}

/// The rig store a server holds: the same calls on either backend. Writes on the
/// file store run on the blocking pool (they fsync); the PostgreSQL store's calls
/// are bounded in time and answer [`RigError::Unavailable`] while it is down.
#[derive(Clone)]
pub enum RigStore {
    Files(Arc<FileRigStore>),
    Postgres(Arc<PostgresRigStore>),
}

impl RigStore {
    /// The file store in `data_dir` (see [`FileRigStore::open`]).
    pub fn open_files(data_dir: &Path) -> Result<Self, RigError> {
        Ok(Self::Files(Arc::new(FileRigStore::open(data_dir)?)))
    }

    /// The store `spec` names. A PostgreSQL store that is down at start is no
    /// error: it is created unready, and its schema is brought up to date on the
    /// first call that reaches the database.
    pub async fn open(spec: &RigStoreSpec, data_dir: &Path) -> Result<Self, RigError> {
        match spec {
            RigStoreSpec::Files => Self::open_files(data_dir),
            RigStoreSpec::Postgres(url) => {
                let store = PostgresRigStore::connect(url)?;
                if let Err(e) = store.ensure_schema().await {
                    tracing::warn!(error = %e, "the rig store is not reachable yet; /health/ready answers 503 until it is");
                }
                Ok(Self::Postgres(Arc::new(store)))
            }
        }
    }

    /// Where the rigs are, for logs and health answers (no password).
    pub fn describe(&self) -> String {
        match self {
            Self::Files(store) => format!("files in {}", store.folder().display()),
            Self::Postgres(store) => store.describe().to_string(),
        }
    }

    /// Ok when the store can serve reads and writes now.
    pub async fn check_ready(&self) -> Result<(), RigError> {
        match self {
            Self::Files(_) => Ok(()),
            Self::Postgres(store) => store.check_ready().await,
        }
    }

    /// The current version of a rig.
    pub async fn get_rig(&self, id: &str) -> Result<Rig, RigError> {
        match self {
            Self::Files(store) => store.get_rig(id),
            Self::Postgres(store) => store.get_rig(id).await,
        }
    }

    /// Version `version` of a rig: the current one or a kept replaced one.
    pub async fn get_version(&self, id: &str, version: u64) -> Result<Rig, RigError> {
        match self {
            Self::Files(store) => store.get_version(id, version),
            Self::Postgres(store) => store.get_version(id, version).await,
        }
    }

    /// Every rig, by id.
    pub async fn list(&self) -> Result<Vec<Rig>, RigError> {
        match self {
            Self::Files(store) => Ok(store.list()),
            Self::Postgres(store) => store.list().await,
        }
    }

    /// Stores the cameras as the rig's next version (its first when new); the
    /// stored rig and whether it is new.
    pub async fn put_version(
        &self,
        id: &str,
        cameras: Vec<CameraSpec>,
    ) -> Result<(Rig, bool), RigError> {
        match self {
            Self::Files(store) => {
                let store = Arc::clone(store);
                let id = id.to_string();
                blocking(move || store.put_version(&id, cameras)).await
            }
            Self::Postgres(store) => store.put_version(id, cameras).await,
        }
    }

    /// Deletes a rig and its kept versions.
    pub async fn delete(&self, id: &str) -> Result<(), RigError> {
        match self {
            Self::Files(store) => {
                let store = Arc::clone(store);
                let id = id.to_string();
                blocking(move || store.delete(&id)).await
            }
            Self::Postgres(store) => store.delete(id).await,
        }
    }

    /// Stores a rig with its version number and kept history as they are (a
    /// migration); false, with nothing written, when the id is taken.
    async fn import(&self, rig: &Rig, history: &[Rig]) -> Result<bool, RigError> {
        match self {
            Self::Files(_) => Err(RigError::Store {
                store: self.describe(),
                message: "migrations write to a postgres:// store".into(),
            }),
            Self::Postgres(store) => store.import(rig, history).await,
        }
    }
}

/// Runs a file-store call on the blocking pool.
async fn blocking<T: Send + 'static>(
    call: impl FnOnce() -> Result<T, RigError> + Send + 'static,
) -> Result<T, RigError> {
    tokio::task::spawn_blocking(call)
        .await
        .map_err(|e| RigError::Store {
            store: "files".into(),
            message: format!("the write task failed: {e}"),
        })?
}

/// What a migration did with one rig.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MigrationOutcome {
    /// Copied with its version number and kept versions.
    Copied { version: u64, kept: usize },
    /// Already in the target with the same cameras: nothing written.
    AlreadyThere { version: u64 },
    /// In the target with other cameras: written as its next version (`--overwrite`).
    Overwritten { version: u64 },
    /// In the target with other cameras: left as it is.
    Conflict { from_version: u64, to_version: u64 },
}

/// Copies every rig of a file store into `target` (a PostgreSQL store): a rig
/// that is new there keeps its version number and kept versions; one that is
/// there with the same cameras is left alone; one that differs is a conflict,
/// or with `overwrite` the file's cameras become the target's next version.
/// Nothing in the file store changes. The outcome per rig id.
pub async fn migrate_files_to(
    from: &FileRigStore,
    target: &RigStore,
    overwrite: bool,
) -> Result<Vec<(String, MigrationOutcome)>, RigError> {
    let mut outcomes = Vec::new();
    for rig in from.list() {
        let outcome = migrate_rig(from, target, &rig, overwrite).await?;
        outcomes.push((rig.id.clone(), outcome));
    }
    Ok(outcomes)
}

/// Attempts at one rig while other clients create it between the lookup and the
/// write (each attempt looks again).
const MIGRATION_ATTEMPTS: usize = 3;

async fn migrate_rig(
    from: &FileRigStore,
    target: &RigStore,
    rig: &Rig,
    overwrite: bool,
) -> Result<MigrationOutcome, RigError> {
    for _ in 0..MIGRATION_ATTEMPTS {
        let existing = match target.get_rig(&rig.id).await {
            Err(RigError::NotFound { .. }) => None,
            Err(e) => return Err(e),
            Ok(existing) => Some(existing),
        };
        let Some(existing) = existing else {
            let history = from.history(&rig.id)?;
            if target.import(rig, &history).await? {
                return Ok(MigrationOutcome::Copied {
                    version: rig.version,
                    kept: history.len(),
                });
            }
            continue;
        };
        return Ok(if existing.cameras == rig.cameras {
            MigrationOutcome::AlreadyThere {
                version: existing.version,
            }
        } else if overwrite {
            let (stored, _) = target.put_version(&rig.id, rig.cameras.clone()).await?;
            MigrationOutcome::Overwritten {
                version: stored.version,
            }
        } else {
            MigrationOutcome::Conflict {
                from_version: rig.version,
                to_version: existing.version,
            }
        });
    }
    Err(RigError::Store {
        store: target.describe(),
        message: format!(
            "rig `{}` was created and deleted by other clients during {MIGRATION_ATTEMPTS} attempts to copy it",
            rig.id
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_store_flag_names_files_or_a_postgres_url_and_never_echoes_a_password() {
        assert_eq!(RigStoreSpec::parse("files").unwrap(), RigStoreSpec::Files);
        assert_eq!(RigStoreSpec::parse("").unwrap(), RigStoreSpec::Files);
        assert!(matches!(
            RigStoreSpec::parse("postgresql://u@db/rigs").unwrap(),
            RigStoreSpec::Postgres(_)
        ));
        let error = RigStoreSpec::parse("mysql://user:hunter2@db/rigs").unwrap_err();
        assert!(matches!(error, RigError::UnknownStore { .. }));
        assert!(!error.to_string().contains("hunter2"), "{error}");
    }
}
