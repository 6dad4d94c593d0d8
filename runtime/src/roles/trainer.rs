//! `fgrl trainer`: the in-process [`Experiment`] (run folder, metrics,
//! checkpoints, resume) whose episodes run on the policy and simulator
//! processes through [`IpcRunner`].

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

use fgrl_ipc::channels;
use fgrl_ipc::client::stats_from_wire;
use fgrl_ipc::profiler::{Hop, Profiler};
use fgrl_ipc::protocol::{
    check_peer, now_ns, random_id, returns_kind, EpisodeReturn, ParamsHeader, Phase, ReturnsHeader,
    MAX_LEVELS,
};
use fgrl_ipc::{IpcError, Receiver, RunNode, Sender, Waiter, Wakeup, LIVENESS_TICK};

use super::RoleError;
use crate::config::RunConfig;
use crate::metrics::GenerationRecord;
use crate::processes::ProcessGraph;
use crate::rollout::EpisodeResult;
use crate::train::{BatchPhase, EpisodeBatch, EpisodeRunner, Experiment, NewLimits, TrainError};

/// Runs an [`Experiment`]'s episode batches on the policy and simulator
/// processes: one `params` sample out, one `returns` sample back per batch.
///
/// The batch is sent again until the policy acknowledges it (a hello naming
/// it), and again whenever a policy with another session says hello (the
/// policy was restarted and lost it), so a policy crash costs the batch's
/// episodes, never the generation.
pub struct IpcRunner {
    node: RunNode,
    params_tx: Sender<f32, ParamsHeader>,
    returns_rx: Receiver<EpisodeReturn, ReturnsHeader>,
    waiter: Waiter,
    sizes: Vec<usize>,
    prof: Profiler,
    checkpoint_every: u64,
    session: u64,
    policy_wait: Duration,
    /// Batches sent and not answered, oldest first.
    in_flight: Vec<InFlight>,
    /// Returns [`IpcRunner::exchange`] received for other tickets.
    completed: Vec<(u64, Vec<EpisodeReturn>)>,
    next_ticket: u64,
    /// Since when no policy process is connected.
    policy_missing: Option<Instant>,
    /// The policy went away since the last (re)send.
    policy_lost: bool,
    last_reap: Instant,
    /// Set by another thread when [`Self::poll`] should return early.
    wakeup: Option<Arc<Wakeup>>,
}

/// Why a batch in flight is sent again.
#[derive(Clone, Copy)]
enum Resend {
    /// No policy acknowledged it within [`ACK_TIMEOUT`].
    NoAck,
    /// The policy that had it went away, or another one said hello.
    PolicyRestarted,
}

/// A batch sent to the policy and not answered yet.
struct InFlight {
    ticket: u64,
    header: ParamsHeader,
    /// Its payload, for sending it again.
    sets: Vec<Vec<Vec<f32>>>,
    first_sent_ns: u64,
    sent_at: Instant,
    /// The policy session that acknowledged it.
    acked_by: Option<u64>,
}

/// How long the trainer waits for the policy to acknowledge a batch before it sends it again.
pub(crate) const ACK_TIMEOUT: Duration = Duration::from_secs(1);

impl IpcRunner {
    /// Joins the run and waits up to `policy_wait` for the policy process to
    /// appear (and, later, for it to come back when it went away); the latency
    /// counters go to `profile_dir` every `checkpoint_every` generations and at the end.
    pub fn connect(
        node: RunNode,
        sizes: Vec<usize>,
        profile_dir: Option<PathBuf>,
        checkpoint_every: u64,
        graph: &ProcessGraph,
    ) -> Result<Self, IpcError> {
        let policy_wait = graph.policy_wait;
        if sizes.len() > MAX_LEVELS {
            return Err(IpcError::Protocol(format!(
                "{} levels; the protocol carries at most {MAX_LEVELS}",
                sizes.len()
            )));
        }
        let returns_rx = node.receiver_with::<EpisodeReturn, ReturnsHeader>(
            channels::RETURNS,
            channels::returns_ports(graph.batch_queue),
        )?;
        let total: usize = sizes.iter().sum();
        let params_tx = node.sender_with::<f32, ParamsHeader>(
            channels::PARAMS,
            total * 8,
            channels::params_ports(graph.batch_queue),
        )?;
        params_tx.wait_connected(&node, policy_wait)?;
        Ok(IpcRunner {
            node,
            params_tx,
            returns_rx,
            waiter: Waiter::new()?,
            sizes,
            prof: Profiler::new("trainer", 0, profile_dir),
            checkpoint_every: checkpoint_every.max(1),
            session: random_id(),
            policy_wait,
            in_flight: Vec::new(),
            completed: Vec::new(),
            next_ticket: 0,
            policy_missing: None,
            policy_lost: false,
            last_reap: Instant::now(),
            wakeup: None,
        })
    }

    fn header(&self, phase: Phase) -> ParamsHeader {
        let mut h = ParamsHeader {
            phase: phase as u32,
            num_levels: self.sizes.len() as u32,
            trainer_session: self.session,
            ..ParamsHeader::default()
        };
        for (d, &s) in h.level_sizes.iter_mut().zip(&self.sizes) {
            *d = s as u32;
        }
        h
    }

    fn send_batch(&self, sets: &[Vec<Vec<f32>>], h: &mut ParamsHeader) -> Result<(), IpcError> {
        let set_len = h.set_len();
        self.params_tx.send(sets.len() * set_len, |out| {
            let mut at = 0;
            for level in sets.iter().flatten() {
                out[at..at + level.len()].copy_from_slice(level);
                at += level.len();
            }
            h.sent_ns = now_ns();
            *h
        })
    }

    /// Runs `batch`, led by the evaluation `lead` of the previous
    /// generation's means when given; the results of every job, the lead's first.
    fn run_batch(
        &mut self,
        batch: &EpisodeBatch,
        lead: Option<&EpisodeBatch>,
    ) -> Result<Vec<EpisodeResult>, IpcError> {
        let phase = match batch.phase {
            BatchPhase::Train => Phase::Train,
            BatchPhase::Eval => Phase::Eval,
        };
        let mut h = self.header(phase);
        h.generation = batch.generation;
        h.run_seed = batch.run_seed;
        h.common_seeds = batch.common_seeds as u32;
        h.num_sets = batch.param_sets.len() as u32;
        h.episodes_per_set = batch.episodes_per_set as u32;
        if let Some(e) = lead {
            if !e.can_lead(batch) {
                return Err(IpcError::Protocol(format!(
                    "an evaluation of generation {} cannot lead the training batch of generation {}",
                    e.generation, batch.generation
                )));
            }
            h.lead_eval_episodes = e.num_jobs() as u32;
        }
        if phase == Phase::Train && batch.generation.is_multiple_of(self.checkpoint_every) {
            self.prof.write();
        }
        let sets: Vec<&Vec<Vec<f32>>> = lead
            .iter()
            .flat_map(|e| e.param_sets.iter())
            .chain(batch.param_sets.iter())
            .collect();
        for set in &sets {
            let lens: Vec<usize> = set.iter().map(|p| p.len()).collect();
            if lens != self.sizes {
                return Err(IpcError::Protocol(format!(
                    "parameter set of sizes {lens:?}, expected {:?}",
                    self.sizes
                )));
            }
        }
        let levels = self.sizes.len();
        Ok(self
            .exchange(&mut h, &sets)?
            .iter()
            .map(|r| EpisodeResult {
                returns: r.returns[..levels].to_vec(),
                steps: r.steps,
                stats: stats_from_wire(r.flags, r.success, r.nmi),
            })
            .collect())
    }

    /// A batch header of this runner's levels and session, for `phase`
    /// (what a worker host of `fgrl cluster` fills in for a part of a
    /// generation).
    pub(crate) fn batch_header(&self, phase: Phase) -> ParamsHeader {
        self.header(phase)
    }

    /// Sends the batch `h` with the parameter sets `sets` (the payload, in
    /// order) to the policy and waits for its returns, in job order with
    /// their tags checked; sent again until the policy acknowledges it and
    /// whenever a restarted policy says hello.
    pub fn exchange(
        &mut self,
        h: &mut ParamsHeader,
        sets: &[&Vec<Vec<f32>>],
    ) -> Result<Vec<EpisodeReturn>, IpcError> {
        let ticket = self.submit(h, sets.iter().map(|s| (*s).clone()).collect())?;
        loop {
            if let Some(k) = self.completed.iter().position(|(t, _)| *t == ticket) {
                return Ok(self.completed.swap_remove(k).1);
            }
            let done = self.poll(LIVENESS_TICK)?;
            self.completed.extend(done);
        }
    }

    /// Sends the batch `h` with the parameter sets `sets` to the policy
    /// without waiting for it: its returns come from [`Self::poll`] under
    /// the ticket returned. The policy queues batches of this runner behind
    /// the one it runs (a worker host of `fgrl cluster` keeps the next part
    /// of a generation there, so that its slots never wait for it).
    pub(crate) fn submit(
        &mut self,
        h: &mut ParamsHeader,
        sets: Vec<Vec<Vec<f32>>>,
    ) -> Result<u64, IpcError> {
        self.send_batch(&sets, h)?;
        self.next_ticket += 1;
        self.in_flight.push(InFlight {
            ticket: self.next_ticket,
            header: *h,
            sets,
            first_sent_ns: h.sent_ns,
            sent_at: Instant::now(),
            acked_by: None,
        });
        Ok(self.next_ticket)
    }

    /// Lets another thread end a [`Self::poll`] early with
    /// [`Wakeup::wake`] (a worker host's zenoh callbacks, when a part came).
    /// The owner clears it before it looks at what came.
    pub(crate) fn set_wakeup(&mut self, wakeup: Arc<Wakeup>) {
        self.wakeup = Some(wakeup);
    }

    /// Forgets the batches in flight (their trainer went away): returns of
    /// theirs that still come are ignored.
    pub(crate) fn abandon(&mut self) {
        self.in_flight.clear();
        self.completed.clear();
    }

    /// Waits up to `timeout` for returns of the batches in flight: those
    /// that came (ticket, returns in job order with their tags checked),
    /// possibly none. Sends a batch again when the policy has not
    /// acknowledged it within [`ACK_TIMEOUT`] or a restarted policy says
    /// hello; an error when no policy process is there for longer than the
    /// run allows.
    pub(crate) fn poll(
        &mut self,
        timeout: Duration,
    ) -> Result<Vec<(u64, Vec<EpisodeReturn>)>, IpcError> {
        let deadline = Instant::now() + timeout;
        let mut done = Vec::new();
        loop {
            while let Some(sample) = self.returns_rx.try_receive()? {
                let recv_ns = now_ns();
                let rh = *sample.user_header();
                check_peer(self.returns_rx.channel(), rh.version, rh.fingerprint)
                    .map_err(IpcError::Protocol)?;
                let names = |h: &ParamsHeader| {
                    rh.trainer_session == h.trainer_session
                        && rh.generation == h.generation
                        && rh.phase == h.phase
                };
                if rh.kind == returns_kind::HELLO {
                    let mut resend = Vec::new();
                    for (k, f) in self.in_flight.iter_mut().enumerate() {
                        if rh.has_batch != 0 && names(&f.header) {
                            f.acked_by = Some(rh.policy_session);
                        } else if f.acked_by.is_some_and(|p| p != rh.policy_session) {
                            resend.push(k);
                        }
                    }
                    for k in resend {
                        self.resend(k, Resend::PolicyRestarted)?;
                    }
                    continue;
                }
                let first_tag = sample.payload().first().map(|r| r.tag);
                let Some(k) = self
                    .in_flight
                    .iter()
                    .position(|f| names(&f.header) && first_tag == Some(f.header.job(0).tag))
                else {
                    // Returns of a batch of an earlier trainer process, or a
                    // second copy of one (run again by a restarted policy).
                    continue;
                };
                let f = self.in_flight.remove(k);
                let h = f.header;
                let g = h.generation;
                self.prof
                    .record(Hop::ReturnsToTrainer, rh.sent_ns, recv_ns, 0, g);
                self.prof.record(Hop::Batch, f.first_sent_ns, recv_ns, 0, g);
                if rh.num_episodes as usize != h.num_jobs()
                    || sample.payload().len() != h.num_jobs()
                {
                    return Err(IpcError::Protocol(format!(
                        "returns of generation {} phase {} with {} episodes; expected {}",
                        rh.generation,
                        rh.phase,
                        rh.num_episodes,
                        h.num_jobs()
                    )));
                }
                let returns = sample
                    .payload()
                    .iter()
                    .enumerate()
                    .map(|(j, r)| {
                        let want = h.job(j).tag;
                        if r.tag != want {
                            return Err(IpcError::Protocol(format!(
                                "returns: job {j} holds {:?}, expected {want:?}",
                                r.tag
                            )));
                        }
                        Ok(*r)
                    })
                    .collect::<Result<Vec<_>, _>>()?;
                done.push((f.ticket, returns));
            }
            if !done.is_empty() {
                return Ok(done);
            }
            if self.params_tx.connected() {
                let late: Vec<usize> = (0..self.in_flight.len())
                    .filter(|&k| {
                        let f = &self.in_flight[k];
                        f.acked_by.is_none() && f.sent_at.elapsed() > ACK_TIMEOUT
                    })
                    .collect();
                let why = if !late.is_empty() && std::mem::take(&mut self.policy_lost) {
                    Resend::PolicyRestarted
                } else {
                    Resend::NoAck
                };
                for k in late {
                    self.resend(k, why)?;
                }
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(done);
            }
            let woke = self.waiter.wait_which_or(
                [self.returns_rx.listener()],
                self.wakeup.as_deref(),
                (deadline - now).min(LIVENESS_TICK),
            )?;
            if self.wakeup.is_some() && fgrl_ipc::woken(woke, 1) {
                // The owner has something to look at (a worker host's part
                // came over the network): it calls again when done.
                return Ok(done);
            }
            if self.last_reap.elapsed() >= LIVENESS_TICK {
                self.last_reap = Instant::now();
                // A killed policy's ports linger until its node is removed.
                self.node.reap_dead()?;
                if self.params_tx.connected() {
                    self.policy_missing = None;
                } else {
                    for f in &mut self.in_flight {
                        f.acked_by = None;
                    }
                    self.policy_lost = true;
                    let t = *self.policy_missing.get_or_insert_with(Instant::now);
                    if t.elapsed() > self.policy_wait {
                        return Err(IpcError::PeerGone(format!(
                            "no policy process for {:.0} s (processes.trainer.policy_wait)",
                            self.policy_wait.as_secs_f64()
                        )));
                    }
                }
            }
        }
    }

    /// Sends batch `k` in flight again (`why`: for the log).
    fn resend(&mut self, k: usize, why: Resend) -> Result<(), IpcError> {
        let mut h = self.in_flight[k].header;
        let g = h.generation;
        match why {
            Resend::NoAck => tracing::warn!(
                event = "resent",
                why = "no_ack",
                generation = g,
                "fgrl trainer: no policy process acknowledged generation {g} within {:.0} s; sending generation {g} again",
                ACK_TIMEOUT.as_secs_f64(),
            ),
            Resend::PolicyRestarted => tracing::warn!(
                event = "resent",
                why = "policy_restarted",
                generation = g,
                "fgrl trainer: the policy process was restarted; sending generation {g} again",
            ),
        }
        let sets = std::mem::take(&mut self.in_flight[k].sets);
        let r = self.send_batch(&sets, &mut h);
        let f = &mut self.in_flight[k];
        f.sets = sets;
        f.header = h;
        f.sent_at = Instant::now();
        f.acked_by = None;
        r
    }

    /// Tells the policy (and through it every simulator) that the run is over.
    pub(crate) fn shutdown(&mut self) -> Result<(), IpcError> {
        self.prof.write();
        let h = self.header(Phase::Shutdown);
        self.params_tx.send(0, |_| h)?;
        // Give the policy a moment to forward it before our node goes away.
        self.node.sleep(Duration::from_millis(20)).ok();
        Ok(())
    }
}

impl EpisodeRunner for IpcRunner {
    fn run(&mut self, batch: &EpisodeBatch) -> Result<Vec<EpisodeResult>, TrainError> {
        self.run_batch(batch, None).map_err(runner_error)
    }
    /// One batch on the wire: the training batch led by the evaluation
    /// ([`ParamsHeader::lead_eval_episodes`]).
    fn run_with_eval(
        &mut self,
        eval: &EpisodeBatch,
        train: &EpisodeBatch,
    ) -> Result<(Vec<EpisodeResult>, Vec<EpisodeResult>), TrainError> {
        let all = self.run_batch(train, Some(eval)).map_err(runner_error)?;
        Ok(eval.split_led(all))
    }
    fn finish(&mut self) {
        if let Err(e) = self.shutdown() {
            tracing::warn!("fgrl trainer: could not tell the other processes to stop: {e}");
        }
    }
}

fn runner_error(e: IpcError) -> TrainError {
    match e {
        IpcError::Stopped => TrainError::Interrupted,
        e => TrainError::Runner(e.to_string()),
    }
}

/// How the trainer process starts.
pub enum TrainerStart {
    /// A new run in `dir`.
    New {
        /// The resolved config.
        config: Box<RunConfig>,
        /// Run folder.
        dir: PathBuf,
    },
    /// Continue the run in `dir`.
    Resume {
        /// Run folder.
        dir: PathBuf,
        /// New limits (`None` keeps the folder's).
        limits: NewLimits,
    },
}

/// Runs the trainer process; returns true when the target generation was
/// reached, false when a signal stopped it (the run folder says `interrupted`).
pub fn run_trainer(
    run_id: &str,
    start: TrainerStart,
    mut observe: impl FnMut(&GenerationRecord, u64),
) -> Result<bool, RoleError> {
    let (mut exp, graph) = match start {
        TrainerStart::New { config, dir } => {
            let graph = ProcessGraph::from_config(&config)?;
            (Experiment::create(*config, &dir)?, graph)
        }
        TrainerStart::Resume { dir, limits } => {
            let exp = Experiment::resume_with(&dir, limits)?;
            let graph = ProcessGraph::from_config(exp.config())?;
            (exp, graph)
        }
    };
    let node = RunNode::open(run_id, "trainer")?;
    let runner = match IpcRunner::connect(
        node,
        exp.policy().param_counts(),
        Some(exp.run_dir().join(fgrl_ipc::profiler::DIR)),
        exp.config().run.checkpoint_every,
        &graph,
    ) {
        Ok(r) => r,
        Err(IpcError::Stopped) => {
            exp.mark_interrupted()?;
            return Ok(false);
        }
        Err(e) => {
            exp.mark_interrupted()?;
            return Err(e.into());
        }
    };
    exp.set_runner(Box::new(runner));
    let target = exp.config().run.generation_limit();
    let never = AtomicBool::new(false);
    let result = exp.run(&never, |r| observe(r, target));
    // The others stop with the run: when it is over, or stopped for a reason
    // a restart cannot fix. A trainer that fails otherwise is restarted by
    // `fgrl launch` and needs the policy and the simulators as they are.
    let ends_run = match &result {
        Ok(_) | Err(TrainError::Interrupted) => true,
        Err(e) => e.is_fatal(),
    };
    if ends_run {
        exp.finish_runner();
    }
    match result {
        Ok(done) => Ok(done),
        Err(TrainError::Interrupted) => {
            exp.mark_interrupted()?;
            Ok(false)
        }
        Err(e) => {
            exp.mark_interrupted().ok();
            Err(e.into())
        }
    }
}
