//! The trainer side of `fgrl cluster`: an [`EpisodeRunner`] that runs each
//! batch on the worker hosts that joined, through the [`Dispatcher`].
//!
//! This file is the zenoh driver: it answers join queries (admission by
//! token, protocol version and run id), turns zenoh callbacks (joins,
//! presence going away, heartbeats, returns) into dispatcher events on one
//! channel, and sends the parts the dispatcher assigns. Everything that
//! decides who runs what is in [`super::dispatch`].

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use fgrl_ipc::client::stats_from_wire;
use fgrl_ipc::profiler::{Hop, Profiler};
use fgrl_trainer::{PopulationTrainer, SamplingRecipe};
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;
use zenoh::{Session, Wait};

use super::dispatch::{BatchShape, Command, Dispatcher, HostId};
use super::traffic::{self, BatchTraffic, HostTraffic, TRAFFIC_FILE};
use super::wire::{
    self, Admission, Hello, JoinReply, PartMsg, PartOutcome, PartParams, ReturnsMsg, WireReturn,
};
use super::{net, ClusterConfig, ClusterError, SendParams};
use crate::rollout::EpisodeResult;
use crate::train::{BatchPhase, EpisodeBatch, EpisodeRunner, TrainError};

/// The file in the run folder that keeps a generated token (so that a
/// resumed trainer admits the hosts that were started with it).
pub(crate) const TOKEN_FILE: &str = "cluster-token";
/// A parameter value of an explicit set on the wire (a MessagePack `f32`).
const EXPLICIT_BYTES_PER_VALUE: usize = 5;

enum Event {
    Joined {
        host: HostId,
        slots: usize,
        name: String,
    },
    Gone(HostId),
    Beat(HostId),
    /// Returns, their size, and when they arrived (wall clock, ns).
    Returns(Box<ReturnsMsg>, usize, u64),
}

/// Per host: who it is and what it cost this batch.
#[derive(Clone, Debug, Default)]
struct HostInfo {
    name: String,
    slots: usize,
    /// The generation whose recipe this host holds.
    recipe_of: Option<u64>,
    /// Its rebuild did not match once: explicit parameters from now on.
    explicit: bool,
    bytes_out: u64,
    bytes_in: u64,
    parts: u64,
    /// Parts sent with the generation's recipe instead of their sets.
    recipe_parts: u64,
}

impl HostInfo {
    /// A lost host taken back: who it is and whether it gets explicit sets
    /// stay; it holds no recipe, and the counters of the batch it was lost
    /// in are not this batch's.
    fn back(self) -> HostInfo {
        HostInfo {
            name: self.name,
            slots: self.slots,
            explicit: self.explicit,
            ..HostInfo::default()
        }
    }
}

/// Runs batches on worker hosts joined over zenoh.
pub(crate) struct ClusterRunner {
    session: Session,
    run_id: String,
    trainer_session: u64,
    events: mpsc::Receiver<Event>,
    // Kept for their lifetime: dropping them undeclares them.
    _join: zenoh::query::Queryable<()>,
    _alive: zenoh::pubsub::Subscriber<()>,
    _returns: zenoh::pubsub::Subscriber<()>,
    _beats: zenoh::pubsub::Subscriber<()>,
    _token: zenoh::liveliness::LivelinessToken,
    dispatcher: Dispatcher<WireReturn>,
    hosts: BTreeMap<HostId, HostInfo>,
    /// Hosts taken off the run, as they were: one heard from again (a
    /// partition healed, a stall ended) is taken back.
    lost: BTreeMap<HostId, HostInfo>,
    recipe: Option<SamplingRecipe>,
    /// Its size on the wire.
    recipe_bytes: usize,
    send: SendParams,
    levels: usize,
    batch: u64,
    prof: Profiler,
    traffic: Option<std::fs::File>,
    stop: Arc<AtomicBool>,
    checkpoint_every: u64,
}

/// The run's token: the config's, else `$FGRL_CLUSTER_TOKEN`, else the one
/// kept in the run folder, else a new random one (kept there, mode 0600).
pub(crate) fn run_token(cfg: &ClusterConfig, run_dir: &Path) -> Result<String, ClusterError> {
    if let Some(t) = &cfg.token {
        return Ok(t.clone());
    }
    if let Ok(t) = std::env::var("FGRL_CLUSTER_TOKEN") {
        if !t.is_empty() {
            return Ok(t);
        }
    }
    let path = run_dir.join(TOKEN_FILE);
    if let Ok(t) = std::fs::read_to_string(&path) {
        return Ok(t.trim().to_string());
    }
    let t = format!(
        "{:016x}{:016x}",
        fgrl_ipc::protocol::random_id(),
        fgrl_ipc::protocol::random_id()
    );
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&path)
        .map_err(|e| ClusterError::Config(format!("{}: {e}", path.display())))?;
    writeln!(f, "{t}").map_err(|e| ClusterError::Config(format!("{}: {e}", path.display())))?;
    Ok(t)
}

/// The answer to a join request (`payload`: its [`Hello`]), and for an
/// admitted host that is ready for parts, its [`Event::Joined`].
fn answer_join(
    admission: &Admission,
    payload: Option<&[u8]>,
    welcome: &JoinReply,
) -> (JoinReply, Option<Event>) {
    let hello: Result<Hello, String> = match payload {
        Some(p) => wire::decode(p),
        None => Err("a join request without a payload".into()),
    };
    match hello {
        Err(reason) => (JoinReply::Refused { reason }, None),
        Ok(h) => match admission.refuse(&h) {
            Some(reason) => {
                tracing::warn!(host = %format!("{:016x}", h.host), name = %h.name, %reason, "refused a host");
                eprintln!(
                    "fgrl cluster: refused host {} ({:016x}): {reason}",
                    h.name, h.host
                );
                (JoinReply::Refused { reason }, None)
            }
            None => {
                let joined = h.ready.then(|| Event::Joined {
                    host: h.host,
                    slots: h.slots as usize,
                    name: h.name.clone(),
                });
                (welcome.clone(), joined)
            }
        },
    }
}

/// What the hosts of run `run_id` tell the trainer, as [`Event`]s on `tx`:
/// a host gone (its presence token deleted), returns, heartbeats.
fn host_feeds(
    session: &Session,
    run_id: &str,
    tx: mpsc::Sender<Event>,
) -> Result<[zenoh::pubsub::Subscriber<()>; 3], ClusterError> {
    let net_err = |what: &str, e: zenoh::Error| ClusterError::Net(format!("{what}: {e}"));
    let gone_tx = tx.clone();
    let alive = session
        .liveliness()
        .declare_subscriber(wire::alive_all(run_id))
        .callback(move |s| {
            if s.kind() == SampleKind::Delete {
                if let Some(h) = wire::host_of_alive(s.key_expr().as_str()) {
                    gone_tx.send(Event::Gone(h)).ok();
                }
            }
        })
        .wait()
        .map_err(|e| net_err("host presence", e))?;

    let ret_tx = tx.clone();
    let returns = session
        .declare_subscriber(wire::returns_key(run_id))
        .callback(move |s| {
            let bytes = s.payload().to_bytes();
            match wire::decode::<ReturnsMsg>(&bytes) {
                Ok(m) => {
                    let at = wire::unix_ns();
                    ret_tx
                        .send(Event::Returns(Box::new(m), bytes.len(), at))
                        .ok();
                }
                Err(e) => tracing::warn!(error = %e, "undecodable returns"),
            }
        })
        .wait()
        .map_err(|e| net_err("returns", e))?;

    let beat_tx = tx;
    let beats = session
        .declare_subscriber(wire::beat_key(run_id))
        .callback(move |s| {
            if let Ok(b) = wire::decode::<wire::Beat>(&s.payload().to_bytes()) {
                beat_tx.send(Event::Beat(b.host)).ok();
            }
        })
        .wait()
        .map_err(|e| net_err("heartbeats", e))?;
    Ok([alive, returns, beats])
}

impl ClusterRunner {
    /// Listens on `cfg.listen` and admits hosts presenting `token` for run
    /// `run_id`; they receive `config_toml` to run their policy and
    /// simulators with. `stop` interrupts a batch (Ctrl-C).
    #[allow(clippy::too_many_arguments)]
    pub fn start(
        cfg: &ClusterConfig,
        run_id: &str,
        token: String,
        config_toml: String,
        levels: usize,
        profile_dir: Option<std::path::PathBuf>,
        checkpoint_every: u64,
        stop: Arc<AtomicBool>,
    ) -> Result<Self, ClusterError> {
        let session = net::trainer_session(cfg)?;
        let trainer_session = fgrl_ipc::protocol::random_id();
        let (tx, events) = mpsc::channel();
        let admission = Admission {
            run_id: run_id.to_string(),
            token,
        };
        let net_err = |what: &str, e: zenoh::Error| ClusterError::Net(format!("{what}: {e}"));

        let join_tx = tx.clone();
        let welcome = JoinReply::Welcome {
            run_id: run_id.to_string(),
            trainer_session,
            config_toml,
        };
        let _join = session
            .declare_queryable(wire::JOIN_KEY)
            .callback(move |q| {
                let payload = q.payload().map(|p| p.to_bytes());
                let (reply, joined) = answer_join(&admission, payload.as_deref(), &welcome);
                if let Some(ev) = joined {
                    join_tx.send(ev).ok();
                }
                if let Err(e) = q.reply(q.key_expr().clone(), wire::encode(&reply)).wait() {
                    tracing::warn!(error = %e, "could not answer a join request");
                }
            })
            .wait()
            .map_err(|e| net_err("join queryable", e))?;

        let [_alive, _returns, _beats] = host_feeds(&session, run_id, tx)?;

        let _token = session
            .liveliness()
            .declare_token(wire::trainer_key(run_id))
            .wait()
            .map_err(|e| net_err("trainer presence", e))?;

        let traffic = profile_dir.as_ref().and_then(|d| {
            std::fs::create_dir_all(d).ok()?;
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(d.join(TRAFFIC_FILE))
                .ok()
        });
        eprintln!(
            "fgrl cluster: run {run_id} listening on {}; hosts join with `fgrl host --connect {}`",
            cfg.listen, cfg.listen
        );
        Ok(ClusterRunner {
            session,
            run_id: run_id.to_string(),
            trainer_session,
            events,
            _join,
            _alive,
            _returns,
            _beats,
            _token,
            dispatcher: Dispatcher::new(Duration::from_secs_f64(cfg.host_timeout))
                .with_cut(cfg.parts.cut()),
            hosts: BTreeMap::new(),
            lost: BTreeMap::new(),
            recipe: None,
            recipe_bytes: 0,
            send: cfg.send,
            levels,
            batch: 0,
            prof: Profiler::new("trainer", 0, profile_dir),
            traffic,
            stop,
            checkpoint_every: checkpoint_every.max(1),
        })
    }

    /// Runs `batch`, led by the evaluation `lead`; the results of every
    /// job, the lead's first.
    fn run_batch(
        &mut self,
        batch: &EpisodeBatch,
        lead: Option<&EpisodeBatch>,
    ) -> Result<Vec<EpisodeResult>, ClusterError> {
        self.batch += 1;
        if batch.phase == BatchPhase::Train
            && batch.generation.is_multiple_of(self.checkpoint_every)
        {
            self.prof.write();
        }
        let shape = BatchShape {
            lead_eval: lead.map_or(0, |e| e.num_jobs()),
            num_sets: batch.param_sets.len(),
            episodes_per_set: batch.episodes_per_set,
        };
        for h in self.hosts.values_mut() {
            h.bytes_in = 0;
            h.bytes_out = 0;
            h.parts = 0;
            h.recipe_parts = 0;
        }
        // Rebuilt on the hosts only when the recipe is this generation's and
        // its means are the leading evaluation's parameters.
        let recipe_ok = batch.phase == BatchPhase::Train
            && self
                .recipe
                .as_ref()
                .is_some_and(|r| r.generation == batch.generation)
            && lead.is_none_or(|e| {
                self.recipe
                    .as_ref()
                    .is_some_and(|r| r.means() == e.param_sets[0])
            });
        let started = Instant::now();
        let cmds = self.dispatcher.start(shape);
        self.execute(cmds, batch, lead, recipe_ok)?;
        let mut waiting_said = Instant::now();
        loop {
            if let Some(results) = self.dispatcher.take_results() {
                self.log_batch(batch, started.elapsed());
                return results
                    .into_iter()
                    .enumerate()
                    .map(|(j, r)| {
                        if r.returns.len() != self.levels {
                            return Err(ClusterError::Protocol(format!(
                                "job {j} came back with {} level returns, the model has {}",
                                r.returns.len(),
                                self.levels
                            )));
                        }
                        Ok(EpisodeResult {
                            returns: r.returns,
                            steps: r.steps,
                            stats: stats_from_wire(r.flags, r.success, r.nmi),
                        })
                    })
                    .collect();
            }
            if self.stop.load(Ordering::SeqCst) {
                return Err(ClusterError::Stopped);
            }
            let cmds = match self.events.recv_timeout(Duration::from_millis(250)) {
                Ok(ev) => self.on_event(ev, batch)?,
                Err(mpsc::RecvTimeoutError::Timeout) => Vec::new(),
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    return Err(ClusterError::Net("the zenoh session closed".into()))
                }
            };
            let mut all = cmds;
            all.extend(self.dispatcher.tick(Instant::now()));
            self.execute(all, batch, lead, recipe_ok)?;
            if self.dispatcher.hosts().is_empty()
                && waiting_said.elapsed() > Duration::from_secs(10)
            {
                eprintln!(
                    "fgrl cluster: generation {} waits for a worker host (`fgrl host --connect ...`)",
                    batch.generation
                );
                waiting_said = Instant::now();
            }
        }
    }

    fn on_event(&mut self, ev: Event, batch: &EpisodeBatch) -> Result<Vec<Command>, ClusterError> {
        let now = Instant::now();
        Ok(match ev {
            Event::Joined { host, slots, name } => {
                eprintln!(
                    "fgrl cluster: host {name} ({host:016x}) joined with {slots} slots at generation {}",
                    batch.generation
                );
                tracing::info!(host = %format!("{host:016x}"), %name, slots, generation = batch.generation, "host joined");
                // Known (joined again) or lost before: it keeps whether it
                // gets explicit sets, but holds no recipe any more.
                let known = match self.hosts.remove(&host) {
                    Some(h) => h,
                    None => self
                        .lost
                        .remove(&host)
                        .map(HostInfo::back)
                        .unwrap_or_default(),
                };
                self.hosts.insert(
                    host,
                    HostInfo {
                        name,
                        slots,
                        recipe_of: None,
                        ..known
                    },
                );
                self.dispatcher.join(host, slots, now)
            }
            Event::Gone(host) => self.dispatcher.lose(host, "its presence went away", now),
            Event::Beat(host) => match self.lost.remove(&host) {
                Some(info) => {
                    eprintln!(
                        "fgrl cluster: host {} ({host:016x}) is back at generation {}",
                        info.name, batch.generation
                    );
                    let slots = info.slots;
                    self.hosts.insert(host, info.back());
                    self.dispatcher.join(host, slots, now)
                }
                None => {
                    self.dispatcher.heard(host, now);
                    Vec::new()
                }
            },
            Event::Returns(m, bytes, recv) => {
                if m.trainer_session != self.trainer_session || m.batch != self.batch {
                    return Ok(Vec::new()); // an earlier batch's or trainer's
                }
                if let Some(h) = self.hosts.get_mut(&m.host) {
                    h.bytes_in += bytes as u64;
                }
                let part = m.part as usize;
                match m.outcome {
                    PartOutcome::Done(results) => {
                        let g = batch.generation;
                        let (sent, got) = (m.part_sent_unix_ns, m.recv_unix_ns);
                        self.prof
                            .record(Hop::ParamsToHost, sent, got.max(sent), 0, g);
                        let sent = m.sent_unix_ns;
                        self.prof
                            .record(Hop::ReturnsFromHost, sent, recv.max(sent), 0, g);
                        match self.dispatcher.done(m.host, part, results, now) {
                            Ok(cmds) => {
                                if let Some(h) = self.hosts.get_mut(&m.host) {
                                    h.parts += 1;
                                }
                                cmds
                            }
                            Err(e) => {
                                tracing::warn!(error = %e, "returns not kept");
                                eprintln!("fgrl cluster: {e}; the part runs again");
                                self.dispatcher.requeue(m.host, part, now)
                            }
                        }
                    }
                    PartOutcome::RecipeMismatch => {
                        eprintln!(
                            "fgrl cluster: host {:016x} rebuilt other candidates than the trainer's (another build or CPU?); it gets parameter sets from now on",
                            m.host
                        );
                        if let Some(h) = self.hosts.get_mut(&m.host) {
                            h.explicit = true;
                        }
                        self.dispatcher.requeue(m.host, part, now)
                    }
                    PartOutcome::Failed(why) => {
                        eprintln!("fgrl cluster: host {:016x} could not run part {part}: {why}; it runs again", m.host);
                        self.dispatcher.requeue(m.host, part, now)
                    }
                }
            }
        })
    }

    fn execute(
        &mut self,
        cmds: Vec<Command>,
        batch: &EpisodeBatch,
        lead: Option<&EpisodeBatch>,
        recipe_ok: bool,
    ) -> Result<(), ClusterError> {
        for c in cmds {
            match c {
                Command::Lost {
                    host,
                    reason,
                    requeued,
                } => {
                    let name = self.hosts.get(&host).map_or("?".into(), |h| h.name.clone());
                    eprintln!(
                        "fgrl cluster: lost host {name} ({host:016x}): {reason}; {} part(s) of generation {} run again elsewhere",
                        requeued.len(),
                        batch.generation
                    );
                    tracing::warn!(host = %format!("{host:016x}"), %reason, requeued = requeued.len(), "host lost");
                    if let Some(info) = self.hosts.remove(&host) {
                        self.lost.insert(host, info);
                    }
                }
                Command::Rejoined { host, requeued } => {
                    let name = self.hosts.get(&host).map_or("?".into(), |h| h.name.clone());
                    eprintln!(
                        "fgrl cluster: host {name} ({host:016x}) joined again; {} part(s) of generation {} it held run again",
                        requeued.len(),
                        batch.generation
                    );
                    tracing::info!(host = %format!("{host:016x}"), requeued = requeued.len(), "host joined again");
                }
                Command::Send { host, part } => {
                    let msg = self.part_msg(host, part, batch, lead, recipe_ok);
                    let bytes = wire::encode(&msg);
                    if let Some(h) = self.hosts.get_mut(&host) {
                        h.bytes_out += bytes.len() as u64;
                        if let PartParams::Recipe { recipe, .. } = &msg.params {
                            h.recipe_parts += 1;
                            if recipe.is_some() {
                                h.recipe_of = Some(batch.generation);
                            }
                        }
                    }
                    if let Err(e) = self
                        .session
                        .put(wire::part_key(&self.run_id, host), bytes)
                        .congestion_control(CongestionControl::Block)
                        .wait()
                    {
                        // The host will be lost by its presence or its silence.
                        tracing::warn!(error = %e, "sending a part failed");
                    }
                }
            }
        }
        Ok(())
    }

    fn part_msg(
        &self,
        host: HostId,
        part: usize,
        batch: &EpisodeBatch,
        lead: Option<&EpisodeBatch>,
        recipe_ok: bool,
    ) -> PartMsg {
        let p = self.dispatcher.parts()[part];
        let info = self.hosts.get(&host);
        let sets: Vec<&Vec<Vec<f32>>> = lead
            .filter(|_| p.lead_eval > 0)
            .map(|e| &e.param_sets[0])
            .into_iter()
            .chain(batch.param_sets[p.first_set..p.first_set + p.num_sets].iter())
            .collect();
        // The recipe costs about 2n numbers once per host and generation, a
        // set n: a host given fewer sets than that gets them as they are.
        let has = info.and_then(|h| h.recipe_of) == Some(batch.generation);
        let values: usize = sets
            .iter()
            .map(|s| s.iter().map(Vec::len).sum::<usize>())
            .sum();
        let cheaper = match self.send {
            SendParams::Auto => has || values * EXPLICIT_BYTES_PER_VALUE > self.recipe_bytes,
            SendParams::Recipe => true,
            SendParams::Explicit => false,
        };
        let params = if recipe_ok && cheaper && !info.is_some_and(|h| h.explicit) {
            PartParams::Recipe {
                recipe: (!has).then(|| Box::new(self.recipe.clone().expect("recipe_ok"))),
                hash: wire::hash_sets(sets.iter().copied()),
            }
        } else {
            PartParams::Explicit {
                sets: sets.into_iter().cloned().collect(),
            }
        };
        PartMsg {
            trainer_session: self.trainer_session,
            batch: self.batch,
            part: part as u32,
            generation: batch.generation,
            eval: batch.phase == BatchPhase::Eval,
            run_seed: batch.run_seed,
            common_seeds: batch.common_seeds,
            episodes_per_set: batch.episodes_per_set as u32,
            lead_eval: p.lead_eval as u32,
            first_set: p.first_set as u32,
            num_sets: p.num_sets as u32,
            params,
            sent_unix_ns: wire::unix_ns(),
        }
    }

    fn log_batch(&mut self, batch: &EpisodeBatch, took: Duration) {
        let hosts = self
            .hosts
            .iter()
            .map(|(id, h)| HostTraffic {
                host: format!("{id:016x}"),
                name: h.name.clone(),
                slots: h.slots as u64,
                parts: h.parts,
                recipe_parts: h.recipe_parts,
                bytes_to_host: h.bytes_out,
                bytes_to_trainer: h.bytes_in,
            })
            .collect();
        let line = BatchTraffic {
            generation: batch.generation,
            phase: if batch.phase == BatchPhase::Train {
                "train"
            } else {
                "eval"
            }
            .into(),
            seconds: took.as_secs_f64(),
            hosts,
        };
        if let Some(f) = &mut self.traffic {
            if let Err(e) = traffic::append(f, &line) {
                tracing::warn!(error = %e, "writing {TRAFFIC_FILE}");
            }
        }
    }
}

impl EpisodeRunner for ClusterRunner {
    fn asked(&mut self, trainer: &PopulationTrainer) {
        self.recipe = trainer.sampling_recipe();
        self.recipe_bytes = self.recipe.as_ref().map_or(0, |r| wire::encode(r).len());
    }
    fn run(&mut self, batch: &EpisodeBatch) -> Result<Vec<EpisodeResult>, TrainError> {
        self.run_batch(batch, None).map_err(runner_error)
    }
    fn run_with_eval(
        &mut self,
        eval: &EpisodeBatch,
        train: &EpisodeBatch,
    ) -> Result<(Vec<EpisodeResult>, Vec<EpisodeResult>), TrainError> {
        if !eval.can_lead(train) {
            return Err(TrainError::Runner(format!(
                "an evaluation of generation {} cannot lead the training batch of generation {}",
                eval.generation, train.generation
            )));
        }
        let all = self.run_batch(train, Some(eval)).map_err(runner_error)?;
        Ok(eval.split_led(all))
    }
    fn finish(&mut self) {
        self.prof.write();
        // The hosts stop with the run (a host that misses this waits for a
        // trainer of the run that never comes; its operator stops it).
        if let Err(e) = self
            .session
            .put(wire::bye_key(&self.run_id), Vec::<u8>::new())
            .wait()
        {
            tracing::warn!(error = %e, "could not tell the hosts that the run is over");
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn runner_error(e: ClusterError) -> TrainError {
    match e {
        ClusterError::Stopped => TrainError::Interrupted,
        e => TrainError::Runner(e.to_string()),
    }
}
