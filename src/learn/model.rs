//! The planner network: an MLP (burn 0.22, flex CPU backend with autodiff) that maps the
//! normalised input features to m × 2 outputs, its training step with the encoding-specific
//! loss, safetensors checkpoints, and a plain-Rust copy of the weights for inference.
//!
//! [`Trainer`] runs [`crate::learn::mlp_fast`] by default (our own kernels, the same bytes on every
//! CPU); the burn path here is its reference ([`TrainBackend::Burn`]), and burn-store reads
//! the checkpoints. All burn tensor code lives in this module, so another burn backend
//! (wgpu, cuda) can be switched in by changing [`training_device`] alone.
//!
//! Weights are initialised from our own seeded RNG (PyTorch's default `U(−1/√fan_in,
//! 1/√fan_in)`), never from a backend's global RNG, so trainings running in parallel threads
//! stay reproducible.

use anyhow::{Context, Result, bail};
use burn::module::{Module, Param};
use burn::nn::{Linear, Relu};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use burn_store::{ModuleSnapshot, SafetensorsStore};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};

use super::mlp_fast::FastTrainer;
use crate::planner::encoding::{Encoding, Loss};
use crate::planner::{DenseLayer, InferenceMlp};

/// Network shape.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize, Hash)]
pub struct ModelConfig {
    pub n_in: usize,
    pub hidden: Vec<usize>,
    pub n_out: usize,
}

/// Largest hidden layer width a spec or checkpoint may ask for.
pub const MAX_WIDTH: usize = 4096;
/// Largest number of weights and biases of a network (200 MB of `f32`).
pub const MAX_WEIGHTS: usize = 50_000_000;

impl ModelConfig {
    /// Layer widths `[n_in, hidden…, n_out]`.
    pub fn widths(&self) -> Vec<usize> {
        let mut w = vec![self.n_in];
        w.extend(&self.hidden);
        w.push(self.n_out);
        w
    }

    /// Weights plus biases (saturating, so a huge config cannot overflow).
    pub fn n_weights(&self) -> usize {
        self.widths()
            .windows(2)
            .map(|p| p[0].saturating_mul(p[1]).saturating_add(p[1]))
            .fold(0usize, |a, b| a.saturating_add(b))
    }

    /// Every width in 1..=[`MAX_WIDTH`] and at most [`MAX_WEIGHTS`] weights in all, so that a
    /// bad spec or config is an error, not a panic or an allocation that aborts.
    pub fn validate(&self) -> Result<()> {
        for (what, w) in [("inputs", self.n_in), ("outputs", self.n_out)] {
            if w == 0 || w > MAX_WIDTH {
                bail!("the network's {what} must be 1 to {MAX_WIDTH}, got {w}");
            }
        }
        if let Some(&w) = self.hidden.iter().find(|&&w| w == 0 || w > MAX_WIDTH) {
            bail!(
                "hidden widths must each be 1 to {MAX_WIDTH}, got {w} in {:?}",
                self.hidden
            );
        }
        let n = self.n_weights();
        if n > MAX_WEIGHTS {
            bail!(
                "hidden widths {:?} give {n} weights; at most {MAX_WEIGHTS} are allowed",
                self.hidden
            );
        }
        Ok(())
    }
}

/// The tensors a checkpoint of shape `cfg` holds, by name, with their shapes (the layout of
/// [`crate::learn::mlp_fast::dense_safetensors`] and burn-store).
fn expected_tensors(cfg: &ModelConfig) -> std::collections::BTreeMap<String, Vec<usize>> {
    let w = cfg.widths();
    let last = w.len() - 2;
    let mut out = std::collections::BTreeMap::new();
    for (i, p) in w.windows(2).enumerate() {
        let prefix = if i == last {
            "output".to_string()
        } else {
            format!("hidden.{i}")
        };
        out.insert(format!("{prefix}.weight"), vec![p[0], p[1]]);
        out.insert(format!("{prefix}.bias"), vec![p[1]]);
    }
    out
}

/// Check safetensors `bytes` against `cfg` before anything decodes them: the header parses,
/// every tensor the config needs is there with its exact shape as little-endian `F32`
/// inside the file, no other tensor is there, and every value is finite.
fn check_safetensors(cfg: &ModelConfig, bytes: &[u8], origin: &str) -> Result<()> {
    let corrupt = |what: String| anyhow::anyhow!("{origin}: corrupt checkpoint: {what}");
    if bytes.len() < 8 {
        return Err(corrupt(format!(
            "{} bytes, shorter than a header",
            bytes.len()
        )));
    }
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    let data_start = 8usize
        .checked_add(n)
        .filter(|&e| e <= bytes.len())
        .ok_or_else(|| corrupt(format!("header length {n} exceeds the file")))?;
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(&bytes[8..data_start])
            .map_err(|e| corrupt(format!("the header is not a JSON object: {e}")))?;
    let data = &bytes[data_start..];
    let want = expected_tensors(cfg);
    let mismatch = |what: String| {
        anyhow::anyhow!(
            "{origin}: the weights do not match the model in config.json (hidden widths {:?}): {what}",
            cfg.hidden
        )
    };
    let mut unused: Vec<&String> = header
        .keys()
        .filter(|k| *k != "__metadata__" && !want.contains_key(*k))
        .collect();
    unused.sort();
    if !unused.is_empty() {
        return Err(mismatch(format!("unused tensors {unused:?}")));
    }
    for (name, shape) in &want {
        let Some(t) = header.get(name) else {
            return Err(mismatch(format!(
                "tensor {name} (shape {shape:?}) is missing"
            )));
        };
        let dtype = t.get("dtype").and_then(|v| v.as_str()).unwrap_or("");
        if dtype != "F32" {
            return Err(corrupt(format!(
                "tensor {name} has dtype {dtype:?}, not \"F32\""
            )));
        }
        let got: Option<Vec<usize>> = t
            .get("shape")
            .and_then(|v| v.as_array())
            .and_then(|a| a.iter().map(|d| d.as_u64().map(|d| d as usize)).collect());
        let Some(got) = got else {
            return Err(corrupt(format!("tensor {name} has no valid shape")));
        };
        if &got != shape {
            return Err(mismatch(format!(
                "tensor {name} has shape {got:?}, the config needs {shape:?}"
            )));
        }
        let offsets: Option<Vec<usize>> = t
            .get("data_offsets")
            .and_then(|v| v.as_array())
            .and_then(|a| a.iter().map(|d| d.as_u64().map(|d| d as usize)).collect());
        let (a, b) = match offsets.as_deref() {
            Some(&[a, b]) if a <= b && b <= data.len() => (a, b),
            _ => {
                return Err(corrupt(format!(
                    "tensor {name} has data offsets {offsets:?} outside the {} data bytes",
                    data.len()
                )));
            }
        };
        let numel: usize = shape.iter().product();
        if b - a != 4 * numel {
            return Err(corrupt(format!(
                "tensor {name} of shape {shape:?} holds {} bytes, not {}",
                b - a,
                4 * numel
            )));
        }
        if let Some((k, v)) = data[a..b]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .enumerate()
            .find(|(_, v)| !v.is_finite())
        {
            bail!(
                "{origin}: tensor {name} holds a non-finite weight ({v} at index {k}); every weight must be finite"
            );
        }
    }
    Ok(())
}

/// The MLP: hidden ReLU layers, then a linear output layer.
#[derive(Module, Debug)]
pub struct Mlp {
    hidden: Vec<Linear>,
    output: Linear,
    activation: Relu,
}

/// The device training runs on. Change this line to move training to another backend.
pub fn training_device() -> Device {
    Device::flex().autodiff()
}

fn linear(n_in: usize, n_out: usize, rng: &mut StdRng, device: &Device) -> Linear {
    let bound = 1.0 / (n_in as f32).sqrt();
    let w: Vec<f32> = (0..n_in * n_out)
        .map(|_| rng.random_range(-bound..bound))
        .collect();
    let b: Vec<f32> = (0..n_out)
        .map(|_| rng.random_range(-bound..bound))
        .collect();
    Linear {
        weight: Param::from_tensor(Tensor::from_data(TensorData::new(w, [n_in, n_out]), device)),
        bias: Some(Param::from_tensor(Tensor::from_data(
            TensorData::new(b, [n_out]),
            device,
        ))),
    }
}

impl Mlp {
    pub fn new(cfg: &ModelConfig, seed: u64, device: &Device) -> Self {
        let mut rng = StdRng::seed_from_u64(seed);
        let mut hidden = Vec::new();
        let mut d = cfg.n_in;
        for &h in &cfg.hidden {
            hidden.push(linear(d, h, &mut rng, device));
            d = h;
        }
        let output = linear(d, cfg.n_out, &mut rng, device);
        Mlp {
            hidden,
            output,
            activation: Relu::new(),
        }
    }

    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let mut h = x;
        for layer in &self.hidden {
            h = self.activation.forward(layer.forward(h));
        }
        self.output.forward(h)
    }

    /// Plain-Rust copy of the weights for fast, backend-independent inference.
    pub fn to_inference(&self) -> Result<InferenceMlp> {
        let layer = |l: &Linear| -> Result<DenseLayer> {
            let w = l.weight.val().into_data();
            let [n_in, n_out] = [w.shape()[0], w.shape()[1]];
            let weight = w
                .as_slice::<f32>()
                .map_err(|e| anyhow::anyhow!("weight read-back: {e:?}"))?
                .to_vec();
            let bias = match &l.bias {
                Some(b) => b
                    .val()
                    .into_data()
                    .as_slice::<f32>()
                    .map_err(|e| anyhow::anyhow!("bias read-back: {e:?}"))?
                    .to_vec(),
                None => vec![0.0; n_out],
            };
            Ok(DenseLayer {
                n_in,
                n_out,
                weight,
                bias,
            })
        };
        let mut layers = self.hidden.iter().map(layer).collect::<Result<Vec<_>>>()?;
        layers.push(layer(&self.output)?);
        Ok(InferenceMlp { layers })
    }

    /// Serialise the weights as safetensors bytes, deterministically (burn-store's own
    /// writer orders `__metadata__` by a `HashMap`): [`crate::learn::mlp_fast::dense_safetensors`].
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        Ok(crate::learn::mlp_fast::dense_safetensors(
            &self.to_inference()?.layers,
        ))
    }

    /// The gradients of this model's parameters in `grads`, laid out as [`DenseLayer`]s.
    pub fn gradients(&self, grads: &burn::tensor::Gradients) -> Result<Vec<DenseLayer>> {
        let read = |t: Option<Tensor<2>>, what: &str| -> Result<Vec<f32>> {
            let t = t.ok_or_else(|| anyhow::anyhow!("no gradient for {what}"))?;
            Ok(t.into_data()
                .as_slice::<f32>()
                .map_err(|e| anyhow::anyhow!("{what} gradient read-back: {e:?}"))?
                .to_vec())
        };
        let layer = |l: &Linear| -> Result<DenseLayer> {
            let w = l.weight.val();
            let [n_in, n_out] = w.dims();
            let bias = match &l.bias {
                Some(b) => read(b.val().grad(grads).map(|g| g.unsqueeze()), "bias")?,
                None => vec![0.0; n_out],
            };
            Ok(DenseLayer {
                n_in,
                n_out,
                weight: read(w.grad(grads), "weight")?,
                bias,
            })
        };
        let mut layers = self.hidden.iter().map(layer).collect::<Result<Vec<_>>>()?;
        layers.push(layer(&self.output)?);
        Ok(layers)
    }

    /// Rebuild a model of shape `cfg` from safetensors bytes; `origin` names the file in errors.
    /// The config is validated, and the file checked against it (every tensor present with
    /// the config's shape, no unused tensor, every weight finite) before burn-store decodes it.
    pub fn from_safetensors(cfg: &ModelConfig, bytes: Vec<u8>, origin: &str) -> Result<Self> {
        cfg.validate()
            .with_context(|| format!("{origin}: the model in config.json"))?;
        check_safetensors(cfg, &bytes, origin)?;
        let device = Device::flex();
        let mut model = Mlp::new(cfg, 0, &device);
        let mut store = SafetensorsStore::from_bytes(Some(bytes)).validate(true);
        let result =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| model.load_from(&mut store)))
                .map_err(|_| {
                    anyhow::anyhow!(
                        "{origin}: corrupt checkpoint (the weights could not be decoded)"
                    )
                })?
                .map_err(|e| anyhow::anyhow!("{origin}: corrupt checkpoint: {e}"))?;
        if !result.is_success() || !result.missing.is_empty() {
            bail!(
                "{origin}: checkpoint does not match the model in config.json (hidden widths {:?}): {} tensors applied, missing {:?}, errors {:?}",
                cfg.hidden,
                result.applied.len(),
                result.missing,
                result.errors
            );
        }
        Ok(model)
    }
}

/// The loss of one batch under an encoding. `out` and `truth` are `[batch, m·2]`, with
/// `truth` the future positions in metres.
///
/// - `relative`: loss(o, p)
/// - `delta`: loss(o, Δ), Δ_t = p_t − p_{t−1}
/// - `residual-chain`: loss(r − o) with r_t = p_t − Σ_{i<t} o_i and gradients through the
///   chain (so it equals a loss on the cumulative sum's positions)
/// - `residual-chain-detached`: the same with a stop-gradient on Σ_{i<t} o_i.
///
/// The reduction is the mean over batch, steps and both axes, i.e. 1/(2m) Σ per trajectory,
/// averaged over the batch (Eq. 1 and Eq. 2).
pub fn encoding_loss(
    encoding: Encoding,
    loss: Loss,
    out: Tensor<2>,
    truth: Tensor<2>,
) -> Tensor<1> {
    let [b, n] = out.dims();
    let m = n / 2;
    let o = out.reshape([b, m, 2]);
    let p = truth.reshape([b, m, 2]);
    let err = match encoding {
        Encoding::Relative => p - o,
        Encoding::Delta => {
            let zeros = Tensor::<3>::zeros([b, 1, 2], &p.device());
            let prev = Tensor::cat(vec![zeros, p.clone().slice([0..b, 0..m - 1, 0..2])], 1);
            (p - prev) - o
        }
        Encoding::ResidualChain | Encoding::ResidualChainDetached => {
            let chain_before = o.clone().cumsum(1) - o.clone(); // Σ_{i<t} o_i
            let chain_before = if encoding == Encoding::ResidualChainDetached {
                chain_before.detach()
            } else {
                chain_before
            };
            (p - chain_before) - o
        }
    };
    match loss {
        Loss::L1 => err.abs().mean(),
        Loss::L2 => err.square().mean(),
    }
}

/// Optimiser settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OptimConfig {
    pub lr: f64,
    pub weight_decay: f64,
}

/// Which implementation a [`Trainer`] runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum TrainBackend {
    /// [`crate::learn::mlp_fast`]: our own kernels, the same bytes on every CPU. The default.
    #[default]
    Fast,
    /// burn 0.22 flex with autodiff and burn's AdamW: the reference. Its matmuls are the
    /// `gemm` crate's, built here without `x86-v4`, so AVX-512 and AVX2 CPUs both run its
    /// AVX2+FMA kernel; for sums longer than 512 terms its k blocking follows the L1 cache
    /// geometry, so its rounding can then differ between CPU kinds (the fast path's cannot).
    Burn,
}

/// The planner MLP with its AdamW optimiser.
pub struct Trainer {
    engine: Engine,
}

enum Engine {
    Fast(FastTrainer),
    Burn(Box<BurnTrainer>),
}

/// The trainer's current weights.
pub enum TrainedWeights<'a> {
    Fast(&'a FastTrainer),
    Burn(&'a Mlp),
}

impl TrainedWeights<'_> {
    /// Plain-Rust copy of the weights for inference.
    pub fn to_inference(&self) -> Result<InferenceMlp> {
        match self {
            TrainedWeights::Fast(t) => Ok(t.to_inference()),
            TrainedWeights::Burn(m) => m.to_inference(),
        }
    }

    /// Safetensors bytes ([`crate::learn::mlp_fast::dense_safetensors`]): equal weights, equal bytes.
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        match self {
            TrainedWeights::Fast(t) => Ok(t.to_safetensors()),
            TrainedWeights::Burn(m) => m.to_safetensors(),
        }
    }
}

impl Trainer {
    /// The default (fast) trainer.
    pub fn new(
        cfg: &ModelConfig,
        opt: &OptimConfig,
        encoding: Encoding,
        loss: Loss,
        seed: u64,
    ) -> Self {
        Self::with_backend(cfg, opt, encoding, loss, seed, TrainBackend::Fast)
    }

    pub fn with_backend(
        cfg: &ModelConfig,
        opt: &OptimConfig,
        encoding: Encoding,
        loss: Loss,
        seed: u64,
        backend: TrainBackend,
    ) -> Self {
        let engine = match backend {
            TrainBackend::Fast => Engine::Fast(FastTrainer::new(cfg, opt, encoding, loss, seed)),
            TrainBackend::Burn => {
                Engine::Burn(Box::new(BurnTrainer::new(cfg, opt, encoding, loss, seed)))
            }
        };
        Trainer { engine }
    }

    /// A trainer around a given fast trainer (e.g. one with a chosen kernel).
    pub fn from_fast(t: FastTrainer) -> Self {
        Trainer {
            engine: Engine::Fast(t),
        }
    }

    pub fn backend(&self) -> TrainBackend {
        match self.engine {
            Engine::Fast(_) => TrainBackend::Fast,
            Engine::Burn(_) => TrainBackend::Burn,
        }
    }

    /// One optimiser step on a batch (`x`: batch × n_in, `y`: batch × n_out, row-major).
    /// Returns the batch loss before the step.
    pub fn step(&mut self, x: Vec<f32>, y: Vec<f32>) -> f32 {
        match &mut self.engine {
            Engine::Fast(t) => t.step(&x, &y),
            Engine::Burn(t) => t.step(x, y),
        }
    }

    pub fn model(&self) -> TrainedWeights<'_> {
        match &self.engine {
            Engine::Fast(t) => TrainedWeights::Fast(t),
            Engine::Burn(t) => TrainedWeights::Burn(t.model()),
        }
    }
}

/// A burn model with burn's AdamW optimiser on the training device (the reference
/// implementation of [`Trainer`]).
pub struct BurnTrainer {
    /// Always `Some` between calls; taken while the optimiser consumes it.
    model: Option<Mlp>,
    optim: burn::optim::ModuleOptimizer,
    device: Device,
    encoding: Encoding,
    loss: Loss,
    lr: f64,
    n_in: usize,
    n_out: usize,
}

impl BurnTrainer {
    pub fn new(
        cfg: &ModelConfig,
        opt: &OptimConfig,
        encoding: Encoding,
        loss: Loss,
        seed: u64,
    ) -> Self {
        let device = training_device();
        let model = Mlp::new(cfg, seed, &device);
        let optim = AdamWConfig::new()
            .with_weight_decay(opt.weight_decay as f32)
            .init();
        BurnTrainer {
            model: Some(model),
            optim,
            device,
            encoding,
            loss,
            lr: opt.lr,
            n_in: cfg.n_in,
            n_out: cfg.n_out,
        }
    }

    /// One optimiser step on a batch (`x`: batch × n_in, `y`: batch × n_out, row-major).
    /// Returns the batch loss before the step.
    pub fn step(&mut self, x: Vec<f32>, y: Vec<f32>) -> f32 {
        let b = x.len() / self.n_in;
        let xt = Tensor::<2>::from_data(TensorData::new(x, [b, self.n_in]), &self.device);
        let yt = Tensor::<2>::from_data(TensorData::new(y, [b, self.n_out]), &self.device);
        let model = self
            .model
            .take()
            .expect("trainer holds its model between steps");
        let loss = encoding_loss(self.encoding, self.loss, model.forward(xt), yt);
        let value = loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        self.model = Some(self.optim.step(self.lr, model, grads));
        value
    }

    pub fn model(&self) -> &Mlp {
        self.model
            .as_ref()
            .expect("trainer holds its model between steps")
    }
}

/// Read a checkpoint file (safetensors) into inference weights (see
/// [`Mlp::from_safetensors`] for what is checked).
pub fn load_checkpoint(path: &std::path::Path, cfg: &ModelConfig) -> Result<InferenceMlp> {
    let bytes = std::fs::read(path)
        .with_context(|| format!("cannot read checkpoint {}", path.display()))?;
    load_checkpoint_bytes(bytes, cfg, &path.display().to_string())
}

/// [`load_checkpoint`] on bytes already read; `origin` names the file in errors.
pub fn load_checkpoint_bytes(
    bytes: Vec<u8>,
    cfg: &ModelConfig,
    origin: &str,
) -> Result<InferenceMlp> {
    let mlp = Mlp::from_safetensors(cfg, bytes, origin)?.to_inference()?;
    if mlp
        .layers
        .iter()
        .any(|l| l.weight.iter().chain(&l.bias).any(|v| !v.is_finite()))
    {
        bail!("{origin}: the decoded weights are not all finite");
    }
    Ok(mlp)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grad_of_o(encoding: Encoding) -> Vec<f32> {
        let device = Device::flex().autodiff();
        // One trajectory, m = 2, y = 0: p = (1,0),(3,0); o = (0.5,0),(2,0).
        let o = Tensor::<2>::from_data(
            TensorData::new(vec![0.5f32, 0.0, 2.0, 0.0], [1, 4]),
            &device,
        )
        .require_grad();
        let p = Tensor::<2>::from_data(
            TensorData::new(vec![1.0f32, 0.0, 3.0, 0.0], [1, 4]),
            &device,
        );
        let loss = encoding_loss(encoding, Loss::L2, o.clone(), p);
        let grads = loss.backward();
        o.grad(&grads)
            .unwrap()
            .into_data()
            .as_slice::<f32>()
            .unwrap()
            .to_vec()
    }

    #[test]
    fn residual_chain_gradient_flows_through_the_chain_and_detached_does_not() {
        // L = 1/4 [(p1 − o1)² + (p2 − o1 − o2)²]: e1 = e2 = 0.5, dL/do1 = −(e1 + e2)/2 = −0.5,
        // dL/do2 = −e2/2 = −0.25.
        let g = grad_of_o(Encoding::ResidualChain);
        assert!(
            (g[0] + 0.5).abs() < 1e-6 && (g[2] + 0.25).abs() < 1e-6,
            "{g:?}"
        );
        // Detached: L = 1/4 [(r1 − o1)² + (r2 − o2)²], r2 = p2 − sg(o1): dL/do1 = −e1/2 = −0.25.
        let g = grad_of_o(Encoding::ResidualChainDetached);
        assert!(
            (g[0] + 0.25).abs() < 1e-6 && (g[2] + 0.25).abs() < 1e-6,
            "{g:?}"
        );
        assert_eq!(g[1], 0.0);
    }

    #[test]
    fn tensor_loss_matches_the_plain_encoding_targets() {
        let device = Device::flex();
        let p = [[1.0, 0.2], [2.5, 0.1], [4.0, -0.5]];
        let o = [[0.7, 0.1], [1.1, 0.3], [1.9, -0.2]];
        let flat = |a: &[[f64; 2]]| {
            a.iter()
                .flat_map(|v| [v[0] as f32, v[1] as f32])
                .collect::<Vec<_>>()
        };
        for e in Encoding::ALL {
            for l in Loss::ALL {
                let t = encoding_loss(
                    e,
                    l,
                    Tensor::from_data(TensorData::new(flat(&o), [1, 6]), &device),
                    Tensor::from_data(TensorData::new(flat(&p), [1, 6]), &device),
                )
                .into_scalar::<f32>() as f64;
                let targets = e.targets(&p, &o);
                let want = l.on_positions(&o, &targets);
                assert!((t - want).abs() < 1e-5, "{e} {l}: {t} vs {want}");
            }
        }
    }

    #[test]
    fn inference_copy_matches_burn_and_checkpoint_round_trips() {
        let cfg = ModelConfig {
            n_in: 5,
            hidden: vec![8, 8],
            n_out: 4,
        };
        let device = Device::flex();
        let m = Mlp::new(&cfg, 7, &device);
        let x = vec![0.3f32, -1.0, 2.0, 0.5, 0.0];
        let burn_out = m
            .forward(Tensor::from_data(
                TensorData::new(x.clone(), [1, 5]),
                &device,
            ))
            .into_data()
            .as_slice::<f32>()
            .unwrap()
            .to_vec();
        let inf = m.to_inference().unwrap();
        let ours = inf.forward(&x);
        for (a, b) in burn_out.iter().zip(&ours) {
            assert!((a - b).abs() < 1e-5);
        }
        let bytes = m.to_safetensors().unwrap();
        let back = Mlp::from_safetensors(&cfg, bytes.clone(), "mem")
            .unwrap()
            .to_inference()
            .unwrap();
        assert_eq!(back, inf);
        let wrong = ModelConfig {
            n_in: 5,
            hidden: vec![16],
            n_out: 4,
        };
        assert!(Mlp::from_safetensors(&wrong, bytes.clone(), "mem").is_err());
        let err =
            Mlp::from_safetensors(&cfg, bytes[..bytes.len() / 2].to_vec(), "model.safetensors")
                .unwrap_err();
        assert!(format!("{err:#}").contains("model.safetensors"), "{err:#}");
    }

    #[test]
    fn model_configs_are_bounded() {
        let cfg = |hidden: Vec<usize>| ModelConfig {
            n_in: 20,
            hidden,
            n_out: 12,
        };
        assert!(cfg(vec![256, 256]).validate().is_ok());
        assert!(cfg(vec![]).validate().is_ok());
        for (h, want) in [
            (
                vec![0, 0],
                "hidden widths must each be 1 to 4096, got 0 in [0, 0]",
            ),
            (
                vec![4097],
                "hidden widths must each be 1 to 4096, got 4097 in [4097]",
            ),
            (
                vec![1_000_000_000, 1_000_000_000],
                "hidden widths must each be 1 to 4096, got 1000000000",
            ),
            (
                vec![4096; 4],
                "give 50479116 weights; at most 50000000 are allowed",
            ),
        ] {
            let e = cfg(h).validate().unwrap_err().to_string();
            assert!(e.contains(want), "{e}");
        }
        // No overflow on absurd configs.
        assert_eq!(cfg(vec![usize::MAX, usize::MAX]).n_weights(), usize::MAX);
    }

    #[test]
    fn strict_loading_names_unused_missing_misshapen_and_non_finite_tensors() {
        let cfg = ModelConfig {
            n_in: 5,
            hidden: vec![8, 8],
            n_out: 4,
        };
        let m = Mlp::new(&cfg, 7, &Device::flex());
        let mut layers = m.to_inference().unwrap().layers;
        let bytes = crate::learn::mlp_fast::dense_safetensors(&layers);
        let e = |c: &ModelConfig, b: &[u8]| {
            format!(
                "{:#}",
                Mlp::from_safetensors(c, b.to_vec(), "ck/model.safetensors").unwrap_err()
            )
        };
        let one = ModelConfig {
            hidden: vec![8],
            ..cfg.clone()
        };
        let t = e(&one, &bytes);
        assert!(
            t.contains("ck/model.safetensors")
                && t.contains("unused tensors [\"hidden.1.bias\", \"hidden.1.weight\"]"),
            "{t}"
        );
        let three = ModelConfig {
            hidden: vec![8, 8, 8],
            ..cfg.clone()
        };
        assert!(e(&three, &bytes).contains("tensor hidden.2.bias (shape [8]) is missing"));
        let wide = ModelConfig {
            hidden: vec![16, 8],
            ..cfg.clone()
        };
        assert!(
            e(&wide, &bytes).contains("tensor hidden.0.bias has shape [8], the config needs [16]")
        );
        layers[2].weight[5] = f32::NAN;
        let t = e(&cfg, &crate::learn::mlp_fast::dense_safetensors(&layers));
        assert!(
            t.contains("tensor output.weight holds a non-finite weight (NaN at index 5)"),
            "{t}"
        );
        let zero = ModelConfig {
            hidden: vec![0, 0],
            ..cfg.clone()
        };
        assert!(e(&zero, &bytes).contains("got 0 in [0, 0]"));
    }

    #[test]
    fn training_reduces_the_loss() {
        let cfg = ModelConfig {
            n_in: 2,
            hidden: vec![16],
            n_out: 2,
        };
        let x: Vec<f32> = (0..64).flat_map(|i| [i as f32 / 64.0, 1.0]).collect();
        let y: Vec<f32> = (0..64)
            .flat_map(|i| [2.0 * i as f32 / 64.0, -1.0])
            .collect();
        for backend in [TrainBackend::Fast, TrainBackend::Burn] {
            let mut t = Trainer::with_backend(
                &cfg,
                &OptimConfig {
                    lr: 1e-2,
                    weight_decay: 0.0,
                },
                Encoding::Relative,
                Loss::L2,
                1,
                backend,
            );
            assert_eq!(t.backend(), backend);
            let first = t.step(x.clone(), y.clone());
            let mut last = first;
            for _ in 0..200 {
                last = t.step(x.clone(), y.clone());
            }
            assert!(last < first * 0.1, "{backend:?}: {first} -> {last}");
        }
        assert_eq!(
            Trainer::new(
                &cfg,
                &OptimConfig {
                    lr: 1e-2,
                    weight_decay: 0.0
                },
                Encoding::Relative,
                Loss::L2,
                1
            )
            .backend(),
            TrainBackend::Fast
        );
    }
}
