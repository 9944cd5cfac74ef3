//! Single-servo instructions: ping, read, write, reg write / action, reboot, factory reset,
//! and the hardware error register.

use std::time::Duration;

use super::{
    Ack, ArgumentError, BadReplyReason, Driver, DriverError, Flow, PingInfo, StatusReturnLevel,
};
use crate::control_table::HARDWARE_ERROR_STATUS;
use crate::protocol::{
    BROADCAST_ID, Command, FactoryResetMode, HardwareErrorStatus, MAX_ID, Status,
};
use crate::transport::Transport;

impl<T: Transport> Driver<T> {
    /// Pings servo `id` (0..=252); every servo answers Ping whatever its Status Return Level.
    pub fn ping(&mut self, id: u8) -> Result<PingInfo, DriverError> {
        check_servo_id(id)?;
        let len = Command::Ping.encode(id, &mut self.tx[..])?;
        self.transact(id, len, 3, self.config.retries, |status| {
            let (model_number, firmware) = status.ping_reply().ok_or(DriverError::BadReply {
                id,
                reason: BadReplyReason::Length {
                    expected: 3,
                    got: status.data.len(),
                },
            })?;
            Ok(PingInfo {
                model_number,
                firmware,
                alert: status.error.alert(),
            })
        })
    }

    /// Pings every servo at once and collects the answers that arrive within `max_wait`,
    /// in arrival order (ID order on a healthy bus). It always waits all of `max_wait`,
    /// since the number of servos is unknown; servos answer in ID order, so `max_wait` must
    /// reach the highest ID expected (the SDK allows 3 ms per ID plus wire time, ≈ 0.8 s for
    /// all 253). Damaged replies are counted in [`stats`](Driver::stats) and left out.
    pub fn broadcast_ping(
        &mut self,
        max_wait: Duration,
    ) -> Result<Vec<(u8, PingInfo)>, DriverError> {
        let len = Command::Ping.encode(BROADCAST_ID, &mut self.tx[..])?;
        let deadline = self.send(len, max_wait)?;
        let mut found = Vec::new();
        self.receive(deadline, |event| {
            let Ok(packet) = event else {
                return Flow::Continue;
            };
            let Ok(status) = packet.status() else {
                return Flow::Ignored;
            };
            match (status.error.kind(), status.ping_reply()) {
                (None, Some((model_number, firmware))) => {
                    let alert = status.error.alert();
                    found.push((
                        status.id,
                        PingInfo {
                            model_number,
                            firmware,
                            alert,
                        },
                    ));
                    Flow::Continue
                }
                _ => Flow::Ignored,
            }
        })?;
        // Waiting out the window is the normal end of a broadcast ping, not a timeout; but a
        // servo beyond the window may still answer, so drain before the next request.
        self.line_dirty = true;
        Ok(found)
    }

    /// Reads `out.len()` bytes from `address` of servo `id` into `out`. On `Err`, `out`
    /// holds nothing meaningful.
    pub fn read(&mut self, id: u8, address: u16, out: &mut [u8]) -> Result<Ack, DriverError> {
        check_servo_id(id)?;
        self.check_reads_answered()?;
        let length = u16::try_from(out.len())
            .ok()
            .filter(|&n| n > 0)
            .ok_or(ArgumentError::ZeroLength)?;
        let len = Command::Read { address, length }.encode(id, &mut self.tx[..])?;
        self.transact(id, len, out.len(), self.config.retries, |status| {
            if status.data.len() != out.len() {
                return Err(wrong_length(id, out.len(), &status));
            }
            out.copy_from_slice(status.data);
            Ok(Ack {
                alert: status.error.alert(),
            })
        })
    }

    /// Reads a 1-byte register.
    pub fn read_u8(&mut self, id: u8, address: u16) -> Result<u8, DriverError> {
        let mut b = [0; 1];
        self.read(id, address, &mut b)?;
        Ok(b[0])
    }

    /// Reads a 2-byte register (little-endian on the wire).
    pub fn read_u16(&mut self, id: u8, address: u16) -> Result<u16, DriverError> {
        let mut b = [0; 2];
        self.read(id, address, &mut b)?;
        Ok(u16::from_le_bytes(b))
    }

    /// Reads a 4-byte register (little-endian on the wire).
    pub fn read_u32(&mut self, id: u8, address: u16) -> Result<u32, DriverError> {
        let mut b = [0; 4];
        self.read(id, address, &mut b)?;
        Ok(u32::from_le_bytes(b))
    }

    /// Reads Hardware Error Status (address 70): why a servo raised its alert bit.
    pub fn hardware_error_status(&mut self, id: u8) -> Result<HardwareErrorStatus, DriverError> {
        self.read_u8(id, HARDWARE_ERROR_STATUS.address)
            .map(HardwareErrorStatus)
    }

    /// `Err(HardwareAlert)` when servo `id` has a hardware error set, `Ok` when it has none.
    pub fn check_hardware_error(&mut self, id: u8) -> Result<(), DriverError> {
        match self.hardware_error_status(id)? {
            HardwareErrorStatus(0) => Ok(()),
            status => Err(DriverError::HardwareAlert { id, status }),
        }
    }

    /// Writes `data` at `address` of servo `id` (or every servo, with [`BROADCAST_ID`]).
    /// Returns the servo's acknowledgement, or `None` when none is sent (a broadcast, or a
    /// Status Return Level below 2): then the write went out unconfirmed. Repeated on a lost
    /// status, since writing the same value twice is harmless.
    pub fn write(&mut self, id: u8, address: u16, data: &[u8]) -> Result<Option<Ack>, DriverError> {
        check_target_id(id)?;
        if data.is_empty() {
            return Err(ArgumentError::ZeroLength.into());
        }
        let len = Command::Write { address, data }.encode(id, &mut self.tx[..])?;
        self.command(id, len, self.config.retries)
    }

    /// Registers a write to be carried out by [`action`](Driver::action).
    pub fn reg_write(
        &mut self,
        id: u8,
        address: u16,
        data: &[u8],
    ) -> Result<Option<Ack>, DriverError> {
        check_target_id(id)?;
        if data.is_empty() {
            return Err(ArgumentError::ZeroLength.into());
        }
        let len = Command::RegWrite { address, data }.encode(id, &mut self.tx[..])?;
        self.command(id, len, self.config.retries)
    }

    /// Carries out registered writes (usually broadcast, so every servo moves at once).
    /// Never repeated: a second Action finds nothing registered.
    pub fn action(&mut self, id: u8) -> Result<Option<Ack>, DriverError> {
        check_target_id(id)?;
        let len = Command::Action.encode(id, &mut self.tx[..])?;
        self.command(id, len, 0)
    }

    /// Reboots servo `id` (clears a hardware alert; torque comes back off). It answers
    /// before rebooting and ignores the bus for a while after. Never repeated.
    pub fn reboot(&mut self, id: u8) -> Result<Option<Ack>, DriverError> {
        check_target_id(id)?;
        let len = Command::Reboot.encode(id, &mut self.tx[..])?;
        self.command(id, len, 0)
    }

    /// Resets servo `id`'s control table. `FactoryResetMode::All` also resets its ID to 1
    /// and its baud rate to 57600, taking it off this bus. Refused for broadcast: resetting
    /// a whole arm at once is never intended. Never repeated.
    pub fn factory_reset(
        &mut self,
        id: u8,
        mode: FactoryResetMode,
    ) -> Result<Option<Ack>, DriverError> {
        check_servo_id(id)?;
        let len = Command::FactoryReset(mode).encode(id, &mut self.tx[..])?;
        self.command(id, len, 0)
    }

    /// Sends the instruction in `tx[..len]`, waiting for its empty status packet when the
    /// servo sends one.
    fn command(&mut self, id: u8, len: usize, retries: u8) -> Result<Option<Ack>, DriverError> {
        if id == BROADCAST_ID || self.config.status_return_level != StatusReturnLevel::All {
            return self.send_only(len).map(|()| None);
        }
        self.transact(id, len, 0, retries, |status| {
            if !status.data.is_empty() {
                return Err(wrong_length(id, 0, &status));
            }
            Ok(Ack {
                alert: status.error.alert(),
            })
        })
        .map(Some)
    }

    pub(super) fn check_reads_answered(&self) -> Result<(), DriverError> {
        if self.config.status_return_level == StatusReturnLevel::PingOnly {
            return Err(ArgumentError::ReadsUnanswered.into());
        }
        Ok(())
    }
}

fn wrong_length(id: u8, expected: usize, status: &Status<'_>) -> DriverError {
    DriverError::BadReply {
        id,
        reason: BadReplyReason::Length {
            expected,
            got: status.data.len(),
        },
    }
}

/// A single servo that answers: 0..=252.
fn check_servo_id(id: u8) -> Result<(), DriverError> {
    if id > MAX_ID {
        return Err(ArgumentError::InvalidId(id).into());
    }
    Ok(())
}

/// A servo or the broadcast ID.
fn check_target_id(id: u8) -> Result<(), DriverError> {
    if id > MAX_ID && id != BROADCAST_ID {
        return Err(ArgumentError::InvalidId(id).into());
    }
    Ok(())
}
