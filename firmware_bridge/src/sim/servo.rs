//! One simulated X-series servo: its control table memory, what each instruction does to it,
//! and a clock-free model of its motion and temperature (`step(dt)`; time is the caller's).
//!
//! Semantics chosen where the e-manual is silent or ambiguous (bus-level rules: `bus.rs`):
//! - A Write is all or nothing: the first failing check rejects it and no byte changes.
//!   Checks: EEPROM lock (7, also for the Secondary ID), then the control table's coverage
//!   (5 splits a register, 7 undefined/read-only), range (4) and limits.
//! - A value outside a bound held in another register (Goal Position outside Min/Max Position
//!   Limit in Position Control Mode, Goal Current/Velocity/PWM over their limits) is refused
//!   with 4 (Data Range), not clamped: the e-manual lists those bounds in the "Range" column,
//!   and the DynamixelSDK reports (issues #148 XM430-W350, #175 XM540-W270, #262) show X-series
//!   answering "data value is out of range" to a Goal Position of ±150000 in Position mode.
//! - Torque on sets Goal Position to Present Position (the servo holds where it is). After a
//!   shutdown, Torque Enable = 1 is refused with 1 (Result Fail) until a Reboot.
//! - Only errors selected in Shutdown (63) are detected: they latch into Hardware Error
//!   Status (70) and switch the torque off.
//! - Present Position is multi-turn; it is reduced to one turn (then Homing Offset added) on
//!   reboot, on a change to Position Control Mode, on torque on in Position Control Mode
//!   and by Clear (e-manual, Present Position note).
//! - Current (0) and PWM (16) modes are not modelled: the shaft holds still.

use crate::control_table::{
    self as ct, OperatingMode, RAM_START, Register, ServoModel, WriteError, drive_mode,
    hardware_error,
};
use crate::protocol::{BackupOperation, FactoryResetMode, HardwareErrorStatus, StatusError};
use std::time::Duration;

/// Bytes of control table memory: X-series addresses run up to Indirect Data 56 (661).
pub const CONTROL_TABLE_SIZE: usize = 662;
/// Firmware Version (6) the simulated servos report.
pub const FIRMWARE_VERSION: u8 = 48;
/// EEPROM is addresses `0..EEPROM_SIZE`.
const EEPROM_SIZE: usize = RAM_START as usize;

/// Pulses per turn of the output shaft.
const PULSES_PER_TURN: f64 = 4096.0;
/// Velocity registers: 0.229 rev/min per unit, in pulses/s.
pub const PULSES_PER_S_PER_VELOCITY_UNIT: f64 = 0.229 * PULSES_PER_TURN / 60.0;
/// Profile Acceleration: 214.577 rev/min² per unit, in pulses/s².
pub const PULSES_PER_S2_PER_ACCELERATION_UNIT: f64 = 214.577 * PULSES_PER_TURN / 3600.0;
/// Time constant of the first-order approach to the goal.
pub const POSITION_TIME_CONSTANT_S: f64 = 0.040;
/// Substep of the motion model; `step` splits longer intervals.
const SUBSTEP_S: f64 = 0.001;
/// Longest interval one `step` simulates; a longer one is cut to this.
pub const MAX_STEP: Duration = Duration::from_secs(60);
/// Present Current per pulse of position error, and per pulse/s of velocity.
const CURRENT_PER_PULSE_ERROR: f64 = 1.5;
const CURRENT_PER_PULSE_PER_S: f64 = 0.05;
/// Ambient temperature, thermal time constant and heating per A² (60 °C rise at a
/// sustained 2.5 A).
pub const AMBIENT_TEMPERATURE_C: f64 = 28.0;
const THERMAL_TIME_CONSTANT_S: f64 = 120.0;
const HEATING_C_PER_A2_S: f64 = 0.08;
const AMPS_PER_CURRENT_UNIT: f64 = 0.00269;
/// Current at or above this fraction of its limit counts as saturated...
const OVERLOAD_FRACTION: f64 = 0.98;
/// ...and saturated for this long trips the overload error.
pub const OVERLOAD_TIME_S: f64 = 1.0;
/// Present Input Voltage (0.1 V units): a 12 V supply.
const INPUT_VOLTAGE: i32 = 120;
/// Moving Status bit 0 ("in position") tolerance.
const IN_POSITION_PULSES: f64 = 2.0;
/// Realtime Tick wraps here.
const TICK_WRAP_MS: f64 = 32768.0;

/// Why a servo refused an instruction. [`ServoError::number`] is the status error it sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ServoError {
    /// An EEPROM write while the torque is on: status error 7.
    #[error("EEPROM (address {address}) is locked while the torque is on")]
    EepromLocked {
        /// The first address written.
        address: u16,
    },
    /// An EEPROM write addressed to the Secondary ID: status error 7.
    #[error("EEPROM (address {address}) cannot be written through the Secondary ID")]
    EepromViaSecondaryId {
        /// The first address written.
        address: u16,
    },
    /// The write itself is invalid for the control table.
    #[error(transparent)]
    Write(#[from] WriteError),
    /// A read beyond the control table: status error 7.
    #[error("a read of {length} bytes at {address} leaves the control table")]
    ReadOutsideTable {
        /// First address asked.
        address: u16,
        /// Bytes asked.
        length: u16,
    },
    /// A read of zero bytes: status error 5.
    #[error("a read of zero bytes")]
    EmptyRead,
    /// Torque on refused while a hardware error that Shutdown selects is latched (these
    /// bits); only a reboot clears it.
    #[error("torque stays off until a reboot clears hardware error {0:#04x}")]
    ShutdownLatched(u8),
    /// Action with nothing registered by Reg Write: status error 2.
    #[error("Action without a registered instruction")]
    NothingRegistered,
    /// Clear while the servo moves: status error 1.
    #[error("Clear needs the servo at rest")]
    ClearWhileMoving,
    /// Clear with an option other than 0x01: status error 1.
    #[error("Clear option {0:#04x} is reserved")]
    UnknownClearOption(u8),
    /// Control Table Backup while the torque is on: status error 7.
    #[error("Control Table Backup needs the torque off")]
    BackupWhileTorqueOn,
    /// Restore with nothing stored: status error 1.
    #[error("no Control Table Backup to restore")]
    NoBackup,
}

impl ServoError {
    /// The status packet's error number.
    pub const fn number(&self) -> u8 {
        match self {
            Self::EepromLocked { .. } | Self::EepromViaSecondaryId { .. } => 7,
            Self::BackupWhileTorqueOn | Self::ReadOutsideTable { .. } => 7,
            Self::Write(e) => e.status_error(),
            Self::EmptyRead => 5,
            Self::NothingRegistered => 2,
            Self::ShutdownLatched(_) | Self::ClearWhileMoving => 1,
            Self::UnknownClearOption(_) | Self::NoBackup => 1,
        }
    }
}

/// How an instruction reached the servo: its own ID, or its Secondary ID (RAM only, never
/// answered).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Addressed {
    /// Its own ID: answered (subject to Status Return Level).
    Primary,
    /// Its Secondary ID: executed silently; EEPROM writes refused.
    Secondary,
}

/// Motion state, in the shaft's physical frame (pulses, counter-clockwise positive) before
/// Drive Mode reverse and Homing Offset.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Motion {
    shaft: f64,
    velocity: f64,
    /// Velocity the controller asks for (Velocity Trajectory).
    commanded_velocity: f64,
    /// Motor current in Present Current units, physical sign.
    current: f64,
    /// Multiple of a turn subtracted from the directed shaft count (the multi-turn reset).
    turn_base: f64,
}

/// One simulated servo.
#[derive(Debug, Clone)]
pub struct Servo {
    model: ServoModel,
    memory: [u8; CONTROL_TABLE_SIZE],
    registered: Option<(u16, Vec<u8>)>,
    backup: Option<[u8; EEPROM_SIZE]>,
    motion: Motion,
    temperature_c: f64,
    external_load: f64,
    saturated_s: f64,
    tick_ms: f64,
    /// The shaft is moved by an outside plant ([`Servo::follow`]), not by the motion model.
    external_plant: bool,
}

impl Servo {
    /// A servo fresh from the factory, then given `id`, at Present Position 2048.
    pub fn new(model: ServoModel, id: u8) -> Self {
        let mut servo = Self {
            model,
            memory: [0; CONTROL_TABLE_SIZE],
            registered: None,
            backup: None,
            motion: Motion {
                shaft: 2048.0,
                velocity: 0.0,
                commanded_velocity: 0.0,
                current: 0.0,
                turn_base: 0.0,
            },
            temperature_c: AMBIENT_TEMPERATURE_C,
            external_load: 0.0,
            saturated_s: 0.0,
            tick_ms: 0.0,
            external_plant: false,
        };
        servo.load_defaults(0..CONTROL_TABLE_SIZE);
        servo.set(&ct::ID, i32::from(id));
        servo.power_on();
        servo
    }

    // -----------------------------------------------------------------------------------
    // Set-up (host side, bypassing the protocol's checks)

    /// Sets an EEPROM or RAM register directly, as a pre-configured servo would have it.
    /// Values outside the register's bytes are ignored. Re-derives the motion frame.
    pub fn configure(&mut self, register: &Register, value: i32) {
        self.set(register, value);
        self.after_frame_change();
    }

    /// Moves the shaft so that Present Position reads `position` (torque off or on).
    pub fn place_at(&mut self, position: i32) {
        let directed = f64::from(position) - self.homing_offset() + self.motion.turn_base;
        self.motion.shaft = self.direction() * directed;
        self.motion.velocity = 0.0;
        self.set(&ct::GOAL_POSITION, position);
        self.publish();
    }

    /// Hands the shaft to an outside plant (a physics engine, `world`): from now on
    /// [`Servo::step`] advances only the clock-driven registers (no motion, no heating,
    /// no overload), and
    /// [`Servo::follow`] says where the shaft is. The control table, instruction semantics
    /// and error handling stay this servo's own.
    pub fn set_external_plant(&mut self, on: bool) {
        self.external_plant = on;
    }

    /// Where the outside plant put the shaft, in the register frame (as Present Position,
    /// Present Velocity and Present Current would read, before rounding): `position` in
    /// pulses, `velocity` in pulses/s, `current` in Present Current units. Non-finite values
    /// are ignored (the registers keep their last value: a failed plant read never becomes
    /// a made-up position).
    pub fn follow(&mut self, position: f64, velocity: f64, current: f64) {
        if !(position.is_finite() && velocity.is_finite() && current.is_finite()) {
            return;
        }
        let direction = self.direction();
        let directed = position - self.homing_offset() + self.motion.turn_base;
        self.motion.shaft = direction * directed;
        self.motion.velocity = direction * velocity;
        self.motion.commanded_velocity = self.motion.velocity;
        let limit = self.current_limit();
        self.motion.current = (direction * current).clamp(-limit, limit);
        self.publish();
    }

    /// An external load the motor must supply, in current units (see `SimControl`).
    pub fn set_external_load(&mut self, current_units: f64) {
        self.external_load = if current_units.is_finite() {
            current_units
        } else {
            0.0
        };
    }

    // -----------------------------------------------------------------------------------
    // Identity and state

    /// Its model.
    pub fn model(&self) -> ServoModel {
        self.model
    }

    /// Its bus ID now (ID (7) can be rewritten over the bus).
    pub fn id(&self) -> u8 {
        self.get(&ct::ID) as u8
    }

    /// The Secondary (Shadow) ID, if enabled (0..=252).
    pub fn secondary_id(&self) -> Option<u8> {
        let id = self.get(&ct::SECONDARY_ID);
        u8::try_from(id)
            .ok()
            .filter(|&id| id <= crate::protocol::MAX_ID)
    }

    /// Status Return Level (68): 0 ping only, 1 ping and reads, 2 everything.
    pub fn status_return_level(&self) -> u8 {
        self.get(&ct::STATUS_RETURN_LEVEL) as u8
    }

    /// Return Delay Time (9) in nanoseconds (2 µs per unit).
    pub fn return_delay_ns(&self) -> u64 {
        self.get(&ct::RETURN_DELAY_TIME).max(0) as u64 * 2_000
    }

    /// Torque Enable (64).
    pub fn torque_enabled(&self) -> bool {
        self.get(&ct::TORQUE_ENABLE) == 1
    }

    /// Hardware Error Status (70): the latched hardware errors.
    pub fn hardware_error_status(&self) -> HardwareErrorStatus {
        HardwareErrorStatus(self.get(&ct::HARDWARE_ERROR_STATUS) as u8)
    }

    /// Goal Position (116), pulses.
    pub fn goal_position(&self) -> i32 {
        self.get(&ct::GOAL_POSITION)
    }

    /// Present Position (132), pulses (Drive Mode reverse and Homing Offset applied).
    pub fn present_position(&self) -> i32 {
        self.get(&ct::PRESENT_POSITION)
    }

    /// Present Velocity in 0.229 rev/min units.
    pub fn present_velocity(&self) -> i32 {
        self.get(&ct::PRESENT_VELOCITY)
    }

    /// Present Current in 2.69 mA units.
    pub fn present_current(&self) -> i32 {
        self.get(&ct::PRESENT_CURRENT)
    }

    /// The modelled internal temperature, °C (it rises with current and cools toward
    /// ambient).
    pub fn temperature_c(&self) -> f64 {
        self.temperature_c
    }

    /// Whether the shaft moves faster than Moving Threshold (24), as Moving (122) says.
    pub fn is_moving(&self) -> bool {
        self.get(&ct::MOVING) == 1
    }

    /// The physical shaft angle in pulses (counter-clockwise positive), before Drive Mode
    /// reverse, Homing Offset and multi-turn resets: what a shadow servo mirrors.
    pub fn shaft_position(&self) -> f64 {
        self.motion.shaft
    }

    /// The value of the register starting at `address` (`None` if none starts there).
    pub fn register_value(&self, address: u16) -> Option<i32> {
        self.model.register_at(address).map(|r| self.get(r))
    }

    /// The status error byte for error `number`, with the alert bit while a hardware error
    /// is latched.
    pub fn status_error(&self, number: u8) -> StatusError {
        StatusError::new(number, self.hardware_error_status().0 != 0)
    }

    /// Ping reply parameters: model number and firmware version.
    pub fn ping_data(&self) -> [u8; 3] {
        let [lo, hi] = self.model.model_number().to_le_bytes();
        [lo, hi, FIRMWARE_VERSION]
    }

    // -----------------------------------------------------------------------------------
    // Instructions

    /// Read: `length` bytes from `address` (bytes between registers read 0).
    pub fn read(&self, address: u16, length: u16) -> Result<&[u8], ServoError> {
        if length == 0 {
            return Err(ServoError::EmptyRead);
        }
        let start = usize::from(address);
        self.memory
            .get(start..start + usize::from(length))
            .ok_or(ServoError::ReadOutsideTable { address, length })
    }

    /// Write: applies `data` at `address` or refuses it whole.
    pub fn write(&mut self, address: u16, data: &[u8], via: Addressed) -> Result<(), ServoError> {
        self.check_write(address, data, via)?;
        self.apply_write(address, data);
        Ok(())
    }

    /// Reg Write: checks now, applies on Action.
    pub fn reg_write(
        &mut self,
        address: u16,
        data: &[u8],
        via: Addressed,
    ) -> Result<(), ServoError> {
        self.check_write(address, data, via)?;
        self.registered = Some((address, data.to_vec()));
        self.set(&ct::REGISTERED_INSTRUCTION, 1);
        Ok(())
    }

    /// Action: applies the registered write (checked again: state may have changed).
    pub fn action(&mut self) -> Result<(), ServoError> {
        let (address, data) = self
            .registered
            .take()
            .ok_or(ServoError::NothingRegistered)?;
        self.set(&ct::REGISTERED_INSTRUCTION, 0);
        self.write(address, &data, Addressed::Primary)
    }

    /// Whether a Reg Write is waiting for an Action.
    pub fn has_registered_instruction(&self) -> bool {
        self.registered.is_some()
    }

    /// Reboot: torque off, hardware errors cleared, RAM back to its power-up values, EEPROM
    /// kept. The shaft does not move.
    pub fn reboot(&mut self) {
        self.load_defaults(EEPROM_SIZE..CONTROL_TABLE_SIZE);
        self.power_on();
    }

    /// Factory Reset: EEPROM to factory values except what `mode` keeps, then a reboot.
    pub fn factory_reset(&mut self, mode: FactoryResetMode) {
        let id = self.get(&ct::ID);
        let baud = self.get(&ct::BAUD_RATE);
        self.load_defaults(0..EEPROM_SIZE);
        match mode {
            FactoryResetMode::All => {}
            FactoryResetMode::ExceptId => self.set(&ct::ID, id),
            FactoryResetMode::ExceptIdAndBaud => {
                self.set(&ct::ID, id);
                self.set(&ct::BAUD_RATE, baud);
            }
        }
        self.reboot();
    }

    /// Clear option 0x01: reduce Present Position to one turn; only at rest.
    pub fn clear(&mut self, option: u8) -> Result<(), ServoError> {
        if option != crate::protocol::command::CLEAR_MULTI_TURN {
            return Err(ServoError::UnknownClearOption(option));
        }
        if self.is_moving() {
            return Err(ServoError::ClearWhileMoving);
        }
        // The goal follows, or the servo would run off by the turns just cleared.
        self.reset_turns();
        self.hold_position();
        self.publish();
        Ok(())
    }

    /// Control Table Backup: stores or restores the EEPROM area (torque off only).
    pub fn backup(&mut self, operation: BackupOperation) -> Result<(), ServoError> {
        if self.torque_enabled() {
            return Err(ServoError::BackupWhileTorqueOn);
        }
        match operation {
            BackupOperation::Store => {
                let mut stored = [0u8; EEPROM_SIZE];
                stored.copy_from_slice(&self.memory[..EEPROM_SIZE]);
                self.backup = Some(stored);
                self.set(&ct::BACKUP_READY, 1);
            }
            BackupOperation::Restore => {
                let stored = self.backup.ok_or(ServoError::NoBackup)?;
                self.memory[..EEPROM_SIZE].copy_from_slice(&stored);
                self.after_frame_change();
            }
        }
        Ok(())
    }

    /// Latches the hardware errors in `bits` that Shutdown (63) selects; any of them switches
    /// the torque off. Unselected errors are not detected, as on the real servo.
    pub fn raise_hardware_error(&mut self, bits: u8) {
        let detected = bits & self.get(&ct::SHUTDOWN) as u8;
        let latched = self.get(&ct::HARDWARE_ERROR_STATUS) as u8;
        if detected & !latched == 0 {
            return;
        }
        self.set(&ct::HARDWARE_ERROR_STATUS, i32::from(latched | detected));
        self.set(&ct::TORQUE_ENABLE, 0);
        self.motion.velocity = 0.0;
        self.publish();
    }

    // -----------------------------------------------------------------------------------
    // Dynamics

    /// Advances the model by `dt` (at most [`MAX_STEP`] at a time; the server steps every
    /// few milliseconds).
    pub fn step(&mut self, dt: Duration) {
        let dt_s = dt.min(MAX_STEP).as_secs_f64();
        if dt_s <= 0.0 {
            return;
        }
        let mut remaining = dt_s;
        while remaining > 0.0 {
            let h = remaining.min(SUBSTEP_S);
            self.substep(h);
            remaining -= h;
        }
        self.tick_ms = (self.tick_ms + dt_s * 1000.0) % TICK_WRAP_MS;
        self.publish();
    }

    fn substep(&mut self, h: f64) {
        // The outside plant decides what the motor can do (a physics scene's actuators
        // may be stronger than the servo): its force is reported as current, clamped at
        // the Current Limit, and the overload and thermal models stay off.
        if self.external_plant {
            return;
        }
        let mode = OperatingMode::from_raw(self.get(&ct::OPERATING_MODE) as u8);
        let torque = self.torque_enabled();
        let acceleration_limit = self.acceleration_limit();
        // The following error that loads the motor: a tracking servo lags by at most v·τ,
        // however far away the goal is.
        let mut following_error = 0.0;
        let wanted = match mode {
            _ if !torque => None,
            Some(
                OperatingMode::Position
                | OperatingMode::ExtendedPosition
                | OperatingMode::CurrentBasedPosition,
            ) => {
                let position_error = self.shaft_goal() - self.motion.shaft;
                let distance = position_error.abs();
                let lag = self.velocity_limit() * POSITION_TIME_CONSTANT_S;
                following_error = position_error.clamp(-lag, lag);
                // Fast far away, exponential near the goal, never faster than the braking
                // distance allows under the acceleration limit.
                let braking = if acceleration_limit.is_finite() {
                    (2.0 * acceleration_limit * distance).sqrt()
                } else {
                    f64::INFINITY
                };
                let speed = (distance / POSITION_TIME_CONSTANT_S)
                    .min(self.velocity_limit())
                    .min(braking);
                Some(speed.copysign(position_error))
            }
            Some(OperatingMode::Velocity) => {
                let goal = f64::from(self.get(&ct::GOAL_VELOCITY)) * PULSES_PER_S_PER_VELOCITY_UNIT;
                let limit = self.velocity_limit();
                Some(self.direction() * goal.clamp(-limit, limit))
            }
            Some(OperatingMode::Current | OperatingMode::Pwm) | None => Some(0.0),
        };
        match wanted {
            None => {
                // Torque off: the shaft stays where it is (no gravity in this model).
                self.motion.velocity = 0.0;
                self.motion.commanded_velocity = 0.0;
                self.motion.current = 0.0;
            }
            Some(wanted) => {
                let max_change = acceleration_limit * h;
                let change = (wanted - self.motion.velocity).clamp(-max_change, max_change);
                self.motion.velocity += change;
                self.motion.commanded_velocity = wanted;
                self.motion.shaft += self.motion.velocity * h;
                let limit = self.current_limit();
                self.motion.current = (CURRENT_PER_PULSE_ERROR * following_error
                    + CURRENT_PER_PULSE_PER_S * self.motion.velocity
                    + self.external_load)
                    .clamp(-limit, limit);
            }
        }
        self.thermal_substep(h);
    }

    fn thermal_substep(&mut self, h: f64) {
        let amps = self.motion.current * AMPS_PER_CURRENT_UNIT;
        let heating = HEATING_C_PER_A2_S * amps * amps;
        let cooling = (self.temperature_c - AMBIENT_TEMPERATURE_C) / THERMAL_TIME_CONSTANT_S;
        self.temperature_c += (heating - cooling) * h;
        if self.temperature_c > f64::from(self.get(&ct::TEMPERATURE_LIMIT)) {
            self.raise_hardware_error(hardware_error::OVERHEATING);
        }
        let limit = self.current_limit();
        if limit > 0.0 && self.motion.current.abs() >= OVERLOAD_FRACTION * limit {
            self.saturated_s += h;
            if self.saturated_s >= OVERLOAD_TIME_S {
                self.raise_hardware_error(hardware_error::OVERLOAD);
            }
        } else {
            self.saturated_s = 0.0;
        }
    }

    /// Profile Velocity if set (capped by Velocity Limit), else Velocity Limit (44), else
    /// the model's factory Velocity Limit — XM430-W350 200 (45.8 rev/min), XM540-W270 128
    /// (29.3 rev/min), matching their 46 and 30 rev/min no-load speeds at 12 V.
    fn velocity_limit(&self) -> f64 {
        let factory = self.model.velocity_limit().default.unwrap_or(128);
        let limit = match self.get(self.model.velocity_limit()) {
            0 => factory,
            limit => limit,
        };
        let profile = self.get(&ct::PROFILE_VELOCITY);
        let units = if profile > 0 {
            profile.min(limit)
        } else {
            limit
        };
        f64::from(units) * PULSES_PER_S_PER_VELOCITY_UNIT
    }

    /// Profile Acceleration in pulses/s², infinite when 0.
    fn acceleration_limit(&self) -> f64 {
        match self.get(&ct::PROFILE_ACCELERATION) {
            0 => f64::INFINITY,
            units => f64::from(units) * PULSES_PER_S2_PER_ACCELERATION_UNIT,
        }
    }

    fn current_limit(&self) -> f64 {
        let limit = f64::from(self.get(self.model.current_limit()));
        if self.get(&ct::OPERATING_MODE) == i32::from(OperatingMode::CurrentBasedPosition.raw()) {
            limit.min(f64::from(self.get(self.model.goal_current())).abs())
        } else {
            limit
        }
    }

    // -----------------------------------------------------------------------------------
    // Frames: register values ⇄ shaft

    fn direction(&self) -> f64 {
        if self.get(self.model.drive_mode()) as u8 & drive_mode::REVERSE != 0 {
            -1.0
        } else {
            1.0
        }
    }

    fn homing_offset(&self) -> f64 {
        f64::from(self.get(&ct::HOMING_OFFSET))
    }

    /// Present Position before rounding.
    fn present_position_exact(&self) -> f64 {
        self.direction() * self.motion.shaft - self.motion.turn_base + self.homing_offset()
    }

    /// Goal Position as a shaft angle.
    fn shaft_goal(&self) -> f64 {
        let goal = f64::from(self.get(&ct::GOAL_POSITION));
        self.direction() * (goal - self.homing_offset() + self.motion.turn_base)
    }

    /// The multi-turn reset: Present Position (before Homing Offset) back into one turn.
    fn reset_turns(&mut self) {
        let directed = self.direction() * self.motion.shaft;
        self.motion.turn_base = (directed / PULSES_PER_TURN).floor() * PULSES_PER_TURN;
    }

    /// Goal Position := Present Position, so enabling the torque does not move the shaft.
    fn hold_position(&mut self) {
        let present = self.present_position_exact().round();
        self.set(&ct::GOAL_POSITION, present as i32);
    }

    /// After Drive Mode, Homing Offset or Operating Mode changed outside `apply_write`.
    fn after_frame_change(&mut self) {
        self.reset_turns();
        self.hold_position();
        self.publish();
    }

    // -----------------------------------------------------------------------------------
    // Memory

    fn get(&self, register: &Register) -> i32 {
        let start = usize::from(register.address);
        self.memory
            .get(start..start + register.len())
            .and_then(|bytes| register.decode(bytes).ok())
            .unwrap_or(0)
    }

    fn set(&mut self, register: &Register, value: i32) {
        let start = usize::from(register.address);
        if let Some(slot) = self.memory.get_mut(start..start + register.len()) {
            // A value that does not fit the register's bytes leaves it unchanged.
            let _ = register.encode(value, slot);
        }
    }

    /// Factory/power-up values for every register starting in `span`; 0 where none is given.
    fn load_defaults(&mut self, span: core::ops::Range<usize>) {
        if let Some(bytes) = self.memory.get_mut(span.clone()) {
            bytes.fill(0);
        }
        for register in self.model.table() {
            if span.contains(&usize::from(register.address)) {
                self.set(register, register.default.unwrap_or(0));
            }
        }
        if span.contains(&usize::from(ct::FIRMWARE_VERSION.address)) {
            self.set(&ct::FIRMWARE_VERSION, i32::from(FIRMWARE_VERSION));
        }
    }

    /// Power-up or reboot: RAM already at its defaults.
    fn power_on(&mut self) {
        self.registered = None;
        self.motion.velocity = 0.0;
        self.saturated_s = 0.0;
        self.set(&ct::BACKUP_READY, i32::from(self.backup.is_some()));
        self.reset_turns();
        self.hold_position();
        // Startup Configuration bit 0: torque on at power-up (firmware v45+).
        if self.get(&ct::STARTUP_CONFIGURATION) & 0x01 != 0 {
            self.set(&ct::TORQUE_ENABLE, 1);
        }
        self.publish();
    }

    /// The value of the register at `address` now, for limit checks.
    fn current_value(&self, address: u16) -> Option<i32> {
        self.register_value(address)
    }

    fn check_write(&self, address: u16, data: &[u8], via: Addressed) -> Result<(), ServoError> {
        if usize::from(address) < EEPROM_SIZE {
            match via {
                Addressed::Secondary => return Err(ServoError::EepromViaSecondaryId { address }),
                Addressed::Primary if self.torque_enabled() => {
                    return Err(ServoError::EepromLocked { address });
                }
                Addressed::Primary => {}
            }
        }
        let write = self
            .model
            .check_write_against(address, data, |a| self.current_value(a))?;
        // Goal Position's limits apply in Position Control Mode only; check_write_against
        // decides that. The torque cannot come back on after a shutdown without a reboot.
        let latched = self.get(&ct::HARDWARE_ERROR_STATUS) as u8;
        if latched != 0
            && write
                .values()
                .any(|(r, v)| r.address == ct::TORQUE_ENABLE.address && v == 1)
        {
            return Err(ServoError::ShutdownLatched(latched));
        }
        Ok(())
    }

    /// Copies an already checked write into memory and applies its side effects.
    fn apply_write(&mut self, address: u16, data: &[u8]) {
        let torque_was_on = self.torque_enabled();
        let mode_before = self.get(&ct::OPERATING_MODE);
        let start = usize::from(address);
        if let Some(slot) = self.memory.get_mut(start..start + data.len()) {
            slot.copy_from_slice(data);
        }
        let end = start + data.len();
        let touched = |r: &Register| (start..end).contains(&usize::from(r.address));
        let position_mode = i32::from(OperatingMode::Position.raw());
        let mode_now = self.get(&ct::OPERATING_MODE);
        let frame_changed = touched(self.model.drive_mode()) || touched(&ct::HOMING_OFFSET);
        if (touched(&ct::OPERATING_MODE) && mode_now != mode_before && mode_now == position_mode)
            || frame_changed
        {
            self.reset_turns();
            self.hold_position();
        }
        if !torque_was_on && self.torque_enabled() {
            if mode_now == position_mode {
                self.reset_turns();
            }
            // A Goal Position in the same write (e.g. 64..=119 in one go) is kept.
            if !touched(&ct::GOAL_POSITION) {
                self.hold_position();
            }
        }
        self.publish();
    }

    /// Writes the model's state into the read-only registers.
    fn publish(&mut self) {
        let direction = self.direction();
        let present = self.present_position_exact();
        let velocity_units =
            (direction * self.motion.velocity / PULSES_PER_S_PER_VELOCITY_UNIT).round();
        let commanded_units =
            (direction * self.motion.commanded_velocity / PULSES_PER_S_PER_VELOCITY_UNIT).round();
        let current = (direction * self.motion.current).round();
        let limit = self.current_limit();
        let pwm = if limit > 0.0 {
            (current / limit * 885.0).round()
        } else {
            0.0
        };
        let moving = velocity_units.abs() > f64::from(self.get(&ct::MOVING_THRESHOLD));
        let position_mode = matches!(
            OperatingMode::from_raw(self.get(&ct::OPERATING_MODE) as u8),
            Some(
                OperatingMode::Position
                    | OperatingMode::ExtendedPosition
                    | OperatingMode::CurrentBasedPosition
            )
        );
        let goal = f64::from(self.goal_position());
        let torque = self.torque_enabled();
        let in_position =
            torque && position_mode && !moving && (goal - present).abs() <= IN_POSITION_PULSES;
        let profile = match (
            self.get(&ct::PROFILE_VELOCITY) != 0,
            self.get(&ct::PROFILE_ACCELERATION) != 0,
        ) {
            (false, false) => 0, // step
            (true, false) => 1,  // rectangular
            (false, true) => 2,  // triangular
            (true, true) => 3,   // trapezoidal
        };
        let moving_status = i32::from(in_position) | i32::from(moving) << 1 | profile << 4;
        let trajectory = if torque && position_mode {
            goal
        } else {
            present
        };

        self.set(&ct::PRESENT_POSITION, saturate(present.round()));
        self.set(&ct::PRESENT_VELOCITY, saturate(velocity_units));
        self.set(
            &ct::PRESENT_CURRENT,
            current.clamp(-32768.0, 32767.0) as i32,
        );
        self.set(&ct::PRESENT_PWM, pwm.clamp(-885.0, 885.0) as i32);
        self.set(&ct::VELOCITY_TRAJECTORY, saturate(commanded_units));
        self.set(&ct::POSITION_TRAJECTORY, saturate(trajectory));
        self.set(&ct::MOVING, i32::from(moving));
        self.set(&ct::MOVING_STATUS, moving_status);
        self.set(&ct::PRESENT_INPUT_VOLTAGE, INPUT_VOLTAGE);
        self.set(
            &ct::PRESENT_TEMPERATURE,
            self.temperature_c.round().clamp(0.0, 255.0) as i32,
        );
        self.set(&ct::REALTIME_TICK, self.tick_ms as i32);
    }
}

/// An f64 as the nearest i32 (saturating; `as` maps NaN to 0).
fn saturate(x: f64) -> i32 {
    x as i32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control_table::ServoModel::{Xm430W350, Xm540W270};

    fn written(servo: &mut Servo, register: &Register, value: i32) -> Result<(), ServoError> {
        let bytes = register.to_bytes(value).unwrap_or_default();
        servo.write(register.address, &bytes, Addressed::Primary)
    }

    fn secs(seconds: f64) -> Duration {
        Duration::from_secs_f64(seconds)
    }

    fn error_number(result: Result<(), ServoError>) -> u8 {
        result.err().map_or(0, |e| e.number())
    }

    #[test]
    fn an_external_plant_moves_the_shaft_and_the_model_does_not() {
        for reverse in [0, 1] {
            let mut servo = Servo::new(Xm540W270, 2);
            servo.configure(Xm540W270.drive_mode(), reverse);
            servo.set_external_plant(true);
            written(&mut servo, &ct::TORQUE_ENABLE, 1).unwrap();
            written(&mut servo, &ct::GOAL_POSITION, 3000).unwrap();
            servo.step(secs(1.0));
            // The motion model would have reached 3000 by now; the plant has not moved.
            assert_eq!(servo.present_position(), 2048, "reverse {reverse}");
            servo.follow(2500.4, 40.0 * PULSES_PER_S_PER_VELOCITY_UNIT, -120.0);
            assert_eq!(servo.present_position(), 2500, "reverse {reverse}");
            assert_eq!(servo.present_velocity(), 40, "reverse {reverse}");
            assert_eq!(servo.present_current(), -120, "reverse {reverse}");
            assert_eq!(servo.goal_position(), 3000);
            // A failed plant read leaves the last values in place.
            servo.follow(f64::NAN, 0.0, 0.0);
            assert_eq!(servo.present_position(), 2500);
            servo.step(secs(0.5));
            assert_eq!(servo.present_position(), 2500);
        }
    }

    #[test]
    fn factory_state() {
        let servo = Servo::new(Xm430W350, 7);
        assert_eq!(servo.id(), 7);
        assert_eq!(servo.ping_data(), [0xFC, 0x03, 48]);
        assert_eq!(Servo::new(Xm540W270, 1).ping_data(), [0x60, 0x04, 48]);
        assert_eq!(servo.return_delay_ns(), 500_000);
        assert_eq!(servo.status_return_level(), 2);
        assert_eq!(servo.secondary_id(), None);
        assert_eq!(servo.present_position(), 2048);
        assert_eq!(servo.goal_position(), 2048);
        assert_eq!(servo.register_value(ct::SHUTDOWN.address), Some(52));
        assert_eq!(
            servo.register_value(ct::PRESENT_INPUT_VOLTAGE.address),
            Some(120)
        );
        assert_eq!(servo.read(0, 2), Ok(&[0xFC, 0x03][..]));
        assert_eq!(servo.read(6, 1), Ok(&[48][..]));
        // Between registers reads 0; past the table is an access error.
        assert_eq!(servo.read(14, 2), Ok(&[0, 0][..]));
        assert_eq!(
            servo.read(660, 4).map(|_| ()).err().map(|e| e.number()),
            Some(7)
        );
        assert_eq!(servo.read(64, 0).err().map(|e| e.number()), Some(5));
    }

    #[test]
    fn write_errors_match_the_servo() {
        let mut servo = Servo::new(Xm430W350, 1);
        // Read-only register: 7.
        assert_eq!(
            error_number(written(&mut servo, &ct::PRESENT_POSITION, 5)),
            7
        );
        // Splitting Goal Position: 5.
        assert_eq!(
            error_number(servo.write(116, &[0, 8], Addressed::Primary)),
            5
        );
        // Out of range: 4.
        assert_eq!(
            error_number(written(&mut servo, &ct::STATUS_RETURN_LEVEL, 3)),
            4
        );
        // Outside Min/Max Position Limit in Position Control Mode: 4, nothing written.
        assert_eq!(
            error_number(written(&mut servo, &ct::GOAL_POSITION, 4096)),
            4
        );
        assert_eq!(error_number(written(&mut servo, &ct::GOAL_POSITION, -1)), 4);
        assert_eq!(servo.goal_position(), 2048);
        // EEPROM with torque on: 7; with torque off it works.
        written(&mut servo, &ct::TORQUE_ENABLE, 1).unwrap();
        assert_eq!(
            error_number(written(&mut servo, &ct::RETURN_DELAY_TIME, 0)),
            7
        );
        written(&mut servo, &ct::TORQUE_ENABLE, 0).unwrap();
        written(&mut servo, &ct::RETURN_DELAY_TIME, 0).unwrap();
        assert_eq!(servo.return_delay_ns(), 0);
        // Extended position mode ignores the limits.
        written(&mut servo, &ct::OPERATING_MODE, 4).unwrap();
        written(&mut servo, &ct::GOAL_POSITION, 10_000).unwrap();
        assert_eq!(servo.goal_position(), 10_000);
        // Secondary ID may not touch EEPROM.
        let e = servo.write(ct::SHUTDOWN.address, &[52], Addressed::Secondary);
        assert_eq!(error_number(e), 7);
        assert_eq!(
            servo.write(ct::LED.address, &[1], Addressed::Secondary),
            Ok(())
        );
    }

    #[test]
    fn reg_write_and_action() {
        let mut servo = Servo::new(Xm540W270, 1);
        assert_eq!(servo.action().err().map(|e| e.number()), Some(2));
        servo
            .reg_write(116, &1000i32.to_le_bytes(), Addressed::Primary)
            .unwrap();
        assert_eq!(servo.register_value(69), Some(1));
        assert_eq!(servo.goal_position(), 2048, "not before Action");
        servo.action().unwrap();
        assert_eq!(servo.goal_position(), 1000);
        assert_eq!(servo.register_value(69), Some(0));
    }

    #[test]
    fn dynamics_converge_within_the_velocity_limit() {
        for model in ServoModel::ALL {
            let mut servo = Servo::new(model, 1);
            written(&mut servo, &ct::TORQUE_ENABLE, 1).unwrap();
            written(&mut servo, &ct::GOAL_POSITION, 3500).unwrap();
            let limit_units = model.velocity_limit().default.unwrap_or(0);
            let mut peak = 0;
            for _ in 0..3000 {
                servo.step(secs(0.001));
                peak = peak.max(servo.present_velocity().abs());
                assert!(servo.present_velocity().abs() <= limit_units, "{model}");
            }
            assert!(peak >= limit_units - 1, "{model}: reached {peak}");
            assert_eq!(servo.present_position(), 3500, "{model}");
            assert!(!servo.is_moving());
            assert_eq!(
                servo.register_value(123).map(|s| s & 1),
                Some(1),
                "in position"
            );
        }
    }

    #[test]
    fn profile_velocity_and_acceleration_limit_the_motion() {
        let mut servo = Servo::new(Xm430W350, 1);
        written(&mut servo, &ct::PROFILE_VELOCITY, 50).unwrap();
        written(&mut servo, &ct::PROFILE_ACCELERATION, 10).unwrap();
        written(&mut servo, &ct::TORQUE_ENABLE, 1).unwrap();
        written(&mut servo, &ct::GOAL_POSITION, 1048).unwrap();
        let mut last = 0;
        for _ in 0..200 {
            servo.step(secs(0.001));
            let v = servo.present_velocity();
            assert!(v.abs() <= 50);
            // 10 units of acceleration ≈ 2441 pulses/s² ≈ 0.16 velocity units per ms.
            assert!((v - last).abs() <= 1, "{last} -> {v}");
            last = v;
        }
        assert!(last < 0, "moving towards the lower goal");
        servo.step(secs(10.0));
        assert_eq!(servo.present_position(), 1048);
    }

    #[test]
    fn reverse_mirrors_the_direction() {
        let mut normal = Servo::new(Xm540W270, 1);
        let mut reverse = Servo::new(Xm540W270, 2);
        reverse.configure(Xm540W270.drive_mode(), 1);
        assert_eq!(reverse.present_position(), 2048);
        for servo in [&mut normal, &mut reverse] {
            written(servo, &ct::TORQUE_ENABLE, 1).unwrap();
            written(servo, &ct::GOAL_POSITION, 2548).unwrap();
            servo.step(secs(0.1));
            assert!(servo.present_velocity() > 0);
            servo.step(secs(5.0));
            assert_eq!(servo.present_position(), 2548);
        }
        let moved = |s: &Servo| s.shaft_position() - 2048.0;
        assert!((moved(&normal) - 500.0).abs() < 1.0, "{}", moved(&normal));
        assert!((moved(&reverse) + 500.0).abs() < 1.0, "{}", moved(&reverse));
    }

    #[test]
    fn torque_on_holds_and_multi_turn_resets() {
        let mut servo = Servo::new(Xm430W350, 1);
        written(&mut servo, &ct::OPERATING_MODE, 4).unwrap();
        written(&mut servo, &ct::TORQUE_ENABLE, 1).unwrap();
        written(&mut servo, &ct::GOAL_POSITION, 2048 + 3 * 4096).unwrap();
        servo.step(secs(20.0));
        assert_eq!(servo.present_position(), 2048 + 3 * 4096);
        assert_eq!(error_number(servo.clear(1)), 0);
        assert_eq!(servo.present_position(), 2048);
        assert_eq!(error_number(servo.clear(2)), 1);
        written(&mut servo, &ct::GOAL_POSITION, 2048 + 4096).unwrap();
        servo.step(secs(0.05));
        assert_eq!(error_number(servo.clear(1)), 1, "moving");
        servo.step(secs(20.0));
        assert_eq!(servo.present_position(), 2048 + 4096);
        servo.reboot();
        assert_eq!(servo.present_position(), 2048);
        assert!(!servo.torque_enabled());
        // Torque on holds the present position whatever the stale goal was.
        servo.place_at(1000);
        assert_eq!(servo.read(116, 4), Ok(&1000i32.to_le_bytes()[..]));
        written(&mut servo, &ct::TORQUE_ENABLE, 1).unwrap();
        servo.step(secs(1.0));
        assert_eq!(servo.present_position(), 1000);
    }

    #[test]
    fn overload_shuts_down_until_reboot() {
        let mut servo = Servo::new(Xm430W350, 1);
        written(&mut servo, &ct::TORQUE_ENABLE, 1).unwrap();
        servo.set_external_load(5000.0);
        servo.step(secs(0.5));
        assert!(servo.torque_enabled(), "not yet");
        assert_eq!(servo.present_current(), 1193, "saturated at Current Limit");
        servo.step(secs(0.6));
        assert!(servo.hardware_error_status().overload());
        assert!(!servo.torque_enabled());
        assert!(servo.status_error(0).alert());
        assert_eq!(error_number(written(&mut servo, &ct::TORQUE_ENABLE, 1)), 1);
        servo.set_external_load(0.0);
        servo.reboot();
        assert_eq!(servo.hardware_error_status().0, 0);
        assert!(!servo.status_error(0).alert());
        written(&mut servo, &ct::TORQUE_ENABLE, 1).unwrap();
    }

    #[test]
    fn overheating_and_shutdown_mask() {
        let mut servo = Servo::new(Xm540W270, 1);
        // Input voltage is not in the default Shutdown (52): not detected.
        servo.raise_hardware_error(hardware_error::INPUT_VOLTAGE);
        assert_eq!(servo.hardware_error_status().0, 0);
        written(&mut servo, &ct::TEMPERATURE_LIMIT, 30).unwrap();
        written(&mut servo, &ct::TORQUE_ENABLE, 1).unwrap();
        servo.set_external_load(2000.0);
        let mut seconds = 0;
        while !servo.hardware_error_status().overheating() && seconds < 600 {
            servo.step(secs(1.0));
            seconds += 1;
            // The overload would trip first at full current; hold it just below.
            servo.set_external_load(1900.0);
        }
        assert!(
            servo.hardware_error_status().overheating(),
            "after {seconds} s"
        );
        assert!(!servo.torque_enabled());
        assert!(servo.register_value(146).is_some_and(|t| t >= 30));
        // Cools towards ambient with the torque off.
        let hot = servo.temperature_c();
        servo.step(secs(60.0));
        assert!(servo.temperature_c() < hot);
    }

    #[test]
    fn factory_reset_and_backup() {
        let mut servo = Servo::new(Xm430W350, 5);
        written(&mut servo, &ct::RETURN_DELAY_TIME, 0).unwrap();
        servo.backup(BackupOperation::Store).unwrap();
        assert_eq!(servo.register_value(147), Some(1));
        written(&mut servo, &ct::RETURN_DELAY_TIME, 100).unwrap();
        servo.backup(BackupOperation::Restore).unwrap();
        assert_eq!(servo.return_delay_ns(), 0);
        servo.factory_reset(FactoryResetMode::ExceptId);
        assert_eq!((servo.id(), servo.return_delay_ns()), (5, 500_000));
        servo.factory_reset(FactoryResetMode::All);
        assert_eq!(servo.id(), 1);
        written(&mut servo, &ct::TORQUE_ENABLE, 1).unwrap();
        assert_eq!(
            servo
                .backup(BackupOperation::Store)
                .err()
                .map(|e| e.number()),
            Some(7)
        );
        assert_eq!(
            Servo::new(Xm430W350, 1).backup(BackupOperation::Restore),
            Err(ServoError::NoBackup)
        );
    }

    #[test]
    fn step_of_nothing_or_forever() {
        let mut servo = Servo::new(Xm430W350, 1);
        let before = servo.clone().memory;
        servo.step(Duration::ZERO);
        assert_eq!(servo.memory, before);
        written(&mut servo, &ct::TORQUE_ENABLE, 1).unwrap();
        written(&mut servo, &ct::GOAL_POSITION, 100).unwrap();
        servo.step(Duration::MAX);
        assert_eq!(servo.present_position(), 100);
    }
}
