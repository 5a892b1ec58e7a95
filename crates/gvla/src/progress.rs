//! The terminal's [`Progress`]: one indicatif bar per task, stacked under a `MultiProgress`
//! so folds trained side by side each keep their own line; hidden when stderr is not a
//! terminal or the user passed `--no-progress`.

use gvla_core::{NoProgress, Progress, ProgressTask};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Bars on stderr.
pub struct Bars {
    multi: MultiProgress,
}

impl Bars {
    fn new() -> Self {
        Self {
            multi: MultiProgress::with_draw_target(ProgressDrawTarget::stderr()),
        }
    }
}

struct Bar(ProgressBar);

impl ProgressTask for Bar {
    fn advance(&self, n: u64) {
        self.0.inc(n);
    }
    fn set_message(&self, message: &str) {
        self.0.set_message(message.to_string());
    }
}

impl Drop for Bar {
    fn drop(&mut self) {
        self.0.finish_and_clear();
    }
}

impl Progress for Bars {
    fn task(&self, what: &str, len: u64) -> Box<dyn ProgressTask> {
        let pb = self.multi.add(ProgressBar::new(len));
        if let Ok(style) = ProgressStyle::with_template(
            "{prefix} [{elapsed_precise}] {bar:30} {pos}/{len} ({per_sec}, eta {eta}) {msg}",
        ) {
            pb.set_style(style);
        }
        pb.set_prefix(what.to_string());
        Box::new(Bar(pb))
    }
}

/// The progress sink for a command: bars unless `quiet`.
pub fn progress(quiet: bool) -> Box<dyn Progress> {
    if quiet {
        Box::new(NoProgress)
    } else {
        Box::new(Bars::new())
    }
}
