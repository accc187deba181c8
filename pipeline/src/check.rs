//! What the learner checks in every batch before anything in it reaches the replay.
//!
//! A batch comes from a worker process of this host or, through the tunnel, of another;
//! either may be a build of another version, a process that went wrong, or a peer that
//! forges batches. [`BatchRules::check`] refuses a batch whose header or any transition is
//! not what this run's workers write: the schema fingerprint and run tag, the worker index
//! within the run's range, the header's count against the payload, the slice's size, the
//! sequence numbers (a batch number already taken within the worker's generation),
//! every float finite, the joint action within 0..4^7 (every FCU's level in 0–3) and
//! inside its state's mask, both masks valid (28 bits, every zone with a level), the 0/1
//! flags and padding (the teacher's label and its flag excepted), the step's minute of the day (0..=1440), single-step horizons, and the
//! reward and each zone's part within the task's bounds (`[reward_floor, 0]`, see
//! `hvacrl_sim::Env::reward_floor`). A refused batch is dropped whole and counted per
//! worker and per [`DefectKind`]; it is never learned from. Teacher labels are checked
//! per transition afterwards (a bad label drops that transition only).

use serde::Serialize;

use hvacrl_schema::{JointAction, Mask, Transition, TransitionBatchHeader, N_ACTIONS};

/// Minutes in a day: a transition's `step` is the minute of the day its step ended (1440
/// for the last step of a day that ends at midnight).
const MINUTES_PER_DAY: u32 = 24 * 60;

/// What a run's batches must be.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BatchRules {
    /// This build's [`hvacrl_schema::schema_fingerprint`].
    pub fingerprint: u64,
    /// [`hvacrl_schema::run_tag`] of the run.
    pub run_tag: u64,
    /// Worker indices run `0..workers` (local and remote together).
    pub workers: u32,
    /// Largest batch a worker of the run sends, transitions.
    pub max_batch: usize,
    /// The lowest reward of one step; rewards lie in `[reward_floor, 0]`.
    pub reward_floor: f32,
}

/// Why a batch was refused.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum Defect {
    #[error("schema fingerprint {got:#018x}, this build has {ours:#018x}: a peer of another hvacrl version")]
    Schema { got: u64, ours: u64 },
    #[error("run tag {got:#018x}, this run is {ours:#018x}: a batch of another run")]
    Run { got: u64, ours: u64 },
    #[error("worker index {got}: this run has workers 0..{workers}")]
    Worker { got: u32, workers: u32 },
    #[error("the header says {header} transition(s), the payload holds {payload}")]
    Count { header: u32, payload: usize },
    #[error("{len} transition(s): a batch holds 1..={max}")]
    Size { len: usize, max: usize },
    #[error("batch number {seq} of generation {generation} was already taken (next is {next})")]
    Replayed {
        seq: u64,
        generation: u32,
        next: u64,
    },
    #[error("transition {index}: {field} is not finite")]
    NonFinite { index: usize, field: &'static str },
    #[error("transition {index}: {field} {value} is out of range (expected 0..{N_ACTIONS}: every FCU's level 0-3)")]
    Action {
        index: usize,
        field: &'static str,
        value: u16,
    },
    #[error("transition {index}: {field} {bits:#010x} is not a mask ({why})")]
    Mask {
        index: usize,
        field: &'static str,
        bits: u32,
        why: String,
    },
    #[error("transition {index}: action {action} lies outside its state's mask {mask:#010x}")]
    OutsideMask {
        index: usize,
        action: u16,
        mask: u32,
    },
    #[error("transition {index}: {field} = {value}, expected {expected}")]
    Field {
        index: usize,
        field: &'static str,
        value: u64,
        expected: &'static str,
    },
    #[error("transition {index}: {field} {value} lies outside the task's bounds [{floor}, 0]")]
    Reward {
        index: usize,
        field: &'static str,
        value: f32,
        floor: f32,
    },
}

/// The kinds of [`Defect`], as counted in the progress (`bad_batch_kinds`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum DefectKind {
    Schema,
    Run,
    Worker,
    Count,
    Size,
    Sequence,
    NonFinite,
    Action,
    Mask,
    Field,
    Reward,
}

impl Defect {
    pub fn kind(&self) -> DefectKind {
        match self {
            Defect::Schema { .. } => DefectKind::Schema,
            Defect::Run { .. } => DefectKind::Run,
            Defect::Worker { .. } => DefectKind::Worker,
            Defect::Count { .. } => DefectKind::Count,
            Defect::Size { .. } => DefectKind::Size,
            Defect::Replayed { .. } => DefectKind::Sequence,
            Defect::NonFinite { .. } => DefectKind::NonFinite,
            Defect::Action { .. } | Defect::OutsideMask { .. } => DefectKind::Action,
            Defect::Mask { .. } => DefectKind::Mask,
            Defect::Field { .. } => DefectKind::Field,
            Defect::Reward { .. } => DefectKind::Reward,
        }
    }
}

/// Where a worker's batch numbers stand: its generation and the next batch number.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SeqState {
    pub generation: u32,
    pub next: u64,
}

impl BatchRules {
    /// Check the header: who sent it, and whether its count matches the payload.
    pub fn check_header(&self, h: &TransitionBatchHeader, len: usize) -> Result<(), Defect> {
        if h.schema_fingerprint != self.fingerprint {
            return Err(Defect::Schema {
                got: h.schema_fingerprint,
                ours: self.fingerprint,
            });
        }
        if h.run_tag != self.run_tag {
            return Err(Defect::Run {
                got: h.run_tag,
                ours: self.run_tag,
            });
        }
        if h.worker_id >= self.workers {
            return Err(Defect::Worker {
                got: h.worker_id,
                workers: self.workers,
            });
        }
        if h.count as usize != len {
            return Err(Defect::Count {
                header: h.count,
                payload: len,
            });
        }
        if len == 0 || len > self.max_batch {
            return Err(Defect::Size {
                len,
                max: self.max_batch,
            });
        }
        if h._pad != 0 {
            return Err(Defect::Field {
                index: 0,
                field: "header padding",
                value: h._pad as u64,
                expected: "0",
            });
        }
        Ok(())
    }

    /// Check the batch number against where the worker stands (`None`: its first batch).
    /// Another generation is a restart, whichever way it moved (a remote host's
    /// generations come from its clock, which wraps and may step back): its numbers start
    /// again. Within one generation, a number already taken is refused.
    pub fn check_seq(h: &TransitionBatchHeader, at: Option<SeqState>) -> Result<(), Defect> {
        let Some(at) = at else { return Ok(()) };
        if h.generation == at.generation && h.seq < at.next {
            return Err(Defect::Replayed {
                seq: h.seq,
                generation: h.generation,
                next: at.next,
            });
        }
        Ok(())
    }

    /// Check every transition.
    pub fn check_transitions(&self, batch: &[Transition]) -> Result<(), Defect> {
        for (index, t) in batch.iter().enumerate() {
            self.check_transition(index, t)?;
        }
        Ok(())
    }

    fn check_transition(&self, index: usize, t: &Transition) -> Result<(), Defect> {
        let finite = |field: &'static str, v: &[f32]| {
            if v.iter().all(|x| x.is_finite()) {
                Ok(())
            } else {
                Err(Defect::NonFinite { index, field })
            }
        };
        finite("obs", &t.obs)?;
        finite("next_obs", &t.next_obs)?;
        finite("reward", &[t.reward])?;
        finite("zone_rewards", &t.zone_rewards)?;
        let reward = |field: &'static str, value: f32| {
            if (self.reward_floor..=0.0).contains(&value) {
                Ok(())
            } else {
                Err(Defect::Reward {
                    index,
                    field,
                    value,
                    floor: self.reward_floor,
                })
            }
        };
        reward("reward", t.reward)?;
        for &z in &t.zone_rewards {
            reward("zone reward", z)?;
        }
        let mask = |field: &'static str, bits: u32| {
            Mask::new(bits).map_err(|e| Defect::Mask {
                index,
                field,
                bits,
                why: e.to_string(),
            })
        };
        let m = mask("mask", t.mask)?;
        mask("next_mask", t.next_mask)?;
        let a = JointAction::from_index(t.action as u32).map_err(|_| Defect::Action {
            index,
            field: "action",
            value: t.action,
        })?;
        if !m.contains(a) {
            return Err(Defect::OutsideMask {
                index,
                action: t.action,
                mask: t.mask,
            });
        }
        let field = |field: &'static str, value: u64, ok: bool, expected: &'static str| {
            if ok {
                Ok(())
            } else {
                Err(Defect::Field {
                    index,
                    field,
                    value,
                    expected,
                })
            }
        };
        field("done", t.done as u64, t.done <= 1, "0 or 1")?;
        field("truncated", t.truncated as u64, t.truncated <= 1, "0 or 1")?;
        field("padding", t._pad as u64, t._pad == 0, "0")?;
        field("padding", t._pad2 as u64, t._pad2 == 0, "0")?;
        field(
            "horizon",
            t.horizon as u64,
            t.horizon <= 1,
            "1 (workers send single steps)",
        )?;
        field(
            "step",
            t.step as u64,
            t.step <= MINUTES_PER_DAY,
            "a minute of the day, 0..=1440",
        )?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rules() -> BatchRules {
        BatchRules {
            fingerprint: hvacrl_schema::schema_fingerprint(),
            run_tag: 7,
            workers: 3,
            max_batch: 8,
            reward_floor: -200.0,
        }
    }

    fn good(n: usize) -> (TransitionBatchHeader, Vec<Transition>) {
        let h = TransitionBatchHeader {
            schema_fingerprint: hvacrl_schema::schema_fingerprint(),
            run_tag: 7,
            worker_id: 2,
            count: n as u32,
            ..TransitionBatchHeader::default()
        };
        let b = (0..n)
            .map(|i| {
                let mut t = Transition::zeroed();
                t.reward = -20.0;
                t.step = i as u32;
                t
            })
            .collect();
        (h, b)
    }

    #[test]
    fn a_workers_batch_passes() {
        let (h, b) = good(4);
        rules().check_header(&h, b.len()).unwrap();
        rules().check_transitions(&b).unwrap();
    }

    /// Each way a batch can be wrong is refused, with the kind it is counted under and a
    /// message that names what was found and what was expected.
    #[test]
    fn every_defect_is_named() {
        let r = rules();
        let header = |f: &dyn Fn(&mut TransitionBatchHeader), len: usize| {
            let (mut h, _) = good(len.max(1));
            h.count = len as u32;
            f(&mut h);
            r.check_header(&h, len).unwrap_err()
        };
        let e = header(&|h| h.schema_fingerprint ^= 1, 2);
        assert_eq!(e.kind(), DefectKind::Schema);
        assert!(e.to_string().contains("another hvacrl version"), "{e}");
        assert_eq!(header(&|h| h.run_tag = 8, 2).kind(), DefectKind::Run);
        let e = header(&|h| h.worker_id = 3, 2);
        assert!(e.to_string().contains("workers 0..3"), "{e}");
        let e = header(&|h| h.count = 5, 2);
        assert_eq!(
            e,
            Defect::Count {
                header: 5,
                payload: 2
            }
        );
        assert_eq!(header(&|_| {}, 9).kind(), DefectKind::Size);
        assert_eq!(header(&|_| {}, 0).kind(), DefectKind::Size);

        let at = Some(SeqState {
            generation: 2,
            next: 10,
        });
        let (mut h, _) = good(1);
        h.generation = 2;
        h.seq = 9;
        assert_eq!(
            BatchRules::check_seq(&h, at).unwrap_err().kind(),
            DefectKind::Sequence
        );
        h.seq = 12; // a gap: lost batches, counted as such, not a defect
        BatchRules::check_seq(&h, at).unwrap();
        // Another generation, older or newer, is a restart.
        h.generation = 1;
        h.seq = 0;
        BatchRules::check_seq(&h, at).unwrap();
        h.generation = 3;
        BatchRules::check_seq(&h, at).unwrap();

        let body = |f: &dyn Fn(&mut Transition)| {
            let (_, mut b) = good(3);
            f(&mut b[1]);
            r.check_transitions(&b).unwrap_err()
        };
        let e = body(&|t| t.obs[5] = f32::NAN);
        assert_eq!(
            e,
            Defect::NonFinite {
                index: 1,
                field: "obs"
            }
        );
        assert_eq!(
            body(&|t| t.next_obs[0] = f32::INFINITY).kind(),
            DefectKind::NonFinite
        );
        assert_eq!(body(&|t| t.reward = f32::NAN).kind(), DefectKind::NonFinite);
        assert_eq!(body(&|t| t.reward = 1.0).kind(), DefectKind::Reward);
        let e = body(&|t| t.reward = -1e6);
        assert!(e.to_string().contains("[-200, 0]"), "{e}");
        assert_eq!(
            body(&|t| t.zone_rewards[3] = -500.0).kind(),
            DefectKind::Reward
        );
        assert_eq!(body(&|t| t.action = 16384).kind(), DefectKind::Action);
        assert_eq!(body(&|t| t.mask = 0).kind(), DefectKind::Mask);
        assert_eq!(body(&|t| t.next_mask = 1 << 30).kind(), DefectKind::Mask);
        let e = body(&|t| {
            t.mask = Mask::singleton(JointAction::OFF).bits();
            t.action = 5;
        });
        assert!(matches!(e, Defect::OutsideMask { index: 1, .. }), "{e}");
        assert_eq!(body(&|t| t.done = 2).kind(), DefectKind::Field);
        assert_eq!(body(&|t| t.horizon = 4).kind(), DefectKind::Field);
        let e = body(&|t| t.step = 1441);
        assert!(e.to_string().contains("step = 1441"), "{e}");
    }
}
