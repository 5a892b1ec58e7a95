//! A closed stdout (`gvla … | head -1`) ends the command quietly instead of panicking.
//!
//! Rust ignores SIGPIPE, so a write to a closed pipe returns EPIPE and `println!` panics
//! ("failed printing to stdout: Broken pipe", exit 101). Restoring SIGPIPE needs `unsafe`
//! (denied in this workspace), and output is printed from many places, so a panic hook
//! recognises that one panic and exits with status 0 — the reader asked for no more
//! output, which is how `ripgrep` and other Rust CLIs answer it. Every other panic keeps
//! the default report, except the parquet crate's panics that `gvla_data`'s reader catches
//! and reports as errors (`gvla_data::in_guarded_decode`).

/// The standard library's message for a failed `print!`/`println!`.
const PRINT_FAILED: &str = "failed printing to stdout";

/// Installs the hook (once, first thing in `main`).
pub fn exit_quietly_on_broken_pipe() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let payload = info.payload();
        let msg = payload
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| payload.downcast_ref::<&str>().copied())
            .unwrap_or("");
        if msg.contains(PRINT_FAILED) && msg.contains("Broken pipe") {
            std::process::exit(0);
        }
        // A damaged Parquet page the parquet crate asserts on is caught by the reader and
        // reported as a typed error naming the file; its panic message would only confuse.
        if gvla_data::in_guarded_decode() {
            return;
        }
        default(info);
    }));
}
