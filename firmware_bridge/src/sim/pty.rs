//! Pseudo-terminal plumbing for the simulator server: the server reads and writes the master
//! side, clients (our [`SerialTransport`](crate::transport::serial::SerialTransport), pyserial,
//! the Dynamixel SDK) open the client path as if it were a U2D2.
//!
//! Three pty facts shape this module:
//! - a fresh pty starts cooked, with echo: CR/LF translation, ^C, XON/XOFF and echo would
//!   corrupt binary packets, so raw mode is set at creation, before any client opens it;
//! - once every client-side descriptor is closed, reads on the master fail with EIO (and poll
//!   reports POLLHUP). Clients such as pyserial open and close the path repeatedly, so the
//!   pair keeps its own client-side descriptor open for its whole life;
//! - a pty delivers bytes instantly: wire time is the simulator's job, not this module's.

use std::io;
use std::os::fd::{AsFd, OwnedFd};
use std::os::unix::fs::symlink;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use nix::fcntl::{self, FcntlArg, FdFlag, OFlag};
use nix::pty::{grantpt, posix_openpt, ptsname_r, unlockpt};
use nix::sys::stat::Mode;
use nix::sys::termios::{SetArg, cfmakeraw, tcgetattr, tcsetattr};
use nix::unistd::dup;

use crate::transport::serial::{FdLink, current_baud};
use crate::transport::{Transport, TransportError};

/// Why the pty could not be set up or linked.
#[derive(Debug, thiserror::Error)]
pub enum PtyError {
    /// Creating the pseudo-terminal failed.
    #[error("cannot create a pseudo-terminal: {what}")]
    Create {
        /// The step that failed.
        what: &'static str,
        /// The OS error.
        #[source]
        source: io::Error,
    },
    /// Raw mode could not be set on the client side.
    #[error("cannot set raw mode on {path}")]
    RawMode {
        /// The client side's device path.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: io::Error,
    },
    /// The symlink could not be created (or a stale one removed).
    #[error("cannot link {link} to {target}")]
    Link {
        /// The symlink path.
        link: PathBuf,
        /// The pty device it should point to.
        target: PathBuf,
        /// The OS error.
        #[source]
        source: io::Error,
    },
    /// Something other than a symlink already lives at the link path; it is left alone.
    #[error("refusing to replace {link}: it exists and is not a symbolic link")]
    LinkOccupied {
        /// The path asked for.
        link: PathBuf,
    },
    /// The server side could not be handed out.
    #[error("cannot open the server side of the pty")]
    Server {
        /// The OS error.
        #[source]
        source: io::Error,
    },
}

/// A pseudo-terminal in raw mode: the server keeps the master, clients open
/// [`client_path`](Self::client_path).
#[derive(Debug)]
pub struct PtyPair {
    master: OwnedFd,
    /// Our own client-side descriptor: keeps the master readable (no EIO/POLLHUP) while no
    /// client is attached. Shared with every server transport for the same reason.
    client_keeper: Arc<OwnedFd>,
    client_path: PathBuf,
    links: Vec<PathBuf>,
}

impl PtyPair {
    /// Creates a pty and puts its client side in raw mode.
    pub fn open() -> Result<Self, PtyError> {
        let create = |what| {
            move |e: nix::Error| PtyError::Create {
                what,
                source: e.into(),
            }
        };
        // O_CLOEXEC: a child process (an SDK test peer) must not inherit the master, or the
        // pty would outlive us and clients would never see the hang-up.
        let master = posix_openpt(OFlag::O_RDWR | OFlag::O_NOCTTY | OFlag::O_CLOEXEC)
            .map_err(create("posix_openpt"))?;
        grantpt(&master).map_err(create("grantpt"))?;
        unlockpt(&master).map_err(create("unlockpt"))?;
        let client_path = PathBuf::from(ptsname_r(&master).map_err(create("ptsname"))?);
        let master = OwnedFd::from(master);
        set_cloexec(&master).map_err(create("FD_CLOEXEC"))?;

        let keeper = fcntl::open(
            &client_path,
            OFlag::O_RDWR | OFlag::O_NOCTTY | OFlag::O_CLOEXEC,
            Mode::empty(),
        )
        .map_err(create("open client side"))?;
        let raw = |e: nix::Error| PtyError::RawMode {
            path: client_path.clone(),
            source: e.into(),
        };
        let mut termios = tcgetattr(&keeper).map_err(raw)?;
        cfmakeraw(&mut termios);
        tcsetattr(&keeper, SetArg::TCSANOW, &termios).map_err(raw)?;

        Ok(Self {
            master,
            client_keeper: Arc::new(keeper),
            client_path,
            links: Vec::new(),
        })
    }

    /// The path clients open, e.g. `/dev/pts/7`.
    pub fn client_path(&self) -> &Path {
        &self.client_path
    }

    /// Creates a symlink at `path` pointing to the client path (a stable name such as
    /// `/tmp/midmoe-bus0` for configs). A stale symlink there is replaced; anything else is
    /// refused. The link is removed when the pair is dropped.
    pub fn link(&mut self, path: impl AsRef<Path>) -> Result<(), PtyError> {
        let link = path.as_ref().to_path_buf();
        let link_err = |source| PtyError::Link {
            link: link.clone(),
            target: self.client_path.clone(),
            source,
        };
        match std::fs::symlink_metadata(&link) {
            Ok(meta) if meta.file_type().is_symlink() => {
                std::fs::remove_file(&link).map_err(link_err)?;
            }
            Ok(_) => return Err(PtyError::LinkOccupied { link }),
            Err(e) if e.kind() == io::ErrorKind::NotFound => {}
            Err(e) => return Err(link_err(e)),
        }
        symlink(&self.client_path, &link).map_err(link_err)?;
        self.links.push(link);
        Ok(())
    }

    /// The symlinks created by [`link`](Self::link) that will be removed on drop.
    pub fn links(&self) -> &[PathBuf] {
        &self.links
    }

    /// A [`Transport`] over the master side. `baud` is what it reports (the rate the
    /// simulated bus runs at; a pty itself has none). It keeps the client side open too, so it
    /// keeps working even if this pair is dropped first (its symlinks are removed then).
    pub fn server_transport(&self, baud: u32) -> Result<PtyServerTransport, PtyError> {
        let server = |source| PtyError::Server { source };
        let fd = dup(&self.master).map_err(|e| server(e.into()))?;
        set_cloexec(&fd).map_err(|e| server(e.into()))?;
        Ok(PtyServerTransport {
            link: FdLink::new(fd).map_err(server)?,
            baud,
            _client_keeper: Arc::clone(&self.client_keeper),
        })
    }

    /// The baud rate the client side is currently configured for (what pyserial or the SDK
    /// last set), if the kernel reports one. Lets a simulator follow `setBaudRate`.
    pub fn client_baud(&self) -> Option<u32> {
        current_baud(self.client_keeper.as_fd())
    }
}

impl Drop for PtyPair {
    fn drop(&mut self) {
        // Remove only links that still point at us: someone may have re-pointed one since.
        for link in &self.links {
            if std::fs::read_link(link).is_ok_and(|target| target == self.client_path) {
                let _ = std::fs::remove_file(link);
            }
        }
    }
}

fn set_cloexec(fd: &OwnedFd) -> nix::Result<()> {
    fcntl::fcntl(fd, FcntlArg::F_SETFD(FdFlag::FD_CLOEXEC)).map(drop)
}

/// The simulator's end of a [`PtyPair`]: reads what clients write, writes their replies.
#[derive(Debug)]
pub struct PtyServerTransport {
    link: FdLink,
    baud: u32,
    _client_keeper: Arc<OwnedFd>,
}

impl PtyServerTransport {
    /// The baud rate the client side is currently configured for; see
    /// [`PtyPair::client_baud`].
    pub fn client_baud(&self) -> Option<u32> {
        current_baud(self._client_keeper.as_fd())
    }
}

impl Transport for PtyServerTransport {
    fn write_all(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        self.link.write_all(bytes, self.baud)
    }
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError> {
        self.link.read(buf, timeout)
    }
    fn clear_input(&mut self) -> Result<(), TransportError> {
        self.link.clear_input()
    }
    fn baud(&self) -> u32 {
        self.baud
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transport::serial::SerialTransport;
    use std::time::Instant;

    /// Bytes cooked mode would mangle (CR/LF translation, ^C, XON/XOFF, erase, EOF), a packet
    /// header, then every byte value.
    fn hostile_payload() -> Vec<u8> {
        let mut v = vec![
            0xFF, 0xFF, 0xFD, 0x00, 0x0A, 0x0D, 0x03, 0x11, 0x13, 0x7F, 0x04, 0x1A, 0x00, 0x0D,
            0x0A,
        ];
        v.extend(0..=255u8);
        v
    }

    fn read_exactly(t: &mut impl Transport, len: usize) -> Vec<u8> {
        let mut out = Vec::new();
        let mut buf = [0u8; 512];
        while out.len() < len {
            let n = t.read(&mut buf, Duration::from_secs(10)).unwrap();
            assert_ne!(n, 0, "timed out after {} of {len} bytes", out.len());
            out.extend_from_slice(&buf[..n]);
        }
        assert_eq!(out.len(), len, "more bytes than sent");
        out
    }

    fn round_trip(baud: u32) {
        let pty = PtyPair::open().unwrap();
        let mut server = pty.server_transport(baud).unwrap();
        let mut client = SerialTransport::open(pty.client_path(), baud).unwrap();
        assert_eq!(client.baud(), baud);
        assert!(client.is_pty());
        let payload = hostile_payload();

        client.write_all(&payload).unwrap();
        assert_eq!(read_exactly(&mut server, payload.len()), payload);
        server.write_all(&payload).unwrap();
        assert_eq!(read_exactly(&mut client, payload.len()), payload);

        // Nothing extra (no echo) came back on either side.
        let mut buf = [0u8; 64];
        assert_eq!(server.read(&mut buf, Duration::from_millis(20)).unwrap(), 0);
        assert_eq!(client.read(&mut buf, Duration::from_millis(20)).unwrap(), 0);
    }

    #[test]
    fn round_trip_at_1_mbps() {
        round_trip(1_000_000);
    }

    #[test]
    fn round_trip_at_4_5_mbps() {
        round_trip(4_500_000);
    }

    #[test]
    fn client_baud_follows_the_client() {
        let pty = PtyPair::open().unwrap();
        let server = pty.server_transport(1_000_000).unwrap();
        let _client = SerialTransport::open(pty.client_path(), 4_500_000).unwrap();
        // Linux ptys store the termios2 BOTHER rate the client set: this checks the encoding.
        assert_eq!(pty.client_baud(), Some(4_500_000));
        assert_eq!(server.client_baud(), Some(4_500_000));
    }

    #[test]
    fn large_writes_complete_with_a_slow_reader() {
        // More than the pty buffers hold: the writer must wait for room (EAGAIN + poll).
        let pty = PtyPair::open().unwrap();
        let mut server = pty.server_transport(4_000_000).unwrap();
        let client = SerialTransport::open(pty.client_path(), 4_000_000).unwrap();
        let payload: Vec<u8> = (0..256 * 1024).map(|i| (i * 7 % 251) as u8).collect();
        let len = payload.len();
        let reader = std::thread::spawn(move || {
            let mut client = client;
            read_exactly(&mut client, len)
        });
        server.write_all(&payload).unwrap();
        assert_eq!(reader.join().unwrap(), payload);
    }

    #[test]
    fn server_survives_client_reconnect() {
        let pty = PtyPair::open().unwrap();
        let mut server = pty.server_transport(1_000_000).unwrap();
        let mut buf = [0u8; 64];

        let mut first = SerialTransport::open(pty.client_path(), 1_000_000).unwrap();
        first.write_all(b"\xFF\xFF\xFD\x00one").unwrap();
        assert_eq!(read_exactly(&mut server, 7), b"\xFF\xFF\xFD\x00one");
        drop(first);

        // No client attached: the master must time out quietly, not fail with EIO/Closed.
        assert_eq!(server.read(&mut buf, Duration::from_millis(20)).unwrap(), 0);
        // A reply nobody reads; the next client must not see it (it flushes on open).
        server.write_all(b"stale").unwrap();

        let mut second = SerialTransport::open(pty.client_path(), 1_000_000).unwrap();
        second.write_all(b"\x0D\x0Atwo").unwrap();
        assert_eq!(read_exactly(&mut server, 5), b"\x0D\x0Atwo");
        server.write_all(b"\x03\x11\x13").unwrap();
        assert_eq!(read_exactly(&mut second, 3), b"\x03\x11\x13");
    }

    #[test]
    fn raw_mode_is_set_before_any_client() {
        let pty = PtyPair::open().unwrap();
        let fd = fcntl::open(
            pty.client_path(),
            OFlag::O_RDWR | OFlag::O_NOCTTY,
            Mode::empty(),
        )
        .unwrap();
        let t = tcgetattr(&fd).unwrap();
        use nix::sys::termios::{LocalFlags, OutputFlags};
        assert!(
            !t.local_flags
                .intersects(LocalFlags::ECHO | LocalFlags::ICANON)
        );
        assert!(!t.output_flags.contains(OutputFlags::OPOST));
    }

    #[test]
    fn server_read_timeout_returns_zero() {
        let pty = PtyPair::open().unwrap();
        let mut server = pty.server_transport(1_000_000).unwrap();
        let mut buf = [0u8; 8];
        let timeout = Duration::from_millis(50);
        let start = Instant::now();
        assert_eq!(server.read(&mut buf, timeout).unwrap(), 0);
        let elapsed = start.elapsed();
        assert!(elapsed >= timeout / 2 && elapsed < timeout + Duration::from_secs(5));
    }

    #[test]
    fn server_outlives_the_pair() {
        let pty = PtyPair::open().unwrap();
        let path = pty.client_path().to_path_buf();
        let mut server = pty.server_transport(1_000_000).unwrap();
        drop(pty);
        let mut client = SerialTransport::open(&path, 1_000_000).unwrap();
        client.write_all(b"hi").unwrap();
        assert_eq!(read_exactly(&mut server, 2), b"hi");
    }

    fn tmp_dir(tag: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("midmoe-pty-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn symlink_created_replaced_and_removed() {
        let dir = tmp_dir("link");
        let link = dir.join("bus0");
        // A stale link from a crashed run is replaced.
        symlink("/dev/pts/does-not-exist", &link).unwrap();
        let mut pty = PtyPair::open().unwrap();
        pty.link(&link).unwrap();
        assert_eq!(std::fs::read_link(&link).unwrap(), pty.client_path());
        assert_eq!(pty.links(), std::slice::from_ref(&link));

        // Clients can open the bus through the link.
        let mut server = pty.server_transport(1_000_000).unwrap();
        let mut client = SerialTransport::open(&link, 1_000_000).unwrap();
        client.write_all(&[0xFF, 0xFD]).unwrap();
        assert_eq!(read_exactly(&mut server, 2), [0xFF, 0xFD]);

        drop(pty);
        assert!(
            std::fs::symlink_metadata(&link).is_err(),
            "link left behind"
        );
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn symlink_refuses_to_replace_a_file() {
        let dir = tmp_dir("occupied");
        let file = dir.join("config.toml");
        std::fs::write(&file, b"precious").unwrap();
        let mut pty = PtyPair::open().unwrap();
        let err = pty.link(&file).unwrap_err();
        assert!(matches!(err, PtyError::LinkOccupied { .. }), "{err:?}");
        drop(pty);
        assert_eq!(std::fs::read(&file).unwrap(), b"precious");
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn symlink_into_missing_directory_is_an_error() {
        let mut pty = PtyPair::open().unwrap();
        let err = pty.link("/nonexistent-midmoe-dir/bus0").unwrap_err();
        assert!(matches!(err, PtyError::Link { .. }), "{err:?}");
        assert!(pty.links().is_empty());
    }
}
