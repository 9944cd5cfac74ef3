#![doc = include_str!("../README.md")]
#![cfg_attr(not(any(feature = "std", test)), no_std)]
#![warn(missing_docs)]

pub mod can;
pub mod control_table;
pub mod protocol;

#[cfg(feature = "std")]
pub mod arm;
#[cfg(feature = "std")]
pub mod driver;
#[cfg(feature = "std")]
pub mod sim;
#[cfg(feature = "std")]
pub mod transport;
