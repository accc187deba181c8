//! The on-disk layout: header page, commit records, block table, slot geometry.
//!
//! All header and table integers are little-endian `u64` (two `u32`s) at fixed offsets,
//! read and written through byte slices, so this module needs no `unsafe`.

use std::path::Path;

use hvacrl_schema::{checksum64, schema_fingerprint, Transition};

use super::ReplayError;

/// First 8 bytes of every replay file.
pub const MAGIC: [u8; 8] = *b"HVACRLRB";
/// Format version written by this build, the only one it reads.
pub const FORMAT_VERSION: u32 = 1;
/// Bytes of the header page.
pub const HEADER_BYTES: usize = 4096;
/// Default transitions per checksummed block.
pub const DEFAULT_BLOCK_LEN: u64 = 256;
/// Physical blocks beyond the capacity: the block being written plus two that the
/// previous commit record may still claim (see the crash-safety argument in `mod.rs`).
pub const SPARE_BLOCKS: u64 = 3;
/// Largest capacity accepted (2^36 transitions, ~74 TB): keeps all offsets far from overflow.
pub const MAX_CAPACITY: u64 = 1 << 36;

/// Bytes of one `Transition` slot.
pub const SLOT_BYTES: usize = std::mem::size_of::<Transition>();

/// FNV-1a 64 offset basis: the checksum of zero bytes.
pub const FNV_OFFSET: u64 = 0xCBF2_9CE4_8422_2325;
const FNV_PRIME: u64 = 0x0000_0100_0000_01B3;

/// Continue an FNV-1a 64 hash over more bytes; `fnv1a(FNV_OFFSET, b) == checksum64(b)`.
///
/// [`checksum64`] hashes a whole payload; a block that is filled a chunk at a time needs
/// the running state, hence this copy of the same function.
pub fn fnv1a(mut hash: u64, bytes: &[u8]) -> u64 {
    for &b in bytes {
        hash ^= b as u64;
        hash = hash.wrapping_mul(FNV_PRIME);
    }
    hash
}

// Header field offsets.
const OFF_MAGIC: usize = 0;
const OFF_VERSION: usize = 8;
const OFF_SLOT_BYTES: usize = 12;
const OFF_FINGERPRINT: usize = 16;
const OFF_CAPACITY: usize = 24;
const OFF_BLOCK_LEN: usize = 32;
const OFF_BLOCKS: usize = 40;
const OFF_DATA: usize = 48;
/// Offset of the checksum over bytes `0..OFF_HEADER_CHECKSUM`.
pub const OFF_HEADER_CHECKSUM: usize = 56;
/// Offsets of commit records A and B.
pub const COMMIT_OFFSETS: [usize; 2] = [64, 128];
/// Bytes of one commit record: seq, written, start, cursor, head checksum, checksum.
pub const COMMIT_BYTES: usize = 48;
/// Bytes of one block-table entry: base, len, checksum, entry checksum.
pub const ENTRY_BYTES: usize = 32;

fn get_u64(b: &[u8], off: usize) -> u64 {
    u64::from_le_bytes(b[off..off + 8].try_into().expect("8 bytes"))
}

fn put_u64(b: &mut [u8], off: usize, v: u64) {
    b[off..off + 8].copy_from_slice(&v.to_le_bytes());
}

fn get_u32(b: &[u8], off: usize) -> u32 {
    u32::from_le_bytes(b[off..off + 4].try_into().expect("4 bytes"))
}

/// Sizes and offsets of one file, all derived from capacity and block length.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Geometry {
    /// Transitions kept (the newest `capacity`).
    pub capacity: u64,
    /// Transitions per block.
    pub block_len: u64,
    /// Physical blocks: `ceil(capacity / block_len) + SPARE_BLOCKS`.
    pub blocks: u64,
    /// Physical slots: `blocks * block_len`.
    pub slots: u64,
    /// Byte offset of the slot array (a multiple of 4096).
    pub data_offset: u64,
    /// Total file length.
    pub file_len: u64,
}

impl Geometry {
    /// The geometry for `capacity` transitions in blocks of `block_len`.
    pub fn new(capacity: u64, block_len: u64) -> Result<Geometry, ReplayError> {
        if capacity == 0 {
            return Err(ReplayError::InvalidCapacity {
                capacity,
                reason: "a replay buffer must hold at least one transition",
            });
        }
        if capacity > MAX_CAPACITY {
            return Err(ReplayError::InvalidCapacity {
                capacity,
                reason: "above the supported maximum of 2^36 transitions",
            });
        }
        if block_len == 0 || block_len > capacity {
            return Err(ReplayError::InvalidBlockLen {
                block_len,
                capacity,
            });
        }
        let blocks = capacity.div_ceil(block_len) + SPARE_BLOCKS;
        let slots = blocks * block_len;
        let table = (blocks * ENTRY_BYTES as u64).next_multiple_of(HEADER_BYTES as u64);
        let data_offset = HEADER_BYTES as u64 + table;
        let file_len = data_offset + slots * SLOT_BYTES as u64;
        if usize::try_from(file_len).is_err() {
            return Err(ReplayError::InvalidCapacity {
                capacity,
                reason: "the file would not fit this machine's address space",
            });
        }
        Ok(Geometry {
            capacity,
            block_len,
            blocks,
            slots,
            data_offset,
            file_len,
        })
    }

    /// Byte offset of physical slot `slot`.
    pub fn slot_offset(&self, slot: u64) -> usize {
        (self.data_offset + slot * SLOT_BYTES as u64) as usize
    }

    /// Byte range of the transitions with sequence numbers `seq..seq + n`, which must lie
    /// inside one block.
    pub fn seq_bytes(&self, seq: u64, n: u64) -> std::ops::Range<usize> {
        let slot = seq % self.slots;
        debug_assert!(n <= self.block_len - slot % self.block_len);
        let start = self.slot_offset(slot);
        start..start + n as usize * SLOT_BYTES
    }

    /// Byte offset of the table entry of physical block `block`.
    pub fn entry_offset(&self, block: u64) -> usize {
        HEADER_BYTES + block as usize * ENTRY_BYTES
    }

    /// Physical block holding sequence number `seq`.
    pub fn block_of(&self, seq: u64) -> u64 {
        (seq % self.slots) / self.block_len
    }
}

/// Write the fixed part of the header (magic .. header checksum) for `g`.
pub fn encode_static(buf: &mut [u8], g: &Geometry) {
    buf[OFF_MAGIC..OFF_MAGIC + 8].copy_from_slice(&MAGIC);
    buf[OFF_VERSION..OFF_VERSION + 4].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
    buf[OFF_SLOT_BYTES..OFF_SLOT_BYTES + 4].copy_from_slice(&(SLOT_BYTES as u32).to_le_bytes());
    put_u64(buf, OFF_FINGERPRINT, schema_fingerprint());
    put_u64(buf, OFF_CAPACITY, g.capacity);
    put_u64(buf, OFF_BLOCK_LEN, g.block_len);
    put_u64(buf, OFF_BLOCKS, g.blocks);
    put_u64(buf, OFF_DATA, g.data_offset);
    seal_static(buf);
}

/// Recompute the header checksum over bytes `0..OFF_HEADER_CHECKSUM`.
pub fn seal_static(buf: &mut [u8]) {
    let c = checksum64(&buf[..OFF_HEADER_CHECKSUM]);
    put_u64(buf, OFF_HEADER_CHECKSUM, c);
}

/// What the fixed header says, once validated.
#[derive(Clone, Copy, Debug)]
pub struct StaticHeader {
    /// Format version.
    pub version: u32,
    /// Schema fingerprint of the writer (equal to ours once validated).
    pub fingerprint: u64,
    /// The geometry.
    pub geometry: Geometry,
}

/// Validate the first bytes of a file (`head` holds up to the first [`HEADER_BYTES`]) and
/// the file length. Checks, in order: magic, length of the header page, version, header
/// checksum, schema fingerprint, transition size, geometry, file length.
pub fn decode_static(path: &Path, head: &[u8], file_len: u64) -> Result<StaticHeader, ReplayError> {
    let magic_len = head.len().min(8);
    if head[..magic_len] != MAGIC[..magic_len] || magic_len < 8 {
        return Err(ReplayError::NotAReplayFile {
            path: path.to_path_buf(),
            found_magic: head[..magic_len].to_vec(),
        });
    }
    if head.len() < HEADER_BYTES {
        return Err(ReplayError::Truncated {
            path: path.to_path_buf(),
            expected_bytes: HEADER_BYTES as u64,
            found_bytes: file_len,
        });
    }
    let version = get_u32(head, OFF_VERSION);
    if version != FORMAT_VERSION {
        return Err(ReplayError::UnsupportedVersion {
            path: path.to_path_buf(),
            found: version,
            supported: FORMAT_VERSION,
        });
    }
    if checksum64(&head[..OFF_HEADER_CHECKSUM]) != get_u64(head, OFF_HEADER_CHECKSUM) {
        return Err(ReplayError::CorruptHeader {
            path: path.to_path_buf(),
            what: "the fixed header fails its checksum".to_string(),
        });
    }
    let fingerprint = get_u64(head, OFF_FINGERPRINT);
    if fingerprint != schema_fingerprint() {
        return Err(ReplayError::ForeignSchema {
            path: path.to_path_buf(),
            ours: schema_fingerprint(),
            theirs: fingerprint,
        });
    }
    let slot_bytes = get_u32(head, OFF_SLOT_BYTES);
    if slot_bytes as usize != SLOT_BYTES {
        return Err(ReplayError::TransitionSizeMismatch {
            path: path.to_path_buf(),
            ours: SLOT_BYTES as u64,
            theirs: slot_bytes as u64,
        });
    }
    let corrupt = |what: String| ReplayError::CorruptHeader {
        path: path.to_path_buf(),
        what,
    };
    let capacity = get_u64(head, OFF_CAPACITY);
    let block_len = get_u64(head, OFF_BLOCK_LEN);
    let geometry = Geometry::new(capacity, block_len)
        .map_err(|e| corrupt(format!("impossible geometry: {e}")))?;
    let (blocks, data_offset) = (get_u64(head, OFF_BLOCKS), get_u64(head, OFF_DATA));
    if blocks != geometry.blocks || data_offset != geometry.data_offset {
        return Err(corrupt(format!(
            "{blocks} blocks at data offset {data_offset} do not match capacity {capacity} in blocks of {block_len} (expected {} blocks at {})",
            geometry.blocks, geometry.data_offset
        )));
    }
    if file_len < geometry.file_len {
        return Err(ReplayError::Truncated {
            path: path.to_path_buf(),
            expected_bytes: geometry.file_len,
            found_bytes: file_len,
        });
    }
    if file_len > geometry.file_len {
        return Err(ReplayError::Oversized {
            path: path.to_path_buf(),
            expected_bytes: geometry.file_len,
            found_bytes: file_len,
        });
    }
    Ok(StaticHeader {
        version,
        fingerprint,
        geometry,
    })
}

/// A commit record: the state that the file promises is fully written.
///
/// The committed transitions are the sequence numbers `start..written`; sequence number
/// `s` lives in physical slot `s % slots`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Commit {
    /// Increases by one per commit; the valid record with the larger one is current.
    pub seq: u64,
    /// Transitions written so far (the next sequence number).
    pub written: u64,
    /// Oldest committed sequence number, `>= written - capacity`.
    pub start: u64,
    /// Physical slot of the next write, `written % slots` (stored for tools; checked).
    pub cursor: u64,
    /// FNV-1a 64 of the committed prefix of the block holding `written` (the head
    /// block): its first `written % block_len` slots. `FNV_OFFSET` when that is empty.
    pub head_checksum: u64,
}

impl Commit {
    /// The record of an empty file.
    pub fn empty(seq: u64) -> Commit {
        Commit {
            seq,
            written: 0,
            start: 0,
            cursor: 0,
            head_checksum: FNV_OFFSET,
        }
    }

    /// Encode with its checksum.
    pub fn encode(&self) -> [u8; COMMIT_BYTES] {
        let mut b = [0u8; COMMIT_BYTES];
        put_u64(&mut b, 0, self.seq);
        put_u64(&mut b, 8, self.written);
        put_u64(&mut b, 16, self.start);
        put_u64(&mut b, 24, self.cursor);
        put_u64(&mut b, 32, self.head_checksum);
        let c = checksum64(&b[..40]);
        put_u64(&mut b, 40, c);
        b
    }

    /// Decode a record, `None` when it fails its checksum or is inconsistent with `g`.
    pub fn decode(b: &[u8], g: &Geometry) -> Option<Commit> {
        if checksum64(&b[..40]) != get_u64(b, 40) {
            return None;
        }
        let c = Commit {
            seq: get_u64(b, 0),
            written: get_u64(b, 8),
            start: get_u64(b, 16),
            cursor: get_u64(b, 24),
            head_checksum: get_u64(b, 32),
        };
        let sane = c.start <= c.written
            && c.written - c.start <= g.capacity
            && c.cursor == c.written % g.slots
            && (!c.written.is_multiple_of(g.block_len) || c.head_checksum == FNV_OFFSET);
        sane.then_some(c)
    }
}

/// A block-table entry, written when a block is completed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BlockEntry {
    /// Sequence number of the block's first slot in the lap that completed it.
    pub base: u64,
    /// Slots covered by `checksum`: `block_len` (entries are only written for full blocks).
    pub len: u64,
    /// FNV-1a 64 of the block's `len` slots.
    pub checksum: u64,
}

impl BlockEntry {
    /// Encode the entry of physical block `block`, with a checksum binding it to the block.
    pub fn encode(&self, block: u64) -> [u8; ENTRY_BYTES] {
        let mut b = [0u8; ENTRY_BYTES];
        put_u64(&mut b, 0, self.base);
        put_u64(&mut b, 8, self.len);
        put_u64(&mut b, 16, self.checksum);
        let c = fnv1a(checksum64(&b[..24]), &block.to_le_bytes());
        put_u64(&mut b, 24, c);
        b
    }

    /// Decode the entry of physical block `block`, `None` when torn, zero or misplaced.
    pub fn decode(b: &[u8], block: u64) -> Option<BlockEntry> {
        if fnv1a(checksum64(&b[..24]), &block.to_le_bytes()) != get_u64(b, 24) {
            return None;
        }
        Some(BlockEntry {
            base: get_u64(b, 0),
            len: get_u64(b, 8),
            checksum: get_u64(b, 16),
        })
    }
}
