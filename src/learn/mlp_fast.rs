//! Fast, deterministic, single-threaded training of the planner MLP (hidden ReLU layers,
//! linear output) with the encoding losses and AdamW, without a tensor framework: row-major
//! buffers allocated once, our own sgemm, the optimiser update applied to each layer as
//! soon as its gradients are ready.
//!
//! **Same bytes on every CPU.** Every matmul output element is one sequential chain of fused
//! multiply-adds over `k = 0, 1, …` starting from `+0.0`, then its epilogue (bias, ReLU, ReLU
//! mask). The AVX-512 kernel (16 lanes), the AVX2 + FMA kernel (8 lanes) and the portable
//! scalar kernel (`f32::mul_add`) vectorise across output columns only and block `k` only
//! by carrying the accumulator through memory, so they round identically; everything else
//! (loss, column sums, AdamW) is element-wise IEEE arithmetic or runs in a fixed order.
//! A checkpoint therefore does not depend on which kernel the CPU gets (the tests train
//! with every kernel the machine has and compare bytes).
//!
//! The semantics follow the burn reference in [`crate::learn::model`] (same initialisation from
//! our seeded RNG, [`crate::learn::model::encoding_loss`], burn 0.22's AdamW: β = (0.9, 0.999),
//! ε = 1e-5 added to √v̂, bias-corrected moments, decoupled decay `w·(1 − lr·wd)`), in
//! burn flex's order of operations: tests check steps against burn for every encoding ×
//! loss, and on the shapes tested (and every planner the shipped scenarios train) the
//! weights come out equal to burn's bit for bit.

use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use std::time::Instant;

use crate::learn::model::{ModelConfig, OptimConfig};
use crate::planner::encoding::{Encoding, Loss};
use crate::planner::{DenseLayer, InferenceMlp};

// ---------------------------------------------------------------------------------------
// Kernels

/// Which matmul kernel runs. All of them give bit-identical results.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Isa {
    /// x86-64 AVX-512F, 16 lanes.
    Avx512,
    /// x86-64 AVX2 + FMA, 8 lanes.
    Avx2,
    /// Portable Rust (`f32::mul_add`), any CPU.
    Scalar,
}

impl Isa {
    pub const ALL: [Isa; 3] = [Isa::Avx512, Isa::Avx2, Isa::Scalar];

    /// The fastest kernel this CPU runs.
    pub fn best() -> Isa {
        Isa::ALL
            .into_iter()
            .find(|i| i.is_available())
            .unwrap_or(Isa::Scalar)
    }

    pub fn is_available(self) -> bool {
        match self {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => {
                std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(not(target_arch = "x86_64"))]
            Isa::Avx512 | Isa::Avx2 => false,
            Isa::Scalar => true,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Isa::Avx512 => "avx512",
            Isa::Avx2 => "avx2+fma",
            Isa::Scalar => "scalar",
        }
    }
}

impl std::fmt::Display for Isa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// `k` is processed in blocks of this many steps (the accumulator goes through C between
/// blocks, which does not change any rounding).
const KC: usize = 256;

/// What happens to an output element after its dot product.
#[derive(Clone, Copy)]
enum Epi {
    None,
    /// `+ bias[j]`.
    Bias(*const f32),
    /// `relu(· + bias[j])`, with `relu(v) = 0 if v ≤ 0 else v` (NaN propagates).
    BiasRelu(*const f32),
    /// `0 if h[i][j] ≤ 0 else ·` (ReLU backward; `h` has row stride `ldh`).
    ReluMask(*const f32, usize),
}

/// `C[m×n] (row stride ldc) = epi(A·B)`, `A[i][p] = a[i·rs_a + p·cs_a]`,
/// `B[p][j] = b[p·rs_b + j·cs_b]`.
#[derive(Clone, Copy)]
struct Gemm {
    m: usize,
    n: usize,
    k: usize,
    a: *const f32,
    rs_a: usize,
    cs_a: usize,
    b: *const f32,
    rs_b: usize,
    cs_b: usize,
    c: *mut f32,
    ldc: usize,
    epi: Epi,
}

/// Scratch buffers of the SIMD kernels (grown once, then reused).
#[derive(Default)]
struct Scratch {
    pack: Vec<f32>,
    apad: Vec<f32>,
}

/// Index of the last element of a strided `rows × cols` view, +1 (0 when empty).
fn extent(rows: usize, cols: usize, rs: usize, cs: usize) -> usize {
    if rows == 0 || cols == 0 {
        0
    } else {
        (rows - 1) * rs + (cols - 1) * cs + 1
    }
}

/// A strided read-only matrix view.
#[derive(Clone, Copy)]
struct View<'a> {
    data: &'a [f32],
    rs: usize,
    cs: usize,
}

fn rm(data: &[f32], ld: usize) -> View<'_> {
    View {
        data,
        rs: ld,
        cs: 1,
    }
}

/// The transpose of a row-major matrix with row stride `ld`.
fn tr(data: &[f32], ld: usize) -> View<'_> {
    View {
        data,
        rs: 1,
        cs: ld,
    }
}

/// Bounds-checked entry point of the kernels.
#[allow(clippy::too_many_arguments)]
fn gemm(
    isa: Isa,
    scratch: &mut Scratch,
    m: usize,
    n: usize,
    k: usize,
    a: View<'_>,
    b: View<'_>,
    c: &mut [f32],
    ldc: usize,
    epi: EpiRef<'_>,
) {
    assert!(
        extent(m, k, a.rs, a.cs) <= a.data.len(),
        "gemm: A out of bounds"
    );
    assert!(
        extent(k, n, b.rs, b.cs) <= b.data.len(),
        "gemm: B out of bounds"
    );
    assert!(extent(m, n, ldc, 1) <= c.len(), "gemm: C out of bounds");
    assert!(n <= ldc || m <= 1, "gemm: C rows overlap");
    let epi = match epi {
        EpiRef::None => Epi::None,
        EpiRef::Bias(b) => {
            assert!(b.len() >= n, "gemm: bias too short");
            Epi::Bias(b.as_ptr())
        }
        EpiRef::BiasRelu(b) => {
            assert!(b.len() >= n, "gemm: bias too short");
            Epi::BiasRelu(b.as_ptr())
        }
        EpiRef::ReluMask(h, ldh) => {
            assert!(extent(m, n, ldh, 1) <= h.len(), "gemm: mask out of bounds");
            Epi::ReluMask(h.as_ptr(), ldh)
        }
    };
    let g = Gemm {
        m,
        n,
        k,
        a: a.data.as_ptr(),
        rs_a: a.rs,
        cs_a: a.cs,
        b: b.data.as_ptr(),
        rs_b: b.rs,
        cs_b: b.cs,
        c: c.as_mut_ptr(),
        ldc,
        epi,
    };
    if m == 0 || n == 0 {
        return;
    }
    assert!(isa.is_available(), "gemm: {isa} kernel on a CPU without it");
    // SAFETY: the views were bounds-checked above and the kernel's CPU features are present.
    unsafe {
        if k == 0 {
            // Only the epilogue of +0.0, identical in every kernel; the SIMD drivers would
            // form pointers into an empty B.
            return gemm_scalar(&g);
        }
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => avx512::gemm(&g, scratch),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => avx2::gemm(&g, scratch),
            #[cfg(not(target_arch = "x86_64"))]
            Isa::Avx512 | Isa::Avx2 => unreachable!("checked by is_available"),
            Isa::Scalar => gemm_scalar(&g),
        }
    }
}

/// The safe form of [`Epi`].
#[derive(Clone, Copy)]
enum EpiRef<'a> {
    None,
    Bias(&'a [f32]),
    BiasRelu(&'a [f32]),
    ReluMask(&'a [f32], usize),
}

#[inline(always)]
fn relu(v: f32) -> f32 {
    if v <= 0.0 { 0.0 } else { v }
}

/// The reference semantics: one FMA chain per element, then the epilogue.
unsafe fn gemm_scalar(g: &Gemm) {
    unsafe {
        for i in 0..g.m {
            for j in 0..g.n {
                let mut acc = 0.0f32;
                for p in 0..g.k {
                    let a = *g.a.add(i * g.rs_a + p * g.cs_a);
                    let b = *g.b.add(p * g.rs_b + j * g.cs_b);
                    acc = a.mul_add(b, acc);
                }
                let v = match g.epi {
                    Epi::None => acc,
                    Epi::Bias(b) => acc + *b.add(j),
                    Epi::BiasRelu(b) => relu(acc + *b.add(j)),
                    Epi::ReluMask(h, ldh) => {
                        if *h.add(i * ldh + j) <= 0.0 {
                            0.0
                        } else {
                            acc
                        }
                    }
                };
                *g.c.add(i * g.ldc + j) = v;
            }
        }
    }
}

/// Rows `mb..mb+mlen`, columns `k0..k0+kc` of A into `apad`: with `all`, every MR-row tile
/// as a micro-panel `[tile][q][MR]`; otherwise only a last, partial tile (the full ones are
/// read in place). Padding rows are zero.
unsafe fn pack_a<const MR: usize>(
    g: &Gemm,
    k0: usize,
    kc: usize,
    mb: usize,
    mlen: usize,
    all: bool,
    apad: &mut Vec<f32>,
) {
    unsafe {
        let m_full = mlen - mlen % MR;
        if all {
            let tiles = mlen.div_ceil(MR);
            if apad.len() < tiles * MR * kc {
                apad.resize(tiles * MR * kc, 0.0);
            }
            for t in 0..tiles {
                let dst = &mut apad[t * MR * kc..(t + 1) * MR * kc];
                let rows = MR.min(mlen - t * MR);
                for r in 0..rows {
                    let src = g.a.add((mb + t * MR + r) * g.rs_a + k0 * g.cs_a);
                    for q in 0..kc {
                        dst[q * MR + r] = *src.add(q * g.cs_a);
                    }
                }
                if rows < MR {
                    for q in 0..kc {
                        dst[q * MR + rows..(q + 1) * MR].fill(0.0);
                    }
                }
            }
        } else if m_full < mlen {
            if apad.len() < MR * kc {
                apad.resize(MR * kc, 0.0);
            }
            let dst = &mut apad[..MR * kc];
            dst.fill(0.0);
            for r in 0..mlen - m_full {
                for q in 0..kc {
                    dst[q * MR + r] = *g.a.add((mb + m_full + r) * g.rs_a + (k0 + q) * g.cs_a);
                }
            }
        }
    }
}

/// Copy rows `k0..k0+kc` of B into panels of `nrf` columns, `[panel][p][nrf]`, zero-padded.
/// Returns the number of panels.
unsafe fn pack_b(g: &Gemm, k0: usize, kc: usize, nrf: usize, out: &mut Vec<f32>) -> usize {
    let panels = g.n.div_ceil(nrf);
    let need = panels * kc * nrf;
    if out.len() < need {
        out.resize(need, 0.0);
    }
    unsafe {
        for p in 0..panels {
            let n0 = p * nrf;
            let nr = nrf.min(g.n - n0);
            let dst = &mut out[p * kc * nrf..(p + 1) * kc * nrf];
            if g.cs_b == 1 {
                for (q, row) in dst.chunks_exact_mut(nrf).enumerate() {
                    let src = std::slice::from_raw_parts(g.b.add((k0 + q) * g.rs_b + n0), nr);
                    row[..nr].copy_from_slice(src);
                    row[nr..].fill(0.0);
                }
            } else {
                // Transposed source: read along its rows (contiguous when rs_b == 1).
                for j in 0..nr {
                    let col = g.b.add(k0 * g.rs_b + (n0 + j) * g.cs_b);
                    for q in 0..kc {
                        dst[q * nrf + j] = *col.add(q * g.rs_b);
                    }
                }
                if nr < nrf {
                    for row in dst.chunks_exact_mut(nrf) {
                        row[nr..].fill(0.0);
                    }
                }
            }
        }
    }
    panels
}

/// One SIMD kernel family: the same code for every lane width, expanded per target inside a
/// module that provides `V` (vector type), `L` (lanes) and the helpers `zero`, `splat`,
/// `load`, `store`, `load_n`, `store_n` (first `n` lanes), `fma`, `add`, `zero_le0`.
macro_rules! simd_kernels {
    (
        feature = $feat:tt,
        wide = ($mrw:literal, $nvw:literal),
        narrow = ($mrn:literal, $nvn:literal)
    ) => {
        use super::{Epi, Gemm, KC, Scratch};

        /// One MR × (NV·L) tile of C over `kc` steps of k.
        struct Tile {
            kc: usize,
            a: *const f32,
            rs_a: usize,
            cs_a: usize,
            b: *const f32,
            /// Distance between B rows: NV·L when packed, the source's row stride when not.
            ldb: usize,
            c: *mut f32,
            ldc: usize,
            mr: usize,
            nr: usize,
            first: bool,
            last: bool,
            epi: Epi,
        }

        #[target_feature(enable = $feat)]
        unsafe fn tile<const MR: usize, const NV: usize>(t: &Tile) {
            unsafe {
                let full = t.nr == NV * L;
                let lanes = |v: usize| t.nr.saturating_sub(v * L).min(L);
                let mut acc: [[V; NV]; MR] = [[zero(); NV]; MR];
                if !t.first {
                    for r in 0..MR {
                        if r < t.mr {
                            let c = t.c.add(r * t.ldc);
                            for v in 0..NV {
                                acc[r][v] = if full {
                                    load(c.add(v * L))
                                } else {
                                    load_n(c.add(v * L), lanes(v))
                                };
                            }
                        }
                    }
                }
                let mut a = t.a;
                let mut b = t.b;
                for _ in 0..t.kc {
                    let mut bv: [V; NV] = [zero(); NV];
                    for v in 0..NV {
                        bv[v] = load(b.add(v * L));
                    }
                    for r in 0..MR {
                        let ar = splat(*a.add(r * t.rs_a));
                        for v in 0..NV {
                            acc[r][v] = fma(ar, bv[v], acc[r][v]);
                        }
                    }
                    a = a.add(t.cs_a);
                    b = b.add(t.ldb);
                }
                if t.last {
                    match t.epi {
                        Epi::None => {}
                        Epi::Bias(bias) | Epi::BiasRelu(bias) => {
                            let relu = matches!(t.epi, Epi::BiasRelu(_));
                            for v in 0..NV {
                                let bb = if full {
                                    load(bias.add(v * L))
                                } else {
                                    load_n(bias.add(v * L), lanes(v))
                                };
                                for r in 0..MR {
                                    let x = add(acc[r][v], bb);
                                    acc[r][v] = if relu { zero_le0(x, x) } else { x };
                                }
                            }
                        }
                        Epi::ReluMask(h, ldh) => {
                            for r in 0..MR {
                                if r < t.mr {
                                    let hr = h.add(r * ldh);
                                    for v in 0..NV {
                                        let hv = if full {
                                            load(hr.add(v * L))
                                        } else {
                                            load_n(hr.add(v * L), lanes(v))
                                        };
                                        acc[r][v] = zero_le0(hv, acc[r][v]);
                                    }
                                }
                            }
                        }
                    }
                }
                for r in 0..MR {
                    if r < t.mr {
                        let c = t.c.add(r * t.ldc);
                        for v in 0..NV {
                            if full {
                                store(c.add(v * L), acc[r][v]);
                            } else {
                                store_n(c.add(v * L), acc[r][v], lanes(v));
                            }
                        }
                    }
                }
            }
        }

        /// `B` rows `k0..k0+kc` into panels of `nrf` columns, `[panel][q][nrf]`, zero-padded.
        /// A transposed `B` (`rs_b == 1`) goes through 8 × 8 register transposes.
        #[target_feature(enable = $feat)]
        unsafe fn pack_b(g: &Gemm, k0: usize, kc: usize, nrf: usize, out: &mut Vec<f32>) -> usize {
            unsafe {
                if g.cs_b == 1 || g.rs_b != 1 {
                    return super::pack_b(g, k0, kc, nrf, out);
                }
                let panels = g.n.div_ceil(nrf);
                let need = panels * kc * nrf;
                if out.len() < need {
                    out.resize(need, 0.0);
                }
                let k8 = kc - kc % 8;
                for p in 0..panels {
                    let n0 = p * nrf;
                    let nr = nrf.min(g.n - n0);
                    let dst = out.as_mut_ptr().add(p * kc * nrf);
                    let j8 = nr - nr % 8;
                    // Element (q, j) of the panel is b[(k0 + q) + (n0 + j)·cs_b].
                    let src = |q: usize, j: usize| g.b.add(k0 + q + (n0 + j) * g.cs_b);
                    for j in (0..j8).step_by(8) {
                        for q in (0..k8).step_by(8) {
                            let mut r = [_mm256_setzero_ps(); 8];
                            for (i, v) in r.iter_mut().enumerate() {
                                *v = _mm256_loadu_ps(src(q, j + i));
                            }
                            let t = transpose8(r);
                            for (i, v) in t.iter().enumerate() {
                                _mm256_storeu_ps(dst.add((q + i) * nrf + j), *v);
                            }
                        }
                        for q in k8..kc {
                            for i in 0..8 {
                                *dst.add(q * nrf + j + i) = *src(q, j + i);
                            }
                        }
                    }
                    for j in j8..nr {
                        for q in 0..kc {
                            *dst.add(q * nrf + j) = *src(q, j);
                        }
                    }
                    if nr < nrf {
                        for q in 0..kc {
                            std::ptr::write_bytes(dst.add(q * nrf + nr), 0, nrf - nr);
                        }
                    }
                }
                panels
            }
        }

        /// Rows of `r` become columns.
        #[inline]
        #[target_feature(enable = $feat)]
        fn transpose8(r: [__m256; 8]) -> [__m256; 8] {
            let t0 = _mm256_unpacklo_ps(r[0], r[1]);
            let t1 = _mm256_unpackhi_ps(r[0], r[1]);
            let t2 = _mm256_unpacklo_ps(r[2], r[3]);
            let t3 = _mm256_unpackhi_ps(r[2], r[3]);
            let t4 = _mm256_unpacklo_ps(r[4], r[5]);
            let t5 = _mm256_unpackhi_ps(r[4], r[5]);
            let t6 = _mm256_unpacklo_ps(r[6], r[7]);
            let t7 = _mm256_unpackhi_ps(r[6], r[7]);
            let s0 = _mm256_shuffle_ps::<0x44>(t0, t2);
            let s1 = _mm256_shuffle_ps::<0xee>(t0, t2);
            let s2 = _mm256_shuffle_ps::<0x44>(t1, t3);
            let s3 = _mm256_shuffle_ps::<0xee>(t1, t3);
            let s4 = _mm256_shuffle_ps::<0x44>(t4, t6);
            let s5 = _mm256_shuffle_ps::<0xee>(t4, t6);
            let s6 = _mm256_shuffle_ps::<0x44>(t5, t7);
            let s7 = _mm256_shuffle_ps::<0xee>(t5, t7);
            [
                _mm256_permute2f128_ps::<0x20>(s0, s4),
                _mm256_permute2f128_ps::<0x20>(s1, s5),
                _mm256_permute2f128_ps::<0x20>(s2, s6),
                _mm256_permute2f128_ps::<0x20>(s3, s7),
                _mm256_permute2f128_ps::<0x31>(s0, s4),
                _mm256_permute2f128_ps::<0x31>(s1, s5),
                _mm256_permute2f128_ps::<0x31>(s2, s6),
                _mm256_permute2f128_ps::<0x31>(s3, s7),
            ]
        }

        /// Loop nest: k blocks of KC (B packed once per block), row blocks of about
        /// 256 (A packed per block so it stays in L2), B panels, MR-row tiles.
        #[target_feature(enable = $feat)]
        unsafe fn gemm_tiles<const MR: usize, const NV: usize>(g: &Gemm, s: &mut Scratch) {
            unsafe {
                let nrf = NV * L;
                let mc = (256 / MR).max(1) * MR;
                let mut k0 = 0;
                loop {
                    let kc = KC.min(g.k - k0);
                    let first = k0 == 0;
                    let last = k0 + kc == g.k;
                    // B is packed unless few row tiles would reuse it: then full panels are
                    // read in place (row-major B) and only a last, partial one is packed.
                    let direct_b = g.cs_b == 1 && g.m <= 3 * MR;
                    let panels = g.n.div_ceil(nrf);
                    if !direct_b {
                        pack_b(g, k0, kc, nrf, &mut s.pack);
                    } else if g.n % nrf != 0 {
                        let n0 = (panels - 1) * nrf;
                        let edge = Gemm {
                            b: g.b.add(n0),
                            n: g.n - n0,
                            ..*g
                        };
                        pack_b(&edge, k0, kc, nrf, &mut s.pack);
                    }
                    // A with a row stride (row-major A) that several panels reuse is copied
                    // into MR-row micro-panels, `[tile][q][MR]`, so a tile's broadcasts are
                    // contiguous; otherwise only a last, partial tile is. Padding rows are
                    // zero, computed, and never stored.
                    let pack_a = g.rs_a != 1 && panels > 1;
                    let mut mb = 0;
                    while mb < g.m {
                        let mlen = mc.min(g.m - mb);
                        super::pack_a::<MR>(g, k0, kc, mb, mlen, pack_a, &mut s.apad);
                        for p in 0..panels {
                            let n0 = p * nrf;
                            let nr = nrf.min(g.n - n0);
                            let (bp, ldb) = if !direct_b {
                                (s.pack.as_ptr().add(p * kc * nrf), nrf)
                            } else if nr == nrf {
                                (g.b.add(k0 * g.rs_b + n0), g.rs_b)
                            } else {
                                (s.pack.as_ptr(), nrf)
                            };
                            let mut m0 = 0;
                            while m0 < mlen {
                                let mr = MR.min(mlen - m0);
                                let (a, rs_a, cs_a) = if pack_a {
                                    (s.apad.as_ptr().add(m0 * kc), 1, MR)
                                } else if mr == MR {
                                    (g.a.add((mb + m0) * g.rs_a + k0 * g.cs_a), g.rs_a, g.cs_a)
                                } else {
                                    (s.apad.as_ptr(), 1, MR)
                                };
                                let row = mb + m0;
                                let epi = match g.epi {
                                    Epi::None => Epi::None,
                                    Epi::Bias(b) => Epi::Bias(b.add(n0)),
                                    Epi::BiasRelu(b) => Epi::BiasRelu(b.add(n0)),
                                    Epi::ReluMask(h, ldh) => {
                                        Epi::ReluMask(h.add(row * ldh + n0), ldh)
                                    }
                                };
                                tile::<MR, NV>(&Tile {
                                    kc,
                                    a,
                                    rs_a,
                                    cs_a,
                                    b: bp,
                                    ldb,
                                    c: g.c.add(row * g.ldc + n0),
                                    ldc: g.ldc,
                                    mr,
                                    nr,
                                    first,
                                    last,
                                    epi,
                                });
                                m0 += MR;
                            }
                        }
                        mb += mlen;
                    }
                    k0 += kc;
                    if k0 >= g.k {
                        break;
                    }
                }
            }
        }

        /// Narrow outputs (n ≤ one vector) use taller tiles of one vector.
        #[target_feature(enable = $feat)]
        pub(super) unsafe fn gemm(g: &Gemm, s: &mut Scratch) {
            unsafe {
                if g.n <= $nvn * L {
                    gemm_tiles::<$mrn, $nvn>(g, s)
                } else {
                    gemm_tiles::<$mrw, $nvw>(g, s)
                }
            }
        }
    };
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;
    type V = __m512;
    const L: usize = 16;

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn zero() -> V {
        _mm512_setzero_ps()
    }
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn splat(x: f32) -> V {
        _mm512_set1_ps(x)
    }
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn load(p: *const f32) -> V {
        unsafe { _mm512_loadu_ps(p) }
    }
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn store(p: *mut f32, v: V) {
        unsafe { _mm512_storeu_ps(p, v) }
    }
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn mask(n: usize) -> __mmask16 {
        if n >= 16 { 0xffff } else { (1u16 << n) - 1 }
    }
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn load_n(p: *const f32, n: usize) -> V {
        unsafe { _mm512_maskz_loadu_ps(mask(n), p) }
    }
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn store_n(p: *mut f32, v: V, n: usize) {
        unsafe { _mm512_mask_storeu_ps(p, mask(n), v) }
    }
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn fma(a: V, b: V, c: V) -> V {
        _mm512_fmadd_ps(a, b, c)
    }
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn add(a: V, b: V) -> V {
        _mm512_add_ps(a, b)
    }
    /// `0 where test ≤ 0 (ordered), else v`.
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn zero_le0(test: V, v: V) -> V {
        let le = _mm512_cmp_ps_mask::<_CMP_LE_OQ>(test, _mm512_setzero_ps());
        _mm512_mask_mov_ps(v, le, _mm512_setzero_ps())
    }

    simd_kernels!(
        feature = "avx512f,avx2,fma",
        wide = (8, 2),
        narrow = (16, 1)
    );
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;
    type V = __m256;
    const L: usize = 8;

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn zero() -> V {
        _mm256_setzero_ps()
    }
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn splat(x: f32) -> V {
        _mm256_set1_ps(x)
    }
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn load(p: *const f32) -> V {
        unsafe { _mm256_loadu_ps(p) }
    }
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn store(p: *mut f32, v: V) {
        unsafe { _mm256_storeu_ps(p, v) }
    }
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn mask(n: usize) -> __m256i {
        _mm256_cmpgt_epi32(
            _mm256_set1_epi32(n as i32),
            _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
        )
    }
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn load_n(p: *const f32, n: usize) -> V {
        unsafe { _mm256_maskload_ps(p, mask(n)) }
    }
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn store_n(p: *mut f32, v: V, n: usize) {
        unsafe { _mm256_maskstore_ps(p, mask(n), v) }
    }
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn fma(a: V, b: V, c: V) -> V {
        _mm256_fmadd_ps(a, b, c)
    }
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn add(a: V, b: V) -> V {
        _mm256_add_ps(a, b)
    }
    /// `0 where test ≤ 0 (ordered), else v`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn zero_le0(test: V, v: V) -> V {
        let le = _mm256_cmp_ps::<_CMP_LE_OQ>(test, _mm256_setzero_ps());
        _mm256_andnot_ps(le, v)
    }

    simd_kernels!(feature = "avx2,fma", wide = (6, 2), narrow = (12, 1));
}

/// `C = A·B` for row-major `A` (m × k), `B` (k × n), `C` (m × n) with `isa`'s kernel: the
/// kernel the trainer uses, for measuring its rate on a plain square matmul.
pub fn sgemm(isa: Isa, m: usize, n: usize, k: usize, a: &[f32], b: &[f32], c: &mut [f32]) {
    let mut scratch = Scratch::default();
    gemm(
        isa,
        &mut scratch,
        m,
        n,
        k,
        rm(a, k),
        rm(b, n),
        c,
        n,
        EpiRef::None,
    );
}

// ---------------------------------------------------------------------------------------
// Element-wise passes (the same IEEE operations whatever the vector width LLVM picks)

/// burn 0.22 AdamW's constants for one step.
#[derive(Clone, Copy, Debug)]
struct AdamStep {
    beta1: f32,
    beta2: f32,
    /// 1 − β₁, 1 − β₂ (in f32, as burn computes them).
    f1: f32,
    f2: f32,
    /// Bias corrections 1 − βᵗ. (Dividing by them, as burn does, costs two divisions per
    /// weight more than multiplying by their reciprocals, about 2 % of a step, but keeps
    /// the weights burn's to the bit.)
    c1: f32,
    c2: f32,
    eps: f32,
    lr: f32,
    /// `1 − lr·wd` (computed in f64, as burn does), `None` when `lr·wd == 0`.
    keep: Option<f32>,
}

/// One AdamW update of `w`, in burn's order of operations. `C1_IS_ONE`: `1 − β₁ᵗ` has
/// rounded to exactly 1 (from t ≈ 165 on), so dividing by it is the identity and is skipped.
#[inline(always)]
fn adamw_loop<const C1_IS_ONE: bool, const DECAY: bool>(
    s: &AdamStep,
    w: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
) {
    let n = w.len();
    let (g, m, v) = (&g[..n], &mut m[..n], &mut v[..n]);
    let keep = s.keep.unwrap_or(1.0);
    for i in 0..n {
        let gi = g[i];
        let mi = m[i] * s.beta1 + gi * s.f1;
        let vi = v[i] * s.beta2 + (gi * gi) * s.f2;
        m[i] = mi;
        v[i] = vi;
        let mh = if C1_IS_ONE { mi } else { mi / s.c1 };
        let delta = mh / ((vi / s.c2).sqrt() + s.eps);
        let wd = if DECAY { w[i] * keep } else { w[i] };
        w[i] = wd - delta * s.lr;
    }
}

#[inline(always)]
fn adamw_body(s: &AdamStep, w: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
    match (s.c1 == 1.0, s.keep.is_some()) {
        (true, true) => adamw_loop::<true, true>(s, w, g, m, v),
        (true, false) => adamw_loop::<true, false>(s, w, g, m, v),
        (false, true) => adamw_loop::<false, true>(s, w, g, m, v),
        (false, false) => adamw_loop::<false, false>(s, w, g, m, v),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn adamw_avx512(s: &AdamStep, w: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
    adamw_body(s, w, g, m, v)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn adamw_avx2(s: &AdamStep, w: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
    adamw_body(s, w, g, m, v)
}

fn adamw(isa: Isa, s: &AdamStep, w: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
    assert!(g.len() == w.len() && m.len() == w.len() && v.len() == w.len());
    match isa {
        // SAFETY: the trainer only holds an ISA its CPU has (checked at construction).
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { adamw_avx512(s, w, g, m, v) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { adamw_avx2(s, w, g, m, v) },
        _ => adamw_body(s, w, g, m, v),
    }
}

/// `out[j] = Σ_r x[r][j]`, rows in order (the bias gradient).
#[inline(always)]
fn colsum_body(x: &[f32], rows: usize, cols: usize, out: &mut [f32]) {
    let out = &mut out[..cols];
    out.fill(0.0);
    for row in x[..rows * cols].chunks_exact(cols) {
        for (o, &v) in out.iter_mut().zip(row) {
            *o += v;
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn colsum_avx512(x: &[f32], rows: usize, cols: usize, out: &mut [f32]) {
    colsum_body(x, rows, cols, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn colsum_avx2(x: &[f32], rows: usize, cols: usize, out: &mut [f32]) {
    colsum_body(x, rows, cols, out)
}

fn colsum(isa: Isa, x: &[f32], rows: usize, cols: usize, out: &mut [f32]) {
    match isa {
        // SAFETY: as in `adamw`.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { colsum_avx512(x, rows, cols, out) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { colsum_avx2(x, rows, cols, out) },
        _ => colsum_body(x, rows, cols, out),
    }
}

/// `sign(e)` as burn flex computes it: 0 for 0 and NaN.
fn sign(e: f32) -> f32 {
    if e.is_nan() || e == 0.0 {
        0.0
    } else {
        1.0f32.copysign(e)
    }
}

/// The batch loss of [`crate::learn::model::encoding_loss`] (mean over every element) and its
/// gradient with respect to `out`, written to `dout`. `out`, `truth`, `dout` are
/// `rows × n` row-major with `n = 2m` (x, y per step). Everything is computed in burn flex's
/// order of operations, so loss and gradient are burn's to the bit: the error terms, the
/// f32 sum in memory order divided by the count, `sign(e)·(1/N)` or `2e·(1/N)`.
fn encoding_loss_grad(
    encoding: Encoding,
    loss: Loss,
    out: &[f32],
    truth: &[f32],
    rows: usize,
    n: usize,
    dout: &mut [f32],
) -> f32 {
    let count = rows * n;
    let inv = (1.0f64 / count as f64) as f32;
    let mut sum = -0.0f32; // as `Iterator::sum` for f32 starts
    for r in 0..rows {
        let o = &out[r * n..(r + 1) * n];
        let p = &truth[r * n..(r + 1) * n];
        let d = &mut dout[r * n..(r + 1) * n];
        // Σ_{i ≤ t} o_i per axis (burn's cumsum).
        let mut cum = [0.0f32; 2];
        for i in 0..n {
            let e = match encoding {
                Encoding::Relative => p[i] - o[i],
                Encoding::Delta => {
                    let prev = if i < 2 { 0.0 } else { p[i - 2] };
                    (p[i] - prev) - o[i]
                }
                Encoding::ResidualChain | Encoding::ResidualChainDetached => {
                    let c = &mut cum[i % 2];
                    *c = if i < 2 { o[i] } else { *c + o[i] };
                    let before = *c - o[i];
                    (p[i] - before) - o[i]
                }
            };
            // dℓ/de, scaled by the mean's 1/N.
            let s = match loss {
                Loss::L1 => {
                    sum += e.abs();
                    sign(e) * inv
                }
                Loss::L2 => {
                    sum += e * e;
                    2.0 * e * inv
                }
            };
            // e = … − o_t: dℓ/do_t = −s_t.
            d[i] = -s;
        }
        if encoding == Encoding::ResidualChain {
            // And through Σ_{i<t} o_i: dℓ/do_t = −Σ_{t' ≥ t} s_t', summed from the end.
            for axis in 0..2 {
                let mut acc = 0.0f32;
                for i in (axis..n).step_by(2).rev() {
                    acc += -d[i];
                    d[i] = -acc;
                }
            }
        }
    }
    sum / count as f32
}

// ---------------------------------------------------------------------------------------
// The trainer

/// One dense layer's weights, gradients and AdamW moments (weight row-major `[n_in][n_out]`).
#[derive(Clone)]
struct Layer {
    n_in: usize,
    n_out: usize,
    w: Vec<f32>,
    b: Vec<f32>,
    gw: Vec<f32>,
    gb: Vec<f32>,
    mw: Vec<f32>,
    vw: Vec<f32>,
    mb: Vec<f32>,
    vb: Vec<f32>,
}

/// The planner MLP's weights initialised as [`crate::learn::model::Mlp::new`] does: per layer, the
/// weight (row-major `[n_in][n_out]`) then the bias, each `U(−1/√n_in, 1/√n_in)` from one
/// `StdRng` seeded with `seed`.
pub fn init_layers(cfg: &ModelConfig, seed: u64) -> Vec<DenseLayer> {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut dims = vec![cfg.n_in];
    dims.extend(&cfg.hidden);
    dims.push(cfg.n_out);
    dims.windows(2)
        .map(|d| {
            let (n_in, n_out) = (d[0], d[1]);
            let bound = 1.0 / (n_in as f32).sqrt();
            let weight = (0..n_in * n_out)
                .map(|_| rng.random_range(-bound..bound))
                .collect();
            let bias = (0..n_out)
                .map(|_| rng.random_range(-bound..bound))
                .collect();
            DenseLayer {
                n_in,
                n_out,
                weight,
                bias,
            }
        })
        .collect()
}

/// Training the planner MLP with our own kernels (see the module docs).
pub struct FastTrainer {
    layers: Vec<Layer>,
    encoding: Encoding,
    loss: Loss,
    lr: f64,
    weight_decay: f64,
    beta1: f32,
    beta2: f32,
    eps: f32,
    /// Optimiser steps taken.
    time: i32,
    isa: Isa,
    /// Rows the activation buffers hold.
    cap: usize,
    /// Output of each layer (after ReLU for hidden layers), `cap × n_out`.
    acts: Vec<Vec<f32>>,
    /// Loss gradient with respect to each layer's output.
    grads: Vec<Vec<f32>>,
    scratch: Scratch,
}

impl FastTrainer {
    /// With the fastest kernel this CPU has.
    pub fn new(
        cfg: &ModelConfig,
        opt: &OptimConfig,
        encoding: Encoding,
        loss: Loss,
        seed: u64,
    ) -> Self {
        Self::with_isa(cfg, opt, encoding, loss, seed, Isa::best())
    }

    /// With a given kernel (all give the same bytes; this is for tests and benchmarks).
    /// Panics if the CPU lacks it, or if `cfg.n_out` is not a positive even number
    /// (x, y per step).
    pub fn with_isa(
        cfg: &ModelConfig,
        opt: &OptimConfig,
        encoding: Encoding,
        loss: Loss,
        seed: u64,
        isa: Isa,
    ) -> Self {
        assert!(
            isa.is_available(),
            "the {isa} kernel needs a CPU feature this one lacks"
        );
        assert!(
            cfg.n_out > 0 && cfg.n_out.is_multiple_of(2) && cfg.n_in > 0,
            "the planner MLP maps n_in > 0 inputs to (x, y) pairs, got {} → {}",
            cfg.n_in,
            cfg.n_out
        );
        assert!(
            cfg.hidden.iter().all(|&h| h > 0),
            "hidden widths must be positive, got {:?}",
            cfg.hidden
        );
        let layers = init_layers(cfg, seed)
            .into_iter()
            .map(|l| {
                let (nw, nb) = (l.weight.len(), l.bias.len());
                Layer {
                    n_in: l.n_in,
                    n_out: l.n_out,
                    w: l.weight,
                    b: l.bias,
                    gw: vec![0.0; nw],
                    gb: vec![0.0; nb],
                    mw: vec![0.0; nw],
                    vw: vec![0.0; nw],
                    mb: vec![0.0; nb],
                    vb: vec![0.0; nb],
                }
            })
            .collect::<Vec<_>>();
        let n = layers.len();
        FastTrainer {
            layers,
            encoding,
            loss,
            lr: opt.lr,
            weight_decay: opt.weight_decay,
            // burn 0.22 `AdamWConfig` defaults.
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-5,
            time: 0,
            isa,
            cap: 0,
            acts: vec![Vec::new(); n],
            grads: vec![Vec::new(); n],
            scratch: Scratch::default(),
        }
    }

    pub fn isa(&self) -> Isa {
        self.isa
    }

    fn n_in(&self) -> usize {
        self.layers[0].n_in
    }

    fn n_out(&self) -> usize {
        self.layers[self.layers.len() - 1].n_out
    }

    fn ensure_capacity(&mut self, rows: usize) {
        if rows <= self.cap {
            return;
        }
        for (l, layer) in self.layers.iter().enumerate() {
            self.acts[l].resize(rows * layer.n_out, 0.0);
            self.grads[l].resize(rows * layer.n_out, 0.0);
        }
        self.cap = rows;
    }

    /// One AdamW step on a batch (`x`: rows × n_in, `y`: rows × n_out, row-major, positions
    /// in metres). Returns the batch loss before the step. Panics if the lengths do not
    /// describe the same positive number of rows.
    pub fn step(&mut self, x: &[f32], y: &[f32]) -> f32 {
        self.step_timed(x, y).0
    }

    /// [`Self::step`], also returning the seconds spent in forward + loss and in backward +
    /// update.
    pub fn step_timed(&mut self, x: &[f32], y: &[f32]) -> (f32, f64, f64) {
        let (n_in, n_out) = (self.n_in(), self.n_out());
        let rows = x.len() / n_in;
        assert!(
            rows > 0 && x.len() == rows * n_in && y.len() == rows * n_out,
            "training batch: {} inputs and {} targets are not the same positive number of rows of {n_in} and {n_out}",
            x.len(),
            y.len()
        );
        let t0 = Instant::now();
        self.ensure_capacity(rows);
        let loss = self.forward_loss(x, y, rows);
        let t1 = Instant::now();
        self.backward_update(x, rows);
        let t2 = Instant::now();
        (loss, (t1 - t0).as_secs_f64(), (t2 - t1).as_secs_f64())
    }

    fn forward_loss(&mut self, x: &[f32], y: &[f32], rows: usize) -> f32 {
        let last = self.layers.len() - 1;
        for l in 0..=last {
            let layer = &self.layers[l];
            let (before, rest) = self.acts.split_at_mut(l);
            let input = if l == 0 { x } else { &before[l - 1][..] };
            let epi = if l == last {
                EpiRef::Bias(&layer.b)
            } else {
                EpiRef::BiasRelu(&layer.b)
            };
            gemm(
                self.isa,
                &mut self.scratch,
                rows,
                layer.n_out,
                layer.n_in,
                rm(input, layer.n_in),
                rm(&layer.w, layer.n_out),
                &mut rest[0],
                layer.n_out,
                epi,
            );
        }
        let n_out = self.layers[last].n_out;
        encoding_loss_grad(
            self.encoding,
            self.loss,
            &self.acts[last][..rows * n_out],
            y,
            rows,
            n_out,
            &mut self.grads[last],
        )
    }

    fn backward_update(&mut self, x: &[f32], rows: usize) {
        self.time += 1;
        let t = self.time;
        let decay = self.lr * self.weight_decay;
        let s = AdamStep {
            beta1: self.beta1,
            beta2: self.beta2,
            f1: 1.0 - self.beta1,
            f2: 1.0 - self.beta2,
            c1: 1.0 - self.beta1.powi(t),
            c2: 1.0 - self.beta2.powi(t),
            eps: self.eps,
            lr: self.lr as f32,
            keep: (decay != 0.0).then_some((1.0 - decay) as f32),
        };
        for l in (0..self.layers.len()).rev() {
            let (n_in, n_out) = (self.layers[l].n_in, self.layers[l].n_out);
            let (gbefore, grest) = self.grads.split_at_mut(l);
            let g = &grest[0][..rows * n_out];
            let input = if l == 0 { x } else { &self.acts[l - 1][..] };
            // The gradient of the layer below, through this layer's weights (before they are
            // updated) and the ReLU.
            if l > 0 {
                gemm(
                    self.isa,
                    &mut self.scratch,
                    rows,
                    n_in,
                    n_out,
                    rm(g, n_out),
                    tr(&self.layers[l].w, n_out),
                    &mut gbefore[l - 1],
                    n_in,
                    EpiRef::ReluMask(&self.acts[l - 1], n_in),
                );
            }
            let layer = &mut self.layers[l];
            // dW = inputᵀ · g, db = Σ_rows g.
            gemm(
                self.isa,
                &mut self.scratch,
                n_in,
                n_out,
                rows,
                tr(input, n_in),
                rm(g, n_out),
                &mut layer.gw,
                n_out,
                EpiRef::None,
            );
            colsum(self.isa, g, rows, n_out, &mut layer.gb);
            adamw(
                self.isa,
                &s,
                &mut layer.w,
                &layer.gw,
                &mut layer.mw,
                &mut layer.vw,
            );
            adamw(
                self.isa,
                &s,
                &mut layer.b,
                &layer.gb,
                &mut layer.mb,
                &mut layer.vb,
            );
        }
    }

    /// The gradients of the last step, per layer (weight `[n_in][n_out]`, bias).
    pub fn gradients(&self) -> Vec<DenseLayer> {
        self.layers
            .iter()
            .map(|l| DenseLayer {
                n_in: l.n_in,
                n_out: l.n_out,
                weight: l.gw.clone(),
                bias: l.gb.clone(),
            })
            .collect()
    }

    /// The current weights.
    pub fn to_inference(&self) -> InferenceMlp {
        InferenceMlp {
            layers: self
                .layers
                .iter()
                .map(|l| DenseLayer {
                    n_in: l.n_in,
                    n_out: l.n_out,
                    weight: l.w.clone(),
                    bias: l.b.clone(),
                })
                .collect(),
        }
    }

    /// The current weights as safetensors bytes ([`dense_safetensors`]).
    pub fn to_safetensors(&self) -> Vec<u8> {
        dense_safetensors(&self.to_inference().layers)
    }
}

// ---------------------------------------------------------------------------------------
// Checkpoints

/// Safetensors bytes of an MLP with a fixed layout, so equal weights give equal bytes: the
/// tensor names and shapes of burn-store's files for [`crate::learn::model::Mlp`]
/// (`hidden.<i>.weight` `[n_in, n_out]`, `hidden.<i>.bias`, `output.*`, F32 little-endian),
/// sorted by name, data in the same order, and a fixed `__metadata__`. burn-store reads them
/// ([`crate::learn::model::Mlp::from_safetensors`]).
pub fn dense_safetensors(layers: &[DenseLayer]) -> Vec<u8> {
    let last = layers.len().saturating_sub(1);
    let mut tensors: Vec<(String, Vec<usize>, &[f32])> = Vec::new();
    for (i, l) in layers.iter().enumerate() {
        let prefix = if i == last {
            "output".to_string()
        } else {
            format!("hidden.{i}")
        };
        tensors.push((format!("{prefix}.bias"), vec![l.n_out], &l.bias));
        tensors.push((format!("{prefix}.weight"), vec![l.n_in, l.n_out], &l.weight));
    }
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    let mut header =
        String::from(r#"{"__metadata__":{"format":"safetensors","producer":"sim-eval"}"#);
    let mut offset = 0usize;
    for (name, shape, data) in &tensors {
        let end = offset + 4 * data.len();
        let dims = shape
            .iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join(",");
        header.push_str(&format!(
            r#","{name}":{{"dtype":"F32","shape":[{dims}],"data_offsets":[{offset},{end}]}}"#
        ));
        offset = end;
    }
    header.push('}');
    while header.len() % 8 != 0 {
        header.push(' ');
    }
    let mut bytes = Vec::with_capacity(8 + header.len() + offset);
    bytes.extend_from_slice(&(header.len() as u64).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for (_, _, data) in &tensors {
        for v in data.iter() {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    bytes
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::model::{Mlp, encoding_loss, training_device};
    use burn::optim::{AdamWConfig, GradientsParams};
    use burn::tensor::{Device, Tensor, TensorData};
    use rand_distr::{Distribution, Normal};

    fn available() -> Vec<Isa> {
        Isa::ALL.into_iter().filter(|i| i.is_available()).collect()
    }

    fn randn(n: usize, scale: f32, rng: &mut StdRng) -> Vec<f32> {
        let unit = Normal::new(0.0f32, 1.0).unwrap();
        (0..n).map(|_| scale * unit.sample(rng)).collect()
    }

    /// Every kernel gives the scalar kernel's bits, and the scalar kernel is a matmul.
    #[test]
    fn kernels_agree_bit_for_bit_and_compute_the_product() {
        let mut rng = StdRng::seed_from_u64(3);
        let shapes = [
            (1, 1, 1),
            (5, 3, 7),
            (13, 12, 16),
            (24, 17, 9),
            (25, 33, 40),
            (37, 65, 300), // k spans two blocks
            (7, 12, 513),
            (64, 256, 48),
            (24, 70, 300), // few row tiles: B read in place, last panel packed
            (18, 40, 20),
            (4, 20, 0), // empty sums: only the epilogue
        ];
        for &(m, n, k) in &shapes {
            for layout in 0..3 {
                // 0: A·B, 1: A·Bᵀ (B stored n × k), 2: Aᵀ·B (A stored k × m).
                let a = randn(m * k, 1.0, &mut rng);
                let b = randn(k * n, 1.0, &mut rng);
                let h = randn(m * n, 1.0, &mut rng);
                let bias = randn(n, 1.0, &mut rng);
                let (av, bv) = match layout {
                    0 => (rm(&a, k), rm(&b, n)),
                    1 => (rm(&a, k), tr(&b, k)),
                    _ => (tr(&a, m), rm(&b, n)),
                };
                let at = |i: usize, p: usize| av.data[i * av.rs + p * av.cs] as f64;
                let bt = |p: usize, j: usize| bv.data[p * bv.rs + j * bv.cs] as f64;
                for e in 0..4 {
                    let epi = match e {
                        0 => EpiRef::None,
                        1 => EpiRef::Bias(&bias),
                        2 => EpiRef::BiasRelu(&bias),
                        _ => EpiRef::ReluMask(&h, n),
                    };
                    let run = |isa: Isa| {
                        // Row stride n + 3 checks that the padding between rows stays untouched.
                        let mut c = vec![f32::NAN; m * (n + 3)];
                        gemm(
                            isa,
                            &mut Scratch::default(),
                            m,
                            n,
                            k,
                            av,
                            bv,
                            &mut c,
                            n + 3,
                            epi,
                        );
                        c
                    };
                    let want = run(Isa::Scalar);
                    for isa in available() {
                        let got = run(isa);
                        assert!(
                            got.iter()
                                .zip(&want)
                                .all(|(x, y)| x.to_bits() == y.to_bits()),
                            "{isa} differs from scalar at m {m} n {n} k {k} layout {layout} epi {e}"
                        );
                    }
                    for i in 0..m {
                        for j in 0..n {
                            let dot: f64 = (0..k).map(|p| at(i, p) * bt(p, j)).sum();
                            let v = match e {
                                0 => dot,
                                1 => dot + bias[j] as f64,
                                2 => (dot + bias[j] as f64).max(0.0),
                                _ => {
                                    if h[i * n + j] <= 0.0 {
                                        0.0
                                    } else {
                                        dot
                                    }
                                }
                            };
                            let got = want[i * (n + 3) + j] as f64;
                            assert!(
                                (got - v).abs() <= 1e-4 * (1.0 + k as f64).sqrt(),
                                "m {m} n {n} k {k} layout {layout} epi {e}: {got} vs {v}"
                            );
                        }
                        assert!(
                            want[i * (n + 3) + n..(i + 1) * (n + 3)]
                                .iter()
                                .all(|v| v.is_nan())
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn initialisation_is_burns() {
        let cfg = ModelConfig {
            n_in: 16,
            hidden: vec![37, 19],
            n_out: 12,
        };
        let burn = Mlp::new(&cfg, 11, &Device::flex()).to_inference().unwrap();
        assert_eq!(init_layers(&cfg, 11), burn.layers);
    }

    fn max_rel(a: &[f32], b: &[f32]) -> f64 {
        assert_eq!(a.len(), b.len());
        let scale = b
            .iter()
            .map(|v| v.abs() as f64)
            .fold(0.0, f64::max)
            .max(1e-30);
        a.iter()
            .zip(b)
            .map(|(x, y)| (*x as f64 - *y as f64).abs())
            .fold(0.0, f64::max)
            / scale
    }

    fn max_abs(a: &[f32], b: &[f32]) -> f64 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (*x as f64 - *y as f64).abs())
            .fold(0.0, f64::max)
    }

    /// Three steps (so the moments and bias corrections matter) of the fast path against burn
    /// flex + autodiff + AdamW: loss, every gradient, every updated weight.
    #[test]
    fn steps_match_burn_for_every_encoding_and_loss() {
        for hidden in [vec![40, 23], vec![]] {
            steps_match_burn(&ModelConfig {
                n_in: 16,
                hidden,
                n_out: 12,
            });
        }
    }

    fn steps_match_burn(cfg: &ModelConfig) {
        let cfg = cfg.clone();
        let opt = OptimConfig {
            lr: 1e-2,
            weight_decay: 1e-2,
        };
        let rows = 37;
        let mut rng = StdRng::seed_from_u64(5);
        let batches: Vec<(Vec<f32>, Vec<f32>)> = (0..3)
            .map(|_| {
                (
                    randn(rows * 16, 1.0, &mut rng),
                    randn(rows * 12, 5.0, &mut rng),
                )
            })
            .collect();
        let device = training_device();
        let (mut worst_loss, mut worst_grad, mut worst_w) = (0.0f64, 0.0f64, 0.0f64);
        for encoding in Encoding::ALL {
            for loss in Loss::ALL {
                for isa in available() {
                    let mut fast = FastTrainer::with_isa(&cfg, &opt, encoding, loss, 9, isa);
                    let mut model = Mlp::new(&cfg, 9, &device);
                    let mut optim = AdamWConfig::new()
                        .with_weight_decay(opt.weight_decay as f32)
                        .init();
                    for (step, (x, y)) in batches.iter().enumerate() {
                        let what = format!("{encoding} {loss} {isa} step {step}");
                        let xt =
                            Tensor::<2>::from_data(TensorData::new(x.clone(), [rows, 16]), &device);
                        let yt =
                            Tensor::<2>::from_data(TensorData::new(y.clone(), [rows, 12]), &device);
                        let l = encoding_loss(encoding, loss, model.forward(xt), yt);
                        let burn_loss = l.clone().into_scalar::<f32>();
                        let grads = l.backward();
                        let burn_grads = model.gradients(&grads).unwrap();
                        let grads = GradientsParams::from_grads(grads, &model);
                        model = optim.step(opt.lr, model, grads);
                        let burn_w = model.to_inference().unwrap();

                        let fast_loss = fast.step(x, y);
                        let rel = ((fast_loss - burn_loss) / burn_loss).abs() as f64;
                        assert!(rel < 1e-6, "{what}: loss {fast_loss} vs {burn_loss}");
                        worst_loss = worst_loss.max(rel);
                        for (k, (f, b)) in fast.gradients().iter().zip(&burn_grads).enumerate() {
                            assert!(
                                b.weight.iter().any(|g| *g != 0.0),
                                "{what}: layer {k} has no gradient"
                            );
                            let (gw, gb) =
                                (max_rel(&f.weight, &b.weight), max_rel(&f.bias, &b.bias));
                            assert!(
                                gw < 1e-5 && gb < 1e-5,
                                "{what}: layer {k} gradient differs by {gw:e} / {gb:e} of its largest element"
                            );
                            worst_grad = worst_grad.max(gw).max(gb);
                        }
                        for (k, (f, b)) in fast
                            .to_inference()
                            .layers
                            .iter()
                            .zip(&burn_w.layers)
                            .enumerate()
                        {
                            let (dw, db) =
                                (max_abs(&f.weight, &b.weight), max_abs(&f.bias, &b.bias));
                            assert!(
                                dw < 1e-6 && db < 1e-6,
                                "{what}: layer {k} weights differ by {dw:e} / {db:e}"
                            );
                            worst_w = worst_w.max(dw).max(db);
                        }
                    }
                }
            }
        }
        eprintln!(
            "fast vs burn, worst: loss {worst_loss:e} relative, gradients {worst_grad:e} of the largest element, weights {worst_w:e} absolute"
        );
    }

    /// 200 steps, past the point where 1 − β₁ᵗ rounds to 1 (the update then skips that
    /// division), against burn.
    #[test]
    fn a_long_run_stays_with_burn() {
        let cfg = ModelConfig {
            n_in: 16,
            hidden: vec![24, 20],
            n_out: 12,
        };
        let opt = OptimConfig {
            lr: 3e-3,
            weight_decay: 1e-4,
        };
        let rows = 21;
        let mut rng = StdRng::seed_from_u64(8);
        let batches: Vec<(Vec<f32>, Vec<f32>)> = (0..4)
            .map(|_| {
                (
                    randn(rows * 16, 1.0, &mut rng),
                    randn(rows * 12, 5.0, &mut rng),
                )
            })
            .collect();
        let device = training_device();
        let (encoding, loss) = (Encoding::ResidualChain, Loss::L1);
        let mut fast = FastTrainer::new(&cfg, &opt, encoding, loss, 3);
        let mut model = Mlp::new(&cfg, 3, &device);
        let mut optim = AdamWConfig::new()
            .with_weight_decay(opt.weight_decay as f32)
            .init();
        for step in 0..200 {
            let (x, y) = &batches[step % batches.len()];
            let xt = Tensor::<2>::from_data(TensorData::new(x.clone(), [rows, 16]), &device);
            let yt = Tensor::<2>::from_data(TensorData::new(y.clone(), [rows, 12]), &device);
            let l = encoding_loss(encoding, loss, model.forward(xt), yt);
            let burn_loss = l.clone().into_scalar::<f32>();
            let grads = GradientsParams::from_grads(l.backward(), &model);
            model = optim.step(opt.lr, model, grads);
            let fast_loss = fast.step(x, y);
            assert!(
                ((fast_loss - burn_loss) / burn_loss).abs() < 1e-5,
                "step {step}: loss {fast_loss} vs {burn_loss}"
            );
        }
        let (f, b) = (fast.to_inference(), model.to_inference().unwrap());
        let mut worst = 0.0f64;
        for (f, b) in f.layers.iter().zip(&b.layers) {
            worst = worst
                .max(max_abs(&f.weight, &b.weight))
                .max(max_abs(&f.bias, &b.bias));
        }
        assert!(worst < 1e-5, "weights differ by {worst:e} after 200 steps");
        eprintln!("after 200 steps the weights differ from burn's by at most {worst:e}");
    }

    fn train_bytes(isa: Isa, encoding: Encoding, loss: Loss, seed: u64) -> (Vec<u8>, f32, f32) {
        let cfg = ModelConfig {
            n_in: 16,
            hidden: vec![64, 33],
            n_out: 12,
        };
        let opt = OptimConfig {
            lr: 3e-3,
            weight_decay: 1e-4,
        };
        let mut t = FastTrainer::with_isa(&cfg, &opt, encoding, loss, seed, isa);
        let mut rng = StdRng::seed_from_u64(seed ^ 77);
        // A learnable target: y is a fixed linear map of x, plus a smaller last batch.
        let map = randn(16 * 12, 1.0, &mut rng);
        let batch = |rows: usize, rng: &mut StdRng| {
            let x = randn(rows * 16, 1.0, rng);
            let y: Vec<f32> = (0..rows)
                .flat_map(|r| {
                    let x = &x;
                    let map = &map;
                    (0..12).map(move |j| (0..16).map(|i| x[r * 16 + i] * map[i * 12 + j]).sum())
                })
                .collect();
            (x, y)
        };
        let data: Vec<_> = (0..6)
            .map(|i| batch(if i == 5 { 19 } else { 50 }, &mut rng))
            .collect();
        let mut first = f32::NAN;
        let mut last = f32::NAN;
        for epoch in 0..40 {
            for (i, (x, y)) in data.iter().enumerate() {
                last = t.step(x, y);
                if epoch == 0 && i == 0 {
                    first = last;
                }
            }
        }
        (t.to_safetensors(), first, last)
    }

    /// Same seed, same bytes, whichever kernel runs: the check that checkpoints do not depend
    /// on the CPU kind (AVX-512, AVX2, neither).
    #[test]
    fn same_seed_gives_identical_checkpoint_bytes_with_every_kernel() {
        for (encoding, loss) in [
            (Encoding::ResidualChain, Loss::L1),
            (Encoding::Delta, Loss::L2),
        ] {
            let (want, first, last) = train_bytes(Isa::Scalar, encoding, loss, 4);
            assert!(last < 0.5 * first, "{encoding} {loss}: {first} -> {last}");
            for isa in available() {
                let (got, _, _) = train_bytes(isa, encoding, loss, 4);
                assert!(
                    got == want,
                    "{encoding} {loss}: {isa} bytes differ from scalar"
                );
                assert!(train_bytes(isa, encoding, loss, 4).0 == got);
            }
            assert!(train_bytes(Isa::best(), encoding, loss, 5).0 != want);
        }
    }

    #[test]
    fn training_reduces_the_loss_for_every_encoding_and_loss() {
        for encoding in Encoding::ALL {
            for loss in Loss::ALL {
                let (_, first, last) = train_bytes(Isa::best(), encoding, loss, 1);
                assert!(last < 0.8 * first, "{encoding} {loss}: {first} -> {last}");
            }
        }
    }

    #[test]
    fn checkpoints_have_a_fixed_header_and_load_in_burn_store_like_old_ones() {
        use burn_store::{ModuleSnapshot, SafetensorsStore};
        let cfg = ModelConfig {
            n_in: 16,
            hidden: vec![8, 8, 8, 8, 8, 8, 8, 8, 8, 8, 8], // hidden.10 sorts before hidden.2
            n_out: 12,
        };
        let device = Device::flex();
        let m = Mlp::new(&cfg, 2, &device);
        let inf = m.to_inference().unwrap();
        let bytes = dense_safetensors(&inf.layers);
        assert_eq!(bytes, m.to_safetensors().unwrap());
        let hlen = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        assert_eq!(hlen % 8, 0);
        assert_eq!(
            bytes.len(),
            8 + hlen
                + 4 * (inf
                    .layers
                    .iter()
                    .map(|l| l.weight.len() + l.bias.len())
                    .sum::<usize>())
        );
        let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + hlen]).unwrap();
        assert_eq!(header["__metadata__"]["producer"], "sim-eval");
        assert_eq!(
            header["hidden.10.weight"]["shape"],
            serde_json::json!([8, 8])
        );
        let back = Mlp::from_safetensors(&cfg, bytes, "new.safetensors").unwrap();
        assert_eq!(back.to_inference().unwrap(), inf);
        // A file from burn-store's own writer (what earlier builds wrote) still loads.
        let mut store = SafetensorsStore::from_bytes(None);
        m.save_into(&mut store).unwrap();
        let old = store.get_bytes().unwrap();
        let back = Mlp::from_safetensors(&cfg, old, "old.safetensors").unwrap();
        assert_eq!(back.to_inference().unwrap(), inf);
    }

    #[test]
    fn a_smaller_batch_after_a_bigger_one_ignores_the_stale_rows() {
        let cfg = ModelConfig {
            n_in: 4,
            hidden: vec![9],
            n_out: 2,
        };
        let opt = OptimConfig {
            lr: 1e-3,
            weight_decay: 0.0,
        };
        let mut rng = StdRng::seed_from_u64(1);
        let (bx, by) = (randn(40 * 4, 1.0, &mut rng), randn(40 * 2, 1.0, &mut rng));
        let (x, y) = (randn(5 * 4, 1.0, &mut rng), randn(5 * 2, 1.0, &mut rng));
        let mut a = FastTrainer::new(&cfg, &opt, Encoding::Relative, Loss::L2, 0);
        a.step(&bx, &by);
        // The same state with fresh (empty) buffers.
        let mut c = FastTrainer::new(&cfg, &opt, Encoding::Relative, Loss::L2, 0);
        c.layers = a.layers.clone();
        c.time = a.time;
        assert_eq!(a.step(&x, &y).to_bits(), c.step(&x, &y).to_bits());
        assert_eq!(a.to_safetensors(), c.to_safetensors());
    }

    /// The whole pipeline (`train::train` on mini_train, 3 epochs, early stopping off and on):
    /// the same seed writes the same `model.safetensors` bytes. Skipped without the data.
    #[test]
    fn same_seed_same_checkpoint_bytes_through_train() {
        use crate::data::nuscenes::{LoadOptions, load_nuscenes};
        use crate::learn::train::{DataSpec, TrainSpec, train};
        let Some(root) = std::env::var_os("NUSCENES_DATAROOT")
            .map(std::path::PathBuf::from)
            .filter(|p| p.join("v1.0-mini").is_dir())
        else {
            eprintln!("skipped: NUSCENES_DATAROOT does not hold v1.0-mini");
            return;
        };
        let scenes = crate::data::splits::split_scenes("v1.0-mini", "mini_train").unwrap();
        let logs = load_nuscenes(
            &root,
            &LoadOptions {
                scenes: Some(scenes.clone()),
                load_maps: false,
                ..LoadOptions::default()
            },
        )
        .unwrap();
        let data = DataSpec {
            version: "v1.0-mini".into(),
            train_scenes: scenes,
            val_scenes: Vec::new(),
        };
        for early_stopping in [None, Some(2)] {
            let spec = TrainSpec {
                epochs: 3,
                seed: 6,
                hidden: vec![64, 64],
                encoding: Encoding::ResidualChain,
                early_stopping,
                ..TrainSpec::default()
            };
            let a = train(&spec, &logs, data.clone(), None).unwrap();
            let b = train(&spec, &logs, data.clone(), None).unwrap();
            assert!(
                a.weights == b.weights,
                "{early_stopping:?}: same seed, other bytes"
            );
            let c = train(&TrainSpec { seed: 7, ..spec }, &logs, data.clone(), None).unwrap();
            assert!(a.weights != c.weights);
        }
    }
}
