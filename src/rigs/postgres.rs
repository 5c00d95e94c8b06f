//! The PostgreSQL rig store: one store for every replica of the service. Rigs are
//! rows of `upose3d_rigs` (cameras as JSONB), the replaced versions rows of
//! `upose3d_rig_versions`; every write is one transaction, and writers are
//! serialized by a table lock, so two replicas writing the same rig get two
//! consecutive versions and the rig limit holds. The schema is migrated at start
//! (under an advisory lock: replicas starting together migrate once). Nothing is
//! cached: a rig written through one replica is what the next read through any
//! other returns. A database that is down makes every call answer
//! [`RigError::Unavailable`] within [`OPERATION_TIMEOUT`]; the pool reconnects
//! when it is back.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use deadpool_postgres::{Manager, ManagerConfig, Pool, PoolError, RecyclingMethod, Runtime};
use tokio_postgres::error::SqlState;
use tokio_postgres::types::Json;
use tokio_postgres::{NoTls, Row};

use super::{check_cameras, checked_id, Rig, RigError, MAX_KEPT_VERSIONS, MAX_RIGS};
use crate::camera::CameraSpec;

/// Longest wait for one store call (a connection, its queries, the commit).
pub const OPERATION_TIMEOUT: Duration = Duration::from_secs(5);
/// Longest wait for a new connection.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(3);
/// Connections kept per server.
const POOL_SIZE: usize = 8;
/// The advisory lock key the schema migration holds ("upose3d" in ASCII).
const MIGRATION_LOCK_KEY: i64 = 0x0075_706f_7365_3364;

/// The schema, one step per version; a step is never edited once released, a
/// change is a new step.
const MIGRATIONS: &[&str] = &[
    // 1: rigs and their kept versions.
    "CREATE TABLE upose3d_rigs (
         id TEXT PRIMARY KEY,
         version BIGINT NOT NULL CHECK (version >= 1),
         cameras JSONB NOT NULL,
         updated_at TIMESTAMPTZ NOT NULL DEFAULT now()
     );
     CREATE TABLE upose3d_rig_versions (
         id TEXT NOT NULL REFERENCES upose3d_rigs (id) ON DELETE CASCADE,
         version BIGINT NOT NULL CHECK (version >= 1),
         cameras JSONB NOT NULL,
         PRIMARY KEY (id, version)
     );",
];

/// Rigs in a PostgreSQL database.
pub struct PostgresRigStore {
    pool: Pool,
    /// `postgres://user@host:port/db`, without the password.
    target: String,
    schema_ready: AtomicBool,
}

/// The URL with any password replaced by `***` (for logs and errors).
pub fn redacted(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    let (authority, path) = rest.split_once('/').unwrap_or((rest, ""));
    let authority = match authority.rsplit_once('@') {
        Some((user_info, host)) => {
            let user = user_info.split(':').next().unwrap_or("");
            if user_info.contains(':') {
                format!("{user}:***@{host}")
            } else {
                format!("{user}@{host}")
            }
        }
        None => authority.to_string(),
    };
    let path = path.split('?').next().unwrap_or("");
    format!("{scheme}://{authority}/{path}")
}

impl PostgresRigStore {
    /// A store on the database at `url` (no connection is made yet).
    pub fn connect(url: &str) -> Result<Self, RigError> {
        let target = redacted(url);
        let mut config: tokio_postgres::Config = url.parse().map_err(|e| RigError::Store {
            store: target.clone(),
            message: format!("not a valid PostgreSQL URL: {e}"),
        })?;
        if config.get_connect_timeout().is_none() {
            config.connect_timeout(CONNECT_TIMEOUT);
        }
        if config.get_application_name().is_none() {
            config.application_name("upose3d");
        }
        let manager = Manager::from_config(
            config,
            NoTls,
            ManagerConfig {
                recycling_method: RecyclingMethod::Verified,
            },
        );
        let pool = Pool::builder(manager)
            .max_size(POOL_SIZE)
            .runtime(Runtime::Tokio1)
            .wait_timeout(Some(OPERATION_TIMEOUT))
            .create_timeout(Some(CONNECT_TIMEOUT))
            .recycle_timeout(Some(CONNECT_TIMEOUT))
            .build()
            .map_err(|e| RigError::Store {
                store: target.clone(),
                message: e.to_string(),
            })?;
        Ok(Self {
            pool,
            target: format!("PostgreSQL at {target}"),
            schema_ready: AtomicBool::new(false),
        })
    }

    /// Where the rigs are (no password).
    pub fn describe(&self) -> &str {
        &self.target
    }

    /// Brings the schema up to date (once per process; every replica may call it,
    /// the advisory lock makes one of them do the work).
    pub async fn ensure_schema(&self) -> Result<(), RigError> {
        if self.schema_ready.load(Ordering::Acquire) {
            return Ok(());
        }
        self.bounded(self.migrate()).await?;
        self.schema_ready.store(true, Ordering::Release);
        Ok(())
    }

    async fn migrate(&self) -> Result<(), RigError> {
        let mut client = self.client().await?;
        let transaction = client.transaction().await.map_err(|e| self.error(e))?;
        transaction
            .execute("SELECT pg_advisory_xact_lock($1)", &[&MIGRATION_LOCK_KEY])
            .await
            .map_err(|e| self.error(e))?;
        transaction
            .batch_execute(
                "CREATE TABLE IF NOT EXISTS upose3d_schema (
                     version INTEGER PRIMARY KEY,
                     applied_at TIMESTAMPTZ NOT NULL DEFAULT now()
                 )",
            )
            .await
            .map_err(|e| self.error(e))?;
        let row = transaction
            .query_one("SELECT COALESCE(MAX(version), 0) FROM upose3d_schema", &[])
            .await
            .map_err(|e| self.error(e))?;
        let applied: i32 = row.try_get(0).map_err(|e| self.error(e))?;
        let known = MIGRATIONS.len() as i32;
        if applied > known {
            return Err(RigError::Store {
                store: self.target.clone(),
                message: format!(
                    "the database's schema is version {applied}, newer than this server's {known}: run the newer server"
                ),
            });
        }
        for (step, sql) in (1..).zip(MIGRATIONS).skip(applied as usize) {
            transaction
                .batch_execute(sql)
                .await
                .map_err(|e| self.error(e))?;
            transaction
                .execute("INSERT INTO upose3d_schema (version) VALUES ($1)", &[&step])
                .await
                .map_err(|e| self.error(e))?;
            tracing::info!(store = %self.target, version = step, "rig store schema migrated");
        }
        transaction.commit().await.map_err(|e| self.error(e))
    }

    /// Ok when the database answers and the schema is current.
    pub async fn check_ready(&self) -> Result<(), RigError> {
        self.ensure_schema().await?;
        self.bounded(async {
            let client = self.client().await?;
            client
                .query_one("SELECT 1", &[])
                .await
                .map(drop)
                .map_err(|e| self.error(e))
        })
        .await
    }

    pub async fn get_rig(&self, id: &str) -> Result<Rig, RigError> {
        checked_id(id)?;
        self.ensure_schema().await?;
        self.bounded(async {
            let client = self.client().await?;
            let row = client
                .query_opt(
                    "SELECT version, cameras FROM upose3d_rigs WHERE id = $1",
                    &[&id],
                )
                .await
                .map_err(|e| self.error(e))?
                .ok_or_else(|| RigError::NotFound { id: id.to_string() })?;
            self.rig_of(id, &row, 0)
        })
        .await
    }

    pub async fn get_version(&self, id: &str, version: u64) -> Result<Rig, RigError> {
        let current = self.get_rig(id).await?;
        if version == current.version {
            return Ok(current);
        }
        let missing = || current.no_version(version);
        let Ok(wanted) = i64::try_from(version) else {
            return Err(missing());
        };
        self.bounded(async {
            let client = self.client().await?;
            let row = client
                .query_opt(
                    "SELECT version, cameras FROM upose3d_rig_versions WHERE id = $1 AND version = $2",
                    &[&id, &wanted],
                )
                .await
                .map_err(|e| self.error(e))?
                .ok_or_else(missing)?;
            self.rig_of(id, &row, 0)
        })
        .await
    }

    pub async fn list(&self) -> Result<Vec<Rig>, RigError> {
        self.ensure_schema().await?;
        self.bounded(async {
            let client = self.client().await?;
            let rows = client
                .query(
                    "SELECT id, version, cameras FROM upose3d_rigs ORDER BY id",
                    &[],
                )
                .await
                .map_err(|e| self.error(e))?;
            rows.iter()
                .map(|row| {
                    let id: String = row.try_get(0).map_err(|e| self.error(e))?;
                    self.rig_of(&id, row, 1)
                })
                .collect()
        })
        .await
    }

    /// Stores the cameras as the rig's next version, keeping the replaced one.
    pub async fn put_version(
        &self,
        id: &str,
        cameras: Vec<CameraSpec>,
    ) -> Result<(Rig, bool), RigError> {
        checked_id(id)?;
        check_cameras(&cameras)?;
        self.ensure_schema().await?;
        self.bounded(self.write_version(id, cameras)).await
    }

    async fn write_version(
        &self,
        id: &str,
        cameras: Vec<CameraSpec>,
    ) -> Result<(Rig, bool), RigError> {
        let mut client = self.client().await?;
        let transaction = client.transaction().await.map_err(|e| self.error(e))?;
        lock_writers(&transaction)
            .await
            .map_err(|e| self.error(e))?;
        let previous: Option<i64> = transaction
            .query_opt("SELECT version FROM upose3d_rigs WHERE id = $1", &[&id])
            .await
            .map_err(|e| self.error(e))?
            .map(|row| row.try_get(0))
            .transpose()
            .map_err(|e| self.error(e))?;
        let json = Json(&cameras);
        let version = match previous {
            None => {
                self.check_room(&transaction).await?;
                transaction
                    .execute(
                        "INSERT INTO upose3d_rigs (id, version, cameras) VALUES ($1, 1, $2)",
                        &[&id, &json],
                    )
                    .await
                    .map_err(|e| self.error(e))?;
                1
            }
            Some(previous) => {
                transaction
                    .execute(
                        "INSERT INTO upose3d_rig_versions (id, version, cameras)
                         SELECT id, version, cameras FROM upose3d_rigs WHERE id = $1
                         ON CONFLICT (id, version) DO NOTHING",
                        &[&id],
                    )
                    .await
                    .map_err(|e| self.error(e))?;
                let oldest_kept = previous - MAX_KEPT_VERSIONS as i64;
                transaction
                    .execute(
                        "DELETE FROM upose3d_rig_versions WHERE id = $1 AND version <= $2",
                        &[&id, &oldest_kept],
                    )
                    .await
                    .map_err(|e| self.error(e))?;
                transaction
                    .execute(
                        "UPDATE upose3d_rigs SET version = $2, cameras = $3, updated_at = now() WHERE id = $1",
                        &[&id, &(previous + 1), &json],
                    )
                    .await
                    .map_err(|e| self.error(e))?;
                previous + 1
            }
        };
        transaction.commit().await.map_err(|e| self.error(e))?;
        let rig = Rig {
            id: id.to_string(),
            cameras,
            version: version as u64,
        };
        Ok((rig, previous.is_none()))
    }

    /// Deletes the rig and its kept versions.
    pub async fn delete(&self, id: &str) -> Result<(), RigError> {
        checked_id(id)?;
        self.ensure_schema().await?;
        self.bounded(async {
            let client = self.client().await?;
            let deleted = client
                .execute("DELETE FROM upose3d_rigs WHERE id = $1", &[&id])
                .await
                .map_err(|e| self.error(e))?;
            if deleted == 0 {
                return Err(RigError::NotFound { id: id.to_string() });
            }
            Ok(())
        })
        .await
    }

    /// Stores a rig with its version and kept versions as they are (migration
    /// from another store); false, with nothing written, when the id is taken.
    pub async fn import(&self, rig: &Rig, history: &[Rig]) -> Result<bool, RigError> {
        checked_id(&rig.id)?;
        check_cameras(&rig.cameras)?;
        self.ensure_schema().await?;
        self.bounded(self.write_imported(rig, history)).await
    }

    async fn write_imported(&self, rig: &Rig, history: &[Rig]) -> Result<bool, RigError> {
        let version = stored_version(rig)?;
        let mut client = self.client().await?;
        let transaction = client.transaction().await.map_err(|e| self.error(e))?;
        lock_writers(&transaction)
            .await
            .map_err(|e| self.error(e))?;
        self.check_room(&transaction).await?;
        let inserted = transaction
            .execute(
                "INSERT INTO upose3d_rigs (id, version, cameras) VALUES ($1, $2, $3)
                 ON CONFLICT (id) DO NOTHING",
                &[&rig.id, &version, &Json(&rig.cameras)],
            )
            .await
            .map_err(|e| self.error(e))?;
        if inserted == 0 {
            return Ok(false);
        }
        for kept in history.iter().filter(|k| k.version < rig.version) {
            transaction
                .execute(
                    "INSERT INTO upose3d_rig_versions (id, version, cameras) VALUES ($1, $2, $3)",
                    &[&rig.id, &stored_version(kept)?, &Json(&kept.cameras)],
                )
                .await
                .map_err(|e| self.error(e))?;
        }
        transaction.commit().await.map_err(|e| self.error(e))?;
        Ok(true)
    }

    /// [`RigError::Full`] when the store holds [`MAX_RIGS`] (under the writers' lock).
    async fn check_room(
        &self,
        transaction: &deadpool_postgres::Transaction<'_>,
    ) -> Result<(), RigError> {
        let count: i64 = transaction
            .query_one("SELECT count(*) FROM upose3d_rigs", &[])
            .await
            .map_err(|e| self.error(e))?
            .try_get(0)
            .map_err(|e| self.error(e))?;
        if count >= MAX_RIGS as i64 {
            return Err(RigError::Full);
        }
        Ok(())
    }

    /// A pooled connection, or why there is none.
    async fn client(&self) -> Result<deadpool_postgres::Client, RigError> {
        self.pool.get().await.map_err(|e| match e {
            PoolError::Backend(e) => self.error(e),
            other => self.unavailable(other.to_string()),
        })
    }

    /// `call`, or [`RigError::Unavailable`] past [`OPERATION_TIMEOUT`].
    async fn bounded<T>(
        &self,
        call: impl std::future::Future<Output = Result<T, RigError>>,
    ) -> Result<T, RigError> {
        tokio::time::timeout(OPERATION_TIMEOUT, call)
            .await
            .unwrap_or_else(|_| {
                Err(self.unavailable(format!(
                    "no answer within {} s",
                    OPERATION_TIMEOUT.as_secs()
                )))
            })
    }

    /// The rig of a row whose columns `first` and `first + 1` are its version and
    /// cameras; a row that does not read as one is a store failure, not a panic.
    fn rig_of(&self, id: &str, row: &Row, first: usize) -> Result<Rig, RigError> {
        let corrupt = |message: String| RigError::Store {
            store: self.target.clone(),
            message: format!("stored rig `{id}`: {message}"),
        };
        let version: i64 = row.try_get(first).map_err(|e| corrupt(e.to_string()))?;
        let Json(cameras): Json<Vec<CameraSpec>> =
            row.try_get(first + 1).map_err(|e| corrupt(e.to_string()))?;
        let version = u64::try_from(version).map_err(|e| corrupt(e.to_string()))?;
        Ok(Rig {
            id: id.to_string(),
            cameras,
            version,
        })
    }

    fn unavailable(&self, message: String) -> RigError {
        RigError::Unavailable {
            store: self.target.clone(),
            message,
        }
    }

    /// A database error: unavailable when the connection or the server is the
    /// cause (a retry may succeed), a store failure otherwise.
    fn error(&self, error: tokio_postgres::Error) -> RigError {
        let message = error.to_string();
        match error.code() {
            Some(code) if !is_transient(code) => RigError::Store {
                store: self.target.clone(),
                message: error
                    .as_db_error()
                    .map_or(message, |db| db.message().to_string()),
            },
            _ => self.unavailable(message),
        }
    }
}

/// Serializes the writers (readers are not blocked): the version increments and
/// the rig count are read and written under it.
async fn lock_writers(
    transaction: &deadpool_postgres::Transaction<'_>,
) -> Result<(), tokio_postgres::Error> {
    transaction
        .batch_execute("LOCK TABLE upose3d_rigs IN SHARE ROW EXCLUSIVE MODE")
        .await
}

/// SQL states that mean the server cannot serve now (connection exceptions,
/// insufficient resources, operator intervention such as a shutdown).
fn is_transient(code: &SqlState) -> bool {
    let class = code.code().get(..2).unwrap_or("");
    matches!(class, "08" | "53" | "57")
}

fn stored_version(rig: &Rig) -> Result<i64, RigError> {
    i64::try_from(rig.version)
        .ok()
        .filter(|v| *v >= 1)
        .ok_or_else(|| RigError::InvalidCameras {
            field: "version".into(),
            message: format!("rig `{}`: version {} cannot be stored", rig.id, rig.version),
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_are_redacted_of_their_password_and_query() {
        assert_eq!(
            redacted("postgres://rigs:s3cret@db.lab:5432/upose3d?sslmode=disable"),
            "postgres://rigs:***@db.lab:5432/upose3d"
        );
        assert_eq!(
            redacted("postgresql://rigs@db/upose3d"),
            "postgresql://rigs@db/upose3d"
        );
        assert_eq!(redacted("postgres://db"), "postgres://db/");
    }

    #[test]
    fn connection_and_shutdown_states_are_transient_and_constraint_errors_are_not() {
        assert!(is_transient(&SqlState::ADMIN_SHUTDOWN));
        assert!(is_transient(&SqlState::CONNECTION_FAILURE));
        assert!(is_transient(&SqlState::TOO_MANY_CONNECTIONS));
        assert!(!is_transient(&SqlState::UNIQUE_VIOLATION));
        assert!(!is_transient(&SqlState::UNDEFINED_TABLE));
    }

    #[tokio::test]
    async fn a_store_nobody_listens_on_answers_unavailable_not_a_failure() {
        // Port 1 on the loopback: connection refused at once.
        let store = PostgresRigStore::connect("postgres://upose3d:pw@127.0.0.1:1/rigs")
            .expect("a valid URL");
        let error = store.get_rig("lab").await.unwrap_err();
        assert!(matches!(error, RigError::Unavailable { .. }), "{error:?}");
        assert!(!error.to_string().contains("pw@"), "{error}");
        assert!(store.check_ready().await.is_err());
    }
}
