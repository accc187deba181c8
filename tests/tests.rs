//! Whole-process tests: the `hvacrl` binary as a user runs it.

mod util;

// `hvacrl config show | check`: strict validation with messages that name the problem.
mod config_cli;
// `hvacrl comfort`, `hvacrl sim`, `hvacrl data report`, `hvacrl calibrate` end to end.
mod sim_cli;
mod train_cli;
// `hvacrl labels build` and `hvacrl mask parse`.
mod labels_cli;
// `hvacrl llm pretrain | finetune | eval`: the mask language model end to end.
mod llm_cli;
// `hvacrl replay check` on good, foreign and damaged files.
mod replay_cli;
// The mask service: many clients, refusal, timeouts and fallbacks, restarts, dead clients.
mod mask_service;
// The training pipeline: same curve in both modes, restarts, resume, mask-service loss,
// seeds side by side.
mod pipeline;
// Run locks, Ctrl-C, a full disk.
mod runs;
// Workers on another host: two network namespaces joined by the tunnel.
mod tunnel;
// Who may join a tunnel: TLS with mutual authentication, plaintext only on the loopback.
mod tunnel_tls;
