#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

#[cfg(feature = "gpu")]
pub mod bench;
pub mod calibration;
pub mod checkpoint;
pub mod config;
pub mod ddim;
pub mod exec;
pub mod exec_cpu;
#[cfg(feature = "gpu")]
pub mod exec_gpu;
pub mod expert;
pub mod frame;
pub mod geometry;
pub mod inspect;
pub mod metrics;
pub mod modules;
pub mod normalization;
pub mod npy;
pub mod plan;
pub mod policy;
pub mod quant;
pub mod representation;
pub mod resnet;
pub mod transformer;
pub mod tuning;
pub mod weights;

/// An error and every `source()` under it, on one line (`a: b: c`): for messages that
/// carry a whole chain as text.
pub fn with_sources(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        text.push_str(": ");
        text.push_str(&c.to_string());
        cause = c.source();
    }
    text
}
