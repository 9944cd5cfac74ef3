//! Kernel choice by measurement: which implementation ([`ConvForm`]) each convolution runs.
//!
//! When a CPU executor is built, each convolution asks the run's [`KernelTuning`] (a value
//! the run owns, never process state) for its form. Under
//! [`Selection::Measure`] every form this CPU runs is timed on the op's real shape and
//! weights, with the kernels' usual two-way split, rounds interleaved so that a noisy
//! neighbour hits every candidate alike, and the fastest median wins; the result is kept
//! per shape in that tuning, so the four experts' identical layers are timed once. The
//! same pass decides, for a convolution the config marks int8, whether int8 pays: it is
//! quantised only where its best int8 form beats the best f32 one ([`KernelTuning::int8_pays`]).
//!
//! f32 forms agree to rounding and int8 forms bit for bit, so the choice among int8 forms
//! never changes a number; choosing f32 for a layer marked int8 does (it is more exact).
//! [`Selection::Fixed`] (the library default: tests and replays stay deterministic) uses
//! the built-in rules and times nothing; [`Selection::Force`] runs one form wherever it
//! applies, for comparisons. The choices can be written to a tuning file and loaded again
//! ([`TuningFile`]) so a robot's start-up does not re-time them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use kernels::cpu::Activation;
use kernels::cpu::conv::Conv2dShape;
use kernels::cpu::conv::form::{ConvForm, F32Conv};
use kernels::cpu::conv::int8::{ActivationQuant, QuantizedWeights};
use kernels::cpu::conv::int8_packed::{self, Int8Kernel, PackedInt8Conv};
use serde::{Deserialize, Serialize};

/// How convolutions pick their form.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Selection {
    /// The built-in rules, nothing timed (int8 wherever the config says int8).
    Fixed,
    /// Time every form this CPU runs, keep the fastest.
    Measure,
    /// This form wherever it runs (an f32 form also keeps int8-marked layers f32; an int8
    /// form quantises them all); the built-in rules elsewhere.
    Force(ConvForm),
}

impl Selection {
    /// `fixed`, `measure`, or a form's name ([`ConvForm::name`]).
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "fixed" => Some(Self::Fixed),
            "measure" => Some(Self::Measure),
            other => ConvForm::from_name(other).map(Self::Force),
        }
    }
}

/// What a choice is for: one convolution shape in one precision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ConvKey {
    /// The convolution.
    pub shape: Conv2dShape,
    /// Whether the choice is among int8 forms.
    pub int8: bool,
}

impl ConvKey {
    /// The key of `s` in a precision.
    pub const fn new(s: &Conv2dShape, int8: bool) -> Self {
        Self { shape: *s, int8 }
    }

    /// The shape as a tuning file holds it: `[in_c, in_h, in_w, out_c, kh, kw, stride, pad]`.
    const fn to_array(self) -> [usize; 8] {
        let s = &self.shape;
        [s.in_c, s.in_h, s.in_w, s.out_c, s.kh, s.kw, s.stride, s.pad]
    }

    /// The key a tuning file's shape array and precision name.
    const fn from_array(a: [usize; 8], int8: bool) -> Self {
        let [in_c, in_h, in_w, out_c, kh, kw, stride, pad] = a;
        let shape = Conv2dShape {
            in_c,
            in_h,
            in_w,
            out_c,
            kh,
            kw,
            stride,
            pad,
        };
        Self { shape, int8 }
    }

    /// `64×30×40→128 k3 s2 p1 int8`, as reports print it.
    pub fn label(&self) -> String {
        let s = &self.shape;
        let kernel = if s.kw == s.kh {
            s.kh.to_string()
        } else {
            format!("{}×{}", s.kh, s.kw)
        };
        format!(
            "{}×{}×{}→{} k{kernel} s{} p{}{}",
            s.in_c,
            s.in_h,
            s.in_w,
            s.out_c,
            s.stride,
            s.pad,
            if self.int8 { " int8" } else { "" }
        )
    }
}

/// Where a choice came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Source {
    /// Timed in this process.
    Measured,
    /// Read from a tuning file.
    Loaded,
    /// The built-in rules.
    Fixed,
    /// [`Selection::Force`].
    Forced,
}

/// One shape's choice, with the timings it was made from.
#[derive(Debug, Clone, PartialEq)]
pub struct Choice {
    /// What it is for.
    pub key: ConvKey,
    /// The form chosen.
    pub form: ConvForm,
    /// Each candidate's median, µs (empty unless measured or loaded).
    pub timings_us: Vec<(ConvForm, f64)>,
    /// Where it came from.
    pub source: Source,
}

/// The kernel choices of one run: how its convolutions pick their form
/// ([`Selection`]), and every choice made or loaded so far, kept per shape so identical
/// layers (the experts' alike) are timed once. A value the run owns and hands to each
/// executor it builds — never process state — so two runs side by side never see each
/// other's choices and a lockstep run repeats whatever ran before it.
#[derive(Debug)]
pub struct KernelTuning {
    selection: Selection,
    /// Only executor construction touches it (never a run), so a lock is fine here; it
    /// lets one tuning serve executors built on several threads.
    choices: Mutex<BTreeMap<ConvKey, Choice>>,
}

impl Default for KernelTuning {
    fn default() -> Self {
        Self::fixed()
    }
}

impl KernelTuning {
    /// Choices made as `selection` says, none made yet.
    pub const fn new(selection: Selection) -> Self {
        Self {
            selection,
            choices: Mutex::new(BTreeMap::new()),
        }
    }

    /// The built-in rules, nothing timed: the library default (tests and replays stay
    /// deterministic).
    pub const fn fixed() -> Self {
        Self::new(Selection::Fixed)
    }

    /// Measured choices as a tuning file holds them (replacing any made so far); shapes
    /// the file does not name are chosen as `selection` says.
    pub fn with_file(selection: Selection, file: &TuningFile) -> Self {
        let tuning = Self::new(selection);
        {
            let mut t = tuning.table();
            for c in &file.choices {
                let key = ConvKey::from_array(c.shape, c.int8);
                let Some(form) = ConvForm::from_name(&c.form) else {
                    continue;
                };
                let timings_us = c
                    .timings_us
                    .iter()
                    .filter_map(|(n, us)| ConvForm::from_name(n).map(|f| (f, *us)))
                    .collect();
                t.insert(
                    key,
                    Choice {
                        key,
                        form,
                        timings_us,
                        source: Source::Loaded,
                    },
                );
            }
        }
        tuning
    }

    fn table(&self) -> std::sync::MutexGuard<'_, BTreeMap<ConvKey, Choice>> {
        self.choices.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// How executors built with it choose.
    pub const fn selection(&self) -> Selection {
        self.selection
    }

    /// Every choice made or loaded so far, by shape.
    pub fn choices(&self) -> Vec<Choice> {
        self.table().values().cloned().collect()
    }

    /// The f32 form for a convolution with weights `w`.
    pub fn f32_form(&self, s: &Conv2dShape, w: &[f32]) -> ConvForm {
        let key = ConvKey::new(s, false);
        if let Some(c) = self.table().get(&key) {
            return c.form;
        }
        let choice = match self.selection {
            Selection::Fixed => fixed(key, ConvForm::fixed_f32(s)),
            Selection::Force(f) if !f.is_int8() && f.runs(s) => Choice {
                key,
                form: f,
                timings_us: Vec::new(),
                source: Source::Forced,
            },
            Selection::Force(_) => fixed(key, ConvForm::fixed_f32(s)),
            Selection::Measure => measure(key, &ConvForm::f32_candidates(s), w, None),
        };
        let form = choice.form;
        self.table().insert(key, choice);
        form
    }

    /// The int8 kernel for a convolution quantised as `q`.
    pub fn int8_kernel(&self, s: &Conv2dShape, q: &QuantizedWeights) -> Int8Kernel {
        let key = ConvKey::new(s, true);
        if let Some(c) = self.table().get(&key)
            && let ConvForm::Int8(k) = c.form
        {
            return k;
        }
        let choice = match self.selection {
            Selection::Force(ConvForm::Int8(k)) if k.runs_here() => Choice {
                key,
                form: ConvForm::Int8(k),
                timings_us: Vec::new(),
                source: Source::Forced,
            },
            Selection::Measure => measure(key, &ConvForm::int8_candidates(s), &[], Some(q)),
            _ => fixed(key, ConvForm::Int8(Int8Kernel::detect())),
        };
        let form = choice.form;
        self.table().insert(key, choice);
        match form {
            ConvForm::Int8(k) => k,
            _ => Int8Kernel::detect(),
        }
    }

    /// Whether a convolution the config marks int8 should run int8: always under
    /// [`Selection::Fixed`]; under [`Selection::Measure`] only where its fastest int8 form
    /// beats its fastest f32 form on this CPU (both measured here: on `w`, and on `q`, its
    /// int8 quantisation).
    pub fn int8_pays(&self, s: &Conv2dShape, w: &[f32], q: &QuantizedWeights) -> bool {
        match self.selection {
            Selection::Fixed => true,
            Selection::Force(f) => f.is_int8(),
            Selection::Measure => {
                let best = |int8: bool| {
                    self.table()
                        .get(&ConvKey::new(s, int8))
                        .and_then(|c| c.timings_us.iter().find(|t| t.0 == c.form).map(|t| t.1))
                };
                self.f32_form(s, w);
                self.int8_kernel(s, q);
                match (best(true), best(false)) {
                    (Some(i), Some(f)) => i < f,
                    // A loaded choice without timings: int8 as the config says.
                    _ => true,
                }
            }
        }
    }
}

fn fixed(key: ConvKey, form: ConvForm) -> Choice {
    Choice {
        key,
        form,
        timings_us: Vec::new(),
        source: Source::Fixed,
    }
}

/// Times every candidate (even a single one: [`KernelTuning::int8_pays`] compares across precisions) on
/// `key`'s shape: one warm-up call and one timed call each, then rounds that run each
/// candidate within 3× of the fastest once in turn, for about 20 ms per candidate (3 to 15
/// rounds); the lowest median wins.
fn measure(
    key: ConvKey,
    candidates: &[ConvForm],
    w: &[f32],
    q: Option<&QuantizedWeights>,
) -> Choice {
    let s = key.shape;
    let x: Vec<f32> = (0..s.input_len())
        .map(|i| ((i * 7919 % 251) as f32 / 125.0) - 1.0)
        .collect();
    let aq = ActivationQuant::from_range(-1.0, 1.0);
    let mut y = vec![0.0f32; s.output_len()];
    enum Ready {
        F32(F32Conv),
        Int8(PackedInt8Conv, Int8Kernel),
    }
    let ready: Vec<(ConvForm, Ready)> = candidates
        .iter()
        .filter_map(|&f| match (f, q) {
            (ConvForm::Int8(k), Some(q)) => PackedInt8Conv::new(&s, q)
                .ok()
                .map(|p| (f, Ready::Int8(p, k))),
            (ConvForm::Int8(_), None) => None,
            (_, _) => F32Conv::new(f, &s, w).map(|c| (f, Ready::F32(c))),
        })
        .collect();
    if ready.is_empty() {
        let form = if key.int8 {
            ConvForm::Int8(Int8Kernel::detect())
        } else {
            ConvForm::Packed
        };
        return fixed(key, form);
    }
    let f32_scratch = ready
        .iter()
        .map(|r| match &r.1 {
            Ready::F32(c) => c.scratch_len(&s),
            Ready::Int8(..) => 0,
        })
        .max()
        .unwrap_or(0);
    let u8_scratch = ready
        .iter()
        .map(|r| match &r.1 {
            Ready::Int8(p, _) => p.scratch_len(),
            Ready::F32(_) => 0,
        })
        .max()
        .unwrap_or(0);
    let mut scratch = vec![0.0f32; f32_scratch];
    let mut scratch_u8 = vec![0u8; u8_scratch];
    let mut run = |r: &Ready, y: &mut [f32]| match r {
        Ready::F32(c) => c.run(&s, &x, w, None, None, Activation::Relu, y, &mut scratch),
        Ready::Int8(p, k) => int8_packed::conv2d_int8_packed_with(
            *k,
            p,
            &x,
            aq,
            None,
            None,
            Activation::Relu,
            y,
            &mut scratch_u8,
        ),
    };
    let mut first = vec![0.0f64; ready.len()];
    for (i, r) in ready.iter().enumerate() {
        run(&r.1, &mut y);
        let t = Instant::now();
        run(&r.1, &mut y);
        first[i] = t.elapsed().as_secs_f64();
    }
    // A candidate 3× slower than the fastest on its warm call is out (the portable int8
    // kernel is 15–30× slower than AVX2: timing it in full would double the start-up); its
    // one call is its figure.
    let fastest = first.iter().copied().fold(f64::MAX, f64::min);
    let timed: Vec<bool> = first.iter().map(|&t| t <= 3.0 * fastest).collect();
    let slowest = first
        .iter()
        .zip(&timed)
        .filter(|(_, k)| **k)
        .map(|(t, _)| *t)
        .fold(1e-6, f64::max);
    let rounds = ((0.02 / slowest) as usize).clamp(3, 15);
    let mut times: Vec<Vec<f64>> = first.iter().map(|t| vec![t * 1e6]).collect();
    for _ in 0..rounds {
        for (i, r) in ready.iter().enumerate() {
            if !timed[i] {
                continue;
            }
            let t = Instant::now();
            run(&r.1, &mut y);
            times[i].push(t.elapsed().as_secs_f64() * 1e6);
        }
    }
    let timings_us: Vec<(ConvForm, f64)> = ready
        .iter()
        .zip(&mut times)
        .map(|(r, t)| {
            t.sort_by(f64::total_cmp);
            (r.0, t[t.len() / 2])
        })
        .collect();
    let form = timings_us
        .iter()
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|t| t.0)
        .unwrap_or(ConvForm::Packed);
    Choice {
        key,
        form,
        timings_us,
        source: Source::Measured,
    }
}

/// The format tag this build reads and writes.
pub const FORMAT: &str = "midmoe-tuning/1";

/// What a tuning file is valid for: the build, the CPU and the plans.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TuningKey {
    /// midmoe's version (the kernels change between versions).
    pub midmoe: String,
    /// The CPU's model name.
    pub cpu: String,
    /// The SIMD flags the kernels may use (after `MIDMOE_ISA`).
    pub isa: String,
    /// A fingerprint of the model's plans (its configuration).
    pub plan: String,
}

impl TuningKey {
    /// This build on this CPU, for plans fingerprinted as `plan`.
    pub fn here(plan: String) -> Self {
        let caps = kernels::cpu::isa::caps();
        Self {
            midmoe: env!("CARGO_PKG_VERSION").to_owned(),
            cpu: kernels::cpu::isa::cpu_model(),
            isa: format!("{} (tier {})", kernels::cpu::isa::cpu_flags(), caps.tier()),
            plan,
        }
    }
}

/// FNV-1a of `text`, as hex (a plan fingerprint from the text of its configuration).
pub fn fingerprint(text: &str) -> String {
    format!("{:016x}", crate::weights::fnv1a64(text.as_bytes()))
}

#[derive(Debug, Serialize, Deserialize)]
struct FileChoice {
    conv: String,
    shape: [usize; 8],
    int8: bool,
    form: String,
    #[serde(default)]
    timings_us: BTreeMap<String, f64>,
}

/// A tuning file: every choice, and what they are valid for.
#[derive(Debug, Serialize, Deserialize)]
pub struct TuningFile {
    format: String,
    #[serde(flatten)]
    key: TuningKey,
    choices: Vec<FileChoice>,
}

/// Why a tuning file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum TuningFileError {
    /// Reading or writing failed.
    #[error("tuning file {path}: I/O failed")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Not JSON of the tuning format.
    #[error("tuning file {path}: not valid JSON of the tuning format: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
    /// Another format version.
    #[error("tuning file: format {got:?}, this build reads {FORMAT:?}")]
    Format {
        /// The file's tag.
        got: String,
    },
    /// Made for another build, CPU, ISA or plan.
    #[error("tuning file was made for {what} {file:?}, this is {here:?}")]
    Mismatch {
        /// `midmoe version`, `CPU`, `ISA` or `plan`.
        what: &'static str,
        /// The file's value.
        file: String,
        /// This process's.
        here: String,
    },
    /// A choice names a form this build does not have, or one this CPU cannot run.
    #[error("tuning file: conv {conv}: form {form:?} does not run here")]
    Form {
        /// The conv's label.
        conv: String,
        /// The form named.
        form: String,
    },
}

impl TuningFile {
    /// The choices `tuning` made so far (measured or loaded), for `key`.
    pub fn current(key: TuningKey, tuning: &KernelTuning) -> Self {
        let choices = tuning
            .choices()
            .into_iter()
            .filter(|c| matches!(c.source, Source::Measured | Source::Loaded))
            .map(|c| {
                let k = c.key;
                FileChoice {
                    conv: k.label(),
                    shape: k.to_array(),
                    int8: k.int8,
                    form: c.form.name().to_owned(),
                    timings_us: c
                        .timings_us
                        .iter()
                        .map(|(f, us)| (f.name().to_owned(), (us * 10.0).round() / 10.0))
                        .collect(),
                }
            })
            .collect();
        Self {
            format: FORMAT.to_owned(),
            key,
            choices,
        }
    }

    /// Writes the file (to a sibling first, then renamed: never half-written).
    pub fn save(&self, path: &Path) -> Result<(), TuningFileError> {
        let io = |source| TuningFileError::Io {
            path: path.to_owned(),
            source,
        };
        let text = serde_json::to_string_pretty(self).map_err(|e| io(e.into()))?;
        let tmp = path.with_extension("tmp");
        std::fs::write(&tmp, text).map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }

    /// Reads a file and checks it against `want` (build, CPU, ISA and plan, in that order).
    pub fn load(path: &Path, want: &TuningKey) -> Result<Self, TuningFileError> {
        let text = std::fs::read_to_string(path).map_err(|source| TuningFileError::Io {
            path: path.to_owned(),
            source,
        })?;
        let file: Self = serde_json::from_str(&text).map_err(|e| TuningFileError::Parse {
            path: path.to_owned(),
            message: e.to_string(),
        })?;
        if file.format != FORMAT {
            return Err(TuningFileError::Format { got: file.format });
        }
        let checks = [
            ("midmoe version", &file.key.midmoe, &want.midmoe),
            ("CPU", &file.key.cpu, &want.cpu),
            ("ISA", &file.key.isa, &want.isa),
            ("plan", &file.key.plan, &want.plan),
        ];
        for (what, f, h) in checks {
            if f != h {
                return Err(TuningFileError::Mismatch {
                    what,
                    file: f.clone(),
                    here: h.clone(),
                });
            }
        }
        for c in &file.choices {
            let shape = ConvKey::from_array(c.shape, c.int8).shape;
            let ok = ConvForm::from_name(&c.form)
                .is_some_and(|f| f.is_int8() == c.int8 && f.runs(&shape));
            if !ok {
                return Err(TuningFileError::Form {
                    conv: c.conv.clone(),
                    form: c.form.clone(),
                });
            }
        }
        Ok(file)
    }

    /// The choices in the file.
    pub fn len(&self) -> usize {
        self.choices.len()
    }

    /// Whether it holds no choice.
    pub fn is_empty(&self) -> bool {
        self.choices.is_empty()
    }
}

/// One line per choice: shape, chosen form, and each candidate's median.
pub fn describe(choices: &[Choice]) -> Vec<String> {
    choices
        .iter()
        .map(|c| {
            let timings: Vec<String> = c
                .timings_us
                .iter()
                .map(|(f, us)| format!("{} {:.0} µs", f.name(), us))
                .collect();
            format!(
                "{:<28} {:<20} {:?}{}",
                c.key.label(),
                c.form.name(),
                c.source,
                if timings.is_empty() {
                    String::new()
                } else {
                    format!(": {}", timings.join(", "))
                }
            )
        })
        .collect()
}

/// `int8-avx2 ×7, f32-winograd ×2`: how many shapes took each form.
pub fn summary(choices: &[Choice]) -> String {
    let mut by_form: BTreeMap<&'static str, usize> = BTreeMap::new();
    for c in choices {
        *by_form.entry(c.form.name()).or_default() += 1;
    }
    by_form
        .iter()
        .map(|(f, n)| format!("{f} ×{n}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// How a run's kernels are chosen: a selection (`None`: the run's default) and a tuning
/// file to read the choices from, or to write them to once measured.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct KernelPolicy {
    /// How convolutions pick their form; `None`: the default the run names in
    /// [`begin`](Self::begin).
    pub selection: Option<Selection>,
    /// Choices read from this file if it exists (refused if made for another build, CPU,
    /// ISA or model), else measured and written there.
    pub file: Option<PathBuf>,
}

impl KernelPolicy {
    /// The choices of one run of the model described by `config_text` (its configuration,
    /// fingerprinted for the file's key), `default` where no selection was given; begun
    /// before any executor is built.
    pub fn begin(
        &self,
        config_text: &str,
        default: Selection,
    ) -> Result<KernelSession, TuningFileError> {
        let selection = self.selection.unwrap_or(default);
        let key = TuningKey::here(fingerprint(config_text));
        let (tuning, loaded) = match &self.file {
            Some(path) if path.exists() => (
                KernelTuning::with_file(selection, &TuningFile::load(path, &key)?),
                true,
            ),
            _ => (KernelTuning::new(selection), false),
        };
        Ok(KernelSession {
            tuning,
            key,
            // Only measured choices are worth a file.
            save_to: self
                .file
                .clone()
                .filter(|_| !loaded && selection == Selection::Measure),
            loaded,
            began: Instant::now(),
        })
    }
}

/// The kernel choices of one run in progress: its [`KernelTuning`], and where they go.
#[derive(Debug)]
pub struct KernelSession {
    tuning: KernelTuning,
    key: TuningKey,
    save_to: Option<PathBuf>,
    loaded: bool,
    began: Instant,
}

impl KernelSession {
    /// The choices every executor of the run is built with.
    pub fn tuning(&self) -> &KernelTuning {
        &self.tuning
    }

    /// Writes the tuning file if the choices were measured now; the one-line summary to
    /// print (how they were made, the ISA tier, each form's count, the build time).
    pub fn finish(&self) -> Result<String, TuningFileError> {
        let choices = self.tuning.choices();
        if let Some(path) = &self.save_to {
            TuningFile::current(self.key.clone(), &self.tuning).save(path)?;
        }
        let how = match self.tuning.selection() {
            Selection::Fixed => "fixed rules".to_owned(),
            Selection::Measure if self.loaded => "from the tuning file".to_owned(),
            Selection::Measure => "measured".to_owned(),
            Selection::Force(f) => format!("forced {}", f.name()),
        };
        Ok(format!(
            "kernels ({how}, ISA {}): {} conv shapes: {}; model built in {:.2} s{}",
            kernels::cpu::isa::caps().tier(),
            choices.len(),
            summary(&choices),
            self.elapsed().as_secs_f64(),
            match &self.save_to {
                Some(p) => format!("; choices written to {}", p.display()),
                None => String::new(),
            }
        ))
    }

    /// Time since the choices began.
    pub fn elapsed(&self) -> Duration {
        self.began.elapsed()
    }
}
