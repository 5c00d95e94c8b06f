//! The flow table's cache on disk, beside the flow file (`<model>.flow.table`):
//! start-up reads the table instead of sampling the flow 481² times. The cache
//! is keyed by the SHA-256 of the flow file's bytes and the grid, and carries a
//! SHA-256 of its own contents: a cache that is stale (another flow or grid),
//! truncated or corrupt is detected, rebuilt from the flow and rewritten, never
//! trusted. A folder that cannot be written only costs the rebuild.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::flow::RealNvp;
use super::table::{FlowTable, TableSpec};

/// First bytes of a cache file.
const MAGIC: &[u8; 8] = b"UP3DFTAB";
/// Layout version; a file of another version is rebuilt.
const VERSION: u32 = 1;
/// Bytes of a SHA-256 digest.
const DIGEST_LEN: usize = 32;
/// Magic, version, flow digest, half width, step, samples per axis.
const HEADER_LEN: usize = MAGIC.len() + 4 + DIGEST_LEN + 8 + 8 + 8;
/// Extension of the cache beside `<model>.flow.json`.
pub const TABLE_CACHE_EXTENSION: &str = "table";

/// What start-up did with the cache.
#[derive(Debug, Clone, PartialEq)]
pub enum CacheOutcome {
    /// The cache matched the flow and grid, and its checksum held.
    Hit,
    /// Built from the flow; `stored` tells whether the cache could be written, and
    /// `reason` why the old one was not used.
    Built { reason: String, stored: bool },
}

/// `<model>.flow.table` for `<model>.flow.json`.
pub fn cache_path(flow_path: &Path) -> PathBuf {
    flow_path.with_extension(TABLE_CACHE_EXTENSION)
}

fn sha256(bytes: &[u8]) -> [u8; DIGEST_LEN] {
    Sha256::digest(bytes).into()
}

/// The table of `flow` (parsed from `flow_bytes`), read from `cache` when it is
/// current, else built and written there.
pub fn cached_table(
    flow: RealNvp,
    flow_bytes: &[u8],
    spec: TableSpec,
    cache: &Path,
) -> (FlowTable, CacheOutcome) {
    let flow_digest = sha256(flow_bytes);
    let reason = match std::fs::read(cache) {
        Ok(bytes) => match read_values(&bytes, &flow_digest, spec) {
            Ok(values) => match FlowTable::from_values(flow.clone(), spec, values) {
                Some(table) => return (table, CacheOutcome::Hit),
                None => "the table does not fit its grid".to_string(),
            },
            Err(reason) => reason,
        },
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => "no cache yet".to_string(),
        Err(e) => format!("unreadable: {e}"),
    };
    let table = FlowTable::new(flow, spec);
    let stored = match write_cache(cache, &flow_digest, &table) {
        Ok(()) => true,
        Err(e) => {
            tracing::warn!(cache = %cache.display(), error = %e, "flow table cache not written; the next start rebuilds it");
            false
        }
    };
    (table, CacheOutcome::Built { reason, stored })
}

/// The file's bytes for a table: header, values (little-endian f64), checksum.
fn encode(flow_digest: &[u8; DIGEST_LEN], table: &FlowTable) -> Vec<u8> {
    let spec = table.spec();
    let values = table.values();
    let mut out = Vec::with_capacity(HEADER_LEN + 8 * values.len() + DIGEST_LEN);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(flow_digest);
    out.extend_from_slice(&spec.half_width.to_le_bytes());
    out.extend_from_slice(&spec.step.to_le_bytes());
    out.extend_from_slice(&(table.size() as u64).to_le_bytes());
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    let checksum = sha256(&out);
    out.extend_from_slice(&checksum);
    out
}

/// Writes the cache atomically (temporary file, fsync, rename).
fn write_cache(
    cache: &Path,
    flow_digest: &[u8; DIGEST_LEN],
    table: &FlowTable,
) -> std::io::Result<()> {
    let bytes = encode(flow_digest, table);
    let temp = cache.with_extension(format!("{TABLE_CACHE_EXTENSION}.tmp{}", std::process::id()));
    let written = std::fs::File::create(&temp).and_then(|mut file| {
        file.write_all(&bytes)?;
        file.sync_all()
    });
    match written.and_then(|()| std::fs::rename(&temp, cache)) {
        Ok(()) => Ok(()),
        Err(e) => {
            let _ = std::fs::remove_file(&temp);
            Err(e)
        }
    }
}

fn take<'a>(bytes: &mut &'a [u8], n: usize) -> Option<&'a [u8]> {
    let (head, rest) = (bytes.len() >= n).then(|| bytes.split_at(n))?;
    *bytes = rest;
    Some(head)
}

fn take_f64(bytes: &mut &[u8]) -> Option<f64> {
    take(bytes, 8).map(|b| f64::from_le_bytes(b.try_into().unwrap_or([0; 8])))
}

/// The table values of a cache file, or why it cannot be trusted.
fn read_values(
    bytes: &[u8],
    flow_digest: &[u8; DIGEST_LEN],
    spec: TableSpec,
) -> Result<Vec<f64>, String> {
    if bytes.len() < HEADER_LEN + DIGEST_LEN {
        return Err(format!("truncated ({} bytes)", bytes.len()));
    }
    let (body, checksum) = bytes.split_at(bytes.len() - DIGEST_LEN);
    if sha256(body) != checksum {
        return Err("checksum mismatch (corrupt)".into());
    }
    let mut rest = body;
    let truncated = || "truncated header".to_string();
    if take(&mut rest, MAGIC.len()).ok_or_else(truncated)? != MAGIC {
        return Err("not a flow table cache".into());
    }
    let version = take(&mut rest, 4).ok_or_else(truncated)?;
    if version != VERSION.to_le_bytes() {
        return Err(format!(
            "layout version {version:?}, this server writes {VERSION}"
        ));
    }
    if take(&mut rest, DIGEST_LEN).ok_or_else(truncated)? != flow_digest {
        return Err("stale: made from another flow file".into());
    }
    let half_width = take_f64(&mut rest).ok_or_else(truncated)?;
    let step = take_f64(&mut rest).ok_or_else(truncated)?;
    if half_width != spec.half_width || step != spec.step {
        return Err(format!(
            "stale: grid ±{half_width} step {step}, wanted ±{} step {}",
            spec.half_width, spec.step
        ));
    }
    let size = take(&mut rest, 8)
        .map(|b| u64::from_le_bytes(b.try_into().unwrap_or([0; 8])))
        .ok_or_else(truncated)?;
    let count = usize::try_from(size)
        .ok()
        .and_then(|s| s.checked_mul(s))
        .filter(|&n| n.checked_mul(8) == Some(rest.len()))
        .ok_or_else(|| format!("{} value bytes for {size}² samples", rest.len()))?;
    let values: Vec<f64> = rest
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().unwrap_or([0; 8])))
        .collect();
    if values.len() != count || values.iter().any(|v| !v.is_finite()) {
        return Err("a value is not finite".into());
    }
    Ok(values)
}

#[cfg(test)]
mod tests {
    use super::*;

    const FIXTURE: &str = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/flow/fixture.flow.json"
    );
    /// A coarse grid keeps the tests fast; the format does not depend on its size.
    const SPEC: TableSpec = TableSpec {
        half_width: 3.0,
        step: 0.25,
    };

    fn fixture() -> (RealNvp, Vec<u8>) {
        let bytes = std::fs::read(FIXTURE).expect("fixture flow");
        let flow = RealNvp::from_json(std::str::from_utf8(&bytes).expect("utf8")).expect("flow");
        (flow, bytes)
    }

    fn build(dir: &Path) -> (PathBuf, FlowTable, CacheOutcome) {
        let (flow, bytes) = fixture();
        let cache = dir.join("m.flow.table");
        let (table, outcome) = cached_table(flow, &bytes, SPEC, &cache);
        (cache, table, outcome)
    }

    #[test]
    fn a_written_cache_is_read_back_with_the_same_values() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (cache, built, outcome) = build(dir.path());
        assert!(
            matches!(outcome, CacheOutcome::Built { stored: true, .. }),
            "{outcome:?}"
        );
        let (_, read, outcome) = build(dir.path());
        assert_eq!(outcome, CacheOutcome::Hit);
        assert_eq!(built.values(), read.values());
        assert!(cache.is_file());
    }

    #[test]
    fn another_flow_file_makes_the_cache_stale() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (cache, _, _) = build(dir.path());
        let (flow, mut bytes) = fixture();
        bytes.push(b'\n'); // same flow, other file: the key is the file's hash
        let (_, outcome) = cached_table(flow, &bytes, SPEC, &cache);
        match outcome {
            CacheOutcome::Built { reason, stored } => {
                assert!(reason.contains("stale"), "{reason}");
                assert!(stored);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn another_grid_makes_the_cache_stale() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (cache, _, _) = build(dir.path());
        let (flow, bytes) = fixture();
        let spec = TableSpec { step: 0.5, ..SPEC };
        let (table, outcome) = cached_table(flow, &bytes, spec, &cache);
        assert!(
            matches!(outcome, CacheOutcome::Built { ref reason, .. } if reason.contains("grid")),
            "{outcome:?}"
        );
        assert_eq!(table.spec(), spec);
    }

    #[test]
    fn a_flipped_byte_or_a_truncated_file_is_rebuilt_not_trusted() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (cache, built, _) = build(dir.path());
        let good = std::fs::read(&cache).expect("cache");
        let mut flipped = good.clone();
        flipped[HEADER_LEN + 17] ^= 0x40;
        for (bad, what) in [
            (flipped, "checksum"),
            (good[..good.len() / 2].to_vec(), "checksum"),
        ] {
            std::fs::write(&cache, &bad).expect("write");
            let (_, rebuilt, outcome) = build(dir.path());
            assert!(
                matches!(outcome, CacheOutcome::Built { ref reason, stored: true } if reason.contains(what)),
                "{outcome:?}"
            );
            assert_eq!(rebuilt.values(), built.values());
            assert_eq!(std::fs::read(&cache).expect("rewritten"), good);
        }
    }

    #[test]
    fn an_unwritable_folder_costs_only_the_rebuild() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (flow, bytes) = fixture();
        let cache = dir.path().join("no-such-folder").join("m.flow.table");
        let (table, outcome) = cached_table(flow, &bytes, SPEC, &cache);
        assert!(
            matches!(outcome, CacheOutcome::Built { stored: false, .. }),
            "{outcome:?}"
        );
        assert_eq!(table.spec(), SPEC);
    }
}
