use hvacrl_learner::replay::layout::{Geometry, DEFAULT_BLOCK_LEN};
use hvacrl_learner::replay::ReplayFile;
use hvacrl_schema::Transition;

use crate::util::{hvacrl, stderr, stdout, Scratch};

fn transition(i: u64) -> Transition {
    let mut t = Transition::zeroed();
    t.episode_id = i;
    t.reward = -(i as f32);
    t.obs[0] = i as f32;
    t
}

#[test]
fn replay_check_passes_a_good_file_and_fails_a_bad_one() {
    let s = Scratch::new("replay");
    let path = s.path("replay.bin");
    {
        let mut r = ReplayFile::create(&path, 1000).unwrap();
        let batch: Vec<Transition> = (0..300).map(transition).collect();
        r.push_slice(&batch).unwrap();
        r.flush().unwrap();
    }
    let out = hvacrl(&s.0, &["replay", "check", "replay.bin", "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_str(&stdout(&out)).unwrap();
    assert_eq!(v["kept"], 300);

    let garbage = s.write("garbage.bin", "this is not a replay file at all");
    let out = hvacrl(&s.0, &["replay", "check", garbage.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("garbage.bin"), "{}", stderr(&out));

    // Flip one byte inside sequence 0's slot: a committed, full block (block length 256).
    let g = Geometry::new(1000, DEFAULT_BLOCK_LEN).unwrap();
    let mut bytes = std::fs::read(&path).unwrap();
    let at = g.seq_bytes(0, 1).start + 8;
    bytes[at] ^= 0xFF;
    std::fs::write(&path, &bytes).unwrap();
    let out = hvacrl(&s.0, &["replay", "check", "replay.bin"]);
    assert!(!out.status.success(), "a damaged block fails the check");
    let err = stderr(&out);
    assert!(
        err.contains("replay.bin") && err.contains("failed"),
        "{err}"
    );
    assert!(
        stdout(&out).contains("replay.bin"),
        "the report is printed too"
    );
}
