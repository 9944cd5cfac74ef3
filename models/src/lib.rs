//! midmoe's models: [`config`]s, execution [`plan`]s (ops over tensor ids, arena offsets
//! from lifetimes) and the CPU executor that runs them ([`exec_cpu`]), [`ddim`] (numerically
//! equal to diffusers' `DDIMScheduler`) and [`npy`] I/O. The ResNet experts and the Mid-Level
//! MoE policy build on these; the architecture contract is `models/ARCHITECTURE.md`.

pub mod calibration;
pub mod config;
pub mod ddim;
pub mod exec;
pub mod exec_cpu;
#[cfg(feature = "gpu")]
pub mod exec_gpu;
pub mod expert;
pub mod geometry;
pub mod metrics;
pub mod npy;
pub mod plan;
pub mod policy;
pub mod quant;
pub mod representation;
pub mod resnet;
pub mod transformer;
pub mod weights;
