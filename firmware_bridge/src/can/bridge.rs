//! The bridge board's side of the framing: CAN frames from the host become Dynamixel packets on
//! a UART, and status packets cut from the UART byte stream become CAN frames to the host.
//!
//! `no_std` and allocation free, so it runs on the board's microcontroller. The firmware owns
//! the peripherals and calls in: [`Bridge::host_frame`] for each received CAN frame,
//! [`Bridge::uart_rx`] with received UART bytes, [`Bridge::uart_idle`] on an inter-byte gap and
//! [`Bridge::uart_fault`] on a UART error. Frames go out through any
//! [`embedded_can::blocking::Can`]. A board with several Dynamixel buses runs one `Bridge` per
//! UART, each with its own bus id.

use embedded_can::{Frame, blocking::Can};
use heapless::Vec;

use super::framing::{
    AckStatus, BusId, Control, ControlAck, Direction, ErrorFrame, FrameId, Kind, MAX_MESSAGE_LEN,
    Reassembler, Segmenter, extended_parts,
};
use super::{BridgeFault, CanFramingError, UartFault};

/// The Dynamixel Protocol 2.0 packet header.
const HEADER: [u8; 4] = [0xFF, 0xFF, 0xFD, 0x00];
/// Header, ID and the two LEN bytes: after these the packet's length is known.
const PREFIX_LEN: usize = 7;
/// The smallest status packet (empty OK status), which any bridge buffer must hold.
const MIN_STATUS_LEN: usize = 11;

/// The transmit half of the UART to the Dynamixel bus.
///
/// On a half-duplex line the implementation drives the direction pin and must keep the line's
/// echo of its own bytes out of [`Bridge::uart_rx`], or the host gets its instruction back.
pub trait UartTx {
    /// The UART driver's error.
    type Error;
    /// Sends one whole instruction packet.
    fn write_all(&mut self, bytes: &[u8]) -> Result<(), Self::Error>;
    /// Changes the line speed in bits per second.
    fn set_baud(&mut self, baud: u32) -> Result<(), Self::Error>;
}

/// Why a frame to the host was not sent.
#[derive(Debug, thiserror::Error)]
pub enum CanSendError<C> {
    /// The CAN peripheral failed.
    #[error("CAN transmit failed: {0:?}")]
    Can(C),
    /// The peripheral's frame type cannot carry the payload (a classic-only controller).
    #[error("the CAN peripheral cannot carry a {len}-byte frame")]
    FrameUnsupported {
        /// Payload bytes of the frame.
        len: usize,
    },
    /// The message cannot be segmented (unreachable: the buffer bound keeps it in range).
    #[error("cannot segment the message: {0}")]
    Framing(CanFramingError),
}

/// Why handling a host frame failed. Framing errors in the host's frames are not failures of
/// the bridge: they are reported to the host and returned as [`HostEvent::Rejected`].
#[derive(Debug, thiserror::Error)]
pub enum BridgeError<U, C> {
    /// The UART refused to transmit (the host was told with an error frame).
    #[error("UART transmit failed: {0:?}")]
    Uart(U),
    /// A frame to the host could not be sent.
    #[error(transparent)]
    Send(CanSendError<C>),
}

impl<U, C> From<CanSendError<C>> for BridgeError<U, C> {
    fn from(error: CanSendError<C>) -> Self {
        Self::Send(error)
    }
}

/// What a host frame led to, for the firmware's log.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HostEvent {
    /// Not for this bridge: foreign traffic, another bus, or the bridge → host direction.
    Ignored,
    /// A segment was taken (or dropped as the rest of an already rejected message).
    Pending,
    /// A complete packet of `len` bytes went out on the UART.
    Forwarded {
        /// Packet bytes sent.
        len: usize,
    },
    /// A reset request was carried out.
    Reset,
    /// The UART now runs at this baud rate.
    BaudSet(u32),
    /// The UART refused this baud rate (the host got a `Refused` answer).
    BaudRefused(u32),
    /// The host's frames were malformed; the host got an error frame or a `Malformed` answer.
    Rejected(CanFramingError),
}

/// What one UART byte completed.
enum RxEvent {
    /// A whole packet is in the buffer.
    Packet,
    /// A packet of this many bytes (LEN + 7) does not fit; its bytes are being skipped.
    TooLong(usize),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RxState {
    /// Looking for the header; `matched` bytes of it seen.
    Hunt { matched: u8 },
    /// Inside a packet; `total` is known once LEN has arrived.
    Packet { total: Option<usize> },
    /// Skipping the rest of a packet too long for the buffer.
    Skip { remaining: usize },
}

/// Cuts Protocol 2.0 packets out of the UART byte stream by header and LEN alone.
#[derive(Debug, Clone)]
struct Deframer<const N: usize> {
    buf: Vec<u8, N>,
    state: RxState,
}

impl<const N: usize> Deframer<N> {
    const fn new() -> Self {
        Self {
            buf: Vec::new(),
            state: RxState::Hunt { matched: 0 },
        }
    }

    fn reset(&mut self) {
        self.buf.clear();
        self.state = RxState::Hunt { matched: 0 };
    }

    /// The bytes received of the packet in progress, if a header has been seen.
    fn in_progress(&self) -> Option<usize> {
        match self.state {
            RxState::Packet { .. } => Some(self.buf.len()),
            RxState::Hunt { .. } | RxState::Skip { .. } => None,
        }
    }

    fn packet(&self) -> &[u8] {
        &self.buf
    }

    fn push(&mut self, byte: u8) -> Option<RxEvent> {
        match self.state {
            RxState::Hunt { matched } => {
                let matched = Self::hunt(matched, byte);
                if usize::from(matched) == HEADER.len() {
                    self.buf = Vec::from_array(HEADER);
                    self.state = RxState::Packet { total: None };
                } else {
                    self.state = RxState::Hunt { matched };
                }
                None
            }
            RxState::Skip { remaining } => {
                let remaining = remaining.saturating_sub(1);
                self.state = if remaining == 0 {
                    RxState::Hunt { matched: 0 }
                } else {
                    RxState::Skip { remaining }
                };
                None
            }
            RxState::Packet { total } => {
                if self.buf.push(byte).is_err() {
                    // Unreachable: `total` was checked against N and N holds the prefix.
                    self.reset();
                    return None;
                }
                let total = match total {
                    Some(total) => total,
                    None if self.buf.len() < PREFIX_LEN => return None,
                    None => {
                        let len = match self.buf.get(5..PREFIX_LEN) {
                            Some(&[lo, hi]) => u16::from_le_bytes([lo, hi]),
                            _ => 0,
                        };
                        let total = usize::from(len) + PREFIX_LEN;
                        if total > N {
                            self.buf.clear();
                            self.state = RxState::Skip {
                                remaining: usize::from(len),
                            };
                            return Some(RxEvent::TooLong(total));
                        }
                        self.state = RxState::Packet { total: Some(total) };
                        total
                    }
                };
                if self.buf.len() < total {
                    return None;
                }
                // The packet stays in `buf` until the next header starts a new one.
                self.state = RxState::Hunt { matched: 0 };
                Some(RxEvent::Packet)
            }
        }
    }

    /// Header matching that survives overlaps: in `FF FF FF FD 00` the header starts at the
    /// second `FF`, so a third `FF` keeps two matched.
    const fn hunt(matched: u8, byte: u8) -> u8 {
        match (matched, byte) {
            (0, 0xFF) => 1,
            (1, 0xFF) | (2, 0xFF) => 2,
            (2, 0xFD) => 3,
            (3, 0x00) => 4,
            (_, 0xFF) => 1,
            _ => 0,
        }
    }
}

/// The bridge for one Dynamixel bus, buffering packets of up to `N` bytes each way.
///
/// `N` must be at least 11 (the smallest status packet) and at most [`MAX_MESSAGE_LEN`]; a
/// value outside fails to compile. 256 covers a Fast Sync Read of an arm several times over.
#[derive(Debug, Clone)]
pub struct Bridge<const N: usize> {
    bus: BusId,
    from_host: Reassembler<N>,
    from_uart: Deframer<N>,
    /// The bridge → host `seq` of the next message.
    seq: u8,
}

impl<const N: usize> Bridge<N> {
    /// A bridge for bus `bus` with empty buffers. `N` bounds a packet either way: at least
    /// 11 (a status packet), at most [`MAX_MESSAGE_LEN`](super::MAX_MESSAGE_LEN), checked at
    /// compile time.
    pub const fn new(bus: BusId) -> Self {
        const {
            assert!(
                N >= MIN_STATUS_LEN,
                "a bridge buffer must hold an 11-byte status packet"
            );
            assert!(
                N <= MAX_MESSAGE_LEN,
                "a bridge buffer cannot exceed the framing's limit"
            );
        }
        Self {
            bus,
            from_host: Reassembler::new(),
            from_uart: Deframer::new(),
            seq: 0,
        }
    }

    /// The bus this bridge serves (its frames carry this [`BusId`](super::BusId)).
    pub const fn bus(&self) -> BusId {
        self.bus
    }

    /// Handles one frame received from CAN. Complete packets go out on `uart`; answers and
    /// error frames go to the host through `can`.
    pub fn host_frame<F, U, C>(
        &mut self,
        frame: &F,
        uart: &mut U,
        can: &mut C,
    ) -> Result<HostEvent, BridgeError<U::Error, C::Error>>
    where
        F: Frame,
        U: UartTx,
        C: Can,
    {
        let Some((raw, payload)) = extended_parts(frame) else {
            return Ok(HostEvent::Ignored);
        };
        let Some(id) = FrameId::from_raw(raw) else {
            return Ok(HostEvent::Ignored);
        };
        if id.direction != Direction::HostToBridge || id.bus != self.bus {
            return Ok(HostEvent::Ignored);
        }
        match id.kind {
            Kind::Data => self.host_data(payload, uart, can),
            Kind::Control => self.host_control(payload, uart, can),
            // Error frames travel bridge → host only.
            Kind::Error => Ok(HostEvent::Ignored),
        }
    }

    fn host_data<U: UartTx, C: Can>(
        &mut self,
        payload: &[u8],
        uart: &mut U,
        can: &mut C,
    ) -> Result<HostEvent, BridgeError<U::Error, C::Error>> {
        let bus = self.bus;
        let seq = payload.first().copied().unwrap_or(0);
        match self.from_host.push(payload) {
            Ok(None) => Ok(HostEvent::Pending),
            Ok(Some(packet)) => match uart.write_all(packet) {
                Ok(()) => Ok(HostEvent::Forwarded { len: packet.len() }),
                Err(error) => {
                    send_error(can, bus, seq, BridgeFault::UartWrite)?;
                    Err(BridgeError::Uart(error))
                }
            },
            Err(error) => {
                send_error(
                    can,
                    bus,
                    seq,
                    BridgeFault::HostFraming {
                        reason: error.code(),
                    },
                )?;
                Ok(HostEvent::Rejected(error))
            }
        }
    }

    fn host_control<U: UartTx, C: Can>(
        &mut self,
        payload: &[u8],
        uart: &mut U,
        can: &mut C,
    ) -> Result<HostEvent, BridgeError<U::Error, C::Error>> {
        let (opcode, status, event) = match Control::decode(payload) {
            Ok(Control::Reset) => {
                self.from_host.reset();
                self.from_uart.reset();
                (Control::OP_RESET, AckStatus::Done, HostEvent::Reset)
            }
            Ok(Control::SetBaud(baud)) => {
                // Bytes half-received at the old speed are garbage at the new one.
                self.from_uart.reset();
                match uart.set_baud(baud) {
                    Ok(()) => (
                        Control::OP_SET_BAUD,
                        AckStatus::Done,
                        HostEvent::BaudSet(baud),
                    ),
                    Err(_) => (
                        Control::OP_SET_BAUD,
                        AckStatus::Refused,
                        HostEvent::BaudRefused(baud),
                    ),
                }
            }
            Err(error) => {
                let opcode = payload.first().copied().unwrap_or(0);
                (opcode, AckStatus::Malformed, HostEvent::Rejected(error))
            }
        };
        let id = FrameId::new(Kind::Control, Direction::BridgeToHost, self.bus);
        send_frame(can, id, &ControlAck { opcode, status }.encode())?;
        Ok(event)
    }

    /// Handles bytes received from the Dynamixel bus; returns how many status packets went to
    /// the host. On a CAN failure the rest of `bytes` and the packet in progress are dropped.
    pub fn uart_rx<C: Can>(
        &mut self,
        bytes: &[u8],
        can: &mut C,
    ) -> Result<usize, CanSendError<C::Error>> {
        let mut forwarded: usize = 0;
        for &byte in bytes {
            let result = match self.from_uart.push(byte) {
                None => continue,
                Some(RxEvent::Packet) => {
                    let seq = self.next_seq();
                    let id = FrameId::new(Kind::Data, Direction::BridgeToHost, self.bus);
                    forwarded = forwarded.saturating_add(1);
                    send_message(can, id, seq, self.from_uart.packet())
                }
                Some(RxEvent::TooLong(len)) => {
                    let seq = self.next_seq();
                    let len = u16::try_from(len).unwrap_or(u16::MAX);
                    send_error(can, self.bus, seq, BridgeFault::PacketTooLong { len })
                }
            };
            if let Err(error) = result {
                self.from_uart.reset();
                return Err(error);
            }
        }
        Ok(forwarded)
    }

    /// The UART saw an inter-byte gap. A half-received packet is dropped and reported as a bus
    /// timeout; returns how many of its bytes had arrived.
    pub fn uart_idle<C: Can>(
        &mut self,
        can: &mut C,
    ) -> Result<Option<usize>, CanSendError<C::Error>> {
        let partial = self.from_uart.in_progress();
        self.from_uart.reset();
        let Some(received) = partial else {
            return Ok(None);
        };
        let seq = self.next_seq();
        let fault = BridgeFault::UartTimeout {
            received: u16::try_from(received).unwrap_or(u16::MAX),
        };
        send_error(can, self.bus, seq, fault)?;
        Ok(Some(received))
    }

    /// The UART reported a receive fault. The packet in progress (if any) is dropped, and the
    /// host is told either way: the lost bytes may have been a header.
    pub fn uart_fault<C: Can>(
        &mut self,
        fault: UartFault,
        can: &mut C,
    ) -> Result<(), CanSendError<C::Error>> {
        self.from_uart.reset();
        let seq = self.next_seq();
        send_error(can, self.bus, seq, BridgeFault::Uart(fault))
    }

    fn next_seq(&mut self) -> u8 {
        let seq = self.seq;
        self.seq = seq.wrapping_add(1);
        seq
    }
}

fn send_frame<C: Can>(
    can: &mut C,
    id: FrameId,
    payload: &[u8],
) -> Result<(), CanSendError<C::Error>> {
    let frame = C::Frame::new(id.extended_id(), payload)
        .ok_or(CanSendError::FrameUnsupported { len: payload.len() })?;
    can.transmit(&frame).map_err(CanSendError::Can)
}

fn send_message<C: Can>(
    can: &mut C,
    id: FrameId,
    seq: u8,
    message: &[u8],
) -> Result<(), CanSendError<C::Error>> {
    for frame in Segmenter::new(id, seq, message).map_err(CanSendError::Framing)? {
        send_frame(can, id, embedded_can::Frame::data(&frame))?;
    }
    Ok(())
}

fn send_error<C: Can>(
    can: &mut C,
    bus: BusId,
    seq: u8,
    fault: BridgeFault,
) -> Result<(), CanSendError<C::Error>> {
    let id = FrameId::new(Kind::Error, Direction::BridgeToHost, bus);
    send_frame(can, id, &ErrorFrame { seq, fault }.encode())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::can::CanFdFrame;
    use embedded_can::ErrorKind;
    use proptest::prelude::*;

    const BUS: BusId = BusId::new(1);
    const TO_BRIDGE: FrameId = FrameId::new(Kind::Data, Direction::HostToBridge, BUS);
    const H: [u8; 4] = HEADER;
    /// Ping ID 1 and its status (golden vectors).
    const PING: [u8; 10] = [0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x03, 0x00, 0x01, 0x19, 0x4E];
    const PING_STATUS: [u8; 14] = [
        0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x07, 0x00, 0x55, 0x00, 0x06, 0x04, 0x26, 0x65, 0x5D,
    ];
    /// Empty OK status, ID 1.
    const OK_STATUS: [u8; 11] = [
        0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x04, 0x00, 0x55, 0x00, 0xA1, 0x0C,
    ];

    /// Collects what the bridge sends to the host.
    #[derive(Default)]
    struct Host {
        frames: std::vec::Vec<CanFdFrame>,
        fail: bool,
    }

    impl Can for Host {
        type Frame = CanFdFrame;
        type Error = ErrorKind;
        fn transmit(&mut self, frame: &CanFdFrame) -> Result<(), ErrorKind> {
            if self.fail {
                return Err(ErrorKind::Acknowledge);
            }
            self.frames.push(frame.clone());
            Ok(())
        }
        fn receive(&mut self) -> Result<CanFdFrame, ErrorKind> {
            Err(ErrorKind::Other)
        }
    }

    impl Host {
        /// Splits what arrived into reassembled data messages and error frames, checking ids.
        fn take(
            &mut self,
        ) -> (
            std::vec::Vec<std::vec::Vec<u8>>,
            std::vec::Vec<ErrorFrame>,
            std::vec::Vec<ControlAck>,
        ) {
            let mut reassembler = Reassembler::<MAX_MESSAGE_LEN>::new();
            let (mut messages, mut errors, mut acks) = (vec![], vec![], vec![]);
            for frame in self.frames.drain(..) {
                let (raw, payload) = extended_parts(&frame).unwrap();
                let id = FrameId::from_raw(raw).unwrap();
                assert_eq!((id.direction, id.bus), (Direction::BridgeToHost, BUS));
                match id.kind {
                    Kind::Data => {
                        if let Some(message) = reassembler.push(payload).unwrap() {
                            messages.push(message.to_vec());
                        }
                    }
                    Kind::Error => errors.push(ErrorFrame::decode(payload).unwrap()),
                    Kind::Control => acks.push(ControlAck::decode(payload).unwrap()),
                }
            }
            (messages, errors, acks)
        }
    }

    /// The UART's transmit side: records packets, accepts a few baud rates.
    #[derive(Default)]
    struct Uart {
        written: std::vec::Vec<std::vec::Vec<u8>>,
        baud: u32,
        broken: bool,
    }

    impl UartTx for Uart {
        type Error = &'static str;
        fn write_all(&mut self, bytes: &[u8]) -> Result<(), Self::Error> {
            if self.broken {
                return Err("TX stuck");
            }
            self.written.push(bytes.to_vec());
            Ok(())
        }
        fn set_baud(&mut self, baud: u32) -> Result<(), Self::Error> {
            if ![57_600, 1_000_000, 2_000_000, 4_000_000].contains(&baud) {
                return Err("unsupported baud");
            }
            self.baud = baud;
            Ok(())
        }
    }

    fn host_frames(id: FrameId, seq: u8, message: &[u8]) -> std::vec::Vec<CanFdFrame> {
        Segmenter::new(id, seq, message).unwrap().collect()
    }

    /// A syntactically valid packet of `len` bytes (CRC not valid: the bridge does not care).
    fn packet(id: u8, len: usize) -> std::vec::Vec<u8> {
        let mut packet = H.to_vec();
        packet.push(id);
        packet.extend(((len - 7) as u16).to_le_bytes());
        packet.extend((0..len - 7).map(|i| (i % 200) as u8 + 1));
        packet
    }

    fn frame(id: FrameId, payload: &[u8]) -> CanFdFrame {
        CanFdFrame::new_padded(id.extended_id(), payload).unwrap()
    }

    #[test]
    fn host_packets_reach_the_uart_whole() {
        let (mut bridge, mut uart, mut host) =
            (Bridge::<512>::new(BUS), Uart::default(), Host::default());
        let long = packet(0xFE, 300);
        for message in [PING.as_slice(), &long] {
            let frames = host_frames(TO_BRIDGE, 5, message);
            let (last, rest) = frames.split_last().unwrap();
            for f in rest {
                assert_eq!(
                    bridge.host_frame(f, &mut uart, &mut host),
                    Ok(HostEvent::Pending)
                );
            }
            assert_eq!(
                bridge.host_frame(last, &mut uart, &mut host),
                Ok(HostEvent::Forwarded { len: message.len() })
            );
        }
        assert_eq!(uart.written, [PING.to_vec(), long]);
        assert!(host.frames.is_empty(), "nothing to say to the host");
    }

    #[test]
    fn frames_for_someone_else_are_ignored() {
        let (mut bridge, mut uart, mut host) =
            (Bridge::<64>::new(BUS), Uart::default(), Host::default());
        let ping = &host_frames(TO_BRIDGE, 0, &PING)[0];
        let other_bus = host_frames(
            FrameId::new(Kind::Data, Direction::HostToBridge, BusId::new(2)),
            0,
            &PING,
        );
        let wrong_way = host_frames(
            FrameId::new(Kind::Data, Direction::BridgeToHost, BUS),
            0,
            &PING,
        );
        let foreign = CanFdFrame::new_padded(
            embedded_can::ExtendedId::new(0x18FE_F100).unwrap(),
            ping.data(),
        )
        .unwrap();
        let standard =
            CanFdFrame::new_padded(embedded_can::StandardId::new(0x123).unwrap(), &[1]).unwrap();
        let error_from_host = frame(
            FrameId::new(Kind::Error, Direction::HostToBridge, BUS),
            &[1, 0, 0, 0],
        );
        for f in [
            &other_bus[0],
            &wrong_way[0],
            &foreign,
            &standard,
            &error_from_host,
        ] {
            assert_eq!(
                bridge.host_frame(f, &mut uart, &mut host),
                Ok(HostEvent::Ignored)
            );
        }
        assert!(uart.written.is_empty() && host.frames.is_empty());
    }

    #[test]
    fn broken_host_frames_are_reported_to_the_host() {
        let (mut bridge, mut uart, mut host) =
            (Bridge::<512>::new(BUS), Uart::default(), Host::default());
        let frames = host_frames(TO_BRIDGE, 8, &packet(1, 200));
        let error = CanFramingError::OutOfOrder {
            seq: 8,
            expected: 1,
            got: 2,
        };
        assert_eq!(
            bridge.host_frame(&frames[0], &mut uart, &mut host),
            Ok(HostEvent::Pending)
        );
        assert_eq!(
            bridge.host_frame(&frames[2], &mut uart, &mut host),
            Ok(HostEvent::Rejected(error))
        );
        // The rest of the broken message is dropped without another report.
        assert_eq!(
            bridge.host_frame(&frames[3], &mut uart, &mut host),
            Ok(HostEvent::Pending)
        );
        let (_, errors, _) = host.take();
        assert_eq!(
            errors,
            [ErrorFrame {
                seq: 8,
                fault: BridgeFault::HostFraming {
                    reason: error.code()
                }
            }]
        );
        assert!(uart.written.is_empty());
    }

    #[test]
    fn a_uart_that_cannot_send_is_reported() {
        let (mut bridge, mut uart, mut host) = (
            Bridge::<64>::new(BUS),
            Uart {
                broken: true,
                ..Uart::default()
            },
            Host::default(),
        );
        let ping = &host_frames(TO_BRIDGE, 3, &PING)[0];
        assert!(matches!(
            bridge.host_frame(ping, &mut uart, &mut host),
            Err(BridgeError::Uart("TX stuck"))
        ));
        assert_eq!(
            host.take().1,
            [ErrorFrame {
                seq: 3,
                fault: BridgeFault::UartWrite
            }]
        );
    }

    #[test]
    fn control_requests_are_answered() {
        let (mut bridge, mut uart, mut host) =
            (Bridge::<64>::new(BUS), Uart::default(), Host::default());
        let control = FrameId::new(Kind::Control, Direction::HostToBridge, BUS);
        let send = |bridge: &mut Bridge<64>, uart: &mut Uart, host: &mut Host, request: Control| {
            bridge.host_frame(&frame(control, &request.encode()), uart, host)
        };
        assert_eq!(
            send(
                &mut bridge,
                &mut uart,
                &mut host,
                Control::SetBaud(4_000_000)
            ),
            Ok(HostEvent::BaudSet(4_000_000))
        );
        assert_eq!(uart.baud, 4_000_000);
        assert_eq!(
            send(&mut bridge, &mut uart, &mut host, Control::SetBaud(123)),
            Ok(HostEvent::BaudRefused(123))
        );
        assert_eq!(uart.baud, 4_000_000);

        // A reset drops a half-received host message and a half-received UART packet.
        let frames = host_frames(TO_BRIDGE, 1, &packet(1, 64)); // two frames
        assert_eq!(
            bridge.host_frame(&frames[0], &mut uart, &mut host),
            Ok(HostEvent::Pending)
        );
        assert_eq!(bridge.uart_rx(&PING_STATUS[..6], &mut host), Ok(0));
        assert_eq!(
            send(&mut bridge, &mut uart, &mut host, Control::Reset),
            Ok(HostEvent::Reset)
        );
        assert_eq!(
            bridge.uart_idle(&mut host),
            Ok(None),
            "nothing half-received any more"
        );

        let malformed = bridge.host_frame(&frame(control, &[0x33]), &mut uart, &mut host);
        assert_eq!(
            malformed,
            Ok(HostEvent::Rejected(CanFramingError::BadControl {
                opcode: 0x33
            }))
        );

        let acks = host.take().2;
        let ack = |opcode, status| ControlAck { opcode, status };
        assert_eq!(
            acks,
            [
                ack(Control::OP_SET_BAUD, AckStatus::Done),
                ack(Control::OP_SET_BAUD, AckStatus::Refused),
                ack(Control::OP_RESET, AckStatus::Done),
                ack(0x33, AckStatus::Malformed),
            ]
        );
    }

    #[test]
    fn status_packets_are_cut_from_the_byte_stream() {
        let (mut bridge, mut host) = (Bridge::<512>::new(BUS), Host::default());
        let long = packet(2, 300);
        // Garbage, a header overlapped by an extra FF, a false start, then packets.
        let mut stream = vec![0x00, 0x12, 0xFF, 0xFF, 0xFD, 0x01, 0xFF];
        stream.extend(PING_STATUS);
        stream.extend(OK_STATUS);
        stream.extend([0xAA, 0xFF]);
        stream.extend(&long);
        assert_eq!(bridge.uart_rx(&stream, &mut host), Ok(3));
        let (messages, errors, _) = host.take();
        assert_eq!(messages, [PING_STATUS.to_vec(), OK_STATUS.to_vec(), long]);
        assert!(errors.is_empty());
    }

    #[test]
    fn a_gap_mid_packet_is_a_bus_timeout() {
        let (mut bridge, mut host) = (Bridge::<64>::new(BUS), Host::default());
        assert_eq!(bridge.uart_rx(&[0xFF, 0xFF], &mut host), Ok(0));
        assert_eq!(
            bridge.uart_idle(&mut host),
            Ok(None),
            "a half header is just noise"
        );
        assert_eq!(bridge.uart_rx(&PING_STATUS[..9], &mut host), Ok(0));
        assert_eq!(bridge.uart_idle(&mut host), Ok(Some(9)));
        // The next packet is whole again and uses the next sequence number.
        assert_eq!(bridge.uart_rx(&PING_STATUS, &mut host), Ok(1));
        let (messages, errors, _) = host.take();
        assert_eq!(
            errors,
            [ErrorFrame {
                seq: 0,
                fault: BridgeFault::UartTimeout { received: 9 }
            }]
        );
        assert_eq!(messages, [PING_STATUS.to_vec()]);
        assert_eq!(host_seq(&bridge), 2);
    }

    fn host_seq<const N: usize>(bridge: &Bridge<N>) -> u8 {
        bridge.seq
    }

    #[test]
    fn an_oversized_packet_is_skipped_and_reported() {
        let (mut bridge, mut host) = (Bridge::<32>::new(BUS), Host::default());
        let mut stream = packet(1, 40);
        stream.extend(PING_STATUS);
        assert_eq!(bridge.uart_rx(&stream, &mut host), Ok(1));
        let (messages, errors, _) = host.take();
        assert_eq!(
            errors,
            [ErrorFrame {
                seq: 0,
                fault: BridgeFault::PacketTooLong { len: 40 }
            }]
        );
        assert_eq!(messages, [PING_STATUS.to_vec()]);

        // A huge declared length saturates in the report.
        let mut bridge = Bridge::<32>::new(BUS);
        assert_eq!(
            bridge.uart_rx(&[0xFF, 0xFF, 0xFD, 0x00, 0x01, 0xFF, 0xFF], &mut host),
            Ok(0)
        );
        assert_eq!(
            host.take().1,
            [ErrorFrame {
                seq: 0,
                fault: BridgeFault::PacketTooLong { len: u16::MAX }
            }]
        );
    }

    #[test]
    fn uart_faults_drop_the_packet_and_are_reported() {
        let (mut bridge, mut host) = (Bridge::<64>::new(BUS), Host::default());
        assert_eq!(bridge.uart_rx(&PING_STATUS[..8], &mut host), Ok(0));
        assert_eq!(bridge.uart_fault(UartFault::Overrun, &mut host), Ok(()));
        assert_eq!(
            bridge.uart_rx(&PING_STATUS[8..], &mut host),
            Ok(0),
            "the tail alone is no packet"
        );
        assert_eq!(
            host.take().1,
            [ErrorFrame {
                seq: 0,
                fault: BridgeFault::Uart(UartFault::Overrun)
            }]
        );
    }

    #[test]
    fn a_can_failure_drops_the_packet_in_progress() {
        let (mut bridge, mut host) = (
            Bridge::<64>::new(BUS),
            Host {
                fail: true,
                ..Host::default()
            },
        );
        let mut stream = PING_STATUS.to_vec();
        stream.extend(&OK_STATUS[..5]);
        assert_eq!(
            bridge.uart_rx(&stream, &mut host),
            Err(CanSendError::Can(ErrorKind::Acknowledge))
        );
        host.fail = false;
        assert_eq!(bridge.uart_rx(&OK_STATUS[5..], &mut host), Ok(0));
        assert_eq!(bridge.uart_idle(&mut host), Ok(None));
    }

    #[test]
    fn a_classic_only_peripheral_is_refused_cleanly() {
        /// A classic CAN frame: 8 bytes at most.
        struct ClassicFrame(CanFdFrame);
        impl Frame for ClassicFrame {
            fn new(id: impl Into<embedded_can::Id>, data: &[u8]) -> Option<Self> {
                (data.len() <= 8).then(|| CanFdFrame::new_padded(id, data).map(Self))?
            }
            fn new_remote(_: impl Into<embedded_can::Id>, _: usize) -> Option<Self> {
                None
            }
            fn is_extended(&self) -> bool {
                self.0.is_extended()
            }
            fn is_remote_frame(&self) -> bool {
                false
            }
            fn id(&self) -> embedded_can::Id {
                self.0.id()
            }
            fn dlc(&self) -> usize {
                self.0.dlc()
            }
            fn data(&self) -> &[u8] {
                self.0.data()
            }
        }
        struct Classic(usize);
        impl Can for Classic {
            type Frame = ClassicFrame;
            type Error = ErrorKind;
            fn transmit(&mut self, _: &ClassicFrame) -> Result<(), ErrorKind> {
                self.0 += 1;
                Ok(())
            }
            fn receive(&mut self) -> Result<ClassicFrame, ErrorKind> {
                Err(ErrorKind::Other)
            }
        }
        let mut bridge = Bridge::<64>::new(BUS);
        let mut can = Classic(0);
        // A status packet needs 18 bytes (padded to 20); an error frame fits 8.
        assert_eq!(
            bridge.uart_rx(&PING_STATUS, &mut can),
            Err(CanSendError::FrameUnsupported { len: 20 })
        );
        assert_eq!(bridge.uart_fault(UartFault::Noise, &mut can), Ok(()));
        assert_eq!(can.0, 1);
    }

    impl PartialEq for CanSendError<ErrorKind> {
        fn eq(&self, other: &Self) -> bool {
            match (self, other) {
                (Self::Can(a), Self::Can(b)) => a == b,
                (Self::FrameUnsupported { len: a }, Self::FrameUnsupported { len: b }) => a == b,
                (Self::Framing(a), Self::Framing(b)) => a == b,
                _ => false,
            }
        }
    }

    impl PartialEq for BridgeError<&'static str, ErrorKind> {
        fn eq(&self, other: &Self) -> bool {
            match (self, other) {
                (Self::Uart(a), Self::Uart(b)) => a == b,
                (Self::Send(a), Self::Send(b)) => a == b,
                _ => false,
            }
        }
    }

    proptest! {
        #[test]
        fn end_to_end_with_arbitrary_uart_chunks(
            request_len in 10..400usize,
            reply_lens in proptest::collection::vec(11..400usize, 1..4),
            garbage in proptest::collection::vec(any::<u8>().prop_filter("no FF", |b| *b != 0xFF), 0..20),
            cuts in proptest::collection::vec(any::<prop::sample::Index>(), 0..12),
            seq in any::<u8>(),
        ) {
            let (mut bridge, mut uart, mut host) = (Bridge::<400>::new(BUS), Uart::default(), Host::default());
            // Host → frames → bridge → UART.
            let request = packet(0xFE, request_len);
            for f in host_frames(TO_BRIDGE, seq, &request) {
                bridge.host_frame(&f, &mut uart, &mut host).unwrap();
            }
            prop_assert_eq!(&uart.written, &vec![request]);

            // UART replies, split anywhere → bridge → frames → host reassembler.
            let replies: std::vec::Vec<_> = reply_lens.iter().map(|&len| packet(1, len)).collect();
            let mut stream = garbage.clone();
            for reply in &replies {
                stream.extend(reply);
            }
            let mut points: std::vec::Vec<usize> = cuts.iter().map(|c| c.index(stream.len() + 1)).collect();
            points.sort_unstable();
            let mut forwarded: usize = 0;
            let mut start = 0;
            for end in points.into_iter().chain([stream.len()]) {
                forwarded += bridge.uart_rx(&stream[start..end], &mut host).unwrap();
                start = end;
            }
            prop_assert_eq!(forwarded, replies.len());
            prop_assert_eq!(bridge.uart_idle(&mut host).unwrap(), None);
            let (messages, errors, _) = host.take();
            prop_assert!(errors.is_empty());
            prop_assert_eq!(messages, replies);
        }

        #[test]
        fn arbitrary_input_never_panics(
            events in proptest::collection::vec(
                prop_oneof![
                    (any::<u32>(), proptest::collection::vec(any::<u8>(), 0..=64)).prop_map(|(id, data)| (0u8, id, data)),
                    (Just(TO_BRIDGE.to_raw()), proptest::collection::vec(any::<u8>(), 0..=64)).prop_map(|(id, data)| (0u8, id, data)),
                    (Just(FrameId::new(Kind::Control, Direction::HostToBridge, BUS).to_raw()), proptest::collection::vec(any::<u8>(), 0..=8)).prop_map(|(id, data)| (0u8, id, data)),
                    proptest::collection::vec(any::<u8>(), 0..80).prop_map(|data| (1u8, 0, data)),
                    Just((1u8, 0, PING_STATUS.to_vec())),
                    Just((2u8, 0, vec![])),
                    (0..4u8).prop_map(|f| (3u8, u32::from(f), vec![])),
                ],
                0..80,
            ),
        ) {
            let (mut bridge, mut uart, mut host) = (Bridge::<64>::new(BUS), Uart::default(), Host::default());
            for (what, id, data) in events {
                match what {
                    0 => {
                        let id = embedded_can::ExtendedId::new(id & 0x1FFF_FFFF).unwrap();
                        let f = CanFdFrame::new_padded(id, &data).unwrap();
                        let _ = bridge.host_frame(&f, &mut uart, &mut host);
                    }
                    1 => { let _ = bridge.uart_rx(&data, &mut host); }
                    2 => { let _ = bridge.uart_idle(&mut host); }
                    _ => {
                        let fault = [UartFault::Framing, UartFault::Overrun, UartFault::Parity, UartFault::Noise][id as usize];
                        let _ = bridge.uart_fault(fault, &mut host);
                    }
                }
            }
            for packet in &uart.written {
                prop_assert!(packet.len() <= 64);
            }
            for f in &host.frames {
                prop_assert!(FrameId::from_raw(extended_parts(f).unwrap().0).is_some());
            }
        }
    }
}
