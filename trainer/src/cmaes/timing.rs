//! Helper for benchmarks: wall-clock time of `ask` and `tell`.

use super::{CmaError, CmaEs};
use std::time::{Duration, Instant};

/// Accumulated time spent in `ask` and in `tell`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct AskTellTiming {
    /// Generations timed.
    pub generations: u32,
    /// Total time inside `ask`.
    pub ask: Duration,
    /// Total time inside `tell` (including any wait for an eigendecomposition).
    pub tell: Duration,
}

impl AskTellTiming {
    /// Mean time of one ask + tell.
    pub fn per_generation(&self) -> Duration {
        (self.ask + self.tell) / self.generations.max(1)
    }
}

/// Runs `generations` generations of `es` on the sphere function, timing
/// `ask` and `tell` only (the objective is evaluated outside the clock).
///
/// With the full model, `tell` here also waits for the background
/// eigendecomposition, which a real objective's evaluation time would hide.
pub fn time_ask_tell(es: &mut CmaEs, generations: u32) -> Result<AskTellTiming, CmaError> {
    let mut timing = AskTellTiming {
        generations,
        ..Default::default()
    };
    let mut fitness = Vec::with_capacity(es.config().population);
    for _ in 0..generations {
        let t = Instant::now();
        let candidates = es.ask();
        timing.ask += t.elapsed();
        fitness.clear();
        fitness.extend(
            candidates
                .iter()
                .map(|x| x.iter().map(|v| v * v).sum::<f64>()),
        );
        let t = Instant::now();
        es.tell(&fitness)?;
        timing.tell += t.elapsed();
    }
    Ok(timing)
}
