//! Mask sources: whatever answers "which fan levels are worth considering in this state".
//! The kNN labels, the language model (later), the full mask and fixed masks all sit
//! behind [`MaskSource`], so the mask service and the learners never care which it is.

use hvacrl_schema::layout::{self, ObsWindow, StepFeatures, STEP_DIM};
use hvacrl_schema::{Mask, MaskSourceKind};

use crate::knn::KnnIndex;

/// Why a source could not produce a mask.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MaskSourceError {
    /// The model's output did not parse under the strict schema.
    #[error("mask source {source_name}: {message}")]
    Failed {
        source_name: &'static str,
        message: String,
    },
}

/// A mask and the source that produced it (a cache answers some states itself and passes
/// others to its model).
pub type TaggedMask = (Mask, MaskSourceKind);

/// A source of feasible-action masks.
pub trait MaskSource: Send + Sync {
    /// What the wire calls it.
    fn kind(&self) -> MaskSourceKind;

    /// Version of the model behind the masks (a checksum of its weights, 0 when the source
    /// has no model); the service sends it with every answer and caches record it.
    fn model_version(&self) -> u64 {
        0
    }

    /// Whether one call on a batch is much cheaper than calls on its states (a language
    /// model). The service waits up to `max_wait_us` to fill batches only for such sources.
    fn batches(&self) -> bool {
        false
    }

    /// An answer without calling a model, when the source has one at hand (a cache hit).
    fn lookup(&self, _obs: &ObsWindow) -> Option<Mask> {
        None
    }

    /// Masks for states that [`MaskSource::lookup`] did not answer (a cache sends them to its
    /// model without looking them up again).
    fn answer_misses(&self, batch: &[ObsWindow]) -> Vec<Result<TaggedMask, MaskSourceError>> {
        self.masks_tagged(batch)
    }

    /// Masks for a batch with the source of each.
    fn masks_tagged(&self, batch: &[ObsWindow]) -> Vec<Result<TaggedMask, MaskSourceError>> {
        let kind = self.kind();
        self.masks(batch)
            .into_iter()
            .map(|r| r.map(|m| (m, kind)))
            .collect()
    }

    /// The mask for one observation window (oldest step first).
    fn mask(&self, obs: &ObsWindow) -> Result<Mask, MaskSourceError>;

    /// Masks for a batch; sources that batch (the language model) override this.
    fn masks(&self, batch: &[ObsWindow]) -> Vec<Result<Mask, MaskSourceError>> {
        batch.iter().map(|o| self.mask(o)).collect()
    }
}

/// The newest step of a window.
pub fn newest_step(obs: &ObsWindow) -> StepFeatures {
    let mut f = [0f32; STEP_DIM];
    f.copy_from_slice(layout::newest(obs));
    f
}

/// kNN over the record for any new state.
#[derive(Clone, Debug)]
pub struct KnnSource {
    index: KnnIndex,
}

impl KnnSource {
    /// A source over a built index.
    pub fn new(index: KnnIndex) -> KnnSource {
        KnnSource { index }
    }

    /// The index.
    pub fn index(&self) -> &KnnIndex {
        &self.index
    }
}

impl MaskSource for KnnSource {
    fn kind(&self) -> MaskSourceKind {
        MaskSourceKind::Knn
    }

    fn mask(&self, obs: &ObsWindow) -> Result<Mask, MaskSourceError> {
        Ok(self.index.label(&newest_step(obs), None).mask)
    }
}

/// No masking: every joint action allowed.
#[derive(Clone, Copy, Debug, Default)]
pub struct FullSource;

impl MaskSource for FullSource {
    fn kind(&self) -> MaskSourceKind {
        MaskSourceKind::Full
    }

    fn mask(&self, _: &ObsWindow) -> Result<Mask, MaskSourceError> {
        Ok(Mask::FULL)
    }
}

/// One fixed mask for every state (tests, ablations). It reports itself as `full` when
/// the mask allows everything and as `fallback` otherwise (the wire has no "fixed" tag; a
/// fixed mask is what a client's fallback serves).
#[derive(Clone, Copy, Debug)]
pub struct FixedSource(pub Mask);

impl MaskSource for FixedSource {
    fn kind(&self) -> MaskSourceKind {
        if self.0 == Mask::FULL {
            MaskSourceKind::Full
        } else {
            MaskSourceKind::Fallback
        }
    }

    fn mask(&self, _: &ObsWindow) -> Result<Mask, MaskSourceError> {
        Ok(self.0)
    }
}
