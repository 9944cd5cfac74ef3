//! A streaming parser: bytes in, split anywhere; packets out. It resynchronises after
//! garbage, rejects bad CRC, bad length and truncated packets with typed errors, and never
//! panics on any input. `N` bounds the largest packet it accepts (and its two buffers).

use super::packet::Packet;
use super::stuffing::unstuff;
use super::{HEADER, ParseError, crc, is_valid_id};

/// Shortest packet: header, ID, LEN, instruction, CRC.
const MIN_PACKET: usize = 10;
/// Bytes before the LEN-counted part of a packet.
const PREFIX: usize = 7;

/// What the bytes at the start of a buffer are.
enum Frame {
    /// Too short to decide; `total` is the packet length once LEN has been read.
    NeedMore {
        total: Option<usize>,
    },
    /// A whole packet with a good CRC, `total` bytes long.
    Complete {
        total: usize,
    },
    Invalid(ParseError),
}

/// Classifies the bytes at the start of `buf`, which starts with the header.
fn frame(buf: &[u8], capacity: usize) -> Frame {
    let Some(head) = buf.get(..PREFIX) else {
        return Frame::NeedMore { total: None };
    };
    let id = head[4];
    if !is_valid_id(id) {
        return Frame::Invalid(ParseError::BadId(id));
    }
    let len = u16::from_le_bytes([head[5], head[6]]);
    let total = len as usize + PREFIX;
    if total < MIN_PACKET {
        return Frame::Invalid(ParseError::BadLength(len));
    }
    if total > capacity {
        return Frame::Invalid(ParseError::TooLong { len, capacity });
    }
    let Some(packet) = buf.get(..total) else {
        return Frame::NeedMore { total: Some(total) };
    };
    let (body, crc_bytes) = packet.split_at(total - 2);
    let received = u16::from_le_bytes([crc_bytes[0], crc_bytes[1]]);
    let computed = crc::crc16(body);
    if received != computed {
        return Frame::Invalid(ParseError::BadCrc { computed, received });
    }
    Frame::Complete { total }
}

/// The first index where `buf` could begin a packet: a whole header, or a header's first
/// bytes at the very end.
fn header_start(buf: &[u8]) -> usize {
    (0..buf.len())
        .find(|&i| {
            let rest = &buf[i..];
            let n = rest.len().min(HEADER.len());
            rest[..n] == HEADER[..n]
        })
        .unwrap_or(buf.len())
}

/// Unstuffs a complete packet at the start of `raw` into `data`, as a [`Packet`].
fn packet<'a>(raw: &'a [u8], total: usize, data: &'a mut [u8]) -> Result<Packet<'a>, ParseError> {
    let raw_params = raw.get(PREFIX + 1..total - 2).unwrap_or(&[]);
    let n = unstuff(raw_params, data).ok_or(ParseError::Unstuffing)?;
    Ok(Packet {
        id: raw[4],
        instruction: raw[PREFIX],
        params: &data[..n],
        raw_params,
        wire_len: u16::from_le_bytes([raw[5], raw[6]]),
    })
}

/// Decodes one whole packet from `bytes` (which must start with the header) using `scratch`
/// for the unstuffed parameters. Returns the packet and the bytes it used.
pub fn decode<'a>(
    bytes: &'a [u8],
    scratch: &'a mut [u8],
) -> Result<(Packet<'a>, usize), ParseError> {
    if !bytes.starts_with(&HEADER) && !HEADER.starts_with(bytes) {
        return Err(ParseError::NoHeader);
    }
    match frame(bytes, usize::from(u16::MAX) + PREFIX) {
        Frame::NeedMore { total } => Err(ParseError::Truncated {
            have: bytes.len(),
            expected: total,
        }),
        Frame::Invalid(e) => Err(e),
        Frame::Complete { total } => Ok((packet(bytes, total, scratch)?, total)),
    }
}

/// Streaming packet parser with fixed buffers of `N` bytes.
#[derive(Debug, Clone)]
pub struct Parser<const N: usize = 1024> {
    raw: [u8; N],
    len: usize,
    data: [u8; N],
    /// Bytes at the front to drop before the next step: a delivered packet, or the first
    /// byte of a rejected one (so the search for a header starts one byte later).
    consumed: usize,
    skipped: usize,
}

impl<const N: usize> Default for Parser<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> Parser<N> {
    /// An empty parser.
    pub const fn new() -> Self {
        Self {
            raw: [0; N],
            len: 0,
            data: [0; N],
            consumed: 0,
            skipped: 0,
        }
    }

    /// Feeds one byte. Returns a packet or an error when one completes; call [`poll`] after
    /// every event until it returns `None`, since bytes buffered behind a rejected packet may
    /// hold further packets.
    ///
    /// [`poll`]: Parser::poll
    pub fn push(&mut self, byte: u8) -> Option<Result<Packet<'_>, ParseError>> {
        self.discard_consumed();
        if self.len == N {
            // Unreachable by construction (a buffer this full always holds a decision);
            // dropping the oldest byte keeps that a resync, never a panic.
            self.drop_front(1);
        }
        self.raw[self.len] = byte;
        self.len += 1;
        self.poll()
    }

    /// Feeds a slice, copying whole runs of bytes at a time (the fast path: a packet costs a
    /// few checks, its CRC and its unstuffing, not a state-machine step per byte). Stops at
    /// the first event and returns how many bytes of `bytes` it used; call it again with the
    /// rest. Bytes buffered from earlier input are examined first (0 bytes used then), and
    /// once `bytes` is exhausted, [`poll`] drains what is still buffered.
    ///
    /// [`poll`]: Parser::poll
    pub fn feed(&mut self, bytes: &[u8]) -> (usize, Option<Result<Packet<'_>, ParseError>>) {
        self.discard_consumed();
        let mut used = 0;
        let decision = loop {
            self.align();
            match frame(&self.raw[..self.len], N) {
                Frame::NeedMore { total } => {
                    let rest = bytes.get(used..).unwrap_or(&[]);
                    if rest.is_empty() {
                        break None;
                    }
                    // Before LEN is known, take only up to the end of the prefix, so garbage
                    // never fills the buffer ahead of the header search.
                    let want = total.unwrap_or(PREFIX).saturating_sub(self.len).max(1);
                    let n = want.min(rest.len()).min(N - self.len);
                    self.raw[self.len..self.len + n].copy_from_slice(&rest[..n]);
                    self.len += n;
                    used += n;
                }
                Frame::Invalid(e) => break Some(Err(e)),
                Frame::Complete { total } => break Some(Ok(total)),
            }
        };
        let event = match decision {
            None => None,
            Some(Err(e)) => {
                self.consumed = 1;
                Some(Err(e))
            }
            Some(Ok(total)) => {
                self.consumed = total;
                Some(packet(&self.raw[..self.len], total, &mut self.data))
            }
        };
        (used, event)
    }

    /// Continues parsing bytes already buffered, without new input.
    pub fn poll(&mut self) -> Option<Result<Packet<'_>, ParseError>> {
        self.discard_consumed();
        self.align();
        match frame(&self.raw[..self.len], N) {
            Frame::NeedMore { .. } => None,
            Frame::Invalid(e) => {
                self.consumed = 1;
                Some(Err(e))
            }
            Frame::Complete { total } => {
                self.consumed = total;
                Some(packet(&self.raw[..self.len], total, &mut self.data))
            }
        }
    }

    /// Call when the line has gone quiet (a timeout): the packet still incomplete is reported
    /// as truncated. Bytes buffered behind its first byte (a corrupted LEN can make the parser
    /// wait on bytes that were really the next packet) are searched again: call [`poll`]
    /// until it returns `None`, then `finish` again until it returns `None`.
    ///
    /// [`poll`]: Parser::poll
    pub fn finish(&mut self) -> Option<ParseError> {
        self.discard_consumed();
        self.align();
        if self.len == 0 {
            return None;
        }
        let expected = match frame(&self.raw[..self.len], N) {
            Frame::NeedMore { total } => total,
            _ => None,
        };
        self.consumed = 1;
        Some(ParseError::Truncated {
            have: self.len,
            expected,
        })
    }

    fn align(&mut self) {
        let start = header_start(&self.raw[..self.len]);
        if start > 0 {
            self.skipped += start;
            self.drop_front(start);
        }
    }

    /// Forgets everything buffered.
    pub fn reset(&mut self) {
        self.len = 0;
        self.consumed = 0;
    }

    /// Bytes dropped so far while searching for a header (garbage, noise).
    pub const fn skipped_bytes(&self) -> usize {
        self.skipped
    }

    /// Whether bytes of an unfinished packet are buffered.
    pub fn in_packet(&self) -> bool {
        self.len > self.consumed
    }

    fn discard_consumed(&mut self) {
        let n = core::mem::take(&mut self.consumed);
        self.drop_front(n);
    }

    fn drop_front(&mut self, n: usize) {
        let n = n.min(self.len);
        self.raw.copy_within(n..self.len, 0);
        self.len -= n;
    }
}
