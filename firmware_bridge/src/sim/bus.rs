//! A bus of simulated servos: dispatches one instruction packet to the servos it addresses
//! and returns their status packets, each with the time it starts on the wire relative to
//! the end of the request.
//!
//! Who executes and who answers:
//! - Unicast: the servo whose ID matches executes and answers (Status Return Level
//!   permitting); servos whose Secondary ID matches execute Write, Reg Write and Action
//!   (RAM only) and never answer.
//! - Broadcast: everyone executes; only Ping, Sync Read, Bulk Read and their fast variants
//!   are answered. Broadcast Ping is answered in ID order, Sync/Bulk Read in the order
//!   listed; a listed ID with no servo (or one at Status Return Level 0) stays silent and
//!   the next reply follows the last one that was sent. Broadcast Factory Reset "all" is
//!   ignored (X-series firmware 42+).
//! - Sync Write and Bulk Write entries apply to the servo with that ID, or else to servos
//!   whose Secondary ID it is (an own-ID entry wins, as the e-manual gives ID priority).
//! - Status Return Level: 0 answers Ping only, 1 Ping and reads, 2 everything. The level
//!   and Return Delay Time in force when a request arrives apply to its answer, so the Write
//!   that sets level 0 (or a new delay) is still answered as before.
//! - Undecodable instructions addressed to a servo get status error 2 (Instruction) at
//!   Status Return Level 2. Status packets on the bus are ignored.
//! - Fast Sync/Bulk Read: one packet. If a listed servo cannot answer, the real bus yields a
//!   broken packet; here the packet stops where that servo's block would begin (nothing at
//!   all if it is the first), so the client sees a truncated reply and times out.
//!
//! Timing: each servo waits its Return Delay Time (9) × 2 µs after the previous packet on
//! the wire — the request for the first reply, the previous reply for the others.

use std::time::Duration;

use super::servo::{Addressed, Servo};
use crate::protocol::{
    BROADCAST_ID, Command, FactoryResetMode, FastBlock, MAX_ID, Packet, ParseError, Status,
    encode_fast_reply, wire_time_ns,
};

/// One status packet the bus sends back.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Reply {
    /// The servo that answered (0xFE for a Fast Sync/Bulk Read reply).
    pub id: u8,
    /// The packet exactly as it goes on the wire (possibly truncated, see the module docs).
    pub bytes: Vec<u8>,
    /// When its first byte starts, in ns after the request's last byte.
    pub start_ns: u64,
    /// Its duration on the wire at the bus baud.
    pub wire_ns: u64,
}

impl Reply {
    /// When its last byte has been sent, in ns after the request's last byte.
    pub fn end_ns(&self) -> u64 {
        self.start_ns.saturating_add(self.wire_ns)
    }
}

/// Why a servo could not join the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum BusError {
    /// Another servo on the bus already has this ID.
    #[error("servo ID {0} is already on the bus")]
    DuplicateId(u8),
    /// The ID is above 252 (253 is reserved, 254 broadcast).
    #[error("servo ID {0} is not 0..=252")]
    InvalidId(u8),
}

/// A bus of simulated servos at one baud rate.
#[derive(Debug, Clone)]
pub struct ServoBus {
    servos: Vec<Servo>,
    baud: u32,
}

/// Which Status Return Level an instruction needs to be answered.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Answer {
    Always,
    Read,
    Other,
}

impl Answer {
    fn permitted(self, servo: &Servo) -> bool {
        match self {
            Self::Always => true,
            Self::Read => servo.status_return_level() >= 1,
            Self::Other => servo.status_return_level() >= 2,
        }
    }
}

/// What a servo's answer depends on, taken before the instruction runs.
#[derive(Debug, Clone, Copy)]
struct Before {
    permitted: bool,
    delay_ns: u64,
}

impl Before {
    fn of(servo: &Servo, answer: Answer) -> Self {
        Self {
            permitted: answer.permitted(servo),
            delay_ns: servo.return_delay_ns(),
        }
    }
}

/// Replies scheduled back to back, each after its servo's return delay.
struct Timeline {
    baud: u32,
    cursor_ns: u64,
    replies: Vec<Reply>,
}

impl Timeline {
    fn new(baud: u32) -> Self {
        Self {
            baud,
            cursor_ns: 0,
            replies: Vec::new(),
        }
    }

    fn push(&mut self, id: u8, bytes: Vec<u8>, return_delay_ns: u64) {
        let start_ns = self.cursor_ns.saturating_add(return_delay_ns);
        let wire_ns = wire_time_ns(bytes.len(), self.baud);
        self.cursor_ns = start_ns.saturating_add(wire_ns);
        self.replies.push(Reply {
            id,
            bytes,
            start_ns,
            wire_ns,
        });
    }

    /// A status packet from `servo` (whose ID was `id` when the request arrived).
    fn status(&mut self, servo: &Servo, id: u8, number: u8, data: &[u8]) {
        self.answer(Before::of(servo, Answer::Always), servo, id, number, data);
    }

    /// The answer to an instruction that may have changed the servo's Status Return Level
    /// or Return Delay Time: `before` holds those as they were when the request arrived.
    fn answer(&mut self, before: Before, servo: &Servo, id: u8, number: u8, data: &[u8]) {
        if !before.permitted {
            return;
        }
        if let Some(bytes) = encode_status(id, servo, number, data) {
            self.push(id, bytes, before.delay_ns);
        }
    }
}

fn encode_status(id: u8, servo: &Servo, number: u8, data: &[u8]) -> Option<Vec<u8>> {
    // Worst case stuffing adds one byte per three.
    let mut out = vec![0u8; 11 + data.len() + data.len() / 3 + 1];
    let status = Status {
        id,
        error: servo.status_error(number),
        data,
    };
    let len = status.encode(&mut out).ok()?;
    out.truncate(len);
    Some(out)
}

impl ServoBus {
    /// An empty bus at `baud` bits per second (the rate its wire times are computed at).
    pub fn new(baud: u32) -> Self {
        Self {
            servos: Vec::new(),
            baud,
        }
    }

    /// Adds a servo; its ID must be a servo ID and not yet taken.
    pub fn add(&mut self, servo: Servo) -> Result<(), BusError> {
        let id = servo.id();
        if id > MAX_ID {
            return Err(BusError::InvalidId(id));
        }
        if self.servo(id).is_some() {
            return Err(BusError::DuplicateId(id));
        }
        self.servos.push(servo);
        Ok(())
    }

    /// Bits per second.
    pub fn baud(&self) -> u32 {
        self.baud
    }

    /// The servos, in the order they were added.
    pub fn servos(&self) -> &[Servo] {
        &self.servos
    }

    /// The servo whose ID is `id` now (IDs can be rewritten over the bus).
    pub fn servo(&self, id: u8) -> Option<&Servo> {
        self.servos.iter().find(|s| s.id() == id)
    }

    /// The servo whose ID is `id` now, mutably.
    pub fn servo_mut(&mut self, id: u8) -> Option<&mut Servo> {
        self.servos.iter_mut().find(|s| s.id() == id)
    }

    /// Advances every servo's model by `dt`.
    pub fn step(&mut self, dt: Duration) {
        for servo in &mut self.servos {
            servo.step(dt);
        }
    }

    /// Decodes one whole packet from `bytes` and dispatches it.
    pub fn dispatch_bytes(&mut self, bytes: &[u8]) -> Result<Vec<Reply>, ParseError> {
        let mut scratch = vec![0u8; bytes.len()];
        let (packet, _) = crate::protocol::decode(bytes, &mut scratch)?;
        Ok(self.dispatch(&packet))
    }

    /// Executes one instruction packet and returns the replies in wire order.
    pub fn dispatch(&mut self, packet: &Packet<'_>) -> Vec<Reply> {
        let mut timeline = Timeline::new(self.baud);
        if packet.is_status() {
            return timeline.replies;
        }
        let broadcast = packet.id == BROADCAST_ID;
        let command = match packet.command() {
            Ok(command) => command,
            Err(_) => {
                if !broadcast {
                    self.unicast(
                        packet.id,
                        &mut timeline,
                        Answer::Other,
                        |_, _| Ok(Vec::new()),
                        2,
                    );
                }
                return timeline.replies;
            }
        };
        match command {
            Command::Ping => {
                if broadcast {
                    let mut by_id: Vec<&Servo> = self.servos.iter().collect();
                    by_id.sort_by_key(|s| s.id());
                    for servo in by_id {
                        timeline.status(servo, servo.id(), 0, &servo.ping_data());
                    }
                } else {
                    self.unicast(
                        packet.id,
                        &mut timeline,
                        Answer::Always,
                        |s, _| Ok(s.ping_data().to_vec()),
                        0,
                    );
                }
            }
            Command::Read { address, length } => {
                if !broadcast {
                    self.unicast(
                        packet.id,
                        &mut timeline,
                        Answer::Read,
                        |s, _| s.read(address, length).map(<[u8]>::to_vec),
                        0,
                    );
                }
            }
            Command::Write { address, data } => {
                self.write_like(packet.id, &mut timeline, |s, via| {
                    s.write(address, data, via)
                });
            }
            Command::RegWrite { address, data } => {
                self.write_like(packet.id, &mut timeline, |s, via| {
                    s.reg_write(address, data, via)
                });
            }
            Command::Action => {
                self.write_like(packet.id, &mut timeline, |s, _| s.action());
            }
            Command::FactoryReset(mode) => {
                if !(broadcast && mode == FactoryResetMode::All) {
                    self.after_reply(packet.id, &mut timeline, |s| s.factory_reset(mode));
                }
            }
            Command::Reboot => self.after_reply(packet.id, &mut timeline, Servo::reboot),
            Command::Clear { option } => {
                self.each_addressed(packet.id, &mut timeline, |s| s.clear(option));
            }
            Command::ControlTableBackup(operation) => {
                self.each_addressed(packet.id, &mut timeline, |s| s.backup(operation));
            }
            Command::SyncRead {
                address,
                length,
                ids,
            } if broadcast => {
                for &id in ids {
                    if let Some(servo) = self.servo(id).filter(|s| Answer::Read.permitted(s)) {
                        match servo.read(address, length) {
                            Ok(data) => timeline.status(servo, id, 0, data),
                            Err(e) => timeline.status(servo, id, e.number(), &[]),
                        }
                    }
                }
            }
            Command::FastSyncRead {
                address,
                length,
                ids,
            } if broadcast => {
                let entries = ids.iter().map(|&id| (id, address, length));
                self.fast_read(entries, &mut timeline);
            }
            Command::BulkRead(list) if broadcast => {
                for entry in list.iter() {
                    if let Some(servo) = self.servo(entry.id).filter(|s| Answer::Read.permitted(s))
                    {
                        match servo.read(entry.address, entry.length) {
                            Ok(data) => timeline.status(servo, entry.id, 0, data),
                            Err(e) => timeline.status(servo, entry.id, e.number(), &[]),
                        }
                    }
                }
            }
            Command::FastBulkRead(list) if broadcast => {
                let entries = list.iter().map(|e| (e.id, e.address, e.length));
                self.fast_read(entries, &mut timeline);
            }
            Command::SyncWrite { address, data } if broadcast => {
                let entries: Vec<(u8, &[u8])> = data.iter().collect();
                self.group_write(|id| {
                    entries
                        .iter()
                        .find(|(entry_id, _)| *entry_id == id)
                        .map(|&(_, bytes)| (address, bytes))
                });
            }
            Command::BulkWrite(list) if broadcast => {
                let entries: Vec<_> = list.iter().collect();
                self.group_write(|id| {
                    entries
                        .iter()
                        .find(|e| e.id == id)
                        .map(|e| (e.address, e.data))
                });
            }
            // Group instructions only make sense broadcast; a servo ignores them otherwise.
            Command::SyncRead { .. }
            | Command::FastSyncRead { .. }
            | Command::BulkRead(_)
            | Command::FastBulkRead(_)
            | Command::SyncWrite { .. }
            | Command::BulkWrite(_) => {}
        }
        timeline.replies
    }

    /// Runs `op` on the servo(s) with ID `id` and schedules its answer if `answer` permits:
    /// `op`'s data with error 0, or its error with no data. `error_number` overrides 0.
    fn unicast<F>(
        &mut self,
        id: u8,
        timeline: &mut Timeline,
        answer: Answer,
        mut op: F,
        error_number: u8,
    ) where
        F: FnMut(&mut Servo, Addressed) -> Result<Vec<u8>, super::servo::ServoError>,
    {
        for servo in self.servos.iter_mut().filter(|s| s.id() == id) {
            let before = Before::of(servo, answer);
            match op(servo, Addressed::Primary) {
                Ok(data) => timeline.answer(before, servo, id, error_number, &data),
                Err(e) => timeline.answer(before, servo, id, e.number(), &[]),
            }
        }
    }

    /// Write, Reg Write, Action: primaries execute (and answer if unicast), shadows whose
    /// Secondary ID is addressed execute silently; broadcast reaches everyone, silently.
    fn write_like<F>(&mut self, id: u8, timeline: &mut Timeline, mut op: F)
    where
        F: FnMut(&mut Servo, Addressed) -> Result<(), super::servo::ServoError>,
    {
        if id == BROADCAST_ID {
            for servo in &mut self.servos {
                // Nobody answers a broadcast, so errors (e.g. no registered Action) are moot.
                let _ = op(servo, Addressed::Primary);
            }
            return;
        }
        for servo in self.servos.iter_mut() {
            if servo.id() == id {
                let before = Before::of(servo, Answer::Other);
                let number = op(servo, Addressed::Primary)
                    .err()
                    .map_or(0, |e| e.number());
                timeline.answer(before, servo, id, number, &[]);
            } else if servo.secondary_id() == Some(id) {
                let _ = op(servo, Addressed::Secondary);
            }
        }
    }

    /// Reboot and Factory Reset: the answer (from the ID the request used) goes out before
    /// the servo resets. Broadcast: everyone resets, nobody answers.
    fn after_reply(&mut self, id: u8, timeline: &mut Timeline, op: impl Fn(&mut Servo)) {
        for servo in self.servos.iter_mut() {
            if id == BROADCAST_ID {
                op(servo);
            } else if servo.id() == id {
                timeline.answer(Before::of(servo, Answer::Other), servo, id, 0, &[]);
                op(servo);
            }
        }
    }

    /// Clear and Control Table Backup: executed by the addressed servo(s), answered if unicast.
    fn each_addressed<F>(&mut self, id: u8, timeline: &mut Timeline, mut op: F)
    where
        F: FnMut(&mut Servo) -> Result<(), super::servo::ServoError>,
    {
        for servo in self.servos.iter_mut() {
            if id == BROADCAST_ID {
                let _ = op(servo);
            } else if servo.id() == id {
                let before = Before::of(servo, Answer::Other);
                let number = op(servo).err().map_or(0, |e| e.number());
                timeline.answer(before, servo, id, number, &[]);
            }
        }
    }

    /// Sync Write / Bulk Write: `entry_for(id)` is the `(address, data)` listed for an ID.
    fn group_write<'d>(&mut self, entry_for: impl Fn(u8) -> Option<(u16, &'d [u8])>) {
        for servo in &mut self.servos {
            let own = entry_for(servo.id()).map(|e| (e, Addressed::Primary));
            let shadow = || {
                servo
                    .secondary_id()
                    .and_then(&entry_for)
                    .map(|e| (e, Addressed::Secondary))
            };
            if let Some(((address, data), via)) = own.or_else(shadow) {
                // Nobody answers a group write.
                let _ = servo.write(address, data, via);
            }
        }
    }

    /// Fast Sync/Bulk Read: one packet with a block per `(id, address, length)` entry.
    fn fast_read(&self, entries: impl Iterator<Item = (u8, u16, u16)>, timeline: &mut Timeline) {
        let entries: Vec<(u8, u16, u16)> = entries.collect();
        // A reply LEN cannot express is never sent; checked before allocating any of it.
        let params: usize = entries
            .iter()
            .map(|&(_, _, len)| usize::from(len) + 4)
            .sum();
        if params > usize::from(u16::MAX) {
            return;
        }
        struct Block<'s> {
            id: u8,
            servo: Option<&'s Servo>,
            number: u8,
            data: Vec<u8>,
        }
        let blocks: Vec<Block<'_>> = entries
            .into_iter()
            .map(|(id, address, length)| {
                let servo = self.servo(id).filter(|s| Answer::Read.permitted(s));
                let (number, data) = match servo.map(|s| s.read(address, length)) {
                    Some(Ok(data)) => (0, data.to_vec()),
                    // The block keeps its length so the client's framing holds.
                    Some(Err(e)) => (e.number(), vec![0; usize::from(length)]),
                    None => (0, vec![0; usize::from(length)]),
                };
                Block {
                    id,
                    servo,
                    number,
                    data,
                }
            })
            .collect();
        let Some(first) = blocks.first().and_then(|b| b.servo) else {
            // The first servo starts the packet: without it the bus stays silent.
            return;
        };
        let wire_blocks = blocks.iter().map(|b| FastBlock {
            id: b.id,
            error: b
                .servo
                .map_or_else(Default::default, |s| s.status_error(b.number)),
            data: &b.data,
        });
        let size = 10 + blocks.iter().map(|b| b.data.len() + 4).sum::<usize>();
        let mut out = vec![0u8; size];
        let Ok(len) = encode_fast_reply(&mut out, wire_blocks) else {
            return;
        };
        out.truncate(len);
        // Each block is error, ID, data, CRC: the packet breaks where a silent servo's
        // block would start.
        let mut offset = 8;
        for block in &blocks {
            if block.servo.is_none() {
                out.truncate(offset);
                break;
            }
            offset += block.data.len() + 4;
        }
        timeline.push(BROADCAST_ID, out, first.return_delay_ns());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control_table::ServoModel;
    use crate::protocol::{Parser, fast_blocks};

    fn bus(ids: &[u8]) -> ServoBus {
        let mut bus = ServoBus::new(1_000_000);
        for &id in ids {
            bus.add(Servo::new(ServoModel::Xm430W350, id)).unwrap();
        }
        bus
    }

    fn send(bus: &mut ServoBus, id: u8, command: Command<'_>) -> Vec<Reply> {
        let mut out = [0u8; 512];
        let len = command.encode(id, &mut out).unwrap();
        bus.dispatch_bytes(&out[..len]).unwrap()
    }

    fn parse_status(bytes: &[u8]) -> (u8, u8, Vec<u8>) {
        let mut scratch = [0u8; 512];
        let (packet, _) = crate::protocol::decode(bytes, &mut scratch).unwrap();
        let status = packet.status().unwrap();
        (status.id, status.error.0, status.data.to_vec())
    }

    #[test]
    fn adding_servos() {
        let mut bus = bus(&[1]);
        assert_eq!(
            bus.add(Servo::new(ServoModel::Xm430W350, 1)),
            Err(BusError::DuplicateId(1))
        );
        assert_eq!(
            bus.add(Servo::new(ServoModel::Xm430W350, 253)),
            Err(BusError::InvalidId(253))
        );
    }

    #[test]
    fn golden_ping_reply() {
        let mut bus = bus(&[1]);
        let replies = send(&mut bus, 1, Command::Ping);
        let golden = [
            0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x07, 0x00, 0x55, 0x00, 0xFC, 0x03, 0x30, 0x59, 0x43,
        ];
        assert_eq!(replies.len(), 1);
        assert_eq!(replies[0].bytes, golden);
        assert_eq!(replies[0].start_ns, 500_000);
        assert_eq!(replies[0].wire_ns, 140_000);
        assert!(send(&mut bus, 2, Command::Ping).is_empty());
    }

    #[test]
    fn the_answer_uses_the_delay_in_force_when_the_request_arrived() {
        let mut bus = bus(&[1]);
        let replies = send(
            &mut bus,
            1,
            Command::Write {
                address: 9,
                data: &[0],
            },
        );
        assert_eq!(replies[0].start_ns, 500_000);
        assert_eq!(send(&mut bus, 1, Command::Ping)[0].start_ns, 0);
    }

    #[test]
    fn broadcast_ping_in_id_order_back_to_back() {
        let mut bus = bus(&[5, 2, 9]);
        let replies = send(&mut bus, BROADCAST_ID, Command::Ping);
        let ids: Vec<u8> = replies.iter().map(|r| r.id).collect();
        assert_eq!(ids, [2, 5, 9]);
        assert_eq!(replies[0].start_ns, 500_000);
        for pair in replies.windows(2) {
            assert_eq!(pair[1].start_ns, pair[0].end_ns() + 500_000);
        }
    }

    #[test]
    fn status_return_levels() {
        let mut bus = bus(&[1]);
        let srl = |bus: &mut ServoBus, level: u8| {
            send(
                bus,
                1,
                Command::Write {
                    address: 68,
                    data: &[level],
                },
            );
        };
        let counts = |bus: &mut ServoBus| {
            [
                send(bus, 1, Command::Ping).len(),
                send(
                    bus,
                    1,
                    Command::Read {
                        address: 132,
                        length: 4,
                    },
                )
                .len(),
                send(
                    bus,
                    1,
                    Command::Write {
                        address: 65,
                        data: &[1],
                    },
                )
                .len(),
            ]
        };
        assert_eq!(counts(&mut bus), [1, 1, 1]);
        srl(&mut bus, 1);
        assert_eq!(counts(&mut bus), [1, 1, 0]);
        srl(&mut bus, 0);
        assert_eq!(counts(&mut bus), [1, 0, 0]);
        // Still executed: LED was written at level 0 too.
        assert_eq!(bus.servo(1).and_then(|s| s.register_value(65)), Some(1));
    }

    #[test]
    fn sync_read_follows_the_listed_order_and_skips_missing_ids() {
        let mut bus = bus(&[1, 2, 3]);
        bus.servo_mut(2).unwrap().place_at(2079);
        let replies = send(
            &mut bus,
            BROADCAST_ID,
            Command::SyncRead {
                address: 132,
                length: 4,
                ids: &[3, 7, 2, 1],
            },
        );
        let ids: Vec<u8> = replies.iter().map(|r| r.id).collect();
        assert_eq!(ids, [3, 2, 1]);
        // The golden status from ID 2 with value 2079.
        let golden = [
            0xFF, 0xFF, 0xFD, 0x00, 0x02, 0x08, 0x00, 0x55, 0x00, 0x1F, 0x08, 0x00, 0x00, 0xBA,
            0xBE,
        ];
        assert_eq!(replies[1].bytes, golden);
        assert_eq!(replies[1].start_ns, replies[0].end_ns() + 500_000);
        // Not broadcast: ignored.
        assert!(
            send(
                &mut bus,
                1,
                Command::SyncRead {
                    address: 132,
                    length: 4,
                    ids: &[1]
                }
            )
            .is_empty()
        );
    }

    #[test]
    fn fast_sync_read_is_one_packet_or_a_broken_one() {
        let mut bus = bus(&[3, 7, 4]);
        for (id, position) in [(3, 100), (7, 2000), (4, 4000)] {
            bus.servo_mut(id).unwrap().place_at(position);
        }
        let ids = [3u8, 7, 4];
        let replies = send(
            &mut bus,
            BROADCAST_ID,
            Command::FastSyncRead {
                address: 132,
                length: 4,
                ids: &ids,
            },
        );
        assert_eq!(replies.len(), 1);
        assert_eq!(replies[0].bytes.len(), 8 + 3 * 8);
        let mut parser = Parser::<256>::new();
        let mut got = Vec::new();
        for &b in &replies[0].bytes {
            if let Some(Ok(packet)) = parser.push(b) {
                for block in fast_blocks(&packet, |_| Some(4)).unwrap() {
                    let block = block.unwrap();
                    got.push((block.id, i32::from_le_bytes(block.data.try_into().unwrap())));
                }
            }
        }
        assert_eq!(got, [(3, 100), (7, 2000), (4, 4000)]);
        // A missing servo breaks the packet at its block; a missing first one means silence.
        let broken = send(
            &mut bus,
            BROADCAST_ID,
            Command::FastSyncRead {
                address: 132,
                length: 4,
                ids: &[3, 9, 4],
            },
        );
        assert_eq!(broken[0].bytes.len(), 8 + 8);
        assert!(
            send(
                &mut bus,
                BROADCAST_ID,
                Command::FastSyncRead {
                    address: 132,
                    length: 4,
                    ids: &[9, 3]
                }
            )
            .is_empty()
        );
        // A reply longer than LEN can express is not attempted.
        let ids: Vec<u8> = (1..=200).collect();
        let huge = Command::FastSyncRead {
            address: 0,
            length: 400,
            ids: &ids,
        };
        assert!(send(&mut bus, BROADCAST_ID, huge).is_empty());
    }

    #[test]
    fn sync_write_reaches_primaries_and_shadows() {
        let mut bus = bus(&[2, 3]);
        bus.servo_mut(3)
            .unwrap()
            .configure(&crate::control_table::SECONDARY_ID, 2);
        let mut out = [0u8; 64];
        let len = crate::protocol::encode_sync_write(&mut out, 65, 1, [(2u8, &[1u8][..])]).unwrap();
        assert!(bus.dispatch_bytes(&out[..len]).unwrap().is_empty());
        assert_eq!(
            bus.servo(3).and_then(|s| s.register_value(65)),
            Some(1),
            "shadow followed"
        );
        // An own-ID entry wins over the Secondary ID's.
        let len =
            crate::protocol::encode_sync_write(&mut out, 65, 1, [(2u8, &[0u8][..]), (3, &[1][..])])
                .unwrap();
        bus.dispatch_bytes(&out[..len]).unwrap();
        assert_eq!(bus.servo(2).and_then(|s| s.register_value(65)), Some(0));
        assert_eq!(bus.servo(3).and_then(|s| s.register_value(65)), Some(1));
    }

    #[test]
    fn unicast_write_to_a_shadowed_id_answers_once() {
        let mut bus = bus(&[2, 3]);
        bus.servo_mut(3)
            .unwrap()
            .configure(&crate::control_table::SECONDARY_ID, 2);
        let replies = send(
            &mut bus,
            2,
            Command::Write {
                address: 65,
                data: &[1],
            },
        );
        assert_eq!(replies.len(), 1);
        assert_eq!(parse_status(&replies[0].bytes), (2, 0, vec![]));
        assert_eq!(bus.servo(3).and_then(|s| s.register_value(65)), Some(1));
        // Reading through the Secondary ID gets nothing.
        bus.servo_mut(2)
            .unwrap()
            .configure(&crate::control_table::ID, 20);
        assert!(
            send(
                &mut bus,
                2,
                Command::Read {
                    address: 65,
                    length: 1
                }
            )
            .is_empty()
        );
    }

    #[test]
    fn bulk_read_and_write() {
        let mut bus = bus(&[1, 2]);
        let mut out = [0u8; 128];
        let writes = [
            crate::protocol::BulkWriteEntry {
                id: 1,
                address: 65,
                data: &[1],
            },
            crate::protocol::BulkWriteEntry {
                id: 2,
                address: 108,
                data: &[5, 0, 0, 0],
            },
        ];
        let len = crate::protocol::encode_bulk_write(&mut out, writes).unwrap();
        assert!(bus.dispatch_bytes(&out[..len]).unwrap().is_empty());
        let reads = [
            crate::protocol::BulkReadEntry {
                id: 2,
                address: 108,
                length: 4,
            },
            crate::protocol::BulkReadEntry {
                id: 1,
                address: 65,
                length: 1,
            },
        ];
        let len = crate::protocol::encode_bulk_read(&mut out, false, reads).unwrap();
        let replies = bus.dispatch_bytes(&out[..len]).unwrap();
        let statuses: Vec<_> = replies.iter().map(|r| parse_status(&r.bytes)).collect();
        assert_eq!(statuses, [(2, 0, vec![5, 0, 0, 0]), (1, 0, vec![1])]);
        let len = crate::protocol::encode_bulk_read(&mut out, true, reads).unwrap();
        let replies = bus.dispatch_bytes(&out[..len]).unwrap();
        assert_eq!(replies.len(), 1);
        assert_eq!(replies[0].bytes.len(), 8 + 8 + 5);
    }

    #[test]
    fn reboot_answers_then_resets_and_broadcast_write_is_silent() {
        let mut bus = bus(&[1, 2]);
        assert!(
            send(
                &mut bus,
                BROADCAST_ID,
                Command::Write {
                    address: 64,
                    data: &[1]
                }
            )
            .is_empty()
        );
        assert!(bus.servos().iter().all(Servo::torque_enabled));
        let replies = send(&mut bus, 1, Command::Reboot);
        assert_eq!(parse_status(&replies[0].bytes), (1, 0, vec![]));
        assert!(!bus.servo(1).unwrap().torque_enabled());
        assert!(bus.servo(2).unwrap().torque_enabled());
        // Broadcast factory reset "all" is ignored; "except ID" is not (and is silent).
        send(
            &mut bus,
            BROADCAST_ID,
            Command::Write {
                address: 64,
                data: &[0],
            },
        );
        send(
            &mut bus,
            BROADCAST_ID,
            Command::Write {
                address: 9,
                data: &[0],
            },
        );
        assert!(
            send(
                &mut bus,
                BROADCAST_ID,
                Command::FactoryReset(FactoryResetMode::All)
            )
            .is_empty()
        );
        assert_eq!(bus.servo(2).unwrap().return_delay_ns(), 0);
        send(
            &mut bus,
            BROADCAST_ID,
            Command::FactoryReset(FactoryResetMode::ExceptId),
        );
        assert_eq!(bus.servo(2).unwrap().return_delay_ns(), 500_000);
    }

    #[test]
    fn undecodable_and_status_packets() {
        let mut bus = bus(&[1]);
        // Read with three parameter bytes: instruction error.
        let mut out = [0u8; 32];
        let mut w = crate::protocol::PacketWriter::instruction(
            &mut out,
            1,
            crate::protocol::Instruction::Read,
        );
        w.extend(&[0x84, 0x00, 0x04]);
        let len = w.finish().unwrap();
        let replies = bus.dispatch_bytes(&out[..len]).unwrap();
        assert_eq!(parse_status(&replies[0].bytes), (1, 2, vec![]));
        // A status packet (another servo's reply) is ignored.
        let status = send(&mut bus, 1, Command::Ping).remove(0).bytes;
        assert!(bus.dispatch_bytes(&status).unwrap().is_empty());
        assert!(bus.dispatch_bytes(&[0xFF, 0xFF, 0xFD]).is_err());
    }

    #[test]
    fn alert_bit_on_every_reply_after_a_hardware_error() {
        let mut bus = bus(&[1]);
        bus.servo_mut(1)
            .unwrap()
            .raise_hardware_error(crate::protocol::HardwareErrorStatus::OVERLOAD);
        let replies = send(
            &mut bus,
            1,
            Command::Read {
                address: 70,
                length: 1,
            },
        );
        assert_eq!(parse_status(&replies[0].bytes), (1, 0x80, vec![0x20]));
        let replies = send(
            &mut bus,
            1,
            Command::Write {
                address: 64,
                data: &[1],
            },
        );
        assert_eq!(parse_status(&replies[0].bytes).1, 0x81);
    }
}
