//! Readers and writers for motion files: BVH, `.npy`, and the InterHuman folder layout.
//! Every reader returns `Err(String)` naming the file and what is wrong; none panics on
//! malformed input (see `tests/data_fuzz.rs`).

pub mod bvh;
pub mod bvh_pairs;
pub mod bvh_write;
pub mod interhuman;
pub mod npy;

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename, so
/// that a crash never leaves a half-written file under the final name.
pub fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> Result<(), String> {
    let dir = path.parent().unwrap_or(std::path::Path::new("."));
    if !dir.as_os_str().is_empty() {
        std::fs::create_dir_all(dir)
            .map_err(|e| format!("{}: cannot create folder: {e}", dir.display()))?;
    }
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".to_string());
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    std::fs::write(&tmp, bytes).map_err(|e| format!("{}: cannot write: {e}", tmp.display()))?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        format!("{}: cannot rename into place: {e}", path.display())
    })
}
