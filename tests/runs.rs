//! Runs that cannot hurt each other or themselves (issue 22): a second run of the same name
//! is refused before it touches anything, Ctrl-C stops with a checkpoint that `--resume`
//! continues, and a disk too small for the run is refused with the sizes.

use std::os::unix::fs::MetadataExt;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use serde_json::Value;

use crate::pipeline::{train_args, SLOW_CONFIG};
use crate::util::{stderr, unique, Background, Scratch};

fn command(dir: &Path, args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hvacrl"));
    c.args(args).current_dir(dir).env("RAYON_NUM_THREADS", "1");
    c
}

fn signal(pid: u32, sig: libc::c_int) {
    // SAFETY: signalling a process this test started.
    unsafe {
        libc::kill(pid as libc::pid_t, sig);
    }
}

/// Wait until `ok` holds, failing with `what` and the run's stderr after `timeout`.
fn wait_for(run: &Background, what: &str, timeout: Duration, ok: impl Fn() -> bool) {
    run.wait_for(what, timeout, Duration::from_millis(50), ok);
}

fn checkpoint_steps(dir: &Path) -> u64 {
    let l = hvacrl_learner::checkpoint::Loaded::open(&dir.join("checkpoint.safetensors"))
        .expect("checkpoint");
    l.meta::<Value>().expect("meta")["env_steps"]
        .as_u64()
        .expect("env_steps")
}

/// Small networks, a two-thermostat tuned rule and a short MPC: a run of a few seconds.
/// The teacher acts two episodes' worth of transitions and labels every 40th step after
/// them.
const TINY: &str = "[dqn]\nhidden = [16, 16]\nlearning_starts = 120\ntrain_freq = 40\ngradient_steps = 4\nbuffer_size = 20000\nbatch_size = 16\nteacher_episodes = 2\nteacher_every = 40\n[tuned_rule]\nsetpoints_c = [24.0, 26.0]\ndead_bands_k = [1.0]\nlevel_steps_k = [1.0]\noff_when_empty = [true]\nseeds = 1\n";

#[test]
fn one_process_a_second_run_is_refused_and_ctrl_c_checkpoints_for_resume() {
    let s = Scratch::new("runs-one");
    s.write("tiny.toml", TINY);
    let run = unique("one");
    let args = [
        "--config",
        "tiny.toml",
        "train",
        "--algos",
        "masked-dqn",
        "--steps",
        "20000",
        "--checkpoint-every",
        "1000",
        "--no-eval",
        "--quiet",
        "--run",
        &run,
    ];
    let mut first = Background::start(command(&s.0, &args), &s.0);
    let dir = s.path(&format!("runs/{run}/masked-dqn-s0"));
    let lock = s.path(&format!("runs/{run}/masked-dqn-s0.lock"));
    let me = format!("pid {}", first.pid());
    wait_for(
        &first,
        "the first checkpoint",
        Duration::from_secs(120),
        || dir.join("checkpoint.safetensors").exists(),
    );
    assert!(
        std::fs::read_to_string(&lock)
            .unwrap_or_default()
            .starts_with(&me),
        "the lock file names its holder"
    );

    // The same command again: refused with the first run's pid, nothing touched.
    let replay_before = std::fs::metadata(dir.join("replay.bin")).expect("replay");
    let o = command(&s.0, &args).output().expect("second run");
    assert!(!o.status.success(), "the second run must be refused");
    let err = stderr(&o);
    assert!(err.contains(&me) && err.contains("is in use"), "{err}");
    assert!(err.contains("Nothing was touched"), "{err}");
    assert!(
        !err.contains("note:") && !err.contains("replaced"),
        "the refused run must stop before it says anything about the first one's files: {err}"
    );
    let replay_after = std::fs::metadata(dir.join("replay.bin")).expect("replay");
    assert_eq!(replay_before.ino(), replay_after.ino(), "replay replaced");
    // `--resume` of a live run is refused the same way.
    let mut resume: Vec<&str> = args.to_vec();
    resume.push("--resume");
    let o = command(&s.0, &resume).output().expect("resume while alive");
    assert!(
        !o.status.success() && stderr(&o).contains(&me),
        "{}",
        stderr(&o)
    );

    // Ctrl-C: the step's update finishes, the replay is committed, a checkpoint written.
    signal(first.pid(), libc::SIGINT);
    let (status, err) = first.wait(Duration::from_secs(60));
    assert_eq!(
        status.code(),
        Some(130),
        "exit status 130 after Ctrl-C: {err}"
    );
    let at = checkpoint_steps(&dir);
    assert!(
        err.contains(&format!("interrupted at step {at} of 20000")),
        "the message names the checkpoint's step {at}: {err}"
    );
    assert!(err.contains("--resume`"), "{err}");
    assert!((1000..20000).contains(&at), "{at}");
    let check = hvacrl_learner::replay::check(dir.join("replay.bin")).expect("replay verifies");
    assert!(check.is_clean(), "{check}");
    // The n-step windows' last transitions are flushed with the commit.
    assert!(check.kept >= at - 3 && check.kept <= at, "{check} at {at}");
    // The teacher's decisions too, labelled in the worker: it acts the episodes that start
    // inside its budget of two episodes' transitions (the worker's 4 environments start
    // theirs together: 4 × 120 steps), then labels every 40th step (3 an episode).
    let taught = |steps: u64| 480..=480 + 3 * steps.div_ceil(120) + 12;
    let demos = hvacrl_learner::replay::check(dir.join("demos.bin")).expect("demos verify");
    assert!(demos.is_clean(), "{demos}");
    assert!(taught(at).contains(&demos.kept), "{demos} at {at}");
    let before = demos.kept;

    // --resume says where it starts and finishes the budget.
    let o = command(&s.0, &resume).output().expect("resume");
    assert!(o.status.success(), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(
        err.contains(&format!(
            "resuming masked-dqn seed 0 from {}",
            Path::new("runs")
                .join(&run)
                .join("masked-dqn-s0")
                .join("checkpoint.safetensors")
                .display()
        )) && err.contains(&format!("step {at} of 20000")),
        "{err}"
    );
    assert!(err.contains("replay"), "{err}");
    assert_eq!(checkpoint_steps(&dir), 20000);
    // The resumed run kept the decisions and added the rest.
    let demos = hvacrl_learner::replay::check(dir.join("demos.bin")).expect("demos verify");
    assert!(
        demos.kept > before && taught(20000).contains(&demos.kept),
        "{demos}"
    );
}

#[test]
fn processes_a_second_run_is_refused_before_its_workers_start_and_sigint_stops_cleanly() {
    let s = Scratch::new("runs-proc");
    let cfg = s.write("c.toml", &format!("{SLOW_CONFIG}stall_timeout_s = 60.0\n"));
    let run = unique("p");
    let args = train_args(&cfg, &run, "20000", "1", &["--processes", "--quiet"]);
    let mut first = Background::start(command(&s.0, &args), &s.0);
    let dir = s.path(&format!("runs/{run}/masked-dqn-s0"));
    wait_for(
        &first,
        "transitions in the replay",
        Duration::from_secs(120),
        || {
            std::fs::read_to_string(dir.join("progress.jsonl"))
                .unwrap_or_default()
                .lines()
                .filter_map(|l| serde_json::from_str::<Value>(l).ok())
                .any(|v| v["transitions"].as_u64().unwrap_or(0) >= 400)
        },
    );
    let log_before = std::fs::read_to_string(dir.join("worker-0.log")).unwrap_or_default();

    let o = command(&s.0, &args).output().expect("second run");
    assert!(!o.status.success(), "the second run must be refused");
    let err = stderr(&o);
    assert!(
        err.contains(&format!("pid {}", first.pid())) && err.contains("is in use"),
        "{err}"
    );
    assert!(
        !err.contains("worker(s)"),
        "the refused run must not start a pipeline: {err}"
    );
    // Its worker log only grew (the second run started no worker writing into it).
    let log_now = std::fs::read_to_string(dir.join("worker-0.log")).unwrap_or_default();
    assert!(log_now.starts_with(&log_before));

    // SIGINT to the learner: it stops its workers, commits and checkpoints.
    signal(first.pid(), libc::SIGINT);
    let (status, err) = first.wait(Duration::from_secs(60));
    assert_eq!(status.code(), Some(130), "{err}");
    let at = checkpoint_steps(&dir);
    assert!(
        err.contains(&format!("interrupted at step {at} of 20000")),
        "{at}: {err}"
    );
    let check = hvacrl_learner::replay::check(dir.join("replay.bin")).expect("replay verifies");
    assert!(check.is_clean(), "{check}");
    let p: Value = serde_json::from_str(
        std::fs::read_to_string(dir.join("progress.jsonl"))
            .expect("progress")
            .lines()
            .rev()
            .find(|l| l.contains("transitions"))
            .expect("a progress line"),
    )
    .expect("json");
    assert_eq!(p["lost_batches"], 0, "{p}");
    assert_eq!(p["foreign_batches"], 0, "{p}");
}

#[test]
fn a_disk_too_small_for_the_run_is_refused_with_the_sizes_not_a_bus_error() {
    // SAFETY: geteuid only reads the process's credentials.
    if unsafe { libc::geteuid() } != 0 {
        eprintln!("skipped: mounting a small tmpfs needs root");
        return;
    }
    let s = Scratch::new("runs-disk");
    let mnt = s.path("small");
    std::fs::create_dir_all(&mnt).expect("mount point");
    let mounted = Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=8m", "tmpfs"])
        .arg(&mnt)
        .status()
        .is_ok_and(|st| st.success());
    if !mounted {
        eprintln!("skipped: `mount -t tmpfs` is not allowed here");
        return;
    }
    struct Unmount<'a>(&'a Path);
    impl Drop for Unmount<'_> {
        fn drop(&mut self) {
            let _ = Command::new("umount").arg(self.0).status();
        }
    }
    let _guard = Unmount(&mnt);
    s.write(
        "c.toml",
        &format!("[data]\noutput_dir = {:?}\n", mnt.to_str().expect("utf-8")),
    );
    let o = command(
        &s.0,
        &["--config", "c.toml", "train", "--steps", "12000", "--quiet"],
    )
    .output()
    .expect("train");
    let err = stderr(&o);
    assert_eq!(
        o.status.code(),
        Some(1),
        "a named error, not a signal: {err}"
    );
    assert!(err.contains("not enough disk space"), "{err}");
    assert!(err.contains("replay masked-dqn seed 0"), "{err}");
    assert!(err.contains("MiB free"), "{err}");

    // Past the check (a file made directly): the replay's blocks are allocated at
    // creation, so the full disk is an error there, and the partial file is removed.
    let path = mnt.join("direct.bin");
    match hvacrl_learner::replay::ReplayFile::create(&path, 100_000) {
        Err(hvacrl_learner::replay::ReplayError::NoSpace { bytes, .. }) => {
            assert!(bytes > 8 << 20)
        }
        Err(e) => panic!("expected NoSpace, got {e}"),
        Ok(_) => panic!("a 100,000-transition replay cannot fit in 8 MiB"),
    }
    assert!(!path.exists(), "the partial file is removed");
}

#[test]
fn a_second_mask_service_of_the_same_run_is_refused() {
    let s = Scratch::new("runs-mask");
    let run = unique("m");
    let args = ["mask-service", "--run", &run, "--source", "full"];
    let mut first = Background::start(command(&s.0, &args), &s.0);
    let pid = format!("pid {}", first.pid());
    let lock_dir = std::env::temp_dir().join("hvacrl-locks");
    wait_for(
        &first,
        "the service's lock",
        Duration::from_secs(60),
        || {
            std::fs::read_dir(&lock_dir)
                .into_iter()
                .flatten()
                .flatten()
                .any(|e| {
                    e.file_name().to_string_lossy().contains(&run)
                        && std::fs::read_to_string(e.path())
                            .unwrap_or_default()
                            .starts_with(&pid)
                })
        },
    );
    let o = command(&s.0, &args).output().expect("second service");
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(err.contains(&pid) && err.contains("mask-service"), "{err}");
    signal(first.pid(), libc::SIGTERM);
    let _ = first.wait(Duration::from_secs(30));
    // Lock files stay (removing one could race a taker); this test's is its own to remove.
    for e in std::fs::read_dir(&lock_dir).into_iter().flatten().flatten() {
        if e.file_name().to_string_lossy().contains(&run) {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

#[test]
fn a_one_minute_chaos_soak_survives_its_kills_and_leaves_nothing_behind() {
    let _apart = crate::util::apart();
    let s = Scratch::new("runs-soak");
    s.write(
        "c.toml",
        // Untaught: the soak is about kills and restarts, and a planner in each worker
        // (milliseconds a decision) would leave a minute too few transitions to kill in.
        "[dqn]\nhidden = [32, 32]\nlearning_starts = 100\nteacher = \"none\"\n[pipeline]\nstall_timeout_s = 60.0\n",
    );
    let o = command(
        &s.0,
        &[
            "--config",
            "c.toml",
            "bench",
            "soak",
            "--minutes",
            "1",
            "--kill-every-s",
            "4",
            "--json",
        ],
    )
    .output()
    .expect("soak");
    assert!(o.status.success(), "{}", stderr(&o));
    let v: Value = serde_json::from_slice(&o.stdout).expect("the soak's JSON summary");
    assert_eq!(v["kills_learner"], 1, "{v}");
    let kills =
        v["kills_worker"].as_u64().unwrap_or(0) + v["kills_mask_service"].as_u64().unwrap_or(0);
    assert!(kills >= 3, "{kills} kills in a minute at one per 4 s: {v}");
    assert_eq!(v["replay_clean"], true, "{v}");
    assert!(v["replay_kept"].as_u64().unwrap_or(0) > 0, "{v}");
    assert!(
        v["lost_batches"].as_u64().unwrap_or(u64::MAX) <= v["kills_worker"].as_u64().unwrap_or(0),
        "{v}"
    );
    assert_eq!(v["foreign_batches"], 0, "{v}");
    assert_eq!(v["left_shm"], serde_json::json!([]), "{v}");
    assert_eq!(v["left_iceoryx2"], serde_json::json!([]), "{v}");
    assert_eq!(v["failures"], serde_json::json!([]), "{v}");
}

/// A process killed while it opens a service leaves a service tag not yet finished; a
/// later cleanup removes the node's details and port tags, skips the unfinished tag and
/// fails on the directory it keeps non-empty, and every cleanup after that fails too: the
/// node full test runs left behind. Made here by hand in the default domain (where they were
/// found; iceoryx2 looks for a details-less node there whatever the domain): a mask service
/// killed with SIGKILL, its node's details and port tag and its service's static config
/// removed, its service tag made writable again.
#[test]
fn a_half_removed_dead_node_is_cleaned() {
    use hvacrl_ipc::{cleanup_dead_nodes, iceoryx2_config};
    let s = Scratch::new("runs-node");
    let run = unique("halfnode");
    let mut c = command(&s.0, &["mask-service", "--run", &run, "--source", "full"]);
    c.env_remove(hvacrl_ipc::DOMAIN_ENV);
    let mut service = Background::start(c, &s.0);
    let root = std::path::PathBuf::from(
        iceoryx2_config()
            .expect("config")
            .global
            .root_path()
            .to_string(),
    );
    // This service's node: the directory whose details name the run.
    let ours = || -> Option<std::path::PathBuf> {
        std::fs::read_dir(root.join("nodes"))
            .ok()?
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.is_dir())
            .find(|d| {
                std::fs::read_dir(d)
                    .into_iter()
                    .flatten()
                    .flatten()
                    .any(|f| {
                        f.file_name().to_string_lossy().ends_with(".details")
                            && String::from_utf8_lossy(&std::fs::read(f.path()).unwrap_or_default())
                                .contains(&run)
                    })
            })
    };
    let has = |d: &Path, suffix: &str| {
        std::fs::read_dir(d)
            .into_iter()
            .flatten()
            .flatten()
            .any(|f| f.file_name().to_string_lossy().ends_with(suffix))
    };
    wait_for(
        &service,
        "the service's node and tag",
        Duration::from_secs(60),
        || ours().is_some_and(|d| has(&d, ".service_tag")),
    );
    let node = ours().expect("the node");
    service.kill9();
    // The state found after full test runs: the monitor files and one unfinished service
    // tag, of a service gone since; no details (a cleanup removed them, then failed on the
    // tag it does not list) and no port tags.
    for f in std::fs::read_dir(&node).expect("node dir").flatten() {
        let name = f.file_name().to_string_lossy().into_owned();
        if let Some(service) = name.strip_suffix(".service_tag") {
            let cfg = root.join("services").join(format!("{service}.service"));
            std::fs::remove_file(&cfg).expect("the service's static config");
            // Writable: a tag still being written when its process died (iceoryx2 makes a
            // finished one read-only and lists only those; the leftovers were rw-------).
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(f.path(), std::fs::Permissions::from_mode(0o600))
                .expect("chmod");
        } else {
            std::fs::remove_file(f.path()).expect("details or port tag");
        }
    }
    assert!(has(&node, ".service_tag") && !has(&node, ".details"));
    let cleaned = cleanup_dead_nodes();
    assert!(
        !node.exists(),
        "{} is still there ({cleaned} dead nodes cleaned)",
        node.display()
    );
}
