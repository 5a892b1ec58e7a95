//! `gvla demo`: the whole GovernorVLA loop on the embedded default (see `demo/`).

pub use crate::demo::{run, Args};
