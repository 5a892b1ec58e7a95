//! What the micro VLA reads and writes as tokens: the vocabulary (special, waypoint-code
//! and word tokens), the waypoint codebook, and the chain-of-thought text it learns.

pub(crate) mod codebook;
pub(crate) mod cot;
pub(crate) mod hf;
pub(crate) mod tokenizer;

#[cfg(test)]
mod hf_tests;
