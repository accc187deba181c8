//! Masked DQN (the paper's Algorithm 1) and plain DQN, which is the same learner fed full
//! masks, with the options of `[dqn]` that make it learn on this task.
//!
//! - Q-network: an MLP over the normalised 142-feature window to a [`Head`]: the 16,384
//!   joint actions (`head = "joint"`, the paper's) or one branch per FCU (`"factored"`,
//!   see [`crate::qhead`]).
//! - Action selection: ε-greedy; exploration draws uniformly from the allowed set and the
//!   greedy action is the argmax over allowed actions only (Q-value masking with −C is
//!   the same as taking the max inside the mask, which is how it is computed).
//! - Bellman target: `r + γ^h (1 − done) max_{a' ∈ M(s')} Q_target(s', a')` with the next
//!   state's mask carried in the transition and `h` its [`Transition::horizon`] (n-step
//!   returns, `[dqn] n_step`, summed by [`crate::nstep`]). With `double = true` the max is
//!   Double DQN's: `Q_target(s', argmax_{a' ∈ M(s')} Q_online(s', a'))`. Time-limit ends
//!   (`truncated`) bootstrap, as Stable-Baselines3 does with `handle_timeout_termination`.
//! - Loss: Huber (smooth L1) on Q(s, a) − target, Adam, global gradient-norm clip 10
//!   (SB3's DQN defaults); rewards are multiplied by `reward_scale` in the target; the
//!   target network is copied every `target_update_interval` environment steps.
//!
//! Speed (DESIGN.md, "Where the time goes"): with the joint head the online Q(s, a) uses
//! only the taken action's head row; the target max is taken inside the masks: the head
//! rows of the union of the batch's allowed next actions are gathered once and multiplied
//! in one GEMM (the full 0.5 GFLOP head is used only when that union covers half the
//! actions or more). The factored head's 30 outputs make both a small dense pass.

use hvacrl_schema::layout::{ObsWindow, OBS_DIM};
use hvacrl_schema::{JointAction, Mask, Rng, Transition, N_ACTIONS};

use crate::nn::{clip_scale, Adam, Grads, Mlp, Workspace};
use crate::qhead::{
    factored_expand, factored_grad, factored_margin, factored_max, factored_parts,
    factored_parts_grad, factored_q, head_of_width, head_width, Head, FACTORED_OUT, N_PARTS,
};

/// Greedy actions inside masks of at most this many actions come from dot products with
/// the allowed head rows; larger masks use the whole head.
const SPARSE_MAX: u32 = 2048;

/// Per-feature affine normalisation of the observation window, fixed before training
/// (from the record's states) and saved with the network.
#[derive(Clone, Debug, PartialEq)]
pub struct Normalizer {
    pub mean: Vec<f32>,
    pub inv_std: Vec<f32>,
}

impl Normalizer {
    /// The identity.
    pub fn identity() -> Normalizer {
        Normalizer {
            mean: vec![0.0; OBS_DIM],
            inv_std: vec![1.0; OBS_DIM],
        }
    }

    /// Mean and standard deviation of each feature over `windows` (a constant feature
    /// gets unit scale).
    pub fn fit(windows: &[ObsWindow]) -> Normalizer {
        let n = windows.len().max(1) as f64;
        let mut mean = vec![0f64; OBS_DIM];
        let mut m2 = vec![0f64; OBS_DIM];
        for w in windows {
            for (k, &v) in w.iter().enumerate() {
                mean[k] += v as f64 / n;
            }
        }
        for w in windows {
            for (k, &v) in w.iter().enumerate() {
                m2[k] += (v as f64 - mean[k]).powi(2) / n;
            }
        }
        Normalizer {
            mean: mean.iter().map(|&m| m as f32).collect(),
            inv_std: m2
                .iter()
                .map(|&v| {
                    let s = v.sqrt();
                    if s > 1e-6 {
                        (1.0 / s) as f32
                    } else {
                        1.0
                    }
                })
                .collect(),
        }
    }

    /// Zero the features of `range` for every network that reads through this normaliser
    /// (mean 0, scale 0): a learner blind to them (`[dqn] state_estimate = false` blinds
    /// `layout::MASS_ESTIMATE`).
    pub fn blind(&mut self, range: std::ops::Range<usize>) {
        self.mean[range.clone()].fill(0.0);
        self.inv_std[range].fill(0.0);
    }

    /// Take `other`'s mean and scale for the features of `range`.
    pub fn copy_from(&mut self, other: &Normalizer, range: std::ops::Range<usize>) {
        self.mean[range.clone()].copy_from_slice(&other.mean[range.clone()]);
        self.inv_std[range.clone()].copy_from_slice(&other.inv_std[range]);
    }

    /// Write the normalised window into `out` (length `OBS_DIM`). Non-finite features
    /// (missing data on the wire) become 0, the feature's mean.
    #[inline]
    pub fn apply(&self, obs: &[f32], out: &mut [f32]) {
        for k in 0..OBS_DIM {
            let v = (obs[k] - self.mean[k]) * self.inv_std[k];
            out[k] = if v.is_finite() { v } else { 0.0 };
        }
    }
}

/// Hyperparameters of the DQN update (config `[dqn]`).
#[derive(Clone, Debug, PartialEq)]
pub struct DqnParams {
    pub gamma: f64,
    pub learning_rate: f64,
    pub max_grad_norm: f64,
    /// Multiplies rewards in the target.
    pub reward_scale: f64,
    /// Double DQN: the online network picks the next action inside the mask, the target
    /// network values it.
    pub double: bool,
    /// Decomposed targets (factored head only): each zone's utility learns its own part
    /// of the reward and the state value the shared rest, each with its own Huber loss;
    /// the next action is the joint greedy one.
    pub decomposed: bool,
    /// Rate of the running average of the online network's weights that is the trained
    /// policy (`[dqn] policy_average`): after each update `avg += rate · (online − avg)`.
    /// 0: the policy is the last online network.
    pub policy_average: f64,
}

/// A Q-network with its normaliser: what acts, and what a checkpoint holds.
#[derive(Clone, Debug, PartialEq)]
pub struct QNetwork {
    pub mlp: Mlp,
    pub norm: Normalizer,
}

impl QNetwork {
    /// A fresh network `OBS_DIM → hidden… → head`.
    pub fn new(hidden: &[usize], head: Head, norm: Normalizer, rng: &mut Rng) -> QNetwork {
        QNetwork {
            mlp: Mlp::new(&Self::layer_sizes(hidden, head), rng),
            norm,
        }
    }

    /// The layer widths `[OBS_DIM, hidden…, head outputs]` of such a network.
    pub fn layer_sizes(hidden: &[usize], head: Head) -> Vec<usize> {
        let mut sizes = vec![OBS_DIM];
        sizes.extend_from_slice(hidden);
        sizes.push(head_width(head));
        sizes
    }

    /// A network from loaded parts, after checking that its input is the observation
    /// window and its output one of the heads.
    pub fn from_parts(mlp: Mlp, norm: Normalizer) -> Result<QNetwork, String> {
        if mlp.n_in() != OBS_DIM || norm.mean.len() != OBS_DIM || norm.inv_std.len() != OBS_DIM {
            return Err(format!(
                "a Q-network takes the {OBS_DIM}-feature window; this one takes {} (normaliser {})",
                mlp.n_in(),
                norm.mean.len()
            ));
        }
        if head_of_width(mlp.n_out()).is_none() {
            return Err(format!(
                "a Q-network has {N_ACTIONS} outputs (joint head) or {FACTORED_OUT} (factored head); this one has {}",
                mlp.n_out()
            ));
        }
        Ok(QNetwork { mlp, norm })
    }

    /// The head, read from the output width.
    pub fn head(&self) -> Head {
        head_of_width(self.mlp.n_out()).unwrap_or(Head::Joint)
    }

    /// Load the batch's observations into the workspace input.
    fn load<'a>(&self, ws: &mut Workspace, obs: impl ExactSizeIterator<Item = &'a ObsWindow>) {
        let batch = obs.len();
        let input = ws.input_mut(&self.mlp, batch);
        for (o, col) in obs.zip(input.chunks_exact_mut(OBS_DIM)) {
            self.norm.apply(o, col);
        }
    }

    /// Max over the mask's actions of the head outputs for hidden vector `h`; returns
    /// (value, action). `scratch` is reused.
    fn masked_max_sparse(&self, h: &[f32], mask: Mask, scratch: &mut Vec<f32>) -> (f32, u16) {
        self.mlp
            .head_rows(h, mask.iter().map(|a| a.index() as usize), scratch);
        let mut best = (f32::NEG_INFINITY, 0u16);
        for (a, &q) in mask.iter().zip(scratch.iter()) {
            if q > best.0 {
                best = (q, a.index());
            }
        }
        best
    }

    /// Greedy actions inside the masks for a batch of observations.
    pub fn greedy(
        &self,
        obs: &[ObsWindow],
        masks: &[Mask],
        ws: &mut Workspace,
    ) -> Vec<JointAction> {
        self.load(ws, obs.iter());
        if self.head() == Head::Factored {
            self.mlp.forward(ws);
            return ws
                .output()
                .chunks_exact(FACTORED_OUT)
                .zip(masks)
                .map(|(out, &m)| factored_max(out, m).1)
                .collect();
        }
        self.mlp.forward_hidden(ws);
        let n_h = self.mlp.head().n_in;
        let mut scratch = Vec::new();
        let mut full = vec![0f32; N_ACTIONS];
        masks
            .iter()
            .enumerate()
            .map(|(i, &m)| {
                let h = &ws.hidden()[i * n_h..(i + 1) * n_h];
                let a = if m.product_size() <= SPARSE_MAX {
                    self.masked_max_sparse(h, m, &mut scratch).1
                } else {
                    self.mlp.head_forward_one(h, &mut full);
                    argmax_in_mask(&full, m).1
                };
                JointAction::from_index(a as u32).unwrap_or(JointAction::OFF)
            })
            .collect()
    }

    /// Q(s, a) for a batch of (observation, action) pairs, into `out`.
    pub fn q_at(
        &self,
        obs: &[ObsWindow],
        actions: &[JointAction],
        ws: &mut Workspace,
        out: &mut Vec<f32>,
    ) {
        self.load(ws, obs.iter());
        out.clear();
        match self.head() {
            Head::Factored => {
                self.mlp.forward(ws);
                out.extend(
                    ws.output()
                        .chunks_exact(FACTORED_OUT)
                        .zip(actions)
                        .map(|(o, &a)| factored_q(o, a)),
                );
            }
            Head::Joint => {
                self.mlp.forward_hidden(ws);
                let head = self.mlp.head();
                let n_h = head.n_in;
                out.extend(actions.iter().enumerate().map(|(i, a)| {
                    let k = a.index() as usize;
                    crate::nn::dot(head.row(k), &ws.hidden()[i * n_h..(i + 1) * n_h]) + head.b[k]
                }));
            }
        }
    }

    /// All 16,384 Q-values of one observation (diagnostics, tests).
    pub fn q_values(&self, obs: &ObsWindow, ws: &mut Workspace) -> Vec<f32> {
        self.load(ws, std::iter::once(obs));
        self.mlp.forward(ws);
        match self.head() {
            Head::Joint => ws.output().to_vec(),
            Head::Factored => factored_expand(ws.output()),
        }
    }
}

/// (max, argmax) of `q` over the allowed actions of `m`.
fn argmax_in_mask(q: &[f32], m: Mask) -> (f32, u16) {
    let mut best = (f32::NEG_INFINITY, 0u16);
    if m == Mask::FULL {
        for (a, &v) in q.iter().enumerate() {
            if v > best.0 {
                best = (v, a as u16);
            }
        }
    } else {
        for a in m.iter() {
            let v = q[a.index() as usize];
            if v > best.0 {
                best = (v, a.index());
            }
        }
    }
    best
}

/// Statistics of one gradient update.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UpdateStats {
    pub loss: f64,
    pub mean_q: f64,
    pub grad_norm: f64,
    /// Mean large-margin loss on the teacher's decisions ([`Dqn::update_taught`]).
    pub teacher_loss: f64,
}

/// The large-margin loss on a teacher's decisions (`[dqn] teacher_weight`,
/// `teacher_margin`), added to an update by [`Dqn::update_taught`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Teaching {
    pub weight: f32,
    pub margin: f32,
    /// Weight of the TD loss beside it (`[dqn] teacher_rl_weight`): 1 = DQfD, 0 = the
    /// demonstrations only.
    pub rl_weight: f32,
}

/// The learner's state: online and target networks, optimizer, buffers.
#[derive(Debug)]
pub struct Dqn {
    pub online: QNetwork,
    pub target: QNetwork,
    pub opt: Adam,
    pub params: DqnParams,
    /// Gradient updates done.
    pub updates: u64,
    /// The running average of the online weights (with `params.policy_average > 0`).
    pub average: Option<Mlp>,
    grads: Grads,
    ws_online: Workspace,
    ws_target: Workspace,
    col_of: Vec<u32>,
    union_w: Vec<f32>,
    union_b: Vec<f32>,
    dense_q: Vec<f32>,
    targets: Vec<f32>,
    rows: Vec<usize>,
    d: Vec<f32>,
    next_obs: Vec<ObsWindow>,
    next_actions: Vec<JointAction>,
    /// Decomposed targets, one per part (shared, zones).
    part_targets: Vec<[f32; N_PARTS]>,
}

impl Dqn {
    pub fn new(online: QNetwork, params: DqnParams) -> Dqn {
        let target = online.clone();
        let opt = Adam::new(&online.mlp, params.learning_rate);
        let grads = online.mlp.zero_grads();
        Dqn {
            online,
            target,
            opt,
            params,
            updates: 0,
            average: None,
            grads,
            ws_online: Workspace::default(),
            ws_target: Workspace::default(),
            col_of: Vec::new(),
            union_w: Vec::new(),
            union_b: Vec::new(),
            dense_q: Vec::new(),
            targets: Vec::new(),
            rows: Vec::new(),
            d: Vec::new(),
            next_obs: Vec::new(),
            next_actions: Vec::new(),
            part_targets: Vec::new(),
        }
    }

    /// The trained policy: the running average of the online weights when there is one
    /// (`params.policy_average`), else the online network.
    pub fn policy(&self) -> QNetwork {
        match &self.average {
            Some(avg) => QNetwork {
                mlp: avg.clone(),
                norm: self.online.norm.clone(),
            },
            None => self.online.clone(),
        }
    }

    /// Copy the online network into the target network.
    pub fn sync_target(&mut self) {
        self.target.mlp.copy_from(&self.online.mlp);
    }

    /// Greedy actions of the online network.
    pub fn greedy(&mut self, obs: &[ObsWindow], masks: &[Mask]) -> Vec<JointAction> {
        self.online.greedy(obs, masks, &mut self.ws_online)
    }

    /// ε-greedy action for one observation: with probability ε uniform inside the mask.
    pub fn act(&mut self, obs: &ObsWindow, mask: Mask, eps: f64, rng: &mut Rng) -> JointAction {
        if rng.uniform() < eps {
            mask.sample(rng)
        } else {
            self.greedy(std::slice::from_ref(obs), &[mask])[0]
        }
    }

    /// The masked Bellman targets of a batch (target network; Double DQN's with
    /// `params.double`).
    fn compute_targets(&mut self, batch: &[Transition]) {
        let masks: Vec<Mask> = batch
            .iter()
            .map(|t| Mask::new(t.next_mask).unwrap_or(Mask::FULL))
            .collect();
        if self.params.decomposed && self.target.head() == Head::Factored {
            self.decomposed_targets(batch, &masks);
            return;
        }
        if self.params.double {
            self.next_obs.clear();
            self.next_obs.extend(batch.iter().map(|t| t.next_obs));
            self.next_actions = self
                .online
                .greedy(&self.next_obs, &masks, &mut self.ws_online);
            self.target.q_at(
                &self.next_obs,
                &self.next_actions,
                &mut self.ws_target,
                &mut self.targets,
            );
        } else if self.target.head() == Head::Factored {
            let tgt = &self.target;
            tgt.load(&mut self.ws_target, batch.iter().map(|t| &t.next_obs));
            tgt.mlp.forward(&mut self.ws_target);
            self.targets.clear();
            self.targets.extend(
                self.ws_target
                    .output()
                    .chunks_exact(FACTORED_OUT)
                    .zip(&masks)
                    .map(|(o, &m)| factored_max(o, m).0),
            );
        } else {
            self.joint_masked_max(batch, &masks);
        }
        let gamma = self.params.gamma;
        let scale = self.params.reward_scale as f32;
        for (y, t) in self.targets.iter_mut().zip(batch) {
            let cont = if t.done != 0 { 0.0 } else { 1.0 };
            let discount = gamma.powi(t.horizon.max(1) as i32) as f32;
            *y = scale * t.reward + discount * cont * *y;
        }
    }

    /// Decomposed targets: the next action is the joint greedy one inside the mask (the
    /// online network's with `double`, else the target network's); each part bootstraps
    /// from the target network's same part at that action:
    /// `y_k = scale · r_k + γ^h (1 − done) part_k(s', a*)`, with `r_0` the shared rest
    /// `reward − Σ zone_rewards`.
    fn decomposed_targets(&mut self, batch: &[Transition], masks: &[Mask]) {
        self.next_obs.clear();
        self.next_obs.extend(batch.iter().map(|t| t.next_obs));
        let tgt = &self.target;
        tgt.load(&mut self.ws_target, batch.iter().map(|t| &t.next_obs));
        tgt.mlp.forward(&mut self.ws_target);
        if self.params.double {
            self.next_actions = self
                .online
                .greedy(&self.next_obs, masks, &mut self.ws_online);
        } else {
            self.next_actions.clear();
            self.next_actions.extend(
                self.ws_target
                    .output()
                    .chunks_exact(FACTORED_OUT)
                    .zip(masks)
                    .map(|(o, &m)| factored_max(o, m).1),
            );
        }
        let gamma = self.params.gamma;
        let scale = self.params.reward_scale as f32;
        self.part_targets.clear();
        self.targets.clear();
        for (i, t) in batch.iter().enumerate() {
            let o = &self.ws_target.output()[i * FACTORED_OUT..(i + 1) * FACTORED_OUT];
            let next = factored_parts(o, self.next_actions[i]);
            let cont = if t.done != 0 { 0.0 } else { 1.0 };
            let discount = gamma.powi(t.horizon.max(1) as i32) as f32 * cont;
            let zones: f32 = t.zone_rewards.iter().sum();
            let y: [f32; N_PARTS] = std::array::from_fn(|k| {
                let r = if k == 0 {
                    t.reward - zones
                } else {
                    t.zone_rewards[k - 1]
                };
                scale * r + discount * next[k]
            });
            self.targets.push(y.iter().sum());
            self.part_targets.push(y);
        }
    }

    /// `max_{a' ∈ M(s')} Q_target(s', a')` of a batch with the joint head, into
    /// `self.targets`.
    fn joint_masked_max(&mut self, batch: &[Transition], masks: &[Mask]) {
        let tgt = &self.target;
        tgt.load(&mut self.ws_target, batch.iter().map(|t| &t.next_obs));
        tgt.mlp.forward_hidden(&mut self.ws_target);
        let n_h = tgt.mlp.head().n_in;
        self.targets.clear();
        // The union of the batch's allowed next actions: one GEMM over those head rows
        // (gathered once) serves every sample, instead of a row gather per sample and
        // allowed action. When the union covers most of the head, the head itself is used.
        self.col_of.clear();
        self.col_of.resize(N_ACTIONS, u32::MAX);
        let mut n_union = 0u32;
        for m in masks {
            if *m == Mask::FULL {
                n_union = N_ACTIONS as u32;
                break;
            }
            for a in m.iter() {
                let c = &mut self.col_of[a.index() as usize];
                if *c == u32::MAX {
                    *c = n_union;
                    n_union += 1;
                }
            }
        }
        let b = batch.len();
        let hidden = self.ws_target.hidden();
        if n_union as usize * 2 >= N_ACTIONS {
            self.dense_q.resize(b * N_ACTIONS, 0.0);
            tgt.mlp.head_forward(hidden, b, &mut self.dense_q);
            for (i, &m) in masks.iter().enumerate() {
                let q = &self.dense_q[i * N_ACTIONS..(i + 1) * N_ACTIONS];
                self.targets.push(argmax_in_mask(q, m).0);
            }
        } else {
            let nu = n_union as usize;
            let head = tgt.mlp.head();
            self.union_w.resize(nu * n_h, 0.0);
            self.union_b.resize(nu, 0.0);
            for (a, &c) in self.col_of.iter().enumerate() {
                if c != u32::MAX {
                    let c = c as usize;
                    self.union_w[c * n_h..(c + 1) * n_h].copy_from_slice(head.row(a));
                    self.union_b[c] = head.b[a];
                }
            }
            self.dense_q.resize(b * nu, 0.0);
            crate::nn::affine(
                &self.union_w,
                &self.union_b,
                n_h,
                nu,
                hidden,
                b,
                &mut self.dense_q,
            );
            for (i, &m) in masks.iter().enumerate() {
                let q = &self.dense_q[i * nu..(i + 1) * nu];
                let best = m
                    .iter()
                    .map(|a| q[self.col_of[a.index() as usize] as usize])
                    .fold(f32::NEG_INFINITY, f32::max);
                self.targets.push(best);
            }
        }
    }

    /// One gradient step on a batch of transitions.
    pub fn update(&mut self, batch: &[Transition]) -> UpdateStats {
        self.update_taught(batch, &[], None)
    }

    /// One gradient step on a batch of transitions plus, with `teaching`, DQfD's
    /// large-margin loss ([`crate::qhead::factored_margin`]) on a batch of a teacher's
    /// decisions (`demos`: each one's `obs`, `mask` and `action`; the factored head only:
    /// the training loop refuses a teacher for another head, and here other heads ignore
    /// `demos`). One forward and one backward pass serve both batches.
    pub fn update_taught(
        &mut self,
        batch: &[Transition],
        demos: &[Transition],
        teaching: Option<Teaching>,
    ) -> UpdateStats {
        self.compute_targets(batch);
        let net = &self.online;
        let demos = match (teaching, net.head()) {
            (Some(t), Head::Factored) if t.weight > 0.0 => demos,
            _ => &[],
        };
        if demos.is_empty() {
            net.load(&mut self.ws_online, batch.iter().map(|t| &t.obs));
        } else {
            let obs: Vec<&ObsWindow> = batch.iter().chain(demos).map(|t| &t.obs).collect();
            net.load(&mut self.ws_online, obs.into_iter());
        }
        let b = batch.len() as f32 / teaching.map_or(1.0, |t| t.rl_weight);
        let mut teacher_loss = 0f64;
        let (mut loss, mut mean_q) = (0f64, 0f64);
        let mut huber = |e: f32| {
            // Huber with δ = 1: gradient clipped to ±1.
            loss += if e.abs() <= 1.0 {
                0.5 * (e * e) as f64
            } else {
                (e.abs() - 0.5) as f64
            };
            e.clamp(-1.0, 1.0) / b
        };
        match net.head() {
            Head::Factored => {
                net.mlp.forward(&mut self.ws_online);
                self.d.clear();
                self.d
                    .resize((batch.len() + demos.len()) * FACTORED_OUT, 0.0);
                let out = self.ws_online.output();
                let decomposed = self.params.decomposed;
                for (i, t) in batch.iter().enumerate() {
                    let a = t.joint_action().unwrap_or(JointAction::OFF);
                    let o = &out[i * FACTORED_OUT..(i + 1) * FACTORED_OUT];
                    let d = &mut self.d[i * FACTORED_OUT..(i + 1) * FACTORED_OUT];
                    let q = factored_q(o, a);
                    mean_q += q as f64;
                    if decomposed {
                        let parts = factored_parts(o, a);
                        let y = &self.part_targets[i];
                        let g: [f32; N_PARTS] = std::array::from_fn(|k| huber(parts[k] - y[k]));
                        factored_parts_grad(a, &g, d);
                    } else {
                        let g = huber(q - self.targets[i]);
                        factored_grad(a, g, d);
                    }
                }
                if let Some(t) = teaching.filter(|_| !demos.is_empty()) {
                    let w = t.weight / demos.len() as f32;
                    let n = batch.len();
                    let mut de = [0f32; FACTORED_OUT];
                    for (j, demo) in demos.iter().enumerate() {
                        let i = n + j;
                        let o = &out[i * FACTORED_OUT..(i + 1) * FACTORED_OUT];
                        let d = &mut self.d[i * FACTORED_OUT..(i + 1) * FACTORED_OUT];
                        let e = demo.joint_action().unwrap_or(JointAction::OFF);
                        let mask = Mask::new(demo.mask).unwrap_or(Mask::FULL);
                        let (l, best) = factored_margin(o, mask, e, t.margin);
                        teacher_loss += l as f64;
                        if l > 0.0 {
                            factored_grad(best, w, d);
                            factored_grad(e, -w, &mut de);
                            for (x, y) in d.iter_mut().zip(&de) {
                                *x += y;
                            }
                        }
                    }
                }
                net.mlp
                    .backward_dense(&mut self.ws_online, &self.d, &mut self.grads);
            }
            Head::Joint => {
                net.mlp.forward_hidden(&mut self.ws_online);
                let n_h = net.mlp.head().n_in;
                let head = net.mlp.head();
                self.rows.clear();
                self.d.clear();
                for (i, t) in batch.iter().enumerate() {
                    let a = (t.action as usize).min(N_ACTIONS - 1);
                    let h = &self.ws_online.hidden()[i * n_h..(i + 1) * n_h];
                    let q = crate::nn::dot(head.row(a), h) + head.b[a];
                    mean_q += q as f64;
                    self.rows.push(a);
                    self.d.push(huber(q - self.targets[i]));
                }
                net.mlp
                    .backward_rows(&mut self.ws_online, &self.rows, &self.d, &mut self.grads);
            }
        }
        let norm = self.grads.norm_sq().sqrt();
        let scale = clip_scale(&self.grads, self.params.max_grad_norm);
        self.opt.step(&mut self.online.mlp, &self.grads, scale);
        self.updates += 1;
        let rate = self.params.policy_average as f32;
        if rate > 0.0 {
            let online = &self.online.mlp;
            let avg = self.average.get_or_insert_with(|| online.clone());
            for (a, o) in avg.layers.iter_mut().zip(&online.layers) {
                for (x, y) in a.w.iter_mut().zip(&o.w) {
                    *x += rate * (y - *x);
                }
                for (x, y) in a.b.iter_mut().zip(&o.b) {
                    *x += rate * (y - *x);
                }
            }
        }
        UpdateStats {
            loss: loss / batch.len() as f64,
            mean_q: mean_q / batch.len() as f64,
            grad_norm: norm,
            teacher_loss: teacher_loss / demos.len().max(1) as f64,
        }
    }
}

/// Linearly decaying learning rate (`[dqn] lr_final_fraction`): `lr` at step 0 to
/// `lr · final_fraction` at `total`.
pub fn learning_rate_at(lr: f64, step: u64, total: u64, final_fraction: f64) -> f64 {
    let p = (step as f64 / total.max(1) as f64).min(1.0);
    lr * (1.0 + p * (final_fraction - 1.0))
}

/// Linear ε schedule: from 1 to `final_eps` over the first `fraction` of `total` steps.
pub fn epsilon(step: u64, total: u64, fraction: f64, final_eps: f64) -> f64 {
    let span = (fraction * total as f64).max(1.0);
    let p = (step as f64 / span).min(1.0);
    1.0 + p * (final_eps - 1.0)
}

#[cfg(test)]
mod tests;
