//! indicatif progress bars that vanish when `progress` is off (tests, libraries).

use indicatif::{ProgressBar, ProgressStyle};

pub(crate) fn bar(progress: bool, len: u64, what: &str) -> ProgressBar {
    if !progress {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(len);
    if let Ok(style) =
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {elapsed} {msg}")
    {
        b.set_style(style);
    }
    b.set_prefix(what.to_string());
    b
}
