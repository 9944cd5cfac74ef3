//! Cameras of the simulated world (`midmoe world`): the four frames rendered by MuJoCo,
//! fetched over the world's socket (docs/world.md, "Socket protocol"). The four cameras
//! share one connection; the first capture of an instant asks the world for a frame set
//! and the others take their frame from it, so one set is one rendered state.

use std::path::Path;
use std::sync::{Arc, Mutex};

use midmoe_world::client::WorldClient;

use super::{Camera, CameraError, FrameMeta, check_buffer};

/// Why the world's cameras cannot be opened.
#[derive(Debug, thiserror::Error)]
#[error("world cameras at {socket}")]
pub struct WorldCameraError {
    /// The socket.
    pub socket: String,
    /// Why.
    #[source]
    pub source: midmoe_world::WorldError,
}

#[derive(Debug)]
struct Shared {
    client: WorldClient,
    pixels: Vec<u8>,
    /// The instant (run clock) the held set was fetched for.
    fetched_for: Option<u64>,
    seq: u64,
    time_ns: u64,
    /// Run clock minus world clock, measured at connect (real time; 0 offset in lockstep
    /// where both clocks are the world's).
    offset_ns: i128,
}

/// One of the world's four cameras.
#[derive(Debug)]
pub struct WorldCamera {
    shared: Arc<Mutex<Shared>>,
    index: usize,
    name: String,
    height: usize,
    width: usize,
}

/// Connects to the world at `socket` and returns its four cameras in the policy's order;
/// `now_ns` (the run's clock now) ties the world's time stamps to the run's clock.
pub fn world_cameras(socket: &Path, now_ns: u64) -> Result<Vec<WorldCamera>, WorldCameraError> {
    let err = |source| WorldCameraError {
        socket: socket.display().to_string(),
        source,
    };
    let mut client = WorldClient::connect(socket).map_err(err)?;
    let hello = client.hello().map_err(err)?;
    let shared = Arc::new(Mutex::new(Shared {
        client,
        pixels: Vec::new(),
        fetched_for: None,
        seq: 0,
        time_ns: 0,
        offset_ns: i128::from(now_ns) - i128::from(hello.time_ns),
    }));
    Ok(hello
        .cameras
        .iter()
        .enumerate()
        .map(|(index, name)| WorldCamera {
            shared: Arc::clone(&shared),
            index,
            name: name.clone(),
            height: hello.height,
            width: hello.width,
        })
        .collect())
}

impl Camera for WorldCamera {
    fn name(&self) -> &str {
        &self.name
    }

    fn height(&self) -> usize {
        self.height
    }

    fn width(&self) -> usize {
        self.width
    }

    fn capture(&mut self, now_ns: u64, out: &mut [u8]) -> Result<FrameMeta, CameraError> {
        check_buffer(self.frame_len(), out)?;
        // Only the cameras of this world share the lock, and only the camera thread takes it.
        let mut s = self.shared.lock().unwrap_or_else(|e| e.into_inner());
        if s.fetched_for != Some(now_ns) {
            let shared = &mut *s;
            let (time_ns, seq) = shared
                .client
                .frames_stamp(&mut shared.pixels)
                .map_err(|e| CameraError::Io(std::io::Error::other(e.to_string())))?;
            if shared.pixels.len() != 4 * self.frame_len() {
                return Err(CameraError::Io(std::io::Error::other(format!(
                    "the world sent {} frame bytes, four {}x{} frames were announced",
                    shared.pixels.len(),
                    self.height,
                    self.width
                ))));
            }
            shared.fetched_for = Some(now_ns);
            shared.seq = seq;
            shared.time_ns = time_ns;
        }
        let len = self.frame_len();
        let frame = s
            .pixels
            .get(self.index * len..(self.index + 1) * len)
            .ok_or(CameraError::Ended)?;
        out.copy_from_slice(frame);
        let stamped = (i128::from(s.time_ns) + s.offset_ns).max(0) as u64;
        Ok(FrameMeta {
            seq: s.seq,
            time_ns: stamped,
        })
    }
}

/// The run's clock for the world at `socket` when that world runs in lockstep: a
/// [`LockstepClock`](crate::lockstep::LockstepClock) at the world's time whose every
/// advance first steps the world there over the clock channel (`advance`). `None` for a
/// real-time world (the run then keeps the monotonic clock).
pub fn lockstep_clock(
    socket: &Path,
) -> Result<Option<crate::lockstep::LockstepClock>, WorldCameraError> {
    let err = |source| WorldCameraError {
        socket: socket.display().to_string(),
        source,
    };
    let mut client = WorldClient::connect(socket).map_err(err)?;
    let hello = client.hello().map_err(err)?;
    if hello.clock != midmoe_world::server::ClockMode::Lockstep {
        return Ok(None);
    }
    let client = Mutex::new(client);
    let warned = std::sync::atomic::AtomicBool::new(false);
    let finished = std::sync::atomic::AtomicBool::new(false);
    Ok(Some(crate::lockstep::LockstepClock::with_advance_hook(
        hello.time_ns,
        Box::new(move |t| {
            let mut c = client.lock().unwrap_or_else(|e| e.into_inner());
            // A world whose episodes are done stops: the run ends with it, nothing to say.
            // One that is gone otherwise leaves the buses silent: the safety layer handles
            // that; say it once here.
            if finished.load(std::sync::atomic::Ordering::Relaxed) {
                return;
            }
            match c.advance(t) {
                Ok(a) => finished.store(a.finished, std::sync::atomic::Ordering::Relaxed),
                Err(e) => {
                    if !warned.swap(true, std::sync::atomic::Ordering::Relaxed) {
                        eprintln!("warning: the world's clock channel at {t} ns: {e}");
                    }
                }
            }
        }),
    )))
}
