//! The implementations a convolution can run in, by name, so that the executor can time
//! the ones this CPU runs on a plan's real shapes and keep the fastest (`models::tuning`).
//!
//! Every f32 form computes [`super::reference::reference_conv2d`] to rounding; every int8
//! form computes [`super::int8::conv2d_int8`] bit for bit, so a choice among int8 forms
//! never changes a number.

use super::Conv2dShape;
use super::gemm;
use super::int8_packed::Int8Kernel;
#[cfg(target_arch = "x86_64")]
use super::narrow::NarrowConv;
use super::prepared::PreparedConv;
use super::winograd::WinogradConv;
#[cfg(target_arch = "x86_64")]
use super::winograd_lanes::WinogradLanes;
use crate::cpu::Activation;

/// One implementation of a convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ConvForm {
    /// f32: im2col packed straight into GEMM panels ([`gemm::conv2d_with`], any shape).
    Packed,
    /// f32: the no-im2col direct form ([`gemm::direct_runs`]).
    Direct,
    /// f32: Winograd F(2×2, 3×3), tiles in the lanes.
    Winograd,
    /// f32: Winograd with output channels in the lanes (12–24 tiles).
    WinogradLanes,
    /// f32: output channels in the lanes (very few positions).
    Narrow,
    /// int8 on weights packed at load, with this micro-kernel.
    Int8(Int8Kernel),
}

impl ConvForm {
    /// The f32 forms.
    pub const F32: [ConvForm; 5] = [
        ConvForm::Packed,
        ConvForm::Direct,
        ConvForm::Winograd,
        ConvForm::WinogradLanes,
        ConvForm::Narrow,
    ];

    /// Its name in reports, tuning files and `--kernels`.
    pub const fn name(self) -> &'static str {
        match self {
            ConvForm::Packed => "f32-packed",
            ConvForm::Direct => "f32-direct",
            ConvForm::Winograd => "f32-winograd",
            ConvForm::WinogradLanes => "f32-winograd-lanes",
            ConvForm::Narrow => "f32-narrow",
            ConvForm::Int8(k) => k.name(),
        }
    }

    /// The form a [name](Self::name) names.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::F32
            .into_iter()
            .chain(Int8Kernel::ALL.map(ConvForm::Int8))
            .find(|f| f.name() == name)
    }

    /// Whether it is an int8 form.
    pub const fn is_int8(self) -> bool {
        matches!(self, ConvForm::Int8(_))
    }

    /// Whether it runs `s` on this CPU (as capped by `MIDMOE_ISA`).
    pub fn runs(self, s: &Conv2dShape) -> bool {
        #[cfg(target_arch = "x86_64")]
        let isa = crate::cpu::sgemm::Isa::detect();
        match self {
            ConvForm::Packed => true,
            ConvForm::Direct => gemm::direct_runs(s),
            ConvForm::Winograd => WinogradConv::applies(s),
            #[cfg(target_arch = "x86_64")]
            ConvForm::WinogradLanes => WinogradLanes::runs_on(isa) && WinogradLanes::applies(s),
            #[cfg(target_arch = "x86_64")]
            ConvForm::Narrow => NarrowConv::runs_on(isa) && NarrowConv::applies(s),
            ConvForm::Int8(k) => k.runs_here() && s.output_len() > 0 && s.in_c > 0,
            #[allow(unreachable_patterns)]
            _ => false,
        }
    }

    /// The f32 forms that run `s` here (never empty: [`ConvForm::Packed`] runs anything).
    pub fn f32_candidates(s: &Conv2dShape) -> Vec<ConvForm> {
        Self::F32.into_iter().filter(|f| f.runs(s)).collect()
    }

    /// The int8 forms that run `s` here.
    pub fn int8_candidates(s: &Conv2dShape) -> Vec<ConvForm> {
        Int8Kernel::available()
            .into_iter()
            .map(ConvForm::Int8)
            .filter(|f| f.runs(s))
            .collect()
    }

    /// The f32 form the built-in rules pick, without timing anything (the rules measured on
    /// the CPU the forms were written on; `MIDMOE_WINOGRAD=0` / `MIDMOE_NARROW=0` still
    /// turn those forms off here).
    pub fn fixed_f32(s: &Conv2dShape) -> ConvForm {
        #[cfg(target_arch = "x86_64")]
        if NarrowConv::preferred(s) {
            return ConvForm::Narrow;
        }
        #[cfg(target_arch = "x86_64")]
        if WinogradLanes::preferred(s) {
            return ConvForm::WinogradLanes;
        }
        if WinogradConv::preferred(s) {
            return ConvForm::Winograd;
        }
        if gemm::direct_runs(s) {
            ConvForm::Direct
        } else {
            ConvForm::Packed
        }
    }
}

/// One convolution's f32 weights made ready for its form.
#[derive(Debug, Clone)]
pub enum F32Conv {
    /// [`gemm::conv2d_with`] on the plan's own weights (`direct`: the direct form).
    Gemm {
        /// The direct form rather than packed panels.
        direct: bool,
    },
    /// A form whose weights were transformed at load.
    Prepared(PreparedConv),
}

impl F32Conv {
    /// Makes `w` ready for `form` (`None`: not an f32 form, it does not run `s` here, or
    /// `w` is shorter than `s` needs).
    pub fn new(form: ConvForm, s: &Conv2dShape, w: &[f32]) -> Option<Self> {
        if !form.runs(s) || w.len() < s.weight_len() {
            return None;
        }
        let prepared = match form {
            ConvForm::Packed => return Some(F32Conv::Gemm { direct: false }),
            ConvForm::Direct => return Some(F32Conv::Gemm { direct: true }),
            ConvForm::Winograd => WinogradConv::new(s, w).map(PreparedConv::Winograd),
            #[cfg(target_arch = "x86_64")]
            ConvForm::WinogradLanes => WinogradLanes::new(s, w).map(PreparedConv::WinogradLanes),
            #[cfg(target_arch = "x86_64")]
            ConvForm::Narrow => NarrowConv::new(s, w).map(PreparedConv::Narrow),
            _ => None,
        };
        prepared.map(F32Conv::Prepared)
    }

    /// Scratch floats [`run`](Self::run) needs for `s`.
    pub fn scratch_len(&self, s: &Conv2dShape) -> usize {
        match self {
            F32Conv::Gemm { .. } => s.scratch_len(),
            F32Conv::Prepared(p) => p.scratch_len(),
        }
    }

    /// y = act(conv(x, w) + b + residual); `w` is the plan's f32 weights (read by the GEMM
    /// forms; the prepared ones hold their own).
    pub fn run(
        &self,
        s: &Conv2dShape,
        x: &[f32],
        w: &[f32],
        b: Option<&[f32]>,
        residual: Option<&[f32]>,
        act: Activation,
        y: &mut [f32],
        scratch: &mut [f32],
    ) {
        match self {
            F32Conv::Gemm { direct } => {
                gemm::conv2d_with(*direct, s, x, w, b, residual, act, y, scratch)
            }
            F32Conv::Prepared(p) => p.run(x, b, residual, act, y, scratch),
        }
    }
}
