//! Instruction codes, the status packet's error byte and the Hardware Error Status register.

/// Every Protocol 2.0 instruction byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Instruction {
    /// Is a servo there (model number, firmware version).
    Ping = 0x01,
    /// Read a register range.
    Read = 0x02,
    /// Write a register range now.
    Write = 0x03,
    /// Write a register range, held until Action.
    RegWrite = 0x04,
    /// Carry out the held writes.
    Action = 0x05,
    /// Reset the control table to factory values.
    FactoryReset = 0x06,
    /// Restart the servo.
    Reboot = 0x08,
    /// Clear a state, e.g. the multi-turn count.
    Clear = 0x10,
    /// Store or restore the control table backup.
    ControlTableBackup = 0x20,
    /// A servo's reply.
    Status = 0x55,
    /// Read one range from several servos, one reply each.
    SyncRead = 0x82,
    /// Write one range on several servos.
    SyncWrite = 0x83,
    /// Read one range from several servos, one reply for all.
    FastSyncRead = 0x8A,
    /// Read per-servo ranges, one reply each.
    BulkRead = 0x92,
    /// Write per-servo ranges.
    BulkWrite = 0x93,
    /// Read per-servo ranges, one reply for all.
    FastBulkRead = 0x9A,
}

impl Instruction {
    /// All instructions, in code order.
    pub const ALL: [Instruction; 16] = [
        Self::Ping,
        Self::Read,
        Self::Write,
        Self::RegWrite,
        Self::Action,
        Self::FactoryReset,
        Self::Reboot,
        Self::Clear,
        Self::ControlTableBackup,
        Self::Status,
        Self::SyncRead,
        Self::SyncWrite,
        Self::FastSyncRead,
        Self::BulkRead,
        Self::BulkWrite,
        Self::FastBulkRead,
    ];

    /// The instruction for a wire byte, if it is one.
    pub const fn from_code(code: u8) -> Option<Self> {
        Some(match code {
            0x01 => Self::Ping,
            0x02 => Self::Read,
            0x03 => Self::Write,
            0x04 => Self::RegWrite,
            0x05 => Self::Action,
            0x06 => Self::FactoryReset,
            0x08 => Self::Reboot,
            0x10 => Self::Clear,
            0x20 => Self::ControlTableBackup,
            0x55 => Self::Status,
            0x82 => Self::SyncRead,
            0x83 => Self::SyncWrite,
            0x8A => Self::FastSyncRead,
            0x92 => Self::BulkRead,
            0x93 => Self::BulkWrite,
            0x9A => Self::FastBulkRead,
            _ => return None,
        })
    }

    /// The wire byte.
    pub const fn code(self) -> u8 {
        self as u8
    }
}

/// What the low seven bits of a status packet's error byte say went wrong.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum StatusErrorKind {
    /// 1: the instruction could not be processed.
    ResultFail,
    /// 2: undefined instruction, or Action without Reg Write.
    Instruction,
    /// 3: the servo computed a different CRC.
    Crc,
    /// 4: the value is out of the register's range.
    DataRange,
    /// 5: the data is shorter than the register.
    DataLength,
    /// 6: the value exceeds a limit register.
    DataLimit,
    /// 7: read-only or write-only register, or an EEPROM write while torque is on.
    Access,
    /// Any other number the servo sent.
    Unknown(u8),
}

/// The error byte of a status packet: bit 7 is the alert flag ("read Hardware Error Status,
/// address 70"), bits 0–6 the error number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct StatusError(pub u8);

impl StatusError {
    /// No error, no alert.
    pub const OK: Self = Self(0);
    const ALERT: u8 = 0x80;

    /// Builds the byte from an error number (0 = none) and the alert flag.
    pub const fn new(number: u8, alert: bool) -> Self {
        Self((number & 0x7F) | if alert { Self::ALERT } else { 0 })
    }

    /// Whether the servo raised its hardware alert.
    pub const fn alert(self) -> bool {
        self.0 & Self::ALERT != 0
    }

    /// The error number, 0 for none.
    pub const fn number(self) -> u8 {
        self.0 & 0x7F
    }

    /// The decoded error, `None` when the servo reported success.
    pub const fn kind(self) -> Option<StatusErrorKind> {
        Some(match self.number() {
            0 => return None,
            1 => StatusErrorKind::ResultFail,
            2 => StatusErrorKind::Instruction,
            3 => StatusErrorKind::Crc,
            4 => StatusErrorKind::DataRange,
            5 => StatusErrorKind::DataLength,
            6 => StatusErrorKind::DataLimit,
            7 => StatusErrorKind::Access,
            n => StatusErrorKind::Unknown(n),
        })
    }
}

impl StatusErrorKind {
    /// The error number on the wire.
    pub const fn number(self) -> u8 {
        match self {
            Self::ResultFail => 1,
            Self::Instruction => 2,
            Self::Crc => 3,
            Self::DataRange => 4,
            Self::DataLength => 5,
            Self::DataLimit => 6,
            Self::Access => 7,
            Self::Unknown(n) => n & 0x7F,
        }
    }
}

/// The Hardware Error Status register (address 70): why a servo raised its alert.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct HardwareErrorStatus(pub u8);

impl HardwareErrorStatus {
    /// Bit 0: input voltage outside its limits.
    pub const INPUT_VOLTAGE: u8 = 1 << 0;
    /// Bit 2: internal temperature above Temperature Limit.
    pub const OVERHEATING: u8 = 1 << 2;
    /// Bit 3: the encoder misbehaves.
    pub const MOTOR_ENCODER: u8 = 1 << 3;
    /// Bit 4: an electrical short in the motor or circuit.
    pub const ELECTRICAL_SHOCK: u8 = 1 << 4;
    /// Bit 5: a sustained load beyond the motor's capacity.
    pub const OVERLOAD: u8 = 1 << 5;

    const NAMES: [(u8, &'static str); 5] = [
        (Self::INPUT_VOLTAGE, "input voltage"),
        (Self::OVERHEATING, "overheating"),
        (Self::MOTOR_ENCODER, "motor encoder"),
        (Self::ELECTRICAL_SHOCK, "electrical shock"),
        (Self::OVERLOAD, "overload"),
    ];

    /// Whether [`INPUT_VOLTAGE`](Self::INPUT_VOLTAGE) is set.
    pub const fn input_voltage(self) -> bool {
        self.0 & Self::INPUT_VOLTAGE != 0
    }
    /// Whether [`OVERHEATING`](Self::OVERHEATING) is set.
    pub const fn overheating(self) -> bool {
        self.0 & Self::OVERHEATING != 0
    }
    /// Whether [`MOTOR_ENCODER`](Self::MOTOR_ENCODER) is set.
    pub const fn motor_encoder(self) -> bool {
        self.0 & Self::MOTOR_ENCODER != 0
    }
    /// Whether [`ELECTRICAL_SHOCK`](Self::ELECTRICAL_SHOCK) is set.
    pub const fn electrical_shock(self) -> bool {
        self.0 & Self::ELECTRICAL_SHOCK != 0
    }
    /// Whether [`OVERLOAD`](Self::OVERLOAD) is set.
    pub const fn overload(self) -> bool {
        self.0 & Self::OVERLOAD != 0
    }

    /// Names of the set bits, in bit order.
    pub fn names(self) -> impl Iterator<Item = &'static str> {
        Self::NAMES
            .into_iter()
            .filter(move |(bit, _)| self.0 & bit != 0)
            .map(|(_, name)| name)
    }
}

impl core::fmt::Display for HardwareErrorStatus {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        if self.0 == 0 {
            return f.write_str("none");
        }
        let mut first = true;
        for name in self.names() {
            if !first {
                f.write_str(", ")?;
            }
            f.write_str(name)?;
            first = false;
        }
        // Bits 1, 6 and 7 are reserved; show them rather than hide them.
        let reserved = self.0 & !(0b0011_1101);
        if reserved != 0 {
            if !first {
                f.write_str(", ")?;
            }
            write!(f, "reserved bits {reserved:#04x}")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip() {
        for inst in Instruction::ALL {
            assert_eq!(Instruction::from_code(inst.code()), Some(inst));
        }
        assert_eq!(Instruction::from_code(0x07), None);
    }

    #[test]
    fn status_error_bits() {
        let e = StatusError(0x87);
        assert!(e.alert());
        assert_eq!(e.kind(), Some(StatusErrorKind::Access));
        assert_eq!(StatusError::OK.kind(), None);
        assert_eq!(StatusError::new(4, false).0, 4);
        assert_eq!(StatusError(0x80).kind(), None);
    }

    #[test]
    fn hardware_error_names() {
        let h =
            HardwareErrorStatus(HardwareErrorStatus::OVERLOAD | HardwareErrorStatus::OVERHEATING);
        assert!(h.overload() && h.overheating() && !h.input_voltage());
        let mut s = heapless::String::<64>::new();
        core::fmt::write(&mut s, format_args!("{h}")).unwrap();
        assert_eq!(s.as_str(), "overheating, overload");
    }
}
