//! Weights: safetensors files (+ a JSON manifest beside them) and the name-seeded
//! deterministic test weights of ARCHITECTURE.md.
//!
//! - [`WeightSet::load`] parses and validates a whole file up front: a truncated or corrupt
//!   file, a dtype other than F32 (F16/BF16 are widened to f32 and noted in
//!   [`WeightSet::notes`]; I64 only for BatchNorm's `num_batches_tracked`, which is
//!   ignored), or a NaN/inf anywhere is a [`WeightError`] naming the tensor — never a panic.
//! - Model builders [`take`](WeightSet::take) tensors by name and expected shape (a wrong
//!   shape names the tensor and both shapes); [`check`](WeightSet::check) compares the whole
//!   set against the names a model needs and lists every missing and every extra tensor;
//!   [`finish`](WeightSet::finish) reports tensors nothing took.
//! - [`deterministic_tensor`] is the shared Rust/Python formula (FNV-1a 64 of the name →
//!   SplitMix64 → f64 → f32); [`WeightSet::deterministic`] builds a full set from a spec.

use std::cell::Cell;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use serde::{Deserialize, Serialize};

/// Why weights could not be loaded or used.
#[derive(Debug, thiserror::Error)]
pub enum WeightError {
    /// A weights file cannot be read.
    #[error("cannot read {path}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The bytes are not a valid safetensors file.
    #[error("{source_name} is not a valid safetensors file (truncated or corrupt): {reason}")]
    Corrupt {
        /// Where the bytes came from (usually the file name).
        source_name: String,
        /// The safetensors crate's message.
        reason: String,
    },
    /// A tensor has another element type than the model needs.
    #[error("tensor {name}: dtype {dtype}, expected {expected}")]
    Dtype {
        /// The tensor's state-dict name.
        name: String,
        /// Its element type in the file.
        dtype: String,
        /// The element type the model needs.
        expected: &'static str,
    },
    /// A tensor has another shape than the model needs.
    #[error("tensor {name}: shape {found:?} in the file, the model needs {expected:?}")]
    Shape {
        /// The tensor's state-dict name.
        name: String,
        /// The shape the model needs.
        expected: Vec<usize>,
        /// The shape in the file.
        found: Vec<usize>,
    },
    /// Tensors the model needs are absent.
    #[error("{} missing tensor(s): {}", names.len(), list(names))]
    Missing {
        /// Their state-dict names.
        names: Vec<String>,
    },
    /// The file holds tensors the model does not use.
    #[error("{} extra tensor(s) the model does not use: {}", names.len(), list(names))]
    Extra {
        /// Their state-dict names.
        names: Vec<String>,
    },
    /// A tensor holds a NaN or an infinity.
    #[error("tensor {name}: non-finite value {value} at element {index}")]
    NonFinite {
        /// The tensor's state-dict name.
        name: String,
        /// The first non-finite element's flat index.
        index: usize,
        /// Its value.
        value: f32,
    },
    /// The weights manifest is malformed or does not match the files.
    #[error("manifest {path}: {reason}")]
    Manifest {
        /// The manifest file.
        path: String,
        /// What is wrong with it.
        reason: String,
    },
}

fn list(names: &[String]) -> String {
    const SHOWN: usize = 12;
    let mut s = names
        .iter()
        .take(SHOWN)
        .cloned()
        .collect::<Vec<_>>()
        .join(", ");
    if names.len() > SHOWN {
        s.push_str(&format!(", … and {} more", names.len() - SHOWN));
    }
    s
}

/// A tensor a model needs: its state-dict name and shape.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorSpec {
    /// State-dict name, e.g. `experts.0.head.weight`.
    pub name: String,
    /// Dimensions, outermost first (PyTorch order).
    pub shape: Vec<usize>,
}

impl TensorSpec {
    /// A spec from a name and shape.
    pub fn new(name: impl Into<String>, shape: &[usize]) -> Self {
        Self {
            name: name.into(),
            shape: shape.to_vec(),
        }
    }
}

#[derive(Debug)]
struct Entry {
    shape: Vec<usize>,
    data: Vec<f32>,
    used: Cell<bool>,
}

/// A set of named f32 tensors, each taken (by a model builder) at most once.
#[derive(Debug, Default)]
pub struct WeightSet {
    tensors: BTreeMap<String, Entry>,
    /// Integer BatchNorm counters (`*.num_batches_tracked`): accepted, never used.
    counters: BTreeMap<String, Vec<usize>>,
    notes: Vec<String>,
    /// The file's `__metadata__` (string keys and values; empty when it has none).
    metadata: BTreeMap<String, String>,
}

fn is_counter(name: &str) -> bool {
    name.ends_with(".num_batches_tracked") || name == "num_batches_tracked"
}

impl WeightSet {
    /// An empty set.
    pub fn new() -> Self {
        Self::default()
    }

    /// Loads and validates a safetensors file.
    pub fn load(path: &Path) -> Result<Self, WeightError> {
        let bytes = std::fs::read(path).map_err(|source| WeightError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_bytes(&bytes, &path.display().to_string())
    }

    /// Parses and validates safetensors bytes; `source_name` names them in errors.
    pub fn from_bytes(bytes: &[u8], source_name: &str) -> Result<Self, WeightError> {
        let st = SafeTensors::deserialize(bytes).map_err(|e| WeightError::Corrupt {
            source_name: source_name.to_owned(),
            reason: e.to_string(),
        })?;
        let mut set = Self::new();
        if let Ok((_, meta)) = SafeTensors::read_metadata(bytes)
            && let Some(m) = meta.metadata()
        {
            set.metadata = m.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        }
        for (name, view) in st.iter() {
            let shape = view.shape().to_vec();
            let raw = view.data();
            let data: Vec<f32> = match view.dtype() {
                Dtype::F32 => raw
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
                Dtype::F16 | Dtype::BF16 => {
                    let bf16 = view.dtype() == Dtype::BF16;
                    set.notes.push(format!(
                        "{name}: {} widened to f32",
                        if bf16 { "BF16" } else { "F16" }
                    ));
                    raw.chunks_exact(2)
                        .map(|b| {
                            let bits = u16::from_le_bytes([b[0], b[1]]);
                            if bf16 {
                                f32::from_bits(u32::from(bits) << 16)
                            } else {
                                f16_to_f32(bits)
                            }
                        })
                        .collect()
                }
                Dtype::I64 if is_counter(name) => {
                    set.counters.insert(name.to_owned(), shape);
                    continue;
                }
                other => {
                    return Err(WeightError::Dtype {
                        name: name.to_owned(),
                        dtype: format!("{other:?}"),
                        expected: if is_counter(name) { "I64" } else { "F32" },
                    });
                }
            };
            set.insert(name, &shape, data)?;
        }
        Ok(set)
    }

    /// Adds a tensor (checked: length = shape's product, every value finite).
    pub fn insert(
        &mut self,
        name: &str,
        shape: &[usize],
        data: Vec<f32>,
    ) -> Result<(), WeightError> {
        // Checked: a shape from a file may overflow (it would wrap to a small length).
        if shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d)) != Some(data.len()) {
            return Err(WeightError::Shape {
                name: name.to_owned(),
                expected: shape.to_vec(),
                found: vec![data.len()],
            });
        }
        if let Some((index, &value)) = data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(WeightError::NonFinite {
                name: name.to_owned(),
                index,
                value,
            });
        }
        self.tensors.insert(
            name.to_owned(),
            Entry {
                shape: shape.to_vec(),
                data,
                used: Cell::new(false),
            },
        );
        Ok(())
    }

    /// The deterministic test weights for every tensor of `spec`
    /// (`num_batches_tracked` entries become counters).
    pub fn deterministic(spec: &[TensorSpec]) -> Self {
        let mut set = Self::new();
        for t in spec {
            if is_counter(&t.name) {
                set.counters.insert(t.name.clone(), t.shape.clone());
                continue;
            }
            let entry = Entry {
                shape: t.shape.clone(),
                data: deterministic_tensor(&t.name, &t.shape),
                used: Cell::new(false),
            };
            set.tensors.insert(t.name.clone(), entry);
        }
        set
    }

    /// The tensor `name`, which must have `expected` shape; marks it used.
    pub fn take(&self, name: &str, expected: &[usize]) -> Result<&[f32], WeightError> {
        let entry = self.tensors.get(name).ok_or_else(|| WeightError::Missing {
            names: vec![name.to_owned()],
        })?;
        if entry.shape != expected {
            return Err(WeightError::Shape {
                name: name.to_owned(),
                expected: expected.to_vec(),
                found: entry.shape.clone(),
            });
        }
        entry.used.set(true);
        Ok(&entry.data)
    }

    /// Whether an f32 tensor named `name` is in the set.
    pub fn contains(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    /// Names of the f32 tensors, sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    /// The shape of f32 tensor `name`, if present.
    pub fn shape(&self, name: &str) -> Option<&[usize]> {
        self.tensors.get(name).map(|e| &e.shape[..])
    }

    /// Conversions made while loading (F16/BF16 → f32), one line per tensor.
    pub fn notes(&self) -> &[String] {
        &self.notes
    }

    /// A value of the file's metadata (`__metadata__`), e.g. `midmoe.config`.
    pub fn metadata(&self, key: &str) -> Option<&str> {
        self.metadata.get(key).map(String::as_str)
    }

    /// Sets a metadata value, written by [`save`](Self::save).
    pub fn set_metadata(&mut self, key: &str, value: &str) {
        self.metadata.insert(key.to_owned(), value.to_owned());
    }

    /// Marks every tensor under `prefix` as used (e.g. torchvision's `fc.` when only the
    /// trunk is built).
    pub fn ignore_prefix(&self, prefix: &str) {
        for (name, e) in &self.tensors {
            if name.starts_with(prefix) {
                e.used.set(true);
            }
        }
    }

    /// Compares the set with what a model needs: every missing tensor (then every extra
    /// one, then the first wrong shape) is reported. Counters are optional.
    pub fn check(&self, spec: &[TensorSpec]) -> Result<(), WeightError> {
        self.check_under(spec, "")
    }

    /// [`check`](Self::check) for a part of a larger set: only tensors named `prefix*`
    /// count as extra (e.g. one expert, `experts.0.`, of a whole policy's file).
    pub fn check_under(&self, spec: &[TensorSpec], prefix: &str) -> Result<(), WeightError> {
        let mut missing = Vec::new();
        for t in spec.iter().filter(|t| !is_counter(&t.name)) {
            if !self.tensors.contains_key(&t.name) {
                missing.push(t.name.clone());
            }
        }
        if !missing.is_empty() {
            return Err(WeightError::Missing { names: missing });
        }
        let wanted: std::collections::BTreeSet<&str> =
            spec.iter().map(|t| t.name.as_str()).collect();
        let extra: Vec<String> = self
            .tensors
            .keys()
            .chain(self.counters.keys())
            .filter(|n| n.starts_with(prefix) && !wanted.contains(n.as_str()))
            .cloned()
            .collect();
        if !extra.is_empty() {
            return Err(WeightError::Extra { names: extra });
        }
        for t in spec.iter().filter(|t| !is_counter(&t.name)) {
            let found = &self.tensors[&t.name].shape;
            if *found != t.shape {
                return Err(WeightError::Shape {
                    name: t.name.clone(),
                    expected: t.shape.clone(),
                    found: found.clone(),
                });
            }
        }
        Ok(())
    }

    /// Errors with every f32 tensor that no [`take`](Self::take) used.
    pub fn finish(&self) -> Result<(), WeightError> {
        self.finish_under("")
    }

    /// [`finish`](Self::finish) for the tensors named `prefix*` only.
    pub fn finish_under(&self, prefix: &str) -> Result<(), WeightError> {
        let unused: Vec<String> = self
            .tensors
            .iter()
            .filter(|(n, e)| n.starts_with(prefix) && !e.used.get())
            .map(|(n, _)| n.clone())
            .collect();
        if unused.is_empty() {
            Ok(())
        } else {
            Err(WeightError::Extra { names: unused })
        }
    }

    /// Writes the set (f32 tensors, counters as I64 zeros) as safetensors, atomically
    /// (a temporary file renamed over `path`).
    pub fn save(&self, path: &Path) -> Result<(), WeightError> {
        let io = |source| WeightError::Io {
            path: path.display().to_string(),
            source,
        };
        let bytes: Vec<(String, Vec<usize>, Dtype, Vec<u8>)> = self
            .tensors
            .iter()
            .map(|(n, e)| {
                let b = e.data.iter().flat_map(|v| v.to_le_bytes()).collect();
                (n.clone(), e.shape.clone(), Dtype::F32, b)
            })
            .chain(self.counters.iter().map(|(n, shape)| {
                let len = shape.iter().product::<usize>();
                (n.clone(), shape.clone(), Dtype::I64, vec![0u8; 8 * len])
            }))
            .collect();
        let views = bytes
            .iter()
            .map(|(n, shape, dtype, b)| {
                TensorView::new(*dtype, shape.clone(), b)
                    .map(|v| (n.clone(), v))
                    .map_err(|e| WeightError::Corrupt {
                        source_name: n.clone(),
                        reason: e.to_string(),
                    })
            })
            .collect::<Result<Vec<_>, _>>()?;
        // The metadata (config, provenance) travels with the tensors.
        let metadata = (!self.metadata.is_empty()).then(|| {
            self.metadata
                .iter()
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect::<std::collections::HashMap<_, _>>()
        });
        let data = safetensors::serialize(views, metadata).map_err(|e| WeightError::Corrupt {
            source_name: path.display().to_string(),
            reason: e.to_string(),
        })?;
        let tmp = path.with_extension("safetensors.tmp");
        std::fs::write(&tmp, data).map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }
}

/// IEEE half → single (exact; subnormals, inf and NaN kept).
fn f16_to_f32(h: u16) -> f32 {
    let sign = u32::from(h >> 15) << 31;
    let exp = u32::from((h >> 10) & 0x1f);
    let man = u32::from(h & 0x3ff);
    let bits = match (exp, man) {
        (0, 0) => sign,
        (0, m) => {
            // Subnormal: value = m · 2^-24.
            let v = m as f32 * (1.0 / 16_777_216.0);
            return if sign != 0 { -v } else { v };
        }
        (0x1f, m) => sign | 0x7f80_0000 | (m << 13),
        (e, m) => sign | ((e + 112) << 23) | (m << 13),
    };
    f32::from_bits(bits)
}

/// What a weights file is: written beside it as `<name>.manifest.json`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Always [`Manifest::FORMAT`].
    pub format: String,
    /// Layout version of the names ([`Manifest::VERSION`]).
    pub version: u32,
    /// The model config: a built-in name (`tiny`, `compact`, `paper`) or a TOML path
    /// relative to the manifest.
    pub config: String,
    /// What the file holds: `policy`, `expert` or `trunk`.
    pub module: String,
    /// Tensors in the file (counters included).
    pub tensors: usize,
    /// Free text: where the weights came from.
    #[serde(default)]
    pub source: String,
}

impl Manifest {
    /// The manifest's `format` tag.
    pub const FORMAT: &'static str = "midmoe-weights";
    /// The manifest version this build reads and writes.
    pub const VERSION: u32 = 1;

    /// `weights.safetensors` → `weights.manifest.json`.
    pub fn path_for(weights: &Path) -> PathBuf {
        weights.with_extension("manifest.json")
    }

    /// Reads a manifest and checks its format and version.
    ///
    /// # Errors
    /// Manifest when the file cannot be read, does not parse, or has another format or version.
    pub fn read(path: &Path) -> Result<Self, WeightError> {
        let err = |reason: String| WeightError::Manifest {
            path: path.display().to_string(),
            reason,
        };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let m: Self = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
        if m.format != Self::FORMAT {
            return Err(err(format!(
                "format {:?}, expected {:?}",
                m.format,
                Self::FORMAT
            )));
        }
        if m.version != Self::VERSION {
            return Err(err(format!(
                "version {}, this build reads {}",
                m.version,
                Self::VERSION
            )));
        }
        Ok(m)
    }

    /// Writes the manifest as pretty JSON.
    ///
    /// # Errors
    /// Manifest when it cannot be serialised, Io when the file cannot be written.
    pub fn write(&self, path: &Path) -> Result<(), WeightError> {
        let text = serde_json::to_string_pretty(self).map_err(|e| WeightError::Manifest {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        std::fs::write(path, text + "\n").map_err(|source| WeightError::Io {
            path: path.display().to_string(),
            source,
        })
    }
}

// ---- deterministic test weights (ARCHITECTURE.md; python/midmoe_ref/init.py) ----

/// FNV-1a 64-bit of `bytes`: the one hash of names (deterministic weights), plans, files
/// and trajectories.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    Fnv1a64::new().write(bytes).finish()
}

/// FNV-1a 64-bit, fed in pieces (the bits of many floats, a file's chunks).
#[derive(Debug, Clone, Copy)]
pub struct Fnv1a64(u64);

impl Default for Fnv1a64 {
    fn default() -> Self {
        Self::new()
    }
}

impl Fnv1a64 {
    /// The hash of nothing (the offset basis).
    pub const fn new() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }

    /// Feeds `bytes`.
    pub fn write(mut self, bytes: &[u8]) -> Self {
        for &b in bytes {
            self.0 = (self.0 ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3);
        }
        self
    }

    /// Feeds the bits of `values`, little-endian, in order.
    pub fn write_f32s(self, values: &[f32]) -> Self {
        values
            .iter()
            .fold(self, |h, v| h.write(&v.to_bits().to_le_bytes()))
    }

    /// Feeds the bits of `values`, little-endian, in order.
    pub fn write_f64s(self, values: &[f64]) -> Self {
        values
            .iter()
            .fold(self, |h, v| h.write(&v.to_bits().to_le_bytes()))
    }

    /// The hash.
    pub const fn finish(self) -> u64 {
        self.0
    }
}

/// SplitMix64 (Vigna): the state is incremented, the output is a mix of the new state.
#[derive(Debug, Clone)]
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    /// The next 64-bit output.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// u ∈ [0, 1), exact in f64.
    pub fn next_uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

/// How a tensor's deterministic values are made (init.py's kinds).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ParamKind {
    /// Conv / linear weight: s / √fan_in.
    Weight,
    /// Conv / linear bias: 0.1·s.
    Bias,
    /// BatchNorm weight (γ): 0.5 + u.
    BnWeight,
    /// BatchNorm bias (β): 0.1·s.
    BnBias,
    /// BatchNorm running mean: 0.1·s.
    RunningMean,
    /// BatchNorm running variance: 0.5 + u.
    RunningVar,
    /// BatchNorm `num_batches_tracked`: 0 (int64).
    NumBatchesTracked,
    /// Embedding table (`*_embed`): 0.02·s.
    Embed,
    /// LayerNorm weight: 1 + 0.1·s.
    LnWeight,
    /// LayerNorm bias: 0.1·s.
    LnBias,
    /// Normalisation offset (`normalization.*.offset`): 0, the identity.
    NormOffset,
    /// Normalisation scale (`normalization.*.scale`): 1, the identity.
    NormScale,
    /// Plain data (test inputs): s.
    Data,
}

/// init.py's `kind_from_name`: the kind from the name and rank alone (`None` when the name
/// matches no rule).
pub fn kind_from_name(name: &str, shape: &[usize]) -> Option<ParamKind> {
    let parts: Vec<&str> = name.split('.').collect();
    let last = *parts.last()?;
    let module = if parts.len() >= 2 {
        parts[parts.len() - 2]
    } else {
        ""
    };
    if parts[0] == "normalization" {
        match last {
            "offset" => return Some(ParamKind::NormOffset),
            "scale" => return Some(ParamKind::NormScale),
            _ => {}
        }
    }
    match last {
        "num_batches_tracked" => return Some(ParamKind::NumBatchesTracked),
        "running_mean" => return Some(ParamKind::RunningMean),
        "running_var" => return Some(ParamKind::RunningVar),
        _ => {}
    }
    if last.ends_with("_embed") {
        return Some(ParamKind::Embed);
    }
    if last == "weight" && shape.len() >= 2 {
        return Some(ParamKind::Weight);
    }
    let is_bn = module.starts_with("bn")
        || (module == "1" && parts.len() >= 3 && parts[parts.len() - 3] == "downsample");
    let is_ln = module.starts_with("norm");
    match (last, is_bn, is_ln) {
        ("weight", true, _) => Some(ParamKind::BnWeight),
        ("bias", true, _) => Some(ParamKind::BnBias),
        ("weight", _, true) => Some(ParamKind::LnWeight),
        ("bias", _, true) => Some(ParamKind::LnBias),
        ("bias", _, _) => Some(ParamKind::Bias),
        _ => None,
    }
}

/// The deterministic values of a tensor of this kind (row-major, f64 → f32 once).
pub fn deterministic_tensor_of_kind(name: &str, shape: &[usize], kind: ParamKind) -> Vec<f32> {
    let n: usize = shape.iter().product();
    if kind == ParamKind::NumBatchesTracked {
        return vec![0.0; n];
    }
    let fan_in: usize = if shape.len() > 1 {
        shape[1..].iter().product()
    } else {
        1
    };
    let mut rng = SplitMix64(fnv1a64(name.as_bytes()));
    (0..n)
        .map(|_| {
            let u = rng.next_uniform();
            let s = 2.0 * u - 1.0;
            let v = match kind {
                // s / sqrt(fan_in), as init.py divides (not multiplies by the inverse).
                ParamKind::Weight => s / (fan_in as f64).sqrt(),
                ParamKind::Bias | ParamKind::BnBias | ParamKind::RunningMean => 0.1 * s,
                ParamKind::LnBias => 0.1 * s,
                ParamKind::BnWeight | ParamKind::RunningVar => 0.5 + u,
                ParamKind::Embed => 0.02 * s,
                ParamKind::LnWeight => 1.0 + 0.1 * s,
                // The identity transform.
                ParamKind::NormOffset => 0.0,
                ParamKind::NormScale => 1.0,
                ParamKind::Data | ParamKind::NumBatchesTracked => s,
            };
            v as f32
        })
        .collect()
}

/// The deterministic values of a state-dict entry, its kind from [`kind_from_name`]
/// (names matching no rule are plain data, `s`).
pub fn deterministic_tensor(name: &str, shape: &[usize]) -> Vec<f32> {
    let kind = kind_from_name(name, shape).unwrap_or(ParamKind::Data);
    deterministic_tensor_of_kind(name, shape, kind)
}

/// Deterministic uint8 test image values: ⌊256·u⌋ (init.py's `data_uint8`).
pub fn deterministic_u8(name: &str, len: usize) -> Vec<u8> {
    let mut rng = SplitMix64(fnv1a64(name.as_bytes()));
    (0..len)
        .map(|_| (rng.next_uniform() * 256.0).floor() as u8)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_python_reference_values() {
        // models/tests/golden/resnet18/manifest.json, "init_reference".
        assert_eq!(fnv1a64(b"a"), 0xaf63dc4c8601ec8c);
        assert_eq!(SplitMix64(0).next_u64(), 0xe220a8397b1dcdaf);
        assert_eq!(fnv1a64(b"conv1.weight"), 0x69a29a2cee47d254);
        let mut r = SplitMix64(0x69a29a2cee47d254);
        assert_eq!(r.next_u64(), 0x8b8a08a85128a1b0);
        let v = deterministic_tensor("conv1.weight", &[4, 3, 7, 7]);
        let bits: Vec<u32> = v[..4].iter().map(|x| x.to_bits()).collect();
        assert_eq!(bits, [0x3bf3a505, 0x3d25a5ac, 0xbda12c28, 0x3d1f972e]);
    }

    #[test]
    fn kinds_follow_init_py() {
        use ParamKind::*;
        let k = |n: &str, s: &[usize]| kind_from_name(n, s);
        assert_eq!(k("layer1.0.bn2.weight", &[64]), Some(BnWeight));
        assert_eq!(k("layer2.0.downsample.1.bias", &[128]), Some(BnBias));
        assert_eq!(
            k("layer2.0.downsample.0.weight", &[128, 64, 1, 1]),
            Some(Weight)
        );
        assert_eq!(k("encoder.norm.weight", &[32]), Some(LnWeight));
        assert_eq!(k("experts.0.head.bias", &[4]), Some(Bias));
        assert_eq!(k("token_pos_embed", &[4, 32]), Some(Embed));
        assert_eq!(k("bn1.num_batches_tracked", &[]), Some(NumBatchesTracked));
        assert_eq!(k("mystery", &[3]), None);
    }

    #[test]
    fn f16_conversion_is_exact() {
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
        assert_eq!(f16_to_f32(0x7bff), 65504.0);
        assert!(f16_to_f32(0x7c00).is_infinite());
    }
}
