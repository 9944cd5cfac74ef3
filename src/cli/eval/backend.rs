//! Where the experts and the policy run (`--backend`).

use models::policy::Policy;

use super::EvalError;
use crate::cli::model_cmds::Backend;

/// Builds the policy (on the CPU: int8 calibration runs there) and moves it to the device
/// when the backend says so, as `midmoe run` does: `auto` falls back to the CPU —
/// rebuilding the policy — when there is no real GPU or it refuses the plans; `wgpu` makes
/// those errors. Returns the policy and which backend runs it, with why.
pub(crate) fn place_policy(
    backend: Backend,
    build: impl Fn() -> Result<Policy, EvalError>,
) -> Result<(Policy, String), EvalError> {
    use kernels::gpu::{BackendPref, Choice, choose};
    let pref = match backend {
        Backend::Cpu => return Ok((build()?, "cpu".to_owned())),
        Backend::Wgpu => BackendPref::Wgpu,
        Backend::Auto => BackendPref::Auto,
    };
    let ctx = match choose(pref) {
        Ok(Choice::Wgpu(ctx)) => ctx,
        Ok(Choice::Cpu(reason)) => return Ok((build()?, format!("cpu (auto: {reason})"))),
        Err(e) if backend == Backend::Auto => {
            return Ok((build()?, format!("cpu (auto: no GPU: {e})")));
        }
        Err(e) => return Err(EvalError::Backend(format!("wgpu: {e}"))),
    };
    let adapter = ctx.info.name.clone();
    match build()?.to_gpu(&ctx) {
        Ok(p) => Ok((p, format!("wgpu on {adapter}"))),
        Err(e) if backend == Backend::Auto => Ok((
            build()?,
            format!("cpu (auto: {adapter} refused the plans: {e})"),
        )),
        Err(e) => Err(EvalError::Backend(format!("wgpu on {adapter}: {e}"))),
    }
}
