//! The trainable parameters of f_φ (nn.Linear layout and init) and the positive-weighted
//! binary cross-entropy on its logits, composed from candle ops that have a backward pass.

use candle_core::{Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::mlp::{sigmoid, MlpTensors};
use crate::GovernorError;

/// nn.Linear's default init U(−1/√fan_in, 1/√fan_in), from our seeded generator.
fn uniform_var(
    rng: &mut ChaCha8Rng,
    shape: (usize, usize),
    fan_in: usize,
) -> Result<Var, GovernorError> {
    let b = 1.0 / (fan_in as f32).sqrt();
    let data: Vec<f32> = (0..shape.0 * shape.1)
        .map(|_| rng.random_range(-b..b))
        .collect();
    Ok(Var::from_tensor(&Tensor::from_slice(
        &data,
        shape,
        &Device::Cpu,
    )?)?)
}

pub(crate) struct Vars {
    pub vars: Vec<Var>,
}

impl Vars {
    pub fn init(d: usize, h: usize, seed: u64) -> Result<Self, GovernorError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let vars = vec![
            uniform_var(&mut rng, (h, d), d)?,
            uniform_var(&mut rng, (1, h), d)?,
            uniform_var(&mut rng, (h, h), h)?,
            uniform_var(&mut rng, (1, h), h)?,
            uniform_var(&mut rng, (1, h), h)?,
            uniform_var(&mut rng, (1, 1), h)?,
        ];
        Ok(Self { vars })
    }

    /// Current weights as plain tensors (biases flattened), detached from the graph.
    pub fn snapshot(&self) -> Result<MlpTensors, GovernorError> {
        let c = |i: usize| -> Result<Tensor, GovernorError> {
            Ok(self.vars[i].as_tensor().detach().copy()?)
        };
        Ok(MlpTensors {
            w1: c(0)?,
            b1: c(1)?.flatten_all()?,
            w2: c(2)?,
            b2: c(3)?.flatten_all()?,
            w3: c(4)?,
            b3: c(5)?.flatten_all()?,
        })
    }

    fn live(&self) -> Result<MlpTensors, GovernorError> {
        let t = |i: usize| self.vars[i].as_tensor().clone();
        Ok(MlpTensors {
            w1: t(0),
            b1: t(1).flatten_all()?,
            w2: t(2),
            b2: t(3).flatten_all()?,
            w3: t(4),
            b3: t(5).flatten_all()?,
        })
    }

    /// Weighted BCE on logits: Σ w·(softplus(z) − y·z) / Σ w, with
    /// softplus(z) = relu(z) + log(1 + exp(−|z|)) — only ops that have a backward pass.
    pub fn loss(&self, x: &Tensor, y: &Tensor, w: &Tensor) -> Result<Tensor, GovernorError> {
        let z = self.live()?.logits(x)?;
        let softplus = (z.relu()? + (z.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
        let per = (softplus - (y * &z)?)?;
        Ok(((per * w)?.sum_all()? / w.sum_all()?.to_scalar::<f32>()? as f64)?)
    }
}

pub(crate) fn probabilities(t: &MlpTensors, x: &Tensor) -> Result<Vec<f64>, GovernorError> {
    let n = x.dim(0)?;
    let mut out = Vec::with_capacity(n);
    let mut start = 0;
    while start < n {
        let len = 4096.min(n - start);
        let z = t.logits(&x.narrow(0, start, len)?)?.to_vec1::<f32>()?;
        out.extend(z.into_iter().map(|v| f64::from(sigmoid(v))));
        start += len;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_variable_receives_a_gradient() {
        let vars = Vars::init(5, 4, 3).unwrap();
        let dev = Device::Cpu;
        let x = Tensor::from_slice(
            &[0.3f32, -1.0, 2.0, 0.5, 0.1, -0.2, 0.4, 1.5, -0.7, 0.9],
            (2, 5),
            &dev,
        )
        .unwrap();
        let y = Tensor::from_slice(&[1.0f32, 0.0], 2, &dev).unwrap();
        let w = Tensor::from_slice(&[9.0f32, 1.0], 2, &dev).unwrap();
        let loss = vars.loss(&x, &y, &w).unwrap();
        let grads = loss.backward().unwrap();
        for (i, v) in vars.vars.iter().enumerate() {
            let g = grads
                .get(v.as_tensor())
                .unwrap_or_else(|| panic!("var {i} has no gradient"));
            let norm = g
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(norm > 0.0, "var {i} has a zero gradient");
        }
    }

    #[test]
    fn loss_equals_weighted_bce_by_hand() {
        // With all weights zero except the output bias b3 = 0 → z = 0: loss = log 2.
        let vars = Vars::init(3, 2, 0).unwrap();
        for v in &vars.vars[4..] {
            v.set(&v.as_tensor().zeros_like().unwrap()).unwrap();
        }
        let dev = Device::Cpu;
        let x = Tensor::ones((4, 3), candle_core::DType::F32, &dev).unwrap();
        let y = Tensor::from_slice(&[1.0f32, 0.0, 0.0, 1.0], 4, &dev).unwrap();
        let w = Tensor::from_slice(&[3.0f32, 1.0, 1.0, 3.0], 4, &dev).unwrap();
        let l = vars.loss(&x, &y, &w).unwrap().to_scalar::<f32>().unwrap();
        assert!((l - std::f32::consts::LN_2).abs() < 1e-6, "{l}");
    }
}
