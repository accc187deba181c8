//! Masked DQN (the paper's Algorithm 1) and plain DQN, which is the same learner fed full
//! masks, with the options of `[dqn]` that make it learn on this task.
//!
//! - Q-network: an MLP over the normalised 130-feature window to a [`Head`]: the 16,384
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
        let b = batch.len() as f32;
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
mod tests {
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
        Mask::from_zone_sets([0b0011, 0b0110, 0b1111, 0b0001, 0b1000, 0b0011, 0b0101])
            .expect("valid")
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
        };
        b.update_taught(&batch, &demos, Some(zero));
        assert_eq!(a.online, b.online);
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
}

#[cfg(test)]
mod bootstrap_tests {
    use super::*;

    /// Value iteration through the target network: a self-loop with reward −1 and
    /// γ = 0.8 converges to Q = −1 / (1 − γ) = −5.
    #[test]
    fn bootstrapping_reaches_the_fixed_point() {
        let mut rng = Rng::seed_from_u64(11);
        let net = QNetwork::new(&[32, 32], Head::Joint, Normalizer::identity(), &mut rng);
        let mut d = Dqn::new(
            net,
            DqnParams {
                gamma: 0.8,
                learning_rate: 1e-3,
                max_grad_norm: 10.0,
                reward_scale: 1.0,
                double: false,
                decomposed: false,
                policy_average: 0.0,
            },
        );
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
}
