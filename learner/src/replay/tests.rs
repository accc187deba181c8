//! Tests of the replay file: layout round trips, refusals, repair, sampling, and a writer
//! killed with SIGKILL.

use std::fs::OpenOptions;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::AtomicU64;
use std::time::{Duration, Instant};

use hvacrl_schema::layout::OBS_DIM;
use hvacrl_schema::{checksum64, schema_fingerprint, Rng, Transition};

use super::layout::{
    fnv1a, seal_static, Commit, Geometry, COMMIT_BYTES, COMMIT_OFFSETS, FNV_OFFSET,
};
use super::*;

/// `assert!(matches!(…))` that shows `{value}` when it fails.
macro_rules! assert_matches {
    ($value:ident, $pattern:pat $(if $guard:expr)?) => {
        assert!(matches!($value, $pattern $(if $guard)?), "{}", $value)
    };
}

static COUNTER: AtomicU64 = AtomicU64::new(0);

/// A unique temporary file name, removed on drop.
struct TempPath(PathBuf);

impl TempPath {
    fn new(tag: &str) -> Self {
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let p =
            std::env::temp_dir().join(format!("hvacrl-replay-{}-{n}-{tag}.rb", std::process::id()));
        let _ = std::fs::remove_file(&p);
        TempPath(p)
    }
}

impl Drop for TempPath {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

impl AsRef<Path> for TempPath {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl std::ops::Deref for TempPath {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

fn mix(seq: u64, k: u64) -> u32 {
    let mut z = seq
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(k.wrapping_mul(0xBF58_476D_1CE4_E5B9));
    z = (z ^ (z >> 31)).wrapping_mul(0x94D0_49BB_1331_11EB);
    (z ^ (z >> 29)) as u32
}

/// The recognisable transition number `seq`: every field derived from `seq`.
fn pattern(seq: u64) -> Transition {
    let mut t = Transition::zeroed();
    for k in 0..OBS_DIM {
        // Exponent < 0x7f: finite floats, all different.
        t.obs[k] = f32::from_bits(mix(seq, k as u64) & 0x3fff_ffff);
        t.next_obs[k] = f32::from_bits(mix(seq, 1000 + k as u64) & 0x3fff_ffff);
    }
    t.reward = -(f32::from_bits(mix(seq, 2000) & 0x3fff_ffff));
    t.mask = mix(seq, 2001) & 0x0fff_ffff;
    t.next_mask = mix(seq, 2002) & 0x0fff_ffff;
    t.env_id = seq as u32 ^ 0xA5A5_A5A5;
    t.step = (seq % 120) as u32;
    t.action = (seq % 16_384) as u16;
    t.done = (seq % 2) as u8;
    t.truncated = ((seq / 2) % 2) as u8;
    t.horizon = 1 + (seq % 5) as u32;
    t.zone_rewards =
        std::array::from_fn(|z| -(f32::from_bits(mix(seq, 3000 + z as u64) & 0x3fff_ffff)));
    t.episode_id = seq;
    t.policy_version = !seq;
    t
}

fn patterns(r: std::ops::Range<u64>) -> Vec<Transition> {
    r.map(pattern).collect()
}

fn bytes_of(t: &Transition) -> Vec<u8> {
    pod::as_bytes(std::slice::from_ref(t)).to_vec()
}

/// Every held transition is exactly the pattern of its sequence number.
fn assert_all_match(r: &ReplayFile) {
    let start = r.seq_range().start;
    for (i, t) in r.iter().enumerate() {
        let seq = start + i as u64;
        assert_eq!(bytes_of(&t), bytes_of(&pattern(seq)), "transition {seq}");
    }
}

/// Reopen `p`: a clean report, `held` held, every transition its pattern.
fn reopen_clean(p: &Path, held: std::ops::Range<u64>) -> ReplayFile {
    let (r, report) = ReplayFile::open(p).unwrap();
    assert!(report.is_clean(), "{report:?}");
    assert_eq!(r.seq_range(), held);
    assert_all_match(&r);
    r
}

/// Open `p` after damage: the report's (blocks repaired, kept, discarded) are `repair`,
/// `held` is held, every transition its pattern.
fn open_repaired(p: &Path, repair: (u64, u64, u64), held: std::ops::Range<u64>) -> ReplayFile {
    let (r, report) = ReplayFile::open(p).unwrap();
    assert_eq!(
        (report.blocks_repaired, report.kept, report.discarded),
        repair
    );
    assert_eq!(r.seq_range(), held);
    assert_all_match(&r);
    r
}

/// Open `p` with the header `original` but for `bytes` at `at` (its checksum recomputed
/// where `seal`): the refusal.
fn refused_with(p: &Path, original: &[u8], at: usize, bytes: &[u8], seal: bool) -> ReplayError {
    let mut h = original.to_vec();
    h[at..at + bytes.len()].copy_from_slice(bytes);
    if seal {
        seal_static(&mut h);
    }
    write_at(p, 0, &h);
    ReplayFile::open(p).unwrap_err()
}

fn read_at(path: &Path, off: u64, len: usize) -> Vec<u8> {
    let f = std::fs::File::open(path).unwrap();
    let mut b = vec![0u8; len];
    f.read_exact_at(&mut b, off).unwrap();
    b
}

fn write_at(path: &Path, off: u64, bytes: &[u8]) {
    let f = OpenOptions::new().write(true).open(path).unwrap();
    f.write_all_at(bytes, off).unwrap();
}

fn flip(path: &Path, off: u64) {
    let b = read_at(path, off, 1)[0];
    write_at(path, off, &[b ^ 0x40]);
}

/// The record slot holding the newest valid commit record.
fn newest_record(path: &Path, geo: &Geometry) -> (usize, Commit) {
    (0..2)
        .filter_map(|i| {
            let b = read_at(path, COMMIT_OFFSETS[i] as u64, COMMIT_BYTES);
            Commit::decode(&b, geo).map(|c| (i, c))
        })
        .max_by_key(|(_, c)| c.seq)
        .unwrap()
}

/// Push `r` in batches of irregular sizes (single pushes and slices).
fn push_mixed(replay: &mut ReplayFile, r: std::ops::Range<u64>) {
    let mut seq = r.start;
    let mut k = 0u64;
    while seq < r.end {
        let n = [1, 7, 1, 23, 40, 3][(k % 6) as usize].min(r.end - seq);
        if n == 1 {
            replay.push(&pattern(seq)).unwrap();
        } else {
            replay.push_slice(&patterns(seq..seq + n)).unwrap();
        }
        seq += n;
        k += 1;
    }
}

#[test]
fn fnv_continues_the_schema_checksum() {
    assert_eq!(fnv1a(FNV_OFFSET, b""), checksum64(b""));
    assert_eq!(fnv1a(FNV_OFFSET, b"hvacrl"), checksum64(b"hvacrl"));
    assert_eq!(
        fnv1a(fnv1a(FNV_OFFSET, b"hva"), b"crl"),
        checksum64(b"hvacrl")
    );
    assert_eq!(layout::SLOT_BYTES, 1216);
}

#[test]
fn create_push_reopen_round_trip_is_bytewise() {
    let p = TempPath::new("roundtrip");
    let mut r = ReplayFile::create_with_block_len(&p, 200, 32).unwrap();
    assert!(r.is_empty());
    push_mixed(&mut r, 0..150);
    assert_eq!((r.len(), r.total_written(), r.capacity()), (150, 150, 200));
    assert_all_match(&r);
    drop(r);

    let (mut r, report) = ReplayFile::open(&p).unwrap();
    assert!(report.is_clean(), "{report:?}");
    assert_eq!((report.kept, report.discarded), (150, 0));
    assert!(!report.rewrote_commit);
    assert_eq!(r.total_written(), 150);
    assert_all_match(&r);
    // Writing continues where it stopped.
    push_mixed(&mut r, 150..170);
    drop(r);
    let (r, report) = ReplayFile::open(&p).unwrap();
    assert_eq!(report.kept, 170);
    assert_all_match(&r);
    assert_eq!(bytes_of(&r.get(169)), bytes_of(&pattern(169)));
}

#[test]
fn create_refuses_an_existing_file_and_create_or_open_resumes_it() {
    let p = TempPath::new("exists");
    let mut r = ReplayFile::create(&p, 50).unwrap();
    assert_eq!(
        r.block_len(),
        50,
        "default block length is capped by the capacity"
    );
    r.push_slice(&patterns(0..5)).unwrap();
    drop(r);
    let err = ReplayFile::create(&p, 50).unwrap_err();
    assert_matches!(err, ReplayError::Exists { .. });
    assert!(err.to_string().contains(&p.display().to_string()), "{err}");

    let (r, report) = ReplayFile::create_or_open(&p, 50).unwrap();
    assert_eq!(report.map(|r| r.kept), Some(5));
    drop(r);
    let err = ReplayFile::create_or_open(&p, 60).unwrap_err();
    assert_matches!(
        err,
        ReplayError::CapacityMismatch {
            requested: 60,
            found: 50,
            ..
        }
    );

    let q = TempPath::new("fresh");
    let (r, report) = ReplayFile::create_or_open(&q, 1000).unwrap();
    assert!(report.is_none());
    assert_eq!(r.block_len(), 256);
}

#[test]
fn invalid_capacity_or_block_length_is_refused_before_touching_the_disk() {
    let p = TempPath::new("invalid");
    let err = ReplayFile::create(&p, 0).unwrap_err();
    assert_matches!(err, ReplayError::InvalidCapacity { capacity: 0, .. });
    for bad in [0, 11] {
        let err = ReplayFile::create_with_block_len(&p, 10, bad).unwrap_err();
        assert_matches!(err, ReplayError::InvalidBlockLen { .. });
    }
    let err = ReplayFile::create(&p, u64::MAX).unwrap_err();
    assert_matches!(err, ReplayError::InvalidCapacity { .. });
    assert!(!p.exists());
}

#[test]
fn ring_wrap_around_keeps_the_newest_capacity() {
    let p = TempPath::new("wrap");
    let mut r = ReplayFile::create_with_block_len(&p, 100, 16).unwrap();
    push_mixed(&mut r, 0..1000);
    assert_eq!(r.len(), 100);
    assert_eq!(r.seq_range(), 900..1000);
    assert_eq!(r.get(0).episode_id, 900);
    assert!(r.get_seq(899).is_none());
    assert_eq!(r.get_seq(950).map(|t| t.episode_id), Some(950));
    assert_all_match(&r);
    // One slice longer than the capacity: the newest 100 of it are kept.
    r.push_slice(&patterns(1000..1350)).unwrap();
    assert_eq!(r.seq_range(), 1250..1350);
    assert_all_match(&r);
    drop(r);
    reopen_clean(&p, 1250..1350);
}

#[test]
fn truncated_or_oversized_file_is_refused() {
    let p = TempPath::new("trunc");
    let mut r = ReplayFile::create_with_block_len(&p, 50, 10).unwrap();
    r.push_slice(&patterns(0..30)).unwrap();
    drop(r);
    let full = std::fs::metadata(&*p).unwrap().len();
    let file = OpenOptions::new().write(true).open(&*p).unwrap();

    file.set_len(full - 1).unwrap();
    let err = ReplayFile::open(&p).unwrap_err();
    match &err {
        ReplayError::Truncated {
            expected_bytes,
            found_bytes,
            ..
        } => assert_eq!((*expected_bytes, *found_bytes), (full, full - 1)),
        e => panic!("expected Truncated, got {e}"),
    }
    let text = err.to_string();
    assert!(
        text.contains(&p.display().to_string()) && text.contains(&full.to_string()),
        "{text}"
    );
    assert!(matches!(check(&p), Err(ReplayError::Truncated { .. })));

    file.set_len(100).unwrap();
    let err = ReplayFile::open(&p).unwrap_err();
    assert_matches!(
        err,
        ReplayError::Truncated {
            expected_bytes: 4096,
            found_bytes: 100,
            ..
        }
    );

    file.set_len(full + 8).unwrap();
    let err = ReplayFile::open(&p).unwrap_err();
    assert_matches!(err, ReplayError::Oversized { .. });
}

#[test]
fn foreign_file_is_refused() {
    let p = TempPath::new("foreign");
    let mut junk = b"GARBAGE!".to_vec();
    junk.resize(10_000, 0);
    std::fs::write(&*p, &junk).unwrap();
    let err = ReplayFile::open(&p).unwrap_err();
    assert!(
        matches!(&err, ReplayError::NotAReplayFile { found_magic, .. } if found_magic == b"GARBAGE!"),
        "{err}"
    );
    let text = err.to_string();
    assert!(
        text.contains("\"GARBAGE!\"") && text.contains("HVACRLRB"),
        "{text}"
    );

    std::fs::write(&*p, b"").unwrap();
    let err = check(&p).unwrap_err();
    assert!(err.to_string().contains("empty file"), "{err}");

    std::fs::write(&*p, [0x7f, b'E', b'L', b'F', 2, 1, 1, 0]).unwrap();
    let err = ReplayFile::open(&p).unwrap_err();
    assert!(err.to_string().contains("\\x7fELF\\x02"), "{err}");
}

#[test]
fn other_schema_version_or_transition_size_is_refused() {
    let p = TempPath::new("schema");
    drop(ReplayFile::create_with_block_len(&p, 20, 5).unwrap());
    let original = read_at(&p, 0, 64);

    // Another fingerprint, header checksum recomputed: a file from another build.
    let err = refused_with(&p, &original, 16, &0xDEAD_BEEFu64.to_le_bytes(), true);
    assert_matches!(
        err,
        ReplayError::ForeignSchema {
            theirs: 0xDEAD_BEEF,
            ..
        }
    );
    let text = err.to_string();
    assert!(text.contains("0x00000000deadbeef"), "{text}");
    assert!(
        text.contains(&format!("{:#018x}", schema_fingerprint())),
        "{text}"
    );

    let err = refused_with(&p, &original, 12, &1224u32.to_le_bytes(), true);
    assert_matches!(
        err,
        ReplayError::TransitionSizeMismatch {
            ours: 1216,
            theirs: 1224,
            ..
        }
    );

    let err = refused_with(&p, &original, 8, &2u32.to_le_bytes(), false);
    assert_matches!(
        err,
        ReplayError::UnsupportedVersion {
            found: 2,
            supported: 1,
            ..
        }
    );

    write_at(&p, 0, &original);
    assert!(ReplayFile::open(&p).is_ok());
}

#[test]
fn flipped_byte_in_the_fixed_header_is_refused() {
    let p = TempPath::new("hdr");
    drop(ReplayFile::create_with_block_len(&p, 20, 5).unwrap());
    flip(&p, 26); // inside the capacity field
    let err = ReplayFile::open(&p).unwrap_err();
    assert_matches!(err, ReplayError::CorruptHeader { .. });
    assert!(err.to_string().contains("checksum"), "{err}");
}

#[test]
fn flipped_byte_in_the_newest_commit_record_falls_back_to_the_other() {
    let p = TempPath::new("commit");
    let mut r = ReplayFile::create_with_block_len(&p, 100, 16).unwrap();
    for seq in 0..40 {
        r.push(&pattern(seq)).unwrap(); // one commit each
    }
    drop(r);
    let geo = Geometry::new(100, 16).unwrap();
    let (slot, newest) = newest_record(&p, &geo);
    assert_eq!(newest.written, 40);
    flip(&p, COMMIT_OFFSETS[slot] as u64 + 9); // inside `written`

    let c = check(&p).unwrap();
    assert_eq!(
        (c.commit_records_valid, c.kept, c.blocks_failed),
        (1, 39, 0)
    );
    assert!(!c.is_clean());
    let (r, report) = ReplayFile::open(&p).unwrap();
    assert_eq!(report.commit_records_valid, 1);
    assert_eq!(
        (report.kept, report.discarded, report.blocks_repaired),
        (39, 0, 0)
    );
    assert!(report.rewrote_commit);
    assert_eq!(r.seq_range(), 0..39);
    assert_all_match(&r);
    drop(r);
    // The bad record was replaced: both valid again.
    let (_, report) = ReplayFile::open(&p).unwrap();
    assert!(report.is_clean(), "{report:?}");
    assert_eq!(report.kept, 39);

    // Both records damaged: refused.
    for off in COMMIT_OFFSETS {
        flip(&p, off as u64 + 3);
    }
    let err = ReplayFile::open(&p).unwrap_err();
    assert!(
        matches!(&err, ReplayError::CorruptHeader { what, .. } if what.contains("both commit records")),
        "{err}"
    );
}

#[test]
fn flipped_byte_in_a_committed_block_rolls_that_block_and_older_ones_back() {
    let p = TempPath::new("slot");
    let mut r = ReplayFile::create_with_block_len(&p, 100, 16).unwrap();
    push_mixed(&mut r, 0..90); // blocks 0..80 complete, head block holds 80..90
    drop(r);
    let geo = Geometry::new(100, 16).unwrap();
    flip(&p, geo.slot_offset(40) as u64 + 123); // block 32..48

    // `check` reports and changes nothing.
    for _ in 0..2 {
        let c = check(&p).unwrap();
        assert_eq!((c.blocks_failed, c.kept, c.discarded), (1, 42, 48), "{c}");
        assert!(c.to_string().contains("DAMAGED"), "{c}");
    }
    let mut r = open_repaired(&p, (1, 42, 48), 48..90);
    push_mixed(&mut r, 90..120);
    drop(r);
    reopen_clean(&p, 48..120);
}

#[test]
fn flipped_byte_at_the_newest_end_rolls_the_write_count_back() {
    let geo = Geometry::new(100, 16).unwrap();
    // In the head block's committed prefix (80..90): back to 80.
    // In the newest completed block (80..96, head empty): back to 80 as well.
    for (pushed, bad_seq) in [(90u64, 85u64), (96, 90)] {
        let p = TempPath::new("head");
        let mut r = ReplayFile::create_with_block_len(&p, 100, 16).unwrap();
        push_mixed(&mut r, 0..pushed);
        drop(r);
        flip(&p, geo.slot_offset(bad_seq) as u64 + 7);
        let mut r = open_repaired(&p, (1, 80, pushed - 80), 0..80);
        // The dropped numbers are written again.
        push_mixed(&mut r, 80..110);
        drop(r);
        reopen_clean(&p, 10..110);
    }
}

#[test]
fn damage_outside_the_committed_blocks_is_harmless() {
    let p = TempPath::new("outside");
    let mut r = ReplayFile::create_with_block_len(&p, 100, 16).unwrap();
    push_mixed(&mut r, 0..1000); // holds 900..1000; block 880..896 is overwritable
    drop(r);
    let geo = Geometry::new(100, 16).unwrap();
    flip(&p, geo.slot_offset(880 % geo.slots) as u64);
    reopen_clean(&p, 900..1000);
}

#[test]
fn a_second_writer_or_a_check_is_locked_out() {
    let p = TempPath::new("lock");
    let r = ReplayFile::create(&p, 10).unwrap();
    assert!(matches!(
        ReplayFile::open(&p),
        Err(ReplayError::Locked { .. })
    ));
    let err = check(&p).unwrap_err();
    assert_matches!(err, ReplayError::Locked { .. });
    drop(r);
    assert!(check(&p).unwrap().is_clean());
}

#[test]
fn uniform_sampling_returns_only_held_transitions_evenly() {
    let p = TempPath::new("uniform");
    let mut r = ReplayFile::create_with_block_len(&p, 64, 16).unwrap();
    let mut rng = Rng::seed_from_u64(11);
    let mut out = vec![Transition::zeroed(); 3];
    r.sample_uniform(&mut rng, 8, &mut out);
    assert!(out.is_empty());

    push_mixed(&mut r, 0..200); // holds 136..200
    let mut counts = [0u32; 64];
    for _ in 0..1000 {
        r.sample_uniform(&mut rng, 64, &mut out);
        assert_eq!(out.len(), 64);
        for t in &out {
            assert!((136..200).contains(&t.episode_id), "{}", t.episode_id);
            assert_eq!(bytes_of(t), bytes_of(&pattern(t.episode_id)));
            counts[(t.episode_id - 136) as usize] += 1;
        }
    }
    // 64,000 draws over 64 items: chi-square with 63 degrees of freedom (mean 63,
    // sd 11.2); 120 is five standard deviations out.
    let chi2: f64 = counts
        .iter()
        .map(|&c| (c as f64 - 1000.0).powi(2) / 1000.0)
        .sum();
    assert!(chi2 < 120.0, "chi2 {chi2}, counts {counts:?}");
    assert!(
        counts.iter().all(|&c| (800..1200).contains(&c)),
        "{counts:?}"
    );
}

#[test]
fn check_report_prints_and_serialises() {
    let p = TempPath::new("report");
    let mut r = ReplayFile::create_with_block_len(&p, 100, 16).unwrap();
    push_mixed(&mut r, 0..30);
    drop(r);
    let c = check(&p).unwrap();
    assert!(c.is_clean());
    assert_eq!(
        (c.capacity, c.block_len, c.blocks, c.kept, c.total_written),
        (100, 16, 10, 30, 30)
    );
    let text = c.to_string();
    assert!(text.contains("30 transitions kept of 30 written"), "{text}");
    assert!(
        text.contains("ok: every committed block verifies"),
        "{text}"
    );
    assert!(
        text.contains(&format!("{:#018x}", schema_fingerprint())),
        "{text}"
    );
    let json = serde_json::to_value(&c).unwrap();
    assert_eq!(json["kept"], 30);
    assert_eq!(json["schema_fingerprint"], schema_fingerprint());
    let (_, report) = ReplayFile::open(&p).unwrap();
    assert_eq!(serde_json::to_value(report).unwrap()["kept"], 30);
}

#[test]
fn sync_every_commit_writes_the_same_file() {
    let p = TempPath::new("sync");
    let mut r = ReplayFile::create_with_block_len(&p, 40, 8).unwrap();
    r.set_sync_every_commit(true);
    push_mixed(&mut r, 0..50);
    r.flush().unwrap();
    drop(r);
    reopen_clean(&p, 10..50);
}

// ---- SIGKILL ------------------------------------------------------------------------

const CHILD_ENV: &str = "HVACRL_REPLAY_SIGKILL_CHILD";
const READY: &str = "HVACRL-REPLAY-CHILD-READY";

/// Not a test on its own: when `CHILD_ENV` names a file, this is the writer that
/// `sigkill_mid_write_keeps_only_whole_transitions` runs in a child process and kills.
#[test]
fn sigkill_child_writer() {
    let Ok(path) = std::env::var(CHILD_ENV) else {
        return;
    };
    let (mut replay, _) = ReplayFile::open(&path).expect("child: open");
    let mut seq = replay.total_written();
    let mut rng = Rng::seed_from_u64(seq);
    let mut batch = Vec::new();
    // A safety net: the parent kills us long before this.
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut k = 0u64;
    while !k.is_multiple_of(256) || Instant::now() < deadline {
        let n = if rng.below(4) == 0 {
            1 + rng.below(40)
        } else {
            1
        };
        batch.clear();
        batch.extend((seq..seq + n).map(pattern));
        if n == 1 {
            replay.push(&batch[0]).unwrap();
        } else {
            replay.push_slice(&batch).unwrap();
        }
        seq += n;
        if k == 0 {
            // Straight to the file descriptor: the test harness captures `println!`.
            let mut out = std::io::stdout();
            writeln!(out, "\n{READY}")
                .and_then(|()| out.flush())
                .unwrap();
        }
        k += 1;
    }
}

/// Kills the child if the test fails before it does.
struct KillOnDrop(Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn sigkill_mid_write_keeps_only_whole_transitions() {
    let exe = std::env::current_exe().unwrap();
    for round in 0..3u64 {
        let p = TempPath::new("sigkill");
        let mut r = ReplayFile::create_with_block_len(&p, 500, 32).unwrap();
        r.push_slice(&patterns(0..10)).unwrap();
        drop(r);

        let mut child = KillOnDrop(
            Command::new(&exe)
                .args([
                    "replay::tests::sigkill_child_writer",
                    "--exact",
                    "--nocapture",
                    "--test-threads=1",
                ])
                .env(CHILD_ENV, &*p)
                .stdout(Stdio::piped())
                .stderr(Stdio::inherit())
                .spawn()
                .unwrap(),
        );
        let stdout = child.0.stdout.take().unwrap();
        let ready = BufReader::new(stdout)
            .lines()
            .map_while(Result::ok)
            .any(|l| l.contains(READY)); // the harness prints "test ... " before it
        assert!(ready, "the child writer never started");
        std::thread::sleep(Duration::from_millis(200 + 150 * round));
        child.0.kill().unwrap(); // SIGKILL on Unix
        let status = child.0.wait().unwrap();
        assert!(!status.success(), "the child must have been killed");

        let c = check(&p).unwrap();
        let (replay, report) = ReplayFile::open(&p).unwrap();
        assert_eq!(c.kept, report.kept);
        // A kill never damages a committed block (module docs).
        assert_eq!(
            (report.discarded, report.blocks_repaired),
            (0, 0),
            "{report:?}"
        );
        assert!(report.kept > 0);
        assert!(replay.total_written() > 10, "the child wrote nothing");
        assert_eq!(replay.len() as u64, replay.total_written().min(500));
        assert_all_match(&replay);
        eprintln!(
            "round {round}: killed after {} transitions, {report:?}",
            replay.total_written()
        );
    }
}

// ---- prioritised sampling -------------------------------------------------------------

fn filled(tag: &str, cap: u64, block: u64, n: u64) -> (TempPath, ReplayFile) {
    let p = TempPath::new(tag);
    let mut r = ReplayFile::create_with_block_len(&p, cap, block).unwrap();
    r.push_slice(&patterns(0..n)).unwrap();
    (p, r)
}

#[test]
fn prioritized_sampling_is_proportional_to_priority() {
    let (_p, r) = filled("per", 8, 8, 8);
    let mut s = PrioritizedSampler::new(&r, 1.0, 1.0);
    for seq in 0..8 {
        s.update(seq, (seq + 1) as f64);
    }
    let total = 36.0;
    for seq in 0..8 {
        assert!((s.probability(seq) - (seq + 1) as f64 / total).abs() < 1e-12);
    }
    let mut rng = Rng::seed_from_u64(5);
    let mut out = Vec::new();
    let mut counts = [0u32; 8];
    let draws = 36_000;
    for _ in 0..draws / 32 {
        s.sample(&mut rng, 32, &mut out);
        assert_eq!(out.len(), 32);
        let p_min = out
            .iter()
            .map(|x| s.probability(x.seq))
            .fold(f64::INFINITY, f64::min);
        for x in &out {
            counts[x.seq as usize] += 1;
            // beta = 1: weight = p_min / p, the rarest draw of the batch weighs 1.
            let want = p_min / s.probability(x.seq);
            assert!((x.weight as f64 - want).abs() < 1e-5, "{x:?} {want}");
        }
    }
    let chi2: f64 = (0..8)
        .map(|i| {
            let e = draws as f64 * (i + 1) as f64 / total;
            (counts[i] as f64 - e).powi(2) / e
        })
        .sum();
    // 7 degrees of freedom: p = 0.001 at 24.3.
    assert!(chi2 < 24.3, "chi2 {chi2}, counts {counts:?}");
}

#[test]
fn prioritized_with_alpha_zero_is_uniform() {
    let (_p, r) = filled("per0", 8, 8, 5);
    let mut s = PrioritizedSampler::new(&r, 0.0, 0.4);
    s.update(2, 50.0);
    for seq in 0..5 {
        assert!((s.probability(seq) - 0.2).abs() < 1e-12);
    }
    assert_eq!(s.probability(5), 0.0);
    let mut out = Vec::new();
    s.sample(&mut Rng::seed_from_u64(1), 10, &mut out);
    assert!(out.iter().all(|x| x.seq < 5 && x.weight == 1.0), "{out:?}");
}

#[test]
fn prioritized_sampler_follows_the_ring() {
    let (_p, mut r) = filled("perwrap", 8, 4, 8);
    let mut s = PrioritizedSampler::new(&r, 1.0, 0.5);
    s.update(0, 100.0);
    s.update(1, 0.0);
    assert!(s.probability(1) > 0.0, "a held transition stays reachable");
    r.push_slice(&patterns(8..12)).unwrap(); // overwrites ring positions of 0..4
    s.sync(&r);
    assert_eq!(s.probability(0), 0.0);
    // New transitions start at the largest priority seen (100).
    assert!((s.probability(8) / s.probability(5) - 100.0).abs() < 1e-9);
    s.update(0, 1e6); // stale: ignored
    assert_eq!(s.probability(0), 0.0);
    let mut out = Vec::new();
    s.sample(&mut Rng::seed_from_u64(3), 64, &mut out);
    assert!(out.iter().all(|x| (4..12).contains(&x.seq)), "{out:?}");
    assert!(out
        .iter()
        .all(|x| r.get_seq(x.seq).unwrap().episode_id == x.seq));
    let total: f64 = (4..12).map(|q| s.probability(q)).sum();
    assert!((total - 1.0).abs() < 1e-12);
}
