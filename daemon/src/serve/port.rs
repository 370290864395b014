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
