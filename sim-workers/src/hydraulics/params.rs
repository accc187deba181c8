//! Tunable parameters of the pipe network model, the pump curve, and their sources.

use serde::{Deserialize, Serialize};

use super::HydraulicsError;

/// Pa per (m³/h)² of resistance for a flow coefficient Kv = 1 m³/h: Δp = (Q/Kv)² bar.
const PA_PER_BAR: f64 = 1.0e5;

/// The circulating pump: a quadratic head curve at rated speed, scaled by the affinity laws.
///
/// Head at rated speed: `H₀(G) = a0 + a1·G + a2·G²` in Pa with G in m³/h. At speed ratio
/// `r = f / f_rated` the affinity laws (similar operating points: G ∝ r, H ∝ r², P ∝ r³) give
/// `H(G, r) = r²·H₀(G / r) = a0·r² + a1·r·G + a2·G²`.
///
/// The reference simulator (`zhongdy15/rl-spbs`, `mz_model.py`, `PUMP.cal_pump`) instead
/// multiplies the rated curve at the *same* flow by r²; the affinity form is the physical one
/// and keeps the operating point of a purely quadratic system exactly on the similarity
/// parabola (flows ∝ r, heads ∝ r²). For this almost flat curve the two differ by < 0.5 %
/// of head between 30 and 50 Hz. Electrical power follows the spec and the reference:
/// `P = P_rated·r³`, independent of flow.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PumpCurve {
    /// Shut-off head at rated speed, Pa.
    pub a0_pa: f64,
    /// Linear coefficient, Pa per m³/h, at rated speed.
    pub a1_pa_per_m3h: f64,
    /// Quadratic coefficient, Pa per (m³/h)², at rated speed (negative).
    pub a2_pa_per_m3h2: f64,
    /// Rated frequency, Hz.
    pub rated_freq_hz: f64,
    /// Electrical power at rated frequency, kW.
    pub rated_power_kw: f64,
}

impl PumpCurve {
    /// The building's pump (README, "Equipment figures": head (Pa) = (−0.005427 G² +
    /// 0.06342 G + 25.67) × 9800 with G in m³/h at 50 Hz, rated power 3.0 kW; the reference's
    /// `a_24`, `b_24`, `c_24`, `power_basic24`). The record agrees: at 30 Hz the measured
    /// supply−return pressure difference at the pump is ≈ 95 kPa against 0.36 × 251.6 kPa.
    pub fn building_2021_08() -> Self {
        Self {
            a0_pa: 25.67 * 9800.0,
            a1_pa_per_m3h: 0.06342 * 9800.0,
            a2_pa_per_m3h2: -0.005427 * 9800.0,
            rated_freq_hz: 50.0,
            rated_power_kw: 3.0,
        }
    }

    /// Pump head in Pa at `flow_m3_per_h` and `freq_hz` (affinity-law scaling, see the type).
    pub fn head_pa(&self, flow_m3_per_h: f64, freq_hz: f64) -> f64 {
        let r = freq_hz / self.rated_freq_hz;
        self.a0_pa * r * r
            + self.a1_pa_per_m3h * r * flow_m3_per_h
            + self.a2_pa_per_m3h2 * flow_m3_per_h * flow_m3_per_h
    }

    /// dH/dG in Pa per m³/h at `flow_m3_per_h` and `freq_hz`.
    pub fn head_slope_pa_per_m3h(&self, flow_m3_per_h: f64, freq_hz: f64) -> f64 {
        let r = freq_hz / self.rated_freq_hz;
        self.a1_pa_per_m3h * r + 2.0 * self.a2_pa_per_m3h2 * flow_m3_per_h
    }

    /// Electrical power in kW at `freq_hz`: `P_rated·(f/f_rated)³` (0 when stopped).
    pub fn power_kw(&self, freq_hz: f64) -> f64 {
        if freq_hz <= 0.0 {
            return 0.0;
        }
        let r = freq_hz / self.rated_freq_hz;
        self.rated_power_kw * r * r * r
    }

    /// Hydraulic (water) power in kW delivered at a flow and frequency: G·H.
    pub fn hydraulic_power_kw(&self, flow_m3_per_h: f64, freq_hz: f64) -> f64 {
        flow_m3_per_h / 3600.0 * self.head_pa(flow_m3_per_h, freq_hz) / 1000.0
    }

    pub(crate) fn validate(&self) -> Result<(), HydraulicsError> {
        let bad = |msg: &str| {
            Err(HydraulicsError::InvalidParams {
                param: "pump",
                msg: msg.to_string(),
            })
        };
        let all = [
            self.a0_pa,
            self.a1_pa_per_m3h,
            self.a2_pa_per_m3h2,
            self.rated_freq_hz,
            self.rated_power_kw,
        ];
        if all.iter().any(|v| !v.is_finite()) {
            return bad("pump curve coefficients must be finite");
        }
        if self.a0_pa <= 0.0 {
            return bad("shut-off head a0 must be positive");
        }
        if self.rated_freq_hz <= 0.0 {
            return bad("rated frequency must be positive");
        }
        if self.rated_power_kw < 0.0 {
            return bad("rated power must not be negative");
        }
        Ok(())
    }
}

impl Default for PumpCurve {
    fn default() -> Self {
        Self::building_2021_08()
    }
}

/// Pipe friction added to each branch's lumped local resistance.
///
/// The reference simulator ignores pipe length (its S is the file's local resistance only,
/// which is exactly ζ = 4 per plain pipe). Darcy–Weisbach friction,
/// `Δp = λ·(L/d)·ρv²/2`, is added here so that long runs cost head. To keep the branch law
/// `Δp = S·G·|G|` (the spec's form) λ is frozen per branch at a design velocity instead of
/// being re-evaluated at every flow; at the flows this network sees (0.5–1.5 m/s in DN20) that
/// changes λ by < 10 %.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum FrictionModel {
    /// No friction: S is the file's local resistance only (the reference's model).
    None,
    /// One Darcy friction factor λ for every pipe.
    ConstantDarcy {
        /// Darcy friction factor λ (dimensionless).
        factor: f64,
    },
    /// λ from Swamee–Jain (1976), or 64/Re when laminar (Re < 2300), evaluated per branch at
    /// `design_velocity_m_per_s` with the water properties of [`HydraulicParams`].
    DesignPoint {
        /// Absolute roughness, m. Default 4.6e-5 m: commercial steel (Moody 1944; the
        /// standard table value).
        roughness_m: f64,
        /// Velocity at which λ is evaluated, m/s. Default 0.9 m/s: the reference simulator's
        /// design velocity (its initial flows are `area · 0.9 · 3600` m³/h), also a usual
        /// design velocity for DN20–DN65 chilled-water pipes.
        design_velocity_m_per_s: f64,
    },
}

/// Resistance of an FCU valve as a function of its opening `x ∈ (0, 1]` (x = 0 is handled by
/// [`ClosedValveModel`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum ValveCharacteristic {
    /// The reference simulator's valve curve (`zhongdy15/rl-spbs`, `utils.py`,
    /// `cal_valve_Sv`): S = 13100·e^(−0.1801·p) + 6680·e^(−0.04819·p) Pa/(m³/h)² with
    /// p = 100·x %. Fully open it adds 53.9 Pa/(m³/h)² (the coil branch's own resistance in
    /// the data dominates); at p → 0 it only reaches 19 780 Pa/(m³/h)², a valve that never
    /// shuts, which is why x = 0 is not taken from this curve.
    Reference,
    /// Equal-percentage valve: Kv = Kvs·R^(x−1), S = 1 bar / Kv².
    EqualPercentage {
        /// Flow coefficient fully open, m³/h at 1 bar.
        kvs_m3_per_h: f64,
        /// Rangeability R = Kvs / Kv(x→0).
        rangeability: f64,
    },
    /// Linear valve: Kv = Kvs·x, S = 1 bar / Kv².
    Linear {
        /// Flow coefficient fully open, m³/h at 1 bar.
        kvs_m3_per_h: f64,
    },
}

impl ValveCharacteristic {
    /// Valve resistance in Pa/(m³/h)² at opening `x ∈ (0, 1]`.
    pub fn resistance_pa_per_m3h2(&self, x: f64) -> f64 {
        match *self {
            ValveCharacteristic::Reference => {
                let p = 100.0 * x;
                13100.0 * (-0.1801 * p).exp() + 6680.0 * (-0.04819 * p).exp()
            }
            ValveCharacteristic::EqualPercentage {
                kvs_m3_per_h,
                rangeability,
            } => {
                let kv = kvs_m3_per_h * rangeability.powf(x - 1.0);
                PA_PER_BAR / (kv * kv)
            }
            ValveCharacteristic::Linear { kvs_m3_per_h } => {
                let kv = kvs_m3_per_h * x;
                PA_PER_BAR / (kv * kv)
            }
        }
    }
}

/// What a closed valve (opening exactly 0) does to its coil branch.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum ClosedValveModel {
    /// The branch is taken out: its equation becomes `G = 0`, so its flow is exactly zero and
    /// the Jacobian row is a unit row (never singular), while the pressures at its ends still
    /// come from the rest of the network. A node cut off from the pressure reference by
    /// isolated branches is reported as [`HydraulicsError::Disconnected`].
    Isolate,
    /// A tight but leaking valve: S = 1 bar / Kv_leak². Kv_leak = 2.5e-4 m³/h is the
    /// IEC 60534-4 class IV seat leakage (0.01 % of rated Kv) of a Kvs 2.5 FCU valve, ≈ 0.4
    /// L/h at 2.5 bar.
    Leakage {
        /// Leakage flow coefficient, m³/h at 1 bar.
        kv_m3_per_h: f64,
    },
}

/// How the pipe data's undocumented `pipe_z` row enters the equations.
///
/// In the files it is 0 except +6 on branch 1 (plant → building supply riser, 12 m), −3 on
/// branch 26 (return main into the pump) and −6 on branch 28 (pump discharge → expansion-tank
/// node). The reference simulator adds `9800·pipe_z` Pa to the branch's loss, i.e. it is an
/// elevation rise in metres of water along the branch. But in a closed, water-filled loop the
/// weight of the water cancels around every loop (a rise in the supply is matched by a fall
/// in the return), and these three values sum to −3 m around every pump circuit, so read
/// literally they act as a 29.4 kPa pump nobody installed. Hence the default ignores them:
/// they change static pressure levels, never flows; and they cannot give consistent node
/// elevations, so reported pressures carry no hydrostatic part.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum PipeZModel {
    /// Elevation terms cancel around closed loops: `pipe_z` is not used.
    ClosedLoop,
    /// The reference's literal model: each branch's loss gets `pa_per_m · pipe_z`
    /// (the reference uses 9800 Pa/m).
    ReferenceLiteral {
        /// Pa per metre of `pipe_z` (ρ·g).
        pa_per_m: f64,
    },
}

/// Everything a user may tune in the pipe network model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HydraulicParams {
    /// Water density, kg/m³ (only used in the friction term). Default 999.7: water at
    /// 10 °C, the mean of the 7/12 °C design chilled water (standard water tables).
    pub water_density_kg_m3: f64,
    /// Kinematic viscosity, m²/s (friction factor). Default 1.307e-6: water at 10 °C.
    pub kinematic_viscosity_m2_s: f64,
    /// Pipe friction model (default: Swamee–Jain at 0.9 m/s, steel).
    pub friction: FrictionModel,
    /// Valve opening for fan level 0 (off), 1, 2, 3. Default `[0, 1, 1, 1]`: each FCU has a
    /// two-way on/off valve interlocked with its fan, shut when the unit is off and fully
    /// open at any fan speed (the usual FCU control; the record has no valve signal, and the
    /// reference keeps every valve at 100 % even when the fan is off, which would let off
    /// units draw chilled water).
    pub fan_level_opening: [f64; 4],
    /// Valve characteristic for openings in (0, 1] (default: the reference's curve).
    pub valve: ValveCharacteristic,
    /// Closed-valve treatment (default: isolate the branch).
    pub closed_valve: ClosedValveModel,
    /// Valve opening of the coils outside the control problem (room 8). Default 1.0: the
    /// reference never changes it from 100 %; it also keeps a flow path open when all seven
    /// zones are off, like a bypass.
    pub extra_coil_opening: f64,
    /// Resistance of the valve in the pump branch, Pa/(m³/h)². Default 1000: the reference's
    /// `cal_pump_valve` for an open pump valve.
    pub pump_valve_resistance_pa_per_m3h2: f64,
    /// How `pipe_z` is used (default: not at all, see [`PipeZModel`]).
    pub pipe_z: PipeZModel,
    /// Pairs of branches whose pipe data (all five rows) are exchanged before use. Default
    /// `[(20, 25)]`: in the shipped files branch 20 (node 9 → 18, a coil between supply and
    /// return, room 1's in the reference) carries DN50 main data (7.8 m, S = 40.07), the exact
    /// mirror of supply main 8, while branch 25 (node 14 → 11, the return main that closes
    /// sub-main B) carries DN20 coil data (3.8 m, S = 3697). Every other supply/return pair
    /// mirrors (9↔19, 10↔18, 11↔17, 12↔16, 13↔15, 2↔6, 3↔5) and every other coil is a DN20
    /// 3.6–4 m branch, so the two columns are swapped; read literally, room 1's "coil" would
    /// draw most of sub-main B's water. Set to `[]` for the literal files.
    pub pipe_data_swaps: Vec<(usize, usize)>,
    /// Pressure of the ground (expansion tank) node, Pa, added to every reported node
    /// pressure. Default 0: pressures are relative to the pressurisation point. (The record's
    /// pump pressures with the pump off read ≈ 250–259 kPa.)
    pub reference_pressure_pa: f64,
    /// Convergence: largest allowed residual of the pump-curve equation, and of every other
    /// branch energy equation, in kPa. Default 1e-3 (the spec).
    pub pump_residual_tol_kpa: f64,
    /// Convergence: largest allowed Newton flow update relative to the largest branch flow.
    /// Default 1e-6 (the spec).
    pub rel_flow_tol: f64,
    /// Newton iterations before [`HydraulicsError::NotConverged`]. Default 50.
    pub max_iterations: u32,
    /// The derivative of S·G·|G| is 2·S·|G|, zero at G = 0; it is evaluated with |G| no
    /// smaller than this, m³/h (the residual itself stays exact). Default 1e-6 (1 mL/h).
    pub zero_flow_regularisation_m3_per_h: f64,
    /// Smallest flow scale for the relative flow change, m³/h (relevant only when every flow
    /// is tiny, e.g. at a very low pump speed). Default 1e-3 (1 L/h).
    pub flow_scale_floor_m3_per_h: f64,
}

impl Default for HydraulicParams {
    fn default() -> Self {
        Self {
            water_density_kg_m3: 999.7,
            kinematic_viscosity_m2_s: 1.307e-6,
            friction: FrictionModel::DesignPoint {
                roughness_m: 4.6e-5,
                design_velocity_m_per_s: 0.9,
            },
            fan_level_opening: [0.0, 1.0, 1.0, 1.0],
            valve: ValveCharacteristic::Reference,
            closed_valve: ClosedValveModel::Isolate,
            extra_coil_opening: 1.0,
            pump_valve_resistance_pa_per_m3h2: 1000.0,
            pipe_z: PipeZModel::ClosedLoop,
            pipe_data_swaps: vec![(20, 25)],
            reference_pressure_pa: 0.0,
            pump_residual_tol_kpa: 1e-3,
            rel_flow_tol: 1e-6,
            max_iterations: 50,
            zero_flow_regularisation_m3_per_h: 1e-6,
            flow_scale_floor_m3_per_h: 1e-3,
        }
    }
}

impl HydraulicParams {
    /// Valve opening for a fan level (0 = off … 3 = high), or `None` for a level above 3.
    pub fn valve_opening(&self, fan_level: u8) -> Option<f64> {
        self.fan_level_opening.get(usize::from(fan_level)).copied()
    }

    /// Darcy friction factor of a pipe of diameter `d` under this model, or 0 for none.
    pub fn friction_factor(&self, diameter_m: f64) -> f64 {
        match self.friction {
            FrictionModel::None => 0.0,
            FrictionModel::ConstantDarcy { factor } => factor,
            FrictionModel::DesignPoint {
                roughness_m,
                design_velocity_m_per_s,
            } => {
                let re = design_velocity_m_per_s * diameter_m / self.kinematic_viscosity_m2_s;
                if re < 2300.0 {
                    64.0 / re
                } else {
                    let t = (roughness_m / (3.7 * diameter_m) + 5.74 / re.powf(0.9)).log10();
                    0.25 / (t * t)
                }
            }
        }
    }

    /// Friction resistance of a pipe, Pa/(m³/h)²: λ·(L/d)·ρ/(2A²) with G in m³/h.
    pub fn friction_resistance_pa_per_m3h2(
        &self,
        diameter_m: f64,
        area_m2: f64,
        length_m: f64,
    ) -> f64 {
        let lambda = self.friction_factor(diameter_m);
        lambda * length_m / diameter_m * self.water_density_kg_m3
            / (2.0 * area_m2 * area_m2)
            / (3600.0 * 3600.0)
    }

    /// Resistance in Pa/(m³/h)² that a valve at `opening` adds, or `None` when the branch is
    /// isolated (closed under [`ClosedValveModel::Isolate`]).
    pub fn valve_resistance_pa_per_m3h2(&self, opening: f64) -> Option<f64> {
        if opening > 0.0 {
            Some(self.valve.resistance_pa_per_m3h2(opening.min(1.0)))
        } else {
            match self.closed_valve {
                ClosedValveModel::Isolate => None,
                ClosedValveModel::Leakage { kv_m3_per_h } => {
                    Some(PA_PER_BAR / (kv_m3_per_h * kv_m3_per_h))
                }
            }
        }
    }

    /// Check every value; the error names the parameter.
    pub fn validate(&self) -> Result<(), HydraulicsError> {
        fn bad(param: &'static str, msg: impl Into<String>) -> Result<(), HydraulicsError> {
            Err(HydraulicsError::InvalidParams {
                param,
                msg: msg.into(),
            })
        }
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(self.water_density_kg_m3) {
            return bad("water_density_kg_m3", "must be positive and finite");
        }
        if !pos(self.kinematic_viscosity_m2_s) {
            return bad("kinematic_viscosity_m2_s", "must be positive and finite");
        }
        match self.friction {
            FrictionModel::None => {}
            FrictionModel::ConstantDarcy { factor } => {
                if !(factor.is_finite() && factor >= 0.0) {
                    return bad("friction", "ConstantDarcy factor must be >= 0 and finite");
                }
            }
            FrictionModel::DesignPoint {
                roughness_m,
                design_velocity_m_per_s,
            } => {
                if !(roughness_m.is_finite() && roughness_m >= 0.0 && pos(design_velocity_m_per_s))
                {
                    return bad(
                        "friction",
                        "DesignPoint needs roughness >= 0 and a positive design velocity",
                    );
                }
            }
        }
        if self
            .fan_level_opening
            .iter()
            .any(|&x| !(0.0..=1.0).contains(&x))
        {
            return bad("fan_level_opening", "openings must lie in [0, 1]");
        }
        match self.valve {
            ValveCharacteristic::Reference => {}
            ValveCharacteristic::EqualPercentage {
                kvs_m3_per_h,
                rangeability,
            } => {
                if !(pos(kvs_m3_per_h) && rangeability.is_finite() && rangeability > 1.0) {
                    return bad(
                        "valve",
                        "EqualPercentage needs Kvs > 0 and rangeability > 1",
                    );
                }
            }
            ValveCharacteristic::Linear { kvs_m3_per_h } => {
                if !pos(kvs_m3_per_h) {
                    return bad("valve", "Linear needs Kvs > 0");
                }
            }
        }
        if let ClosedValveModel::Leakage { kv_m3_per_h } = self.closed_valve {
            if !pos(kv_m3_per_h) {
                return bad("closed_valve", "Leakage Kv must be positive");
            }
        }
        if !(0.0..=1.0).contains(&self.extra_coil_opening) {
            return bad("extra_coil_opening", "must lie in [0, 1]");
        }
        if !(self.pump_valve_resistance_pa_per_m3h2.is_finite()
            && self.pump_valve_resistance_pa_per_m3h2 >= 0.0)
        {
            return bad(
                "pump_valve_resistance_pa_per_m3h2",
                "must be >= 0 and finite",
            );
        }
        if let PipeZModel::ReferenceLiteral { pa_per_m } = self.pipe_z {
            if !pa_per_m.is_finite() {
                return bad("pipe_z", "pa_per_m must be finite");
            }
        }
        if !self.reference_pressure_pa.is_finite() {
            return bad("reference_pressure_pa", "must be finite");
        }
        if !pos(self.pump_residual_tol_kpa) {
            return bad("pump_residual_tol_kpa", "must be positive");
        }
        if !pos(self.rel_flow_tol) {
            return bad("rel_flow_tol", "must be positive");
        }
        if self.max_iterations == 0 {
            return bad("max_iterations", "must be at least 1");
        }
        if !pos(self.zero_flow_regularisation_m3_per_h) {
            return bad("zero_flow_regularisation_m3_per_h", "must be positive");
        }
        if !pos(self.flow_scale_floor_m3_per_h) {
            return bad("flow_scale_floor_m3_per_h", "must be positive");
        }
        Ok(())
    }
}
