#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

pub mod bus_cycle;
pub mod chunk;
pub mod clock;
pub mod jitter;
pub mod latency;
pub mod launch;
pub mod lockstep;
pub mod observe;
pub mod rt;
pub mod safety;
pub mod session;
/// The lock-free handoffs (the `midmoe-sync` crate, model-checked with loom on its own).
pub use midmoe_sync as sync;
pub mod success;
pub mod system;
pub mod telemetry;
pub mod ticker;
