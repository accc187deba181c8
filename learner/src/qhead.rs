//! The Q-network's output head (`[dqn] head`): a table over the 16,384 joint actions, or
//! a factored head with one branch per FCU (action branching, as in BDQ (Tavakoli et al.
//! 2018) and DecQN (Seyde et al. 2023)).
//!
//! The factored head has [`FACTORED_OUT`] outputs: a state value `V`, one utility per
//! (FCU i, fan level l) `U_i(l)`, and a shared term `P` that no zone owns (the circulating
//! pump and the plant run when any fan runs). For a joint action `a`:
//!
//! ```text
//! Q(s, a) = V + Σ_i U_i(a_i) + P · [a ≠ all off]
//! ```
//!
//! Every joint action's value is defined by 30 numbers that all of its neighbours share,
//! so a gradient from one taken action moves the values of the others, and the max over a
//! Cartesian mask (a set of levels per FCU, the only kind of mask there is) is exact in
//! O(28): [`factored_max`]. With decomposed targets (`[dqn] decomposed`) each part has a
//! reward of its own: `U_i` learns zone i's part of the reward ([`Transition::zone_rewards`]),
//! `V + P · [a ≠ off]` the shared rest ([`factored_parts`]).
//!
//! [`Transition::zone_rewards`]: hvacrl_schema::Transition::zone_rewards

use hvacrl_schema::{JointAction, Mask, N_ACTIONS, N_LEVELS, N_ZONES};

/// Outputs of the factored head: V, 7 × 4 advantages, the shared "any fan on" term.
pub const FACTORED_OUT: usize = 1 + N_ZONES * N_LEVELS + 1;

/// Index of the shared term in the factored output.
const SHARED: usize = FACTORED_OUT - 1;

/// Which head a Q-network has (`[dqn] head`).
pub use hvacrl_config::QHead as Head;

/// Outputs of the network's last layer for `head`.
pub fn head_width(head: Head) -> usize {
    match head {
        Head::Joint => N_ACTIONS,
        Head::Factored => FACTORED_OUT,
    }
}

/// The head whose last layer has `n_out` outputs.
pub fn head_of_width(n_out: usize) -> Option<Head> {
    match n_out {
        N_ACTIONS => Some(Head::Joint),
        FACTORED_OUT => Some(Head::Factored),
        _ => None,
    }
}

#[inline]
fn adv(out: &[f32], zone: usize, level: usize) -> f32 {
    out[1 + zone * N_LEVELS + level]
}

/// Parts of the decomposed value ([`factored_parts`]): the shared one, then one per zone.
pub const N_PARTS: usize = 1 + N_ZONES;

/// Q(s, a) of one joint action from one sample's factored outputs.
pub fn factored_q(out: &[f32], a: JointAction) -> f32 {
    let mut q = out[0];
    for z in 0..N_ZONES {
        q += adv(out, z, a.level(z) as usize);
    }
    if a != JointAction::OFF {
        q += out[SHARED];
    }
    q
}

/// `∂Q(s, a)/∂out` for one sample, times `scale`, written into `d` (length
/// [`FACTORED_OUT`]).
pub fn factored_grad(a: JointAction, scale: f32, d: &mut [f32]) {
    factored_parts_grad(a, &[scale; N_PARTS], d);
}

/// The parts of Q(s, a), which sum to it: `[V + P · [a ≠ off], U_0(a_0), …, U_6(a_6)]`.
pub fn factored_parts(out: &[f32], a: JointAction) -> [f32; N_PARTS] {
    std::array::from_fn(|k| {
        if k == 0 {
            out[0]
                + if a != JointAction::OFF {
                    out[SHARED]
                } else {
                    0.0
                }
        } else {
            adv(out, k - 1, a.level(k - 1) as usize)
        }
    })
}

/// `Σ_k scales[k] ∂part_k(s, a)/∂out` for one sample, written into `d` (length
/// [`FACTORED_OUT`]).
pub fn factored_parts_grad(a: JointAction, scales: &[f32; N_PARTS], d: &mut [f32]) {
    d.fill(0.0);
    d[0] = scales[0];
    d[SHARED] = if a != JointAction::OFF {
        scales[0]
    } else {
        0.0
    };
    for z in 0..N_ZONES {
        d[1 + z * N_LEVELS + a.level(z) as usize] = scales[1 + z];
    }
}

/// The exact max of Q over the joint actions of `mask` and an action attaining it, from
/// one sample's factored outputs, in O(zones × levels).
///
/// Without the shared term the best action takes each FCU's best allowed level. With it,
/// the best "some fan on" action is that, unless every FCU's best level is off; then the
/// cheapest single change to a fan-on level is made. All off competes on its own.
pub fn factored_max(out: &[f32], mask: Mask) -> (f32, JointAction) {
    let base = out[0];
    let mut levels = [0u8; N_ZONES];
    let mut sum = 0f32;
    let mut any_on = false;
    // Best change to a fan-on level in a zone whose best level is off: (loss, zone, level).
    let mut swap: Option<(f32, usize, u8)> = None;
    let mut off_allowed = true;
    let mut off_sum = 0f32;
    for (z, lv) in levels.iter_mut().enumerate() {
        let mut best = (f32::NEG_INFINITY, 0u8);
        let mut best_on = (f32::NEG_INFINITY, 0u8);
        for l in mask.zone_levels(z) {
            let v = adv(out, z, l as usize);
            if v > best.0 {
                best = (v, l);
            }
            if l != 0 && v > best_on.0 {
                best_on = (v, l);
            }
        }
        *lv = best.1;
        sum += best.0;
        if best.1 != 0 {
            any_on = true;
        } else if best_on.0 > f32::NEG_INFINITY {
            let loss = best.0 - best_on.0;
            if swap.is_none_or(|s| loss < s.0) {
                swap = Some((loss, z, best_on.1));
            }
        }
        if mask.allows(z, 0) {
            off_sum += adv(out, z, 0);
        } else {
            off_allowed = false;
        }
    }
    let on = if any_on {
        Some((sum + out[SHARED], levels))
    } else {
        swap.map(|(loss, z, l)| {
            let mut lv = levels;
            lv[z] = l;
            (sum - loss + out[SHARED], lv)
        })
    };
    let off = off_allowed.then_some(off_sum);
    let (v, lv) = match (on, off) {
        (Some((von, lv)), Some(voff)) if von > voff => (von, lv),
        (Some((von, lv)), None) => (von, lv),
        (_, Some(voff)) => (voff, [0u8; N_ZONES]),
        // A mask allows at least one level per zone, so one of the two exists.
        (None, None) => (f32::NEG_INFINITY, [0u8; N_ZONES]),
    };
    let a = JointAction::from_levels(lv).unwrap_or(JointAction::OFF);
    (base + v, a)
}

/// DQfD's large-margin loss (Hester et al. 2018) on one sample's factored outputs:
/// `max_{a ∈ mask} [Q(s, a) + margin · #{i : a_i ≠ e_i}] − Q(s, e)` for the teacher's
/// action `e`, with the maximising action. The margin is separable over the FCUs, so the
/// max is [`factored_max`] of outputs whose non-teacher levels are raised by `margin`:
/// exact in O(28). The loss is 0 when `e` beats every other allowed action by the margin
/// per differing FCU; a teacher action outside the mask gives 0 (no signal).
pub fn factored_margin(
    out: &[f32],
    mask: Mask,
    teacher: JointAction,
    margin: f32,
) -> (f32, JointAction) {
    if !mask.contains(teacher) {
        return (0.0, teacher);
    }
    let mut raised = [0f32; FACTORED_OUT];
    raised.copy_from_slice(&out[..FACTORED_OUT]);
    for z in 0..N_ZONES {
        for l in 0..N_LEVELS {
            if l != teacher.level(z) as usize {
                raised[1 + z * N_LEVELS + l] += margin;
            }
        }
    }
    let (best, a) = factored_max(&raised, mask);
    ((best - factored_q(out, teacher)).max(0.0), a)
}

/// Every joint action's Q from one sample's factored outputs (diagnostics and tests).
pub fn factored_expand(out: &[f32]) -> Vec<f32> {
    (0..N_ACTIONS as u32)
        .map(|i| factored_q(out, JointAction::from_index(i).unwrap_or(JointAction::OFF)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use hvacrl_schema::Rng;

    fn outputs(rng: &mut Rng, shared: f32) -> Vec<f32> {
        let mut o: Vec<f32> = (0..FACTORED_OUT).map(|_| rng.normal() as f32).collect();
        o[SHARED] = shared;
        o
    }

    /// Outputs with a normal shared term, and a uniform joint action.
    fn random_outputs_and_action(rng: &mut Rng) -> (Vec<f32>, JointAction) {
        let shared = rng.normal() as f32;
        let out = outputs(rng, shared);
        let a = JointAction::from_index(rng.below(N_ACTIONS as u64) as u32).expect("valid");
        (out, a)
    }

    fn random_mask(rng: &mut Rng) -> Mask {
        let sets: [u8; N_ZONES] = std::array::from_fn(|_| loop {
            let s = (rng.below(16)) as u8;
            if s != 0 {
                break s;
            }
        });
        Mask::from_zone_sets(sets).expect("non-empty sets")
    }

    /// The O(28) masked max equals the brute-force max over all 16,384 joint actions with
    /// the disallowed ones excluded, and its action attains it, for random outputs, random
    /// masks and shared terms of both signs (large ones make "all off" or "some fan on"
    /// win on their own).
    #[test]
    fn factored_max_equals_brute_force_over_all_joint_actions() {
        let mut rng = Rng::seed_from_u64(1);
        for case in 0..400 {
            let shared = match case % 4 {
                0 => 0.0,
                1 => 5.0,
                2 => -5.0,
                _ => rng.normal() as f32,
            };
            let out = outputs(&mut rng, shared);
            let mask = match case % 7 {
                0 => Mask::FULL,
                1 => Mask::singleton(JointAction::OFF),
                // Off or low everywhere: the "every best level is off" branch.
                2 => Mask::from_zone_sets([0b0011; N_ZONES]).expect("valid"),
                _ => random_mask(&mut rng),
            };
            let q = factored_expand(&out);
            let brute = (0..N_ACTIONS as u32)
                .map(|i| JointAction::from_index(i).expect("in range"))
                .filter(|&a| mask.contains(a))
                .map(|a| q[a.index() as usize])
                .fold(f32::NEG_INFINITY, f32::max);
            let (v, a) = factored_max(&out, mask);
            assert!(mask.contains(a), "case {case}: {a:?} outside the mask");
            assert!(
                (v - brute).abs() < 1e-4,
                "case {case}: {v} vs brute {brute}"
            );
            assert!(
                (q[a.index() as usize] - brute).abs() < 1e-4,
                "case {case}: the action's Q {} is not the max {brute}",
                q[a.index() as usize]
            );
        }
    }

    /// `grad` is `f`'s gradient at `out` to central finite differences (step 1e-2).
    fn assert_gradient(f: impl Fn(&[f32]) -> f32, out: &[f32], grad: &[f32]) {
        for k in 0..out.len() {
            let mut p = out.to_vec();
            p[k] += 1e-2;
            let mut m = out.to_vec();
            m[k] -= 1e-2;
            let fd = (f(&p) - f(&m)) / 2e-2;
            assert!(
                (fd - grad[k]).abs() < 1e-3,
                "output {k}: {fd} vs {}",
                grad[k]
            );
        }
    }

    /// The analytic gradient matches finite differences of `factored_q`.
    #[test]
    fn factored_gradient_matches_finite_differences() {
        let mut rng = Rng::seed_from_u64(2);
        for _ in 0..20 {
            let (out, a) = random_outputs_and_action(&mut rng);
            let mut d = vec![0f32; FACTORED_OUT];
            factored_grad(a, 1.0, &mut d);
            assert_gradient(|o| factored_q(o, a), &out, &d);
        }
        let mut d = vec![0f32; FACTORED_OUT];
        factored_grad(JointAction::OFF, 2.0, &mut d);
        assert_eq!(d[SHARED], 0.0);
    }

    /// The parts sum to Q, and their gradient is the part-wise one.
    #[test]
    fn parts_sum_to_q_and_their_gradients_match_finite_differences() {
        let mut rng = Rng::seed_from_u64(3);
        for _ in 0..20 {
            let (out, a) = random_outputs_and_action(&mut rng);
            let parts = factored_parts(&out, a);
            assert!((parts.iter().sum::<f32>() - factored_q(&out, a)).abs() < 1e-5);
            let scales: [f32; N_PARTS] = std::array::from_fn(|_| rng.normal() as f32);
            let mut d = vec![0f32; FACTORED_OUT];
            factored_parts_grad(a, &scales, &mut d);
            let f = |o: &[f32]| -> f32 {
                factored_parts(o, a)
                    .iter()
                    .zip(&scales)
                    .map(|(p, s)| p * s)
                    .sum()
            };
            assert_gradient(f, &out, &d);
        }
    }

    /// The margin loss equals its brute-force definition over all 16,384 joint actions,
    /// is 0 once the teacher's action leads by the margin, and its gradient (that of
    /// `Q(a*) − Q(e)`) matches finite differences.
    #[test]
    fn margin_loss_equals_brute_force_over_all_joint_actions() {
        let mut rng = Rng::seed_from_u64(4);
        for case in 0..200 {
            let shared = rng.normal() as f32 * if case % 2 == 0 { 0.3 } else { 3.0 };
            let out = outputs(&mut rng, shared);
            let mask = if case % 3 == 0 {
                Mask::FULL
            } else {
                random_mask(&mut rng)
            };
            let allowed: Vec<JointAction> = mask.iter().collect();
            let e = allowed[rng.below(allowed.len() as u64) as usize];
            let margin = 0.1 + rng.uniform() as f32;
            let (loss, a) = factored_margin(&out, mask, e, margin);
            let q_e = factored_q(&out, e);
            let brute = allowed
                .iter()
                .map(|&b| {
                    let differ = (0..N_ZONES).filter(|&z| b.level(z) != e.level(z)).count();
                    factored_q(&out, b) + margin * differ as f32
                })
                .fold(f32::NEG_INFINITY, f32::max)
                - q_e;
            assert!(
                (loss - brute).abs() < 1e-4,
                "case {case}: {loss} vs {brute}"
            );
            assert!(
                mask.contains(a),
                "case {case}: the maximiser is outside the mask"
            );
            let differ = (0..N_ZONES).filter(|&z| a.level(z) != e.level(z)).count();
            let attained = factored_q(&out, a) + margin * differ as f32 - q_e;
            assert!((attained - loss).abs() < 1e-4, "case {case}");
            // The gradient of Q(a*) − Q(e) away from ties.
            let mut d = vec![0f32; FACTORED_OUT];
            let mut de = vec![0f32; FACTORED_OUT];
            factored_grad(a, 1.0, &mut d);
            factored_grad(e, -1.0, &mut de);
            for (x, y) in d.iter_mut().zip(&de) {
                *x += y;
            }
            // Central differences wherever the maximiser stays the same at both ends (the
            // loss is piecewise linear: a step across a tie measures a kink, not a slope).
            if loss > 0.05 {
                for k in 0..FACTORED_OUT {
                    let at = |x: f32| {
                        let mut o = out.clone();
                        o[k] += x;
                        factored_margin(&o, mask, e, margin)
                    };
                    let ((lp, ap), (lm, am)) = (at(1e-2), at(-1e-2));
                    if ap == a && am == a {
                        let fd = (lp - lm) / 2e-2;
                        assert!(
                            (fd - d[k]).abs() < 1e-3,
                            "case {case}, output {k}: {fd} vs {}",
                            d[k]
                        );
                    }
                }
            }
        }
        // The teacher's action far ahead: no loss.
        let mut out = vec![0f32; FACTORED_OUT];
        let e = JointAction::from_levels([1, 2, 3, 0, 1, 2, 3]).expect("valid");
        for z in 0..N_ZONES {
            out[1 + z * N_LEVELS + e.level(z) as usize] = 1.0;
        }
        assert_eq!(factored_margin(&out, Mask::FULL, e, 0.5).0, 0.0);
        assert!(factored_margin(&out, Mask::FULL, e, 1.5).0 > 0.0);
    }

    #[test]
    fn head_widths_round_trip() {
        for h in [Head::Joint, Head::Factored] {
            assert_eq!(head_of_width(head_width(h)), Some(h));
        }
        assert_eq!(head_of_width(7), None);
    }
}
