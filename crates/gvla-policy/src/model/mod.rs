//! The micro VLA network and what it is built from: the transformer ([`net`]), its fused
//! CPU ops, the named parameters and the token position layout.

pub(crate) mod net;
pub(crate) mod ops;
pub(crate) mod params;
pub(crate) mod positions;

// `inputs` (owned elsewhere) names the network shape by this path.
pub(crate) use net::ModelConfig;
