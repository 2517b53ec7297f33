//! The process's peak resident memory, for benchmarks and stage metrics (issue 15: peak memory
//! must follow the work, and be visible where the work is measured), and the allocator that
//! backs large allocations with huge pages.

use std::alloc::{GlobalAlloc, Layout, System};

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

/// The system allocator, asking the kernel to back large allocations with transparent huge
/// pages (`madvise(MADV_HUGEPAGE)` on the whole 2 MiB pages inside each one).
///
/// Why: a training step allocates gradients and products it then writes in full, many of them
/// fresh pages (glibc maps every allocation above 32 MiB on its own, and returns freed arena
/// tops), and the kernel faults them in 4 KiB at a time. In a paper-l iteration on two threads
/// those faults were ~90 k per iteration and ~6 % of the time (perf: `post_alloc_hook`,
/// `do_user_addr_fault`), most of them the word table's 154 MB gradient summed over shards and
/// the backward products' outputs. A 2 MiB page is one fault for 512 of them. Where huge pages
/// are off (`/sys/kernel/mm/transparent_hugepage/enabled` = `never`) the advice changes nothing;
/// what is computed never depends on it.
///
/// The executable installs it (`#[global_allocator]` in `icod`'s `main.rs`).
pub struct HugePageAllocator;

/// The size of a transparent huge page on x86-64.
const HUGE_PAGE: usize = 2 << 20;

/// Allocations from this size get the advice: they hold at least one whole aligned huge page.
/// Smaller ones are most allocations, and a system call each would cost more than it saves.
pub const ADVISED_FROM: usize = 2 * HUGE_PAGE;

/// Advises the kernel to back the whole huge pages inside `[ptr, ptr + len)` with huge pages.
/// Returns whether it asked (and the kernel accepted): `len` under [`ADVISED_FROM`] is left
/// alone.
pub fn advise_huge_pages(ptr: *mut u8, len: usize) -> bool {
    if ptr.is_null() || len < ADVISED_FROM {
        return false;
    }
    let start = (ptr as usize).next_multiple_of(HUGE_PAGE);
    let end = (ptr as usize + len) / HUGE_PAGE * HUGE_PAGE;
    #[cfg(target_os = "linux")]
    if end > start {
        // SAFETY: `[start, end)` lies inside an allocation the caller owns; MADV_HUGEPAGE only
        // sets a flag on the mapping, the memory's contents and validity are unchanged.
        return unsafe {
            libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE) == 0
        };
    }
    let _ = (start, end);
    false
}

// SAFETY: every call is `System`'s; the advice afterwards changes no byte the caller sees.
unsafe impl GlobalAlloc for HugePageAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let ptr = unsafe { System.alloc(layout) };
        advise_huge_pages(ptr, layout.size());
        ptr
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let ptr = unsafe { System.alloc_zeroed(layout) };
        advise_huge_pages(ptr, layout.size());
        ptr
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let ptr = unsafe { System.realloc(ptr, layout, new_size) };
        advise_huge_pages(ptr, new_size);
        ptr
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

    /// The mapping flags (`VmFlags` of `/proc/self/smaps`) of the mapping holding `addr`.
    fn mapping_flags(addr: usize) -> Option<String> {
        let smaps = std::fs::read_to_string("/proc/self/smaps").ok()?;
        let mut inside = false;
        for line in smaps.lines() {
            if let Some((range, _)) = line.split_once(' ') {
                if let Some((lo, hi)) = range.split_once('-') {
                    if let (Ok(lo), Ok(hi)) =
                        (usize::from_str_radix(lo, 16), usize::from_str_radix(hi, 16))
                    {
                        inside = (lo..hi).contains(&addr);
                        continue;
                    }
                }
            }
            if inside {
                if let Some(flags) = line.strip_prefix("VmFlags:") {
                    return Some(flags.trim().to_string());
                }
            }
        }
        None
    }

    #[test]
    fn large_allocations_are_advised_onto_huge_pages_and_small_ones_left_alone() {
        let layout = Layout::from_size_align(3 * HUGE_PAGE, 64).unwrap();
        // SAFETY: a non-zero size; freed below with the same layout.
        let ptr = unsafe { System.alloc(layout) };
        assert!(!ptr.is_null());
        let advised = advise_huge_pages(ptr, layout.size());
        let aligned = (ptr as usize).next_multiple_of(HUGE_PAGE);
        let flags = mapping_flags(aligned);
        // SAFETY: allocated above with this layout, not yet freed.
        unsafe { System.dealloc(ptr, layout) };
        let Some(flags) = flags else {
            eprintln!("skipped: no /proc/self/smaps here");
            return;
        };
        if !std::path::Path::new("/sys/kernel/mm/transparent_hugepage/enabled").exists() {
            eprintln!("skipped: this kernel has no transparent huge pages");
            return;
        }
        assert!(advised, "madvise(MADV_HUGEPAGE) refused");
        assert!(
            flags.split_whitespace().any(|f| f == "hg"),
            "no huge-page advice (hg) on the allocation's mapping: {flags}"
        );
        let mut small = vec![0u8; ADVISED_FROM - 1];
        assert!(!advise_huge_pages(small.as_mut_ptr(), small.len()));
        assert!(!advise_huge_pages(std::ptr::null_mut(), 4 * HUGE_PAGE));
    }
}
