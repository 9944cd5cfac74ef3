//! Where a policy runs: built on the CPU (int8 calibration runs there), then moved to the
//! WGSL backend when the backend preference says so. `Auto` takes wgpu on a real GPU only
//! and falls back to the CPU — rebuilding the policy — when there is no GPU or the device
//! refuses the plans (too large, a shader that does not compile, a lost device); `Wgpu`
//! makes those errors. Every command that places a policy comes through [`place_policy`].

use kernels::gpu::{BackendPref, Choice, GpuError, choose};

use super::{Policy, PolicyError};

/// Where [`place_policy`] put the policy, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Placement {
    /// `cpu` or `wgpu`.
    pub backend: &'static str,
    /// Why: `as asked`, `auto: no GPU (…)`, `on ADAPTER (TYPE)`, …
    pub why: String,
}

impl std::fmt::Display for Placement {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({})", self.backend, self.why)
    }
}

/// Why a policy could not be placed.
#[derive(Debug, thiserror::Error)]
pub enum PlacementError<E: std::error::Error + 'static> {
    /// Building the policy on the CPU failed.
    #[error(transparent)]
    Build(E),
    /// `Wgpu` was asked for and no adapter could be opened.
    #[error("--backend wgpu")]
    NoDevice(#[source] GpuError),
    /// `Wgpu` was asked for and the device refused the plans.
    #[error("--backend wgpu on {adapter}")]
    Refused {
        /// The adapter's name and type.
        adapter: String,
        /// What the device said.
        #[source]
        source: PolicyError,
    },
}

/// Builds the policy with `build` and places it as `pref` says (module docs).
pub fn place_policy<E: std::error::Error + 'static>(
    pref: BackendPref,
    build: impl Fn() -> Result<Policy, E>,
) -> Result<(Policy, Placement), PlacementError<E>> {
    let on_cpu = |why: String| -> Result<(Policy, Placement), PlacementError<E>> {
        let policy = build().map_err(PlacementError::Build)?;
        Ok((
            policy,
            Placement {
                backend: "cpu",
                why,
            },
        ))
    };
    let ctx = match choose(pref) {
        Ok(Choice::Wgpu(ctx)) => ctx,
        Ok(Choice::Cpu(kernels::gpu::CpuReason::Requested)) => return on_cpu("as asked".into()),
        Ok(Choice::Cpu(reason)) => return on_cpu(format!("auto: {reason}")),
        Err(e) if pref == BackendPref::Auto => return on_cpu(format!("auto: no GPU ({e})")),
        Err(e) => return Err(PlacementError::NoDevice(e)),
    };
    let adapter = format!("{} ({:?})", ctx.info.name, ctx.info.device_type);
    let policy = build().map_err(PlacementError::Build)?;
    match policy.to_gpu(&ctx) {
        Ok(p) => Ok((
            p,
            Placement {
                backend: "wgpu",
                why: format!("on {adapter}"),
            },
        )),
        Err(e) if pref == BackendPref::Auto => on_cpu(format!(
            "auto: {adapter} refused the plans ({e}); fell back to the CPU"
        )),
        Err(source) => Err(PlacementError::Refused { adapter, source }),
    }
}
