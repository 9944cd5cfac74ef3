//! The simulated servo bus seen from a client: our codec talks to `sim::serve` over an
//! in-memory pipe (and once over a pty), as the driver and the SDK would.
//!
//! Timing: wall-clock checks are lower bounds only (a reply never comes before its emulated
//! wire time), which hold on a loaded machine; exact timing is asserted on the bus's
//! computed schedule.

use std::time::{Duration, Instant};

use firmware_bridge::control_table::{self as ct, ServoModel};
use firmware_bridge::protocol::{
    BROADCAST_ID, Command, HardwareErrorStatus, Instruction, ParseError, Parser, decode,
    encode_sync_write, fast_blocks, wire_time_ns,
};
use firmware_bridge::sim::faults::{FaultInjector, ReplyFate};
use firmware_bridge::sim::{
    FaultRates, HardwareFault, ServoSpec, SimConfig, SimServer, serve, serve_pty,
};
use firmware_bridge::transport::Transport;
use firmware_bridge::transport::memory::MemoryTransport;
use firmware_bridge::transport::serial::SerialTransport;

/// Long enough for any reply on a loaded machine; only missing replies wait this long.
const REPLY_TIMEOUT: Duration = Duration::from_secs(2);
/// How long "no reply" is waited for.
const SILENCE: Duration = Duration::from_millis(60);

#[derive(Debug, Clone, PartialEq, Eq)]
struct Received {
    id: u8,
    error: u8,
    data: Vec<u8>,
    raw: Vec<u8>,
}

/// A minimal client: our encoder out, our streaming parser in.
struct Client<T> {
    transport: T,
    parser: Box<Parser<4096>>,
    bad_crc: usize,
}

impl<T: Transport> Client<T> {
    fn new(transport: T) -> Self {
        Self {
            transport,
            parser: Box::new(Parser::new()),
            bad_crc: 0,
        }
    }

    fn send(&mut self, id: u8, command: Command<'_>) {
        let mut out = [0u8; 1024];
        let len = command.encode(id, &mut out).expect("encodable");
        self.transport.write_all(&out[..len]).expect("write");
    }

    /// Reads until `count` packets arrived or `timeout` passed without them.
    fn receive(&mut self, count: usize, timeout: Duration) -> Vec<Received> {
        let deadline = Instant::now() + timeout;
        let mut got = Vec::new();
        let mut buf = [0u8; 512];
        while got.len() < count {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            let n = self.transport.read(&mut buf, left).expect("read");
            for &byte in &buf[..n] {
                let mut event = self.parser.push(byte).map(|r| r.map(to_received));
                while let Some(result) = event {
                    match result {
                        Ok(received) => got.push(received),
                        Err(ParseError::BadCrc { .. }) => self.bad_crc += 1,
                        Err(_) => {}
                    }
                    event = self.parser.poll().map(|r| r.map(to_received));
                }
            }
        }
        got
    }

    fn transact(&mut self, id: u8, command: Command<'_>) -> Option<Received> {
        self.send(id, command);
        self.receive(1, REPLY_TIMEOUT).pop()
    }

    fn silent_after(&mut self, id: u8, command: Command<'_>) -> bool {
        self.send(id, command);
        self.receive(1, SILENCE).is_empty()
    }

    fn write(&mut self, id: u8, address: u16, data: &[u8]) -> Received {
        self.transact(id, Command::Write { address, data })
            .expect("write answered")
    }

    fn read_value(&mut self, id: u8, register: &ct::Register) -> i32 {
        let reply = self
            .transact(
                id,
                Command::Read {
                    address: register.address,
                    length: register.size.into(),
                },
            )
            .expect("read answered");
        assert_eq!(reply.error & 0x7F, 0, "read error");
        register.decode(&reply.data).expect("register bytes")
    }
}

fn to_received(packet: firmware_bridge::protocol::Packet<'_>) -> Received {
    let mut raw = firmware_bridge::protocol::HEADER.to_vec();
    raw.push(packet.id);
    raw.extend(packet.wire_len.to_le_bytes());
    raw.push(packet.instruction);
    raw.extend(packet.raw_params);
    // The CRC is not kept by the parser; re-add it so `raw` decodes again.
    raw.extend(firmware_bridge::protocol::crc::crc16(&raw).to_le_bytes());
    match packet.status() {
        Ok(status) => Received {
            id: status.id,
            error: status.error.0,
            data: status.data.to_vec(),
            raw,
        },
        Err(_) => Received {
            id: packet.id,
            error: 0xFF,
            data: Vec::new(),
            raw,
        },
    }
}

fn start(config: &SimConfig) -> (SimServer, Client<MemoryTransport>) {
    let (host, device) = MemoryTransport::pair(config.baud);
    let server = serve(config, device).expect("simulator starts");
    (server, Client::new(host))
}

fn fast_config(servos: Vec<ServoSpec>) -> SimConfig {
    let mut config = SimConfig::new(servos);
    config.return_delay = Some(0);
    config
}

fn xm430(ids: &[u8]) -> Vec<ServoSpec> {
    ids.iter()
        .map(|&id| ServoSpec::new(id, ServoModel::Xm430W350))
        .collect()
}

fn le(value: i32) -> [u8; 4] {
    value.to_le_bytes()
}

#[test]
fn ping_and_broadcast_ping_order() {
    let (server, mut client) = start(&fast_config(xm430(&[7, 1, 4])));
    let reply = client.transact(1, Command::Ping).expect("ping answered");
    // The golden XM430-W350 ping reply (model 1020, firmware 48).
    assert_eq!(
        reply.raw,
        [
            0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x07, 0x00, 0x55, 0x00, 0xFC, 0x03, 0x30, 0x59, 0x43
        ]
    );
    assert!(client.silent_after(2, Command::Ping));
    client.send(BROADCAST_ID, Command::Ping);
    let ids: Vec<u8> = client
        .receive(3, REPLY_TIMEOUT)
        .iter()
        .map(|r| r.id)
        .collect();
    assert_eq!(ids, [1, 4, 7]);
    let stats = server.stop().expect("clean stop");
    assert_eq!((stats.requests, stats.replies), (3, 4));
}

#[test]
fn read_write_and_write_errors() {
    let (_server, mut client) = start(&fast_config(xm430(&[1])));
    assert_eq!(client.read_value(1, &ct::PRESENT_POSITION), 2048);
    assert_eq!(client.write(1, ct::LED.address, &[1]).error, 0);
    assert_eq!(client.read_value(1, &ct::LED), 1);
    // EEPROM while the torque is on: Access (7).
    assert_eq!(client.write(1, ct::TORQUE_ENABLE.address, &[1]).error, 0);
    assert_eq!(
        client.write(1, ct::RETURN_DELAY_TIME.address, &[10]).error,
        7
    );
    // Read-only: 7. Out of range: 4. Past Max Position Limit: 4 (not written). Split: 5.
    assert_eq!(
        client.write(1, ct::PRESENT_POSITION.address, &le(1)).error,
        7
    );
    assert_eq!(
        client.write(1, ct::STATUS_RETURN_LEVEL.address, &[3]).error,
        4
    );
    assert_eq!(
        client.write(1, ct::GOAL_POSITION.address, &le(5000)).error,
        4
    );
    assert_eq!(client.write(1, ct::GOAL_POSITION.address, &[0, 1]).error, 5);
    assert_eq!(client.read_value(1, &ct::GOAL_POSITION), 2048);
    assert_eq!(
        client.write(1, ct::GOAL_POSITION.address, &le(1000)).error,
        0
    );
    assert_eq!(client.read_value(1, &ct::GOAL_POSITION), 1000);
}

#[test]
fn status_return_levels() {
    let (_server, mut client) = start(&fast_config(xm430(&[1])));
    let read_led = Command::Read {
        address: ct::LED.address,
        length: 1,
    };
    let write_led = Command::Write {
        address: ct::LED.address,
        data: &[1],
    };
    // Level 2 (default): everything is answered, the write setting level 1 included.
    assert_eq!(
        client.write(1, ct::STATUS_RETURN_LEVEL.address, &[1]).error,
        0
    );
    // Level 1: Ping and Read only.
    assert!(client.silent_after(1, write_led));
    assert!(
        client.transact(1, read_led).is_some_and(|r| r.data == [1]),
        "write executed"
    );
    assert!(client.transact(1, Command::Ping).is_some());
    assert!(client.silent_after(
        1,
        Command::Write {
            address: ct::STATUS_RETURN_LEVEL.address,
            data: &[0]
        }
    ));
    // Level 0: Ping only.
    assert!(client.silent_after(1, read_led));
    assert!(client.transact(1, Command::Ping).is_some());
}

#[test]
fn return_delay_sets_the_schedule() {
    // The schedule, exactly: each servo waits its Return Delay Time after the previous
    // packet on the wire.
    let mut config = SimConfig::new(xm430(&[1, 2, 3]));
    config.baud = 1_000_000;
    let mut bus = config.build_bus().expect("bus");
    bus.servo_mut(2)
        .expect("servo 2")
        .configure(&ct::RETURN_DELAY_TIME, 10);
    let mut out = [0u8; 64];
    let len = Command::SyncRead {
        address: 132,
        length: 4,
        ids: &[1, 2, 3],
    }
    .encode(BROADCAST_ID, &mut out)
    .expect("encodable");
    let replies = bus.dispatch_bytes(&out[..len]).expect("decodable");
    let starts: Vec<u64> = replies.iter().map(|r| r.start_ns).collect();
    let wire = wire_time_ns(15, 1_000_000);
    assert_eq!(
        starts,
        [
            500_000,
            500_000 + wire + 20_000,
            500_000 + 2 * wire + 20_000 + 500_000
        ]
    );
    assert!(replies.iter().all(|r| r.wire_ns == wire));

    // On the wire: never earlier than request + 3 × (delay + reply).
    let (_server, mut client) = start(&config);
    let sent = Instant::now();
    client.send(
        BROADCAST_ID,
        Command::SyncRead {
            address: 132,
            length: 4,
            ids: &[1, 2, 3],
        },
    );
    assert_eq!(client.receive(3, REPLY_TIMEOUT).len(), 3);
    let earliest = wire_time_ns(len, config.baud) + 3 * (500_000 + wire);
    assert!(
        sent.elapsed() >= Duration::from_nanos(earliest),
        "{:?}",
        sent.elapsed()
    );
}

#[test]
fn sync_read_order_and_fast_sync_read() {
    let (server, mut client) = start(&fast_config(xm430(&[1, 2, 3, 4])));
    for (id, position) in [(1, 100), (2, 1500), (3, 2900), (4, 4000)] {
        server
            .control()
            .with_servo(id, |s| s.place_at(position))
            .expect("servo");
    }
    let ids = [3u8, 1, 9, 4, 2];
    client.send(
        BROADCAST_ID,
        Command::SyncRead {
            address: 132,
            length: 4,
            ids: &ids,
        },
    );
    let replies = client.receive(5, SILENCE * 2);
    let got: Vec<(u8, i32)> = replies
        .iter()
        .map(|r| (r.id, ct::PRESENT_POSITION.decode(&r.data).expect("4 bytes")))
        .collect();
    assert_eq!(
        got,
        [(3, 2900), (1, 100), (4, 4000), (2, 1500)],
        "listed order, 9 silent"
    );

    let ids = [4u8, 2, 1, 3];
    client.send(
        BROADCAST_ID,
        Command::FastSyncRead {
            address: 132,
            length: 4,
            ids: &ids,
        },
    );
    let reply = client
        .receive(1, REPLY_TIMEOUT)
        .pop()
        .expect("one fast reply");
    assert_eq!(reply.id, BROADCAST_ID);
    assert_eq!(reply.raw.len(), 8 + 4 * 8);
    let mut scratch = [0u8; 64];
    let (packet, _) = decode(&reply.raw, &mut scratch).expect("valid packet");
    let blocks: Vec<(u8, i32)> = fast_blocks(&packet, |_| Some(4))
        .expect("fast reply")
        .map(|b| {
            let b = b.expect("block");
            (b.id, ct::PRESENT_POSITION.decode(b.data).expect("4 bytes"))
        })
        .collect();
    let present: Vec<(u8, i32)> = ids
        .iter()
        .map(|&id| {
            (
                id,
                server
                    .control()
                    .with_servo(id, |s| s.present_position())
                    .expect("servo"),
            )
        })
        .collect();
    assert_eq!(blocks, present);
}

#[test]
fn shadow_follows_its_primary_and_never_replies() {
    let mut config = SimConfig::aloha_follower();
    config.return_delay = Some(0);
    let (server, mut client) = start(&config);
    // Torque on and a goal for the shoulder (ID 2): one reply each, from ID 2.
    for (address, data) in [
        (ct::TORQUE_ENABLE.address, vec![1]),
        (ct::GOAL_POSITION.address, le(2548).to_vec()),
    ] {
        client.send(
            2,
            Command::Write {
                address,
                data: &data,
            },
        );
        let replies = client.receive(2, SILENCE);
        assert_eq!(replies.len(), 1, "the shadow stays silent");
        assert_eq!((replies[0].id, replies[0].error), (2, 0));
    }
    // A Sync Write to the elbow (ID 4) reaches its shadow (ID 5) as well.
    let mut out = [0u8; 64];
    client.send(
        4,
        Command::Write {
            address: ct::TORQUE_ENABLE.address,
            data: &[1],
        },
    );
    assert_eq!(client.receive(1, REPLY_TIMEOUT).len(), 1);
    let len = encode_sync_write(
        &mut out,
        ct::GOAL_POSITION.address,
        4,
        [(4u8, &le(1500)[..])],
    )
    .expect("encodable");
    client.transport.write_all(&out[..len]).expect("write");

    let deadline = Instant::now() + Duration::from_secs(10);
    while Instant::now() < deadline && client.read_value(3, &ct::PRESENT_POSITION) != 2548 {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(client.read_value(3, &ct::GOAL_POSITION), 2548);
    assert_eq!(client.read_value(3, &ct::PRESENT_POSITION), 2548);
    while Instant::now() < deadline && client.read_value(5, &ct::PRESENT_POSITION) != 1500 {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(client.read_value(5, &ct::PRESENT_POSITION), 1500);
    // Mounted mirrored: opposite Drive Modes, so the shafts turn opposite ways.
    let shaft = |id| {
        server
            .control()
            .with_servo(id, |s| s.shaft_position())
            .expect("servo")
    };
    assert!((shaft(2) - 2048.0 + 500.0).abs() < 1.0 && (shaft(3) - 2048.0 - 500.0).abs() < 1.0);
}

#[test]
fn dynamics_converge_within_the_velocity_limit() {
    let (_server, mut client) = start(&fast_config(vec![ServoSpec::new(1, ServoModel::Xm540W270)]));
    client.write(1, ct::TORQUE_ENABLE.address, &[1]);
    client.write(1, ct::GOAL_POSITION.address, &le(3800));
    let limit = ServoModel::Xm540W270
        .velocity_limit()
        .default
        .expect("documented");
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut fastest = 0;
    loop {
        let reply = client
            .transact(
                1,
                Command::Read {
                    address: 128,
                    length: 8,
                },
            )
            .expect("read answered");
        let velocity = ct::PRESENT_VELOCITY
            .decode(&reply.data[..4])
            .expect("4 bytes");
        let position = ct::PRESENT_POSITION
            .decode(&reply.data[4..])
            .expect("4 bytes");
        assert!(velocity.abs() <= limit, "{velocity} over the limit {limit}");
        fastest = fastest.max(velocity);
        if position == 3800 || Instant::now() > deadline {
            assert_eq!(position, 3800);
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(fastest > 0);
}

#[test]
fn overload_injection_alerts_and_switches_torque_off() {
    let (server, mut client) = start(&fast_config(xm430(&[1, 2])));
    client.write(1, ct::TORQUE_ENABLE.address, &[1]);
    server
        .control()
        .inject_hardware_error(1, HardwareFault::Overload)
        .expect("servo 1");
    let reply = client
        .transact(
            1,
            Command::Read {
                address: ct::HARDWARE_ERROR_STATUS.address,
                length: 1,
            },
        )
        .expect("read answered");
    assert_eq!(reply.error, 0x80, "alert bit");
    assert!(HardwareErrorStatus(reply.data[0]).overload());
    let reply = client.transact(1, Command::Ping).expect("ping answered");
    assert_eq!(reply.error, 0x80, "on every reply");
    let reply = client
        .transact(
            1,
            Command::Read {
                address: ct::TORQUE_ENABLE.address,
                length: 1,
            },
        )
        .expect("read answered");
    assert_eq!(reply.data, [0], "torque off");
    // The torque stays off until a reboot; the other servo is unaffected.
    assert_eq!(client.write(1, ct::TORQUE_ENABLE.address, &[1]).error, 0x81);
    assert_eq!(client.transact(2, Command::Ping).map(|r| r.error), Some(0));
    assert_eq!(
        client.transact(1, Command::Reboot).map(|r| r.error),
        Some(0x80)
    );
    assert_eq!(client.transact(1, Command::Ping).map(|r| r.error), Some(0));
    assert_eq!(client.write(1, ct::TORQUE_ENABLE.address, &[1]).error, 0);
}

#[test]
fn garbage_truncation_and_bad_crc_do_not_stop_the_server() {
    let (server, mut client) = start(&fast_config(xm430(&[1])));
    let mut ping = [0u8; 16];
    let len = Command::Ping.encode(1, &mut ping).expect("encodable");
    let mut bad_crc = ping[..len].to_vec();
    bad_crc[len - 1] ^= 0x55;
    let mut junk: Vec<u8> = (0..=255u8).chain([0xFF, 0xFF, 0xFD, 0xFF, 0xFF]).collect();
    junk.extend(&bad_crc);
    client.transport.write_all(&junk).expect("write");
    // A packet cut off: the line then goes quiet for longer than 1.5 ms.
    client.transport.write_all(&ping[..6]).expect("write");
    std::thread::sleep(Duration::from_millis(30));
    assert!(client.transact(1, Command::Ping).is_some(), "still serving");
    let stats = server.stats();
    assert!(stats.garbage_bytes >= 200, "{stats:?}");
    assert!(stats.bad_packets >= 1, "{stats:?}");
    assert!(stats.truncated >= 1, "{stats:?}");
    assert!(server.is_running());
}

#[test]
fn fault_rates_are_honoured_deterministically() {
    const REQUESTS: usize = 400;
    let rates = FaultRates {
        drop: 0.2,
        corrupt: 0.1,
        ..FaultRates::NONE
    };
    let mut config = fast_config(xm430(&[1]));
    config.faults = rates;
    config.seed = 2024;
    let (server, mut client) = start(&config);
    // All at once: the server answers them one after another, each on time.
    let mut burst = Vec::new();
    for _ in 0..REQUESTS {
        let mut out = [0u8; 16];
        let len = Command::Ping.encode(1, &mut out).expect("encodable");
        burst.extend(&out[..len]);
    }
    client.transport.write_all(&burst).expect("write");
    let good = client.receive(REQUESTS, Duration::from_millis(1500)).len();
    // Whatever arrives after the last expected reply is also counted (there is none).
    let _ = client.receive(1, SILENCE);

    // The same seed replays the same fates.
    let mut injector = FaultInjector::new(2024);
    let fates: Vec<ReplyFate> = (0..REQUESTS).map(|_| injector.fate(&rates, 14)).collect();
    let dropped = fates
        .iter()
        .filter(|f| matches!(f, ReplyFate::Drop))
        .count();
    let corrupted = fates
        .iter()
        .filter(|f| matches!(f, ReplyFate::Corrupt { .. }))
        .count();
    let stats = server.stats();
    assert_eq!(stats.dropped, dropped as u64);
    assert_eq!(stats.corrupted, corrupted as u64);
    assert_eq!(client.bad_crc, corrupted);
    assert_eq!(good, REQUESTS - dropped - corrupted);
    // Binomial, n = 400: 4 sigma is 0.08 for p = 0.2 and 0.06 for p = 0.1.
    assert!((48..=112).contains(&dropped), "{dropped}");
    assert!((16..=64).contains(&corrupted), "{corrupted}");
}

#[test]
fn late_replies_come_late() {
    let mut config = fast_config(xm430(&[1]));
    config.faults = FaultRates {
        late: 1.0,
        late_by: Duration::from_millis(40),
        ..FaultRates::NONE
    };
    let (server, mut client) = start(&config);
    let sent = Instant::now();
    assert!(client.transact(1, Command::Ping).is_some());
    assert!(sent.elapsed() >= Duration::from_millis(40));
    server
        .control()
        .set_fault_rates(FaultRates::NONE)
        .expect("valid rates");
    assert_eq!(server.stats().late, 1);
}

#[test]
fn silent_bus_answers_nothing() {
    let (server, mut client) = start(&fast_config(xm430(&[1])));
    server.control().set_silent(true);
    assert!(client.silent_after(1, Command::Ping));
    assert!(client.silent_after(
        1,
        Command::Write {
            address: ct::LED.address,
            data: &[1]
        }
    ));
    server.control().set_silent(false);
    assert!(client.transact(1, Command::Ping).is_some());
    assert_eq!(
        client.read_value(1, &ct::LED),
        0,
        "nothing executed while silent"
    );
}

/// With recording on, every intact request is kept as it arrived — a Sync Write's
/// parameters decode back to what was sent — and a silent bus's ignored requests too;
/// before recording starts and after it stops, nothing is kept.
#[test]
fn recorded_requests_are_what_reached_the_bus() {
    let (server, mut client) = start(&fast_config(xm430(&[1, 2])));
    assert!(client.transact(1, Command::Ping).is_some());
    server.control().record_requests(true);
    let mut out = [0u8; 64];
    let goals = [(1u8, le(1000)), (2, le(3000))];
    let len = encode_sync_write(
        &mut out,
        ct::GOAL_POSITION.address,
        4,
        goals.iter().map(|(id, v)| (*id, &v[..])),
    )
    .expect("encodable");
    client.transport.write_all(&out[..len]).expect("write");
    // The server has served the write once the read behind it is answered.
    assert_eq!(client.read_value(2, &ct::GOAL_POSITION), 3000);
    server.control().set_silent(true);
    assert!(client.silent_after(1, Command::Ping));
    server.control().set_silent(false);
    // Answered: the server is done with everything before it.
    assert!(client.transact(2, Command::Ping).is_some());
    server.control().record_requests(false);
    assert!(client.transact(1, Command::Ping).is_some());

    let requests = server.control().take_requests();
    let kinds: Vec<(u8, u8)> = requests.iter().map(|r| (r.id, r.instruction)).collect();
    let (sync_write, read, ping) = (
        Instruction::SyncWrite as u8,
        Instruction::Read as u8,
        Instruction::Ping as u8,
    );
    assert_eq!(
        kinds,
        [(BROADCAST_ID, sync_write), (2, read), (1, ping), (2, ping)],
        "sync write, read, the ping a silent bus ignored, the last ping: {requests:?}"
    );
    let Ok(Command::SyncWrite { address, data }) =
        Command::decode(requests[0].instruction, &requests[0].params)
    else {
        panic!("not a sync write: {:?}", requests[0]);
    };
    assert_eq!(address, ct::GOAL_POSITION.address);
    let sent: Vec<(u8, Vec<u8>)> = data.iter().map(|(id, d)| (id, d.to_vec())).collect();
    assert_eq!(sent, [(1, le(1000).to_vec()), (2, le(3000).to_vec())]);
    assert!(server.control().take_requests().is_empty(), "taken once");
}

#[test]
fn serves_a_pty_through_its_link() {
    let link = std::env::temp_dir().join(format!("midmoe-sim-test-{}", std::process::id()));
    let sim = serve_pty(fast_config(xm430(&[1])), Some(&link)).expect("pty simulator");
    assert_eq!(sim.link(), Some(link.as_path()));
    let transport = SerialTransport::open(&link, 1_000_000).expect("client opens the link");
    let mut client = Client::new(transport);
    assert!(
        client
            .transact(1, Command::Ping)
            .is_some_and(|r| r.data == [0xFC, 0x03, 48])
    );
    assert_eq!(client.read_value(1, &ct::PRESENT_POSITION), 2048);
    drop(client);
    assert_eq!(sim.stop().expect("clean stop").replies, 2);
    assert!(std::fs::symlink_metadata(&link).is_err(), "link removed");
}

/// The robot computer's cycle: Sync Write of 9 goals + Fast Sync Read of 9 positions at
/// 1 Mbps, return delay 0, is 162 bytes = 1.62 ms on the wire. Every cycle must take at least
/// that (asserted: emulation never makes the wire faster). How close it comes is measured
/// by `cargo bench --bench bus_cycle`, not asserted in a test on a shared machine.
#[test]
fn write_and_fast_sync_read_cycle_takes_its_wire_time() {
    let cycles = 50;
    let ids: Vec<u8> = (1..=9).collect();
    let (_server, mut client) = start(&fast_config(xm430(&ids)));
    let goal = le(2048);
    let mut write = [0u8; 128];
    let write_len = encode_sync_write(
        &mut write,
        ct::GOAL_POSITION.address,
        4,
        ids.iter().map(|&id| (id, &goal[..])),
    )
    .expect("encodable");
    let mut read = [0u8; 64];
    let read_len = Command::FastSyncRead {
        address: 132,
        length: 4,
        ids: &ids,
    }
    .encode(BROADCAST_ID, &mut read)
    .expect("encodable");
    let wire = Duration::from_nanos(wire_time_ns(write_len + read_len + 80, 1_000_000));
    assert_eq!(wire, Duration::from_micros(1620));
    let mut total = Duration::ZERO;
    let mut worst = Duration::ZERO;
    for _ in 0..cycles {
        let started = Instant::now();
        client
            .transport
            .write_all(&write[..write_len])
            .expect("write");
        client
            .transport
            .write_all(&read[..read_len])
            .expect("write");
        let reply = client.receive(1, REPLY_TIMEOUT).pop().expect("fast reply");
        let took = started.elapsed();
        assert_eq!(reply.raw.len(), 80);
        assert!(
            took >= wire,
            "a cycle took {took:?}, less than its wire time"
        );
        total += took;
        worst = worst.max(took);
    }
    let mean = total / cycles as u32;
    let error = (mean.as_secs_f64() - wire.as_secs_f64()) / wire.as_secs_f64();
    println!(
        "cycle: mean {mean:?} (error {:.2}%), worst {worst:?}, wire {wire:?}",
        error * 100.0
    );
}
