//! The arms of a run, one per bus spec: a simulated ALOHA follower served on a
//! pseudo-terminal (opened with the serial transport, as a U2D2 would be), a serial device,
//! or an arm behind our CAN FD bridge. Each is brought up ([`ArmBus::bring_up`]: ping,
//! first read, goal = where the arm is, torque on) before any thread starts.

use std::path::PathBuf;
use std::str::FromStr;
use std::time::Duration;

use firmware_bridge::arm::ArmDescription;
use firmware_bridge::driver::{Driver, DriverConfig, SyncReadMode};
use firmware_bridge::sim::{FaultRates, PtySim, SimConfig, serve_pty};
use firmware_bridge::transport::Transport;
use firmware_bridge::transport::serial::SerialTransport;

use super::LaunchError;
use crate::system::ReadyArm;
use crate::system::bus::ArmBus;

/// Where one arm's servos are.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BusSpec {
    /// A simulated arm on a pseudo-terminal.
    Sim,
    /// A serial device (a U2D2 at `/dev/ttyUSB0`, a pty).
    Serial(PathBuf),
    /// One of the simulated world's buses (`midmoe world`): a pseudo-terminal, checked at
    /// open, so a real device can never pass for it.
    World(PathBuf),
    /// Our CAN FD bridge on a SocketCAN interface, with the bridge's bus id.
    Can {
        /// The SocketCAN interface, e.g. `can0`.
        iface: String,
        /// The bridge's bus id of this arm (0–255).
        bus: u8,
    },
}

impl BusSpec {
    /// What kind of bus: `sim`, `serial` or `CAN`.
    pub fn kind(&self) -> &'static str {
        match self {
            BusSpec::Sim => "sim",
            BusSpec::Serial(_) => "serial",
            BusSpec::World(_) => "world",
            BusSpec::Can { .. } => "CAN",
        }
    }

    /// Whether real servos may be behind this bus.
    pub fn is_hardware(&self) -> bool {
        !matches!(self, BusSpec::Sim | BusSpec::World(_))
    }
}

/// A bus spec that is none of `sim`, `serial:PATH`, `can:IFACE[:BUS]`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("bus {0:?}: expected sim, serial:PATH, world:PTY or can:IFACE[:BUS]")]
pub struct BadBusSpec(pub String);

impl FromStr for BusSpec {
    type Err = BadBusSpec;

    fn from_str(s: &str) -> Result<Self, BadBusSpec> {
        let bad = || BadBusSpec(s.to_owned());
        if s == "sim" {
            return Ok(BusSpec::Sim);
        }
        if let Some(p) = s.strip_prefix("serial:") {
            return if p.is_empty() {
                Err(bad())
            } else {
                Ok(BusSpec::Serial(p.into()))
            };
        }
        if let Some(p) = s.strip_prefix("world:") {
            return if p.is_empty() {
                Err(bad())
            } else {
                Ok(BusSpec::World(p.into()))
            };
        }
        if let Some(rest) = s.strip_prefix("can:") {
            let (iface, bus) = match rest.split_once(':') {
                Some((i, b)) => (i, b.parse::<u8>().map_err(|_| bad())?),
                None => (rest, 0),
            };
            return if iface.is_empty() {
                Err(bad())
            } else {
                Ok(BusSpec::Can {
                    iface: iface.into(),
                    bus,
                })
            };
        }
        Err(bad())
    }
}

/// How the simulated buses behave.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SimOptions {
    /// Injected faults (dropped, corrupted, late replies).
    pub faults: FaultRates,
    /// Seed of the fault injector; arm `i` gets `seed + i`.
    pub seed: u64,
}

/// Bring-up attempts of one arm: on a loaded machine a simulator's first replies can miss
/// a ping's deadline, and a bus just powered can drop its first replies. A simulated arm
/// gets a fresh simulator per attempt; a device is opened afresh.
pub const BRING_UP_ATTEMPTS: usize = 3;

/// The driver's slack for a simulated bus: it runs on the host's CPUs beside the policy, so
/// it gets more room than a real adapter's 3 ms before a reply counts as missing.
pub const SIM_HOST_LATENCY: Duration = Duration::from_millis(10);

/// The arms of a run, brought up, and the simulators serving the simulated ones.
pub struct Arms {
    /// One per bus spec, in order.
    pub ready: Vec<ReadyArm>,
    /// The simulated buses, in the order of the `sim` specs.
    pub sims: Vec<PtySim>,
}

/// What the report calls arm `i` of `n` (ALOHA: left, right).
pub fn arm_name(i: usize, n: usize) -> String {
    match (n, i) {
        (2, 0) => "left".to_owned(),
        (2, 1) => "right".to_owned(),
        _ => format!("arm{i}"),
    }
}

/// Brings up one arm per spec. `fifo_priority`: the simulators' SCHED_FIFO priority (they
/// stand in for servos, which never wait for the host's CPU). If an arm does not come up,
/// the arms already up have their torque turned off (when `torque_off_at_exit`) before the
/// error returns, as a run's end would.
pub fn bring_up_arms(
    specs: &[BusSpec],
    arm: &ArmDescription,
    sim: &SimOptions,
    torque_off_at_exit: bool,
    fifo_priority: Option<u8>,
) -> Result<Arms, LaunchError> {
    let mut arms = Arms {
        ready: Vec::with_capacity(specs.len()),
        sims: Vec::new(),
    };
    for (i, spec) in specs.iter().enumerate() {
        let name = arm_name(i, specs.len());
        match bring_up_one(spec, arm, sim, i, &name, torque_off_at_exit, fifo_priority) {
            Ok((ready, pty)) => {
                arms.ready.push(ready);
                arms.sims.extend(pty);
            }
            Err(e) => {
                if torque_off_at_exit {
                    for ready in &mut arms.ready {
                        let _ = ready.bus.torque_off();
                    }
                }
                return Err(e);
            }
        }
    }
    Ok(arms)
}

/// One arm, with [`BRING_UP_ATTEMPTS`] for a lost reply; its simulator if it has one.
fn bring_up_one(
    spec: &BusSpec,
    arm: &ArmDescription,
    sim: &SimOptions,
    i: usize,
    name: &str,
    torque_off_at_exit: bool,
    fifo_priority: Option<u8>,
) -> Result<(ReadyArm, Option<PtySim>), LaunchError> {
    let mut attempt = 0;
    loop {
        attempt += 1;
        // A device that cannot be opened does not open on a second try.
        let (transport, pty, host_latency) = open(spec, arm, sim, i, fifo_priority)?;
        let config = DriverConfig {
            return_delay_us: 0,
            host_latency,
            ..DriverConfig::default()
        };
        let driver = Driver::new(transport, config).map_err(|source| LaunchError::Driver {
            arm: name.to_owned(),
            source,
        })?;
        match ArmBus::bring_up(driver, arm.clone(), SyncReadMode::Fast, torque_off_at_exit) {
            Ok((bus, initial)) => {
                let ready = ReadyArm {
                    name: name.to_owned(),
                    bus,
                    initial,
                };
                return Ok((ready, pty));
            }
            Err(source) => {
                if let Some(pty) = pty {
                    let _ = pty.stop();
                }
                if !source.is_retryable() || attempt >= BRING_UP_ATTEMPTS {
                    return Err(LaunchError::BringUp {
                        arm: name.to_owned(),
                        source,
                    });
                }
            }
        }
    }
}

type Opened = (Box<dyn Transport>, Option<PtySim>, Duration);

fn open(
    spec: &BusSpec,
    arm: &ArmDescription,
    sim: &SimOptions,
    i: usize,
    fifo_priority: Option<u8>,
) -> Result<Opened, LaunchError> {
    let default_latency = DriverConfig::default().host_latency;
    let transport_err = |bus: String| {
        move |source| LaunchError::Transport {
            bus: bus.clone(),
            source,
        }
    };
    match spec {
        BusSpec::Sim => {
            let mut config = SimConfig::from_arm(arm);
            config.return_delay = Some(0);
            config.faults = sim.faults;
            config.seed = sim.seed.wrapping_add(i as u64);
            let pty = serve_pty(config, None).map_err(LaunchError::Sim)?;
            if let Some(p) = fifo_priority
                && let Err(errno) = pty.set_realtime(p.saturating_sub(2).max(1))
            {
                eprintln!(
                    "warning: simulated bus {i}: SCHED_FIFO not permitted (errno {errno}); under load its replies may time out"
                );
            }
            let t = SerialTransport::open(pty.client_path(), arm.baud_rate())
                .map_err(transport_err(pty.client_path().display().to_string()))?;
            Ok((Box::new(t), Some(pty), SIM_HOST_LATENCY))
        }
        BusSpec::Serial(path) => {
            let t = SerialTransport::open(path, arm.baud_rate())
                .map_err(transport_err(path.display().to_string()))?;
            if let Some(w) = t.latency_warning() {
                eprintln!("warning: {w}");
            }
            Ok((Box::new(t), None, default_latency))
        }
        BusSpec::World(path) => {
            let shown = path.display().to_string();
            let real = std::fs::canonicalize(path).map_err(|source| LaunchError::Transport {
                bus: shown.clone(),
                source: firmware_bridge::transport::TransportError::Open {
                    path: shown.clone(),
                    source,
                },
            })?;
            if !real.starts_with("/dev/pts") {
                return Err(LaunchError::NotAWorldBus(path.clone()));
            }
            let t = SerialTransport::open(&real, arm.baud_rate()).map_err(transport_err(shown))?;
            Ok((Box::new(t), None, SIM_HOST_LATENCY))
        }
        BusSpec::Can { iface, bus } => Ok((
            open_can(iface, *bus, arm.baud_rate())?,
            None,
            default_latency,
        )),
    }
}

#[cfg(feature = "socketcan")]
fn open_can(iface: &str, bus: u8, baud: u32) -> Result<Box<dyn Transport>, LaunchError> {
    use firmware_bridge::can::BusId;
    use firmware_bridge::transport::socketcan::CanBridgeTransport;
    let t = CanBridgeTransport::open(iface, BusId::new(bus), baud).map_err(|source| {
        LaunchError::Transport {
            bus: format!("can:{iface}:{bus}"),
            source,
        }
    })?;
    Ok(Box::new(t))
}

#[cfg(not(feature = "socketcan"))]
fn open_can(iface: &str, _bus: u8, _baud: u32) -> Result<Box<dyn Transport>, LaunchError> {
    Err(LaunchError::Unsupported(format!(
        "--bus can:{iface}: this midmoe was built without SocketCAN support (build with --features socketcan)"
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bus_specs_parse_or_are_refused_by_name() {
        assert_eq!("sim".parse::<BusSpec>(), Ok(BusSpec::Sim));
        assert_eq!(
            "serial:/dev/ttyUSB0".parse::<BusSpec>(),
            Ok(BusSpec::Serial("/dev/ttyUSB0".into()))
        );
        assert_eq!(
            "can:can0".parse::<BusSpec>(),
            Ok(BusSpec::Can {
                iface: "can0".into(),
                bus: 0
            })
        );
        assert_eq!(
            "can:can0:3".parse::<BusSpec>(),
            Ok(BusSpec::Can {
                iface: "can0".into(),
                bus: 3
            })
        );
        assert_eq!(
            "world:/dev/pts/3".parse::<BusSpec>(),
            Ok(BusSpec::World("/dev/pts/3".into()))
        );
        assert!(!BusSpec::World("/dev/pts/3".into()).is_hardware());
        for bad in [
            "",
            "serial:",
            "world:",
            "can:",
            "can:can0:300",
            "usb:0",
            "simulated",
        ] {
            let e = bad.parse::<BusSpec>().unwrap_err();
            assert!(e.to_string().contains(&format!("{bad:?}")), "{e}");
        }
        assert!(!BusSpec::Sim.is_hardware());
        assert!(BusSpec::Serial("/dev/x".into()).is_hardware());
    }

    #[test]
    fn two_arms_are_left_and_right() {
        assert_eq!(arm_name(0, 2), "left");
        assert_eq!(arm_name(1, 2), "right");
        assert_eq!(arm_name(0, 1), "arm0");
        assert_eq!(arm_name(2, 3), "arm2");
    }
}
