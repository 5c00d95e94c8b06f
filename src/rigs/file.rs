//! The file rig store (the default, embedded: nothing to install): rigs in memory
//! and in `<data-dir>/rigs/<id>.json`, written atomically (temporary file, fsync,
//! rename, fsync of the folder), so a crash at any moment leaves either the old or
//! the new rig, never a broken file. Every write makes a new version; the versions
//! it replaced are kept in `<id>.versions/<N>.json` (the last `MAX_KEPT_VERSIONS`).

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::{PoisonError, RwLock};

use super::{check_cameras, checked_id, valid_rig_id, Rig, RigError, MAX_KEPT_VERSIONS, MAX_RIGS};
use crate::camera::CameraSpec;

const RIGS_FOLDER: &str = "rigs";
const RIG_EXTENSION: &str = "json";
const TEMP_SUFFIX: &str = ".tmp";
const VERSIONS_SUFFIX: &str = ".versions";

/// Rigs in a data folder, cached in memory (one process owns the folder).
pub struct FileRigStore {
    folder: PathBuf,
    rigs: RwLock<BTreeMap<String, Rig>>,
}

fn io_error(path: &Path, e: std::io::Error) -> RigError {
    RigError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

impl FileRigStore {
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
            if path.is_dir() {
                continue;
            }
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

    /// The folder the rigs are in.
    pub fn folder(&self) -> &Path {
        &self.folder
    }

    fn path_of(&self, id: &str) -> PathBuf {
        self.folder.join(format!("{id}.{RIG_EXTENSION}"))
    }

    fn versions_of(&self, id: &str) -> PathBuf {
        self.folder.join(format!("{id}{VERSIONS_SUFFIX}"))
    }

    pub fn get(&self, id: &str) -> Result<Vec<CameraSpec>, RigError> {
        self.get_rig(id).map(|r| r.cameras)
    }

    /// The current version of a rig.
    pub fn get_rig(&self, id: &str) -> Result<Rig, RigError> {
        checked_id(id)?;
        let rigs = self.rigs.read().unwrap_or_else(PoisonError::into_inner);
        rigs.get(id)
            .cloned()
            .ok_or_else(|| RigError::NotFound { id: id.to_string() })
    }

    /// Version `version` of a rig: the current one, or a replaced one kept on disk.
    pub fn get_version(&self, id: &str, version: u64) -> Result<Rig, RigError> {
        let current = self.get_rig(id)?;
        if version == current.version {
            return Ok(current);
        }
        let missing = || current.no_version(version);
        if version == 0 || version > current.version {
            return Err(missing());
        }
        let path = self
            .versions_of(id)
            .join(format!("{version}.{RIG_EXTENSION}"));
        let text = fs::read_to_string(&path).map_err(|_| missing())?;
        let rig: Rig = serde_json::from_str(&text).map_err(|e| RigError::Io {
            path: path.clone(),
            message: e.to_string(),
        })?;
        Ok(rig)
    }

    /// The replaced versions of a rig kept on disk, oldest first (the current one
    /// is not among them); a kept file that does not parse is an error.
    pub fn history(&self, id: &str) -> Result<Vec<Rig>, RigError> {
        let current = self.get_rig(id)?;
        let first = current.version.saturating_sub(MAX_KEPT_VERSIONS).max(1);
        let mut kept = Vec::new();
        for version in first..current.version {
            let path = self
                .versions_of(id)
                .join(format!("{version}.{RIG_EXTENSION}"));
            if !path.exists() {
                continue;
            }
            kept.push(self.get_version(id, version)?);
        }
        Ok(kept)
    }

    pub fn list(&self) -> Vec<Rig> {
        self.rigs
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .values()
            .cloned()
            .collect()
    }

    /// Stores the rig as its next version, keeping the replaced one; the stored rig
    /// and whether it is new.
    pub fn put_version(&self, id: &str, cameras: Vec<CameraSpec>) -> Result<(Rig, bool), RigError> {
        checked_id(id)?;
        check_cameras(&cameras)?;
        let mut rigs = self.rigs.write().unwrap_or_else(PoisonError::into_inner);
        let previous = rigs.get(id).cloned();
        if previous.is_none() && rigs.len() >= MAX_RIGS {
            return Err(RigError::Full);
        }
        if let Some(previous) = &previous {
            self.keep_version(previous)?;
        }
        let rig = Rig {
            id: id.to_string(),
            cameras,
            version: previous.as_ref().map_or(1, |p| p.version + 1),
        };
        write_atomically(&self.path_of(id), &rig)?;
        rigs.insert(id.to_string(), rig.clone());
        Ok((rig, previous.is_none()))
    }

    /// Writes a replaced version beside the rig and drops the ones past the limit.
    fn keep_version(&self, rig: &Rig) -> Result<(), RigError> {
        let folder = self.versions_of(&rig.id);
        fs::create_dir_all(&folder).map_err(|e| io_error(&folder, e))?;
        write_atomically(
            &folder.join(format!("{}.{RIG_EXTENSION}", rig.version)),
            rig,
        )?;
        if rig.version > MAX_KEPT_VERSIONS {
            let old = folder.join(format!(
                "{}.{RIG_EXTENSION}",
                rig.version - MAX_KEPT_VERSIONS
            ));
            let _ = fs::remove_file(old);
        }
        Ok(())
    }

    pub fn delete(&self, id: &str) -> Result<(), RigError> {
        checked_id(id)?;
        let mut rigs = self.rigs.write().unwrap_or_else(PoisonError::into_inner);
        if !rigs.contains_key(id) {
            return Err(RigError::NotFound { id: id.to_string() });
        }
        let path = self.path_of(id);
        fs::remove_file(&path).map_err(|e| io_error(&path, e))?;
        let versions = self.versions_of(id);
        if versions.exists() {
            fs::remove_dir_all(&versions).map_err(|e| io_error(&versions, e))?;
        }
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

    fn cameras(x: f64) -> Vec<CameraSpec> {
        let camera = |name: &str, ry: f64| {
            serde_json::from_value(
                serde_json::json!({"name": name, "width": 640, "height": 480,
                "K": [[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]],
                "rvec": [0.0, ry, 0.0], "t": [x, 0.0, 3.0]}),
            )
            .expect("camera")
        };
        vec![camera("a", 0.0), camera("b", 0.3)]
    }

    #[test]
    fn every_write_is_a_version_and_replaced_ones_are_kept_across_a_restart() {
        let dir = tempfile::tempdir().expect("dir");
        let store = FileRigStore::open(dir.path()).expect("store");
        assert_eq!(
            store
                .put_version("lab", cameras(1.0))
                .expect("v1")
                .0
                .version,
            1
        );
        assert_eq!(
            store
                .put_version("lab", cameras(2.0))
                .expect("v2")
                .0
                .version,
            2
        );
        let store = FileRigStore::open(dir.path()).expect("reopened");
        assert_eq!(store.get_rig("lab").expect("current").version, 2);
        assert_eq!(
            store.get_version("lab", 1).expect("v1").cameras[0].translation[0],
            1.0
        );
        assert_eq!(
            store.get_version("lab", 2).expect("v2").cameras[0].translation[0],
            2.0
        );
        assert!(matches!(
            store.get_version("lab", 3),
            Err(RigError::NoVersion { current: 2, .. })
        ));
        assert_eq!(store.list().len(), 1, "version folders are not rigs");
        store.delete("lab").expect("deleted");
        assert!(!dir.path().join("rigs/lab.versions").exists());
    }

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
