//! Room on disk before a run writes: the free space of the file system a path is on, and a
//! check that refuses with the sizes rather than failing halfway (or, through a sparse
//! memory map, with a bus error).

use std::path::Path;

use anyhow::{bail, Context, Result};
use hvacrl_learner::replay::human_bytes;

/// Bytes free to this user on the file system that holds `path` (or, when it does not
/// exist yet, its nearest existing ancestor).
pub fn free_bytes(path: &Path) -> Result<u64> {
    let mut p = path;
    let abs;
    if p.is_relative() {
        abs = std::env::current_dir()
            .context("reading the current directory")?
            .join(p);
        p = &abs;
    }
    let existing = p
        .ancestors()
        .find(|a| a.exists())
        .unwrap_or_else(|| Path::new("/"));
    let c = std::ffi::CString::new(existing.as_os_str().as_encoded_bytes())
        .with_context(|| format!("{}: a path with a NUL byte", existing.display()))?;
    let mut st = std::mem::MaybeUninit::<libc::statvfs>::zeroed();
    // SAFETY: `c` is a valid NUL-terminated path and `st` a writable statvfs buffer.
    let rc = unsafe { libc::statvfs(c.as_ptr(), st.as_mut_ptr()) };
    if rc != 0 {
        return Err(std::io::Error::last_os_error())
            .with_context(|| format!("reading the free space of {}", existing.display()));
    }
    // SAFETY: statvfs returned 0, so it filled the buffer.
    let st = unsafe { st.assume_init() };
    #[allow(clippy::useless_conversion)] // c_ulong is u32 on 32-bit targets
    Ok(u64::from(st.f_bavail).saturating_mul(u64::from(st.f_frsize)))
}

/// The disk blocks a file takes now (0 when it does not exist): what removing it frees.
pub fn allocated_bytes(path: &Path) -> u64 {
    use std::os::unix::fs::MetadataExt;
    std::fs::metadata(path).map_or(0, |m| m.blocks() * 512)
}

/// What a run will write, item by item (name, bytes), and what it frees first.
#[derive(Debug, Default)]
pub struct Plan {
    items: Vec<(String, u64)>,
    freed: u64,
}

impl Plan {
    /// `bytes` more for `what`.
    pub fn need(&mut self, what: impl Into<String>, bytes: u64) {
        self.items.push((what.into(), bytes));
    }

    /// `bytes` the run removes before writing (replay files it replaces).
    pub fn frees(&mut self, bytes: u64) {
        self.freed += bytes;
    }

    /// Total bytes asked for.
    pub fn total(&self) -> u64 {
        self.items.iter().map(|(_, b)| b).sum()
    }

    /// Refuse unless the file system of `dir` has room for the plan.
    pub fn check(&self, dir: &Path) -> Result<()> {
        let free = free_bytes(dir)?;
        self.check_against(dir, free)
    }

    fn check_against(&self, dir: &Path, free: u64) -> Result<()> {
        let need = self.total();
        if need <= free.saturating_add(self.freed) {
            return Ok(());
        }
        let parts = self
            .items
            .iter()
            .map(|(w, b)| format!("{w} {}", human_bytes(*b)))
            .collect::<Vec<_>>()
            .join(", ");
        bail!(
            "{}: not enough disk space for this run: it writes {} ({parts}){}, and the file system has {} free; free some space, lower [dqn] buffer_size, or point [data] output_dir elsewhere. Nothing but the run's lock files was written.",
            dir.display(),
            human_bytes(need),
            if self.freed > 0 {
                format!(" after replacing {} of earlier replay files", human_bytes(self.freed))
            } else {
                String::new()
            },
            human_bytes(free)
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plan_larger_than_the_free_space_is_refused_with_its_sizes() {
        let mut p = Plan::default();
        p.need("replay masked-dqn seed 0", 100 << 20);
        p.need("checkpoints", 10 << 20);
        let dir = Path::new("runs/x");
        let err = p.check_against(dir, 50 << 20).expect_err("too big");
        let m = format!("{err:#}");
        assert!(m.contains("110.0 MiB"), "{m}");
        assert!(m.contains("replay masked-dqn seed 0 100.0 MiB"), "{m}");
        assert!(m.contains("50.0 MiB free"), "{m}");
        p.check_against(dir, 110 << 20).expect("fits exactly");
        // What it replaces counts as free.
        p.frees(60 << 20);
        p.check_against(dir, 50 << 20)
            .expect("fits after the old replay goes");
    }

    #[test]
    fn free_space_is_read_for_paths_that_do_not_exist_yet() {
        let free = free_bytes(Path::new("surely/not/here/yet")).expect("statvfs of an ancestor");
        assert!(free > 0);
    }
}
