//! n-step returns (`[dqn] n_step`): one-step transitions in, n-step transitions out.
//!
//! The zones' thermal lag is 15–30 minutes (3–6 control steps): a fan switched on now
//! shows in the comfort term only some steps later, which a one-step target has to carry
//! back through bootstrapped estimates. An n-step transition from `s_t` sums the next `n`
//! rewards, `r_t + γ r_(t+1) + … + γ^(n−1) r_(t+n−1)`, and bootstraps from `s_(t+n)` with
//! `γ^n` ([`Transition::horizon`] = n).
//!
//! Transitions arrive per environment (`env_id`) in order. Each environment keeps a
//! window of its last `n` transitions; when it is full the oldest leaves as an n-step
//! transition. When an episode ends (`done` or `truncated`), or an environment's sequence
//! breaks (another episode id or a step that does not continue it: a restarted worker),
//! every transition still in the window leaves with the steps it has: those before a
//! `done` carry it (no bootstrap), those before a truncation or a break bootstrap from
//! the last state seen with `γ^k`, k < n. Every one-step transition thus starts exactly
//! one output transition; with `n = 1` the output is the input.

use std::collections::HashMap;

use hvacrl_schema::{Transition, N_ZONES};

/// Per-environment windows of the last `n` transitions.
#[derive(Debug)]
pub struct NStep {
    n: usize,
    gamma: f64,
    windows: HashMap<u32, Vec<Transition>>,
}

impl NStep {
    /// Aggregate over `n ≥ 1` steps with discount `gamma`.
    pub fn new(n: usize, gamma: f64) -> NStep {
        NStep {
            n: n.max(1),
            gamma,
            windows: HashMap::new(),
        }
    }

    /// The horizon.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Take one transition; `emit` receives the transitions that are complete.
    pub fn push(&mut self, t: &Transition, emit: &mut dyn FnMut(Transition)) {
        if self.n == 1 {
            emit(*t);
            return;
        }
        let w = self.windows.entry(t.env_id).or_default();
        if let Some(last) = w.last() {
            if last.episode_id != t.episode_id || !same_bits(&last.next_obs, &t.obs) {
                // The sequence broke: what is held bootstraps from the last state seen.
                flush(w, self.gamma, emit);
            }
        }
        w.push(*t);
        if t.done != 0 || t.truncated != 0 {
            flush(w, self.gamma, emit);
        } else if w.len() == self.n {
            emit(aggregate(w, self.gamma));
            w.remove(0);
        }
    }

    /// Emit everything still held (at the end of a run).
    pub fn flush_all(&mut self, emit: &mut dyn FnMut(Transition)) {
        for w in self.windows.values_mut() {
            flush(w, self.gamma, emit);
        }
    }

    /// Transitions held, waiting for their later steps.
    pub fn pending(&self) -> usize {
        self.windows.values().map(Vec::len).sum()
    }
}

/// Bitwise equality (a missing feature is NaN on the wire, and NaN != NaN).
fn same_bits(a: &[f32], b: &[f32]) -> bool {
    a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// Emit one transition per start in the window, each spanning to the window's end.
fn flush(w: &mut Vec<Transition>, gamma: f64, emit: &mut dyn FnMut(Transition)) {
    for k in 0..w.len() {
        emit(aggregate(&w[k..], gamma));
    }
    w.clear();
}

/// The transition from `w[0]`'s state spanning every step of `w`.
fn aggregate(w: &[Transition], gamma: f64) -> Transition {
    let first = w[0];
    let last = w[w.len() - 1];
    let mut reward = 0f64;
    let mut zones = [0f64; N_ZONES];
    let mut g = 1f64;
    for t in w {
        reward += g * t.reward as f64;
        for (z, r) in zones.iter_mut().zip(&t.zone_rewards) {
            *z += g * *r as f64;
        }
        g *= gamma;
    }
    Transition {
        reward: reward as f32,
        zone_rewards: zones.map(|r| r as f32),
        next_obs: last.next_obs,
        next_mask: last.next_mask,
        done: last.done,
        truncated: last.truncated,
        horizon: w.iter().map(|t| t.horizon.max(1)).sum(),
        ..first
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Transition `k` of an episode: obs[0] = k, next_obs[0] = k + 1, reward −(k + 1).
    fn step(env: u32, episode: u64, k: u32, last: bool, terminal: bool) -> Transition {
        let mut t = Transition::zeroed();
        t.env_id = env;
        t.episode_id = episode;
        t.step = k;
        t.obs[0] = k as f32;
        t.next_obs[0] = (k + 1) as f32;
        t.action = k as u16;
        t.reward = -((k + 1) as f32);
        t.zone_rewards[3] = -((k + 1) as f32) / 2.0;
        t.done = (last && terminal) as u8;
        t.truncated = (last && !terminal) as u8;
        t
    }

    fn run(n: usize, input: &[Transition]) -> Vec<Transition> {
        let mut ns = NStep::new(n, 0.5);
        let mut out = Vec::new();
        for t in input {
            ns.push(t, &mut |x| out.push(x));
        }
        out
    }

    /// A 5-step terminal episode with n = 3 and γ = 0.5, against a hand computation:
    /// rewards −1 … −5.
    #[test]
    fn three_step_returns_of_a_terminal_episode() {
        let ep: Vec<Transition> = (0..5).map(|k| step(0, 0, k, k == 4, true)).collect();
        let out = run(3, &ep);
        assert_eq!(out.len(), 5, "one output per input step");
        // (start, reward, next_obs[0], horizon, done)
        let want = [
            (0, -1.0 - 0.5 * 2.0 - 0.25 * 3.0, 3.0, 3, 0),
            (1, -2.0 - 0.5 * 3.0 - 0.25 * 4.0, 4.0, 3, 0),
            // The episode ends: the last two start windows end at the terminal state.
            (2, -3.0 - 0.5 * 4.0 - 0.25 * 5.0, 5.0, 3, 1),
            (3, -4.0 - 0.5 * 5.0, 5.0, 2, 1),
            (4, -5.0, 5.0, 1, 1),
        ];
        for (t, &(k, r, next, h, done)) in out.iter().zip(&want) {
            assert_eq!(t.obs[0], k as f32);
            assert_eq!(t.action, k as u16, "the first step's action");
            assert!(
                (t.reward - r).abs() < 1e-6,
                "start {k}: {} vs {r}",
                t.reward
            );
            assert!(
                (t.zone_rewards[3] - r / 2.0).abs() < 1e-6,
                "zone parts sum alike"
            );
            assert_eq!(t.next_obs[0], next);
            assert_eq!(t.horizon, h);
            assert_eq!(t.done, done);
        }
    }

    /// A truncated end keeps `done = 0` (the shorter windows bootstrap), environments
    /// interleave without mixing, and a break in an environment's sequence (another
    /// episode id without an end seen) flushes what it held.
    #[test]
    fn truncation_interleaving_and_breaks() {
        let a: Vec<Transition> = (0..3).map(|k| step(1, 7, k, k == 2, false)).collect();
        let b: Vec<Transition> = (0..4).map(|k| step(2, 9, k, false, false)).collect();
        let mut input = Vec::new();
        for k in 0..4 {
            if k < 3 {
                input.push(a[k]);
            }
            input.push(b[k]);
        }
        // Env 2 restarts: a new episode whose first step does not continue the last.
        input.push(step(2, 10, 0, false, false));
        let out = run(2, &input);
        let of = |env: u32| -> Vec<Transition> {
            out.iter().filter(|t| t.env_id == env).copied().collect()
        };
        let ea = of(1);
        assert_eq!(ea.len(), 3);
        assert!(ea.iter().all(|t| t.done == 0 && t.episode_id == 7));
        assert_eq!(ea[2].horizon, 1);
        assert_eq!(ea[2].truncated, 1);
        assert!((ea[0].reward - (-1.0 - 0.5 * 2.0)).abs() < 1e-6);
        let eb = of(2);
        // Steps 0..3 of episode 9: 0, 1, 2 complete with n = 2, 3 flushed by the break
        // with horizon 1; episode 10's step is still held.
        assert_eq!(eb.len(), 4);
        assert_eq!(
            eb.iter().map(|t| t.horizon).collect::<Vec<_>>(),
            [2, 2, 2, 1]
        );
        assert!(eb.iter().all(|t| t.episode_id == 9));
        assert_eq!(eb[3].next_obs[0], 4.0);
    }

    #[test]
    fn one_step_passes_through_and_flush_all_empties() {
        let ep: Vec<Transition> = (0..3).map(|k| step(0, 0, k, false, true)).collect();
        assert_eq!(run(1, &ep), ep);
        let mut ns = NStep::new(4, 0.9);
        let mut out = Vec::new();
        for t in &ep {
            ns.push(t, &mut |x| out.push(x));
        }
        assert!(out.is_empty());
        assert_eq!(ns.pending(), 3);
        ns.flush_all(&mut |x| out.push(x));
        assert_eq!(ns.pending(), 0);
        assert_eq!(out.iter().map(|t| t.horizon).collect::<Vec<_>>(), [3, 2, 1]);
    }
}
