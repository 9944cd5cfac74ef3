//! The host side of the CAN bridge: a [`Transport`] that carries Dynamixel packets to a bridge
//! board in CAN FD frames (framing: [`crate::can`]).
//!
//! [`CanBridgeTransport`] works over any socket that implements the `embedded_can` blocking
//! traits plus [`CanFdLink`] (a receive with a timeout, which `embedded_can` lacks): a real
//! [`socketcan::CanFdSocket`] through [`CanBridgeTransport::open`], or the in-memory
//! [`memory_can`] pair in tests.

// Panic freedom on any input is a requirement of this module tree (a robot arm's bus
// depends on it), so the constructs that can panic are refused outside tests.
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

use std::io;
use std::os::fd::AsFd;
use std::time::{Duration, Instant};

use embedded_can::blocking::Can;
use embedded_can::{ExtendedId, Frame};
use nix::errno::Errno;
use nix::poll::{PollFd, PollFlags, ppoll};
use nix::sys::time::TimeSpec;
use socketcan::{CanAnyFrame, CanFdSocket, CanFilter, ShouldRetry, Socket, SocketOptions};

use super::{Transport, TransportError};
use crate::can::{
    AckStatus, BusId, CanFramingError, Control, ControlAck, Direction, ErrorFrame, FrameId, Kind,
    MAX_MESSAGE_LEN, Reassembler, Segmenter, extended_parts,
};

/// A CAN socket the bridge transport can drive: `embedded_can`'s blocking traits plus what
/// they leave out.
pub trait CanFdLink: Can {
    /// Waits at most `timeout` for a frame; `Ok(None)` when none came. May return `Ok(None)`
    /// early (a signal): callers loop until their own deadline.
    fn receive_timeout(&mut self, timeout: Duration) -> Result<Option<Self::Frame>, Self::Error>;

    /// Builds a CAN FD frame. The default is [`Frame::new`], which some frame types turn into
    /// a classic frame when the payload fits 8 bytes; receivers take both.
    fn fd_frame(id: ExtendedId, data: &[u8]) -> Option<Self::Frame> {
        Self::Frame::new(id, data)
    }
}

/// The longest a single `ppoll` waits; longer timeouts loop (and `TimeSpec` cannot hold
/// `Duration::MAX`).
const MAX_POLL: Duration = Duration::from_secs(24 * 60 * 60);

impl CanFdLink for CanFdSocket {
    fn receive_timeout(
        &mut self,
        timeout: Duration,
    ) -> Result<Option<CanAnyFrame>, socketcan::Error> {
        // `ppoll` rather than `read_frame_timeout` (whole milliseconds, so a sub-millisecond
        // remainder would spin) or `set_read_timeout` (rounded up to scheduler ticks).
        let ready = {
            let mut fds = [PollFd::new(self.as_fd(), PollFlags::POLLIN)];
            ppoll(
                &mut fds,
                Some(TimeSpec::from_duration(timeout.min(MAX_POLL))),
                None,
            )
        };
        match ready {
            Ok(0) | Err(Errno::EINTR) => return Ok(None),
            Ok(_) => {}
            Err(errno) => return Err(io::Error::from(errno).into()),
        }
        match self.read_frame() {
            // Only delivered if an error mask is set; a bus error is an error, not a frame.
            Ok(CanAnyFrame::Error(frame)) => Err(frame.into()),
            Ok(frame) => Ok(Some(frame)),
            Err(error) if error.should_retry() || error.kind() == io::ErrorKind::Interrupted => {
                Ok(None)
            }
            Err(error) => Err(error.into()),
        }
    }

    /// Always an FD frame with bit-rate switching (the data phase runs at the interface's
    /// `dbitrate`), even for payloads that would fit a classic frame.
    fn fd_frame(id: ExtendedId, data: &[u8]) -> Option<CanAnyFrame> {
        socketcan::CanFdFrame::with_flags(id, data, socketcan::id::FdFlags::BRS)
            .map(CanAnyFrame::Fd)
    }
}

impl From<socketcan::Error> for TransportError {
    fn from(error: socketcan::Error) -> Self {
        match error {
            // The interface was removed (USB adapter unplugged): the link is gone.
            socketcan::Error::Io(io)
                if matches!(io.raw_os_error(), Some(libc::ENODEV) | Some(libc::ENXIO)) =>
            {
                Self::Closed
            }
            socketcan::Error::Io(io) => Self::Io(io),
            other => Self::Io(io::Error::other(other)),
        }
    }
}

/// Frames drained by one `clear_input`, so a flooded bus cannot hold it forever.
const DRAIN_LIMIT: usize = 4096;

/// A [`Transport`] to one Dynamixel bus behind a CAN bridge board.
pub struct CanBridgeTransport<S> {
    socket: S,
    bus: BusId,
    baud: u32,
    /// `seq` of the next host → bridge message.
    next_seq: u8,
    /// `seq` of the last message sent: host-side bridge errors about older ones are stale.
    last_sent: Option<u8>,
    rx: Box<Reassembler<MAX_MESSAGE_LEN>>,
    /// A reassembled reply not yet read, from `pending_at` on.
    pending: Vec<u8>,
    pending_at: usize,
}

impl CanBridgeTransport<CanFdSocket> {
    /// Opens SocketCAN interface `interface` (CAN FD enabled: `ip link set can0 type can
    /// bitrate 1000000 dbitrate 5000000 fd on`) for Dynamixel bus `bus` behind the bridge,
    /// whose UART runs at `baud` (the driver's timeouts come from it). The bridge is not
    /// contacted; see [`Self::set_bridge_baud`].
    pub fn open(interface: &str, bus: BusId, baud: u32) -> Result<Self, TransportError> {
        let socket = CanFdSocket::open(interface).map_err(|source| TransportError::Open {
            path: interface.to_owned(),
            source,
        })?;
        // Let the kernel drop everything but our bus's bridge → host frames (any kind).
        let route = FrameId::new(Kind::Data, Direction::BridgeToHost, bus).to_raw();
        let filter = CanFilter::new(
            route | libc::CAN_EFF_FLAG,
            FrameId::ROUTE_MASK | libc::CAN_EFF_FLAG | libc::CAN_RTR_FLAG,
        );
        socket
            .set_filters(&[filter])
            .map_err(|source| TransportError::Configure {
                path: interface.to_owned(),
                what: "CAN acceptance filter",
                source,
            })?;
        Ok(Self::new(socket, bus, baud))
    }
}

impl<S> CanBridgeTransport<S>
where
    S: CanFdLink + Send,
    S::Error: Into<TransportError>,
{
    /// Wraps an open socket (real or in-memory) for bus `bus` at `baud`.
    pub fn new(socket: S, bus: BusId, baud: u32) -> Self {
        Self {
            socket,
            bus,
            baud,
            next_seq: 0,
            last_sent: None,
            rx: Box::new(Reassembler::new()),
            pending: Vec::new(),
            pending_at: 0,
        }
    }

    /// The bus behind the bridge this transport talks to.
    pub fn bus(&self) -> BusId {
        self.bus
    }

    /// Gives the socket back.
    pub fn into_inner(self) -> S {
        self.socket
    }

    /// Asks the bridge to drop partial messages both ways, and forgets local ones.
    pub fn reset_bridge(&mut self, timeout: Duration) -> Result<(), TransportError> {
        match self.control(Control::Reset, timeout)? {
            AckStatus::Done => Ok(()),
            AckStatus::Refused | AckStatus::Malformed => Err(CanFramingError::BadControl {
                opcode: Control::OP_RESET,
            }
            .into()),
        }
    }

    /// Switches the bridge's UART to `baud` and, once it confirms, takes it as this
    /// transport's baud rate.
    pub fn set_bridge_baud(&mut self, baud: u32, timeout: Duration) -> Result<(), TransportError> {
        match self.control(Control::SetBaud(baud), timeout)? {
            AckStatus::Done => {
                self.baud = baud;
                Ok(())
            }
            AckStatus::Refused => Err(TransportError::UnsupportedBaud {
                path: format!("CAN bridge bus {}", self.bus),
                baud,
            }),
            AckStatus::Malformed => Err(CanFramingError::BadControl {
                opcode: Control::OP_SET_BAUD,
            }
            .into()),
        }
    }

    /// Sends a control request and waits for its answer. Anything else arriving meanwhile is
    /// dropped: a configuration step starts from a clean slate.
    fn control(
        &mut self,
        control: Control,
        timeout: Duration,
    ) -> Result<AckStatus, TransportError> {
        self.forget_input();
        let id = FrameId::new(Kind::Control, Direction::HostToBridge, self.bus);
        self.transmit(id, &control.encode())?;
        let deadline = Deadline::after(timeout);
        loop {
            let Some(frame) = self.receive_until(&deadline)? else {
                return Err(TransportError::Io(io::Error::new(
                    io::ErrorKind::TimedOut,
                    format!(
                        "the CAN bridge on bus {} did not answer {control:?}",
                        self.bus
                    ),
                )));
            };
            let Some((kind, payload)) = self.ours(&frame) else {
                continue;
            };
            if kind == Kind::Control {
                let ack = ControlAck::decode(payload)?;
                if ack.opcode == control.opcode() {
                    self.forget_input();
                    return Ok(ack.status);
                }
            }
        }
    }

    fn transmit(&mut self, id: FrameId, payload: &[u8]) -> Result<(), TransportError> {
        let frame = S::fd_frame(id.extended_id(), payload)
            .ok_or(CanFramingError::FrameUnsupported { len: payload.len() })?;
        self.socket.transmit(&frame).map_err(Into::into)
    }

    fn receive_until(&mut self, deadline: &Deadline) -> Result<Option<S::Frame>, TransportError> {
        loop {
            if let Some(frame) = self
                .socket
                .receive_timeout(deadline.remaining())
                .map_err(Into::into)?
            {
                return Ok(Some(frame));
            }
            if deadline.expired() {
                return Ok(None);
            }
        }
    }

    /// The kind and payload of a frame for this transport: ours, bridge → host, our bus.
    fn ours<'f>(&self, frame: &'f S::Frame) -> Option<(Kind, &'f [u8])> {
        let (raw, payload) = extended_parts(frame)?;
        let id = FrameId::from_raw(raw)?;
        (id.direction == Direction::BridgeToHost && id.bus == self.bus)
            .then_some((id.kind, payload))
    }

    /// Takes one received frame; `true` when a whole reply is now pending.
    fn accept(&mut self, frame: &S::Frame) -> Result<bool, TransportError> {
        let Some((kind, payload)) = self.ours(frame) else {
            return Ok(false);
        };
        match kind {
            Kind::Data => match self.rx.push(payload)? {
                Some(packet) => {
                    self.pending.clear();
                    self.pending.extend_from_slice(packet);
                    self.pending_at = 0;
                    Ok(true)
                }
                None => Ok(false),
            },
            Kind::Error => {
                let error = ErrorFrame::decode(payload)?;
                // A complaint about an older host message concerns a transaction already
                // abandoned; reporting it would fail the current one for nothing.
                if error.fault.is_host_side() && Some(error.seq) != self.last_sent {
                    return Ok(false);
                }
                Err(CanFramingError::Bridge(error.fault).into())
            }
            // Answers to control requests only matter inside `control`.
            Kind::Control => Ok(false),
        }
    }

    fn take_pending(&mut self, buf: &mut [u8]) -> usize {
        let unread = self.pending.get(self.pending_at..).unwrap_or_default();
        let n = unread.len().min(buf.len());
        if let (Some(dst), Some(src)) = (buf.get_mut(..n), unread.get(..n)) {
            dst.copy_from_slice(src);
        }
        self.pending_at = self.pending_at.saturating_add(n);
        n
    }

    fn forget_input(&mut self) {
        self.pending.clear();
        self.pending_at = 0;
        self.rx.reset();
    }
}

impl<S> Transport for CanBridgeTransport<S>
where
    S: CanFdLink + Send,
    S::Error: Into<TransportError>,
{
    fn write_all(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        let seq = self.next_seq;
        self.next_seq = seq.wrapping_add(1);
        let id = FrameId::new(Kind::Data, Direction::HostToBridge, self.bus);
        for frame in Segmenter::new(id, seq, bytes)? {
            self.transmit(id, frame.data())?;
        }
        self.last_sent = Some(seq);
        Ok(())
    }

    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError> {
        if buf.is_empty() {
            return Ok(0);
        }
        if self.pending_at < self.pending.len() {
            return Ok(self.take_pending(buf));
        }
        let deadline = Deadline::after(timeout);
        while let Some(frame) = self.receive_until(&deadline)? {
            if self.accept(&frame)? {
                return Ok(self.take_pending(buf));
            }
            if deadline.expired() {
                break;
            }
        }
        Ok(0)
    }

    fn clear_input(&mut self) -> Result<(), TransportError> {
        self.forget_input();
        // Frames already queued belong to the failed transaction.
        for _ in 0..DRAIN_LIMIT {
            if self
                .socket
                .receive_timeout(Duration::ZERO)
                .map_err(Into::into)?
                .is_none()
            {
                break;
            }
        }
        Ok(())
    }

    fn baud(&self) -> u32 {
        self.baud
    }
}

/// A point in time to wait until; `None` for a timeout too large to add to `now`.
struct Deadline(Option<Instant>);

impl Deadline {
    fn after(timeout: Duration) -> Self {
        Self(Instant::now().checked_add(timeout))
    }

    fn remaining(&self) -> Duration {
        self.0.map_or(Duration::MAX, |at| {
            at.saturating_duration_since(Instant::now())
        })
    }

    fn expired(&self) -> bool {
        self.0.is_some_and(|at| Instant::now() >= at)
    }
}

/// An in-memory CAN socket pair implementing the `embedded_can` traits, for tests and
/// simulations: what one end transmits, the other receives, in order, losslessly.
pub mod memory_can {
    use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
    use std::time::Duration;

    use super::CanFdLink;
    use crate::can::CanFdFrame;
    use crate::transport::TransportError;

    /// One end of an in-memory CAN link.
    #[derive(Debug)]
    pub struct MemoryCan {
        tx: Sender<CanFdFrame>,
        rx: Receiver<CanFdFrame>,
    }

    /// Two connected ends.
    pub fn pair() -> (MemoryCan, MemoryCan) {
        let (a_tx, b_rx) = mpsc::channel();
        let (b_tx, a_rx) = mpsc::channel();
        (
            MemoryCan { tx: a_tx, rx: a_rx },
            MemoryCan { tx: b_tx, rx: b_rx },
        )
    }

    /// The only failure: the other end was dropped.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
    #[error("the in-memory CAN peer is gone")]
    pub struct PeerGone;

    impl embedded_can::Error for PeerGone {
        fn kind(&self) -> embedded_can::ErrorKind {
            embedded_can::ErrorKind::Other
        }
    }

    impl From<PeerGone> for TransportError {
        fn from(_: PeerGone) -> Self {
            Self::Closed
        }
    }

    impl embedded_can::blocking::Can for MemoryCan {
        type Frame = CanFdFrame;
        type Error = PeerGone;

        fn transmit(&mut self, frame: &CanFdFrame) -> Result<(), PeerGone> {
            self.tx.send(frame.clone()).map_err(|_| PeerGone)
        }

        fn receive(&mut self) -> Result<CanFdFrame, PeerGone> {
            self.rx.recv().map_err(|_| PeerGone)
        }
    }

    impl CanFdLink for MemoryCan {
        fn receive_timeout(&mut self, timeout: Duration) -> Result<Option<CanFdFrame>, PeerGone> {
            match self.rx.recv_timeout(timeout) {
                Ok(frame) => Ok(Some(frame)),
                Err(RecvTimeoutError::Timeout) => Ok(None),
                Err(RecvTimeoutError::Disconnected) => Err(PeerGone),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::thread::{self, JoinHandle};

    use super::memory_can::{self, MemoryCan};
    use super::*;
    use crate::can::{Bridge, BridgeFault, CanFdFrame, UartTx};

    const BUS: BusId = BusId::new(2);
    const BRIDGE_BUFFER: usize = 1024;
    const WAIT: Duration = Duration::from_secs(2);
    /// Ping ID 1, its status, and Read 132/4 of ID 1 with its status (golden vectors).
    const PING: [u8; 10] = [0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x03, 0x00, 0x01, 0x19, 0x4E];
    const PING_STATUS: [u8; 14] = [
        0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x07, 0x00, 0x55, 0x00, 0x06, 0x04, 0x26, 0x65, 0x5D,
    ];
    const READ: [u8; 14] = [
        0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x07, 0x00, 0x02, 0x84, 0x00, 0x04, 0x00, 0x1D, 0x15,
    ];
    const READ_STATUS: [u8; 15] = [
        0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x08, 0x00, 0x55, 0x00, 0xA6, 0x00, 0x00, 0x00, 0x8C, 0xC0,
    ];
    /// A ping to ID 9: the mock answers with half a status packet, then goes quiet.
    const PING_9: [u8; 10] = [0xFF, 0xFF, 0xFD, 0x00, 0x09, 0x03, 0x00, 0x01, 0x00, 0x00];

    /// The Dynamixel bus behind the bridge's UART: golden replies, half a reply for ID 9, and
    /// an echo of anything else. Replies come back in small chunks, with line noise first.
    #[derive(Default)]
    struct MockServos {
        rx: VecDeque<Vec<u8>>,
        gap: bool,
    }

    impl UartTx for MockServos {
        type Error = &'static str;
        fn write_all(&mut self, bytes: &[u8]) -> Result<(), Self::Error> {
            let reply: Vec<u8> = match bytes {
                b if b == PING => PING_STATUS.to_vec(),
                b if b == READ => READ_STATUS.to_vec(),
                b if b == PING_9 => PING_STATUS[..6].to_vec(),
                other => other.to_vec(),
            };
            self.rx.push_back(vec![0x00, 0xFF, 0x13]);
            self.rx.extend(reply.chunks(5).map(<[u8]>::to_vec));
            self.gap = true;
            Ok(())
        }
        fn set_baud(&mut self, baud: u32) -> Result<(), Self::Error> {
            if baud.is_multiple_of(9600) || baud.is_multiple_of(1_000_000) {
                Ok(())
            } else {
                Err("unsupported")
            }
        }
    }

    /// Runs the no_std bridge on a thread, as the board's main loop would.
    fn spawn_bridge<S>(mut can: S, stop: Arc<AtomicBool>) -> JoinHandle<()>
    where
        S: CanFdLink + Send + 'static,
    {
        thread::spawn(move || {
            let mut bridge = Bridge::<BRIDGE_BUFFER>::new(BUS);
            let mut uart = MockServos::default();
            while !stop.load(Ordering::Relaxed) {
                match can.receive_timeout(Duration::from_millis(1)) {
                    Ok(Some(frame)) => {
                        let _ = bridge.host_frame(&frame, &mut uart, &mut can);
                    }
                    Ok(None) => {}
                    Err(_) => return, // the host end is gone
                }
                while let Some(chunk) = uart.rx.pop_front() {
                    let _ = bridge.uart_rx(&chunk, &mut can);
                }
                if std::mem::take(&mut uart.gap) {
                    let _ = bridge.uart_idle(&mut can);
                }
            }
        })
    }

    fn with_bridge(test: impl FnOnce(&mut CanBridgeTransport<MemoryCan>)) {
        let (host, board) = memory_can::pair();
        let stop = Arc::new(AtomicBool::new(false));
        let bridge = spawn_bridge(board, stop.clone());
        let mut transport = CanBridgeTransport::new(host, BUS, 1_000_000);
        test(&mut transport);
        stop.store(true, Ordering::Relaxed);
        drop(transport);
        bridge.join().unwrap();
    }

    /// Reads until `len` bytes came, in reads of at most `chunk` bytes.
    fn read_exactly(
        transport: &mut impl Transport,
        len: usize,
        chunk: usize,
    ) -> Result<Vec<u8>, TransportError> {
        let mut out = Vec::new();
        let mut buf = vec![0; chunk];
        while out.len() < len {
            let n = transport.read(&mut buf, WAIT)?;
            assert!(n > 0, "timed out after {} of {len} bytes", out.len());
            out.extend_from_slice(&buf[..n]);
        }
        Ok(out)
    }

    #[test]
    fn transactions_through_the_bridge() {
        with_bridge(|transport| {
            transport.write_all(&PING).unwrap();
            assert_eq!(
                read_exactly(transport, PING_STATUS.len(), 64).unwrap(),
                PING_STATUS
            );
            // A small buffer gets the reply in pieces.
            transport.write_all(&READ).unwrap();
            assert_eq!(
                read_exactly(transport, READ_STATUS.len(), 4).unwrap(),
                READ_STATUS
            );
            assert_eq!(
                transport
                    .read(&mut [0; 16], Duration::from_millis(20))
                    .unwrap(),
                0
            );
        });
    }

    #[test]
    fn long_packets_both_ways() {
        with_bridge(|transport| {
            // A 700-byte packet: 12 frames each way; the mock echoes it.
            let mut packet = vec![0xFF, 0xFF, 0xFD, 0x00, 0xFE];
            packet.extend(((700 - 7) as u16).to_le_bytes());
            packet.extend((0..700 - 7).map(|i| (i % 250) as u8));
            transport.write_all(&packet).unwrap();
            assert_eq!(read_exactly(transport, packet.len(), 1024).unwrap(), packet);
        });
    }

    #[test]
    fn a_packet_too_long_for_the_bridge_is_refused_by_it() {
        with_bridge(|transport| {
            transport.write_all(&vec![0x77; BRIDGE_BUFFER + 1]).unwrap();
            let error = transport.read(&mut [0; 64], WAIT).unwrap_err();
            let too_long = CanFramingError::TooLong {
                len: BRIDGE_BUFFER + 1,
                max: BRIDGE_BUFFER,
            };
            assert!(
                matches!(
                    error,
                    TransportError::Can(CanFramingError::Bridge(BridgeFault::HostFraming { reason }))
                        if reason == too_long.code()
                ),
                "{error:?}"
            );
        });
    }

    #[test]
    fn a_truncated_reply_is_a_bridge_timeout_error() {
        with_bridge(|transport| {
            transport.write_all(&PING_9).unwrap();
            let error = transport.read(&mut [0; 64], WAIT).unwrap_err();
            assert!(
                matches!(
                    error,
                    TransportError::Can(CanFramingError::Bridge(BridgeFault::UartTimeout {
                        received: 6
                    }))
                ),
                "{error:?}"
            );
            // The bus works on.
            transport.clear_input().unwrap();
            transport.write_all(&PING).unwrap();
            assert_eq!(
                read_exactly(transport, PING_STATUS.len(), 64).unwrap(),
                PING_STATUS
            );
        });
    }

    #[test]
    fn bridge_configuration() {
        with_bridge(|transport| {
            transport.reset_bridge(WAIT).unwrap();
            transport.set_bridge_baud(4_000_000, WAIT).unwrap();
            assert_eq!(transport.baud(), 4_000_000);
            let refused = transport.set_bridge_baud(12_345, WAIT).unwrap_err();
            assert!(
                matches!(
                    refused,
                    TransportError::UnsupportedBaud { baud: 12_345, .. }
                ),
                "{refused:?}"
            );
            assert_eq!(transport.baud(), 4_000_000);
            transport.write_all(&PING).unwrap();
            assert_eq!(
                read_exactly(transport, PING_STATUS.len(), 64).unwrap(),
                PING_STATUS
            );
        });
    }

    /// The test plays the bridge by hand on the other end of the pair.
    fn by_hand() -> (CanBridgeTransport<MemoryCan>, MemoryCan) {
        let (host, board) = memory_can::pair();
        (CanBridgeTransport::new(host, BUS, 1_000_000), board)
    }

    fn send_reply(board: &mut MemoryCan, bus: BusId, seq: u8, packet: &[u8]) {
        let id = FrameId::new(Kind::Data, Direction::BridgeToHost, bus);
        for frame in Segmenter::new(id, seq, packet).unwrap() {
            board.transmit(&frame).unwrap();
        }
    }

    fn send_error(board: &mut MemoryCan, seq: u8, fault: BridgeFault) {
        let id = FrameId::new(Kind::Error, Direction::BridgeToHost, BUS);
        board
            .transmit(
                &CanFdFrame::new_padded(id.extended_id(), &ErrorFrame { seq, fault }.encode())
                    .unwrap(),
            )
            .unwrap();
    }

    #[test]
    fn writes_are_segmented_with_rising_sequence_numbers() {
        let (mut transport, mut board) = by_hand();
        let mut reassembler = Reassembler::<MAX_MESSAGE_LEN>::new();
        let long = [0x5A; 200];
        for (seq, packet) in [(0u8, &PING[..]), (1, &long[..])] {
            transport.write_all(packet).unwrap();
            let frames = Segmenter::frame_count(packet.len());
            for i in 0..frames {
                let frame = board.receive_timeout(WAIT).unwrap().unwrap();
                let (raw, payload) = extended_parts(&frame).unwrap();
                assert_eq!(
                    FrameId::from_raw(raw),
                    Some(FrameId::new(Kind::Data, Direction::HostToBridge, BUS))
                );
                assert_eq!(payload[0], seq);
                let done = reassembler.push(payload).unwrap();
                assert_eq!(done.is_some(), i + 1 == frames);
                if let Some(message) = done {
                    assert_eq!(message, packet);
                }
            }
        }
        let too_long = vec![0; MAX_MESSAGE_LEN + 1];
        assert!(matches!(
            transport.write_all(&too_long),
            Err(TransportError::Can(CanFramingError::TooLong { .. }))
        ));
    }

    #[test]
    fn other_traffic_is_ignored() {
        let (mut transport, mut board) = by_hand();
        let standard =
            CanFdFrame::new_padded(embedded_can::StandardId::new(0x7E0).unwrap(), &[1, 2]).unwrap();
        let foreign =
            CanFdFrame::new_padded(ExtendedId::new(0x18FE_F100).unwrap(), &[0; 8]).unwrap();
        board.transmit(&standard).unwrap();
        board.transmit(&foreign).unwrap();
        send_reply(&mut board, BusId::new(7), 0, &PING_STATUS); // another arm's bus
        let host_to_bridge = FrameId::new(Kind::Data, Direction::HostToBridge, BUS);
        for frame in Segmenter::new(host_to_bridge, 0, &PING).unwrap() {
            board.transmit(&frame).unwrap(); // another host's request, looped back
        }
        send_reply(&mut board, BUS, 0, &READ_STATUS);
        assert_eq!(
            read_exactly(&mut transport, READ_STATUS.len(), 64).unwrap(),
            READ_STATUS
        );
    }

    #[test]
    fn bridge_errors_about_old_requests_are_stale() {
        let (mut transport, mut board) = by_hand();
        transport.write_all(&PING).unwrap(); // seq 0
        transport.write_all(&PING).unwrap(); // seq 1
        let rejected = BridgeFault::HostFraming { reason: 3 };
        send_error(&mut board, 0, rejected);
        assert_eq!(
            transport
                .read(&mut [0; 64], Duration::from_millis(20))
                .unwrap(),
            0
        );
        send_error(&mut board, 1, rejected);
        let error = transport.read(&mut [0; 64], WAIT).unwrap_err();
        assert!(
            matches!(error, TransportError::Can(CanFramingError::Bridge(f)) if f == rejected),
            "{error:?}"
        );
    }

    #[test]
    fn broken_replies_are_typed_errors() {
        let (mut transport, mut board) = by_hand();
        let id = FrameId::new(Kind::Data, Direction::BridgeToHost, BUS);
        let frames: Vec<_> = Segmenter::new(id, 4, &[0x11; 200]).unwrap().collect();
        board.transmit(&frames[0]).unwrap();
        board.transmit(&frames[2]).unwrap();
        let error = transport.read(&mut [0; 64], WAIT).unwrap_err();
        assert!(
            matches!(
                error,
                TransportError::Can(CanFramingError::OutOfOrder {
                    seq: 4,
                    expected: 1,
                    got: 2
                })
            ),
            "{error:?}"
        );
    }

    #[test]
    fn clear_input_drops_queued_replies() {
        let (mut transport, mut board) = by_hand();
        send_reply(&mut board, BUS, 0, &PING_STATUS);
        send_reply(&mut board, BUS, 1, &[0x22; 100]);
        // Half of a reply read, the rest pending; more frames queued.
        assert_eq!(transport.read(&mut [0; 4], WAIT).unwrap(), 4);
        transport.clear_input().unwrap();
        assert_eq!(
            transport
                .read(&mut [0; 64], Duration::from_millis(20))
                .unwrap(),
            0
        );
    }

    #[test]
    fn a_gone_peer_is_closed_and_reads_time_out_on_time() {
        let (mut transport, board) = by_hand();
        let started = Instant::now();
        assert_eq!(
            transport
                .read(&mut [0; 8], Duration::from_millis(30))
                .unwrap(),
            0
        );
        let waited = started.elapsed();
        assert!(
            waited >= Duration::from_millis(30) && waited < Duration::from_secs(1),
            "{waited:?}"
        );
        drop(board);
        assert!(matches!(
            transport.read(&mut [0; 8], WAIT),
            Err(TransportError::Closed)
        ));
        assert!(matches!(
            transport.write_all(&PING),
            Err(TransportError::Closed)
        ));
    }

    #[test]
    fn a_silent_bridge_times_out_configuration() {
        let (mut transport, _board) = by_hand();
        let error = transport
            .reset_bridge(Duration::from_millis(20))
            .unwrap_err();
        assert!(
            matches!(&error, TransportError::Io(e) if e.kind() == io::ErrorKind::TimedOut),
            "{error:?}"
        );
    }

    /// A virtual CAN FD interface this test made (`ip link add … type vcan`), deleted on
    /// drop.
    struct Vcan(String);

    impl Drop for Vcan {
        fn drop(&mut self) {
            let _ = std::process::Command::new("ip")
                .args(["link", "delete", "dev", &self.0])
                .status();
        }
    }

    /// Runs `ip ARGS`: `Err` with the kernel's error when the kernel refused it (`ip`
    /// exits 2 for that; 1 is a syntax error), a panic for anything else.
    fn ip(args: &[&str]) -> Result<(), String> {
        let out = std::process::Command::new("ip")
            .args(args)
            .output()
            .expect("`ip` (iproute2) runs: the SocketCAN test needs it");
        match out.status.code() {
            Some(0) => Ok(()),
            Some(2) => Err(String::from_utf8_lossy(&out.stderr).trim().to_owned()),
            _ => panic!(
                "ip {}: {} {}",
                args.join(" "),
                out.status,
                String::from_utf8_lossy(&out.stderr)
            ),
        }
    }

    /// Against a real SocketCAN interface: a vcan interface of its own (`ip link add dev
    /// mmvcanPID type vcan`, `mtu 72` for CAN FD, deleted afterwards), or the existing one
    /// `MIDMOE_VCAN` names. The bridge runs on a second socket on the same interface. Where
    /// the kernel refuses the interface (no vcan module, no permission), the one skip of the
    /// suite: `SKIPPED: vcan_round_trip: <the kernel's error>`.
    #[test]
    fn vcan_round_trip() {
        let (interface, _made) = match std::env::var("MIDMOE_VCAN") {
            Ok(name) => (name, None),
            Err(_) => {
                let name = format!("mmvcan{}", std::process::id() % 1_000_000);
                if let Err(kernel) = ip(&["link", "add", "dev", &name, "type", "vcan"]) {
                    // Straight to stderr, not `eprintln!`: the test harness swallows captured
                    // output of a passing test, and a skip must not pass for a run.
                    use std::io::Write;
                    let _ = writeln!(io::stderr(), "SKIPPED: vcan_round_trip: {kernel}");
                    return;
                }
                let made = Vcan(name.clone());
                ip(&["link", "set", &name, "mtu", "72", "up"])
                    .expect("a vcan interface takes mtu 72 (CAN FD)");
                (name, Some(made))
            }
        };
        let board = CanFdSocket::open(&interface).expect("open the bridge's socket");
        let stop = Arc::new(AtomicBool::new(false));
        let bridge = spawn_bridge(board, stop.clone());
        let mut transport =
            CanBridgeTransport::open(&interface, BUS, 1_000_000).expect("open the host's socket");
        transport.reset_bridge(WAIT).unwrap();
        transport.write_all(&PING).unwrap();
        assert_eq!(
            read_exactly(&mut transport, PING_STATUS.len(), 64).unwrap(),
            PING_STATUS
        );
        let mut packet = vec![0xFF, 0xFF, 0xFD, 0x00, 0xFE];
        packet.extend(((300 - 7) as u16).to_le_bytes());
        packet.extend((0..300 - 7).map(|i| i as u8));
        transport.write_all(&packet).unwrap();
        assert_eq!(
            read_exactly(&mut transport, packet.len(), 1024).unwrap(),
            packet
        );
        stop.store(true, Ordering::Relaxed);
        bridge.join().unwrap();
        eprintln!("vcan_round_trip ran against {interface}");
    }
}
