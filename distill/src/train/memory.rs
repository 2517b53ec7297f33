//! The process's peak resident memory, for benchmarks and stage metrics (issue 15: peak memory
//! must follow the work, and be visible where the work is measured).

/// The process's peak resident set size in MiB (`VmHWM` of `/proc/self/status`); `None` where
/// there is no such file.
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// Resets the peak to the current resident set, so the next [`peak_rss_mib`] is the peak of
/// what ran in between (Linux ≥ 4.0, `/proc/self/clear_refs`; elsewhere a no-op).
pub fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// Hands the heap's free memory back to the operating system (glibc's `malloc_trim`; a no-op
/// elsewhere). Why: glibc returns freed memory only from the top of each arena, so what the
/// grounding phase's shard threads freed stayed resident, fragmented, under the imitation
/// phase that follows: S1 on the demo peaked at 417 MiB where either phase alone peaks at
/// ~260–300 (issue 15). Called once a phase ends, never in a hot loop: the pages it returns
/// must be faulted in again by the next allocation that reuses them.
pub fn release_free_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only walks glibc's own arenas; any argument is valid.
    unsafe {
        libc::malloc_trim(0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_peak_covers_memory_touched_since_the_reset() {
        let Some(before) = peak_rss_mib() else {
            eprintln!("skipped: no /proc/self/status here");
            return;
        };
        reset_peak_rss();
        // 64 MiB, every page written so it is resident.
        let block = vec![1u8; 64 << 20];
        let peak = peak_rss_mib().unwrap();
        assert!(
            peak >= 64.0,
            "peak {peak} MiB after touching 64 MiB (before: {before})"
        );
        drop(block);
    }
}
