//! `sqlx::migrate!` embeds the migrations at compile time, but cargo does not know it reads
//! them: without this, a new migration file left an incremental build with the old schema.
fn main() {
    println!("cargo:rerun-if-changed=../migrations");
}
