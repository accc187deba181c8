//! Water-side energy transport through the pipe network, in flow order.
//!
//! Pipes are adiabatic; the plant restores the supply temperature. The loop is opened at
//! the pump branch (pump and plant sit in series on the same path, so where exactly the
//! plant is on that path does not change any temperature): its discharge node is fed at the
//! supply temperature, and nodes are visited in topological order of the directed flow
//! graph. Each node's temperature is the flow-weighted mix of its inflows (perfect mixing);
//! each branch adds its heat (a coil's, or nothing) to the water it carries. The return
//! temperature is that of the pump's suction node. Heat taken up by the water at the plant
//! then equals the sum of the coil heats exactly (up to rounding), which a test checks.

use std::sync::Arc;

use crate::fcu::WATER_RHO_CP_J_PER_M3K;
use crate::hydraulics::Topology;

/// Flows below this, m³/s (0.0036 L/h), carry no heat and impose no order.
const MIN_FLOW_M3_PER_S: f64 = 1e-9;

/// The flow-ordered traversal for one hydraulic solution (immutable; shared between the
/// states that produced it).
#[derive(Clone, Debug, Default)]
pub struct FlowPlan {
    /// Node fed at the supply temperature (pump discharge); `None` when nothing flows.
    source: Option<usize>,
    /// Pump suction node (return temperature).
    return_node: usize,
    /// Nodes in topological order, source first.
    order: Vec<usize>,
    /// For each node, its inflow edges (index into `edges`).
    inflows: Vec<Vec<usize>>,
    /// For each node, its outflow edges.
    outflows: Vec<Vec<usize>>,
    /// Directed edges: (branch, from node, to node, |flow| m³/s).
    edges: Vec<(usize, usize, usize, f64)>,
    /// Pump flow, m³/s.
    pump_flow_m3_per_s: f64,
}

/// A [`FlowPlan`] with the scratch space to propagate temperatures through it.
#[derive(Clone, Debug, Default)]
pub struct WaterLoop {
    plan: Arc<FlowPlan>,
    /// Node temperatures and edge outlet temperatures of the last propagation.
    node_c: Vec<f64>,
    edge_out_c: Vec<f64>,
}

/// Why the flow graph cannot be traversed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WaterLoopError {
    /// The flows (without the pump branch) contain a directed cycle, so no flow order
    /// exists: a circulation that the adiabatic-pipe model cannot assign temperatures to.
    #[error("the solved flows contain a circulation through nodes {nodes:?} that does not pass the pump: no flow order for the water temperatures")]
    Cycle { nodes: Vec<usize> },
}

impl FlowPlan {
    /// Build the traversal for signed branch flows (positive in the incidence direction).
    pub fn new(
        topology: &Topology,
        branch_flow_m3_per_s: &[f64],
    ) -> Result<FlowPlan, WaterLoopError> {
        let n = topology.n_nodes();
        let pump = topology.pump_branch();
        let q_pump = branch_flow_m3_per_s[pump];
        let (pu, pd) = topology.branch_ends(pump);
        let mut lp = FlowPlan {
            inflows: vec![Vec::new(); n],
            outflows: vec![Vec::new(); n],
            ..Default::default()
        };
        if q_pump.abs() < MIN_FLOW_M3_PER_S {
            return Ok(lp);
        }
        let (Some(pu), Some(pd)) = (pu, pd) else {
            return Ok(lp);
        };
        let (suction, discharge) = if q_pump > 0.0 { (pu, pd) } else { (pd, pu) };
        lp.source = Some(discharge);
        lp.return_node = suction;
        lp.pump_flow_m3_per_s = q_pump.abs();
        for (b, &q) in branch_flow_m3_per_s.iter().enumerate() {
            if b == pump || q.abs() < MIN_FLOW_M3_PER_S {
                continue;
            }
            let (Some(u), Some(d)) = topology.branch_ends(b) else {
                continue; // a branch to the pressure reference carries no circulating flow
            };
            let (from, to) = if q > 0.0 { (u, d) } else { (d, u) };
            let e = lp.edges.len();
            lp.edges.push((b, from, to, q.abs()));
            lp.outflows[from].push(e);
            lp.inflows[to].push(e);
        }
        // Kahn's algorithm from the discharge node.
        let mut indegree: Vec<usize> = lp.inflows.iter().map(|v| v.len()).collect();
        let mut stack = vec![discharge];
        let mut seen = vec![false; n];
        while let Some(node) = stack.pop() {
            if seen[node] {
                continue;
            }
            seen[node] = true;
            lp.order.push(node);
            for &e in &lp.outflows[node] {
                let to = lp.edges[e].2;
                indegree[to] -= 1;
                if indegree[to] == 0 {
                    stack.push(to);
                }
            }
        }
        let stuck: Vec<usize> = (0..n)
            .filter(|&v| !seen[v] && !lp.inflows[v].is_empty())
            .collect();
        if !stuck.is_empty() {
            return Err(WaterLoopError::Cycle { nodes: stuck });
        }
        Ok(lp)
    }

    /// Pump flow, m³/s (0 when stopped).
    pub fn pump_flow_m3_per_s(&self) -> f64 {
        self.pump_flow_m3_per_s
    }
}

impl WaterLoop {
    /// Build the traversal for signed branch flows (positive in the incidence direction).
    pub fn new(
        topology: &Topology,
        branch_flow_m3_per_s: &[f64],
    ) -> Result<WaterLoop, WaterLoopError> {
        let mut w = WaterLoop::default();
        w.set_plan(Arc::new(FlowPlan::new(topology, branch_flow_m3_per_s)?));
        Ok(w)
    }

    /// Switch to another plan, reusing the scratch space.
    pub fn set_plan(&mut self, plan: Arc<FlowPlan>) {
        self.node_c.resize(plan.inflows.len(), 0.0);
        self.edge_out_c.resize(plan.edges.len(), 0.0);
        self.plan = plan;
    }

    /// Become a copy of `other`, reusing this loop's buffers (no allocation once their
    /// sizes match: environment snapshots restore through this).
    pub fn copy_from(&mut self, other: &WaterLoop) {
        self.plan = other.plan.clone();
        self.node_c.clone_from(&other.node_c);
        self.edge_out_c.clone_from(&other.edge_out_c);
    }

    /// Pump flow, m³/s (0 when stopped).
    pub fn pump_flow_m3_per_s(&self) -> f64 {
        self.plan.pump_flow_m3_per_s
    }

    /// Propagate the supply temperature through the network. `heat_w(branch, t_in, flow)`
    /// returns the heat the branch adds to its water (W; a coil's heat, 0 for a pipe); it
    /// is called once per flowing branch in flow order. Returns the return temperature.
    pub fn propagate(
        &mut self,
        supply_c: f64,
        mut heat_w: impl FnMut(usize, f64, f64) -> f64,
    ) -> f64 {
        let plan = &*self.plan;
        let Some(source) = plan.source else {
            return supply_c;
        };
        for &node in &plan.order {
            let t = if node == source {
                supply_c
            } else {
                let mut q_sum = 0.0;
                let mut qt_sum = 0.0;
                for &e in &plan.inflows[node] {
                    let q = plan.edges[e].3;
                    q_sum += q;
                    qt_sum += q * self.edge_out_c[e];
                }
                if q_sum > 0.0 {
                    qt_sum / q_sum
                } else {
                    supply_c
                }
            };
            self.node_c[node] = t;
            for &e in &plan.outflows[node] {
                let (b, _, _, q) = plan.edges[e];
                let heat = heat_w(b, t, q);
                self.edge_out_c[e] = t + heat / (WATER_RHO_CP_J_PER_M3K * q);
            }
        }
        self.node_c[plan.return_node]
    }

    /// Node temperatures of the last propagation, °C.
    pub fn node_temperatures_c(&self) -> &[f64] {
        &self.node_c
    }
}
