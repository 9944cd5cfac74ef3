//! Typed instruction packets: what each instruction's parameters mean, encoded and decoded.
//!
//! List-shaped parameters (Sync Write data, Bulk Read/Write entries) stay borrowed raw bytes,
//! validated once when built or decoded, and are read through iterators — no allocation.

use super::writer::PacketWriter;
use super::{DecodeError, EncodeError, Instruction};

/// Factory Reset's option byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FactoryResetMode {
    /// 0xFF: every value, ID and baud included.
    All,
    /// 0x01: all but the ID.
    ExceptId,
    /// 0x02: all but the ID and the baud rate.
    ExceptIdAndBaud,
}

impl FactoryResetMode {
    /// The option byte on the wire.
    pub const fn code(self) -> u8 {
        match self {
            Self::All => 0xFF,
            Self::ExceptId => 0x01,
            Self::ExceptIdAndBaud => 0x02,
        }
    }
    /// The mode of an option byte, if it is one.
    pub const fn from_code(code: u8) -> Option<Self> {
        match code {
            0xFF => Some(Self::All),
            0x01 => Some(Self::ExceptId),
            0x02 => Some(Self::ExceptIdAndBaud),
            _ => None,
        }
    }
}

/// Control Table Backup's operation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BackupOperation {
    /// 0x01: store the control table in the backup area.
    Store,
    /// 0x02: restore it from the backup area.
    Restore,
}

/// The fixed "CTRL" tail of Control Table Backup.
pub const BACKUP_MAGIC: [u8; 4] = [0x43, 0x54, 0x52, 0x4C];
/// Clear's fixed tail after the option byte.
pub const CLEAR_MAGIC: [u8; 4] = [0x44, 0x58, 0x4C, 0x22];
/// Clear option 0x01: reset the multi-turn revolution count.
pub const CLEAR_MULTI_TURN: u8 = 0x01;

/// Sync Write's data: `length` bytes for each listed ID.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SyncWriteData<'a> {
    length: u16,
    raw: &'a [u8],
}

impl<'a> SyncWriteData<'a> {
    /// `raw` is `[id, data × length]` repeated.
    pub fn new(length: u16, raw: &'a [u8]) -> Result<Self, DecodeError> {
        let stride = 1 + length as usize;
        if length == 0 || !raw.len().is_multiple_of(stride) {
            return Err(DecodeError::ParamLength {
                instruction: Instruction::SyncWrite,
                len: raw.len() + 4,
            });
        }
        Ok(Self { length, raw })
    }
    /// The parameter bytes, `[id, data × length]` repeated.
    pub fn raw(&self) -> &'a [u8] {
        self.raw
    }
    /// `(id, data)` for each servo, in the order listed.
    pub fn iter(&self) -> impl Iterator<Item = (u8, &'a [u8])> + 'a {
        self.raw
            .chunks_exact(1 + self.length as usize)
            .filter_map(|c| c.split_first().map(|(id, d)| (*id, d)))
    }
}

/// One `(id, address, length)` entry of Bulk Read / Fast Bulk Read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct BulkReadEntry {
    /// The servo read.
    pub id: u8,
    /// First control-table address.
    pub address: u16,
    /// Bytes to read.
    pub length: u16,
}

/// Bulk Read's entry list, 5 bytes each.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BulkReadList<'a> {
    raw: &'a [u8],
}

impl<'a> BulkReadList<'a> {
    /// Checks `raw` (a whole number of 5-byte entries, at least one);
    /// [`DecodeError::ParamLength`] otherwise.
    pub fn new(raw: &'a [u8]) -> Result<Self, DecodeError> {
        if raw.is_empty() || !raw.len().is_multiple_of(5) {
            return Err(DecodeError::ParamLength {
                instruction: Instruction::BulkRead,
                len: raw.len(),
            });
        }
        Ok(Self { raw })
    }
    /// The parameter bytes, 5 per entry.
    pub fn raw(&self) -> &'a [u8] {
        self.raw
    }
    /// The entries, in the order listed.
    pub fn iter(&self) -> impl Iterator<Item = BulkReadEntry> + 'a {
        self.raw.chunks_exact(5).map(|c| BulkReadEntry {
            id: c[0],
            address: u16::from_le_bytes([c[1], c[2]]),
            length: u16::from_le_bytes([c[3], c[4]]),
        })
    }
}

/// One entry of Bulk Write.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct BulkWriteEntry<'a> {
    /// The servo written.
    pub id: u8,
    /// First control-table address.
    pub address: u16,
    /// The bytes written there.
    pub data: &'a [u8],
}

/// Bulk Write's entry list: `[id, address, length, data × length]` repeated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BulkWriteList<'a> {
    raw: &'a [u8],
}

impl<'a> BulkWriteList<'a> {
    /// Checks `raw` (whole entries with a non-zero length, at least one);
    /// [`DecodeError::ParamLength`] otherwise.
    pub fn new(raw: &'a [u8]) -> Result<Self, DecodeError> {
        let bad = DecodeError::ParamLength {
            instruction: Instruction::BulkWrite,
            len: raw.len(),
        };
        if raw.is_empty() {
            return Err(bad);
        }
        let mut rest = raw;
        while !rest.is_empty() {
            rest = match bulk_write_entry(rest) {
                Some((_, tail)) => tail,
                None => return Err(bad),
            };
        }
        Ok(Self { raw })
    }
    /// The parameter bytes.
    pub fn raw(&self) -> &'a [u8] {
        self.raw
    }
    /// The entries, in the order listed.
    pub fn iter(&self) -> impl Iterator<Item = BulkWriteEntry<'a>> + 'a {
        let mut rest = self.raw;
        core::iter::from_fn(move || {
            let (entry, tail) = bulk_write_entry(rest)?;
            rest = tail;
            Some(entry)
        })
    }
}

fn bulk_write_entry(raw: &[u8]) -> Option<(BulkWriteEntry<'_>, &[u8])> {
    let (head, rest) = raw.split_at_checked(5)?;
    let length = u16::from_le_bytes([head[3], head[4]]) as usize;
    if length == 0 {
        return None;
    }
    let (data, tail) = rest.split_at_checked(length)?;
    let entry = BulkWriteEntry {
        id: head[0],
        address: u16::from_le_bytes([head[1], head[2]]),
        data,
    };
    Some((entry, tail))
}

/// An instruction with its parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command<'a> {
    /// Is a servo there? It answers with its model number and firmware version.
    Ping,
    /// Read `length` bytes from `address`.
    Read {
        /// First control-table address.
        address: u16,
        /// Bytes to read.
        length: u16,
    },
    /// Write `data` at `address`, now.
    Write {
        /// First control-table address.
        address: u16,
        /// The bytes to write.
        data: &'a [u8],
    },
    /// Write `data` at `address` when an [`Action`](Self::Action) arrives.
    RegWrite {
        /// First control-table address.
        address: u16,
        /// The bytes to write.
        data: &'a [u8],
    },
    /// Carry out the registered writes.
    Action,
    /// Reset the control table to the factory values.
    FactoryReset(FactoryResetMode),
    /// Restart the servo.
    Reboot,
    /// Clear with its option byte (0x01 = multi-turn); the fixed tail is implied.
    Clear {
        /// The option byte.
        option: u8,
    },
    /// Store or restore the control table backup.
    ControlTableBackup(BackupOperation),
    /// Read the same `length` bytes at `address` from each of `ids`, one status packet each.
    SyncRead {
        /// First control-table address.
        address: u16,
        /// Bytes to read from each servo.
        length: u16,
        /// The servos, in the order they answer.
        ids: &'a [u8],
    },
    /// As [`SyncRead`](Self::SyncRead), but all servos answer in one packet (see
    /// [`fast`](super::fast)).
    FastSyncRead {
        /// First control-table address.
        address: u16,
        /// Bytes to read from each servo.
        length: u16,
        /// The servos, in the order their blocks come.
        ids: &'a [u8],
    },
    /// Write the same register range on several servos, each its own data; no reply.
    SyncWrite {
        /// First control-table address.
        address: u16,
        /// Each servo's bytes.
        data: SyncWriteData<'a>,
    },
    /// Read each entry's own range from its servo, one status packet each.
    BulkRead(BulkReadList<'a>),
    /// As [`BulkRead`](Self::BulkRead), but all servos answer in one packet.
    FastBulkRead(BulkReadList<'a>),
    /// Write each entry's own range on its servo; no reply.
    BulkWrite(BulkWriteList<'a>),
}

impl<'a> Command<'a> {
    /// The instruction byte this command is sent with.
    pub const fn instruction(&self) -> Instruction {
        match self {
            Self::Ping => Instruction::Ping,
            Self::Read { .. } => Instruction::Read,
            Self::Write { .. } => Instruction::Write,
            Self::RegWrite { .. } => Instruction::RegWrite,
            Self::Action => Instruction::Action,
            Self::FactoryReset(_) => Instruction::FactoryReset,
            Self::Reboot => Instruction::Reboot,
            Self::Clear { .. } => Instruction::Clear,
            Self::ControlTableBackup(_) => Instruction::ControlTableBackup,
            Self::SyncRead { .. } => Instruction::SyncRead,
            Self::FastSyncRead { .. } => Instruction::FastSyncRead,
            Self::SyncWrite { .. } => Instruction::SyncWrite,
            Self::BulkRead(_) => Instruction::BulkRead,
            Self::FastBulkRead(_) => Instruction::FastBulkRead,
            Self::BulkWrite(_) => Instruction::BulkWrite,
        }
    }

    /// Whether servos answer this instruction when it is broadcast (0xFE).
    pub const fn answered_when_broadcast(&self) -> bool {
        matches!(
            self,
            Self::Ping
                | Self::SyncRead { .. }
                | Self::FastSyncRead { .. }
                | Self::BulkRead(_)
                | Self::FastBulkRead(_)
        )
    }

    /// Encodes the packet to `id` into `out`; returns its length.
    pub fn encode(&self, id: u8, out: &mut [u8]) -> Result<usize, EncodeError> {
        let mut w = PacketWriter::instruction(out, id, self.instruction());
        match *self {
            Self::Ping | Self::Action | Self::Reboot => {}
            Self::Read { address, length } => {
                w.u16(address);
                w.u16(length);
            }
            Self::Write { address, data } | Self::RegWrite { address, data } => {
                w.u16(address);
                w.extend(data);
            }
            Self::FactoryReset(mode) => w.push(mode.code()),
            Self::Clear { option } => {
                w.push(option);
                w.extend(&CLEAR_MAGIC);
            }
            Self::ControlTableBackup(op) => {
                w.push(match op {
                    BackupOperation::Store => 0x01,
                    BackupOperation::Restore => 0x02,
                });
                w.extend(&BACKUP_MAGIC);
            }
            Self::SyncRead {
                address,
                length,
                ids,
            }
            | Self::FastSyncRead {
                address,
                length,
                ids,
            } => {
                w.u16(address);
                w.u16(length);
                w.extend(ids);
            }
            Self::SyncWrite { address, data } => {
                w.u16(address);
                w.u16(data.length);
                w.extend(data.raw);
            }
            Self::BulkRead(list) | Self::FastBulkRead(list) => w.extend(list.raw),
            Self::BulkWrite(list) => w.extend(list.raw),
        }
        w.finish()
    }

    /// Decodes an instruction's unstuffed parameters.
    pub fn decode(instruction: u8, params: &'a [u8]) -> Result<Self, DecodeError> {
        let instruction = Instruction::from_code(instruction)
            .ok_or(DecodeError::UnknownInstruction(instruction))?;
        let bad = DecodeError::ParamLength {
            instruction,
            len: params.len(),
        };
        let u16_at = |i: usize| -> Result<u16, DecodeError> {
            match params.get(i..i + 2) {
                Some(b) => Ok(u16::from_le_bytes([b[0], b[1]])),
                None => Err(bad),
            }
        };
        let exact = |n: usize| if params.len() == n { Ok(()) } else { Err(bad) };
        Ok(match instruction {
            Instruction::Ping => exact(0).map(|_| Self::Ping)?,
            Instruction::Action => exact(0).map(|_| Self::Action)?,
            Instruction::Reboot => exact(0).map(|_| Self::Reboot)?,
            Instruction::Read => {
                exact(4)?;
                Self::Read {
                    address: u16_at(0)?,
                    length: u16_at(2)?,
                }
            }
            Instruction::Write | Instruction::RegWrite => {
                let address = u16_at(0)?;
                let data = params.get(2..).filter(|d| !d.is_empty()).ok_or(bad)?;
                if instruction == Instruction::Write {
                    Self::Write { address, data }
                } else {
                    Self::RegWrite { address, data }
                }
            }
            Instruction::FactoryReset => match params {
                [code] => Self::FactoryReset(FactoryResetMode::from_code(*code).ok_or(bad)?),
                _ => return Err(bad),
            },
            Instruction::Clear => match params {
                [option, tail @ ..] if tail == CLEAR_MAGIC => Self::Clear { option: *option },
                _ => return Err(bad),
            },
            Instruction::ControlTableBackup => match params {
                [0x01, tail @ ..] if tail == BACKUP_MAGIC => {
                    Self::ControlTableBackup(BackupOperation::Store)
                }
                [0x02, tail @ ..] if tail == BACKUP_MAGIC => {
                    Self::ControlTableBackup(BackupOperation::Restore)
                }
                _ => return Err(bad),
            },
            Instruction::SyncRead | Instruction::FastSyncRead => {
                let address = u16_at(0)?;
                let length = u16_at(2)?;
                let ids = params.get(4..).filter(|d| !d.is_empty()).ok_or(bad)?;
                if length == 0 {
                    return Err(bad);
                }
                if instruction == Instruction::SyncRead {
                    Self::SyncRead {
                        address,
                        length,
                        ids,
                    }
                } else {
                    Self::FastSyncRead {
                        address,
                        length,
                        ids,
                    }
                }
            }
            Instruction::SyncWrite => {
                let address = u16_at(0)?;
                let length = u16_at(2)?;
                let raw = params.get(4..).filter(|d| !d.is_empty()).ok_or(bad)?;
                Self::SyncWrite {
                    address,
                    data: SyncWriteData::new(length, raw).map_err(|_| bad)?,
                }
            }
            Instruction::BulkRead => Self::BulkRead(BulkReadList::new(params).map_err(|_| bad)?),
            Instruction::FastBulkRead => {
                Self::FastBulkRead(BulkReadList::new(params).map_err(|_| bad)?)
            }
            Instruction::BulkWrite => Self::BulkWrite(BulkWriteList::new(params).map_err(|_| bad)?),
            Instruction::Status => return Err(DecodeError::NotAnInstruction),
        })
    }
}

/// Encodes Sync Write from `(id, data)` pairs; every `data` must be `length` bytes.
pub fn encode_sync_write<'e>(
    out: &mut [u8],
    address: u16,
    length: u16,
    entries: impl IntoIterator<Item = (u8, &'e [u8])>,
) -> Result<usize, EncodeError> {
    let mut w = PacketWriter::instruction(out, super::BROADCAST_ID, Instruction::SyncWrite);
    w.u16(address);
    w.u16(length);
    let mut any = false;
    for (id, data) in entries {
        if data.len() != length as usize {
            w.fail(EncodeError::EntryLength { id });
        }
        if id > super::MAX_ID {
            w.fail(EncodeError::InvalidId(id));
        }
        w.push(id);
        w.extend(data);
        any = true;
    }
    if !any {
        w.fail(EncodeError::NoEntries);
    }
    w.finish()
}

/// Encodes Bulk Read (or Fast Bulk Read when `fast`) from its entries.
pub fn encode_bulk_read(
    out: &mut [u8],
    fast: bool,
    entries: impl IntoIterator<Item = BulkReadEntry>,
) -> Result<usize, EncodeError> {
    let inst = if fast {
        Instruction::FastBulkRead
    } else {
        Instruction::BulkRead
    };
    let mut w = PacketWriter::instruction(out, super::BROADCAST_ID, inst);
    let mut any = false;
    for e in entries {
        if e.id > super::MAX_ID {
            w.fail(EncodeError::InvalidId(e.id));
        }
        if e.length == 0 {
            w.fail(EncodeError::EntryLength { id: e.id });
        }
        w.push(e.id);
        w.u16(e.address);
        w.u16(e.length);
        any = true;
    }
    if !any {
        w.fail(EncodeError::NoEntries);
    }
    w.finish()
}

/// Encodes Bulk Write from its entries.
pub fn encode_bulk_write<'e>(
    out: &mut [u8],
    entries: impl IntoIterator<Item = BulkWriteEntry<'e>>,
) -> Result<usize, EncodeError> {
    let mut w = PacketWriter::instruction(out, super::BROADCAST_ID, Instruction::BulkWrite);
    let mut any = false;
    for e in entries {
        if e.id > super::MAX_ID {
            w.fail(EncodeError::InvalidId(e.id));
        }
        match u16::try_from(e.data.len()) {
            Ok(0) | Err(_) => w.fail(EncodeError::EntryLength { id: e.id }),
            Ok(len) => {
                w.push(e.id);
                w.u16(e.address);
                w.u16(len);
                w.extend(e.data);
            }
        }
        any = true;
    }
    if !any {
        w.fail(EncodeError::NoEntries);
    }
    w.finish()
}
