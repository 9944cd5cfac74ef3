//! What can go wrong in a transaction, typed. A servo-specific error always names the servo,
//! so a group read can hand each servo its own `Err` and nothing else.

use crate::protocol::{
    EncodeError, FastReplyError, HardwareErrorStatus, ParseError, StatusErrorKind,
};
use crate::transport::TransportError;

/// Why a driver operation (or one servo's part of a group operation) failed.
#[derive(Debug, thiserror::Error)]
pub enum DriverError {
    /// No usable reply from the servo before the transaction's deadline.
    #[error("servo {id}: no reply before the deadline")]
    Timeout {
        /// The servo asked.
        id: u8,
    },
    /// Bytes arrived where the servo's reply was expected but did not make a packet (bad
    /// CRC, truncated at the deadline, bad LEN). `id` is the servo whose reply was expected:
    /// a corrupted packet's own ID byte cannot be trusted.
    #[error("servo {id}: unreadable reply")]
    Parse {
        /// The servo whose reply was expected.
        id: u8,
        /// What was wrong with the bytes.
        #[source]
        error: ParseError,
    },
    /// The servo answered with an error number in its status packet.
    #[error("servo {id} reported {}{}", status_error_name(.error), alert_suffix(*.alert))]
    Status {
        /// The servo.
        id: u8,
        /// The error number.
        error: StatusErrorKind,
        /// The servo's hardware alert bit was set too.
        alert: bool,
    },
    /// Hardware Error Status (address 70) is non-zero: the servo is in its alert state (and
    /// has usually dropped torque).
    #[error("servo {id} hardware error: {status}")]
    HardwareAlert {
        /// The servo.
        id: u8,
        /// Its Hardware Error Status bits.
        status: HardwareErrorStatus,
    },
    /// Only a different servo answered (an ID conflict or a misrouted reply); its packet was
    /// ignored.
    #[error("expected a reply from servo {expected_id}, only servo {got_id} answered")]
    UnexpectedReply {
        /// The servo asked.
        expected_id: u8,
        /// The servo that answered.
        got_id: u8,
    },
    /// The servo's reply was a valid packet with the wrong shape.
    #[error("servo {id}: bad reply: {reason}")]
    BadReply {
        /// The servo.
        id: u8,
        /// What was wrong with it.
        reason: BadReplyReason,
    },
    /// This servo was not read because the group transaction failed as a whole; the
    /// operation's own return value says why.
    #[error("servo {id}: not read (the group transaction failed)")]
    Aborted {
        /// The servo not read.
        id: u8,
    },
    /// The link failed.
    #[error("the transport failed")]
    Transport(#[from] TransportError),
    /// The request cannot be sent as asked; nothing went on the wire.
    #[error("invalid argument: {reason}")]
    InvalidArgument {
        /// What is wrong with the request.
        reason: ArgumentError,
    },
}

impl DriverError {
    /// The servo this error is about, when it is about one.
    pub fn id(&self) -> Option<u8> {
        match *self {
            Self::Timeout { id }
            | Self::Parse { id, .. }
            | Self::Status { id, .. }
            | Self::HardwareAlert { id, .. }
            | Self::BadReply { id, .. }
            | Self::Aborted { id } => Some(id),
            Self::UnexpectedReply { expected_id, .. } => Some(expected_id),
            Self::Transport(_) | Self::InvalidArgument { .. } => None,
        }
    }

    /// A short stable name of the variant, for counting errors by kind in telemetry.
    pub fn kind_name(&self) -> &'static str {
        match self {
            Self::Timeout { .. } => "timeout",
            Self::Parse { .. } => "unreadable reply",
            Self::Status { .. } => "status error",
            Self::HardwareAlert { .. } => "hardware alert",
            Self::UnexpectedReply { .. } => "unexpected reply",
            Self::BadReply { .. } => "bad reply",
            Self::Aborted { .. } => "aborted",
            Self::Transport(_) => "transport",
            Self::InvalidArgument { .. } => "invalid argument",
        }
    }

    /// Whether repeating the same request can help: the reply was lost or damaged on the
    /// wire, or the servo saw our request damaged (its CRC error). A servo that refused the
    /// request, or a reply of the wrong shape, would just fail again.
    pub fn is_retryable(&self) -> bool {
        match self {
            Self::Timeout { .. } | Self::Parse { .. } | Self::UnexpectedReply { .. } => true,
            Self::Status { error, .. } => *error == StatusErrorKind::Crc,
            Self::BadReply { reason, .. } => !matches!(reason, BadReplyReason::Length { .. }),
            Self::HardwareAlert { .. }
            | Self::Aborted { .. }
            | Self::Transport(_)
            | Self::InvalidArgument { .. } => false,
        }
    }
}

impl From<ArgumentError> for DriverError {
    fn from(reason: ArgumentError) -> Self {
        Self::InvalidArgument { reason }
    }
}

/// How a valid packet failed to be the reply that was asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum BadReplyReason {
    /// The status packet carried a different number of data bytes than requested.
    #[error("{got} data bytes, expected {expected}")]
    Length {
        /// Data bytes requested.
        expected: usize,
        /// Data bytes received.
        got: usize,
    },
    /// The Fast Sync/Bulk Read reply could not be split into blocks.
    #[error("fast reply: {0}")]
    FastReply(FastReplyError),
    /// The fast reply's blocks are not the servos asked for, in the order asked.
    #[error("fast reply block {position} is for {got_id:?}, expected {expected_id:?}")]
    FastBlockOrder {
        /// Index of the block in the reply.
        position: usize,
        /// The servo asked for at that position (`None`: more blocks than servos asked).
        expected_id: Option<u8>,
        /// The servo the block is for (`None`: fewer blocks than servos asked).
        got_id: Option<u8>,
    },
}

/// Why a request was refused before anything was sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ArgumentError {
    /// The packet cannot be built (e.g. it exceeds the largest packet).
    #[error("cannot encode the request: {0}")]
    Encode(EncodeError),
    /// An ID outside 0..=252 (or the broadcast ID where one servo must answer).
    #[error("{0} is not a servo ID (0..=252) here")]
    InvalidId(u8),
    /// A group request lists a servo twice.
    #[error("servo {0} is listed twice")]
    DuplicateId(u8),
    /// A group request lists no servo.
    #[error("no servos listed")]
    Empty,
    /// The output slice's length is not the number of servos listed.
    #[error("{requested} servos listed but {slots} output slots given")]
    OutputLength {
        /// Servos listed.
        requested: usize,
        /// Output slots given.
        slots: usize,
    },
    /// The data buffer is shorter than the entries need.
    #[error("the data buffer has {got} bytes, the entries need {needed}")]
    DataLength {
        /// Bytes the entries need.
        needed: usize,
        /// Bytes given.
        got: usize,
    },
    /// A read or write of zero bytes.
    #[error("a read or write needs at least one byte")]
    ZeroLength,
    /// The expected reply exceeds the driver's receive buffer.
    #[error("the reply ({bytes} bytes) would not fit the {capacity}-byte receive buffer")]
    ReplyTooLong {
        /// Bytes of the expected reply.
        bytes: usize,
        /// Bytes the receive buffer holds.
        capacity: usize,
    },
    /// A read, while the configuration says the servos only answer Ping (Status Return
    /// Level 0).
    #[error("servos at Status Return Level 0 (ping only) do not answer reads")]
    ReadsUnanswered,
    /// The transport's baud rate is 0, so no timeout can be computed.
    #[error("the transport reports baud rate 0")]
    ZeroBaud,
}

impl From<EncodeError> for ArgumentError {
    fn from(e: EncodeError) -> Self {
        match e {
            EncodeError::InvalidId(id) => Self::InvalidId(id),
            other => Self::Encode(other),
        }
    }
}

impl From<EncodeError> for DriverError {
    fn from(e: EncodeError) -> Self {
        ArgumentError::from(e).into()
    }
}

/// The e-manual's name for a status error number.
fn status_error_name(kind: &StatusErrorKind) -> StatusErrorName {
    StatusErrorName(*kind)
}

struct StatusErrorName(StatusErrorKind);

impl core::fmt::Display for StatusErrorName {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let name = match self.0 {
            StatusErrorKind::ResultFail => "result fail (1)",
            StatusErrorKind::Instruction => "instruction error (2)",
            StatusErrorKind::Crc => "CRC error (3): it received our request damaged",
            StatusErrorKind::DataRange => "data range error (4)",
            StatusErrorKind::DataLength => "data length error (5)",
            StatusErrorKind::DataLimit => "data limit error (6)",
            StatusErrorKind::Access => "access error (7)",
            StatusErrorKind::Unknown(n) => return write!(f, "unknown error number {n}"),
        };
        f.write_str(name)
    }
}

fn alert_suffix(alert: bool) -> &'static str {
    if alert {
        ", hardware alert raised (read address 70)"
    } else {
        ""
    }
}
