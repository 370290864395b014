//! Framing: `0x00 | COBS(version | postcard message | crc32 LE) | 0x00`, and
//! a stream decoder that resynchronises at every delimiter.

use thiserror::Error;

use crate::cobs::{self, CobsError};
use crate::{MAX_TEXT_LEN, Message, PROTOCOL_VERSION, wire_text};

/// Longest encoded frame between delimiters, bytes. Longer runs without a
/// delimiter are junk: dropped until the next `0x00`.
pub const MAX_FRAME_LEN: usize = 255;

/// Why a frame was dropped.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum FrameError {
    /// The bytes between two delimiters are not valid COBS.
    #[error("bad COBS: {0}")]
    Cobs(#[from] CobsError),
    /// Fewer bytes than version + one message byte + CRC.
    #[error("frame of {len} bytes is too short")]
    TooShort { len: usize },
    /// The CRC does not match: the frame was corrupted on the line.
    #[error("CRC mismatch: frame says {stated:#010x}, content gives {computed:#010x}")]
    Crc { stated: u32, computed: u32 },
    /// A peer speaking another protocol version.
    #[error("protocol version {found}, this end speaks {PROTOCOL_VERSION}")]
    Version { found: u8 },
    /// The CRC is right but the message does not parse (unknown type, bad
    /// field, trailing bytes): a newer or buggy peer.
    #[error("undecodable message: {0}")]
    Message(String),
    /// More than [`MAX_FRAME_LEN`] bytes without a delimiter.
    #[error("frame longer than {MAX_FRAME_LEN} bytes")]
    Oversize,
}

/// Counters of what a [`FrameDecoder`] saw, for logs and the fault matrix.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecodeStats {
    pub frames_ok: u64,
    pub cobs: u64,
    pub too_short: u64,
    pub crc: u64,
    pub version: u64,
    pub message: u64,
    pub oversize: u64,
}

impl DecodeStats {
    /// All dropped frames.
    pub fn dropped(&self) -> u64 {
        self.cobs + self.too_short + self.crc + self.version + self.message + self.oversize
    }

    fn count(&mut self, e: &FrameError) {
        match e {
            FrameError::Cobs(_) => self.cobs += 1,
            FrameError::TooShort { .. } => self.too_short += 1,
            FrameError::Crc { .. } => self.crc += 1,
            FrameError::Version { .. } => self.version += 1,
            FrameError::Message(_) => self.message += 1,
            FrameError::Oversize => self.oversize += 1,
        }
    }
}

/// The payload of a message: `version | postcard(message) | crc32 LE`.
/// Fault texts longer than [`MAX_TEXT_LEN`] are cut.
pub fn encode_payload(msg: &Message) -> Vec<u8> {
    let owned;
    let msg = match msg {
        Message::Fault { seq, code, text } if text.len() > MAX_TEXT_LEN => {
            owned = Message::Fault { seq: *seq, code: *code, text: wire_text(text) };
            &owned
        }
        m => m,
    };
    let mut out = vec![PROTOCOL_VERSION];
    // Serialising our own plain types into a Vec cannot fail.
    out.extend(postcard::to_stdvec(msg).unwrap_or_default());
    let crc = crc32fast::hash(&out);
    out.extend(crc.to_le_bytes());
    out
}

/// One frame ready for the wire, delimiters included.
pub fn encode_frame(msg: &Message) -> Vec<u8> {
    let enc = cobs::encode(&encode_payload(msg));
    let mut out = Vec::with_capacity(enc.len() + 2);
    out.push(0);
    out.extend(enc);
    out.push(0);
    out
}

/// Checks and parses a decoded payload (`version | message | crc`).
pub fn decode_payload(payload: &[u8]) -> Result<Message, FrameError> {
    if payload.len() < 6 {
        return Err(FrameError::TooShort { len: payload.len() });
    }
    let (body, crc) = payload.split_at(payload.len() - 4);
    let stated = u32::from_le_bytes([crc[0], crc[1], crc[2], crc[3]]);
    let computed = crc32fast::hash(body);
    if stated != computed {
        return Err(FrameError::Crc { stated, computed });
    }
    if body[0] != PROTOCOL_VERSION {
        return Err(FrameError::Version { found: body[0] });
    }
    let (msg, rest) =
        postcard::take_from_bytes::<Message>(&body[1..]).map_err(|e| FrameError::Message(e.to_string()))?;
    if !rest.is_empty() {
        return Err(FrameError::Message(format!("{} trailing bytes", rest.len())));
    }
    // The layout promises `text_len u8` and at most MAX_TEXT_LEN bytes (what
    // encode_payload sends); a longer text is not a valid frame.
    if let Message::Fault { text, .. } = &msg
        && text.len() > MAX_TEXT_LEN
    {
        return Err(FrameError::Message(format!("fault text of {} bytes, longest is {MAX_TEXT_LEN}", text.len())));
    }
    Ok(msg)
}

/// Splits a byte stream into messages. Feed it whatever the port returned;
/// it keeps a partial frame between calls.
#[derive(Debug, Default)]
pub struct FrameDecoder {
    buf: Vec<u8>,
    /// Dropping bytes until the next delimiter (after an oversize run).
    skipping: bool,
    stats: DecodeStats,
}

impl FrameDecoder {
    pub fn new() -> Self {
        Self::default()
    }

    /// What was decoded and dropped so far.
    pub fn stats(&self) -> DecodeStats {
        self.stats
    }

    /// Discards a partial frame (after the port was re-opened).
    pub fn reset(&mut self) {
        self.buf.clear();
        self.skipping = false;
    }

    /// Consumes `data`; returns each complete frame's outcome in order.
    /// Empty frames (consecutive delimiters) are not frames.
    pub fn push(&mut self, data: &[u8]) -> Vec<Result<Message, FrameError>> {
        let mut out = Vec::new();
        for &b in data {
            if b == 0 {
                if self.skipping {
                    self.skipping = false;
                } else if !self.buf.is_empty() {
                    let r = cobs::decode(&self.buf).map_err(FrameError::from).and_then(|p| decode_payload(&p));
                    match &r {
                        Ok(_) => self.stats.frames_ok += 1,
                        Err(e) => self.stats.count(e),
                    }
                    out.push(r);
                }
                self.buf.clear();
            } else if !self.skipping {
                if self.buf.len() == MAX_FRAME_LEN {
                    self.buf.clear();
                    self.skipping = true;
                    self.stats.count(&FrameError::Oversize);
                    out.push(Err(FrameError::Oversize));
                } else {
                    self.buf.push(b);
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{FaultCode, NoPickReason, PickResult, PoseMm, Status};
    use proptest::prelude::*;

    fn result(seq: u32) -> Message {
        Message::Result(PickResult {
            seq,
            part_id: 3,
            status: Status::Ok,
            grasp: Some(PoseMm { x_mm: 412.5, y_mm: -20.25, z_mm: 133.0, qw: 1.0, qx: 0.0, qy: 0.0, qz: 0.0 }),
            score: 0.93,
            candidates: 7,
            cycle_ms: 640,
        })
    }

    fn all_kinds() -> Vec<Message> {
        vec![
            Message::Trigger { seq: 1, part_id: 7 },
            result(2),
            Message::Result(PickResult {
                seq: 3,
                part_id: 7,
                status: Status::NoPick(NoPickReason::NoGrasp),
                grasp: None,
                score: 0.0,
                candidates: 4,
                cycle_ms: 512,
            }),
            Message::Heartbeat { counter: 0xDEAD_BEEF },
            Message::Fault { seq: 0, code: FaultCode::Camera, text: "capture timed out".into() },
            Message::Ack { seq: u32::MAX },
            Message::TriggerAt {
                seq: 8,
                part_id: 7,
                flange: PoseMm { x_mm: 350.0, y_mm: -12.5, z_mm: 640.0, qw: 0.0, qx: 1.0, qy: 0.0, qz: 0.0 },
            },
        ]
    }

    #[test]
    fn every_kind_round_trips() {
        let mut dec = FrameDecoder::new();
        for m in all_kinds() {
            let got = dec.push(&encode_frame(&m));
            assert_eq!(got, vec![Ok(m)]);
        }
        assert_eq!(dec.stats().frames_ok, 7);
        assert_eq!(dec.stats().dropped(), 0);
    }

    /// The byte layouts docs/protocol.md promises.
    #[test]
    fn documented_layouts() {
        let p = encode_payload(&Message::Trigger { seq: 0x0102_0304, part_id: 0x0506 });
        assert_eq!(&p[..8], &[1, 0, 4, 3, 2, 1, 6, 5]);
        assert_eq!(p.len(), 8 + 4);
        let p = encode_payload(&Message::Ack { seq: 9 });
        assert_eq!(p, {
            let mut v = vec![1, 4, 9, 0, 0, 0];
            let crc = crc32fast::hash(&v);
            v.extend(crc.to_le_bytes());
            v
        });
        let p = encode_payload(&result(5));
        // version, type 1, seq, part, status 0, grasp Some (1) + 7 f32, score, candidates, cycle_ms, crc
        assert_eq!(p.len(), 1 + 1 + 4 + 2 + 1 + 1 + 28 + 4 + 2 + 4 + 4);
        assert_eq!(p[8], 0, "status Ok");
        assert_eq!(p[9], 1, "grasp present");
        assert_eq!(&p[10..14], &412.5f32.to_le_bytes());
        let p = encode_payload(&Message::Result(PickResult {
            seq: 5,
            part_id: 1,
            status: Status::Fault(FaultCode::Timeout),
            grasp: None,
            score: 0.0,
            candidates: 0,
            cycle_ms: 0,
        }));
        assert_eq!(&p[8..11], &[2, 2, 0], "Fault, Timeout, no grasp");
        // TriggerAt: type 5, seq, part, then the flange pose as 7 f32.
        let flange = PoseMm { x_mm: 350.0, y_mm: -12.5, z_mm: 640.0, qw: 0.0, qx: 1.0, qy: 0.0, qz: 0.0 };
        let p = encode_payload(&Message::TriggerAt { seq: 0x0102_0304, part_id: 0x0506, flange });
        assert_eq!(&p[..8], &[1, 5, 4, 3, 2, 1, 6, 5]);
        assert_eq!(&p[8..12], &350.0f32.to_le_bytes());
        assert_eq!(&p[32..36], &0.0f32.to_le_bytes(), "qz last");
        assert_eq!(p.len(), 1 + 1 + 4 + 2 + 28 + 4);
        // The CRC is zlib's CRC-32.
        assert_eq!(crc32fast::hash(b"123456789"), 0xCBF4_3926);
    }

    #[test]
    fn garbage_and_torn_frames_between_valid_ones_lose_nothing_valid() {
        let mut stream = Vec::new();
        stream.extend(b"\x13\x37garbage without delimiter");
        stream.extend(encode_frame(&Message::Trigger { seq: 1, part_id: 2 }));
        let torn = encode_frame(&result(2));
        stream.extend(&torn[..torn.len() / 2]); // torn: the rest never arrives
        stream.extend(encode_frame(&Message::Heartbeat { counter: 3 }));
        let mut flipped = encode_frame(&result(4));
        flipped[10] ^= 0x40;
        stream.extend(flipped);
        stream.extend(encode_frame(&Message::Ack { seq: 5 }));
        let mut dec = FrameDecoder::new();
        // Byte by byte, as a slow port would deliver it.
        let got: Vec<_> = stream.chunks(1).flat_map(|c| dec.push(c)).collect();
        let ok: Vec<Message> = got.iter().filter_map(|r| r.clone().ok()).collect();
        assert_eq!(
            ok,
            vec![Message::Trigger { seq: 1, part_id: 2 }, Message::Heartbeat { counter: 3 }, Message::Ack { seq: 5 }]
        );
        assert_eq!(dec.stats().dropped(), 3, "{:?}", dec.stats());
    }

    #[test]
    fn oversize_runs_are_skipped_to_the_next_delimiter() {
        let mut dec = FrameDecoder::new();
        let junk = vec![0x55u8; 1000];
        assert_eq!(dec.push(&junk), vec![Err(FrameError::Oversize)]);
        let m = Message::Ack { seq: 1 };
        assert_eq!(dec.push(&encode_frame(&m)), vec![Ok(m)]);
    }

    #[test]
    fn wrong_version_is_named() {
        let mut p = encode_payload(&Message::Ack { seq: 1 });
        p[0] = 2;
        let n = p.len();
        let crc = crc32fast::hash(&p[..n - 4]);
        p[n - 4..].copy_from_slice(&crc.to_le_bytes());
        assert_eq!(decode_payload(&p), Err(FrameError::Version { found: 2 }));
    }

    #[test]
    fn long_fault_text_is_cut_at_a_char_boundary() {
        let text = "é".repeat(80); // 160 bytes
        let frame = encode_frame(&Message::Fault { seq: 1, code: FaultCode::Model, text });
        assert!(frame.len() <= MAX_FRAME_LEN + 2);
        let got = FrameDecoder::new().push(&frame);
        let Ok(Message::Fault { text, .. }) = &got[0] else { panic!("{got:?}") };
        assert_eq!(text.len(), 100);
    }

    /// fuzz/serial_decoder: a Fault with a 120-byte text (valid CRC)
    /// decoded, but re-encoding cut it to 100 bytes — the decoder accepted
    /// what no sender may send (`text_len u8`, ≤ 100).
    #[test]
    fn fuzz_serial_fault_text_over_max_is_dropped() {
        // version 1 · Fault · seq 5 · Camera · text_len 120 · "x" × 120 · CRC-32
        let mut payload = vec![0x01, 0x03, 0x05, 0x00, 0x00, 0x00, 0x00, 0x78];
        payload.extend([b'x'; 120]);
        payload.extend([0x34, 0x7E, 0x8D, 0xF7]);
        assert!(matches!(decode_payload(&payload), Err(FrameError::Message(_))), "{:?}", decode_payload(&payload));
        let mut frame = vec![0];
        frame.extend(cobs::encode(&payload));
        frame.push(0);
        let mut dec = FrameDecoder::new();
        assert!(matches!(dec.push(&frame)[..], [Err(FrameError::Message(_))]));
        assert_eq!(dec.stats().message, 1);
        // 100 bytes, the longest a sender sends, still decode.
        let m = Message::Fault { seq: 5, code: FaultCode::Camera, text: "x".repeat(100) };
        assert_eq!(decode_payload(&encode_payload(&m)), Ok(m));
    }

    proptest! {
        #[test]
        fn any_noise_never_panics_and_resyncs(noise in proptest::collection::vec(any::<u8>(), 0..400), seq in any::<u32>()) {
            let mut dec = FrameDecoder::new();
            let _ = dec.push(&noise);
            let m = Message::Trigger { seq, part_id: 1 };
            let got = dec.push(&encode_frame(&m));
            prop_assert_eq!(got.last().cloned(), Some(Ok(m)));
        }

        #[test]
        fn single_bit_flips_are_caught(bit in 0usize..(8 * 40), seq in any::<u32>()) {
            let m = result(seq);
            let mut frame = encode_frame(&m);
            let inner = frame.len() - 2;
            let bit = bit % (8 * inner);
            frame[1 + bit / 8] ^= 1 << (bit % 8);
            let got = FrameDecoder::new().push(&frame);
            prop_assert!(got.iter().all(|r| r.is_err()), "{:?}", got);
        }
    }
}
