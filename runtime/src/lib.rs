//! midmoe's run time. Today: the injected [`clock`], absolute-deadline rate limiting
//! ([`ticker`]), fixed-capacity latency statistics ([`latency`]) and the [`bus_cycle`] loop
//! that drives a servo bus at a fixed rate. The expert/policy/control threads, triple buffers,
//! chunk execution and safety layer build on these (see the README's roadmap).

pub mod alloc_count;
pub mod bus_cycle;
pub mod chunk;
pub mod clock;
pub mod jitter;
pub mod latency;
pub mod observe;
pub mod rt;
pub mod safety;
/// The lock-free handoffs (the `midmoe-sync` crate, model-checked with loom on its own).
pub use midmoe_sync as sync;
pub mod success;
pub mod system;
pub mod telemetry;
pub mod ticker;
