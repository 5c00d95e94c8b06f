//! Registered rigs: named sets of calibrated cameras that requests refer to by id.
//! They live in memory and in `<data-dir>/rigs/<id>.json`, written atomically
//! (temporary file, fsync, rename, fsync of the folder), so a crash at any moment
//! leaves either the old or the new rig, never a broken file.

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::{PoisonError, RwLock};

use serde::{Deserialize, Serialize};
use thiserror::Error;
use utoipa::ToSchema;

use crate::camera::{cameras_from_specs, CameraSpec};

/// Longest rig id.
pub const MAX_RIG_ID_LEN: usize = 64;
/// Most rigs one server stores.
pub const MAX_RIGS: usize = 1000;
const RIGS_FOLDER: &str = "rigs";
const RIG_EXTENSION: &str = "json";
const TEMP_SUFFIX: &str = ".tmp";

#[derive(Debug, Error)]
pub enum RigError {
    #[error("invalid rig id `{id}`: use 1 to {MAX_RIG_ID_LEN} letters, digits, '-', '_' or '.', not starting with '.'")]
    InvalidId { id: String },
    #[error("no rig `{id}` is registered")]
    NotFound { id: String },
    #[error("{field}: {message}")]
    InvalidCameras { field: String, message: String },
    #[error("the server already stores {MAX_RIGS} rigs; delete one first")]
    Full,
    #[error("rig storage failed at {path}: {message}")]
    Io { path: PathBuf, message: String },
}

/// A stored rig.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Rig {
    pub id: String,
    pub cameras: Vec<CameraSpec>,
}

pub struct RigStore {
    folder: PathBuf,
    rigs: RwLock<BTreeMap<String, Rig>>,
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

fn io_error(path: &Path, e: std::io::Error) -> RigError {
    RigError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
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

impl RigStore {
    /// Opens (creating if needed) `<data_dir>/rigs` and loads every valid rig in it.
    /// Leftover temporary files of an interrupted write are removed; a file that
    /// does not parse is reported and skipped, never deleted.
    pub fn open(data_dir: &Path) -> Result<Self, RigError> {
        let folder = data_dir.join(RIGS_FOLDER);
        fs::create_dir_all(&folder).map_err(|e| io_error(&folder, e))?;
        let mut rigs = BTreeMap::new();
        for entry in fs::read_dir(&folder)
            .map_err(|e| io_error(&folder, e))?
            .flatten()
        {
            let path = entry.path();
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.ends_with(TEMP_SUFFIX) {
                let _ = fs::remove_file(&path);
                continue;
            }
            match load_rig(&path) {
                Ok(rig) => {
                    rigs.insert(rig.id.clone(), rig);
                }
                Err(message) => {
                    tracing::warn!(path = %path.display(), %message, "skipping unreadable rig file")
                }
            }
        }
        Ok(Self {
            folder,
            rigs: RwLock::new(rigs),
        })
    }

    fn path_of(&self, id: &str) -> PathBuf {
        self.folder.join(format!("{id}.{RIG_EXTENSION}"))
    }

    pub fn get(&self, id: &str) -> Result<Vec<CameraSpec>, RigError> {
        if !valid_rig_id(id) {
            return Err(RigError::InvalidId { id: id.to_string() });
        }
        let rigs = self.rigs.read().unwrap_or_else(PoisonError::into_inner);
        rigs.get(id)
            .map(|r| r.cameras.clone())
            .ok_or_else(|| RigError::NotFound { id: id.to_string() })
    }

    pub fn list(&self) -> Vec<Rig> {
        self.rigs
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .values()
            .cloned()
            .collect()
    }

    /// Stores the rig (replacing one of the same id); true when it is new.
    pub fn put(&self, id: &str, cameras: Vec<CameraSpec>) -> Result<bool, RigError> {
        if !valid_rig_id(id) {
            return Err(RigError::InvalidId { id: id.to_string() });
        }
        check_cameras(&cameras)?;
        let rig = Rig {
            id: id.to_string(),
            cameras,
        };
        let mut rigs = self.rigs.write().unwrap_or_else(PoisonError::into_inner);
        let created = !rigs.contains_key(id);
        if created && rigs.len() >= MAX_RIGS {
            return Err(RigError::Full);
        }
        write_atomically(&self.path_of(id), &rig)?;
        rigs.insert(id.to_string(), rig);
        Ok(created)
    }

    pub fn delete(&self, id: &str) -> Result<(), RigError> {
        if !valid_rig_id(id) {
            return Err(RigError::InvalidId { id: id.to_string() });
        }
        let mut rigs = self.rigs.write().unwrap_or_else(PoisonError::into_inner);
        if !rigs.contains_key(id) {
            return Err(RigError::NotFound { id: id.to_string() });
        }
        let path = self.path_of(id);
        fs::remove_file(&path).map_err(|e| io_error(&path, e))?;
        sync_folder(&self.folder)?;
        rigs.remove(id);
        Ok(())
    }
}

fn load_rig(path: &Path) -> Result<Rig, String> {
    let text = fs::read_to_string(path).map_err(|e| e.to_string())?;
    let rig: Rig = serde_json::from_str(&text).map_err(|e| e.to_string())?;
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    if rig.id != stem || !valid_rig_id(&rig.id) {
        return Err(format!("rig id `{}` does not match its file name", rig.id));
    }
    check_cameras(&rig.cameras).map_err(|e| e.to_string())?;
    Ok(rig)
}

fn write_atomically(path: &Path, rig: &Rig) -> Result<(), RigError> {
    let bytes = serde_json::to_vec_pretty(rig).map_err(|e| RigError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let temp = path.with_extension(format!("{RIG_EXTENSION}{TEMP_SUFFIX}"));
    let mut file = File::create(&temp).map_err(|e| io_error(&temp, e))?;
    file.write_all(&bytes)
        .and_then(|()| file.sync_all())
        .map_err(|e| io_error(&temp, e))?;
    drop(file);
    fs::rename(&temp, path).map_err(|e| io_error(path, e))?;
    let folder = path.parent().unwrap_or(Path::new("."));
    sync_folder(folder)
}

fn sync_folder(folder: &Path) -> Result<(), RigError> {
    File::open(folder)
        .and_then(|f| f.sync_all())
        .map_err(|e| io_error(folder, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rig_ids_cannot_escape_the_folder() {
        for bad in [
            "",
            "..",
            "../etc",
            "a/b",
            ".hidden",
            "a\\b",
            "a b",
            &"x".repeat(65),
        ] {
            assert!(!valid_rig_id(bad), "{bad:?} accepted");
        }
        for good in ["studio-a", "rig_01", "lab.v2", "A9"] {
            assert!(valid_rig_id(good), "{good:?} refused");
        }
    }
}
