//! Host driver: transactions on one Dynamixel Protocol 2.0 bus over a [`Transport`].
//!
//! Every transaction clears stale input, sends one instruction packet and reads until the
//! replies it expects are in or its deadline ([`timing`]) passes. A failed read is always
//! an `Err`, never a made-up value (the Interbotix driver publishes its zero-initialised
//! buffers when a read fails: raw 0 is about −π rad). Group reads report per servo: one
//! servo's failure is that servo's `Err` only.
//!
//! The 50 Hz cycle — [`Driver::sync_write_goal_positions`] and [`Driver::read_state`] —
//! allocates nothing after construction: buffers are fixed, output slices are the caller's.
//!
//! Files: `ops.rs` single-servo instructions (ping, read, write, reboot, …); `group.rs`
//! sync/bulk reads, their fast variants and the state read, with `targets.rs` (who is
//! asked) and `replies.rs` (matching packets to servos); `write.rs` sync/bulk writes;
//! [`timing`] the deadlines; `error.rs` the errors; `state.rs` the values handed back.

mod error;
mod group;
mod ops;
mod replies;
mod state;
mod targets;
pub mod timing;
mod write;

#[cfg(test)]
mod tests;

use std::time::{Duration, Instant};

pub use error::{ArgumentError, BadReplyReason, DriverError};
pub use state::{Ack, PingInfo, Reading, ServoState, SyncReadMode};
pub use timing::BusTiming;

use crate::protocol::{Packet, ParseError, Parser, Status, StatusError};
use crate::transport::{Transport, TransportError};

/// Largest packet the driver receives (the parser's buffers).
pub const RX_CAPACITY: usize = 1024;
/// Largest packet the driver sends.
pub const TX_CAPACITY: usize = 1024;
/// Bytes asked of the transport per read call.
const READ_CHUNK: usize = 256;

/// What the servos' Status Return Level (address 68) is set to: which instructions they
/// answer with a status packet. Ping is always answered; broadcasts never are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum StatusReturnLevel {
    /// 0: only Ping. Reads are impossible; writes are sent unconfirmed.
    PingOnly,
    /// 1: Ping and reads. Writes are sent unconfirmed.
    PingRead,
    /// 2 (servo default): every instruction.
    #[default]
    All,
}

/// How the driver talks to the bus. The servos must be configured to match.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DriverConfig {
    /// Extra attempts for a transaction that is safe to repeat (ping, reads, writes) after
    /// a lost or damaged reply. Group reads repeat only for the servos that failed.
    pub retries: u8,
    /// The servos' Return Delay Time in µs (register 9 × 2 µs, at most 508). The servo
    /// default is 500 µs (250), which adds 4.5 ms to a 9-servo Sync Read; ALOHA sets 0.
    pub return_delay_us: u16,
    /// Slack added once to every timeout for the USB adapter and the OS. The FTDI latency
    /// timer alone holds received bytes for up to 1 ms once set as ALOHA requires (16 ms at
    /// its default, which this slack does not cover).
    pub host_latency: Duration,
    /// The servos' Status Return Level.
    pub status_return_level: StatusReturnLevel,
}

impl Default for DriverConfig {
    fn default() -> Self {
        Self {
            retries: 1,
            return_delay_us: 0,
            host_latency: Duration::from_millis(3),
            status_return_level: StatusReturnLevel::All,
        }
    }
}

/// Counters for what the driver saw on the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DriverStats {
    /// Instruction packets sent (retries included).
    pub requests: u64,
    /// Attempts repeated after a retryable failure.
    pub retries: u64,
    /// Transactions whose deadline passed with replies missing.
    pub timeouts: u64,
    /// Valid packets that were not an expected reply (other IDs, late replies, echoes).
    pub stale_packets: u64,
    /// Packets the parser rejected (bad CRC, truncated, bad LEN).
    pub parse_errors: u64,
    /// Bytes that arrived after a timed-out transaction, dropped before the next request.
    pub drained_bytes: u64,
}

/// A Dynamixel Protocol 2.0 bus master over one transport.
pub struct Driver<T: Transport> {
    transport: T,
    config: DriverConfig,
    timing: BusTiming,
    tx: Box<[u8; TX_CAPACITY]>,
    parser: Box<Parser<RX_CAPACITY>>,
    rx: Box<[u8; READ_CHUNK]>,
    stats: DriverStats,
    /// A transaction timed out: its reply may still arrive, so drain the line before the
    /// next request (Protocol 2.0 has no sequence numbers to tell a late reply apart).
    line_dirty: bool,
}

/// What a reply handler makes of one parser event.
enum Flow {
    /// Keep reading.
    Continue,
    /// A valid packet that is not for this transaction (counted).
    Ignored,
    /// The transaction has every reply it waits for.
    Done,
}

/// How reading for a transaction ended.
enum Ending {
    Done,
    TimedOut,
}

impl<T: Transport> Driver<T> {
    /// Takes over `transport`. All buffers are allocated here, once.
    pub fn new(transport: T, config: DriverConfig) -> Result<Self, DriverError> {
        let baud = transport.baud();
        if baud == 0 {
            return Err(ArgumentError::ZeroBaud.into());
        }
        Ok(Self {
            timing: BusTiming {
                baud,
                return_delay: Duration::from_micros(config.return_delay_us.into()),
                host_latency: config.host_latency,
            },
            transport,
            config,
            tx: Box::new([0; TX_CAPACITY]),
            parser: Box::new(Parser::new()),
            rx: Box::new([0; READ_CHUNK]),
            stats: DriverStats::default(),
            line_dirty: false,
        })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &DriverConfig {
        &self.config
    }

    /// The numbers the timeouts are computed from.
    pub fn timing(&self) -> &BusTiming {
        &self.timing
    }

    /// Counters of transactions, retries and errors since it was built.
    pub fn stats(&self) -> &DriverStats {
        &self.stats
    }

    /// Bytes the parser dropped while looking for a packet header (line noise).
    pub fn skipped_bytes(&self) -> usize {
        self.parser.skipped_bytes()
    }

    /// The link it drives.
    pub fn transport(&self) -> &T {
        &self.transport
    }

    /// The link, mutably. The deadlines stay those computed from its baud rate when the
    /// driver was built.
    pub fn transport_mut(&mut self) -> &mut T {
        &mut self.transport
    }

    /// Gives the link back, dropping the driver.
    pub fn into_transport(self) -> T {
        self.transport
    }

    /// Readies the line, sends `tx[..len]` and returns the deadline `timeout` after it.
    fn send(&mut self, len: usize, timeout: Duration) -> Result<Instant, DriverError> {
        self.prepare_line()?;
        let packet = self.tx.get(..len).ok_or(ArgumentError::Encode(
            crate::protocol::EncodeError::BufferTooSmall,
        ))?;
        self.transport.write_all(packet)?;
        self.stats.requests += 1;
        let sent = Instant::now();
        // An unrepresentable deadline cannot come from bounded packet sizes; if it did, an
        // immediate timeout is an error, never a made-up value.
        Ok(sent.checked_add(timeout).unwrap_or(sent))
    }

    /// Drops stale input. After a timeout, first lets a late reply arrive and drops it.
    fn prepare_line(&mut self) -> Result<(), TransportError> {
        if std::mem::take(&mut self.line_dirty) {
            let quiet = self.config.host_latency;
            // Bounded, so a babbling line cannot stall the driver.
            let now = Instant::now();
            let give_up = now.checked_add(quiet.saturating_mul(4)).unwrap_or(now);
            loop {
                let n = self.transport.read(&mut self.rx[..], quiet)?;
                self.stats.drained_bytes += n as u64;
                if n == 0 || Instant::now() >= give_up {
                    break;
                }
            }
        }
        self.transport.clear_input()?;
        self.parser.reset();
        Ok(())
    }

    /// Reads until `on_event` says `Done` or `deadline` passes, feeding the parser and
    /// following its contract: `poll` after every event; at the deadline `finish`, then
    /// `poll` again, until both are empty (so a truncated reply is reported as such).
    fn receive(
        &mut self,
        deadline: Instant,
        mut on_event: impl FnMut(Result<Packet<'_>, ParseError>) -> Flow,
    ) -> Result<Ending, TransportError> {
        loop {
            let remaining = deadline.saturating_duration_since(Instant::now());
            if remaining.is_zero() {
                return Ok(self.finish_at_deadline(&mut on_event));
            }
            let n = self.transport.read(&mut self.rx[..], remaining)?;
            let chunk = self.rx.get(..n).unwrap_or(&self.rx[..]);
            for &byte in chunk {
                let mut event = self.parser.push(byte);
                while let Some(e) = event {
                    if e.is_err() {
                        self.stats.parse_errors += 1;
                    }
                    match on_event(e) {
                        Flow::Done => return Ok(Ending::Done),
                        Flow::Ignored => self.stats.stale_packets += 1,
                        Flow::Continue => {}
                    }
                    event = self.parser.poll();
                }
            }
        }
    }

    fn finish_at_deadline(
        &mut self,
        on_event: &mut impl FnMut(Result<Packet<'_>, ParseError>) -> Flow,
    ) -> Ending {
        while let Some(error) = self.parser.finish() {
            self.stats.parse_errors += 1;
            let mut event = Some(Err(error));
            while let Some(e) = event {
                match on_event(e) {
                    Flow::Done => return Ending::Done,
                    Flow::Ignored => self.stats.stale_packets += 1,
                    Flow::Continue => {}
                }
                event = self.parser.poll();
                if matches!(event, Some(Err(_))) {
                    self.stats.parse_errors += 1;
                }
            }
        }
        Ending::TimedOut
    }

    /// Records a transaction that ended with replies missing.
    fn note_timeout(&mut self) {
        self.stats.timeouts += 1;
        self.line_dirty = true;
    }

    /// Sends `tx[..len]` without waiting for anything (broadcasts, unconfirmed writes).
    fn send_only(&mut self, len: usize) -> Result<(), DriverError> {
        self.send(len, Duration::ZERO).map(|_| ())
    }

    /// Sends `tx[..len]` to servo `id` and waits for its status packet carrying
    /// `reply_data_len` bytes; `on_status` turns a good one into the result. Repeats up to
    /// `retries` times on a retryable failure.
    fn transact<R>(
        &mut self,
        id: u8,
        len: usize,
        reply_data_len: usize,
        retries: u8,
        mut on_status: impl FnMut(Status<'_>) -> Result<R, DriverError>,
    ) -> Result<R, DriverError> {
        let reply_bytes = timing::max_status_packet_bytes(reply_data_len);
        if reply_bytes > RX_CAPACITY {
            return Err(ArgumentError::ReplyTooLong {
                bytes: reply_bytes,
                capacity: RX_CAPACITY,
            }
            .into());
        }
        let timeout = self.timing.timeout(len, 1, reply_bytes);
        let mut attempt = 0;
        loop {
            match self.transact_once(id, len, timeout, &mut on_status) {
                Err(e) if e.is_retryable() && attempt < retries => {
                    attempt += 1;
                    self.stats.retries += 1;
                }
                result => return result,
            }
        }
    }

    fn transact_once<R>(
        &mut self,
        id: u8,
        len: usize,
        timeout: Duration,
        on_status: &mut impl FnMut(Status<'_>) -> Result<R, DriverError>,
    ) -> Result<R, DriverError> {
        let deadline = self.send(len, timeout)?;
        let mut outcome = None;
        let mut first_parse_error = None;
        let mut other_id = None;
        let ending = self.receive(deadline, |event| match event {
            Err(error) => {
                first_parse_error.get_or_insert(error);
                Flow::Continue
            }
            Ok(packet) => match packet.status() {
                Ok(status) if status.id == id => {
                    outcome = Some(check_status(status).and_then(&mut *on_status));
                    Flow::Done
                }
                Ok(status) => {
                    other_id = Some(status.id);
                    Flow::Ignored
                }
                // An instruction packet: our own echo or another master's request.
                Err(_) => Flow::Ignored,
            },
        })?;
        match (ending, outcome) {
            (Ending::Done, Some(result)) => result,
            _ => Err({
                self.note_timeout();
                match (first_parse_error, other_id) {
                    (Some(error), _) => DriverError::Parse { id, error },
                    (None, Some(got_id)) => DriverError::UnexpectedReply {
                        expected_id: id,
                        got_id,
                    },
                    (None, None) => DriverError::Timeout { id },
                }
            }),
        }
    }
}

/// A status packet's error number as an `Err`; a bare alert bit is not an error (the data
/// is valid and the caller sees `alert`).
fn check_status(status: Status<'_>) -> Result<Status<'_>, DriverError> {
    status_error(status.id, status.error).map(|()| status)
}

fn status_error(id: u8, error: StatusError) -> Result<(), DriverError> {
    match error.kind() {
        None => Ok(()),
        Some(kind) => Err(DriverError::Status {
            id,
            error: kind,
            alert: error.alert(),
        }),
    }
}
