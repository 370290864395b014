//! `zerobp plc`: the PLC's side of the protocol, for bring-up and tests.
//! Sends heartbeats and triggers, waits for each trigger's result, prints
//! one line per cycle (or one JSON object with `--json`). Over serial
//! (`--device`) or CAN (`--can IFACE`: the session's byte stream is bridged
//! to CAN frames by `can_link::plc_port`, so both run the same session).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Args;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use zerobp_protocol::{FrameDecoder, Message, PickResult, PoseMm, Status, encode_frame};

use crate::serve::link::Port;

#[derive(Debug, Args, Clone)]
pub struct PlcArgs {
    /// Serial device of the PLC side (e.g. the other end of a socat pty pair).
    #[arg(long, required_unless_present = "can", conflicts_with = "can")]
    pub device: Option<PathBuf>,
    #[arg(long, default_value_t = 115_200)]
    pub baud: u32,
    /// CAN interface instead of a serial device (e.g. can0, vcan0).
    #[arg(long, value_name = "IFACE")]
    pub can: Option<String>,
    /// With --can: one CAN FD frame per message (the daemon's link.can_fd = true).
    #[arg(long)]
    pub can_fd: bool,
    /// With --can: the identifier base (the daemon's link.can_base_id) [default: 0x300].
    #[arg(long, value_parser = parse_base_id)]
    pub can_base_id: Option<u16>,
    #[command(flatten)]
    pub session: SessionArgs,
}

#[derive(Debug, Args, Clone)]
pub struct SessionArgs {
    /// Part id to trigger.
    #[arg(long, default_value_t = 1)]
    pub part: u16,
    /// Triggers to send (0: none, only heartbeats until --duration-ms).
    #[arg(long, default_value_t = 1)]
    pub count: u32,
    /// Sequence number of the first trigger.
    #[arg(long, default_value_t = 1)]
    pub first_seq: u32,
    /// Pause after each result before the next trigger, ms.
    #[arg(long, default_value_t = 0)]
    pub interval_ms: u64,
    /// Heartbeat period, ms (0: send none).
    #[arg(long, default_value_t = 1000)]
    pub heartbeat_ms: u64,
    /// Give up on a result after this long, ms.
    #[arg(long, default_value_t = 10_000)]
    pub timeout_ms: u64,
    /// Wait this long before the first trigger (lets the daemon's link come up), ms.
    #[arg(long, default_value_t = 200)]
    pub settle_ms: u64,
    /// With --count 0: how long to listen, ms.
    #[arg(long, default_value_t = 0)]
    pub duration_ms: u64,
    /// Raw bytes to write before each trigger (hex, e.g. "13 37 00 ff"):
    /// line noise for tests.
    #[arg(long)]
    pub noise_hex: Option<String>,
    /// Corrupt this many per mille of the frames sent (one bit flipped):
    /// a noisy line, for the fault matrix.
    #[arg(long, default_value_t = 0)]
    pub corrupt_permille: u32,
    /// Re-send a trigger (same seq) this many times when no result comes
    /// within --timeout-ms, as a PLC would.
    #[arg(long, default_value_t = 0)]
    pub retries: u32,
    /// One JSON object per line instead of text.
    #[arg(long)]
    pub json: bool,
    /// Send each trigger as TriggerAt with this flange pose (robot base
    /// frame, eye-in-hand): "x_mm,y_mm,z_mm,qw,qx,qy,qz".
    #[arg(long, value_parser = parse_flange, allow_hyphen_values = true)]
    pub flange: Option<PoseMm>,
}

fn parse_flange(s: &str) -> std::result::Result<PoseMm, String> {
    let v: Vec<f32> = s
        .split(',')
        .map(|x| x.trim().parse::<f32>().map_err(|e| format!("'{x}': {e}")))
        .collect::<std::result::Result<_, _>>()?;
    let [x_mm, y_mm, z_mm, qw, qx, qy, qz] = v[..] else {
        return Err(format!("'{s}': give 7 numbers x_mm,y_mm,z_mm,qw,qx,qy,qz, got {}", v.len()));
    };
    Ok(PoseMm { x_mm, y_mm, z_mm, qw, qx, qy, qz })
}

/// What happened to one trigger.
#[derive(Debug, Clone, serde::Serialize)]
pub struct CycleLine {
    pub seq: u32,
    pub part_id: u16,
    pub status: String,
    pub code: u16,
    pub grasp: Option<[f32; 7]>,
    pub score: f32,
    pub candidates: u16,
    pub cycle_ms: u32,
    /// Trigger sent → result received, as the PLC saw it.
    pub round_trip_ms: f64,
    pub fault_text: Option<String>,
    pub acked: bool,
}

/// The session's totals.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Summary {
    pub sent: u32,
    pub results: u32,
    pub ok: u32,
    pub timeouts: u32,
    pub heartbeats_received: u32,
    pub unexpected: u32,
    pub dropped_frames: u64,
    /// Frames this end corrupted on purpose (--corrupt-permille).
    pub corrupted_sent: u32,
    /// Triggers re-sent after a timeout (--retries).
    pub retries_used: u32,
    /// Poses received for a seq that was not the pending trigger's: must be 0.
    pub stale_poses: u32,
    /// Second poses for one seq: must be 0.
    pub duplicate_poses: u32,
}

impl CycleLine {
    pub fn text(&self) -> String {
        let pose = match &self.grasp {
            Some(g) => format!(
                "grasp [{:.1} {:.1} {:.1}] mm q [{:.3} {:.3} {:.3} {:.3}] score {:.2}",
                g[0], g[1], g[2], g[3], g[4], g[5], g[6], self.score
            ),
            None => self.fault_text.clone().unwrap_or_default(),
        };
        format!(
            "seq {:>4} part {}: {:<22} {} | {} candidates, cycle {} ms, round trip {:.0} ms",
            self.seq, self.part_id, self.status, pose, self.candidates, self.cycle_ms, self.round_trip_ms
        )
    }
}

fn line_of(r: &PickResult, rtt: Duration, fault: Option<String>, acked: bool) -> CycleLine {
    CycleLine {
        seq: r.seq,
        part_id: r.part_id,
        status: r.status.to_string(),
        code: r.status.code(),
        grasp: r.grasp.map(|g| [g.x_mm, g.y_mm, g.z_mm, g.qw, g.qx, g.qy, g.qz]),
        score: r.score,
        candidates: r.candidates,
        cycle_ms: r.cycle_ms,
        round_trip_ms: rtt.as_secs_f64() * 1e3,
        fault_text: fault,
        acked,
    }
}

fn parse_base_id(s: &str) -> std::result::Result<u16, String> {
    let v = match s.strip_prefix("0x").or_else(|| s.strip_prefix("0X")) {
        Some(h) => u16::from_str_radix(h, 16),
        None => s.parse::<u16>(),
    }
    .map_err(|e| format!("'{s}': {e} (e.g. 0x300 or 768)"))?;
    if v > crate::serve::can_link::MAX_BASE_ID {
        return Err(format!(
            "{v:#x} is above {:#x} (base + 8 must be an 11-bit identifier)",
            crate::serve::can_link::MAX_BASE_ID
        ));
    }
    Ok(v)
}

fn parse_hex(s: &str) -> Result<Vec<u8>> {
    s.split(|c: char| c.is_whitespace() || c == ',')
        .filter(|t| !t.is_empty())
        .map(|t| u8::from_str_radix(t, 16).with_context(|| format!("--noise-hex: '{t}' is not a hex byte")))
        .collect()
}

/// Runs a PLC session over `port`; `on_cycle` sees each cycle's line.
pub async fn session(
    mut port: Box<dyn Port>,
    a: &SessionArgs,
    mut on_cycle: impl FnMut(&CycleLine),
) -> Result<Summary> {
    let noise = a.noise_hex.as_deref().map(parse_hex).transpose()?;
    let mut dec = FrameDecoder::new();
    let mut sum = Summary::default();
    let mut buf = [0u8; 512];
    let mut hb = 0u32;
    let hb_period = Duration::from_millis(a.heartbeat_ms.max(1));
    let mut next_hb = tokio::time::Instant::now();
    let start = tokio::time::Instant::now();
    let mut pending: Option<(u32, Instant, tokio::time::Instant, bool, Option<String>)> = None;
    let mut next_trigger = start + Duration::from_millis(a.settle_ms);
    let mut seq = a.first_seq;
    let end_listen = start + Duration::from_millis(a.settle_ms + a.duration_ms);
    let mut posed = std::collections::BTreeSet::new();
    let mut retries_left = a.retries;
    let mut rng = 0x9E37_79B9_7F4A_7C15_u64 ^ a.first_seq as u64;
    let mut next_rand = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    // Encodes a frame, flipping one bit in --corrupt-permille of them.
    let mut frame_of = |m: &Message, sum: &mut Summary| {
        let mut f = encode_frame(m);
        if a.corrupt_permille > 0 && next_rand() % 1000 < a.corrupt_permille as u64 {
            let bit = (next_rand() % (8 * (f.len() as u64 - 2))) as usize;
            f[1 + bit / 8] ^= 1 << (bit % 8);
            sum.corrupted_sent += 1;
        }
        f
    };
    let trigger = |seq: u32| match a.flange {
        Some(flange) => Message::TriggerAt { seq, part_id: a.part, flange },
        None => Message::Trigger { seq, part_id: a.part },
    };
    loop {
        let now = tokio::time::Instant::now();
        if pending.is_none() {
            if sum.sent >= a.count && (a.count > 0 || now >= end_listen) {
                break;
            }
            if sum.sent < a.count && now >= next_trigger {
                // The round trip starts before the write: flushing a serial
                // port waits for the bytes to leave.
                let sent_at = Instant::now();
                if let Some(n) = &noise {
                    port.write_all(n).await.context("writing noise")?;
                }
                let f = frame_of(&trigger(seq), &mut sum);
                port.write_all(&f).await.context("sending trigger")?;
                port.flush().await?;
                sum.sent += 1;
                retries_left = a.retries;
                pending = Some((seq, sent_at, now + Duration::from_millis(a.timeout_ms), false, None));
                seq = seq.wrapping_add(1);
            }
        }
        if a.heartbeat_ms > 0 && now >= next_hb {
            hb = hb.wrapping_add(1);
            let f = frame_of(&Message::Heartbeat { counter: hb }, &mut sum);
            port.write_all(&f).await.context("sending heartbeat")?;
            port.flush().await?;
            next_hb = now + hb_period;
        }
        let mut wake = if a.heartbeat_ms > 0 { next_hb } else { now + Duration::from_millis(100) };
        match &pending {
            Some((_, _, deadline, _, _)) => wake = wake.min(*deadline),
            None if sum.sent < a.count => wake = wake.min(next_trigger),
            None => wake = wake.min(end_listen.max(now + Duration::from_millis(1))),
        }
        tokio::select! {
            r = port.read(&mut buf) => {
                let n = r.context("reading from the daemon")?;
                anyhow::ensure!(n > 0, "the daemon's side of the link closed");
                for f in dec.push(&buf[..n]) {
                    let Ok(m) = f else { continue };
                    match (m, pending.as_mut()) {
                        (Message::Heartbeat { .. }, _) => sum.heartbeats_received += 1,
                        (Message::Ack { seq: s }, Some(p)) if s == p.0 => p.3 = true,
                        (Message::Fault { seq: s, text, .. }, Some(p)) if s == p.0 => p.4 = Some(text),
                        (Message::Result(r), p) if r.grasp.is_some() && (p.as_ref().is_none_or(|p| p.0 != r.seq) || posed.contains(&r.seq)) => {
                            if posed.contains(&r.seq) { sum.duplicate_poses += 1 } else { sum.stale_poses += 1 }
                        }
                        (Message::Result(r), Some(p)) if r.seq == p.0 => {
                            if r.grasp.is_some() { posed.insert(r.seq); }
                            let l = line_of(&r, p.1.elapsed(), p.4.take(), p.3);
                            sum.results += 1;
                            if r.status == Status::Ok { sum.ok += 1; }
                            on_cycle(&l);
                            pending = None;
                            next_trigger = tokio::time::Instant::now() + Duration::from_millis(a.interval_ms);
                        }
                        (Message::Fault { .. }, _) => {}
                        (_, _) => sum.unexpected += 1,
                    }
                }
            }
            _ = tokio::time::sleep_until(wake) => {
                if let Some((s, _, deadline, _, _)) = pending.as_mut()
                    && tokio::time::Instant::now() >= *deadline
                    && retries_left > 0
                {
                    // No result: send the same trigger again.
                    retries_left -= 1;
                    sum.retries_used += 1;
                    let f = frame_of(&trigger(*s), &mut sum);
                    port.write_all(&f).await.context("re-sending trigger")?;
                    port.flush().await?;
                    *deadline = tokio::time::Instant::now() + Duration::from_millis(a.timeout_ms);
                }
                if let Some((s, t, deadline, acked, _)) = &pending
                    && tokio::time::Instant::now() >= *deadline
                {
                    {
                        on_cycle(&CycleLine {
                            seq: *s, part_id: a.part, status: "no reply".into(), code: u16::MAX, grasp: None,
                            score: 0.0, candidates: 0, cycle_ms: 0, round_trip_ms: t.elapsed().as_secs_f64() * 1e3,
                            fault_text: Some(format!("no result within {} ms", a.timeout_ms)), acked: *acked,
                        });
                        sum.timeouts += 1;
                        pending = None;
                        next_trigger = tokio::time::Instant::now() + Duration::from_millis(a.interval_ms);
                    }
                }
            }
        }
    }
    sum.dropped_frames = dec.stats().dropped();
    Ok(sum)
}

pub fn run(a: &PlcArgs) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().context("tokio runtime")?;
    rt.block_on(async {
        anyhow::ensure!(
            a.can.is_some() || !(a.can_fd || a.can_base_id.is_some()),
            "--can-fd and --can-base-id go with --can IFACE"
        );
        let port: Box<dyn Port> = match (&a.can, &a.device) {
            (Some(iface), _) => {
                anyhow::ensure!(a.session.noise_hex.is_none(), "--noise-hex is serial line noise: not with --can");
                let base = a.can_base_id.unwrap_or(zerobp_protocol::can::DEFAULT_BASE_ID);
                crate::serve::can_link::plc_port(iface, base, a.can_fd)?
            }
            (None, Some(device)) => {
                let path = device.to_string_lossy().into_owned();
                let port = tokio_serial::SerialStream::open(&tokio_serial::new(path, a.baud))
                    .with_context(|| format!("cannot open {}", device.display()))?;
                Box::new(port)
            }
            (None, None) => anyhow::bail!("give --device PATH (serial) or --can IFACE"),
        };
        let json = a.session.json;
        let sum = session(port, &a.session, |l| {
            if json {
                println!("{}", serde_json::to_string(l).unwrap_or_default());
            } else {
                println!("{}", l.text());
            }
        })
        .await?;
        if json {
            println!("{}", serde_json::json!({ "summary": sum }));
        } else {
            println!(
                "{} triggers, {} results ({} OK), {} without reply, {} heartbeats received, {} frames dropped",
                sum.sent, sum.results, sum.ok, sum.timeouts, sum.heartbeats_received, sum.dropped_frames
            );
        }
        Ok(())
    })
}
