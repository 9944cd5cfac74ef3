//! A client of the world's socket (docs/world.md, "Socket protocol"): what `midmoe run`'s
//! world cameras and lockstep clock use; any other client speaks the same messages.

use std::os::unix::net::UnixStream;
use std::path::Path;

use serde::Deserialize;

use crate::WorldError;
use crate::server::{Advanced, FramesHeader, Hello};
use crate::wire::{read_message, write_message};

/// One connection to a world.
#[derive(Debug)]
pub struct WorldClient {
    stream: UnixStream,
    buf: Vec<u8>,
}

impl WorldClient {
    /// Connects to the world listening on `socket`.
    pub fn connect(socket: &Path) -> Result<Self, WorldError> {
        let stream = UnixStream::connect(socket).map_err(|source| WorldError::File {
            what: format!("cannot reach the world at {}", socket.display()),
            source,
        })?;
        Ok(Self {
            stream,
            buf: Vec::new(),
        })
    }

    fn call<T: for<'de> Deserialize<'de>>(
        &mut self,
        req: serde_json::Value,
    ) -> Result<T, WorldError> {
        let bytes = serde_json::to_vec(&req).map_err(|e| WorldError::Protocol(e.to_string()))?;
        write_message(&mut self.stream, &bytes).map_err(WorldError::Io)?;
        if !read_message(&mut self.stream, &mut self.buf).map_err(WorldError::Io)? {
            return Err(WorldError::Protocol(
                "the world closed the connection".into(),
            ));
        }
        let value: serde_json::Value =
            serde_json::from_slice(&self.buf).map_err(|e| WorldError::Protocol(e.to_string()))?;
        if let Some(e) = value.get("error").and_then(|e| e.as_str()) {
            return Err(WorldError::Physics(e.to_owned()));
        }
        serde_json::from_value(value).map_err(|e| WorldError::Protocol(e.to_string()))
    }

    /// The world's task, clock, frame size, cameras, buses and time.
    pub fn hello(&mut self) -> Result<Hello, WorldError> {
        self.call(serde_json::json!({"op": "hello"}))
    }

    /// Renders the four cameras now; their pixels (HWC RGB, one camera after another) go
    /// to `pixels`.
    pub fn frames(&mut self, pixels: &mut Vec<u8>) -> Result<FramesHeader, WorldError> {
        let header: FramesHeader = self.call(serde_json::json!({"op": "frames"}))?;
        if !read_message(&mut self.stream, pixels).map_err(WorldError::Io)? {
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
        #[derive(Deserialize)]
        struct Stamp<'a> {
            #[serde(borrow, default)]
            error: Option<&'a str>,
            #[serde(default)]
            time_ns: u64,
            #[serde(default)]
            seq: u64,
            #[serde(default)]
            bytes: usize,
        }
        write_message(&mut self.stream, br#"{"op":"frames"}"#).map_err(WorldError::Io)?;
        if !read_message(&mut self.stream, &mut self.buf).map_err(WorldError::Io)? {
            return Err(WorldError::Protocol(
                "the world closed the connection".into(),
            ));
        }
        let stamp: Stamp<'_> =
            serde_json::from_slice(&self.buf).map_err(|e| WorldError::Protocol(e.to_string()))?;
        if let Some(e) = stamp.error {
            return Err(WorldError::Physics(e.to_owned()));
        }
        let (time_ns, seq, bytes) = (stamp.time_ns, stamp.seq, stamp.bytes);
        if !read_message(&mut self.stream, pixels).map_err(WorldError::Io)? {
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
        #[derive(Deserialize)]
        struct Reply<'a> {
            #[serde(borrow, default)]
            error: Option<&'a str>,
            time_ns: Option<u64>,
            seed: Option<u64>,
            episodes_done: Option<u32>,
            finished: Option<bool>,
        }
        use std::io::Write as _;
        let mut request = [0u8; 64];
        let mut w = &mut request[..];
        write!(w, r#"{{"op":"advance","to_ns":{to_ns}}}"#).map_err(WorldError::Io)?;
        let len = 64 - w.len();
        write_message(&mut self.stream, &request[..len]).map_err(WorldError::Io)?;
        if !read_message(&mut self.stream, &mut self.buf).map_err(WorldError::Io)? {
            return Err(WorldError::Protocol(
                "the world closed the connection".into(),
            ));
        }
        let reply: Reply<'_> =
            serde_json::from_slice(&self.buf).map_err(|e| WorldError::Protocol(e.to_string()))?;
        if let Some(e) = reply.error {
            return Err(WorldError::Physics(e.to_owned()));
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
