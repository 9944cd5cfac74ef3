//! # Dynamixel over CAN FD: the midmoe bridge framing
//!
//! No public Dynamixel-over-CAN framing exists; this one is ours. A *bridge board* sits between
//! a CAN FD bus and one or more Dynamixel buses (one per arm, each on its own UART). The host
//! sends every Dynamixel instruction packet as one *message*; the bridge writes it to the UART
//! unchanged, cuts each status packet out of the UART byte stream and sends it back as one
//! message. The bridge is a transparent tunnel: it never checks a CRC, never removes byte
//! stuffing and never interprets an instruction. The host's codec does all of that.
//!
//! ## CAN identifier (29-bit extended)
//!
//! | bits  | field     | value                                                        |
//! |-------|-----------|--------------------------------------------------------------|
//! | 28–21 | marker    | `0xD7`: a midmoe bridge frame                                |
//! | 20–18 | kind      | `0` control, `1` error, `2` data; `3`–`7` reserved           |
//! | 17    | direction | `0` host → bridge, `1` bridge → host                         |
//! | 16–9  | bus id    | which Dynamixel bus behind the bridge (0–255), one per arm   |
//! | 8–0   | reserved  | `0`                                                          |
//!
//! `id = 0xD7 << 21 | kind << 18 | direction << 17 | bus << 9`. For bus 0: data host → bridge
//! `0x1AE8_0000`, data bridge → host `0x1AEA_0000`, error `0x1AE6_0000`, control request
//! `0x1AE0_0000`, control answer `0x1AE2_0000`; each further bus adds `0x200`.
//!
//! A frame whose identifier does not decode — an 11-bit identifier, a remote frame, another
//! marker, a reserved kind, non-zero reserved bits — is not ours and is ignored, so the framing
//! can share a CAN bus with other traffic. Lower identifiers win arbitration: control beats
//! error beats data. A receiver takes only its own direction and bus id.
//!
//! ## Data messages (kind 2)
//!
//! One Dynamixel packet per message, cut into up to 128 *segments*, one per frame:
//!
//! | byte | first segment (index 0)         | later segments          |
//! |------|---------------------------------|-------------------------|
//! | 0    | `seq`                           | `seq`                   |
//! | 1    | `LAST << 7 \| index`            | `LAST << 7 \| index`    |
//! | 2–3  | message length, u16 LE          | —                       |
//! | rest | up to 60 message bytes          | up to 62 message bytes  |
//!
//! - `seq` numbers the messages of one stream (one direction of one bus): the sender adds one
//!   per message, wrapping 255 → 0, and every segment of a message carries the same value.
//!   Receivers do not require consecutive messages to have consecutive numbers, so a peer may
//!   restart anywhere.
//! - `index` counts the segments 0, 1, 2, …; `LAST` (bit 7) marks the final one. The largest
//!   message is 60 + 127 × 62 = 7934 bytes ([`MAX_MESSAGE_LEN`]); a Protocol 2.0 packet may
//!   declare more, but real ones are far smaller (the 80-byte Fast Sync Read reply of a
//!   9-servo arm takes two frames, a 59-byte Sync Write one).
//! - Every segment except the last has a full 64-byte payload. The last is padded with `0x00`
//!   to the smallest CAN FD payload length that holds it (0–8, 12, 16, 20, 24, 32, 48, 64) and
//!   must have exactly that length.
//! - The receiver reassembles strictly in order. A missing, reordered or repeated segment, a
//!   segment with a foreign `seq` while a message is open (the first segment of the next
//!   message included), a payload length that disagrees with the declared message length, or a
//!   message longer than the receiver's buffer discards the partial message and yields one
//!   [`CanFramingError`]; the remaining segments of the offending message are then dropped
//!   silently, as is a repeat of the last segment of a message already delivered. Any other
//!   later segment with no open message is [`CanFramingError::MissingStart`]. The next first
//!   segment starts afresh. (A repeated *single-frame* message cannot be told from a new one
//!   and is delivered twice; CAN's double reception is rare, and a doubled status packet
//!   reaches the host's driver as a stray reply.)
//! - The framing never retransmits: CAN already retransmits each frame until acknowledged, and a
//!   lost message reaches the host's driver as a Dynamixel timeout, which retries the
//!   transaction.
//!
//! ## Error frames (kind 1, bridge → host only)
//!
//! | byte | field                                      |
//! |------|--------------------------------------------|
//! | 0    | code                                       |
//! | 1    | `seq` of the message concerned            |
//! | 2–3  | detail, u16 LE                             |
//!
//! | code | meaning ([`BridgeFault`])                                         | `seq`               | detail           |
//! |------|-------------------------------------------------------------------|---------------------|------------------|
//! | 1    | bus timeout: the UART went idle mid-packet, the packet is dropped | bridge → host, used | bytes received   |
//! | 2    | UART framing error (bad stop bit)                                  | bridge → host, used | 0                |
//! | 3    | UART overrun (bytes lost)                                          | bridge → host, used | 0                |
//! | 4    | UART parity error                                                  | bridge → host, used | 0                |
//! | 5    | UART noise                                                         | bridge → host, used | 0                |
//! | 6    | status packet longer than the bridge's buffer, skipped            | bridge → host, used | LEN + 7, saturated |
//! | 7    | the bridge rejected the host's frames                              | host → bridge       | [`CanFramingError::code`] |
//! | 8    | the UART refused to transmit the host's packet                     | host → bridge       | 0                |
//!
//! A UART-side error uses up one bridge → host `seq`, as the lost status packet would have. A
//! host-side error names the host's message, so the host ignores one about a message older than
//! its last (the answer to a transaction it has already given up on).
//!
//! ## Control frames (kind 0)
//!
//! The host sends `[opcode, arguments…]`; the bridge answers on the same bus with
//! `[opcode | 0x80, status]`, status `0` done, `1` refused (the UART cannot do it), `2`
//! malformed (unknown opcode or short arguments).
//!
//! | opcode | request   | arguments         | effect                                                         |
//! |--------|-----------|-------------------|----------------------------------------------------------------|
//! | `0x01` | reset     | —                 | drop partial messages both ways and any half-received UART packet |
//! | `0x02` | set baud  | u32 LE, bits/s    | reconfigure the UART (and drop a half-received UART packet)    |
//!
//! Error and control payloads may be longer than their fields: trailing bytes are padding.
//!
//! ## Classic CAN
//!
//! There is no classic CAN (8-byte) fallback: a full segment needs a 64-byte payload, and
//! 6-byte segments would cap a message at 766 bytes and a Sync Read of an arm at a dozen
//! frames. A frame of at most 8 bytes means the same whether it travels as a classic or an FD
//! frame, so receivers take both (the `socketcan` crate, for one, makes short frames classic
//! unless told otherwise); the host transport always sends FD frames with bit-rate switching.
//!
//! ## The bridge's UART side
//!
//! The bridge finds status packets by their header: it skips bytes until `FF FF FD 00`, reads
//! ID and LEN (u16 LE), and takes LEN + 7 bytes in all. Byte stuffing guarantees that a
//! packet's body never contains the header, so no CRC check is needed to stay in step. The
//! firmware reports an inter-byte gap (the Dynamixel rule is 1.5 ms, or the UART's idle-line
//! interrupt) with [`Bridge::uart_idle`]: a half-received packet is then reported as a bus
//! timeout. UART faults reported with [`Bridge::uart_fault`] drop the packet in progress.

// Panic freedom on any input is a requirement of this module tree (it runs on the bridge
// board), so the constructs that can panic are refused outside tests.
#![cfg_attr(
    not(test),
    deny(
        clippy::indexing_slicing,
        clippy::unwrap_used,
        clippy::expect_used,
        clippy::panic,
        clippy::arithmetic_side_effects
    )
)]

mod bridge;
mod framing;

pub use bridge::{Bridge, BridgeError, CanSendError, HostEvent, UartTx};
pub use framing::{
    AckStatus, BusId, CanFdFrame, Control, ControlAck, Direction, ErrorFrame, FrameId, Kind,
    MAX_MESSAGE_LEN, MAX_PAYLOAD, MAX_SEGMENTS, Reassembler, Segmenter, extended_parts, padded_len,
};

/// Why a CAN frame (or a message of frames) was rejected, or what the bridge reported.
///
/// Every variant that concerns a message names its `seq` so a log line can be matched with the
/// frames on the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CanFramingError {
    /// The payload is shorter than its header (2 bytes, 4 for a first segment, 4 for an error
    /// frame, 1 for a control frame, 2 for a control answer).
    #[error("{len}-byte payload is shorter than its header")]
    TooShort {
        /// Payload bytes received.
        len: usize,
    },
    /// A later segment arrived with no message open: its first segment was lost.
    #[error("segment {index} of message {seq} arrived without its first segment")]
    MissingStart {
        /// The message's sequence number.
        seq: u8,
        /// The segment's index.
        index: u8,
    },
    /// A segment arrived ahead of its turn: one is missing or the frames were reordered.
    #[error("message {seq}: expected segment {expected}, got {got}")]
    OutOfOrder {
        /// The message's sequence number.
        seq: u8,
        /// The segment index due.
        expected: u8,
        /// The index received.
        got: u8,
    },
    /// A segment arrived again after the receiver had moved past it.
    #[error("message {seq}: segment {index} arrived twice")]
    Duplicate {
        /// The message's sequence number.
        seq: u8,
        /// The segment's index.
        index: u8,
    },
    /// A segment of another message arrived while message `expected` was still open.
    #[error("message {expected} is open, got a segment of message {got}")]
    SequenceMismatch {
        /// The open message's sequence number.
        expected: u8,
        /// The sequence number received.
        got: u8,
    },
    /// The segment's payload length disagrees with the declared message length (a short
    /// middle segment, a last segment too short or too long, a missing LAST flag).
    #[error(
        "message {seq}, segment {index}: a {len}-byte payload disagrees with the message length"
    )]
    LengthMismatch {
        /// The message's sequence number.
        seq: u8,
        /// The segment's index.
        index: u8,
        /// The segment's payload bytes.
        len: usize,
    },
    /// The message is longer than the receiver's buffer or than the framing can carry.
    #[error("a {len}-byte message exceeds the {max}-byte limit")]
    TooLong {
        /// The message's declared length, bytes.
        len: usize,
        /// The limit, bytes.
        max: usize,
    },
    /// A control frame with an unknown opcode, short arguments or an unknown answer status.
    #[error("malformed control frame (opcode {opcode:#04x})")]
    BadControl {
        /// The opcode byte received (or answered).
        opcode: u8,
    },
    /// The local CAN interface cannot build a frame with this payload (a classic-only device).
    #[error("the CAN interface cannot carry a {len}-byte frame")]
    FrameUnsupported {
        /// Payload bytes of the frame.
        len: usize,
    },
    /// The bridge board reported a fault with an error frame.
    #[error("bridge reported: {0}")]
    Bridge(BridgeFault),
}

impl CanFramingError {
    /// The one-byte reason code the bridge puts in a [`BridgeFault::HostFraming`] error frame.
    pub const fn code(&self) -> u8 {
        match self {
            Self::TooShort { .. } => 1,
            Self::MissingStart { .. } => 2,
            Self::OutOfOrder { .. } => 3,
            Self::Duplicate { .. } => 4,
            Self::SequenceMismatch { .. } => 5,
            Self::LengthMismatch { .. } => 6,
            Self::TooLong { .. } => 7,
            Self::BadControl { .. } => 8,
            Self::FrameUnsupported { .. } => 9,
            Self::Bridge(_) => 10,
        }
    }
}

/// A UART fault the bridge firmware reports with [`Bridge::uart_fault`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum UartFault {
    /// A byte had a bad stop bit (wrong baud rate, or a collision on the half-duplex line).
    Framing,
    /// The receiver overran: bytes were lost.
    Overrun,
    /// A parity error (only on a bus configured with parity).
    Parity,
    /// The line sampled noise inside a bit.
    Noise,
}

/// What a bridge error frame reports (see the error frame table in the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, thiserror::Error)]
pub enum BridgeFault {
    /// Bus timeout: the UART went idle after `received` bytes of a status packet.
    #[error("bus timeout after {received} bytes of a status packet")]
    UartTimeout {
        /// Bytes of the packet received before the gap.
        received: u16,
    },
    /// A UART receive fault; the packet in progress was dropped.
    #[error("UART {0:?} error")]
    Uart(UartFault),
    /// A status packet of `len` bytes (LEN + 7, saturated) did not fit the bridge's buffer.
    #[error("a {len}-byte status packet exceeds the bridge's buffer")]
    PacketTooLong {
        /// LEN + 7, saturated at `u16::MAX`.
        len: u16,
    },
    /// The bridge rejected the host's frames; `reason` is [`CanFramingError::code`].
    #[error("the bridge rejected the host's frames (reason {reason})")]
    HostFraming {
        /// [`CanFramingError::code`] of the rejection.
        reason: u8,
    },
    /// The UART refused to transmit the host's packet.
    #[error("the bridge's UART refused to transmit")]
    UartWrite,
    /// A code this version does not know (a newer bridge firmware).
    #[error("unknown bridge fault {code} (detail {detail})")]
    Unknown {
        /// The fault code received.
        code: u8,
        /// Its detail field.
        detail: u16,
    },
}

impl BridgeFault {
    /// The wire form: (code, detail).
    pub const fn to_wire(self) -> (u8, u16) {
        match self {
            Self::UartTimeout { received } => (1, received),
            Self::Uart(UartFault::Framing) => (2, 0),
            Self::Uart(UartFault::Overrun) => (3, 0),
            Self::Uart(UartFault::Parity) => (4, 0),
            Self::Uart(UartFault::Noise) => (5, 0),
            Self::PacketTooLong { len } => (6, len),
            Self::HostFraming { reason } => (7, reason as u16),
            Self::UartWrite => (8, 0),
            Self::Unknown { code, detail } => (code, detail),
        }
    }

    /// Decodes the wire form. Every code decodes: unknown ones become [`Self::Unknown`] so a
    /// newer bridge still gets its error through.
    pub const fn from_wire(code: u8, detail: u16) -> Self {
        match code {
            1 => Self::UartTimeout { received: detail },
            2 => Self::Uart(UartFault::Framing),
            3 => Self::Uart(UartFault::Overrun),
            4 => Self::Uart(UartFault::Parity),
            5 => Self::Uart(UartFault::Noise),
            6 => Self::PacketTooLong { len: detail },
            7 => Self::HostFraming {
                reason: detail as u8,
            },
            8 => Self::UartWrite,
            _ => Self::Unknown { code, detail },
        }
    }

    /// Whether the fault concerns a message from the host (its `seq` is the host's), rather
    /// than the bridge's UART side.
    pub const fn is_host_side(self) -> bool {
        matches!(self, Self::HostFraming { .. } | Self::UartWrite)
    }
}
