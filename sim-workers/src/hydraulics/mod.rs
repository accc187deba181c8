//! The chilled-water pipe network: topology, pump curve, valves, and a Newton–Raphson solver
//! for the branch flows.
//!
//! # Model
//!
//! The network of `data/building-2021-08/topology/` has 21 nodes and 29 branches (see
//! [`topology`] for the file format and the branch roles). Its unknowns are the 29 branch
//! flows G (m³/h inside the solver) and the 21 node pressures p (kPa inside the solver); the
//! ground node behind branch 0, the expansion tank, is the pressure reference (p = 0, offset
//! by [`HydraulicParams::reference_pressure_pa`] in the output). The full nonlinear system is
//!
//! * continuity at every node: `Σ_b A[n][b]·G_b = 0` (21 equations), and
//! * the energy equation of every branch b from its upstream end u to its downstream end d:
//!   `p_u − p_d + H_b(G_b) − S_b·G_b·|G_b| − Z_b = 0` (29 equations), where `H_b` is the pump
//!   curve on the pump branch (the implicit boundary condition that fixes the operating point)
//!   and 0 elsewhere, `S_b` the branch resistance (local + friction + valve, see
//!   [`HydraulicParams`]), and `Z_b` the optional `pipe_z` head (see [`PipeZModel`]).
//!
//! Closed valves either take their branch out (`G_b = 0`) or become a leak resistance
//! ([`ClosedValveModel`]). Each Newton step solves the 50 × 50 linearised system; eliminating
//! the flow updates reduces it exactly to a 21 × 21 system in the pressure updates (the
//! Global Gradient Algorithm of Todini & Pilati, 1988), factorised in place with faer's
//! partial-pivoting LU in preallocated memory; the full 50 × 50 Jacobian (same LU) is the
//! fallback when a branch has neither resistance nor pump slope. The derivative `2·S·|G|` is
//! floored at a tiny flow so that branches at zero flow (the expansion tank's) do not make
//! it singular, and the step is damped by backtracking on the residual norm when it does not
//! reduce it. The solve has converged when the pump-curve residual and every other energy
//! residual are ≤ 1e-3 kPa, continuity holds to 1e-9 relative, and the last flow update is
//! ≤ 1e-6 of the largest flow; otherwise [`HydraulicsError::NotConverged`] says which
//! residual failed and where. A zero pivot is [`HydraulicsError::Singular`], naming the
//! unknown; nothing panics.
//!
//! [`PipeNetwork::solve`] is the simulator's per-minute call: it returns the cached solution
//! when the valve/pump state has not changed, and otherwise warm-starts Newton from the last
//! solution. After construction neither path allocates.
//!
//! Reference for the physics: the authors' Python simulator (`zhongdy15/rl-spbs`,
//! `SemiPhysBuildingSim/SemiPhysBuildingSim.py`, `common/mz_model.py`, `common/utils.py`).
//! Its loop-flow Newton keeps `|G|` at its initial guess, so it never solves the nonlinear
//! system; this module does, and departs from it where it is unphysical (documented at each
//! parameter).

mod network;
mod params;
pub mod topology;

#[cfg(test)]
mod tests;

pub use network::PipeNetwork;
pub use params::{
    ClosedValveModel, FrictionModel, HydraulicParams, PipeZModel, PumpCurve, ValveCharacteristic,
};
pub use topology::{PipeSegment, Topology, TopologyRoles, N_ZONES};

/// Valve and pump state that determines the flows.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NetworkState {
    /// Pump frequency, Hz (0 = stopped).
    pub pump_freq_hz: f64,
    /// Opening of each zone's FCU valve in [0, 1] (0 = closed), zone 1 first.
    pub valve_opening: [f64; N_ZONES],
}

impl NetworkState {
    /// Every valve fully open at `pump_freq_hz`.
    pub fn all_open(pump_freq_hz: f64) -> Self {
        Self {
            pump_freq_hz,
            valve_opening: [1.0; N_ZONES],
        }
    }

    /// The valve state for per-zone fan levels 0..=3, through
    /// [`HydraulicParams::fan_level_opening`].
    pub fn from_fan_levels(
        pump_freq_hz: f64,
        fan_levels: &[u8; N_ZONES],
        params: &HydraulicParams,
    ) -> Result<Self, HydraulicsError> {
        let mut valve_opening = [0.0; N_ZONES];
        for (z, &level) in fan_levels.iter().enumerate() {
            valve_opening[z] = params.valve_opening(level).ok_or_else(|| {
                HydraulicsError::InvalidState(format!(
                    "zone {} fan level {level} is not in 0..=3",
                    z + 1
                ))
            })?;
        }
        Ok(Self {
            pump_freq_hz,
            valve_opening,
        })
    }

    /// Check the ranges: frequency finite and ≥ 0, openings in [0, 1].
    pub fn validate(&self) -> Result<(), HydraulicsError> {
        if !(self.pump_freq_hz.is_finite() && self.pump_freq_hz >= 0.0) {
            return Err(HydraulicsError::InvalidState(format!(
                "pump frequency {} Hz must be finite and >= 0",
                self.pump_freq_hz
            )));
        }
        for (z, &x) in self.valve_opening.iter().enumerate() {
            if !(0.0..=1.0).contains(&x) {
                return Err(HydraulicsError::InvalidState(format!(
                    "zone {} valve opening {x} is not in [0, 1]",
                    z + 1
                )));
            }
        }
        Ok(())
    }
}

impl Default for NetworkState {
    /// Rated speed (50 Hz), every valve open.
    fn default() -> Self {
        Self::all_open(50.0)
    }
}

/// A solved operating point. Flows are positive in the branch's incidence direction.
#[derive(Clone, Debug, PartialEq)]
pub struct FlowSolution {
    /// Flow of every branch, m³/s.
    pub branch_flow_m3_per_s: Vec<f64>,
    /// Flow through each zone's FCU coil, m³/s, zone 1 first.
    pub fcu_flow_m3_per_s: [f64; N_ZONES],
    /// Pump flow, m³/s.
    pub pump_flow_m3_per_s: f64,
    /// Pump head from the curve at the operating flow and frequency, Pa.
    pub pump_head_pa: f64,
    /// Pressure of every node, Pa, relative to the ground node plus
    /// [`HydraulicParams::reference_pressure_pa`].
    pub node_pressure_pa: Vec<f64>,
    /// Newton iterations of the solve that produced this solution (0 for the trivial
    /// stopped-pump solution).
    pub iterations: u32,
    /// Residual of the pump-curve equation at the solution, kPa.
    pub pump_residual_kpa: f64,
    /// Last Newton flow update relative to the largest flow.
    pub max_rel_flow_change: f64,
}

impl FlowSolution {
    /// Flow of `branch` in m³/h.
    ///
    /// # Panics
    /// If `branch` is out of range.
    pub fn branch_flow_m3_per_h(&self, branch: usize) -> f64 {
        self.branch_flow_m3_per_s[branch] * 3600.0
    }

    /// Flow through zone `zone`'s coil in L/h (0-based zone).
    ///
    /// # Panics
    /// If `zone >= 7`.
    pub fn fcu_flow_l_per_h(&self, zone: usize) -> f64 {
        self.fcu_flow_m3_per_s[zone] * 3.6e6
    }
}

/// Errors of the pipe network: parsing, topology, parameters, state, and the solver.
#[derive(Debug, thiserror::Error)]
pub enum HydraulicsError {
    /// A CSV file is malformed; `line` and `column` are 1-based (column = field index).
    #[error("{file}: line {line}, column {column}: {msg}")]
    Parse {
        /// File name (`incidence.csv` or `pipes.csv`).
        file: String,
        /// 1-based line.
        line: usize,
        /// 1-based field.
        column: usize,
        /// What is wrong.
        msg: String,
    },
    /// The files parse but do not describe a usable network (a branch with two upstream
    /// ends, a node without branches, no pressure reference, a role branch that is missing).
    #[error("pipe network topology: {0}")]
    Topology(String),
    /// A parameter is out of range.
    #[error("hydraulic parameter `{param}`: {msg}")]
    InvalidParams {
        /// Field name in [`HydraulicParams`] (or `pump` for the [`PumpCurve`]).
        param: &'static str,
        /// What is wrong.
        msg: String,
    },
    /// A [`NetworkState`] is out of range (negative or non-finite frequency, opening outside
    /// [0, 1], fan level above 3).
    #[error("invalid network state: {0}")]
    InvalidState(String),
    /// Closed (isolated) valves cut these nodes off from the pressure reference, so their
    /// pressures are undetermined.
    #[error("closed valves cut nodes {nodes:?} off from the pressure reference")]
    Disconnected {
        /// The cut-off nodes.
        nodes: Vec<usize>,
    },
    /// The Newton Jacobian is numerically singular; `unknown` names the unknown whose pivot
    /// vanished (e.g. `flow of branch 4`, `pressure of node 12`).
    #[error("singular Jacobian at Newton iteration {iteration}: zero pivot for the {unknown}")]
    Singular {
        /// Newton iteration (1-based).
        iteration: u32,
        /// Which unknown.
        unknown: String,
    },
    /// The iterate became non-finite (NaN or infinite) or the line search found no step that
    /// reduces the residual.
    #[error("Newton solve broke down at iteration {iteration}: {msg}")]
    Diverged {
        /// Newton iteration (1-based).
        iteration: u32,
        /// What happened, naming the branch where known.
        msg: String,
    },
    /// Newton did not meet the tolerances within `iterations`; every residual is reported
    /// with where it is worst.
    #[error(
        "pipe network did not converge in {iterations} Newton iterations: pump-curve residual \
         {pump_residual_kpa:.3e} kPa (tolerance {tol_kpa:.1e}); worst energy residual \
         {max_branch_residual_kpa:.3e} kPa at branch {worst_branch}; worst continuity residual \
         {max_continuity_residual_m3_per_s:.3e} m³/s at node {worst_node}; relative flow change \
         {max_rel_flow_change:.3e} (tolerance {rel_flow_tol:.1e}), largest at branch \
         {worst_flow_branch}"
    )]
    NotConverged {
        /// Newton iterations done.
        iterations: u32,
        /// Residual of the pump-curve (pump branch energy) equation, kPa.
        pump_residual_kpa: f64,
        /// Largest energy-equation residual over all branches, kPa.
        max_branch_residual_kpa: f64,
        /// Where it is.
        worst_branch: usize,
        /// Largest continuity residual, m³/s.
        max_continuity_residual_m3_per_s: f64,
        /// Where it is.
        worst_node: usize,
        /// Last flow update relative to the largest flow.
        max_rel_flow_change: f64,
        /// Branch with the largest flow update.
        worst_flow_branch: usize,
        /// The residual tolerance used, kPa.
        tol_kpa: f64,
        /// The relative flow-change tolerance used.
        rel_flow_tol: f64,
    },
}
