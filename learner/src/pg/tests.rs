//! Tests of PPO / A2C: the masked categorical distribution and its gradients against hand
//! computations and finite differences, GAE, RMSprop, bandits, and short runs on the real
//! environment.

use hvacrl_config::Config;
use hvacrl_schema::math::exp_nonpos;
use hvacrl_schema::{JointAction, Mask, Rng, N_ACTIONS};
use hvacrl_sim::env::Env;

use super::*;
use crate::dqn::Normalizer;
use crate::nn::Mlp;
use crate::session::{checkpoint_path, TrainSpec};
use hvacrl_sim::control::Controller;

const LOGITS: [f32; 6] = [1.0, 2.0, 0.5, -1.0, 3.0, 0.0];

fn small_mask() -> Mask {
    Mask::from_zone_sets([0b0011, 0b0110, 0b1000, 0b0001, 0b1000, 0b0011, 0b0001]).expect("valid")
}

/// (a) Hand-computed softmax, log-probabilities and entropy, masked and not; zeros
/// outside the mask; samples inside it.
#[test]
fn masked_softmax_matches_hand_computation() {
    let mut probs = [0f32; 6];
    // Support {0, 1, 4}: e^1 + e^2 + e^3 = 30.19287485.
    let only = [0u32, 1, 4];
    let sup = Support::Only(&only);
    let sm = masked_softmax(&LOGITS, sup, &mut probs);
    assert!((sm.log_z - 3.407_605_964_444_38).abs() < 1e-6, "{sm:?}");
    assert!(
        (sm.entropy - 0.832_395_581_839_938_9).abs() < 1e-6,
        "{sm:?}"
    );
    let expect = [0.090_030_573, 0.244_728_471, 0.0, 0.0, 0.665_240_956, 0.0];
    for (p, e) in probs.iter().zip(expect) {
        assert!((*p as f64 - e).abs() < 1e-6, "{probs:?}");
    }
    for j in [2, 3, 5] {
        assert_eq!(probs[j], 0.0);
        assert_eq!(log_prob(&LOGITS, sup, &sm, j), f64::NEG_INFINITY);
    }
    assert!((log_prob(&LOGITS, sup, &sm, 1) - (2.0 - 3.407_605_964)).abs() < 1e-6);
    assert_eq!(argmax(&LOGITS, Support::Only(&[0, 1, 2])), 1);
    assert_eq!(argmax(&LOGITS, sup), 4);

    let sm = masked_softmax(&LOGITS, Support::All, &mut probs);
    assert!((sm.log_z - 3.502_835_243_708_68).abs() < 1e-6);
    assert!((sm.entropy - 1.147_799_981_468_766).abs() < 1e-6);
    assert!((probs[3] as f64 - 0.011_077_544_434).abs() < 1e-7);

    // Inverse-CDF samples: inside the support, at the right frequencies.
    masked_softmax(&LOGITS, sup, &mut probs);
    let mut rng = Rng::seed_from_u64(1);
    let mut counts = [0u32; 6];
    for _ in 0..20_000 {
        counts[sample(&probs, sup, rng.uniform())] += 1;
    }
    assert_eq!(counts[2] + counts[3] + counts[5], 0, "{counts:?}");
    assert!(
        (counts[4] as f64 / 20_000.0 - 0.6652).abs() < 0.015,
        "{counts:?}"
    );
    assert_eq!(sample(&probs, sup, 0.999_999_999_9), 4);
    assert_eq!(sample(&probs, sup, 0.0), 0);

    // Full support (block-wise inverse CDF): frequencies, and far-apart mass.
    masked_softmax(&LOGITS, Support::All, &mut probs);
    let mut counts = [0u32; 6];
    for _ in 0..20_000 {
        counts[sample(&probs, Support::All, rng.uniform())] += 1;
    }
    for (c, p) in counts.iter().zip(probs) {
        assert!(
            (*c as f64 / 20_000.0 - p as f64).abs() < 0.015,
            "{counts:?}"
        );
    }
    let mut wide = vec![0f32; N_ACTIONS];
    wide[5] = 0.25;
    wide[700] = 0.25;
    wide[N_ACTIONS - 1] = 0.5;
    let mut hits = [0u32; 3];
    for _ in 0..4000 {
        match sample(&wide, Support::All, rng.uniform()) {
            5 => hits[0] += 1,
            700 => hits[1] += 1,
            a => {
                assert_eq!(a, N_ACTIONS - 1);
                hits[2] += 1
            }
        }
    }
    assert!(hits[0] > 850 && hits[1] > 850 && hits[2] > 1800, "{hits:?}");
    assert_eq!(sample(&wide, Support::All, 0.0), 5);
    assert_eq!(sample(&wide, Support::All, 0.999_999_999), N_ACTIONS - 1);

    // The 16,384-way head with a joint mask.
    let m = small_mask();
    let mut buf = Vec::new();
    assert!(matches!(Support::of_mask(m, &mut buf), Support::Only(_)));
    assert_eq!(buf.len(), m.product_size() as usize);
    let sup = Support::Only(&buf);
    let mut rng = Rng::seed_from_u64(2);
    let logits: Vec<f32> = (0..N_ACTIONS).map(|_| rng.normal() as f32).collect();
    let mut probs = vec![0f32; N_ACTIONS];
    masked_softmax(&logits, sup, &mut probs);
    let mut mass = 0f64;
    for (a, &p) in probs.iter().enumerate() {
        let act = JointAction::from_index(a as u32).expect("in range");
        if m.contains(act) {
            assert!(p > 0.0);
            mass += p as f64;
        } else {
            assert_eq!(p, 0.0);
        }
    }
    assert!((mass - 1.0).abs() < 1e-5);
    for _ in 0..500 {
        let a = sample(&probs, sup, rng.uniform());
        assert!(m.contains(JointAction::from_index(a as u32).expect("in range")));
    }
    let g = argmax(&logits, sup);
    assert!(m.contains(JointAction::from_index(g as u32).expect("in range")));
}

#[test]
fn fast_exp_is_accurate() {
    let mut worst = 0f64;
    for k in 0..=200_000 {
        let x = -87.0 * k as f32 / 200_000.0;
        let exact = (x as f64).exp();
        worst = worst.max((exp_nonpos(x) as f64 - exact).abs() / exact);
    }
    assert!(worst < 2e-7, "worst relative error {worst}");
    assert_eq!(exp_nonpos(0.0), 1.0);
    assert_eq!(exp_nonpos(-88.0), 0.0);
    assert_eq!(exp_nonpos(f32::NEG_INFINITY), 0.0);
    // Degenerate logits give the uniform distribution, not NaNs.
    let mut probs = [0f32; 3];
    let sm = masked_softmax(&[0.0, f32::NAN, 1.0], Support::All, &mut probs);
    assert_eq!(probs, [1.0 / 3.0; 3]);
    assert!((sm.entropy - 3f64.ln()).abs() < 1e-12);
}

/// The per-sample loss `weight · (L_pg − ent_coef · H)` computed directly in f64.
fn sample_loss(logits: &[f64], only: &[usize], s: &PolicySample, c: &PolicyCoefs) -> f64 {
    let max = only
        .iter()
        .map(|&j| logits[j])
        .fold(f64::NEG_INFINITY, f64::max);
    let z: f64 = only.iter().map(|&j| (logits[j] - max).exp()).sum();
    let log_z = max + z.ln();
    let h: f64 = only
        .iter()
        .map(|&j| {
            let lp = logits[j] - log_z;
            -lp.exp() * lp
        })
        .sum();
    let lp = logits[s.action] - log_z;
    let r = (lp - s.old_log_prob).exp();
    let pg = match c.clip {
        Some(e) => -(r * s.advantage).min(r.clamp(1.0 - e, 1.0 + e) * s.advantage),
        None => -s.advantage * lp,
    };
    c.weight * (pg - c.ent_coef * h)
}

/// (b) The analytic gradient w.r.t. the logits of the clipped surrogate (both
/// regions, both advantage signs), the plain policy gradient and the entropy bonus,
/// against central differences, masked and not.
#[test]
fn logit_gradients_match_finite_differences() {
    let only_ix = [0u32, 1, 4, 5];
    let only: Vec<usize> = only_ix.iter().map(|&j| j as usize).collect();
    let all: Vec<usize> = (0..6).collect();
    let mut d = [0f32; 6];
    // log π(1) over {0, 1, 4, 5} and over everything.
    let lp_of = |sup: Support<'_>| {
        let mut p = [0f32; 6];
        let sm = masked_softmax(&LOGITS, sup, &mut p);
        log_prob(&LOGITS, sup, &sm, 1)
    };
    for (sup, ix) in [(Support::Only(&only_ix), &only), (Support::All, &all)] {
        let lp = lp_of(sup);
        // (ratio, advantage, clip): unclipped, clipped above with A > 0 (zero pg
        // gradient), clipped below with A < 0, clipped the "inactive" way (r > 1 + ε,
        // A < 0: the unclipped term is the min), and the plain gradient.
        let cases: [(f64, f64, Option<f64>); 5] = [
            (1.05, 1.3, Some(0.2)),
            (1.5, 0.8, Some(0.2)),
            (0.5, -0.7, Some(0.2)),
            (1.6, -1.1, Some(0.2)),
            (1.0, 0.9, None),
        ];
        for (r, adv, clip) in cases {
            for ent_coef in [0.0, 0.3] {
                let s = PolicySample {
                    action: 1,
                    old_log_prob: lp - r.ln(),
                    advantage: adv,
                };
                let c = PolicyCoefs {
                    clip,
                    ent_coef,
                    weight: 0.25,
                };
                let t = policy_loss_grad(&LOGITS, sup, &s, &c, &mut d);
                assert!((t.ratio - r).abs() < 1e-5);
                let base: Vec<f64> = LOGITS.iter().map(|&v| v as f64).collect();
                let direct = sample_loss(&base, ix, &s, &c);
                let ours = c.weight * (t.policy_loss - ent_coef * t.entropy);
                assert!((direct - ours).abs() < 1e-6, "{direct} vs {ours}");
                for j in 0..6 {
                    let h = 1e-5;
                    let mut up = base.clone();
                    up[j] += h;
                    let mut down = base.clone();
                    down[j] -= h;
                    let fd =
                        (sample_loss(&up, ix, &s, &c) - sample_loss(&down, ix, &s, &c)) / (2.0 * h);
                    assert!(
                        (fd - d[j] as f64).abs() < 1e-5,
                        "r {r} A {adv} clip {clip:?} ent {ent_coef} logit {j}: fd {fd} analytic {}",
                        d[j]
                    );
                    if !ix.contains(&j) {
                        assert_eq!(d[j], 0.0);
                    }
                }
            }
        }
    }
}

fn tiny_agent(params: PgParams, n_in: usize, n_actions: usize, seed: u64) -> PgAgent {
    let mut rng = Rng::seed_from_u64(seed);
    PgAgent::init(n_in, n_actions, params, &mut rng).expect("valid")
}

/// (b, assembled) The minibatch loss's gradient w.r.t. both networks' parameters
/// (advantage normalisation, mixed clip regions, entropy and value terms) against
/// central differences of the same loss.
/// Weight `k` (or bias `k`) of layer `l` of the policy (`which` 0) or the value network.
fn param_mut(agent: &mut PgAgent, which: usize, l: usize, k: usize, bias: bool) -> &mut f32 {
    let net = if which == 0 {
        &mut agent.policy
    } else {
        &mut agent.value
    };
    net.param_mut(l, k, bias)
}

#[test]
fn minibatch_gradients_match_finite_differences() {
    let mut params = PgParams::ppo();
    params.hidden = vec![8];
    params.ent_coef = 0.05;
    let mut agent = tiny_agent(params, 5, 6, 3);
    let mut rng = Rng::seed_from_u64(4);
    let mut rollout = Rollout::new(5);
    let ratios = [1.0, 1.6, 0.5, 1.05, 0.7, 1.3];
    for (k, &r) in ratios.iter().enumerate() {
        let x: Vec<f32> = (0..5).map(|_| rng.normal() as f32).collect();
        let s = agent.act(&x, Mask::FULL, &mut rng);
        rollout.push(
            &x,
            RolloutStep {
                action: s.action,
                mask: Mask::FULL,
                log_prob: s.log_prob - (r as f32).ln(),
                value: s.value,
                reward: k as f32 - 2.0,
                end: StepEnd::Continue,
            },
        );
    }
    rollout.last_value = 0.3;
    let (adv, ret) = gae(rollout.steps(), rollout.last_value, 0.99, 0.95);
    let idx = [0usize, 1, 2, 3, 4, 5];
    let st = agent.minibatch(&rollout, &idx, &adv, &ret);
    assert!(st.clip_fraction > 0.0 && st.clip_fraction < 1.0, "{st:?}");
    let (g_pi, g_vf) = (agent.g_pi.clone(), agent.g_vf.clone());
    let h = 2e-3f32;
    let mut check = |which: usize, l: usize, k: usize, bias: bool| {
        let analytic = {
            let g = if which == 0 { &g_pi } else { &g_vf };
            if bias {
                g.b[l][k]
            } else {
                g.w[l][k]
            }
        } as f64;
        let mut eval = |delta: f32| {
            *param_mut(&mut agent, which, l, k, bias) += delta;
            let loss = agent.minibatch(&rollout, &idx, &adv, &ret).loss;
            *param_mut(&mut agent, which, l, k, bias) -= delta;
            loss
        };
        let fd = (eval(h) - eval(-h)) / (2.0 * h as f64);
        assert!(
            (fd - analytic).abs() < 5e-3 * (1.0 + fd.abs()),
            "net {which} layer {l} {} {k}: fd {fd} analytic {analytic}",
            if bias { "b" } else { "w" }
        );
    };
    for l in 0..2 {
        for k in (0..[40, 48][l]).step_by(7) {
            check(0, l, k, false);
        }
        for k in 0..[8, 6][l] {
            check(0, l, k, true);
        }
        for k in (0..[40, 8][l]).step_by(3) {
            check(1, l, k, false);
        }
        check(1, l, 0, true);
    }
}

fn step(value: f32, reward: f32, end: StepEnd) -> RolloutStep {
    RolloutStep {
        action: 0,
        mask: Mask::FULL,
        log_prob: 0.0,
        value,
        reward,
        end,
    }
}

/// (c) GAE on a hand-computed 3-step example: a time-limit end bootstraps from
/// V(s_T) and does not carry the advantage across; a terminal does not bootstrap.
#[test]
fn gae_matches_hand_computation() {
    let (g, l) = (0.9, 0.8);
    let steps = [
        step(0.5, 1.0, StepEnd::Continue),
        step(1.0, 2.0, StepEnd::Truncated { next_value: 4.0 }),
        step(1.5, 3.0, StepEnd::Continue),
    ];
    // δ2 = 3 + 0.9·2 − 1.5 = 3.3;  δ1 = 2 + 0.9·4 − 1 = 4.6;  δ0 = 1 + 0.9·1 − 0.5 = 1.4
    // A2 = 3.3;  A1 = 4.6;  A0 = 1.4 + 0.9·0.8·4.6 = 4.712.
    let (adv, ret) = gae(&steps, 2.0, g, l);
    let close = |a: &[f32], b: &[f64]| a.iter().zip(b).all(|(x, y)| (*x as f64 - y).abs() < 1e-5);
    assert!(close(&adv, &[4.712, 4.6, 3.3]), "{adv:?}");
    assert!(close(&ret, &[5.212, 5.6, 4.8]), "{ret:?}");
    // A terminal instead: δ1 = 2 − 1 = 1, A0 = 1.4 + 0.72 = 2.12.
    let mut steps = steps;
    steps[1].end = StepEnd::Terminal;
    let (adv, _) = gae(&steps, 2.0, g, l);
    assert!(close(&adv, &[2.12, 1.0, 3.3]), "{adv:?}");
    // λ = 1 (A2C): discounted returns minus values.
    let (adv, ret) = gae(&steps[2..], 2.0, 0.99, 1.0);
    assert!(close(&ret, &[3.0 + 0.99 * 2.0]) && close(&adv, &[3.0 + 1.98 - 1.5]));
}

/// A one-step bandit: reward 1 for `good`, 0 otherwise; every step is terminal.
fn bandit(agent: &mut PgAgent, mask: Mask, good: u32, rounds: usize, n: usize) -> (f64, f64) {
    let mut rng = Rng::seed_from_u64(11);
    let n_in = agent.policy.n_in();
    let probe: Vec<f32> = vec![0.5; n_in];
    let p_good = |agent: &mut PgAgent| agent.distribution(&probe, mask).0[good as usize] as f64;
    let before = p_good(agent);
    let mut rollout = Rollout::new(n_in);
    for _ in 0..rounds {
        rollout.clear();
        for _ in 0..n {
            let x: Vec<f32> = (0..n_in).map(|_| 0.5 + 0.1 * rng.normal() as f32).collect();
            let s = agent.act(&x, mask, &mut rng);
            let reward = (s.action == good) as u8 as f32;
            rollout.push(
                &x,
                RolloutStep {
                    action: s.action,
                    mask,
                    log_prob: s.log_prob,
                    value: s.value,
                    reward,
                    end: StepEnd::Terminal,
                },
            );
        }
        agent.update(&rollout, &mut rng);
    }
    (before, p_good(agent))
}

/// (d) On a bandit, PPO and A2C raise the probability of the rewarded action; masked,
/// the distribution stays exactly zero outside the mask.
#[test]
fn bandit_probability_of_the_good_action_rises() {
    let mut ppo = PgParams::ppo();
    ppo.hidden = vec![16];
    ppo.n_steps = 64;
    ppo.learning_rate = 3e-3;
    let mut agent = tiny_agent(ppo.clone(), 4, 6, 5);
    let (before, after) = bandit(&mut agent, Mask::FULL, 2, 15, 64);
    assert!(
        after > 0.8 && after > before + 0.5,
        "ppo: {before} -> {after}"
    );
    assert_eq!(agent.updates, 15 * 10);

    let mut a2c = PgParams::a2c();
    a2c.hidden = vec![16];
    a2c.learning_rate = 3e-3;
    let mut agent = tiny_agent(a2c, 4, 6, 6);
    let (before, after) = bandit(&mut agent, Mask::FULL, 2, 300, 5);
    assert!(
        after > 0.8 && after > before + 0.3,
        "a2c: {before} -> {after}"
    );
    assert_eq!(agent.updates, 300);

    // Masked, on the real 16,384-way head.
    let m = small_mask();
    let good = m.iter().nth(3).expect("mask has actions").index() as u32;
    let mut agent = tiny_agent(ppo, 4, N_ACTIONS, 7);
    let (before, after) = bandit(&mut agent, m, good, 10, 64);
    assert!(
        after > 0.5 && after > before + 0.3,
        "masked ppo: {before} -> {after}"
    );
    let probe = vec![0.5f32; 4];
    let probs = agent.distribution(&probe, m).0.to_vec();
    for (a, &p) in probs.iter().enumerate() {
        if !m.contains(JointAction::from_index(a as u32).expect("in range")) {
            assert_eq!(p, 0.0);
        }
    }
}

#[test]
fn rmsprop_matches_pytorch_formula() {
    let mut mlp = Mlp::new(&[2, 1], &mut Rng::seed_from_u64(1));
    let w0 = mlp.layers[0].w.clone();
    let mut g = mlp.zero_grads();
    g.w[0] = vec![0.5, -2.0];
    g.b[0] = vec![1.0];
    let mut opt = RmsProp::new(&mlp, 0.1, 0.99, 1e-5);
    opt.step(&mut mlp, &g, 0.5);
    // s = 0.01 g², step = lr g / (√s + ε) ≈ lr · sign(g) · 10.
    for (k, &gv) in [0.5f32, -2.0].iter().enumerate() {
        let gs = gv * 0.5;
        let s = 0.01 * gs * gs;
        let expect = w0[k] - 0.1 * gs / (s.sqrt() + 1e-5);
        assert!((mlp.layers[0].w[k] - expect).abs() < 1e-5);
    }
}

#[test]
fn params_defaults_and_names() {
    let p = PgParams::ppo();
    p.validate().expect("valid");
    PgParams::a2c().validate().expect("valid");
    assert_eq!(p.algo_name(true), "masked-ppo");
    assert_eq!(PgParams::a2c().algo_name(false), "a2c");
    let mut bad = PgParams::ppo();
    bad.clip_range = Some(1.5);
    assert!(bad.validate().is_err());
}

/// A plain run: no name given, no checkpoints before the end, no resume, no monitor.
fn plain_spec(seed: u64, total_timesteps: u64, dir: &std::path::Path) -> TrainSpec {
    TrainSpec {
        algo: String::new(),
        seed,
        total_timesteps,
        dir: dir.to_path_buf(),
        checkpoint_every: 0,
        resume: false,
        stop: None,
        monitor: Default::default(),
    }
}

/// A short run on the real env (one episode, two rollouts): curves, checkpoint,
/// greedy evaluation inside the mask, and the refusals.
#[test]
fn train_pg_smoke() {
    use hvacrl_mask::source::FixedSource;
    let cfg = Config::defaults();
    let lib = crate::testing::embedded_library(&cfg);
    let dir = std::env::temp_dir().join(format!("hvacrl-pg-{}", std::process::id()));
    let m = small_mask();
    let source = FixedSource(m);
    let mut params = PgParams::ppo();
    params.hidden = vec![8];
    params.n_steps = 64;
    params.n_epochs = 2;
    let mut spec = plain_spec(3, 121, &dir);
    let mut calls = 0;
    let out = train_pg(
        &cfg,
        &lib,
        &source,
        Normalizer::identity(),
        &params,
        &spec,
        &mut |_| calls += 1,
    )
    .expect("train");
    assert_eq!(out.env_steps, 128, "two whole rollouts");
    assert_eq!(out.updates, 2 * 2);
    assert_eq!(out.curves.len(), 1);
    assert_eq!(out.curves[0].env_step, 120);
    assert_eq!(out.curves[0].algo, "masked-ppo");
    assert!(out.curves[0].episode_reward.is_finite());
    assert!(out.policy.masked && calls > 0);

    let path = checkpoint_path(&dir);
    let (net, meta) = load_pg_policy(&path).expect("load");
    assert_eq!(net, out.policy);
    assert_eq!(
        (meta.algo.as_str(), meta.env_steps, meta.updates),
        ("masked-ppo", 128, 4)
    );
    assert_eq!(load_pg_value(&path).expect("value"), out.value);
    let mut ctl = PgPolicy::from_checkpoint(&path).expect("controller");
    assert_eq!(ctl.name(), "masked-ppo");
    assert!(ctl.masked());
    let mut env = Env::new(&cfg, lib.clone()).expect("env");
    let obs = env.reset(lib.train()[0], 1).expect("reset");
    assert!(m.contains(ctl.act(&env, &obs, m)));

    let refusal = |spec: &TrainSpec| {
        train_pg(
            &cfg,
            &lib,
            &source,
            Normalizer::identity(),
            &params,
            spec,
            &mut |_| {},
        )
        .expect_err("refused")
    };
    spec.algo = "ppo".into();
    let e = refusal(&spec);
    assert!(e.to_string().contains("masked-ppo"), "{e}");
    spec.algo = String::new();
    spec.resume = true;
    let e = refusal(&spec);
    assert!(e.to_string().contains("only supported for DQN"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Several environments per rollout (the tuned configurations): a rollout is
/// `n_steps` of each, every environment runs its own episodes (each finished episode
/// is one curve point, all at 120 steps of their environment), and the names say
/// "tuned".
#[test]
fn rollouts_over_several_environments() {
    use hvacrl_mask::source::FixedSource;
    let cfg = Config::defaults();
    let lib = crate::testing::embedded_library(&cfg);
    let dir = std::env::temp_dir().join(format!("hvacrl-pg-envs-{}", std::process::id()));
    let mut params = PgParams::a2c_tuned();
    params.hidden = vec![8];
    assert_eq!(params.algo_name(true), "masked-a2c-tuned");
    assert_eq!(PgParams::ppo_tuned().algo_name(false), "ppo-tuned");
    params.n_envs = 3;
    params.n_steps = 40;
    params.batch_size = 120;
    let spec = plain_spec(5, 360, &dir);
    let out = train_pg(
        &cfg,
        &lib,
        &FixedSource(small_mask()),
        Normalizer::identity(),
        &params,
        &spec,
        &mut |_| {},
    )
    .expect("train");
    // 3 rollouts of 3 × 40 steps: each environment did 120 steps, one whole day.
    assert_eq!(out.env_steps, 360);
    assert_eq!(out.updates, 3);
    assert_eq!(out.curves.len(), 3, "one finished day per environment");
    assert!(out.curves.iter().all(|c| c.episode_reward.is_finite()));
    let _ = std::fs::remove_dir_all(&dir);
}
