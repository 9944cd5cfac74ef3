//! A client of the world's socket (docs/world.md, "Socket protocol"): what `midmoe run`'s
//! world cameras and lockstep clock use; any other client speaks the same messages.

use std::os::unix::net::UnixStream;
use std::path::Path;

use serde::Deserialize;

use crate::WorldError;
use crate::server::{Advanced, FramesHeader, Hello};
use crate::wire::{read_message, write_message};

/// Bytes reserved for a reply's JSON (a frames header is under 2 KB).
const REPLY_CAPACITY: usize = 64 << 10;

/// The longest the world may take to answer one request (a lockstep advance, a frame set:
/// well under a second even rendering 480×640 on a loaded 2-core machine). A world that
/// stops answering becomes an error after this, never a wait without end.
pub const REPLY_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(30);

/// An I/O error of the connection, a timeout said as one.
fn io(e: std::io::Error) -> WorldError {
    match e.kind() {
        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut => {
            WorldError::Protocol("the world did not answer in time (it hangs or is gone)".into())
        }
        _ => WorldError::Io(e),
    }
}

/// One connection to a world.
#[derive(Debug)]
pub struct WorldClient {
    stream: UnixStream,
    buf: Vec<u8>,
}

impl WorldClient {
    /// Connects to the world listening on `socket`; a request it does not answer within
    /// [`REPLY_TIMEOUT`] is an error.
    pub fn connect(socket: &Path) -> Result<Self, WorldError> {
        Self::connect_with_timeout(socket, REPLY_TIMEOUT)
    }

    /// [`connect`](Self::connect) with another bound on each reply.
    pub fn connect_with_timeout(
        socket: &Path,
        timeout: std::time::Duration,
    ) -> Result<Self, WorldError> {
        let stream = UnixStream::connect(socket).map_err(|source| WorldError::File {
            what: format!("cannot reach the world at {}", socket.display()),
            source,
        })?;
        let timeouts = stream
            .set_read_timeout(Some(timeout))
            .and_then(|()| stream.set_write_timeout(Some(timeout)));
        timeouts.map_err(WorldError::Io)?;
        Ok(Self {
            stream,
            // Replies vary by a few bytes (number formatting): room for any header up front,
            // so a camera or clock thread never grows it mid-run.
            buf: Vec::with_capacity(REPLY_CAPACITY),
        })
    }

    fn call<T: for<'de> Deserialize<'de>>(
        &mut self,
        req: serde_json::Value,
    ) -> Result<T, WorldError> {
        let bytes = serde_json::to_vec(&req).map_err(|e| WorldError::Protocol(e.to_string()))?;
        write_message(&mut self.stream, &bytes).map_err(io)?;
        if !read_message(&mut self.stream, &mut self.buf).map_err(io)? {
            return Err(WorldError::Protocol(
                "the world closed the connection".into(),
            ));
        }
        parse(&self.buf)
    }

    /// The world's task, clock, frame size, cameras, buses and time.
    pub fn hello(&mut self) -> Result<Hello, WorldError> {
        self.call(serde_json::json!({"op": "hello"}))
    }

    /// Renders the four cameras now; their pixels (HWC RGB, one camera after another) go
    /// to `pixels`.
    pub fn frames(&mut self, pixels: &mut Vec<u8>) -> Result<FramesHeader, WorldError> {
        let header: FramesHeader = self.call(serde_json::json!({"op": "frames"}))?;
        if !read_message(&mut self.stream, pixels).map_err(io)? {
            return Err(WorldError::Protocol(
                "the world closed the connection".into(),
            ));
        }
        if pixels.len() != header.bytes {
            return Err(WorldError::Protocol(format!(
                "{} frame bytes, the header said {}",
                pixels.len(),
                header.bytes
            )));
        }
        Ok(header)
    }

    /// Like [`frames`](Self::frames), without allocating once `pixels` has its size: what
    /// a camera thread calls every frame. Returns the set's world time and number.
    pub fn frames_stamp(&mut self, pixels: &mut Vec<u8>) -> Result<(u64, u64), WorldError> {
        write_message(&mut self.stream, br#"{"op":"frames"}"#).map_err(io)?;
        if !read_message(&mut self.stream, &mut self.buf).map_err(io)? {
            return Err(WorldError::Protocol(
                "the world closed the connection".into(),
            ));
        }
        // The three numbers are read off the header without a JSON parser (which allocates
        // a little per call); anything else, an error reply included, takes the full parse.
        let stamp = (
            top_level_u64(&self.buf, b"time_ns"),
            top_level_u64(&self.buf, b"seq"),
            top_level_u64(&self.buf, b"bytes"),
        );
        let (time_ns, seq, bytes) = match stamp {
            (Some(t), Some(q), Some(b)) => (t, q, b as usize),
            _ => {
                let h: FramesHeader = parse(&self.buf)?;
                (h.time_ns, h.seq, h.bytes)
            }
        };
        if !read_message(&mut self.stream, pixels).map_err(io)? {
            return Err(WorldError::Protocol(
                "the world closed the connection".into(),
            ));
        }
        if pixels.len() != bytes {
            return Err(WorldError::Protocol(format!(
                "{} frame bytes, the header said {bytes}",
                pixels.len()
            )));
        }
        Ok((time_ns, seq))
    }

    /// Lockstep: steps the world to `to_ns` (world time) and returns when it is there.
    /// Allocates nothing once the connection's buffer has grown: the run's threads call it
    /// on every advance of the clock.
    pub fn advance(&mut self, to_ns: u64) -> Result<Advanced, WorldError> {
        use std::io::Write as _;
        let mut request = [0u8; 64];
        let mut w = &mut request[..];
        write!(w, r#"{{"op":"advance","to_ns":{to_ns}}}"#).map_err(io)?;
        let len = 64 - w.len();
        write_message(&mut self.stream, &request[..len]).map_err(io)?;
        if !read_message(&mut self.stream, &mut self.buf).map_err(io)? {
            return Err(WorldError::Protocol(
                "the world closed the connection".into(),
            ));
        }
        let reply: AdvanceReply<'_> =
            serde_json::from_slice(&self.buf).map_err(|e| WorldError::Protocol(e.to_string()))?;
        if let Some(e) = reply.error {
            return Err(WorldError::Physics(e.into_owned()));
        }
        match (
            reply.time_ns,
            reply.seed,
            reply.episodes_done,
            reply.finished,
        ) {
            (Some(time_ns), Some(seed), Some(episodes_done), Some(finished)) => Ok(Advanced {
                time_ns,
                seed,
                episodes_done,
                finished,
            }),
            _ => Err(WorldError::Protocol(
                "an advance reply without its fields".into(),
            )),
        }
    }

    /// Ends the current episode as a safety stop.
    pub fn end_episode(&mut self) -> Result<Advanced, WorldError> {
        self.call(serde_json::json!({"op": "end_episode"}))
    }
}

/// The world's reply to `advance`.
#[derive(Deserialize)]
struct AdvanceReply<'a> {
    // Borrowed where it can be, owned where the child escaped it (a newline, a quote): an
    // error reply parses whatever the child sends.
    #[serde(borrow, default)]
    error: Option<std::borrow::Cow<'a, str>>,
    time_ns: Option<u64>,
    seed: Option<u64>,
    episodes_done: Option<u32>,
    finished: Option<bool>,
}

/// A reply as `T`, or the world's `{"error": ...}` as an error.
fn parse<T: for<'de> Deserialize<'de>>(buf: &[u8]) -> Result<T, WorldError> {
    let value: serde_json::Value =
        serde_json::from_slice(buf).map_err(|e| WorldError::Protocol(e.to_string()))?;
    if let Some(e) = value.get("error").and_then(|e| e.as_str()) {
        return Err(WorldError::Physics(e.to_owned()));
    }
    serde_json::from_value(value).map_err(|e| WorldError::Protocol(e.to_string()))
}

/// The unsigned integer of `"key":` at the top level of a compact JSON object (as the world
/// writes it), `None` when absent or not a plain integer. Nested objects are skipped, so a
/// camera's own fields never match.
fn top_level_u64(json: &[u8], key: &[u8]) -> Option<u64> {
    let mut depth = 0usize;
    let mut in_string = false;
    let mut i = 0;
    while i < json.len() {
        let c = json[i];
        if in_string {
            match c {
                b'\\' => i += 1,
                b'"' => in_string = false,
                _ => {}
            }
        } else {
            match c {
                b'{' | b'[' => depth += 1,
                b'}' | b']' => depth = depth.saturating_sub(1),
                b'"' => {
                    let name = json.get(i + 1..i + 1 + key.len())?;
                    if depth == 1
                        && name == key
                        && json.get(i + 1 + key.len()..i + 3 + key.len()) == Some(&b"\":"[..])
                    {
                        let digits = &json[i + 3 + key.len()..];
                        let n = digits.iter().take_while(|d| d.is_ascii_digit()).count();
                        return std::str::from_utf8(&digits[..n]).ok()?.parse().ok();
                    }
                    in_string = true;
                }
                _ => {}
            }
        }
        i += 1;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn top_level_numbers_are_read_and_nested_ones_are_not() {
        let header =
            br#"{"time_ns":20000000,"seq":7,"cameras":[{"name":"seq","seq":99}],"bytes":230400}"#;
        assert_eq!(top_level_u64(header, b"time_ns"), Some(20_000_000));
        assert_eq!(top_level_u64(header, b"seq"), Some(7));
        assert_eq!(top_level_u64(header, b"bytes"), Some(230_400));
        assert_eq!(top_level_u64(header, b"height"), None);
        assert_eq!(top_level_u64(br#"{"error":"x"}"#, b"seq"), None);
        assert_eq!(top_level_u64(br#"{"seq":-1}"#, b"seq"), None);
    }

    /// A physics child's error with a newline or a quote in it arrives escaped: it parses,
    /// and says what the child said (it did not, borrowed: "expected a borrowed string").
    #[test]
    fn an_escaped_error_reply_parses() {
        let text = br#"{"error":"Traceback:\n  File \"physics_server.py\"\nValueError: bad"}"#;
        let reply: AdvanceReply<'_> = serde_json::from_slice(text).unwrap();
        assert_eq!(
            reply.error.as_deref(),
            Some("Traceback:\n  File \"physics_server.py\"\nValueError: bad")
        );
        let plain: AdvanceReply<'_> =
            serde_json::from_slice(br#"{"time_ns":1,"seed":2,"episodes_done":0,"finished":false}"#)
                .unwrap();
        assert!(plain.error.is_none());
        assert_eq!(plain.time_ns, Some(1));
    }

    /// A world that accepts and then never answers is an error within the reply bound,
    /// for every request a run makes (hello, frames, advance): no wait without end.
    #[test]
    fn a_world_that_stops_answering_is_an_error_not_a_hang() {
        let dir = std::env::temp_dir().join(format!("midmoe-mute-world-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let socket = dir.join("world.sock");
        let _ = std::fs::remove_file(&socket);
        let listener = std::os::unix::net::UnixListener::bind(&socket).unwrap();
        let held = std::thread::spawn(move || {
            // Accept every connection and hold it open, answering nothing.
            let mut held = Vec::new();
            for _ in 0..3 {
                held.push(listener.accept().unwrap());
            }
            std::thread::sleep(std::time::Duration::from_secs(2));
        });
        let bound = std::time::Duration::from_millis(200);
        let mute = |e: WorldError| assert!(e.to_string().contains("did not answer"), "{e}");
        let mut c = WorldClient::connect_with_timeout(&socket, bound).unwrap();
        mute(c.hello().unwrap_err());
        let mut c = WorldClient::connect_with_timeout(&socket, bound).unwrap();
        mute(c.frames(&mut Vec::new()).unwrap_err());
        let mut c = WorldClient::connect_with_timeout(&socket, bound).unwrap();
        mute(c.advance(20_000_000).unwrap_err());
        held.join().unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
