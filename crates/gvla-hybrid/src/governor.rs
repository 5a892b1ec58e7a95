//! The learned governor r_phi as the runtime's router.

use crate::router::{Router, RouterError};
use gvla_governor::{Governor, GovernorError};

impl Router for Governor {
    fn score(&self, embedding: &[f32]) -> Result<f32, RouterError> {
        if embedding.len() != self.dim() {
            return Err(RouterError::Dimension {
                expected: self.dim(),
                got: embedding.len(),
            });
        }
        Governor::score(self, embedding)
            .map_err(|e: GovernorError| RouterError::Model(e.to_string()))
    }

    fn threshold(&self) -> f32 {
        Governor::threshold(self)
    }

    fn name(&self) -> String {
        format!(
            "governor(d={}, alpha={:.4})",
            self.dim(),
            Governor::threshold(self)
        )
    }
}
