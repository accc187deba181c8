//! The payloads that cross process boundaries through iceoryx2 shared memory.
//!
//! Each is `#[repr(C)]`, `Copy`, fixed-size and [`ZeroCopySend`]: the bytes in shared
//! memory are the struct. Flags are `u8` (0/1) and enums are `u8` tags validated on read,
//! so a byte written by another process can never form an invalid Rust value.

use iceoryx2_bb_derive_macros::ZeroCopySend;
// The derive expands to an impl of the trait of the same name, which must be in scope.
pub use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;

use crate::layout::{ObsWindow, OBS_DIM};
use crate::{JointAction, Mask, SchemaError, N_ZONES};

/// One environment transition, with the masks of both states so that the masked Bellman
/// target needs no second mask query.
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("hvacrl::Transition")]
#[repr(C)]
pub struct Transition {
    /// Observation window before the action, see [`crate::layout`].
    pub obs: ObsWindow,
    /// Observation window after the action.
    pub next_obs: ObsWindow,
    /// Reward of the step: `-PPD_mean - lambda_P * P_total`.
    pub reward: f32,
    /// Mask of `obs` (28 bits).
    pub mask: u32,
    /// Mask of `next_obs` (28 bits).
    pub next_mask: u32,
    /// Environment id, unique across workers of one run.
    pub env_id: u32,
    /// Minute of the day at which the step ended, 0..=1440 (1440: a day that ends at midnight).
    pub step: u32,
    /// Joint action index, 0..16384.
    pub action: u16,
    /// 1 when the episode ended in a terminal state.
    pub done: u8,
    /// 1 when the episode was cut off (end of the working day) rather than terminated.
    pub truncated: u8,
    /// Environment steps the transition spans: `reward` is their discounted sum
    /// `r_0 + γ r_1 + … + γ^(h−1) r_(h−1)` and the target bootstraps from `next_obs` with
    /// `γ^h` (n-step returns, `[dqn] n_step`); 1 for a single step. 0 reads as 1.
    pub horizon: u32,
    /// A teacher's joint action for `obs` (DAgger label, `[dqn] teacher`), 0..16384;
    /// meaningful only when `labelled` is 1 (then it lies inside `mask`, or the learner
    /// drops the transition).
    pub label: u16,
    /// 1 when `label` holds a teacher's decision for `obs`, 0 when the transition is
    /// unlabelled.
    pub labelled: u8,
    /// Explicit padding, always zero.
    pub _pad: u8,
    /// The part of `reward` charged to each zone's FCU (its occupants' PPD share, its
    /// fan's and coil's energy), summed like `reward` over the horizon; `reward` minus
    /// their sum is shared. Used by decomposed targets (`[dqn] decomposed`).
    pub zone_rewards: [f32; N_ZONES],
    /// Explicit padding, always zero.
    pub _pad2: u32,
    /// Episode id, unique per env.
    pub episode_id: u64,
    /// Version of the policy snapshot that chose the action.
    pub policy_version: u64,
}

impl Transition {
    /// A zeroed transition (all-off action, full masks).
    pub fn zeroed() -> Self {
        Transition {
            obs: [0.0; OBS_DIM],
            next_obs: [0.0; OBS_DIM],
            reward: 0.0,
            mask: Mask::FULL.bits(),
            next_mask: Mask::FULL.bits(),
            env_id: 0,
            step: 0,
            action: 0,
            done: 0,
            truncated: 0,
            horizon: 1,
            label: 0,
            labelled: 0,
            _pad: 0,
            zone_rewards: [0.0; N_ZONES],
            _pad2: 0,
            episode_id: 0,
            policy_version: 0,
        }
    }

    /// The action, validated.
    pub fn joint_action(&self) -> Result<JointAction, SchemaError> {
        JointAction::from_index(self.action as u32)
    }

    /// The state's mask, validated.
    pub fn state_mask(&self) -> Result<Mask, SchemaError> {
        Mask::new(self.mask)
    }

    /// The next state's mask, validated.
    pub fn next_state_mask(&self) -> Result<Mask, SchemaError> {
        Mask::new(self.next_mask)
    }

    /// The teacher's label: `None` when unlabelled, otherwise the label validated (a
    /// joint action index in range, inside the state's mask).
    pub fn teacher_label(&self) -> Option<Result<JointAction, SchemaError>> {
        match self.labelled {
            0 => None,
            1 => Some((|| {
                let a = JointAction::from_index(self.label as u32)?;
                let mask = self.state_mask()?;
                if mask.contains(a) {
                    Ok(a)
                } else {
                    Err(SchemaError::LabelOutsideMask {
                        action: a.index(),
                        mask: mask.bits(),
                    })
                }
            })()),
            flag => Some(Err(SchemaError::BadFlag {
                field: "labelled",
                value: flag,
            })),
        }
    }

    /// `self` with the teacher's decision `a` as its label.
    pub fn with_label(mut self, a: JointAction) -> Self {
        self.label = a.index();
        self.labelled = 1;
        self
    }
}

/// Where a mask came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum MaskSourceKind {
    /// Decoded by the language model.
    Llm = 0,
    /// Served from the mask cache.
    Cache = 1,
    /// Nearest-neighbour labels from the record.
    Knn = 2,
    /// No masking (every action allowed).
    Full = 3,
    /// The client's configured fallback after a timeout or error.
    Fallback = 4,
    /// Nearest-neighbour sets of the planner's labels.
    Planner = 5,
}

impl MaskSourceKind {
    /// Decode a wire tag.
    pub fn from_tag(tag: u8) -> Result<Self, SchemaError> {
        Ok(match tag {
            0 => MaskSourceKind::Llm,
            1 => MaskSourceKind::Cache,
            2 => MaskSourceKind::Knn,
            3 => MaskSourceKind::Full,
            4 => MaskSourceKind::Fallback,
            5 => MaskSourceKind::Planner,
            _ => return Err(SchemaError::UnknownMaskSource { tag }),
        })
    }

    /// Lower-case name, as in config files and reports.
    pub fn name(self) -> &'static str {
        match self {
            MaskSourceKind::Llm => "llm",
            MaskSourceKind::Cache => "cache",
            MaskSourceKind::Knn => "knn",
            MaskSourceKind::Full => "full",
            MaskSourceKind::Fallback => "fallback",
            MaskSourceKind::Planner => "planner",
        }
    }
}

/// A request for the feasible-action mask of one state.
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("hvacrl::MaskRequest")]
#[repr(C)]
pub struct MaskRequest {
    /// The sender's schema fingerprint; the service refuses any other.
    pub schema_fingerprint: u64,
    /// Request id, unique per client; echoed in the response.
    pub request_id: u64,
    /// Client id (one per worker process).
    pub client_id: u32,
    /// Environment id within the run.
    pub env_id: u32,
    /// Simulated time: day of year (1-based) of the episode's recorded day.
    pub day_of_year: u32,
    /// Simulated time: minute of the day (0..1440).
    pub minute_of_day: u32,
    /// The last 5 steps, oldest first (the prompt's window), then the blocks after them
    /// (the mass estimate and the forecast; no mask source reads them).
    pub obs: ObsWindow,
    /// Explicit padding to the 8-byte alignment (an odd `OBS_DIM`), always zero.
    pub _pad: [u8; MASK_REQUEST_PAD],
}

/// Bytes that end a [`MaskRequest`] at its 8-byte alignment.
pub const MASK_REQUEST_PAD: usize = (8 - (OBS_DIM * 4) % 8) % 8;

/// The answer to a [`MaskRequest`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, ZeroCopySend)]
#[type_name("hvacrl::MaskResponse")]
#[repr(C)]
pub struct MaskResponse {
    /// The request's id.
    pub request_id: u64,
    /// Version of the model that produced the mask.
    pub model_version: u64,
    /// The 28-bit mask.
    pub mask: u32,
    /// Time the service spent on the request, µs.
    pub service_latency_us: u32,
    /// [`MaskSourceKind`] tag.
    pub source: u8,
    /// [`MaskStatus`] tag: whether `mask` is an answer or the request was refused.
    pub status: u8,
    /// Explicit padding, always zero.
    pub _pad: [u8; 6],
    /// The service's schema fingerprint (so a refused client can name both).
    pub service_fingerprint: u64,
}

/// Whether a [`MaskResponse`] answers the request.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum MaskStatus {
    /// `mask` is the answer.
    Ok = 0,
    /// The request's schema fingerprint differs from the service's; `mask` is meaningless.
    FingerprintMismatch = 1,
    /// The mask source failed on this state; `mask` is meaningless.
    SourceFailed = 2,
}

impl MaskStatus {
    /// Decode a wire tag.
    pub fn from_tag(tag: u8) -> Result<Self, SchemaError> {
        Ok(match tag {
            0 => MaskStatus::Ok,
            1 => MaskStatus::FingerprintMismatch,
            2 => MaskStatus::SourceFailed,
            _ => return Err(SchemaError::UnknownMaskStatus { tag }),
        })
    }
}

impl MaskResponse {
    /// The mask, validated.
    pub fn mask(&self) -> Result<Mask, SchemaError> {
        Mask::new(self.mask)
    }

    /// The source, validated.
    pub fn source(&self) -> Result<MaskSourceKind, SchemaError> {
        MaskSourceKind::from_tag(self.source)
    }

    /// The status, validated.
    pub fn status(&self) -> Result<MaskStatus, SchemaError> {
        MaskStatus::from_tag(self.status)
    }
}

/// Header of a policy (Q-network weights) snapshot; the weights follow as a byte payload
/// (see `hvacrl_pipeline::snapshot` for their layout).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("hvacrl::PolicyHeader")]
#[repr(C)]
pub struct PolicyHeader {
    /// Schema fingerprint of the publisher.
    pub schema_fingerprint: u64,
    /// Snapshot version: 1, 2, … in the order the learner published them.
    pub version: u64,
    /// Bytes of weight data that follow.
    pub byte_len: u64,
    /// [`crate::checksum_words`] of the weight bytes.
    pub checksum: u64,
    /// Transitions the learner had taken into its replay when the snapshot was taken
    /// (drives the workers' exploration schedule and the lock-step mode).
    pub transitions_consumed: u64,
    /// Gradient updates done by then.
    pub updates: u64,
    /// [`run_tag`] of the run that published it.
    pub run_tag: u64,
    /// Number of tensors in the snapshot.
    pub tensor_count: u32,
    /// [`PolicyHeader::FLAG_DONE`] when the run is over and workers should stop.
    pub flags: u32,
}

impl PolicyHeader {
    /// The run has taken all its transitions: workers finish.
    pub const FLAG_DONE: u32 = 1;

    /// True when the run is over.
    pub fn done(&self) -> bool {
        self.flags & Self::FLAG_DONE != 0
    }
}

/// Header of one batch of transitions a worker publishes (the transitions follow as a
/// slice). It carries the worker's running counters, so the learner sees the workers'
/// state (mask cache, fallbacks) without another channel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("hvacrl::TransitionBatchHeader")]
#[repr(C)]
pub struct TransitionBatchHeader {
    /// Schema fingerprint of the publisher.
    pub schema_fingerprint: u64,
    /// [`run_tag`] of the publisher's run.
    pub run_tag: u64,
    /// Batch number of this worker process, from 0: a gap is a lost batch.
    pub seq: u64,
    /// Environment steps this worker process has taken.
    pub env_steps: u64,
    /// Mask requests made, answered from the service's cache, and fallen back.
    pub mask_requests: u64,
    pub mask_cache_hits: u64,
    pub mask_fallbacks: u64,
    /// Newest policy version the worker held when it sent the batch.
    pub policy_version: u64,
    /// Worker index in the run.
    pub worker_id: u32,
    /// How many times this worker has been started (0 first, +1 per restart).
    pub generation: u32,
    /// Transitions in the batch.
    pub count: u32,
    /// Explicit padding, always zero.
    pub _pad: u32,
    /// Microseconds this worker process has spent, since it started: stepping its
    /// simulators, choosing actions, in its teacher's planner, getting masks, publishing,
    /// waiting (for a full queue to drain, a snapshot or the lock step), and in all.
    pub simulate_us: u64,
    pub act_us: u64,
    pub teach_us: u64,
    pub mask_us: u64,
    pub publish_us: u64,
    pub wait_us: u64,
    pub total_us: u64,
}

/// A run's 64-bit tag (FNV-1a of its id): stamped on transitions and policies so a
/// process can prove it only ever saw its own run's data.
pub fn run_tag(run: &str) -> u64 {
    crate::checksum64(run.as_bytes())
}

// Compile-time layout checks: sizes and alignments are part of the protocol.
const _: () = {
    use core::mem::{align_of, size_of};
    assert!(
        size_of::<Transition>()
            == 2 * OBS_DIM * 4 + 4 * 5 + 2 + 1 + 1 + 4 + 2 + 1 + 1 + 4 * N_ZONES + 4 + 8 + 8
    );
    assert!(align_of::<Transition>() == 8);
    assert!(size_of::<MaskRequest>() == 8 + 8 + 4 * 4 + OBS_DIM * 4 + MASK_REQUEST_PAD);
    assert!(align_of::<MaskRequest>() == 8);
    assert!(size_of::<MaskResponse>() == 40);
    assert!(size_of::<PolicyHeader>() == 64);
    assert!(size_of::<TransitionBatchHeader>() == 136);
};

#[cfg(test)]
mod tests {
    use super::*;

    fn needs_zero_copy<T: ZeroCopySend>() {}

    #[test]
    fn payloads_are_zero_copy() {
        needs_zero_copy::<Transition>();
        needs_zero_copy::<MaskRequest>();
        needs_zero_copy::<MaskResponse>();
        needs_zero_copy::<PolicyHeader>();
        needs_zero_copy::<TransitionBatchHeader>();
    }

    #[test]
    fn source_tags_round_trip() {
        for tag in 0..6u8 {
            assert_eq!(MaskSourceKind::from_tag(tag).unwrap() as u8, tag);
        }
        assert!(MaskSourceKind::from_tag(6).is_err());
        for tag in 0..3u8 {
            assert_eq!(MaskStatus::from_tag(tag).unwrap() as u8, tag);
        }
        let err = MaskStatus::from_tag(3).unwrap_err().to_string();
        assert!(err.contains("unknown mask status tag 3"), "{err}");
    }

    #[test]
    fn transition_validates_its_fields() {
        let mut t = Transition::zeroed();
        assert!(t.state_mask().is_ok());
        t.next_mask = 0;
        assert!(t.next_state_mask().is_err());
        assert!(t.joint_action().is_ok());
    }

    #[test]
    fn a_label_is_checked_against_its_range_and_the_mask() {
        let mut t = Transition::zeroed();
        assert!(t.teacher_label().is_none(), "unlabelled");
        let a = JointAction::from_levels([1, 0, 2, 0, 0, 3, 0]).unwrap();
        t = t.with_label(a);
        assert_eq!(t.teacher_label().unwrap().unwrap(), a);
        t.label = 20_000;
        assert!(t.teacher_label().unwrap().is_err(), "out of range");
        t = t.with_label(a);
        t.mask = Mask::from_zone_sets([0b0001; N_ZONES]).unwrap().bits();
        let err = t.teacher_label().unwrap().unwrap_err().to_string();
        assert!(err.contains("outside"), "{err}");
        t.mask = Mask::FULL.bits();
        t.labelled = 7;
        let err = t.teacher_label().unwrap().unwrap_err().to_string();
        assert!(err.contains("labelled") && err.contains('7'), "{err}");
    }
}
