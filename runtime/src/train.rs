//! The in-process training loop: ask → episodes (parallel over cores) → tell
//! → evaluation of the means, one generation at a time, with a run folder.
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

use fgrl_policy::Policy;
use fgrl_trainer::checkpoint::{write_atomic, CHECKPOINT_FORMAT};
use fgrl_trainer::{
    BestParams, Checkpoint, Checkpointer, FileCheckpointer, Generation, PopulationTrainer,
    RunProgress,
};

use crate::config::RunConfig;
use crate::metrics::{GenerationRecord, MetricsCsv};
use crate::rollout::{
    build_hierarchy, eval_episode_seed, mix_seed, train_episode_seed, EnvPrototype, EpisodeResult,
    SetupError, Slot,
};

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
    /// Run-folder IO failed.
    #[error("{path}: {message}")]
    RunDir { path: String, message: String },
    /// The episode runner stopped on a termination signal.
    #[error("stopped by a signal")]
    Interrupted,
    /// The episode runner (another process) failed.
    #[error("episode runner: {0}")]
    Runner(String),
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
    /// Generations the run aims for.
    pub generations_target: u64,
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

/// Per-stage wall time of a generation, in seconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StageTimes {
    /// CMA-ES sampling.
    pub ask: f64,
    /// Training episodes.
    pub episodes: f64,
    /// CMA-ES update.
    pub tell: f64,
    /// Evaluation of the means.
    pub eval: f64,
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
/// `j / episodes_per_set`, episode `j % episodes_per_set`, with the seed
/// [`train_episode_seed`] (training) or [`eval_episode_seed`] (evaluation).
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

/// Runs episode batches somewhere else (the multi-process runtime); the
/// in-process default is the rayon pool of the [`Experiment`].
pub trait EpisodeRunner {
    /// Runs every job of the batch; results in job order.
    fn run(&mut self, batch: &EpisodeBatch) -> Result<Vec<EpisodeResult>, TrainError>;
    /// The run is over (finished, interrupted or failed): release the workers.
    fn finish(&mut self) {}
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
    pub fn create(config: RunConfig, run_dir: &Path) -> Result<Self, TrainError> {
        if run_dir.join(files::CHECKPOINT).exists() || run_dir.join(files::METRICS).exists() {
            return Err(run_dir_err(
                run_dir,
                "already holds a run; use `fgrl resume` or another --out",
            ));
        }
        std::fs::create_dir_all(run_dir).map_err(|e| run_dir_err(run_dir, e))?;
        let (proto, policy) = build_parts(&config)?;
        let trainer = PopulationTrainer::new(
            config.optimizer.clone(),
            policy.param_counts(),
            config.run.seed,
        )?;
        write_atomic(&run_dir.join(files::CONFIG), config.to_toml().as_bytes())?;
        let metrics = MetricsCsv::create(&run_dir.join(files::METRICS), policy.num_levels())
            .map_err(|e| run_dir_err(&run_dir.join(files::METRICS), e))?;
        let pool = thread_pool(config.run.threads)?;
        let exp = Experiment {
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
        };
        exp.save_checkpoint()?;
        exp.write_status("running")?;
        Ok(exp)
    }

    /// Reopens a run folder at its latest checkpoint; `generations` extends the target.
    pub fn resume(run_dir: &Path, generations: Option<u64>) -> Result<Self, TrainError> {
        let config_path = run_dir.join(files::CONFIG);
        let mut config = RunConfig::load(&config_path, &[])?;
        if let Some(g) = generations {
            config.run.generations = g;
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
        let exp = Experiment {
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
        };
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
    /// Completed generations.
    pub fn generation(&self) -> u64 {
        self.trainer.generation()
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
        while self.trainer.generation() < self.config.run.generations {
            if stop.load(Ordering::SeqCst) {
                self.save_checkpoint()?;
                self.write_status("interrupted")?;
                return Ok(false);
            }
            let rec = self.step_generation()?;
            observe(&rec);
        }
        self.save_checkpoint()?;
        self.write_status("finished")?;
        Ok(true)
    }

    /// Runs one generation: ask, episodes, tell, evaluation, metrics, checkpoint.
    pub fn step_generation(&mut self) -> Result<GenerationRecord, TrainError> {
        if self.runner.is_none() && self.proto.is_external() {
            return Err(SetupError::Config(format!(
                "env.kind = \"external\" ({:?}): its simulators run in other processes; train it with `fgrl launch`",
                self.proto.spec().name
            ))
            .into());
        }
        let t0 = Instant::now();
        let generation = self.trainer.ask();
        let t_ask = t0.elapsed().as_secs_f64();

        let t1 = Instant::now();
        let results = match self.runner.as_mut() {
            Some(r) => r.run(&EpisodeBatch {
                generation: generation.index,
                phase: BatchPhase::Train,
                param_sets: &generation.candidates,
                episodes_per_set: self.config.run.episodes_per_candidate,
                run_seed: self.config.run.seed,
                common_seeds: self.config.run.common_seeds,
            })?,
            None => self.run_candidates(&generation),
        };
        let t_episodes = t1.elapsed().as_secs_f64();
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
        let l2 = self.config.optimizer.l2_decay;
        let fitness: Vec<Vec<f64>> = (0..levels)
            .map(|l| {
                (0..lambda)
                    .map(|k| returns[k][l] - l2 * mean_square(&generation.candidates[k][l]))
                    .collect()
            })
            .collect();
        self.trainer.tell(&generation, &returns)?;
        let t_tell = t2.elapsed().as_secs_f64();

        let t3 = Instant::now();
        let means = self.trainer.means();
        let eval = if let (true, Some(runner)) =
            (self.config.run.eval_episodes > 0, self.runner.as_mut())
        {
            let sets = [means.clone()];
            let batch = EpisodeBatch {
                generation: generation.index,
                phase: BatchPhase::Eval,
                param_sets: &sets,
                episodes_per_set: self.config.run.eval_episodes,
                run_seed: self.config.run.seed,
                common_seeds: self.config.run.common_seeds,
            };
            Some(summarize(&runner.run(&batch)?))
        } else if self.config.run.eval_episodes > 0 {
            let seeds: Vec<u64> = (0..self.config.run.eval_episodes as u64)
                .map(|i| eval_episode_seed(self.config.run.seed, generation.index, i))
                .collect();
            Some(evaluate(
                &self.pool,
                &self.proto,
                &self.policy,
                &self.config,
                &means,
                &seeds,
            ))
        } else {
            None
        };
        let t_eval = t3.elapsed().as_secs_f64();

        let times = StageTimes {
            ask: t_ask,
            episodes: t_episodes,
            tell: t_tell,
            eval: t_eval,
        };
        let wall = t0.elapsed().as_secs_f64();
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
        if self
            .trainer
            .generation()
            .is_multiple_of(self.config.run.checkpoint_every)
        {
            self.save_checkpoint()?;
        }
        Ok(rec)
    }

    fn run_candidates(&self, generation: &Generation) -> Vec<EpisodeResult> {
        let epc = self.config.run.episodes_per_candidate;
        let jobs = generation.candidates.len() * epc;
        let (proto, policy, cfg) = (&self.proto, &self.policy, &self.config);
        self.pool.install(|| {
            (0..jobs)
                .into_par_iter()
                .map_init(
                    || Slot::new(proto, policy),
                    |slot, j| {
                        let (k, e) = (j / epc, j % epc);
                        let who = if cfg.run.common_seeds { 0 } else { k as u64 };
                        let seed =
                            train_episode_seed(cfg.run.seed, generation.index, who, e as u64);
                        let params: Vec<&[f32]> = generation.candidates[k]
                            .iter()
                            .map(|p| p.as_slice())
                            .collect();
                        slot.run_episode(policy, &params, &cfg.reward, seed)
                    },
                )
                .collect()
        })
    }

    /// Writes the checkpoint of the current state.
    pub fn save_checkpoint(&self) -> Result<(), TrainError> {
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
            generations_done: self.trainer.generation(),
            generations_target: self.config.run.generations,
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
    let refs: Vec<&[f32]> = params.iter().map(|p| p.as_slice()).collect();
    let results: Vec<EpisodeResult> = pool.install(|| {
        seeds
            .par_iter()
            .map_init(
                || Slot::new(proto, policy),
                |slot, &s| slot.run_episode(policy, &refs, &config.reward, s),
            )
            .collect()
    });
    summarize(&results)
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

fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len().max(1) as f64
}

/// The median of `values` (sorted in place; NaN when empty).
pub fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    median_sorted(values)
}

fn median_sorted(x: &[f64]) -> f64 {
    match x.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => x[n / 2],
        n => 0.5 * (x[n / 2 - 1] + x[n / 2]),
    }
}

fn mean_square(x: &[f32]) -> f64 {
    x.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / x.len().max(1) as f64
}

/// Loads `best.json` of a run folder.
pub fn load_best(run_dir: &Path) -> Result<BestParams, TrainError> {
    let path = run_dir.join(files::BEST);
    let bytes = std::fs::read(&path).map_err(|e| run_dir_err(&path, e))?;
    serde_json::from_slice(&bytes).map_err(|e| run_dir_err(&path, format!("malformed ({e})")))
}

/// Re-evaluates the best parameters of a run folder.
pub fn eval_run(
    run_dir: &Path,
    episodes: usize,
    seed: u64,
) -> Result<(BestParams, EvalSummary), TrainError> {
    let config = RunConfig::load(&run_dir.join(files::CONFIG), &[])?;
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
