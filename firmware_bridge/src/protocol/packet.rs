//! A received packet, checked and unstuffed, and the status packet's view of it.

use super::command::Command;
use super::writer::PacketWriter;
use super::{DecodeError, EncodeError, Instruction, StatusError};

/// One packet as received: CRC checked, parameters unstuffed. Borrowed from the parser's
/// buffer (or the caller's scratch buffer); valid until the parser is used again.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Packet<'a> {
    /// Servo ID (0xFE for broadcast instructions and Fast Sync/Bulk Read replies).
    pub id: u8,
    /// The instruction byte (0x55 for a status packet).
    pub instruction: u8,
    /// Parameters after unstuffing (a status packet's error byte first).
    pub params: &'a [u8],
    /// Parameters exactly as on the wire; Fast Sync/Bulk Read replies are never stuffed,
    /// so they are read from here.
    pub raw_params: &'a [u8],
    /// The LEN field as received.
    pub wire_len: u16,
}

impl<'a> Packet<'a> {
    /// Bytes this packet occupied on the wire.
    pub const fn wire_bytes(&self) -> usize {
        self.wire_len as usize + 7
    }

    /// Whether this is a status packet.
    pub const fn is_status(&self) -> bool {
        self.instruction == Instruction::Status.code()
    }

    /// The typed instruction (fails for status packets and unknown codes).
    pub fn command(&self) -> Result<Command<'a>, DecodeError> {
        Command::decode(self.instruction, self.params)
    }

    /// The status view (fails for instruction packets).
    pub fn status(&self) -> Result<Status<'a>, DecodeError> {
        if !self.is_status() {
            return Err(DecodeError::NotAStatus(self.instruction));
        }
        let (&error, data) = self
            .params
            .split_first()
            .ok_or(DecodeError::MissingErrorByte)?;
        Ok(Status {
            id: self.id,
            error: StatusError(error),
            data,
        })
    }
}

/// A status packet: who answered, its error byte and the data it returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Status<'a> {
    /// The servo that answered.
    pub id: u8,
    /// Its error byte (error number and alert bit).
    pub error: StatusError,
    /// The data returned (a Read's bytes, a Ping's model and firmware).
    pub data: &'a [u8],
}

impl Status<'_> {
    /// Encodes this status packet; returns its length.
    pub fn encode(&self, out: &mut [u8]) -> Result<usize, EncodeError> {
        let mut w = PacketWriter::status(out, self.id, self.error);
        w.extend(self.data);
        w.finish()
    }

    /// Data as a little-endian unsigned value of 1, 2 or 4 bytes.
    pub fn value_u32(&self) -> Option<u32> {
        le_value(self.data)
    }

    /// Ping reply fields: model number and firmware version.
    pub fn ping_reply(&self) -> Option<(u16, u8)> {
        match self.data {
            [lo, hi, fw] => Some((u16::from_le_bytes([*lo, *hi]), *fw)),
            _ => None,
        }
    }
}

/// A little-endian unsigned value of 1, 2 or 4 bytes.
pub fn le_value(bytes: &[u8]) -> Option<u32> {
    match *bytes {
        [a] => Some(a as u32),
        [a, b] => Some(u16::from_le_bytes([a, b]) as u32),
        [a, b, c, d] => Some(u32::from_le_bytes([a, b, c, d])),
        _ => None,
    }
}
