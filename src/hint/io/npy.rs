//! A small `.npy` reader and writer (NumPy format versions 1.0, 2.0 and 3.0).
//!
//! Accepted: little-endian `<f4` or `<f8` (also `|f4`-style byte order marks of `<`),
//! C order (`fortran_order: False`), any rank. Everything else — big-endian, other
//! dtypes, Fortran order, a header that does not parse, a payload shorter or longer
//! than the shape says — is an error naming the file and the problem. No crate in the
//! allowed set reads npy without pulling ndarray, so this is our own ~150 lines.

use std::path::Path;

/// A decoded array: shape and values (f64 inputs are narrowed to f32).
#[derive(Clone, Debug, PartialEq)]
pub struct NpyArray {
    /// Shape, C order.
    pub shape: Vec<usize>,
    /// Values, row-major.
    pub data: Vec<f32>,
}

const MAGIC: &[u8] = b"\x93NUMPY";

/// Reads an `.npy` file.
pub fn read_npy(path: &Path) -> Result<NpyArray, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
    parse_npy(&bytes, &path.display().to_string())
}

/// Decodes `.npy` bytes; `what` names the source in errors.
pub fn parse_npy(bytes: &[u8], what: &str) -> Result<NpyArray, String> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err(format!("{what}: not an .npy file (bad magic)"));
    }
    let (major, minor) = (bytes[6], bytes[7]);
    let (hlen, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10usize),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(format!("{what}: truncated .npy header"));
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        _ => return Err(format!("{what}: unsupported .npy version {major}.{minor}")),
    };
    let end = start
        .checked_add(hlen)
        .filter(|&e| e <= bytes.len())
        .ok_or_else(|| format!("{what}: truncated .npy header ({hlen} bytes declared)"))?;
    let header = std::str::from_utf8(&bytes[start..end])
        .map_err(|_| format!("{what}: .npy header is not text"))?;
    let descr =
        dict_value(header, "descr").ok_or_else(|| format!("{what}: .npy header has no 'descr'"))?;
    let descr = descr.trim_matches(|c| c == '\'' || c == '"');
    let width = match descr {
        "<f4" => 4,
        "<f8" => 8,
        ">f4" | ">f8" => return Err(format!("{what}: big-endian dtype {descr} is not supported (need <f4 or <f8)")),
        other => return Err(format!("{what}: dtype {other} is not supported (need little-endian float32 <f4 or float64 <f8)")),
    };
    let fortran = dict_value(header, "fortran_order")
        .ok_or_else(|| format!("{what}: .npy header has no 'fortran_order'"))?;
    match fortran {
        "False" => {}
        "True" => {
            return Err(format!(
                "{what}: Fortran-order arrays are not supported (save with C order)"
            ))
        }
        other => return Err(format!("{what}: fortran_order is {other:?}")),
    }
    let shape_s =
        dict_value(header, "shape").ok_or_else(|| format!("{what}: .npy header has no 'shape'"))?;
    let inner = shape_s
        .strip_prefix('(')
        .and_then(|s| s.strip_suffix(')'))
        .ok_or_else(|| format!("{what}: shape {shape_s:?} is not a tuple"))?;
    let mut shape = Vec::new();
    for part in inner.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        shape.push(
            part.parse::<usize>()
                .map_err(|_| format!("{what}: shape entry {part:?} is not a whole number"))?,
        );
    }
    let count = shape
        .iter()
        .try_fold(1usize, |a, &b| a.checked_mul(b))
        .ok_or_else(|| format!("{what}: shape {shape:?} overflows"))?;
    let payload = &bytes[end..];
    let need = count
        .checked_mul(width)
        .ok_or_else(|| format!("{what}: shape {shape:?} overflows"))?;
    if payload.len() != need {
        return Err(format!(
            "{what}: payload holds {} bytes but shape {shape:?} of {descr} needs {need}",
            payload.len()
        ));
    }
    let data: Vec<f32> = if width == 4 {
        payload
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    } else {
        payload
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32)
            .collect()
    };
    Ok(NpyArray { shape, data })
}

/// The raw text of `key`'s value in a Python dict literal header.
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let pat1 = format!("'{key}':");
    let pat2 = format!("\"{key}\":");
    let at = header
        .find(&pat1)
        .map(|i| i + pat1.len())
        .or_else(|| header.find(&pat2).map(|i| i + pat2.len()))?;
    let rest = header[at..].trim_start();
    if rest.starts_with('(') {
        let close = rest.find(')')?;
        return Some(&rest[..=close]);
    }
    let stop = rest.find([',', '}']).unwrap_or(rest.len());
    Some(rest[..stop].trim())
}

/// Encodes a little-endian float32 C-order `.npy` (version 1.0).
pub fn encode_npy_f32(shape: &[usize], data: &[f32]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_s = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_s}, }}");
    // Pad with spaces so magic + length + header + newline is a multiple of 64 bytes.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * 4);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Writes a float32 `.npy` (temporary file, then rename).
pub fn write_npy_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), String> {
    super::write_atomic(path, &encode_npy_f32(shape, data))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_version(v: u8, descr: &str, order: &str, payload: &[u8], shape: &str) -> Vec<u8> {
        let h = format!("{{'descr': '{descr}', 'fortran_order': {order}, 'shape': {shape}, }}\n");
        let mut out = MAGIC.to_vec();
        out.extend_from_slice(&[v, 0]);
        if v == 1 {
            out.extend_from_slice(&(h.len() as u16).to_le_bytes());
        } else {
            out.extend_from_slice(&(h.len() as u32).to_le_bytes());
        }
        out.extend_from_slice(h.as_bytes());
        out.extend_from_slice(payload);
        out
    }

    #[test]
    fn reads_all_versions_and_both_widths() {
        let f4: Vec<u8> = [1.5f32, -2.0, 3.25, 4.0, 5.0, 6.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let f8: Vec<u8> = [1.5f64, -2.0, 3.25, 4.0, 5.0, 6.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        for v in [1, 2, 3] {
            for (d, p) in [("<f4", &f4), ("<f8", &f8)] {
                let a = parse_npy(&with_version(v, d, "False", p, "(2, 3)"), "x.npy").unwrap();
                assert_eq!(a.shape, vec![2, 3]);
                assert_eq!(a.data, vec![1.5, -2.0, 3.25, 4.0, 5.0, 6.0]);
            }
        }
        let rt = parse_npy(&encode_npy_f32(&[3], &[1.0, 2.0, 3.0]), "rt").unwrap();
        assert_eq!((rt.shape, rt.data), (vec![3], vec![1.0, 2.0, 3.0]));
    }

    #[test]
    fn rejects_what_it_cannot_read_with_reasons() {
        let f4: Vec<u8> = [1.0f32; 6].iter().flat_map(|v| v.to_le_bytes()).collect();
        let e = parse_npy(&with_version(1, ">f4", "False", &f4, "(2, 3)"), "a.npy").unwrap_err();
        assert!(e.contains("a.npy") && e.contains("big-endian"), "{e}");
        let e = parse_npy(&with_version(1, "<i8", "False", &f4, "(3,)"), "a.npy").unwrap_err();
        assert!(e.contains("dtype"), "{e}");
        let e = parse_npy(&with_version(1, "<f4", "True", &f4, "(2, 3)"), "a.npy").unwrap_err();
        assert!(e.contains("Fortran"), "{e}");
        let e = parse_npy(
            &with_version(1, "<f4", "False", &f4[..20], "(2, 3)"),
            "a.npy",
        )
        .unwrap_err();
        assert!(e.contains("payload"), "{e}");
    }
}
