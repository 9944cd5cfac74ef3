//! The X-series control table as typed descriptors, for the XM430-W350 (model 1020) and the
//! XM540-W270 (model 1120).
//!
//! `no_std`, allocation free and panic free on any input: the host driver uses it to encode
//! and decode register values, and the simulator uses [`ServoModel::check_write_against`] to
//! answer a Write with the status error a real servo would give (4 data range, 5 data length,
//! 6 data limit, 7 access).
//!
//! Source: the ROBOTIS e-manual control tables of both models (firmware v45+ pages). Where the
//! e-manual contradicts itself the choice is noted at the register. Indirect Address/Data
//! (168 and up) are not described.
//!
//! Registers that are the same on both models are top-level constants ([`GOAL_POSITION`],
//! [`PRESENT_CURRENT`], …). Those whose range or default differ live in [`xm430_w350`] and
//! [`xm540_w270`], beside each model's number and its whole table (`TABLE`), and
//! [`ServoModel`] reads that table for everything it answers ([`ServoModel::current_limit`],
//! [`ServoModel::goal_current`], …).

use core::f64::consts::TAU;
use core::fmt;
use core::str::FromStr;

// ---------------------------------------------------------------------------------------------
// Protocol 2.0 status error numbers this module can produce (low 7 bits of the error byte).
// ---------------------------------------------------------------------------------------------

/// Status error 4: a written value is outside the register's fixed range.
pub const STATUS_ERROR_DATA_RANGE: u8 = 4;
/// Status error 5: a write is shorter than the register it touches (it splits a register).
pub const STATUS_ERROR_DATA_LENGTH: u8 = 5;
/// Status error 6: a written value exceeds a limit held in another register (e.g. Goal Current
/// above Current Limit).
pub const STATUS_ERROR_DATA_LIMIT: u8 = 6;
/// Status error 7: the address is read-only or undefined (or EEPROM while torque is on, which
/// the caller decides from [`CheckedWrite::touches_eeprom`]).
pub const STATUS_ERROR_ACCESS: u8 = 7;

/// First RAM address: everything below is EEPROM (writable only while Torque Enable is 0).
pub const RAM_START: u16 = 64;

// ---------------------------------------------------------------------------------------------
// Descriptors
// ---------------------------------------------------------------------------------------------

/// Where a register lives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Area {
    /// Non-volatile, addresses below [`RAM_START`]; writable only with torque off.
    Eeprom,
    /// Volatile, reset at power-up.
    Ram,
}

/// Whether the host may write a register.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Access {
    /// The servo sets it; a write is status error 7 (access).
    ReadOnly,
    /// The host may write it (EEPROM ones only with torque off).
    ReadWrite,
}

/// The physical meaning of one raw unit of a register.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Unit {
    /// No unit: an enumeration, a bit field, an ID or a counter.
    Raw,
    /// Position, 4096 per revolution (≈ 0.088°).
    Pulse,
    /// Velocity, 0.229 rev/min.
    Rpm0229,
    /// Acceleration, 214.577 rev/min² (velocity-based profile; 1 ms with a time-based profile).
    RevPerMinSq214577,
    /// Current, 2.69 mA.
    MilliAmp269,
    /// Temperature, 1 °C.
    Celsius,
    /// Return delay, 2 µs.
    Microseconds2,
    /// Voltage, 0.1 V.
    Volt01,
    /// PWM duty, 0.113 %.
    Pwm0113,
    /// Time, 1 ms.
    Millisecond,
    /// Bus watchdog time, 20 ms.
    Milliseconds20,
}

impl Unit {
    /// How many SI units (see [`Unit::si_symbol`]) one raw unit is; `None` for [`Unit::Raw`].
    /// For positions this scales differences: absolute angles also need the centre
    /// (see [`pulses_to_radians`]).
    pub const fn si_scale(self) -> Option<f64> {
        match self {
            Unit::Raw => None,
            Unit::Pulse => Some(RADIANS_PER_PULSE),
            Unit::Rpm0229 => Some(RAD_PER_S_PER_VELOCITY_UNIT),
            Unit::RevPerMinSq214577 => Some(214.577 * TAU / 3600.0),
            Unit::MilliAmp269 => Some(AMPS_PER_CURRENT_UNIT),
            Unit::Celsius => Some(1.0),
            Unit::Microseconds2 => Some(2e-6),
            Unit::Volt01 => Some(0.1),
            // A fraction of full duty, not a percentage.
            Unit::Pwm0113 => Some(0.00113),
            Unit::Millisecond => Some(1e-3),
            Unit::Milliseconds20 => Some(0.02),
        }
    }

    /// The SI unit [`Unit::si_scale`] converts to.
    pub const fn si_symbol(self) -> &'static str {
        match self {
            Unit::Raw => "",
            Unit::Pulse => "rad",
            Unit::Rpm0229 => "rad/s",
            Unit::RevPerMinSq214577 => "rad/s²",
            Unit::MilliAmp269 => "A",
            Unit::Celsius => "°C",
            Unit::Microseconds2 | Unit::Millisecond | Unit::Milliseconds20 => "s",
            Unit::Volt01 => "V",
            Unit::Pwm0113 => "duty",
        }
    }
}

/// Which values inside `min..=max` a register accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ValueRule {
    /// Every value in `min..=max`.
    Range,
    /// A bit field: only these bits may be set.
    Bits(u32),
    /// An enumeration: only these values.
    OneOf(&'static [i32]),
}

/// A bound that depends on another register's current value. A violation is status error 6
/// (data limit), not 4.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LimitedBy {
    /// Only the register's own fixed range applies.
    Nothing,
    /// `-limit..=limit`, where `limit` is the register at `limit_address` (Goal PWM by PWM
    /// Limit, Goal Current by Current Limit, Goal Velocity by Velocity Limit).
    Magnitude {
        /// Address of the register holding the limit.
        limit_address: u16,
    },
    /// Min Position Limit..=Max Position Limit, in Position Control Mode (3) only; the other
    /// position modes ignore those limits.
    PositionLimits,
}

/// One control-table entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Register {
    /// The e-manual name, e.g. "Goal Position".
    pub name: &'static str,
    /// First byte in the control table.
    pub address: u16,
    /// Width in bytes: 1, 2 or 4, little-endian on the wire.
    pub size: u8,
    /// EEPROM or RAM (derived from the address).
    pub area: Area,
    /// Whether the host may write it.
    pub access: Access,
    /// Two's complement (positions, velocities, currents, PWM, Homing Offset, Bus Watchdog).
    pub signed: bool,
    /// Smallest value a write may carry; for read-only registers, the smallest the bytes hold.
    pub min: i32,
    /// Largest value a write may carry; for read-only registers, the largest the bytes hold.
    pub max: i32,
    /// Which values inside `min..=max` a write may carry.
    pub rule: ValueRule,
    /// Factory default (EEPROM) or power-up value (RAM); `None` where the e-manual gives none.
    pub default: Option<i32>,
    /// What one raw unit is physically.
    pub unit: Unit,
    /// A bound held in another register, checked against the servo's state.
    pub limited_by: LimitedBy,
}

/// What `size` bytes can hold, as `(min, max)`. Unsigned 4-byte registers stop at `i32::MAX`
/// because values are `i32`; no X-series writable register goes that high.
const fn representable(size: u8, signed: bool) -> (i32, i32) {
    match (size, signed) {
        (1, false) => (0, u8::MAX as i32),
        (2, false) => (0, u16::MAX as i32),
        (1, true) => (i8::MIN as i32, i8::MAX as i32),
        (2, true) => (i16::MIN as i32, i16::MAX as i32),
        (4, true) => (i32::MIN, i32::MAX),
        (4, false) => (0, i32::MAX),
        // Not a valid width; the tables are tested to hold only 1, 2 and 4.
        _ => (0, 0),
    }
}

impl Register {
    /// A read-write register accepting `min..=max` (unsigned unless [`Register::signed`]).
    pub const fn read_write(
        name: &'static str,
        address: u16,
        size: u8,
        min: i32,
        max: i32,
        default: Option<i32>,
        unit: Unit,
    ) -> Self {
        Register {
            name,
            address,
            size,
            // Derived, so a descriptor cannot disagree with the address map.
            area: if address < RAM_START {
                Area::Eeprom
            } else {
                Area::Ram
            },
            access: Access::ReadWrite,
            signed: false,
            min,
            max,
            rule: ValueRule::Range,
            default,
            unit,
            limited_by: LimitedBy::Nothing,
        }
    }

    /// A read-only register whose range is whatever its bytes hold.
    pub const fn read_only(
        name: &'static str,
        address: u16,
        size: u8,
        signed: bool,
        unit: Unit,
    ) -> Self {
        let (min, max) = representable(size, signed);
        let mut register = Self::read_write(name, address, size, min, max, None, unit);
        register.access = Access::ReadOnly;
        register.signed = signed;
        register
    }

    /// The same register, decoded as two's complement.
    pub const fn signed(mut self) -> Self {
        self.signed = true;
        self
    }

    /// The same register with a bit-field or enumeration rule.
    pub const fn with_rule(mut self, rule: ValueRule) -> Self {
        self.rule = rule;
        self
    }

    /// The same register with a bound held in another register.
    pub const fn with_limit(mut self, limited_by: LimitedBy) -> Self {
        self.limited_by = limited_by;
        self
    }

    /// The same register with another default (per-model tables).
    pub const fn with_default(mut self, default: Option<i32>) -> Self {
        self.default = default;
        self
    }

    /// The same register with another upper bound (per-model tables).
    pub const fn with_max(mut self, max: i32) -> Self {
        self.max = max;
        self
    }

    /// The same register with a symmetric range `-max..=max` (Goal Current per model).
    pub const fn with_magnitude(mut self, max: i32) -> Self {
        self.min = -max;
        self.max = max;
        self
    }

    /// One past the last byte.
    pub const fn end(&self) -> u32 {
        self.address as u32 + self.size as u32
    }

    /// Width in bytes (1, 2 or 4).
    pub const fn len(&self) -> usize {
        self.size as usize
    }

    /// Always false: a register has 1, 2 or 4 bytes (here for clippy's `len` convention).
    pub const fn is_empty(&self) -> bool {
        self.size == 0
    }

    /// Whether the host may write it.
    pub const fn is_writable(&self) -> bool {
        matches!(self.access, Access::ReadWrite)
    }

    /// Whether it lives in EEPROM (below [`RAM_START`]).
    pub const fn is_eeprom(&self) -> bool {
        matches!(self.area, Area::Eeprom)
    }

    /// Whether `value` is acceptable for a write (fixed range and rule only; limits held in
    /// other registers are checked by [`ServoModel::check_write_against`]).
    pub fn check(&self, value: i32) -> Result<(), RegisterError> {
        if value < self.min || value > self.max {
            return Err(RegisterError::OutOfRange {
                register: self.name,
                value,
                min: self.min,
                max: self.max,
            });
        }
        match self.rule {
            ValueRule::Range => Ok(()),
            ValueRule::Bits(mask) => {
                // min is 0 for every bit field, so the value is non-negative here.
                if (value as u32) & !mask == 0 {
                    Ok(())
                } else {
                    Err(RegisterError::InvalidBits {
                        register: self.name,
                        value,
                        mask,
                    })
                }
            }
            ValueRule::OneOf(allowed) => {
                if allowed.contains(&value) {
                    Ok(())
                } else {
                    Err(RegisterError::NotAllowed {
                        register: self.name,
                        value,
                        allowed,
                    })
                }
            }
        }
    }

    /// Writes `value` little-endian into the first `size` bytes of `out` and returns `size`.
    /// Checks only that the value fits the register's bytes (the simulator stores values such
    /// as Bus Watchdog −1 that no write may carry); use [`Register::encode_checked`] to build
    /// a write.
    pub fn encode(&self, value: i32, out: &mut [u8]) -> Result<usize, RegisterError> {
        let (min, max) = representable(self.size, self.signed);
        if value < min || value > max {
            return Err(RegisterError::DoesNotFit {
                register: self.name,
                value,
                size: self.size,
            });
        }
        let size = self.len();
        let Some(dst) = out.get_mut(..size) else {
            return Err(RegisterError::Length {
                register: self.name,
                expected: self.size,
                actual: out.len(),
            });
        };
        // Two's complement little-endian: the low `size` bytes are the value for both
        // signednesses once it is known to fit.
        for (d, s) in dst.iter_mut().zip(value.to_le_bytes()) {
            *d = s;
        }
        Ok(size)
    }

    /// [`Register::check`] then [`Register::encode`]: the bytes of a valid write.
    pub fn encode_checked(&self, value: i32, out: &mut [u8]) -> Result<usize, RegisterError> {
        self.check(value)?;
        self.encode(value, out)
    }

    /// The value as little-endian bytes, `size` of them.
    pub fn to_bytes(&self, value: i32) -> Result<heapless::Vec<u8, 4>, RegisterError> {
        let mut buf = [0u8; 4];
        let size = self.encode(value, &mut buf)?;
        let too_short = RegisterError::Length {
            register: self.name,
            expected: self.size,
            actual: buf.len(),
        };
        heapless::Vec::from_slice(buf.get(..size).unwrap_or(&[])).map_err(|_| too_short)
    }

    /// The raw bits of exactly `size` bytes, zero-extended.
    pub fn decode_raw(&self, bytes: &[u8]) -> Result<u32, RegisterError> {
        if bytes.len() != self.len() || !matches!(self.size, 1 | 2 | 4) {
            return Err(RegisterError::Length {
                register: self.name,
                expected: self.size,
                actual: bytes.len(),
            });
        }
        let mut raw = [0u8; 4];
        for (d, s) in raw.iter_mut().zip(bytes) {
            *d = *s;
        }
        Ok(u32::from_le_bytes(raw))
    }

    /// The value of exactly `size` little-endian bytes, sign-extended when [`Register::signed`].
    /// A longer slice is refused rather than truncated: it is a slicing mistake.
    pub fn decode(&self, bytes: &[u8]) -> Result<i32, RegisterError> {
        let raw = self.decode_raw(bytes)?;
        let value = match (self.size, self.signed) {
            (1, true) => i32::from(raw as u8 as i8),
            (2, true) => i32::from(raw as u16 as i16),
            (4, true) => raw as i32,
            // 1 and 2 unsigned bytes always fit; 4 unsigned bytes may not.
            _ => i32::try_from(raw).map_err(|_| RegisterError::Unrepresentable {
                register: self.name,
                raw,
            })?,
        };
        Ok(value)
    }
}

// ---------------------------------------------------------------------------------------------
// Errors
// ---------------------------------------------------------------------------------------------

/// Why a value does not fit a register.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum RegisterError {
    /// The value is outside the register's fixed range: status error 4.
    #[error("{register}: {value} is outside {min}..={max}")]
    OutOfRange {
        /// The register's e-manual name.
        register: &'static str,
        /// The value refused.
        value: i32,
        /// Smallest value accepted.
        min: i32,
        /// Largest value accepted.
        max: i32,
    },
    /// A bit field got bits outside its mask: status error 4.
    #[error("{register}: {value:#x} sets bits outside {mask:#x}")]
    InvalidBits {
        /// The register's e-manual name.
        register: &'static str,
        /// The value refused.
        value: i32,
        /// The bits that may be set.
        mask: u32,
    },
    /// An enumeration got a value it does not list: status error 4.
    #[error("{register}: {value} is not one of {allowed:?}")]
    NotAllowed {
        /// The register's e-manual name.
        register: &'static str,
        /// The value refused.
        value: i32,
        /// The values it accepts.
        allowed: &'static [i32],
    },
    /// The value cannot be held by the register's bytes at all.
    #[error("{register}: {value} does not fit in {size} byte(s)")]
    DoesNotFit {
        /// The register's e-manual name.
        register: &'static str,
        /// The value refused.
        value: i32,
        /// The register's width in bytes.
        size: u8,
    },
    /// The byte slice is not the register's width.
    #[error("{register}: needs {expected} byte(s), got {actual}")]
    Length {
        /// The register's e-manual name.
        register: &'static str,
        /// The register's width in bytes.
        expected: u8,
        /// Bytes given (or room in the output buffer).
        actual: usize,
    },
    /// Four unsigned bytes with the top bit set, which an `i32` cannot hold.
    #[error("{register}: raw value {raw:#x} does not fit an i32")]
    Unrepresentable {
        /// The register's e-manual name.
        register: &'static str,
        /// The raw bits read.
        raw: u32,
    },
}

/// Why a servo would refuse a Write; [`WriteError::status_error`] is its Protocol 2.0 number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum WriteError {
    /// No data bytes: status error 5.
    #[error("empty write at address {address}")]
    Empty {
        /// Where the write starts.
        address: u16,
    },
    /// A byte lands on an address with no register (status error 7).
    #[error("address {address} is not a register")]
    Undefined {
        /// The first such address.
        address: u16,
    },
    /// The write starts or ends inside a register: status error 5.
    #[error("the write splits {register} (address {address}, {size} bytes)")]
    SplitsRegister {
        /// The register's e-manual name.
        register: &'static str,
        /// The register's address.
        address: u16,
        /// The register's width in bytes.
        size: u8,
    },
    /// The write covers a read-only register: status error 7.
    #[error("{register} (address {address}) is read-only")]
    ReadOnly {
        /// The register's e-manual name.
        register: &'static str,
        /// The register's address.
        address: u16,
    },
    /// A value outside its register's fixed range or rule (status error 4).
    #[error(transparent)]
    Value(#[from] RegisterError),
    /// A value beyond a limit held in another register (e.g. Goal Current above Current
    /// Limit); the servo answers status error 4.
    #[error("{register}: {value} exceeds its limit {min}..={max}")]
    ExceedsLimit {
        /// The register's e-manual name.
        register: &'static str,
        /// The value refused.
        value: i32,
        /// Smallest value the limit allows.
        min: i32,
        /// Largest value the limit allows.
        max: i32,
    },
}

impl WriteError {
    /// The status error number a servo answers with.
    pub const fn status_error(&self) -> u8 {
        match self {
            WriteError::Empty { .. } | WriteError::SplitsRegister { .. } => {
                STATUS_ERROR_DATA_LENGTH
            }
            WriteError::Undefined { .. } | WriteError::ReadOnly { .. } => STATUS_ERROR_ACCESS,
            // Real X-series answer 4 for a bound held in another register too (e.g. a Goal
            // Position past the position limits: DynamixelSDK issues #148, #175, #262); the
            // e-manual lists those bounds in the register's Range column.
            WriteError::Value(_) | WriteError::ExceedsLimit { .. } => STATUS_ERROR_DATA_RANGE,
        }
    }
}

/// Longest model name kept in a [`ParseModelError`]; longer input is cut at a char boundary.
pub const MODEL_NAME_CAPACITY: usize = 32;

/// A model name that is not one of [`ServoModel::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown servo model {name:?} (known: XM430-W350, XM540-W270)")]
pub struct ParseModelError {
    /// The name given, cut to [`MODEL_NAME_CAPACITY`] bytes.
    pub name: heapless::String<MODEL_NAME_CAPACITY>,
}

/// A physical quantity that has no raw value (not finite, or beyond `i32`).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("{value} {unit} has no raw register value")]
pub struct ConversionError {
    /// The quantity given, in `unit`.
    pub value: f64,
    /// Its SI unit symbol, e.g. "rad".
    pub unit: &'static str,
}

// ---------------------------------------------------------------------------------------------
// Registers. Laid out as a table, one register per line, to be read against the e-manual.
// ---------------------------------------------------------------------------------------------

pub use common::*;

/// Registers that are the same on both models (re-exported at the top of this module).
#[rustfmt::skip]
mod common {
    use super::{LimitedBy, Register, Unit, ValueRule};
    use super::Unit::*;

    pub(super) const fn rw(
        name: &'static str, address: u16, size: u8, min: i32, max: i32, default: Option<i32>, unit: Unit,
    ) -> Register {
        Register::read_write(name, address, size, min, max, default, unit)
    }
    const fn ro(name: &'static str, address: u16, size: u8, unit: Unit) -> Register {
        Register::read_only(name, address, size, false, unit)
    }
    const fn ro_signed(name: &'static str, address: u16, size: u8, unit: Unit) -> Register {
        Register::read_only(name, address, size, true, unit)
    }

    const OPERATING_MODE_VALUES: &[i32] = &[0, 1, 3, 4, 5, 16];

    // EEPROM                                         name                    addr size  min         max   default
    /// Model-specific information (4 raw bytes).
    pub const MODEL_INFORMATION: Register     = ro("Model Information",       2, 4, Raw);
    /// The firmware version number.
    pub const FIRMWARE_VERSION: Register      = ro("Firmware Version",        6, 1, Raw);
    /// The servo's bus ID, 0..=252 (253..=255 are reserved by the protocol).
    pub const ID: Register                    = rw("ID",                      7, 1,          0,        252, Some(1), Raw);
    /// Codes 0..=7, see [`baud_rate_bps`](super::baud_rate_bps).
    pub const BAUD_RATE: Register             = rw("Baud Rate",               8, 1,          0,          7, Some(1), Raw);
    /// How long the servo waits before a status reply, in 2 µs units (250: 500 µs).
    pub const RETURN_DELAY_TIME: Register     = rw("Return Delay Time",       9, 1,          0,        254, Some(250), Microseconds2);
    /// 0, 1, 3, 4, 5 or 16: see [`OperatingMode`](super::OperatingMode).
    pub const OPERATING_MODE: Register        = rw("Operating Mode",         11, 1,          0,         16, Some(3), Raw)
        .with_rule(ValueRule::OneOf(OPERATING_MODE_VALUES));
    /// The e-manual's range column says 0..=252, but 253..=255 are its documented way to
    /// switch the function off (255 is the default), so they are accepted.
    pub const SECONDARY_ID: Register          = rw("Secondary ID",           12, 1,          0,        255, Some(255), Raw);
    /// 1 or 2: writing 1 switches the servo to Protocol 1.0.
    pub const PROTOCOL_TYPE: Register         = rw("Protocol Type",          13, 1,          1,          2, Some(2), Raw);
    /// Added to the encoder's position to give Present Position, in pulses.
    pub const HOMING_OFFSET: Register         = rw("Homing Offset",          20, 4, -1_044_479,  1_044_479, Some(0), Pulse).signed();
    /// Speed above which the servo reports itself Moving (122).
    pub const MOVING_THRESHOLD: Register      = rw("Moving Threshold",       24, 4,          0,       1023, Some(10), Rpm0229);
    /// Temperature above which the servo raises its overheating error, °C.
    pub const TEMPERATURE_LIMIT: Register     = rw("Temperature Limit",      31, 1,          0,        100, Some(80), Celsius);
    /// 95..=160 on both 12 V models (one XM430-W350 page revision prints 110..=300, the
    /// XH430's 24 V range, which would reject its own default).
    pub const MAX_VOLTAGE_LIMIT: Register     = rw("Max Voltage Limit",      32, 2,         95,        160, Some(160), Volt01);
    /// Input voltage below which the servo raises its input voltage error, 0.1 V.
    pub const MIN_VOLTAGE_LIMIT: Register     = rw("Min Voltage Limit",      34, 2,         95,        160, Some(95), Volt01);
    /// Upper bound of the output PWM and of Goal PWM, 0.113 % units.
    pub const PWM_LIMIT: Register             = rw("PWM Limit",              36, 2,          0,        885, Some(885), Pwm0113);
    /// Upper bound of Goal Position in Position Control Mode, pulses.
    pub const MAX_POSITION_LIMIT: Register    = rw("Max Position Limit",     48, 4,          0,       4095, Some(4095), Pulse);
    /// Lower bound of Goal Position in Position Control Mode, pulses.
    pub const MIN_POSITION_LIMIT: Register    = rw("Min Position Limit",     52, 4,          0,       4095, Some(0), Pulse);
    /// Firmware v45+: bit 0 torque on at startup, bit 1 restore RAM from the backup.
    pub const STARTUP_CONFIGURATION: Register = rw("Startup Configuration",  60, 1,          0,       0x03, Some(0), Raw)
        .with_rule(ValueRule::Bits(0x03));
    /// Which [`hardware_error`](super::hardware_error) conditions switch the torque off.
    pub const SHUTDOWN: Register              = rw("Shutdown",               63, 1,          0,       0x3D, Some(52), Raw)
        .with_rule(ValueRule::Bits(0x3D));

    // RAM
    /// 1 switches the motor on (and locks EEPROM against writes), 0 off.
    pub const TORQUE_ENABLE: Register         = rw("Torque Enable",          64, 1,          0,          1, Some(0), Raw);
    /// 1 lights the LED.
    pub const LED: Register                   = rw("LED",                    65, 1,          0,          1, Some(0), Raw);
    /// 0 ping only, 1 ping and reads, 2 everything.
    pub const STATUS_RETURN_LEVEL: Register   = rw("Status Return Level",    68, 1,          0,          2, Some(2), Raw);
    /// 1 while a Reg Write is waiting for an Action.
    pub const REGISTERED_INSTRUCTION: Register = ro("Registered Instruction", 69, 1, Raw);
    /// Bits in [`hardware_error`](super::hardware_error).
    pub const HARDWARE_ERROR_STATUS: Register = ro("Hardware Error Status",  70, 1, Raw);
    /// Velocity loop integral gain (raw; KvI = value / 65536).
    pub const VELOCITY_I_GAIN: Register       = rw("Velocity I Gain",        76, 2,          0,      16383, Some(1920), Raw);
    /// Velocity loop proportional gain (raw; KvP = value / 128).
    pub const VELOCITY_P_GAIN: Register       = rw("Velocity P Gain",        78, 2,          0,      16383, Some(100), Raw);
    /// Position loop derivative gain (raw; KpD = value / 16).
    pub const POSITION_D_GAIN: Register       = rw("Position D Gain",        80, 2,          0,      16383, Some(0), Raw);
    /// Position loop integral gain (raw; KpI = value / 65536).
    pub const POSITION_I_GAIN: Register       = rw("Position I Gain",        82, 2,          0,      16383, Some(0), Raw);
    /// Position loop proportional gain (raw; KpP = value / 128).
    pub const POSITION_P_GAIN: Register       = rw("Position P Gain",        84, 2,          0,      16383, Some(800), Raw);
    /// Acceleration feedforward gain (raw; KFF2nd = value / 4).
    pub const FEEDFORWARD_2ND_GAIN: Register  = rw("Feedforward 2nd Gain",   88, 2,          0,      16383, Some(0), Raw);
    /// Velocity feedforward gain (raw; KFF1st = value / 4).
    pub const FEEDFORWARD_1ST_GAIN: Register  = rw("Feedforward 1st Gain",   90, 2,          0,      16383, Some(0), Raw);
    /// Signed: the servo itself sets −1 when the watchdog fires; writes carry 0 (off, clears
    /// the error) or 1..=127.
    pub const BUS_WATCHDOG: Register          = rw("Bus Watchdog",           98, 1,          0,        127, Some(0), Milliseconds20).signed();
    /// The PWM the servo drives in PWM Control Mode; the servo's PWM Limit (36) bounds it.
    pub const GOAL_PWM: Register              = rw("Goal PWM",              100, 2,       -885,        885, None, Pwm0113).signed()
        .with_limit(LimitedBy::Magnitude { limit_address: PWM_LIMIT.address });
    /// ±1023, the largest Velocity Limit; the servo's Velocity Limit (44) bounds it further.
    pub const GOAL_VELOCITY: Register         = rw("Goal Velocity",         104, 4,      -1023,       1023, None, Rpm0229).signed()
        .with_limit(LimitedBy::Magnitude { limit_address: VELOCITY_LIMIT_BASE.address });
    /// 0..=32767 (a time-based profile takes 0..=32737 ms; the wider range is kept).
    pub const PROFILE_ACCELERATION: Register  = rw("Profile Acceleration",  108, 4,          0,      32767, Some(0), RevPerMinSq214577);
    /// Maximum speed of the velocity profile toward a goal (0: unlimited), 0.229 rev/min
    /// (or the profile's time in ms with a time-based profile).
    pub const PROFILE_VELOCITY: Register      = rw("Profile Velocity",      112, 4,          0,      32767, Some(0), Rpm0229);
    /// ±1,048,575 (the extended position modes); in Position Control Mode the servo's
    /// Min/Max Position Limit bound it further.
    pub const GOAL_POSITION: Register         = rw("Goal Position",         116, 4, -1_048_575,  1_048_575, None, Pulse).signed()
        .with_limit(LimitedBy::PositionLimits);
    /// Milliseconds, wrapping at 32767.
    pub const REALTIME_TICK: Register         = ro("Realtime Tick",         120, 2, Millisecond);
    /// 1 while the servo is moving faster than Moving Threshold (24).
    pub const MOVING: Register                = ro("Moving",                122, 1, Raw);
    /// Bits on the profile's progress (in position, profile ongoing, following error).
    pub const MOVING_STATUS: Register         = ro("Moving Status",         123, 1, Raw);
    /// The output PWM now, 0.113 % units.
    pub const PRESENT_PWM: Register           = ro_signed("Present PWM",           124, 2, Pwm0113);
    /// The motor current now, 2.69 mA units (the torque proxy).
    pub const PRESENT_CURRENT: Register       = ro_signed("Present Current",       126, 2, MilliAmp269);
    /// The speed now, 0.229 rev/min units.
    pub const PRESENT_VELOCITY: Register      = ro_signed("Present Velocity",      128, 4, Rpm0229);
    /// The position now, pulses (Homing Offset applied).
    pub const PRESENT_POSITION: Register      = ro_signed("Present Position",      132, 4, Pulse);
    /// The velocity the profile asks for now.
    pub const VELOCITY_TRAJECTORY: Register   = ro_signed("Velocity Trajectory",   136, 4, Rpm0229);
    /// The position the profile asks for now.
    pub const POSITION_TRAJECTORY: Register   = ro_signed("Position Trajectory",   140, 4, Pulse);
    /// The supply voltage now, 0.1 V units.
    pub const PRESENT_INPUT_VOLTAGE: Register = ro("Present Input Voltage", 144, 2, Volt01);
    /// The internal temperature now, °C.
    pub const PRESENT_TEMPERATURE: Register   = ro("Present Temperature",   146, 1, Celsius);
    /// Firmware v45+: 1 when a Control Table Backup is stored.
    pub const BACKUP_READY: Register          = ro("Backup Ready",          147, 1, Raw);

    // What differs per model is filled in by `xm430_w350` and `xm540_w270`.
    pub(super) const MODEL_NUMBER_BASE: Register   = ro("Model Number",            0, 2, Raw);
    pub(super) const DRIVE_MODE_BASE: Register     = rw("Drive Mode",             10, 1,          0,          0, Some(0), Raw);
    pub(super) const CURRENT_LIMIT_BASE: Register  = rw("Current Limit",          38, 2,          0,          0, None, MilliAmp269);
    pub(super) const VELOCITY_LIMIT_BASE: Register = rw("Velocity Limit",         44, 4,          0,       1023, None, Rpm0229);
    pub(super) const GOAL_CURRENT_BASE: Register   = rw("Goal Current",          102, 2,          0,          0, None, MilliAmp269).signed()
        .with_limit(LimitedBy::Magnitude { limit_address: CURRENT_LIMIT_BASE.address });
}

/// Bits of [`HARDWARE_ERROR_STATUS`] and [`SHUTDOWN`].
pub mod hardware_error {
    /// Input voltage outside Min/Max Voltage Limit.
    pub const INPUT_VOLTAGE: u8 = 0x01;
    /// Internal temperature above Temperature Limit.
    pub const OVERHEATING: u8 = 0x04;
    /// The encoder misbehaves.
    pub const MOTOR_ENCODER: u8 = 0x08;
    /// An electrical short in the motor or circuit.
    pub const ELECTRICAL_SHOCK: u8 = 0x10;
    /// A sustained load beyond the motor's capacity.
    pub const OVERLOAD: u8 = 0x20;
}

/// Bits of Drive Mode (10).
pub mod drive_mode {
    /// Reverse: the servo mirrors Goal/Present Position (and, on the X540, velocity, current
    /// and PWM) itself, so the host sees the joint's direction.
    pub const REVERSE: u8 = 0x01;
    /// Dual-joint follower over a sync cable (X540 only).
    pub const DUAL_JOINT_FOLLOWER: u8 = 0x02;
    /// Profiles in milliseconds instead of velocity/acceleration (firmware v42+).
    pub const TIME_BASED_PROFILE: u8 = 0x04;
    /// A goal write turns the torque on (firmware v45+).
    pub const TORQUE_ON_BY_GOAL_UPDATE: u8 = 0x08;
}

/// The Secondary ID value that switches the function off (anything from 253 does).
pub const SECONDARY_ID_DISABLED: u8 = 255;

/// The XM430-W350 (model 1020).
#[rustfmt::skip]
pub mod xm430_w350 {
    use super::*;

    /// What Model Number (0) and a Ping reply carry.
    pub const NUMBER: u16 = 1020;
    /// Model Number (0), read only.
    pub const MODEL_NUMBER: Register   = MODEL_NUMBER_BASE.with_default(Some(NUMBER as i32));
    /// Bits 0, 2 and 3 (no dual-joint mode on the X430).
    pub const DRIVE_MODE: Register     = DRIVE_MODE_BASE.with_max(0x0D).with_rule(ValueRule::Bits(0x0D));
    /// Upper bound of Goal Current, up to 1193 × 2.69 mA (≈ 3.2 A).
    pub const CURRENT_LIMIT: Register  = CURRENT_LIMIT_BASE.with_max(1193).with_default(Some(1193));
    /// Upper bound of Goal Velocity; 200 × 0.229 rev/min by default.
    pub const VELOCITY_LIMIT: Register = VELOCITY_LIMIT_BASE.with_default(Some(200));
    /// The current the servo drives in the current modes, ±1193 (Current Limit bounds it).
    pub const GOAL_CURRENT: Register   = GOAL_CURRENT_BASE.with_magnitude(1193);

    /// Sorted by address, no overlaps (checked at compile time).
    pub const TABLE: &[Register] = &[
        MODEL_NUMBER, MODEL_INFORMATION, FIRMWARE_VERSION, ID, BAUD_RATE, RETURN_DELAY_TIME,
        DRIVE_MODE, OPERATING_MODE, SECONDARY_ID, PROTOCOL_TYPE, HOMING_OFFSET, MOVING_THRESHOLD,
        TEMPERATURE_LIMIT, MAX_VOLTAGE_LIMIT, MIN_VOLTAGE_LIMIT, PWM_LIMIT, CURRENT_LIMIT,
        VELOCITY_LIMIT, MAX_POSITION_LIMIT, MIN_POSITION_LIMIT, STARTUP_CONFIGURATION, SHUTDOWN,
        // RAM
        TORQUE_ENABLE, LED, STATUS_RETURN_LEVEL, REGISTERED_INSTRUCTION, HARDWARE_ERROR_STATUS,
        VELOCITY_I_GAIN, VELOCITY_P_GAIN, POSITION_D_GAIN, POSITION_I_GAIN, POSITION_P_GAIN,
        FEEDFORWARD_2ND_GAIN, FEEDFORWARD_1ST_GAIN, BUS_WATCHDOG, GOAL_PWM, GOAL_CURRENT,
        GOAL_VELOCITY, PROFILE_ACCELERATION, PROFILE_VELOCITY, GOAL_POSITION, REALTIME_TICK,
        MOVING, MOVING_STATUS, PRESENT_PWM, PRESENT_CURRENT, PRESENT_VELOCITY, PRESENT_POSITION,
        VELOCITY_TRAJECTORY, POSITION_TRAJECTORY, PRESENT_INPUT_VOLTAGE, PRESENT_TEMPERATURE,
        BACKUP_READY,
    ];

    /// What [`ServoModel::Xm430W350`] reads.
    pub(super) const MODEL: ModelTable = ModelTable { name: "XM430-W350", number: NUMBER, registers: TABLE };
    const _: () = assert!(well_formed(TABLE));
}

/// The XM540-W270 (model 1120).
#[rustfmt::skip]
pub mod xm540_w270 {
    use super::*;

    /// What Model Number (0) and a Ping reply carry.
    pub const NUMBER: u16 = 1120;
    /// Model Number (0), read only.
    pub const MODEL_NUMBER: Register   = MODEL_NUMBER_BASE.with_default(Some(NUMBER as i32));
    /// Bits 0..=3 (the X540 has the dual-joint bit).
    pub const DRIVE_MODE: Register     = DRIVE_MODE_BASE.with_max(0x0F).with_rule(ValueRule::Bits(0x0F));
    /// Upper bound of Goal Current, up to 2047 × 2.69 mA (≈ 5.5 A).
    pub const CURRENT_LIMIT: Register  = CURRENT_LIMIT_BASE.with_max(2047).with_default(Some(2047));
    /// Upper bound of Goal Velocity; 128 × 0.229 rev/min by default.
    pub const VELOCITY_LIMIT: Register = VELOCITY_LIMIT_BASE.with_default(Some(128));
    /// The current the servo drives in the current modes, ±2047 (Current Limit bounds it).
    pub const GOAL_CURRENT: Register   = GOAL_CURRENT_BASE.with_magnitude(2047);

    //                                                        name                 addr size min  max  default
    /// Port 1: 0 analog in, 1 digital in (pull-up), 2 digital in (pull-down), 3 digital out.
    pub const EXTERNAL_PORT_MODE_1: Register = common::rw("External Port Mode 1",  56, 1, 0,      3, Some(3), Unit::Raw);
    /// Port 2, as port 1.
    pub const EXTERNAL_PORT_MODE_2: Register = common::rw("External Port Mode 2",  57, 1, 0,      3, Some(3), Unit::Raw);
    /// Port 3, as port 1.
    pub const EXTERNAL_PORT_MODE_3: Register = common::rw("External Port Mode 3",  58, 1, 0,      3, Some(3), Unit::Raw);
    /// Meaning depends on the port mode (analog in, digital in/out): the raw 16 bits.
    pub const EXTERNAL_PORT_DATA_1: Register = common::rw("External Port Data 1", 152, 2, 0, 0xFFFF, None, Unit::Raw);
    /// Port 2's value (see [`EXTERNAL_PORT_DATA_1`]).
    pub const EXTERNAL_PORT_DATA_2: Register = common::rw("External Port Data 2", 154, 2, 0, 0xFFFF, None, Unit::Raw);
    /// Port 3's value (see [`EXTERNAL_PORT_DATA_1`]).
    pub const EXTERNAL_PORT_DATA_3: Register = common::rw("External Port Data 3", 156, 2, 0, 0xFFFF, None, Unit::Raw);

    /// Sorted by address, no overlaps (checked at compile time).
    pub const TABLE: &[Register] = &[
        MODEL_NUMBER, MODEL_INFORMATION, FIRMWARE_VERSION, ID, BAUD_RATE, RETURN_DELAY_TIME,
        DRIVE_MODE, OPERATING_MODE, SECONDARY_ID, PROTOCOL_TYPE, HOMING_OFFSET, MOVING_THRESHOLD,
        TEMPERATURE_LIMIT, MAX_VOLTAGE_LIMIT, MIN_VOLTAGE_LIMIT, PWM_LIMIT, CURRENT_LIMIT,
        VELOCITY_LIMIT, MAX_POSITION_LIMIT, MIN_POSITION_LIMIT, EXTERNAL_PORT_MODE_1,
        EXTERNAL_PORT_MODE_2, EXTERNAL_PORT_MODE_3, STARTUP_CONFIGURATION, SHUTDOWN,
        // RAM
        TORQUE_ENABLE, LED, STATUS_RETURN_LEVEL, REGISTERED_INSTRUCTION, HARDWARE_ERROR_STATUS,
        VELOCITY_I_GAIN, VELOCITY_P_GAIN, POSITION_D_GAIN, POSITION_I_GAIN, POSITION_P_GAIN,
        FEEDFORWARD_2ND_GAIN, FEEDFORWARD_1ST_GAIN, BUS_WATCHDOG, GOAL_PWM, GOAL_CURRENT,
        GOAL_VELOCITY, PROFILE_ACCELERATION, PROFILE_VELOCITY, GOAL_POSITION, REALTIME_TICK,
        MOVING, MOVING_STATUS, PRESENT_PWM, PRESENT_CURRENT, PRESENT_VELOCITY, PRESENT_POSITION,
        VELOCITY_TRAJECTORY, POSITION_TRAJECTORY, PRESENT_INPUT_VOLTAGE, PRESENT_TEMPERATURE,
        BACKUP_READY, EXTERNAL_PORT_DATA_1, EXTERNAL_PORT_DATA_2, EXTERNAL_PORT_DATA_3,
    ];

    /// What [`ServoModel::Xm540W270`] reads.
    pub(super) const MODEL: ModelTable = ModelTable { name: "XM540-W270", number: NUMBER, registers: TABLE };
    const _: () = assert!(well_formed(TABLE));
}

/// One model as [`ServoModel`] reads it: every query of a model reads its table, so each
/// register's facts (and the model's name and number) are written once, in its module.
#[derive(Debug)]
struct ModelTable {
    /// The ROBOTIS name.
    name: &'static str,
    /// What Model Number (0) and a Ping reply carry.
    number: u16,
    /// The control table, sorted by address.
    registers: &'static [Register],
}

/// The registers whose range or default differ between the models: every model's table has
/// one of each at its base's address.
const PER_MODEL: [&Register; 5] = [
    &MODEL_NUMBER_BASE,
    &DRIVE_MODE_BASE,
    &CURRENT_LIMIT_BASE,
    &VELOCITY_LIMIT_BASE,
    &GOAL_CURRENT_BASE,
];

/// Whether `table` is sorted by address without overlaps and holds every [`PER_MODEL`]
/// register (by address and name). Evaluated at compile time for each model.
const fn well_formed(table: &[Register]) -> bool {
    let mut rest = table;
    while let [register, tail @ ..] = rest {
        if let [next, ..] = tail
            && register.end() > next.address as u32
        {
            return false;
        }
        rest = tail;
    }
    let mut wanted: &[&Register] = &PER_MODEL;
    while let [base, more @ ..] = wanted {
        if !holds(table, base) {
            return false;
        }
        wanted = more;
    }
    true
}

/// Whether `table` has a register named as `base` at its address.
const fn holds(table: &[Register], base: &Register) -> bool {
    let mut rest = table;
    while let [register, tail @ ..] = rest {
        if register.address == base.address {
            return same_bytes(register.name.as_bytes(), base.name.as_bytes());
        }
        rest = tail;
    }
    false
}

const fn same_bytes(a: &[u8], b: &[u8]) -> bool {
    match (a, b) {
        ([x, a @ ..], [y, b @ ..]) => *x == *y && same_bytes(a, b),
        ([], []) => true,
        _ => false,
    }
}

// ---------------------------------------------------------------------------------------------
// Models
// ---------------------------------------------------------------------------------------------

/// A supported servo model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ServoModel {
    /// XM430-W350, model number 1020 (X430 frame, 12 V).
    Xm430W350,
    /// XM540-W270, model number 1120 (X540 frame, 12 V, dual-joint capable).
    Xm540W270,
}

impl ServoModel {
    /// Every supported model.
    pub const ALL: [ServoModel; 2] = [ServoModel::Xm430W350, ServoModel::Xm540W270];

    /// This model's table: the one place that tells the models apart; every query below
    /// reads it.
    const fn model_table(self) -> &'static ModelTable {
        match self {
            ServoModel::Xm430W350 => &xm430_w350::MODEL,
            ServoModel::Xm540W270 => &xm540_w270::MODEL,
        }
    }

    /// What Model Number (0) and a Ping reply carry.
    pub const fn model_number(self) -> u16 {
        self.model_table().number
    }

    /// The model with this Model Number (0), if supported.
    pub const fn from_model_number(model_number: u16) -> Option<Self> {
        let mut models: &[ServoModel] = &Self::ALL;
        while let [model, rest @ ..] = models {
            if model.model_number() == model_number {
                return Some(*model);
            }
            models = rest;
        }
        None
    }

    /// The ROBOTIS name, e.g. "XM430-W350".
    pub const fn name(self) -> &'static str {
        self.model_table().name
    }

    /// Parses a model name, ignoring case and separators and accepting the -T/-R (TTL/RS-485)
    /// suffix: "XM430-W350", "xm430_w350", "XM540-W270-R".
    pub fn parse(name: &str) -> Result<Self, ParseModelError> {
        Self::ALL
            .into_iter()
            .find(|model| model_name_matches(name, model.name()))
            .ok_or_else(|| {
                let mut kept = heapless::String::new();
                for c in name.chars() {
                    if kept.push(c).is_err() {
                        break;
                    }
                }
                ParseModelError { name: kept }
            })
    }

    /// The control table, sorted by address.
    pub const fn table(self) -> &'static [Register] {
        self.model_table().registers
    }

    /// The register that starts at `address`.
    pub fn register_at(self, address: u16) -> Option<&'static Register> {
        let table = self.table();
        table
            .binary_search_by_key(&address, |r| r.address)
            .ok()
            .and_then(|i| table.get(i))
    }

    /// The register named `name`, ignoring case and non-alphanumerics: "Goal Position",
    /// "goal_position" and "GOAL-POSITION" are the same.
    pub fn register(self, name: &str) -> Option<&'static Register> {
        self.table()
            .iter()
            .find(|r| alphanumeric_lowercase(r.name).eq(alphanumeric_lowercase(name)))
    }

    /// Every register with at least one byte in `address..address + len`, in address order
    /// (what a Read of that span returns; bytes between registers read as 0).
    pub fn registers_overlapping(self, address: u16, len: usize) -> &'static [Register] {
        let table = self.table();
        let start = u32::from(address);
        let end = start.saturating_add(u32::try_from(len).unwrap_or(u32::MAX));
        let first = table
            .iter()
            .position(|r| r.end() > start)
            .unwrap_or(table.len());
        let last = table
            .iter()
            .position(|r| u32::from(r.address) >= end)
            .unwrap_or(table.len());
        table.get(first..last.max(first)).unwrap_or(&[])
    }

    /// Model Number (0), defaulting to this model's number.
    pub fn model_number_register(self) -> &'static Register {
        self.per_model(&MODEL_NUMBER_BASE)
    }

    /// Drive Mode (10): the X540 has one more bit (dual joint).
    pub fn drive_mode(self) -> &'static Register {
        self.per_model(&DRIVE_MODE_BASE)
    }

    /// Current Limit (38): 1193 on the XM430-W350, 2047 on the XM540-W270.
    pub fn current_limit(self) -> &'static Register {
        self.per_model(&CURRENT_LIMIT_BASE)
    }

    /// Velocity Limit (44): same range, different default.
    pub fn velocity_limit(self) -> &'static Register {
        self.per_model(&VELOCITY_LIMIT_BASE)
    }

    /// Goal Current (102): ± this model's largest Current Limit.
    pub fn goal_current(self) -> &'static Register {
        self.per_model(&GOAL_CURRENT_BASE)
    }

    /// This model's entry for one of the [`PER_MODEL`] registers, read from its table. Every
    /// table holds them (checked at compile time), so `base` itself is never returned: it
    /// only keeps this free of a panic path.
    fn per_model(self, base: &'static Register) -> &'static Register {
        self.register_at(base.address).unwrap_or(base)
    }

    /// Validates a Write of `data` at `address` against the fixed table: every byte must
    /// belong to a register, no register may be cut, none may be read-only, every value must
    /// be in its range. Bounds held in other registers are not checked (no servo state here);
    /// see [`ServoModel::check_write_against`].
    pub fn check_write(self, address: u16, data: &[u8]) -> Result<CheckedWrite<'_>, WriteError> {
        self.check_write_against(address, data, |_| None)
    }

    /// [`ServoModel::check_write`], plus the bounds held in other registers, read through
    /// `current` (register address → its value now; `None` skips that bound). The limits are
    /// taken as they are before this write. Checks run in this order, the first failure wins:
    /// coverage (5 or 7), read-only (7), fixed range (4), limits (6).
    pub fn check_write_against<'d, F>(
        self,
        address: u16,
        data: &'d [u8],
        current: F,
    ) -> Result<CheckedWrite<'d>, WriteError>
    where
        F: Fn(u16) -> Option<i32>,
    {
        let registers = covered_registers(self.table(), address, data.len())?;
        if let Some(read_only) = registers.iter().find(|r| !r.is_writable()) {
            return Err(WriteError::ReadOnly {
                register: read_only.name,
                address: read_only.address,
            });
        }
        let write = CheckedWrite {
            address,
            data,
            registers,
        };
        for register in registers {
            let value = register.decode(write.bytes_of(register))?;
            register.check(value)?;
            check_limit(register, value, &current)?;
        }
        Ok(write)
    }
}

impl fmt::Display for ServoModel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for ServoModel {
    type Err = ParseModelError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::parse(s)
    }
}

fn alphanumeric_lowercase(s: &str) -> impl Iterator<Item = u8> + '_ {
    s.bytes()
        .filter(u8::is_ascii_alphanumeric)
        .map(|b| b.to_ascii_lowercase())
}

/// `input` names `canonical`, maybe with a one-letter interface suffix (T = TTL, R = RS-485).
fn model_name_matches(input: &str, canonical: &str) -> bool {
    let mut given = alphanumeric_lowercase(input);
    let prefix_matches = alphanumeric_lowercase(canonical).all(|c| given.next() == Some(c));
    prefix_matches
        && matches!(
            (given.next(), given.next()),
            (None, _) | (Some(b't' | b'r'), None)
        )
}

/// The registers a write of `len` bytes at `address` covers exactly, or why it does not.
fn covered_registers(
    table: &'static [Register],
    address: u16,
    len: usize,
) -> Result<&'static [Register], WriteError> {
    if len == 0 {
        return Err(WriteError::Empty { address });
    }
    let start = u32::from(address);
    let end = start.saturating_add(u32::try_from(len).unwrap_or(u32::MAX));
    let undefined = |at: u32| WriteError::Undefined {
        address: u16::try_from(at).unwrap_or(u16::MAX),
    };
    let first = table
        .iter()
        .position(|r| r.end() > start)
        .ok_or(undefined(start))?;
    let mut cursor = start;
    for (index, register) in table.iter().enumerate().skip(first) {
        let register_start = u32::from(register.address);
        if register_start > cursor {
            return Err(undefined(cursor));
        }
        // Starts inside the register (first one only) or ends inside it.
        if register_start < cursor || register.end() > end {
            return Err(WriteError::SplitsRegister {
                register: register.name,
                address: register.address,
                size: register.size,
            });
        }
        cursor = register.end();
        if cursor >= end {
            return table.get(first..=index).ok_or(undefined(start));
        }
    }
    Err(undefined(cursor))
}

fn check_limit<F: Fn(u16) -> Option<i32>>(
    register: &Register,
    value: i32,
    current: &F,
) -> Result<(), WriteError> {
    let (min, max) = match register.limited_by {
        LimitedBy::Nothing => return Ok(()),
        LimitedBy::Magnitude { limit_address } => match current(limit_address) {
            Some(limit) => (limit.saturating_neg(), limit),
            None => return Ok(()),
        },
        LimitedBy::PositionLimits => {
            let in_position_mode =
                current(OPERATING_MODE.address) == Some(i32::from(OperatingMode::Position.raw()));
            match (
                in_position_mode,
                current(MIN_POSITION_LIMIT.address),
                current(MAX_POSITION_LIMIT.address),
            ) {
                (true, Some(min), Some(max)) => (min, max),
                _ => return Ok(()),
            }
        }
    };
    if value < min || value > max {
        return Err(WriteError::ExceedsLimit {
            register: register.name,
            value,
            min,
            max,
        });
    }
    Ok(())
}

/// A Write that [`ServoModel::check_write`] accepted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CheckedWrite<'d> {
    address: u16,
    data: &'d [u8],
    registers: &'static [Register],
}

impl<'d> CheckedWrite<'d> {
    /// The first address written.
    pub fn address(&self) -> u16 {
        self.address
    }

    /// The registers written, in address order (the whole write is covered by them).
    pub fn registers(&self) -> &'static [Register] {
        self.registers
    }

    /// Whether any byte lands in EEPROM: refused with status 7 while torque is on.
    pub fn touches_eeprom(&self) -> bool {
        self.registers.iter().any(Register::is_eeprom)
    }

    /// Each register with the value written to it.
    pub fn values(&self) -> impl Iterator<Item = (&'static Register, i32)> + use<'d> {
        let this = *self;
        // Decoding cannot fail here: check_write decoded every register already.
        self.registers
            .iter()
            .filter_map(move |r| r.decode(this.bytes_of(r)).ok().map(|v| (r, v)))
    }

    /// The bytes of `register` inside this write (empty if it is not one of them).
    fn bytes_of(&self, register: &Register) -> &'d [u8] {
        let offset = usize::from(register.address.wrapping_sub(self.address));
        self.data
            .get(offset..offset + register.len())
            .unwrap_or(&[])
    }
}

// ---------------------------------------------------------------------------------------------
// Enumerated values
// ---------------------------------------------------------------------------------------------

/// Operating Mode (11).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum OperatingMode {
    /// 0: current (torque) control; position and velocity are not controlled.
    Current,
    /// 1: velocity control.
    Velocity,
    /// One turn, bounded by Min/Max Position Limit.
    Position,
    /// Multi-turn, ±1,048,575 pulses; position limits ignored.
    ExtendedPosition,
    /// Multi-turn with current limiting (grippers); position limits ignored.
    CurrentBasedPosition,
    /// 16: PWM (voltage) control.
    Pwm,
}

impl OperatingMode {
    /// Every mode, in raw-value order.
    pub const ALL: [OperatingMode; 6] = [
        OperatingMode::Current,
        OperatingMode::Velocity,
        OperatingMode::Position,
        OperatingMode::ExtendedPosition,
        OperatingMode::CurrentBasedPosition,
        OperatingMode::Pwm,
    ];

    /// The Operating Mode (11) value.
    pub const fn raw(self) -> u8 {
        match self {
            OperatingMode::Current => 0,
            OperatingMode::Velocity => 1,
            OperatingMode::Position => 3,
            OperatingMode::ExtendedPosition => 4,
            OperatingMode::CurrentBasedPosition => 5,
            OperatingMode::Pwm => 16,
        }
    }

    /// The mode of an Operating Mode (11) value, if it is one.
    pub const fn from_raw(raw: u8) -> Option<Self> {
        match raw {
            0 => Some(OperatingMode::Current),
            1 => Some(OperatingMode::Velocity),
            3 => Some(OperatingMode::Position),
            4 => Some(OperatingMode::ExtendedPosition),
            5 => Some(OperatingMode::CurrentBasedPosition),
            16 => Some(OperatingMode::Pwm),
            _ => None,
        }
    }

    /// The snake_case name used in configuration files (as Interbotix spells them).
    pub const fn name(self) -> &'static str {
        match self {
            OperatingMode::Current => "current",
            OperatingMode::Velocity => "velocity",
            OperatingMode::Position => "position",
            OperatingMode::ExtendedPosition => "extended_position",
            OperatingMode::CurrentBasedPosition => "current_based_position",
            OperatingMode::Pwm => "pwm",
        }
    }

    /// The mode of a [`name`](Self::name), if it is one.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|mode| mode.name() == name)
    }
}

/// Baud Rate (8) codes in bits per second.
const BAUD_RATES: [u32; 8] = [
    9_600, 57_600, 115_200, 1_000_000, 2_000_000, 3_000_000, 4_000_000, 4_500_000,
];

/// The bit rate of a Baud Rate (8) code.
pub fn baud_rate_bps(code: u8) -> Option<u32> {
    BAUD_RATES.get(usize::from(code)).copied()
}

/// The Baud Rate (8) code of a bit rate, if the X-series supports it.
pub fn baud_rate_code(bps: u32) -> Option<u8> {
    BAUD_RATES
        .iter()
        .position(|&b| b == bps)
        .and_then(|i| u8::try_from(i).ok())
}

// ---------------------------------------------------------------------------------------------
// Unit conversions
// ---------------------------------------------------------------------------------------------

/// Pulses of one full turn (the encoder's resolution).
pub const PULSES_PER_REVOLUTION: i32 = 4096;
/// The pulse that is 0 rad (the middle of the one-turn range).
pub const CENTER_PULSE: i32 = 2048;
/// One pulse in radians (≈ 1.53 mrad).
pub const RADIANS_PER_PULSE: f64 = TAU / PULSES_PER_REVOLUTION as f64;
/// One Velocity unit (0.229 rev/min) in rad/s.
pub const RAD_PER_S_PER_VELOCITY_UNIT: f64 = 0.229 * TAU / 60.0;
/// One Current unit in amperes (2.69 mA).
pub const AMPS_PER_CURRENT_UNIT: f64 = 0.00269;

/// Rounds half away from zero; `None` when not finite or beyond `i32`. (`f64::round` needs
/// std.)
fn round_to_i32(x: f64) -> Option<i32> {
    if !x.is_finite() {
        return None;
    }
    let rounded = if x >= 0.0 { x + 0.5 } else { x - 0.5 };
    // Both bounds are exact in f64; `as` truncates towards zero, finishing the rounding.
    if rounded <= f64::from(i32::MIN) - 1.0 || rounded >= f64::from(i32::MAX) + 1.0 {
        return None;
    }
    Some(rounded as i32)
}

/// A position in pulses as radians, 2048 being 0 rad.
pub fn pulses_to_radians(pulses: i32) -> f64 {
    // In f64, so that no i32 input can overflow.
    (f64::from(pulses) - f64::from(CENTER_PULSE)) * RADIANS_PER_PULSE
}

/// Radians as the nearest pulse, 0 rad being 2048. No range check beyond `i32`: callers
/// bound it (one turn is 0..=4095, the extended modes ±1,048,575).
pub fn radians_to_pulses(radians: f64) -> Result<i32, ConversionError> {
    round_to_i32(radians / RADIANS_PER_PULSE)
        .and_then(|offset| offset.checked_add(CENTER_PULSE))
        .ok_or(ConversionError {
            value: radians,
            unit: "rad",
        })
}

/// Velocity units (0.229 rev/min) as rad/s.
pub fn velocity_units_to_rad_per_s(units: i32) -> f64 {
    f64::from(units) * RAD_PER_S_PER_VELOCITY_UNIT
}

/// rad/s as the nearest velocity unit (0.229 rev/min).
pub fn rad_per_s_to_velocity_units(rad_per_s: f64) -> Result<i32, ConversionError> {
    round_to_i32(rad_per_s / RAD_PER_S_PER_VELOCITY_UNIT).ok_or(ConversionError {
        value: rad_per_s,
        unit: "rad/s",
    })
}

/// Current units (2.69 mA) as amperes.
pub fn current_units_to_amps(units: i32) -> f64 {
    f64::from(units) * AMPS_PER_CURRENT_UNIT
}

/// Amperes as the nearest current unit (2.69 mA).
pub fn amps_to_current_units(amps: f64) -> Result<i32, ConversionError> {
    round_to_i32(amps / AMPS_PER_CURRENT_UNIT).ok_or(ConversionError {
        value: amps,
        unit: "A",
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn both<F: Fn(ServoModel)>(f: F) {
        ServoModel::ALL.into_iter().for_each(f);
    }

    #[test]
    fn documented_addresses_and_sizes() {
        // dynamixel.md's control table excerpt, on both models.
        let expected: &[(&str, u16, u8)] = &[
            ("Model Number", 0, 2),
            ("Return Delay Time", 9, 1),
            ("Operating Mode", 11, 1),
            ("Secondary ID", 12, 1),
            ("Homing Offset", 20, 4),
            ("Current Limit", 38, 2),
            ("Max Position Limit", 48, 4),
            ("Min Position Limit", 52, 4),
            ("Torque Enable", 64, 1),
            ("LED", 65, 1),
            ("Status Return Level", 68, 1),
            ("Hardware Error Status", 70, 1),
            ("Goal Current", 102, 2),
            ("Profile Acceleration", 108, 4),
            ("Profile Velocity", 112, 4),
            ("Goal Position", 116, 4),
            ("Moving", 122, 1),
            ("Present Current", 126, 2),
            ("Present Velocity", 128, 4),
            ("Present Position", 132, 4),
            ("Present Temperature", 146, 1),
        ];
        both(|model| {
            for &(name, address, size) in expected {
                let register = model
                    .register(name)
                    .unwrap_or_else(|| panic!("{model}: no {name}"));
                assert_eq!(
                    (register.address, register.size),
                    (address, size),
                    "{model} {name}"
                );
                assert_eq!(model.register_at(address), Some(register), "{model} {name}");
            }
        });
        assert_eq!((GOAL_POSITION.address, GOAL_POSITION.size), (116, 4));
        assert_eq!((PRESENT_POSITION.address, PRESENT_POSITION.size), (132, 4));
        assert_eq!(
            (TORQUE_ENABLE.address, RETURN_DELAY_TIME.default),
            (64, Some(250))
        );
        assert_eq!(
            (REALTIME_TICK.address, PRESENT_INPUT_VOLTAGE.address),
            (120, 144)
        );
    }

    #[test]
    fn tables_are_sorted_disjoint_and_well_formed() {
        both(|model| {
            let table = model.table();
            for pair in table.windows(2) {
                if let [a, b] = pair {
                    assert!(
                        a.end() <= u32::from(b.address),
                        "{model}: {} overlaps {}",
                        a.name,
                        b.name
                    );
                }
            }
            for r in table {
                assert!(matches!(r.size, 1 | 2 | 4), "{}", r.name);
                assert!(r.min <= r.max, "{}", r.name);
                let (lo, hi) = representable(r.size, r.signed);
                assert!(
                    lo <= r.min && r.max <= hi,
                    "{} range does not fit its bytes",
                    r.name
                );
                if let Some(default) = r.default
                    && r.is_writable()
                {
                    assert_eq!(r.check(default), Ok(()), "{model} {} default", r.name);
                }
                assert_eq!(r.is_eeprom(), r.address < 64, "{}", r.name);
                assert_eq!(model.register(r.name), Some(r), "names are unique");
            }
            assert_eq!(table.last().map(|r| r.end() > 147), Some(true));
        });
    }

    #[test]
    fn model_numbers_and_names() {
        assert_eq!(ServoModel::Xm430W350.model_number(), 0x03FC);
        assert_eq!(ServoModel::Xm540W270.model_number(), 0x0460);
        both(|model| {
            assert_eq!(
                ServoModel::from_model_number(model.model_number()),
                Some(model)
            );
            assert_eq!(
                model.model_number_register().default,
                Some(i32::from(model.model_number()))
            );
            assert_eq!(ServoModel::parse(model.name()), Ok(model));
            assert_eq!(model.name().parse::<ServoModel>(), Ok(model));
        });
        assert_eq!(ServoModel::from_model_number(1030), None);
        assert_eq!(ServoModel::parse("xm430_w350"), Ok(ServoModel::Xm430W350));
        assert_eq!(ServoModel::parse("XM540-W270-R"), Ok(ServoModel::Xm540W270));
        assert_eq!(ServoModel::parse("XM430-W350-T"), Ok(ServoModel::Xm430W350));
        for bad in ["XM430-W210", "XM430-W350-TT", "XM430", "", "XM540-W270X"] {
            assert!(ServoModel::parse(bad).is_err(), "{bad}");
        }
        let error = ServoModel::parse("XH430-V350").unwrap_err();
        assert_eq!(error.name.as_str(), "XH430-V350");
        assert!(format!("{error}").contains("XH430-V350"));
        // Very long names are cut, not refused with a panic.
        let long = "é".repeat(100);
        assert!(ServoModel::parse(&long).unwrap_err().name.len() <= MODEL_NAME_CAPACITY);
    }

    #[test]
    fn per_model_ranges() {
        let xm430 = ServoModel::Xm430W350;
        let xm540 = ServoModel::Xm540W270;
        assert_eq!(
            (xm430.current_limit().max, xm430.current_limit().default),
            (1193, Some(1193))
        );
        assert_eq!(
            (xm540.current_limit().max, xm540.current_limit().default),
            (2047, Some(2047))
        );
        assert_eq!(
            (xm430.goal_current().min, xm430.goal_current().max),
            (-1193, 1193)
        );
        assert_eq!(
            (xm540.goal_current().min, xm540.goal_current().max),
            (-2047, 2047)
        );
        assert_eq!(xm430.velocity_limit().default, Some(200));
        assert_eq!(xm540.velocity_limit().default, Some(128));
        assert!(xm430.current_limit().check(1500).is_err());
        assert_eq!(xm540.current_limit().check(1500), Ok(()));
        // Dual-joint bit exists on the X540 only.
        assert!(xm430.drive_mode().check(0x02).is_err());
        assert_eq!(xm540.drive_mode().check(0x03), Ok(()));
        assert_eq!(xm430.drive_mode().check(0x05), Ok(()));
        assert_eq!(
            xm540.register_at(56).map(|r| r.name),
            Some("External Port Mode 1")
        );
        assert_eq!(xm430.register_at(56), None);
        assert_eq!(
            xm430.register("velocity_limit"),
            Some(xm430.velocity_limit())
        );
    }

    #[test]
    fn per_model_registers_come_from_the_table() {
        both(|model| {
            let answers = [
                model.model_number_register(),
                model.drive_mode(),
                model.current_limit(),
                model.velocity_limit(),
                model.goal_current(),
            ];
            for (register, base) in answers.into_iter().zip(PER_MODEL) {
                assert_eq!(model.register_at(base.address), Some(register), "{model}");
                assert_eq!(register.name, base.name, "{model}");
            }
            // The model's facts, as its table holds them.
            assert_eq!(
                model.model_number_register().default,
                Some(i32::from(model.model_number()))
            );
            assert!(well_formed(model.table()), "{model}");
        });
    }

    #[test]
    fn signed_decode() {
        assert_eq!(PRESENT_CURRENT.decode(&[0xFF, 0xFF]), Ok(-1));
        assert_eq!(PRESENT_VELOCITY.decode(&[0xFE, 0xFF, 0xFF, 0xFF]), Ok(-2));
        assert_eq!(PRESENT_POSITION.decode(&[0x1F, 0x08, 0, 0]), Ok(2079));
        assert_eq!(PRESENT_POSITION.decode(&[0, 0, 0, 0x80]), Ok(i32::MIN));
        assert_eq!(HOMING_OFFSET.decode(&[0x00, 0xF0, 0xFF, 0xFF]), Ok(-4096));
        assert_eq!(BUS_WATCHDOG.decode(&[0xFF]), Ok(-1));
        assert_eq!(GOAL_PWM.decode(&[0x8B, 0xFC]), Ok(-885));
        // Unsigned registers do not sign-extend.
        assert_eq!(PRESENT_INPUT_VOLTAGE.decode(&[0xFF, 0xFF]), Ok(65535));
        assert_eq!(HARDWARE_ERROR_STATUS.decode(&[0x80]), Ok(128));
        assert_eq!(
            PROFILE_VELOCITY.decode(&[0, 0, 0, 0x80]),
            Err(RegisterError::Unrepresentable {
                register: "Profile Velocity",
                raw: 0x8000_0000
            })
        );
        assert_eq!(
            MODEL_INFORMATION.decode_raw(&[1, 2, 3, 0xF4]),
            Ok(0xF403_0201)
        );
        // Wrong lengths are errors, never panics.
        for bytes in [&[][..], &[1][..], &[1, 2, 3][..], &[1, 2, 3, 4, 5][..]] {
            assert!(PRESENT_POSITION.decode(bytes).is_err());
        }
    }

    #[test]
    fn encode_round_trips_and_refuses_what_does_not_fit() {
        let mut buf = [0u8; 6];
        assert_eq!(GOAL_POSITION.encode(512, &mut buf), Ok(4));
        assert_eq!(buf[..4], [0x00, 0x02, 0x00, 0x00]);
        assert_eq!(GOAL_CURRENT_BASE.encode(-1, &mut buf), Ok(2));
        assert_eq!(buf[..2], [0xFF, 0xFF]);
        assert_eq!(BUS_WATCHDOG.encode(-1, &mut buf), Ok(1));
        for value in [-1_048_575, -1, 0, 1, 2048, 1_048_575] {
            let bytes = GOAL_POSITION.to_bytes(value).unwrap();
            assert_eq!(GOAL_POSITION.decode(&bytes), Ok(value));
        }
        assert!(matches!(
            TORQUE_ENABLE.encode(256, &mut buf),
            Err(RegisterError::DoesNotFit { .. })
        ));
        assert!(matches!(
            TORQUE_ENABLE.encode(-1, &mut buf),
            Err(RegisterError::DoesNotFit { .. })
        ));
        assert!(matches!(
            GOAL_POSITION.encode(1, &mut buf[..3]),
            Err(RegisterError::Length { .. })
        ));
        assert!(matches!(
            GOAL_POSITION.encode_checked(2_000_000, &mut buf),
            Err(RegisterError::OutOfRange { .. })
        ));
    }

    #[test]
    fn range_check_errors_name_register_value_and_range() {
        let error = RETURN_DELAY_TIME.check(255).unwrap_err();
        assert_eq!(
            error,
            RegisterError::OutOfRange {
                register: "Return Delay Time",
                value: 255,
                min: 0,
                max: 254
            }
        );
        let text = format!("{error}");
        assert!(
            text.contains("Return Delay Time") && text.contains("255") && text.contains("0..=254"),
            "{text}"
        );
        assert!(matches!(
            OPERATING_MODE.check(2),
            Err(RegisterError::NotAllowed { value: 2, .. })
        ));
        for mode in OperatingMode::ALL {
            assert_eq!(OPERATING_MODE.check(i32::from(mode.raw())), Ok(()));
        }
        assert!(matches!(
            SHUTDOWN.check(0x02),
            Err(RegisterError::InvalidBits {
                value: 2,
                mask: 0x3D,
                ..
            })
        ));
        assert_eq!(SHUTDOWN.check(0x34), Ok(()));
        assert!(HOMING_OFFSET.check(-1_044_480).is_err());
        assert_eq!(HOMING_OFFSET.check(-1_044_479), Ok(()));
        assert_eq!(SECONDARY_ID.check(255), Ok(()));
        assert!(ID.check(253).is_err());
    }

    #[test]
    fn eeprom_ram_split() {
        both(|model| {
            for r in model.table() {
                assert_eq!(r.area == Area::Eeprom, r.address < RAM_START, "{}", r.name);
            }
        });
        assert_eq!(SHUTDOWN.area, Area::Eeprom);
        assert_eq!(TORQUE_ENABLE.area, Area::Ram);
        let model = ServoModel::Xm540W270;
        assert!(
            model
                .check_write(ID.address, &[5])
                .unwrap()
                .touches_eeprom()
        );
        assert!(
            !model
                .check_write(GOAL_POSITION.address, &[0, 8, 0, 0])
                .unwrap()
                .touches_eeprom()
        );
    }

    #[test]
    fn write_spanning_registers() {
        let model = ServoModel::Xm430W350;
        // Profile Acceleration + Profile Velocity + Goal Position in one write (108..120).
        let mut data = [0u8; 12];
        PROFILE_ACCELERATION.encode(10, &mut data[0..]).unwrap();
        PROFILE_VELOCITY.encode(100, &mut data[4..]).unwrap();
        GOAL_POSITION.encode(-300, &mut data[8..]).unwrap();
        let write = model.check_write(108, &data).unwrap();
        let names: Vec<_> = write.registers().iter().map(|r| r.name).collect();
        assert_eq!(
            names,
            ["Profile Acceleration", "Profile Velocity", "Goal Position"]
        );
        let values: Vec<_> = write.values().map(|(r, v)| (r.address, v)).collect();
        assert_eq!(values, [(108, 10), (112, 100), (116, -300)]);

        // Torque Enable + LED: 64 and 65 are adjacent.
        assert_eq!(
            model.check_write(64, &[1, 1]).map(|w| w.registers().len()),
            Ok(2)
        );
        // 65..=67: LED then the undefined bytes 66 and 67.
        let error = model.check_write(65, &[1, 0, 0]).unwrap_err();
        assert_eq!(
            (error, error.status_error()),
            (WriteError::Undefined { address: 66 }, 7)
        );
    }

    #[test]
    fn write_errors_map_to_status_numbers() {
        let model = ServoModel::Xm540W270;
        let split = model.check_write(116, &[0, 8]).unwrap_err();
        assert_eq!(
            split,
            WriteError::SplitsRegister {
                register: "Goal Position",
                address: 116,
                size: 4
            }
        );
        assert_eq!(split.status_error(), STATUS_ERROR_DATA_LENGTH);
        // Starting inside a register splits it too.
        assert_eq!(
            model
                .check_write(117, &[0, 0, 0])
                .unwrap_err()
                .status_error(),
            5
        );
        // Spilling over the end of Goal Position into Realtime Tick (read-only).
        assert_eq!(
            model.check_write(116, &[0, 8, 0, 0, 0, 0]).unwrap_err(),
            WriteError::ReadOnly {
                register: "Realtime Tick",
                address: 120
            }
        );
        let read_only = model.check_write(132, &[0, 0, 0, 0]).unwrap_err();
        assert_eq!((read_only.status_error(), STATUS_ERROR_ACCESS), (7, 7));
        let range = model.check_write(64, &[2]).unwrap_err();
        assert_eq!(range.status_error(), STATUS_ERROR_DATA_RANGE);
        assert!(matches!(
            range,
            WriteError::Value(RegisterError::OutOfRange {
                register: "Torque Enable",
                ..
            })
        ));
        assert_eq!(
            model.check_write(14, &[0]).unwrap_err(),
            WriteError::Undefined { address: 14 }
        );
        assert_eq!(
            model.check_write(1000, &[0]).unwrap_err(),
            WriteError::Undefined { address: 1000 }
        );
        assert_eq!(model.check_write(64, &[]).unwrap_err().status_error(), 5);
        // An unsigned 4-byte register fed the top bit is a range error, not a panic.
        assert_eq!(
            model
                .check_write(112, &[0, 0, 0, 0x80])
                .unwrap_err()
                .status_error(),
            4
        );
        // Address near u16::MAX with a long payload.
        assert!(model.check_write(u16::MAX, &[0; 300]).is_err());
    }

    #[test]
    fn limits_held_in_other_registers() {
        let model = ServoModel::Xm540W270;
        let state = |address: u16| match address {
            38 => Some(300),  // Current Limit
            11 => Some(3),    // Position mode
            52 => Some(841),  // Min Position Limit
            48 => Some(2867), // Max Position Limit
            _ => None,
        };
        let goal_current = model.goal_current().to_bytes(-301).unwrap();
        let error = model
            .check_write_against(102, &goal_current, state)
            .unwrap_err();
        assert_eq!(
            error,
            WriteError::ExceedsLimit {
                register: "Goal Current",
                value: -301,
                min: -300,
                max: 300
            }
        );
        assert_eq!(error.status_error(), STATUS_ERROR_DATA_RANGE);
        assert!(
            model
                .check_write_against(102, &model.goal_current().to_bytes(300).unwrap(), state)
                .is_ok()
        );
        let below = GOAL_POSITION.to_bytes(840).unwrap();
        assert_eq!(
            model
                .check_write_against(116, &below, state)
                .unwrap_err()
                .status_error(),
            STATUS_ERROR_DATA_RANGE
        );
        // Without servo state only the fixed range applies.
        assert!(model.check_write(116, &below).is_ok());
        // Outside Position mode the position limits do not apply.
        let extended = |address: u16| {
            if address == 11 {
                Some(4)
            } else {
                state(address)
            }
        };
        assert!(
            model
                .check_write_against(116, &GOAL_POSITION.to_bytes(-5000).unwrap(), extended)
                .is_ok()
        );
    }

    #[test]
    fn overlapping_registers_for_reads() {
        let model = ServoModel::Xm430W350;
        let names: Vec<_> = model
            .registers_overlapping(126, 10)
            .iter()
            .map(|r| r.name)
            .collect();
        assert_eq!(
            names,
            ["Present Current", "Present Velocity", "Present Position"]
        );
        assert_eq!(
            model.registers_overlapping(133, 1).first().map(|r| r.name),
            Some("Present Position")
        );
        assert!(model.registers_overlapping(14, 6).is_empty());
        assert!(model.registers_overlapping(5000, 10).is_empty());
        assert!(model.registers_overlapping(0, 0).is_empty());
        assert_eq!(
            model.registers_overlapping(0, usize::MAX).len(),
            model.table().len()
        );
    }

    #[test]
    fn unit_conversions() {
        assert_eq!(pulses_to_radians(2048), 0.0);
        assert!((pulses_to_radians(3072) - core::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!((pulses_to_radians(0) + core::f64::consts::PI).abs() < 1e-12);
        assert_eq!(radians_to_pulses(0.0), Ok(2048));
        assert_eq!(radians_to_pulses(-core::f64::consts::PI), Ok(0));
        assert_eq!(radians_to_pulses(RADIANS_PER_PULSE * 0.49), Ok(2048));
        assert_eq!(radians_to_pulses(-RADIANS_PER_PULSE * 0.51), Ok(2047));
        for pulses in [0, 1, 841, 2048, 2867, 4095, -1_048_575, 1_048_575] {
            assert_eq!(radians_to_pulses(pulses_to_radians(pulses)), Ok(pulses));
        }
        assert!(radians_to_pulses(f64::NAN).is_err());
        assert!(radians_to_pulses(f64::INFINITY).is_err());
        assert!(radians_to_pulses(1e12).is_err());
        // 1 unit = 0.229 rev/min ≈ 0.02398 rad/s; 1023 units ≈ 234 rev/min.
        assert!((velocity_units_to_rad_per_s(1) - 0.023_980_823).abs() < 1e-8);
        assert_eq!(
            rad_per_s_to_velocity_units(velocity_units_to_rad_per_s(-131)),
            Ok(-131)
        );
        assert!((current_units_to_amps(1193) - 3.209_17).abs() < 1e-9);
        assert_eq!(amps_to_current_units(1.0), Ok(372));
        assert!(amps_to_current_units(f64::NAN).is_err());
        assert_eq!(Unit::Pulse.si_scale(), Some(RADIANS_PER_PULSE));
        assert_eq!(Unit::Raw.si_scale(), None);
    }

    proptest::proptest! {
        #[test]
        fn any_write_is_answered_without_panicking(
            address in 0u16..200,
            data in proptest::collection::vec(proptest::num::u8::ANY, 0..40),
            far in proptest::bool::ANY,
        ) {
            let address = if far { u16::MAX - address } else { address };
            for model in ServoModel::ALL {
                if let Ok(write) = model.check_write(address, &data) {
                    // An accepted write is covered exactly by whole writable registers.
                    let covered: usize = write.registers().iter().map(Register::len).sum();
                    proptest::prop_assert_eq!(covered, data.len());
                    proptest::prop_assert_eq!(write.values().count(), write.registers().len());
                    proptest::prop_assert!(write.registers().iter().all(Register::is_writable));
                }
                let _ = model.registers_overlapping(address, data.len());
            }
        }

        #[test]
        fn encode_then_decode_is_identity(index in 0usize..64, value in proptest::num::i32::ANY) {
            for model in ServoModel::ALL {
                if let Some(register) = model.table().get(index % model.table().len()) {
                    let mut buf = [0u8; 4];
                    if let Ok(size) = register.encode(value, &mut buf) {
                        proptest::prop_assert_eq!(register.decode(&buf[..size]), Ok(value));
                    }
                }
            }
        }
    }

    #[test]
    fn enumerations() {
        for mode in OperatingMode::ALL {
            assert_eq!(OperatingMode::from_raw(mode.raw()), Some(mode));
            assert_eq!(OperatingMode::parse(mode.name()), Some(mode));
        }
        assert_eq!(OperatingMode::from_raw(2), None);
        assert_eq!(baud_rate_code(1_000_000), Some(3));
        assert_eq!(baud_rate_bps(3), Some(1_000_000));
        assert_eq!(baud_rate_bps(8), None);
        assert_eq!(baud_rate_code(1_500_000), None);
    }
}
