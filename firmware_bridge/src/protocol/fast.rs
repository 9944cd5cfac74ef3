//! Fast Sync Read / Fast Bulk Read replies: ONE status packet (ID 0xFE) carrying every
//! servo's block `error, id, data, crc`, where each inner CRC is the running CRC of the
//! whole packet up to that block's data, and the last block's CRC is the packet CRC. These
//! packets are never stuffed.

use super::packet::Packet;
use super::writer::PacketWriter;
use super::{BROADCAST_ID, EncodeError, HEADER, Instruction, StatusError, crc};

/// One servo's part of a fast reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FastBlock<'a> {
    /// The servo.
    pub id: u8,
    /// Its status error byte.
    pub error: StatusError,
    /// The bytes it returned.
    pub data: &'a [u8],
}

/// Why a fast reply could not be split into blocks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FastReplyError {
    /// The packet is not a status from the broadcast ID, which a fast reply is.
    #[error("not a fast reply (ID {id:#04x}, instruction {instruction:#04x})")]
    NotFastReply {
        /// The packet's ID.
        id: u8,
        /// The packet's instruction byte.
        instruction: u8,
    },
    /// A block is cut short.
    #[error("fast reply block for ID {id} is truncated")]
    Truncated {
        /// The block's servo (0 when even its ID byte is missing).
        id: u8,
    },
    /// A block is for a servo not asked for.
    #[error("fast reply names ID {id}, which was not asked for")]
    UnexpectedId {
        /// The block's servo.
        id: u8,
    },
    /// A block's CRC does not match: the blocks before it may be good, this one is not.
    #[error(
        "fast reply inner CRC for ID {id} is wrong (computed {computed:#06x}, received {received:#06x})"
    )]
    BadInnerCrc {
        /// The block's servo.
        id: u8,
        /// CRC of the packet so far.
        computed: u16,
        /// CRC carried by the block.
        received: u16,
    },
}

/// Walks the blocks of a fast reply. `data_len(id)` gives the data length asked of each ID
/// (fixed for Fast Sync Read, per entry for Fast Bulk Read); `None` marks an ID not asked for.
pub fn fast_blocks<'a, F>(
    packet: &Packet<'a>,
    mut data_len: F,
) -> Result<impl Iterator<Item = Result<FastBlock<'a>, FastReplyError>> + 'a, FastReplyError>
where
    F: FnMut(u8) -> Option<u16> + 'a,
{
    if packet.id != BROADCAST_ID || !packet.is_status() {
        return Err(FastReplyError::NotFastReply {
            id: packet.id,
            instruction: packet.instruction,
        });
    }
    let [lo, hi] = packet.wire_len.to_le_bytes();
    let head = [
        HEADER[0],
        HEADER[1],
        HEADER[2],
        HEADER[3],
        BROADCAST_ID,
        lo,
        hi,
        Instruction::Status.code(),
    ];
    let mut running = crc::crc16(&head);
    let mut rest = packet.raw_params;
    let mut failed = false;
    Ok(core::iter::from_fn(move || {
        if failed || rest.is_empty() {
            return None;
        }
        let result = (|| {
            let (&error, after) = rest
                .split_first()
                .ok_or(FastReplyError::Truncated { id: 0 })?;
            let (&id, after) = after
                .split_first()
                .ok_or(FastReplyError::Truncated { id: 0 })?;
            let len = data_len(id).ok_or(FastReplyError::UnexpectedId { id })? as usize;
            let (data, after) = after
                .split_at_checked(len)
                .ok_or(FastReplyError::Truncated { id })?;
            let block_bytes = &rest[..2 + len];
            running = crc::update(running, block_bytes);
            if after.is_empty() {
                // Last block: its CRC is the packet CRC, already checked by the parser.
                rest = after;
            } else {
                let (crc_bytes, tail) = after
                    .split_at_checked(2)
                    .ok_or(FastReplyError::Truncated { id })?;
                let received = u16::from_le_bytes([crc_bytes[0], crc_bytes[1]]);
                if received != running {
                    return Err(FastReplyError::BadInnerCrc {
                        id,
                        computed: running,
                        received,
                    });
                }
                running = crc::update(running, crc_bytes);
                rest = tail;
            }
            Ok(FastBlock {
                id,
                error: StatusError(error),
                data,
            })
        })();
        failed = result.is_err();
        Some(result)
    }))
}

/// Encodes a fast reply from its blocks (in the order the IDs were asked for).
pub fn encode_fast_reply<'e, I>(out: &mut [u8], blocks: I) -> Result<usize, EncodeError>
where
    I: IntoIterator<Item = FastBlock<'e>>,
    I::IntoIter: Clone,
{
    let blocks = blocks.into_iter();
    let count = blocks.clone().count();
    if count == 0 {
        return Err(EncodeError::NoEntries);
    }
    // Every block but the last carries its own CRC; the last one's is the packet CRC.
    let params = blocks.clone().map(|b| 4 + b.data.len()).sum::<usize>() - 2;
    let mut w = PacketWriter::fast_status(out, params);
    for (i, block) in blocks.enumerate() {
        w.push(block.error.0);
        w.push(block.id);
        w.extend(block.data);
        if i + 1 < count {
            let crc = w.crc_so_far();
            w.u16(crc);
        }
    }
    w.finish()
}
