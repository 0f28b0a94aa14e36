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
            .map(|(plan, o)| {
                let placed = o.frame.placed(&o.origin);
                plan.iter().map(|p| placed.to_world(*p)).collect()
            })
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
    /// kernel (AVX-512 or AVX2 when the CPU has it, else the portable one): the kernels
    /// vectorise across output columns and rows only. Tests compare against a plain per-row
    /// loop.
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

/// `out = x · W + b` (then ReLU when `relu`) for `n` rows, with the widest kernel the CPU
/// has: AVX-512, AVX2, else the portable one (identical results: see
/// [`InferenceMlp::forward_batch`]).
fn dense_layer(l: &DenseLayer, x: &[f32], n: usize, relu: bool, out: &mut [f32]) {
    assert!(x.len() >= n * l.n_in && out.len() >= n * l.n_out);
    match Kernel::best() {
        // SAFETY: `best` checked that the CPU has the kernel's feature; the slices hold n
        // rows (asserted).
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => unsafe { avx512::dense(l, x, n, out) },
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 => unsafe { avx2::dense(l, x, n, out) },
        Kernel::Portable => dense_portable(l, x, n, out),
    }
    relu_in_place(relu, &mut out[..n * l.n_out]);
}

/// The dense kernels (all give the same bits).
#[derive(Clone, Copy, Debug, PartialEq)]
enum Kernel {
    #[cfg(target_arch = "x86_64")]
    Avx512,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    Portable,
}

impl Kernel {
    /// The widest kernel this CPU runs.
    fn best() -> Kernel {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx512f") {
                return Kernel::Avx512;
            }
            if std::is_x86_feature_detected!("avx2") {
                return Kernel::Avx2;
            }
        }
        Kernel::Portable
    }
}

/// The ReLU epilogue, shared by every kernel.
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

/// The SIMD kernels, one per vector width: blocks of up to 4 rows × `V` vectors of output
/// columns held in registers across the whole input dimension (the fewer the rows, the more
/// columns, up to `ACC` accumulators), then narrower blocks, then the leftover columns (fewer
/// than a vector) through masked loads and stores. Products and sums are separate
/// instructions (`vmulps`, `vaddps`), so every element is rounded exactly as in the portable
/// kernel.
macro_rules! simd_kernel {
    (
        $name:ident, $feature:literal, $vec:ty, $lanes:literal, $acc:literal,
        $zero:ident, $load:ident, $store:ident, $set1:ident, $add:ident, $mul:ident,
        $load_tail:path, $store_tail:path
    ) => {
        #[cfg(target_arch = "x86_64")]
        pub(super) mod $name {
            use super::DenseLayer;
            use std::arch::x86_64::*;

            /// # Safety
            /// The CPU must have the module's feature; `x` holds `n` rows of `l.n_in`, `out`
            /// `n` rows of `l.n_out`.
            #[target_feature(enable = $feature)]
            pub(crate) unsafe fn dense(l: &DenseLayer, x: &[f32], n: usize, out: &mut [f32]) {
                let mut r0 = 0;
                while r0 < n {
                    let rows = (n - r0).min(4);
                    // SAFETY: rows r0..r0+rows < n, and every block stays within n_out.
                    unsafe {
                        let j = columns(l, x, out, r0, rows, 0);
                        if j < l.n_out {
                            rows_block::<1, true>(l, x, out, r0, rows, j);
                        }
                    }
                    r0 += rows;
                }
            }

            /// Every column block of this width for rows `r0..r0+rows`, widest first, from
            /// column `j` on; returns the first column left.
            ///
            /// # Safety
            /// As [`dense`], with rows `r0..r0+rows` inside `x` and `out`.
            #[target_feature(enable = $feature)]
            unsafe fn columns(
                l: &DenseLayer,
                x: &[f32],
                out: &mut [f32],
                r0: usize,
                rows: usize,
                mut j: usize,
            ) -> usize {
                // At least 8 independent accumulators where the rows allow, so the adds'
                // latency is hidden.
                // SAFETY (all): the caller's rows; `run` keeps columns within n_out.
                unsafe {
                    let most = $acc / rows;
                    if most >= 8 {
                        j = run::<8>(l, x, out, r0, rows, j);
                    }
                    if most >= 4 {
                        j = run::<4>(l, x, out, r0, rows, j);
                    }
                    j = run::<2>(l, x, out, r0, rows, j);
                    run::<1>(l, x, out, r0, rows, j)
                }
            }

            /// Blocks of `rows` rows × `V` vectors from column `j` on, while they fit.
            #[target_feature(enable = $feature)]
            #[inline]
            unsafe fn run<const V: usize>(
                l: &DenseLayer,
                x: &[f32],
                out: &mut [f32],
                r0: usize,
                rows: usize,
                mut j: usize,
            ) -> usize {
                while j + $lanes * V <= l.n_out {
                    // SAFETY: the caller's rows, and columns j..j+lanes·V ≤ n_out.
                    unsafe { rows_block::<V, false>(l, x, out, r0, rows, j) };
                    j += $lanes * V;
                }
                j
            }

            /// [`block`] for `rows` (1 to 4) rows from `r0`.
            #[target_feature(enable = $feature)]
            #[inline]
            unsafe fn rows_block<const V: usize, const TAIL: bool>(
                l: &DenseLayer,
                x: &[f32],
                out: &mut [f32],
                r0: usize,
                rows: usize,
                j: usize,
            ) {
                // SAFETY: the caller's rows and columns.
                unsafe {
                    match rows {
                        4 => block::<4, V, TAIL>(l, x, out, r0, j),
                        3 => block::<3, V, TAIL>(l, x, out, r0, j),
                        2 => block::<2, V, TAIL>(l, x, out, r0, j),
                        _ => block::<1, V, TAIL>(l, x, out, r0, j),
                    }
                }
            }

            /// Rows `r0..r0+R`, columns `j..j+lanes·V`; with `TAIL` (and `V` = 1), the
            /// columns `j..n_out` left (fewer than a vector), through masked loads and
            /// stores that touch no other column.
            #[target_feature(enable = $feature)]
            #[inline]
            unsafe fn block<const R: usize, const V: usize, const TAIL: bool>(
                l: &DenseLayer,
                x: &[f32],
                out: &mut [f32],
                r0: usize,
                j: usize,
            ) {
                let (k, m) = (l.n_in, l.n_out);
                let left = m - j;
                let (w, b, xp, op) = (
                    l.weight.as_ptr(),
                    l.bias.as_ptr(),
                    x.as_ptr(),
                    out.as_mut_ptr(),
                );
                // SAFETY: the caller keeps every index in bounds (see `dense`).
                unsafe {
                    let mut acc: [[$vec; V]; R] = [[$zero(); V]; R];
                    let load = |p: *const f32| if TAIL { $load_tail(p, left) } else { $load(p) };
                    for row in acc.iter_mut() {
                        for (v, a) in row.iter_mut().enumerate() {
                            *a = load(b.add(j + $lanes * v));
                        }
                    }
                    for i in 0..k {
                        let mut wv: [$vec; V] = [$zero(); V];
                        for (v, wv) in wv.iter_mut().enumerate() {
                            *wv = load(w.add(i * m + j + $lanes * v));
                        }
                        for (r, row) in acc.iter_mut().enumerate() {
                            let xb = $set1(*xp.add((r0 + r) * k + i));
                            for (a, wv) in row.iter_mut().zip(&wv) {
                                *a = $add(*a, $mul(xb, *wv));
                            }
                        }
                    }
                    for (r, row) in acc.iter().enumerate() {
                        for (v, a) in row.iter().enumerate() {
                            let p = op.add((r0 + r) * m + j + $lanes * v);
                            if TAIL {
                                $store_tail(p, left, *a)
                            } else {
                                $store(p, *a)
                            }
                        }
                    }
                }
            }
        }
    };
}

simd_kernel!(
    avx2,
    "avx2",
    __m256,
    8,
    8,
    _mm256_setzero_ps,
    _mm256_loadu_ps,
    _mm256_storeu_ps,
    _mm256_set1_ps,
    _mm256_add_ps,
    _mm256_mul_ps,
    super::tails::load8,
    super::tails::store8
);
simd_kernel!(
    avx512,
    "avx512f",
    __m512,
    16,
    16,
    _mm512_setzero_ps,
    _mm512_loadu_ps,
    _mm512_storeu_ps,
    _mm512_set1_ps,
    _mm512_add_ps,
    _mm512_mul_ps,
    super::tails::load16,
    super::tails::store16
);

/// Masked loads and stores of the first `n` (fewer than a vector) lanes: the other lanes'
/// memory is not touched (loads give 0 there).
#[cfg(target_arch = "x86_64")]
mod tails {
    use std::arch::x86_64::*;

    /// The AVX2 lane mask of the first `n` lanes.
    #[target_feature(enable = "avx2")]
    #[inline]
    fn mask8(n: usize) -> __m256i {
        let idx = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), idx)
    }
    /// # Safety
    /// `p..p+n` is readable.
    #[target_feature(enable = "avx2")]
    #[inline]
    pub(super) unsafe fn load8(p: *const f32, n: usize) -> __m256 {
        // SAFETY: only the first n lanes are read.
        unsafe { _mm256_maskload_ps(p, mask8(n)) }
    }
    /// # Safety
    /// `p..p+n` is writable.
    #[target_feature(enable = "avx2")]
    #[inline]
    pub(super) unsafe fn store8(p: *mut f32, n: usize, a: __m256) {
        // SAFETY: only the first n lanes are written.
        unsafe { _mm256_maskstore_ps(p, mask8(n), a) }
    }
    /// # Safety
    /// `p..p+n` is readable.
    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(super) unsafe fn load16(p: *const f32, n: usize) -> __m512 {
        // SAFETY: only the first n lanes are read.
        unsafe { _mm512_maskz_loadu_ps(((1u32 << n) - 1) as u16, p) }
    }
    /// # Safety
    /// `p..p+n` is writable.
    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(super) unsafe fn store16(p: *mut f32, n: usize, a: __m512) {
        // SAFETY: only the first n lanes are written.
        unsafe { _mm512_mask_storeu_ps(p, ((1u32 << n) - 1) as u16, a) }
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
    fn every_kernel_gives_the_same_bits() {
        let mut rng = StdRng::seed_from_u64(11);
        // Widths that leave tails for every block width (16-lane, 8-lane, scalar).
        for (n_in, n_out) in [(37, 45), (124, 256), (256, 12), (9, 83)] {
            let l = layer(&mut rng, n_in, n_out);
            for n in [1, 2, 3, 4, 6, 39] {
                let x: Vec<f32> = (0..n * n_in).map(|_| rng.random_range(-2.0..2.0)).collect();
                let bits = |v: &[f32]| v.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                let mut portable = vec![0.0; n * n_out];
                dense_portable(&l, &x, n, &mut portable);
                #[cfg(target_arch = "x86_64")]
                {
                    if std::is_x86_feature_detected!("avx2") {
                        let mut avx2 = vec![0.0; n * n_out];
                        // SAFETY: checked just above.
                        unsafe { avx2::dense(&l, &x, n, &mut avx2) };
                        assert_eq!(bits(&portable), bits(&avx2), "avx2 {n_in}→{n_out} ×{n}");
                    }
                    if std::is_x86_feature_detected!("avx512f") {
                        let mut avx512 = vec![0.0; n * n_out];
                        // SAFETY: checked just above.
                        unsafe { avx512::dense(&l, &x, n, &mut avx512) };
                        assert_eq!(bits(&portable), bits(&avx512), "avx512 {n_in}→{n_out} ×{n}");
                    }
                }
            }
        }
    }
}
