//! The PLC link: a task that owns the port, turns bytes into messages and
//! back, and keeps the port open.
//!
//! The rest of the daemon sees only [`LinkEvent`]s in and [`Outgoing`]
//! messages out, so serial, an in-process pipe (the demo) and CAN are
//! interchangeable. On a read or write error — a USB adapter unplugged, the
//! pty's other end gone — the port is closed, `Down` reported, and it is
//! re-opened by path every `reopen_interval` until it is back. A message
//! whose reply deadline passed while the port was down is dropped, never
//! sent late.

use std::sync::Arc;
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;
use zerobp_protocol::{FrameDecoder, encode_frame};

use crate::serve::cycle::Clock;
use crate::serve::port::open_port;
pub use crate::serve::port::{LinkEvent, Outgoing, Port};

/// How to (re)open the port.
#[derive(Debug)]
pub enum Opener {
    Serial {
        path: std::path::PathBuf,
        baud: u32,
    },
    /// One in-process stream (the demo, tests): once it closes, the link is
    /// down for good.
    Stream(Option<tokio::io::DuplexStream>),
    /// A socketcan interface (`crate::serve::can_link`): frames, not a byte stream.
    Can {
        interface: String,
        base_id: u16,
        fd: bool,
    },
}

impl Opener {
    fn describe(&self) -> String {
        match self {
            Opener::Serial { path, baud } => format!("serial {} at {baud} baud", path.display()),
            Opener::Stream(_) => "in-process link".into(),
            Opener::Can { interface, base_id, fd } => crate::serve::can_link::describe(interface, *base_id, *fd),
        }
    }

    fn open(&mut self) -> std::io::Result<Box<dyn Port>> {
        match self {
            Opener::Serial { path, baud } => {
                let path_s = path.to_string_lossy().into_owned();
                let port = tokio_serial::SerialStream::open(&tokio_serial::new(path_s, *baud))
                    .map_err(|e| std::io::Error::other(format!("{}: {e}", path.display())))?;
                Ok(Box::new(port))
            }
            Opener::Stream(s) => s
                .take()
                .map(|s| Box::new(s) as Box<dyn Port>)
                .ok_or_else(|| std::io::Error::new(std::io::ErrorKind::NotConnected, "in-process link closed")),
            Opener::Can { .. } => Err(std::io::Error::other("a CAN link is run by can_link::run_can_link")),
        }
    }
}

/// Runs the link until `outgoing` closes.
pub async fn run_link(
    mut opener: Opener,
    reopen: Duration,
    clock: Arc<dyn Clock>,
    events: mpsc::Sender<LinkEvent>,
    mut outgoing: mpsc::Receiver<Outgoing>,
) {
    if let Opener::Can { interface, base_id, fd } = opener {
        return crate::serve::can_link::run_can_link(interface, base_id, fd, reopen, clock, events, outgoing).await;
    }
    let what = opener.describe();
    let mut reported_down = false;
    loop {
        let opened = open_port(&what, || opener.open(), reopen, &events, &mut outgoing, &mut reported_down).await;
        let Some(mut port) = opened else { return };
        let mut decoder = FrameDecoder::new();
        let mut buf = [0u8; 512];
        let why = loop {
            tokio::select! {
                r = port.read(&mut buf) => match r {
                    Ok(0) => break "end of stream (device gone)".to_string(),
                    Ok(n) => {
                        for f in decoder.push(&buf[..n]) {
                            let ev = match f {
                                Ok(m) => LinkEvent::Message(m),
                                Err(e) => LinkEvent::Dropped(e.to_string()),
                            };
                            let _ = events.send(ev).await;
                        }
                    }
                    Err(e) => break format!("read error: {e}"),
                },
                m = outgoing.recv() => match m {
                    Some(o) if clock.now_ms() > o.expires_ms => {
                        let _ = events.send(LinkEvent::Expired(o.msg)).await;
                    }
                    Some(o) => {
                        let frame = encode_frame(&o.msg);
                        if let Err(e) = async { port.write_all(&frame).await?; port.flush().await }.await {
                            let _ = events.send(LinkEvent::Expired(o.msg)).await;
                            break format!("write error: {e}");
                        }
                    }
                    None => return,
                },
            }
        };
        drop(port);
        reported_down = true;
        let _ = events.send(LinkEvent::Down(format!("{what}: {why}"))).await;
        if matches!(opener, Opener::Stream(None)) {
            // Nothing to re-open: keep draining until shutdown.
            while let Some(o) = outgoing.recv().await {
                let _ = events.send(LinkEvent::Expired(o.msg)).await;
            }
            return;
        }
        tokio::time::sleep(reopen).await;
    }
}
