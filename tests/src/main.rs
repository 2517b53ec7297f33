//! The `icod` program as the process-level tests start it: the same library the `icod`
//! executable runs (`cli/src/lib.rs`), linked under this package so that cargo hands the tests
//! its path (`CARGO_BIN_EXE_icod-under-test`; cargo gives a test only its own package's binaries).

fn main() -> std::process::ExitCode {
    icod::main()
}
