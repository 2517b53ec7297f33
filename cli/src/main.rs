//! The `icod` executable; the program is the library's (`src/lib.rs`).

/// glibc's allocator, with large allocations on transparent huge pages: a training step faults
/// in far fewer pages (`HugePageAllocator`'s doc says how many).
#[global_allocator]
static ALLOCATOR: icod_distill::train::memory::HugePageAllocator =
    icod_distill::train::memory::HugePageAllocator;

fn main() -> std::process::ExitCode {
    icod::main()
}
