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

use crate::fcu::WATER_RHO_CP_J_PER_M3K;
use crate::hydraulics::Topology;

/// Flows below this, m³/s (0.0036 L/h), carry no heat and impose no order.
const MIN_FLOW_M3_PER_S: f64 = 1e-9;

/// The flow-ordered traversal for one hydraulic solution (immutable once built).
///
/// Compact and flat (index arrays of `u32`, no nested vectors: at most 0.8 kB for the shipped
/// network, in two allocations). A building switches plans whenever its valve pattern
/// changes, and copies the plan into its own [`WaterLoop`] rather than holding the cached
/// one: environments stepped on different cores then never write a cache line that another
/// core reads, as they did when each switch cloned a shared `Arc` (its count is written).
#[derive(Clone, Debug, Default)]
pub struct FlowPlan {
    /// Node fed at the supply temperature (pump discharge); `None` when nothing flows.
    source: Option<usize>,
    /// Pump suction node (return temperature).
    return_node: usize,
    /// Pump flow, m³/s.
    pump_flow_m3_per_s: f64,
    /// Every index array, one after the other (see [`Spans`]).
    index: Vec<u32>,
    spans: Spans,
    /// |flow| of each directed edge, m³/s.
    edge_flow: Vec<f64>,
}

/// Where each array lies in [`FlowPlan::index`]. Edges are the flowing branches (pump
/// excepted) in branch order, directed with their flow; a node's inflow and outflow edges
/// are listed in edge order.
#[derive(Clone, Copy, Debug, Default)]
struct Spans {
    /// Nodes in topological order, source first.
    order: (usize, usize),
    /// n + 1 offsets: node `v`'s inflow edges are `inflow[in_at[v]..in_at[v + 1]]`.
    in_at: (usize, usize),
    inflow: (usize, usize),
    /// Likewise for outflow edges.
    out_at: (usize, usize),
    outflow: (usize, usize),
    /// Each edge's branch.
    edge_branch: (usize, usize),
}

/// A [`FlowPlan`] with the scratch space to propagate temperatures through it.
#[derive(Clone, Debug, Default)]
pub struct WaterLoop {
    plan: FlowPlan,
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
    /// The plan indexes nodes and branches with `u32`.
    #[error("a pipe network of {nodes} nodes and {branches} branches: at most 2^32 - 2 of each")]
    TooLarge { nodes: usize, branches: usize },
}

/// `v` (a node, a branch or an edge: [`FlowPlan::new`] has checked that they fit) as an
/// index entry.
fn idx(v: usize) -> u32 {
    v as u32
}

impl FlowPlan {
    /// Build the traversal for signed branch flows (positive in the incidence direction).
    pub fn new(
        topology: &Topology,
        branch_flow_m3_per_s: &[f64],
    ) -> Result<FlowPlan, WaterLoopError> {
        let n = topology.n_nodes();
        let branches = branch_flow_m3_per_s.len();
        if n >= u32::MAX as usize || branches >= u32::MAX as usize {
            return Err(WaterLoopError::TooLarge { nodes: n, branches });
        }
        let pump = topology.pump_branch();
        let q_pump = branch_flow_m3_per_s[pump];
        let (pu, pd) = topology.branch_ends(pump);
        let mut lp = FlowPlan::default();
        // Edges: (branch, from, to), with their flows.
        let mut edges: Vec<(usize, usize, usize)> = Vec::new();
        let mut source = None;
        let mut return_node = 0;
        if q_pump.abs() >= MIN_FLOW_M3_PER_S {
            if let (Some(pu), Some(pd)) = (pu, pd) {
                let (suction, discharge) = if q_pump > 0.0 { (pu, pd) } else { (pd, pu) };
                source = Some(discharge);
                return_node = suction;
                lp.pump_flow_m3_per_s = q_pump.abs();
                for (b, &q) in branch_flow_m3_per_s.iter().enumerate() {
                    if b == pump || q.abs() < MIN_FLOW_M3_PER_S {
                        continue;
                    }
                    let (Some(u), Some(d)) = topology.branch_ends(b) else {
                        continue; // a branch to the pressure reference carries no circulating flow
                    };
                    let (from, to) = if q > 0.0 { (u, d) } else { (d, u) };
                    edges.push((b, from, to));
                    lp.edge_flow.push(q.abs());
                }
            }
        }
        // Inflow and outflow lists (CSR), each node's in edge order.
        let csr = |end: fn(&(usize, usize, usize)) -> usize| {
            let mut at = vec![0u32; n + 1];
            for e in &edges {
                at[end(e) + 1] += 1;
            }
            for v in 0..n {
                at[v + 1] += at[v];
            }
            let mut fill: Vec<u32> = at[..n].to_vec();
            let mut list = vec![0u32; edges.len()];
            for (k, e) in edges.iter().enumerate() {
                let v = end(e);
                list[fill[v] as usize] = idx(k);
                fill[v] += 1;
            }
            (at, list)
        };
        let (in_at, inflow) = csr(|e| e.2);
        let (out_at, outflow) = csr(|e| e.1);
        // Kahn's algorithm from the discharge node.
        let mut order = Vec::new();
        if let Some(discharge) = source {
            let mut indegree: Vec<u32> = (0..n).map(|v| in_at[v + 1] - in_at[v]).collect();
            let mut stack = vec![discharge];
            let mut seen = vec![false; n];
            while let Some(node) = stack.pop() {
                if seen[node] {
                    continue;
                }
                seen[node] = true;
                order.push(idx(node));
                for &e in &outflow[out_at[node] as usize..out_at[node + 1] as usize] {
                    let to = edges[e as usize].2;
                    indegree[to] -= 1;
                    if indegree[to] == 0 {
                        stack.push(to);
                    }
                }
            }
            let stuck: Vec<usize> = (0..n)
                .filter(|&v| !seen[v] && in_at[v + 1] > in_at[v])
                .collect();
            if !stuck.is_empty() {
                return Err(WaterLoopError::Cycle { nodes: stuck });
            }
        }
        lp.source = source;
        lp.return_node = return_node;
        let mut push = |part: &[u32]| {
            let start = lp.index.len();
            lp.index.extend_from_slice(part);
            (start, lp.index.len())
        };
        let edge_branch: Vec<u32> = edges.iter().map(|e| idx(e.0)).collect();
        lp.spans = Spans {
            order: push(&order),
            in_at: push(&in_at),
            inflow: push(&inflow),
            out_at: push(&out_at),
            outflow: push(&outflow),
            edge_branch: push(&edge_branch),
        };
        Ok(lp)
    }

    /// Pump flow, m³/s (0 when stopped).
    pub fn pump_flow_m3_per_s(&self) -> f64 {
        self.pump_flow_m3_per_s
    }

    fn part(&self, (start, end): (usize, usize)) -> &[u32] {
        &self.index[start..end]
    }

    /// Become a copy of `other`, reusing this plan's buffers.
    fn copy_from(&mut self, other: &FlowPlan) {
        self.source = other.source;
        self.return_node = other.return_node;
        self.pump_flow_m3_per_s = other.pump_flow_m3_per_s;
        self.index.clone_from(&other.index);
        self.spans = other.spans;
        self.edge_flow.clone_from(&other.edge_flow);
    }

    /// Nodes in the network the plan was built for.
    fn n_nodes(&self) -> usize {
        self.part(self.spans.in_at).len().saturating_sub(1)
    }
}

impl WaterLoop {
    /// Build the traversal for signed branch flows (positive in the incidence direction).
    pub fn new(
        topology: &Topology,
        branch_flow_m3_per_s: &[f64],
    ) -> Result<WaterLoop, WaterLoopError> {
        let mut w = WaterLoop::default();
        w.set_plan(&FlowPlan::new(topology, branch_flow_m3_per_s)?);
        Ok(w)
    }

    /// Switch to (a copy of) another plan, reusing the buffers.
    pub fn set_plan(&mut self, plan: &FlowPlan) {
        self.plan.copy_from(plan);
        self.node_c.resize(plan.n_nodes(), 0.0);
        self.edge_out_c.resize(plan.edge_flow.len(), 0.0);
    }

    /// Become a copy of `other`, reusing this loop's buffers (no allocation once their
    /// sizes match: environment snapshots restore through this).
    pub fn copy_from(&mut self, other: &WaterLoop) {
        self.plan.copy_from(&other.plan);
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
        let plan = &self.plan;
        let Some(source) = plan.source else {
            return supply_c;
        };
        let (in_at, inflow) = (plan.part(plan.spans.in_at), plan.part(plan.spans.inflow));
        let (out_at, outflow) = (plan.part(plan.spans.out_at), plan.part(plan.spans.outflow));
        let branch = plan.part(plan.spans.edge_branch);
        let flow = &plan.edge_flow[..];
        for &node in plan.part(plan.spans.order) {
            let node = node as usize;
            let t = if node == source {
                supply_c
            } else {
                let mut q_sum = 0.0;
                let mut qt_sum = 0.0;
                for &e in &inflow[in_at[node] as usize..in_at[node + 1] as usize] {
                    let q = flow[e as usize];
                    q_sum += q;
                    qt_sum += q * self.edge_out_c[e as usize];
                }
                if q_sum > 0.0 {
                    qt_sum / q_sum
                } else {
                    supply_c
                }
            };
            self.node_c[node] = t;
            for &e in &outflow[out_at[node] as usize..out_at[node + 1] as usize] {
                let (b, q) = (branch[e as usize] as usize, flow[e as usize]);
                let heat = heat_w(b, t, q);
                self.edge_out_c[e as usize] = t + heat / (WATER_RHO_CP_J_PER_M3K * q);
            }
        }
        self.node_c[plan.return_node]
    }

    /// Node temperatures of the last propagation, °C.
    pub fn node_temperatures_c(&self) -> &[f64] {
        &self.node_c
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::building::{hydraulic_params, pump_curve};
    use crate::hydraulics::{NetworkState, PipeNetwork};
    use hvacrl_config::Config;

    /// Every on/off valve pattern's plan, checked against its flows: the edges are exactly
    /// the flowing branches but the pump's, in branch order; each node's inflow and
    /// outflow lists are its edges in edge order; the order is topological; and a loop
    /// that adds no heat carries the supply temperature everywhere.
    #[test]
    fn plans_list_every_flowing_branch_in_flow_order() {
        let cfg = Config::defaults();
        let params = hydraulic_params(&cfg);
        let topology = Topology::embedded();
        let mut network = PipeNetwork::new(topology.clone(), pump_curve(&cfg), &params).unwrap();
        let mut water = WaterLoop::default();
        for pattern in 1u32..128 {
            let levels: [u8; 7] =
                std::array::from_fn(|z| if pattern >> z & 1 == 1 { 3 } else { 0 });
            let state = NetworkState::from_fan_levels(cfg.pump.freq_hz, &levels, &params).unwrap();
            let flow = network
                .solve_cold(&state)
                .unwrap()
                .branch_flow_m3_per_s
                .clone();
            let plan = FlowPlan::new(&topology, &flow).unwrap();
            let pump = topology.pump_branch();
            let expect: Vec<(usize, usize, usize, f64)> = (0..flow.len())
                .filter(|&b| b != pump && flow[b].abs() >= MIN_FLOW_M3_PER_S)
                .filter_map(|b| match topology.branch_ends(b) {
                    (Some(u), Some(d)) if flow[b] > 0.0 => Some((b, u, d, flow[b])),
                    (Some(u), Some(d)) => Some((b, d, u, -flow[b])),
                    _ => None,
                })
                .collect();
            let branch = plan.part(plan.spans.edge_branch);
            assert_eq!(branch.len(), expect.len(), "{levels:?}");
            let n = topology.n_nodes();
            let (in_at, inflow) = (plan.part(plan.spans.in_at), plan.part(plan.spans.inflow));
            let (out_at, outflow) = (plan.part(plan.spans.out_at), plan.part(plan.spans.outflow));
            for (e, &(b, from, to, q)) in expect.iter().enumerate() {
                assert_eq!(branch[e] as usize, b);
                assert_eq!(plan.edge_flow[e], q);
                assert!(inflow[in_at[to] as usize..in_at[to + 1] as usize].contains(&(e as u32)));
                assert!(
                    outflow[out_at[from] as usize..out_at[from + 1] as usize].contains(&(e as u32))
                );
            }
            for v in 0..n {
                for list in [
                    &inflow[in_at[v] as usize..in_at[v + 1] as usize],
                    &outflow[out_at[v] as usize..out_at[v + 1] as usize],
                ] {
                    assert!(list.windows(2).all(|w| w[0] < w[1]), "node {v}: {list:?}");
                }
            }
            let order: Vec<usize> = plan
                .part(plan.spans.order)
                .iter()
                .map(|&v| v as usize)
                .collect();
            let rank = |v: usize| order.iter().position(|&o| o == v);
            for &(_, from, to, _) in &expect {
                assert!(
                    rank(from).unwrap() < rank(to).unwrap(),
                    "{levels:?}: {from} -> {to}"
                );
            }
            water.set_plan(&plan);
            let ret = water.propagate(7.5, |_, _, _| 0.0);
            // Mixing equal temperatures rounds in the last place.
            let near = |t: f64| (t - 7.5).abs() < 1e-12;
            assert!(near(ret), "{levels:?}: {ret}");
            assert!(order.iter().all(|&v| near(water.node_temperatures_c()[v])));
        }
    }
}
