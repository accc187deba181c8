//! The replay buffer: a memory-mapped ring file of [`Transition`]s that a learner killed
//! at any instant restarts from, with no corrupted sample.
//!
//! ```no_run
//! use hvacrl_learner::replay::ReplayFile;
//! use hvacrl_schema::{Rng, Transition};
//!
//! let mut replay = ReplayFile::create("run-7.replay", 100_000)?;
//! replay.push(&Transition::zeroed())?;
//! drop(replay);
//! // ... the learner is killed and restarted ...
//! let (replay, report) = ReplayFile::open("run-7.replay")?;
//! assert_eq!(report.discarded, 0);
//! let mut batch = Vec::new();
//! replay.sample_uniform(&mut Rng::seed_from_u64(1), 64, &mut batch);
//! # Ok::<(), hvacrl_learner::replay::ReplayError>(())
//! ```
//!
//! # File layout
//!
//! Integers of the header and the block table are little-endian; slots hold the native
//! `#[repr(C)]` bytes of `Transition` (the schema fingerprint pins their layout).
//!
//! | bytes | content |
//! | --- | --- |
//! | `0..8` | magic `b"HVACRLRB"` |
//! | `8..12`, `12..16` | format version (1), `size_of::<Transition>()` (1,120) |
//! | `16..24` | schema fingerprint ([`hvacrl_schema::schema_fingerprint`]) |
//! | `24..32`, `32..40` | capacity `C`, block length `B` (transitions; default 256) |
//! | `40..48`, `48..56` | physical blocks `N = ceil(C / B) + 3`, byte offset of the slot array |
//! | `56..64` | FNV-1a 64 ([`hvacrl_schema::checksum64`]) of bytes `0..56` |
//! | `64..112`, `128..176` | commit records A and B: `seq`, `written`, `start`, `cursor`, head-block checksum, record checksum |
//! | `176..4096` | zero |
//! | `4096..` | block table, `N` entries of 32 bytes (`base`, `len`, checksum, entry checksum), padded to a 4096 multiple |
//! | slot array | `N * B` slots of 1,120 bytes (page-aligned, so 8-byte aligned) |
//!
//! Transitions get consecutive *sequence numbers*; number `s` lives in physical slot
//! `s % (N * B)`. A commit record promises that numbers `start..written` are fully written
//! (`written - start <= C`, normally `start = max(0, written - C)`), so the buffer holds the
//! newest `C` transitions. The ring has three blocks more than `C` needs: the block being
//! written, and two blocks of slack so that no write ever touches a slot that either
//! commit record still claims.
//!
//! Checksums: a *completed* block (all `B` slots of one lap written) has a table entry
//! `{base: its first sequence number in that lap, len: B, checksum}`; the *head* block,
//! the one holding `written`, is partly written and its committed prefix (the first
//! `written % B` slots) is covered by the head checksum inside the commit record. All
//! checksums are FNV-1a 64, the function of [`hvacrl_schema::checksum64`].
//!
//! # Write order and crash safety
//!
//! [`ReplayFile::push_slice`] writes in chunks that never cross a block boundary, and per
//! chunk: (1) the slot bytes; (2) if the chunk completes its block, that block's table
//! entry; (3) a new commit record, with `seq + 1`, into the *older* of the two record
//! slots. A full fence (`atomic::fence(SeqCst)`, which also stops the compiler from
//! reordering the stores) separates the steps. A `SIGKILL` loses no store that the
//! process made to a shared mapping (the pages live in the kernel's page cache), so after
//! a kill the file holds exactly the stores made up to some point of that sequence:
//!
//! - killed in (1) or (2): the newest commit record is intact and claims only slots that
//!   were written before it; the slots being written belong to sequence numbers at least
//!   `C + 2B` older than `written`, which no record claims (that is what the spare blocks
//!   are for); the table entry being written belongs to the head block, whose entry is
//!   never read (the commit record covers it). Reopening yields the previous commit.
//! - killed in (3): the record being written fails its checksum; the other one, one
//!   commit older, is intact, and by the same slack argument everything it claims
//!   (including its head prefix, which later writes only extend) is untouched.
//!
//! So a kill never costs more than the uncommitted chunk, and never repairs anything.
//! For power loss (the page cache itself lost, pages written back in any order) set
//! [`ReplayFile::set_sync_every_commit`]: each commit then `msync`s the slots and table
//! before writing the record, and the record after; otherwise call [`ReplayFile::flush`]
//! when a durable point is wanted.
//!
//! # Opening and repair
//!
//! [`ReplayFile::open`] checks magic, version, header checksum, schema fingerprint,
//! transition size, geometry and file length, and refuses the file on any mismatch with
//! a [`ReplayError`] naming the file and what was expected. It then takes the valid
//! commit record with the larger `seq` (refusing the file if neither is valid) and
//! re-verifies every block that holds committed transitions: the head prefix against the
//! record, each completed block against its table entry (entry checksum, `base`, and the
//! checksum over all `B` slots). A block that fails (only possible when the file was
//! damaged by something other than a crash of the writer: a flipped bit, a foreign write)
//! is **rolled back, not trusted**: the kept transitions are the newest contiguous run of
//! verified blocks. Failed blocks at the newest end lower `written` to their start, and
//! the first failed block below a verified one raises `start` past it. The
//! [`OpenReport`] says how many transitions were kept and discarded and how many blocks
//! failed; `open` writes the repaired state as a new commit record, [`check`] only
//! reports it. Opening reads every committed byte once (about a second per gigabyte).
//!
//! # Sampling
//!
//! [`ReplayFile::sample_uniform`] draws committed transitions uniformly with
//! replacement. [`PrioritizedSampler`] (proportional prioritised replay, sum-tree, with
//! `alpha`/`beta` importance weights) works over the sequence numbers of a file.
//!
//! # Concurrency
//!
//! One writer per file: `open` and `create` take an exclusive `flock`, [`check`] a
//! shared one, so a second learner or a check on a file being written is refused with
//! [`ReplayError::Locked`]. The lock dies with the process, so a killed learner's file
//! reopens at once. Truncating the file under a live mapping from outside is out of
//! contract (the process would get `SIGBUS`).

mod error;
pub mod layout;
mod pod;
mod prioritized;
#[cfg(test)]
mod tests;

use std::fs::{File, OpenOptions, TryLockError};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::atomic::{fence, Ordering};

use memmap2::{Mmap, MmapMut};
use serde::Serialize;

use hvacrl_schema::{Rng, Transition};

pub use error::ReplayError;
use layout::{
    decode_static, encode_static, fnv1a, BlockEntry, Commit, Geometry, COMMIT_BYTES,
    COMMIT_OFFSETS, DEFAULT_BLOCK_LEN, ENTRY_BYTES, FNV_OFFSET, HEADER_BYTES, SLOT_BYTES,
};
pub use prioritized::{PrioritizedSample, PrioritizedSampler};

/// What [`ReplayFile::open`] found and did.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct OpenReport {
    /// Committed transitions kept.
    pub kept: u64,
    /// Committed transitions dropped because their block failed its checksum.
    pub discarded: u64,
    /// Blocks that failed their checksum and were rolled back.
    pub blocks_repaired: u64,
    /// Commit records that passed their checksum (2 normally; 1 after a kill during a
    /// record write or damage to one record, in which case the other one was used).
    pub commit_records_valid: u8,
    /// Whether `open` wrote a new commit record to persist a repair or replace a bad record.
    pub rewrote_commit: bool,
}

impl OpenReport {
    /// No block failed and both commit records were valid.
    pub fn is_clean(&self) -> bool {
        self.blocks_repaired == 0 && self.commit_records_valid == 2
    }
}

/// The result of [`check`]: the header and what [`ReplayFile::open`] would keep.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct CheckReport {
    /// The file.
    pub path: PathBuf,
    /// File length in bytes.
    pub file_bytes: u64,
    /// Format version.
    pub format_version: u32,
    /// Schema fingerprint (equal to this build's, else `check` fails).
    pub schema_fingerprint: u64,
    /// Bytes per transition.
    pub transition_bytes: u64,
    /// Capacity in transitions.
    pub capacity: u64,
    /// Transitions per block.
    pub block_len: u64,
    /// Physical blocks (capacity blocks plus 3 spare).
    pub blocks: u64,
    /// Sequence number of the commit record in use.
    pub commit_seq: u64,
    /// Commit records that passed their checksum (0..=2; 2 normally).
    pub commit_records_valid: u8,
    /// Transitions written over the file's life, after the repair `open` would make.
    pub total_written: u64,
    /// Committed transitions that verify and would be kept.
    pub kept: u64,
    /// Committed transitions in blocks that fail their checksum (dropped by `open`).
    pub discarded: u64,
    /// Blocks that fail their checksum.
    pub blocks_failed: u64,
}

impl CheckReport {
    /// Nothing to repair.
    pub fn is_clean(&self) -> bool {
        self.blocks_failed == 0 && self.commit_records_valid == 2
    }
}

impl std::fmt::Display for CheckReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "{}: hvacrl replay file, format v{}, schema {:#018x}, {} bytes",
            self.path.display(),
            self.format_version,
            self.schema_fingerprint,
            self.file_bytes
        )?;
        writeln!(
            f,
            "  capacity {} transitions of {} bytes, {} blocks of {}",
            self.capacity, self.transition_bytes, self.blocks, self.block_len
        )?;
        writeln!(
            f,
            "  {} transitions kept of {} written (commit #{}, {}/2 commit records valid)",
            self.kept, self.total_written, self.commit_seq, self.commit_records_valid
        )?;
        if self.is_clean() {
            write!(f, "  ok: every committed block verifies")
        } else if self.blocks_failed == 0 {
            write!(
                f,
                "  ok: every committed block verifies; one commit record is bad and will be rewritten on open"
            )
        } else {
            write!(
                f,
                "  DAMAGED: {} block(s) fail their checksum; open will discard {} transition(s)",
                self.blocks_failed, self.discarded
            )
        }
    }
}

/// A memory-mapped replay ring file, open for writing (see the module docs).
pub struct ReplayFile {
    path: PathBuf,
    /// Holds the exclusive lock for as long as the mapping lives.
    _file: File,
    map: MmapMut,
    geo: Geometry,
    /// The last commit record written (or recovered).
    commit: Commit,
    /// Index (0 = A, 1 = B) of the record slot the next commit goes to.
    next_record: usize,
    sync_every_commit: bool,
}

impl std::fmt::Debug for ReplayFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReplayFile")
            .field("path", &self.path)
            .field("capacity", &self.geo.capacity)
            .field("block_len", &self.geo.block_len)
            .field("start", &self.commit.start)
            .field("written", &self.commit.written)
            .finish()
    }
}

fn io_err<'a>(path: &'a Path, op: &'static str) -> impl FnOnce(std::io::Error) -> ReplayError + 'a {
    move |source| ReplayError::Io {
        path: path.to_path_buf(),
        op,
        source,
    }
}

/// Take the file lock (`exclusive` for a writer, shared for a check).
fn lock(file: &File, path: &Path, exclusive: bool) -> Result<(), ReplayError> {
    let r = if exclusive {
        file.try_lock()
    } else {
        file.try_lock_shared()
    };
    match r {
        Ok(()) => Ok(()),
        Err(TryLockError::WouldBlock) => Err(ReplayError::Locked {
            path: path.to_path_buf(),
        }),
        Err(TryLockError::Error(e)) => Err(io_err(path, "lock")(e)),
    }
}

/// Read the header page (or as much of it as the file has) and validate it.
fn read_header(file: &mut File, path: &Path) -> Result<layout::StaticHeader, ReplayError> {
    let file_len = file.metadata().map_err(io_err(path, "stat"))?.len();
    let mut head = Vec::with_capacity(HEADER_BYTES);
    file.take(HEADER_BYTES as u64)
        .read_to_end(&mut head)
        .map_err(io_err(path, "read header"))?;
    decode_static(path, &head, file_len)
}

/// What verification of a mapped file found.
struct Recovery {
    /// The state to continue from (repairs applied; `seq` is the chosen record's).
    commit: Commit,
    /// Record slot of the chosen record.
    chosen: usize,
    records_valid: u8,
    blocks_failed: u64,
    discarded: u64,
}

/// Choose the commit record and verify every committed block (module docs, "Opening and
/// repair"). Reads only.
fn recover(bytes: &[u8], geo: &Geometry, path: &Path) -> Result<Recovery, ReplayError> {
    let records: Vec<(usize, Commit)> = COMMIT_OFFSETS
        .iter()
        .enumerate()
        .filter_map(|(i, &off)| {
            Commit::decode(&bytes[off..off + COMMIT_BYTES], geo).map(|c| (i, c))
        })
        .collect();
    let Some(&(chosen, c)) = records
        .iter()
        .max_by_key(|(i, c)| (c.seq, std::cmp::Reverse(*i)))
    else {
        return Err(ReplayError::CorruptHeader {
            path: path.to_path_buf(),
            what: "both commit records fail their checksum".to_string(),
        });
    };
    let b = geo.block_len;
    let (mut start, mut written) = (c.start, c.written);
    let mut failed = 0u64;
    // While true, failed blocks are cut off the newest end by lowering `written`.
    let mut at_newest_end = true;

    // The head block's committed prefix.
    let head_start = written - written % b;
    if written > head_start && written > start {
        let prefix = &bytes[geo.seq_bytes(head_start, written - head_start)];
        if fnv1a(FNV_OFFSET, prefix) == c.head_checksum {
            at_newest_end = false;
        } else {
            failed += 1;
            written = head_start;
        }
    }
    // Completed blocks, newest first, while they overlap start..written.
    let mut top = written - written % b;
    while top > start {
        let base = top - b;
        top = base;
        let block = geo.block_of(base);
        let off = geo.entry_offset(block);
        let ok = BlockEntry::decode(&bytes[off..off + ENTRY_BYTES], block).is_some_and(|e| {
            e.base == base
                && e.len == b
                && fnv1a(FNV_OFFSET, &bytes[geo.seq_bytes(base, b)]) == e.checksum
        });
        if ok {
            at_newest_end = false;
        } else {
            failed += 1;
            if at_newest_end {
                written = base;
            } else {
                start = start.max(base + b);
                break;
            }
        }
    }
    start = start.min(written);
    let mut commit = c;
    if written != c.written || start != c.start {
        commit.written = written;
        commit.start = start;
        commit.cursor = written % geo.slots;
        // Only whole blocks are ever cut, so a changed head prefix is empty.
        if written != c.written {
            commit.head_checksum = FNV_OFFSET;
        }
    }
    Ok(Recovery {
        commit,
        chosen,
        records_valid: records.len() as u8,
        blocks_failed: failed,
        discarded: (c.written - c.start) - (written - start),
    })
}

/// Reserve `len` bytes of disk for `file` (`posix_fallocate`; glibc writes zeros where the
/// file system has no fallocate).
fn allocate(file: &File, len: u64) -> std::io::Result<()> {
    use std::os::fd::AsRawFd;
    let len = libc::off_t::try_from(len)
        .map_err(|_| std::io::Error::new(std::io::ErrorKind::InvalidInput, "file too large"))?;
    // SAFETY: the descriptor is open for writing and owned by `file` for the whole call.
    let rc = unsafe { libc::posix_fallocate(file.as_raw_fd(), 0, len) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::from_raw_os_error(rc))
    }
}

/// The length of a replay file for `capacity` transitions (default block length): what
/// creating it allocates on disk.
pub fn file_bytes(capacity: u64) -> Result<u64, ReplayError> {
    Ok(Geometry::new(capacity, DEFAULT_BLOCK_LEN.min(capacity.max(1)))?.file_len)
}

/// `1.5 GiB`, `109.2 MiB`, `512 B`.
pub fn human_bytes(b: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = b as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < UNITS.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{b} B")
    } else {
        format!("{v:.1} {}", UNITS[u])
    }
}

/// Verify a replay file without changing it: what [`ReplayFile::open`] would keep.
///
/// Takes a shared lock, so it is refused ([`ReplayError::Locked`]) while a writer has the
/// file open. Errors are those of `open`.
pub fn check(path: impl AsRef<Path>) -> Result<CheckReport, ReplayError> {
    let path = path.as_ref();
    let mut file = File::open(path).map_err(io_err(path, "open"))?;
    lock(&file, path, false)?;
    let header = read_header(&mut file, path)?;
    let geo = header.geometry;
    // SAFETY: the file's length was checked against its header; the shared lock keeps
    // cooperating writers (which take an exclusive lock) out while the map lives, so the
    // mapped bytes do not change under the `&[u8]` view; truncation by a non-cooperating
    // program is out of contract (module docs).
    let map = unsafe { Mmap::map(&file) }.map_err(io_err(path, "map"))?;
    let r = recover(&map, &geo, path)?;
    Ok(CheckReport {
        path: path.to_path_buf(),
        file_bytes: geo.file_len,
        format_version: header.version,
        schema_fingerprint: header.fingerprint,
        transition_bytes: SLOT_BYTES as u64,
        capacity: geo.capacity,
        block_len: geo.block_len,
        blocks: geo.blocks,
        commit_seq: r.commit.seq,
        commit_records_valid: r.records_valid,
        total_written: r.commit.written,
        kept: r.commit.written - r.commit.start,
        discarded: r.discarded,
        blocks_failed: r.blocks_failed,
    })
}

impl ReplayFile {
    /// Create a new replay file for `capacity` transitions (blocks of
    /// `min(256, capacity)`). Refuses an existing file ([`ReplayError::Exists`]).
    pub fn create(path: impl AsRef<Path>, capacity: u64) -> Result<Self, ReplayError> {
        Self::create_with_block_len(path, capacity, DEFAULT_BLOCK_LEN.min(capacity.max(1)))
    }

    /// [`ReplayFile::create`] with an explicit block length (transitions per checksummed
    /// block, `1..=capacity`). Smaller blocks lose less to a damaged byte and make the
    /// ring's spare space (3 blocks) smaller; larger blocks mean fewer table entries.
    pub fn create_with_block_len(
        path: impl AsRef<Path>,
        capacity: u64,
        block_len: u64,
    ) -> Result<Self, ReplayError> {
        let path = path.as_ref();
        let geo = Geometry::new(capacity, block_len)?;
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .open(path)
            .map_err(|e| {
                if e.kind() == std::io::ErrorKind::AlreadyExists {
                    ReplayError::Exists {
                        path: path.to_path_buf(),
                    }
                } else {
                    io_err(path, "create")(e)
                }
            })?;
        lock(&file, path, true)?;
        file.set_len(geo.file_len).map_err(io_err(path, "resize"))?;
        // Allocate every block now: a sparse file's first write into a hole on a full disk
        // is a SIGBUS through the mapping, with no error to report.
        if let Err(source) = allocate(&file, geo.file_len) {
            let _ = std::fs::remove_file(path);
            return Err(ReplayError::NoSpace {
                path: path.to_path_buf(),
                bytes: geo.file_len,
                capacity,
                source,
            });
        }
        // SAFETY: we just created the file with `create_new` and hold its exclusive lock,
        // so no cooperating process maps it; its length is the geometry's, which every
        // offset used below stays within; outside truncation is out of contract.
        let mut map = unsafe { MmapMut::map_mut(&file) }.map_err(io_err(path, "map"))?;
        encode_static(&mut map[..HEADER_BYTES], &geo);
        // Both records valid from the start (B older), so a damaged record is always
        // visible as `commit_records_valid < 2`.
        map[COMMIT_OFFSETS[1]..COMMIT_OFFSETS[1] + COMMIT_BYTES]
            .copy_from_slice(&Commit::empty(0).encode());
        map[COMMIT_OFFSETS[0]..COMMIT_OFFSETS[0] + COMMIT_BYTES]
            .copy_from_slice(&Commit::empty(1).encode());
        map.flush().map_err(io_err(path, "flush"))?;
        Ok(ReplayFile {
            path: path.to_path_buf(),
            _file: file,
            map,
            geo,
            commit: Commit::empty(1),
            next_record: 1,
            sync_every_commit: false,
        })
    }

    /// Open `path` if it exists (its capacity must equal `capacity`), else create it.
    /// Returns the open report, or `None` when the file was created.
    pub fn create_or_open(
        path: impl AsRef<Path>,
        capacity: u64,
    ) -> Result<(Self, Option<OpenReport>), ReplayError> {
        let path = path.as_ref();
        match Self::create(path, capacity) {
            Ok(f) => Ok((f, None)),
            Err(ReplayError::Exists { .. }) => {
                let (f, report) = Self::open(path)?;
                if f.capacity() != capacity {
                    return Err(ReplayError::CapacityMismatch {
                        path: path.to_path_buf(),
                        requested: capacity,
                        found: f.capacity(),
                    });
                }
                Ok((f, Some(report)))
            }
            Err(e) => Err(e),
        }
    }

    /// Open an existing replay file for writing, verifying and if need be repairing it
    /// (module docs, "Opening and repair").
    pub fn open(path: impl AsRef<Path>) -> Result<(Self, OpenReport), ReplayError> {
        let path = path.as_ref();
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .open(path)
            .map_err(io_err(path, "open"))?;
        lock(&file, path, true)?;
        let geo = read_header(&mut file, path)?.geometry;
        // SAFETY: the file's length was checked against its header, so every offset used
        // stays in the map; we hold the exclusive lock, so no cooperating process writes
        // it meanwhile; outside truncation is out of contract (module docs).
        let map = unsafe { MmapMut::map_mut(&file) }.map_err(io_err(path, "map"))?;
        let r = recover(&map, &geo, path)?;
        let mut replay = ReplayFile {
            path: path.to_path_buf(),
            _file: file,
            map,
            geo,
            commit: r.commit,
            next_record: 1 - r.chosen,
            sync_every_commit: false,
        };
        let rewrite = r.blocks_failed > 0 || r.records_valid < 2;
        if rewrite {
            let mut c = r.commit;
            c.seq += 1;
            replay.write_commit(c);
            replay.flush()?;
        }
        let report = OpenReport {
            kept: replay.len() as u64,
            discarded: r.discarded,
            blocks_repaired: r.blocks_failed,
            commit_records_valid: r.records_valid,
            rewrote_commit: rewrite,
        };
        Ok((replay, report))
    }

    /// With `true`, every commit `msync`s the slots and table it wrote before writing the
    /// commit record, and the record after it: safe against power loss, much slower.
    /// The default (`false`) is safe against the process being killed.
    pub fn set_sync_every_commit(&mut self, on: bool) {
        self.sync_every_commit = on;
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Transitions held (the newest `min(total_written, capacity)`, less any repaired).
    pub fn len(&self) -> usize {
        (self.commit.written - self.commit.start) as usize
    }

    /// Whether no transition is held.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Capacity in transitions.
    pub fn capacity(&self) -> u64 {
        self.geo.capacity
    }

    /// Transitions per checksummed block.
    pub fn block_len(&self) -> u64 {
        self.geo.block_len
    }

    /// Transitions pushed over the file's life (the next sequence number). Monotonic,
    /// except that a repair on open can lower it by the transitions it discards.
    pub fn total_written(&self) -> u64 {
        self.commit.written
    }

    /// Sequence numbers held: `oldest..total_written()`.
    pub fn seq_range(&self) -> std::ops::Range<u64> {
        self.commit.start..self.commit.written
    }

    /// The `i`-th oldest transition held. Panics if `i >= len()`.
    pub fn get(&self, i: usize) -> Transition {
        assert!(
            i < self.len(),
            "replay index {i} out of range (len {})",
            self.len()
        );
        self.slot(self.commit.start + i as u64)
    }

    /// The transition with sequence number `seq`, if it is still held.
    pub fn get_seq(&self, seq: u64) -> Option<Transition> {
        self.seq_range().contains(&seq).then(|| self.slot(seq))
    }

    /// The transitions held, oldest first.
    pub fn iter(&self) -> impl ExactSizeIterator<Item = Transition> + '_ {
        (0..self.len()).map(|i| self.get(i))
    }

    fn slot(&self, seq: u64) -> Transition {
        pod::as_transitions(&self.map[self.geo.seq_bytes(seq, 1)])[0]
    }

    /// Replace `out` with `batch` transitions drawn uniformly, with replacement, from the
    /// ones held. Leaves `out` empty when the buffer is.
    pub fn sample_uniform(&self, rng: &mut Rng, batch: usize, out: &mut Vec<Transition>) {
        out.clear();
        let n = self.len() as u64;
        if n == 0 {
            return;
        }
        out.extend((0..batch).map(|_| self.slot(self.commit.start + rng.below(n))));
    }

    /// Append one transition and commit it.
    pub fn push(&mut self, t: &Transition) -> Result<(), ReplayError> {
        self.push_slice(std::slice::from_ref(t))
    }

    /// Append transitions in order, oldest first. One commit per block the batch touches
    /// (a batch inside one block is one commit); the newest `capacity` are kept.
    pub fn push_slice(&mut self, ts: &[Transition]) -> Result<(), ReplayError> {
        let mut rest = ts;
        while !rest.is_empty() {
            let room = (self.geo.block_len - self.commit.written % self.geo.block_len) as usize;
            let (chunk, tail) = rest.split_at(room.min(rest.len()));
            self.write_chunk(chunk)?;
            rest = tail;
        }
        Ok(())
    }

    /// Write a chunk that stays inside the head block, then commit it (module docs,
    /// "Write order and crash safety").
    fn write_chunk(&mut self, chunk: &[Transition]) -> Result<(), ReplayError> {
        let geo = self.geo;
        let b = geo.block_len;
        let w = self.commit.written;
        let prefix = w % b;
        let n = chunk.len() as u64;
        debug_assert!(n >= 1 && prefix + n <= b);

        // (1) The slots. They held sequence numbers `slots` older than these, which is
        // at least `capacity + 3 * block_len - block_len` older: claimed by no record.
        let bytes = pod::as_bytes(chunk);
        let range = geo.seq_bytes(w, n);
        self.map[range.clone()].copy_from_slice(bytes);
        let running = fnv1a(
            if prefix == 0 {
                FNV_OFFSET
            } else {
                self.commit.head_checksum
            },
            bytes,
        );
        fence(Ordering::SeqCst);

        // (2) A completed block gets its table entry.
        let new_w = w + n;
        let head_checksum = if new_w.is_multiple_of(b) {
            let block = geo.block_of(w);
            let entry = BlockEntry {
                base: w - prefix,
                len: b,
                checksum: running,
            }
            .encode(block);
            let off = geo.entry_offset(block);
            self.map[off..off + ENTRY_BYTES].copy_from_slice(&entry);
            if self.sync_every_commit {
                self.map
                    .flush_range(off, ENTRY_BYTES)
                    .map_err(io_err(&self.path, "flush"))?;
            }
            FNV_OFFSET
        } else {
            running
        };
        if self.sync_every_commit {
            self.map
                .flush_range(range.start, range.len())
                .map_err(io_err(&self.path, "flush"))?;
        }
        fence(Ordering::SeqCst);

        // (3) The commit record, into the older slot.
        let c = Commit {
            seq: self.commit.seq + 1,
            written: new_w,
            start: self.commit.start.max(new_w.saturating_sub(geo.capacity)),
            cursor: new_w % geo.slots,
            head_checksum,
        };
        self.write_commit(c);
        fence(Ordering::SeqCst);
        if self.sync_every_commit {
            self.map
                .flush_range(0, HEADER_BYTES)
                .map_err(io_err(&self.path, "flush"))?;
        }
        Ok(())
    }

    /// Write `c` into the next record slot and make it current.
    fn write_commit(&mut self, c: Commit) {
        let off = COMMIT_OFFSETS[self.next_record];
        self.map[off..off + COMMIT_BYTES].copy_from_slice(&c.encode());
        self.next_record = 1 - self.next_record;
        self.commit = c;
    }

    /// `msync` the whole map: everything committed so far survives power loss.
    pub fn flush(&self) -> Result<(), ReplayError> {
        self.map.flush().map_err(io_err(&self.path, "flush"))
    }
}
