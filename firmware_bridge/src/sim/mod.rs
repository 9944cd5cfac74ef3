//! A simulated Dynamixel X-series servo bus (Protocol 2.0), for hardware-in-the-loop tests
//! and for the official DynamixelSDK over a pseudo-terminal.
//!
//! - [`servo`]: one servo — control table, instruction semantics, motion and thermal model.
//! - [`bus`]: many servos — who executes and who answers a packet, and when.
//! - [`faults`]: seeded wire faults, a silent-bus switch and hardware error injection, all
//!   behind the [`SimControl`] handle (which can also record every request the bus
//!   receives, for tests that check the wire).
//! - [`server`]: serves a bus on any [`Transport`] with wire-time emulation.
//! - [`pty`]: the pseudo-terminal the SDK opens as if it were a U2D2.
//!
//! The semantics chosen where the e-manual is silent are listed in `servo.rs` (one servo)
//! and `bus.rs` (who answers, and when). Not modelled: Indirect Address/Data (168 and up
//! read 0, writes are refused with 7); a Baud Rate (8) or Protocol Type (13) write is stored
//! but the bus keeps its baud and Protocol 2.0 (and ignores the baud a pty client sets);
//! time-based profiles (Drive Mode bit 2) move like velocity-based ones; Current and PWM
//! modes hold still; Bus Watchdog is stored, not enforced; status error 3 (CRC) is never
//! sent, as packets with a bad CRC are ignored; two servos given the same ID both answer,
//! one after the other, instead of colliding.
//!
//! Typical use (what `midmoe servo-sim` does):
//!
//! ```no_run
//! use firmware_bridge::control_table::ServoModel;
//! use firmware_bridge::sim::{ServoSpec, SimConfig, serve_pty};
//!
//! let config = SimConfig::new(vec![ServoSpec::new(1, ServoModel::Xm430W350)]);
//! let sim = serve_pty(config, Some(std::path::Path::new("/tmp/midmoe-bus0")))?;
//! println!("servo bus on {}", sim.client_path().display());
//! # Ok::<(), firmware_bridge::sim::SimError>(())
//! ```

pub mod bus;
pub mod faults;
pub mod pty;
pub mod server;
pub mod servo;

use std::path::{Path, PathBuf};

use crate::arm::ArmDescription;
use crate::control_table::{self as ct, OperatingMode, ServoModel};
use crate::transport::Transport;

pub use bus::{BusError, Reply, ServoBus};
pub use faults::{
    FaultRates, FaultRatesError, HardwareFault, Request, SimControl, SimControlError,
};
pub use pty::{PtyError, PtyPair};
pub use server::{ServerError, SimServer, SimStats};
pub use servo::{Servo, ServoError};

/// One servo on the simulated bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServoSpec {
    /// Its bus ID.
    pub id: u8,
    /// Its model (sets the control table and limits).
    pub model: ServoModel,
    /// Secondary (Shadow) ID (12): the servo also executes writes addressed to it, silently.
    pub secondary_id: Option<u8>,
    /// Drive Mode (10); bit 0 reverses the direction.
    pub drive_mode: u8,
    /// Operating Mode (11) at start-up.
    pub operating_mode: OperatingMode,
    /// Min/Max Position Limit (52/48), enforced in Position Control Mode.
    pub position_limits: (i32, i32),
    /// Present Position at start-up.
    pub initial_position: i32,
}

impl ServoSpec {
    /// A servo at factory settings, Present Position 2048.
    pub const fn new(id: u8, model: ServoModel) -> Self {
        Self {
            id,
            model,
            secondary_id: None,
            drive_mode: 0,
            operating_mode: OperatingMode::Position,
            position_limits: (0, 4095),
            initial_position: 2048,
        }
    }

    /// The same servo in another Operating Mode.
    pub const fn with_operating_mode(mut self, mode: OperatingMode) -> Self {
        self.operating_mode = mode;
        self
    }

    /// The same servo with Min/Max Position Limit `min..=max`, pulses.
    pub const fn with_position_limits(mut self, min: i32, max: i32) -> Self {
        self.position_limits = (min, max);
        self
    }

    /// The same servo also listening on `secondary_id` (a shadow).
    pub const fn with_secondary_id(mut self, secondary_id: u8) -> Self {
        self.secondary_id = Some(secondary_id);
        self
    }

    /// The same servo with another Drive Mode (10).
    pub const fn with_drive_mode(mut self, drive_mode: u8) -> Self {
        self.drive_mode = drive_mode;
        self
    }

    /// The same servo starting at Present Position `position`, pulses.
    pub const fn at_position(mut self, position: i32) -> Self {
        self.initial_position = position;
        self
    }
}

/// Everything a simulated bus needs.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    /// The servos on the bus; IDs must differ.
    pub servos: Vec<ServoSpec>,
    /// Bus baud rate in bits per second, for wire-time emulation.
    pub baud: u32,
    /// Return Delay Time (9) every servo starts with, in 2 µs units (0 for a fast bus);
    /// `None` keeps the factory 250 (500 µs). The host may still rewrite it.
    pub return_delay: Option<u8>,
    /// Per-reply probabilities of dropped, corrupted and late replies.
    pub faults: FaultRates,
    /// Seed of the fault injector: same seed and requests, same faults.
    pub seed: u64,
    /// The shafts are moved by an outside plant (a physics engine) through
    /// [`Servo::follow`], not by the servos' own motion model ([`Servo::set_external_plant`]).
    pub external_plant: bool,
}

/// Why a simulated bus could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The configuration's baud rate is 0.
    #[error("baud rate 0")]
    ZeroBaud,
    /// A servo could not join the bus.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// The fault rates are invalid.
    #[error(transparent)]
    Faults(#[from] FaultRatesError),
    /// The pseudo-terminal could not be set up.
    #[error(transparent)]
    Pty(#[from] PtyError),
    /// The server thread could not start.
    #[error(transparent)]
    Server(#[from] ServerError),
}

impl SimConfig {
    /// `servos` on a 1 Mbps bus, factory return delay, no faults, seed 0.
    pub fn new(servos: Vec<ServoSpec>) -> Self {
        Self {
            servos,
            baud: 1_000_000,
            return_delay: None,
            faults: FaultRates::NONE,
            seed: 0,
            external_plant: false,
        }
    }

    /// The servos of `arm` as its EEPROM setup describes them (shadows included), at its
    /// baud rate, each joint resting in the middle of its joint limits (a real arm starts
    /// in its rest pose, inside its limits; the host refuses to start otherwise).
    pub fn from_arm(arm: &ArmDescription) -> Self {
        let servos = arm
            .servo_setups()
            .into_iter()
            .map(|setup| ServoSpec {
                initial_position: arm
                    .joints()
                    .get(setup.joint)
                    .and_then(|j| j.goal_pulse_range().ok())
                    .map_or(2048, |(lo, hi)| lo + (hi - lo) / 2),
                secondary_id: (setup.secondary_id <= crate::protocol::MAX_ID)
                    .then_some(setup.secondary_id),
                drive_mode: setup.drive_mode,
                operating_mode: setup.operating_mode,
                position_limits: (setup.min_position_limit, setup.max_position_limit),
                ..ServoSpec::new(setup.id, setup.model)
            })
            .collect();
        Self {
            baud: arm.baud_rate(),
            ..Self::new(servos)
        }
    }

    /// The ALOHA follower arm's bus: 9 servos (shoulder and elbow shadowed) at 1 Mbps.
    pub fn aloha_follower() -> Self {
        Self::from_arm(&ArmDescription::aloha_follower())
    }

    /// The servos, configured, on a bus.
    pub fn build_bus(&self) -> Result<ServoBus, SimError> {
        if self.baud == 0 {
            return Err(SimError::ZeroBaud);
        }
        let mut bus = ServoBus::new(self.baud);
        for spec in &self.servos {
            let mut servo = Servo::new(spec.model, spec.id);
            if let Some(secondary) = spec.secondary_id {
                servo.configure(&ct::SECONDARY_ID, i32::from(secondary));
            }
            servo.configure(spec.model.drive_mode(), i32::from(spec.drive_mode));
            servo.configure(&ct::OPERATING_MODE, i32::from(spec.operating_mode.raw()));
            servo.configure(&ct::MIN_POSITION_LIMIT, spec.position_limits.0);
            servo.configure(&ct::MAX_POSITION_LIMIT, spec.position_limits.1);
            if let Some(delay) = self.return_delay {
                servo.configure(&ct::RETURN_DELAY_TIME, i32::from(delay));
            }
            servo.place_at(spec.initial_position);
            servo.set_external_plant(self.external_plant);
            bus.add(servo)?;
        }
        Ok(bus)
    }

    /// A control handle owning the configured bus.
    pub fn control(&self) -> Result<SimControl, SimError> {
        Ok(SimControl::new(self.build_bus()?, self.faults)?)
    }
}

/// Serves the configured bus on `transport` (e.g. one end of `MemoryTransport::pair`).
pub fn serve<T: Transport + 'static>(
    config: &SimConfig,
    transport: T,
) -> Result<SimServer, SimError> {
    Ok(SimServer::spawn(transport, config.control()?, config.seed)?)
}

/// A simulated bus served on a pseudo-terminal.
#[derive(Debug)]
pub struct PtySim {
    // Field order: the server stops before the pty (and its symlink) goes away.
    server: SimServer,
    pty: PtyPair,
}

impl PtySim {
    /// The path clients open (`/dev/pts/N`).
    pub fn client_path(&self) -> &Path {
        self.pty.client_path()
    }

    /// The symlink to it, if one was asked for.
    pub fn link(&self) -> Option<&Path> {
        self.pty.links().first().map(PathBuf::as_path)
    }

    /// See [`SimServer::set_realtime`].
    pub fn set_realtime(&self, priority: u8) -> Result<(), i32> {
        self.server.set_realtime(priority)
    }

    /// Run-time control: silence the bus, change fault rates, raise hardware errors.
    pub fn control(&self) -> &SimControl {
        self.server.control()
    }

    /// What the server has seen and done so far.
    pub fn stats(&self) -> SimStats {
        self.server.stats()
    }

    /// See [`SimServer::wait_drained`].
    pub fn wait_drained(&self, timeout: std::time::Duration) -> bool {
        self.server.wait_drained(timeout)
    }

    /// Stops serving; the pty and its symlink are removed.
    pub fn stop(self) -> Result<SimStats, ServerError> {
        self.server.stop()
    }
}

/// Opens a raw-mode pty, links `link` to its client side if given (a stale symlink there is
/// replaced, anything else is refused), and serves `config`'s bus on it until the returned
/// [`PtySim`] is stopped or dropped. The bus runs at `config.baud` whatever baud the client
/// sets on the pty.
pub fn serve_pty(config: SimConfig, link: Option<&Path>) -> Result<PtySim, SimError> {
    let mut pty = PtyPair::open()?;
    if let Some(link) = link {
        pty.link(link)?;
    }
    let transport = pty.server_transport(config.baud)?;
    let server = serve(&config, transport)?;
    Ok(PtySim { server, pty })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_builds_the_bus() {
        let mut config = SimConfig::new(vec![
            ServoSpec::new(2, ServoModel::Xm540W270).with_drive_mode(1),
            ServoSpec::new(3, ServoModel::Xm540W270)
                .with_secondary_id(2)
                .at_position(1000),
        ]);
        config.return_delay = Some(0);
        let bus = config.build_bus().unwrap();
        let shadow = bus.servo(3).unwrap();
        assert_eq!(shadow.secondary_id(), Some(2));
        assert_eq!(shadow.present_position(), 1000);
        assert_eq!(shadow.return_delay_ns(), 0);
        assert_eq!(bus.servo(2).unwrap().register_value(10), Some(1));
        assert_eq!(bus.servo(2).unwrap().present_position(), 2048);

        let aloha = SimConfig::aloha_follower().build_bus().unwrap();
        let ids: Vec<u8> = aloha.servos().iter().map(Servo::id).collect();
        assert_eq!(ids, [1, 2, 4, 6, 7, 8, 9, 3, 5]);
        assert_eq!(aloha.servo(3).and_then(Servo::secondary_id), Some(2));
        assert_eq!(aloha.servo(5).and_then(Servo::secondary_id), Some(4));
        assert_eq!(aloha.servo(1).and_then(Servo::secondary_id), None);
        assert_eq!(aloha.servo(2).and_then(|s| s.register_value(52)), Some(841));
        assert_eq!(aloha.servo(9).and_then(|s| s.register_value(11)), Some(5));
        assert_eq!(aloha.baud(), 1_000_000);

        config.servos.push(ServoSpec::new(2, ServoModel::Xm430W350));
        assert!(matches!(
            config.build_bus(),
            Err(SimError::Bus(BusError::DuplicateId(2)))
        ));
        config.baud = 0;
        assert!(matches!(config.build_bus(), Err(SimError::ZeroBaud)));
    }
}
