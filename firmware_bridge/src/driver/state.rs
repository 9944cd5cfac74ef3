//! What the driver hands back: servo state, ping info, acknowledgements, raw readings.

use crate::control_table::{PRESENT_CURRENT, PRESENT_POSITION, PRESENT_VELOCITY};

// The state block is read as one range: the three registers must be contiguous, in this
// order, with these widths (current i16, velocity i32, position i32).
const _: () = assert!(
    PRESENT_CURRENT.size == 2
        && PRESENT_VELOCITY.size == 4
        && PRESENT_POSITION.size == 4
        && PRESENT_VELOCITY.address == PRESENT_CURRENT.address + 2
        && PRESENT_POSITION.address == PRESENT_VELOCITY.address + 4
);

/// Which instruction a group read uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum SyncReadMode {
    /// Sync Read: one status packet per servo. A missing servo costs only its own reply.
    #[default]
    Plain,
    /// Fast Sync Read: one status packet for all servos (shorter on the wire), but a
    /// damaged or missing part fails every servo for that cycle.
    Fast,
}

impl SyncReadMode {
    /// Whether this is the Fast Sync Read.
    pub const fn is_fast(self) -> bool {
        matches!(self, Self::Fast)
    }
}

/// One servo's present current, velocity and position, read in one transaction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ServoState {
    /// The servo read.
    pub id: u8,
    /// Present Current (126), 2.69 mA per unit on the X series.
    pub current_raw: i16,
    /// Present Velocity (128), 0.229 rpm per unit.
    pub velocity_raw: i32,
    /// Present Position (132), 4096 pulses per turn.
    pub position_raw: i32,
    /// The servo raised its hardware alert: the values are valid, but read Hardware Error
    /// Status ([`Driver::hardware_error_status`](super::Driver::hardware_error_status)).
    pub alert: bool,
}

impl ServoState {
    /// First address of the state block (Present Current, 126).
    pub const ADDRESS: u16 = PRESENT_CURRENT.address;
    /// Bytes of the state block: current (2) + velocity (4) + position (4).
    pub const LENGTH: usize = (PRESENT_POSITION.end() - PRESENT_CURRENT.address as u32) as usize;

    /// Decodes the state block; `None` unless `data` is exactly [`Self::LENGTH`] bytes.
    pub fn decode(id: u8, data: &[u8], alert: bool) -> Option<Self> {
        let &[c0, c1, v0, v1, v2, v3, p0, p1, p2, p3] =
            <&[u8; Self::LENGTH]>::try_from(data).ok()?;
        Some(Self {
            id,
            current_raw: i16::from_le_bytes([c0, c1]),
            velocity_raw: i32::from_le_bytes([v0, v1, v2, v3]),
            position_raw: i32::from_le_bytes([p0, p1, p2, p3]),
            alert,
        })
    }
}

/// A servo's answer to Ping.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct PingInfo {
    /// Model Number (1020 = XM430-W350, 1120 = XM540-W270).
    pub model_number: u16,
    /// Firmware version.
    pub firmware: u8,
    /// The servo's hardware alert bit.
    pub alert: bool,
}

/// A servo confirmed a request with a status packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Ack {
    /// The servo's hardware alert bit: the request was carried out, but the servo is in its
    /// alert state; read Hardware Error Status to learn why.
    pub alert: bool,
}

/// `N` bytes read from one servo by a group read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Reading<const N: usize> {
    /// The servo read.
    pub id: u8,
    /// The bytes read, in address order.
    pub data: [u8; N],
    /// The servo's hardware alert bit (the data is valid).
    pub alert: bool,
}
