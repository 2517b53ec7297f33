//! The `icod` executable; the program is the library's (`src/lib.rs`).

fn main() -> std::process::ExitCode {
    icod::main()
}
