//! The same messages over CAN: classic 8-byte frames, or one CAN FD frame.
//!
//! Classic CAN has 8 data bytes, so the short messages a PLC sends and
//! checks most (trigger, heartbeat, ack) are single frames with a fixed
//! layout, and the long ones (result, fault) are split into numbered
//! segments of the serial payload — `version | message | crc32` — so the
//! CRC-32 still covers every byte and a lost or foreign segment cannot
//! assemble into a wrong pose. 11-bit identifiers are `base_id + offset`:
//!
//! | offset | direction | frame |
//! |---|---|---|
//! | 0 | PLC → daemon | Trigger: `seq u32 · part_id u16 · version u8 · 0` |
//! | 1 | PLC → daemon | Heartbeat: `counter u32 · version u8` |
//! | 2 | daemon → PLC | Heartbeat: `counter u32 · version u8` |
//! | 3 | daemon → PLC | Ack: `seq u32 · version u8` |
//! | 4 | daemon → PLC | Result segment: `tag u8 · index u8 · count u8 · 5 payload bytes` |
//! | 5 | daemon → PLC | Fault segment: as Result |
//! | 6 | PLC → daemon | TriggerAt segment: as Result |
//! | 8 | both | CAN FD: `length u8 · payload` (any message), padded to a valid FD size |
//!
//! `tag` is the low byte of the trigger's seq: segments of another transfer
//! reset the reassembly. The bitrate is the interface's (set by the OS).

use thiserror::Error;

use crate::wire::{FrameError, decode_payload, encode_payload};
use crate::{MAX_TEXT_LEN, Message, PROTOCOL_VERSION, cut_text};

/// Default base identifier.
pub const DEFAULT_BASE_ID: u16 = 0x300;
/// Payload bytes per classic segment.
const SEGMENT_DATA: usize = 5;
/// Longest fault text in a CAN FD frame, bytes.
const FD_TEXT_LEN: usize = 40;

/// One CAN frame: an 11-bit identifier and 0..=8 (classic) or 0..=64 (FD) bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CanFrame {
    pub id: u16,
    pub data: Vec<u8>,
    pub fd: bool,
}

/// Why a CAN frame (or a transfer) was dropped.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum CanError {
    #[error("identifier {id:#x} is not one of ours (base {base:#x})")]
    ForeignId { id: u16, base: u16 },
    #[error("frame {id:#x} has {len} bytes, needs {needed}")]
    Length { id: u16, len: usize, needed: usize },
    #[error("protocol version {found}, this end speaks {PROTOCOL_VERSION}")]
    Version { found: u8 },
    #[error("segment {index} of {count} out of order (expected {expected})")]
    Segment { index: u8, count: u8, expected: u8 },
    #[error(transparent)]
    Payload(#[from] FrameError),
    #[error("a {kind} frame is not valid in this direction")]
    Direction { kind: &'static str },
    #[error("{kind} segments assembled into another message: {found}")]
    Mismatch { kind: &'static str, found: String },
}

/// Which end of the link this codec serves: it encodes what this end sends
/// and accepts only what the other end sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum End {
    Daemon,
    Plc,
}

/// Encoder and reassembling decoder for one end.
#[derive(Debug)]
pub struct CanCodec {
    base: u16,
    fd: bool,
    end: End,
    partial: Option<Partial>,
}

#[derive(Debug)]
struct Partial {
    id: u16,
    tag: u8,
    count: u8,
    next: u8,
    bytes: Vec<u8>,
}

const FD_SIZES: [usize; 15] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48];

fn fd_len(n: usize) -> usize {
    FD_SIZES.iter().copied().find(|&s| s >= n).unwrap_or(64)
}

impl CanCodec {
    /// `base` must leave room for the offsets (≤ 0x7F7).
    pub fn new(base: u16, fd: bool, end: End) -> Self {
        Self { base, fd, end, partial: None }
    }

    pub fn base_id(&self) -> u16 {
        self.base
    }

    /// The frames of `msg`. FD fault texts are cut to fit one frame.
    pub fn encode(&self, msg: &Message) -> Vec<CanFrame> {
        let b = self.base;
        let single = |off: u16, data: Vec<u8>| vec![CanFrame { id: b + off, data, fd: false }];
        if self.fd {
            let msg = match msg {
                Message::Fault { seq, code, text } => {
                    Message::Fault { seq: *seq, code: *code, text: cut_text(text, FD_TEXT_LEN) }
                }
                m => m.clone(),
            };
            let payload = encode_payload(&msg);
            let mut data = vec![payload.len() as u8];
            data.extend(payload);
            data.resize(fd_len(data.len()), 0);
            return vec![CanFrame { id: b + 8, data, fd: true }];
        }
        match msg {
            Message::Trigger { seq, part_id } => {
                let mut d = seq.to_le_bytes().to_vec();
                d.extend(part_id.to_le_bytes());
                d.extend([PROTOCOL_VERSION, 0]);
                single(0, d)
            }
            Message::Heartbeat { counter } => {
                let mut d = counter.to_le_bytes().to_vec();
                d.push(PROTOCOL_VERSION);
                single(if self.end == End::Plc { 1 } else { 2 }, d)
            }
            Message::Ack { seq } => {
                let mut d = seq.to_le_bytes().to_vec();
                d.push(PROTOCOL_VERSION);
                single(3, d)
            }
            Message::Result(r) => self.segments(4, r.seq as u8, &encode_payload(msg)),
            Message::TriggerAt { seq, .. } => self.segments(6, *seq as u8, &encode_payload(msg)),
            Message::Fault { seq, code, text } => {
                let msg = Message::Fault { seq: *seq, code: *code, text: cut_text(text, MAX_TEXT_LEN) };
                self.segments(5, *seq as u8, &encode_payload(&msg))
            }
        }
    }

    fn segments(&self, off: u16, tag: u8, payload: &[u8]) -> Vec<CanFrame> {
        let count = payload.len().div_ceil(SEGMENT_DATA) as u8;
        payload
            .chunks(SEGMENT_DATA)
            .enumerate()
            .map(|(i, c)| {
                let mut d = vec![tag, i as u8, count];
                d.extend(c);
                CanFrame { id: self.base + off, data: d, fd: false }
            })
            .collect()
    }

    /// Takes one received frame: `Ok(Some)` for a complete message,
    /// `Ok(None)` for a segment that needs more, `Err` for a dropped frame.
    pub fn push(&mut self, f: &CanFrame) -> Result<Option<Message>, CanError> {
        let off = f.id.checked_sub(self.base).filter(|o| *o <= 8 && *o != 7);
        let Some(off) = off else { return Err(CanError::ForeignId { id: f.id, base: self.base }) };
        let need = |n: usize| {
            if f.data.len() < n { Err(CanError::Length { id: f.id, len: f.data.len(), needed: n }) } else { Ok(()) }
        };
        let version = |v: u8| if v == PROTOCOL_VERSION { Ok(()) } else { Err(CanError::Version { found: v }) };
        let u32_at = |i: usize| u32::from_le_bytes([f.data[i], f.data[i + 1], f.data[i + 2], f.data[i + 3]]);
        let from_plc = matches!(off, 0 | 1 | 6);
        if off != 8 && from_plc != (self.end == End::Daemon) {
            return Err(CanError::Direction {
                kind: ["trigger", "heartbeat", "heartbeat", "ack", "result", "fault", "trigger-at"][off as usize],
            });
        }
        match off {
            0 => {
                need(7)?;
                version(f.data[6])?;
                Ok(Some(Message::Trigger { seq: u32_at(0), part_id: u16::from_le_bytes([f.data[4], f.data[5]]) }))
            }
            1 | 2 => {
                need(5)?;
                version(f.data[4])?;
                Ok(Some(Message::Heartbeat { counter: u32_at(0) }))
            }
            3 => {
                need(5)?;
                version(f.data[4])?;
                Ok(Some(Message::Ack { seq: u32_at(0) }))
            }
            4..=6 => self.push_segment(f),
            _ => {
                need(1)?;
                let n = f.data[0] as usize;
                need(1 + n)?;
                self.accept(decode_payload(&f.data[1..1 + n])?)
            }
        }
    }

    /// A decoded payload is delivered only if the other end sends it (the
    /// payload carries any message, in either direction) and, on FD, its
    /// fault text fits what an FD sender sends.
    fn accept(&self, m: Message) -> Result<Option<Message>, CanError> {
        let (kind, from_plc) = match &m {
            Message::Trigger { .. } => ("trigger", true),
            Message::TriggerAt { .. } => ("trigger-at", true),
            Message::Heartbeat { .. } => return Ok(Some(m)),
            Message::Result(_) => ("result", false),
            Message::Fault { .. } => ("fault", false),
            Message::Ack { .. } => ("ack", false),
        };
        if from_plc != (self.end == End::Daemon) {
            return Err(CanError::Direction { kind });
        }
        if let Message::Fault { text, .. } = &m
            && self.fd
            && text.len() > FD_TEXT_LEN
        {
            let detail = format!("fault text of {} bytes, CAN FD carries at most {FD_TEXT_LEN}", text.len());
            return Err(CanError::Payload(FrameError::Message(detail)));
        }
        Ok(Some(m))
    }

    fn push_segment(&mut self, f: &CanFrame) -> Result<Option<Message>, CanError> {
        if f.data.len() < 4 {
            return Err(CanError::Length { id: f.id, len: f.data.len(), needed: 4 });
        }
        let (tag, index, count) = (f.data[0], f.data[1], f.data[2]);
        if index == 0 {
            self.partial = Some(Partial { id: f.id, tag, count, next: 0, bytes: Vec::new() });
        }
        let Some(p) = self.partial.as_mut().filter(|p| p.id == f.id && p.tag == tag && p.count == count) else {
            self.partial = None;
            return Err(CanError::Segment { index, count, expected: 0 });
        };
        if index != p.next || count == 0 {
            let expected = p.next;
            self.partial = None;
            return Err(CanError::Segment { index, count, expected });
        }
        p.bytes.extend(&f.data[3..]);
        p.next += 1;
        if p.next < p.count {
            return Ok(None);
        }
        let bytes = std::mem::take(&mut p.bytes);
        self.partial = None;
        let m = self.accept(decode_payload(&bytes)?)?;
        // Each segment identifier carries one kind of message.
        let (kind, expected) = match (&m, f.id - self.base) {
            (Some(Message::Result(_)), 4) | (Some(Message::Fault { .. }), 5) | (Some(Message::TriggerAt { .. }), 6) => {
                return Ok(m);
            }
            (_, 4) => ("result", m),
            (_, 5) => ("fault", m),
            (_, _) => ("trigger-at", m),
        };
        Err(CanError::Mismatch { kind, found: format!("{expected:?}") })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{FaultCode, PickResult, PoseMm, Status};
    use proptest::prelude::*;

    fn result(seq: u32) -> Message {
        Message::Result(PickResult {
            seq,
            part_id: 2,
            status: Status::Ok,
            grasp: Some(PoseMm { x_mm: 1.0, y_mm: 2.0, z_mm: 3.0, qw: 0.5, qx: 0.5, qy: 0.5, qz: 0.5 }),
            score: 0.7,
            candidates: 3,
            cycle_ms: 800,
        })
    }

    fn trigger_at(seq: u32) -> Message {
        let flange = PoseMm { x_mm: 350.0, y_mm: -12.5, z_mm: 640.0, qw: 0.0, qx: 1.0, qy: 0.0, qz: 0.0 };
        Message::TriggerAt { seq, part_id: 4, flange }
    }

    fn exchange(fd: bool) {
        let plc = CanCodec::new(DEFAULT_BASE_ID, fd, End::Plc);
        let daemon_tx = CanCodec::new(DEFAULT_BASE_ID, fd, End::Daemon);
        let mut daemon_rx = CanCodec::new(DEFAULT_BASE_ID, fd, End::Daemon);
        let mut plc_rx = CanCodec::new(DEFAULT_BASE_ID, fd, End::Plc);
        for m in [Message::Trigger { seq: 77, part_id: 4 }, Message::Heartbeat { counter: 5 }] {
            let frames = plc.encode(&m);
            assert_eq!(frames.len(), 1);
            assert!(frames.iter().all(|f| f.data.len() <= if fd { 64 } else { 8 }));
            assert_eq!(daemon_rx.push(&frames[0]), Ok(Some(m)));
        }
        // The eye-in-hand trigger: 40 payload bytes, 8 segments on classic CAN.
        let at = trigger_at(78);
        let frames = plc.encode(&at);
        assert_eq!(frames.len(), if fd { 1 } else { 8 });
        assert!(frames.iter().all(|f| f.data.len() <= if fd { 64 } else { 8 } && f.fd == fd));
        assert!(fd || frames.iter().all(|f| f.id == DEFAULT_BASE_ID + 6));
        let got: Vec<_> = frames.iter().map(|f| daemon_rx.push(f)).collect();
        assert_eq!(got.last(), Some(&Ok(Some(at))), "fd {fd}");
        for m in [
            result(77),
            Message::Ack { seq: 77 },
            Message::Heartbeat { counter: 9 },
            Message::Fault { seq: 77, code: FaultCode::Camera, text: "exec camera timed out after 2000 ms".into() },
        ] {
            let frames = daemon_tx.encode(&m);
            assert!(frames.iter().all(|f| f.data.len() <= if fd { 64 } else { 8 } && f.fd == fd));
            let got: Vec<_> = frames.iter().map(|f| plc_rx.push(f)).collect();
            assert_eq!(got.last(), Some(&Ok(Some(m))), "fd {fd}");
            assert!(got[..got.len() - 1].iter().all(|g| g == &Ok(None)));
        }
    }

    #[test]
    fn classic_round_trip() {
        exchange(false);
    }

    #[test]
    fn fd_round_trip() {
        exchange(true);
    }

    #[test]
    fn documented_trigger_layout() {
        let f =
            &CanCodec::new(0x300, false, End::Plc).encode(&Message::Trigger { seq: 0x0A0B0C0D, part_id: 0x0102 })[0];
        assert_eq!(f.id, 0x300);
        assert_eq!(f.data, vec![0x0D, 0x0C, 0x0B, 0x0A, 0x02, 0x01, PROTOCOL_VERSION, 0]);
    }

    #[test]
    fn a_lost_segment_never_assembles_and_the_next_transfer_does() {
        let tx = CanCodec::new(0x300, false, End::Daemon);
        let mut rx = CanCodec::new(0x300, false, End::Plc);
        let mut frames = tx.encode(&result(1));
        frames.remove(3);
        let got: Vec<_> = frames.iter().map(|f| rx.push(f)).collect();
        assert!(got.iter().all(|g| g.is_err() || g == &Ok(None)), "{got:?}");
        let next = tx.encode(&result(2));
        let last = next.iter().map(|f| rx.push(f)).last();
        assert_eq!(last, Some(Ok(Some(result(2)))));
    }

    #[test]
    fn segments_of_one_kind_never_deliver_another() {
        // A Result payload sent as TriggerAt segments (a confused PLC
        // stack) is refused, and so is a Trigger payload there.
        let daemon = CanCodec::new(0x300, false, End::Daemon);
        let plc = CanCodec::new(0x300, false, End::Plc);
        let mut rx = CanCodec::new(0x300, false, End::Daemon);
        let as_trigger_at = |frames: Vec<CanFrame>| -> Vec<CanFrame> {
            frames.into_iter().map(|f| CanFrame { id: 0x306, ..f }).collect()
        };
        let fake = as_trigger_at(daemon.encode(&result(1)));
        let last = fake.iter().map(|f| rx.push(f)).last();
        assert_eq!(last, Some(Err(CanError::Direction { kind: "result" })));
        let payload = encode_payload(&Message::Trigger { seq: 2, part_id: 1 });
        let last = plc.segments(6, 2, &payload).iter().map(|f| rx.push(f)).last();
        assert!(matches!(last, Some(Err(CanError::Mismatch { kind: "trigger-at", .. }))), "{last:?}");
        // The daemon never accepts TriggerAt segments at its own end's offsets.
        let mut plc_rx = CanCodec::new(0x300, false, End::Plc);
        let f = &plc.encode(&trigger_at(3))[0];
        assert_eq!(plc_rx.push(f), Err(CanError::Direction { kind: "trigger-at" }));
    }

    #[test]
    fn foreign_and_wrong_direction_frames_are_named() {
        let mut rx = CanCodec::new(0x300, false, End::Daemon);
        assert!(matches!(rx.push(&CanFrame { id: 0x123, data: vec![], fd: false }), Err(CanError::ForeignId { .. })));
        let ack = CanCodec::new(0x300, false, End::Daemon).encode(&Message::Ack { seq: 1 });
        assert_eq!(rx.push(&ack[0]), Err(CanError::Direction { kind: "ack" }));
    }

    /// fuzz/can_decoder: a Trigger payload sent as Result segments
    /// assembled at the PLC end (which only receives daemon messages), and
    /// the daemon's re-encoding of it (offset 0) was refused there.
    #[test]
    fn fuzz_can_trigger_in_result_segments_is_refused() {
        // payload: version 1 · Trigger · seq 1 · part 7 · CRC-32, in 3 segments (tag 0)
        let frames = [
            vec![0x00, 0x00, 0x03, 0x01, 0x00, 0x01, 0x00, 0x00],
            vec![0x00, 0x01, 0x03, 0x00, 0x07, 0x00, 0x95, 0x9A],
            vec![0x00, 0x02, 0x03, 0x95, 0x2D],
        ];
        let mut rx = CanCodec::new(0x300, false, End::Plc);
        let got: Vec<_> = frames.iter().map(|d| rx.push(&CanFrame { id: 0x304, data: d.clone(), fd: false })).collect();
        assert_eq!(got, vec![Ok(None), Ok(None), Err(CanError::Direction { kind: "trigger" })]);
        // FD: an Ack (daemon → PLC) in one frame is refused by the daemon.
        let mut ack = vec![10, 0x01, 0x04, 0x09, 0x00, 0x00, 0x00, 0x4C, 0x9B, 0x16, 0xF2];
        ack.resize(12, 0);
        let f = CanFrame { id: 0x308, data: ack, fd: true };
        assert_eq!(CanCodec::new(0x300, true, End::Daemon).push(&f), Err(CanError::Direction { kind: "ack" }));
        assert_eq!(CanCodec::new(0x300, true, End::Plc).push(&f), Ok(Some(Message::Ack { seq: 9 })));
    }

    /// fuzz/can_decoder: an FD frame with a 45-byte fault text assembled,
    /// but an FD sender cuts texts to 40 bytes, so its re-encoding differed.
    #[test]
    fn fuzz_can_fd_fault_text_over_40_is_refused() {
        // length 57 · version 1 · Fault · seq 5 · Camera · text_len 45 · "y" × 45 · CRC-32
        let mut data = vec![0x39, 0x01, 0x03, 0x05, 0x00, 0x00, 0x00, 0x00, 0x2D];
        data.extend([b'y'; 45]);
        data.extend([0x4C, 0x0D, 0xAD, 0x9A]);
        data.resize(64, 0);
        let mut rx = CanCodec::new(0x300, true, End::Plc);
        let got = rx.push(&CanFrame { id: 0x308, data, fd: true });
        assert!(matches!(got, Err(CanError::Payload(FrameError::Message(_)))), "{got:?}");
        let m = Message::Fault { seq: 5, code: FaultCode::Camera, text: "y".repeat(40) };
        let frames = CanCodec::new(0x300, true, End::Daemon).encode(&m);
        assert_eq!(rx.push(&frames[0]), Ok(Some(m)));
    }

    proptest! {
        #[test]
        fn random_frames_never_panic(id in 0x2F0u16..0x310, data in proptest::collection::vec(any::<u8>(), 0..=64)) {
            let mut rx = CanCodec::new(0x300, false, End::Plc);
            let _ = rx.push(&CanFrame { id, data: data.clone(), fd: false });
            let mut rx = CanCodec::new(0x300, true, End::Daemon);
            let _ = rx.push(&CanFrame { id, data, fd: true });
        }

        #[test]
        fn corrupted_segment_bytes_never_give_a_wrong_result(pos in 0usize..60, bit in 0u8..8) {
            let tx = CanCodec::new(0x300, false, End::Daemon);
            let mut rx = CanCodec::new(0x300, false, End::Plc);
            let mut frames = tx.encode(&result(3));
            let n = frames.len();
            let f = &mut frames[pos % n];
            let k = 3 + pos % (f.data.len() - 3);
            f.data[k] ^= 1 << bit;
            for f in &frames {
                if let Ok(Some(m)) = rx.push(f) {
                    prop_assert!(false, "corrupted transfer assembled into {:?}", m);
                }
            }
        }
    }
}
