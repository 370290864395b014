//! The PLC link over CAN (`link.transport = "can"`): socketcan on
//! `link.interface`, classic 8-byte frames or CAN FD per `link.can_fd`, the
//! frame layouts of `zerobp_protocol::can`.
//!
//! The key design decision: the link loop is written once, against a tiny
//! [`CanBus`] (send a frame, receive a frame) and [`BusOpener`] (open the
//! interface, or say why not). The real socket ([`SocketOpener`], async
//! socketcan sockets on the daemon's tokio loop, no extra thread) and an
//! in-process fake bus made of channels (the unit tests below) both plug
//! into the same [`run_bus_link`], so everything that does not need a
//! socket — frame ↔ message, reassembly of segmented results, foreign
//! identifiers, reply deadlines, Up/Down and the re-open cycle — is tested
//! in-process, and the VM test (`tests/can-vm/daemon-can.sh`) only has to
//! prove the socket itself.
//!
//! Behaviour mirrors the serial link ([`crate::serve::link::run_link`]): the daemon
//! sees `LinkEvent`s; a message whose deadline passed is reported
//! `Expired`, never sent late; a read or write error (interface down,
//! adapter removed, bus-off) closes the socket, reports `Down` and the
//! interface is re-opened every re-open interval. Opening checks the
//! interface first (present, a CAN interface, up, FD-capable when FD is
//! asked for) so an interface that is down gives one clear `Down` instead of
//! a socket that binds and fails at once. Frames with identifiers that are
//! not ours are ignored (the kernel filter drops most of them already); a
//! frame in our range that does not decode is `Dropped` with the reason.
//!
//! `zerobp plc --can` uses the same loop from the PLC's end ([`plc_port`]).

use std::future::Future;
use std::io;
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use nix::libc;
use socketcan::{CanDataFrame, CanFdFrame, CanFilter, EmbeddedFrame, SocketOptions, StandardId};
use thiserror::Error;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;
use zerobp_protocol::can::{CanCodec, CanError, CanFrame, End};
use zerobp_protocol::{FrameDecoder, encode_frame};

use crate::serve::cycle::{Clock, MonotonicClock};
use crate::serve::port::{LinkEvent, Outgoing, Port, open_port};

/// Longest a single frame may wait for the transmit queue before the link
/// is declared down (a bus nobody acknowledges on fills the queue).
const SEND_STALL: Duration = Duration::from_secs(1);

/// Identifier offsets each end receives (`base_id + offset`, see
/// docs/protocol.md): what the other end sends.
const DAEMON_RECEIVES: [u16; 4] = [0, 1, 6, 8];
const PLC_RECEIVES: [u16; 5] = [2, 3, 4, 5, 8];

/// Largest base identifier: base + 8 must stay an 11-bit identifier.
pub const MAX_BASE_ID: u16 = 0x7F7;

/// One end of a CAN bus: the real socket or the in-process fake.
pub trait CanBus: Send {
    /// Sends one frame.
    fn send(&mut self, frame: &CanFrame) -> impl Future<Output = io::Result<()>> + Send;
    /// The next frame; `Ok(None)` for one that cannot be ours (extended
    /// identifier, remote or error frame), to be ignored.
    fn recv(&mut self) -> impl Future<Output = io::Result<Option<CanFrame>>> + Send;
}

/// How to (re)open the bus.
pub trait BusOpener: Send {
    type Bus: CanBus;
    /// For `Up`/`Down` messages, e.g. "CAN can0 (classic, base 0x300)".
    fn describe(&self) -> String;
    /// The interface's name, for the fixes in error messages.
    fn interface(&self) -> &str;
    fn open(&mut self) -> Result<Self::Bus, CanLinkError>;
}

/// Why the interface cannot be opened, with the fix.
#[derive(Debug, Error)]
pub enum CanLinkError {
    #[error(
        "CAN interface {iface} not found: for a real adapter check that it is plugged in and its driver \
         loaded (`ip -details link show type can`), for a virtual bus create it (`ip link add dev {iface} \
         type vcan`); under systemd the unit needs PrivateNetwork=no (see systemd/README.md)"
    )]
    NotFound { iface: String },
    #[error(
        "{iface} is not a CAN interface (link type {link_type}): set link.interface to one of `ip link show type can`"
    )]
    NotCan { iface: String, link_type: String },
    #[error(
        "CAN interface {iface} is down: bring it up with the bus's bitrate, e.g. `ip link set {iface} up type \
         can bitrate 500000` (vcan: `ip link set {iface} up`); check the cable and termination"
    )]
    Down { iface: String },
    #[error(
        "CAN interface {iface} cannot carry CAN FD frames (mtu {mtu}, FD needs 72): set link.can_fd = false, \
         or switch the adapter to FD (`ip link set {iface} type can bitrate 500000 dbitrate 2000000 fd on`)"
    )]
    NotFd { iface: String, mtu: u32 },
    #[error("cannot open a CAN socket on {iface}: {source}{}", socket_hint(.source))]
    Socket { iface: String, source: io::Error },
    #[error("link.can_base_id = {base:#x}: must be at most {MAX_BASE_ID:#x} (base + 8 is an 11-bit identifier)")]
    BaseId { base: u16 },
}

fn socket_hint(e: &io::Error) -> &'static str {
    match e.raw_os_error() {
        Some(libc::EAFNOSUPPORT) => {
            "; this kernel or the service sandbox lacks AF_CAN: load it (`modprobe can-raw`) and, under \
             systemd, allow it (RestrictAddressFamilies=AF_UNIX AF_NETLINK AF_CAN, see systemd/README.md)"
        }
        Some(libc::EPERM) | Some(libc::EACCES) => {
            "; not permitted: under systemd allow AF_CAN (RestrictAddressFamilies=, see systemd/README.md)"
        }
        Some(libc::ENODEV) => "; the interface vanished or is not a CAN interface (`ip -details link show`)",
        _ => "",
    }
}

/// A read or write error on an open bus, as said in `Down`.
fn io_reason(iface: &str, e: &io::Error) -> String {
    let hint = match e.raw_os_error() {
        Some(libc::ENETDOWN) => format!(" ({iface} went down: `ip link set {iface} up`, re-opening)"),
        Some(libc::ENODEV) | Some(libc::ENXIO) => format!(" ({iface} removed: adapter unplugged? re-opening)"),
        Some(libc::ENOBUFS) => format!(
            " (transmit queue of {iface} full: no other node acknowledges, or bus-off; check the cable, \
             termination and bitrate)"
        ),
        _ => String::new(),
    };
    format!("{e}{hint}")
}

/// The label of a CAN link in `Up`/`Down` messages and logs.
pub fn describe(iface: &str, base: u16, fd: bool) -> String {
    format!("CAN {iface} ({}, base {base:#x})", if fd { "FD" } else { "classic" })
}

/// Turns one received frame into what the daemon is told: a complete
/// message, a drop with its reason, or nothing (a segment that needs more,
/// or a frame that is not ours).
pub fn decode(codec: &mut CanCodec, frame: &CanFrame) -> Option<LinkEvent> {
    match codec.push(frame) {
        Ok(Some(m)) => Some(LinkEvent::Message(m)),
        Ok(None) | Err(CanError::ForeignId { .. }) => None,
        Err(e) => Some(LinkEvent::Dropped(format!("CAN frame {:#05x}: {e}", frame.id))),
    }
}

/// Runs the link over any bus until `outgoing` closes; `end` is the side
/// this process speaks for (the daemon, or `zerobp plc`).
pub async fn run_bus_link<O: BusOpener>(
    mut opener: O,
    (base, fd, end): (u16, bool, End),
    reopen: Duration,
    clock: Arc<dyn Clock>,
    events: mpsc::Sender<LinkEvent>,
    mut outgoing: mpsc::Receiver<Outgoing>,
) {
    let what = opener.describe();
    let iface = opener.interface().to_string();
    let mut reported_down = false;
    loop {
        let opened = open_port(&what, || opener.open(), reopen, &events, &mut outgoing, &mut reported_down).await;
        let Some(mut bus) = opened else { return };
        // A new codec per opening: a transfer torn by the outage is discarded.
        let mut codec = CanCodec::new(base, fd, end);
        let why = 'open: loop {
            tokio::select! {
                r = bus.recv() => match r {
                    Ok(Some(f)) => {
                        if let Some(ev) = decode(&mut codec, &f) {
                            let _ = events.send(ev).await;
                        }
                    }
                    Ok(None) => {}
                    Err(e) => break format!("read error: {}", io_reason(&iface, &e)),
                },
                m = outgoing.recv() => match m {
                    Some(o) if clock.now_ms() > o.expires_ms => {
                        let _ = events.send(LinkEvent::Expired(o.msg)).await;
                    }
                    Some(o) => {
                        // All frames of a transfer go out back to back; the
                        // deadline is checked once, before the first.
                        for f in codec.encode(&o.msg) {
                            let r = match tokio::time::timeout(SEND_STALL, bus.send(&f)).await {
                                Ok(r) => r.map_err(|e| io_reason(&iface, &e)),
                                Err(_) => Err(format!(
                                    "transmit stalled for {} ms (bus-off, or no other node acknowledges: \
                                     check the cable, termination and bitrate)",
                                    SEND_STALL.as_millis()
                                )),
                            };
                            if let Err(e) = r {
                                let _ = events.send(LinkEvent::Expired(o.msg)).await;
                                break 'open format!("write error: {e}");
                            }
                        }
                    }
                    None => return,
                },
            }
        };
        drop(bus);
        reported_down = true;
        let _ = events.send(LinkEvent::Down(format!("{what}: {why}"))).await;
        tokio::time::sleep(reopen).await;
    }
}

/// The daemon's CAN link: [`run_bus_link`] on the real interface.
pub async fn run_can_link(
    interface: String,
    base_id: u16,
    fd: bool,
    reopen: Duration,
    clock: Arc<dyn Clock>,
    events: mpsc::Sender<LinkEvent>,
    outgoing: mpsc::Receiver<Outgoing>,
) {
    let opener = SocketOpener { iface: interface, base: base_id, fd, end: End::Daemon };
    run_bus_link(opener, (base_id, fd, End::Daemon), reopen, clock, events, outgoing).await
}

/// Opens a socketcan socket on a named interface.
#[derive(Debug, Clone)]
pub struct SocketOpener {
    pub iface: String,
    pub base: u16,
    pub fd: bool,
    /// Which end this is: the kernel filter lets through only what the
    /// other end sends.
    pub end: End,
}

/// An open socketcan socket, classic or FD.
#[derive(Debug)]
pub enum SocketBus {
    Classic(socketcan::tokio::CanSocket),
    Fd(socketcan::tokio::CanFdSocket),
}

impl SocketOpener {
    /// Checks the interface through sysfs, where there is one, so that the
    /// error names the actual problem.
    fn check_interface(&self) -> Result<(), CanLinkError> {
        let dir = Path::new("/sys/class/net").join(&self.iface);
        if !Path::new("/sys/class/net").is_dir() {
            return Ok(()); // no sysfs (a container): let the socket tell
        }
        let iface = || self.iface.clone();
        if self.iface.is_empty() || self.iface.contains('/') || !dir.exists() {
            return Err(CanLinkError::NotFound { iface: iface() });
        }
        let read = |name: &str| std::fs::read_to_string(dir.join(name)).ok().map(|s| s.trim().to_string());
        // ARPHRD_CAN
        if let Some(t) = read("type").filter(|t| t != "280") {
            return Err(CanLinkError::NotCan { iface: iface(), link_type: t });
        }
        let flags = read("flags").and_then(|f| u32::from_str_radix(f.trim_start_matches("0x"), 16).ok());
        if flags.is_some_and(|f| f & libc::IFF_UP as u32 == 0) {
            return Err(CanLinkError::Down { iface: iface() });
        }
        if self.fd
            && let Some(mtu) = read("mtu").and_then(|m| m.parse::<u32>().ok()).filter(|m| *m < 72)
        {
            return Err(CanLinkError::NotFd { iface: iface(), mtu });
        }
        Ok(())
    }

    /// Kernel filter: standard data frames from the other end only.
    fn filters(&self) -> Vec<CanFilter> {
        let mask = libc::CAN_SFF_MASK | libc::CAN_EFF_FLAG | libc::CAN_RTR_FLAG;
        let offsets: &[u16] = if self.end == End::Daemon { &DAEMON_RECEIVES } else { &PLC_RECEIVES };
        offsets.iter().map(|o| CanFilter::new(u32::from(self.base + o), mask)).collect()
    }
}

impl BusOpener for SocketOpener {
    type Bus = SocketBus;

    fn describe(&self) -> String {
        describe(&self.iface, self.base, self.fd)
    }

    fn interface(&self) -> &str {
        &self.iface
    }

    fn open(&mut self) -> Result<SocketBus, CanLinkError> {
        if self.base > MAX_BASE_ID {
            return Err(CanLinkError::BaseId { base: self.base });
        }
        self.check_interface()?;
        let err = |source: io::Error| {
            if source.raw_os_error() == Some(libc::ENODEV) && !Path::new("/sys/class/net").join(&self.iface).exists() {
                CanLinkError::NotFound { iface: self.iface.clone() }
            } else {
                CanLinkError::Socket { iface: self.iface.clone(), source }
            }
        };
        let filters = self.filters();
        if self.fd {
            let s = socketcan::tokio::CanFdSocket::open(&self.iface).map_err(err)?;
            s.set_filters(&filters).map_err(err)?;
            Ok(SocketBus::Fd(s))
        } else {
            let s = socketcan::tokio::CanSocket::open(&self.iface).map_err(err)?;
            s.set_filters(&filters).map_err(err)?;
            Ok(SocketBus::Classic(s))
        }
    }
}

fn invalid(what: &str, f: &CanFrame) -> io::Error {
    io::Error::new(
        io::ErrorKind::InvalidInput,
        format!("cannot build a {what} frame {:#x} of {} bytes", f.id, f.data.len()),
    )
}

fn ours(id: socketcan::Id, data: &[u8], fd: bool) -> Option<CanFrame> {
    match id {
        socketcan::Id::Standard(s) => Some(CanFrame { id: s.as_raw(), data: data.to_vec(), fd }),
        socketcan::Id::Extended(_) => None,
    }
}

impl CanBus for SocketBus {
    async fn send(&mut self, f: &CanFrame) -> io::Result<()> {
        let id = StandardId::new(f.id).ok_or_else(|| invalid("standard-identifier", f))?;
        match self {
            SocketBus::Classic(s) => {
                let frame = CanDataFrame::new(id, &f.data).ok_or_else(|| invalid("classic", f))?;
                s.write_frame(socketcan::CanFrame::Data(frame)).await
            }
            SocketBus::Fd(s) if f.fd => {
                let frame = CanFdFrame::new(id, &f.data).ok_or_else(|| invalid("CAN FD", f))?;
                s.write_frame(&frame).await
            }
            SocketBus::Fd(s) => {
                let frame = CanDataFrame::new(id, &f.data).ok_or_else(|| invalid("classic", f))?;
                s.write_frame(&frame).await
            }
        }
    }

    async fn recv(&mut self) -> io::Result<Option<CanFrame>> {
        Ok(match self {
            SocketBus::Classic(s) => match s.read_frame().await? {
                socketcan::CanFrame::Data(d) => ours(d.id(), d.data(), false),
                _ => None,
            },
            SocketBus::Fd(s) => match s.read_frame().await? {
                socketcan::CanAnyFrame::Normal(d) => ours(d.id(), d.data(), false),
                socketcan::CanAnyFrame::Fd(d) => ours(d.id(), d.data(), true),
                _ => None,
            },
        })
    }
}

/// An opener that hands out an already opened bus first (so a first failure
/// is reported to the user at once), then re-opens with `inner`.
struct Preopened<O: BusOpener> {
    first: Option<O::Bus>,
    inner: O,
}

impl<O: BusOpener> BusOpener for Preopened<O> {
    type Bus = O::Bus;

    fn describe(&self) -> String {
        self.inner.describe()
    }

    fn interface(&self) -> &str {
        self.inner.interface()
    }

    fn open(&mut self) -> Result<O::Bus, CanLinkError> {
        match self.first.take() {
            Some(b) => Ok(b),
            None => self.inner.open(),
        }
    }
}

/// The PLC's end over CAN for `zerobp plc --can`: a byte [`Port`] speaking
/// the serial framing in-process, bridged to the CAN link with `End::Plc`,
/// so the PLC session runs unchanged over serial or CAN. Must be called
/// inside a tokio runtime; fails at once when the interface cannot be opened.
pub fn plc_port(iface: &str, base: u16, fd: bool) -> Result<Box<dyn Port>, CanLinkError> {
    let mut opener = SocketOpener { iface: iface.to_string(), base, fd, end: End::Plc };
    let first = opener.open()?;
    Ok(bridge(Preopened { first: Some(first), inner: opener }, (base, fd)))
}

/// Runs [`run_bus_link`] for the PLC's end behind an in-process stream.
fn bridge<O: BusOpener + 'static>(opener: O, (base, fd): (u16, bool)) -> Box<dyn Port> {
    let (session_end, bridge_end) = tokio::io::duplex(4096);
    let (ev_tx, mut ev_rx) = mpsc::channel::<LinkEvent>(64);
    let (out_tx, out_rx) = mpsc::channel::<Outgoing>(64);
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::default());
    tokio::spawn(run_bus_link(opener, (base, fd, End::Plc), Duration::from_millis(500), clock, ev_tx, out_rx));
    tokio::spawn(async move {
        let (mut rd, mut wr) = tokio::io::split(bridge_end);
        let mut dec = FrameDecoder::new();
        let mut buf = [0u8; 512];
        loop {
            tokio::select! {
                r = rd.read(&mut buf) => match r {
                    Ok(0) | Err(_) => return, // the session ended
                    Ok(n) => {
                        for m in dec.push(&buf[..n]).into_iter().flatten() {
                            if out_tx.send(Outgoing { msg: m, expires_ms: u64::MAX }).await.is_err() {
                                return;
                            }
                        }
                    }
                },
                ev = ev_rx.recv() => match ev {
                    Some(LinkEvent::Message(m)) => {
                        if wr.write_all(&encode_frame(&m)).await.is_err() {
                            return;
                        }
                    }
                    Some(LinkEvent::Up(what)) => tracing::info!("link up: {what}"),
                    Some(LinkEvent::Down(why)) => tracing::warn!("link down: {why}"),
                    Some(LinkEvent::Dropped(why)) => tracing::debug!("dropped a frame: {why}"),
                    Some(LinkEvent::Expired(m)) => tracing::warn!("not sent: {m:?}"),
                    None => return,
                },
            }
        }
    });
    Box::new(session_end)
}

#[cfg(test)]
mod tests {
    //! The link against an in-process fake bus: two channels per opening.
    use std::collections::VecDeque;
    use std::sync::atomic::{AtomicU64, Ordering};

    use zerobp_protocol::can::DEFAULT_BASE_ID;
    use zerobp_protocol::{FaultCode, Message, PickResult, PoseMm, Status};

    use super::*;

    struct TestClock(AtomicU64);
    impl Clock for TestClock {
        fn now_ms(&self) -> u64 {
            self.0.load(Ordering::Relaxed)
        }
    }

    /// The link's end of a fake bus.
    struct FakeBus {
        rx: mpsc::UnboundedReceiver<CanFrame>,
        tx: mpsc::UnboundedSender<CanFrame>,
    }

    /// The other nodes' end: what the link sent, and a way to send to it.
    struct Peer {
        to_link: mpsc::UnboundedSender<CanFrame>,
        from_link: mpsc::UnboundedReceiver<CanFrame>,
    }

    fn fake_bus() -> (FakeBus, Peer) {
        let (to_link, rx) = mpsc::unbounded_channel();
        let (tx, from_link) = mpsc::unbounded_channel();
        (FakeBus { rx, tx }, Peer { to_link, from_link })
    }

    impl CanBus for FakeBus {
        async fn send(&mut self, f: &CanFrame) -> io::Result<()> {
            self.tx.send(f.clone()).map_err(|_| io::Error::from_raw_os_error(libc::ENODEV))
        }
        async fn recv(&mut self) -> io::Result<Option<CanFrame>> {
            // The peer dropping its sender = the interface went away.
            self.rx.recv().await.map(Some).ok_or_else(|| io::Error::from_raw_os_error(libc::ENETDOWN))
        }
    }

    struct FakeOpener(VecDeque<Result<FakeBus, CanLinkError>>);
    impl BusOpener for FakeOpener {
        type Bus = FakeBus;
        fn describe(&self) -> String {
            "fake CAN".into()
        }
        fn interface(&self) -> &str {
            "fake0"
        }
        fn open(&mut self) -> Result<FakeBus, CanLinkError> {
            self.0.pop_front().unwrap_or_else(|| Err(CanLinkError::NotFound { iface: "fake0".into() }))
        }
    }

    struct Link {
        events: mpsc::Receiver<LinkEvent>,
        out: mpsc::Sender<Outgoing>,
        clock: Arc<TestClock>,
    }

    fn start(buses: Vec<Result<FakeBus, CanLinkError>>, fd: bool, end: End, reopen_ms: u64) -> Link {
        let (ev_tx, events) = mpsc::channel(64);
        let (out, out_rx) = mpsc::channel(64);
        let clock = Arc::new(TestClock(AtomicU64::new(1000)));
        let opener = FakeOpener(buses.into());
        let c: Arc<dyn Clock> = clock.clone();
        tokio::spawn(run_bus_link(
            opener,
            (DEFAULT_BASE_ID, fd, end),
            Duration::from_millis(reopen_ms),
            c,
            ev_tx,
            out_rx,
        ));
        Link { events, out, clock }
    }

    async fn next(l: &mut Link) -> LinkEvent {
        match tokio::time::timeout(Duration::from_secs(5), l.events.recv()).await {
            Ok(Some(e)) => e,
            other => panic!("no link event: {other:?}"),
        }
    }

    async fn frame(p: &mut Peer) -> CanFrame {
        match tokio::time::timeout(Duration::from_secs(5), p.from_link.recv()).await {
            Ok(Some(f)) => f,
            other => panic!("no frame from the link: {other:?}"),
        }
    }

    /// Reads frames until one message is complete, as the PLC would.
    async fn message(p: &mut Peer, rx: &mut CanCodec) -> (Message, usize) {
        let mut n = 0;
        loop {
            let f = frame(p).await;
            n += 1;
            match rx.push(&f) {
                Ok(Some(m)) => return (m, n),
                Ok(None) => {}
                Err(e) => panic!("the link sent an undecodable frame {f:?}: {e}"),
            }
        }
    }

    fn result(seq: u32) -> Message {
        Message::Result(PickResult {
            seq,
            part_id: 1,
            status: Status::Ok,
            grasp: Some(PoseMm { x_mm: 10.0, y_mm: -20.0, z_mm: 300.0, qw: 1.0, qx: 0.0, qy: 0.0, qz: 0.0 }),
            score: 0.9,
            candidates: 4,
            cycle_ms: 420,
        })
    }

    fn send_to(l: &Link, msg: Message, expires_ms: u64) {
        l.out.try_send(Outgoing { msg, expires_ms }).unwrap_or_else(|e| panic!("{e}"));
    }

    #[tokio::test]
    async fn classic_trigger_in_and_segmented_result_out() {
        let (bus, mut peer) = fake_bus();
        let mut l = start(vec![Ok(bus)], false, End::Daemon, 20);
        assert!(matches!(next(&mut l).await, LinkEvent::Up(w) if w == "fake CAN"));
        let plc = CanCodec::new(DEFAULT_BASE_ID, false, End::Plc);
        // A foreign frame, a frame of ours that is too short, then the trigger:
        // the foreign one must give no event at all.
        for f in [
            CanFrame { id: 0x123, data: vec![0xDE, 0xAD], fd: false },
            CanFrame { id: 0x7FF, data: vec![], fd: false },
            CanFrame { id: 0x300, data: vec![7, 0], fd: false },
        ] {
            peer.to_link.send(f).unwrap_or_else(|e| panic!("{e}"));
        }
        for f in plc.encode(&Message::Trigger { seq: 7, part_id: 1 }) {
            peer.to_link.send(f).unwrap_or_else(|e| panic!("{e}"));
        }
        match next(&mut l).await {
            LinkEvent::Dropped(why) => assert!(why.contains("0x300") && why.contains("needs 7"), "{why}"),
            e => panic!("expected the short frame dropped, got {e:?}"),
        }
        assert!(matches!(next(&mut l).await, LinkEvent::Message(Message::Trigger { seq: 7, part_id: 1 })));
        // The eye-in-hand trigger comes in segments (offset 6, which the
        // kernel filter of the daemon's end lets through).
        assert!(DAEMON_RECEIVES.contains(&6));
        let flange = PoseMm { x_mm: 1.0, y_mm: 2.0, z_mm: 3.0, qw: 1.0, qx: 0.0, qy: 0.0, qz: 0.0 };
        let at = Message::TriggerAt { seq: 8, part_id: 1, flange };
        for f in plc.encode(&at) {
            assert_eq!(f.id, DEFAULT_BASE_ID + 6);
            peer.to_link.send(f).unwrap_or_else(|e| panic!("{e}"));
        }
        match next(&mut l).await {
            LinkEvent::Message(m) => assert_eq!(m, at),
            e => panic!("expected the TriggerAt, got {e:?}"),
        }

        let mut rx = CanCodec::new(DEFAULT_BASE_ID, false, End::Plc);
        send_to(&l, Message::Ack { seq: 7 }, 2000);
        let f = frame(&mut peer).await;
        assert_eq!((f.id, f.data.clone()), (0x303, vec![7, 0, 0, 0, 1]), "documented Ack layout");
        assert_eq!(rx.push(&f), Ok(Some(Message::Ack { seq: 7 })));
        send_to(&l, result(7), 2000);
        let (m, n) = message(&mut peer, &mut rx).await;
        assert_eq!((m, n), (result(7), 11), "an OK result is 52 bytes = 11 segments");
        // Past its deadline: reported, never sent.
        send_to(&l, result(8), 999);
        assert!(matches!(next(&mut l).await, LinkEvent::Expired(Message::Result(r)) if r.seq == 8));
        send_to(&l, Message::Heartbeat { counter: 3 }, 2000);
        let f = frame(&mut peer).await;
        assert_eq!(f.id, 0x302, "the next frame is the heartbeat, nothing of the expired result: {f:?}");
        // Time moves: the same deadline is fine before, expired after.
        l.clock.0.store(5000, Ordering::Relaxed);
        send_to(&l, Message::Heartbeat { counter: 4 }, 4999);
        assert!(matches!(next(&mut l).await, LinkEvent::Expired(Message::Heartbeat { counter: 4 })));
    }

    #[tokio::test]
    async fn fd_every_message_is_one_frame() {
        let (bus, mut peer) = fake_bus();
        let mut l = start(vec![Ok(bus)], true, End::Daemon, 20);
        assert!(matches!(next(&mut l).await, LinkEvent::Up(_)));
        let plc = CanCodec::new(DEFAULT_BASE_ID, true, End::Plc);
        for f in plc.encode(&Message::Trigger { seq: 9, part_id: 2 }) {
            assert_eq!(f.id, 0x308);
            peer.to_link.send(f).unwrap_or_else(|e| panic!("{e}"));
        }
        assert!(matches!(next(&mut l).await, LinkEvent::Message(Message::Trigger { seq: 9, part_id: 2 })));
        let mut rx = CanCodec::new(DEFAULT_BASE_ID, true, End::Plc);
        let fault = Message::Fault { seq: 9, code: FaultCode::Camera, text: "x".repeat(90) };
        for m in [result(9), fault] {
            send_to(&l, m.clone(), 2000);
            let (got, n) = message(&mut peer, &mut rx).await;
            assert_eq!(n, 1, "one FD frame per message");
            match (&m, got) {
                (Message::Fault { .. }, Message::Fault { text, .. }) => assert_eq!(text.len(), 40, "cut to fit"),
                (m, got) => assert_eq!(&got, m),
            }
        }
    }

    #[tokio::test]
    async fn down_reported_once_then_reopened_and_torn_transfers_discarded() {
        let (bus1, peer1) = fake_bus();
        let (bus2, mut peer2) = fake_bus();
        let opens = vec![
            Err(CanLinkError::Down { iface: "fake0".into() }),
            Err(CanLinkError::Down { iface: "fake0".into() }),
            Ok(bus1),
            Ok(bus2),
        ];
        let mut l = start(opens, false, End::Plc, 300);
        match next(&mut l).await {
            LinkEvent::Down(why) => assert!(why.contains("cannot open fake CAN") && why.contains("is down"), "{why}"),
            e => panic!("{e:?}"),
        }
        // While it cannot open: what is queued is dropped, not kept for later.
        send_to(&l, Message::Trigger { seq: 1, part_id: 1 }, u64::MAX);
        assert!(matches!(next(&mut l).await, LinkEvent::Expired(Message::Trigger { seq: 1, .. })));
        // The second failed attempt is not reported again.
        assert!(matches!(next(&mut l).await, LinkEvent::Up(_)));
        // Half a result, then the interface goes away.
        let daemon = CanCodec::new(DEFAULT_BASE_ID, false, End::Daemon);
        let frames = daemon.encode(&result(5));
        for f in &frames[..4] {
            peer1.to_link.send(f.clone()).unwrap_or_else(|e| panic!("{e}"));
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
        drop(peer1);
        match next(&mut l).await {
            LinkEvent::Down(why) => assert!(why.contains("read error") && why.contains("fake0 went down"), "{why}"),
            e => panic!("{e:?}"),
        }
        assert!(matches!(next(&mut l).await, LinkEvent::Up(_)));
        // The rest of the torn transfer is dropped; the next whole one arrives,
        // with foreign traffic in between.
        for f in &frames[4..] {
            peer2.to_link.send(f.clone()).unwrap_or_else(|e| panic!("{e}"));
        }
        for (i, f) in daemon.encode(&result(6)).into_iter().enumerate() {
            peer2.to_link.send(CanFrame { id: 0x100 + i as u16, data: vec![0; 8], fd: false }).unwrap_or_default();
            peer2.to_link.send(f).unwrap_or_else(|e| panic!("{e}"));
        }
        loop {
            match next(&mut l).await {
                LinkEvent::Dropped(why) => assert!(why.contains("segment"), "{why}"),
                LinkEvent::Message(m) => {
                    assert_eq!(m, result(6));
                    break;
                }
                e => panic!("{e:?}"),
            }
        }
        // The PLC's end sends triggers and heartbeats at their offsets.
        send_to(&l, Message::Trigger { seq: 0x0A0B0C0D, part_id: 0x0102 }, u64::MAX);
        send_to(&l, Message::Heartbeat { counter: 1 }, u64::MAX);
        let t = frame(&mut peer2).await;
        assert_eq!((t.id, t.data), (0x300, vec![0x0D, 0x0C, 0x0B, 0x0A, 0x02, 0x01, 1, 0]));
        assert_eq!(frame(&mut peer2).await.id, 0x301);
    }

    #[tokio::test]
    async fn a_failing_send_takes_the_link_down_and_reports_the_message() {
        let (bus1, peer1) = fake_bus();
        let (bus2, _peer2) = fake_bus();
        let mut l = start(vec![Ok(bus1), Ok(bus2)], false, End::Daemon, 20);
        assert!(matches!(next(&mut l).await, LinkEvent::Up(_)));
        let Peer { to_link: _keep, from_link } = peer1;
        drop(from_link);
        send_to(&l, Message::Ack { seq: 3 }, u64::MAX);
        assert!(matches!(next(&mut l).await, LinkEvent::Expired(Message::Ack { seq: 3 })));
        match next(&mut l).await {
            LinkEvent::Down(why) => assert!(why.contains("write error") && why.contains("removed"), "{why}"),
            e => panic!("{e:?}"),
        }
        assert!(matches!(next(&mut l).await, LinkEvent::Up(_)));
    }

    #[tokio::test]
    async fn the_plc_bridge_speaks_serial_framing_inside_and_can_outside() {
        let (bus, mut peer) = fake_bus();
        let mut port = bridge(FakeOpener(vec![Ok(bus)].into()), (DEFAULT_BASE_ID, false));
        port.write_all(&encode_frame(&Message::Trigger { seq: 42, part_id: 3 })).await.expect("write the trigger");
        let mut daemon = CanCodec::new(DEFAULT_BASE_ID, false, End::Daemon);
        let f = frame(&mut peer).await;
        assert_eq!(daemon.push(&f), Ok(Some(Message::Trigger { seq: 42, part_id: 3 })));
        for f in daemon.encode(&result(42)) {
            peer.to_link.send(f).unwrap_or_else(|e| panic!("{e}"));
        }
        let mut dec = FrameDecoder::new();
        let mut buf = [0u8; 256];
        let got = loop {
            let n = tokio::time::timeout(Duration::from_secs(5), port.read(&mut buf))
                .await
                .unwrap_or_else(|e| panic!("{e}"))
                .unwrap_or_else(|e| panic!("{e}"));
            if let Some(m) = dec.push(&buf[..n]).into_iter().flatten().next() {
                break m;
            }
        };
        assert_eq!(got, result(42));
    }

    #[test]
    fn open_errors_name_the_interface_and_the_fix() {
        let mut o = SocketOpener { iface: "nosuchcan9".into(), base: 0x300, fd: false, end: End::Daemon };
        let e = o.open().err().map(|e| e.to_string()).unwrap_or_default();
        // On a kernel without CAN the sysfs check or the socket names the problem.
        assert!(e.contains("nosuchcan9"), "{e}");
        assert!(e.contains("not found") || e.contains("AF_CAN"), "{e}");
        let e = CanLinkError::Socket { iface: "can0".into(), source: io::Error::from_raw_os_error(libc::EAFNOSUPPORT) };
        assert!(e.to_string().contains("RestrictAddressFamilies") && e.to_string().contains("can0"), "{e}");
        let e = CanLinkError::NotFd { iface: "can1".into(), mtu: 16 };
        assert!(e.to_string().contains("link.can_fd = false"), "{e}");
        o.base = 0x7F8;
        let e = o.open().err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("link.can_base_id = 0x7f8"), "{e}");
        let lo = SocketOpener { iface: "lo".into(), base: 0x300, fd: false, end: End::Daemon };
        if Path::new("/sys/class/net/lo").exists() {
            let e = lo.check_interface().err().map(|e| e.to_string()).unwrap_or_default();
            assert!(e.contains("lo is not a CAN interface"), "{e}");
        }
    }
}
