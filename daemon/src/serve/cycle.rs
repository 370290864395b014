//! The cycle state machine, sans IO: events in, actions out, time passed
//! in as a number.
//!
//! The daemon's guarantees live here, where a test can check them without a
//! port, a camera or a clock: exactly one `Result` per trigger, carrying the
//! trigger's `seq`; a pose only with `Status::Ok`; nothing late (a stage past
//! its deadline ends the cycle with `Fault(Timeout)` or `Fault(Camera)` and
//! the worker's eventual result for it is discarded); a pose never sent
//! twice (a repeated `seq` is acknowledged but not answered again with a
//! pose); heartbeats out on schedule and link-lost when the PLC's stop; a
//! trigger that comes while the worker still stops a timed-out cycle waits
//! for it (Busy only if that outlasts the new trigger's capture deadline). The
//! async shell (`run.rs`) only moves bytes and frames between this and the
//! world, so a test of this file is a test of the daemon's behaviour.

use std::collections::{BTreeSet, VecDeque};

use zerobp_protocol::{FaultCode, Message, NoPickReason, PickResult, PoseMm, Status, wire_text};

/// Milliseconds on the daemon's monotonic clock.
pub type Millis = u64;

/// The clock the shell reads; tests use a fake.
pub trait Clock: Send + Sync {
    fn now_ms(&self) -> Millis;
}

/// The process's monotonic clock, from its start.
#[derive(Debug)]
pub struct MonotonicClock(std::time::Instant);

impl Default for MonotonicClock {
    fn default() -> Self {
        Self(std::time::Instant::now())
    }
}

impl Clock for MonotonicClock {
    fn now_ms(&self) -> Millis {
        self.0.elapsed().as_millis() as Millis
    }
}

/// Deadlines and intervals.
#[derive(Debug, Clone, Copy)]
pub struct Timing {
    pub budget_ms: Millis,
    pub capture_ms: Millis,
    pub estimate_ms: Millis,
    pub reply_ms: Millis,
    pub heartbeat_interval_ms: Millis,
    pub heartbeat_timeout_ms: Millis,
}

/// What a reload did.
/// (Sent by the worker when a reload was applied.)
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReloadReport {
    pub known: BTreeSet<u16>,
    /// (part id, model) now served by a new model.
    pub changed: Vec<(u16, String)>,
    pub removed: Vec<u16>,
    /// Problems; the affected parts keep what they had.
    pub errors: Vec<String>,
}

/// What the worker reports about a cycle.
#[derive(Debug, Clone, PartialEq)]
pub enum WorkerReport {
    /// The frame is captured; estimation starts.
    Captured { seq: u32 },
    /// The capture failed (`text` says why).
    CaptureFailed { seq: u32, text: String },
    /// The cycle's outcome.
    Done { seq: u32, outcome: Outcome },
    /// The installed parts were re-read: the part ids now served.
    Reloaded(ReloadReport),
}

/// The estimator's verdict on a cycle.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Pick { grasp: PoseMm, score: f32, candidates: u16 },
    NoPick { reason: NoPickReason, candidates: u16, text: String },
    Fault { code: FaultCode, text: String },
}

/// What an [`Outcome`] puts in the Result (and the Fault text).
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    pub status: Status,
    pub grasp: Option<PoseMm>,
    pub score: f32,
    pub candidates: u16,
    pub text: String,
}

impl Outcome {
    /// The Result's fields: a grasp and a score only with a pick.
    pub fn reply(self) -> Reply {
        match self {
            Outcome::Pick { grasp, score, candidates } => {
                Reply { status: Status::Ok, grasp: Some(grasp), score, candidates, text: String::new() }
            }
            Outcome::NoPick { reason, candidates, text } => {
                Reply { status: Status::NoPick(reason), grasp: None, score: 0.0, candidates, text }
            }
            Outcome::Fault { code, text } => {
                Reply { status: Status::Fault(code), grasp: None, score: 0.0, candidates: 0, text }
            }
        }
    }
}

/// An input to the controller.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    /// A message decoded from the link.
    Received(Message),
    /// The link (re)opened or closed.
    LinkUp,
    LinkDown,
    Worker(WorkerReport),
    /// Time passed; deadlines and heartbeats are checked.
    Tick,
}

/// What the shell must do.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Send on the link; drop it unsent after `expires_ms`.
    Send { msg: Message, expires_ms: Millis },
    /// Start a cycle on the worker; `flange` is the flange pose the
    /// trigger carried (eye-in-hand, [`Message::TriggerAt`]).
    StartCycle { seq: u32, part_id: u16, flange: Option<PoseMm> },
    /// The cycle `seq` is over (timed out): the worker should stop it.
    Cancel { seq: u32 },
    /// An operator-level event to log and show in STATUS=.
    Event(Event),
}

#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    CycleDone {
        seq: u32,
        part_id: u16,
        status: Status,
        cycle_ms: Millis,
        /// Trigger to frame captured (`None`: the capture never finished).
        /// The rest of `cycle_ms` is vision.
        capture_ms: Option<Millis>,
        candidates: u16,
        score: f32,
        text: String,
    },
    LinkLost {
        silent_ms: Millis,
    },
    LinkRestored,
    LateResultDiscarded {
        seq: u32,
    },
    Reloaded(ReloadReport),
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Stage {
    /// Triggered while the worker still stops a timed-out cycle: the
    /// cycle starts once the worker reports that one finished.
    Queued,
    Capture,
    Estimate,
}

#[derive(Debug, Clone, Copy)]
struct Running {
    seq: u32,
    part_id: u16,
    flange: Option<PoseMm>,
    started_ms: Millis,
    /// When the frame was captured.
    captured_at_ms: Option<Millis>,
    stage: Stage,
    stage_deadline_ms: Millis,
}

/// Counters for STATUS= and the fault matrix.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    pub triggers: u64,
    pub ok: u64,
    pub no_pick: u64,
    pub faults: u64,
    pub busy: u64,
    pub duplicates: u64,
    pub late_discarded: u64,
}

/// How many seqs answered with a pose are remembered to recognise a
/// repeated trigger.
const REMEMBERED: usize = 256;

/// The controller. See the module doc for its guarantees.
#[derive(Debug)]
pub struct Controller {
    timing: Timing,
    known_parts: BTreeSet<u16>,
    running: Option<Running>,
    /// A cancelled cycle the worker has not reported done yet: the worker
    /// is busy with it.
    worker_busy_with: Option<(u32, Millis)>,
    answered: VecDeque<u32>,
    hb_counter: u32,
    next_hb_ms: Millis,
    last_heard_ms: Millis,
    link_lost: bool,
    pub counters: Counters,
}

impl Controller {
    pub fn new(timing: Timing, known_parts: BTreeSet<u16>, now: Millis) -> Self {
        Self {
            timing,
            known_parts,
            running: None,
            worker_busy_with: None,
            answered: VecDeque::new(),
            hb_counter: 0,
            next_hb_ms: now,
            last_heard_ms: now,
            link_lost: false,
            counters: Counters::default(),
        }
    }

    pub fn link_lost(&self) -> bool {
        self.link_lost
    }

    /// Healthy = able to serve the next trigger soon: no worker stuck on a
    /// cancelled cycle for longer than a whole extra budget. The watchdog
    /// is fed only while this holds, so a wedged estimator gets the
    /// service restarted.
    pub fn healthy(&self, now: Millis) -> bool {
        match self.worker_busy_with {
            Some((_, since)) => now.saturating_sub(since) <= self.timing.budget_ms,
            None => match self.running {
                Some(r) => now.saturating_sub(r.started_ms) <= 2 * self.timing.budget_ms,
                None => true,
            },
        }
    }

    /// The next time something is due, for the shell's sleep.
    pub fn next_due(&self) -> Millis {
        let mut due = self.next_hb_ms;
        if let Some(r) = self.running {
            due = due.min(r.stage_deadline_ms);
        }
        if !self.link_lost {
            due = due.min(self.last_heard_ms + self.timing.heartbeat_timeout_ms);
        }
        due
    }

    pub fn handle(&mut self, now: Millis, input: Input) -> Vec<Action> {
        let mut out = Vec::new();
        match input {
            Input::Received(msg) => self.on_message(now, msg, &mut out),
            Input::LinkUp => {
                // Fresh port: the PLC gets a heartbeat at once.
                self.next_hb_ms = now;
            }
            Input::LinkDown => {}
            Input::Worker(r) => self.on_worker(now, r, &mut out),
            Input::Tick => {}
        }
        self.on_time(now, &mut out);
        out
    }

    fn send(&self, now: Millis, msg: Message, out: &mut Vec<Action>) {
        out.push(Action::Send { msg, expires_ms: now + self.timing.reply_ms });
    }

    fn on_message(&mut self, now: Millis, msg: Message, out: &mut Vec<Action>) {
        self.last_heard_ms = now;
        if self.link_lost {
            self.link_lost = false;
            out.push(Action::Event(Event::LinkRestored));
        }
        let Some((seq, part_id, flange)) = msg.trigger() else { return };
        self.counters.triggers += 1;
        self.send(now, Message::Ack { seq }, out);
        if self.running.is_some_and(|r| r.seq == seq) {
            // The PLC repeated a trigger we are working on: the Ack is enough.
            return;
        }
        let refuse = |s: &mut Self, status: Status, text: String, out: &mut Vec<Action>| {
            s.reply(now, seq, part_id, (now, None), status, None, 0.0, 0, text, out);
        };
        if self.answered.contains(&seq) {
            self.counters.duplicates += 1;
            let text = format!("seq {seq} was already answered with a pose");
            refuse(self, Status::NoPick(NoPickReason::DuplicateTrigger), text, out);
        } else if let Some(r) = self.running {
            self.counters.busy += 1;
            refuse(self, Status::Fault(FaultCode::Busy), format!("cycle {} is still running", r.seq), out);
        } else if !self.known_parts.contains(&part_id) {
            refuse(
                self,
                Status::NoPick(NoPickReason::UnknownPart),
                format!("part {part_id} is not configured ([parts] in the config)"),
                out,
            );
        } else {
            // The worker may still be stopping a timed-out cycle (it stops
            // between registrations): the trigger waits for it rather than
            // being refused, and its deadlines count from the trigger all
            // the same.
            let stage = if self.worker_busy_with.is_some() { Stage::Queued } else { Stage::Capture };
            self.running = Some(Running {
                seq,
                part_id,
                flange,
                started_ms: now,
                captured_at_ms: None,
                stage,
                stage_deadline_ms: now + self.timing.capture_ms.min(self.timing.budget_ms),
            });
            if stage == Stage::Capture {
                out.push(Action::StartCycle { seq, part_id, flange });
            }
        }
    }

    fn on_worker(&mut self, now: Millis, r: WorkerReport, out: &mut Vec<Action>) {
        if let WorkerReport::Reloaded(report) = r {
            self.known_parts = report.known.clone();
            out.push(Action::Event(Event::Reloaded(report)));
            return;
        }
        let seq = match &r {
            WorkerReport::Captured { seq }
            | WorkerReport::CaptureFailed { seq, .. }
            | WorkerReport::Done { seq, .. } => *seq,
            WorkerReport::Reloaded(_) => return,
        };
        let finished = !matches!(r, WorkerReport::Captured { .. });
        // While the worker stops a timed-out cycle, every report of its seq
        // is that cycle's (a retry of the seq waits, queued, until it ends).
        let stopping = self.worker_busy_with.is_some_and(|(s, _)| s == seq);
        let Some(run) = self.running.filter(|run| run.seq == seq && !stopping) else {
            // A report for a cycle that already ended: discard, never send.
            if finished {
                if stopping {
                    self.worker_busy_with = None;
                    // The worker is free: a trigger waiting for it starts.
                    if let Some(q) = self.running.filter(|q| q.stage == Stage::Queued) {
                        self.running = Some(Running { stage: Stage::Capture, ..q });
                        out.push(Action::StartCycle { seq: q.seq, part_id: q.part_id, flange: q.flange });
                    }
                }
                self.counters.late_discarded += 1;
                out.push(Action::Event(Event::LateResultDiscarded { seq }));
            }
            return;
        };
        match r {
            WorkerReport::Captured { .. } => {
                let end = run.started_ms + self.timing.budget_ms.saturating_sub(self.timing.reply_ms);
                let deadline = (now + self.timing.estimate_ms).min(end);
                self.running = Some(Running {
                    stage: Stage::Estimate,
                    stage_deadline_ms: deadline,
                    captured_at_ms: Some(now),
                    ..run
                });
            }
            WorkerReport::Reloaded(_) => {}
            WorkerReport::CaptureFailed { text, .. } => {
                self.running = None;
                self.reply(
                    now,
                    seq,
                    run.part_id,
                    (run.started_ms, run.captured_at_ms),
                    Status::Fault(FaultCode::Camera),
                    None,
                    0.0,
                    0,
                    text,
                    out,
                );
            }
            WorkerReport::Done { outcome, .. } => {
                self.running = None;
                let Reply { status, grasp, score, candidates: cands, text } = outcome.reply();
                self.reply(
                    now,
                    seq,
                    run.part_id,
                    (run.started_ms, run.captured_at_ms),
                    status,
                    grasp,
                    score,
                    cands,
                    text,
                    out,
                );
            }
        }
    }

    fn on_time(&mut self, now: Millis, out: &mut Vec<Action>) {
        if let Some(run) = self.running.filter(|r| now >= r.stage_deadline_ms) {
            self.running = None;
            if run.stage == Stage::Queued {
                // Never started: nothing to cancel.
                self.counters.busy += 1;
            } else {
                self.worker_busy_with = Some((run.seq, now));
                out.push(Action::Cancel { seq: run.seq });
            }
            let (status, text) = match run.stage {
                Stage::Queued => (
                    Status::Fault(FaultCode::Busy),
                    format!(
                        "the timed-out cycle {} was still stopping {} ms after this trigger",
                        self.worker_busy_with.map_or(0, |(s, _)| s),
                        now - run.started_ms
                    ),
                ),
                Stage::Capture => {
                    (Status::Fault(FaultCode::Camera), format!("capture timed out after {} ms", now - run.started_ms))
                }
                Stage::Estimate => (
                    Status::Fault(FaultCode::Timeout),
                    format!("estimate missed its deadline ({} ms into the cycle)", now - run.started_ms),
                ),
            };
            self.reply(
                now,
                run.seq,
                run.part_id,
                (run.started_ms, run.captured_at_ms),
                status,
                None,
                0.0,
                0,
                text,
                out,
            );
        }
        if now >= self.next_hb_ms {
            self.hb_counter = self.hb_counter.wrapping_add(1);
            self.send(now, Message::Heartbeat { counter: self.hb_counter }, out);
            // Catch up without bursts after a stall.
            self.next_hb_ms = (self.next_hb_ms + self.timing.heartbeat_interval_ms).max(now + 1);
        }
        let silent = now.saturating_sub(self.last_heard_ms);
        if !self.link_lost && silent > self.timing.heartbeat_timeout_ms {
            self.link_lost = true;
            out.push(Action::Event(Event::LinkLost { silent_ms: silent }));
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn reply(
        &mut self,
        now: Millis,
        seq: u32,
        part_id: u16,
        (started_ms, captured_at_ms): (Millis, Option<Millis>),
        status: Status,
        grasp: Option<PoseMm>,
        score: f32,
        candidates: u16,
        text: String,
        out: &mut Vec<Action>,
    ) {
        // The one place a Result is built: a grasp only with Ok.
        let grasp = if status == Status::Ok { grasp } else { None };
        let status = if status == Status::Ok && grasp.is_none() { Status::Fault(FaultCode::Internal) } else { status };
        let cycle_ms = now.saturating_sub(started_ms);
        // Only seqs answered with a pose are remembered: retrying a seq that
        // got NoPick or a fault is fine, a second pose for one is not.
        if status == Status::Ok {
            self.answered.push_back(seq);
            if self.answered.len() > REMEMBERED {
                self.answered.pop_front();
            }
        }
        match status {
            Status::Ok => self.counters.ok += 1,
            Status::NoPick(_) => self.counters.no_pick += 1,
            Status::Fault(_) => self.counters.faults += 1,
        }
        let result = PickResult {
            seq,
            part_id,
            status,
            grasp,
            score,
            candidates,
            cycle_ms: cycle_ms.min(u32::MAX as u64) as u32,
        };
        // The explanation first: the Result is always a cycle's last word.
        if let Status::Fault(code) = status {
            self.send(now, Message::Fault { seq, code, text: wire_text(&text) }, out);
        }
        self.send(now, Message::Result(result), out);
        let capture_ms = captured_at_ms.map(|t| t.saturating_sub(started_ms));
        out.push(Action::Event(Event::CycleDone {
            seq,
            part_id,
            status,
            cycle_ms,
            capture_ms,
            candidates,
            score,
            text,
        }));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn timing() -> Timing {
        Timing {
            budget_ms: 1000,
            capture_ms: 300,
            estimate_ms: 600,
            reply_ms: 50,
            heartbeat_interval_ms: 200,
            heartbeat_timeout_ms: 700,
        }
    }

    fn ctl() -> Controller {
        Controller::new(timing(), BTreeSet::from([1, 2]), 0)
    }

    fn results(actions: &[Action]) -> Vec<PickResult> {
        actions
            .iter()
            .filter_map(|a| match a {
                Action::Send { msg: Message::Result(r), .. } => Some(r.clone()),
                _ => None,
            })
            .collect()
    }

    fn pick() -> Outcome {
        Outcome::Pick {
            grasp: PoseMm { x_mm: 1.0, y_mm: 2.0, z_mm: 3.0, qw: 1.0, qx: 0.0, qy: 0.0, qz: 0.0 },
            score: 0.9,
            candidates: 3,
        }
    }

    #[test]
    fn a_trigger_at_hands_its_flange_pose_to_the_cycle_even_when_it_waits() {
        let flange = PoseMm { x_mm: 350.0, y_mm: 0.0, z_mm: 640.0, qw: 0.0, qx: 1.0, qy: 0.0, qz: 0.0 };
        let mut c = ctl();
        let a = c.handle(0, Input::Received(Message::TriggerAt { seq: 1, part_id: 1, flange }));
        assert!(a.contains(&Action::Send { msg: Message::Ack { seq: 1 }, expires_ms: 50 }));
        assert!(a.contains(&Action::StartCycle { seq: 1, part_id: 1, flange: Some(flange) }), "{a:?}");
        // It times out in estimation; the next TriggerAt waits for the worker
        // to stop and then starts with its own flange pose.
        c.handle(10, Input::Worker(WorkerReport::Captured { seq: 1 }));
        c.handle(700, Input::Tick);
        let moved = PoseMm { x_mm: 360.0, ..flange };
        let a = c.handle(750, Input::Received(Message::TriggerAt { seq: 2, part_id: 1, flange: moved }));
        assert!(!a.iter().any(|x| matches!(x, Action::StartCycle { .. })), "{a:?}");
        let a = c.handle(800, Input::Worker(WorkerReport::Done { seq: 1, outcome: pick() }));
        assert!(a.contains(&Action::StartCycle { seq: 2, part_id: 1, flange: Some(moved) }), "{a:?}");
        assert!(results(&a).is_empty(), "the late pose is not sent: {a:?}");
    }

    #[test]
    fn a_trigger_gets_ack_then_exactly_one_result_with_its_seq() {
        let mut c = ctl();
        let a = c.handle(10, Input::Received(Message::Trigger { seq: 42, part_id: 1 }));
        assert!(a.contains(&Action::Send { msg: Message::Ack { seq: 42 }, expires_ms: 60 }));
        assert!(a.contains(&Action::StartCycle { seq: 42, part_id: 1, flange: None }));
        assert!(
            c.handle(100, Input::Worker(WorkerReport::Captured { seq: 42 }))
                .iter()
                .all(|a| results(std::slice::from_ref(a)).is_empty())
        );
        let a = c.handle(500, Input::Worker(WorkerReport::Done { seq: 42, outcome: pick() }));
        let r = results(&a);
        assert_eq!(r.len(), 1);
        assert_eq!((r[0].seq, r[0].status, r[0].cycle_ms), (42, Status::Ok, 490));
        assert!(r[0].grasp.is_some());
        // The capture (10 → 100) is reported apart from the vision.
        let done = a.iter().find_map(|x| match x {
            Action::Event(Event::CycleDone { cycle_ms, capture_ms, .. }) => Some((*cycle_ms, *capture_ms)),
            _ => None,
        });
        assert_eq!(done, Some((490, Some(90))));
        // Nothing more for 42, ever.
        let a = c.handle(600, Input::Worker(WorkerReport::Done { seq: 42, outcome: pick() }));
        assert!(results(&a).is_empty());
        assert_eq!(c.counters.late_discarded, 1);
    }

    #[test]
    fn a_late_estimate_is_a_timeout_and_its_result_is_discarded() {
        let mut c = ctl();
        c.handle(0, Input::Received(Message::Trigger { seq: 1, part_id: 1 }));
        c.handle(100, Input::Worker(WorkerReport::Captured { seq: 1 }));
        // Estimate deadline: 100 + 600 = 700.
        assert!(results(&c.handle(699, Input::Tick)).is_empty());
        let a = c.handle(700, Input::Tick);
        assert!(a.contains(&Action::Cancel { seq: 1 }));
        let r = results(&a);
        assert_eq!((r.len(), r[0].status, r[0].grasp), (1, Status::Fault(FaultCode::Timeout), None));
        // While the worker is still stopping, a new trigger is acknowledged
        // and waits (no Busy)…
        let a = c.handle(750, Input::Received(Message::Trigger { seq: 2, part_id: 1 }));
        assert!(results(&a).is_empty() && a.contains(&Action::Send { msg: Message::Ack { seq: 2 }, expires_ms: 800 }));
        assert!(!a.iter().any(|x| matches!(x, Action::StartCycle { .. })));
        // …the late pose is dropped, and the waiting trigger's cycle starts.
        let a = c.handle(800, Input::Worker(WorkerReport::Done { seq: 1, outcome: pick() }));
        assert!(results(&a).is_empty() && a.contains(&Action::StartCycle { seq: 2, part_id: 1, flange: None }));
        c.handle(850, Input::Worker(WorkerReport::Captured { seq: 2 }));
        let r = results(&c.handle(900, Input::Worker(WorkerReport::Done { seq: 2, outcome: pick() })));
        // Its cycle time counts from its trigger.
        assert_eq!((r.len(), r[0].seq, r[0].status, r[0].cycle_ms), (1, 2, Status::Ok, 150));
        let a = c.handle(910, Input::Received(Message::Trigger { seq: 3, part_id: 1 }));
        assert!(a.contains(&Action::StartCycle { seq: 3, part_id: 1, flange: None }));
    }

    #[test]
    fn a_trigger_waiting_for_a_stopping_cycle_is_busy_only_at_its_capture_deadline() {
        let mut c = ctl();
        c.handle(0, Input::Received(Message::Trigger { seq: 1, part_id: 1 }));
        c.handle(100, Input::Worker(WorkerReport::Captured { seq: 1 }));
        c.handle(700, Input::Tick); // Fault(Timeout), the worker goes on stopping
        c.handle(750, Input::Received(Message::Trigger { seq: 2, part_id: 1 }));
        // A second trigger while one waits is refused at once.
        let r = results(&c.handle(760, Input::Received(Message::Trigger { seq: 3, part_id: 1 })));
        assert_eq!((r[0].seq, r[0].status), (3, Status::Fault(FaultCode::Busy)));
        // Capture deadline of seq 2: 750 + 300.
        assert!(results(&c.handle(1049, Input::Tick)).is_empty());
        let a = c.handle(1050, Input::Tick);
        let r = results(&a);
        assert_eq!((r.len(), r[0].seq, r[0].status), (1, 2, Status::Fault(FaultCode::Busy)));
        assert!(!a.iter().any(|x| matches!(x, Action::Cancel { .. })), "seq 2 never started: {a:?}");
        // The stuck cycle ends at last: nothing starts, nothing is sent.
        let a = c.handle(1200, Input::Worker(WorkerReport::Done { seq: 1, outcome: pick() }));
        assert!(results(&a).is_empty() && !a.iter().any(|x| matches!(x, Action::StartCycle { .. })));
        let a = c.handle(1210, Input::Received(Message::Trigger { seq: 4, part_id: 1 }));
        assert!(a.contains(&Action::StartCycle { seq: 4, part_id: 1, flange: None }));
    }

    #[test]
    fn a_retried_seq_waits_for_its_timed_out_namesake() {
        // Capture timed out; the PLC retries the same seq (allowed after a
        // fault) while the worker still holds the old capture.
        let mut c = ctl();
        c.handle(0, Input::Received(Message::Trigger { seq: 7, part_id: 1 }));
        assert_eq!(results(&c.handle(300, Input::Tick))[0].status, Status::Fault(FaultCode::Camera));
        let a = c.handle(320, Input::Received(Message::Trigger { seq: 7, part_id: 1 }));
        assert!(results(&a).is_empty() && !a.iter().any(|x| matches!(x, Action::StartCycle { .. })));
        // The old cycle's late capture and its end are the old cycle's, not the retry's.
        let a = c.handle(350, Input::Worker(WorkerReport::Captured { seq: 7 }));
        assert!(results(&a).is_empty() && !a.iter().any(|x| matches!(x, Action::StartCycle { .. })), "{a:?}");
        let a = c.handle(360, Input::Worker(WorkerReport::Done { seq: 7, outcome: pick() }));
        assert!(results(&a).is_empty() && a.contains(&Action::StartCycle { seq: 7, part_id: 1, flange: None }));
        c.handle(400, Input::Worker(WorkerReport::Captured { seq: 7 }));
        let r = results(&c.handle(500, Input::Worker(WorkerReport::Done { seq: 7, outcome: pick() })));
        assert_eq!((r.len(), r[0].status, r[0].cycle_ms), (1, Status::Ok, 180));
        assert_eq!(c.counters.late_discarded, 1);
    }

    #[test]
    fn the_estimate_deadline_is_capped_by_the_budget() {
        let mut c = Controller::new(Timing { estimate_ms: 900, ..timing() }, BTreeSet::from([1]), 0);
        c.handle(0, Input::Received(Message::Trigger { seq: 1, part_id: 1 }));
        c.handle(290, Input::Worker(WorkerReport::Captured { seq: 1 }));
        // 290 + 900 = 1190, but the budget 1000 − reply 50 ends it at 950.
        assert!(results(&c.handle(949, Input::Tick)).is_empty());
        let r = results(&c.handle(950, Input::Tick));
        assert_eq!(r[0].status, Status::Fault(FaultCode::Timeout));
        assert!(r[0].cycle_ms + 50 <= 1000);
    }

    #[test]
    fn capture_timeout_and_failure_are_camera_faults() {
        let mut c = ctl();
        c.handle(0, Input::Received(Message::Trigger { seq: 5, part_id: 2 }));
        let r = results(&c.handle(300, Input::Tick));
        assert_eq!(r[0].status, Status::Fault(FaultCode::Camera));
        c.handle(310, Input::Worker(WorkerReport::CaptureFailed { seq: 5, text: "late".into() }));
        let mut c = ctl();
        c.handle(0, Input::Received(Message::Trigger { seq: 6, part_id: 2 }));
        let a = c.handle(20, Input::Worker(WorkerReport::CaptureFailed { seq: 6, text: "exit code 3".into() }));
        assert_eq!(results(&a)[0].status, Status::Fault(FaultCode::Camera));
        assert!(a.iter().any(
            |x| matches!(x, Action::Send { msg: Message::Fault { seq: 6, text, .. }, .. } if text == "exit code 3")
        ));
    }

    #[test]
    fn repeated_seq_never_gets_a_second_pose() {
        let mut c = ctl();
        c.handle(0, Input::Received(Message::Trigger { seq: 9, part_id: 1 }));
        // Repeated while running: Ack only.
        let a = c.handle(5, Input::Received(Message::Trigger { seq: 9, part_id: 1 }));
        assert!(
            results(&a).is_empty() && a.iter().any(|x| matches!(x, Action::Send { msg: Message::Ack { seq: 9 }, .. }))
        );
        c.handle(10, Input::Worker(WorkerReport::Captured { seq: 9 }));
        assert_eq!(
            results(&c.handle(20, Input::Worker(WorkerReport::Done { seq: 9, outcome: pick() })))[0].status,
            Status::Ok
        );
        let r = results(&c.handle(30, Input::Received(Message::Trigger { seq: 9, part_id: 1 })));
        assert_eq!((r[0].status, r[0].grasp), (Status::NoPick(NoPickReason::DuplicateTrigger), None));
    }

    #[test]
    fn unknown_part_and_busy_are_answered_at_once() {
        let mut c = ctl();
        let r = results(&c.handle(0, Input::Received(Message::Trigger { seq: 1, part_id: 99 })));
        assert_eq!(r[0].status, Status::NoPick(NoPickReason::UnknownPart));
        c.handle(1, Input::Received(Message::Trigger { seq: 2, part_id: 1 }));
        let r = results(&c.handle(2, Input::Received(Message::Trigger { seq: 3, part_id: 1 })));
        assert_eq!((r[0].seq, r[0].status), (3, Status::Fault(FaultCode::Busy)));
        c.handle(
            2,
            Input::Worker(WorkerReport::Reloaded(ReloadReport {
                known: BTreeSet::from([1, 2, 99]),
                ..Default::default()
            })),
        );
        c.handle(3, Input::Worker(WorkerReport::Done { seq: 2, outcome: pick() }));
        let a = c.handle(4, Input::Received(Message::Trigger { seq: 4, part_id: 99 }));
        assert!(a.contains(&Action::StartCycle { seq: 4, part_id: 99, flange: None }));
    }

    #[test]
    fn heartbeats_go_out_on_schedule_and_silence_means_link_lost() {
        let mut c = ctl();
        let mut beats = 0;
        let mut lost_at = None;
        for t in (0..=2000).step_by(10) {
            let mut actions = Vec::new();
            if t <= 400 && t % 100 == 0 {
                actions.extend(c.handle(t, Input::Received(Message::Heartbeat { counter: t as u32 })));
            }
            actions.extend(c.handle(t, Input::Tick));
            for a in actions {
                match a {
                    Action::Send { msg: Message::Heartbeat { .. }, .. } => beats += 1,
                    Action::Event(Event::LinkLost { .. }) => lost_at = lost_at.or(Some(t)),
                    _ => {}
                }
            }
        }
        assert_eq!(beats, 11, "one per 200 ms over 0..=2000");
        assert_eq!(lost_at, Some(1110), "700 ms of silence after the last heartbeat at 400");
        assert!(c.link_lost());
        let a = c.handle(2010, Input::Received(Message::Heartbeat { counter: 1 }));
        assert!(a.contains(&Action::Event(Event::LinkRestored)));
    }

    #[test]
    fn a_worker_stuck_on_a_cancelled_cycle_makes_the_loop_unhealthy() {
        let mut c = ctl();
        c.handle(0, Input::Received(Message::Trigger { seq: 1, part_id: 1 }));
        c.handle(10, Input::Worker(WorkerReport::Captured { seq: 1 }));
        c.handle(610, Input::Tick); // timed out, worker still busy
        assert!(c.healthy(1610));
        assert!(!c.healthy(1611));
        c.handle(1700, Input::Worker(WorkerReport::Done { seq: 1, outcome: pick() }));
        assert!(c.healthy(1700));
    }

    #[test]
    fn every_trigger_gets_exactly_one_result_under_random_interleavings() {
        // A small deterministic fuzz of the state machine.
        let mut state = 0x1234_5678_u64;
        let mut rnd = |n: u64| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state % n
        };
        let mut c = ctl();
        let mut now = 0;
        let mut answered: std::collections::BTreeMap<u32, usize> = Default::default();
        let mut poses: std::collections::BTreeMap<u32, usize> = Default::default();
        let mut triggered = BTreeSet::new();
        let mut in_flight: Vec<u32> = Vec::new();
        for _ in 0..5000 {
            now += rnd(120);
            let input = match rnd(5) {
                0 | 1 => {
                    let seq = rnd(400) as u32;
                    triggered.insert(seq);
                    Input::Received(Message::Trigger { seq, part_id: 1 + rnd(3) as u16 })
                }
                2 if !in_flight.is_empty() => Input::Worker(WorkerReport::Captured { seq: in_flight[0] }),
                3 if !in_flight.is_empty() => {
                    let seq = in_flight.remove(0);
                    Input::Worker(WorkerReport::Done {
                        seq,
                        outcome: if rnd(2) == 0 {
                            pick()
                        } else {
                            Outcome::Fault { code: FaultCode::Model, text: "x".into() }
                        },
                    })
                }
                _ => Input::Tick,
            };
            for a in c.handle(now, input) {
                match a {
                    Action::StartCycle { seq, .. } => in_flight.push(seq),
                    Action::Send { msg: Message::Result(r), expires_ms } => {
                        assert!(expires_ms > now);
                        if r.status != Status::NoPick(NoPickReason::DuplicateTrigger) {
                            *answered.entry(r.seq).or_default() += 1;
                        }
                        if r.grasp.is_some() {
                            assert_eq!(r.status, Status::Ok);
                            *poses.entry(r.seq).or_default() += 1;
                        }
                    }
                    _ => {}
                }
            }
        }
        assert!(poses.values().all(|&n| n == 1), "a pose was sent twice");
        assert!(poses.len() > 50, "the fuzz should reach many picks: {}", poses.len());
        assert!(answered.keys().all(|s| triggered.contains(s)));
    }
}
