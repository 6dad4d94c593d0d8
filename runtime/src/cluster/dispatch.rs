//! Who runs which part of a batch: the trainer side of `fgrl cluster` as a
//! state machine without I/O. Events come in with the time they happened
//! (`now`), commands go out; the zenoh driver ([`super::trainer`]) does the
//! sending. Unit-tested with a fake clock, like the policy's scheduler.
//!
//! A batch (a generation's training sets, led by the previous generation's
//! evaluation) is cut into [`Part`]s as hosts ask for work, and how is the
//! [`Cut`]. By default ([`Cut::Stream`]) parts are small, at most an
//! eighth of a host's slots, and a host holds enough of them to fill its
//! slots and queue half as many jobs behind: its policy starts a queued job on each slot as
//! it frees up, and every part that comes back brings the next at once, so
//! a host's slots are fed about as `fgrl launch`'s are, and at the end of a
//! batch no host sits on jobs another could run. A host that finishes early
//! takes more, and a host with more slots holds more: shares follow
//! capacity. A host that is lost (its presence went away, or it was silent
//! past the timeout) gives its unfinished parts back; they are sent again,
//! whole, to the next host with room, and run from their seeds. Whichever
//! copy of a part finishes first is kept (a part's results are a function
//! of its seeds, so copies agree). Nothing here reorders results:
//! [`Dispatcher::take_results`] returns them in job order.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// Most parts a host holds at once: each is a batch of its own at the
/// host's policy, whose `params` channel must hold them all unread
/// ([`HOST_BATCH_QUEUE`]).
pub(crate) const MAX_HELD_PARTS: usize = 32;

/// The `processes.policy.batch_queue` of a worker host: room for
/// [`MAX_HELD_PARTS`] parts, and for parts sent again while the first copy
/// was still unread.
pub(crate) const HOST_BATCH_QUEUE: usize = MAX_HELD_PARTS + 8;

/// How a batch is cut into parts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Cut {
    /// Parts of at most an eighth of a host's slots (at least a set; and
    /// smaller as the batch runs out: the remaining jobs' share of half a
    /// round over the hosts); a host holds parts while their training jobs
    /// are fewer than its slots and half as many again (a leading
    /// evaluation does not count), and at most [`MAX_HELD_PARTS`]. The
    /// trainer learns that a slot is free only when the whole part that
    /// ran there comes back, so a part of one episode frees its room the
    /// moment the episode ends: with Walker's 8 slots, the hosts' slot
    /// occupancy matched `fgrl launch`'s (0.81–0.83), against 0.73–0.74
    /// with parts of half the slots.
    Stream,
    /// Each part fills the host's free slots; a host holds at most
    /// `parts` of them. The simplest cut: one part's slowest episode holds
    /// its slots, so it suits episodes of even length.
    Fill {
        /// Parts a host holds at once.
        parts: usize,
    },
}

/// A worker host's id (random, chosen by the host per process).
pub(crate) type HostId = u64;

/// A contiguous part of a batch.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Part {
    /// Index of the part in its batch (the order it was cut in).
    pub index: usize,
    /// Evaluation episodes leading the part (only the first part has any).
    pub lead_eval: usize,
    /// The batch's index of the part's first parameter set.
    pub first_set: usize,
    /// Parameter sets in the part.
    pub num_sets: usize,
}

impl Part {
    /// Episode jobs of the part, with `episodes_per_set` episodes per set.
    pub fn jobs(&self, episodes_per_set: usize) -> usize {
        self.lead_eval + self.num_sets * episodes_per_set
    }
}

/// What a batch holds: `lead_eval` evaluation episodes, then `num_sets`
/// parameter sets of `episodes_per_set` episodes each.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct BatchShape {
    /// Evaluation episodes leading the batch.
    pub lead_eval: usize,
    /// Training (or evaluation) sets.
    pub num_sets: usize,
    /// Episodes per set.
    pub episodes_per_set: usize,
}

/// What the driver must do.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Command {
    /// Send part `part` of the current batch to `host`.
    Send {
        /// Whom to.
        host: HostId,
        /// Index of the part.
        part: usize,
    },
    /// `host` is taken off the run: its parts went back to the queue.
    Lost {
        /// Who.
        host: HostId,
        /// Why, for the log.
        reason: String,
        /// Parts it held that now run again elsewhere.
        requeued: Vec<usize>,
    },
    /// `host` joined again while admitted (its worker started again, or it
    /// lost sight of the trainer): the parts it held went back to the
    /// queue, and it stays admitted.
    Rejoined {
        /// Who.
        host: HostId,
        /// Parts it held that run again.
        requeued: Vec<usize>,
    },
}

#[derive(Clone, Debug)]
struct HostState {
    slots: usize,
    in_flight: Vec<usize>,
    heard: Instant,
    parts_done: u64,
}

#[derive(Clone, Debug)]
enum PartState<R> {
    Queued,
    Running,
    Done(Vec<R>),
}

/// The dispatcher of one trainer: the hosts that joined and the parts of
/// the batch in flight. `R` is one episode's result.
#[derive(Debug)]
pub(crate) struct Dispatcher<R> {
    hosts: BTreeMap<HostId, HostState>,
    shape: Option<BatchShape>,
    parts: Vec<Part>,
    state: Vec<PartState<R>>,
    /// The first set not cut into a part yet.
    next_set: usize,
    timeout: Duration,
    /// How parts are cut.
    pub cut: Cut,
}

impl<R> Dispatcher<R> {
    /// No hosts, no batch; a host silent for `timeout` is lost.
    pub fn new(timeout: Duration) -> Self {
        Dispatcher {
            hosts: BTreeMap::new(),
            shape: None,
            parts: Vec::new(),
            state: Vec::new(),
            next_set: 0,
            timeout,
            cut: Cut::Stream,
        }
    }

    /// The same, cutting batches by `cut`.
    pub fn with_cut(self, cut: Cut) -> Self {
        Dispatcher { cut, ..self }
    }

    /// Hosts that joined and are not lost.
    pub fn hosts(&self) -> Vec<HostId> {
        self.hosts.keys().copied().collect()
    }

    /// Parts each host finished so far (not shown anywhere yet: a per-host
    /// progress view is left to do).
    #[cfg(test)]
    pub(crate) fn parts_done(&self) -> Vec<(HostId, u64)> {
        self.hosts.iter().map(|(&h, s)| (h, s.parts_done)).collect()
    }

    /// A host joined with `slots` environment slots (or joined again: then
    /// the parts it held run again, it lost them with its policy, and it
    /// stays admitted: [`Command::Rejoined`]).
    pub fn join(&mut self, host: HostId, slots: usize, now: Instant) -> Vec<Command> {
        let mut out = Vec::new();
        if let Some(old) = self.hosts.remove(&host) {
            let requeued = self.release(old);
            out.push(Command::Rejoined { host, requeued });
        }
        self.hosts.insert(
            host,
            HostState {
                slots: slots.max(1),
                in_flight: Vec::new(),
                heard: now,
                parts_done: 0,
            },
        );
        out.extend(self.assign());
        out
    }

    /// Something came from `host` (a heartbeat, returns).
    pub(crate) fn heard(&mut self, host: HostId, now: Instant) {
        if let Some(h) = self.hosts.get_mut(&host) {
            h.heard = now;
        }
    }

    /// `host` is gone (its presence token went away, its process died).
    pub fn lose(&mut self, host: HostId, reason: &str, _now: Instant) -> Vec<Command> {
        let Some(h) = self.hosts.remove(&host) else {
            return Vec::new();
        };
        let requeued = self.release(h);
        let mut out = vec![Command::Lost {
            host,
            reason: reason.to_string(),
            requeued,
        }];
        out.extend(self.assign());
        out
    }

    /// Queues again the running parts that `h` (taken out of the hosts)
    /// held and no other host holds; returns them.
    fn release(&mut self, h: HostState) -> Vec<usize> {
        let mut requeued = Vec::new();
        for p in h.in_flight {
            if matches!(self.state[p], PartState::Running) && !self.held_elsewhere(p) {
                self.state[p] = PartState::Queued;
                requeued.push(p);
            }
        }
        requeued
    }

    fn held_elsewhere(&self, part: usize) -> bool {
        self.hosts.values().any(|h| h.in_flight.contains(&part))
    }

    /// Hosts silent past the timeout are lost.
    pub fn tick(&mut self, now: Instant) -> Vec<Command> {
        let silent: Vec<HostId> = self
            .hosts
            .iter()
            .filter(|(_, h)| now.saturating_duration_since(h.heard) > self.timeout)
            .map(|(&id, _)| id)
            .collect();
        let mut out = Vec::new();
        for id in silent {
            let why = format!("silent for more than {:.1} s", self.timeout.as_secs_f64());
            out.extend(self.lose(id, &why, now));
        }
        out.extend(self.assign());
        out
    }

    /// Starts a batch of `shape`; the parts of a previous batch are
    /// forgotten (their late returns are the driver's to drop).
    pub fn start(&mut self, shape: BatchShape) -> Vec<Command> {
        self.shape = Some(BatchShape {
            episodes_per_set: shape.episodes_per_set.max(1),
            ..shape
        });
        self.parts.clear();
        self.state.clear();
        self.next_set = 0;
        for h in self.hosts.values_mut() {
            h.in_flight.clear();
        }
        self.assign()
    }

    /// The current batch's parts, as cut so far.
    pub fn parts(&self) -> &[Part] {
        &self.parts
    }

    /// `host` finished part `part` with `results` (one per job, in order).
    /// Results of a part already done (a copy that ran elsewhere too) are
    /// dropped; those of an unknown part or of the wrong length are refused,
    /// the error says why.
    pub fn done(
        &mut self,
        host: HostId,
        part: usize,
        results: Vec<R>,
        now: Instant,
    ) -> Result<Vec<Command>, String> {
        self.heard(host, now);
        let (Some(p), Some(shape)) = (self.parts.get(part), self.shape) else {
            return Err(format!("host {host:016x}: returns of unknown part {part}"));
        };
        let want = p.jobs(shape.episodes_per_set);
        if results.len() != want {
            return Err(format!(
                "host {host:016x}: part {part} with {} results, expected {want}",
                results.len()
            ));
        }
        if let Some(h) = self.hosts.get_mut(&host) {
            h.in_flight.retain(|&q| q != part);
        }
        if !matches!(self.state[part], PartState::Done(_)) {
            self.state[part] = PartState::Done(results);
            if let Some(h) = self.hosts.get_mut(&host) {
                h.parts_done += 1;
            }
        }
        Ok(self.assign())
    }

    /// `host` gives `part` back unfinished (it could not run it, or its
    /// results were not kept): it runs again, on whichever host has room.
    pub(crate) fn requeue(&mut self, host: HostId, part: usize, now: Instant) -> Vec<Command> {
        self.heard(host, now);
        if let Some(h) = self.hosts.get_mut(&host) {
            h.in_flight.retain(|&q| q != part);
        }
        if matches!(self.state.get(part), Some(PartState::Running)) && !self.held_elsewhere(part) {
            self.state[part] = PartState::Queued;
        }
        self.assign()
    }

    /// Every set of the batch was cut into parts and every part is done.
    pub fn finished(&self) -> bool {
        self.shape
            .is_some_and(|s| self.next_set >= s.num_sets && !self.parts.is_empty())
            && self.state.iter().all(|s| matches!(s, PartState::Done(_)))
    }

    /// The batch's results in job order, once [`finished`](Self::finished);
    /// the batch is over then.
    pub(crate) fn take_results(&mut self) -> Option<Vec<R>> {
        if !self.finished() {
            return None;
        }
        // Parts are cut in set order, so index order is job order.
        let mut out = Vec::new();
        for s in std::mem::take(&mut self.state) {
            if let PartState::Done(r) = s {
                out.extend(r);
            }
        }
        self.parts.clear();
        self.shape = None;
        Some(out)
    }

    /// Hosts with room get work, the one with the most room first (ties by
    /// fewer parts held, then by id): a requeued part if there is one, else
    /// a new part cut for the host.
    fn assign(&mut self) -> Vec<Command> {
        let mut out = Vec::new();
        let Some(shape) = self.shape else {
            return out;
        };
        loop {
            let requeued = self
                .state
                .iter()
                .position(|s| matches!(s, PartState::Queued));
            if requeued.is_none() && (self.next_set >= shape.num_sets && !self.parts.is_empty()) {
                break;
            }
            let best = self
                .hosts
                .iter()
                .filter_map(|(&id, h)| self.room(h, shape).map(|r| (id, h, r)))
                .max_by_key(|&(id, h, room)| {
                    (room, -(h.in_flight.len() as i64), std::cmp::Reverse(id))
                })
                .map(|(id, h, room)| (id, h.slots, room));
            let Some((host, slots, room)) = best else {
                break;
            };
            let part = match requeued {
                Some(p) => p,
                None => self.cut_next(shape, slots, room),
            };
            self.state[part] = PartState::Running;
            self.hosts
                .get_mut(&host)
                .expect("chosen host")
                .in_flight
                .push(part);
            out.push(Command::Send { host, part });
        }
        out
    }

    /// The jobs host `h` has room for (under [`Cut::Fill`] its free slots,
    /// negative when overbooked), `None` when it takes no part now.
    fn room(&self, h: &HostState, shape: BatchShape) -> Option<i64> {
        let eps = shape.episodes_per_set;
        match self.cut {
            Cut::Fill { parts } => {
                let busy: usize = h.in_flight.iter().map(|&p| self.parts[p].jobs(eps)).sum();
                (h.in_flight.len() < parts).then(|| h.slots as i64 - busy as i64)
            }
            Cut::Stream => {
                let held: usize = h
                    .in_flight
                    .iter()
                    .map(|&p| self.parts[p].num_sets * eps)
                    .sum();
                let room = (h.slots + stream_spare(h.slots)).saturating_sub(held);
                (h.in_flight.len() < MAX_HELD_PARTS && room > 0).then_some(room as i64)
            }
        }
    }

    /// Cuts the next part for a host of `slots` slots with room for `room`
    /// jobs (at least one set; the first part also carries the leading
    /// evaluation). [`Cut::Fill`]: as many sets as fill the slots.
    fn cut_next(&mut self, shape: BatchShape, slots: usize, room: i64) -> usize {
        let first = self.parts.is_empty();
        let lead = if first { shape.lead_eval } else { 0 };
        let eps = shape.episodes_per_set;
        let remaining = shape.num_sets - self.next_set;
        let want = match self.cut {
            Cut::Fill { .. } => slots.saturating_sub(lead).div_ceil(eps),
            Cut::Stream => {
                let share = (remaining * eps).div_ceil(2 * self.hosts.len().max(1));
                share.min(stream_part(slots)).min(room.max(0) as usize) / eps
            }
        };
        let num_sets = want.clamp(1, remaining.max(1));
        let index = self.parts.len();
        self.parts.push(Part {
            index,
            lead_eval: lead,
            first_set: self.next_set,
            num_sets,
        });
        self.state.push(PartState::Queued);
        self.next_set += num_sets;
        index
    }
}

/// Most jobs of a part for a host of `slots` slots under [`Cut::Stream`].
fn stream_part(slots: usize) -> usize {
    slots.div_ceil(8)
}

/// Jobs a host of `slots` slots holds beyond its slots under
/// [`Cut::Stream`]: what its policy starts while the parts that freed the
/// slots travel back and the next ones come.
fn stream_spare(slots: usize) -> usize {
    slots.div_ceil(2)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sends(cmds: &[Command]) -> Vec<(HostId, usize)> {
        cmds.iter()
            .filter_map(|c| match c {
                Command::Send { host, part } => Some((*host, *part)),
                _ => None,
            })
            .collect()
    }

    /// The results of part `part` as a host would compute them: each job's
    /// index in the whole batch (so job order is checkable).
    fn results(d: &Dispatcher<usize>, part: usize) -> Vec<usize> {
        let p = d.parts()[part];
        let start = if p.lead_eval > 0 {
            0
        } else {
            d.shape.unwrap().lead_eval
        };
        let eps = d.shape.unwrap().episodes_per_set;
        let first_job = start + p.first_set * eps;
        (first_job..first_job + p.jobs(eps)).collect()
    }

    fn shape(lead_eval: usize, num_sets: usize, eps: usize) -> BatchShape {
        BatchShape {
            lead_eval,
            num_sets,
            episodes_per_set: eps,
        }
    }

    fn finish(d: &mut Dispatcher<usize>, host: HostId, part: usize, t: Instant) -> Vec<Command> {
        let r = results(d, part);
        d.done(host, part, r, t).unwrap()
    }

    #[test]
    fn parts_follow_capacity_and_results_come_back_in_job_order() {
        let t0 = Instant::now();
        let mut d = Dispatcher::<usize>::new(Duration::from_secs(5));
        d.cut = Cut::Fill { parts: 2 };
        assert!(d.start(shape(3, 20, 2)).is_empty(), "no host yet");
        // Host 1: 8 slots; the first part carries the 3 evaluation episodes.
        assert_eq!(sends(&d.join(1, 8, t0)), vec![(1, 0), (1, 1)]);
        assert_eq!(
            d.parts()[0],
            Part {
                index: 0,
                lead_eval: 3,
                first_set: 0,
                num_sets: 3
            }
        );
        assert_eq!(
            d.parts()[1],
            Part {
                index: 1,
                lead_eval: 0,
                first_set: 3,
                num_sets: 4
            }
        );
        // Host 2 has twice the slots: twice the sets per part.
        assert_eq!(sends(&d.join(2, 16, t0)), vec![(2, 2), (2, 3)]);
        assert_eq!((d.parts()[2].first_set, d.parts()[2].num_sets), (7, 8));
        assert_eq!(
            (d.parts()[3].first_set, d.parts()[3].num_sets),
            (15, 5),
            "the rest"
        );
        for (h, p) in [(2, 3), (1, 1), (2, 2)] {
            assert!(
                sends(&finish(&mut d, h, p, t0)).is_empty(),
                "nothing left to cut"
            );
        }
        assert!(!d.finished());
        finish(&mut d, 1, 0, t0);
        assert!(d.finished());
        assert_eq!(d.take_results().unwrap(), (0..3 + 40).collect::<Vec<_>>());
        assert_eq!(d.parts_done(), vec![(1, 2), (2, 2)]);
    }

    #[test]
    fn a_host_that_finishes_early_takes_more() {
        let t0 = Instant::now();
        let mut d = Dispatcher::<usize>::new(Duration::from_secs(5));
        d.cut = Cut::Fill { parts: 2 };
        d.join(1, 4, t0);
        d.join(2, 4, t0);
        let first = sends(&d.start(shape(0, 40, 1)));
        assert_eq!(first, vec![(1, 0), (2, 1), (1, 2), (2, 3)]);
        // Host 2 is fast: every part it finishes brings it the next one.
        let mut by_host = BTreeMap::<HostId, usize>::new();
        for p in [1, 3] {
            let next = sends(&finish(&mut d, 2, p, t0));
            assert_eq!(next.len(), 1);
            assert_eq!(next[0].0, 2);
        }
        // Host 2 drains the rest while host 1 sits on its first two parts.
        while let Some(&p) = d.hosts[&2].in_flight.first() {
            *by_host.entry(2).or_default() += 1;
            finish(&mut d, 2, p, t0);
        }
        assert_eq!(d.hosts[&1].in_flight, vec![0, 2]);
        assert_eq!(
            by_host[&2],
            10 - 2 - 2,
            "every part but host 1's two and its first two"
        );
        finish(&mut d, 1, 0, t0);
        finish(&mut d, 1, 2, t0);
        assert_eq!(d.take_results().unwrap(), (0..40).collect::<Vec<_>>());
    }

    #[test]
    fn a_lost_hosts_parts_run_again_elsewhere_and_late_copies_are_not_kept() {
        let t0 = Instant::now();
        let mut d = Dispatcher::<usize>::new(Duration::from_secs(5));
        d.cut = Cut::Fill { parts: 2 };
        d.join(1, 1, t0);
        d.join(2, 1, t0);
        d.start(shape(0, 6, 1));
        // Host 1 holds parts 0 and 2, host 2 parts 1 and 3.
        let cmds = d.lose(1, "presence went away", t0);
        assert_eq!(
            cmds[0],
            Command::Lost {
                host: 1,
                reason: "presence went away".into(),
                requeued: vec![0, 2]
            }
        );
        assert!(sends(&cmds).is_empty(), "host 2 is full");
        // Requeued parts go out before new ones are cut.
        assert_eq!(sends(&finish(&mut d, 2, 1, t0)), vec![(2, 0)]);
        // A late copy from the lost host counts once; the part is not sent again.
        let late = results(&d, 0);
        assert!(sends(&d.done(1, 0, late, t0).unwrap()).is_empty());
        assert_eq!(sends(&finish(&mut d, 2, 0, t0)), vec![(2, 2)]);
        // Then new parts are cut again.
        assert_eq!(sends(&finish(&mut d, 2, 3, t0)), vec![(2, 4)]);
        assert_eq!(sends(&finish(&mut d, 2, 2, t0)), vec![(2, 5)]);
        finish(&mut d, 2, 4, t0);
        finish(&mut d, 2, 5, t0);
        assert_eq!(d.take_results().unwrap(), (0..6).collect::<Vec<_>>());
    }

    #[test]
    fn a_silent_host_is_lost_after_the_timeout() {
        let t0 = Instant::now();
        let mut d = Dispatcher::<usize>::new(Duration::from_secs(5));
        d.cut = Cut::Fill { parts: 1 };
        d.join(1, 1, t0);
        d.join(2, 1, t0);
        d.start(shape(0, 2, 1));
        d.heard(2, t0 + Duration::from_secs(4));
        assert!(d.tick(t0 + Duration::from_secs(4)).is_empty());
        let cmds = d.tick(t0 + Duration::from_secs(6));
        assert!(
            matches!(&cmds[0], Command::Lost { host: 1, requeued, .. } if requeued == &vec![0])
        );
        assert!(sends(&cmds).is_empty(), "host 2 still holds part 1");
        assert_eq!(d.hosts(), vec![2]);
        assert_eq!(sends(&finish(&mut d, 2, 1, t0)), vec![(2, 0)]);
    }

    #[test]
    fn a_host_joining_mid_batch_takes_work_and_wrong_results_are_refused() {
        let t0 = Instant::now();
        let mut d = Dispatcher::<usize>::new(Duration::from_secs(5));
        d.cut = Cut::Fill { parts: 2 };
        d.join(1, 1, t0);
        d.start(shape(0, 6, 1));
        assert_eq!(sends(&d.join(2, 2, t0)), vec![(2, 2), (2, 3)]);
        assert_eq!(d.parts()[2].num_sets, 2);
        assert!(d
            .done(2, 2, vec![1], t0)
            .unwrap_err()
            .contains("expected 2"));
        assert!(d
            .done(2, 9, vec![1], t0)
            .unwrap_err()
            .contains("unknown part"));
        // Joining again (a restarted host process keeps no parts): it stays
        // admitted and gets its parts again.
        let cmds = d.join(1, 1, t0);
        assert_eq!(
            cmds[0],
            Command::Rejoined {
                host: 1,
                requeued: vec![0, 1]
            }
        );
        assert_eq!(sends(&cmds), vec![(1, 0), (1, 1)]);
        assert_eq!(d.hosts(), vec![1, 2]);
    }

    #[test]
    fn a_part_given_back_runs_again_and_an_evaluation_alone_is_one_part() {
        let t0 = Instant::now();
        let mut d = Dispatcher::<usize>::new(Duration::from_secs(5));
        d.cut = Cut::Fill { parts: 2 };
        d.join(1, 8, t0);
        assert_eq!(sends(&d.start(shape(0, 1, 5))), vec![(1, 0)]);
        assert_eq!(d.parts().len(), 1);
        assert_eq!(sends(&d.requeue(1, 0, t0)), vec![(1, 0)]);
        finish(&mut d, 1, 0, t0);
        assert_eq!(d.take_results().unwrap(), (0..5).collect::<Vec<_>>());
        assert!(d.take_results().is_none(), "the batch is over");
    }

    /// Finishes the oldest part of whichever host holds one, until the
    /// batch is done; the sizes (in sets) of the parts as cut.
    fn drain(d: &mut Dispatcher<usize>, t: Instant) -> Vec<usize> {
        while let Some((&h, _)) = d.hosts.iter().find(|(_, s)| !s.in_flight.is_empty()) {
            let p = d.hosts[&h].in_flight[0];
            finish(d, h, p, t);
        }
        d.parts().iter().map(|p| p.num_sets).collect()
    }

    /// Training jobs `host` holds.
    fn held(d: &Dispatcher<usize>, host: HostId) -> usize {
        let eps = d.shape.unwrap().episodes_per_set;
        d.hosts[&host]
            .in_flight
            .iter()
            .map(|&p| d.parts()[p].num_sets * eps)
            .sum()
    }

    #[test]
    fn streamed_parts_fill_a_hosts_slots_and_half_again_and_shrink_at_the_end() {
        let t0 = Instant::now();
        let mut d = Dispatcher::<usize>::new(Duration::from_secs(5));
        d.join(1, 8, t0);
        d.join(2, 8, t0);
        // Walker's batch: 8 evaluation episodes, then 64 sets of one episode.
        d.start(shape(8, 64, 1));
        assert_eq!(d.parts()[0].lead_eval, 8, "the first part leads");
        assert_eq!(d.parts()[0].num_sets, 1, "an eighth of 8 slots");
        // Each host holds 8 + 4 training jobs (the evaluation aside).
        assert_eq!((held(&d, 1), held(&d, 2)), (12, 12));
        assert_eq!(d.hosts[&2].in_flight.len(), 12);
        // A part that comes back brings as much again, at once.
        let p = d.hosts[&2].in_flight[0];
        let next = sends(&finish(&mut d, 2, p, t0));
        assert!(next.iter().all(|&(h, _)| h == 2), "{next:?}");
        assert_eq!(held(&d, 2), 12);
        let sizes = drain(&mut d, t0);
        assert!(sizes.iter().all(|&n| n == 1), "{sizes:?}");
        assert_eq!(d.take_results().unwrap(), (0..72).collect::<Vec<_>>());
    }

    #[test]
    fn streamed_parts_of_a_large_host_shrink_at_the_end() {
        let t0 = Instant::now();
        let mut d = Dispatcher::<usize>::new(Duration::from_secs(5));
        d.join(1, 64, t0);
        d.join(2, 64, t0);
        d.start(shape(0, 512, 1));
        let sizes = drain(&mut d, t0);
        assert_eq!(sizes[0], 8, "an eighth of 64 slots");
        assert!(sizes.iter().all(|&n| (1..=8).contains(&n)), "{sizes:?}");
        // The remaining jobs' share of half a round: smaller at the end.
        assert!(
            sizes[sizes.len() - 4..].iter().all(|&n| n <= 2),
            "{sizes:?}"
        );
        assert_eq!(sizes.last(), Some(&1), "{sizes:?}");
        assert_eq!(sizes.iter().sum::<usize>(), 512);
        assert_eq!(d.take_results().unwrap(), (0..512).collect::<Vec<_>>());
    }

    #[test]
    fn streamed_parts_of_several_episodes_are_whole_sets() {
        let t0 = Instant::now();
        let mut d = Dispatcher::<usize>::new(Duration::from_secs(5));
        d.join(1, 8, t0);
        // Clustering's batch: 64 evaluation episodes, 64 sets of 4 episodes.
        d.start(shape(64, 64, 4));
        assert_eq!(d.parts()[0].jobs(4), 64 + 4);
        // 12 training jobs of room: three parts of one set.
        assert_eq!(d.hosts[&1].in_flight.len(), 3);
        let sizes = drain(&mut d, t0);
        assert!(sizes.iter().all(|&n| n == 1), "{sizes:?}");
        let want: Vec<usize> = (0..64 + 256).collect();
        assert_eq!(d.take_results().unwrap(), want);
    }

    #[test]
    fn a_host_holds_at_most_max_held_parts() {
        let t0 = Instant::now();
        let mut d = Dispatcher::<usize>::new(Duration::from_secs(5));
        // A large host among many small ones: parts of 2 sets (80 sets'
        // share of half a round over 21 hosts), room for 96 jobs.
        d.join(1, 64, t0);
        for h in 2..=21 {
            d.join(h, 1, t0);
        }
        d.start(shape(0, 80, 1));
        assert_eq!(d.parts()[0].num_sets, 2);
        assert_eq!(d.hosts[&1].in_flight.len(), MAX_HELD_PARTS);
        assert!(held(&d, 1) < 96, "the cap, not the room, stopped it");
        drain(&mut d, t0);
        assert_eq!(d.take_results().unwrap(), (0..80).collect::<Vec<_>>());
    }

    #[test]
    fn a_lost_hosts_streamed_parts_run_on_the_other() {
        let t0 = Instant::now();
        let mut d = Dispatcher::<usize>::new(Duration::from_secs(5));
        d.join(1, 8, t0);
        d.join(2, 8, t0);
        d.start(shape(8, 64, 1));
        let held_by_1 = d.hosts[&1].in_flight.clone();
        let cmds = d.lose(1, "killed", t0);
        assert!(
            matches!(&cmds[0], Command::Lost { host: 1, requeued, .. } if *requeued == held_by_1)
        );
        drain(&mut d, t0);
        assert_eq!(d.hosts(), vec![2]);
        assert_eq!(d.take_results().unwrap(), (0..72).collect::<Vec<_>>());
    }
}
