//! The Newton–Raphson solver for the branch flows and node pressures.

use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::lu::partial_pivoting::{factor, solve};
use faer::reborrow::{Reborrow, ReborrowMut};
use faer::{Mat, MatMut, Par};

use super::{
    FlowSolution, HydraulicParams, HydraulicsError, NetworkState, PipeZModel, PumpCurve, Topology,
    N_ZONES,
};

/// m³/h per m³/s.
const M3H_PER_M3S: f64 = 3600.0;
/// Pa per kPa.
const PA_PER_KPA: f64 = 1000.0;
/// Weight of a linear (continuity or isolated-branch) residual in the merit function, kPa per
/// m³/h: 1 L/h of imbalance counts like 0.1 kPa of energy residual.
const LINEAR_ROW_WEIGHT: f64 = 100.0;
/// Flow (m³/h) at which the derivative of S·G·|G| is taken for the first, linearised step of
/// a cold start (about the rated coil flow).
const COLD_START_FLOW_M3_PER_H: f64 = 1.0;
/// Backtracking halvings before the line search gives up.
const MAX_HALVINGS: u32 = 30;
/// Continuity must hold to this fraction of the flow scale.
const CONTINUITY_REL_TOL: f64 = 1e-9;

/// Which valve, if any, sits in a branch.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Valve {
    None,
    Zone(usize),
    Extra,
}

/// The state-dependent equations, in solver units (flows m³/h, pressures kPa).
#[derive(Debug)]
struct Model {
    n_nodes: usize,
    n_branches: usize,
    ends: Vec<(Option<usize>, Option<usize>)>,
    pump_branch: usize,
    pump: PumpCurve,
    /// Branch resistance for the current state, kPa/(m³/h)².
    s: Vec<f64>,
    /// Branches taken out by a closed valve (`G = 0`).
    isolated: Vec<bool>,
    /// Fixed head term per branch (the `pipe_z` model), kPa.
    z_kpa: Vec<f64>,
    /// Pump frequency of the current state, Hz.
    freq_hz: f64,
    /// Floor of |G| in the derivative, m³/h.
    reg: f64,
}

impl Model {
    fn n(&self) -> usize {
        self.n_nodes + self.n_branches
    }

    fn pressure(&self, x: &[f64], node: Option<usize>) -> f64 {
        node.map_or(0.0, |i| x[self.n_branches + i])
    }

    fn head_kpa(&self, b: usize, q: f64) -> f64 {
        if b == self.pump_branch {
            self.pump.head_pa(q, self.freq_hz) / PA_PER_KPA
        } else {
            0.0
        }
    }

    fn head_slope(&self, b: usize, q: f64) -> f64 {
        if b == self.pump_branch {
            self.pump.head_slope_pa_per_m3h(q, self.freq_hz) / PA_PER_KPA
        } else {
            0.0
        }
    }

    /// Energy-equation residual of a non-isolated branch, kPa.
    fn branch_residual(&self, x: &[f64], b: usize) -> f64 {
        let (u, d) = self.ends[b];
        let q = x[b];
        self.pressure(x, u) - self.pressure(x, d) + self.head_kpa(b, q)
            - self.s[b] * q * q.abs()
            - self.z_kpa[b]
    }

    /// Rows 0..N: continuity (m³/h); rows N..N+B: branch equations (kPa, or m³/h if isolated).
    fn residual(&self, x: &[f64], r: &mut [f64]) {
        let nn = self.n_nodes;
        r[..nn].fill(0.0);
        for b in 0..self.n_branches {
            let (u, d) = self.ends[b];
            if let Some(u) = u {
                r[u] += x[b];
            }
            if let Some(d) = d {
                r[d] -= x[b];
            }
            r[nn + b] = if self.isolated[b] {
                x[b]
            } else {
                self.branch_residual(x, b)
            };
        }
    }

    fn merit(&self, r: &[f64]) -> f64 {
        let nn = self.n_nodes;
        let mut m = 0.0;
        for &c in &r[..nn] {
            m += (LINEAR_ROW_WEIGHT * c).powi(2);
        }
        for b in 0..self.n_branches {
            let v = r[nn + b];
            m += if self.isolated[b] {
                (LINEAR_ROW_WEIGHT * v).powi(2)
            } else {
                v * v
            };
        }
        m
    }

    /// The Jacobian of [`Model::residual`], with |G| floored at `floor` in d(S·G·|G|)/dG.
    /// Unknown order: flows 0..B, then pressures B..B+N.
    fn assemble(&self, x: &[f64], mut jac: MatMut<'_, f64>, floor: f64) {
        let (nn, nb) = (self.n_nodes, self.n_branches);
        jac.fill(0.0);
        for b in 0..nb {
            let (u, d) = self.ends[b];
            if let Some(u) = u {
                jac[(u, b)] = 1.0;
            }
            if let Some(d) = d {
                jac[(d, b)] = -1.0;
            }
            let row = nn + b;
            if self.isolated[b] {
                jac[(row, b)] = 1.0;
                continue;
            }
            if let Some(u) = u {
                jac[(row, nb + u)] = 1.0;
            }
            if let Some(d) = d {
                jac[(row, nb + d)] = -1.0;
            }
            let q = x[b];
            jac[(row, b)] = self.head_slope(b, q) - 2.0 * self.s[b] * q.abs().max(floor);
        }
    }

    /// The Newton step from the pressures alone: eliminating the flow updates of the branch
    /// equations (`dG_b = −(r_b + dp_u − dp_d)/D_b`, `D_b` = ∂r_b/∂G_b) from continuity
    /// leaves the N × N system `(A·D⁻¹·Aᵀ)·dp = r_c − A·D⁻¹·r_e` (isolated branches keep
    /// `dG_b = −G_b`). This is the same Newton step as the full system (block elimination is
    /// exact; it is the Global Gradient Algorithm of Todini & Pilati, 1988), at a 21 × 21
    /// instead of a 50 × 50 factorisation. A branch at (floored) zero flow, like the
    /// expansion-tank branch, has a huge 1/D_b: in the linearised network it ties its nodes
    /// together, which partial pivoting handles. Returns `false`, without a step, when some
    /// `D_b` is zero (a branch without resistance or slope; then [`Model::full_step`] is used).
    fn reduced_step(&self, w: &mut Work, floor: f64, it: u32) -> Result<bool, HydraulicsError> {
        let (nn, nb) = (self.n_nodes, self.n_branches);
        let mut dmax = 0.0_f64;
        for b in 0..nb {
            w.inv_d[b] = if self.isolated[b] {
                0.0
            } else {
                let q = w.x[b];
                let d = self.head_slope(b, q) - 2.0 * self.s[b] * q.abs().max(floor);
                dmax = dmax.max(d.abs());
                d
            };
        }
        for b in 0..nb {
            if self.isolated[b] {
                continue;
            }
            let d = w.inv_d[b];
            if !d.is_finite() || d.abs() <= f64::MIN_POSITIVE * dmax.max(1.0) {
                return Ok(false);
            }
            w.inv_d[b] = 1.0 / d;
        }
        let mut jr = w.jr.as_mut();
        jr.fill(0.0);
        for i in 0..nn {
            w.rhs_r[(i, 0)] = w.r[i];
        }
        for b in 0..nb {
            let (u, d) = self.ends[b];
            let rb = w.r[nn + b];
            if self.isolated[b] {
                // dG_b = −r_b enters continuity directly.
                if let Some(u) = u {
                    w.rhs_r[(u, 0)] -= rb;
                }
                if let Some(d) = d {
                    w.rhs_r[(d, 0)] += rb;
                }
                continue;
            }
            let wb = w.inv_d[b];
            if let Some(u) = u {
                jr[(u, u)] += wb;
                w.rhs_r[(u, 0)] -= wb * rb;
            }
            if let Some(d) = d {
                jr[(d, d)] += wb;
                w.rhs_r[(d, 0)] += wb * rb;
            }
            if let (Some(u), Some(d)) = (u, d) {
                jr[(u, d)] -= wb;
                jr[(d, u)] -= wb;
            }
        }
        lu_solve(
            w.jr.as_mut(),
            w.rhs_r.as_mut(),
            &mut w.perm[..nn],
            &mut w.perm_inv[..nn],
            &mut w.mem,
        )
        .map_err(|i| HydraulicsError::Singular {
            iteration: it,
            unknown: self.unknown_name(nb + i),
        })?;
        for i in 0..nn {
            w.dx[(nb + i, 0)] = w.rhs_r[(i, 0)];
        }
        for b in 0..nb {
            let rb = w.r[nn + b];
            w.dx[(b, 0)] = if self.isolated[b] {
                -rb
            } else {
                let (u, d) = self.ends[b];
                let dpu = u.map_or(0.0, |i| w.rhs_r[(i, 0)]);
                let dpd = d.map_or(0.0, |i| w.rhs_r[(i, 0)]);
                -w.inv_d[b] * (rb + dpu - dpd)
            };
        }
        Ok(true)
    }

    /// The Newton step from the full (B + N) × (B + N) Jacobian.
    fn full_step(&self, w: &mut Work, floor: f64, it: u32) -> Result<(), HydraulicsError> {
        let n = self.n();
        self.assemble(&w.x, w.jac.as_mut(), floor);
        for i in 0..n {
            w.dx[(i, 0)] = -w.r[i];
        }
        lu_solve(
            w.jac.as_mut(),
            w.dx.as_mut(),
            &mut w.perm,
            &mut w.perm_inv,
            &mut w.mem,
        )
        .map_err(|i| HydraulicsError::Singular {
            iteration: it,
            unknown: self.unknown_name(i),
        })
    }

    fn unknown_name(&self, i: usize) -> String {
        if i < self.n_branches {
            format!("flow of branch {i}")
        } else {
            format!("pressure of node {}", i - self.n_branches)
        }
    }
}

/// Preallocated Newton workspace.
struct Work {
    x: Vec<f64>,
    x_trial: Vec<f64>,
    r: Vec<f64>,
    r_trial: Vec<f64>,
    dx: Mat<f64>,
    jac: Mat<f64>,
    /// Reduced (pressure-only) Newton matrix and right-hand side, N × N and N × 1.
    jr: Mat<f64>,
    rhs_r: Mat<f64>,
    /// Per branch: 1/D_b during a reduced step.
    inv_d: Vec<f64>,
    perm: Vec<usize>,
    perm_inv: Vec<usize>,
    mem: MemBuffer,
    union_find: Vec<usize>,
}

impl std::fmt::Debug for Work {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Work")
            .field("x", &self.x)
            .field("r", &self.r)
            .finish_non_exhaustive()
    }
}

/// Residual norms of an iterate, for the convergence test and the error report.
#[derive(Clone, Copy, Debug, Default)]
struct Norms {
    pump_kpa: f64,
    max_branch_kpa: f64,
    worst_branch: usize,
    max_cont_m3h: f64,
    worst_node: usize,
}

/// The chilled-water pipe network with its solver state (see the [module docs](super)).
#[derive(Debug)]
pub struct PipeNetwork {
    topo: Topology,
    params: HydraulicParams,
    valve: Vec<Valve>,
    /// Resistance without valves, Pa/(m³/h)².
    base_s_pa: Vec<f64>,
    model: Model,
    work: Work,
    /// Whether `work.x` holds a converged solution to start from.
    warm: bool,
    last_state: Option<NetworkState>,
    solution: FlowSolution,
    solves: u64,
}

impl PipeNetwork {
    /// Build the network: applies [`HydraulicParams::pipe_data_swaps`] to the topology,
    /// computes every branch's base resistance (file's local S + friction + the pump valve on
    /// the pump branch), and allocates the Newton workspace.
    pub fn new(
        topology: Topology,
        pump: PumpCurve,
        params: &HydraulicParams,
    ) -> Result<Self, HydraulicsError> {
        params.validate()?;
        pump.validate()?;
        let mut topo = topology;
        for &(a, b) in &params.pipe_data_swaps {
            topo.swap_pipe_data(a, b)?;
        }
        let nn = topo.n_nodes();
        let nb = topo.n_branches();
        let n = nn + nb;

        let mut valve = vec![Valve::None; nb];
        for z in 0..N_ZONES {
            valve[topo.fcu_branch(z)] = Valve::Zone(z);
        }
        for &b in topo.extra_coil_branches() {
            valve[b] = Valve::Extra;
        }
        let mut base_s_pa = Vec::with_capacity(nb);
        let mut z_kpa = Vec::with_capacity(nb);
        for b in 0..nb {
            let p = topo.pipe(b);
            let mut s = p.local_resistance_pa_per_m3h2
                + params.friction_resistance_pa_per_m3h2(p.diameter_m, p.area_m2, p.length_m);
            if b == topo.pump_branch() {
                s += params.pump_valve_resistance_pa_per_m3h2;
            }
            if !s.is_finite() {
                return Err(HydraulicsError::InvalidParams {
                    param: "friction",
                    msg: format!("branch {b} gets a non-finite resistance"),
                });
            }
            base_s_pa.push(s);
            z_kpa.push(match params.pipe_z {
                PipeZModel::ClosedLoop => 0.0,
                PipeZModel::ReferenceLiteral { pa_per_m } => pa_per_m * p.pipe_z_m / PA_PER_KPA,
            });
        }
        let ends = (0..nb).map(|b| topo.branch_ends(b)).collect();
        let model = Model {
            n_nodes: nn,
            n_branches: nb,
            ends,
            pump_branch: topo.pump_branch(),
            pump,
            s: base_s_pa.iter().map(|s| s / PA_PER_KPA).collect(),
            isolated: vec![false; nb],
            z_kpa,
            freq_hz: 0.0,
            reg: params.zero_flow_regularisation_m3_per_h,
        };
        let req = StackReq::any_of(&[
            factor::lu_in_place_scratch::<usize, f64>(n, n, Par::Seq, Default::default()),
            solve::solve_in_place_scratch::<usize, f64>(n, 1, Par::Seq),
        ]);
        let work = Work {
            x: vec![0.0; n],
            x_trial: vec![0.0; n],
            r: vec![0.0; n],
            r_trial: vec![0.0; n],
            dx: Mat::zeros(n, 1),
            jac: Mat::zeros(n, n),
            jr: Mat::zeros(nn, nn),
            rhs_r: Mat::zeros(nn, 1),
            inv_d: vec![0.0; nb],
            perm: vec![0; n],
            perm_inv: vec![0; n],
            mem: MemBuffer::new(req),
            union_find: Vec::with_capacity(nn + 1),
        };
        let solution = FlowSolution {
            branch_flow_m3_per_s: vec![0.0; nb],
            fcu_flow_m3_per_s: [0.0; N_ZONES],
            pump_flow_m3_per_s: 0.0,
            pump_head_pa: 0.0,
            node_pressure_pa: vec![params.reference_pressure_pa; nn],
            iterations: 0,
            pump_residual_kpa: 0.0,
            max_rel_flow_change: 0.0,
        };
        Ok(Self {
            topo,
            params: params.clone(),
            valve,
            base_s_pa,
            model,
            work,
            warm: false,
            last_state: None,
            solution,
            solves: 0,
        })
    }

    /// Solve `state` from the cold start, ignoring any previous solution: the result is then
    /// a function of `state` alone, bit for bit, whatever was solved before (a warm start
    /// converges to the same flows only within the tolerances). Callers that cache
    /// solutions per state use this so that runs are reproducible regardless of history.
    pub fn solve_cold(&mut self, state: &NetworkState) -> Result<&FlowSolution, HydraulicsError> {
        self.warm = false;
        self.last_state = None;
        self.solve(state)
    }

    /// Solve for `state`. Returns the cached solution without a new Newton solve when `state`
    /// equals the last successfully solved state; otherwise Newton starts from the previous
    /// solution (or from a linearised network after an error or at first use).
    ///
    /// On error [`PipeNetwork::solution`] still holds the last good solution, but the cache
    /// is invalidated: the next call solves afresh (from a linearised cold start after a
    /// solver error). An invalid `state` ([`NetworkState::validate`]) changes nothing.
    pub fn solve(&mut self, state: &NetworkState) -> Result<&FlowSolution, HydraulicsError> {
        if self.last_state.as_ref() == Some(state) {
            return Ok(&self.solution);
        }
        state.validate()?;
        if let Err(e) = self.prepare(state) {
            self.last_state = None;
            return Err(e);
        }
        if state.pump_freq_hz == 0.0 && self.model.z_kpa.iter().all(|&z| z == 0.0) {
            // A stopped pump in a loop without fixed heads: nothing moves.
            self.work.x.fill(0.0);
            self.write_solution(0, 0.0, 0.0);
            self.warm = false;
            self.last_state = Some(*state);
            return Ok(&self.solution);
        }
        self.solves += 1;
        match self.newton() {
            Ok((iterations, pump_res, rel)) => {
                self.write_solution(iterations, pump_res, rel);
                self.warm = true;
                self.last_state = Some(*state);
                tracing::debug!(
                    iterations,
                    pump_flow_m3_per_h = self.solution.pump_flow_m3_per_s * M3H_PER_M3S,
                    pump_head_kpa = self.solution.pump_head_pa / PA_PER_KPA,
                    "pipe network solved"
                );
                Ok(&self.solution)
            }
            Err(e) => {
                // Start the next solve afresh; the cache keeps the last good solution.
                self.warm = false;
                self.last_state = None;
                Err(e)
            }
        }
    }

    /// How many Newton solves have run (cache hits and the trivial stopped-pump case do not
    /// count).
    pub fn solves(&self) -> u64 {
        self.solves
    }

    /// The last solution (all zeros before the first solve).
    pub fn solution(&self) -> &FlowSolution {
        &self.solution
    }

    /// The state of the cached solution, if any.
    pub fn last_state(&self) -> Option<&NetworkState> {
        self.last_state.as_ref()
    }

    /// The topology as used (after the pipe-data repairs).
    pub fn topology(&self) -> &Topology {
        &self.topo
    }

    /// The pump curve.
    pub fn pump(&self) -> &PumpCurve {
        &self.model.pump
    }

    /// The parameters.
    pub fn params(&self) -> &HydraulicParams {
        &self.params
    }

    /// Branch resistance without any valve, Pa/(m³/h)² (local + friction + pump valve).
    ///
    /// # Panics
    /// If `branch` is out of range.
    pub fn base_resistance_pa_per_m3h2(&self, branch: usize) -> f64 {
        self.base_s_pa[branch]
    }

    /// Branch resistance S of the state last passed to [`PipeNetwork::solve`] (that of
    /// [`PipeNetwork::solution`] unless that call failed), Pa/(m³/h)² with valves, or `None`
    /// for a branch isolated by a closed valve. The branch law is Δp = S·G·|G|, G in m³/h.
    ///
    /// # Panics
    /// If `branch` is out of range.
    pub fn resistance_pa_per_m3h2(&self, branch: usize) -> Option<f64> {
        if self.model.isolated[branch] {
            None
        } else {
            Some(self.model.s[branch] * PA_PER_KPA)
        }
    }

    /// The fixed head term of `branch` from the `pipe_z` model, Pa (0 by default).
    ///
    /// # Panics
    /// If `branch` is out of range.
    pub fn fixed_head_pa(&self, branch: usize) -> f64 {
        self.model.z_kpa[branch] * PA_PER_KPA
    }

    /// Set resistances, isolation and frequency for `state`, and check that closed valves do
    /// not cut nodes off.
    fn prepare(&mut self, state: &NetworkState) -> Result<(), HydraulicsError> {
        let m = &mut self.model;
        let mut any_isolated = false;
        for b in 0..m.n_branches {
            let opening = match self.valve[b] {
                Valve::None => None,
                Valve::Zone(z) => Some(state.valve_opening[z]),
                Valve::Extra => Some(self.params.extra_coil_opening),
            };
            let base = self.base_s_pa[b];
            let (s, iso) = match opening {
                None => (base, false),
                Some(x) => match self.params.valve_resistance_pa_per_m3h2(x) {
                    Some(sv) => (base + sv, false),
                    None => (base, true),
                },
            };
            let s = s / PA_PER_KPA;
            if iso != m.isolated[b] || s != m.s[b] {
                // The branch law changed: its warm-start flow is meaningless; zero marks it
                // for a fresh estimate from the end pressures (see `newton`).
                self.work.x[b] = 0.0;
            }
            m.s[b] = s;
            m.isolated[b] = iso;
            any_isolated |= iso;
        }
        m.freq_hz = state.pump_freq_hz;
        if any_isolated {
            let isolated = &m.isolated;
            if !nodes_connected(&self.topo, &mut self.work.union_find, |b| !isolated[b]) {
                let nodes = self
                    .topo
                    .unreachable_nodes(|b| !isolated[b])
                    .unwrap_or_default();
                return Err(HydraulicsError::Disconnected { nodes });
            }
        }
        Ok(())
    }

    /// Newton–Raphson with backtracking. Returns (iterations, pump residual kPa, last relative
    /// flow change).
    fn newton(&mut self) -> Result<(u32, f64, f64), HydraulicsError> {
        let m = &self.model;
        let w = &mut self.work;
        let (nn, nb, n) = (m.n_nodes, m.n_branches, m.n());
        let mut cold = !self.warm;
        if cold {
            w.x.fill(0.0);
        } else {
            // Branches whose law changed (valve moved) or that carried no flow: start them at
            // the flow their present end pressures would drive, instead of at the old flow or
            // at the singular point G = 0.
            for b in 0..nb {
                if m.isolated[b] || w.x[b] != 0.0 || m.s[b] <= 0.0 {
                    continue;
                }
                let (u, d) = m.ends[b];
                let drive =
                    m.pressure(&w.x, u) - m.pressure(&w.x, d) + m.head_kpa(b, 0.0) - m.z_kpa[b];
                w.x[b] = drive.signum() * (drive.abs() / m.s[b]).sqrt();
            }
        }
        m.residual(&w.x, &mut w.r);
        let mut merit = m.merit(&w.r);
        let tol = self.params.pump_residual_tol_kpa;
        let rel_tol = self.params.rel_flow_tol;
        let scale_floor = self.params.flow_scale_floor_m3_per_h;
        let mut rel_change = f64::INFINITY;
        let mut worst_flow_branch = 0;
        let mut norms = Norms::default();
        let max_iter = self.params.max_iterations;

        for it in 1..=max_iter {
            let floor = if cold {
                COLD_START_FLOW_M3_PER_H
            } else {
                m.reg
            };
            if !m.reduced_step(w, floor, it)? {
                m.full_step(w, floor, it)?;
            }
            if let Some(i) = (0..n).find(|&i| !w.dx[(i, 0)].is_finite()) {
                return Err(HydraulicsError::Diverged {
                    iteration: it,
                    msg: format!("non-finite Newton step for the {}", m.unknown_name(i)),
                });
            }

            // Backtracking on the residual norm. The cold start's first step solves the
            // linearised network and is taken whole.
            let mut alpha = 1.0;
            let mut halvings = 0;
            loop {
                for i in 0..n {
                    w.x_trial[i] = w.x[i] + alpha * w.dx[(i, 0)];
                }
                for b in 0..nb {
                    if m.isolated[b] {
                        // Exactly zero, not zero up to the LU's rounding.
                        w.x_trial[b] = 0.0;
                    }
                }
                m.residual(&w.x_trial, &mut w.r_trial);
                let trial = m.merit(&w.r_trial);
                let tiny = trial <= (1e-3 * tol).powi(2) * n as f64;
                if cold || (trial.is_finite() && (trial <= (1.0 - 1e-4 * alpha) * merit || tiny)) {
                    merit = trial;
                    break;
                }
                halvings += 1;
                if halvings > MAX_HALVINGS {
                    return Err(HydraulicsError::Diverged {
                        iteration: it,
                        msg: format!(
                            "line search found no step reducing the residual \
                             (merit {merit:.3e}); pump residual {:.3e} kPa",
                            w.r[nn + m.pump_branch].abs()
                        ),
                    });
                }
                alpha *= 0.5;
            }
            cold = false;

            // Relative flow change of this step.
            let mut qmax = 0.0_f64;
            let mut dmax = 0.0_f64;
            for b in 0..nb {
                qmax = qmax.max(w.x_trial[b].abs());
                let d = (alpha * w.dx[(b, 0)]).abs();
                if d > dmax {
                    dmax = d;
                    worst_flow_branch = b;
                }
            }
            let scale = qmax.max(scale_floor);
            rel_change = dmax / scale;
            tracing::trace!(
                it,
                alpha,
                merit,
                rel_change,
                worst_flow_branch,
                "newton step"
            );
            std::mem::swap(&mut w.x, &mut w.x_trial);
            std::mem::swap(&mut w.r, &mut w.r_trial);

            norms = Norms::default();
            for i in 0..nn {
                if w.r[i].abs() > norms.max_cont_m3h {
                    norms.max_cont_m3h = w.r[i].abs();
                    norms.worst_node = i;
                }
            }
            for b in 0..nb {
                if m.isolated[b] {
                    continue;
                }
                let v = w.r[nn + b].abs();
                if v.is_nan() || v > norms.max_branch_kpa {
                    norms.max_branch_kpa = v;
                    norms.worst_branch = b;
                }
            }
            norms.pump_kpa = w.r[nn + m.pump_branch].abs();
            if !norms.max_branch_kpa.is_finite() {
                return Err(HydraulicsError::Diverged {
                    iteration: it,
                    msg: format!("non-finite residual at branch {}", norms.worst_branch),
                });
            }
            if rel_change <= rel_tol
                && norms.pump_kpa <= tol
                && norms.max_branch_kpa <= tol
                && norms.max_cont_m3h <= CONTINUITY_REL_TOL * scale
            {
                return Ok((it, norms.pump_kpa, rel_change));
            }
        }
        Err(HydraulicsError::NotConverged {
            iterations: max_iter,
            pump_residual_kpa: norms.pump_kpa,
            max_branch_residual_kpa: norms.max_branch_kpa,
            worst_branch: norms.worst_branch,
            max_continuity_residual_m3_per_s: norms.max_cont_m3h / M3H_PER_M3S,
            worst_node: norms.worst_node,
            max_rel_flow_change: rel_change,
            worst_flow_branch,
            tol_kpa: tol,
            rel_flow_tol: rel_tol,
        })
    }

    fn write_solution(&mut self, iterations: u32, pump_res: f64, rel: f64) {
        let m = &self.model;
        let x = &self.work.x;
        let s = &mut self.solution;
        for (out, &q) in s.branch_flow_m3_per_s.iter_mut().zip(&x[..m.n_branches]) {
            *out = q / M3H_PER_M3S;
        }
        for z in 0..N_ZONES {
            s.fcu_flow_m3_per_s[z] = x[self.topo.fcu_branch(z)] / M3H_PER_M3S;
        }
        let qp = x[m.pump_branch];
        s.pump_flow_m3_per_s = qp / M3H_PER_M3S;
        s.pump_head_pa = m.pump.head_pa(qp, m.freq_hz);
        for i in 0..m.n_nodes {
            s.node_pressure_pa[i] =
                x[m.n_branches + i] * PA_PER_KPA + self.params.reference_pressure_pa;
        }
        s.iterations = iterations;
        s.pump_residual_kpa = pump_res;
        s.max_rel_flow_change = rel;
    }
}

/// Solve `a·x = rhs` in place by faer's partial-pivoting LU (no allocation: `mem` holds the
/// scratch). `Err(i)` when the pivot of column `i` vanishes relative to the largest entry.
fn lu_solve(
    mut a: MatMut<'_, f64>,
    rhs: MatMut<'_, f64>,
    perm: &mut [usize],
    perm_inv: &mut [usize],
    mem: &mut MemBuffer,
) -> Result<(), usize> {
    let n = a.nrows();
    let mut amax = 0.0_f64;
    for j in 0..n {
        for i in 0..n {
            amax = amax.max(a[(i, j)].abs());
        }
    }
    let stack = MemStack::new(mem);
    let (_, p) = factor::lu_in_place(
        a.rb_mut(),
        perm,
        perm_inv,
        Par::Seq,
        stack,
        Default::default(),
    );
    for i in 0..n {
        let piv = a[(i, i)];
        if piv.is_nan() || piv.abs() <= 1e-13 * amax {
            return Err(i);
        }
    }
    solve::solve_in_place(a.rb(), a.rb(), p, rhs, Par::Seq, stack);
    Ok(())
}

/// Whether every node reaches the ground through branches with `usable(b)`, using `parent`
/// as union-find scratch (no allocation once it has capacity).
fn nodes_connected(
    topo: &Topology,
    parent: &mut Vec<usize>,
    usable: impl Fn(usize) -> bool,
) -> bool {
    let g = topo.n_nodes();
    parent.clear();
    parent.extend(0..=g);
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    for b in 0..topo.n_branches() {
        if !usable(b) {
            continue;
        }
        let (u, d) = topo.branch_ends(b);
        let ru = root(parent, u.unwrap_or(g));
        let rd = root(parent, d.unwrap_or(g));
        parent[ru] = rd;
    }
    let rg = root(parent, g);
    (0..g).all(|i| root(parent, i) == rg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reduced_and_full_newton_steps_agree() {
        let params = HydraulicParams::default();
        let mut net =
            PipeNetwork::new(Topology::embedded(), PumpCurve::default(), &params).unwrap();
        let mut state = NetworkState::all_open(50.0);
        net.solve(&state).unwrap();
        state.valve_opening[2] = 0.0;
        state.valve_opening[4] = 0.3;
        state.pump_freq_hz = 43.0;
        net.prepare(&state).unwrap();
        let nb = net.model.n_branches;
        for (i, v) in net.work.x.iter_mut().enumerate() {
            *v *= 1.0 + 0.01 * ((i % 5) as f64 - 2.0);
            if i < nb && net.model.isolated[i] {
                *v = 0.0;
            }
        }
        net.model.residual(&net.work.x, &mut net.work.r);
        for floor in [1e-6, COLD_START_FLOW_M3_PER_H] {
            assert!(net.model.reduced_step(&mut net.work, floor, 1).unwrap());
            let n = net.model.n();
            let reduced: Vec<f64> = (0..n).map(|i| net.work.dx[(i, 0)]).collect();
            net.model.full_step(&mut net.work, floor, 1).unwrap();
            let scale = reduced.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
            for (i, r) in reduced.iter().enumerate() {
                let f = net.work.dx[(i, 0)];
                assert!(
                    (r - f).abs() <= 1e-9 * scale,
                    "{}: reduced {r} vs full {f}",
                    net.model.unknown_name(i)
                );
            }
        }
    }
}
