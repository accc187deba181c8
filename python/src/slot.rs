//! One environment with its own random stream: what `Office7Env` and each member of
//! `VectorEnv` step.
//!
//! Seeding follows the CLI. `reset(seed=S, day=D)` starts `Env::reset(D, S)`, which is what
//! `hvacrl sim --day D --seed S` runs; it also restarts the stream that later resets
//! without a seed draw their day and their noise seed from.

use hvacrl_schema::{JointAction, Rng};
use hvacrl_sim::env::{Env, StepOut};
use hvacrl_sim::policy::record_action;
use hvacrl_sim::{SimError, N_ZONES};

use crate::world::World;

/// The stream of draws (days, episode seeds) after a seeded reset.
const DRAW_STREAM: u64 = 0x6879_6d5f_6479;

pub struct Slot {
    pub env: Env,
    rng: Rng,
    /// The recorded operators' last logged levels ([`record_action`]'s memory).
    last_record: [u8; N_ZONES],
    /// The library index of the running episode's day.
    pub day: usize,
    /// Whether an episode is running (reset and not yet over).
    pub running: bool,
}

impl Slot {
    pub fn new(world: &World, entropy: u64) -> Result<Slot, SimError> {
        let mut env = Env::new(&world.cfg, world.library.clone())?;
        env.share_solved_states(&world.solved)?;
        Ok(Slot {
            env,
            rng: Rng::derive(entropy, DRAW_STREAM),
            last_record: [0; N_ZONES],
            day: world.pool[0],
            running: false,
        })
    }

    /// Start an episode: on `day` (library index) or one drawn from the pool, with seed
    /// `seed` or one drawn from the stream (see the module doc).
    pub fn reset(
        &mut self,
        world: &World,
        seed: Option<u64>,
        day: Option<usize>,
    ) -> Result<(), SimError> {
        if let Some(s) = seed {
            self.rng = Rng::derive(s, DRAW_STREAM);
        }
        let (d, occupancy_day) = match day {
            Some(d) => (d, d),
            None => {
                let pick = |rng: &mut Rng| world.pool[rng.below(world.pool.len() as u64) as usize];
                let d = pick(&mut self.rng);
                let occ = if world.cfg.episodes.mix_training_days {
                    pick(&mut self.rng)
                } else {
                    d
                };
                (d, occ)
            }
        };
        let episode_seed = match seed {
            Some(s) => s,
            None => self.rng.next_u64(),
        };
        self.env.reset_mixed(d, occupancy_day, episode_seed)?;
        self.last_record = [0; N_ZONES];
        self.day = d;
        self.running = true;
        Ok(())
    }

    /// One control step.
    pub fn step(&mut self, action: JointAction) -> Result<StepOut, SimError> {
        if !self.running {
            return Err(SimError::NotReset);
        }
        let out = self.env.step(action)?;
        if out.done {
            self.running = false;
        }
        Ok(out)
    }

    /// What the recorded operators did in the coming step (`hvacrl sim --policy record`).
    pub fn record_action(&mut self) -> JointAction {
        let k = self.env.step_index();
        record_action(&self.env, k, &mut self.last_record)
    }
}
