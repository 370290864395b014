//! What every PLC link shares — serial, the in-process stream, CAN: the
//! events it reports to the main loop, the messages it is given to send
//! with their deadlines, the byte-stream port, and the wait before a port
//! is opened again.

use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite};
use tokio::sync::mpsc;
use zerobp_protocol::Message;

use crate::serve::cycle::Millis;

/// What the link task tells the main loop.
#[derive(Debug)]
pub enum LinkEvent {
    Up(String),
    Down(String),
    Message(Message),
    /// A frame was dropped (torn, corrupt, wrong version): why.
    Dropped(String),
    /// A message was not sent because its deadline passed.
    Expired(Message),
}

/// A message to send, and when it becomes too old to send.
#[derive(Debug, Clone)]
pub struct Outgoing {
    pub msg: Message,
    pub expires_ms: Millis,
}

/// A byte stream the link can run over.
pub trait Port: AsyncRead + AsyncWrite + Unpin + Send {}
impl<T: AsyncRead + AsyncWrite + Unpin + Send> Port for T {}

/// Waits `reopen` before the next open attempt; a message that arrives
/// meanwhile cannot be sent and is reported expired. `false`: `outgoing`
/// closed (shutdown). Shared by the serial and the CAN link.
pub async fn wait_to_reopen(
    reopen: Duration,
    events: &mpsc::Sender<LinkEvent>,
    outgoing: &mut mpsc::Receiver<Outgoing>,
) -> bool {
    let retry = tokio::time::sleep(reopen);
    tokio::pin!(retry);
    loop {
        tokio::select! {
            _ = &mut retry => return true,
            m = outgoing.recv() => match m {
                Some(o) => { let _ = events.send(LinkEvent::Expired(o.msg)).await; }
                None => return false,
            },
        }
    }
}

/// Opens the port with `open`, retrying every `reopen` (a message that
/// arrives meanwhile is reported expired): the first failure since the link
/// was last up is reported `Down` once (`reported_down` remembers it
/// across calls), and success is reported `Up`. `None`: `outgoing` closed
/// while waiting (shutdown). Shared by the serial and the CAN link.
pub async fn open_port<P, E: std::fmt::Display>(
    what: &str,
    mut open: impl FnMut() -> Result<P, E>,
    reopen: Duration,
    events: &mpsc::Sender<LinkEvent>,
    outgoing: &mut mpsc::Receiver<Outgoing>,
    reported_down: &mut bool,
) -> Option<P> {
    loop {
        match open() {
            Ok(p) => {
                let _ = events.send(LinkEvent::Up(what.to_string())).await;
                return Some(p);
            }
            Err(e) => {
                if !*reported_down {
                    *reported_down = true;
                    let _ = events.send(LinkEvent::Down(format!("cannot open {what}: {e}"))).await;
                }
                if !wait_to_reopen(reopen, events, outgoing).await {
                    return None;
                }
            }
        }
    }
}
