//! Batches of episodes and who runs them: the [`EpisodeRunner`] trait, its
//! in-process implementation on a rayon pool ([`PoolRunner`]) and the
//! non-finite check every batch's results pass before the optimisers see
//! them. The policy process's runner is [`crate::roles::IpcRunner`].

use rayon::prelude::*;

use fgrl_policy::{Policy, RewardConfig};
use fgrl_trainer::{Generation, PopulationTrainer};

use crate::config::RunConfig;
use crate::rollout::{EnvPrototype, EpisodeResult, SetupError, Slot};
use fgrl_ipc::seeds::batch_job;

use super::error::TrainError;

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

    /// True when this batch can lead `train` in one batch on the wire (the
    /// runners' `run_with_eval`): the evaluation of one parameter set, of the
    /// generation before `train`'s, with its run seed and some episodes.
    pub fn can_lead(&self, train: &EpisodeBatch) -> bool {
        train.phase == BatchPhase::Train
            && self.phase == BatchPhase::Eval
            && self.param_sets.len() == 1
            && self.generation + 1 == train.generation
            && self.run_seed == train.run_seed
            && self.num_jobs() > 0
    }

    /// The results of a training batch led by this evaluation, the lead's
    /// first, split into (evaluation, training).
    pub fn split_led(
        &self,
        mut all: Vec<EpisodeResult>,
    ) -> (Vec<EpisodeResult>, Vec<EpisodeResult>) {
        let train = all.split_off(self.num_jobs().min(all.len()));
        (all, train)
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
pub(crate) fn train_batch<'a>(config: &RunConfig, generation: &'a Generation) -> EpisodeBatch<'a> {
    EpisodeBatch {
        generation: generation.index,
        phase: BatchPhase::Train,
        param_sets: &generation.candidates,
        episodes_per_set: config.run.episodes_per_candidate,
        run_seed: config.run.seed,
        common_seeds: config.run.common_seeds,
    }
}

/// Runs episode batches: on this process's cores ([`PoolRunner`]) or
/// somewhere else (the multi-process runtime).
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

/// The in-process runner: every job of a batch in one parallel loop on a
/// rayon pool, a slot (environment and policy state) per thread.
pub struct PoolRunner {
    pool: rayon::ThreadPool,
    proto: EnvPrototype,
    policy: Policy,
    reward: RewardConfig,
}

impl PoolRunner {
    /// A runner on `threads` threads.
    pub fn new(
        threads: usize,
        proto: EnvPrototype,
        policy: Policy,
        reward: RewardConfig,
    ) -> Result<Self, SetupError> {
        Ok(PoolRunner {
            pool: thread_pool(threads)?,
            proto,
            policy,
            reward,
        })
    }

    /// The jobs of `batches`, in order, as one parallel loop on the pool;
    /// the results of each batch in job order.
    fn run_batches(
        &self,
        batches: &[&EpisodeBatch],
    ) -> Result<Vec<Vec<EpisodeResult>>, TrainError> {
        if self.proto.is_external() {
            return Err(SetupError::Config(format!(
                "env.kind = \"external\" ({:?}): its simulators run in other processes; train it with `fgrl launch`",
                self.proto.spec().name
            ))
            .into());
        }
        let jobs: Vec<(&[Vec<f32>], u64)> = batches
            .iter()
            .flat_map(|batch| {
                (0..batch.num_jobs()).map(move |j| {
                    let (set, seed) = batch.job(j);
                    (batch.param_sets[set].as_slice(), seed)
                })
            })
            .collect();
        let mut flat = run_episodes(&self.pool, &self.proto, &self.policy, &self.reward, &jobs);
        let mut out: Vec<Vec<EpisodeResult>> = batches
            .iter()
            .rev()
            .map(|batch| flat.split_off(flat.len() - batch.num_jobs()))
            .collect();
        out.reverse();
        Ok(out)
    }
}

impl EpisodeRunner for PoolRunner {
    fn run(&mut self, batch: &EpisodeBatch) -> Result<Vec<EpisodeResult>, TrainError> {
        Ok(self.run_batches(&[batch])?.remove(0))
    }

    fn run_with_eval(
        &mut self,
        eval: &EpisodeBatch,
        train: &EpisodeBatch,
    ) -> Result<(Vec<EpisodeResult>, Vec<EpisodeResult>), TrainError> {
        let mut both = self.run_batches(&[eval, train])?;
        let train = both.pop().expect("two batches");
        Ok((both.pop().expect("two batches"), train))
    }
}

pub(crate) fn thread_pool(threads: usize) -> Result<rayon::ThreadPool, SetupError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| SetupError::Config(format!("run.threads: {e}")))
}

/// Runs each `(parameter set, seed)` episode on the pool, a slot per
/// thread; the results in job order.
pub(crate) fn run_episodes(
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

pub(crate) fn steps_of(results: &[EpisodeResult]) -> u64 {
    results.iter().map(|r| r.steps).sum()
}
