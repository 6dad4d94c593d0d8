//! The in-process training loop: ask → episodes (parallel over cores) → tell
//! → evaluation of the means, one generation at a time, with a run folder.
//! A generation's evaluation runs in one batch with the next generation's
//! training episodes (the figures stay those of the one-at-a-time order:
//! every episode's seed is a function of its generation and job).
//!
//! A run folder holds `config.toml` (the resolved config), `metrics.csv` (one
//! row per generation), `checkpoint.msgpack` (the whole optimiser and RNG
//! state, written atomically), `best.json` (the best means so far, chosen by
//! the top level's evaluation return) and `run.json` (status).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use fgrl_policy::{Policy, RewardConfig};
use fgrl_trainer::checkpoint::{write_atomic, CHECKPOINT_FORMAT};
use fgrl_trainer::{
    BestParams, Checkpoint, Checkpointer, FileCheckpointer, Generation, PopulationTrainer,
    RunProgress,
};

use crate::config::RunConfig;
use crate::metrics::{median_sorted, GenerationRecord, MetricsCsv, StageTimes};
use crate::rollout::{build_hierarchy, EnvPrototype, EpisodeResult, SetupError, Slot};
use fgrl_ipc::seeds::{batch_job, mix_seed};

/// Errors of a training run.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// Building the parts failed.
    #[error(transparent)]
    Setup(#[from] SetupError),
    /// The optimiser failed.
    #[error(transparent)]
    Trainer(#[from] fgrl_trainer::TrainerError),
    /// Checkpoint storage failed.
    #[error(transparent)]
    Checkpoint(#[from] fgrl_trainer::checkpoint::CheckpointError),
    /// The config could not be read.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// A folder given as a run folder holds no run.
    #[error("{} is not a run folder (no config.toml); run folders are made by `fgrl train` and `fgrl launch`", .0.display())]
    NotARunFolder(PathBuf),
    /// Run-folder IO failed.
    #[error("{path}: {message}")]
    RunDir { path: String, message: String },
    /// An episode returned a NaN or infinite return; nothing was told to
    /// the optimisers (a restart would replay the same episode).
    #[error("generation {generation}: the {phase} episode {episode} of parameter set {set} returned {value} at level {level}; a non-finite return cannot be ranked, so the run was stopped before the update (its checkpoint, of the last generation completed, is intact); look for a NaN or infinite reward or observation in the environment")]
    NonFinite {
        generation: u64,
        phase: &'static str,
        set: usize,
        episode: usize,
        level: usize,
        value: f64,
    },
    /// The episode runner stopped on a termination signal.
    #[error("stopped by a signal")]
    Interrupted,
    /// The episode runner (another process) failed.
    #[error("episode runner: {0}")]
    Runner(String),
}

impl TrainError {
    /// True when running the same again cannot help: the config, the set-up
    /// or the run folder is wrong, or the episodes or the optimiser produced
    /// a value that a replay would produce again.
    pub fn is_fatal(&self) -> bool {
        matches!(
            self,
            TrainError::Setup(_)
                | TrainError::Config(_)
                | TrainError::NotARunFolder(_)
                | TrainError::NonFinite { .. }
                | TrainError::Trainer(_)
        )
    }
}

/// Fails with [`TrainError::NonFinite`] at the first return of `results`
/// that is NaN or infinite: such a return cannot be ranked, and CMA-ES told
/// it would corrupt its update. Checked before anything is told or written,
/// so the run's checkpoint stays that of the last generation completed.
pub fn check_finite(batch: &EpisodeBatch, results: &[EpisodeResult]) -> Result<(), TrainError> {
    for (j, r) in results.iter().enumerate() {
        if let Some((level, &value)) = r.returns.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(TrainError::NonFinite {
                generation: batch.generation,
                phase: match batch.phase {
                    BatchPhase::Train => "training",
                    BatchPhase::Eval => "evaluation",
                },
                set: j / batch.episodes_per_set.max(1),
                episode: j % batch.episodes_per_set.max(1),
                level,
                value,
            });
        }
    }
    Ok(())
}

/// The config file of a run folder, after checking that the folder holds a
/// run ([`TrainError::NotARunFolder`] otherwise).
pub fn run_folder_config(run_dir: &Path) -> Result<PathBuf, TrainError> {
    let path = run_dir.join(files::CONFIG);
    if path.is_file() {
        Ok(path)
    } else {
        Err(TrainError::NotARunFolder(run_dir.to_path_buf()))
    }
}

fn run_dir_err(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::RunDir {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// File names inside a run folder.
pub mod files {
    /// Resolved config.
    pub const CONFIG: &str = "config.toml";
    /// Per-generation metrics.
    pub const METRICS: &str = "metrics.csv";
    /// Latest checkpoint.
    pub const CHECKPOINT: &str = "checkpoint.msgpack";
    /// Best parameters.
    pub const BEST: &str = "best.json";
    /// Run status.
    pub const STATUS: &str = "run.json";
}

/// `run.json`: what state the run is in.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunStatus {
    /// fgrl version that wrote it.
    pub fgrl_version: String,
    /// `running`, `finished` or `interrupted`.
    pub status: String,
    /// Completed generations.
    pub generations_done: u64,
    /// Generations the run aims for (absent when only the step budget bounds it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub generations_target: Option<u64>,
    /// Environment steps taken so far (training and evaluation).
    #[serde(default)]
    pub env_steps_done: u64,
    /// The run's environment-step budget, if it has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_env_steps: Option<u64>,
    /// With `failed`: why the run stopped before its first checkpoint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// Marks a launched run folder that failed before the trainer wrote its
/// first checkpoint (a set-up error, a process that could not start):
/// `run.json` with status `failed` and the error, so the folder says why.
/// A folder with a checkpoint keeps its own `run.json` (it can be resumed).
pub fn mark_failed_start(run_dir: &Path, error: &str) -> Result<(), TrainError> {
    if !run_dir.is_dir() || run_dir.join(files::CHECKPOINT).exists() {
        return Ok(());
    }
    let s = RunStatus {
        fgrl_version: env!("CARGO_PKG_VERSION").into(),
        status: "failed".into(),
        generations_done: 0,
        generations_target: None,
        env_steps_done: 0,
        max_env_steps: None,
        error: Some(error.to_string()),
    };
    write_atomic(
        &run_dir.join(files::STATUS),
        &serde_json::to_vec_pretty(&s).expect("status serialises"),
    )?;
    Ok(())
}

/// Summary of an evaluation of one parameter set.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    /// Mean return of each level.
    pub returns: Vec<f64>,
    /// Fraction of episodes solved (NaN where the task has no success notion).
    pub success: f64,
    /// Median NMI (NaN where not applicable).
    pub nmi_median: f64,
    /// Mean NMI (NaN where not applicable).
    pub nmi_mean: f64,
    /// Environment steps taken.
    pub steps: u64,
    /// Episodes run.
    pub episodes: usize,
}

/// A training run bound to its run folder.
pub struct Experiment {
    config: RunConfig,
    proto: EnvPrototype,
    policy: Policy,
    trainer: PopulationTrainer,
    progress: RunProgress,
    run_dir: PathBuf,
    checkpointer: FileCheckpointer,
    metrics: MetricsCsv,
    pool: rayon::ThreadPool,
    runner: Option<Box<dyn EpisodeRunner>>,
    /// The next generation's training episodes, already run together with
    /// this generation's evaluation.
    prefetched: Option<Prefetched>,
    /// Generations whose metrics row is written (the trainer may be one
    /// further: told, its evaluation unfinished, when a batch is interrupted).
    recorded: u64,
    /// TensorBoard events (`run.tensorboard`).
    events: Option<crate::tensorboard::EventWriter>,
}

/// Training episodes of a generation that ran ahead, in one batch with the
/// previous generation's evaluation.
struct Prefetched {
    generation: Generation,
    results: Vec<EpisodeResult>,
    ask_seconds: f64,
    episodes_seconds: f64,
}

/// What a batch of episodes is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BatchPhase {
    /// The candidates' training episodes.
    Train,
    /// The evaluation of the means.
    Eval,
}

/// A batch of episodes of one generation: job `j` runs parameter set
/// `j / episodes_per_set`, episode `j % episodes_per_set`, with the seed of
/// [`fgrl_ipc::seeds::batch_job`] (the policy process's mapping too).
pub struct EpisodeBatch<'a> {
    /// Generation index.
    pub generation: u64,
    /// Training or evaluation.
    pub phase: BatchPhase,
    /// `param_sets[set][level]`.
    pub param_sets: &'a [Vec<Vec<f32>>],
    /// Episodes per set.
    pub episodes_per_set: usize,
    /// The run's master seed.
    pub run_seed: u64,
    /// All sets share episode seeds.
    pub common_seeds: bool,
}

impl EpisodeBatch<'_> {
    /// Episode jobs in the batch.
    pub fn num_jobs(&self) -> usize {
        self.param_sets.len() * self.episodes_per_set
    }

    /// The parameter set and the episode seed of job `j`.
    pub fn job(&self, j: usize) -> (usize, u64) {
        let (set, _, seed) = batch_job(
            self.run_seed,
            self.generation,
            self.phase == BatchPhase::Eval,
            self.common_seeds,
            self.episodes_per_set,
            j,
        );
        (set, seed)
    }
}

/// The training batch of a generation's candidates.
fn train_batch<'a>(config: &RunConfig, generation: &'a Generation) -> EpisodeBatch<'a> {
    EpisodeBatch {
        generation: generation.index,
        phase: BatchPhase::Train,
        param_sets: &generation.candidates,
        episodes_per_set: config.run.episodes_per_candidate,
        run_seed: config.run.seed,
        common_seeds: config.run.common_seeds,
    }
}

/// Runs episode batches somewhere else (the multi-process runtime); the
/// in-process default is the rayon pool of the [`Experiment`].
pub trait EpisodeRunner {
    /// Runs every job of the batch; results in job order.
    fn run(&mut self, batch: &EpisodeBatch) -> Result<Vec<EpisodeResult>, TrainError>;
    /// Runs `eval` (a generation's evaluation) and `train` (the next
    /// generation's training episodes) as one batch, evaluation jobs first,
    /// so the slots that the few evaluation episodes leave idle run training
    /// episodes instead of waiting for the longest of them. Results of each
    /// in job order. The default runs one after the other.
    fn run_with_eval(
        &mut self,
        eval: &EpisodeBatch,
        train: &EpisodeBatch,
    ) -> Result<(Vec<EpisodeResult>, Vec<EpisodeResult>), TrainError> {
        Ok((self.run(eval)?, self.run(train)?))
    }
    /// The run is over (finished, interrupted or failed): release the workers.
    fn finish(&mut self) {}
    /// Called before every batch with the trainer as it stands (its pending
    /// candidates are the training batch's): a runner on other machines
    /// takes the generation's [`PopulationTrainer::sampling_recipe`] from
    /// it instead of shipping every candidate. The default ignores it.
    fn asked(&mut self, _trainer: &PopulationTrainer) {}
}

/// Builds the environment prototype and the policy for a config.
pub fn build_parts(config: &RunConfig) -> Result<(EnvPrototype, Policy), SetupError> {
    let proto = EnvPrototype::new(&config.env)?;
    let hierarchy = build_hierarchy(config, &proto)?;
    let policy = Policy::new(&config.model, proto.spec(), hierarchy)?;
    Ok((proto, policy))
}

/// The CMA means a fresh run starts from (what the benches evaluate).
pub fn initial_means(config: &RunConfig, policy: &Policy) -> Result<Vec<Vec<f32>>, TrainError> {
    let trainer = PopulationTrainer::new(
        config.optimizer.clone(),
        policy.param_counts(),
        config.run.seed,
    )?;
    Ok(trainer.means())
}

fn thread_pool(threads: usize) -> Result<rayon::ThreadPool, SetupError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| SetupError::Config(format!("run.threads: {e}")))
}

impl Experiment {
    /// Starts a new run in `run_dir` (created; must not hold a run already).
    ///
    /// Everything that can fail without touching the disk (the environment,
    /// the model, the optimisers) is built first; when a later step fails, a
    /// folder this call created is removed again, so a failed start leaves
    /// no empty run folder behind.
    pub fn create(config: RunConfig, run_dir: &Path) -> Result<Self, TrainError> {
        if run_dir.join(files::CHECKPOINT).exists() || run_dir.join(files::METRICS).exists() {
            return Err(run_dir_err(
                run_dir,
                "already holds a run; use `fgrl resume` or another --out",
            ));
        }
        let (proto, policy) = build_parts(&config)?;
        let trainer = PopulationTrainer::new(
            config.optimizer.clone(),
            policy.param_counts(),
            config.run.seed,
        )?;
        let pool = thread_pool(config.run.threads)?;
        let existed = run_dir.exists();
        std::fs::create_dir_all(run_dir).map_err(|e| run_dir_err(run_dir, e))?;
        let made = Self::create_in(config, run_dir, proto, policy, trainer, pool);
        if made.is_err() && !existed {
            let _ = std::fs::remove_dir_all(run_dir);
        }
        made
    }

    fn create_in(
        config: RunConfig,
        run_dir: &Path,
        proto: EnvPrototype,
        policy: Policy,
        trainer: PopulationTrainer,
        pool: rayon::ThreadPool,
    ) -> Result<Self, TrainError> {
        write_atomic(&run_dir.join(files::CONFIG), config.to_toml().as_bytes())?;
        let metrics = MetricsCsv::create(&run_dir.join(files::METRICS), policy.num_levels())
            .map_err(|e| run_dir_err(&run_dir.join(files::METRICS), e))?;
        let mut exp = Experiment {
            checkpointer: FileCheckpointer::new(run_dir.join(files::CHECKPOINT)),
            run_dir: run_dir.to_path_buf(),
            config,
            proto,
            policy,
            trainer,
            progress: RunProgress::default(),
            metrics,
            pool,
            runner: None,
            prefetched: None,
            recorded: 0,
            events: None,
        };
        if exp.config.run.tensorboard {
            exp.events = Some(
                crate::tensorboard::EventWriter::start(run_dir, None)
                    .map_err(|e| run_dir_err(run_dir, e))?,
            );
        }
        exp.save_checkpoint()?;
        exp.write_status("running")?;
        Ok(exp)
    }

    /// Reopens a run folder at its latest checkpoint; `generations` extends the target.
    pub fn resume(run_dir: &Path, generations: Option<u64>) -> Result<Self, TrainError> {
        Self::resume_with(run_dir, generations, None)
    }

    /// [`Experiment::resume`], also replacing the environment-step budget.
    pub fn resume_with(
        run_dir: &Path,
        generations: Option<u64>,
        max_env_steps: Option<u64>,
    ) -> Result<Self, TrainError> {
        let config_path = run_folder_config(run_dir)?;
        let mut config = RunConfig::load(&config_path, &[])?;
        if let Some(g) = generations {
            config.run.generations = Some(g);
        }
        if let Some(s) = max_env_steps {
            config.run.max_env_steps = Some(s);
        }
        let (proto, policy) = build_parts(&config)?;
        let checkpointer = FileCheckpointer::new(run_dir.join(files::CHECKPOINT));
        let ck = checkpointer.load()?.ok_or_else(|| {
            run_dir_err(
                &run_dir.join(files::CHECKPOINT),
                "no checkpoint: the run never completed its start",
            )
        })?;
        let trainer = PopulationTrainer::from_state(ck.trainer, &policy.param_counts())?;
        let metrics = MetricsCsv::reopen(
            &run_dir.join(files::METRICS),
            policy.num_levels(),
            ck.generation,
        )
        .map_err(|e| run_dir_err(&run_dir.join(files::METRICS), e))?;
        let pool = thread_pool(config.run.threads)?;
        let mut exp = Experiment {
            checkpointer,
            run_dir: run_dir.to_path_buf(),
            config,
            proto,
            policy,
            trainer,
            progress: ck.progress,
            metrics,
            pool,
            runner: None,
            prefetched: None,
            recorded: ck.generation,
            events: None,
        };
        if exp.config.run.tensorboard {
            // Rewritten from the rows kept: redone generations appear once.
            let path = run_dir.join(files::METRICS);
            let rows =
                crate::metrics::MetricsTable::read(&path).map_err(|e| run_dir_err(&path, e))?;
            exp.events = Some(
                crate::tensorboard::EventWriter::start(run_dir, Some(&rows))
                    .map_err(|e| run_dir_err(run_dir, e))?,
            );
        }
        exp.write_status("running")?;
        Ok(exp)
    }

    /// The config.
    pub fn config(&self) -> &RunConfig {
        &self.config
    }
    /// The policy.
    pub fn policy(&self) -> &Policy {
        &self.policy
    }
    /// Completed generations (metrics row written).
    pub fn generation(&self) -> u64 {
        self.recorded
    }
    /// The run folder.
    pub fn run_dir(&self) -> &Path {
        &self.run_dir
    }
    /// Progress counters.
    pub fn progress(&self) -> &RunProgress {
        &self.progress
    }

    /// Runs the episodes through `runner` instead of the in-process pool.
    pub fn set_runner(&mut self, runner: Box<dyn EpisodeRunner>) {
        self.runner = Some(runner);
    }

    /// Takes the runner set by [`Experiment::set_runner`] back.
    pub fn take_runner(&mut self) -> Option<Box<dyn EpisodeRunner>> {
        self.runner.take()
    }

    /// Records that the run stopped in the middle of a generation: the last
    /// checkpoint stays as it is (resume repeats the unfinished generation).
    pub fn mark_interrupted(&self) -> Result<(), TrainError> {
        self.write_status("interrupted")
    }

    /// Trains until the target generation or until `stop` is raised (checked
    /// between generations); `observe` sees every generation's record.
    /// Returns true when the target was reached.
    pub fn run(
        &mut self,
        stop: &AtomicBool,
        mut observe: impl FnMut(&GenerationRecord),
    ) -> Result<bool, TrainError> {
        while !self.budget_reached() {
            if stop.load(Ordering::SeqCst) {
                self.save_checkpoint()?;
                self.write_status("interrupted")?;
                return Ok(false);
            }
            let rec = self.generation_step(Some(stop))?;
            observe(&rec);
        }
        self.save_checkpoint()?;
        self.write_status("finished")?;
        Ok(true)
    }

    /// True once the run has reached its generation limit or its step budget.
    pub fn budget_reached(&self) -> bool {
        self.config
            .run
            .budget_reached(self.trainer.generation(), self.progress.env_steps)
            || (self.config.run.stop_when_solved && self.is_solved())
    }

    /// The task counts as solved ([`crate::metrics::solved`]) at the last generation.
    pub fn is_solved(&self) -> bool {
        let s = &self.progress.eval_success;
        let tail = &s[s.len().saturating_sub(crate::metrics::SOLVED_WINDOW)..];
        let mean = tail.iter().map(|&v| v as f64).sum::<f64>() / tail.len().max(1) as f64;
        crate::metrics::solved(s.len(), mean)
    }

    /// Runs one generation: ask, episodes, tell, evaluation, metrics, checkpoint.
    ///
    /// When another generation follows, its candidates are asked for right
    /// after the update and their training episodes run in one batch with
    /// this generation's evaluation ([`EpisodeRunner::run_with_eval`]); the
    /// next call starts from those results. Every episode's seed is a
    /// function of its generation and job, so the figures are those of the
    /// one-phase-at-a-time order. The checkpoint written here holds the next
    /// generation's candidates as pending (CMA-ES hands out the same ones
    /// until told), so a resumed run asks for the same candidates again.
    pub fn step_generation(&mut self) -> Result<GenerationRecord, TrainError> {
        self.generation_step(None)
    }

    /// [`Experiment::step_generation`]; once `stop` is raised, the next
    /// generation's episodes are not run ahead (they would be thrown away).
    fn generation_step(
        &mut self,
        stop: Option<&AtomicBool>,
    ) -> Result<GenerationRecord, TrainError> {
        if self.runner.is_none() && self.proto.is_external() {
            return Err(SetupError::Config(format!(
                "env.kind = \"external\" ({:?}): its simulators run in other processes; train it with `fgrl launch`",
                self.proto.spec().name
            ))
            .into());
        }
        let call = Instant::now();
        let ran_ahead = self.prefetched.is_some();
        let (generation, results, t_ask, t_episodes) = match self.prefetched.take() {
            Some(p) => (p.generation, p.results, p.ask_seconds, p.episodes_seconds),
            None => {
                let t0 = Instant::now();
                let generation = self.trainer.ask();
                let t_ask = t0.elapsed().as_secs_f64();
                let t1 = Instant::now();
                let results = self.run_one(&train_batch(&self.config, &generation))?;
                (generation, results, t_ask, t1.elapsed().as_secs_f64())
            }
        };
        let epc = self.config.run.episodes_per_candidate;
        let levels = self.policy.num_levels();
        let lambda = self.trainer.population();
        let mut returns = vec![vec![0.0; levels]; lambda];
        let mut train_steps = 0;
        for (j, r) in results.iter().enumerate() {
            let k = j / epc;
            for (acc, v) in returns[k].iter_mut().zip(&r.returns) {
                *acc += v / epc as f64;
            }
            train_steps += r.steps;
        }

        let t2 = Instant::now();
        // What each optimiser was told is the one fitness rule; one joint
        // optimiser (`optimizer.mode = "joint"`) stands for every level.
        let told = self.trainer.tell(&generation, &returns)?;
        let fitness: Vec<Vec<f64>> = (0..levels)
            .map(|l| told[l.min(told.len() - 1)].clone())
            .collect();
        let t_tell = t2.elapsed().as_secs_f64();

        // The evaluation of the means, with the next generation's training
        // episodes when one follows.
        let means = self.trainer.means();
        let mut t_eval = 0.0;
        // Time of this call spent on the next generation (its ask and the shared batch).
        let mut overlapped = None;
        let eval = if self.config.run.eval_episodes > 0 {
            let sets = [means.clone()];
            let batch = EpisodeBatch {
                generation: generation.index,
                phase: BatchPhase::Eval,
                param_sets: &sets,
                episodes_per_set: self.config.run.eval_episodes,
                run_seed: self.config.run.seed,
                common_seeds: self.config.run.common_seeds,
            };
            let stopping = stop.is_some_and(|s| s.load(Ordering::SeqCst));
            // No generation follows when this one reaches a limit whatever
            // its evaluation takes (with a step budget, an evaluation that
            // crosses it makes the episodes run ahead go unused).
            let last = self.config.run.budget_reached(
                self.trainer.generation(),
                self.progress.env_steps + train_steps,
            );
            let results = if !last && !stopping {
                let t = Instant::now();
                let next = self.trainer.ask();
                let ask_seconds = t.elapsed().as_secs_f64();
                let t = Instant::now();
                let (eval, ahead) = self.run_two(&batch, &train_batch(&self.config, &next))?;
                let both = t.elapsed().as_secs_f64();
                // The shared batch's time is split by env steps.
                let (se, sa) = (steps_of(&eval), steps_of(&ahead));
                t_eval = both * se as f64 / (se + sa).max(1) as f64;
                overlapped = Some(ask_seconds + both);
                self.prefetched = Some(Prefetched {
                    generation: next,
                    results: ahead,
                    ask_seconds,
                    episodes_seconds: both - t_eval,
                });
                eval
            } else {
                let t = Instant::now();
                let r = self.run_one(&batch)?;
                t_eval = t.elapsed().as_secs_f64();
                r
            };
            Some(summarize(&results))
        } else {
            None
        };

        let times = StageTimes {
            ask: t_ask,
            episodes: t_episodes,
            tell: t_tell,
            eval: t_eval,
        };
        // This call's time, less what ran for the next generation, plus what
        // ran for this one in the previous call.
        let mut wall = call.elapsed().as_secs_f64();
        if let Some(o) = overlapped {
            wall += t_eval - o;
        }
        if ran_ahead {
            wall += t_ask + t_episodes;
        }
        let eval_steps = eval.as_ref().map_or(0, |e| e.steps);
        self.progress.env_steps += train_steps + eval_steps;
        self.progress.wall_seconds += wall;
        let success = eval.as_ref().map_or(f64::NAN, |e| e.success);
        self.progress.eval_success.push(success as f32);
        let tail =
            &self.progress.eval_success[self.progress.eval_success.len().saturating_sub(20)..];
        let running20 = tail.iter().map(|&v| v as f64).sum::<f64>() / tail.len() as f64;

        // Best means by the top level's evaluation return.
        if let Some(e) = &eval {
            let top = *e.returns.last().unwrap_or(&f64::NEG_INFINITY);
            if self.progress.best_eval_return.is_none_or(|b| top > b) {
                self.progress.best_eval_return = Some(top);
                let best = BestParams {
                    generation: generation.index,
                    eval_returns: e.returns.clone(),
                    params: means.clone(),
                };
                let json = serde_json::to_vec(&best).expect("best params serialise");
                write_atomic(&self.run_dir.join(files::BEST), &json)?;
            }
        }

        let rec = GenerationRecord {
            generation: generation.index,
            env_steps: train_steps + eval_steps,
            train_env_steps: train_steps,
            wall_seconds: wall,
            times,
            train_fitness_mean: fitness.iter().map(|f| mean(f)).collect(),
            train_fitness_max: fitness
                .iter()
                .map(|f| f.iter().copied().fold(f64::NEG_INFINITY, f64::max))
                .collect(),
            eval_return: eval
                .as_ref()
                .map_or(vec![f64::NAN; levels], |e| e.returns.clone()),
            eval_success: success,
            eval_nmi_median: eval.as_ref().map_or(f64::NAN, |e| e.nmi_median),
            success_running20: running20,
            sigma: self.trainer.sigmas(),
            total_env_steps: self.progress.env_steps,
        };
        self.metrics
            .append(&rec)
            .map_err(|e| run_dir_err(&self.run_dir.join(files::METRICS), e))?;
        if let Some(ev) = &mut self.events {
            ev.append(&rec).map_err(|e| run_dir_err(&self.run_dir, e))?;
        }
        self.recorded = generation.index + 1;
        if self
            .trainer
            .generation()
            .is_multiple_of(self.config.run.checkpoint_every)
        {
            self.save_checkpoint()?;
            self.write_status("running")?;
        }
        Ok(rec)
    }

    /// Runs one batch: through the runner, or on the pool.
    fn run_one(&mut self, batch: &EpisodeBatch) -> Result<Vec<EpisodeResult>, TrainError> {
        let results = match self.runner.as_mut() {
            Some(r) => {
                r.asked(&self.trainer);
                r.run(batch)?
            }
            None => self.run_in_pool(&[batch]).remove(0),
        };
        check_finite(batch, &results)?;
        Ok(results)
    }

    /// Runs an evaluation and the next training batch as one.
    fn run_two(
        &mut self,
        eval: &EpisodeBatch,
        train: &EpisodeBatch,
    ) -> Result<(Vec<EpisodeResult>, Vec<EpisodeResult>), TrainError> {
        let (e, t) = match self.runner.as_mut() {
            Some(r) => {
                r.asked(&self.trainer);
                r.run_with_eval(eval, train)?
            }
            None => {
                let mut both = self.run_in_pool(&[eval, train]);
                let train = both.pop().expect("two batches");
                (both.pop().expect("two batches"), train)
            }
        };
        check_finite(eval, &e)?;
        check_finite(train, &t)?;
        Ok((e, t))
    }

    /// The jobs of `batches`, in order, as one parallel loop on the pool;
    /// the results of each batch in job order.
    fn run_in_pool(&self, batches: &[&EpisodeBatch]) -> Vec<Vec<EpisodeResult>> {
        let jobs: Vec<(&[Vec<f32>], u64)> = batches
            .iter()
            .flat_map(|batch| {
                (0..batch.num_jobs()).map(move |j| {
                    let (set, seed) = batch.job(j);
                    (batch.param_sets[set].as_slice(), seed)
                })
            })
            .collect();
        let mut flat = run_episodes(
            &self.pool,
            &self.proto,
            &self.policy,
            &self.config.reward,
            &jobs,
        );
        let mut out: Vec<Vec<EpisodeResult>> = batches
            .iter()
            .rev()
            .map(|batch| flat.split_off(flat.len() - batch.num_jobs()))
            .collect();
        out.reverse();
        out
    }

    /// Writes the checkpoint of the current state.
    pub fn save_checkpoint(&self) -> Result<(), TrainError> {
        // Only between generations: every told generation has its row.
        debug_assert_eq!(self.recorded, self.trainer.generation());
        let ck = Checkpoint {
            format: CHECKPOINT_FORMAT,
            generation: self.trainer.generation(),
            trainer: self.trainer.state(),
            progress: self.progress.clone(),
        };
        self.checkpointer.save(&ck)?;
        Ok(())
    }

    fn write_status(&self, status: &str) -> Result<(), TrainError> {
        let s = RunStatus {
            fgrl_version: env!("CARGO_PKG_VERSION").into(),
            status: status.into(),
            generations_done: self.recorded,
            generations_target: self.config.run.generations,
            env_steps_done: self.progress.env_steps,
            max_env_steps: self.config.run.max_env_steps,
            error: None,
        };
        write_atomic(
            &self.run_dir.join(files::STATUS),
            &serde_json::to_vec_pretty(&s).expect("status serialises"),
        )?;
        Ok(())
    }
}

/// Evaluates one parameter set on the given episode seeds, in parallel.
pub fn evaluate(
    pool: &rayon::ThreadPool,
    proto: &EnvPrototype,
    policy: &Policy,
    config: &RunConfig,
    params: &[Vec<f32>],
    seeds: &[u64],
) -> EvalSummary {
    let jobs: Vec<(&[Vec<f32>], u64)> = seeds.iter().map(|&s| (params, s)).collect();
    summarize(&run_episodes(pool, proto, policy, &config.reward, &jobs))
}

/// Runs each `(parameter set, seed)` episode on the pool, a slot per
/// thread; the results in job order.
fn run_episodes(
    pool: &rayon::ThreadPool,
    proto: &EnvPrototype,
    policy: &Policy,
    reward: &RewardConfig,
    jobs: &[(&[Vec<f32>], u64)],
) -> Vec<EpisodeResult> {
    pool.install(|| {
        jobs.par_iter()
            .map_init(
                || Slot::new(proto, policy),
                |slot, &(set, seed)| {
                    let params: Vec<&[f32]> = set.iter().map(|p| p.as_slice()).collect();
                    slot.run_episode(policy, &params, reward, seed)
                },
            )
            .collect()
    })
}

/// Means, success rate and NMI median of a set of episodes.
pub fn summarize(results: &[EpisodeResult]) -> EvalSummary {
    let n = results.len().max(1) as f64;
    let levels = results.first().map_or(0, |r| r.returns.len());
    let returns = (0..levels)
        .map(|l| results.iter().map(|r| r.returns[l]).sum::<f64>() / n)
        .collect();
    let succ: Vec<f64> = results
        .iter()
        .filter_map(|r| r.stats.success.map(f64::from))
        .collect();
    let mut nmis: Vec<f64> = results
        .iter()
        .filter_map(|r| r.stats.nmi.map(f64::from))
        .collect();
    nmis.sort_by(f64::total_cmp);
    EvalSummary {
        returns,
        success: if succ.is_empty() {
            f64::NAN
        } else {
            mean(&succ)
        },
        nmi_median: median_sorted(&nmis),
        nmi_mean: if nmis.is_empty() {
            f64::NAN
        } else {
            mean(&nmis)
        },
        steps: results.iter().map(|r| r.steps).sum(),
        episodes: results.len(),
    }
}

fn steps_of(results: &[EpisodeResult]) -> u64 {
    results.iter().map(|r| r.steps).sum()
}

fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len().max(1) as f64
}

/// Loads `best.json` of a run folder.
pub fn load_best(run_dir: &Path) -> Result<BestParams, TrainError> {
    let path = run_dir.join(files::BEST);
    let bytes = std::fs::read(&path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            run_dir_err(
                run_dir,
                "has no best.json yet: the run has not finished a generation",
            )
        } else {
            run_dir_err(&path, e)
        }
    })?;
    serde_json::from_slice(&bytes).map_err(|e| run_dir_err(&path, format!("malformed ({e})")))
}

/// Re-evaluates the best parameters of a run folder.
pub fn eval_run(
    run_dir: &Path,
    episodes: usize,
    seed: u64,
) -> Result<(BestParams, EvalSummary), TrainError> {
    let config = RunConfig::load(&run_folder_config(run_dir)?, &[])?;
    let (proto, policy) = build_parts(&config)?;
    let best = load_best(run_dir)?;
    let refs: Vec<&[f32]> = best.params.iter().map(|p| p.as_slice()).collect();
    policy
        .check_params(&refs)
        .map_err(|e| run_dir_err(&run_dir.join(files::BEST), e))?;
    let pool = thread_pool(config.run.threads)?;
    let seeds: Vec<u64> = (0..episodes as u64)
        .map(|i| mix_seed(&[seed, 3, i]))
        .collect();
    let summary = evaluate(&pool, &proto, &policy, &config, &best.params, &seeds);
    Ok((best, summary))
}
