//! Serves a [`ServoBus`](super::ServoBus) on any [`Transport`] from a background thread, emulating the wire.
//!
//! - Input is parsed with the streaming [`Parser`]; garbage, bad CRCs and truncated packets
//!   are counted and ignored. A gap of more than 1.5 ms inside a packet drops it, as a servo
//!   does.
//! - A pty or an in-memory pipe delivers bytes instantly, so time is emulated: a request is
//!   processed when its last byte would have arrived at the bus baud (10 bits per byte, from
//!   when its first byte arrived, or from when the wire went quiet if it was still busy), and
//!   each reply is written when its last byte would have been sent: request end + return
//!   delay(s) + its wire time, Sync Read replies back to back.
//! - Waits read the transport (a timed read, so no busy loop) until 200 µs before the
//!   deadline, then spin on non-blocking reads. Reading while waiting stamps each input
//!   chunk when it arrives, not when the server gets round to it: a Sync Read sent right
//!   behind a Sync Write starts on the wire when the write ends. A packet is dropped for a
//!   1.5 ms gap only when the gap certainly happened (bytes that were already waiting when
//!   a busy server read them are taken as continuous).
//! - The servo models are stepped by real elapsed time (`Instant`) at least every
//!   [`IDLE_POLL`]; the models themselves never read a clock.
//! - Wire faults ([`FaultRates`](super::FaultRates)) are drawn per reply from the seeded injector; a silent bus
//!   neither executes nor answers.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use super::faults::{FaultInjector, ReplyFate, SimControl, corrupt_byte};
use crate::protocol::{Packet, ParseError, Parser, wire_time_ns};
use crate::transport::{Transport, TransportError};

/// Largest packet the server accepts (LEN + 7).
pub const MAX_PACKET: usize = 4096;
/// A servo drops a packet whose bytes are further apart than this.
pub const INTER_BYTE_GAP: Duration = Duration::from_micros(1500);
/// The longest the server waits for input before stepping the models again.
pub const IDLE_POLL: Duration = Duration::from_millis(2);
/// Waits sleep until this long before a deadline, then spin.
const SPIN_WINDOW: Duration = Duration::from_micros(200);
/// Longest single wait, so a stop request is noticed during long (late-reply) waits.
const SLEEP_SLICE: Duration = Duration::from_millis(10);

/// What the server has seen and done so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SimStats {
    /// Instruction packets received intact (including those a silent bus ignored).
    pub requests: u64,
    /// Status packets written (corrupted and late ones included).
    pub replies: u64,
    /// Replies never sent (fault injection).
    pub dropped: u64,
    /// Replies sent with a flipped byte.
    pub corrupted: u64,
    /// Replies sent late.
    pub late: u64,
    /// Bytes skipped while looking for a packet header.
    pub garbage_bytes: u64,
    /// Packets rejected by the parser (bad CRC, length or ID).
    pub bad_packets: u64,
    /// Packets cut short (line idle, or an inter-byte gap over 1.5 ms).
    pub truncated: u64,
    /// Transport failures the server carried on after (a reply nobody read, I/O errors).
    pub io_errors: u64,
}

impl core::fmt::Display for SimStats {
    /// `12 requests, 11 replies, 1 dropped, 0 corrupted, 0 late, 0 bad packets, …`: what
    /// `midmoe run` and `midmoe servo-sim` print when a simulated bus stops.
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "{} requests, {} replies, {} dropped, {} corrupted, {} late, {} bad packets, {} truncated, {} garbage bytes, {} I/O errors",
            self.requests,
            self.replies,
            self.dropped,
            self.corrupted,
            self.late,
            self.bad_packets,
            self.truncated,
            self.garbage_bytes,
            self.io_errors
        )
    }
}

#[derive(Debug, Default)]
struct Counters {
    requests: AtomicU64,
    replies: AtomicU64,
    dropped: AtomicU64,
    corrupted: AtomicU64,
    late: AtomicU64,
    garbage_bytes: AtomicU64,
    bad_packets: AtomicU64,
    truncated: AtomicU64,
    io_errors: AtomicU64,
    /// Times the server found the transport empty with no packet half-read (see
    /// [`SimServer::wait_drained`]).
    idle_reads: AtomicU64,
}

impl Counters {
    fn bump(counter: &AtomicU64) {
        counter.fetch_add(1, Ordering::Relaxed);
    }

    fn snapshot(&self) -> SimStats {
        let get = |c: &AtomicU64| c.load(Ordering::Relaxed);
        SimStats {
            requests: get(&self.requests),
            replies: get(&self.replies),
            dropped: get(&self.dropped),
            corrupted: get(&self.corrupted),
            late: get(&self.late),
            garbage_bytes: get(&self.garbage_bytes),
            bad_packets: get(&self.bad_packets),
            truncated: get(&self.truncated),
            io_errors: get(&self.io_errors),
        }
    }
}

/// Why the server could not start or did not end cleanly.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The OS refused to start the thread.
    #[error("cannot start the simulator thread")]
    Spawn(#[source] std::io::Error),
    /// The server thread panicked; its stats are lost.
    #[error("the simulator thread panicked")]
    Panicked,
}

/// A running simulator; stops (and joins its thread) on [`stop`](Self::stop) or drop.
#[derive(Debug)]
pub struct SimServer {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    counters: Arc<Counters>,
    control: SimControl,
}

impl SimServer {
    /// Serves `control`'s bus on `transport`; `seed` drives the fault injector.
    pub fn spawn<T: Transport + 'static>(
        transport: T,
        control: SimControl,
        seed: u64,
    ) -> Result<Self, ServerError> {
        let stop = Arc::new(AtomicBool::new(false));
        let counters = Arc::new(Counters::default());
        let mut server = Server {
            transport,
            control: control.clone(),
            counters: Arc::clone(&counters),
            stop: Arc::clone(&stop),
            closed: false,
            parser: Box::new(Parser::new()),
            injector: FaultInjector::new(seed),
            pending: VecDeque::new(),
            read_buf: Box::new([0; 1024]),
            model_time: Instant::now(),
            wire_free_at: Instant::now(),
            packet_seen_at: None,
            last_byte_at: Instant::now(),
            quiet_since: Instant::now(),
        };
        let thread = thread::Builder::new()
            .name("midmoe-servo-sim".into())
            .spawn(move || server.run())
            .map_err(ServerError::Spawn)?;
        Ok(Self {
            stop,
            thread: Some(thread),
            counters,
            control,
        })
    }

    /// Faults, hardware errors and direct access to the servos, while it runs.
    pub fn control(&self) -> &SimControl {
        &self.control
    }

    /// Runs the server thread under `SCHED_FIFO` at `priority`. A simulator stands in for
    /// hardware that never waits for the host's CPU: in the same process as a busy policy it
    /// needs real-time priority to answer on time. Returns the errno when not permitted.
    pub fn set_realtime(&self, priority: u8) -> Result<(), i32> {
        use std::os::unix::thread::JoinHandleExt;
        let Some(thread) = &self.thread else {
            return Err(libc::ESRCH);
        };
        let param = libc::sched_param {
            sched_priority: i32::from(priority),
        };
        // SAFETY: the pthread_t belongs to our live, not yet joined server thread; `param`
        // is a valid sched_param.
        let rc =
            unsafe { libc::pthread_setschedparam(thread.as_pthread_t(), libc::SCHED_FIFO, &param) };
        if rc == 0 { Ok(()) } else { Err(rc) }
    }

    /// What the server has seen and done so far.
    pub fn stats(&self) -> SimStats {
        self.counters.snapshot()
    }

    /// Waits until the server has taken in and served every byte written to its transport
    /// before this call (it then finds the transport empty twice, between packets). A
    /// lockstep world calls it before stepping physics, so a Sync Write the host sent just
    /// before it slept is applied at the same simulated instant every run. `false` when
    /// `timeout` passed first or the server stopped.
    pub fn wait_drained(&self, timeout: Duration) -> bool {
        let start = self.counters.idle_reads.load(Ordering::SeqCst);
        let deadline = Instant::now() + timeout;
        while self.counters.idle_reads.load(Ordering::SeqCst) < start + 2 {
            if !self.is_running() || Instant::now() >= deadline {
                return false;
            }
            thread::sleep(Duration::from_micros(50));
        }
        true
    }

    /// Whether the thread still serves (it ends when the transport closes).
    pub fn is_running(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }

    /// Stops the thread and returns the final counters.
    pub fn stop(mut self) -> Result<SimStats, ServerError> {
        self.shutdown()?;
        Ok(self.stats())
    }

    fn shutdown(&mut self) -> Result<(), ServerError> {
        self.stop.store(true, Ordering::SeqCst);
        match self.thread.take() {
            Some(thread) => thread.join().map_err(|_| ServerError::Panicked),
            None => Ok(()),
        }
    }
}

impl Drop for SimServer {
    fn drop(&mut self) {
        // A panic has already been reported by the thread itself; nothing more to do here.
        let _ = self.shutdown();
    }
}

/// A packet copied out of the parser, so the parser can be used again while it is served.
struct OwnedPacket {
    id: u8,
    instruction: u8,
    params: Vec<u8>,
    raw_params: Vec<u8>,
    wire_len: u16,
}

impl OwnedPacket {
    fn new(packet: &Packet<'_>) -> Self {
        Self {
            id: packet.id,
            instruction: packet.instruction,
            params: packet.params.to_vec(),
            raw_params: packet.raw_params.to_vec(),
            wire_len: packet.wire_len,
        }
    }

    fn packet(&self) -> Packet<'_> {
        Packet {
            id: self.id,
            instruction: self.instruction,
            params: &self.params,
            raw_params: &self.raw_params,
            wire_len: self.wire_len,
        }
    }
}

/// Bytes as they came off the transport. They arrived after `earliest` (when the transport
/// was last seen empty) and by `at` (when they were read).
struct Chunk {
    earliest: Instant,
    at: Instant,
    bytes: Vec<u8>,
}

/// The server thread's state.
struct Server<T> {
    transport: T,
    control: SimControl,
    counters: Arc<Counters>,
    stop: Arc<AtomicBool>,
    /// The transport closed for good.
    closed: bool,
    parser: Box<Parser<MAX_PACKET>>,
    injector: FaultInjector,
    /// Input read while serving earlier packets (waits read the transport, so that bytes
    /// are stamped when they arrive rather than when the server gets round to them).
    pending: VecDeque<Chunk>,
    read_buf: Box<[u8; 1024]>,
    /// How far the servo models have been stepped.
    model_time: Instant,
    /// When the last byte on the emulated wire (request or reply) is done.
    wire_free_at: Instant,
    /// When the first byte of the packet being received arrived.
    packet_seen_at: Option<Instant>,
    /// When the last byte received arrived (at the latest).
    last_byte_at: Instant,
    /// When the transport was last seen drained.
    quiet_since: Instant,
}

impl<T: Transport> Server<T> {
    fn run(&mut self) {
        while !self.stop.load(Ordering::SeqCst) && !self.closed {
            let Some(chunk) = self.next_chunk() else {
                continue;
            };
            // Only a gap that certainly happened drops the packet: a busy or descheduled
            // server cannot tell when bytes waiting in the transport arrived.
            if self.parser.in_packet()
                && chunk.earliest.saturating_duration_since(self.last_byte_at) > INTER_BYTE_GAP
            {
                self.drop_partial_packet();
            }
            self.last_byte_at = chunk.at;
            for &byte in &chunk.bytes {
                let was_in_packet = self.parser.in_packet();
                let event = self
                    .parser
                    .push(byte)
                    .map(|r| r.map(|p| OwnedPacket::new(&p)));
                if !was_in_packet && self.parser.in_packet() {
                    self.packet_seen_at = Some(chunk.at);
                }
                self.handle_events(event);
            }
            self.counters
                .garbage_bytes
                .store(self.parser.skipped_bytes() as u64, Ordering::Relaxed);
        }
    }

    /// The oldest unparsed input, waiting for some if there is none (and stepping the
    /// models meanwhile). `None` when nothing came: then a packet left incomplete for longer
    /// than [`INTER_BYTE_GAP`] is dropped.
    fn next_chunk(&mut self) -> Option<Chunk> {
        if let Some(chunk) = self.pending.pop_front() {
            return Some(chunk);
        }
        let timeout = if self.parser.in_packet() {
            INTER_BYTE_GAP
                .saturating_sub(self.last_byte_at.elapsed())
                .max(Duration::from_micros(50))
        } else {
            IDLE_POLL
        };
        self.pump(timeout);
        self.step_models(Instant::now());
        if self.pending.is_empty() && !self.parser.in_packet() {
            Counters::bump(&self.counters.idle_reads);
        }
        let chunk = self.pending.pop_front();
        if chunk.is_none()
            && self.parser.in_packet()
            && self
                .quiet_since
                .saturating_duration_since(self.last_byte_at)
                > INTER_BYTE_GAP
        {
            self.drop_partial_packet();
        }
        chunk
    }

    /// Reads what the transport has within `timeout` into [`Server::pending`].
    fn pump(&mut self, timeout: Duration) {
        let result = self.transport.read(&mut self.read_buf[..], timeout);
        let now = Instant::now();
        match result {
            Ok(0) => self.quiet_since = now,
            Ok(n) => {
                self.pending.push_back(Chunk {
                    earliest: self.quiet_since,
                    at: now,
                    bytes: self.read_buf.get(..n).unwrap_or_default().to_vec(),
                });
                // A full buffer may have left more behind, which arrived before now.
                if n < self.read_buf.len() {
                    self.quiet_since = now;
                }
            }
            // The client end is gone for good (an in-memory peer dropped): stop serving.
            Err(TransportError::Closed) => self.closed = true,
            Err(_) => {
                Counters::bump(&self.counters.io_errors);
                // A failing transport must not turn the wait loops into a busy loop.
                thread::sleep(timeout.min(Duration::from_millis(1)));
            }
        }
    }

    fn handle_events(&mut self, mut event: Option<Result<OwnedPacket, ParseError>>) {
        while let Some(result) = event {
            match result {
                Ok(packet) => self.serve(&packet),
                Err(ParseError::Truncated { .. }) => Counters::bump(&self.counters.truncated),
                Err(_) => Counters::bump(&self.counters.bad_packets),
            }
            event = self.parser.poll().map(|r| r.map(|p| OwnedPacket::new(&p)));
        }
    }

    /// The line went quiet inside a packet: the servo forgets it (bytes after its first one
    /// are searched again, they may hold a packet).
    fn drop_partial_packet(&mut self) {
        while let Some(error) = self.parser.finish() {
            self.handle_events(Some(Err(error)));
        }
        self.packet_seen_at = None;
    }

    fn step_models(&mut self, now: Instant) {
        let dt = now.saturating_duration_since(self.model_time);
        if dt.is_zero() {
            return;
        }
        self.model_time = now;
        self.control.with_bus(|bus| bus.step(dt));
    }

    fn serve(&mut self, owned: &OwnedPacket) {
        let packet = owned.packet();
        if packet.is_status() {
            return;
        }
        Counters::bump(&self.counters.requests);
        self.control.record(&packet);
        let baud = self.control.with_bus(|bus| bus.baud());
        let seen = self.packet_seen_at.take().unwrap_or_else(Instant::now);
        let request_end = later(
            seen.max(self.wire_free_at),
            ns(wire_time_ns(packet.wire_bytes(), baud)),
        );
        self.wire_free_at = request_end;
        // The servos act once the request's last byte is in.
        if !self.wait_until(request_end) {
            return;
        }
        self.step_models(Instant::now());
        if self.control.is_silent() {
            return;
        }
        let replies = self.control.with_bus(|bus| bus.dispatch(&packet));
        let rates = self.control.fault_rates();
        for reply in replies {
            let mut due = later(request_end, ns(reply.end_ns()));
            let mut bytes = reply.bytes;
            match self.injector.fate(&rates, bytes.len()) {
                ReplyFate::Deliver => {}
                ReplyFate::Drop => {
                    Counters::bump(&self.counters.dropped);
                    continue;
                }
                ReplyFate::Corrupt { index } => {
                    corrupt_byte(&mut bytes, index);
                    Counters::bump(&self.counters.corrupted);
                }
                ReplyFate::Late { by } => {
                    due = later(due, by);
                    Counters::bump(&self.counters.late);
                }
            }
            if !self.wait_until(due) {
                return;
            }
            match self.transport.write_all(&bytes) {
                Ok(()) => Counters::bump(&self.counters.replies),
                Err(TransportError::Closed) => {
                    self.closed = true;
                    return;
                }
                // Nobody reading (a pty with no client) or an I/O error: the reply is lost.
                Err(_) => Counters::bump(&self.counters.io_errors),
            }
            self.wire_free_at = self.wire_free_at.max(due);
        }
    }

    /// Waits until `deadline`: blocks reading the transport until [`SPIN_WINDOW`] before it,
    /// then spins on non-blocking reads. Returns false if asked to stop (or the transport
    /// closed) meanwhile.
    fn wait_until(&mut self, deadline: Instant) -> bool {
        loop {
            if self.stop.load(Ordering::SeqCst) || self.closed {
                return false;
            }
            let now = Instant::now();
            let Some(left) = deadline
                .checked_duration_since(now)
                .filter(|d| !d.is_zero())
            else {
                return true;
            };
            // Spinning still polls the transport, so input keeps its arrival time.
            self.pump(left.saturating_sub(SPIN_WINDOW).min(SLEEP_SLICE));
        }
    }
}

/// Longest emulated wire or delay time: a baud of 0 makes wire times "infinite".
const MAX_EMULATED: Duration = Duration::from_secs(10);

fn ns(nanos: u64) -> Duration {
    Duration::from_nanos(nanos).min(MAX_EMULATED)
}

/// `t + d`, or `t` itself where that would overflow (`Instant + Duration` panics then).
fn later(t: Instant, d: Duration) -> Instant {
    t.checked_add(d).unwrap_or(t)
}
