//! Dynamixel Protocol 2.0 for midmoe.
//!
//! The core — [`protocol`] (codec and streaming parser), [`control_table`] and [`can`] (our
//! Dynamixel-over-CAN-FD framing and the bridge board's side of it) — is `no_std`, allocation
//! free and panic free on any input, so it can run on a microcontroller. With the `std`
//! feature (default) the host side is built: [`transport`]s (serial tty, SocketCAN,
//! in-memory), the host [`driver`], the simulated servo bus ([`sim`]) and the [`arm`]
//! description.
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
