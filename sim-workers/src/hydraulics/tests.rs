use super::*;

const RATED_FCU_L_PER_H: f64 = 907.0;

fn network(params: &HydraulicParams) -> PipeNetwork {
    PipeNetwork::new(Topology::embedded(), PumpCurve::default(), params).unwrap()
}

fn default_network() -> PipeNetwork {
    network(&HydraulicParams::default())
}

fn with_closed(freq: f64, closed: &[usize]) -> NetworkState {
    let mut s = NetworkState::all_open(freq);
    for &z in closed {
        s.valve_opening[z] = 0.0;
    }
    s
}

fn only_open(freq: f64, open: &[usize]) -> NetworkState {
    let mut s = NetworkState {
        pump_freq_hz: freq,
        valve_opening: [0.0; N_ZONES],
    };
    for &z in open {
        s.valve_opening[z] = 1.0;
    }
    s
}

/// Pressure at a branch end in Pa (the ground node is at the reference pressure).
fn end_pressure(net: &PipeNetwork, sol: &FlowSolution, node: Option<usize>) -> f64 {
    node.map_or(net.params().reference_pressure_pa, |i| {
        sol.node_pressure_pa[i]
    })
}

/// Every check of the solved equations: continuity, branch laws, the pump on its curve.
fn check_solution(net: &PipeNetwork, sol: &FlowSolution, state: &NetworkState) {
    let topo = net.topology();
    // Continuity at every node, relative to the flow through the node.
    for node in 0..topo.n_nodes() {
        let mut sum = 0.0;
        let mut through = 0.0;
        for b in 0..topo.n_branches() {
            let a = f64::from(topo.incidence(node, b));
            sum += a * sol.branch_flow_m3_per_s[b];
            through += (a * sol.branch_flow_m3_per_s[b]).abs();
        }
        let scale = through.max(1e-6 * sol.pump_flow_m3_per_s.abs()).max(1e-15);
        assert!(
            sum.abs() <= 1e-9 * scale,
            "node {node}: imbalance {sum:e} m³/s of {through:e}"
        );
    }
    // Branch laws: p_u − p_d + H − Z = S·G·|G| (G in m³/h), isolated branches carry nothing.
    for b in 0..topo.n_branches() {
        let (u, d) = topo.branch_ends(b);
        let g = sol.branch_flow_m3_per_h(b);
        match net.resistance_pa_per_m3h2(b) {
            None => assert_eq!(sol.branch_flow_m3_per_s[b], 0.0, "isolated branch {b}"),
            Some(s) => {
                let head = if b == topo.pump_branch() {
                    net.pump().head_pa(g, state.pump_freq_hz)
                } else {
                    0.0
                };
                let lhs = end_pressure(net, sol, u) - end_pressure(net, sol, d) + head
                    - net.fixed_head_pa(b);
                let loss = s * g * g.abs();
                assert!(
                    (lhs - loss).abs() <= 1.0,
                    "branch {b}: driving {lhs} Pa vs S·G|G| {loss} Pa"
                );
            }
        }
    }
    // The pump operating point lies on the curve within 1e-3 kPa.
    let pb = topo.pump_branch();
    let g = sol.branch_flow_m3_per_h(pb);
    let (u, d) = topo.branch_ends(pb);
    let rise = end_pressure(net, sol, d) - end_pressure(net, sol, u);
    let s_pump = net.resistance_pa_per_m3h2(pb).unwrap();
    let head_from_network = rise + s_pump * g * g.abs();
    let curve = net.pump().head_pa(g, state.pump_freq_hz);
    assert!(
        (head_from_network - curve).abs() <= 1.0,
        "pump: network says {head_from_network} Pa, curve {curve} Pa"
    );
    assert!((sol.pump_head_pa - curve).abs() < 1e-9 * curve.abs().max(1.0));
    assert!(sol.pump_residual_kpa <= 1e-3);
    assert!(sol.max_rel_flow_change <= 1e-6);
    assert_eq!(sol.pump_flow_m3_per_s, sol.branch_flow_m3_per_s[pb]);
    for z in 0..N_ZONES {
        assert_eq!(
            sol.fcu_flow_m3_per_s[z],
            sol.branch_flow_m3_per_s[topo.fcu_branch(z)]
        );
    }
}

// ---------------------------------------------------------------------------------------
// Topology and parsing

#[test]
fn parses_the_shipped_topology() {
    let t = Topology::embedded();
    assert_eq!(t.n_nodes(), 21);
    assert_eq!(t.n_branches(), 29);
    assert_eq!(t.pump_branch(), 27);
    assert_eq!(t.branch_ends(27), (Some(1), Some(20)));
    // Zone 1..7 coils, from the reference's node convention and fcu_order.
    assert_eq!(t.fcu_branches(), &[20, 14, 24, 21, 22, 4, 23]);
    assert_eq!(t.fcu_branch(0), 20);
    assert_eq!(t.fcu_branch(6), 23);
    for z in 0..N_ZONES {
        let (u, d) = t.branch_ends(t.fcu_branch(z));
        let (u, d) = (u.unwrap(), d.unwrap());
        assert_eq!(
            d,
            u + 9,
            "zone {} coil runs supply node i → return node i+9",
            z + 1
        );
    }
    assert_eq!(t.extra_coil_branches(), &[7]);
    // Branch 0 is the expansion-tank connection: one end only, into node 0.
    assert_eq!(t.ground_branches(), &[0]);
    assert_eq!(t.branch_ends(0), (None, Some(0)));
    assert_eq!(t.incidence(0, 0), -1);
    assert_eq!(t.incidence(0, 1), 1);
    assert_eq!(t.incidence(5, 1), 0);
    // Pipe data as in the file (no repair at this level).
    assert_eq!(t.pipe(20).diameter_m, 0.05);
    assert_eq!(t.pipe(25).diameter_m, 0.02);
    assert_eq!(t.pipe(1).pipe_z_m, 6.0);
    assert_eq!(t.pipe(28).pipe_z_m, -6.0);
    assert!((t.pipe(4).local_resistance_pa_per_m3h2 - 18703.0).abs() < 1e-9);
    // Round trip through the public parser.
    let (inc, pipes) = Topology::embedded_csv();
    assert_eq!(Topology::from_csv(inc, pipes).unwrap(), t);
}

#[test]
fn local_resistance_row_is_zeta_4_for_plain_pipes() {
    // Evidence for reading the fourth row as S in Pa/(m³/h)²: S = ζ ρ/(2A²)/3600², ζ = 4.
    let t = Topology::embedded();
    for b in [
        0, 2, 3, 5, 6, 8, 9, 10, 11, 12, 13, 15, 16, 17, 18, 19, 26, 27, 28,
    ] {
        let p = t.pipe(b);
        let per_zeta = 1000.0 / (2.0 * p.area_m2 * p.area_m2) / (3600.0 * 3600.0);
        let zeta = p.local_resistance_pa_per_m3h2 / per_zeta;
        assert!((zeta - 4.0).abs() < 1e-3, "branch {b}: ζ = {zeta}");
    }
}

fn replace_line(text: &str, line: usize, new: &str) -> String {
    text.lines()
        .enumerate()
        .map(|(i, l)| {
            if i + 1 == line {
                new.to_string()
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn expect_parse_error(
    r: Result<Topology, HydraulicsError>,
    file: &str,
    line: usize,
    column: usize,
) {
    match r {
        Err(HydraulicsError::Parse {
            file: f,
            line: l,
            column: c,
            msg,
        }) => {
            assert_eq!((f.as_str(), l, c), (file, line, column), "message: {msg}");
            let shown = HydraulicsError::Parse {
                file: f,
                line: l,
                column: c,
                msg,
            }
            .to_string();
            assert!(
                shown.contains(&format!("line {line}, column {column}")),
                "{shown}"
            );
        }
        other => panic!("expected a parse error at {file}:{line}:{column}, got {other:?}"),
    }
}

#[test]
fn bad_csv_is_an_error_naming_line_and_column() {
    let (inc, pipes) = Topology::embedded_csv();
    // Incidence row 3 with one field too few (28 fields).
    let short = ",-1,1,,,,,,1,,,,,,,,,,,,,,,,,,,";
    expect_parse_error(
        Topology::from_csv(&replace_line(inc, 3, short), pipes),
        "incidence.csv",
        3,
        29,
    );
    // Incidence row 2 with an extra field.
    let long = ",,,,,,,,,,,,,,,,,,,,,,,,,,-1,1,,";
    expect_parse_error(
        Topology::from_csv(&replace_line(inc, 2, long), pipes),
        "incidence.csv",
        2,
        30,
    );
    // A non-numeric incidence entry at line 4, field 3.
    let word = ",,x,1,,,,1,,,,,,,,,,,,,,,,,,,,,";
    expect_parse_error(
        Topology::from_csv(&replace_line(inc, 4, word), pipes),
        "incidence.csv",
        4,
        3,
    );
    // An incidence entry that is a number but not ±1.
    let two = ",,-1,2,,,,1,,,,,,,,,,,,,,,,,,,,,";
    expect_parse_error(
        Topology::from_csv(&replace_line(inc, 4, two), pipes),
        "incidence.csv",
        4,
        4,
    );
    // A non-numeric pipe length at line 3, field 5.
    let lengths: Vec<&str> = pipes.lines().nth(2).unwrap().split(',').collect();
    let mut bad = lengths.clone();
    bad[4] = "four";
    expect_parse_error(
        Topology::from_csv(inc, &replace_line(pipes, 3, &bad.join(","))),
        "pipes.csv",
        3,
        5,
    );
    // An empty pipe field.
    let mut empty = lengths.clone();
    empty[10] = "";
    expect_parse_error(
        Topology::from_csv(inc, &replace_line(pipes, 3, &empty.join(","))),
        "pipes.csv",
        3,
        11,
    );
    // A negative diameter.
    let diam: Vec<&str> = pipes.lines().next().unwrap().split(',').collect();
    let mut neg = diam.clone();
    neg[0] = "-0.065";
    expect_parse_error(
        Topology::from_csv(inc, &replace_line(pipes, 1, &neg.join(","))),
        "pipes.csv",
        1,
        1,
    );
    // Pipe data with fewer columns than the incidence has branches.
    let narrow: String = pipes
        .lines()
        .map(|l| l.rsplit_once(',').unwrap().0.to_string())
        .collect::<Vec<_>>()
        .join("\n");
    expect_parse_error(Topology::from_csv(inc, &narrow), "pipes.csv", 1, 29);
    // Only four pipe rows.
    let four: String = pipes.lines().take(4).collect::<Vec<_>>().join("\n");
    expect_parse_error(Topology::from_csv(inc, &four), "pipes.csv", 5, 1);
}

#[test]
fn inconsistent_topology_is_an_error() {
    let (inc, pipes) = Topology::embedded_csv();
    // Node 3 also claims to be the upstream end of branch 1 (node 0 already is).
    let mut row: Vec<&str> = inc.lines().nth(3).unwrap().split(',').collect();
    row[1] = "1";
    match Topology::from_csv(&replace_line(inc, 4, &row.join(",")), pipes) {
        Err(HydraulicsError::Topology(msg)) => assert!(msg.contains("branch 1"), "{msg}"),
        other => panic!("expected a topology error, got {other:?}"),
    }
    // Roles that name a branch that does not exist.
    let mut roles = TopologyRoles::building_2021_08();
    roles.pump = (2, 20);
    match Topology::from_csv_with_roles(inc, pipes, &roles) {
        Err(HydraulicsError::Topology(msg)) => assert!(msg.contains("pump"), "{msg}"),
        other => panic!("expected a topology error, got {other:?}"),
    }
}

// ---------------------------------------------------------------------------------------
// A small synthetic network: pump, seven coils in parallel, zone 1 returning only through
// the extra coil.

/// Nodes: 0 supply header, 1 return header (pump suction), 2 pump discharge, 3..=9 coil outlets
/// of zones 1..7. Branches: 0 tank → 0, 1 pump 1 → 2, 2 plant 2 → 0, 3..=9 coils 0 → 3+z,
/// 10 extra coil 3 → 1, 11..=16 returns (4+k) → 1.
fn synthetic_csv(extra_parallel: bool) -> (String, String, TopologyRoles) {
    let n_nodes = 10;
    let mut ends: Vec<(Option<usize>, Option<usize>)> =
        vec![(None, Some(0)), (Some(1), Some(2)), (Some(2), Some(0))];
    for z in 0..7 {
        ends.push((Some(0), Some(3 + z)));
    }
    ends.push((Some(3), Some(1)));
    for k in 0..6 {
        ends.push((Some(4 + k), Some(1)));
    }
    if extra_parallel {
        // Two resistance-free branches in parallel: their flow split is undetermined.
        ends.push((Some(2), Some(0)));
    }
    let nb = ends.len();
    let mut inc = String::new();
    for node in 0..n_nodes {
        let row: Vec<&str> = ends
            .iter()
            .map(|&(u, d)| {
                if u == Some(node) {
                    "1"
                } else if d == Some(node) {
                    "-1"
                } else {
                    ""
                }
            })
            .collect();
        inc.push_str(&row.join(","));
        inc.push('\n');
    }
    let d = 0.02_f64;
    let area = std::f64::consts::PI * d * d / 4.0;
    let row = |v: String| vec![v; nb].join(",");
    let mut s_row: Vec<String> = vec!["2000".to_string(); nb];
    if extra_parallel {
        s_row[2] = "0".to_string();
        s_row[nb - 1] = "0".to_string();
    }
    let pipes = [
        row(d.to_string()),
        row(area.to_string()),
        row("1".to_string()),
        s_row.join(","),
        row("0".to_string()),
    ]
    .join("\n");
    let roles = TopologyRoles {
        pump: (1, 2),
        zone_coils: [(0, 3), (0, 4), (0, 5), (0, 6), (0, 7), (0, 8), (0, 9)],
        extra_coils: vec![(3, 1)],
    };
    (inc, pipes, roles)
}

#[test]
fn synthetic_network_solves_and_reports_disconnection() {
    let (inc, pipes, roles) = synthetic_csv(false);
    let topo = Topology::from_csv_with_roles(&inc, &pipes, &roles).unwrap();
    assert_eq!(topo.fcu_branches(), &[3, 4, 5, 6, 7, 8, 9]);
    assert_eq!(topo.extra_coil_branches(), &[10]);
    let params = HydraulicParams {
        pipe_data_swaps: vec![],
        extra_coil_opening: 0.0,
        ..Default::default()
    };
    let mut net = PipeNetwork::new(topo, PumpCurve::default(), &params).unwrap();
    // Zone 1's coil is its outlet node's only link besides the (closed) extra coil: opening
    // it is fine, closing it cuts node 3 off.
    let open = NetworkState::all_open(50.0);
    let sol = net.solve(&open).unwrap().clone();
    check_solution(&net, &sol, &open);
    // Zone 1's outlet has no way out but the closed extra coil, so its coil carries nothing.
    assert!(sol.fcu_flow_m3_per_s[0].abs() < 1e-12);
    // Zones 2..7 are identical parallel branches.
    for z in 2..N_ZONES {
        assert!((sol.fcu_flow_m3_per_s[z] / sol.fcu_flow_m3_per_s[1] - 1.0).abs() < 1e-9);
    }
    match net.solve(&with_closed(50.0, &[0])) {
        Err(HydraulicsError::Disconnected { nodes }) => assert_eq!(nodes, vec![3]),
        other => panic!("expected Disconnected, got {other:?}"),
    }
    // The error leaves the last good solution in place, and the network still works.
    assert_eq!(net.solution(), &sol);
    let sol2 = net.solve(&with_closed(50.0, &[1])).unwrap().clone();
    assert!(sol2.pump_flow_m3_per_s < sol.pump_flow_m3_per_s);
}

#[test]
fn singular_jacobian_is_an_error_not_a_panic() {
    let (inc, pipes, roles) = synthetic_csv(true);
    let topo = Topology::from_csv_with_roles(&inc, &pipes, &roles).unwrap();
    let params = HydraulicParams {
        pipe_data_swaps: vec![],
        friction: FrictionModel::None,
        ..Default::default()
    };
    let mut net = PipeNetwork::new(topo, PumpCurve::default(), &params).unwrap();
    match net.solve(&NetworkState::all_open(50.0)) {
        Err(e @ HydraulicsError::Singular { .. }) => {
            assert!(e.to_string().contains("zero pivot"), "{e}");
        }
        other => panic!("expected Singular, got {other:?}"),
    }
    assert_eq!(net.solves(), 1);
}

// ---------------------------------------------------------------------------------------
// The shipped network

#[test]
fn all_open_at_rated_speed_satisfies_every_equation() {
    let mut net = default_network();
    let state = NetworkState::all_open(50.0);
    let sol = net.solve(&state).unwrap().clone();
    check_solution(&net, &sol, &state);
    let total = sol.pump_flow_m3_per_s * 3600.0;
    // Eight coils (seven zones + room 8) share ≈ 9.9 m³/h at ≈ 252.5 kPa.
    assert!((9.0..11.0).contains(&total), "pump flow {total} m³/h");
    assert!(
        (250e3..254e3).contains(&sol.pump_head_pa),
        "head {}",
        sol.pump_head_pa
    );
    let mut sum_coils = 0.0;
    for z in 0..N_ZONES {
        let l_h = sol.fcu_flow_l_per_h(z);
        assert!(
            (0.8 * RATED_FCU_L_PER_H..2.5 * RATED_FCU_L_PER_H).contains(&l_h),
            "zone {} gets {l_h} L/h",
            z + 1
        );
        sum_coils += sol.fcu_flow_m3_per_s[z];
    }
    for &b in net.topology().extra_coil_branches() {
        sum_coils += sol.branch_flow_m3_per_s[b];
    }
    assert!((sum_coils / sol.pump_flow_m3_per_s - 1.0).abs() < 1e-9);
    // Branch 0 (expansion tank) carries no flow; the tank node sits at the reference.
    assert!(sol.branch_flow_m3_per_s[0].abs() < 1e-15);
    assert!(sol.node_pressure_pa[0].abs() < 1e-6);
    assert!(
        sol.iterations >= 1 && sol.iterations <= 12,
        "{}",
        sol.iterations
    );
}

#[test]
fn default_repairs_the_swapped_pipe_columns() {
    let net = default_network();
    let t = net.topology();
    assert_eq!(t.pipe(20).diameter_m, 0.02);
    assert_eq!(t.pipe(20).length_m, 3.8);
    assert_eq!(t.pipe(25).diameter_m, 0.05);
    assert_eq!(t.pipe(25).length_m, t.pipe(8).length_m);
    // Every supply/return pair mirrors after the repair.
    for (s, r) in [
        (8, 25),
        (9, 19),
        (10, 18),
        (11, 17),
        (12, 16),
        (13, 15),
        (2, 6),
        (3, 5),
    ] {
        assert_eq!(t.pipe(s), t.pipe(r), "branches {s} and {r}");
    }
}

#[test]
fn closing_valves_lowers_flow_and_raises_head() {
    let mut net = default_network();
    let all = net.solve(&NetworkState::all_open(50.0)).unwrap().clone();
    let s4 = with_closed(50.0, &[3]);
    let one_closed = net.solve(&s4).unwrap().clone();
    check_solution(&net, &one_closed, &s4);
    let s41 = with_closed(50.0, &[3, 0]);
    let two_closed = net.solve(&s41).unwrap().clone();
    check_solution(&net, &two_closed, &s41);
    // On the falling part of the pump curve (flow above its maximum at 5.84 m³/h).
    assert!(one_closed.pump_flow_m3_per_s < all.pump_flow_m3_per_s);
    assert!(two_closed.pump_flow_m3_per_s < one_closed.pump_flow_m3_per_s);
    assert!(one_closed.pump_head_pa > all.pump_head_pa);
    assert!(two_closed.pump_head_pa > one_closed.pump_head_pa);
    // The closed coil carries exactly nothing; every open one gets more.
    assert_eq!(one_closed.fcu_flow_m3_per_s[3], 0.0);
    for z in [0, 1, 2, 4, 5, 6] {
        assert!(
            one_closed.fcu_flow_m3_per_s[z] > all.fcu_flow_m3_per_s[z],
            "zone {}",
            z + 1
        );
    }
    // Only zone 1 open: it takes far more than with everyone open, room 8 keeps flowing.
    let z1 = only_open(50.0, &[0]);
    let alone = net.solve(&z1).unwrap().clone();
    check_solution(&net, &alone, &z1);
    assert!(alone.fcu_flow_m3_per_s[0] > 2.0 * all.fcu_flow_m3_per_s[0]);
    assert!(alone.pump_flow_m3_per_s < two_closed.pump_flow_m3_per_s);
    for z in 1..N_ZONES {
        assert_eq!(alone.fcu_flow_m3_per_s[z], 0.0);
    }
    // A half-open valve passes less than a fully open one.
    let mut half = NetworkState::all_open(50.0);
    half.valve_opening[0] = 0.5;
    let h = net.solve(&half).unwrap().clone();
    check_solution(&net, &h, &half);
    assert!(h.fcu_flow_m3_per_s[0] < all.fcu_flow_m3_per_s[0]);
    assert!(h.fcu_flow_m3_per_s[0] > 0.0);
}

#[test]
fn lower_pump_speed_follows_the_affinity_laws() {
    let mut net = default_network();
    let at50 = net.solve(&NetworkState::all_open(50.0)).unwrap().clone();
    for f in [45.0, 40.0, 30.0] {
        let state = NetworkState::all_open(f);
        let sol = net.solve(&state).unwrap().clone();
        check_solution(&net, &sol, &state);
        let r = f / 50.0;
        // No fixed heads in the loop: every flow scales with r, every pressure with r².
        for b in 0..net.topology().n_branches() {
            let (q, q50) = (sol.branch_flow_m3_per_s[b], at50.branch_flow_m3_per_s[b]);
            assert!(q.abs() < at50.pump_flow_m3_per_s);
            if q50.abs() > 1e-9 {
                assert!((q / (r * q50) - 1.0).abs() < 1e-5, "branch {b} at {f} Hz");
                assert!(q.abs() < q50.abs());
            }
        }
        assert!((sol.pump_head_pa / (r * r * at50.pump_head_pa) - 1.0).abs() < 1e-5);
        for (p, p50) in sol.node_pressure_pa.iter().zip(&at50.node_pressure_pa) {
            assert!((p - r * r * p50).abs() < 1e-5 * p50.abs().max(1.0));
        }
        // Power by the cube law.
        assert!((net.pump().power_kw(f) - 3.0 * r * r * r).abs() < 1e-12);
    }
}

#[test]
fn pump_curve_matches_the_nameplate_formula() {
    let p = PumpCurve::default();
    for g in [0.0, 3.0, 6.35, 10.0] {
        let expected = (-0.005427 * g * g + 0.06342 * g + 25.67) * 9800.0;
        assert!((p.head_pa(g, 50.0) - expected).abs() < 1e-9);
    }
    // Affinity: (G, H) at 50 Hz maps to (rG, r²H).
    let r = 0.7;
    assert!((p.head_pa(r * 6.0, 50.0 * r) - r * r * p.head_pa(6.0, 50.0)).abs() < 1e-9);
    assert_eq!(p.power_kw(50.0), 3.0);
    assert_eq!(p.power_kw(0.0), 0.0);
    assert!((p.power_kw(25.0) - 0.375).abs() < 1e-12);
}

#[test]
fn stopped_pump_moves_nothing() {
    let mut net = default_network();
    net.solve(&NetworkState::all_open(50.0)).unwrap();
    let sol = net.solve(&NetworkState::all_open(0.0)).unwrap().clone();
    assert_eq!(sol.iterations, 0);
    assert!(sol.branch_flow_m3_per_s.iter().all(|&q| q == 0.0));
    assert_eq!(sol.pump_head_pa, 0.0);
    assert_eq!(net.solves(), 1);
    // Restarting works (cold start).
    let state = NetworkState::all_open(50.0);
    let again = net.solve(&state).unwrap().clone();
    check_solution(&net, &again, &state);
    assert_eq!(net.solves(), 2);
}

#[test]
fn literal_pipe_z_would_drive_flow_without_a_pump() {
    // Why the default ignores pipe_z: read as the reference does, its −3 m around every pump
    // circuit circulates water with the pump stopped.
    let params = HydraulicParams {
        pipe_z: PipeZModel::ReferenceLiteral { pa_per_m: 9800.0 },
        ..Default::default()
    };
    let mut net = network(&params);
    let state = NetworkState::all_open(0.0);
    let sol = net.solve(&state).unwrap().clone();
    check_solution(&net, &sol, &state);
    assert!(sol.pump_flow_m3_per_s * 3600.0 > 1.0);
    assert_eq!(net.fixed_head_pa(1), 6.0 * 9800.0);
}

#[test]
fn leaking_valves_pass_a_trickle() {
    let params = HydraulicParams {
        closed_valve: ClosedValveModel::Leakage {
            kv_m3_per_h: 2.5e-4,
        },
        ..Default::default()
    };
    let mut net = network(&params);
    net.solve(&NetworkState::all_open(50.0)).unwrap();
    let state = only_open(50.0, &[0]);
    let sol = net.solve(&state).unwrap().clone();
    check_solution(&net, &sol, &state);
    for z in 1..N_ZONES {
        let l_h = sol.fcu_flow_l_per_h(z);
        assert!(l_h > 0.0 && l_h < 1.0, "zone {} leaks {l_h} L/h", z + 1);
    }
}

#[test]
fn fan_levels_map_to_valve_openings() {
    let p = HydraulicParams::default();
    let s = NetworkState::from_fan_levels(50.0, &[0, 1, 2, 3, 0, 3, 1], &p).unwrap();
    assert_eq!(s.valve_opening, [0.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0]);
    assert_eq!(p.valve_opening(4), None);
    assert!(matches!(
        NetworkState::from_fan_levels(50.0, &[0, 1, 2, 4, 0, 0, 0], &p),
        Err(HydraulicsError::InvalidState(_))
    ));
    let mut net = default_network();
    let sol = net.solve(&s).unwrap().clone();
    check_solution(&net, &sol, &s);
    assert_eq!(sol.fcu_flow_m3_per_s[0], 0.0);
    assert_eq!(sol.fcu_flow_m3_per_s[4], 0.0);
}

#[test]
fn invalid_states_and_params_are_errors() {
    let mut net = default_network();
    let mut s = NetworkState::all_open(50.0);
    s.valve_opening[2] = 1.5;
    assert!(matches!(net.solve(&s), Err(HydraulicsError::InvalidState(m)) if m.contains("zone 3")));
    assert!(matches!(
        net.solve(&NetworkState::all_open(f64::NAN)),
        Err(HydraulicsError::InvalidState(_))
    ));
    assert!(matches!(
        net.solve(&NetworkState::all_open(-5.0)),
        Err(HydraulicsError::InvalidState(_))
    ));
    assert_eq!(net.solves(), 0);
    let bad = HydraulicParams {
        rel_flow_tol: 0.0,
        ..Default::default()
    };
    assert!(matches!(
        PipeNetwork::new(Topology::embedded(), PumpCurve::default(), &bad),
        Err(HydraulicsError::InvalidParams {
            param: "rel_flow_tol",
            ..
        })
    ));
    let swap = HydraulicParams {
        pipe_data_swaps: vec![(3, 99)],
        ..Default::default()
    };
    assert!(matches!(
        PipeNetwork::new(Topology::embedded(), PumpCurve::default(), &swap),
        Err(HydraulicsError::Topology(_))
    ));
}

// ---------------------------------------------------------------------------------------
// Caching and warm starts

#[test]
fn the_same_state_is_solved_once() {
    let mut net = default_network();
    let state = NetworkState::all_open(50.0);
    let first = net.solve(&state).unwrap().clone();
    assert_eq!(net.solves(), 1);
    for _ in 0..100 {
        let again = net.solve(&state).unwrap();
        assert_eq!(again, &first);
    }
    assert_eq!(net.solves(), 1);
    // One valve changes: one more solve, warm-started, so fewer iterations than cold.
    let changed = with_closed(50.0, &[5]);
    let sol = net.solve(&changed).unwrap().clone();
    assert_eq!(net.solves(), 2);
    check_solution(&net, &sol, &changed);
    assert!(
        sol.iterations <= first.iterations,
        "{} vs {}",
        sol.iterations,
        first.iterations
    );
    net.solve(&changed).unwrap();
    assert_eq!(net.solves(), 2);
    // Back to the first state: solved again (only the last state is cached), same answer.
    let back = net.solve(&state).unwrap().clone();
    assert_eq!(net.solves(), 3);
    for (a, b) in back
        .branch_flow_m3_per_s
        .iter()
        .zip(&first.branch_flow_m3_per_s)
    {
        assert!((a - b).abs() <= 1e-6 * first.pump_flow_m3_per_s);
    }
    assert_eq!(net.last_state(), Some(&state));
}

#[test]
fn warm_starts_converge_quickly_for_single_valve_toggles() {
    let mut net = default_network();
    let mut state = NetworkState::all_open(50.0);
    net.solve(&state).unwrap();
    let mut worst = 0;
    // Toggle zones one at a time, as fan levels switch between off and on.
    for step in 0..28 {
        let z = (step * 3) % N_ZONES;
        state.valve_opening[z] = 1.0 - state.valve_opening[z];
        let sol = net.solve(&state).unwrap().clone();
        check_solution(&net, &sol, &state);
        worst = worst.max(sol.iterations);
    }
    assert!(worst <= 8, "worst warm-start iteration count {worst}");
    assert_eq!(net.solves(), 29);
}

// ---------------------------------------------------------------------------------------
// Non-convergence

#[test]
fn non_convergence_is_reported_with_residuals() {
    let params = HydraulicParams {
        max_iterations: 1,
        ..Default::default()
    };
    let mut net = network(&params);
    let state = only_open(50.0, &[0]);
    match net.solve(&state) {
        Err(
            e @ HydraulicsError::NotConverged {
                iterations,
                pump_residual_kpa,
                max_branch_residual_kpa,
                max_rel_flow_change,
                worst_branch,
                ..
            },
        ) => {
            assert_eq!(iterations, 1);
            assert!(max_rel_flow_change > 1e-6 || max_branch_residual_kpa > 1e-3);
            assert!(pump_residual_kpa.is_finite() && max_branch_residual_kpa >= pump_residual_kpa);
            assert!(worst_branch < 29);
            let msg = e.to_string();
            assert!(
                msg.contains("pump-curve residual") && msg.contains("at branch"),
                "{msg}"
            );
        }
        other => panic!("expected NotConverged, got {other:?}"),
    }
    // Nothing was cached; the default solution is still the zero one.
    assert_eq!(net.last_state(), None);
    assert_eq!(net.solution().pump_flow_m3_per_s, 0.0);
    // The same network with enough iterations solves it.
    let mut ok = default_network();
    let sol = ok.solve(&state).unwrap().clone();
    check_solution(&ok, &sol, &state);
}

#[test]
fn params_round_trip_through_serde() {
    let p = HydraulicParams {
        closed_valve: ClosedValveModel::Leakage { kv_m3_per_h: 1e-3 },
        ..Default::default()
    };
    let json = serde_json::to_string(&p).unwrap();
    let back: HydraulicParams = serde_json::from_str(&json).unwrap();
    assert_eq!(back, p);
    let partial: HydraulicParams = serde_json::from_str(r#"{"max_iterations": 7}"#).unwrap();
    assert_eq!(partial.max_iterations, 7);
    assert_eq!(partial.rel_flow_tol, 1e-6);
    assert!(serde_json::from_str::<HydraulicParams>(r#"{"max_iteration": 7}"#).is_err());
}

#[test]
fn network_can_move_between_threads() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<PipeNetwork>();
    assert_send_sync::<Topology>();
    assert_send_sync::<HydraulicsError>();
}
