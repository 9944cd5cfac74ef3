//! midmoe's run time: the system [`launch`]er (arms brought up per bus spec, Ctrl-C, the
//! report) over the threads of [`system`] (cameras, experts, policy, the fixed-rate control
//! loop, one bus thread per arm, joined by the lock-free triple buffers of [`sync`]), with
//! [`chunk`] execution, the [`safety`] layer, camera sources ([`observe`]), [`telemetry`],
//! the injected [`clock`], absolute-deadline rate limiting ([`ticker`]), real-time thread
//! settings ([`rt`]) and the bus layer alone at a fixed rate ([`bus_cycle`]).

pub mod alloc_count;
pub mod bus_cycle;
pub mod chunk;
pub mod clock;
pub mod jitter;
pub mod latency;
pub mod launch;
pub mod observe;
pub mod rt;
pub mod safety;
/// The lock-free handoffs (the `midmoe-sync` crate, model-checked with loom on its own).
pub use midmoe_sync as sync;
pub mod system;
pub mod telemetry;
pub mod ticker;
