//! Who runs which part of a batch: the trainer side of `fgrl cluster` as a
//! state machine without I/O. Events come in with the time they happened
//! (`now`), commands go out; the zenoh driver ([`super::trainer`]) does the
//! sending. Unit-tested with a fake clock, like the policy's scheduler.
//!
//! A batch (a generation's training sets, led by the previous generation's
//! evaluation) is cut into [`Part`]s as hosts ask for work: a host with room
//! gets the next contiguous range of sets, as many as fill its environment
//! slots (the first part also carries the leading evaluation). Every host
//! holds at most [`Dispatcher::max_in_flight`] parts, so one that finishes
//! early takes the next part, and a host with more slots gets larger parts:
//! shares follow capacity. A host that is lost (its presence went away, or
//! it was silent past the timeout) gives its unfinished parts back; they are
//! sent again, whole, to the next host with room, and run from their seeds.
//! Whichever copy of a part finishes first is kept (a part's results are a
//! function of its seeds, so copies agree). Nothing here reorders results:
//! [`Dispatcher::take_results`] returns them in job order.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// Parts a host holds at once by default ([`Dispatcher::max_in_flight`]):
/// one running and one queued behind it at the host's policy.
pub(crate) const HELD_PARTS: usize = 2;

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
    /// Parts a host may hold at once: one running, one waiting behind it so
    /// that the host never waits for the network between parts.
    pub max_in_flight: usize,
    /// Guided self-scheduling: a part is at least the remaining sets' share
    /// of half a round over the hosts (large parts first, small at the end),
    /// so a host's policy waits for a part's longest episode less often.
    pub guided: bool,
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
            max_in_flight: HELD_PARTS,
            guided: true,
        }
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

    /// Hosts with room get work, the one with the most free slots first
    /// (ties by fewer parts held, then by id): a requeued part if there is
    /// one, else a new part cut to fill the host's free slots.
    fn assign(&mut self) -> Vec<Command> {
        let mut out = Vec::new();
        let Some(shape) = self.shape else {
            return out;
        };
        let eps = shape.episodes_per_set;
        loop {
            let requeued = self
                .state
                .iter()
                .position(|s| matches!(s, PartState::Queued));
            if requeued.is_none() && (self.next_set >= shape.num_sets && !self.parts.is_empty()) {
                break;
            }
            let parts = &self.parts;
            let free = |h: &HostState| -> i64 {
                let busy: usize = h.in_flight.iter().map(|&p| parts[p].jobs(eps)).sum();
                h.slots as i64 - busy as i64
            };
            let best = self
                .hosts
                .iter()
                .filter(|(_, h)| h.in_flight.len() < self.max_in_flight)
                .max_by_key(|(&id, h)| {
                    (free(h), -(h.in_flight.len() as i64), std::cmp::Reverse(id))
                })
                .map(|(&id, h)| (id, h.slots));
            let Some((host, slots)) = best else { break };
            let part = match requeued {
                Some(p) => p,
                None => self.cut_next(shape, slots),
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

    /// Cuts the next part: as many sets as fill `slots` (at least one; the
    /// leading evaluation's episodes count in the first part's), or more
    /// when [`Dispatcher::guided`] (then in whole rounds of `slots`).
    fn cut_next(&mut self, shape: BatchShape, slots: usize) -> usize {
        let first = self.parts.is_empty();
        let lead = if first { shape.lead_eval } else { 0 };
        let eps = shape.episodes_per_set;
        let remaining = shape.num_sets - self.next_set;
        let mut want = slots.saturating_sub(lead).div_ceil(eps).max(1);
        if self.guided {
            want = want.max(remaining.div_ceil(2 * self.hosts.len().max(1)));
            // Whole rounds of the host's slots: every part is a batch of its
            // own to the host's policy, so one that ends with a partial
            // round leaves slots idle for an episode's length.
            let slots = slots.max(1);
            let rounds = (lead + want * eps).div_ceil(slots);
            want = ((rounds * slots).saturating_sub(lead) / eps).max(1);
        }
        let num_sets = want.min(remaining);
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
        d.guided = false;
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
        d.guided = false;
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
        d.guided = false;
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
        d.guided = false;
        d.join(1, 1, t0);
        d.join(2, 1, t0);
        d.max_in_flight = 1;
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
        d.guided = false;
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
        d.guided = false;
        d.join(1, 8, t0);
        assert_eq!(sends(&d.start(shape(0, 1, 5))), vec![(1, 0)]);
        assert_eq!(d.parts().len(), 1);
        assert_eq!(sends(&d.requeue(1, 0, t0)), vec![(1, 0)]);
        finish(&mut d, 1, 0, t0);
        assert_eq!(d.take_results().unwrap(), (0..5).collect::<Vec<_>>());
        assert!(d.take_results().is_none(), "the batch is over");
    }

    #[test]
    fn guided_parts_start_large_and_shrink_to_the_slots() {
        let t0 = Instant::now();
        let mut d = Dispatcher::<usize>::new(Duration::from_secs(5));
        d.join(1, 4, t0);
        d.join(2, 4, t0);
        d.start(shape(0, 40, 1));
        // Drain in whatever order the hosts get parts.
        while let Some((&h, _)) = d.hosts.iter().find(|(_, s)| !s.in_flight.is_empty()) {
            let p = d.hosts[&h].in_flight[0];
            finish(&mut d, h, p, t0);
        }
        let sizes: Vec<usize> = d.parts().iter().map(|p| p.num_sets).collect();
        assert_eq!(
            sizes[0], 12,
            "a quarter of 40 sets over two hosts, in whole rounds of 4 slots: {sizes:?}"
        );
        assert!(
            sizes[..sizes.len() - 1].iter().all(|n| n % 4 == 0),
            "whole rounds but the rest: {sizes:?}"
        );
        assert!(sizes.windows(2).all(|w| w[0] >= w[1]), "{sizes:?}");
        assert!(
            sizes[..sizes.len() - 1].iter().all(|&n| n >= 4),
            "{sizes:?}"
        );
        assert!(
            sizes.len() < 10,
            "fewer parts than one per 4 slots: {sizes:?}"
        );
        assert_eq!(d.take_results().unwrap(), (0..40).collect::<Vec<_>>());
    }

    #[test]
    fn guided_parts_with_a_leading_evaluation_are_whole_rounds_of_the_hosts_slots() {
        let t0 = Instant::now();
        let mut d = Dispatcher::<usize>::new(Duration::from_secs(5));
        d.join(1, 8, t0);
        d.join(2, 8, t0);
        // Walker's batch: 8 evaluation episodes, then 64 sets of one episode.
        d.start(shape(8, 64, 1));
        while let Some((&h, _)) = d.hosts.iter().find(|(_, s)| !s.in_flight.is_empty()) {
            let p = d.hosts[&h].in_flight[0];
            finish(&mut d, h, p, t0);
        }
        let jobs: Vec<usize> = d.parts().iter().map(|p| p.jobs(1)).collect();
        assert!(jobs.iter().all(|j| j % 8 == 0), "{jobs:?}");
        assert_eq!(jobs.iter().sum::<usize>(), 72);
        assert_eq!(d.parts()[0].lead_eval, 8);
        assert_eq!(d.take_results().unwrap(), (0..72).collect::<Vec<_>>());
    }
}
