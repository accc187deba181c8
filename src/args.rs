//! Flags several commands share, and their conversion to the library crates' specs.

use std::path::PathBuf;

use clap::{Args, ValueEnum};
use hvacrl_config::{Config, MaskSourceName, PromptTemplateName};
use hvacrl_llm::factory::ModelChoice;
use hvacrl_run::launch::{LayoutRequest, TunnelRequest};
use hvacrl_tunnel::TunnelSpec;

/// A mask source's name on the command line (`--mask-source`, `mask-service --source`).
pub fn mask_source(s: &str) -> Result<MaskSourceName, String> {
    MaskSourceName::from_name(s).ok_or_else(|| {
        let names: Vec<&str> = MaskSourceName::ALL.iter().map(|n| n.name()).collect();
        format!(
            "{s:?} is no mask source: expected one of {}",
            names.join(", ")
        )
    })
}

/// What labels the states with their feasible sets (`labels build --from`,
/// `llm finetune --labels`).
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum LabelFrom {
    /// The levels the operators applied in the k nearest recorded states.
    Knn,
    /// The levels within `[planner_labels] margin` of the planner's plan.
    Planner,
}

/// A prompt template on the command line.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum TemplateArg {
    /// The embedded model's: BOS, a one-line header, the window, `=>`, the answer, EOS.
    Compact,
    /// The paper's instruction and 5-step window in Llama 3's chat format (LLaMA-Factory's
    /// `llama3` template).
    Paper,
}

impl From<TemplateArg> for PromptTemplateName {
    fn from(t: TemplateArg) -> PromptTemplateName {
        match t {
            TemplateArg::Compact => PromptTemplateName::Compact,
            TemplateArg::Paper => PromptTemplateName::Paper,
        }
    }
}

/// Which language model answers: the base, the adapter, the tokenizer, the template.
#[derive(Args, Debug, Clone, Default)]
pub struct LmArgs {
    /// Base model directory (Hugging Face layout; default: `[llm] base`, else the embedded
    /// model).
    #[arg(long)]
    pub base: Option<PathBuf>,
    /// LoRA adapter directory (PEFT layout; default: `[llm] mask_adapter` /
    /// `direct_adapter`, else the embedded adapter of the task when the base is the
    /// embedded one, none otherwise).
    #[arg(long)]
    pub adapter: Option<PathBuf>,
    /// A Hugging Face tokenizer.json (default: `[llm] tokenizer`, else the base
    /// directory's tokenizer.json, else the embedded byte vocabulary).
    #[arg(long)]
    pub tokenizer: Option<PathBuf>,
    /// Prompt template (default: `[llm] template`).
    #[arg(long, value_enum)]
    pub template: Option<TemplateArg>,
}

impl LmArgs {
    /// The model these flags name, for [`hvacrl_llm::factory`].
    pub fn choice(&self) -> ModelChoice {
        ModelChoice {
            base: self.base.clone(),
            adapter: self.adapter.clone(),
            tokenizer: self.tokenizer.clone(),
            template: self.template.map(Into::into),
        }
    }

    /// The model flags given on the command line, by name.
    pub fn given(&self) -> Vec<&'static str> {
        [
            ("--base", self.base.is_some()),
            ("--adapter", self.adapter.is_some()),
            ("--tokenizer", self.tokenizer.is_some()),
            ("--template", self.template.is_some()),
        ]
        .into_iter()
        .filter_map(|(n, on)| on.then_some(n))
        .collect()
    }
}

/// Where a tunnel meets its peers (over `[tunnel]` of the config).
#[derive(Args, Debug, Clone, Default)]
pub struct TunnelFlags {
    /// Zenoh endpoint to listen on for peers, e.g. 0.0.0.0:7447 (HOST:PORT means QUIC with
    /// --tls, TCP without);
    /// repeatable [default: `[tunnel] listen`].
    #[arg(long, value_name = "ADDR")]
    pub listen: Vec<String>,
    /// Zenoh endpoint of a peer to connect to, e.g. 10.0.0.1:7447; repeatable
    /// [default: `[tunnel] connect`].
    #[arg(long, value_name = "ADDR")]
    pub connect: Vec<String>,
    /// A Zenoh configuration file (JSON5) to start from [default: `[tunnel] zenoh_config`].
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// This host's TLS directory from `hvacrl tunnel certs` (ca.pem, cert.pem, key.pem):
    /// TLS 1.3 with mutual authentication; HOST:PORT endpoints become quic/HOST:PORT (name
    /// tls/HOST:PORT for TLS over TCP) [default: `[tunnel] tls`].
    #[arg(long, value_name = "DIR")]
    pub tls: Option<PathBuf>,
    /// Allow plaintext, unauthenticated endpoints off the loopback (warned about on every
    /// start) [default: `[tunnel] insecure`].
    #[arg(long)]
    pub insecure: bool,
}

impl TunnelFlags {
    /// The flags as a request.
    pub fn request(&self) -> TunnelRequest {
        TunnelRequest {
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            zenoh_config: self.zenoh_config.clone(),
            tls: self.tls.clone(),
            insecure: self.insecure,
        }
    }

    /// The flags, or the config's `[tunnel]` where no flag says where to meet.
    pub fn spec(&self, cfg: &Config) -> TunnelSpec {
        self.request().spec(cfg)
    }
}

/// Pipeline flags of `hvacrl train`.
#[derive(Args, Debug, Clone, Default)]
pub struct PipelineArgs {
    /// Train through the pipeline with N simulator workers (masked DQN and DQN)
    /// [default: `[pipeline] workers` when --one-process or --processes is given; 0 only
    /// with --remote-workers].
    #[arg(long, value_parser = clap::value_parser!(u32).range(0..=1024))]
    pub workers: Option<u32>,
    /// Environments per worker [default: `[pipeline] envs_per_worker`].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=4096))]
    pub envs_per_worker: Option<u32>,
    /// Workers and mask service as threads of this process (crossbeam channels).
    #[arg(long, conflicts_with = "processes")]
    pub one_process: bool,
    /// Workers and mask service as processes (iceoryx2 shared memory).
    #[arg(long)]
    pub processes: bool,
    /// Also take transitions from K workers on other hosts (`hvacrl workers --first N`),
    /// through a tunnel this run starts (--listen / --connect, or `[tunnel]`); implies
    /// --processes. Their indices follow the local workers'.
    #[arg(long, value_name = "K", value_parser = clap::value_parser!(u32).range(1..=1024))]
    pub remote_workers: Option<u32>,
    #[command(flatten)]
    pub tunnel: TunnelFlags,
}

impl PipelineArgs {
    /// The flags as a layout request.
    pub fn request(&self) -> LayoutRequest {
        LayoutRequest {
            workers: self.workers,
            envs_per_worker: self.envs_per_worker,
            one_process: self.one_process,
            processes: self.processes,
            remote_workers: self.remote_workers,
        }
    }
}
