//! The pipe network's graph and pipe data, parsed from the building's two topology CSV files.
//!
//! # File format (`data/building-2021-08/topology/`)
//!
//! * `incidence.csv`: one row per node, one column per branch; `1` where the node is the
//!   branch's upstream end, `-1` where it is the downstream end, empty (or `0`) otherwise.
//!   A column with a single entry is a branch with one end at the *ground* node, an implicit
//!   extra node whose pressure is fixed. In the shipped file that is branch 0, which only
//!   enters node 0: it is the connection of the expansion tank (the pressurisation point) to
//!   the loop. Summing all continuity equations shows that a branch to ground carries no flow
//!   as long as it is the only one, so branch 0 only pins the pressure level of the closed
//!   loop; this is also how the reference simulator treats it (its incidence matrix is the
//!   reduced one of a 22-node graph whose 22nd node is that reference).
//! * `pipes.csv`: five rows of one value per branch: inner diameter (m), cross-section (m²),
//!   length (m), a resistance the source calls the local resistance coefficient, and `pipe_z`.
//!   The fourth row is **not** a dimensionless ζ: the reference simulator
//!   (`zhongdy15/rl-spbs`, `SemiPhysBuildingSim.py`, `S_init[i][i] = pipe_local_s_init[i]`)
//!   uses it directly as the branch resistance S in Pa/(m³/h)², and the numbers agree: every
//!   plain pipe has S = ζ·ρ/(2A²)/3600² with ζ = 4.0 and ρ = 1000 kg/m³ exactly (e.g. DN20,
//!   A = 3.14e-4 m²: 1565.185), the coil branches carry 3697 or 18703 (ζ ≈ 9.4 / 47.8 on a
//!   DN20 section) and branch 1 carries 14.03 + 1000, the extra 1000 Pa/(m³/h)² being the heat
//!   pump's evaporator. The cross-sections were computed with π = 3.14, which is why the file's
//!   area and not π d²/4 is used. `pipe_z` is discussed in [`super::PipeZModel`].
//!
//! # Roles
//!
//! The files do not say which branch is the pump or which coil serves which zone; the
//! reference simulator hard-codes it by node number, and [`TopologyRoles::building_2021_08`]
//! records that convention (see there). [`Topology::from_csv`] applies it and checks that the
//! named branches exist.

use super::HydraulicsError;

/// File name used in parse errors for the incidence matrix.
pub const INCIDENCE_FILE: &str = "incidence.csv";
/// File name used in parse errors for the pipe data.
pub const PIPES_FILE: &str = "pipes.csv";

/// Number of zones (FCUs) of the control problem.
pub const N_ZONES: usize = 7;

/// Geometry and resistance data of one branch, as in `pipes.csv`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PipeSegment {
    /// Inner diameter, m.
    pub diameter_m: f64,
    /// Flow cross-section, m² (the file's value, computed by the source with π = 3.14).
    pub area_m2: f64,
    /// Pipe length, m (used for the friction term, see [`super::FrictionModel`]).
    pub length_m: f64,
    /// Lumped local (minor) resistance S in Pa/(m³/h)², the file's fourth row.
    pub local_resistance_pa_per_m3h2: f64,
    /// The file's undocumented fifth row, `pipe_z`, in metres of water (see [`super::PipeZModel`]).
    pub pipe_z_m: f64,
}

/// Which branches play which role, given by (upstream node, downstream node) pairs.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TopologyRoles {
    /// The circulating pump's branch: (suction node, discharge node).
    pub pump: (usize, usize),
    /// The coil branch of zone 1..7 (index 0..7): (supply node, return node).
    pub zone_coils: [(usize, usize); N_ZONES],
    /// Further coil branches that are in the network but not in the control problem.
    pub extra_coils: Vec<(usize, usize)>,
}

impl TopologyRoles {
    /// The convention of the reference simulator (`zhongdy15/rl-spbs`,
    /// `SemiPhysBuildingSim/SemiPhysBuildingSim.py`, `step()` and `simulator_initialize()`):
    ///
    /// * pump: the branch leaving node 1 (`A[1][k] == 1`, the valve loop uses
    ///   `A[1][j] == 1 and A[20][j] == -1`): node 1 (suction) → node 20 (discharge), branch 27;
    /// * coils: the branch from node `i` to node `i + 9` for `i = 3..=10`, assigned to FCU
    ///   `fcu_order[i - 3]` with `fcu_order = [7, 5, 2, 6, 4, 3, 0, 1]` (0-based FCU index,
    ///   FCU `k` serves room `k + 1`). That gives room 1: 9→18 (branch 20), room 2: 10→19
    ///   (14), room 3: 5→14 (24), room 4: 8→17 (21), room 5: 7→16 (22), room 6: 4→13 (4),
    ///   room 7: 6→15 (23), and an eighth coil, room 8: 3→12 (branch 7), which the 7-zone
    ///   problem does not control (the reference keeps its valve at 100 %).
    pub fn building_2021_08() -> Self {
        Self {
            pump: (1, 20),
            zone_coils: [
                (9, 18),
                (10, 19),
                (5, 14),
                (8, 17),
                (7, 16),
                (4, 13),
                (6, 15),
            ],
            extra_coils: vec![(3, 12)],
        }
    }
}

impl Default for TopologyRoles {
    fn default() -> Self {
        Self::building_2021_08()
    }
}

/// The pipe network: nodes, branches with their ends, pipe data and branch roles.
#[derive(Clone, Debug, PartialEq)]
pub struct Topology {
    n_nodes: usize,
    /// (upstream node, downstream node) of every branch; `None` = the ground (reference) node.
    ends: Vec<(Option<usize>, Option<usize>)>,
    pipes: Vec<PipeSegment>,
    pump_branch: usize,
    fcu_branch: [usize; N_ZONES],
    extra_coil_branches: Vec<usize>,
    ground_branches: Vec<usize>,
}

const EMBEDDED_INCIDENCE: &str =
    include_str!("../../../data/building-2021-08/topology/incidence.csv");
const EMBEDDED_PIPES: &str = include_str!("../../../data/building-2021-08/topology/pipes.csv");

impl Topology {
    /// Parse the two CSV texts with the shipped role convention
    /// ([`TopologyRoles::building_2021_08`]).
    pub fn from_csv(incidence_csv: &str, pipes_csv: &str) -> Result<Topology, HydraulicsError> {
        Self::from_csv_with_roles(incidence_csv, pipes_csv, &TopologyRoles::default())
    }

    /// Parse the two CSV texts and assign roles by (upstream, downstream) node pairs.
    pub fn from_csv_with_roles(
        incidence_csv: &str,
        pipes_csv: &str,
        roles: &TopologyRoles,
    ) -> Result<Topology, HydraulicsError> {
        let inc = parse_table(INCIDENCE_FILE, incidence_csv, true)?;
        let n_nodes = inc.len();
        if n_nodes == 0 {
            return Err(parse_err(INCIDENCE_FILE, 1, 1, "the file has no rows"));
        }
        let n_branches = inc[0].len();
        let mut ends: Vec<(Option<usize>, Option<usize>)> = vec![(None, None); n_branches];
        let mut node_degree = vec![0usize; n_nodes];
        for (node, row) in inc.iter().enumerate() {
            for (branch, cell) in row.iter().enumerate() {
                let v = match cell.value {
                    None => continue,
                    Some(v) => v,
                };
                let slot = if v == 1.0 {
                    &mut ends[branch].0
                } else if v == -1.0 {
                    &mut ends[branch].1
                } else if v == 0.0 {
                    continue;
                } else {
                    return Err(parse_err(
                        INCIDENCE_FILE,
                        cell.line,
                        cell.column,
                        &format!("expected 1, -1 or empty, found {v}"),
                    ));
                };
                if let Some(other) = *slot {
                    let which = if v == 1.0 { "upstream" } else { "downstream" };
                    return Err(HydraulicsError::Topology(format!(
                        "branch {branch} has two {which} ends (nodes {other} and {node}); \
                         {INCIDENCE_FILE} line {}, column {}",
                        cell.line, cell.column
                    )));
                }
                *slot = Some(node);
                node_degree[node] += 1;
            }
        }
        let mut ground_branches = Vec::new();
        for (b, e) in ends.iter().enumerate() {
            match e {
                (None, None) => {
                    return Err(HydraulicsError::Topology(format!(
                        "branch {b} (column {}) has no end in {INCIDENCE_FILE}",
                        b + 1
                    )))
                }
                (Some(u), Some(d)) if u == d => {
                    return Err(HydraulicsError::Topology(format!(
                        "branch {b} starts and ends at node {u}"
                    )))
                }
                (None, _) | (_, None) => ground_branches.push(b),
                _ => {}
            }
        }
        if let Some(node) = node_degree.iter().position(|&d| d == 0) {
            return Err(HydraulicsError::Topology(format!(
                "node {node} (line {}) touches no branch",
                node + 1
            )));
        }
        if ground_branches.is_empty() {
            return Err(HydraulicsError::Topology(
                "no branch with a single end: the network has no pressure reference \
                 (expansion-tank connection)"
                    .into(),
            ));
        }
        let pipes = parse_pipes(pipes_csv, n_branches)?;

        let mut topo = Topology {
            n_nodes,
            ends,
            pipes,
            pump_branch: 0,
            fcu_branch: [0; N_ZONES],
            extra_coil_branches: Vec::new(),
            ground_branches,
        };
        if let Some(nodes) = topo.unreachable_nodes(|_| true) {
            return Err(HydraulicsError::Topology(format!(
                "nodes {nodes:?} are not connected to the pressure reference"
            )));
        }
        topo.pump_branch = topo.find_branch(roles.pump, "pump")?;
        for (z, &pair) in roles.zone_coils.iter().enumerate() {
            topo.fcu_branch[z] = topo.find_branch(pair, &format!("zone {} coil", z + 1))?;
        }
        for &pair in &roles.extra_coils {
            let b = topo.find_branch(pair, "extra coil")?;
            topo.extra_coil_branches.push(b);
        }
        let mut used: Vec<usize> = vec![topo.pump_branch];
        used.extend_from_slice(&topo.fcu_branch);
        used.extend_from_slice(&topo.extra_coil_branches);
        for (i, b) in used.iter().enumerate() {
            if used[..i].contains(b) {
                return Err(HydraulicsError::Topology(format!(
                    "branch {b} is given two roles"
                )));
            }
            if topo.ground_branches.contains(b) {
                return Err(HydraulicsError::Topology(format!(
                    "branch {b} has a role but only one end"
                )));
            }
        }
        Ok(topo)
    }

    /// The shipped topology of the 2021-08 building (embedded at compile time).
    ///
    /// # Panics
    /// Never for the shipped files (a unit test parses them); only if the embedded data were
    /// edited into an invalid state.
    pub fn embedded() -> Topology {
        match Self::from_csv(EMBEDDED_INCIDENCE, EMBEDDED_PIPES) {
            Ok(t) => t,
            Err(e) => panic!("the embedded topology files do not parse: {e}"),
        }
    }

    /// The embedded CSV texts (incidence, pipes), e.g. for writing them out.
    pub fn embedded_csv() -> (&'static str, &'static str) {
        (EMBEDDED_INCIDENCE, EMBEDDED_PIPES)
    }

    /// Number of nodes (rows of the incidence matrix; the ground node is not counted).
    pub fn n_nodes(&self) -> usize {
        self.n_nodes
    }

    /// Number of branches (columns of the incidence matrix).
    pub fn n_branches(&self) -> usize {
        self.ends.len()
    }

    /// The coil branch of zone `zone` (0-based: zone 0 is room 1).
    ///
    /// # Panics
    /// If `zone >= 7`.
    pub fn fcu_branch(&self, zone: usize) -> usize {
        self.fcu_branch[zone]
    }

    /// All seven zone coil branches, zone 1 first.
    pub fn fcu_branches(&self) -> &[usize; N_ZONES] {
        &self.fcu_branch
    }

    /// The circulating pump's branch.
    pub fn pump_branch(&self) -> usize {
        self.pump_branch
    }

    /// Coil branches outside the control problem (the shipped network: room 8's coil).
    pub fn extra_coil_branches(&self) -> &[usize] {
        &self.extra_coil_branches
    }

    /// Branches with one end at the ground (pressure reference) node.
    pub fn ground_branches(&self) -> &[usize] {
        &self.ground_branches
    }

    /// (upstream node, downstream node) of `branch`; `None` is the ground node.
    ///
    /// # Panics
    /// If `branch >= n_branches()`.
    pub fn branch_ends(&self, branch: usize) -> (Option<usize>, Option<usize>) {
        self.ends[branch]
    }

    /// Entry of the incidence matrix: 1 upstream end, -1 downstream end, 0 otherwise.
    ///
    /// # Panics
    /// If `branch >= n_branches()`.
    pub fn incidence(&self, node: usize, branch: usize) -> i8 {
        match self.ends[branch] {
            (Some(u), _) if u == node => 1,
            (_, Some(d)) if d == node => -1,
            _ => 0,
        }
    }

    /// Pipe data of `branch`.
    ///
    /// # Panics
    /// If `branch >= n_branches()`.
    pub fn pipe(&self, branch: usize) -> &PipeSegment {
        &self.pipes[branch]
    }

    /// Exchange the pipe data (all five rows) of two branches: a repair for data whose
    /// columns are out of order (see [`super::HydraulicParams::pipe_data_swaps`]).
    pub fn swap_pipe_data(&mut self, a: usize, b: usize) -> Result<(), HydraulicsError> {
        let n = self.n_branches();
        if a >= n || b >= n {
            return Err(HydraulicsError::Topology(format!(
                "cannot swap pipe data of branches {a} and {b}: there are {n} branches"
            )));
        }
        self.pipes.swap(a, b);
        Ok(())
    }

    /// Nodes not connected to the ground through branches for which `usable` is true, or
    /// `None` if every node is connected.
    pub(crate) fn unreachable_nodes(&self, usable: impl Fn(usize) -> bool) -> Option<Vec<usize>> {
        // Union-find over nodes plus the ground node (index n_nodes).
        let g = self.n_nodes;
        let mut parent: Vec<usize> = (0..=g).collect();
        fn root(parent: &mut [usize], mut i: usize) -> usize {
            while parent[i] != i {
                parent[i] = parent[parent[i]];
                i = parent[i];
            }
            i
        }
        for (b, &(u, d)) in self.ends.iter().enumerate() {
            if !usable(b) {
                continue;
            }
            let ru = root(&mut parent, u.unwrap_or(g));
            let rd = root(&mut parent, d.unwrap_or(g));
            parent[ru] = rd;
        }
        let rg = root(&mut parent, g);
        let lost: Vec<usize> = (0..g).filter(|&i| root(&mut parent, i) != rg).collect();
        if lost.is_empty() {
            None
        } else {
            Some(lost)
        }
    }

    fn find_branch(
        &self,
        (from, to): (usize, usize),
        what: &str,
    ) -> Result<usize, HydraulicsError> {
        let hits: Vec<usize> = self
            .ends
            .iter()
            .enumerate()
            .filter(|(_, e)| **e == (Some(from), Some(to)))
            .map(|(b, _)| b)
            .collect();
        match hits.as_slice() {
            [b] => Ok(*b),
            [] => Err(HydraulicsError::Topology(format!(
                "no branch from node {from} to node {to} (the {what})"
            ))),
            many => Err(HydraulicsError::Topology(format!(
                "several branches from node {from} to node {to} (the {what}): {many:?}"
            ))),
        }
    }
}

/// One parsed CSV cell with its 1-based position.
struct Cell {
    value: Option<f64>,
    line: usize,
    column: usize,
}

fn parse_err(file: &str, line: usize, column: usize, msg: &str) -> HydraulicsError {
    HydraulicsError::Parse {
        file: file.to_string(),
        line,
        column,
        msg: msg.to_string(),
    }
}

/// Split a CSV text into rows of numeric cells; all rows must have the first row's length.
/// Empty cells are allowed only when `allow_empty`. Trailing blank lines are ignored.
fn parse_table(
    file: &str,
    text: &str,
    allow_empty: bool,
) -> Result<Vec<Vec<Cell>>, HydraulicsError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let lines: Vec<&str> = text.lines().collect();
    let last = lines
        .iter()
        .rposition(|l| !l.trim().is_empty())
        .map_or(0, |i| i + 1);
    let mut rows: Vec<Vec<Cell>> = Vec::with_capacity(last);
    let mut width: Option<usize> = None;
    for (i, raw) in lines[..last].iter().enumerate() {
        let line = i + 1;
        if raw.trim().is_empty() {
            return Err(parse_err(file, line, 1, "blank line inside the table"));
        }
        let fields: Vec<&str> = raw.split(',').collect();
        if let Some(w) = width {
            if fields.len() != w {
                let column = fields.len().min(w) + 1;
                return Err(parse_err(
                    file,
                    line,
                    column,
                    &format!("expected {w} fields, found {}", fields.len()),
                ));
            }
        } else {
            width = Some(fields.len());
        }
        let mut row = Vec::with_capacity(fields.len());
        for (j, f) in fields.iter().enumerate() {
            let column = j + 1;
            let t = f.trim();
            let value = if t.is_empty() {
                if !allow_empty {
                    return Err(parse_err(file, line, column, "empty field"));
                }
                None
            } else {
                match t.parse::<f64>() {
                    Ok(v) if v.is_finite() => Some(v),
                    Ok(_) => {
                        return Err(parse_err(
                            file,
                            line,
                            column,
                            &format!("non-finite number {t:?}"),
                        ))
                    }
                    Err(_) => {
                        return Err(parse_err(
                            file,
                            line,
                            column,
                            &format!("not a number: {t:?}"),
                        ))
                    }
                }
            };
            row.push(Cell {
                value,
                line,
                column,
            });
        }
        rows.push(row);
    }
    Ok(rows)
}

fn parse_pipes(text: &str, n_branches: usize) -> Result<Vec<PipeSegment>, HydraulicsError> {
    let rows = parse_table(PIPES_FILE, text, false)?;
    if rows.len() != 5 {
        return Err(parse_err(
            PIPES_FILE,
            rows.len().min(5) + 1,
            1,
            &format!(
                "expected 5 rows (diameter, area, length, local resistance, pipe_z), found {}",
                rows.len()
            ),
        ));
    }
    if rows[0].len() != n_branches {
        return Err(parse_err(
            PIPES_FILE,
            1,
            rows[0].len().min(n_branches) + 1,
            &format!(
                "expected {n_branches} fields (one per branch of {INCIDENCE_FILE}), found {}",
                rows[0].len()
            ),
        ));
    }
    let get =
        |r: usize, b: usize, what: &str, min: f64, strict: bool| -> Result<f64, HydraulicsError> {
            let c = &rows[r][b];
            let v = c.value.unwrap_or(f64::NAN);
            let ok = if strict { v > min } else { v >= min };
            if ok {
                Ok(v)
            } else {
                let rel = if strict { ">" } else { ">=" };
                Err(parse_err(
                    PIPES_FILE,
                    c.line,
                    c.column,
                    &format!("{what} must be {rel} {min}, found {v}"),
                ))
            }
        };
    let mut pipes = Vec::with_capacity(n_branches);
    for (b, area_cell) in rows[1].iter().enumerate() {
        let diameter_m = get(0, b, "diameter", 0.0, true)?;
        let area_m2 = get(1, b, "area", 0.0, true)?;
        let length_m = get(2, b, "length", 0.0, false)?;
        let local = get(3, b, "local resistance", 0.0, false)?;
        let pipe_z_m = get(4, b, "pipe_z", f64::NEG_INFINITY, false)?;
        let circle = std::f64::consts::PI * diameter_m * diameter_m / 4.0;
        if (area_m2 / circle - 1.0).abs() > 0.02 {
            return Err(parse_err(
                PIPES_FILE,
                area_cell.line,
                area_cell.column,
                &format!("area {area_m2} m² does not match diameter {diameter_m} m (π d²/4 = {circle:.6})"),
            ));
        }
        pipes.push(PipeSegment {
            diameter_m,
            area_m2,
            length_m,
            local_resistance_pa_per_m3h2: local,
            pipe_z_m,
        });
    }
    Ok(pipes)
}
