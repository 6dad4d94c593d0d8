//! [`Experiment`]: a training run bound to its run folder, one generation
//! at a time (ask, episodes, tell, evaluation, metrics, checkpoint).

use std::cell::Cell;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use fgrl_policy::Policy;
use fgrl_trainer::checkpoint::{write_atomic, CHECKPOINT_FORMAT};
use fgrl_trainer::{
    BestParams, Checkpoint, Checkpointer, FileCheckpointer, Generation, PopulationTrainer,
    RunProgress,
};

use crate::config::RunConfig;
use crate::metrics::{GenerationRecord, MetricsCsv, StageTimes};
use crate::rollout::{build_parts, EnvPrototype, EpisodeResult, SetupError};

use super::batch::{
    check_finite, steps_of, train_batch, BatchPhase, EpisodeBatch, EpisodeRunner, PoolRunner,
};
use super::error::{run_dir_err, TrainError};
use super::evaluation::{mean, summarize, EvalSummary};
use super::folder::{files, run_folder_config, write_status, RunStatus};

/// Limits a resumed run takes instead of its config's (`None` keeps that one).
#[derive(Clone, Copy, Debug, Default)]
pub struct NewLimits {
    /// `run.generations`.
    pub generations: Option<u64>,
    /// `run.max_env_steps`.
    pub max_env_steps: Option<u64>,
    /// `run.max_train_env_steps`.
    pub max_train_env_steps: Option<u64>,
}

/// A training run bound to its run folder.
pub struct Experiment {
    config: RunConfig,
    policy: Policy,
    trainer: PopulationTrainer,
    progress: RunProgress,
    run_dir: PathBuf,
    checkpointer: FileCheckpointer,
    metrics: MetricsCsv,
    /// Who runs the episodes: the in-process pool unless replaced
    /// ([`Experiment::set_runner`]).
    runner: Box<dyn EpisodeRunner>,
    /// The next generation's training episodes, already run together with
    /// this generation's evaluation.
    prefetched: Option<Prefetched>,
    /// Generations whose metrics row is written (the trainer may be one
    /// further: told, its evaluation unfinished, when a batch is interrupted).
    recorded: u64,
    /// TensorBoard events (`run.tensorboard`).
    events: Option<crate::tensorboard::EventWriter>,
    /// When the last checkpoint was written and what it cost.
    pace: Cell<CheckpointPace>,
}

/// A checkpoint that took at least this long to write is a large one (a
/// full covariance: 744 MB at clustering (6, 10)); the small ones of most
/// runs take milliseconds and are written as `run.checkpoint_every` says.
const SLOW_CHECKPOINT: Duration = Duration::from_millis(500);

/// After a large checkpoint, the next one due is skipped until this many
/// times its cost has passed: checkpoints then take at most about 5 % of
/// the run's time, whatever `run.checkpoint_every` says.
const CHECKPOINT_SPACING: u32 = 20;

/// When checkpoints are written: `run.checkpoint_every`, spaced out when
/// they are large. The end of a run and a stop always write one.
#[derive(Clone, Copy, Debug, Default)]
struct CheckpointPace {
    /// When the last one was written, and how long it took.
    last: Option<(Instant, Duration)>,
    /// Whether a skipped checkpoint was logged (once a run).
    told: bool,
}

impl CheckpointPace {
    /// Whether a checkpoint that `run.checkpoint_every` makes due is written
    /// at `now`.
    fn due(&self, now: Instant) -> bool {
        match self.last {
            Some((at, cost)) if cost >= SLOW_CHECKPOINT => {
                now.saturating_duration_since(at) >= cost * CHECKPOINT_SPACING
            }
            _ => true,
        }
    }
}

/// A generation's evaluation of the means.
struct Evaluated {
    summary: Option<EvalSummary>,
    /// Its share of the episodes' time.
    seconds: f64,
    /// Time spent on the next generation in the same call (its ask and the
    /// shared batch), when its training episodes ran with this evaluation.
    overlapped: Option<f64>,
}

/// What a generation cost, for its metrics row.
struct GenerationCounts {
    index: u64,
    train_steps: u64,
    wall: f64,
    times: StageTimes,
}

/// Training episodes of a generation that ran ahead, in one batch with the
/// previous generation's evaluation.
struct Prefetched {
    generation: Generation,
    results: Vec<EpisodeResult>,
    ask_seconds: f64,
    episodes_seconds: f64,
}

/// The in-process runner of a config's run.
fn pool_runner(
    config: &RunConfig,
    proto: EnvPrototype,
    policy: &Policy,
) -> Result<Box<dyn EpisodeRunner>, SetupError> {
    Ok(Box::new(PoolRunner::new(
        config.run.threads,
        proto,
        policy.clone(),
        config.reward.clone(),
    )?))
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
        let runner = pool_runner(&config, proto, &policy)?;
        let existed = run_dir.exists();
        std::fs::create_dir_all(run_dir).map_err(|e| run_dir_err(run_dir, e))?;
        let made = Self::create_in(config, run_dir, policy, trainer, runner);
        if made.is_err() && !existed {
            let _ = std::fs::remove_dir_all(run_dir);
        }
        made
    }

    fn create_in(
        config: RunConfig,
        run_dir: &Path,
        policy: Policy,
        trainer: PopulationTrainer,
        runner: Box<dyn EpisodeRunner>,
    ) -> Result<Self, TrainError> {
        write_atomic(&run_dir.join(files::CONFIG), config.to_toml().as_bytes())?;
        let metrics = MetricsCsv::create(&run_dir.join(files::METRICS), policy.num_levels())
            .map_err(|e| run_dir_err(&run_dir.join(files::METRICS), e))?;
        let mut exp = Experiment {
            checkpointer: FileCheckpointer::new(run_dir.join(files::CHECKPOINT)),
            run_dir: run_dir.to_path_buf(),
            config,
            policy,
            trainer,
            progress: RunProgress::default(),
            metrics,
            runner,
            prefetched: None,
            recorded: 0,
            events: None,
            pace: Cell::new(CheckpointPace::default()),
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
        Self::resume_with(
            run_dir,
            NewLimits {
                generations,
                ..NewLimits::default()
            },
        )
    }

    /// [`Experiment::resume`], replacing the limits `limits` sets. The run
    /// folder's `config.toml` keeps the new ones (as a sweep's cell keeps
    /// its new schedule keys), so a later resume does not go back to the old.
    pub fn resume_with(run_dir: &Path, limits: NewLimits) -> Result<Self, TrainError> {
        let config_path = run_folder_config(run_dir)?;
        // As overrides, so that the config's own checks name a bad value.
        let overrides: Vec<String> = [
            ("run.generations", limits.generations),
            ("run.max_env_steps", limits.max_env_steps),
            ("run.max_train_env_steps", limits.max_train_env_steps),
        ]
        .into_iter()
        .filter_map(|(key, value)| value.map(|v| format!("{key}={v}")))
        .collect();
        let config = RunConfig::load(&config_path, &overrides)?;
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
        let mut progress = ck.progress;
        if ck.generation > 0 && progress.train_env_steps == 0 {
            // A checkpoint from before the training steps were kept: the
            // metrics rows up to it hold them.
            let path = run_dir.join(files::METRICS);
            let rows =
                crate::metrics::MetricsTable::read(&path).map_err(|e| run_dir_err(&path, e))?;
            progress.train_env_steps = rows
                .column("train_env_steps")
                .unwrap_or_default()
                .iter()
                .take(ck.generation as usize)
                .sum::<f64>() as u64;
        }
        let runner = pool_runner(&config, proto, &policy)?;
        let mut exp = Experiment {
            checkpointer,
            run_dir: run_dir.to_path_buf(),
            config,
            policy,
            trainer,
            progress,
            metrics,
            runner,
            prefetched: None,
            recorded: ck.generation,
            events: None,
            pace: Cell::new(CheckpointPace::default()),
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
        if !overrides.is_empty() {
            write_atomic(&config_path, exp.config.to_toml().as_bytes())?;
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
    pub(crate) fn set_runner(&mut self, runner: Box<dyn EpisodeRunner>) {
        self.runner = runner;
    }

    /// Tells the runner that the run is over ([`EpisodeRunner::finish`]).
    pub(crate) fn finish_runner(&mut self) {
        self.runner.finish();
    }

    /// Records that the run stopped in the middle of a generation: the last
    /// checkpoint stays as it is (resume repeats the unfinished generation).
    pub(crate) fn mark_interrupted(&self) -> Result<(), TrainError> {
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
    pub(crate) fn budget_reached(&self) -> bool {
        self.limit_reached().is_some()
    }

    /// The config key of the limit the run has reached (`run.generations`,
    /// `run.max_env_steps`, `run.max_train_env_steps`, or
    /// `run.stop_when_solved` once solved), if any: a resume that would run
    /// nothing can say which one to raise.
    pub fn limit_reached(&self) -> Option<&'static str> {
        self.config
            .run
            .limit_reached(
                self.trainer.generation(),
                self.progress.env_steps,
                self.progress.train_env_steps,
            )
            .or_else(|| {
                (self.config.run.stop_when_solved && self.is_solved())
                    .then_some("run.stop_when_solved")
            })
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
        let (returns, train_steps) = self.candidate_returns(&results);

        let t2 = Instant::now();
        // What each optimiser was told is the one fitness rule; one joint
        // optimiser (`optimizer.mode = "joint"`) stands for every level.
        let restarts = self.trainer.restarts();
        let told = self.trainer.tell(&generation, &returns)?;
        if self.trainer.restarts() > restarts {
            tracing::info!(
                generation = generation.index,
                restarts = self.trainer.restarts(),
                "fgrl: the search restarts from a fresh mean (the top level's mean fitness gained no more than optimizer.restart_tolerance in {} generations)",
                self.config.optimizer.restart_patience
            );
        }
        let fitness: Vec<Vec<f64>> = (0..self.policy.num_levels())
            .map(|l| told[l.min(told.len() - 1)].clone())
            .collect();
        let t_tell = t2.elapsed().as_secs_f64();

        let means = self.trainer.means();
        let evaluated = self.evaluate_means(&generation, &means, train_steps, stop)?;
        let times = StageTimes {
            ask: t_ask,
            episodes: t_episodes,
            tell: t_tell,
            eval: evaluated.seconds,
        };
        // This call's time, less what ran for the next generation, plus what
        // ran for this one in the previous call.
        let mut wall = call.elapsed().as_secs_f64();
        if let Some(o) = evaluated.overlapped {
            wall += evaluated.seconds - o;
        }
        if ran_ahead {
            wall += t_ask + t_episodes;
        }
        let counts = GenerationCounts {
            index: generation.index,
            train_steps,
            wall,
            times,
        };
        self.record(counts, &fitness, evaluated.summary, means)
    }

    /// Each candidate's return per level (the mean over its episodes), and
    /// the environment steps the episodes took.
    fn candidate_returns(&self, results: &[EpisodeResult]) -> (Vec<Vec<f64>>, u64) {
        let epc = self.config.run.episodes_per_candidate;
        let levels = self.policy.num_levels();
        let mut returns = vec![vec![0.0; levels]; self.trainer.population()];
        let mut train_steps = 0;
        for (j, r) in results.iter().enumerate() {
            let k = j / epc;
            for (acc, v) in returns[k].iter_mut().zip(&r.returns) {
                *acc += v / epc as f64;
            }
            train_steps += r.steps;
        }
        (returns, train_steps)
    }

    /// The evaluation of the means, with the next generation's training
    /// episodes in the same batch when one follows (kept as prefetched).
    fn evaluate_means(
        &mut self,
        generation: &Generation,
        means: &[Vec<f32>],
        train_steps: u64,
        stop: Option<&AtomicBool>,
    ) -> Result<Evaluated, TrainError> {
        let mut out = Evaluated {
            summary: None,
            seconds: 0.0,
            overlapped: None,
        };
        if self.config.run.eval_episodes == 0 {
            return Ok(out);
        }
        let sets = [means.to_vec()];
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
            self.progress.train_env_steps + train_steps,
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
            out.seconds = both * se as f64 / (se + sa).max(1) as f64;
            out.overlapped = Some(ask_seconds + both);
            self.prefetched = Some(Prefetched {
                generation: next,
                results: ahead,
                ask_seconds,
                episodes_seconds: both - out.seconds,
            });
            eval
        } else {
            let t = Instant::now();
            let r = self.run_one(&batch)?;
            out.seconds = t.elapsed().as_secs_f64();
            r
        };
        out.summary = Some(summarize(&results));
        Ok(out)
    }

    /// Books a finished generation: progress, `best.json`, its metrics row
    /// (and TensorBoard events), and the checkpoint when one is due.
    fn record(
        &mut self,
        counts: GenerationCounts,
        fitness: &[Vec<f64>],
        eval: Option<EvalSummary>,
        means: Vec<Vec<f32>>,
    ) -> Result<GenerationRecord, TrainError> {
        let levels = self.policy.num_levels();
        let eval_steps = eval.as_ref().map_or(0, |e| e.steps);
        self.progress.env_steps += counts.train_steps + eval_steps;
        self.progress.train_env_steps += counts.train_steps;
        self.progress.wall_seconds += counts.wall;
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
                    generation: counts.index,
                    eval_returns: e.returns.clone(),
                    params: means,
                };
                let json = serde_json::to_vec(&best).expect("best params serialise");
                write_atomic(&self.run_dir.join(files::BEST), &json)?;
            }
        }

        let rec = GenerationRecord {
            generation: counts.index,
            env_steps: counts.train_steps + eval_steps,
            train_env_steps: counts.train_steps,
            wall_seconds: counts.wall,
            times: counts.times,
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
        self.recorded = counts.index + 1;
        if self
            .trainer
            .generation()
            .is_multiple_of(self.config.run.checkpoint_every)
        {
            let mut pace = self.pace.get();
            if pace.due(Instant::now()) {
                self.save_checkpoint()?;
                self.write_status("running")?;
            } else if !pace.told {
                let (_, cost) = pace.last.expect("a large checkpoint was written");
                tracing::info!(
                    seconds = cost.as_secs_f64(),
                    "fgrl: the checkpoint took {:.1} s to write; it is written at most every {:.0} s from now on (and at the end)",
                    cost.as_secs_f64(),
                    (cost * CHECKPOINT_SPACING).as_secs_f64()
                );
                pace.told = true;
                self.pace.set(pace);
            }
        }
        Ok(rec)
    }

    /// Runs one batch through the runner.
    fn run_one(&mut self, batch: &EpisodeBatch) -> Result<Vec<EpisodeResult>, TrainError> {
        self.runner.asked(&self.trainer);
        let results = self.runner.run(batch)?;
        check_finite(batch, &results)?;
        Ok(results)
    }

    /// Runs an evaluation and the next training batch as one.
    fn run_two(
        &mut self,
        eval: &EpisodeBatch,
        train: &EpisodeBatch,
    ) -> Result<(Vec<EpisodeResult>, Vec<EpisodeResult>), TrainError> {
        self.runner.asked(&self.trainer);
        let (e, t) = self.runner.run_with_eval(eval, train)?;
        check_finite(eval, &e)?;
        check_finite(train, &t)?;
        Ok((e, t))
    }

    /// Writes the checkpoint of the current state.
    pub(crate) fn save_checkpoint(&self) -> Result<(), TrainError> {
        // Only between generations: every told generation has its row.
        debug_assert_eq!(self.recorded, self.trainer.generation());
        let ck = Checkpoint {
            format: CHECKPOINT_FORMAT,
            generation: self.trainer.generation(),
            trainer: self.trainer.state(),
            progress: self.progress.clone(),
        };
        let t0 = Instant::now();
        self.checkpointer.save(&ck)?;
        let mut pace = self.pace.get();
        pace.last = Some((Instant::now(), t0.elapsed()));
        self.pace.set(pace);
        Ok(())
    }

    fn write_status(&self, status: &str) -> Result<(), TrainError> {
        let s = RunStatus {
            fgrl_version: env!("CARGO_PKG_VERSION").into(),
            status: status.into(),
            generations_done: self.recorded,
            generations_target: self.config.run.generations,
            env_steps_done: self.progress.env_steps,
            train_env_steps_done: self.progress.train_env_steps,
            max_env_steps: self.config.run.max_env_steps,
            max_train_env_steps: self.config.run.max_train_env_steps,
            error: None,
        };
        write_status(&self.run_dir, &s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_checkpoints_are_always_due_and_large_ones_are_spaced_out() {
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        assert!(CheckpointPace::default().due(t0), "the first");
        let small = CheckpointPace {
            last: Some((t0, Duration::from_millis(30))),
            told: false,
        };
        assert!(small.due(t0), "a small one does not space the next");
        let large = CheckpointPace {
            last: Some((t0, Duration::from_secs(2))),
            told: false,
        };
        assert!(!large.due(at(1_000)));
        assert!(!large.due(at(39_999)));
        assert!(large.due(at(40_000)), "20 times its cost later");
    }
}
