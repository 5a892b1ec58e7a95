//! Progress reporting as a callback the caller supplies, so libraries neither draw bars nor
//! take a `progress: bool`: the CLI passes a terminal implementation (indicatif), tests and
//! library users pass [`NoProgress`] or their own (a log line, a UI, a metrics counter).

/// A source of progress tasks. Implementations must be cheap to call from worker threads
/// (scenes simulate in parallel; cross-fitting trains folds side by side).
pub trait Progress: Send + Sync {
    /// Starts a task of `len` units (batches, scenes, decisions) named `what`.
    fn task(&self, what: &str, len: u64) -> Box<dyn ProgressTask>;
}

/// One running task; it is finished when dropped.
pub trait ProgressTask: Send + Sync {
    /// `n` more units are done.
    fn advance(&self, n: u64);
    /// A short live status (e.g. the running loss).
    fn set_message(&self, message: &str);
}

/// Reports nothing: the default for tests and library callers.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoProgress;

struct Silent;

impl ProgressTask for Silent {
    fn advance(&self, _n: u64) {}
    fn set_message(&self, _message: &str) {}
}

impl Progress for NoProgress {
    fn task(&self, _what: &str, _len: u64) -> Box<dyn ProgressTask> {
        Box::new(Silent)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::sync::Arc;

    struct Count(Arc<AtomicU64>);
    struct CountTask(Arc<AtomicU64>);
    impl ProgressTask for CountTask {
        fn advance(&self, n: u64) {
            self.0.fetch_add(n, Ordering::Relaxed);
        }
        fn set_message(&self, _m: &str) {}
    }
    impl Progress for Count {
        fn task(&self, _w: &str, _l: u64) -> Box<dyn ProgressTask> {
            Box::new(CountTask(self.0.clone()))
        }
    }

    #[test]
    fn a_callback_sees_every_unit_and_silence_sees_none() {
        let n = Arc::new(AtomicU64::new(0));
        let p: &dyn Progress = &Count(n.clone());
        let t = p.task("x", 3);
        t.advance(1);
        t.advance(2);
        assert_eq!(n.load(Ordering::Relaxed), 3);
        let s = NoProgress.task("y", 1);
        s.advance(5);
        s.set_message("ok");
    }
}
