//! Byte stuffing: inside the instruction and parameters every `FF FF FD` is sent as
//! `FF FF FD FD`, so the header `FF FF FD 00` can never appear inside a packet.

/// Tracks how much of the `FF FF FD` pattern the bytes seen so far end with.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PatternTracker {
    matched: u8,
}

impl PatternTracker {
    /// A tracker that has seen nothing.
    pub const fn new() -> Self {
        Self { matched: 0 }
    }

    /// Feeds one byte; true when it completes `FF FF FD`. The tracker then starts afresh,
    /// because the stuffed `FD` (or the dropped one) ends the pattern.
    #[inline]
    pub fn feed(&mut self, byte: u8) -> bool {
        self.matched = match (self.matched, byte) {
            (2, 0xFD) => {
                self.matched = 0;
                return true;
            }
            // `FF FF FF` still ends with `FF FF`.
            (2, 0xFF) => 2,
            (m, 0xFF) => m + 1,
            _ => 0,
        };
        false
    }
}

/// Removes stuffing from `stuffed` into `out`, returning the unstuffed length.
///
/// An `FF FF FD` *not* followed by `FD` is kept as it is: the official SDK's transmit path
/// sends packets unstuffed, and a servo (or we) must still accept them. Returns `None` when
/// `out` is too small.
pub fn unstuff(stuffed: &[u8], out: &mut [u8]) -> Option<usize> {
    let mut tracker = PatternTracker::new();
    let mut drop_next_fd = false;
    let mut len = 0;
    for &byte in stuffed {
        if drop_next_fd {
            drop_next_fd = false;
            if byte == 0xFD {
                continue;
            }
        }
        *out.get_mut(len)? = byte;
        len += 1;
        if tracker.feed(byte) {
            drop_next_fd = true;
        }
    }
    Some(len)
}

/// Whether `bytes` contains a pattern that must be stuffed.
pub fn needs_stuffing(bytes: &[u8]) -> bool {
    let mut tracker = PatternTracker::new();
    bytes.iter().any(|&b| tracker.feed(b))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stuff(bytes: &[u8]) -> heapless::Vec<u8, 64> {
        let mut out = heapless::Vec::new();
        let mut t = PatternTracker::new();
        for &b in bytes {
            out.push(b).unwrap();
            if t.feed(b) {
                out.push(0xFD).unwrap();
            }
        }
        out
    }

    #[test]
    fn stuffs_and_unstuffs() {
        let cases: &[&[u8]] = &[
            &[0xFF, 0xFF, 0xFD],
            &[0xFF, 0xFF, 0xFF, 0xFD, 0x00],
            // The payload the SDK's removeStuffing mishandles.
            &[0xFF, 0xFF, 0xFD, 0xFF, 0xFD, 0xFD],
            &[0xFF, 0xFF, 0xFD, 0xFF, 0xFF, 0xFD],
            &[0xFD, 0xFF, 0xFD, 0xFF],
        ];
        for &case in cases {
            let stuffed = stuff(case);
            let mut out = [0u8; 64];
            let n = unstuff(&stuffed, &mut out).unwrap();
            assert_eq!(&out[..n], case, "stuffed {stuffed:02X?}");
        }
        assert_eq!(
            stuff(&[0xFF, 0xFF, 0xFD, 0xFF, 0xFD, 0xFD]).as_slice(),
            &[0xFF, 0xFF, 0xFD, 0xFD, 0xFF, 0xFD, 0xFD]
        );
    }

    #[test]
    fn accepts_unstuffed_input() {
        let raw = [0xFF, 0xFF, 0xFD, 0x01, 0x02];
        let mut out = [0u8; 8];
        let n = unstuff(&raw, &mut out).unwrap();
        assert_eq!(&out[..n], &raw);
    }

    #[test]
    fn too_small_output() {
        assert_eq!(unstuff(&[1, 2, 3], &mut [0u8; 2]), None);
    }
}
