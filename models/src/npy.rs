//! NumPy `.npy` files (format versions 1–3): read and write little-endian f32, u8 and i64
//! arrays, C order. What `midmoe forward` and the golden tests exchange with PyTorch.

use std::io::Write;
use std::path::Path;

/// Element types supported.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    /// `<f4`: 32-bit float.
    F32,
    /// `|u1`: unsigned byte.
    U8,
    /// `<i8`: 64-bit signed integer.
    I64,
}

impl Dtype {
    fn descr(self) -> &'static str {
        match self {
            Self::F32 => "<f4",
            Self::U8 => "|u1",
            Self::I64 => "<i8",
        }
    }
    fn size(self) -> usize {
        match self {
            Self::F32 => 4,
            Self::U8 => 1,
            Self::I64 => 8,
        }
    }
}

/// An array read from a `.npy` file.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    /// Element type.
    pub dtype: Dtype,
    /// Dimensions, outermost first.
    pub shape: Vec<usize>,
    /// Raw little-endian element bytes, C order.
    pub bytes: Vec<u8>,
}

/// Why a `.npy` file was refused.
#[derive(Debug, thiserror::Error)]
pub enum NpyError {
    /// The file cannot be read.
    #[error("cannot read {path}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The file does not start with the `.npy` magic bytes.
    #[error("not a .npy file (bad magic)")]
    BadMagic,
    /// The format's major version is not one this reader knows.
    #[error("unsupported .npy version {0}")]
    Version(u8),
    /// The file ends early; the field says where.
    #[error("truncated .npy file: {0}")]
    Truncated(&'static str),
    /// The header dictionary does not parse.
    #[error("malformed .npy header: {0}")]
    Header(String),
    /// The element type is not one this reader supports.
    #[error("unsupported dtype {0} (f32, u8 and i64 little-endian are supported)")]
    Dtype(String),
    /// The array is stored in Fortran (column-major) order.
    #[error("Fortran-order arrays are not supported")]
    FortranOrder,
    /// The data section's length does not match the shape.
    #[error("data holds {got} bytes, shape {shape:?} needs {want}")]
    DataLength {
        /// The shape the header gives.
        shape: Vec<usize>,
        /// Bytes the data section holds.
        got: usize,
        /// Bytes the shape needs.
        want: usize,
    },
    /// The array has another element type than the caller asked for.
    #[error("expected a {want:?} array, the file holds {got:?}")]
    WrongDtype {
        /// The element type asked for.
        want: Dtype,
        /// The element type in the file.
        got: Dtype,
    },
}

const MAGIC: &[u8] = b"\x93NUMPY";

impl NpyArray {
    /// Elements (the product of the shape).
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    /// Whether the array has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// An f32 array of `shape` from `data` in C order, one value per element (not checked).
    pub fn from_f32(shape: &[usize], data: &[f32]) -> Self {
        Self {
            dtype: Dtype::F32,
            shape: shape.to_vec(),
            bytes: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    /// The values as f32 (errors unless the dtype is f32).
    pub fn to_f32(&self) -> Result<Vec<f32>, NpyError> {
        if self.dtype != Dtype::F32 {
            return Err(NpyError::WrongDtype {
                want: Dtype::F32,
                got: self.dtype,
            });
        }
        Ok(self
            .bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }

    /// The bytes as u8 values (errors unless the dtype is u8).
    pub fn to_u8(&self) -> Result<&[u8], NpyError> {
        if self.dtype != Dtype::U8 {
            return Err(NpyError::WrongDtype {
                want: Dtype::U8,
                got: self.dtype,
            });
        }
        Ok(&self.bytes)
    }

    /// The values as i64 (errors unless the dtype is i64).
    pub fn to_i64(&self) -> Result<Vec<i64>, NpyError> {
        if self.dtype != Dtype::I64 {
            return Err(NpyError::WrongDtype {
                want: Dtype::I64,
                got: self.dtype,
            });
        }
        Ok(self
            .bytes
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect())
    }

    /// Reads and parses a file.
    ///
    /// # Errors
    /// Io when it cannot be read; otherwise as [`NpyArray::parse`].
    pub fn read(path: &Path) -> Result<Self, NpyError> {
        let bytes = std::fs::read(path).map_err(|source| NpyError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::parse(&bytes)
    }

    /// Parses a whole `.npy` file's bytes.
    ///
    /// # Errors
    /// BadMagic, Version, Truncated, Header, Dtype, FortranOrder or DataLength when the
    /// file is not a C-order f32/u8/i64 array whose data matches its shape.
    pub fn parse(file: &[u8]) -> Result<Self, NpyError> {
        let rest = file.strip_prefix(MAGIC).ok_or(NpyError::BadMagic)?;
        let (&major, rest) = rest.split_first().ok_or(NpyError::Truncated("version"))?;
        let (_, rest) = rest.split_first().ok_or(NpyError::Truncated("version"))?;
        let (header_len, rest) = match major {
            1 => {
                let (n, rest) = rest
                    .split_at_checked(2)
                    .ok_or(NpyError::Truncated("header length"))?;
                (u16::from_le_bytes([n[0], n[1]]) as usize, rest)
            }
            2 | 3 => {
                let (n, rest) = rest
                    .split_at_checked(4)
                    .ok_or(NpyError::Truncated("header length"))?;
                (u32::from_le_bytes([n[0], n[1], n[2], n[3]]) as usize, rest)
            }
            v => return Err(NpyError::Version(v)),
        };
        let (header, data) = rest
            .split_at_checked(header_len)
            .ok_or(NpyError::Truncated("header"))?;
        let header =
            std::str::from_utf8(header).map_err(|_| NpyError::Header("not UTF-8".into()))?;
        let descr = field(header, "descr")?;
        let dtype = match descr.trim_matches(['\'', '"']) {
            "<f4" => Dtype::F32,
            "|u1" | "<u1" => Dtype::U8,
            "<i8" => Dtype::I64,
            other => return Err(NpyError::Dtype(other.to_owned())),
        };
        if field(header, "fortran_order")?.trim() != "False" {
            return Err(NpyError::FortranOrder);
        }
        let shape_text = field(header, "shape")?;
        let shape_text = shape_text
            .trim()
            .trim_start_matches('(')
            .trim_end_matches(')');
        let shape = shape_text
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(|s| {
                s.parse::<usize>()
                    .map_err(|_| NpyError::Header(format!("bad dimension {s:?}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        // Checked: a header may name a shape whose size no memory holds (it would wrap).
        let want = shape
            .iter()
            .try_fold(dtype.size(), |n, &d| n.checked_mul(d))
            .ok_or_else(|| {
                NpyError::Header(format!(
                    "shape {shape:?} is larger than any memory ({} bytes an element)",
                    dtype.size()
                ))
            })?;
        if data.len() != want {
            return Err(NpyError::DataLength {
                shape,
                got: data.len(),
                want,
            });
        }
        Ok(Self {
            dtype,
            shape,
            bytes: data.to_vec(),
        })
    }

    /// Writes format version 1.0.
    pub fn write(&self, path: &Path) -> Result<(), NpyError> {
        let io = |source| NpyError::Io {
            path: path.display().to_string(),
            source,
        };
        let shape = match self.shape.as_slice() {
            [n] => format!("({n},)"),
            dims => format!(
                "({})",
                dims.iter()
                    .map(|d| d.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        };
        let mut header = format!(
            "{{'descr': '{}', 'fortran_order': False, 'shape': {shape}, }}",
            self.dtype.descr()
        );
        // Pad so the data starts at a multiple of 64 bytes, newline-terminated.
        let unpadded = MAGIC.len() + 2 + 2 + header.len() + 1;
        header.push_str(&" ".repeat(unpadded.next_multiple_of(64) - unpadded));
        header.push('\n');
        // Written to a temporary file first, so an interrupted write never leaves half a file.
        let tmp = path.with_extension("npy.partial");
        let mut f = std::fs::File::create(&tmp).map_err(io)?;
        f.write_all(MAGIC).map_err(io)?;
        f.write_all(&[1, 0]).map_err(io)?;
        f.write_all(&(header.len() as u16).to_le_bytes())
            .map_err(io)?;
        f.write_all(header.as_bytes()).map_err(io)?;
        f.write_all(&self.bytes).map_err(io)?;
        f.sync_all().map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }
}

/// The text of `'key': value` in a header dict (value up to the next top-level comma).
fn field<'h>(header: &'h str, key: &str) -> Result<&'h str, NpyError> {
    let at = header
        .find(&format!("'{key}'"))
        .or_else(|| header.find(&format!("\"{key}\"")))
        .ok_or_else(|| NpyError::Header(format!("no {key}")))?;
    let rest = &header[at + key.len() + 2..];
    let rest = rest
        .trim_start()
        .strip_prefix(':')
        .ok_or_else(|| NpyError::Header(format!("{key} has no value")))?;
    let mut depth = 0;
    for (i, c) in rest.char_indices() {
        match c {
            '(' => depth += 1,
            ')' => depth -= 1,
            ',' | '}' if depth == 0 => return Ok(rest[..i].trim()),
            _ => {}
        }
    }
    Err(NpyError::Header(format!("{key} is not terminated")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_reads_numpy_files() {
        let dir = std::env::temp_dir().join(format!("midmoe-npy-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.npy");
        let a = NpyArray::from_f32(&[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, -6.5]);
        a.write(&p).unwrap();
        let b = NpyArray::read(&p).unwrap();
        assert_eq!(b, a);
        assert_eq!(b.to_f32().unwrap()[5], -6.5);
        // A file numpy wrote (the golden inputs).
        let golden = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/tiny/input_qpos.npy");
        if golden.exists() {
            let q = NpyArray::read(&golden).unwrap();
            assert_eq!(q.shape, vec![14]);
        }
    }

    #[test]
    fn malformed_files_are_typed_errors() {
        assert!(matches!(NpyArray::parse(b"hello"), Err(NpyError::BadMagic)));
        assert!(matches!(
            NpyArray::parse(b"\x93NUMPY\x01\x00\x10"),
            Err(NpyError::Truncated(_))
        ));
        let mut ok = Vec::new();
        let header = "{'descr': '<f4', 'fortran_order': False, 'shape': (3,), }\n";
        ok.extend_from_slice(b"\x93NUMPY\x01\x00");
        ok.extend_from_slice(&(header.len() as u16).to_le_bytes());
        ok.extend_from_slice(header.as_bytes());
        ok.extend_from_slice(&[0u8; 8]);
        assert!(matches!(
            NpyArray::parse(&ok),
            Err(NpyError::DataLength {
                got: 8,
                want: 12,
                ..
            })
        ));
        let at = ok.windows(3).position(|w| w == b"<f4").unwrap();
        let mut f64_file = ok.clone();
        f64_file[at + 2] = b'8';
        assert!(matches!(
            NpyArray::parse(&f64_file),
            Err(NpyError::Dtype(_))
        ));
    }

    /// A header naming a shape whose size overflows is refused, never wrapped into a small
    /// shape that then runs (`[4611686018427387905, 12288]` f32 is 0 bytes, wrapped).
    #[test]
    fn a_shape_larger_than_memory_is_refused() {
        for shape in [
            "(4611686018427387905, 12288)",
            "(4, 4611686018427387905, 1, 3)",
        ] {
            let header =
                format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}\n");
            let mut file = Vec::new();
            file.extend_from_slice(b"\x93NUMPY\x01\x00");
            file.extend_from_slice(&(header.len() as u16).to_le_bytes());
            file.extend_from_slice(header.as_bytes());
            let err = NpyArray::parse(&file).unwrap_err();
            assert!(
                matches!(&err, NpyError::Header(m) if m.contains("larger than any memory")),
                "{shape}: {err}"
            );
        }
    }
}
