//! The configuration sections. Field docs are short; `defaults.toml` gives each default's
//! source.

use serde::{Deserialize, Serialize};

/// A config enum whose variants are spelled as strings in files, on the command line and
/// in tables: each `Variant = "spelling"` is written once and gives the serde name, the
/// `const fn name`, `ALL` (in declaration order), `from_name` and `Display`.
macro_rules! named_enum {
    (
        $(#[$attr:meta])*
        $vis:vis enum $name:ident {
            $(
                $(#[$vattr:meta])*
                $variant:ident = $spelling:literal,
            )+
        }
    ) => {
        $(#[$attr])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
        $vis enum $name {
            $(
                $(#[$vattr])*
                #[serde(rename = $spelling)]
                $variant,
            )+
        }

        impl $name {
            /// Every variant, in declaration order.
            pub const ALL: [$name; [$($spelling),+].len()] = [$($name::$variant),+];

            /// The config spelling.
            pub const fn name(self) -> &'static str {
                match self {
                    $($name::$variant => $spelling,)+
                }
            }

            /// The variant spelled `name` in files and tables.
            pub fn from_name(name: &str) -> Option<$name> {
                $name::ALL.into_iter().find(|v| v.name() == name)
            }
        }

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.name())
            }
        }
    };
}

/// Zones in the building (fixed by the paper's control problem).
pub const N_ZONES: usize = 7;

/// The whole configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub data: DataConfig,
    pub site: SiteConfig,
    pub zones: ZonesConfig,
    pub envelope: EnvelopeConfig,
    pub occupants: OccupantsConfig,
    pub fcu: FcuConfig,
    pub pump: PumpConfig,
    pub hydraulics: HydraulicsConfig,
    pub plant: PlantConfig,
    pub comfort: ComfortConfig,
    pub task: TaskConfig,
    pub reward: RewardConfig,
    pub episodes: EpisodesConfig,
    pub calibration: CalibrationConfig,
    pub labels: LabelsConfig,
    pub planner_labels: PlannerLabelsConfig,
    pub tuned_rule: TunedRuleConfig,
    pub llm: LlmConfig,
    pub mask_service: MaskServiceConfig,
    pub dqn: DqnConfig,
    pub mpc: MpcConfig,
    pub pipeline: PipelineConfig,
    pub tunnel: TunnelConfig,
}

/// Where the record comes from and where outputs go.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Record directory; empty = embedded copy.
    pub record_dir: String,
    /// Output directory for fitted parameters, runs, reports.
    pub output_dir: String,
}

/// Site geometry for solar position.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteConfig {
    pub latitude_deg: f64,
    pub longitude_deg: f64,
    pub timezone_meridian_deg: f64,
    pub ground_reflectance: f64,
}

/// Facing of an outer wall.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Orientation {
    N,
    E,
    S,
    W,
}

impl Orientation {
    /// Surface azimuth, degrees clockwise from north.
    pub fn azimuth_deg(self) -> f64 {
        match self {
            Orientation::N => 0.0,
            Orientation::E => 90.0,
            Orientation::S => 180.0,
            Orientation::W => 270.0,
        }
    }
}

/// Zone geometry and the calibrated zone parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ZonesConfig {
    pub floor_area_m2: f64,
    pub height_m: f64,
    pub outer_wall_area_m2: f64,
    pub wall_orientation: [Orientation; N_ZONES],
    pub thermal_mass_factor: [f64; N_ZONES],
    pub mass_factor: [f64; N_ZONES],
    pub mass_coupling_w_per_k: [f64; N_ZONES],
    pub beta: [f64; N_ZONES],
    pub coil_factor: [f64; N_ZONES],
    pub envelope_factor: [f64; N_ZONES],
    pub surroundings_ua_w_per_k: [f64; N_ZONES],
    pub surroundings_temp_c: f64,
    pub eta_56_w_per_k: f64,
    pub eta_67_w_per_k: f64,
    pub eta_57_w_per_k: f64,
}

/// OTTV envelope figures.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvelopeConfig {
    pub window_to_wall_ratio: f64,
    pub wall_u_w_per_m2k: f64,
    pub window_u_w_per_m2k: f64,
    pub roof_u_w_per_m2k: f64,
    pub roof_area_m2: f64,
    pub shading_coefficient: f64,
    pub solar_absorptance: f64,
    pub wall_outer_resistance_m2k_per_w: f64,
    pub roof_outer_resistance_m2k_per_w: f64,
    pub reference_glass_shgc: f64,
}

/// Occupant heat gain constants.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OccupantsConfig {
    pub q_p_w: f64,
    pub q_d_w: f64,
}

/// Fan coil units (all seven alike).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FcuConfig {
    pub airflow_m3_per_h: [f64; 4],
    pub fan_power_high_w: f64,
    pub fan_power_exponent: f64,
    pub rated_water_flow_l_per_h: f64,
    pub design_supply_air_c: f64,
    pub design_entering_air_c: f64,
    pub design_water_c: f64,
    pub ua_airflow_exponent: f64,
    pub valve_opening: [f64; 4],
}

/// The circulating pump.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PumpConfig {
    pub curve_a2: f64,
    pub curve_a1: f64,
    pub curve_a0: f64,
    pub rated_freq_hz: f64,
    pub rated_power_kw: f64,
    pub freq_hz: f64,
}

/// Pipe-network solver settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HydraulicsConfig {
    pub pump_residual_tol_kpa: f64,
    pub rel_flow_tol: f64,
    pub max_iterations: u32,
    pub extra_coil_opening: f64,
    pub pipe_data_swaps: Vec<[u32; 2]>,
}

/// Where the chilled-water supply temperature comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SupplyWaterSource {
    Fixed,
    Record,
}

/// When the plant (heat pump and circulating pump) runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlantSchedule {
    /// The day's recorded schedule (`pump_onoff_feedback`): the operators ran the plant
    /// 07:51-18:10 on working days whatever the FCUs did; a minute without a record
    /// falls back to `any_fan`.
    Record,
    /// Only while at least one FCU runs.
    AnyFan,
}

/// The chilled-water plant.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantConfig {
    pub supply_water_c: f64,
    pub supply_water_source: SupplyWaterSource,
    pub schedule: PlantSchedule,
    pub carnot_efficiency: f64,
    pub evaporator_approach_k: f64,
    pub condenser_approach_k: f64,
    pub cop_min: f64,
    pub cop_max: f64,
    pub latent_load_factor: f64,
    pub base_load_kw: f64,
    pub distribution_ua_kw_per_k: f64,
    pub standby_kw: f64,
    pub compressor_kw_at_32c: f64,
    pub compressor_kw_per_k: f64,
}

/// Fixed PMV inputs (the paper's values).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ComfortConfig {
    pub air_speed_m_s: f64,
    pub relative_humidity_pct: f64,
    pub clothing_clo: f64,
    pub metabolic_met: f64,
    pub external_work_met: f64,
}

/// Reward weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardConfig {
    pub energy: EnergyTerm,
    pub lambda_p: f64,
}

/// Which electrical power the reward's energy term charges.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EnergyTerm {
    /// The whole HVAC draw: fans, circulating pump and heat pump (the calibrated plant).
    Hvac,
    /// The fans only (the paper's code).
    Fans,
}

impl EnergyTerm {
    /// The charged part of a power or energy, given the whole HVAC figure and the fans'.
    pub fn charged(self, hvac: f64, fans: f64) -> f64 {
        match self {
            EnergyTerm::Hvac => hvac,
            EnergyTerm::Fans => fans,
        }
    }

    /// What it charges, for messages ("HVAC (fans + pump + heat pump)", "fan").
    pub fn describe(self) -> &'static str {
        match self {
            EnergyTerm::Hvac => "HVAC (fans + pump + heat pump)",
            EnergyTerm::Fans => "fan",
        }
    }
}

/// The task preset: a named set of reward and episode keys applied over the defaults and
/// under the user's file (`config/tasks/*.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskConfig {
    pub preset: String,
}

/// Episode timing and the day split.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodesConfig {
    pub start_minute: u32,
    pub end_minute: u32,
    pub control_step_min: u32,
    pub physics_step_min: u32,
    pub initial_temp_noise_c: f64,
    pub mix_training_days: bool,
    pub terminal_at_end: bool,
    pub heldout_days: Vec<String>,
    pub excluded_days: Vec<String>,
}

impl EpisodesConfig {
    /// Control steps per episode (120 with the defaults).
    pub fn steps_per_episode(&self) -> u32 {
        (self.end_minute - self.start_minute) / self.control_step_min
    }
}

/// Calibration settings and parameter bounds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationConfig {
    pub max_iterations: u32,
    pub beta_min: f64,
    pub beta_max: f64,
    pub coil_factor_min: f64,
    pub coil_factor_max: f64,
    pub thermal_mass_factor_min: f64,
    pub thermal_mass_factor_max: f64,
    pub mass_factor_min: f64,
    pub mass_factor_max: f64,
    pub mass_coupling_min_w_per_k: f64,
    pub mass_coupling_max_w_per_k: f64,
    pub envelope_factor_min: f64,
    pub envelope_factor_max: f64,
    pub surroundings_ua_max_w_per_k: f64,
    pub eta_max_w_per_k: f64,
    pub fit_energy: bool,
    pub energy_max_iterations: u32,
    pub fit_carnot_efficiency: bool,
    pub carnot_efficiency_min: f64,
    pub carnot_efficiency_max: f64,
    pub latent_load_factor_max: f64,
    pub base_load_max_kw: f64,
    pub distribution_ua_max_kw_per_k: f64,
    pub standby_max_kw: f64,
    pub fitted_file: String,
}

/// kNN feasible-action labels.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelsConfig {
    pub k: u32,
    pub tau: f64,
    pub weight_zone_temp: f64,
    pub weight_occupancy: f64,
    pub weight_outdoor_temp: f64,
    pub weight_prev_levels: f64,
    pub weight_time: f64,
    pub stay_put: bool,
    /// Widen each FCU's set by the levels up to this many steps above a kept level
    /// (more airflow; 0: none).
    pub dilate_up: u32,
    /// Widen each FCU's set by the levels up to this many steps below a kept level
    /// (less airflow; 0: none).
    pub dilate_down: u32,
}

/// Feasible sets from the planner (`hvacrl labels build --from planner`, mask source
/// `planner`): the planner acts on the training days, and at each state a level of an FCU
/// is feasible when setting that FCU to it for the plan's first block costs at most
/// `margin` of the plan's reward over the horizon; a new state's set for an FCU is taken
/// from the `k` labelled states nearest in that FCU's zone.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannerLabelsConfig {
    /// The planner whose choices label the states (an unmasked one).
    pub planner: MpcController,
    /// Reward over the horizon a level may cost against the planner's plan and stay in.
    pub margin: f64,
    /// Episodes per training day, each from its own start temperatures.
    pub starts: u32,
    /// Share of steps on which the labelling episodes take a uniformly random action
    /// instead of the planner's (the states a learner visits off the planner's path).
    pub explore: f64,
    /// Nearest labelled states a new state's set is drawn from.
    pub k: u32,
    /// A level is kept when it is feasible in at least this share of the neighbours
    /// (0: in at least one).
    pub tau: f64,
    /// Which states are near: in the whole state, or in each FCU's own zone.
    pub search: PlannerSearch,
    /// Distance weights of the neighbour search (standardised features: the zones'
    /// temperatures, occupancies and previous levels, the outdoor temperature, the time
    /// of day).
    pub weight_zone_temp: f64,
    pub weight_occupancy: f64,
    pub weight_outdoor_temp: f64,
    pub weight_prev_level: f64,
    pub weight_time: f64,
    /// A planner label file (`planner-labels.jsonl` of `labels build --from planner`) the
    /// `planner` source reads; empty: label the training days at start.
    pub file: String,
}

named_enum! {
    /// How the `planner` source finds a new state's labelled neighbours
    /// (`[planner_labels] search`).
    pub enum PlannerSearch {
        /// The k states nearest over every zone's features: one search, every FCU's set
        /// from the same neighbours.
        State = "state",
        /// Per FCU, the k states nearest over its own zone's features.
        Zone = "zone",
    }
}

/// The tuned rule baseline: a thermostat family searched on the training days.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TunedRuleConfig {
    pub setpoints_c: Vec<f64>,
    pub dead_bands_k: Vec<f64>,
    pub level_steps_k: Vec<f64>,
    pub off_when_empty: Vec<bool>,
    pub seeds: u32,
}

/// Language-model fine-tuning.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LlmConfig {
    pub lora_rank: u32,
    pub lora_alpha: f64,
    pub lora_dropout: f64,
    pub epochs: u32,
    pub warmup_steps: u32,
    pub effective_batch: u32,
    pub validation_share: f64,
    pub learning_rate: f64,
    pub skip_analysis: bool,
    pub max_analysis_bytes: u32,
    pub prompt_steps: u32,
    /// How states become prompts and labels answers, for export, training and decoding.
    pub template: PromptTemplateName,
    /// A Hugging Face `tokenizer.json` for a base with a real vocabulary ("" = the base's
    /// own `tokenizer.json`, else the embedded byte vocabulary).
    pub tokenizer: String,
    /// A base model directory in Hugging Face layout ("" = the embedded base).
    pub base: String,
    /// The mask task's LoRA adapter directory ("" = the embedded one on the embedded base,
    /// none on another base).
    pub mask_adapter: String,
    /// The direct-control task's adapter, likewise.
    pub direct_adapter: String,
    pub sft_include_logged: bool,
    pub analysis_share: f64,
    pub hidden_size: u32,
    pub num_layers: u32,
    pub num_heads: u32,
    pub num_kv_heads: u32,
    pub intermediate_size: u32,
    pub max_positions: u32,
    pub pretrain_epochs: u32,
    pub pretrain_learning_rate: f64,
    pub pretrain_sim_days: u32,
    pub sim_explore: f64,
    pub seed: u64,
}

named_enum! {
    /// A prompt template ([`LlmConfig::template`]).
    #[derive(Hash)]
    pub enum PromptTemplateName {
        /// The embedded model's: BOS, a one-line task header, `prompt_steps` steps of the
        /// window, `=>`, the answer, EOS.
        Compact = "compact",
        /// The paper's: its instruction, domain knowledge and output schema, the 5-step
        /// window and the answer with its analysis, in Llama 3's chat format as
        /// LLaMA-Factory's `llama3` template applies it to the Alpaca rows `labels build`
        /// writes.
        Paper = "paper",
    }
}

named_enum! {
    /// Which mask source serves requests (`[mask_service] source`).
    pub enum MaskSourceName {
        Llm = "llm",
        Knn = "knn",
        CacheLlm = "cache+llm",
        Full = "full",
        Fixed = "fixed",
        /// kNN over the planner's feasible sets on the training days (`[planner_labels]`).
        Planner = "planner",
    }
}

named_enum! {
    /// Where a pipeline run's masks are computed (`[mask_service] placement`).
    #[derive(Default)]
    pub enum MaskPlacement {
        /// In the workers for the sources that need no model and nothing a worker does
        /// not have (`knn`, `full`, `fixed`), by the mask service for the others.
        #[default]
        Auto = "auto",
        /// Always by the mask service (a thread or an `hvacrl mask-service` process).
        Service = "service",
        /// In each worker, beside its environments (`knn`, `full`, `fixed`).
        Worker = "worker",
    }
}

impl MaskSourceName {
    /// Whether a worker can compute this source's masks itself: no model to serve and
    /// nothing to build that the worker does not already have (the record).
    pub const fn computable_in_worker(self) -> bool {
        matches!(
            self,
            MaskSourceName::Knn | MaskSourceName::Full | MaskSourceName::Fixed
        )
    }
}

impl MaskServiceConfig {
    /// Whether a pipeline run's workers compute `source`'s masks themselves (no mask
    /// service).
    pub const fn in_worker_for(&self, source: MaskSourceName) -> bool {
        match self.placement {
            MaskPlacement::Service => false,
            MaskPlacement::Auto | MaskPlacement::Worker => source.computable_in_worker(),
        }
    }

    /// [`MaskServiceConfig::in_worker_for`] the configured source.
    pub const fn in_worker(&self) -> bool {
        self.in_worker_for(self.source)
    }
}

/// What a client does when the mask service does not answer in time.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FallbackPolicy {
    Full,
    Last,
    Knn,
}

/// The mask service.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MaskServiceConfig {
    pub source: MaskSourceName,
    /// Where a pipeline run computes its masks.
    #[serde(default)]
    pub placement: MaskPlacement,
    pub max_batch: u32,
    pub max_wait_us: u64,
    pub max_clients: u32,
    pub request_timeout_ms: u64,
    pub fallback: FallbackPolicy,
    pub cache_temp_step_c: f64,
    pub cache_occupancy_step: f64,
    pub cache_outdoor_step_c: f64,
    pub cache_time_step_min: f64,
    pub cache_key_prev_levels: bool,
    pub cache_file: String,
    pub cache_max_entries: u64,
    pub max_requests_per_client: u32,
    pub fixed_zone_sets: Vec<u8>,
}

/// DQN hyperparameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DqnConfig {
    pub gamma: f64,
    pub batch_size: u32,
    pub buffer_size: u64,
    pub hidden: Vec<u32>,
    pub learning_rate: f64,
    pub exploration_final_eps: f64,
    pub exploration_fraction: f64,
    pub target_update_interval: u32,
    pub train_freq: u32,
    pub gradient_steps: u32,
    pub learning_starts: u64,
    pub total_timesteps: u64,
    pub mask_penalty: f64,
    pub reward_scale: f64,
    pub max_grad_norm: f64,
    pub head: QHead,
    pub double: bool,
    pub n_step: u32,
    pub decomposed: bool,
    pub lr_final_fraction: f64,
    pub policy_average: f64,
    /// A planner whose decisions the learner is taught from (DQfD), or none. A masked
    /// learner's teacher plans inside its masks.
    pub teacher: Teacher,
    /// Training episodes acted by the teacher at the start of the run (demonstrations).
    pub teacher_episodes: u32,
    /// After those, the teacher labels every this many states the learner visits (0: none).
    pub teacher_every: u32,
    /// Weight of the large-margin loss on the teacher's decisions.
    pub teacher_weight: f64,
    /// Margin by which the teacher's action must beat every other action (scaled Q units).
    pub teacher_margin: f64,
    /// Weight of the TD loss while taught: 1 = DQfD (demonstrations and RL), 0 = the
    /// demonstrations only (behaviour cloning with the large-margin loss).
    pub teacher_rl_weight: f64,
    /// Decisions kept (a ring; the oldest go first).
    pub teacher_buffer: u64,
    /// Threads a worker's teacher plans its environments' decisions on at once.
    #[serde(default = "default_teacher_threads")]
    pub teacher_threads: u32,
    /// Share of each update's batch that is demonstrations (the rest from the replay); 0: a
    /// separate batch of `batch_size` demonstrations beside a whole replay batch.
    #[serde(default = "default_teacher_share")]
    pub teacher_share: f64,
    /// Whether the learners' networks read the observation's state estimate (the zones'
    /// mass temperatures from the environment's observer, `layout::MASS_ESTIMATE`);
    /// false zeroes it in the normaliser: the paper's 5-step window alone.
    pub state_estimate: bool,
    /// Whether the learners' networks read the observation's weather forecast
    /// (`layout::FORECAST`); false zeroes it in the normaliser.
    pub forecast: bool,
}

named_enum! {
    /// The planner `[dqn] teacher` names: the learner is taught from its decisions (DQfD).
    pub enum Teacher {
        /// No teacher: the learner learns from its own experience only.
        None = "none",
        /// The planner with the day's recorded inputs.
        MpcOracle = "mpc-oracle",
        /// The planner with forecasts.
        MpcForecast = "mpc-forecast",
    }
}

impl Teacher {
    /// The planner that teaches (unmasked: a masked learner's teacher is held to its
    /// masks by the learner's side), `None` for no teacher.
    pub fn planner(self) -> Option<MpcController> {
        match self {
            Teacher::None => None,
            Teacher::MpcOracle => Some(MpcController::MpcOracle),
            Teacher::MpcForecast => Some(MpcController::MpcForecast),
        }
    }
}

fn default_teacher_threads() -> u32 {
    1
}

fn default_teacher_share() -> f64 {
    0.25
}

impl DqnConfig {
    /// Rows of a taught update: (from the replay, demonstrations). `teacher_share` of the
    /// batch are demonstrations, at least one and at most all but one; with a share of 0
    /// (or a batch of one) a whole batch of each.
    pub fn taught_rows(&self) -> (usize, usize) {
        let b = self.batch_size as usize;
        if self.teacher_share <= 0.0 || b < 2 {
            return (b, b);
        }
        let demos = ((self.teacher_share * b as f64).round() as usize).clamp(1, b - 1);
        (b - demos, demos)
    }
}

named_enum! {
    /// The Q-network's output head (`[dqn] head`).
    #[derive(Default)]
    pub enum QHead {
        /// One output per joint action, 16,384 (the paper's network).
        #[default]
        Joint = "joint",
        /// A state value, one advantage branch per FCU and a shared "any fan on" term.
        Factored = "factored",
    }
}

/// The model-predictive controllers (`mpc-oracle`, `mpc-forecast` and their masked forms):
/// receding-horizon planning on the calibrated simulator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MpcConfig {
    /// The controllers every evaluation runs beside the baselines (empty: none).
    pub controllers: Vec<MpcController>,
    /// Planning horizon, control steps.
    pub horizon_steps: u32,
    /// Steps per move block: the plan changes a fan level for a whole block at a time.
    pub block_steps: u32,
    /// Coordinate-descent sweeps per decision at most.
    pub sweeps: u32,
    /// How `mpc-forecast` predicts occupancy.
    pub occupancy_forecast: OccupancyForecast,
    /// `mpc-forecast`'s outdoor-temperature forecast error at 1 h lead, °C (standard
    /// deviation; it grows with the square root of the lead).
    pub outdoor_error_c: f64,
    /// `mpc-forecast`'s relative irradiance forecast error at 1 h lead.
    pub irradiance_error: f64,
    /// Which steps of a masked controller's plan stay inside the current state's mask.
    pub mask_scope: MaskScope,
}

named_enum! {
    /// Which steps of a masked MPC's plan are kept inside the mask of the state it plans
    /// from. Only the plan's first action is executed, so both keep every executed action
    /// inside its state's mask; they differ in what the planner assumes about later masks.
    #[derive(Default)]
    pub enum MaskScope {
        /// Every step of the horizon (later states' masks are taken to be today's): a plan
        /// cannot count on switching a fan on later that the current mask forbids.
        #[default]
        Horizon = "horizon",
        /// The first block only (the steps the next decisions will be taken from); later
        /// blocks may use any level, as the masks of the states they reach are not known.
        FirstBlock = "first-block",
    }
}

named_enum! {
    /// The model-predictive controllers `[mpc] controllers` names: what each knows of the
    /// day ahead, whether it keeps to the masks, and what state it plans from. `ALL` lists
    /// them in the order the tables do.
    #[derive(Hash)]
    pub enum MpcController {
        /// Plans with the day's recorded inputs: the ceiling (normalised score 1).
        MpcOracle = "mpc-oracle",
        /// The oracle inside each state's masks.
        MaskedMpcOracle = "masked-mpc-oracle",
        /// Plans with forecasts: what a controller could know at decision time.
        MpcForecast = "mpc-forecast",
        /// The forecast planner inside each state's masks.
        MaskedMpcForecast = "masked-mpc-forecast",
        /// The forecast planner without the building's hidden state: it plans from the
        /// observed air temperatures with each zone's mass taken at its air temperature
        /// (what a learner's observation shows), a diagnostic beside the others, which plan
        /// from the simulator's full state.
        MpcForecastObserved = "mpc-forecast-observed",
    }
}

/// What a planner knows of the day ahead.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlannerKnowledge {
    /// The day's recorded inputs.
    Oracle,
    /// Forecasts of them.
    Forecast,
}

impl MpcController {
    /// What it knows of the day ahead.
    pub fn knowledge(self) -> PlannerKnowledge {
        match self {
            MpcController::MpcOracle | MpcController::MaskedMpcOracle => PlannerKnowledge::Oracle,
            _ => PlannerKnowledge::Forecast,
        }
    }

    /// Does it keep to each state's masks?
    pub fn masked(self) -> bool {
        matches!(
            self,
            MpcController::MaskedMpcOracle | MpcController::MaskedMpcForecast
        )
    }

    /// Does it plan from the observed air temperatures (not the simulator's full state)?
    pub fn observed(self) -> bool {
        self == MpcController::MpcForecastObserved
    }
}

named_enum! {
    /// How a forecasting MPC predicts occupancy over its horizon.
    #[derive(Default)]
    pub enum OccupancyForecast {
        /// The occupancy now, held over the horizon.
        #[default]
        Persistence = "persistence",
        /// The training days' mean occupancy at each minute.
        Profile = "profile",
    }
}

/// Process layout of a training run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    pub workers: u32,
    pub envs_per_worker: u32,
    pub mode: PipelineMode,
    pub replay_ratio: f64,
    pub batch_steps: u32,
    pub queue_batches: u32,
    pub snapshot_interval_ms: u64,
    pub lockstep: bool,
    pub max_restarts: u32,
    pub stall_timeout_s: f64,
}

/// Workers on other hosts: `hvacrl tunnel`, `hvacrl train --remote-workers`, `hvacrl workers`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TunnelConfig {
    /// Zenoh endpoints the tunnel listens on.
    pub listen: Vec<String>,
    /// Zenoh endpoints of the peers it connects to.
    pub connect: Vec<String>,
    /// A Zenoh configuration file (JSON5) to start from; empty = none.
    pub zenoh_config: String,
    /// This host's TLS directory (`hvacrl tunnel certs`); empty = none.
    pub tls: String,
    /// Allow plaintext endpoints off the loopback.
    pub insecure: bool,
    /// Batches a remote worker keeps in flight beyond the learner's newest receipt.
    pub window_batches: u32,
}

/// How the pipeline's components run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PipelineMode {
    /// One process on machines with at most 2 cores, processes otherwise.
    Auto,
    /// Workers, mask service and learner as threads of one process (crossbeam channels).
    OneProcess,
    /// Worker and mask-service processes, iceoryx2 shared memory.
    Processes,
}
