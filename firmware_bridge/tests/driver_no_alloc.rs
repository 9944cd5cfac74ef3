//! The 50 Hz cycle path — Sync Write of goal positions, then the state read — allocates
//! nothing once the driver is built. A counting global allocator (armed for this thread
//! only, so the test harness's own threads do not count) proves it over 100 cycles in each
//! read mode against a fake bus that answers from fixed buffers.

use std::time::Duration;

use firmware_bridge::driver::{Driver, DriverConfig, DriverError, ServoState, SyncReadMode};
use firmware_bridge::protocol::{FastBlock, Instruction, Status, StatusError, encode_fast_reply};
use firmware_bridge::transport::{Transport, TransportError};
use midmoe_alloc_count::{CountingAllocator, allocations_in};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

const ARM: [u8; 9] = [1, 2, 3, 4, 5, 6, 7, 8, 9];

fn state_of(id: u8) -> [u8; 10] {
    let mut b = [0u8; 10];
    b[..2].copy_from_slice(&(-i16::from(id)).to_le_bytes());
    b[2..6].copy_from_slice(&(i32::from(id) * 3).to_le_bytes());
    b[6..].copy_from_slice(&(2000 + i32::from(id)).to_le_bytes());
    b
}

/// A bus whose 9 servos answer every (Fast) Sync Read of the state from replies encoded
/// once at construction; Sync Writes are counted and not answered.
struct FixedBus {
    plain: [u8; 512],
    plain_len: usize,
    fast: [u8; 256],
    fast_len: usize,
    /// Which reply is being read out, and how far.
    pending: Option<(Instruction, usize)>,
    sync_writes: usize,
}

impl FixedBus {
    fn new() -> Self {
        let mut bus = Self {
            plain: [0; 512],
            plain_len: 0,
            fast: [0; 256],
            fast_len: 0,
            pending: None,
            sync_writes: 0,
        };
        for id in ARM {
            let status = Status {
                id,
                error: StatusError::OK,
                data: &state_of(id),
            };
            bus.plain_len += status.encode(&mut bus.plain[bus.plain_len..]).unwrap();
        }
        let states = ARM.map(state_of);
        let blocks = ARM.iter().zip(&states).map(|(&id, data)| FastBlock {
            id,
            error: StatusError::OK,
            data,
        });
        bus.fast_len = encode_fast_reply(&mut bus.fast, blocks).unwrap();
        bus
    }
}

impl Transport for FixedBus {
    fn write_all(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        match bytes.get(7).copied().and_then(Instruction::from_code) {
            Some(Instruction::SyncWrite) => self.sync_writes += 1,
            Some(inst @ (Instruction::SyncRead | Instruction::FastSyncRead)) => {
                self.pending = Some((inst, 0))
            }
            other => panic!("unexpected instruction {other:?}"),
        }
        Ok(())
    }

    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError> {
        let reply = match self.pending {
            Some((Instruction::SyncRead, at)) => self.plain.get(at..self.plain_len),
            Some((_, at)) => self.fast.get(at..self.fast_len),
            None => None,
        };
        let Some(reply) = reply.filter(|r| !r.is_empty()) else {
            std::thread::sleep(timeout);
            return Ok(0);
        };
        // Odd-sized pieces, so packets straddle reads as they do on a real adapter.
        let n = reply.len().min(buf.len()).min(37);
        buf[..n].copy_from_slice(&reply[..n]);
        if let Some((_, at)) = &mut self.pending {
            *at += n;
        }
        Ok(n)
    }

    fn clear_input(&mut self) -> Result<(), TransportError> {
        self.pending = None;
        Ok(())
    }

    fn baud(&self) -> u32 {
        1_000_000
    }
}

#[test]
fn cycle_path_allocates_nothing() {
    // A generous host latency: the fake bus answers at once, so the deadline only matters
    // when a loaded machine preempts this thread mid-transaction (a timeout then is the
    // machine's, not the driver's).
    let config = DriverConfig {
        host_latency: Duration::from_secs(1),
        ..DriverConfig::default()
    };
    let mut driver = Driver::new(FixedBus::new(), config).unwrap();
    let mut goals = ARM.map(|id| (id, 2048));
    let mut states: [Result<ServoState, DriverError>; 9] =
        std::array::from_fn(|_| Err(DriverError::Timeout { id: 0 }));

    // Control: the counter sees an allocation on this thread.
    assert!(
        allocations_in(|| drop(std::hint::black_box(Box::new(0u64)))) > 0,
        "the counter counts"
    );

    let allocations = allocations_in(|| {
        for cycle in 0..200 {
            let mode = if cycle % 2 == 0 {
                SyncReadMode::Plain
            } else {
                SyncReadMode::Fast
            };
            for (i, goal) in goals.iter_mut().enumerate() {
                goal.1 = 2048 + cycle + i as i32;
            }
            driver.sync_write_goal_positions(&goals).unwrap();
            driver.read_state(&ARM, mode, &mut states).unwrap();
            for (state, id) in states.iter().zip(ARM) {
                assert!(
                    matches!(state, Ok(s) if s.id == id && s.position_raw == 2000 + i32::from(id))
                );
            }
        }
    });

    assert_eq!(allocations, 0);
    assert_eq!(driver.transport().sync_writes, 200);
    assert_eq!(driver.stats().timeouts, 0);
}
