//! The framing's parts: identifiers, the frame value type, segmentation, reassembly, and the
//! error and control payloads. The specification is the documentation of [`crate::can`].

use embedded_can::{ExtendedId, Frame, Id};
use heapless::Vec;

use super::{BridgeFault, CanFramingError};

/// The largest CAN FD payload.
pub const MAX_PAYLOAD: usize = 64;
/// The most segments one message may have: the index field is 7 bits.
pub const MAX_SEGMENTS: usize = 128;
/// Header bytes of a first segment: seq, index/LAST, message length (u16 LE).
const FIRST_HEADER: usize = 4;
/// Header bytes of a later segment: seq, index/LAST.
const LATER_HEADER: usize = 2;
/// Message bytes in a first segment.
const FIRST_ROOM: usize = MAX_PAYLOAD - FIRST_HEADER;
/// Message bytes in a later segment.
const LATER_ROOM: usize = MAX_PAYLOAD - LATER_HEADER;
/// The longest message the framing can carry.
pub const MAX_MESSAGE_LEN: usize = FIRST_ROOM + (MAX_SEGMENTS - 1) * LATER_ROOM;

const LAST_FLAG: u8 = 0x80;
const INDEX_MASK: u8 = 0x7F;
/// What the last segment is padded with.
const PAD: u8 = 0x00;

const MARKER: u32 = 0xD7;
const MARKER_SHIFT: u32 = 21;
const KIND_SHIFT: u32 = 18;
const KIND_MASK: u32 = 0b111;
const DIRECTION_SHIFT: u32 = 17;
const BUS_SHIFT: u32 = 9;
const RESERVED_MASK: u32 = 0x1FF;
/// The largest 29-bit identifier (`ExtendedId::as_raw` is not `const`).
const EXTENDED_MAX: u32 = 0x1FFF_FFFF;

/// The smallest CAN FD payload length that holds `len` bytes, or `None` above 64.
pub const fn padded_len(len: usize) -> Option<usize> {
    match len {
        0..=8 => Some(len),
        9..=12 => Some(12),
        13..=16 => Some(16),
        17..=20 => Some(20),
        21..=24 => Some(24),
        25..=32 => Some(32),
        33..=48 => Some(48),
        49..=64 => Some(64),
        _ => None,
    }
}

/// The extended identifier and payload of a data frame; `None` for a standard identifier or a
/// remote frame, which are never ours.
pub fn extended_parts<F: Frame>(frame: &F) -> Option<(u32, &[u8])> {
    if frame.is_remote_frame() {
        return None;
    }
    match frame.id() {
        Id::Extended(id) => Some((id.as_raw(), frame.data())),
        Id::Standard(_) => None,
    }
}

/// Which Dynamixel bus behind the bridge (one per arm).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
pub struct BusId(u8);

impl BusId {
    /// Bus `id` (0..=255).
    pub const fn new(id: u8) -> Self {
        Self(id)
    }

    /// The bus number.
    pub const fn get(self) -> u8 {
        self.0
    }
}

impl core::fmt::Display for BusId {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{}", self.0)
    }
}

/// What a frame carries. The values are the wire codes; lower ones win arbitration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Kind {
    /// Control requests and their answers (reset, set baud).
    Control = 0,
    /// Bridge → host fault reports ([`ErrorFrame`]).
    Error = 1,
    /// Segments of a Dynamixel packet.
    Data = 2,
}

/// Which way a frame travels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Direction {
    /// From the host to the bridge board.
    HostToBridge = 0,
    /// From the bridge board to the host.
    BridgeToHost = 1,
}

/// A decoded 29-bit identifier of the framing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct FrameId {
    /// What the frame carries.
    pub kind: Kind,
    /// Which way it travels.
    pub direction: Direction,
    /// Which Dynamixel bus behind the bridge.
    pub bus: BusId,
}

impl FrameId {
    /// The identifier bits that route a frame (everything but the kind): a receiver's
    /// acceptance filter matches `to_raw()` under this mask.
    pub const ROUTE_MASK: u32 = !(KIND_MASK << KIND_SHIFT) & EXTENDED_MAX;

    /// The identifier of a frame of `kind` going `direction` on bus `bus`.
    pub const fn new(kind: Kind, direction: Direction, bus: BusId) -> Self {
        Self {
            kind,
            direction,
            bus,
        }
    }

    /// The 29-bit extended identifier.
    pub const fn to_raw(self) -> u32 {
        (MARKER << MARKER_SHIFT)
            | ((self.kind as u32) << KIND_SHIFT)
            | ((self.direction as u32) << DIRECTION_SHIFT)
            | ((self.bus.0 as u32) << BUS_SHIFT)
    }

    /// Decodes a raw extended identifier; `None` when it is not one of ours (another marker,
    /// a reserved kind or non-zero reserved bits), so foreign traffic is ignored.
    pub const fn from_raw(raw: u32) -> Option<Self> {
        if raw > EXTENDED_MAX || raw >> MARKER_SHIFT != MARKER || raw & RESERVED_MASK != 0 {
            return None;
        }
        let kind = match (raw >> KIND_SHIFT) & KIND_MASK {
            0 => Kind::Control,
            1 => Kind::Error,
            2 => Kind::Data,
            _ => return None,
        };
        let direction = if (raw >> DIRECTION_SHIFT) & 1 == 0 {
            Direction::HostToBridge
        } else {
            Direction::BridgeToHost
        };
        Some(Self {
            kind,
            direction,
            bus: BusId(((raw >> BUS_SHIFT) & 0xFF) as u8),
        })
    }

    /// As an `embedded_can` [`ExtendedId`] (for building frames).
    pub const fn extended_id(self) -> ExtendedId {
        // `to_raw` never sets a bit above 28, so `new` always succeeds; the fallback only
        // keeps this panic free.
        match ExtendedId::new(self.to_raw()) {
            Some(id) => id,
            None => ExtendedId::MAX,
        }
    }
}

/// An owned CAN (FD) frame: the value type the segmenter produces and the in-memory sockets
/// carry. It implements [`embedded_can::Frame`], so it converts to and from any HAL's frames.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CanFdFrame {
    id: Id,
    data: Vec<u8, MAX_PAYLOAD>,
}

impl CanFdFrame {
    /// A frame carrying `data` padded with `0x00` to a valid CAN FD length; `None` above 64
    /// bytes.
    pub fn new_padded(id: impl Into<Id>, data: &[u8]) -> Option<Self> {
        Self::from_parts(id.into(), &[], data)
    }

    /// The frame's raw 29-bit identifier, `None` for an 11-bit one.
    pub fn extended_raw(&self) -> Option<u32> {
        match self.id {
            Id::Extended(id) => Some(id.as_raw()),
            Id::Standard(_) => None,
        }
    }

    /// Copies any HAL frame; `None` for a remote frame or a payload over 64 bytes.
    pub fn from_frame<F: Frame>(frame: &F) -> Option<Self> {
        if frame.is_remote_frame() {
            return None;
        }
        Self::from_parts(frame.id(), &[], frame.data())
    }

    /// Builds a HAL frame with the same identifier and payload; `None` when the HAL cannot
    /// carry it (a classic-only frame type and more than 8 bytes).
    pub fn to_frame<F: Frame>(&self) -> Option<F> {
        F::new(self.id, &self.data)
    }

    fn from_parts(id: Id, header: &[u8], body: &[u8]) -> Option<Self> {
        let len = padded_len(header.len().checked_add(body.len())?)?;
        let mut data = Vec::new();
        data.extend_from_slice(header).ok()?;
        data.extend_from_slice(body).ok()?;
        data.resize(len, PAD).ok()?;
        Some(Self { id, data })
    }
}

impl Frame for CanFdFrame {
    fn new(id: impl Into<Id>, data: &[u8]) -> Option<Self> {
        Self::new_padded(id, data)
    }

    /// CAN FD has no remote frames.
    fn new_remote(_id: impl Into<Id>, _dlc: usize) -> Option<Self> {
        None
    }

    fn is_extended(&self) -> bool {
        matches!(self.id, Id::Extended(_))
    }

    fn is_remote_frame(&self) -> bool {
        false
    }

    fn id(&self) -> Id {
        self.id
    }

    /// The CAN FD data length code (0–15), as the `socketcan` crate reports it.
    fn dlc(&self) -> usize {
        match self.data.len() {
            len @ 0..=8 => len,
            12 => 9,
            16 => 10,
            20 => 11,
            24 => 12,
            32 => 13,
            48 => 14,
            _ => 15,
        }
    }

    fn data(&self) -> &[u8] {
        &self.data
    }
}

/// Cuts one message into frames.
///
/// ```
/// use firmware_bridge::can::{BusId, Direction, FrameId, Kind, Segmenter};
/// let id = FrameId::new(Kind::Data, Direction::HostToBridge, BusId::new(0));
/// let ping = [0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x03, 0x00, 0x01, 0x19, 0x4E];
/// let frames: Vec<_> = Segmenter::new(id, 7, &ping).unwrap().collect();
/// assert_eq!(frames.len(), 1);
/// ```
#[derive(Debug, Clone)]
pub struct Segmenter<'a> {
    id: Id,
    seq: u8,
    total: u16,
    rest: &'a [u8],
    index: u8,
    finished: bool,
}

impl<'a> Segmenter<'a> {
    /// Fails with [`CanFramingError::TooLong`] above [`MAX_MESSAGE_LEN`] bytes.
    pub fn new(id: FrameId, seq: u8, message: &'a [u8]) -> Result<Self, CanFramingError> {
        let too_long = CanFramingError::TooLong {
            len: message.len(),
            max: MAX_MESSAGE_LEN,
        };
        if message.len() > MAX_MESSAGE_LEN {
            return Err(too_long);
        }
        let total = u16::try_from(message.len()).map_err(|_| too_long)?;
        Ok(Self {
            id: Id::Extended(id.extended_id()),
            seq,
            total,
            rest: message,
            index: 0,
            finished: false,
        })
    }

    /// How many frames a message of `len` bytes takes (0 above [`MAX_MESSAGE_LEN`]).
    pub const fn frame_count(len: usize) -> usize {
        if len > MAX_MESSAGE_LEN {
            0
        } else {
            // Bounded by MAX_SEGMENTS, so saturation never bites.
            len.saturating_sub(FIRST_ROOM)
                .div_ceil(LATER_ROOM)
                .saturating_add(1)
        }
    }
}

impl Iterator for Segmenter<'_> {
    type Item = CanFdFrame;

    fn next(&mut self) -> Option<CanFdFrame> {
        if self.finished {
            return None;
        }
        let first = self.index == 0;
        let room = if first { FIRST_ROOM } else { LATER_ROOM };
        let (chunk, rest) = self.rest.split_at_checked(room).unwrap_or((self.rest, &[]));
        let last = rest.is_empty();
        let flags = self.index | if last { LAST_FLAG } else { 0 };
        let [len_lo, len_hi] = self.total.to_le_bytes();
        let first_header = [self.seq, flags, len_lo, len_hi];
        let later_header = [self.seq, flags];
        let header: &[u8] = if first { &first_header } else { &later_header };
        let frame = CanFdFrame::from_parts(self.id, header, chunk);
        // `new` bounded the message length, so the index stays within 7 bits and every frame
        // fits; should that ever fail, ending the iteration beats emitting a bad frame.
        self.finished = last || frame.is_none() || self.index >= INDEX_MASK;
        self.index = self.index.wrapping_add(1);
        self.rest = rest;
        frame
    }
}

/// One parsed data payload.
struct Segment<'a> {
    seq: u8,
    index: u8,
    last: bool,
    /// The declared message length, on a first segment only.
    total: Option<u16>,
    /// Everything after the header, padding included.
    body: &'a [u8],
}

impl<'a> Segment<'a> {
    fn parse(payload: &'a [u8]) -> Result<Self, CanFramingError> {
        let too_short = CanFramingError::TooShort { len: payload.len() };
        let [seq, flags, rest @ ..] = payload else {
            return Err(too_short);
        };
        let index = flags & INDEX_MASK;
        let last = flags & LAST_FLAG != 0;
        if index != 0 {
            return Ok(Self {
                seq: *seq,
                index,
                last,
                total: None,
                body: rest,
            });
        }
        let [lo, hi, body @ ..] = rest else {
            return Err(too_short);
        };
        Ok(Self {
            seq: *seq,
            index,
            last,
            total: Some(u16::from_le_bytes([*lo, *hi])),
            body,
        })
    }

    fn header_len(&self) -> usize {
        if self.total.is_some() {
            FIRST_HEADER
        } else {
            LATER_HEADER
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Idle,
    Receiving { seq: u8, next: u8, total: u16 },
}

/// Reassembles the data payloads of one stream (one direction of one bus) into messages of at
/// most `N` bytes. Both the host and the bridge use it.
#[derive(Debug, Clone)]
pub struct Reassembler<const N: usize> {
    buf: Vec<u8, N>,
    state: State,
    /// The `seq` of the last message finished (completed or rejected): its stray segments are
    /// dropped silently, so one broken message yields one error rather than one per frame, and
    /// a repeated last segment of a delivered message does no harm.
    closed: Option<u8>,
}

impl<const N: usize> Default for Reassembler<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> Reassembler<N> {
    /// An empty reassembler (no message open).
    pub const fn new() -> Self {
        Self {
            buf: Vec::new(),
            state: State::Idle,
            closed: None,
        }
    }

    /// The longest message accepted.
    pub const fn capacity() -> usize {
        if N < MAX_MESSAGE_LEN {
            N
        } else {
            MAX_MESSAGE_LEN
        }
    }

    /// Whether a message is partly received.
    pub const fn is_receiving(&self) -> bool {
        matches!(self.state, State::Receiving { .. })
    }

    /// Forgets any partial message (a transaction was abandoned, the peer was reset).
    pub fn reset(&mut self) {
        self.buf.clear();
        self.state = State::Idle;
        self.closed = None;
    }

    /// Takes the payload of one data frame. Returns the complete message when this was its
    /// last segment, `None` while more are due (or when the frame is a stray segment of a
    /// message already finished). On an error the partial message is gone.
    pub fn push(&mut self, payload: &[u8]) -> Result<Option<&[u8]>, CanFramingError> {
        let segment = match Segment::parse(payload) {
            Ok(segment) => segment,
            Err(error) => return Err(self.reject(payload.first().copied(), error)),
        };
        match self.state {
            State::Idle if segment.index == 0 => self.begin(&segment, payload.len()),
            State::Idle if self.closed == Some(segment.seq) => Ok(None),
            State::Idle => Err(self.reject(
                Some(segment.seq),
                CanFramingError::MissingStart {
                    seq: segment.seq,
                    index: segment.index,
                },
            )),
            State::Receiving { seq, next, total } => {
                let error = if segment.seq != seq {
                    CanFramingError::SequenceMismatch {
                        expected: seq,
                        got: segment.seq,
                    }
                } else if segment.index == next {
                    return self.accept(&segment, payload.len(), next, total);
                } else if segment.index < next {
                    CanFramingError::Duplicate {
                        seq,
                        index: segment.index,
                    }
                } else {
                    CanFramingError::OutOfOrder {
                        seq,
                        expected: next,
                        got: segment.index,
                    }
                };
                Err(self.reject(Some(segment.seq), error))
            }
        }
    }

    fn begin(
        &mut self,
        segment: &Segment<'_>,
        payload_len: usize,
    ) -> Result<Option<&[u8]>, CanFramingError> {
        self.buf.clear();
        self.closed = None;
        let total = segment.total.unwrap_or(0);
        if usize::from(total) > Self::capacity() {
            let error = CanFramingError::TooLong {
                len: total.into(),
                max: Self::capacity(),
            };
            return Err(self.reject(Some(segment.seq), error));
        }
        self.accept(segment, payload_len, 0, total)
    }

    /// Appends the in-order segment `index` of a message of `total` bytes.
    fn accept(
        &mut self,
        segment: &Segment<'_>,
        payload_len: usize,
        index: u8,
        total: u16,
    ) -> Result<Option<&[u8]>, CanFramingError> {
        let mismatch = CanFramingError::LengthMismatch {
            seq: segment.seq,
            index,
            len: payload_len,
        };
        let remaining = usize::from(total).saturating_sub(self.buf.len());
        let body = if segment.last {
            // The last segment holds exactly the rest, padded to the next CAN FD length.
            let expected = padded_len(segment.header_len().saturating_add(remaining));
            match segment.body.get(..remaining) {
                Some(body) if expected == Some(payload_len) => body,
                _ => return Err(self.reject(Some(segment.seq), mismatch)),
            }
        } else if payload_len != MAX_PAYLOAD
            || segment.body.len() >= remaining
            || index >= INDEX_MASK
        {
            // A middle segment is always full, never reaches the end (it would be the last)
            // and is never the 128th.
            return Err(self.reject(Some(segment.seq), mismatch));
        } else {
            segment.body
        };
        if self.buf.extend_from_slice(body).is_err() {
            // Unreachable: `begin` checked the total against the capacity.
            let error = CanFramingError::TooLong {
                len: total.into(),
                max: Self::capacity(),
            };
            return Err(self.reject(Some(segment.seq), error));
        }
        if segment.last {
            self.state = State::Idle;
            self.closed = Some(segment.seq);
            Ok(Some(&self.buf))
        } else {
            self.state = State::Receiving {
                seq: segment.seq,
                next: index.saturating_add(1),
                total,
            };
            Ok(None)
        }
    }

    /// Drops the partial message and remembers `seq` as rejected.
    fn reject(&mut self, seq: Option<u8>, error: CanFramingError) -> CanFramingError {
        self.buf.clear();
        self.state = State::Idle;
        self.closed = seq;
        error
    }
}

/// A bridge → host error frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ErrorFrame {
    /// The message concerned (see the error frame table).
    pub seq: u8,
    /// What went wrong.
    pub fault: BridgeFault,
}

impl ErrorFrame {
    /// Bytes of the encoded payload (padding after them is ignored on decode).
    pub const LEN: usize = 4;

    /// `[code, seq, detail lo, detail hi]`.
    pub const fn encode(self) -> [u8; Self::LEN] {
        let (code, detail) = self.fault.to_wire();
        let [lo, hi] = detail.to_le_bytes();
        [code, self.seq, lo, hi]
    }

    /// Reads an error frame payload; [`CanFramingError::TooShort`] below
    /// [`LEN`](Self::LEN) bytes. Unknown codes decode as [`BridgeFault::Unknown`].
    pub fn decode(payload: &[u8]) -> Result<Self, CanFramingError> {
        let [code, seq, lo, hi, ..] = payload else {
            return Err(CanFramingError::TooShort { len: payload.len() });
        };
        Ok(Self {
            seq: *seq,
            fault: BridgeFault::from_wire(*code, u16::from_le_bytes([*lo, *hi])),
        })
    }
}

/// A host → bridge control request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Control {
    /// Drop partial messages both ways and any half-received UART packet.
    Reset,
    /// Reconfigure the UART to this many bits per second.
    SetBaud(u32),
}

impl Control {
    /// Opcode of [`Control::Reset`].
    pub const OP_RESET: u8 = 0x01;
    /// Opcode of [`Control::SetBaud`].
    pub const OP_SET_BAUD: u8 = 0x02;

    /// The request's opcode byte.
    pub const fn opcode(self) -> u8 {
        match self {
            Self::Reset => Self::OP_RESET,
            Self::SetBaud(_) => Self::OP_SET_BAUD,
        }
    }

    /// `[opcode, arguments…]` (the baud rate as u32 LE).
    pub const fn encode(self) -> Vec<u8, 8> {
        match self {
            Self::Reset => Vec::from_array([Self::OP_RESET]),
            Self::SetBaud(baud) => {
                let [a, b, c, d] = baud.to_le_bytes();
                Vec::from_array([Self::OP_SET_BAUD, a, b, c, d])
            }
        }
    }

    /// Reads a request; an unknown opcode or short arguments is
    /// [`CanFramingError::BadControl`], an empty payload [`CanFramingError::TooShort`].
    pub fn decode(payload: &[u8]) -> Result<Self, CanFramingError> {
        match payload {
            [] => Err(CanFramingError::TooShort { len: 0 }),
            [Self::OP_RESET, ..] => Ok(Self::Reset),
            [Self::OP_SET_BAUD, a, b, c, d, ..] => {
                Ok(Self::SetBaud(u32::from_le_bytes([*a, *b, *c, *d])))
            }
            [opcode, ..] => Err(CanFramingError::BadControl { opcode: *opcode }),
        }
    }
}

/// How the bridge answered a control request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum AckStatus {
    /// Carried out.
    Done = 0,
    /// A valid request the UART could not carry out (an unsupported baud rate).
    Refused = 1,
    /// An unknown opcode or short arguments.
    Malformed = 2,
}

/// A bridge → host control answer: `[opcode | 0x80, status]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ControlAck {
    /// The opcode of the request answered.
    pub opcode: u8,
    /// The outcome.
    pub status: AckStatus,
}

impl ControlAck {
    const ANSWER: u8 = 0x80;

    /// `[opcode | 0x80, status]`.
    pub const fn encode(self) -> [u8; 2] {
        [self.opcode | Self::ANSWER, self.status as u8]
    }

    /// Reads an answer; an unknown status or a missing answer bit (0x80) is
    /// [`CanFramingError::BadControl`].
    pub fn decode(payload: &[u8]) -> Result<Self, CanFramingError> {
        let [answer, status, ..] = payload else {
            return Err(CanFramingError::TooShort { len: payload.len() });
        };
        let opcode = answer & !Self::ANSWER;
        let status = match status {
            0 => AckStatus::Done,
            1 => AckStatus::Refused,
            2 => AckStatus::Malformed,
            _ => return Err(CanFramingError::BadControl { opcode }),
        };
        if answer & Self::ANSWER == 0 {
            return Err(CanFramingError::BadControl { opcode });
        }
        Ok(Self { opcode, status })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const BUS: BusId = BusId::new(3);
    const TO_BRIDGE: FrameId = FrameId::new(Kind::Data, Direction::HostToBridge, BUS);
    /// Ping ID 1 (golden vector).
    const PING: [u8; 10] = [0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x03, 0x00, 0x01, 0x19, 0x4E];

    fn frames(seq: u8, message: &[u8]) -> std::vec::Vec<CanFdFrame> {
        Segmenter::new(TO_BRIDGE, seq, message).unwrap().collect()
    }

    fn message(len: usize) -> std::vec::Vec<u8> {
        (0..len).map(|i| (i * 7 + 1) as u8).collect()
    }

    /// Pushes every frame; returns the messages delivered and the errors, in order.
    fn push_all<const N: usize>(
        reassembler: &mut Reassembler<N>,
        frames: &[CanFdFrame],
    ) -> (
        std::vec::Vec<std::vec::Vec<u8>>,
        std::vec::Vec<CanFramingError>,
    ) {
        let (mut done, mut errors) = (vec![], vec![]);
        for frame in frames {
            match reassembler.push(frame.data()) {
                Ok(Some(message)) => done.push(message.to_vec()),
                Ok(None) => {}
                Err(error) => errors.push(error),
            }
        }
        (done, errors)
    }

    #[test]
    fn identifiers_match_the_documented_examples() {
        let id = |kind, direction, bus| FrameId::new(kind, direction, BusId::new(bus)).to_raw();
        assert_eq!(id(Kind::Data, Direction::HostToBridge, 0), 0x1AE8_0000);
        assert_eq!(id(Kind::Data, Direction::BridgeToHost, 0), 0x1AEA_0000);
        assert_eq!(id(Kind::Error, Direction::BridgeToHost, 0), 0x1AE6_0000);
        assert_eq!(id(Kind::Control, Direction::HostToBridge, 0), 0x1AE0_0000);
        assert_eq!(id(Kind::Control, Direction::BridgeToHost, 0), 0x1AE2_0000);
        assert_eq!(id(Kind::Data, Direction::HostToBridge, 1), 0x1AE8_0200);
    }

    #[test]
    fn identifiers_round_trip_and_foreign_ones_are_refused() {
        for kind in [Kind::Control, Kind::Error, Kind::Data] {
            for direction in [Direction::HostToBridge, Direction::BridgeToHost] {
                for bus in [0, 1, 127, 255] {
                    let id = FrameId::new(kind, direction, BusId::new(bus));
                    assert_eq!(FrameId::from_raw(id.to_raw()), Some(id));
                    assert_eq!(id.extended_id().as_raw(), id.to_raw());
                    assert_eq!(
                        id.to_raw() & FrameId::ROUTE_MASK,
                        id.to_raw() & !(0b111 << 18)
                    );
                }
            }
        }
        let data = TO_BRIDGE.to_raw();
        assert_eq!(FrameId::from_raw(data | 1), None, "reserved bits set");
        assert_eq!(FrameId::from_raw(data ^ (1 << 28)), None, "another marker");
        assert_eq!(
            FrameId::from_raw(data | (0b111 << 18)),
            None,
            "a reserved kind"
        );
        assert_eq!(
            FrameId::from_raw(data | (1 << 29)),
            None,
            "more than 29 bits"
        );
        assert_eq!(FrameId::from_raw(0x18FE_F100), None, "a J1939 frame");
    }

    #[test]
    fn padded_lengths_are_the_can_fd_ones() {
        let lens: std::vec::Vec<_> = (0..=65).map(padded_len).collect();
        for (len, padded) in lens.iter().enumerate() {
            match padded {
                Some(p) => {
                    assert!(
                        *p >= len
                            && [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64].contains(p)
                    );
                }
                None => assert!(len > 64),
            }
        }
        assert_eq!(padded_len(9), Some(12));
        assert_eq!(padded_len(49), Some(64));
    }

    #[test]
    fn a_ping_is_one_padded_frame() {
        let frames = frames(7, &PING);
        assert_eq!(frames.len(), 1);
        let data = frames[0].data();
        assert_eq!(data.len(), 16, "4 header + 10 packet bytes, padded to 16");
        assert_eq!(&data[..4], &[7, 0x80, 10, 0]);
        assert_eq!(&data[4..14], &PING);
        assert_eq!(&data[14..], &[0, 0]);
        assert_eq!(frames[0].extended_raw(), Some(TO_BRIDGE.to_raw()));
        assert_eq!(frames[0].dlc(), 10);
    }

    #[test]
    fn segment_boundaries() {
        for len in [
            0,
            1,
            59,
            60,
            61,
            121,
            122,
            123,
            500,
            MAX_MESSAGE_LEN - 1,
            MAX_MESSAGE_LEN,
        ] {
            let message = message(len);
            let frames = frames(1, &message);
            assert_eq!(frames.len(), Segmenter::frame_count(len), "len {len}");
            let (last, middle) = frames.split_last().unwrap();
            for (index, frame) in middle.iter().enumerate() {
                assert_eq!(frame.data().len(), 64);
                assert_eq!(frame.data()[1], index as u8, "index, LAST clear");
            }
            assert_eq!(last.data()[1], 0x80 | (frames.len() - 1) as u8);
            let mut reassembler = Reassembler::<MAX_MESSAGE_LEN>::new();
            assert_eq!(push_all(&mut reassembler, &frames), (vec![message], vec![]));
        }
        assert_eq!(Segmenter::frame_count(MAX_MESSAGE_LEN), MAX_SEGMENTS);
        assert_eq!(
            Segmenter::new(TO_BRIDGE, 0, &message(MAX_MESSAGE_LEN + 1)).err(),
            Some(CanFramingError::TooLong {
                len: MAX_MESSAGE_LEN + 1,
                max: MAX_MESSAGE_LEN
            })
        );
    }

    #[test]
    fn a_dropped_middle_segment_is_out_of_order_and_the_rest_is_silent() {
        let mut all = frames(4, &message(200)); // 4 frames
        all.remove(1);
        let mut reassembler = Reassembler::<512>::new();
        let (done, errors) = push_all(&mut reassembler, &all);
        assert!(done.is_empty());
        assert_eq!(
            errors,
            [CanFramingError::OutOfOrder {
                seq: 4,
                expected: 1,
                got: 2
            }]
        );
        // The next message goes through.
        assert_eq!(
            push_all(&mut reassembler, &frames(5, &PING)),
            (vec![PING.to_vec()], vec![])
        );
    }

    #[test]
    fn a_dropped_first_segment_is_a_missing_start() {
        let mut all = frames(9, &message(200));
        all.remove(0);
        let mut reassembler = Reassembler::<512>::new();
        let (done, errors) = push_all(&mut reassembler, &all);
        assert!(done.is_empty());
        assert_eq!(errors, [CanFramingError::MissingStart { seq: 9, index: 1 }]);
    }

    #[test]
    fn a_dropped_last_segment_shows_when_the_next_message_starts() {
        let mut all = frames(9, &message(200));
        all.pop();
        all.extend(frames(10, &PING));
        let mut reassembler = Reassembler::<512>::new();
        let (done, errors) = push_all(&mut reassembler, &all);
        assert!(done.is_empty());
        assert_eq!(
            errors,
            [CanFramingError::SequenceMismatch {
                expected: 9,
                got: 10
            }]
        );
    }

    #[test]
    fn reordered_and_repeated_segments_are_rejected() {
        let original = frames(2, &message(200));
        let mut reordered = original.clone();
        reordered.swap(1, 2);
        let mut reassembler = Reassembler::<512>::new();
        assert_eq!(
            push_all(&mut reassembler, &reordered),
            (
                vec![],
                vec![CanFramingError::OutOfOrder {
                    seq: 2,
                    expected: 1,
                    got: 2
                }]
            )
        );

        let mut repeated = original.clone();
        repeated.insert(2, original[1].clone());
        assert_eq!(
            push_all(&mut reassembler, &repeated),
            (
                vec![],
                vec![CanFramingError::Duplicate { seq: 2, index: 1 }]
            )
        );

        // A repeated last segment after delivery is harmless and silent.
        let mut last_twice = original.clone();
        last_twice.push(original[3].clone());
        assert_eq!(
            push_all(&mut reassembler, &last_twice),
            (vec![message(200)], vec![])
        );
    }

    #[test]
    fn a_foreign_sequence_mid_message_is_rejected() {
        let a = frames(1, &message(200));
        let b = frames(2, &message(200));
        let mixed = [
            a[0].clone(),
            a[1].clone(),
            b[2].clone(),
            a[2].clone(),
            a[3].clone(),
        ];
        let mut reassembler = Reassembler::<512>::new();
        let (done, errors) = push_all(&mut reassembler, &mixed);
        assert!(done.is_empty());
        // a's remaining segments are a missing start once: b took over the "closed" slot.
        assert_eq!(
            errors,
            [
                CanFramingError::SequenceMismatch {
                    expected: 1,
                    got: 2
                },
                CanFramingError::MissingStart { seq: 1, index: 2 },
            ]
        );
    }

    #[test]
    fn payload_lengths_that_disagree_are_rejected() {
        let mut reassembler = Reassembler::<512>::new();
        let mismatch = |seq, index, len| CanFramingError::LengthMismatch { seq, index, len };

        // A last segment with one byte too few (and still a valid FD length).
        let mut short = frames(1, &message(8)); // 12 bytes, exactly a FD length
        short[0].data.truncate(8);
        assert_eq!(push_all(&mut reassembler, &short).1, [mismatch(1, 0, 8)]);

        // A last segment padded beyond the next FD length.
        let mut long = frames(2, &PING);
        long[0].data.resize(20, 0).unwrap();
        assert_eq!(push_all(&mut reassembler, &long).1, [mismatch(2, 0, 20)]);

        // A short middle segment.
        let mut middle = frames(3, &message(200));
        middle[1].data.truncate(48);
        assert_eq!(push_all(&mut reassembler, &middle).1, [mismatch(3, 1, 48)]);

        // A segment that completes the message without the LAST flag.
        let mut unflagged = frames(4, &message(60));
        unflagged[0].data[1] = 0;
        assert_eq!(
            push_all(&mut reassembler, &unflagged).1,
            [mismatch(4, 0, 64)]
        );

        // A LAST flag before the message is complete.
        let mut early = frames(5, &message(200));
        early[1].data[1] |= 0x80;
        assert_eq!(push_all(&mut reassembler, &early).1, [mismatch(5, 1, 64)]);

        // Headers cut short.
        assert_eq!(
            reassembler.push(&[6]),
            Err(CanFramingError::TooShort { len: 1 })
        );
        assert_eq!(
            reassembler.push(&[6, 0x80, 1]),
            Err(CanFramingError::TooShort { len: 3 })
        );
        // And then a good message.
        assert_eq!(
            push_all(&mut reassembler, &frames(7, &PING)),
            (vec![PING.to_vec()], vec![])
        );
    }

    #[test]
    fn a_message_longer_than_the_buffer_is_rejected_up_front() {
        let mut reassembler = Reassembler::<100>::new();
        let (done, errors) = push_all(&mut reassembler, &frames(1, &message(101)));
        assert!(done.is_empty());
        assert_eq!(errors, [CanFramingError::TooLong { len: 101, max: 100 }]);
        assert!(!reassembler.is_receiving());
        assert_eq!(
            push_all(&mut reassembler, &frames(2, &message(100))),
            (vec![message(100)], vec![])
        );
    }

    #[test]
    fn reset_forgets_a_partial_message() {
        let all = frames(1, &message(200));
        let mut reassembler = Reassembler::<512>::new();
        assert_eq!(reassembler.push(all[0].data()), Ok(None));
        assert!(reassembler.is_receiving());
        reassembler.reset();
        assert_eq!(
            reassembler.push(all[1].data()),
            Err(CanFramingError::MissingStart { seq: 1, index: 1 })
        );
    }

    #[test]
    fn error_and_control_payloads_round_trip() {
        let faults = [
            BridgeFault::UartTimeout { received: 9 },
            BridgeFault::Uart(crate::can::UartFault::Framing),
            BridgeFault::Uart(crate::can::UartFault::Overrun),
            BridgeFault::Uart(crate::can::UartFault::Parity),
            BridgeFault::Uart(crate::can::UartFault::Noise),
            BridgeFault::PacketTooLong { len: 4000 },
            BridgeFault::HostFraming { reason: 3 },
            BridgeFault::UartWrite,
            BridgeFault::Unknown {
                code: 200,
                detail: 0xBEEF,
            },
        ];
        for fault in faults {
            let frame = ErrorFrame { seq: 42, fault };
            assert_eq!(ErrorFrame::decode(&frame.encode()), Ok(frame));
            // Trailing padding is ignored.
            let mut padded = frame.encode().to_vec();
            padded.extend([0; 4]);
            assert_eq!(ErrorFrame::decode(&padded), Ok(frame));
        }
        assert_eq!(
            ErrorFrame::decode(&[1, 2, 3]),
            Err(CanFramingError::TooShort { len: 3 })
        );

        for control in [Control::Reset, Control::SetBaud(4_000_000)] {
            assert_eq!(Control::decode(&control.encode()), Ok(control));
        }
        assert_eq!(
            Control::SetBaud(1_000_000).encode().as_slice(),
            &[2, 0x40, 0x42, 0x0F, 0x00]
        );
        assert_eq!(
            Control::decode(&[2, 1, 2]),
            Err(CanFramingError::BadControl { opcode: 2 })
        );
        assert_eq!(
            Control::decode(&[9]),
            Err(CanFramingError::BadControl { opcode: 9 })
        );
        assert_eq!(
            Control::decode(&[]),
            Err(CanFramingError::TooShort { len: 0 })
        );

        let ack = ControlAck {
            opcode: 2,
            status: AckStatus::Refused,
        };
        assert_eq!(ack.encode(), [0x82, 1]);
        assert_eq!(ControlAck::decode(&ack.encode()), Ok(ack));
        assert_eq!(
            ControlAck::decode(&[0x02, 0]),
            Err(CanFramingError::BadControl { opcode: 2 })
        );
        assert_eq!(
            ControlAck::decode(&[0x82, 7]),
            Err(CanFramingError::BadControl { opcode: 2 })
        );
    }

    #[test]
    fn frames_convert_to_and_from_hal_frames() {
        let frame = &frames(1, &PING)[0];
        let copy: CanFdFrame = frame.to_frame().unwrap();
        assert_eq!(&copy, frame);
        assert_eq!(CanFdFrame::from_frame(frame).as_ref(), Some(frame));
        assert_eq!(
            CanFdFrame::new_padded(TO_BRIDGE.extended_id(), &[0; 65]),
            None
        );
        let standard = CanFdFrame::new_padded(embedded_can::StandardId::ZERO, &[1]).unwrap();
        assert_eq!(extended_parts(&standard), None);
        assert_eq!(standard.extended_raw(), None);
    }

    proptest! {
        #[test]
        fn any_message_round_trips(
            message in proptest::collection::vec(any::<u8>(), 0..=MAX_MESSAGE_LEN),
            seq in any::<u8>(),
            bus in any::<u8>(),
        ) {
            let id = FrameId::new(Kind::Data, Direction::BridgeToHost, BusId::new(bus));
            let frames: std::vec::Vec<_> = Segmenter::new(id, seq, &message).unwrap().collect();
            prop_assert_eq!(frames.len(), Segmenter::frame_count(message.len()));
            let mut reassembler = Reassembler::<MAX_MESSAGE_LEN>::new();
            let (last, rest) = frames.split_last().unwrap();
            for frame in rest {
                prop_assert_eq!(frame.extended_raw(), Some(id.to_raw()));
                prop_assert_eq!(reassembler.push(frame.data()), Ok(None));
            }
            prop_assert_eq!(reassembler.push(last.data()), Ok(Some(message.as_slice())));
        }

        #[test]
        fn arbitrary_payloads_never_panic(
            payloads in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..70), 0..60),
        ) {
            let mut reassembler = Reassembler::<300>::new();
            for payload in &payloads {
                if let Ok(Some(message)) = reassembler.push(payload) {
                    prop_assert!(message.len() <= 300);
                }
                let _ = ErrorFrame::decode(payload);
                let _ = Control::decode(payload);
                let _ = ControlAck::decode(payload);
            }
        }

        #[test]
        fn damaged_streams_are_rejected_with_the_right_error(
            len in 61..=600usize,
            seq in any::<u8>(),
            damage in 0..3u8,
            at in any::<prop::sample::Index>(),
        ) {
            let original = frames(seq, &message(len));
            let count = original.len();
            let i = at.index(count);
            let mut stream = original.clone();
            let expected = match damage {
                // Drop segment i.
                0 => {
                    stream.remove(i);
                    if i == 0 {
                        CanFramingError::MissingStart { seq, index: 1 }
                    } else if i + 1 < count {
                        CanFramingError::OutOfOrder { seq, expected: i as u8, got: i as u8 + 1 }
                    } else {
                        CanFramingError::SequenceMismatch { expected: seq, got: seq.wrapping_add(1) }
                    }
                }
                // Swap segments j and j + 1.
                1 => {
                    let j = i.min(count - 2);
                    stream.swap(j, j + 1);
                    if j == 0 {
                        CanFramingError::MissingStart { seq, index: 1 }
                    } else {
                        CanFramingError::OutOfOrder { seq, expected: j as u8, got: j as u8 + 1 }
                    }
                }
                // Repeat segment j (not the last: a repeated last one is harmless).
                _ => {
                    let j = i.min(count - 2);
                    stream.insert(j + 1, original[j].clone());
                    CanFramingError::Duplicate { seq, index: j as u8 }
                }
            };
            // The next message exposes a lost tail.
            stream.extend(frames(seq.wrapping_add(1), &PING));
            let mut reassembler = Reassembler::<600>::new();
            let (done, errors) = push_all(&mut reassembler, &stream);
            prop_assert!(!done.contains(&message(len)), "the damaged message was delivered");
            prop_assert_eq!(errors.first(), Some(&expected));
        }
    }
}
