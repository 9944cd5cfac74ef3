//! [`Executor`]: one plan on the CPU kernels or on wgpu, behind one interface, so the
//! policy's parts ([`ExpertRunner`](crate::policy::ExpertRunner),
//! [`PolicyHead`](crate::policy::PolicyHead)) and everything above them (the runtime's
//! threads, the CLI) run on either backend. A policy is always built — and int8 calibrated
//! — on the CPU, then moved to the device with [`Policy::to_gpu`](crate::policy::Policy::to_gpu).

use crate::exec_cpu::{CpuExecutor, ExecError};
use crate::plan::{InputId, Plan, TensorId};

#[cfg(feature = "gpu")]
use crate::exec_gpu::GpuExecutor;

/// Why a run failed: only a device run can.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RunError {
    /// The device run failed.
    #[cfg(feature = "gpu")]
    #[error("the wgpu run failed")]
    Gpu(#[from] kernels::gpu::GpuError),
}

/// Which backend an executor runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BackendKind {
    /// The CPU kernels ([`CpuExecutor`]).
    Cpu,
    /// WGSL compute shaders through wgpu.
    Wgpu,
}

impl BackendKind {
    /// Lowercase name for reports and flags: `"cpu"` or `"wgpu"`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Cpu => "cpu",
            Self::Wgpu => "wgpu",
        }
    }
}

/// A plan bound to its arena on one backend.
#[derive(Debug)]
pub enum Executor {
    /// On the CPU kernels.
    Cpu(CpuExecutor),
    /// On a wgpu device.
    #[cfg(feature = "gpu")]
    Gpu(Box<GpuExecutor>),
}

impl From<CpuExecutor> for Executor {
    fn from(e: CpuExecutor) -> Self {
        Self::Cpu(e)
    }
}

impl Executor {
    /// `plan` on the backend `choice` names: the CPU (built by the fixed kernel rules) or
    /// the wgpu device (pipelines and bind groups built once, here).
    #[cfg(feature = "gpu")]
    pub fn on(
        choice: &kernels::gpu::Choice,
        plan: std::sync::Arc<Plan>,
    ) -> Result<Self, kernels::gpu::GpuError> {
        match choice {
            kernels::gpu::Choice::Cpu(_) => Ok(Self::Cpu(CpuExecutor::new(plan))),
            kernels::gpu::Choice::Wgpu(ctx) => Ok(Self::Gpu(Box::new(GpuExecutor::new(
                std::sync::Arc::clone(ctx),
                plan,
            )?))),
        }
    }

    /// The backend it runs on.
    pub fn backend(&self) -> BackendKind {
        match self {
            Self::Cpu(_) => BackendKind::Cpu,
            #[cfg(feature = "gpu")]
            Self::Gpu(_) => BackendKind::Wgpu,
        }
    }

    /// The plan it runs.
    pub fn plan(&self) -> &Plan {
        match self {
            Self::Cpu(e) => e.plan(),
            #[cfg(feature = "gpu")]
            Self::Gpu(e) => e.plan(),
        }
    }

    /// The plan, shared.
    pub fn shared_plan(&self) -> std::sync::Arc<Plan> {
        match self {
            Self::Cpu(e) => e.shared_plan(),
            #[cfg(feature = "gpu")]
            Self::Gpu(e) => e.shared_plan(),
        }
    }

    /// The CPU executor, when this is one (calibration and per-op observation need it).
    pub fn as_cpu(&self) -> Option<&CpuExecutor> {
        match self {
            Self::Cpu(e) => Some(e),
            #[cfg(feature = "gpu")]
            Self::Gpu(_) => None,
        }
    }

    /// The CPU executor, mutably, when this is one.
    pub fn as_cpu_mut(&mut self) -> Option<&mut CpuExecutor> {
        match self {
            Self::Cpu(e) => Some(e),
            #[cfg(feature = "gpu")]
            Self::Gpu(_) => None,
        }
    }

    /// Sets the input `name` (found by name on each call; see
    /// [`set_input_id`](Self::set_input_id) for inputs set on every run).
    pub fn set_input(&mut self, name: &str, data: &[f32]) -> Result<(), ExecError> {
        match self {
            Self::Cpu(e) => e.set_input(name, data),
            #[cfg(feature = "gpu")]
            Self::Gpu(e) => e.set_input(name, data),
        }
    }

    /// Sets input `id`, resolved once with [`Plan::find_input`].
    pub fn set_input_id(&mut self, id: InputId, data: &[f32]) -> Result<(), ExecError> {
        match self {
            Self::Cpu(e) => e.set_input_id(id, data),
            #[cfg(feature = "gpu")]
            Self::Gpu(e) => e.set_input_id(id, data),
        }
    }

    /// Runs the plan: on wgpu one submit and one readback of the outputs.
    pub fn run(&mut self) -> Result<(), RunError> {
        match self {
            Self::Cpu(e) => {
                e.run();
                Ok(())
            }
            #[cfg(feature = "gpu")]
            Self::Gpu(e) => Ok(e.run()?),
        }
    }

    /// An output of the last run.
    pub fn output(&self, name: &str) -> Option<&[f32]> {
        match self {
            Self::Cpu(e) => e.output(name),
            #[cfg(feature = "gpu")]
            Self::Gpu(e) => e.output(name),
        }
    }

    /// An output of the last run, by tensor (`None` for a tensor that is not an output).
    pub fn output_id(&self, id: TensorId) -> Option<&[f32]> {
        match self {
            Self::Cpu(e) => self
                .plan()
                .outputs
                .iter()
                .any(|(_, o)| *o == id)
                .then(|| e.tensor(id)),
            #[cfg(feature = "gpu")]
            Self::Gpu(e) => e.output_id(id),
        }
    }
}
