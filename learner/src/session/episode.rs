//! Episode bookkeeping: which training day and start each episode of a run gets.

use hvacrl_schema::Rng;
use hvacrl_sim::env::Env;

/// Reset `env` to a training day drawn uniformly by `rng`
/// ([`hvacrl_sim::env::draw_training_day`]), with a start-temperature seed fixed by the
/// run's seed and the episode number.
pub fn start_episode(
    env: &mut Env,
    rng: &mut Rng,
    seed: u64,
    episode: u64,
) -> Result<hvacrl_schema::layout::ObsWindow, hvacrl_sim::SimError> {
    let (day, occupancy_day) = hvacrl_sim::env::draw_training_day(env, rng);
    let start = seed.wrapping_mul(1_000_003).wrapping_add(episode);
    env.reset_mixed(day, occupancy_day, start)
}
