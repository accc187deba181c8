//! The one error type of the schema crate.

use thiserror::Error;

/// What can be wrong with a value that crosses a process boundary.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum SchemaError {
    /// A mask has bits set above bit 27 (a mask holds 7 zones × 4 levels = 28 bits).
    #[error("invalid mask {bits:#010x}: bits above bit 27 are set ({extra:#010x}); a mask holds 7 zones x 4 levels = 28 bits")]
    MaskBitsAbove28 { bits: u32, extra: u32 },
    /// A mask allows no level at all for one zone, so the joint set would be empty.
    #[error("invalid mask {bits:#010x}: zone {zone} (FCU_{zone}) allows no fan level; every zone needs at least one of levels 0..3")]
    MaskEmptyZone { bits: u32, zone: usize },
    /// A fan level outside 0..=3.
    #[error("fan level {level} for zone {zone} is out of range: expected 0 (off), 1, 2 or 3")]
    LevelOutOfRange { zone: usize, level: u8 },
    /// A joint action index outside 0..16384.
    #[error("joint action index {index} is out of range: expected 0..16384 (4^7)")]
    ActionOutOfRange { index: u32 },
    /// An unknown mask-source tag on the wire.
    #[error("unknown mask source tag {tag}: expected 0 (llm), 1 (cache), 2 (knn), 3 (full) or 4 (fallback)")]
    UnknownMaskSource { tag: u8 },
    /// An unknown mask-status tag on the wire.
    #[error("unknown mask status tag {tag}: expected 0 (ok), 1 (fingerprint mismatch) or 2 (source failed)")]
    UnknownMaskStatus { tag: u8 },
    /// A teacher's label outside the state's mask (the mask is authoritative).
    #[error("teacher label {action} lies outside the state's mask {mask:#010x}: a teacher plans inside the learner's masks")]
    LabelOutsideMask { action: u16, mask: u32 },
    /// A 0/1 flag byte holding something else.
    #[error("flag `{field}` = {value}: expected 0 or 1")]
    BadFlag { field: &'static str, value: u8 },
    /// The peer was built with another wire schema.
    #[error("schema fingerprint mismatch: this process has {ours:#018x}, the peer sent {theirs:#018x}; rebuild both from the same hvacrl version")]
    FingerprintMismatch { ours: u64, theirs: u64 },
}
