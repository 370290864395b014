//! # zerobp-protocol: what goes over the wire to the PLC
//!
//! The key decision: every message has a **fixed, documented byte layout**
//! that a PLC programmer can implement in Structured Text without a
//! serialisation library, and the framing survives a noisy line. Messages
//! are serialised with postcard, but every integer field is fixed-width
//! little-endian (`postcard::fixint::le`) and every enum has fewer than 128
//! variants, so each discriminant is one byte and the layout of each message
//! is a table (see `docs/protocol.md`). A frame is
//!
//! ```text
//! 0x00 | COBS( version:u8 | message | crc32:u32 LE ) | 0x00
//! ```
//!
//! COBS removes every zero byte from the payload, so `0x00` only ever
//! delimits frames: after garbage or a torn frame the decoder is back in
//! sync at the next delimiter, and the leading delimiter of each frame cuts
//! off whatever partial junk preceded it, so a valid frame is never lost to
//! noise before it. CRC-32 (IEEE, as zlib) covers the version and the
//! message; a wrong version, a bad CRC, an undecodable message or an
//! oversized frame is counted in [`DecodeStats`] and dropped.
//!
//! The crate is pure (no IO, no clocks) so the decoder can be fuzzed and runs
//! on the PLC-side peer, the daemon and the tests alike. [`can`] carries the
//! same messages in CAN frames.

pub mod can;
pub mod cobs;
mod wire;

pub use wire::{DecodeStats, FrameDecoder, FrameError, MAX_FRAME_LEN, decode_payload, encode_frame, encode_payload};

use serde::{Deserialize, Serialize};

/// Protocol version carried in every frame; a receiver drops other versions.
pub const PROTOCOL_VERSION: u8 = 1;

/// Longest fault text on the wire, bytes (UTF-8); longer texts are cut at a
/// character boundary. Keeps the length prefix one byte.
pub const MAX_TEXT_LEN: usize = 100;

/// One message, in either direction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Message {
    /// PLC → daemon: start a cycle for `part_id`. `seq` is the PLC's; every
    /// reply to this trigger carries it.
    Trigger {
        #[serde(with = "postcard::fixint::le")]
        seq: u32,
        #[serde(with = "postcard::fixint::le")]
        part_id: u16,
    },
    /// Daemon → PLC: the outcome of the trigger `seq`, exactly one per trigger.
    Result(PickResult),
    /// Both ways, periodically: proof of life. `counter` increments per
    /// heartbeat of the sender.
    Heartbeat {
        #[serde(with = "postcard::fixint::le")]
        counter: u32,
    },
    /// Daemon → PLC: a fault outside a cycle (`seq` 0) or explaining one.
    Fault {
        #[serde(with = "postcard::fixint::le")]
        seq: u32,
        code: FaultCode,
        text: String,
    },
    /// Daemon → PLC: trigger `seq` was received and a cycle started (or was
    /// refused; the Result follows either way).
    Ack {
        #[serde(with = "postcard::fixint::le")]
        seq: u32,
    },
    /// PLC → daemon: a [`Message::Trigger`] that also carries where the
    /// robot's flange is while the camera captures (robot base frame), for
    /// a camera on the robot (eye-in-hand). Appended to version 1: a plain
    /// Trigger keeps its layout, so PLCs that never send this work as before.
    TriggerAt {
        #[serde(with = "postcard::fixint::le")]
        seq: u32,
        #[serde(with = "postcard::fixint::le")]
        part_id: u16,
        /// `base_from_flange` at capture: mm and a unit quaternion.
        flange: PoseMm,
    },
}

/// The answer to one trigger.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PickResult {
    #[serde(with = "postcard::fixint::le")]
    pub seq: u32,
    #[serde(with = "postcard::fixint::le")]
    pub part_id: u16,
    pub status: Status,
    /// The grasp in the robot base frame; present exactly when `status` is
    /// [`Status::Ok`].
    pub grasp: Option<PoseMm>,
    /// Verification score of the picked part, 0..1 (0 without a pick).
    pub score: f32,
    /// Pose candidates found in this cycle.
    #[serde(with = "postcard::fixint::le")]
    pub candidates: u16,
    /// Trigger received → reply sent, milliseconds.
    #[serde(with = "postcard::fixint::le")]
    pub cycle_ms: u32,
}

/// A pose in millimetres and a unit quaternion (w, x, y, z), the convention
/// of most robot controllers' frame types.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseMm {
    pub x_mm: f32,
    pub y_mm: f32,
    pub z_mm: f32,
    pub qw: f32,
    pub qx: f32,
    pub qy: f32,
    pub qz: f32,
}

impl PoseMm {
    /// The wire's pose from a translation in metres and a unit quaternion
    /// (w, x, y, z): millimetres, and the quaternion in one hemisphere
    /// (w ≥ 0) so that equal rotations compare equal on the PLC.
    pub fn from_metres(translation_m: [f64; 3], quaternion_wxyz: [f64; 4]) -> Self {
        let [x, y, z] = translation_m.map(|v| v * 1000.0);
        let s = if quaternion_wxyz[0] < 0.0 { -1.0 } else { 1.0 };
        let [qw, qx, qy, qz] = quaternion_wxyz.map(|v| (s * v) as f32);
        Self { x_mm: x as f32, y_mm: y as f32, z_mm: z as f32, qw, qx, qy, qz }
    }
}

/// Outcome class of a cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Status {
    /// A grasp is attached.
    Ok,
    /// The cycle ran correctly and there is nothing to pick; why.
    NoPick(NoPickReason),
    /// The cycle could not run; what failed.
    Fault(FaultCode),
}

/// Why there is nothing to pick (the system is healthy).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum NoPickReason {
    /// The bin was not found in the depth frame (moved, covered, empty view).
    BinNotFound,
    /// No part-sized regions inside the bin: it is probably empty.
    NoParts,
    /// Regions were found but no pose passed verification.
    NoPose,
    /// Poses were found but every grasp collides, is too tilted or out of reach.
    NoGrasp,
    /// The trigger's part id is not installed.
    UnknownPart,
    /// This seq was already answered: the pose is not sent twice.
    DuplicateTrigger,
}

/// What failed. Values are stable: new codes are appended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum FaultCode {
    /// Capture failed or timed out, or the frame was unusable.
    Camera,
    /// The part's model could not be loaded or the estimator failed.
    Model,
    /// A stage missed its deadline; the late result is discarded.
    Timeout,
    /// The configuration is invalid for this request.
    Config,
    /// A trigger arrived while a cycle was running.
    Busy,
    /// A bug; see the daemon's log.
    Internal,
}

impl Status {
    /// Wire code: 0 OK, 1xx NoPick, 2xx Fault (the low byte is the reason),
    /// for logs and PLC tables.
    pub fn code(self) -> u16 {
        match self {
            Status::Ok => 0,
            Status::NoPick(r) => 100 + r as u16,
            Status::Fault(f) => 200 + f as u16,
        }
    }
}

impl std::fmt::Display for Status {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Status::Ok => write!(f, "OK"),
            Status::NoPick(r) => write!(f, "NoPick({r:?})"),
            Status::Fault(c) => write!(f, "Fault({c:?})"),
        }
    }
}

/// Cuts `text` to [`MAX_TEXT_LEN`] bytes at a character boundary.
pub fn wire_text(text: &str) -> String {
    cut_text(text, MAX_TEXT_LEN)
}

/// Cuts `text` to at most `max` bytes at a character boundary.
pub fn cut_text(text: &str, max: usize) -> String {
    if text.len() <= max {
        return text.to_string();
    }
    let mut end = max;
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    text[..end].to_string()
}

impl Message {
    /// A trigger's seq, part id and (for [`Message::TriggerAt`]) flange
    /// pose; `None` for every other message.
    pub fn trigger(&self) -> Option<(u32, u16, Option<PoseMm>)> {
        match self {
            Message::Trigger { seq, part_id } => Some((*seq, *part_id, None)),
            Message::TriggerAt { seq, part_id, flange } => Some((*seq, *part_id, Some(*flange))),
            _ => None,
        }
    }

    /// The trigger sequence number this message answers or carries, if any.
    pub fn seq(&self) -> Option<u32> {
        match self {
            Message::Trigger { seq, .. }
            | Message::TriggerAt { seq, .. }
            | Message::Fault { seq, .. }
            | Message::Ack { seq } => Some(*seq),
            Message::Result(r) => Some(r.seq),
            Message::Heartbeat { .. } => None,
        }
    }
}
