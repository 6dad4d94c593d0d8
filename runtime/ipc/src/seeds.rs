//! The episode seed rules: the one function from (run seed, generation,
//! phase, parameter set, episode) to an episode's seed, shared by the
//! in-process trainer and the policy process. This is what makes
//! `fgrl launch` reproduce `fgrl train` exactly, and what lets the episodes
//! of a lost simulator run again elsewhere with the same result.

/// SplitMix64: derives independent episode seeds from the run seed.
pub fn mix_seed(parts: &[u64]) -> u64 {
    let mut h: u64 = 0x243f_6a88_85a3_08d3;
    for &p in parts {
        h ^= p;
        h = h.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = h;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        h = z ^ (z >> 31);
    }
    h
}

/// Seed of training episode `episode` of candidate `who` (0 for every candidate
/// under common random numbers) in generation `generation`.
pub fn train_episode_seed(run_seed: u64, generation: u64, who: u64, episode: u64) -> u64 {
    mix_seed(&[run_seed, generation, 1, who, episode])
}

/// Seed of evaluation episode `episode` of the means after generation `generation`.
pub fn eval_episode_seed(run_seed: u64, generation: u64, episode: u64) -> u64 {
    mix_seed(&[run_seed, generation, 2, episode])
}

/// Job `j` of a batch of generation `generation` with `episodes_per_set`
/// episodes per parameter set: its set (`j / episodes_per_set`), its
/// episode within the set (`j % episodes_per_set`) and its seed
/// ([`batch_episode_seed`]). The one job mapping of the in-process loop and
/// of the policy process.
pub fn batch_job(
    run_seed: u64,
    generation: u64,
    eval: bool,
    common_seeds: bool,
    episodes_per_set: usize,
    j: usize,
) -> (usize, usize, u64) {
    let eps = episodes_per_set.max(1);
    let (set, episode) = (j / eps, j % eps);
    let seed = batch_episode_seed(
        run_seed,
        generation,
        eval,
        common_seeds,
        set as u64,
        episode as u64,
    );
    (set, episode, seed)
}

/// Seed of episode `episode` of parameter set `set` in a batch of generation
/// `generation`: [`eval_episode_seed`] for an evaluation, else
/// [`train_episode_seed`] (every set shares the seeds with `common_seeds`).
/// The one rule of the in-process loop and of the policy process.
pub fn batch_episode_seed(
    run_seed: u64,
    generation: u64,
    eval: bool,
    common_seeds: bool,
    set: u64,
    episode: u64,
) -> u64 {
    if eval {
        eval_episode_seed(run_seed, generation, episode)
    } else {
        let who = if common_seeds { 0 } else { set };
        train_episode_seed(run_seed, generation, who, episode)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_job_is_its_set_its_episode_and_their_seed() {
        let train = |common| batch_job(9, 3, false, common, 2, 5);
        assert_eq!(train(false), (2, 1, train_episode_seed(9, 3, 2, 1)));
        assert_eq!(train(true), (2, 1, train_episode_seed(9, 3, 0, 1)));
        assert_eq!(
            batch_job(9, 3, true, false, 4, 2),
            (0, 2, eval_episode_seed(9, 3, 2))
        );
        assert_ne!(train(false).2, train(true).2);
    }
}
