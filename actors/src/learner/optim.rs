//! AdamW whose state can be saved and restored. candle_nn's `AdamW` keeps its moments in
//! private fields, so a resumed run could not continue it; this one does the same arithmetic,
//! op for op (a test holds it bit-identical to candle's), and exposes its moments and step.

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use candle_nn::ParamsAdamW;

/// AdamW over named variables.
pub struct AdamW {
    vars: Vec<(String, Var, Var, Var)>,
    params: ParamsAdamW,
    step_t: u64,
}

impl AdamW {
    /// Zero moments for every named variable.
    pub fn new(vars: Vec<(String, Var)>, params: ParamsAdamW) -> candle_core::Result<AdamW> {
        let vars = vars
            .into_iter()
            .map(|(name, v)| {
                let m = Var::zeros(v.shape(), v.dtype(), v.device())?;
                let s = Var::zeros(v.shape(), v.dtype(), v.device())?;
                Ok((name, v, m, s))
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(AdamW {
            vars,
            params,
            step_t: 0,
        })
    }

    pub fn params(&self) -> &ParamsAdamW {
        &self.params
    }

    pub fn set_learning_rate(&mut self, lr: f64) {
        self.params.lr = lr;
    }

    /// Updates taken so far.
    pub fn step_count(&self) -> u64 {
        self.step_t
    }

    /// One update from `grads` (candle_nn's AdamW, op for op).
    pub fn step(&mut self, grads: &GradStore) -> candle_core::Result<()> {
        self.step_t += 1;
        let p = &self.params;
        let lr_lambda = p.lr * p.weight_decay;
        let scale_m = 1f64 / (1f64 - p.beta1.powi(self.step_t as i32));
        let scale_v = 1f64 / (1f64 - p.beta2.powi(self.step_t as i32));
        for (_, theta, m, v) in &self.vars {
            let Some(g) = grads.get(theta) else { continue };
            let next_m = ((m.as_tensor() * p.beta1)? + (g * (1.0 - p.beta1))?)?;
            let next_v = ((v.as_tensor() * p.beta2)? + (g.sqr()? * (1.0 - p.beta2))?)?;
            let m_hat = (&next_m * scale_m)?;
            let v_hat = (&next_v * scale_v)?;
            let next_theta = (theta.as_tensor() * (1f64 - lr_lambda))?;
            let adjusted = (m_hat / (v_hat.sqrt()? + p.eps)?)?;
            let next_theta = (next_theta - (adjusted * p.lr)?)?;
            m.set(&next_m)?;
            v.set(&next_v)?;
            theta.set(&next_theta)?;
        }
        Ok(())
    }

    /// The moments as tensors named `<var>.exp_avg` / `<var>.exp_avg_sq` (PyTorch's names).
    pub fn state(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (name, _, m, v) in &self.vars {
            out.insert(format!("{name}.exp_avg"), m.as_tensor().clone());
            out.insert(format!("{name}.exp_avg_sq"), v.as_tensor().clone());
        }
        out
    }

    /// Restores moments saved by [`AdamW::state`] and the step count; every variable's two
    /// moments must be present with its shape.
    pub fn restore(&mut self, state: &HashMap<String, Tensor>, step_t: u64) -> Result<(), String> {
        for (name, theta, m, v) in &self.vars {
            for (suffix, var) in [("exp_avg", m), ("exp_avg_sq", v)] {
                let key = format!("{name}.{suffix}");
                let t = state
                    .get(&key)
                    .ok_or_else(|| format!("optimizer state lacks {key}"))?;
                if t.dims() != theta.dims() {
                    return Err(format!(
                        "optimizer state {key} has shape {:?}, the variable {:?}",
                        t.dims(),
                        theta.dims()
                    ));
                }
                var.set(t).map_err(|e| format!("restoring {key}: {e}"))?;
            }
        }
        self.step_t = step_t;
        Ok(())
    }
}

/// Sums gradient stores (gradient accumulation over micro-batches).
pub fn accumulate(
    into: &mut Option<GradStore>,
    vars: &[Var],
    grads: GradStore,
) -> candle_core::Result<()> {
    let Some(acc) = into.as_mut() else {
        *into = Some(grads);
        return Ok(());
    };
    for v in vars {
        if let Some(g) = grads.get(v) {
            let sum = match acc.get(v) {
                Some(a) => (a + g)?,
                None => g.clone(),
            };
            acc.insert(v, sum);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::Optimizer;

    #[test]
    fn bit_identical_to_candle_adamw_and_resumable() {
        let params = ParamsAdamW {
            lr: 0.01,
            weight_decay: 0.1,
            ..ParamsAdamW::default()
        };
        let init = vec![0.3f32, -1.2, 2.0, 0.01];
        let ours = Var::from_vec(init.clone(), 4, &Device::Cpu).unwrap();
        let theirs = Var::from_vec(init.clone(), 4, &Device::Cpu).unwrap();
        let mut a = AdamW::new(vec![("w".into(), ours.clone())], params.clone()).unwrap();
        let mut b = candle_nn::AdamW::new(vec![theirs.clone()], params.clone()).unwrap();
        let loss = |v: &Var| {
            (v.as_tensor().sqr().unwrap().sum_all().unwrap() + v.as_tensor().sum_all().unwrap())
                .unwrap()
        };
        for _ in 0..5 {
            a.step(&loss(&ours).backward().unwrap()).unwrap();
            b.step(&loss(&theirs).backward().unwrap()).unwrap();
        }
        let x: Vec<f32> = ours.as_tensor().to_vec1().unwrap();
        let y: Vec<f32> = theirs.as_tensor().to_vec1().unwrap();
        assert_eq!(x, y);
        // A copy restored from the state continues exactly like the original.
        let copy = Var::from_vec(x.clone(), 4, &Device::Cpu).unwrap();
        let mut c = AdamW::new(vec![("w".into(), copy.clone())], params).unwrap();
        c.restore(&a.state(), a.step_count()).unwrap();
        a.step(&loss(&ours).backward().unwrap()).unwrap();
        c.step(&loss(&copy).backward().unwrap()).unwrap();
        assert_eq!(
            ours.as_tensor().to_vec1::<f32>().unwrap(),
            copy.as_tensor().to_vec1::<f32>().unwrap()
        );
        let mut missing = a.state();
        missing.remove("w.exp_avg");
        assert!(c.restore(&missing, 1).unwrap_err().contains("w.exp_avg"));
    }
}
