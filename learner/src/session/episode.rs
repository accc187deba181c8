//! Episode bookkeeping: which training day and start each episode of a run gets.

use hvacrl_schema::Rng;
use hvacrl_sim::env::Env;

/// Reset `env` to a training day drawn uniformly by `rng`
/// ([`hvacrl_sim::env::draw_training_day`]), with a start-temperature seed fixed by the
/// run's seed and the episode number.
pub(crate) fn start_episode(
    env: &mut Env,
    rng: &mut Rng,
    seed: u64,
    episode: u64,
) -> Result<hvacrl_schema::layout::ObsWindow, hvacrl_sim::SimError> {
    start_episode_at(env, rng, seed, episode).map(|(obs, _, _)| obs)
}

/// [`start_episode`], also returning the days (the day, the day of its occupancy:
/// `[episodes] mix_training_days`) and the start seed.
pub(crate) fn start_episode_at(
    env: &mut Env,
    rng: &mut Rng,
    seed: u64,
    episode: u64,
) -> Result<(hvacrl_schema::layout::ObsWindow, (usize, usize), u64), hvacrl_sim::SimError> {
    let (day, occupancy_day) = hvacrl_sim::env::draw_training_day(env, rng);
    let start = seed.wrapping_mul(1_000_003).wrapping_add(episode);
    Ok((
        env.reset_mixed(day, occupancy_day, start)?,
        (day, occupancy_day),
        start,
    ))
}
