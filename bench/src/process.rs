//! Process helpers shared by `hvacrl bench soak` and the whole-process tests.

/// Whether process `pid` runs (or sleeps): a zombie has exited and does not count.
pub fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| {
            !s.rsplit(')')
                .next()
                .unwrap_or("")
                .trim_start()
                .starts_with('Z')
        })
        .unwrap_or(false)
}
