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
