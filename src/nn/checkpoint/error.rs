//! What can go wrong when reading or writing a checkpoint, one variant per
//! class of problem, each naming the file.

use std::fmt;
use std::path::{Path, PathBuf};

/// A checkpoint could not be saved or loaded. Every variant names the file;
/// the [`fmt::Display`] text says what is wrong in words a user can act on.
#[derive(Debug)]
pub enum CheckpointError {
    /// The operating system refused an operation (open, read, write, fsync, rename).
    Io {
        /// The file.
        path: PathBuf,
        /// What was being done, e.g. "reading" or "renaming the temporary file onto".
        action: &'static str,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The file ends before the data its header announces (an interrupted
    /// copy or download).
    Truncated {
        /// The file.
        path: PathBuf,
        /// How much was announced and how much is there.
        detail: String,
    },
    /// The header is not a safetensors header: its length field is absurd, or it
    /// is not UTF-8 JSON, or an entry lacks `dtype`/`shape`/`data_offsets`.
    CorruptHeader {
        /// The file.
        path: PathBuf,
        /// What is malformed.
        detail: String,
    },
    /// The header is well-formed JSON but its byte offsets cannot be true: a
    /// tensor's byte range does not match its shape and dtype, ranges overlap or
    /// leave gaps, or bytes follow the last tensor.
    BadOffsets {
        /// The file.
        path: PathBuf,
        /// The tensor and the inconsistency.
        detail: String,
    },
    /// A tensor is stored with another element type than the `F32` hint uses.
    WrongDtype {
        /// The file.
        path: PathBuf,
        /// The tensor's name.
        tensor: String,
        /// The dtype found in the file (safetensors spelling, e.g. `F16`).
        found: String,
    },
    /// The model expects tensors the file does not hold.
    Missing {
        /// The file.
        path: PathBuf,
        /// The missing names, sorted.
        names: Vec<String>,
    },
    /// The file holds tensors the model does not have.
    Unexpected {
        /// The file.
        path: PathBuf,
        /// The unexpected names, sorted.
        names: Vec<String>,
    },
    /// A tensor's shape differs from the model's parameter of that name.
    WrongShape {
        /// The file.
        path: PathBuf,
        /// The tensor's name.
        tensor: String,
        /// The shape the model wants.
        expected: Vec<usize>,
        /// The shape in the file.
        found: Vec<usize>,
    },
    /// The `__metadata__` entries hint writes (the model config, the training
    /// state) are absent or cannot be parsed.
    BadMetadata {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
}

impl CheckpointError {
    /// The file the error is about.
    pub fn path(&self) -> &Path {
        match self {
            CheckpointError::Io { path, .. }
            | CheckpointError::Truncated { path, .. }
            | CheckpointError::CorruptHeader { path, .. }
            | CheckpointError::BadOffsets { path, .. }
            | CheckpointError::WrongDtype { path, .. }
            | CheckpointError::Missing { path, .. }
            | CheckpointError::Unexpected { path, .. }
            | CheckpointError::WrongShape { path, .. }
            | CheckpointError::BadMetadata { path, .. } => path,
        }
    }
}

/// At most this many names are printed; the rest are counted.
const NAMES_SHOWN: usize = 8;

fn list_names(names: &[String]) -> String {
    let mut s = names
        .iter()
        .take(NAMES_SHOWN)
        .map(|n| format!("`{n}`"))
        .collect::<Vec<_>>()
        .join(", ");
    if names.len() > NAMES_SHOWN {
        s.push_str(&format!(" and {} more", names.len() - NAMES_SHOWN));
    }
    s
}

impl fmt::Display for CheckpointError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let p = self.path().display();
        match self {
            CheckpointError::Io { action, source, .. } => {
                write!(f, "checkpoint {p}: error {action} the file: {source}")
            }
            CheckpointError::Truncated { detail, .. } => {
                write!(f, "checkpoint {p} is truncated: {detail}")
            }
            CheckpointError::CorruptHeader { detail, .. } => {
                write!(f, "checkpoint {p} has a corrupt safetensors header: {detail}")
            }
            CheckpointError::BadOffsets { detail, .. } => write!(
                f,
                "checkpoint {p} has a header whose byte offsets do not match its tensors: {detail}"
            ),
            CheckpointError::WrongDtype { tensor, found, .. } => write!(
                f,
                "checkpoint {p}: tensor `{tensor}` is stored as {found}, but hint reads only F32"
            ),
            CheckpointError::Missing { names, .. } => write!(
                f,
                "checkpoint {p} lacks {} tensor(s) the model needs: {}",
                names.len(),
                list_names(names)
            ),
            CheckpointError::Unexpected { names, .. } => write!(
                f,
                "checkpoint {p} holds {} tensor(s) the model does not have: {}",
                names.len(),
                list_names(names)
            ),
            CheckpointError::WrongShape {
                tensor,
                expected,
                found,
                ..
            } => write!(
                f,
                "checkpoint {p}: tensor `{tensor}` has shape {found:?}, the model expects {expected:?}"
            ),
            CheckpointError::BadMetadata { detail, .. } => {
                write!(f, "checkpoint {p} has unusable hint metadata: {detail}")
            }
        }
    }
}

impl std::error::Error for CheckpointError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            CheckpointError::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}
