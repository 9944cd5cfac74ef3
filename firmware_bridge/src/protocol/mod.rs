//! Dynamixel Protocol 2.0 codec: `no_std`, no allocation, never panics on any input.
//!
//! Packet: `FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAMS… | CRC_L CRC_H`, LEN = parameter
//! bytes + 3. From the instruction byte through the parameters every `FF FF FD` is stuffed
//! to `FF FF FD FD` (LEN counts the inserted bytes, the CRC covers the stuffed bytes).
//!
//! - [`Command`] encodes and decodes every instruction; [`Status`] the status packet;
//!   [`fast`] the single-packet Fast Sync/Bulk Read reply.
//! - [`Parser`] turns a byte stream split anywhere into [`Packet`]s; [`decode`] does one
//!   whole buffer.

pub mod command;
pub mod crc;
pub mod fast;
pub mod instruction;
pub mod packet;
pub mod parser;
pub mod stuffing;
pub mod writer;

pub use command::{
    BackupOperation, BulkReadEntry, BulkReadList, BulkWriteEntry, BulkWriteList, Command,
    FactoryResetMode, SyncWriteData, encode_bulk_read, encode_bulk_write, encode_sync_write,
};
pub use fast::{FastBlock, FastReplyError, encode_fast_reply, fast_blocks};
pub use instruction::{HardwareErrorStatus, Instruction, StatusError, StatusErrorKind};
pub use packet::{Packet, Status, le_value};
pub use parser::{Parser, decode};
pub use writer::PacketWriter;

/// The four bytes that start every packet.
pub const HEADER: [u8; 4] = [0xFF, 0xFF, 0xFD, 0x00];
/// The broadcast ID.
pub const BROADCAST_ID: u8 = 0xFE;
/// The largest servo ID.
pub const MAX_ID: u8 = 252;
/// Bits on the wire per byte (start + 8 data + stop).
pub const BITS_PER_BYTE: u64 = 10;

/// Whether `id` may appear in a packet's ID field (a servo ID or broadcast).
pub const fn is_valid_id(id: u8) -> bool {
    id <= MAX_ID || id == BROADCAST_ID
}

/// Time `bytes` take on a bus at `baud`, in nanoseconds (10 bits per byte).
pub const fn wire_time_ns(bytes: usize, baud: u32) -> u64 {
    if baud == 0 {
        return u64::MAX;
    }
    (bytes as u64 * BITS_PER_BYTE * 1_000_000_000).div_ceil(baud as u64)
}

/// Why bytes received could not become a packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ParseError {
    /// The packet CRC does not match its bytes.
    #[error("bad CRC (computed {computed:#06x}, received {received:#06x})")]
    BadCrc {
        /// CRC of the bytes received.
        computed: u16,
        /// CRC the packet carried.
        received: u16,
    },
    /// LEN below 3 (instruction or error byte plus CRC).
    #[error("bad LEN field {0} (a packet needs at least 3)")]
    BadLength(u16),
    /// The packet would not fit the parser's buffer.
    #[error("LEN {len} exceeds the parser's {capacity}-byte buffer")]
    TooLong {
        /// The LEN field.
        len: u16,
        /// Bytes the buffer holds.
        capacity: usize,
    },
    /// The header's ID is neither 0..=252 nor broadcast (0xFE).
    #[error("bad ID {0:#04x} in a packet header")]
    BadId(u8),
    /// The bytes end before the packet does.
    #[error("truncated packet: {have} bytes received of {expected:?}")]
    Truncated {
        /// Bytes received.
        have: usize,
        /// Bytes the packet needs (`None` before its LEN arrived).
        expected: Option<usize>,
    },
    /// The bytes do not start with `FF FF FD 00`.
    #[error("bytes do not start with the packet header FF FF FD 00")]
    NoHeader,
    /// The parameters, unstuffed, do not fit the output buffer.
    #[error("unstuffed parameters do not fit the buffer")]
    Unstuffing,
}

/// Why a packet's parameters do not make a valid instruction or status.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// An instruction byte Protocol 2.0 does not have.
    #[error("unknown instruction {0:#04x}")]
    UnknownInstruction(u8),
    /// The parameters have the wrong length for the instruction.
    #[error("{instruction:?} cannot have {len} parameter bytes")]
    ParamLength {
        /// The instruction.
        instruction: Instruction,
        /// Parameter bytes given.
        len: usize,
    },
    /// A status packet where an instruction was expected.
    #[error("a status packet is not an instruction")]
    NotAnInstruction,
    /// An instruction packet (this instruction byte) where a status was expected.
    #[error("instruction {0:#04x} is not a status packet")]
    NotAStatus(u8),
    /// A status packet with no error byte.
    #[error("status packet without its error byte")]
    MissingErrorByte,
}

/// Why a packet could not be encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// The output buffer cannot hold the packet.
    #[error("output buffer too small")]
    BufferTooSmall,
    /// The packet exceeds what LEN (u16) can express.
    #[error("packet longer than LEN can express")]
    TooLong,
    /// An ID outside 0..=252 (and not broadcast where broadcast is allowed).
    #[error("invalid ID {0}")]
    InvalidId(u8),
    /// An entry's length is wrong: Sync Write data not the common length, or a Bulk entry
    /// of 0 (or more than 65535) bytes.
    #[error("data for ID {id} does not have the entry's length")]
    EntryLength {
        /// The entry's servo.
        id: u8,
    },
    /// A group instruction with no entries.
    #[error("no entries to send")]
    NoEntries,
    /// A fast reply's declared length does not match its blocks.
    #[error("fast reply length does not match its blocks")]
    LengthMismatch,
}

#[cfg(test)]
mod golden;
