//! The one error type of the replay file.

use std::path::PathBuf;

/// Why a replay file could not be created, opened, checked or written.
///
/// Every message names the file and says what was expected, so that a learner refusing a
/// file tells the operator what to do about it.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// An operating-system call on the file failed (open, read, resize, map, flush).
    #[error("replay file {}: {op} failed: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What was being done ("open", "map", "flush", ...).
        op: &'static str,
        /// The underlying error.
        source: std::io::Error,
    },

    /// The file does not start with the replay magic `HVACRLRB`: it is something else.
    #[error(
        "{} is not an hvacrl replay file: it starts with {found} instead of the magic \"HVACRLRB\"",
        path.display(),
        found = escape_magic(found_magic)
    )]
    NotAReplayFile {
        /// The file.
        path: PathBuf,
        /// Its first bytes (fewer than 8 when the file is that short).
        found_magic: Vec<u8>,
    },

    /// The file is a replay file of a format version this build cannot read.
    #[error(
        "replay file {} has format version {found}; this build reads version {supported}",
        path.display()
    )]
    UnsupportedVersion {
        /// The file.
        path: PathBuf,
        /// The version in the file.
        found: u32,
        /// The version this build reads and writes.
        supported: u32,
    },

    /// The fixed part of the header fails its checksum or describes an impossible geometry.
    #[error("replay file {}: corrupt header: {what}", path.display())]
    CorruptHeader {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },

    /// The file was written by a build with another wire layout of `Transition`.
    #[error(
        "replay file {} was written with schema fingerprint {theirs:#018x}; this build has {ours:#018x} (the Transition layout changed: start a new replay file)",
        path.display()
    )]
    ForeignSchema {
        /// The file.
        path: PathBuf,
        /// This build's fingerprint.
        ours: u64,
        /// The file's fingerprint.
        theirs: u64,
    },

    /// The file stores transitions of another size than this build's `Transition`.
    #[error(
        "replay file {} stores {theirs}-byte transitions; this build's Transition has {ours} bytes",
        path.display()
    )]
    TransitionSizeMismatch {
        /// The file.
        path: PathBuf,
        /// `size_of::<Transition>()` of this build.
        ours: u64,
        /// The size recorded in the file.
        theirs: u64,
    },

    /// The file is shorter than its header says (or shorter than a header).
    #[error(
        "replay file {} is truncated: {found_bytes} bytes, expected {expected_bytes}",
        path.display()
    )]
    Truncated {
        /// The file.
        path: PathBuf,
        /// The length its header implies (the header size when even that is missing).
        expected_bytes: u64,
        /// Its length on disk.
        found_bytes: u64,
    },

    /// The file is longer than its header says.
    #[error(
        "replay file {} has {found_bytes} bytes, expected {expected_bytes}: trailing data after the slot array",
        path.display()
    )]
    Oversized {
        /// The file.
        path: PathBuf,
        /// The length its header implies.
        expected_bytes: u64,
        /// Its length on disk.
        found_bytes: u64,
    },

    /// `create` found a file already there (use `create_or_open` or `open` to resume it).
    #[error(
        "replay file {} already exists (open it to resume, or remove it to start over)",
        path.display()
    )]
    Exists {
        /// The file.
        path: PathBuf,
    },

    /// The disk could not hold the file: its blocks are allocated when it is created
    /// (`posix_fallocate`), so a full disk is this error at the start, never a bus error
    /// from a write into a sparse mapping later.
    #[error(
        "replay file {}: the disk has no room for its {} (capacity {capacity} transitions): {source}; free space or lower [dqn] buffer_size",
        path.display(),
        crate::replay::human_bytes(*bytes)
    )]
    NoSpace {
        /// The file (removed again).
        path: PathBuf,
        /// Its length.
        bytes: u64,
        /// Its capacity in transitions.
        capacity: u64,
        /// The allocation's error.
        source: std::io::Error,
    },

    /// Another process (or another handle in this one) holds the file open.
    #[error(
        "replay file {} is in use by another writer (it holds the file lock)",
        path.display()
    )]
    Locked {
        /// The file.
        path: PathBuf,
    },

    /// A capacity of 0, or one so large that the file size overflows.
    #[error("replay capacity {capacity} is invalid: {reason}")]
    InvalidCapacity {
        /// The capacity asked for, in transitions.
        capacity: u64,
        /// Why it is refused.
        reason: &'static str,
    },

    /// A block length of 0 or above the capacity.
    #[error("replay block length {block_len} is invalid for capacity {capacity}: it must be in 1..=capacity")]
    InvalidBlockLen {
        /// The block length asked for, in transitions.
        block_len: u64,
        /// The capacity, in transitions.
        capacity: u64,
    },

    /// `create_or_open` found an existing file of another capacity.
    #[error(
        "replay file {} has capacity {found}, but capacity {requested} was asked for",
        path.display()
    )]
    CapacityMismatch {
        /// The file.
        path: PathBuf,
        /// The capacity asked for.
        requested: u64,
        /// The capacity of the file.
        found: u64,
    },
}

/// The found magic as a readable string: printable ASCII as is, other bytes as `\xNN`.
fn escape_magic(bytes: &[u8]) -> String {
    if bytes.is_empty() {
        return "nothing (empty file)".to_string();
    }
    let mut s = String::from("\"");
    for &b in bytes {
        if b.is_ascii_graphic() || b == b' ' {
            s.push(b as char);
        } else {
            s.push_str(&format!("\\x{b:02x}"));
        }
    }
    s.push('"');
    s
}
