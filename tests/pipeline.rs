//! The training pipeline (issue #8) with real processes over real iceoryx2 shared memory:
//! the same learning curve in one process and in processes, a killed worker restarted, a
//! killed learner resumed (and its leftovers cleaned), the mask service dying and coming
//! back, and two seeds side by side that never see each other's data.
//!
//! Every run has its own run name and scratch directory, so its own iceoryx2 services.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use hvacrl_learner::session::load_qnetwork;
use serde_json::Value;

use hvacrl_bench::process::alive;

use crate::util::{assert_ok, json_file, unique, Background, Scratch};

/// Small networks and an early start of learning: runs of a few thousand steps, untaught
/// (these tests are about the transport; the taught pipeline has `TAUGHT_CONFIG`). The
/// masks come from the mask service (a process with `--processes`), whose faults they test;
/// `TAUGHT_CONFIG` leaves them to the workers (the default for kNN masks).
const CONFIG: &str = r#"
[dqn]
hidden = [32, 32]
learning_starts = 100
teacher = "none"
[mask_service]
placement = "service"
[pipeline]
envs_per_worker = 2
stall_timeout_s = 60.0
"#;

/// `CONFIG`, taught (the default `mpc-forecast` with a short horizon, in the workers): it
/// acts the episodes that start in the first two episodes' worth of transitions and labels
/// every 4th state after them.
const TAUGHT_CONFIG: &str = r#"
[dqn]
hidden = [32, 32]
learning_starts = 100
teacher_episodes = 2
[mpc]
horizon_steps = 6
block_steps = 3
sweeps = 1
[pipeline]
envs_per_worker = 2
stall_timeout_s = 60.0
"#;

/// The fault tests kill a process while the run is going: they need a run of several
/// seconds. The paper's joint head (16,384 outputs) acts slowly enough; the default
/// factored head finishes these runs in about a second (the learner-speed tests above use
/// it). The joint head cannot be taught (the margin loss needs the factored head).
/// (The caller adds `[pipeline] stall_timeout_s`.)
pub(crate) const SLOW_CONFIG: &str = r#"
[dqn]
hidden = [32, 32]
learning_starts = 100
head = "joint"
decomposed = false
teacher = "none"
[mask_service]
placement = "service"
[pipeline]
envs_per_worker = 2
"#;

/// `hvacrl --config CFG train --algos masked-dqn --steps STEPS --workers W --no-eval
/// --run RUN` followed by `extra` (the mode flag and the rest).
pub(crate) fn train_args<'a>(
    cfg: &'a Path,
    run: &'a str,
    steps: &'a str,
    workers: &'a str,
    extra: &[&'a str],
) -> Vec<&'a str> {
    let mut args = vec![
        "--config",
        cfg.to_str().expect("utf-8 path"),
        "train",
        "--algos",
        "masked-dqn",
        "--steps",
        steps,
        "--workers",
        workers,
        "--no-eval",
        "--run",
        run,
    ];
    args.extend_from_slice(extra);
    args
}

fn command(dir: &Path, args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hvacrl"));
    c.args(args).current_dir(dir).env("RAYON_NUM_THREADS", "1");
    c
}

/// A background `hvacrl train` (its children die with it).
fn start(dir: &Path, args: &[&str]) -> Background {
    Background::start(command(dir, args), dir)
}

/// The newest line of a run's `progress.jsonl` that counts at least `transitions`, waiting
/// up to `timeout`.
fn progress_past(dir: &Path, run: &Background, transitions: u64, timeout: Duration) -> Value {
    let t = Instant::now();
    loop {
        let text = std::fs::read_to_string(dir.join("progress.jsonl")).unwrap_or_default();
        if let Some(v) = text
            .lines()
            .rev()
            .filter_map(|l| serde_json::from_str::<Value>(l).ok())
            .find(|v| v["transitions"].as_u64().is_some_and(|n| n >= transitions))
        {
            return v;
        }
        assert!(
            t.elapsed() < timeout,
            "no progress line as expected within {timeout:?}; stderr: {}",
            run.stderr()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn pid_of(line: &Value, name: &str) -> u32 {
    line["pids"]
        .as_array()
        .and_then(|a| a.iter().find(|p| p[0] == name))
        .and_then(|p| p[1].as_u64())
        .unwrap_or_else(|| panic!("no process {name:?} in {line}")) as u32
}

fn kill9(pid: u32) {
    // SAFETY: signalling a process this test started (a child of its own child).
    unsafe {
        libc::kill(pid as libc::pid_t, libc::SIGKILL);
    }
}

/// The learner's figures a run must show whatever happened to it.
fn assert_whole(summary: &Value, steps: u64) {
    let l = &summary["learner"];
    assert!(l["consumed"].as_u64().unwrap_or(0) >= steps, "{l}");
    assert_eq!(l["lost_batches"], 0, "{l}");
    assert_eq!(l["foreign_batches"], 0, "{l}");
    let ratio = l["replay_ratio"].as_f64().unwrap_or(0.0);
    assert!(
        (ratio - 0.5).abs() < 0.02,
        "replay ratio {ratio}, configured 0.5: {l}"
    );
}

#[test]
fn one_process_and_processes_learn_the_same_curve() {
    let s = Scratch::new("pipe-same");
    // A timeout would change a mask (the fallback), so no request may time out here.
    let cfg = s.write(
        "c.toml",
        &format!("{TAUGHT_CONFIG}lockstep = true\n[mask_service]\nrequest_timeout_ms = 60000\n"),
    );
    let (a, b) = (unique("one"), unique("procs"));
    let run = |name: &str, mode: &str| {
        let args = train_args(&cfg, name, "720", "1", &["--quiet", mode]);
        let o = command(&s.0, &args).output().expect("run");
        assert_ok(&o);
        let dir = s.path(&format!("runs/{name}/masked-dqn-s0"));
        let curve = json_file(&dir.join("train_curve.json"));
        let (net, meta) = load_qnetwork(&dir.join("checkpoint.safetensors")).expect("checkpoint");
        (
            curve,
            net,
            meta.updates,
            json_file(&dir.join("pipeline.json")),
        )
    };
    let (curve_a, net_a, upd_a, sum_a) = run(&a, "--one-process");
    let (curve_b, net_b, upd_b, sum_b) = run(&b, "--processes");
    assert_eq!(sum_a["layout"]["processes"], false);
    assert_eq!(sum_b["layout"]["processes"], true);
    for sum in [&sum_a, &sum_b] {
        assert_eq!(sum["workers"][0]["mask_fallbacks"], 0, "{sum}");
    }
    // Every progress line says where the time went, and the last one adds up: the worker
    // simulated, acted, planned (the teacher) and computed masks; the learner learned.
    for name in [&a, &b] {
        let log =
            std::fs::read_to_string(s.path(&format!("runs/{name}/masked-dqn-s0/progress.jsonl")))
                .expect("progress.jsonl");
        let lines: Vec<Value> = log
            .lines()
            .filter_map(|l| serde_json::from_str::<Value>(l).ok())
            .filter(|v| v.get("transitions").is_some())
            .collect();
        let last = lines.last().expect("a progress line");
        assert!(
            lines.iter().all(|l| l["stages"]["workers"].is_object()),
            "{log}"
        );
        let w = &last["stages"]["workers"];
        let share = |k: &str| w[k].as_f64().unwrap_or(-1.0);
        for k in ["simulate", "act", "teach", "mask"] {
            assert!(share(k) > 0.0, "{k}: {w}");
        }
        let sum: f64 = [
            "simulate", "act", "teach", "mask", "publish", "wait", "other",
        ]
        .iter()
        .map(|k| share(k))
        .sum();
        assert!((sum - 1.0).abs() < 0.02, "the shares add up to {sum}: {w}");
        assert!(
            last["stages"]["learner"]["learn"].as_f64().unwrap_or(0.0) > 0.0,
            "{last}"
        );
        let clocks = &last["workers"][0]["stages"];
        assert!(clocks["total_s"].as_f64().unwrap_or(0.0) > 0.0, "{clocks}");
    }
    // The kNN masks came from the workers themselves (the default placement): no mask
    // service ran, and every state's mask was asked for and answered.
    for (name, sum) in [(&a, &sum_a), (&b, &sum_b)] {
        let asked = sum["workers"][0]["mask_requests"].as_u64().unwrap_or(0);
        assert!(asked >= 720, "{asked} mask requests for 720 steps: {sum}");
        let stats = s.path(&format!("runs/{name}/masked-dqn-s0/mask-service.json"));
        assert!(!stats.exists(), "a mask service ran: {}", stats.display());
    }
    // 2 environments × 360 steps: 6 recorded days, beside the held-out probe's points
    // (every twentieth of the run).
    let days = curve_a
        .as_array()
        .map(|c| c.iter().filter(|p| p["greedy_eval"] == false).count());
    assert_eq!(days, Some(6), "{curve_a}");
    let probes = curve_a
        .as_array()
        .map(|c| c.iter().filter(|p| p["greedy_eval"] == true).count())
        .unwrap_or(0);
    assert!(probes >= 19, "{curve_a}");
    assert_eq!(curve_a, curve_b, "the learning curves differ");
    // Taught the same way in both. The teacher acts the episodes that start while the
    // learner has taken fewer than its budget of 2 × 120 transitions: the first episode of
    // each environment, and the second too (it starts in the batch that brings the count
    // to 240, when the lock-stepped policy has taken 224); 2 × 2 × 120 steps acted. Then
    // it labels every 4th state of the third (2 × 30).
    for sum in [&sum_a, &sum_b] {
        let l = &sum["learner"];
        assert_eq!(l["labels"], 480 + 60, "{l}");
        assert_eq!(l["bad_labels"], 0, "{l}");
        assert_eq!(sum["workers"][0]["teacher"]["acted"], 480, "{sum}");
    }
    assert_eq!(upd_a, upd_b);
    // The same updates on the same batches; faer's GEMM may order a sum differently with
    // the buffers' alignment, so the weights agree to rounding, not to the bit.
    let mut worst = 0f32;
    for (la, lb) in net_a.mlp.layers.iter().zip(&net_b.mlp.layers) {
        for (x, y) in la.w.iter().chain(&la.b).zip(lb.w.iter().chain(&lb.b)) {
            worst = worst.max((x - y).abs() / (1.0 + x.abs()));
        }
    }
    assert!(
        worst < 1e-4,
        "the trained networks differ by up to {worst:e} (relative)"
    );
    eprintln!("largest relative weight difference: {worst:e}");
    assert_whole(&sum_a, 720);
    assert_whole(&sum_b, 720);
}

#[test]
fn a_killed_worker_is_restarted_and_the_learner_carries_on() {
    let s = Scratch::new("pipe-worker");
    let cfg = s.write("c.toml", &format!("{SLOW_CONFIG}stall_timeout_s = 60.0\n"));
    let run = unique("w");
    // 2,000 steps: about 1,600 are left when worker 0 is killed, so its restart (about a
    // second) comes long before the end (the joint head's learner takes about 60
    // transitions a second on 2 shared cores).
    let mut r = start(&s.0, &train_args(&cfg, &run, "2000", "2", &["--processes"]));
    let dir = s.path(&format!("runs/{run}/masked-dqn-s0"));
    let line = progress_past(&dir, &r, 400, Duration::from_secs(120));
    let victim = pid_of(&line, "w0");
    kill9(victim);
    let (status, err) = r.wait(Duration::from_secs(300));
    assert!(status.success(), "{err}");
    assert!(
        err.contains(&format!("worker 0 (pid {victim}) exited")) && err.contains("restarting it"),
        "{err}"
    );
    let summary = json_file(&dir.join("pipeline.json"));
    assert!(summary["restarts"].as_u64().unwrap_or(0) >= 1, "{summary}");
    assert_whole(&summary, 2000);
    // The restarted worker (start 1) sent batches after its restart.
    let w0 = summary["learner"]["workers"]
        .as_array()
        .and_then(|w| w.iter().find(|w| w["worker_id"] == 0).cloned())
        .expect("worker 0 seen");
    assert_eq!(w0["generation"], 1, "{w0}");
    assert!(!alive(victim));
}

#[test]
fn a_killed_learner_resumes_from_its_replay_and_checkpoint() {
    let s = Scratch::new("pipe-learner");
    let cfg = s.write("c.toml", &format!("{SLOW_CONFIG}stall_timeout_s = 60.0\n"));
    let run = unique("l");
    let args = train_args(
        &cfg,
        &run,
        "2000",
        "1",
        &["--processes", "--checkpoint-every", "500"],
    );
    let dir = s.path(&format!("runs/{run}/masked-dqn-s0"));
    let mut r = start(&s.0, &args);
    let line = progress_past(&dir, &r, 800, Duration::from_secs(180));
    let children = [pid_of(&line, "w0"), pid_of(&line, "mask")];
    let learner = r.pid();
    r.kill9();
    // The children die with the learner.
    let t = Instant::now();
    while children.iter().any(|&p| alive(p)) {
        assert!(
            t.elapsed() < Duration::from_secs(20),
            "children outlived the learner"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    // Resume: the next start cleans the killed learner's dead iceoryx2 nodes.
    let mut args2 = args.clone();
    args2.push("--resume");
    let o = command(&s.0, &args2).output().expect("resume");
    assert_ok(&o);
    let summary = json_file(&dir.join("pipeline.json"));
    assert_whole(&summary, 2000);
    let curve = json_file(&dir.join("train_curve.json"));
    let steps: Vec<u64> = curve
        .as_array()
        .expect("curve")
        .iter()
        .filter_map(|c| c["env_step"].as_u64())
        .collect();
    // The curve holds the episodes before the kill (kept from the checkpoint) and after,
    // up to the last whole one: an episode is 120 steps in each of the worker's 2 envs,
    // 240 transitions, so the last one ends within 240 transitions of the 2,000. Where
    // its boundaries fall depends on the checkpoint the run resumed from.
    const EPISODE: u64 = 2 * 120;
    assert!(steps.first().is_some_and(|&s| s < 500), "{steps:?}");
    assert!(
        steps.last().is_some_and(|&s| s + EPISODE >= 2000),
        "{steps:?}"
    );
    // It started from the checkpoint, not from 0: its first progress line after the
    // resume is past the 500-step checkpoint.
    let text = std::fs::read_to_string(dir.join("progress.jsonl")).expect("progress");
    let lines: Vec<Value> = text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let resumed_first = lines
        .iter()
        .filter(|v| v.get("transitions").is_some())
        .map(|v| v["transitions"].as_u64().unwrap_or(0))
        .collect::<Vec<_>>();
    let drop_at = resumed_first
        .windows(2)
        .position(|w| w[1] < w[0])
        .map(|i| resumed_first[i + 1]);
    assert!(
        drop_at.is_some_and(|t| t >= 500),
        "the resumed run should start at a checkpoint ≥ 500 transitions: {resumed_first:?}"
    );
    // Nothing of the killed learner (pid {learner}) is left in iceoryx2's shared memory.
    let mut leftovers = Vec::new();
    use iceoryx2::node::NodeView as _;
    hvacrl_ipc::quiet_iceoryx2_logs();
    let _ = iceoryx2::prelude::Node::<iceoryx2::prelude::ipc::Service>::list(
        iceoryx2::prelude::Config::global_config(),
        |state| {
            let name = match &state {
                iceoryx2::prelude::NodeState::Alive(v) => {
                    v.details().as_ref().map(|d| d.name().to_string())
                }
                iceoryx2::prelude::NodeState::Dead(v) => {
                    v.details().as_ref().map(|d| d.name().to_string())
                }
                _ => None,
            };
            if let Some(n) = name.filter(|n| n.contains(&run)) {
                leftovers.push(n);
            }
            iceoryx2::prelude::CallbackProgression::Continue
        },
    );
    assert!(
        leftovers.is_empty(),
        "nodes of run {run} (learner pid {learner}) left behind: {leftovers:?}"
    );
}

#[test]
fn workers_fall_back_while_the_mask_service_is_down_and_recover() {
    let s = Scratch::new("pipe-mask");
    // The factored head: its learner keeps up, so the worker keeps asking for masks while
    // the service is down (with the joint head it mostly waits on the learner's queue).
    // 30,000 steps: on an idle machine this learner takes ~6,000 transitions/s, and the
    // kill must land while the run goes on (4,000 steps were over in 0.7 s, before the
    // first progress line of >= 400 transitions was read, and the test failed there).
    let cfg = s.write("c.toml", CONFIG);
    let run = unique("m");
    let mut r = start(
        &s.0,
        &train_args(&cfg, &run, "30000", "1", &["--processes"]),
    );
    let dir = s.path(&format!("runs/{run}/masked-dqn-s0"));
    let line = progress_past(&dir, &r, 400, Duration::from_secs(120));
    let mask = pid_of(&line, "mask");
    let killed_at = std::time::SystemTime::now();
    kill9(mask);
    let (status, err) = r.wait(Duration::from_secs(300));
    assert!(status.success(), "{err}");
    assert!(err.contains("the mask service exited"), "{err}");
    let summary = json_file(&dir.join("pipeline.json"));
    assert_whole(&summary, 30000);
    let w = &summary["workers"][0];
    assert!(w["mask_fallbacks"].as_u64().unwrap_or(0) >= 1, "{w}");
    // The restarted service answered the rest: its statistics, written at its stop, are
    // newer than the kill and count answers.
    let stats = dir.join("mask-service.json");
    let modified = std::fs::metadata(&stats)
        .and_then(|m| m.modified())
        .expect("stats time");
    assert!(modified > killed_at);
    let answered = json_file(&stats)["answered"].as_u64().unwrap_or(0);
    assert!(answered > 0, "the restarted service answered nothing");
}

#[test]
fn seeds_side_by_side_never_see_each_others_data() {
    let s = Scratch::new("pipe-seeds");
    let cfg = s.write("c.toml", CONFIG);
    let run = unique("s");
    let o = command(
        &s.0,
        &train_args(&cfg, &run, "1200", "1", &["--seeds", "0..2", "--processes"]),
    )
    .output()
    .expect("run");
    assert_ok(&o);
    let table = String::from_utf8_lossy(&o.stdout).into_owned();
    let logs = |seed: u32| {
        std::fs::read_to_string(s.path(&format!("runs/{run}/masked-dqn-s{seed}.log")))
            .unwrap_or_default()
    };
    assert!(
        table.contains("mean") && table.contains("sd over seeds"),
        "{table}"
    );
    for seed in 0..2 {
        let dir = s.path(&format!("runs/{run}/masked-dqn-s{seed}"));
        let summary = json_file(&dir.join("pipeline.json"));
        assert_whole(&summary, 1200);
        assert_eq!(summary["restarts"], 0, "{}", logs(seed));
        let l = &summary["learner"];
        // Every batch the learner took came from its own worker…
        let from_workers: u64 = l["workers"]
            .as_array()
            .expect("workers")
            .iter()
            .map(|w| w["transitions"].as_u64().unwrap_or(0))
            .sum();
        assert_eq!(from_workers, l["consumed"].as_u64().unwrap_or(0), "{l}");
        // …which saw only its own learner's policies…
        let w = &summary["workers"][0];
        assert_eq!(w["foreign_snapshots"], 0, "{w}");
        assert!(w["policy_updates"].as_u64().unwrap_or(0) >= 2, "{w}");
        // …and its own mask service answered exactly its requests.
        let answered = json_file(&dir.join("mask-service.json"))["answered"]
            .as_u64()
            .unwrap_or(0);
        let requests = w["mask_requests"].as_u64().unwrap_or(0);
        let asked = requests - w["mask_fallbacks"].as_u64().unwrap_or(0);
        assert!(
            (asked..=requests).contains(&answered),
            "seed {seed}: the service answered {answered}, its worker asked {requests} ({asked} answered): {w}"
        );
    }
}
