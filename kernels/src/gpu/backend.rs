//! `--backend auto|cpu|wgpu`: which backend a model runs on, and why.

use std::sync::Arc;

use super::{GpuContext, GpuError};

/// What the user asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BackendPref {
    /// wgpu on a real GPU (discrete or integrated), the CPU kernels otherwise.
    #[default]
    Auto,
    /// The CPU kernels, whatever adapter there is.
    Cpu,
    /// wgpu on any adapter, CPU adapters (lavapipe) included.
    Wgpu,
}

/// Why the CPU backend was chosen.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CpuReason {
    /// The CPU backend was asked for explicitly.
    #[error("the CPU backend was requested")]
    Requested,
    /// The adapter wgpu opened is a CPU (software) adapter.
    #[error("adapter is {name} (a CPU adapter)")]
    CpuAdapter {
        /// The adapter's name.
        name: String,
    },
    /// The adapter wgpu opened is of another non-GPU type (virtual or other).
    #[error("adapter is {name} (a {kind:?} adapter, not a real GPU)")]
    NotAGpu {
        /// The adapter's name.
        name: String,
        /// Its device type.
        kind: wgpu::DeviceType,
    },
    /// No GPU device could be opened; holds why.
    #[error("no adapter: {0}")]
    NoGpu(GpuError),
}

/// The backend chosen.
#[derive(Debug)]
pub enum Choice {
    /// Shared: several executors (experts, policy) run on one device.
    Wgpu(Arc<GpuContext>),
    /// The CPU kernels, and why.
    Cpu(CpuReason),
}

/// The one-line report of a choice, e.g. `wgpu on NVIDIA H100 (DiscreteGpu, Vulkan)` or
/// `cpu: adapter is llvmpipe (a CPU adapter)`.
impl std::fmt::Display for Choice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Choice::Wgpu(ctx) => write!(
                f,
                "wgpu on {} ({:?}, {:?})",
                ctx.info.name, ctx.info.device_type, ctx.info.backend
            ),
            Choice::Cpu(reason) => write!(f, "cpu: {reason}"),
        }
    }
}

/// Picks the backend for `pref`, opening a device when wgpu may be used. Errors only when
/// `Wgpu` was requested and no device could be made; `Auto` falls back to the CPU instead.
pub fn choose(pref: BackendPref) -> Result<Choice, GpuError> {
    choose_with(pref, GpuContext::new)
}

/// [`choose`] with the device maker injected (tests).
pub fn choose_with(
    pref: BackendPref,
    make: impl FnOnce() -> Result<GpuContext, GpuError>,
) -> Result<Choice, GpuError> {
    match pref {
        BackendPref::Cpu => Ok(Choice::Cpu(CpuReason::Requested)),
        BackendPref::Wgpu => make().map(|ctx| Choice::Wgpu(Arc::new(ctx))),
        BackendPref::Auto => Ok(match make() {
            Err(e) => Choice::Cpu(CpuReason::NoGpu(e)),
            Ok(ctx) if ctx.is_real_gpu() => Choice::Wgpu(Arc::new(ctx)),
            Ok(ctx) => Choice::Cpu(match ctx.info.device_type {
                wgpu::DeviceType::Cpu => CpuReason::CpuAdapter {
                    name: ctx.info.name.clone(),
                },
                kind => CpuReason::NotAGpu {
                    name: ctx.info.name.clone(),
                    kind,
                },
            }),
        }),
    }
}

impl std::str::FromStr for BackendPref {
    type Err = UnknownBackend;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "auto" => Ok(Self::Auto),
            "cpu" => Ok(Self::Cpu),
            "wgpu" => Ok(Self::Wgpu),
            _ => Err(UnknownBackend(s.to_owned())),
        }
    }
}

/// A backend name other than `auto`, `cpu` or `wgpu`; holds the name given.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown backend {0:?} (expected auto, cpu or wgpu)")]
pub struct UnknownBackend(pub String);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_is_chosen_without_opening_a_device() {
        let choice = choose_with(BackendPref::Cpu, || panic!("must not open a device")).unwrap();
        assert!(matches!(choice, Choice::Cpu(CpuReason::Requested)));
    }

    #[test]
    fn auto_falls_back_when_there_is_no_adapter_but_wgpu_errors() {
        let choice = choose_with(BackendPref::Auto, || Err(GpuError::NoAdapter)).unwrap();
        assert!(matches!(
            choice,
            Choice::Cpu(CpuReason::NoGpu(GpuError::NoAdapter))
        ));
        assert!(
            choice.to_string().starts_with("cpu: no adapter"),
            "{choice}"
        );
        let err = choose_with(BackendPref::Wgpu, || Err(GpuError::NoAdapter)).unwrap_err();
        assert_eq!(err, GpuError::NoAdapter);
    }

    #[test]
    fn auto_uses_wgpu_only_on_a_real_gpu() {
        if super::super::testing::shared().is_none() {
            return;
        }
        let auto = choose(BackendPref::Auto).unwrap();
        let wgpu = choose(BackendPref::Wgpu).unwrap();
        let Choice::Wgpu(ctx) = &wgpu else {
            panic!("wgpu requested, an adapter exists: {wgpu}")
        };
        match &auto {
            Choice::Wgpu(_) => assert!(ctx.is_real_gpu(), "{auto}"),
            Choice::Cpu(CpuReason::CpuAdapter { .. } | CpuReason::NotAGpu { .. }) => {
                assert!(!ctx.is_real_gpu(), "{auto}")
            }
            Choice::Cpu(other) => panic!("unexpected reason {other}"),
        }
        println!("auto: {auto}; wgpu: {wgpu}");
    }

    #[test]
    fn parses_the_flag() {
        assert_eq!("auto".parse(), Ok(BackendPref::Auto));
        assert_eq!("wgpu".parse(), Ok(BackendPref::Wgpu));
        assert_eq!("cpu".parse(), Ok(BackendPref::Cpu));
        assert!("cuda".parse::<BackendPref>().is_err());
    }
}
