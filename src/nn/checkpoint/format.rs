//! The safetensors file itself: named `F32` tensors plus a string → string
//! metadata map, written atomically and read with every inconsistency
//! classified.
//!
//! Layout (the standard safetensors format, which `safetensors.torch.load_file`
//! opens): an 8-byte little-endian header length `n`, `n` bytes of UTF-8 JSON
//! mapping each tensor name to `{dtype, shape, data_offsets: [begin, end]}`
//! (offsets relative to the byte after the header) plus an optional
//! `__metadata__` object of strings, then the raw little-endian tensor data.
//! Tensors are row-major, exactly like [`Tensor`], so a `[out, in]` weight is
//! stored as PyTorch stores it.

use super::error::CheckpointError;
use crate::nn::params::NamedTensors;
use crate::tensor::Tensor;
use safetensors::{Dtype, SafeTensors, View};
use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Headers larger than this are refused (the safetensors crate's own limit).
const MAX_HEADER_BYTES: u64 = 100_000_000;

/// A borrowed `F32` tensor in the form the safetensors writer wants.
struct F32View<'a>(&'a Tensor);

impl View for F32View<'_> {
    fn dtype(&self) -> Dtype {
        Dtype::F32
    }
    fn shape(&self) -> &[usize] {
        self.0.shape()
    }
    fn data(&self) -> Cow<'_, [u8]> {
        // safetensors stores little-endian; on a little-endian machine the
        // tensor's memory already is that byte string.
        if cfg!(target_endian = "little") {
            return Cow::Borrowed(bytemuck::cast_slice(self.0.data()));
        }
        let mut bytes = Vec::with_capacity(self.0.numel() * 4);
        for &x in self.0.data() {
            bytes.extend_from_slice(&x.to_le_bytes());
        }
        Cow::Owned(bytes)
    }
    fn data_len(&self) -> usize {
        self.0.numel() * 4
    }
}

/// Serialises `tensors` and `metadata` to safetensors bytes.
///
/// The same content always gives the same bytes: the safetensors writer emits the
/// metadata map in `HashMap` order, which changes from run to run, so the JSON header
/// is rewritten with its keys sorted (and re-padded with spaces to a multiple of 8, as
/// the format recommends). Tensor offsets count from the end of the header, so the
/// data block is unchanged.
pub fn to_bytes(
    path: &Path,
    tensors: &[(&str, &Tensor)],
    metadata: HashMap<String, String>,
) -> Result<Vec<u8>, CheckpointError> {
    let views: Vec<(&str, F32View)> = tensors.iter().map(|&(n, t)| (n, F32View(t))).collect();
    let refused = |detail: String| CheckpointError::BadMetadata {
        path: path.to_path_buf(),
        detail,
    };
    let bytes = safetensors::serialize(views, Some(metadata))
        .map_err(|e| refused(format!("the safetensors writer refused the data: {e}")))?;
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8-byte length")) as usize;
    let header: BTreeMap<String, serde_json::Value> = serde_json::from_slice(&bytes[8..8 + n])
        .map_err(|e| refused(format!("the safetensors writer's header is not JSON: {e}")))?;
    let mut text = serde_json::to_string(&header).expect("a JSON map serialises");
    while !text.len().is_multiple_of(8) {
        text.push(' ');
    }
    let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - 8 - n);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(text.as_bytes());
    out.extend_from_slice(&bytes[8 + n..]);
    Ok(out)
}

/// The temporary file a save writes before renaming it onto `path`: same
/// directory (so the rename is atomic), hidden, and tagged with the process id
/// so two processes never share one.
pub fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "checkpoint".to_string());
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// Writes `bytes` to `path` so that a crash at any moment leaves either the old
/// file or the complete new one: write a temporary file in the same directory,
/// fsync it, rename it onto `path`, then fsync the directory so the rename
/// itself is durable.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let io = |action: &'static str, source: std::io::Error| CheckpointError::Io {
        path: path.to_path_buf(),
        action,
        source,
    };
    let tmp = temp_path(path);
    let result = (|| {
        let mut f =
            std::fs::File::create(&tmp).map_err(|e| io("creating a temporary file beside", e))?;
        f.write_all(bytes)
            .map_err(|e| io("writing the temporary file of", e))?;
        f.sync_all()
            .map_err(|e| io("syncing the temporary file of", e))?;
        drop(f);
        std::fs::rename(&tmp, path).map_err(|e| io("renaming the temporary file onto", e))
    })();
    if result.is_err() {
        // Best effort: the temporary file is garbage now, and the old
        // checkpoint (if any) is untouched.
        let _ = std::fs::remove_file(&tmp);
        return result;
    }
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    // Directories cannot be opened for syncing on every platform; where they
    // can (Linux, macOS) this makes the rename survive a power cut.
    if let Ok(d) = std::fs::File::open(&dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// The tensors and metadata of a safetensors file, all tensors `F32`.
pub struct RawFile {
    /// Every tensor in the file.
    pub tensors: NamedTensors,
    /// The `__metadata__` map (empty when absent).
    pub metadata: HashMap<String, String>,
}

/// Reads and validates a safetensors file in which every tensor is `F32`.
pub fn read(path: &Path) -> Result<RawFile, CheckpointError> {
    let bytes = std::fs::read(path).map_err(|source| CheckpointError::Io {
        path: path.to_path_buf(),
        action: "reading",
        source,
    })?;
    parse(path, &bytes)
}

/// [`read`] on bytes already in memory; `path` is only used in errors.
pub fn parse(path: &Path, bytes: &[u8]) -> Result<RawFile, CheckpointError> {
    // The reader validates the whole header: offsets back to back, each range
    // exactly shape × dtype bytes, the last one ending at the end of the file.
    let (n, meta) = match SafeTensors::read_metadata(bytes) {
        Ok(found) => found,
        Err(e) => return Err(diagnose(path, bytes, &e.to_string())),
    };
    let data = &bytes[8 + n..];
    let mut infos: Vec<(String, &safetensors::tensor::TensorInfo)> =
        meta.tensors().into_iter().collect();
    infos.sort_by(|a, b| a.0.cmp(&b.0));
    let mut tensors = NamedTensors::new();
    for (name, info) in infos {
        if info.dtype != Dtype::F32 {
            return Err(CheckpointError::WrongDtype {
                path: path.to_path_buf(),
                tensor: name,
                found: format!("{:?}", info.dtype),
            });
        }
        if let Err(why) = crate::nn::params::validate_name(&name) {
            return Err(CheckpointError::CorruptHeader {
                path: path.to_path_buf(),
                detail: format!("bad tensor name: {why}"),
            });
        }
        let (begin, end) = info.data_offsets;
        let Some(raw) = data.get(begin..end) else {
            return Err(diagnose(
                path,
                bytes,
                "a tensor's bytes lie outside the file",
            ));
        };
        let values: Vec<f32> = raw
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        tensors.insert(name, Tensor::from_vec(values, &info.shape));
    }
    let metadata = meta.metadata().clone().unwrap_or_default();
    Ok(RawFile { tensors, metadata })
}

/// Works out which class of problem made the safetensors reader refuse `bytes`
/// and describes it; `reader_says` is the reader's own message, kept as the
/// fallback detail.
fn diagnose(path: &Path, bytes: &[u8], reader_says: &str) -> CheckpointError {
    let path = path.to_path_buf();
    let truncated = |detail: String| CheckpointError::Truncated {
        path: path.clone(),
        detail,
    };
    let corrupt = |detail: String| CheckpointError::CorruptHeader {
        path: path.clone(),
        detail,
    };
    let offsets = |detail: String| CheckpointError::BadOffsets {
        path: path.clone(),
        detail,
    };
    if bytes.len() < 8 {
        return truncated(format!(
            "{} byte(s), fewer than the 8 that hold the header length",
            bytes.len()
        ));
    }
    let mut len8 = [0u8; 8];
    len8.copy_from_slice(&bytes[..8]);
    let n = u64::from_le_bytes(len8);
    if n > MAX_HEADER_BYTES {
        return corrupt(format!(
            "the length field announces a {n}-byte header (the limit is {MAX_HEADER_BYTES})"
        ));
    }
    let n = n as usize;
    if 8 + n > bytes.len() {
        return truncated(format!(
            "the header announces {n} bytes but only {} follow the length field",
            bytes.len() - 8
        ));
    }
    let text = match std::str::from_utf8(&bytes[8..8 + n]) {
        Ok(t) => t,
        Err(e) => return corrupt(format!("the header is not UTF-8 ({e})")),
    };
    let json: serde_json::Value = match serde_json::from_str(text) {
        Ok(v) => v,
        Err(e) => return corrupt(format!("the header is not valid JSON ({e})")),
    };
    let Some(entries) = json.as_object() else {
        return corrupt("the header is not a JSON object".to_string());
    };
    // (name, begin, end, expected byte length)
    let mut ranges: Vec<(String, u64, u64, Option<u64>)> = Vec::new();
    for (name, info) in entries {
        if name == "__metadata__" {
            let strings = info
                .as_object()
                .is_some_and(|m| m.values().all(|v| v.is_string()));
            if !strings {
                return corrupt("`__metadata__` is not an object of strings".to_string());
            }
            continue;
        }
        let dtype: Option<Dtype> = info
            .get("dtype")
            .and_then(|d| serde_json::from_value(d.clone()).ok());
        let shape: Option<Vec<u64>> = info
            .get("shape")
            .and_then(|s| serde_json::from_value(s.clone()).ok());
        let offs: Option<[u64; 2]> = info
            .get("data_offsets")
            .and_then(|o| serde_json::from_value(o.clone()).ok());
        let (Some(dtype), Some(shape), Some([begin, end])) = (dtype, shape, offs) else {
            return corrupt(format!(
                "entry `{name}` lacks a known dtype, a shape or two data_offsets"
            ));
        };
        let bits = shape
            .iter()
            .try_fold(dtype.bitsize() as u64, |acc, &d| acc.checked_mul(d));
        ranges.push((name.clone(), begin, end, bits.map(|b| b.div_ceil(8))));
    }
    ranges.sort_by_key(|r| (r.1, r.2));
    let data_len = (bytes.len() - 8 - n) as u64;
    let mut cursor = 0u64;
    for (name, begin, end, want) in &ranges {
        if end < begin {
            return offsets(format!(
                "`{name}` ends at byte {end} before it begins at {begin}"
            ));
        }
        if Some(end - begin) != *want {
            return offsets(format!(
                "`{name}` spans {} bytes but its shape and dtype need {}",
                end - begin,
                want.map_or("more than 2^64".to_string(), |w| w.to_string())
            ));
        }
        if *begin != cursor {
            return offsets(format!(
                "`{name}` begins at byte {begin} but the previous tensor ends at {cursor} \
                 (ranges must be back to back)"
            ));
        }
        cursor = *end;
    }
    if cursor > data_len {
        return truncated(format!(
            "the header announces {cursor} bytes of tensor data but the file holds {data_len}"
        ));
    }
    if cursor < data_len {
        return offsets(format!(
            "{} byte(s) follow the last tensor (the header accounts for {cursor} of {data_len})",
            data_len - cursor
        ));
    }
    corrupt(format!("the safetensors reader refused it: {reader_says}"))
}
