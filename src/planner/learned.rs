//! The trained MLP as a planner: normalised features → plain-Rust MLP forward → the
//! encoding's recovered positions. Inference needs no tensor library; training (burn) is in
//! `learn`, which writes the weights this module reads.

use anyhow::{Result, bail};

use super::encoding::Encoding;
use super::{Plan, Planner};
use crate::observation::{Frame, InputSet, N_FUT, N_OUT, Normalizer, ObsSpec, Observation};

/// The trained MLP with its normalisation and encoding.
#[derive(Clone, Debug)]
pub struct LearnedPlanner {
    pub label: String,
    pub encoding: Encoding,
    pub frame: Frame,
    pub inputs: InputSet,
    pub normalizer: Normalizer,
    pub mlp: InferenceMlp,
}

impl LearnedPlanner {
    pub fn new(
        label: String,
        encoding: Encoding,
        spec: ObsSpec,
        normalizer: Normalizer,
        mlp: InferenceMlp,
    ) -> Result<Self> {
        let n_in = spec.inputs.n_features();
        normalizer.check(n_in)?;
        if mlp.layers.is_empty() {
            bail!("model has no layers");
        }
        if mlp.n_in() != n_in || mlp.n_out() != N_OUT {
            bail!(
                "model maps {} inputs to {} outputs, but inputs {} have {n_in} features and plans {N_OUT} outputs",
                mlp.n_in(),
                mlp.n_out(),
                spec.inputs
            );
        }
        for (k, l) in mlp.layers.iter().enumerate() {
            if l.weight.len() != l.n_in * l.n_out || l.bias.len() != l.n_out {
                bail!(
                    "layer {k} ({} → {}) has {} weights and {} biases",
                    l.n_in,
                    l.n_out,
                    l.weight.len(),
                    l.bias.len()
                );
            }
            if k > 0 && mlp.layers[k - 1].n_out != l.n_in {
                bail!(
                    "layer {k} takes {} inputs but layer {} gives {}",
                    l.n_in,
                    k - 1,
                    mlp.layers[k - 1].n_out
                );
            }
            if let Some(v) = l.weight.iter().chain(&l.bias).find(|v| !v.is_finite()) {
                bail!("layer {k} holds a non-finite weight ({v}); every weight must be finite");
            }
        }
        Ok(LearnedPlanner {
            label,
            encoding,
            frame: spec.frame,
            inputs: spec.inputs,
            normalizer,
            mlp,
        })
    }
}

fn to_plan(pts: &[[f64; 2]]) -> Plan {
    let mut out = [[0.0; 2]; N_FUT];
    out.copy_from_slice(&pts[..N_FUT]);
    out
}

impl Planner for LearnedPlanner {
    fn name(&self) -> String {
        self.label.clone()
    }
    fn frame(&self) -> Frame {
        self.frame
    }
    fn inputs(&self) -> InputSet {
        self.inputs
    }
    fn plan(&self, obs: &Observation) -> Plan {
        self.plan_batch(&[obs])
            .pop()
            .expect("one plan per observation")
    }
    fn plan_world_batch(&self, obs: &[&Observation]) -> Vec<Vec<[f64; 2]>> {
        self.plan_batch(obs)
            .into_iter()
            .zip(obs)
            .map(|(plan, o)| plan.iter().map(|p| o.to_world(*p)).collect())
            .collect()
    }
}

impl LearnedPlanner {
    /// Plans for a batch of observations: features normalised row by row, one batched MLP
    /// forward ([`InferenceMlp::forward_batch`]), each row decoded by the encoding. Row i
    /// equals the plan of `obs[i]` alone, bit for bit.
    pub fn plan_batch(&self, obs: &[&Observation]) -> Vec<Plan> {
        let n_in = self.inputs.n_features();
        let mut x = vec![0.0f32; obs.len() * n_in];
        let mut f = Vec::with_capacity(n_in);
        for (o, row) in obs.iter().zip(x.chunks_mut(n_in)) {
            f.clear();
            o.push_features(self.inputs, &mut f);
            self.normalizer.apply_into(&f, row);
        }
        let y = self.mlp.forward_batch(&x, obs.len());
        y.chunks(N_OUT)
            .map(|o| {
                let out: Vec<[f64; 2]> = o.chunks(2).map(|c| [c[0] as f64, c[1] as f64]).collect();
                to_plan(&self.encoding.recover(&out))
            })
            .collect()
    }
}

/// One dense layer, weight row-major `[n_in][n_out]`.
#[derive(Clone, Debug, PartialEq)]
pub struct DenseLayer {
    pub n_in: usize,
    pub n_out: usize,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

/// The trained MLP as plain arrays: ReLU after every layer but the last.
#[derive(Clone, Debug, PartialEq)]
pub struct InferenceMlp {
    pub layers: Vec<DenseLayer>,
}

impl InferenceMlp {
    pub fn n_in(&self) -> usize {
        self.layers.first().map_or(0, |l| l.n_in)
    }
    pub fn n_out(&self) -> usize {
        self.layers.last().map_or(0, |l| l.n_out)
    }

    /// Forward one input vector: [`InferenceMlp::forward_batch`] on one row.
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        self.forward_batch(x, 1)
    }

    /// Forward `n` input rows at once (`x` row-major `[n][n_in]`), returning `[n][n_out]`:
    /// one blocked matrix product per layer, so each weight row is read once per block of
    /// rows instead of once per row (the batched lockstep rollout's replans).
    ///
    /// **Same bits as one row at a time.** Every output element is computed as
    /// `bias + x₀·w₀ + x₁·w₁ + …`, each product and sum rounded on its own (no fused
    /// multiply-add), in that order, whatever the batch size, the row's place in it, or the
    /// kernel (AVX2 when the CPU has it, else the portable one): the kernels vectorise
    /// across output columns and rows only. Tests compare against a plain per-row loop.
    pub fn forward_batch(&self, x: &[f32], n: usize) -> Vec<f32> {
        assert_eq!(
            x.len(),
            n * self.n_in(),
            "forward_batch: {n} rows of {} inputs",
            self.n_in()
        );
        let mut h = x.to_vec();
        let last = self.layers.len().saturating_sub(1);
        for (k, l) in self.layers.iter().enumerate() {
            let mut out = vec![0.0f32; n * l.n_out];
            dense_layer(l, &h, n, k != last, &mut out);
            h = out;
        }
        h
    }
}

/// `out = x · W + b` (then ReLU when `relu`) for `n` rows, with the AVX2 kernel when the CPU
/// has it, else the portable one (identical results: see [`InferenceMlp::forward_batch`]).
fn dense_layer(l: &DenseLayer, x: &[f32], n: usize, relu: bool, out: &mut [f32]) {
    assert!(x.len() >= n * l.n_in && out.len() >= n * l.n_out);
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above); the slices hold n rows (asserted).
        unsafe { avx2::dense(l, x, n, out) };
        return relu_in_place(relu, &mut out[..n * l.n_out]);
    }
    dense_portable(l, x, n, out);
    relu_in_place(relu, &mut out[..n * l.n_out]);
}

/// The ReLU epilogue, shared by both kernels.
fn relu_in_place(relu: bool, out: &mut [f32]) {
    if relu {
        for o in out.iter_mut() {
            *o = o.max(0.0);
        }
    }
}

/// The portable kernel: one row at a time, `bias` then `+= x_i · w_i` for i = 0, 1, ….
fn dense_portable(l: &DenseLayer, x: &[f32], n: usize, out: &mut [f32]) {
    let m = l.n_out;
    for (xr, o) in x.chunks_exact(l.n_in).zip(out.chunks_exact_mut(m)).take(n) {
        o.copy_from_slice(&l.bias);
        for (&xi, wr) in xr.iter().zip(l.weight.chunks_exact(m)) {
            for (o, w) in o.iter_mut().zip(wr) {
                *o += xi * w;
            }
        }
    }
}

/// The AVX2 kernel: blocks of up to 4 rows × 16 (one row: 64, two rows: 32; then 8) output
/// columns held in registers
/// across the whole input dimension, then the leftover columns one by one. Products and
/// sums are separate instructions (`vmulps`, `vaddps`), so every element is rounded exactly
/// as in the portable kernel.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::DenseLayer;
    use std::arch::x86_64::*;

    /// # Safety
    /// The CPU must have AVX2; `x` holds `n` rows of `l.n_in`, `out` `n` rows of `l.n_out`.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn dense(l: &DenseLayer, x: &[f32], n: usize, out: &mut [f32]) {
        let (k, m) = (l.n_in, l.n_out);
        let mut r0 = 0;
        while r0 < n {
            let rows = (n - r0).min(4);
            let mut j = 0;
            // SAFETY (all blocks): rows r0..r0+rows < n and columns j..j+8V ≤ m.
            unsafe {
                // At least 8 independent accumulators, so the adds' latency is hidden.
                match rows {
                    1 => j = columns::<8>(l, x, out, r0, rows, j),
                    2 => j = columns::<4>(l, x, out, r0, rows, j),
                    _ => {}
                }
                j = columns::<2>(l, x, out, r0, rows, j);
                j = columns::<1>(l, x, out, r0, rows, j);
            }
            for r in r0..r0 + rows {
                for jj in j..m {
                    let mut v = l.bias[jj];
                    for i in 0..k {
                        v += x[r * k + i] * l.weight[i * m + jj];
                    }
                    out[r * m + jj] = v;
                }
            }
            r0 += rows;
        }
    }

    /// Blocks of `rows` rows (1 to 4) × 8·V columns from column `j` on, while they fit;
    /// returns the first column left.
    ///
    /// # Safety
    /// As [`dense`], with rows `r0..r0+rows` inside `x` and `out`.
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn columns<const V: usize>(
        l: &DenseLayer,
        x: &[f32],
        out: &mut [f32],
        r0: usize,
        rows: usize,
        mut j: usize,
    ) -> usize {
        while j + 8 * V <= l.n_out {
            // SAFETY: the caller's rows, and columns j..j+8V ≤ n_out.
            unsafe {
                match rows {
                    4 => block::<4, V>(l, x, out, r0, j),
                    3 => block::<3, V>(l, x, out, r0, j),
                    2 => block::<2, V>(l, x, out, r0, j),
                    _ => block::<1, V>(l, x, out, r0, j),
                }
            }
            j += 8 * V;
        }
        j
    }

    /// Rows `r0..r0+R`, columns `j..j+8V`.
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn block<const R: usize, const V: usize>(
        l: &DenseLayer,
        x: &[f32],
        out: &mut [f32],
        r0: usize,
        j: usize,
    ) {
        let (k, m) = (l.n_in, l.n_out);
        let (w, b, xp, op) = (
            l.weight.as_ptr(),
            l.bias.as_ptr(),
            x.as_ptr(),
            out.as_mut_ptr(),
        );
        // SAFETY: the caller keeps every index in bounds (see `dense`).
        unsafe {
            let mut acc = [[_mm256_setzero_ps(); V]; R];
            for row in acc.iter_mut() {
                for (v, a) in row.iter_mut().enumerate() {
                    *a = _mm256_loadu_ps(b.add(j + 8 * v));
                }
            }
            for i in 0..k {
                let mut wv = [_mm256_setzero_ps(); V];
                for (v, wv) in wv.iter_mut().enumerate() {
                    *wv = _mm256_loadu_ps(w.add(i * m + j + 8 * v));
                }
                for (r, row) in acc.iter_mut().enumerate() {
                    let xb = _mm256_set1_ps(*xp.add((r0 + r) * k + i));
                    for (a, wv) in row.iter_mut().zip(&wv) {
                        *a = _mm256_add_ps(*a, _mm256_mul_ps(xb, *wv));
                    }
                }
            }
            for (r, row) in acc.iter().enumerate() {
                for (v, a) in row.iter().enumerate() {
                    _mm256_storeu_ps(op.add((r0 + r) * m + j + 8 * v), *a);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{RngExt, SeedableRng};

    fn layer(rng: &mut StdRng, n_in: usize, n_out: usize) -> DenseLayer {
        DenseLayer {
            n_in,
            n_out,
            weight: (0..n_in * n_out)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect(),
            bias: (0..n_out).map(|_| rng.random_range(-0.5..0.5)).collect(),
        }
    }

    /// The plain per-row loop the kernels must reproduce bit for bit.
    fn reference(mlp: &InferenceMlp, x: &[f32]) -> Vec<f32> {
        let mut h = x.to_vec();
        let last = mlp.layers.len() - 1;
        for (k, l) in mlp.layers.iter().enumerate() {
            let mut out = l.bias.clone();
            for (i, &xi) in h.iter().enumerate() {
                for (o, w) in out
                    .iter_mut()
                    .zip(&l.weight[i * l.n_out..(i + 1) * l.n_out])
                {
                    *o += xi * w;
                }
            }
            if k != last {
                out.iter_mut().for_each(|o| *o = o.max(0.0));
            }
            h = out;
        }
        h
    }

    #[test]
    fn batched_forward_equals_one_row_at_a_time_bit_for_bit() {
        let mut rng = StdRng::seed_from_u64(7);
        // Widths that are and are not multiples of the 16-column block, and the shipped shape.
        for widths in [
            vec![16, 256, 256, 12],
            vec![124, 256, 256, 12],
            vec![5, 20, 7, 12],
            vec![3, 12],
        ] {
            let mlp = InferenceMlp {
                layers: widths
                    .windows(2)
                    .map(|w| layer(&mut rng, w[0], w[1]))
                    .collect(),
            };
            for n in [1, 2, 3, 4, 5, 7, 8, 9, 39] {
                let x: Vec<f32> = (0..n * widths[0])
                    .map(|_| rng.random_range(-3.0..3.0))
                    .collect();
                let y = mlp.forward_batch(&x, n);
                assert_eq!(y.len(), n * 12);
                for r in 0..n {
                    let row = &x[r * widths[0]..(r + 1) * widths[0]];
                    let want = reference(&mlp, row);
                    let one = mlp.forward(row);
                    let got = &y[r * 12..(r + 1) * 12];
                    let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
                    assert_eq!(
                        bits(got),
                        bits(&want),
                        "widths {widths:?}, batch {n}, row {r}"
                    );
                    assert_eq!(bits(&one), bits(&want), "widths {widths:?}, one row");
                }
            }
        }
    }

    #[test]
    fn both_kernels_give_the_same_bits() {
        let mut rng = StdRng::seed_from_u64(11);
        let l = layer(&mut rng, 37, 45);
        let n = 6;
        let x: Vec<f32> = (0..n * 37).map(|_| rng.random_range(-2.0..2.0)).collect();
        let mut portable = vec![0.0; n * 45];
        dense_portable(&l, &x, n, &mut portable);
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            let mut avx2 = vec![0.0; n * 45];
            // SAFETY: checked just above.
            unsafe { avx2::dense(&l, &x, n, &mut avx2) };
            assert_eq!(
                portable.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                avx2.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            );
        }
    }
}
