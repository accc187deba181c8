//! The coupled building: zones, FCUs, pump, pipe network, water loop and plant, advanced
//! one physics step at a time.
//!
//! A fan-level change sets the coil valves (they follow the fans, see
//! [`hvacrl_config::FcuConfig::valve_opening`]) and the pump (running at its configured
//! frequency while any FCU runs, stopped otherwise); only a change of that hydraulic state
//! needs the pipe network solved (Newton, [`crate::hydraulics`]) and the water loop's flow
//! order rebuilt. Both depend on nothing else, so each distinct hydraulic state is solved
//! once and kept (with on/off valves there are at most 2^7 of them); a later change back to
//! it is a lookup. Every physics step in between is a few hundred flops. Buildings of one
//! configuration can share what they solved ([`SolvedStates`]): n environments stepped side
//! by side then solve each state once between them, not n times.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};
use std::sync::{Arc, PoisonError, RwLock};

use hvacrl_config::{Config, PlantSchedule};

use crate::fcu::{CoilConductance, FcuModel, WATER_RHO_CP_J_PER_M3K};
use crate::hydraulics::{HydraulicParams, NetworkState, PipeNetwork, PumpCurve, Topology};
use crate::plant::Plant;
use crate::thermal::{ZoneInputs, ZoneParams};
use crate::water::{FlowPlan, WaterLoop};
use crate::{SimError, N_ZONES};

/// What the building did during one physics step (powers are means over the step).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepPower {
    /// FCU fans, W.
    pub fan_w: f64,
    /// Circulating pump, W.
    pub pump_w: f64,
    /// Chilled-water plant, W.
    pub plant_w: f64,
    /// Heat removed from each zone's air by its coil, W.
    pub coil_heat_w: [f64; N_ZONES],
    /// Heat taken up by the water between supply and return, W.
    pub water_heat_w: f64,
    /// Each zone's fan, W (they sum to `fan_w`).
    pub zone_fan_w: [f64; N_ZONES],
    /// The plant power attributed to each zone's coil, W: the plant's draw less its draw
    /// without the seven coils' heat, shared in proportion to each coil's heat. The rest
    /// of `plant_w` (standby, the loads outside the seven zones) belongs to no zone.
    pub zone_plant_w: [f64; N_ZONES],
    /// Return water temperature at the plant, °C.
    pub return_water_c: f64,
    /// Whether the plant (heat pump and pump) ran.
    pub plant_on: bool,
    /// Share of the step the heat pump's compressor ran.
    pub compressor_duty: f64,
}

impl StepPower {
    /// Total HVAC electrical power, W.
    pub fn total_w(&self) -> f64 {
        self.fan_w + self.pump_w + self.plant_w
    }
}

/// The plant's recorded schedule at one minute (`plant.schedule = "record"`); `None` where
/// the record does not say, and then the any-fan rule applies.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Scheduled {
    /// The circulating pump runs.
    pub pump: Option<bool>,
    /// The heat pump may cool (the pump runs and its working mode is cooling).
    pub heat_pump: Option<bool>,
}

impl Scheduled {
    /// No schedule known.
    pub const NONE: Scheduled = Scheduled {
        pump: None,
        heat_pump: None,
    };
    /// Pump and heat pump on, or both off.
    pub fn both(on: bool) -> Scheduled {
        Scheduled {
            pump: Some(on),
            heat_pump: Some(on),
        }
    }
}

/// Hydraulic parameters from the config's pump, fcu and hydraulics sections.
pub fn hydraulic_params(cfg: &Config) -> HydraulicParams {
    let mut p = HydraulicParams {
        fan_level_opening: cfg.fcu.valve_opening,
        ..HydraulicParams::default()
    };
    let h = &cfg.hydraulics;
    p.pump_residual_tol_kpa = h.pump_residual_tol_kpa;
    p.rel_flow_tol = h.rel_flow_tol;
    p.max_iterations = h.max_iterations;
    p.extra_coil_opening = h.extra_coil_opening;
    p.pipe_data_swaps = h
        .pipe_data_swaps
        .iter()
        .map(|s| (s[0] as usize, s[1] as usize))
        .collect();
    p
}

/// The pump curve from the config's pump section.
pub fn pump_curve(cfg: &Config) -> PumpCurve {
    let p = &cfg.pump;
    PumpCurve {
        a0_pa: p.curve_a0 * 9800.0,
        a1_pa_per_m3h: p.curve_a1 * 9800.0,
        a2_pa_per_m3h2: p.curve_a2 * 9800.0,
        rated_freq_hz: p.rated_freq_hz,
        rated_power_kw: p.rated_power_kw,
    }
}

/// Bit pattern of a hydraulic state (valve openings and pump frequency).
type StateKey = [u64; N_ZONES + 1];

/// Hashes a [`StateKey`]: bit patterns the building made itself, never input chosen to
/// collide, so a multiply-rotate per word and a final mix (murmur3's) serve instead of the
/// standard maps' SipHash, which is built to resist chosen keys.
#[derive(Default)]
struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn write(&mut self, bytes: &[u8]) {
        for chunk in bytes.chunks(8) {
            let mut word = [0u8; 8];
            word[..chunk.len()].copy_from_slice(chunk);
            self.write_u64(u64::from_le_bytes(word));
        }
    }

    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(23) ^ v).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }

    fn finish(&self) -> u64 {
        let mut h = self.0;
        h ^= h >> 33;
        h = h.wrapping_mul(0xff51_afd7_ed55_8ccd);
        h ^= h >> 33;
        h = h.wrapping_mul(0xc4ce_b9fe_1a85_ec53);
        h ^ (h >> 33)
    }
}

/// The solved-state maps.
type StateMap = HashMap<StateKey, Solved, BuildHasherDefault<KeyHasher>>;

/// Solved states kept; more than on/off valves can produce only with fractional openings.
const MAX_SOLVED_STATES: usize = 4096;

/// One solved hydraulic state: the FCU coil flows and the water loop's flow order.
type Solved = ([f64; N_ZONES], Arc<FlowPlan>);

/// Hydraulic states solved by the buildings of one configuration, shared between them
/// ([`Building::share_solved`]). A solve is cold (it does not depend on what was solved
/// before), so a shared entry is bit-identical to the one each building would have solved.
#[derive(Clone, Debug, Default)]
pub struct SolvedStates(Arc<RwLock<StateMap>>);

impl SolvedStates {
    /// An empty set.
    pub fn new() -> SolvedStates {
        SolvedStates::default()
    }

    /// How many states are held.
    pub fn len(&self) -> usize {
        self.0.read().unwrap_or_else(PoisonError::into_inner).len()
    }

    /// True when none is held.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn get(&self, key: &StateKey) -> Option<Solved> {
        self.0
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .get(key)
            .cloned()
    }

    fn insert(&self, key: StateKey, solved: Solved) {
        let mut map = self.0.write().unwrap_or_else(PoisonError::into_inner);
        if map.len() >= MAX_SOLVED_STATES {
            map.clear();
        }
        map.insert(key, solved);
    }
}

fn state_key(s: &NetworkState) -> StateKey {
    std::array::from_fn(|i| {
        if i < N_ZONES {
            s.valve_opening[i].to_bits()
        } else {
            s.pump_freq_hz.to_bits()
        }
    })
}

/// Everything of a [`Building`] that evolves while it runs: zone air and mass temperatures,
/// fan levels and what follows from them (coil laws, coil flows, the water loop's flow
/// plan, fan power, pump state). The models and the hydraulic cache are not part of it: a
/// state restores into any building built from the same configuration
/// ([`Building::restore_state`]).
#[derive(Clone, Debug, Default)]
pub struct BuildingState {
    /// Zone air temperatures, °C.
    temps: [f64; N_ZONES],
    /// Zone mass-node temperatures, °C.
    mass: [f64; N_ZONES],
    levels: [u8; N_ZONES],
    coils: [CoilConductance; N_ZONES],
    /// Water flow through each zone's coil, m³/s.
    fcu_flow: [f64; N_ZONES],
    water: WaterLoop,
    fan_w: f64,
    pump_on: bool,
}

impl BuildingState {
    /// Take `other`'s values, reusing this state's buffers.
    fn copy_from(&mut self, other: &BuildingState) {
        self.temps = other.temps;
        self.mass = other.mass;
        self.levels = other.levels;
        self.coils = other.coils;
        self.fcu_flow = other.fcu_flow;
        self.water.copy_from(&other.water);
        self.fan_w = other.fan_w;
        self.pump_on = other.pump_on;
    }
}

/// The building's physical state and models.
#[derive(Debug)]
pub struct Building {
    zones: ZoneParams,
    fcu: FcuModel,
    plant: Plant,
    network: PipeNetwork,
    hydraulics: HydraulicParams,
    pump_freq_hz: f64,
    /// What evolves while it runs.
    state: BuildingState,
    /// Zone of each branch that is a zone coil.
    branch_zone: Vec<Option<usize>>,
    /// Solved hydraulic states: FCU flows and the water loop's flow order.
    solved: StateMap,
    /// The states shared with other buildings of the configuration, looked up (and filled)
    /// when `solved` misses.
    shared: Option<SolvedStates>,
    /// Pump power while it runs at its configured frequency, W.
    pump_run_w: f64,
    schedule: PlantSchedule,
}

impl Building {
    /// Build from the config with the shipped pipe network.
    pub fn new(cfg: &Config) -> Result<Building, SimError> {
        Self::with_topology(cfg, Topology::embedded())
    }

    /// Build from the config with a given pipe network topology.
    pub fn with_topology(cfg: &Config, topology: Topology) -> Result<Building, SimError> {
        let hydraulics = hydraulic_params(cfg);
        let mut branch_zone = vec![None; topology.n_branches()];
        for z in 0..N_ZONES {
            branch_zone[topology.fcu_branch(z)] = Some(z);
        }
        let network = PipeNetwork::new(topology, pump_curve(cfg), &hydraulics)?;
        let mut b = Building {
            zones: ZoneParams::new(cfg),
            fcu: FcuModel::new(&cfg.fcu),
            plant: Plant::new(&cfg.plant),
            network,
            hydraulics,
            pump_freq_hz: cfg.pump.freq_hz,
            state: BuildingState {
                temps: [cfg.zones.surroundings_temp_c; N_ZONES],
                mass: [cfg.zones.surroundings_temp_c; N_ZONES],
                levels: [u8::MAX; N_ZONES],
                coils: [CoilConductance::default(); N_ZONES],
                fcu_flow: [0.0; N_ZONES],
                water: WaterLoop::default(),
                fan_w: 0.0,
                pump_on: false,
            },
            branch_zone,
            solved: StateMap::default(),
            shared: None,
            pump_run_w: 0.0,
            schedule: cfg.plant.schedule,
        };
        b.pump_run_w = b.network.pump().power_kw(b.pump_freq_hz) * 1000.0;
        b.set_levels([0; N_ZONES])?;
        Ok(b)
    }

    /// The evolving state (see [`BuildingState`]).
    pub fn state(&self) -> BuildingState {
        let mut state = BuildingState::default();
        self.save_state(&mut state);
        state
    }

    /// Write the evolving state into `out`, reusing its buffers.
    pub fn save_state(&self, out: &mut BuildingState) {
        out.copy_from(&self.state);
    }

    /// Continue from `state`, taken from a building of the same configuration: the next
    /// steps are bit-identical to those of the building it was taken from (the hydraulic
    /// cache only decides whether a valve state is solved or looked up, and a solve is
    /// cold, so it does not depend on history).
    pub fn restore_state(&mut self, state: &BuildingState) {
        self.state.copy_from(state);
    }

    /// Zone parameters in use.
    pub fn zone_params(&self) -> &ZoneParams {
        &self.zones
    }

    /// Replace the zone parameters (calibration).
    pub fn set_zone_params(&mut self, zones: ZoneParams) {
        self.zones = zones;
        self.update_coils();
    }

    /// Coil laws from the current levels, flows and the zones' coil factors.
    fn update_coils(&mut self) {
        for z in 0..N_ZONES {
            self.state.coils[z] = self.fcu.coil(
                self.state.levels[z],
                self.state.fcu_flow[z],
                self.zones.coil_factor[z],
            );
        }
    }

    /// The coil law's ingredients at the current levels (for calibration traces).
    pub fn coil_inputs(&self) -> [crate::fcu::CoilInputs; N_ZONES] {
        std::array::from_fn(|z| {
            self.fcu
                .coil_inputs(self.state.levels[z], self.state.fcu_flow[z])
        })
    }

    /// The plant model.
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// The most the HVAC can draw at outdoor temperature `t_out_c`, kW, and the fans' part
    /// of it: every fan at its top level, the pump running, the heat pump's compressor at
    /// full duty (or its standby, if higher). A step's mean power never exceeds it.
    pub fn rated_kw(&self, t_out_c: f64) -> (f64, f64) {
        let top_w = (0..4).map(|l| self.fcu.fan_power_w(l)).fold(0.0, f64::max);
        let fans_kw = N_ZONES as f64 * top_w / 1000.0;
        let plant_kw = self
            .plant
            .compressor_kw(t_out_c)
            .max(self.plant.config().standby_kw);
        (fans_kw + self.pump_run_w / 1000.0 + plant_kw, fans_kw)
    }

    /// The pipe network (its solve counter, last solution).
    pub fn network(&self) -> &PipeNetwork {
        &self.network
    }

    /// Zone air temperatures, °C.
    pub fn temps(&self) -> &[f64; N_ZONES] {
        &self.state.temps
    }

    /// Set zone air temperatures, °C, with each zone's mass at its air temperature (the
    /// record has no mass temperature; at the start of a day both are taken equal).
    pub fn set_temps(&mut self, temps: [f64; N_ZONES]) {
        self.state.temps = temps;
        self.state.mass = temps;
    }

    /// Zone mass-node temperatures, °C.
    pub fn mass_temps(&self) -> &[f64; N_ZONES] {
        &self.state.mass
    }

    /// Current fan levels.
    pub fn levels(&self) -> [u8; N_ZONES] {
        self.state.levels
    }

    /// Current pump frequency, Hz (0 when stopped).
    pub fn pump_freq_hz(&self) -> f64 {
        if self.state.pump_on {
            self.pump_freq_hz
        } else {
            0.0
        }
    }

    /// Keep a solved state in this building's own table.
    fn remember(&mut self, key: StateKey, solved: Solved) {
        if self.solved.len() >= MAX_SOLVED_STATES {
            self.solved.clear();
        }
        self.solved.insert(key, solved);
    }

    /// Share solved hydraulic states with the other buildings given `states`: a state one
    /// of them solved is looked up, not solved again. Only for buildings of the same
    /// configuration and pipe network (the caller's to ensure; [`crate::env::Env`] checks).
    pub fn share_solved(&mut self, states: SolvedStates) {
        self.shared = Some(states);
    }

    /// Apply fan levels; re-solves the network only when they change.
    pub fn set_levels(&mut self, levels: [u8; N_ZONES]) -> Result<(), SimError> {
        if levels == self.state.levels {
            return Ok(());
        }
        if let Some(z) = levels.iter().position(|&l| l > 3) {
            return Err(SimError::InvalidInput(format!(
                "fan level {} for zone {} is out of range: expected 0..=3",
                levels[z],
                z + 1
            )));
        }
        let pump_on = levels.iter().any(|&l| l > 0);
        let freq = if pump_on { self.pump_freq_hz } else { 0.0 };
        let state = NetworkState::from_fan_levels(freq, &levels, &self.hydraulics)?;
        let key = state_key(&state);
        // The plan is copied out of the cache (`set_plan`), not cloned as an `Arc` at every
        // switch: the count, shared with buildings on other cores, would be written each time.
        let fcu_flow = if let Some((flow, plan)) = self.solved.get(&key) {
            self.state.water.set_plan(plan);
            *flow
        } else if let Some(hit) = self.shared.as_ref().and_then(|s| s.get(&key)) {
            self.state.water.set_plan(&hit.1);
            let flow = hit.0;
            self.remember(key, hit);
            flow
        } else {
            // Cold start: the cached solution must not depend on what was solved before.
            let flow = self.network.solve_cold(&state)?.fcu_flow_m3_per_s;
            let network = &self.network;
            let plan = Arc::new(FlowPlan::new(
                network.topology(),
                &network.solution().branch_flow_m3_per_s,
            )?);
            if let Some(shared) = &self.shared {
                shared.insert(key, (flow, plan.clone()));
            }
            self.state.water.set_plan(&plan);
            self.remember(key, (flow, plan));
            flow
        };
        self.state.fcu_flow = fcu_flow;
        self.state.levels = levels;
        self.update_coils();
        self.state.fan_w = levels.iter().map(|&l| self.fcu.fan_power_w(l)).sum();
        self.state.pump_on = pump_on;
        Ok(())
    }

    /// Coil heat-transfer laws at the current levels.
    pub fn coils(&self) -> &[CoilConductance; N_ZONES] {
        &self.state.coils
    }

    /// Whether the pump and the heat pump run this step: under `plant.schedule = "record"`
    /// the recorded schedule (where known), otherwise while any FCU runs.
    pub fn plant_on(&self, scheduled: Scheduled) -> (bool, bool) {
        let rule = |s: Option<bool>| match (self.schedule, s) {
            (PlantSchedule::Record, Some(on)) => on,
            _ => self.state.pump_on,
        };
        let pump = rule(scheduled.pump);
        (pump, pump && rule(scheduled.heat_pump))
    }

    /// Advance one physics step of `dt_s` seconds with supply water at `supply_water_c`;
    /// `scheduled` is the recorded plant schedule at this minute (see
    /// [`Building::plant_on`]).
    pub fn step(
        &mut self,
        inputs: &ZoneInputs,
        supply_water_c: f64,
        scheduled: Scheduled,
        dt_s: f64,
    ) -> StepPower {
        let old = self.state.temps;
        let old_mass = self.state.mass;
        let (flow_in, conductance) = self.zones.couplings_at(&old);
        let mut coil_heat = [0.0; N_ZONES];
        let mut updated = [false; N_ZONES];
        let zones = &self.zones;
        let coils = &self.state.coils;
        let branch_zone = &self.branch_zone;
        let temps = &mut self.state.temps;
        let mass = &mut self.state.mass;
        let return_c = self
            .state
            .water
            .propagate(supply_water_c, |branch, t_in, _flow| {
                let Some(z) = branch_zone[branch] else {
                    return 0.0;
                };
                let k = coils[z].k_w_per_k;
                let (t_new, m_new) = zones.step_zone(
                    z,
                    old[z],
                    old_mass[z],
                    inputs,
                    (flow_in[z], conductance[z]),
                    k,
                    t_in,
                    dt_s,
                );
                temps[z] = t_new;
                mass[z] = m_new;
                updated[z] = true;
                let q = k * (t_new - t_in);
                coil_heat[z] = q;
                q
            });
        for z in 0..N_ZONES {
            if !updated[z] {
                (temps[z], mass[z]) = zones.step_zone(
                    z,
                    old[z],
                    old_mass[z],
                    inputs,
                    (flow_in[z], conductance[z]),
                    0.0,
                    0.0,
                    dt_s,
                );
            }
        }
        let water_heat_w = WATER_RHO_CP_J_PER_M3K
            * self.state.water.pump_flow_m3_per_s()
            * (return_c - supply_water_c);
        let (pump_on, plant_on) = self.plant_on(scheduled);
        let draw = self
            .plant
            .draw(water_heat_w, inputs.outdoor_c, supply_water_c, plant_on);
        // The pump at its frequency whenever it runs, also with every valve closed (the
        // network's eighth coil stays open).
        let pump_w = if pump_on { self.pump_run_w } else { 0.0 };
        let coils_w: f64 = coil_heat.iter().map(|q| q.max(0.0)).sum();
        let mut zone_plant_w = [0.0; N_ZONES];
        if coils_w > 0.0 && plant_on {
            let without = self.plant.draw(
                (water_heat_w - coils_w).max(0.0),
                inputs.outdoor_c,
                supply_water_c,
                plant_on,
            );
            let marginal_w = ((draw.kw - without.kw) * 1000.0).max(0.0);
            for z in 0..N_ZONES {
                zone_plant_w[z] = marginal_w * coil_heat[z].max(0.0) / coils_w;
            }
        }
        StepPower {
            fan_w: self.state.fan_w,
            zone_fan_w: std::array::from_fn(|z| self.fcu.fan_power_w(self.state.levels[z])),
            zone_plant_w,
            pump_w,
            plant_w: draw.kw * 1000.0,
            coil_heat_w: coil_heat,
            water_heat_w,
            return_water_c: return_c,
            plant_on,
            compressor_duty: draw.duty,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hot_inputs() -> ZoneInputs {
        ZoneInputs {
            outdoor_c: 33.0,
            wall_irradiance_w_m2: [300.0, 300.0, 300.0, 80.0, 80.0, 80.0, 80.0],
            occupancy: [1.0, 2.0, 0.0, 3.0, 1.0, 2.0, 1.0],
        }
    }

    #[test]
    fn water_loop_conserves_energy() {
        let cfg = Config::nameplate();
        let mut b = Building::new(&cfg).unwrap();
        b.set_temps([28.0; N_ZONES]);
        for levels in [[3u8; 7], [1, 0, 2, 3, 0, 1, 3], [0, 0, 0, 0, 0, 0, 1]] {
            b.set_levels(levels).unwrap();
            for _ in 0..30 {
                let p = b.step(&hot_inputs(), 7.0, Scheduled::NONE, 60.0);
                let coils: f64 = p.coil_heat_w.iter().sum();
                assert!(coils > 0.0, "coils must cool at {levels:?}");
                let rel = (p.water_heat_w - coils).abs() / coils;
                assert!(
                    rel < 1e-3,
                    "water {} vs coils {coils} ({rel:e}) at {levels:?}",
                    p.water_heat_w
                );
                assert!(p.return_water_c > 7.0);
            }
        }
    }

    #[test]
    fn all_off_draws_nothing_but_zones_still_evolve() {
        let cfg = Config::defaults();
        let mut b = Building::new(&cfg).unwrap();
        b.set_temps([26.0; N_ZONES]);
        let p = b.step(&hot_inputs(), 7.0, Scheduled::NONE, 60.0);
        assert_eq!(p.total_w(), 0.0);
        assert_eq!(b.pump_freq_hz(), 0.0);
        assert!(b.temps().iter().all(|&t| t > 26.0), "{:?}", b.temps());
    }

    #[test]
    fn the_recorded_schedule_runs_the_plant_whatever_the_fans_do() {
        let mut cfg = Config::defaults();
        cfg.plant.schedule = PlantSchedule::Record;
        cfg.plant.base_load_kw = 3.0;
        cfg.plant.standby_kw = 0.3;
        let mut b = Building::new(&cfg).unwrap();
        b.set_temps([26.0; N_ZONES]);
        // Every FCU off, plant scheduled on: the pump and the heat pump's base load draw.
        let p = b.step(&hot_inputs(), 7.0, Scheduled::both(true), 60.0);
        assert!(p.plant_on);
        assert_eq!(p.fan_w, 0.0);
        let pump = b.network().pump().power_kw(cfg.pump.freq_hz) * 1000.0;
        assert!((p.pump_w - pump).abs() < 1e-9, "{} vs {pump}", p.pump_w);
        let plant = Plant::new(&cfg.plant);
        let expect = plant.draw(0.0, 33.0, 7.0, true);
        assert!(expect.duty > 0.0 && expect.duty < 1.0);
        assert!((p.plant_w - expect.kw * 1000.0).abs() < 1e-9);
        // Scheduled off: no pump, no heat pump, even with fans running.
        b.set_levels([3; 7]).unwrap();
        let p = b.step(&hot_inputs(), 7.0, Scheduled::both(false), 60.0);
        assert!(!p.plant_on);
        assert_eq!(p.pump_w + p.plant_w, 0.0);
        assert!(p.fan_w > 0.0);
        // Pump on, heat pump idle (after 17:45 in the record): pump only.
        let p = b.step(
            &hot_inputs(),
            7.0,
            Scheduled {
                pump: Some(true),
                heat_pump: Some(false),
            },
            60.0,
        );
        assert!(!p.plant_on && p.pump_w > 0.0 && p.plant_w == 0.0);
        // No schedule known: the any-fan rule.
        let p = b.step(&hot_inputs(), 7.0, Scheduled::NONE, 60.0);
        assert!(p.plant_on && p.pump_w > 0.0 && p.plant_w > 0.0);
        // `any_fan` ignores the schedule.
        cfg.plant.schedule = PlantSchedule::AnyFan;
        let mut b = Building::new(&cfg).unwrap();
        let p = b.step(&hot_inputs(), 7.0, Scheduled::both(true), 60.0);
        assert!(!p.plant_on);
        assert_eq!(p.total_w(), 0.0);
    }

    #[test]
    fn network_is_solved_once_per_hydraulic_state() {
        let cfg = Config::defaults();
        let mut b = Building::new(&cfg).unwrap();
        let before = b.network().solves();
        b.set_levels([2; 7]).unwrap();
        b.set_levels([2; 7]).unwrap();
        for _ in 0..10 {
            b.step(&hot_inputs(), 7.0, Scheduled::NONE, 60.0);
        }
        assert_eq!(b.network().solves(), before + 1);
        // Another fan speed with the same valves open: no new solve, but a new coil law.
        let k2 = b.coils()[0].k_w_per_k;
        b.set_levels([3; 7]).unwrap();
        assert_eq!(b.network().solves(), before + 1);
        assert!(b.coils()[0].k_w_per_k > k2);
        // A new valve pattern solves once; returning to a known one is a lookup.
        b.set_levels([3, 0, 3, 3, 3, 3, 3]).unwrap();
        b.set_levels([1; 7]).unwrap();
        b.set_levels([3, 0, 1, 1, 1, 1, 1]).unwrap();
        assert_eq!(b.network().solves(), before + 2);
        assert!(b.set_levels([4, 0, 0, 0, 0, 0, 0]).is_err());
    }

    #[test]
    fn buildings_sharing_solved_states_solve_each_once_with_identical_physics() {
        let cfg = Config::defaults();
        let shared = SolvedStates::new();
        let (mut a, mut b, mut alone) = (
            Building::new(&cfg).unwrap(),
            Building::new(&cfg).unwrap(),
            Building::new(&cfg).unwrap(),
        );
        a.share_solved(shared.clone());
        b.share_solved(shared.clone());
        let patterns = [[1, 2, 0, 3, 0, 1, 2], [0, 0, 3, 3, 1, 0, 0], [2; 7]];
        for p in patterns {
            a.set_levels(p).unwrap();
        }
        assert_eq!(shared.len(), 3);
        let before = b.network().solves();
        for p in patterns {
            b.set_levels(p).unwrap();
            alone.set_levels(p).unwrap();
            for _ in 0..5 {
                let pb = b.step(&hot_inputs(), 7.0, Scheduled::NONE, 60.0);
                let pa = alone.step(&hot_inputs(), 7.0, Scheduled::NONE, 60.0);
                assert_eq!(pb, pa);
            }
            assert_eq!(b.temps(), alone.temps());
        }
        // b found every state a had solved; a new one it solves and shares.
        assert_eq!(b.network().solves(), before);
        b.set_levels([3, 3, 3, 0, 0, 0, 0]).unwrap();
        assert_eq!(b.network().solves(), before + 1);
        assert_eq!(shared.len(), 4);
    }

    #[test]
    fn cached_hydraulics_give_identical_physics() {
        let cfg = Config::defaults();
        let mut fresh = Building::new(&cfg).unwrap();
        let mut warm = Building::new(&cfg).unwrap();
        warm.set_levels([1, 2, 0, 3, 0, 1, 2]).unwrap();
        warm.set_levels([0; 7]).unwrap();
        for b in [&mut fresh, &mut warm] {
            b.set_temps([27.0; N_ZONES]);
            b.set_levels([1, 2, 0, 3, 0, 1, 2]).unwrap();
        }
        for _ in 0..20 {
            let a = fresh.step(&hot_inputs(), 7.0, Scheduled::NONE, 60.0);
            let b = warm.step(&hot_inputs(), 7.0, Scheduled::NONE, 60.0);
            assert_eq!(a, b);
        }
        assert_eq!(fresh.temps(), warm.temps());
    }

    #[test]
    fn cooling_lowers_temperature_and_costs_power() {
        let cfg = Config::nameplate();
        let mut off = Building::new(&cfg).unwrap();
        let mut on = Building::new(&cfg).unwrap();
        off.set_temps([28.0; N_ZONES]);
        on.set_temps([28.0; N_ZONES]);
        on.set_levels([3; 7]).unwrap();
        let mut energy = 0.0;
        for _ in 0..60 {
            off.step(&hot_inputs(), 7.0, Scheduled::NONE, 60.0);
            energy += on.step(&hot_inputs(), 7.0, Scheduled::NONE, 60.0).total_w();
        }
        for z in 0..N_ZONES {
            assert!(
                on.temps()[z] < off.temps()[z] - 1.0,
                "zone {z}: {:?} vs {:?}",
                on.temps(),
                off.temps()
            );
        }
        assert!(energy > 0.0);
    }
}
