//! The world's one framing, for the physics child and for clients alike: a little-endian
//! u32 length, then that many bytes (UTF-8 JSON, or raw frames after a header that says so).

use std::io::{self, Read, Write};

/// The largest message either side accepts: four 480×640 frames and then some.
pub const MAX_MESSAGE: usize = 64 << 20;

/// Writes one message.
pub fn write_message(w: &mut impl Write, payload: &[u8]) -> io::Result<()> {
    let len = u32::try_from(payload.len())
        .ok()
        .filter(|&n| n as usize <= MAX_MESSAGE)
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "message too long"))?;
    w.write_all(&len.to_le_bytes())?;
    w.write_all(payload)
}

/// Reads one message into `buf` (resized to it). `Ok(false)` on a clean end of stream
/// before the length; a stream that ends inside a message, or a length over
/// [`MAX_MESSAGE`], is an error.
pub fn read_message(r: &mut impl Read, buf: &mut Vec<u8>) -> io::Result<bool> {
    let mut head = [0u8; 4];
    let mut got = 0;
    while got < head.len() {
        match r.read(&mut head[got..]) {
            Ok(0) if got == 0 => return Ok(false),
            Ok(0) => return Err(io::ErrorKind::UnexpectedEof.into()),
            Ok(n) => got += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    let len = u32::from_le_bytes(head) as usize;
    if len > MAX_MESSAGE {
        return Err(io::Error::new(
            io::ErrorKind::InvalidData,
            format!("message of {len} bytes (at most {MAX_MESSAGE})"),
        ));
    }
    buf.resize(len, 0);
    r.read_exact(buf)?;
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_round_trip_and_bad_streams_are_errors() {
        let mut wire = Vec::new();
        write_message(&mut wire, b"{\"op\":\"hello\"}").unwrap();
        write_message(&mut wire, b"").unwrap();
        let mut r = &wire[..];
        let mut buf = Vec::new();
        assert!(read_message(&mut r, &mut buf).unwrap());
        assert_eq!(buf, b"{\"op\":\"hello\"}");
        assert!(read_message(&mut r, &mut buf).unwrap());
        assert!(buf.is_empty());
        assert!(!read_message(&mut r, &mut buf).unwrap());
        let cut = &wire[..6];
        assert!(read_message(&mut &cut[..], &mut buf).is_err());
        let huge = u32::MAX.to_le_bytes();
        assert!(read_message(&mut &huge[..], &mut buf).is_err());
    }
}
