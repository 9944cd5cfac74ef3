//! Fault injection for the simulated bus: wire faults drawn from a seeded RNG (dropped,
//! corrupted and late replies), a "silent bus" switch, and per-servo hardware errors, all
//! reachable at run time through one cloneable [`SimControl`] handle — which also records,
//! on request, what reached the bus ([`SimControl::record_requests`]).
//!
//! Determinism: the [`FaultInjector`] draws exactly two numbers per reply (its fate, then a
//! byte index), whatever the fate, so a given seed and request sequence always give the same
//! faults, independent of timing.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::Duration;

use super::bus::ServoBus;
use super::servo::Servo;
use crate::protocol::{HardwareErrorStatus, Packet};

/// SplitMix64: a tiny, fast, well-distributed 64-bit generator; plenty for fault dice.
#[derive(Debug, Clone)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// A generator starting from `seed` (any value, 0 included).
    pub const fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)`: the top 53 bits, which an f64 holds exactly.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in `0..n` (0 when `n` is 0). The modulo bias is below 2^-50 for any `usize`
    /// we index packets with.
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            return 0;
        }
        (self.next_u64() % n as u64) as usize
    }
}

/// Per-reply probabilities of wire faults. The three are exclusive outcomes of one draw, so
/// they must each lie in `[0, 1]` and sum to at most 1.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FaultRates {
    /// The reply is never sent.
    pub drop: f64,
    /// One byte of the reply is flipped, so the client sees a bad CRC.
    pub corrupt: f64,
    /// The reply is sent `late_by` after it was due.
    pub late: f64,
    /// How late a late reply is (pick something past the client's timeout).
    pub late_by: Duration,
}

/// Why fault rates were refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum FaultRatesError {
    /// A probability outside `[0, 1]` (or NaN).
    #[error("fault probability {name} = {value} is not in [0, 1]")]
    OutOfRange {
        /// Which one: "drop", "corrupt" or "late".
        name: &'static str,
        /// The value given.
        value: f64,
    },
    /// The three probabilities add up to more than 1.
    #[error("fault probabilities sum to {sum}, more than 1")]
    SumAboveOne {
        /// Their sum.
        sum: f64,
    },
}

impl FaultRates {
    /// No faults.
    pub const NONE: Self = Self {
        drop: 0.0,
        corrupt: 0.0,
        late: 0.0,
        late_by: Duration::ZERO,
    };

    /// Checks each probability is in `[0, 1]` and that they sum to at most 1.
    pub fn validate(&self) -> Result<(), FaultRatesError> {
        for (name, value) in [
            ("drop", self.drop),
            ("corrupt", self.corrupt),
            ("late", self.late),
        ] {
            // `contains` is false for NaN as well.
            if !(0.0..=1.0).contains(&value) {
                return Err(FaultRatesError::OutOfRange { name, value });
            }
        }
        let sum = self.drop + self.corrupt + self.late;
        if sum > 1.0 {
            return Err(FaultRatesError::SumAboveOne { sum });
        }
        Ok(())
    }

    /// Whether any fault can happen.
    pub fn any(&self) -> bool {
        self.drop > 0.0 || self.corrupt > 0.0 || self.late > 0.0
    }
}

/// What happens to one reply on its way to the client.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplyFate {
    /// Sent as is, on time.
    Deliver,
    /// Never sent.
    Drop,
    /// Flip the byte at this index (always inside the packet, never the header).
    Corrupt {
        /// Index of the byte to flip.
        index: usize,
    },
    /// Sent `by` after it was due.
    Late {
        /// How late.
        by: Duration,
    },
}

/// Bytes at the start of a packet that corruption leaves alone: header, ID and LEN. Flipping
/// those would turn the reply into garbage or make the client wait for bytes that never
/// come; flipping the rest is a clean bad-CRC packet.
const CORRUPTION_SKIPS: usize = 7;

/// Draws the fate of each reply from a seeded [`SplitMix64`].
#[derive(Debug, Clone)]
pub struct FaultInjector {
    rng: SplitMix64,
}

impl FaultInjector {
    /// An injector whose draws follow from `seed`.
    pub const fn new(seed: u64) -> Self {
        Self {
            rng: SplitMix64::new(seed),
        }
    }

    /// The fate of a reply of `len` bytes under `rates`.
    pub fn fate(&mut self, rates: &FaultRates, len: usize) -> ReplyFate {
        let roll = self.rng.next_f64();
        // Drawn whatever the fate, so the sequence does not depend on earlier outcomes.
        let body = len.saturating_sub(CORRUPTION_SKIPS);
        let index = CORRUPTION_SKIPS + self.rng.below(body);
        if roll < rates.drop {
            ReplyFate::Drop
        } else if roll < rates.drop + rates.corrupt && body > 0 {
            ReplyFate::Corrupt { index }
        } else if roll < rates.drop + rates.corrupt + rates.late {
            ReplyFate::Late { by: rates.late_by }
        } else {
            ReplyFate::Deliver
        }
    }
}

/// Flips every bit of the byte at `index` (a no-op outside `bytes`). Any single-byte change
/// is caught by CRC-16, so the client always sees a bad CRC.
pub fn corrupt_byte(bytes: &mut [u8], index: usize) {
    if let Some(byte) = bytes.get_mut(index) {
        *byte ^= 0xFF;
    }
}

/// A hardware error a test can raise in one servo.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum HardwareFault {
    /// Input voltage outside Min/Max Voltage Limit.
    InputVoltage,
    /// Internal temperature above Temperature Limit.
    Overheating,
    /// The encoder misbehaves.
    MotorEncoder,
    /// An electrical short.
    ElectricalShock,
    /// A sustained overload.
    Overload,
}

impl HardwareFault {
    /// Its bit in Hardware Error Status (70) and Shutdown (63).
    pub const fn bit(self) -> u8 {
        match self {
            Self::InputVoltage => HardwareErrorStatus::INPUT_VOLTAGE,
            Self::Overheating => HardwareErrorStatus::OVERHEATING,
            Self::MotorEncoder => HardwareErrorStatus::MOTOR_ENCODER,
            Self::ElectricalShock => HardwareErrorStatus::ELECTRICAL_SHOCK,
            Self::Overload => HardwareErrorStatus::OVERLOAD,
        }
    }
}

/// Why a control request could not be carried out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SimControlError {
    /// No servo on the bus has this ID.
    #[error("no servo with ID {0} on the simulated bus")]
    NoSuchServo(u8),
}

/// Run-time control of a simulated bus, shared by the server thread and tests. Cheap to
/// clone; every clone controls the same bus.
#[derive(Debug, Clone)]
pub struct SimControl {
    shared: Arc<ControlShared>,
}

#[derive(Debug)]
struct ControlShared {
    silent: AtomicBool,
    rates: Mutex<FaultRates>,
    bus: Mutex<ServoBus>,
    /// Whether the server copies each request into `requests`.
    recording: AtomicBool,
    requests: Mutex<Vec<Request>>,
}

/// An instruction packet as the simulated bus received it, intact (its CRC checked): what
/// the host put on the wire, seen from the servos' side. See
/// [`SimControl::record_requests`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Request {
    /// The packet's ID ([`BROADCAST_ID`](crate::protocol::BROADCAST_ID) for the Sync and
    /// Bulk instructions).
    pub id: u8,
    /// The instruction byte (decode the packet with
    /// [`Command::decode`](crate::protocol::Command::decode)).
    pub instruction: u8,
    /// The parameters, byte stuffing removed.
    pub params: Vec<u8>,
}

/// Takes over a poisoned lock: every operation on the guarded values leaves them consistent,
/// and the simulator must keep serving even if a test thread panicked while holding one.
fn lock<T>(mutex: &Mutex<T>) -> MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(PoisonError::into_inner)
}

impl SimControl {
    /// Takes ownership of `bus`; fault `rates` are checked first.
    pub fn new(bus: ServoBus, rates: FaultRates) -> Result<Self, FaultRatesError> {
        rates.validate()?;
        Ok(Self {
            shared: Arc::new(ControlShared {
                silent: AtomicBool::new(false),
                rates: Mutex::new(rates),
                bus: Mutex::new(bus),
                recording: AtomicBool::new(false),
                requests: Mutex::new(Vec::new()),
            }),
        })
    }

    /// Starts (`true`) or stops keeping a copy of every instruction packet the server
    /// receives intact — the ones [`SimStats::requests`](super::SimStats::requests)
    /// counts, those a silent bus ignores included — so that a test can check what reached
    /// the wire, e.g. every goal a separate process wrote. Off by default: while on, the
    /// copies pile up until [`take_requests`](Self::take_requests) takes them.
    pub fn record_requests(&self, on: bool) {
        self.shared.recording.store(on, Ordering::SeqCst);
    }

    /// The requests recorded since the last call, oldest first.
    pub fn take_requests(&self) -> Vec<Request> {
        std::mem::take(&mut *lock(&self.shared.requests))
    }

    /// Called by the server for each intact request, before it is served.
    pub(crate) fn record(&self, packet: &Packet<'_>) {
        if self.shared.recording.load(Ordering::SeqCst) {
            lock(&self.shared.requests).push(Request {
                id: packet.id,
                instruction: packet.instruction,
                params: packet.params.to_vec(),
            });
        }
    }

    /// A silent bus answers nothing and executes nothing, like an unplugged cable.
    pub fn set_silent(&self, silent: bool) {
        self.shared.silent.store(silent, Ordering::SeqCst);
    }

    /// Whether the bus is playing unplugged (see [`set_silent`](Self::set_silent)).
    pub fn is_silent(&self) -> bool {
        self.shared.silent.load(Ordering::SeqCst)
    }

    /// Replaces the fault rates from the next reply on; invalid ones are refused and the
    /// old ones kept.
    pub fn set_fault_rates(&self, rates: FaultRates) -> Result<(), FaultRatesError> {
        rates.validate()?;
        *lock(&self.shared.rates) = rates;
        Ok(())
    }

    /// The fault rates now.
    pub fn fault_rates(&self) -> FaultRates {
        *lock(&self.shared.rates)
    }

    /// Raises `fault` in the servo with ID `id`, as its own detection would: latched into
    /// Hardware Error Status and torque off when Shutdown (63) selects it.
    pub fn inject_hardware_error(
        &self,
        id: u8,
        fault: HardwareFault,
    ) -> Result<(), SimControlError> {
        self.with_servo(id, |servo| servo.raise_hardware_error(fault.bit()))
    }

    /// Sets an external load on servo `id`, in Present Current units (2.69 mA) the motor must
    /// supply on top of its own motion: a large one saturates the current and, held for long
    /// enough, trips the overload error.
    pub fn set_external_load(&self, id: u8, current_units: f64) -> Result<(), SimControlError> {
        self.with_servo(id, |servo| servo.set_external_load(current_units))
    }

    /// Runs `f` on the servo with ID `id` (its primary ID, as it is now).
    pub fn with_servo<R>(
        &self,
        id: u8,
        f: impl FnOnce(&mut Servo) -> R,
    ) -> Result<R, SimControlError> {
        let mut bus = lock(&self.shared.bus);
        bus.servo_mut(id)
            .map(f)
            .ok_or(SimControlError::NoSuchServo(id))
    }

    /// Runs `f` on the whole bus. The server thread waits meanwhile: keep it short.
    pub fn with_bus<R>(&self, f: impl FnOnce(&mut ServoBus) -> R) -> R {
        f(&mut lock(&self.shared.bus))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix_matches_reference_values() {
        // First outputs for seed 0 of the reference implementation (Vigna).
        let mut rng = SplitMix64::new(0);
        assert_eq!(rng.next_u64(), 0xE220_A839_7B1D_CDAF);
        assert_eq!(rng.next_u64(), 0x6E78_9E6A_A1B9_65F4);
        let mut rng = SplitMix64::new(7);
        for _ in 0..1000 {
            let x = rng.next_f64();
            assert!((0.0..1.0).contains(&x));
            assert!(rng.below(10) < 10);
        }
        assert_eq!(rng.below(0), 0);
    }

    #[test]
    fn rates_are_validated() {
        assert!(FaultRates::NONE.validate().is_ok());
        let bad = FaultRates {
            drop: 1.5,
            ..FaultRates::NONE
        };
        assert!(matches!(
            bad.validate(),
            Err(FaultRatesError::OutOfRange { name: "drop", .. })
        ));
        let nan = FaultRates {
            late: f64::NAN,
            ..FaultRates::NONE
        };
        assert!(nan.validate().is_err());
        let sum = FaultRates {
            drop: 0.6,
            corrupt: 0.6,
            ..FaultRates::NONE
        };
        assert!(matches!(
            sum.validate(),
            Err(FaultRatesError::SumAboveOne { .. })
        ));
    }

    #[test]
    fn fates_follow_the_rates_and_the_seed() {
        let rates = FaultRates {
            drop: 0.1,
            corrupt: 0.05,
            late: 0.02,
            late_by: Duration::from_millis(50),
        };
        let run = |seed| {
            let mut injector = FaultInjector::new(seed);
            (0..20_000)
                .map(|_| injector.fate(&rates, 15))
                .collect::<Vec<_>>()
        };
        let fates = run(42);
        assert_eq!(fates, run(42), "same seed, same faults");
        assert_ne!(fates, run(43));
        let count = |f: fn(&ReplyFate) -> bool| fates.iter().filter(|x| f(x)).count();
        let dropped = count(|f| matches!(f, ReplyFate::Drop));
        let corrupted = count(|f| matches!(f, ReplyFate::Corrupt { .. }));
        let late = count(|f| matches!(f, ReplyFate::Late { .. }));
        // Binomial, n = 20000: 5 sigma is under 0.011 for p = 0.1.
        assert!((1780..=2220).contains(&dropped), "{dropped}");
        assert!((850..=1150).contains(&corrupted), "{corrupted}");
        assert!((300..=500).contains(&late), "{late}");
        for fate in &fates {
            if let ReplyFate::Corrupt { index } = fate {
                assert!((CORRUPTION_SKIPS..15).contains(index));
            }
        }
    }

    #[test]
    fn corruption_breaks_the_crc() {
        let mut bytes = [
            0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x04, 0x00, 0x55, 0x00, 0xA1, 0x0C,
        ];
        let mut injector = FaultInjector::new(1);
        let rates = FaultRates {
            corrupt: 1.0,
            ..FaultRates::NONE
        };
        let ReplyFate::Corrupt { index } = injector.fate(&rates, bytes.len()) else {
            panic!("corrupt rate 1 must corrupt");
        };
        corrupt_byte(&mut bytes, index);
        let mut scratch = [0u8; 16];
        assert!(matches!(
            crate::protocol::decode(&bytes, &mut scratch),
            Err(crate::protocol::ParseError::BadCrc { .. })
        ));
        corrupt_byte(&mut bytes, 99); // out of range: ignored
    }
}
