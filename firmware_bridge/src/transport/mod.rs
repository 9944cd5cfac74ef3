//! Byte transports that carry Dynamixel packets: a serial tty (U2D2-style USB adapter), a
//! SocketCAN bridge board and an in-memory pipe. The driver and the simulator see only
//! [`Transport`].

use std::time::Duration;

pub mod memory;
pub mod serial;
#[cfg(feature = "socketcan")]
pub mod socketcan;

/// A half-duplex byte link to one Dynamixel bus.
///
/// Implementations never invent bytes: a read that times out returns `Ok(0)`, and a link that
/// is gone returns [`TransportError::Closed`] rather than an empty read forever.
pub trait Transport: Send {
    /// Writes every byte of `bytes` (one whole instruction packet) to the bus.
    fn write_all(&mut self, bytes: &[u8]) -> Result<(), TransportError>;

    /// Reads whatever bytes arrive into `buf`, waiting at most `timeout` for the first one.
    /// Returns `Ok(0)` when nothing arrived in time.
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError>;

    /// Discards bytes already received but not yet read (stale replies of a failed
    /// transaction), so the next transaction starts clean.
    fn clear_input(&mut self) -> Result<(), TransportError>;

    /// The bus baud rate in bits per second; the driver derives its timeouts from it.
    fn baud(&self) -> u32;
}

impl<T: Transport + ?Sized> Transport for Box<T> {
    fn write_all(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        (**self).write_all(bytes)
    }
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError> {
        (**self).read(buf, timeout)
    }
    fn clear_input(&mut self) -> Result<(), TransportError> {
        (**self).clear_input()
    }
    fn baud(&self) -> u32 {
        (**self).baud()
    }
}

/// Why a transport failed.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// The device path does not exist or cannot be opened.
    #[error("cannot open {path}")]
    Open {
        /// The device path.
        path: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The device cannot be configured (raw mode, baud rate, latency).
    #[error("cannot configure {path}: {what}")]
    Configure {
        /// The device path.
        path: String,
        /// The setting that failed.
        what: &'static str,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The requested baud rate cannot be set on this link.
    #[error("baud rate {baud} is not supported by {path}")]
    UnsupportedBaud {
        /// The device path.
        path: String,
        /// The rate asked for, bits per second.
        baud: u32,
    },
    /// The link went away (adapter unplugged, pty closed, peer dropped).
    #[error("the link is closed")]
    Closed,
    /// A write made no progress for too long (the peer stopped reading, the adapter stalled);
    /// `unsent` of the packet's `total` bytes never left.
    #[error("write timed out with {unsent} of {total} bytes unsent")]
    WriteTimeout {
        /// Bytes never written.
        unsent: usize,
        /// Bytes of the packet.
        total: usize,
    },
    /// Any other I/O failure while reading or writing.
    #[error("I/O error on the link")]
    Io(#[from] std::io::Error),
    /// The CAN bridge framing rejected a frame.
    #[error("the CAN bridge framing rejected a frame")]
    Can(#[from] crate::can::CanFramingError),
}
