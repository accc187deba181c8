//! Tests of the DQN: masked targets against brute force (both heads, double, decomposed),
//! the policy average, the factored head and the teacher's margin loss, greedy actions
//! inside the mask, learning the reward, the ε schedule and the normaliser.

use super::*;

fn transition(rng: &mut Rng, mask: Mask, next_mask: Mask) -> Transition {
    let mut t = Transition::zeroed();
    for v in t.obs.iter_mut().chain(t.next_obs.iter_mut()) {
        *v = rng.uniform() as f32;
    }
    t.action = mask.sample(rng).index();
    t.reward = -(rng.uniform() as f32) * 10.0;
    t.mask = mask.bits();
    t.next_mask = next_mask.bits();
    t
}

fn small_mask() -> Mask {
    Mask::from_zone_sets([0b0011, 0b0110, 0b1111, 0b0001, 0b1000, 0b0011, 0b0101]).expect("valid")
}

fn dqn(seed: u64) -> Dqn {
    let mut rng = Rng::seed_from_u64(seed);
    let net = QNetwork::new(&[32, 32], Head::Joint, Normalizer::identity(), &mut rng);
    Dqn::new(
        net,
        DqnParams {
            gamma: 0.99,
            learning_rate: 1e-3,
            max_grad_norm: 10.0,
            reward_scale: 1.0,
            double: false,
            decomposed: false,
            policy_average: 0.0,
        },
    )
}

/// Value iteration through the target network: a self-loop with reward −1 and
/// γ = 0.8 converges to Q = −1 / (1 − γ) = −5.
#[test]
fn bootstrapping_reaches_the_fixed_point() {
    let mut d = dqn(11);
    d.params.gamma = 0.8;
    let mut t = Transition::zeroed();
    for (k, v) in t.obs.iter_mut().enumerate() {
        *v = (k as f32 * 0.37).sin();
    }
    t.next_obs = t.obs;
    t.reward = -1.0;
    let m = Mask::singleton(JointAction::from_index(5).expect("valid"));
    t.action = 5;
    t.mask = m.bits();
    t.next_mask = m.bits();
    let batch = vec![t; 8];
    for _ in 0..60 {
        d.sync_target();
        for _ in 0..30 {
            d.update(&batch);
        }
    }
    let q = d.update(&batch).mean_q;
    assert!((q + 5.0).abs() < 0.3, "Q = {q}, expected -5");
}

/// The sparse (dot-product) and dense (GEMM) target maxima agree with a brute-force
/// max over the full Q-vector with −C on disallowed actions.
#[test]
fn masked_targets_equal_penalised_full_max() {
    let mut d = dqn(1);
    let mut rng = Rng::seed_from_u64(2);
    // With a full mask in the batch (whole-head GEMM) and without (union of rows).
    let with_full = [
        small_mask(),
        Mask::FULL,
        small_mask(),
        Mask::singleton(JointAction::ALL_HIGH),
    ];
    let union_only = [
        small_mask(),
        Mask::singleton(JointAction::ALL_HIGH),
        Mask::from_zone_sets([0b1111, 0b1111, 0b0001, 0b1111, 0b0011, 0b0001, 0b0110])
            .expect("valid"),
    ];
    for masks in [&with_full[..], &union_only[..]] {
        let batch: Vec<Transition> = masks
            .iter()
            .map(|&m| transition(&mut rng, Mask::FULL, m))
            .collect();
        check_targets(&mut d, &batch);
    }
}

fn check_targets(d: &mut Dqn, batch: &[Transition]) {
    d.compute_targets(batch);
    let mut ws = Workspace::default();
    for (t, &y) in batch.iter().zip(&d.targets) {
        let q = d.target.q_values(&t.next_obs, &mut ws);
        let mut add = vec![0f32; N_ACTIONS];
        let m = Mask::new(t.next_mask).expect("valid");
        for (a, v) in add.iter_mut().enumerate() {
            let act = JointAction::from_index(a as u32).expect("in range");
            *v = if m.contains(act) { 0.0 } else { -1e9 };
        }
        let best = q
            .iter()
            .zip(&add)
            .map(|(q, a)| q + a)
            .fold(f32::NEG_INFINITY, f32::max);
        let expect = t.reward + 0.99 * best;
        assert!((y - expect).abs() < 1e-3, "{y} vs {expect}");
    }
}

fn dqn_with(seed: u64, head: Head, double: bool) -> Dqn {
    let mut d = dqn(seed);
    let mut rng = Rng::seed_from_u64(seed + 100);
    d.online = QNetwork::new(&[32, 32], head, Normalizer::identity(), &mut rng);
    d.target = QNetwork::new(&[32, 32], head, Normalizer::identity(), &mut rng);
    d.opt = Adam::new(&d.online.mlp, 1e-3);
    d.grads = d.online.mlp.zero_grads();
    d.params.double = double;
    d
}

/// A batch whose next masks cover the cases: full, a single action, Cartesian sets,
/// off-or-low only; with done, truncated and multi-step transitions.
fn mixed_batch(rng: &mut Rng) -> Vec<Transition> {
    let masks = [
        small_mask(),
        Mask::FULL,
        Mask::singleton(JointAction::ALL_HIGH),
        Mask::from_zone_sets([0b0011; 7]).expect("valid"),
        Mask::from_zone_sets([0b1111, 0b1111, 0b0001, 0b1111, 0b0011, 0b0001, 0b0110])
            .expect("valid"),
    ];
    (0..10)
        .map(|k| {
            let mut t = transition(rng, Mask::FULL, masks[k % masks.len()]);
            t.horizon = 1 + (k % 3) as u32;
            t.done = (k % 4 == 3) as u8;
            t.truncated = (k % 5 == 4) as u8;
            t
        })
        .collect()
}

/// Brute-force target of one transition: over all 16,384 actions, −C outside the
/// mask; Double DQN picks with the online network and values with the target.
fn brute_target(d: &Dqn, t: &Transition) -> f32 {
    let mut ws = Workspace::default();
    let m = Mask::new(t.next_mask).expect("valid");
    let penalised = |q: &[f32]| -> Vec<f32> {
        (0..N_ACTIONS)
            .map(|a| {
                let act = JointAction::from_index(a as u32).expect("in range");
                q[a] + if m.contains(act) { 0.0 } else { -1e9 }
            })
            .collect()
    };
    let qt = d.target.q_values(&t.next_obs, &mut ws);
    let next = if d.params.double {
        let qo = penalised(&d.online.q_values(&t.next_obs, &mut ws));
        let a = (0..N_ACTIONS)
            .max_by(|&x, &y| qo[x].total_cmp(&qo[y]))
            .expect("non-empty");
        qt[a]
    } else {
        penalised(&qt).into_iter().fold(f32::NEG_INFINITY, f32::max)
    };
    let cont = if t.done != 0 { 0.0 } else { 1.0 };
    t.reward + 0.99f32.powi(t.horizon as i32) * cont * next
}

/// Every combination of head and Double DQN computes the brute-force target,
/// including episode ends (no bootstrap after `done`, a bootstrap after `truncated`)
/// and the γ^h of n-step transitions.
#[test]
fn targets_of_both_heads_with_and_without_double_equal_brute_force() {
    let mut rng = Rng::seed_from_u64(21);
    for head in [Head::Joint, Head::Factored] {
        for double in [false, true] {
            let mut d = dqn_with(22, head, double);
            let batch = mixed_batch(&mut rng);
            d.compute_targets(&batch);
            for (k, (t, &y)) in batch.iter().zip(&d.targets).enumerate() {
                let want = brute_target(&d, t);
                assert!(
                    (y - want).abs() < 1e-3 * want.abs().max(1.0),
                    "{head:?} double={double} sample {k}: {y} vs brute force {want}"
                );
            }
        }
    }
}

/// Decomposed targets: the parts sum to the brute-force target of the whole reward
/// (the next action is the joint argmax inside the mask, of the target network or,
/// with Double DQN, of the online one), and each zone's part bootstraps from that
/// zone's utility alone.
#[test]
fn decomposed_targets_sum_to_the_brute_force_target() {
    let mut rng = Rng::seed_from_u64(25);
    for double in [false, true] {
        let mut d = dqn_with(26, Head::Factored, double);
        d.params.decomposed = true;
        let mut batch = mixed_batch(&mut rng);
        for t in &mut batch {
            // Zone parts summing to less than the reward: a shared rest remains.
            t.zone_rewards = std::array::from_fn(|z| t.reward * 0.1 * (z as f32 + 1.0) / 7.0);
        }
        d.compute_targets(&batch);
        let mut ws = Workspace::default();
        for (k, t) in batch.iter().enumerate() {
            let want = brute_target(&d, t);
            let y = d.part_targets[k];
            let sum: f32 = y.iter().sum();
            assert!(
                (sum - want).abs() < 1e-3 * want.abs().max(1.0),
                "double={double} sample {k}: parts sum {sum} vs {want}"
            );
            let a = d.next_actions[k];
            d.target.load(&mut ws, std::iter::once(&t.next_obs));
            d.target.mlp.forward(&mut ws);
            let u = factored_parts(ws.output(), a);
            let cont = if t.done != 0 { 0.0 } else { 1.0 };
            let disc = 0.99f32.powi(t.horizon as i32) * cont;
            for z in 0..7 {
                let w = t.zone_rewards[z] + disc * u[1 + z];
                assert!((y[1 + z] - w).abs() < 1e-4, "zone {z}: {} vs {w}", y[1 + z]);
            }
        }
        // And it learns: the loss falls on a fixed batch.
        d.params.gamma = 0.0;
        let first = d.update(&batch).loss;
        let mut last = first;
        for _ in 0..300 {
            last = d.update(&batch).loss;
        }
        assert!(last < first * 0.1, "loss {first} -> {last}");
    }
}

/// The averaged policy follows the online weights at its rate: rate 1 is the online
/// network itself, and without a rate the policy is the online network.
#[test]
fn policy_average_tracks_the_online_weights() {
    let mut rng = Rng::seed_from_u64(27);
    let batch: Vec<Transition> = (0..8)
        .map(|_| transition(&mut rng, small_mask(), small_mask()))
        .collect();
    let mut d = dqn_with(28, Head::Factored, false);
    d.update(&batch);
    assert!(d.average.is_none());
    assert_eq!(d.policy(), d.online);
    d.params.policy_average = 1.0;
    d.update(&batch);
    assert_eq!(d.policy(), d.online);
    d.params.policy_average = 0.5;
    let before = d.policy();
    d.update(&batch);
    let (avg, on) = (&d.policy().mlp.layers[0].w, &d.online.mlp.layers[0].w);
    for ((a, o), b) in avg.iter().zip(on).zip(&before.mlp.layers[0].w) {
        assert!((a - (b + 0.5 * (o - b))).abs() < 1e-6);
    }
}

/// The factored head regresses a fixed reward too, and its greedy action is the best
/// allowed one of its expanded Q-values.
#[test]
fn factored_head_learns_and_acts_inside_the_mask() {
    let mut d = dqn_with(23, Head::Factored, false);
    let batch = fit_a_fixed_reward(&mut d, 24);
    let m = small_mask();
    let a = d.greedy(&[batch[0].obs], &[m])[0];
    assert!(m.contains(a));
    let mut ws = Workspace::default();
    let q = d.online.q_values(&batch[0].obs, &mut ws);
    let best = m
        .iter()
        .map(|a| q[a.index() as usize])
        .fold(f32::NEG_INFINITY, f32::max);
    assert!((q[a.index() as usize] - best).abs() < 1e-4);
    let mut one = Vec::new();
    d.online.q_at(&[batch[0].obs], &[a], &mut ws, &mut one);
    assert!((one[0] - best).abs() < 1e-4);
}

/// The margin loss teaches a teacher's decisions: after updates on a batch of TD
/// transitions plus a teacher's batch (actions a fixed function of the state, inside
/// each state's mask), the greedy action inside the mask is the teacher's on every
/// taught state, and the teacher loss has fallen to 0; without teaching it is not.
#[test]
fn the_margin_loss_teaches_the_teachers_actions() {
    let mut rng = Rng::seed_from_u64(40);
    let batch: Vec<Transition> = (0..16)
        .map(|_| transition(&mut rng, Mask::FULL, Mask::FULL))
        .collect();
    let masks = [small_mask(), Mask::FULL];
    let demos: Vec<Transition> = (0..16)
        .map(|i| {
            let m = masks[i % 2];
            let mut t = transition(&mut rng, m, m);
            // The teacher: each FCU's highest allowed level below 1 + 3·obs[zone].
            let levels: [u8; 7] = std::array::from_fn(|z| {
                let cap = (1.0 + 3.0 * t.obs[z]) as u8;
                m.zone_levels(z).filter(|&l| l <= cap).max().unwrap_or(
                    m.zone_levels(z)
                        .min()
                        .expect("a mask allows a level per FCU"),
                )
            });
            t.action = JointAction::from_levels(levels).expect("valid").index();
            t
        })
        .collect();
    let teaching = Teaching {
        weight: 1.0,
        margin: 0.5,
        rl_weight: 1.0,
    };
    let agree = |d: &mut Dqn| {
        demos
            .iter()
            .filter(|t| {
                let m = Mask::new(t.mask).expect("valid");
                d.greedy(&[t.obs], &[m])[0].index() == t.action
            })
            .count()
    };
    let mut plain = dqn_with(41, Head::Factored, true);
    let mut taught = dqn_with(41, Head::Factored, true);
    let mut last = UpdateStats::default();
    for _ in 0..400 {
        plain.update(&batch);
        last = taught.update_taught(&batch, &demos, Some(teaching));
    }
    assert_eq!(agree(&mut taught), demos.len(), "{last:?}");
    assert!(last.teacher_loss < 1e-3, "{last:?}");
    assert!(agree(&mut plain) < demos.len() / 2);
    // Other heads and a zero weight ignore the teacher: the same step as `update`.
    let mut a = dqn_with(42, Head::Factored, true);
    let mut b = dqn_with(42, Head::Factored, true);
    a.update(&batch);
    let zero = Teaching {
        weight: 0.0,
        margin: 0.5,
        rl_weight: 1.0,
    };
    b.update_taught(&batch, &demos, Some(zero));
    assert_eq!(a.online, b.online);
    // The demonstrations only (`teacher_rl_weight = 0`): the TD batch moves nothing, so
    // two learners with different TD batches take the same step.
    let only = Teaching {
        rl_weight: 0.0,
        ..teaching
    };
    let other: Vec<Transition> = batch
        .iter()
        .map(|t| Transition {
            reward: t.reward + 5.0,
            ..*t
        })
        .collect();
    let mut c = dqn_with(43, Head::Factored, true);
    let mut d = dqn_with(43, Head::Factored, true);
    c.update_taught(&batch, &demos, Some(only));
    d.update_taught(&other, &demos, Some(only));
    assert_eq!(c.online, d.online);
    assert!(c.online.mlp.layers[0].w.iter().all(|w| w.is_finite()));
}

#[test]
fn greedy_stays_inside_the_mask() {
    let mut d = dqn(3);
    let mut rng = Rng::seed_from_u64(4);
    for _ in 0..20 {
        let t = transition(&mut rng, Mask::FULL, Mask::FULL);
        let m = small_mask();
        let a = d.greedy(&[t.obs], &[m])[0];
        assert!(m.contains(a));
        // It is the best allowed action.
        let mut ws = Workspace::default();
        let q = d.online.q_values(&t.obs, &mut ws);
        let best = m
            .iter()
            .map(|a| q[a.index() as usize])
            .fold(f32::NEG_INFINITY, f32::max);
        assert!((q[a.index() as usize] - best).abs() < 1e-5);
        let e = d.act(&t.obs, m, 1.0, &mut rng);
        assert!(m.contains(e));
    }
}

/// With γ = 0 the network regresses the reward of a fixed (state, action): Q(s, a)
/// approaches it.
#[test]
fn updates_regress_the_reward() {
    let mut d = dqn(5);
    fit_a_fixed_reward(&mut d, 6);
    assert_eq!(d.updates, 301);
}

/// With γ = 0, 301 updates on 16 transitions of reward 3 bring the loss below 0.01;
/// returns the batch.
fn fit_a_fixed_reward(d: &mut Dqn, seed: u64) -> Vec<Transition> {
    d.params.gamma = 0.0;
    let mut rng = Rng::seed_from_u64(seed);
    let batch: Vec<Transition> = (0..16)
        .map(|_| {
            let mut t = transition(&mut rng, small_mask(), Mask::FULL);
            t.reward = 3.0;
            t
        })
        .collect();
    let first = d.update(&batch).loss;
    let mut last = first;
    for _ in 0..300 {
        last = d.update(&batch).loss;
    }
    assert!(last < 0.01 && last < first, "loss {first} -> {last}");
    batch
}

#[test]
fn epsilon_schedule() {
    assert_eq!(epsilon(0, 1000, 0.16, 0.04), 1.0);
    assert!((epsilon(80, 1000, 0.16, 0.04) - 0.52).abs() < 1e-12);
    assert!((epsilon(160, 1000, 0.16, 0.04) - 0.04).abs() < 1e-12);
    assert!((epsilon(999, 1000, 0.16, 0.04) - 0.04).abs() < 1e-12);
}

#[test]
fn normalizer_standardises() {
    let mut rng = Rng::seed_from_u64(8);
    let ws: Vec<ObsWindow> = (0..500)
        .map(|_| std::array::from_fn(|k| 20.0 + k as f32 + 3.0 * rng.normal() as f32))
        .collect();
    let n = Normalizer::fit(&ws);
    let mut out = [0f32; OBS_DIM];
    let mut mean = 0.0;
    for w in &ws {
        n.apply(w, &mut out);
        mean += out[7] as f64 / 500.0;
    }
    assert!(mean.abs() < 1e-4);
    let mut bad = ws[0];
    bad[3] = f32::NAN;
    n.apply(&bad, &mut out);
    assert_eq!(out[3], 0.0);
}

/// A blinded normaliser hides its features from the network: windows that differ only
/// there read as one (`[dqn] state_estimate = false` and the mass estimate), and the
/// other features are standardised as before.
#[test]
fn a_blinded_normalizer_hides_its_features() {
    let mut rng = Rng::seed_from_u64(9);
    let ws: Vec<ObsWindow> = (0..200)
        .map(|_| std::array::from_fn(|k| k as f32 + rng.normal() as f32))
        .collect();
    let full = Normalizer::fit(&ws);
    let mut blind = full.clone();
    let block = hvacrl_schema::layout::MASS_ESTIMATE.range();
    blind.blind(block.clone());
    let mut other = ws[0];
    for v in &mut other[block.clone()] {
        *v += 5.0;
    }
    let (mut a, mut b, mut c) = ([0f32; OBS_DIM], [0f32; OBS_DIM], [0f32; OBS_DIM]);
    blind.apply(&ws[0], &mut a);
    blind.apply(&other, &mut b);
    full.apply(&ws[0], &mut c);
    assert_eq!(a, b);
    assert!(a[block.clone()].iter().all(|&v| v == 0.0));
    assert_eq!(a[..block.start], c[..block.start]);
    let net = QNetwork::new(&[16], Head::Factored, blind, &mut rng);
    let mut work = Workspace::default();
    assert_eq!(
        net.q_values(&ws[0], &mut work),
        net.q_values(&other, &mut work)
    );
}
