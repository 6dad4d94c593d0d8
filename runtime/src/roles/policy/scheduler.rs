//! The policy process's scheduler, as a state machine without I/O.
//!
//! It knows the batches in hand (the trainer's parameter sets and which of
//! their episode jobs are done: usually one; a worker host of `fgrl cluster`
//! queues the next part of a generation behind the one running, so that the
//! slots freed by its last episodes take the next part's at once), the
//! simulator links (seat, slots, which job each slot runs, whether an action
//! batch is out and since when) and the rules: who may join and on which
//! seat, how jobs are spread over free links, which jobs run again when a
//! link is lost, when a link has timed out, when a new trainer batch queues
//! and when it replaces the ones in hand, when a batch is done.
//!
//! It takes events, each with the time `now` (a [`Duration`] since any fixed
//! origin: the drivers pass a monotonic clock, the tests a fake one), and
//! returns what to do: a reply to send, action commands, links lost (with
//! their requeued jobs and whether to kill the process), returns to report.
//! It has no iceoryx2, no clock and prints nothing: the control thread and
//! the lanes (`super`) drive it and do the I/O. Its model is quinn-proto's
//! connection state machine.

use std::sync::Arc;
use std::time::Duration;

use fgrl_ipc::agent::AgentDecl;
use fgrl_ipc::protocol::{
    get_name, join_flags, join_status, slot_kind, version_refusal, ActHeader, EpisodeReturn,
    EpisodeTag, JoinReply, JoinRequest, ParamsHeader, Phase, SlotCommand, SlotReport, ANY_SEAT,
    MAX_LEVELS,
};
use fgrl_sim::EnvSpec;

/// What the scheduler knows of the run: fixed for the process's life.
pub(crate) struct RunRules {
    /// The run id, for messages.
    pub run_id: String,
    /// Seats of `fgrl launch`'s simulators (`0..simulators`).
    pub simulators: u32,
    /// Seats for simulators started by hand (after the launched ones).
    pub external_seats: u32,
    /// Policy lanes; seat `s` is served by lane `s mod lanes`.
    pub lanes: usize,
    /// How long an action batch may stay unanswered.
    pub sim_timeout: Duration,
    /// How long the run may go without a serving simulator (None: forever).
    pub sim_wait: Option<Duration>,
    /// Parameter count of each level of this policy.
    pub level_sizes: Vec<usize>,
    /// The agent simulators must declare.
    pub spec: EnvSpec,
    /// The morphology the run's config names, if any.
    pub morphology: Option<String>,
    /// How often the liveness of the links is checked.
    pub liveness_tick: Duration,
}

impl RunRules {
    fn seats(&self) -> u32 {
        self.simulators + self.external_seats
    }
}

/// A job of one of the batches in hand: the batch (its id, unique for the
/// process's life) and the job's index in it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct JobRef {
    /// The batch's id ([`KeptWork::id`]).
    pub work: u64,
    /// The job's index in its batch.
    pub index: usize,
}

/// One job of a lane's slot: which job of which batch it runs and the tag
/// its simulator echoes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub(crate) struct SlotJob {
    /// The job, `None` when the slot is idle.
    pub job: Option<JobRef>,
    /// The tag of its episode (set with its reset).
    pub tag: EpisodeTag,
}

impl SlotJob {
    /// Takes the job recorded for the slot and, with a reset, its tag.
    pub fn set(&mut self, cmd: SlotCommand, job: Option<JobRef>) {
        self.job = job;
        if cmd.kind == slot_kind::RESET {
            self.tag = cmd.tag;
        }
    }
}

/// A lane's view of one link's slots: their jobs and the batch epoch they
/// belong to. Each link follows the epoch itself (two busy links of one lane
/// must both forget a replaced batch's jobs).
#[derive(Clone, Debug)]
pub(crate) struct LaneSlots {
    /// The batch epoch the jobs belong to.
    pub epoch: u64,
    /// One per slot of the simulator.
    pub slots: Vec<SlotJob>,
}

impl LaneSlots {
    /// `n` idle slots of batch epoch `epoch`.
    pub fn new(n: usize, epoch: u64) -> Self {
        LaneSlots {
            epoch,
            slots: vec![SlotJob::default(); n],
        }
    }

    /// A replaced batch (a restarted trainer's, `epoch` bumped): the slots
    /// forget their jobs, so reports of its episodes are ignored.
    pub fn follow(&mut self, epoch: u64) {
        if self.epoch != epoch {
            self.epoch = epoch;
            for s in &mut self.slots {
                s.job = None;
            }
        }
    }

    /// Checks an observation batch's reports against the slots' jobs: a report
    /// of a slot without a job (an episode of a dropped batch) becomes idle;
    /// a report whose tag is not its slot's is an error (the link is broken).
    pub(crate) fn screen(&self, reports: &mut [SlotReport]) -> Result<(), String> {
        for (k, (rep, slot)) in reports.iter_mut().zip(&self.slots).enumerate() {
            if rep.kind == slot_kind::IDLE {
                continue;
            }
            if slot.job.is_none() {
                rep.kind = slot_kind::IDLE;
            } else if rep.tag != slot.tag {
                return Err(format!(
                    "slot {k} reports {:?}, expected {:?}",
                    rep.tag, slot.tag
                ));
            }
        }
        Ok(())
    }
}

/// What a slot's episode did with an observation ([`Scheduler::batch_done`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum SlotNext {
    /// No episode.
    Idle,
    /// The episode goes on: its actions are computed.
    Step,
    /// The episode ended with these returns.
    Finished(EpisodeReturn),
}

/// A batch a lane keeps beside its slots' jobs, so that it computes their
/// actions without the lock ([`Scheduler::keep_works`]).
#[derive(Clone, Debug)]
pub(crate) struct KeptWork {
    /// The batch's id in this process.
    pub id: u64,
    /// Its header.
    pub header: ParamsHeader,
    /// Its parameter sets.
    pub params: Arc<Vec<f32>>,
}

/// The batches of a link's jobs (one, or two while a part's last episodes
/// and the next part's first run side by side).
pub(crate) type KeptWorks = Vec<KeptWork>;

/// The kept batch of `job`, if the lane has it.
pub(crate) fn kept_of(kept: &[KeptWork], job: JobRef) -> Option<&KeptWork> {
    kept.iter().find(|k| k.id == job.work)
}

/// Batches the policy finished recently, remembered so that a resend of
/// one is known as a duplicate.
const RECENT_DONE: usize = 16;

/// A batch in hand.
struct Work {
    /// Unique for the process's life (slots name their batch by it).
    id: u64,
    header: ParamsHeader,
    /// Shared with the lanes, which compute without holding the lock.
    params: Arc<Vec<f32>>,
    next_job: usize,
    /// Jobs of lost simulators, run again before new ones (largest first, popped from the end).
    requeued: Vec<usize>,
    results: Vec<Option<EpisodeReturn>>,
    done: usize,
    /// Per job: sessions dropped in a row for a non-finite value in it.
    non_finite: Vec<u8>,
}

/// Sessions an episode job may lose to non-finite values before the policy
/// stops the run: on that many simulators the task itself produced them.
pub(crate) const NON_FINITE_STRIKES: u8 = 3;

impl Work {
    /// Jobs not handed out yet.
    fn remaining(&self) -> usize {
        self.results.len() - self.next_job + self.requeued.len()
    }

    fn queued(&self) -> bool {
        self.remaining() > 0
    }

    fn take_job(&mut self) -> Option<usize> {
        if let Some(j) = self.requeued.pop() {
            return Some(j);
        }
        (self.next_job < self.results.len()).then(|| {
            self.next_job += 1;
            self.next_job - 1
        })
    }

    /// A job whose simulator was lost runs again from its reset (its seed is
    /// a function of the job, so the result is the same wherever it runs).
    fn requeue(&mut self, job: usize) {
        if self.results[job].is_none() && !self.requeued.contains(&job) {
            self.requeued.push(job);
            self.requeued.sort_unstable_by(|a, b| b.cmp(a));
        }
    }

    /// Hands the next job to a slot (`job` is its record): its reset command.
    fn assign(&mut self, job: &mut Option<JobRef>) -> SlotCommand {
        let Some(j) = self.take_job() else {
            *job = None;
            return SlotCommand::default();
        };
        *job = Some(JobRef {
            work: self.id,
            index: j,
        });
        let spec = self.header.job(j);
        SlotCommand {
            kind: slot_kind::RESET,
            reserved: 0,
            seed: spec.seed,
            tag: spec.tag,
        }
    }

    fn finished(&self) -> bool {
        self.done == self.results.len()
    }
}

/// Hands a slot the next job of the first batch in hand (in arrival order)
/// that has one: its reset command; idle when none has.
fn assign_next(works: &mut [Work], job: &mut Option<JobRef>) -> SlotCommand {
    match works.iter_mut().find(|w| w.queued()) {
        Some(w) => w.assign(job),
        None => {
            *job = None;
            SlotCommand::default()
        }
    }
}

fn work_of(works: &mut [Work], job: JobRef) -> Option<&mut Work> {
    works.iter_mut().find(|w| w.id == job.work)
}

/// One simulator session as the whole policy sees it.
struct Link {
    info: LinkInfo,
    pid: u32,
    managed: bool,
    name: String,
    reply: JoinReply,
    /// The job of each slot (a mirror of the lane's slots, for requeueing).
    jobs: Vec<Option<JobRef>>,
    /// The simulator's all-idle first batch arrived.
    ready: bool,
    /// An action batch is out (or, before `ready`, the first batch is awaited).
    busy: bool,
    sent_at: Duration,
    /// The lane has opened the session's ports.
    opened: bool,
    /// Set when the link was found broken; dropped at the next liveness check.
    lost: Option<String>,
    /// With `lost`: the job whose episode sent a non-finite value.
    non_finite_job: Option<JobRef>,
}

/// What a lane needs to open a link's ports.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct LinkInfo {
    /// The simulator's join nonce: names the link.
    pub nonce: u64,
    /// Its seat.
    pub seat: u32,
    /// Its session (names its channels).
    pub session: u64,
    /// Its slots.
    pub num_slots: usize,
    /// The lane that serves it.
    pub lane: usize,
}

/// The answer to a join request.
#[derive(Debug)]
pub(crate) enum Join {
    /// A repeated request (the reply crossed it): send the same reply again.
    Repeat(JoinReply),
    /// Refused: send a refusal with this message.
    Refused(String),
    /// Accepted: the lane `link.lane` opens the session's ports, then the
    /// reply goes out. `replaced` is the link that held the seat (dropped).
    Accepted {
        /// The reply to send once the ports are open.
        reply: JoinReply,
        /// The new link.
        link: LinkInfo,
        /// The link that held the seat before.
        replaced: Option<Lost>,
    },
}

/// A link dropped: its unfinished jobs run again elsewhere.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct Lost {
    /// The simulator's name.
    pub name: String,
    /// Its seat.
    pub seat: u32,
    /// Its process id (0: not known).
    pub pid: u32,
    /// The lane that served it.
    pub lane: usize,
    /// Why.
    pub reason: String,
    /// Jobs requeued.
    pub requeued: usize,
    /// Kill the process (a hung simulator, or one that sent a non-finite
    /// value, that the launcher manages and restarts).
    pub kill: bool,
    /// The job whose episode sent a non-finite value, if that was why.
    pub non_finite_job: Option<JobRef>,
}

/// What a parameter batch does.
#[derive(Debug, PartialEq)]
pub(crate) enum Params {
    /// The run is over: every lane tells its simulators to stop.
    Shutdown,
    /// A batch in hand or one done lately again (the trainer repeats a
    /// batch until it hears that it arrived): nothing to do.
    Duplicate,
    /// A new batch: say hello naming it, wake the lanes. It queues behind
    /// the batches in hand of the same trainer session; a batch of another
    /// session (a restarted trainer's) replaces them, and `replaced` is the
    /// generation of the first one dropped.
    Accepted {
        /// The generation of the batch dropped for this one.
        replaced: Option<u64>,
    },
}

/// What an observation batch of a link means ([`Scheduler::obs_arrived`]).
pub(crate) enum Arrival {
    /// The link is not (any more) known: ignore it.
    Gone,
    /// The simulator's first, all-idle batch: the link is ready.
    Ready,
    /// No batch in hand: nothing to compute.
    NoWork,
    /// Compute the actions, with the batches the lane keeps (brought up to
    /// date with the link's jobs).
    Work,
}

/// The outcome of a link's step ([`Scheduler::batch_done`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct StepDone {
    /// Some slot has a command: send the action batch.
    pub continuing: bool,
    /// The batch is complete: wake the control thread.
    pub done: bool,
}

/// What a liveness check found ([`Scheduler::liveness`]).
#[derive(Debug, Default)]
pub(crate) struct Liveness {
    /// Links dropped, in link order.
    pub lost: Vec<Lost>,
    /// No batch in hand: say hello.
    pub idle: bool,
    /// An episode sent non-finite values on [`NON_FINITE_STRIKES`]
    /// simulators in a row: the run stops with this message.
    pub non_finite: Option<String>,
}

/// A finished batch: its returns go to the trainer, in job order.
#[derive(Debug)]
pub(crate) struct Finished {
    /// The batch's header.
    pub header: ParamsHeader,
    /// Every job's returns, in job order.
    pub results: Vec<EpisodeReturn>,
}

/// The scheduler of the policy process.
pub(crate) struct Scheduler {
    rules: RunRules,
    /// The batches in hand, in arrival order (jobs go out in this order).
    works: Vec<Work>,
    /// The id the next batch gets.
    next_work: u64,
    links: Vec<Link>,
    /// Bumped when batches are replaced: lanes forget their slots' jobs.
    epoch: u64,
    shutdown: bool,
    /// The last [`RECENT_DONE`] batches finished, newest last.
    recent_done: std::collections::VecDeque<ParamsHeader>,
    last_check: Duration,
    last_served: Duration,
}

/// The parameter vectors (one per level) of `job` in a batch's payload.
pub(crate) fn params_in<'a>(
    header: &ParamsHeader,
    params: &'a [f32],
    job: usize,
) -> [&'a [f32]; MAX_LEVELS] {
    let mut at = header.payload_set(job) * header.set_len();
    let mut out: [&[f32]; MAX_LEVELS] = [&[]; MAX_LEVELS];
    for (l, o) in out.iter_mut().enumerate().take(header.num_levels as usize) {
        let n = header.level_sizes[l] as usize;
        *o = &params[at..at + n];
        at += n;
    }
    out
}

/// The header of an action batch for the simulator of `seat`.
pub(crate) fn act_header(seat: u32, step: u64, num_slots: usize, act_len: usize) -> ActHeader {
    ActHeader {
        sim_id: seat,
        step,
        num_slots: num_slots as u32,
        action_len: act_len as u32,
        ..ActHeader::default()
    }
}

impl Scheduler {
    /// A scheduler with no batch and no link, started at `now`.
    pub fn new(rules: RunRules, now: Duration) -> Self {
        Scheduler {
            rules,
            works: Vec::new(),
            next_work: 1,
            links: Vec::new(),
            epoch: 0,
            shutdown: false,
            recent_done: std::collections::VecDeque::with_capacity(RECENT_DONE),
            last_check: now,
            last_served: now,
        }
    }

    /// The batch epoch (bumped when a batch is replaced).
    pub(crate) fn epoch(&self) -> u64 {
        self.epoch
    }

    /// True once the trainer said the run is over.
    pub(crate) fn is_shutdown(&self) -> bool {
        self.shutdown
    }

    /// The header of the newest batch in hand.
    pub fn batch(&self) -> Option<&ParamsHeader> {
        self.works.last().map(|w| &w.header)
    }

    /// Brings the batches a lane keeps beside a link's jobs up to date with
    /// `slots`: every batch a slot's job belongs to is kept, the others are
    /// let go. Its next observation batches are then computed without the
    /// lock ([`Scheduler::batch_done`] checks each slot's batch is still in
    /// hand). Allocates only when a link first holds more batches than ever.
    pub(crate) fn keep_works(&self, slots: &[SlotJob], kept: &mut KeptWorks) {
        let wanted = |id: u64| slots.iter().any(|s| s.job.is_some_and(|j| j.work == id));
        kept.retain(|k| wanted(k.id));
        for s in slots {
            let Some(j) = s.job else { continue };
            if kept_of(kept, j).is_some() {
                continue;
            }
            if let Some(w) = self.works.iter().find(|w| w.id == j.work) {
                kept.push(KeptWork {
                    id: w.id,
                    header: w.header,
                    params: Arc::clone(&w.params),
                });
            }
        }
    }

    /// True while link `nonce` exists.
    pub(crate) fn has_link(&self, nonce: u64) -> bool {
        self.links.iter().any(|l| l.info.nonce == nonce)
    }

    /// Links, by index (stable until the next join or liveness check).
    pub(crate) fn num_links(&self) -> usize {
        self.links.len()
    }

    /// Link `i`'s ports and lane.
    pub(crate) fn link_info(&self, i: usize) -> LinkInfo {
        self.links[i].info
    }

    /// True while the lane of link `nonce` has not opened its ports (nor failed to).
    pub(crate) fn awaiting_open(&self, nonce: u64) -> bool {
        self.links
            .iter()
            .find(|l| l.info.nonce == nonce)
            .is_some_and(|l| !l.opened && l.lost.is_none())
    }

    /// The lane that serves `seat`: launched simulators are spread over the
    /// lanes as the launcher spreads them over the CPUs.
    pub(crate) fn lane_of(&self, seat: u32) -> usize {
        seat as usize % self.rules.lanes.max(1)
    }

    fn link_mut(&mut self, nonce: u64) -> Option<&mut Link> {
        self.links.iter_mut().find(|l| l.info.nonce == nonce)
    }

    // ------------------------------------------------------------ joining

    /// The seat a join request gets, or why it is refused; `Ok((seat, Some(k)))`
    /// when link `k` holds the seat and is replaced.
    fn admit(&self, req: &JoinRequest, edges: &[u32]) -> Result<(u32, Option<usize>), String> {
        let r = &self.rules;
        let name = get_name(&req.name);
        if let Some(why) = version_refusal(&name, &r.run_id, req.version, req.fingerprint) {
            return Err(why);
        }
        let decl = AgentDecl::read(req, edges)?;
        decl.check(req.num_slots as usize, &r.spec, r.morphology.as_deref())?;
        let (launched, seats) = (r.simulators, r.seats());
        let holder = |seat: u32| self.links.iter().position(|l| l.info.seat == seat);
        if req.seat == ANY_SEAT {
            if r.external_seats == 0 {
                return Err(format!(
                    "run {} takes no simulators started by hand (processes.external.count is 0)",
                    r.run_id
                ));
            }
            return (launched..seats)
                .find(|&s| holder(s).is_none())
                .map(|s| (s, None))
                .ok_or_else(|| {
                    format!(
                        "all {} external seats of run {} are taken (processes.external.count)",
                        r.external_seats, r.run_id
                    )
                });
        }
        let seat = req.seat;
        if seat >= seats {
            return Err(format!(
                "seat {seat} does not exist: run {} has seats 0..{seats} ({launched} for `fgrl launch`'s simulators, {} for simulators started by hand)",
                r.run_id, r.external_seats
            ));
        }
        match holder(seat) {
            // The launcher starts one process per seat: a new one means the old one is gone.
            Some(k) if req.flags & join_flags::MANAGED != 0 => Ok((seat, Some(k))),
            Some(k) => Err(format!(
                "seat {seat} of run {} is taken by simulator {:?}",
                r.run_id, self.links[k].name
            )),
            None => Ok((seat, None)),
        }
    }

    /// A join request with its edge payload; `session` is the random id the
    /// new session gets if accepted.
    pub fn join(&mut self, req: &JoinRequest, edges: &[u32], session: u64, now: Duration) -> Join {
        if let Some(l) = self.links.iter().find(|l| l.info.nonce == req.nonce) {
            return Join::Repeat(l.reply);
        }
        let (seat, replaced) = match self.admit(req, edges) {
            Err(message) => return Join::Refused(message),
            Ok(x) => x,
        };
        let replaced = replaced.map(|k| self.drop_link(k, "a new process took its seat", false));
        let slots = req.num_slots as usize;
        let reply = JoinReply {
            status: join_status::ACCEPTED,
            nonce: req.nonce,
            session,
            seat,
            num_slots: slots as u32,
            step_timeout_ms: self.rules.sim_timeout.as_millis() as u32,
            max_steps: self.rules.spec.max_steps as u32,
            ..JoinReply::default()
        };
        let info = LinkInfo {
            nonce: req.nonce,
            seat,
            session,
            num_slots: slots,
            lane: self.lane_of(seat),
        };
        self.links.push(Link {
            info,
            pid: req.pid,
            managed: req.flags & join_flags::MANAGED != 0,
            name: get_name(&req.name),
            reply,
            jobs: vec![None; slots],
            ready: false,
            busy: true,
            sent_at: now,
            opened: false,
            lost: None,
            non_finite_job: None,
        });
        Join::Accepted {
            reply,
            link: info,
            replaced,
        }
    }

    /// The lane opened link `nonce`'s ports (`Ok`) or could not (`Err`: the
    /// link is lost). The wait for its first batch starts now.
    pub(crate) fn link_opened(&mut self, nonce: u64, result: Result<(), String>, now: Duration) {
        if let Some(l) = self.link_mut(nonce) {
            l.sent_at = now;
            l.opened = true;
            if let Err(e) = result {
                l.lost = Some(format!("its session's ports could not be opened: {e}"));
            }
        }
    }

    /// A lane found link `nonce` broken; the next liveness check drops it.
    pub(crate) fn link_lost(&mut self, nonce: u64, reason: String) {
        if let Some(l) = self.link_mut(nonce) {
            l.lost.get_or_insert(reason);
        }
    }

    /// [`Scheduler::link_lost`] for a non-finite value in the episode of
    /// `job`: the simulator is killed when managed, and the job counts a strike.
    pub(crate) fn link_non_finite(&mut self, nonce: u64, reason: String, job: Option<JobRef>) {
        if let Some(l) = self.link_mut(nonce) {
            if l.lost.is_none() {
                l.lost = Some(reason);
                l.non_finite_job = job;
            }
        }
    }

    /// Removes link `k`: its unfinished jobs run again elsewhere.
    fn drop_link(&mut self, k: usize, reason: &str, kill: bool) -> Lost {
        let link = self.links.remove(k);
        let mut requeued = 0;
        for j in link.jobs.iter().flatten() {
            if let Some(w) = work_of(&mut self.works, *j) {
                w.requeue(j.index);
                requeued += 1;
            }
        }
        Lost {
            name: link.name,
            seat: link.info.seat,
            pid: link.pid,
            lane: link.info.lane,
            reason: reason.to_string(),
            requeued,
            kill: kill && link.managed && link.pid > 0,
            non_finite_job: link.non_finite_job,
        }
    }

    // ---------------------------------------------------------- batches

    /// A parameter batch from the trainer (its header and payload); an error
    /// is a protocol violation.
    pub fn params(&mut self, h: &ParamsHeader, payload: &[f32]) -> Result<Params, String> {
        match Phase::from_wire(h.phase) {
            Some(Phase::Shutdown) => {
                self.shutdown = true;
                return Ok(Params::Shutdown);
            }
            None => return Err(format!("params: unknown phase {}", h.phase)),
            _ => {}
        }
        if self.works.iter().any(|w| w.header.same_batch(h))
            || self.recent_done.iter().any(|d| d.same_batch(h))
        {
            return Ok(Params::Duplicate);
        }
        let theirs: Vec<usize> = h.level_sizes[..(h.num_levels as usize).min(MAX_LEVELS)]
            .iter()
            .map(|&n| n as usize)
            .collect();
        if theirs != self.rules.level_sizes {
            return Err(format!(
                "params: level sizes {theirs:?}, this policy has {:?} (different configs?)",
                self.rules.level_sizes
            ));
        }
        if payload.len() != h.payload_sets() * h.set_len() {
            return Err(format!(
                "params: {} values for {} sets of {}",
                payload.len(),
                h.payload_sets(),
                h.set_len()
            ));
        }
        let stale = self
            .works
            .first()
            .is_some_and(|w| w.header.trainer_session != h.trainer_session);
        let replaced = stale.then(|| {
            // A restarted trainer sends its own batch: the old ones are
            // dropped (reports of their episodes still on the way are ignored).
            self.epoch += 1;
            for l in &mut self.links {
                l.jobs.fill(None);
            }
            let first = self.works[0].header.generation;
            self.works.clear();
            first
        });
        let id = self.next_work;
        self.next_work += 1;
        self.works.push(Work {
            id,
            header: *h,
            params: Arc::new(payload.to_vec()),
            next_job: 0,
            requeued: Vec::new(),
            results: vec![None; h.num_jobs()],
            done: 0,
            non_finite: vec![0; h.num_jobs()],
        });
        Ok(Params::Accepted { replaced })
    }

    /// A finished batch, if one in hand is done (the oldest first).
    pub(crate) fn take_finished(&mut self) -> Option<Finished> {
        let k = self.works.iter().position(Work::finished)?;
        let w = self.works.remove(k);
        if self.recent_done.len() == RECENT_DONE {
            self.recent_done.pop_front();
        }
        self.recent_done.push_back(w.header);
        Some(Finished {
            header: w.header,
            results: w
                .results
                .into_iter()
                .map(|r| r.expect("every job finished"))
                .collect(),
        })
    }

    // ---------------------------------------------------------- liveness

    /// True when a liveness tick has passed since the last check (the driver
    /// then lists the run's dead processes for [`Scheduler::liveness`]).
    pub(crate) fn reap_due(&mut self, now: Duration) -> bool {
        if now.saturating_sub(self.last_check) >= self.rules.liveness_tick {
            self.last_check = now;
            true
        } else {
            false
        }
    }

    /// The liveness check, when `reaped` (a tick passed: `dead` names the
    /// dead processes' nodes) or a link was flagged lost: drops links whose
    /// process died, that were flagged, or whose action batch is unanswered
    /// past the timeout. An error when no simulator has served the run for
    /// longer than the run allows.
    pub fn liveness(
        &mut self,
        now: Duration,
        reaped: bool,
        dead: &[String],
    ) -> Result<Liveness, String> {
        let flagged = self.links.iter().any(|l| l.lost.is_some());
        if !reaped && !flagged {
            return Ok(Liveness::default());
        }
        let timeout = self.rules.sim_timeout;
        let mut lost: Vec<(usize, String, bool)> = Vec::new();
        for (li, link) in self.links.iter().enumerate() {
            let id = format!("{:016x}", link.info.nonce);
            if let Some(e) = &link.lost {
                // A managed simulator that sent a non-finite value is
                // killed and replaced, like a hung one.
                lost.push((li, e.clone(), link.non_finite_job.is_some()));
            } else if dead.iter().any(|d| d.ends_with(&id)) {
                lost.push((li, "its process died".into(), false));
            } else if link.busy && now.saturating_sub(link.sent_at) > timeout {
                let e = format!(
                    "no answer within {:.1} s (processes.sim.timeout)",
                    timeout.as_secs_f64()
                );
                lost.push((li, e, true));
            }
        }
        let mut out = Liveness::default();
        for (li, reason, kill) in lost.into_iter().rev() {
            let gone = self.drop_link(li, &reason, kill);
            out.non_finite = self.strike(&gone, &reason);
            out.lost.push(gone);
            if out.non_finite.is_some() {
                return Ok(out);
            }
        }
        out.lost.reverse();
        if self.links.iter().any(|l| l.ready) || self.works.is_empty() {
            self.last_served = now;
        } else if let Some(w) = self
            .rules
            .sim_wait
            .filter(|&w| now.saturating_sub(self.last_served) > w)
        {
            let r = &self.rules;
            return Err(format!(
                "no simulator has served run {} for {:.0} s (processes.external.wait): {} launched, {} seats for simulators started by hand",
                r.run_id,
                w.as_secs_f64(),
                r.simulators,
                r.external_seats
            ));
        }
        out.idle = self.works.is_empty();
        Ok(out)
    }

    /// Counts a strike against the job of a link dropped for a non-finite
    /// value; the message that stops the run at [`NON_FINITE_STRIKES`].
    fn strike(&mut self, gone: &Lost, reason: &str) -> Option<String> {
        let j = gone.non_finite_job?;
        let w = work_of(&mut self.works, j)?;
        let n = w.non_finite.get_mut(j.index)?;
        *n += 1;
        if *n < NON_FINITE_STRIKES {
            return None;
        }
        let tag = w.header.job(j.index).tag;
        Some(format!(
            "episode {} of parameter set {} (generation {}, phase {}) sent non-finite values on {n} simulators in a row (last: seat {}: {reason}): the task itself produces them at this episode's seed; the run was stopped",
            tag.episode, tag.set, tag.generation, tag.phase, gone.seat
        ))
    }

    // ------------------------------------------------------------- lanes

    /// Hands jobs to lane `lane`'s links whose slots are all free, spread
    /// evenly over every free link of the run (a batch smaller than the
    /// slots, e.g. an evaluation, still runs on every simulator). Calls
    /// `send` per link served with its nonce, its command header and its
    /// slots' jobs.
    pub(crate) fn commands_for_idle(
        &mut self,
        lane: usize,
        act_len: usize,
        now: Duration,
        mut send: impl FnMut(u64, ActHeader, &[Option<JobRef>]),
    ) {
        let remaining: usize = self.works.iter().map(Work::remaining).sum();
        if remaining == 0 {
            return;
        }
        let free = self
            .links
            .iter()
            .filter(|l| l.ready && !l.busy)
            .count()
            .max(1);
        let quota = remaining.div_ceil(free);
        for link in self
            .links
            .iter_mut()
            .filter(|l| l.info.lane == lane && l.ready && !l.busy)
        {
            if !self.works.iter().any(Work::queued) {
                break;
            }
            let mut h = act_header(link.info.seat, 0, link.info.num_slots, act_len);
            for k in 0..link.info.num_slots {
                h.slots[k] = if k < quota {
                    assign_next(&mut self.works, &mut link.jobs[k])
                } else {
                    link.jobs[k] = None;
                    SlotCommand::default()
                };
            }
            link.busy = true;
            link.sent_at = now;
            send(link.info.nonce, h, &link.jobs);
        }
    }

    /// An observation batch of link `nonce` arrived: its action batch is
    /// answered.
    pub(crate) fn obs_arrived(&mut self, nonce: u64) -> Arrival {
        let Some(link) = self.links.iter_mut().find(|l| l.info.nonce == nonce) else {
            return Arrival::Gone;
        };
        link.busy = false;
        if !link.ready {
            link.ready = true;
            return Arrival::Ready;
        }
        if self.works.is_empty() {
            Arrival::NoWork
        } else {
            Arrival::Work
        }
    }

    /// Link `nonce`'s actions (for its slots' jobs of batch epoch `epoch`)
    /// are computed; `nexts` says what each slot's episode did. Records
    /// finished episodes, hands out the next jobs (in slot order, from the
    /// first batch in hand that has one) and writes each slot's command
    /// into `cmds`; `slots` (the lane's) follow. A lane computing with the
    /// batches it kept ([`Scheduler::keep_works`]) need not report the
    /// arrival first: if they were replaced meanwhile, every slot is left
    /// idle and the link free for the new ones.
    pub(crate) fn batch_done(
        &mut self,
        nonce: u64,
        epoch: u64,
        nexts: &[SlotNext],
        slots: &mut [SlotJob],
        cmds: &mut [SlotCommand],
        now: Duration,
    ) -> StepDone {
        let current = self.epoch == epoch;
        let Some(li) = self.links.iter().position(|l| l.info.nonce == nonce) else {
            return StepDone {
                continuing: false,
                done: false,
            };
        };
        let mut continuing = false;
        let link = &mut self.links[li];
        let works = &mut self.works;
        for (k, (slot, next)) in slots.iter_mut().zip(nexts).enumerate() {
            let cmd = match next {
                _ if !current => {
                    slot.job = None;
                    SlotCommand::default()
                }
                SlotNext::Step => SlotCommand {
                    kind: slot_kind::STEP,
                    reserved: 0,
                    seed: 0,
                    tag: slot.tag,
                },
                next => {
                    // Finished or idle: record, then the next job.
                    if let (SlotNext::Finished(r), Some(j)) = (next, slot.job.take()) {
                        if let Some(w) = work_of(works, j) {
                            if w.results[j.index].is_none() {
                                w.results[j.index] = Some(*r);
                                w.done += 1;
                            }
                        }
                    }
                    let c = assign_next(works, &mut link.jobs[k]);
                    slot.set(c, link.jobs[k]);
                    c
                }
            };
            continuing |= cmd.kind != slot_kind::IDLE;
            link.jobs[k] = slot.job;
            cmds[k] = cmd;
        }
        // The link is free again unless it goes on: a lane that kept the
        // batch reports its arrivals only here (one lock per batch).
        link.busy = continuing;
        if continuing {
            link.sent_at = now;
        }
        StepDone {
            continuing,
            done: self.works.iter().any(Work::finished),
        }
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;
    use fgrl_ipc::protocol::{flags, MAX_SLOTS, PROTOCOL_VERSION};
    use fgrl_sim::{ActionSpace, AgentGraph};

    const TICK: Duration = Duration::from_millis(250);

    pub(in crate::roles::policy) fn ms(n: u64) -> Duration {
        Duration::from_millis(n)
    }

    pub(in crate::roles::policy) fn spec() -> EnvSpec {
        EnvSpec {
            name: "chain".into(),
            graph: AgentGraph {
                node_names: vec!["a".into(), "b".into()],
                edges: vec![(0, 1)],
                node_features: vec![],
                feature_dim: 0,
            },
            obs_dim: 2,
            state_dim: 2,
            action_space: ActionSpace::Continuous { dim: 1 },
            max_steps: 5,
        }
    }

    pub(in crate::roles::policy) fn rules(lanes: usize) -> RunRules {
        RunRules {
            run_id: "t".into(),
            simulators: 4,
            external_seats: 1,
            lanes,
            sim_timeout: ms(1000),
            sim_wait: Some(ms(5000)),
            level_sizes: vec![3],
            spec: spec(),
            morphology: None,
            liveness_tick: TICK,
        }
    }

    /// A join request of a launched simulator for `seat` with `slots` slots.
    pub(in crate::roles::policy) fn request(
        seat: u32,
        slots: u32,
        nonce: u64,
    ) -> (JoinRequest, Vec<u32>) {
        let mut req = JoinRequest {
            flags: join_flags::MANAGED,
            nonce,
            pid: 1000 + seat,
            seat,
            num_slots: slots,
            ..JoinRequest::default()
        };
        let edges = AgentDecl::of_spec(&format!("sim{seat}"), &spec()).write(&mut req);
        (req, edges)
    }

    pub(in crate::roles::policy) fn header(
        session: u64,
        generation: u64,
        sets: u32,
        episodes: u32,
    ) -> ParamsHeader {
        let mut h = ParamsHeader {
            phase: Phase::Train as u32,
            generation,
            run_seed: 7,
            num_sets: sets,
            episodes_per_set: episodes,
            num_levels: 1,
            trainer_session: session,
            ..ParamsHeader::default()
        };
        h.level_sizes[0] = 3;
        h
    }

    pub(in crate::roles::policy) fn payload(h: &ParamsHeader) -> Vec<f32> {
        vec![0.5; h.payload_sets() * h.set_len()]
    }

    /// A lane's side of a link in the tests.
    pub(in crate::roles::policy) struct FakeLane {
        pub(in crate::roles::policy) nonce: u64,
        pub(in crate::roles::policy) slots: LaneSlots,
    }

    /// Joins `seat`, opens it and delivers its first batch: a ready link.
    pub(in crate::roles::policy) fn ready_link(
        s: &mut Scheduler,
        seat: u32,
        slots: usize,
        now: Duration,
    ) -> FakeLane {
        let nonce = 100 + seat as u64;
        let (req, edges) = request(seat, slots as u32, nonce);
        let Join::Accepted { link, .. } = s.join(&req, &edges, 555 + seat as u64, now) else {
            panic!("refused")
        };
        assert!(s.awaiting_open(nonce));
        s.link_opened(link.nonce, Ok(()), now);
        assert!(!s.awaiting_open(nonce));
        assert!(matches!(s.obs_arrived(nonce), Arrival::Ready));
        FakeLane {
            nonce,
            slots: LaneSlots::new(slots, s.epoch()),
        }
    }

    /// Lane `lane` hands out jobs; each link's slots take theirs.
    pub(in crate::roles::policy) fn hand_out(
        s: &mut Scheduler,
        lane: usize,
        lanes: &mut [&mut FakeLane],
        now: Duration,
    ) {
        let mut sent = Vec::new();
        s.commands_for_idle(lane, 1, now, |nonce, h, jobs| {
            sent.push((nonce, h, jobs.to_vec()))
        });
        for (nonce, h, jobs) in sent {
            let l = lanes.iter_mut().find(|l| l.nonce == nonce).unwrap();
            for ((slot, &cmd), job) in l.slots.slots.iter_mut().zip(&h.slots).zip(jobs) {
                slot.set(cmd, job);
            }
        }
    }

    fn finished(tag: EpisodeTag, ret: f64) -> SlotNext {
        let mut r = EpisodeReturn {
            tag,
            steps: 3,
            ..EpisodeReturn::default()
        };
        r.returns[0] = ret;
        SlotNext::Finished(r)
    }

    /// Every slot of `l` with a job finishes its episode (return = job index).
    fn finish_all(s: &mut Scheduler, l: &mut FakeLane, now: Duration) -> StepDone {
        let Arrival::Work = s.obs_arrived(l.nonce) else {
            panic!("no work")
        };
        finish_kept(s, l, now)
    }

    /// [`finish_all`] by a lane that kept its batches: no arrival first.
    fn finish_kept(s: &mut Scheduler, l: &mut FakeLane, now: Duration) -> StepDone {
        let nexts: Vec<SlotNext> = l
            .slots
            .slots
            .iter()
            .map(|sl| {
                sl.job
                    .map_or(SlotNext::Idle, |j| finished(sl.tag, j.index as f64))
            })
            .collect();
        let mut cmds = vec![SlotCommand::default(); l.slots.slots.len()];
        let epoch = l.slots.epoch;
        s.batch_done(l.nonce, epoch, &nexts, &mut l.slots.slots, &mut cmds, now)
    }

    #[test]
    fn a_lane_that_kept_the_batch_reports_only_batch_done() {
        let mut s = Scheduler::new(rules(1), ms(0));
        let mut a = ready_link(&mut s, 0, 2, ms(0));
        let h = header(9, 0, 2, 1);
        s.params(&h, &payload(&h)).unwrap();
        hand_out(&mut s, 0, &mut [&mut a], ms(1));
        let mut kept = KeptWorks::new();
        s.keep_works(&a.slots.slots, &mut kept);
        assert_eq!(kept.len(), 1);
        assert!(kept[0].header.same_batch(&h));
        let done = finish_kept(&mut s, &mut a, ms(2));
        assert_eq!((done.continuing, done.done), (false, true));
        let f = s.take_finished().unwrap();
        let order: Vec<f64> = f.results.iter().map(|r| r.returns[0]).collect();
        assert_eq!(order, [0.0, 1.0]);
        // The link is free: the next generation's jobs go to it.
        let h1 = header(9, 1, 2, 1);
        s.params(&h1, &payload(&h1)).unwrap();
        hand_out(&mut s, 0, &mut [&mut a], ms(3));
        assert_eq!(jobs(&a), [Some(0), Some(1)]);
    }

    /// Parts of one generation from one session (what a worker host of
    /// `fgrl cluster` sends): the second queues behind the first, the slots
    /// freed by the first's last episodes take the second's jobs in the same
    /// step, and each part comes back whole, in job order, as it finishes.
    #[test]
    fn a_second_part_queues_and_takes_the_slots_the_first_frees() {
        let mut s = Scheduler::new(rules(1), ms(0));
        let mut a = ready_link(&mut s, 0, 2, ms(0));
        let first = header(9, 3, 3, 1);
        let mut second = header(9, 3, 2, 1);
        second.reserved = 3; // sets 3..5 of the generation
        assert_eq!(
            s.params(&first, &payload(&first)),
            Ok(Params::Accepted { replaced: None })
        );
        assert_eq!(
            s.params(&second, &payload(&second)),
            Ok(Params::Accepted { replaced: None }),
            "a part of the same session queues: it replaces nothing"
        );
        assert_eq!(s.params(&second, &payload(&second)), Ok(Params::Duplicate));
        assert_eq!(s.epoch(), 0);
        hand_out(&mut s, 0, &mut [&mut a], ms(1));
        assert_eq!(jobs(&a), [Some(0), Some(1)], "the first part's jobs first");
        let mut kept = KeptWorks::new();
        s.keep_works(&a.slots.slots, &mut kept);
        assert_eq!(kept.len(), 1);
        // Both episodes end: one slot takes the first part's last job, the
        // other the second part's first, in the same step.
        let done = finish_kept(&mut s, &mut a, ms(2));
        assert_eq!((done.continuing, done.done), (true, false));
        assert_eq!(jobs(&a), [Some(2), Some(0)]);
        let tags: Vec<EpisodeTag> = a.slots.slots.iter().map(|sl| sl.tag).collect();
        assert_eq!(tags, [first.job(2).tag, second.job(0).tag]);
        assert_eq!(
            tags[1].set, 3,
            "the second part's sets count from its first"
        );
        s.keep_works(&a.slots.slots, &mut kept);
        assert_eq!(kept.len(), 2, "a link computes with both parts' parameters");
        let done = finish_kept(&mut s, &mut a, ms(3));
        assert!(done.done);
        let f = s.take_finished().unwrap();
        assert!(f.header.same_batch(&first));
        let order: Vec<f64> = f.results.iter().map(|r| r.returns[0]).collect();
        assert_eq!(order, [0.0, 1.0, 2.0]);
        assert!(s.take_finished().is_none(), "the second part is not done");
        assert_eq!(jobs(&a), [Some(1), None]);
        s.keep_works(&a.slots.slots, &mut kept);
        assert_eq!(kept.len(), 1, "the finished part is let go");
        assert!(kept[0].header.same_batch(&second));
        // A resend of the finished part is known.
        assert_eq!(s.params(&first, &payload(&first)), Ok(Params::Duplicate));
        let done = finish_kept(&mut s, &mut a, ms(4));
        assert_eq!((done.continuing, done.done), (false, true));
        let f = s.take_finished().unwrap();
        assert!(f.header.same_batch(&second));
        assert_eq!(f.results.len(), 2);
        assert!(s.batch().is_none());
    }

    /// A restarted trainer's batch replaces every batch in hand, queued or
    /// running.
    #[test]
    fn another_session_replaces_every_batch_in_hand() {
        let mut s = Scheduler::new(rules(1), ms(0));
        let mut a = ready_link(&mut s, 0, 2, ms(0));
        let first = header(9, 3, 2, 1);
        let mut second = header(9, 3, 2, 1);
        second.reserved = 2;
        s.params(&first, &payload(&first)).unwrap();
        s.params(&second, &payload(&second)).unwrap();
        hand_out(&mut s, 0, &mut [&mut a], ms(1));
        let new = header(10, 3, 1, 1);
        assert_eq!(
            s.params(&new, &payload(&new)),
            Ok(Params::Accepted { replaced: Some(3) })
        );
        assert_eq!(s.epoch(), 1);
        let done = finish_kept(&mut s, &mut a, ms(2));
        assert_eq!((done.continuing, done.done), (false, false));
        assert!(s.take_finished().is_none());
        a.slots.follow(s.epoch());
        hand_out(&mut s, 0, &mut [&mut a], ms(3));
        assert_eq!(jobs(&a), [Some(0), None], "only the new batch's one job");
        let done = finish_kept(&mut s, &mut a, ms(4));
        assert!(done.done);
        assert!(s.take_finished().unwrap().header.same_batch(&new));
        assert!(
            s.take_finished().is_none(),
            "the replaced parts never come back"
        );
    }

    #[test]
    fn a_kept_batch_replaced_meanwhile_leaves_the_link_idle_and_free() {
        let mut s = Scheduler::new(rules(1), ms(0));
        let mut a = ready_link(&mut s, 0, 2, ms(0));
        let h = header(9, 0, 4, 1);
        s.params(&h, &payload(&h)).unwrap();
        hand_out(&mut s, 0, &mut [&mut a], ms(1));
        // A restarted trainer's batch replaces it before the lane syncs.
        let h2 = header(10, 0, 2, 1);
        s.params(&h2, &payload(&h2)).unwrap();
        let done = finish_kept(&mut s, &mut a, ms(2));
        assert_eq!((done.continuing, done.done), (false, false));
        assert_eq!(jobs(&a), [None, None]);
        a.slots.follow(s.epoch());
        hand_out(&mut s, 0, &mut [&mut a], ms(3));
        assert_eq!(jobs(&a), [Some(0), Some(1)]);
    }

    /// The job index of each of `l`'s slots.
    fn jobs(l: &FakeLane) -> Vec<Option<usize>> {
        l.slots
            .slots
            .iter()
            .map(|s| s.job.map(|j| j.index))
            .collect()
    }

    #[test]
    fn jobs_are_spread_by_quota_over_every_free_link() {
        let mut s = Scheduler::new(rules(2), ms(0));
        let mut a = ready_link(&mut s, 0, 4, ms(0));
        let mut b = ready_link(&mut s, 1, 4, ms(0));
        // 3 jobs over 2 free links: 2 each at most, a takes 0 and 1.
        let h = header(9, 0, 3, 1);
        assert_eq!(
            s.params(&h, &payload(&h)),
            Ok(Params::Accepted { replaced: None })
        );
        hand_out(&mut s, 0, &mut [&mut a], ms(1));
        assert_eq!(jobs(&a), [Some(0), Some(1), None, None]);
        hand_out(&mut s, 1, &mut [&mut b], ms(1));
        assert_eq!(jobs(&b), [Some(2), None, None, None]);
        assert_eq!(a.slots.slots[1].tag, h.job(1).tag);
    }

    #[test]
    fn a_lost_links_jobs_run_again_on_another_and_the_returns_keep_job_order() {
        let mut s = Scheduler::new(rules(1), ms(0));
        let mut a = ready_link(&mut s, 0, 2, ms(0));
        let mut b = ready_link(&mut s, 1, 2, ms(0));
        let h = header(9, 0, 4, 1);
        s.params(&h, &payload(&h)).unwrap();
        hand_out(&mut s, 0, &mut [&mut a, &mut b], ms(1));
        assert_eq!(
            (jobs(&a), jobs(&b)),
            (vec![Some(0), Some(1)], vec![Some(2), Some(3)])
        );
        // a's process dies: both its jobs run again, on b.
        s.link_lost(a.nonce, "it left the run".into());
        let live = s.liveness(ms(2), false, &[]).unwrap();
        assert_eq!(live.lost.len(), 1);
        assert_eq!((live.lost[0].seat, live.lost[0].requeued), (0, 2));
        assert!(!live.lost[0].kill, "a flagged link is not killed");
        assert!(!s.has_link(a.nonce));
        let done = finish_all(&mut s, &mut b, ms(3));
        assert_eq!(
            done,
            StepDone {
                continuing: true,
                done: false
            }
        );
        // The requeued jobs come back smallest first.
        assert_eq!(jobs(&b), [Some(0), Some(1)]);
        let done = finish_all(&mut s, &mut b, ms(4));
        assert_eq!(
            done,
            StepDone {
                continuing: false,
                done: true
            }
        );
        let f = s.take_finished().unwrap();
        let order: Vec<f64> = f.results.iter().map(|r| r.returns[0]).collect();
        assert_eq!(order, [0.0, 1.0, 2.0, 3.0]);
        assert!(s.take_finished().is_none());
        // The trainer repeating the finished batch changes nothing.
        assert_eq!(s.params(&h, &payload(&h)), Ok(Params::Duplicate));
    }

    #[test]
    fn a_dead_process_loses_its_link_only_at_a_tick() {
        let mut s = Scheduler::new(rules(1), ms(0));
        let a = ready_link(&mut s, 0, 2, ms(0));
        let dead = [format!("sim0-{:016x}", a.nonce)];
        assert!(!s.reap_due(ms(100)));
        assert!(s.liveness(ms(100), false, &dead).unwrap().lost.is_empty());
        assert!(s.reap_due(ms(300)));
        assert!(!s.reap_due(ms(301)), "the tick restarts at the check");
        let live = s.liveness(ms(300), true, &dead).unwrap();
        assert_eq!(live.lost[0].reason, "its process died");
        assert!(live.idle);
    }

    #[test]
    fn an_unanswered_batch_times_out_and_a_managed_simulator_is_killed() {
        let mut s = Scheduler::new(rules(1), ms(0));
        let mut a = ready_link(&mut s, 0, 2, ms(0));
        let h = header(9, 0, 2, 1);
        s.params(&h, &payload(&h)).unwrap();
        hand_out(&mut s, 0, &mut [&mut a], ms(10));
        // 1 s (the timeout) after the batch went out: not yet.
        assert!(s.liveness(ms(1010), true, &[]).unwrap().lost.is_empty());
        let live = s.liveness(ms(1011), true, &[]).unwrap();
        assert_eq!(live.lost.len(), 1);
        assert!(live.lost[0].kill);
        assert_eq!(live.lost[0].pid, 1000);
        assert!(live.lost[0].reason.contains("processes.sim.timeout"));
        assert_eq!(live.lost[0].requeued, 2);
    }

    #[test]
    fn an_answered_batch_restarts_the_timeout() {
        let mut s = Scheduler::new(rules(1), ms(0));
        let mut a = ready_link(&mut s, 0, 1, ms(0));
        let h = header(9, 0, 3, 1);
        s.params(&h, &payload(&h)).unwrap();
        hand_out(&mut s, 0, &mut [&mut a], ms(0));
        assert!(finish_all(&mut s, &mut a, ms(900)).continuing);
        assert!(s.liveness(ms(1500), true, &[]).unwrap().lost.is_empty());
        assert_eq!(s.liveness(ms(1901), true, &[]).unwrap().lost.len(), 1);
    }

    #[test]
    fn no_simulator_for_too_long_is_an_error_only_with_a_batch() {
        let mut s = Scheduler::new(rules(1), ms(0));
        // No batch: waiting is fine.
        assert!(s.liveness(ms(6000), true, &[]).unwrap().idle);
        let h = header(9, 0, 1, 1);
        s.params(&h, &payload(&h)).unwrap();
        assert!(s.liveness(ms(11000), true, &[]).is_ok());
        let e = s.liveness(ms(11001), true, &[]).unwrap_err();
        assert!(e.contains("processes.external.wait"), "{e}");
    }

    #[test]
    fn a_stale_session_is_answered_again_or_ignored() {
        let mut s = Scheduler::new(rules(1), ms(0));
        let mut a = ready_link(&mut s, 0, 2, ms(0));
        // The same request again (the reply crossed it): the same reply.
        let (req, edges) = request(0, 2, a.nonce);
        let Join::Repeat(r) = s.join(&req, &edges, 1, ms(1)) else {
            panic!("not a repeat")
        };
        assert_eq!((r.session, r.seat), (555, 0));
        let h = header(9, 0, 2, 1);
        s.params(&h, &payload(&h)).unwrap();
        hand_out(&mut s, 0, &mut [&mut a], ms(1));
        // A new process of the launcher takes the seat: the old session goes,
        // its jobs run again, its late batches are ignored.
        let (req, edges) = request(0, 2, 999);
        let Join::Accepted { replaced, .. } = s.join(&req, &edges, 2, ms(2)) else {
            panic!("refused")
        };
        let old = replaced.unwrap();
        assert_eq!((old.seat, old.requeued, old.kill), (0, 2, false));
        assert!(matches!(s.obs_arrived(a.nonce), Arrival::Gone));
        let mut cmds = [SlotCommand::default(); 2];
        let nexts = [finished(a.slots.slots[0].tag, 0.0), SlotNext::Idle];
        let done = s.batch_done(a.nonce, 0, &nexts, &mut a.slots.slots, &mut cmds, ms(3));
        assert_eq!(
            done,
            StepDone {
                continuing: false,
                done: false
            }
        );
        // A simulator started by hand may not take a held seat.
        let (mut req, edges) = request(0, 2, 1234);
        req.flags = 0;
        let Join::Refused(m) = s.join(&req, &edges, 3, ms(3)) else {
            panic!("accepted")
        };
        assert!(m.contains("is taken"), "{m}");
    }

    #[test]
    fn joins_are_checked() {
        let mut s = Scheduler::new(rules(1), ms(0));
        let (mut req, edges) = request(0, 2, 1);
        req.version = PROTOCOL_VERSION + 1;
        assert!(
            matches!(s.join(&req, &edges, 1, ms(0)), Join::Refused(m) if m.contains("version"))
        );
        let (req, edges) = request(7, 2, 2);
        assert!(
            matches!(s.join(&req, &edges, 1, ms(0)), Join::Refused(m) if m.contains("does not exist"))
        );
        let (req, edges) = request(0, MAX_SLOTS as u32 + 1, 3);
        assert!(matches!(s.join(&req, &edges, 1, ms(0)), Join::Refused(_)));
        // Any free external seat: seat 4 (after the 4 launched ones), then none.
        let (mut req, edges) = request(0, 2, 4);
        (req.seat, req.flags) = (ANY_SEAT, 0);
        let Join::Accepted { link, reply, .. } = s.join(&req, &edges, 1, ms(0)) else {
            panic!("refused")
        };
        assert_eq!(
            (
                link.seat,
                reply.seat,
                reply.step_timeout_ms,
                reply.max_steps
            ),
            (4, 4, 1000, 5)
        );
        req.nonce = 5;
        assert!(matches!(s.join(&req, &edges, 1, ms(0)), Join::Refused(m) if m.contains("taken")));
    }

    #[test]
    fn a_new_trainer_batch_replaces_the_one_in_flight() {
        let mut s = Scheduler::new(rules(1), ms(0));
        let mut a = ready_link(&mut s, 0, 2, ms(0));
        let old = header(9, 4, 2, 1);
        s.params(&old, &payload(&old)).unwrap();
        hand_out(&mut s, 0, &mut [&mut a], ms(1));
        // The simulator answers; while the lane computes, a restarted trainer
        // (another session) sends generation 4 again.
        let Arrival::Work = s.obs_arrived(a.nonce) else {
            panic!("no work")
        };
        let new = header(10, 4, 2, 1);
        assert_eq!(
            s.params(&new, &payload(&new)),
            Ok(Params::Accepted { replaced: Some(4) })
        );
        assert_eq!(s.epoch(), 1);
        assert_eq!(s.batch().unwrap().trainer_session, 10);
        // The old batch's episodes end on the simulator: computed in the old
        // epoch, they are not recorded and the slots go idle.
        let nexts: Vec<SlotNext> = a
            .slots
            .slots
            .iter()
            .map(|sl| finished(sl.tag, 1.0))
            .collect();
        let mut cmds = [SlotCommand::default(); 2];
        let done = s.batch_done(a.nonce, 0, &nexts, &mut a.slots.slots, &mut cmds, ms(2));
        assert_eq!(
            done,
            StepDone {
                continuing: false,
                done: false
            }
        );
        assert_eq!(jobs(&a), [None, None]);
        assert!(cmds.iter().all(|c| c.kind == slot_kind::IDLE));
        // The new batch starts from its first job.
        hand_out(&mut s, 0, &mut [&mut a], ms(3));
        assert_eq!(jobs(&a), [Some(0), Some(1)]);
    }

    #[test]
    fn two_busy_links_of_one_lane_both_forget_a_replaced_batch() {
        let mut s = Scheduler::new(rules(1), ms(0));
        let mut a = ready_link(&mut s, 0, 1, ms(0));
        let mut b = ready_link(&mut s, 1, 1, ms(0));
        let old = header(9, 0, 2, 1);
        s.params(&old, &payload(&old)).unwrap();
        hand_out(&mut s, 0, &mut [&mut a, &mut b], ms(1));
        assert_eq!((jobs(&a), jobs(&b)), (vec![Some(0)], vec![Some(1)]));
        let new = header(10, 0, 2, 1);
        s.params(&new, &payload(&new)).unwrap();
        // The lane sees the new epoch while a's batch is handled: each link
        // follows it, not only the one at hand.
        for l in [&mut a, &mut b] {
            l.slots.follow(s.epoch());
        }
        // b's old episode ends: its report is screened out (no job), so it is
        // an idle slot, which takes the new batch's first job.
        let mut reports = [SlotReport {
            kind: slot_kind::STEP,
            flags: flags::TERMINATED,
            tag: old.job(1).tag,
            ..SlotReport::default()
        }];
        b.slots.screen(&mut reports).unwrap();
        assert_eq!(reports[0].kind, slot_kind::IDLE);
        let Arrival::Work = s.obs_arrived(b.nonce) else {
            panic!("no work")
        };
        assert!(s.batch().unwrap().same_batch(&new));
        // What the lane's episode makes of the screened report.
        let next = match reports[0].kind {
            slot_kind::IDLE => SlotNext::Idle,
            _ => finished(b.slots.slots[0].tag, 1.0),
        };
        let mut cmds = [SlotCommand::default()];
        let epoch = b.slots.epoch;
        let done = s.batch_done(
            b.nonce,
            epoch,
            &[next],
            &mut b.slots.slots,
            &mut cmds,
            ms(2),
        );
        assert!(done.continuing);
        assert_eq!(jobs(&b), [Some(0)]);
        assert_eq!(cmds[0].tag, new.job(0).tag);
        // Nothing of the old batch was recorded.
        assert!(s.works[0].results.iter().all(Option::is_none));
    }

    #[test]
    fn an_episode_with_non_finite_values_on_three_simulators_stops_the_run() {
        let mut s = Scheduler::new(rules(1), ms(0));
        let h = header(9, 0, 1, 1);
        s.params(&h, &payload(&h)).unwrap();
        for strike in 1..=NON_FINITE_STRIKES {
            let mut l = ready_link(&mut s, strike as u32, 1, ms(0));
            hand_out(&mut s, 0, &mut [&mut l], ms(0));
            assert_eq!(jobs(&l), [Some(0)]);
            let job = l.slots.slots[0].job;
            s.link_non_finite(l.nonce, "slot 0 sent reward = NaN".into(), job);
            let live = s.liveness(ms(1), false, &[]).unwrap();
            assert_eq!(live.lost.len(), 1);
            assert!(live.lost[0].kill, "a managed simulator is killed");
            assert_eq!(live.lost[0].requeued, 1);
            let stops = live.non_finite.is_some();
            assert_eq!(stops, strike == NON_FINITE_STRIKES, "strike {strike}");
        }
    }

    #[test]
    fn a_wrong_tag_breaks_the_link() {
        let slots = LaneSlots {
            epoch: 0,
            slots: vec![SlotJob {
                job: Some(JobRef { work: 1, index: 0 }),
                tag: EpisodeTag {
                    generation: 1,
                    ..EpisodeTag::default()
                },
            }],
        };
        let mut reports = [SlotReport {
            kind: slot_kind::STEP,
            ..SlotReport::default()
        }];
        assert!(slots
            .screen(&mut reports)
            .unwrap_err()
            .contains("slot 0 reports"));
    }

    #[test]
    fn bad_batches_are_protocol_errors_and_shutdown_stops() {
        let mut s = Scheduler::new(rules(1), ms(0));
        let mut h = header(9, 0, 2, 1);
        assert!(s.params(&h, &[0.0; 5]).unwrap_err().contains("values for"));
        h.level_sizes[0] = 4;
        assert!(s.params(&h, &[0.0; 8]).unwrap_err().contains("level sizes"));
        h.phase = 7;
        assert!(s.params(&h, &[]).unwrap_err().contains("unknown phase"));
        h.phase = Phase::Shutdown as u32;
        assert_eq!(s.params(&h, &[]), Ok(Params::Shutdown));
        assert!(s.is_shutdown());
    }

    #[test]
    fn params_of_a_job_are_its_sets_levels() {
        let mut h = header(9, 3, 2, 2);
        h.num_levels = 2;
        h.level_sizes[..2].copy_from_slice(&[2, 1]);
        h.lead_eval_episodes = 1;
        let p: Vec<f32> = (0..9).map(|v| v as f32).collect();
        // Job 0: the leading evaluation (set 0); job 3: training set 1 (payload set 2).
        assert_eq!(params_in(&h, &p, 0)[..2], [&[0.0, 1.0][..], &[2.0][..]]);
        assert_eq!(params_in(&h, &p, 3)[..2], [&[6.0, 7.0][..], &[8.0][..]]);
    }
}
