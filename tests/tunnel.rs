//! Workers on another host through the tunnel (issue 9), over TLS with mutual
//! authentication (issue 44). Two test hosts on one machine: two
//! network namespaces joined by a veth pair, each with its own iceoryx2 domain (its own
//! root directory and shared-memory names), so the two sides can only meet through the
//! tunnel. Host A runs the learner and its mask service (`hvacrl train --workers 0
//! --remote-workers 1 --listen …`), host B a worker (`hvacrl workers --connect …`).
//!
//! Needs root (network namespaces) and `ip`; without them the test prints why and skips.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use serde_json::Value;

use crate::pipeline::{train_args, SLOW_CONFIG};
use crate::util::{unique, Background, Scratch};

/// The run must last while the test drops the link and kills the remote worker: the
/// paper's joint head acts slowly enough (the default factored head finishes in seconds).
fn config() -> String {
    format!("{SLOW_CONFIG}stall_timeout_s = 90.0\n")
}

const ADDR_A: &str = "10.213.0.1";
const ADDR_B: &str = "10.213.0.2";

fn ip(args: &[&str]) -> Result<(), String> {
    let o = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("cannot run `ip`: {e}"))?;
    if o.status.success() {
        Ok(())
    } else {
        Err(format!(
            "`ip {}` failed: {}",
            args.join(" "),
            String::from_utf8_lossy(&o.stderr).trim()
        ))
    }
}

/// Two namespaces `a` and `b` joined by a veth pair, and an iceoryx2 domain for each;
/// on drop, whatever still runs in them is killed, the namespaces deleted and the domains'
/// files removed.
struct Hosts {
    a: String,
    b: String,
    veth_b: String,
    domain_a: String,
    domain_b: String,
}

impl Hosts {
    fn new(tag: &str) -> Result<Hosts, String> {
        // SAFETY: geteuid only reads the process's credentials.
        if unsafe { libc::geteuid() } != 0 {
            return Err("network namespaces need root".into());
        }
        let h = Hosts {
            a: format!("hvacrl-{tag}-a"),
            b: format!("hvacrl-{tag}-b"),
            veth_b: format!("hv{tag}b"),
            domain_a: unique("hosta"),
            domain_b: unique("hostb"),
        };
        let veth_a = format!("hv{tag}a");
        ip(&["netns", "add", &h.a])?;
        ip(&["netns", "add", &h.b])?;
        ip(&[
            "link", "add", &veth_a, "netns", &h.a, "type", "veth", "peer", "name", &h.veth_b,
            "netns", &h.b,
        ])?;
        ip(&[
            "-n",
            &h.a,
            "addr",
            "add",
            &format!("{ADDR_A}/30"),
            "dev",
            &veth_a,
        ])?;
        ip(&[
            "-n",
            &h.b,
            "addr",
            "add",
            &format!("{ADDR_B}/30"),
            "dev",
            &h.veth_b,
        ])?;
        for (ns, dev) in [(&h.a, &veth_a), (&h.b, &h.veth_b)] {
            ip(&["-n", ns, "link", "set", "lo", "up"])?;
            ip(&["-n", ns, "link", "set", dev, "up"])?;
        }
        Ok(h)
    }

    fn link_b(&self, up: bool) {
        ip(&[
            "-n",
            &self.b,
            "link",
            "set",
            &self.veth_b,
            if up { "up" } else { "down" },
        ])
        .expect("set the veth link");
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for ns in [&self.a, &self.b] {
            // Whatever of ours still runs in the namespace, then the namespace (its veth
            // end goes with it, and the pair with that).
            if let Ok(o) = Command::new("ip").args(["netns", "pids", ns]).output() {
                for pid in String::from_utf8_lossy(&o.stdout).split_whitespace() {
                    if let Ok(pid) = pid.parse::<i32>() {
                        // SAFETY: signalling a process started inside this test's namespace.
                        unsafe {
                            libc::kill(pid, libc::SIGKILL);
                        }
                    }
                }
            }
            let _ = ip(&["netns", "del", ns]);
        }
        std::thread::sleep(Duration::from_millis(200));
        hvacrl_ipc::remove_domain(&self.domain_a);
        hvacrl_ipc::remove_domain(&self.domain_b);
    }
}

/// `hvacrl args…` inside namespace `ns`, in iceoryx2 domain `domain`, from `dir`.
fn start(ns: &str, domain: &str, dir: &Path, args: &[&str]) -> Background {
    let mut c = Command::new("ip");
    c.args(["netns", "exec", ns, env!("CARGO_BIN_EXE_hvacrl")])
        .args(args)
        .current_dir(dir)
        .env("RAYON_NUM_THREADS", "1")
        .env("HVACRL_IPC_DOMAIN", domain);
    Background::start(c, dir)
}

/// Lines of a run's `progress.jsonl`.
fn progress(dir: &Path) -> Vec<Value> {
    std::fs::read_to_string(dir.join("progress.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

fn consumed(dir: &Path) -> u64 {
    progress(dir)
        .iter()
        .filter_map(|v| v["transitions"].as_u64())
        .max()
        .unwrap_or(0)
}

fn events(dir: &Path) -> Vec<String> {
    progress(dir)
        .iter()
        .filter_map(|v| v["event"].as_str().map(str::to_string))
        .collect()
}

fn until(what: &str, timeout: Duration, learner: &Background, ok: impl FnMut() -> bool) {
    let took = learner.wait_for(what, timeout, Duration::from_millis(200), ok);
    eprintln!("{what}: after {took:.1?}");
}

#[test]
fn a_worker_on_another_host_trains_through_the_tunnel() {
    let tag = format!("{:05}", std::process::id() % 100_000);
    let hosts = match Hosts::new(&tag) {
        Ok(h) => h,
        Err(why) => {
            eprintln!(
                "SKIPPED a_worker_on_another_host_trains_through_the_tunnel: cannot make two test hosts ({why})"
            );
            return;
        }
    };
    let (dom_a, dom_b) = (hosts.domain_a.clone(), hosts.domain_b.clone());
    let (sa, sb) = (Scratch::new("tunnel-a"), Scratch::new("tunnel-b"));
    let (cfg_a, cfg_b) = (sa.write("c.toml", &config()), sb.write("c.toml", &config()));
    let run = unique("tun");
    // 3,000 steps: about 1,500 are left when the new remote worker takes over.
    let steps = "3000";
    // TLS with mutual authentication, as a user sets it up: one command makes the run's
    // files, each host names its own directory.
    let certs = sa.0.join("certs");
    let made = crate::util::hvacrl(
        &sa.0,
        &[
            "tunnel",
            "certs",
            "--out",
            certs.to_str().expect("utf-8"),
            "--hosts",
            &format!("{ADDR_A},{ADDR_B}"),
        ],
    );
    assert!(made.status.success(), "{}", crate::util::stderr(&made));
    let (tls_a, tls_b) = (
        certs.join(ADDR_A).display().to_string(),
        certs.join(ADDR_B).display().to_string(),
    );
    let listen = format!("{ADDR_A}:7447");
    let mut learner = start(
        &hosts.a,
        &dom_a,
        &sa.0,
        &train_args(
            &cfg_a,
            &run,
            steps,
            "0",
            &[
                "--remote-workers",
                "1",
                "--listen",
                &listen,
                "--tls",
                &tls_a,
            ],
        ),
    );
    let workers_args = [
        "--config",
        cfg_b.to_str().expect("utf-8"),
        "workers",
        "--run",
        &run,
        "--first",
        "0",
        "--count",
        "1",
        "--steps",
        steps,
        "--connect",
        &listen,
        "--tls",
        &tls_b,
    ];
    let mut remote = start(&hosts.b, &dom_b, &sb.0, &workers_args);
    let dir_a = sa.0.join("runs").join(&run).join("masked-dqn-s0");

    // Transitions from B reach A's replay.
    until(
        "first remote transitions",
        Duration::from_secs(120),
        &learner,
        || consumed(&dir_a) >= 600,
    );

    // The link drops for 3 s and comes back: both sides go on without a restart.
    hosts.link_b(false);
    std::thread::sleep(Duration::from_secs(3));
    hosts.link_b(true);
    let before = consumed(&dir_a);
    until(
        "transitions after the link came back",
        Duration::from_secs(60),
        &learner,
        || consumed(&dir_a) >= before + 600,
    );

    // The remote host disappears: the learner notices and reports it, and carries on
    // when a new one takes its place.
    remote.kill9();
    until(
        "the silent remote worker reported",
        Duration::from_secs(40),
        &learner,
        || {
            events(&dir_a)
                .iter()
                .any(|e| e.contains("remote worker 0 sent nothing"))
        },
    );
    let mut remote = start(&hosts.b, &dom_b, &sb.0, &workers_args);
    let (status, err_a) = learner.wait(Duration::from_secs(240));
    assert!(status.success(), "learner: {err_a}");
    let (status, err_b) = remote.wait(Duration::from_secs(30));
    assert!(status.success(), "remote workers: {err_b}");

    let ev = events(&dir_a);
    assert!(
        ev.iter().any(|e| e.contains("remote worker 0 is back")),
        "{ev:?}"
    );
    let summary: Value = serde_json::from_str(
        &std::fs::read_to_string(dir_a.join("pipeline.json")).expect("pipeline.json"),
    )
    .expect("pipeline.json is JSON");
    let l = &summary["learner"];
    assert!(l["consumed"].as_u64().unwrap_or(0) >= 3000, "{l}");
    assert_eq!(l["foreign_batches"], 0, "{l}");
    assert_eq!(l["bad_batches"], 0, "{l}");
    let w0 = &l["workers"][0];
    assert_eq!(w0["worker_id"], 0, "{l}");
    assert!(w0["transitions"].as_u64().unwrap_or(0) > 0, "{l}");
    // The remote worker acted with the learner's policy as it moved on.
    let report: Value = serde_json::from_str(
        &std::fs::read_to_string(
            sb.0.join("runs")
                .join(&run)
                .join("remote-masked-dqn-s0-w0")
                .join("worker-0.json"),
        )
        .expect("the remote worker's report"),
    )
    .expect("report is JSON");
    assert!(
        report["policy_updates"].as_u64().unwrap_or(0) >= 2,
        "{report}"
    );
    assert!(
        report["newest_policy"].as_u64().unwrap_or(0) > 1,
        "{report}"
    );
    assert_eq!(
        report["stopped_by"], "the learner finished the run",
        "{report}"
    );
    assert!(err_b.contains("the learner finished run"), "{err_b}");
}
