//! Batched f32 kernels of the perceptron, shared by inference and training.
//!
//! Samples travel in blocks of [`BLOCK`] lanes, one [`Lanes`] array per neuron, so that a
//! dense layer keeps a tile of output neurons for a whole block in registers while it walks
//! the inputs. The kernels are written once against [`Simd`], eight f32 lanes at a time;
//! [`dispatch`] runs them with AVX2+FMA where the CPU has them, else with portable code.

/// Samples per block: two vectors of eight.
pub const BLOCK: usize = 16;

/// One neuron's values for the samples of a block.
pub type Lanes = [f32; BLOCK];

/// Output neurons computed together, sharing each input load.
const TILE: usize = 4;

/// Eight f32 lanes and the operations the kernels need.
pub trait Simd: Copy {
    type V: Copy;
    fn splat(self, x: f32) -> Self::V;
    fn load(self, x: &[f32; 8]) -> Self::V;
    fn store(self, v: Self::V, out: &mut [f32; 8]);
    /// `a·b + c`.
    fn mul_add(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    fn mul(self, a: Self::V, b: Self::V) -> Self::V;
    fn div(self, a: Self::V, b: Self::V) -> Self::V;
    /// `min(max(x, lo), hi)`.
    fn clamp(self, x: Self::V, lo: f32, hi: f32) -> Self::V;
}

/// Plain arrays: what every target can run, vectorised as far as the compiler manages.
#[derive(Clone, Copy)]
pub struct Portable;

impl Simd for Portable {
    type V = [f32; 8];

    #[inline(always)]
    fn splat(self, x: f32) -> Self::V {
        [x; 8]
    }
    #[inline(always)]
    fn load(self, x: &[f32; 8]) -> Self::V {
        *x
    }
    #[inline(always)]
    fn store(self, v: Self::V, out: &mut [f32; 8]) {
        *out = v;
    }
    #[inline(always)]
    fn mul_add(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V {
        std::array::from_fn(|l| a[l] * b[l] + c[l])
    }
    #[inline(always)]
    fn mul(self, a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|l| a[l] * b[l])
    }
    #[inline(always)]
    fn div(self, a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|l| a[l] / b[l])
    }
    #[inline(always)]
    fn clamp(self, x: Self::V, lo: f32, hi: f32) -> Self::V {
        x.map(|v| v.max(lo).min(hi))
    }
}

/// AVX2 with FMA. Only [`dispatch`] makes one, after checking that the CPU has both, which
/// is what makes the intrinsics below sound.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub struct Avx2Fma(());

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Avx2Fma, Simd};
    use std::arch::x86_64::*;

    // SAFETY (every block below): an `Avx2Fma` exists only on a CPU with AVX2 and FMA, and
    // the loads and stores go through references to exactly eight f32.
    impl Simd for Avx2Fma {
        type V = __m256;

        #[inline(always)]
        fn splat(self, x: f32) -> __m256 {
            unsafe { _mm256_set1_ps(x) }
        }
        #[inline(always)]
        fn load(self, x: &[f32; 8]) -> __m256 {
            unsafe { _mm256_loadu_ps(x.as_ptr()) }
        }
        #[inline(always)]
        fn store(self, v: __m256, out: &mut [f32; 8]) {
            unsafe { _mm256_storeu_ps(out.as_mut_ptr(), v) }
        }
        #[inline(always)]
        fn mul_add(self, a: __m256, b: __m256, c: __m256) -> __m256 {
            unsafe { _mm256_fmadd_ps(a, b, c) }
        }
        #[inline(always)]
        fn mul(self, a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_mul_ps(a, b) }
        }
        #[inline(always)]
        fn div(self, a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_div_ps(a, b) }
        }
        #[inline(always)]
        fn clamp(self, x: __m256, lo: f32, hi: f32) -> __m256 {
            unsafe { _mm256_min_ps(_mm256_max_ps(x, _mm256_set1_ps(lo)), _mm256_set1_ps(hi)) }
        }
    }
}

/// A computation that [`dispatch`] runs with the best instruction set available.
pub trait Kernel {
    type Output;
    fn run<S: Simd>(self, simd: S) -> Self::Output;
}

/// Runs `kernel` with AVX2+FMA where the CPU has them, else portably.
pub fn dispatch<K: Kernel>(kernel: K) -> K::Output {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU supports every feature `run_avx2` is compiled for.
        return unsafe { run_avx2(kernel, Avx2Fma(())) };
    }
    kernel.run(Portable)
}

/// Compiles the kernel, inlined, for AVX2+FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn run_avx2<K: Kernel>(kernel: K, simd: Avx2Fma) -> K::Output {
    kernel.run(simd)
}

/// The two vectors of a block.
#[inline(always)]
fn halves(x: &Lanes) -> &[[f32; 8]] {
    x.as_chunks::<8>().0
}

#[inline(always)]
fn halves_mut(x: &mut Lanes) -> &mut [[f32; 8]] {
    x.as_chunks_mut::<8>().0
}

/// Rational approximation of tanh (Eigen's `generic_fast_tanh_float`): absolute error
/// about 1e-7, branch-free, so it vectorises where `f32::tanh` is a libm call per lane.
#[inline(always)]
fn tanh<S: Simd>(s: S, x: S::V) -> S::V {
    // Beyond this the f32 result is ±1 and the polynomials would overflow.
    let x = s.clamp(x, -7.905_311, 7.905_311);
    let x2 = s.mul(x, x);
    let mut p = s.splat(-2.760_768_5e-16);
    for c in [
        2.000_188e-13,
        -8.604_672e-11,
        5.122_297e-8,
        1.485_722_4e-5,
        6.372_619_3e-4,
        4.893_524_6e-3,
    ] {
        p = s.mul_add(p, x2, s.splat(c));
    }
    let mut q = s.splat(1.198_258_4e-6);
    for c in [1.185_347e-4, 2.268_434_6e-3, 4.893_525e-3] {
        q = s.mul_add(q, x2, s.splat(c));
    }
    s.div(s.mul(x, p), q)
}

/// One dense layer over a block: `output[o] = act(Σ_i weights[o·n_in + i]·input[i] + bias[o])`,
/// with `n_in = input.len()`, `weights` row-major (outputs × inputs).
#[inline(always)]
pub fn dense<S: Simd>(
    s: S,
    weights: &[f32],
    bias: &[f32],
    tanh_activation: bool,
    input: &[Lanes],
    output: &mut [Lanes],
) {
    let n_in = input.len();
    let row = |o: usize| (&weights[o * n_in..(o + 1) * n_in], bias[o]);
    let mut o = 0;
    while o + TILE <= output.len() {
        let rows = std::array::from_fn(|r| row(o + r));
        dense_tile::<TILE, S>(s, rows, tanh_activation, input, &mut output[o..o + TILE]);
        o += TILE;
    }
    while o < output.len() {
        dense_tile::<1, S>(s, [row(o)], tanh_activation, input, &mut output[o..o + 1]);
        o += 1;
    }
}

/// `R` output neurons of a dense layer, accumulated in registers.
#[inline(always)]
fn dense_tile<const R: usize, S: Simd>(
    s: S,
    rows: [(&[f32], f32); R],
    tanh_activation: bool,
    input: &[Lanes],
    output: &mut [Lanes],
) {
    let weights = rows.map(|(w, _)| &w[..input.len()]);
    let mut acc = rows.map(|(_, b)| [s.splat(b); 2]);
    for (i, x) in input.iter().enumerate() {
        let x = halves(x);
        let x = [s.load(&x[0]), s.load(&x[1])];
        for (acc, w) in acc.iter_mut().zip(&weights) {
            let w = s.splat(w[i]);
            acc[0] = s.mul_add(w, x[0], acc[0]);
            acc[1] = s.mul_add(w, x[1], acc[1]);
        }
    }
    for (acc, out) in acc.iter().zip(output) {
        for (&v, out) in acc.iter().zip(halves_mut(out)) {
            let v = if tanh_activation { tanh(s, v) } else { v };
            s.store(v, out);
        }
    }
}

/// `delta[o] *= 1 − h[o]²`: a delta through tanh, given tanh's output `h`.
#[inline(always)]
pub fn tanh_backward<S: Simd>(s: S, delta: &mut [Lanes], h: &[Lanes]) {
    for (d, h) in delta.iter_mut().zip(h) {
        for (d, h) in halves_mut(d).iter_mut().zip(halves(h)) {
            let h = s.load(h);
            let factor = s.mul_add(s.mul(h, h), s.splat(-1.0), s.splat(1.0));
            let v = s.mul(s.load(d), factor);
            s.store(v, d);
        }
    }
}

/// Weight gradient of one layer over a batch, `grad[o·n_in + i] = Σ_s delta[o]_s·input[i]_s`.
/// `deltas` holds `n_out` lanes per block, block after block (padded lanes zero);
/// `inputs` holds the same samples one after another, `n_in.div_ceil(8)` vectors each
/// (zero past `n_in`). A tile of outputs × eight inputs stays in registers for the whole
/// batch, so there are no horizontal sums.
#[inline(always)]
pub fn weight_gradient<S: Simd>(
    s: S,
    deltas: &[Lanes],
    inputs: &[[f32; 8]],
    grad: &mut [f32],
    n_out: usize,
) {
    let n_in = grad.len() / n_out;
    let chunks = n_in.div_ceil(8);
    for chunk in 0..chunks {
        let columns = chunk * 8..(chunk * 8 + 8).min(n_in);
        let column = inputs.iter().skip(chunk).step_by(chunks);
        let mut store = |o: usize, acc: &[S::V]| {
            for (r, &v) in acc.iter().enumerate() {
                let mut values = [0.0; 8];
                s.store(v, &mut values);
                let row = &mut grad[(o + r) * n_in..(o + r + 1) * n_in];
                row[columns.clone()].copy_from_slice(&values[..columns.len()]);
            }
        };
        let mut o = 0;
        while o + TILE <= n_out {
            store(
                o,
                &gradient_tile::<TILE, S>(s, deltas, n_out, o, column.clone()),
            );
            o += TILE;
        }
        while o < n_out {
            store(
                o,
                &gradient_tile::<1, S>(s, deltas, n_out, o, column.clone()),
            );
            o += 1;
        }
    }
}

/// Outputs `o..o + R` of [`weight_gradient`] for one column of eight inputs.
#[inline(always)]
fn gradient_tile<'a, const R: usize, S: Simd>(
    s: S,
    deltas: &[Lanes],
    n_out: usize,
    o: usize,
    column: impl Iterator<Item = &'a [f32; 8]>,
) -> [S::V; R] {
    let mut acc = [s.splat(0.0); R];
    for (sample, x) in column.enumerate() {
        let x = s.load(x);
        let block = &deltas[(sample / BLOCK) * n_out + o..][..R];
        for (acc, d) in acc.iter_mut().zip(block) {
            *acc = s.mul_add(s.splat(d[sample % BLOCK]), x, *acc);
        }
    }
    acc
}

/// Stores a block's activations sample by sample, `vectors` eight-lane vectors each (zero
/// past the layer's width): the layout [`weight_gradient`] reads.
#[inline(always)]
pub fn sample_major(block: &[Lanes], out: &mut [[f32; 8]]) {
    let vectors = out.len() / BLOCK;
    for (lane, sample) in out.chunks_exact_mut(vectors).enumerate() {
        let flat = sample.as_flattened_mut();
        flat.fill(0.0);
        for (value, neuron) in flat.iter_mut().zip(block) {
            *value = neuron[lane];
        }
    }
}

/// Bias gradient: `grad[o] = Σ_s delta[o]_s`.
pub fn bias_gradient(deltas: &[Lanes], grad: &mut [f32]) {
    grad.fill(0.0);
    for block in deltas.chunks_exact(grad.len()) {
        for (g, d) in grad.iter_mut().zip(block) {
            *g += d.iter().sum::<f32>();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Tanh(Vec<f32>);
    impl Kernel for Tanh {
        type Output = Vec<f32>;
        fn run<S: Simd>(self, s: S) -> Vec<f32> {
            apply_tanh(s, &self.0)
        }
    }

    fn apply_tanh<S: Simd>(s: S, xs: &[f32]) -> Vec<f32> {
        xs.chunks_exact(8)
            .flat_map(|c| {
                let mut out = [0.0; 8];
                s.store(tanh(s, s.load(c.try_into().unwrap())), &mut out);
                out
            })
            .collect()
    }

    #[test]
    fn fast_tanh_is_within_a_microunit_of_tanh() {
        let xs: Vec<f32> = (0..8000).map(|i| (i as f32 - 4000.0) / 250.0).collect();
        for (name, ys) in [
            ("portable", apply_tanh(Portable, &xs)),
            ("dispatched", dispatch(Tanh(xs.clone()))),
        ] {
            for (x, y) in xs.iter().zip(ys) {
                let exact = f64::from(*x).tanh();
                assert!(
                    (f64::from(y) - exact).abs() < 1e-6,
                    "{name}: tanh({x}) = {y}"
                );
            }
        }
    }

    #[test]
    fn portable_and_dispatched_kernels_agree_with_a_naive_product() {
        let (n_in, n_out, blocks) = (7, 6, 3);
        let value = |k: usize| ((k * 7919) % 1000) as f32 / 500.0 - 1.0;
        let weights: Vec<f32> = (0..n_in * n_out).map(value).collect();
        let bias: Vec<f32> = (0..n_out).map(|k| value(k + 31)).collect();
        let input: Vec<Lanes> = (0..n_in)
            .map(|i| std::array::from_fn(|l| value(i * BLOCK + l + 77)))
            .collect();
        let deltas: Vec<Lanes> = (0..blocks * n_out)
            .map(|k| std::array::from_fn(|l| value(k * BLOCK + l + 5)))
            .collect();
        let inputs: Vec<Lanes> = (0..blocks * n_in)
            .map(|k| std::array::from_fn(|l| value(k * BLOCK + l + 500)))
            .collect();

        struct Run<'a>(&'a [f32], &'a [f32], &'a [Lanes], &'a [Lanes], &'a [Lanes]);
        impl Kernel for Run<'_> {
            type Output = (Vec<Lanes>, Vec<f32>);
            fn run<S: Simd>(self, s: S) -> Self::Output {
                let Run(weights, bias, input, deltas, inputs) = self;
                let (n_in, n_out) = (input.len(), bias.len());
                let mut output = vec![[0.0; BLOCK]; n_out];
                dense(s, weights, bias, true, input, &mut output);
                let vectors = BLOCK * n_in.div_ceil(8);
                let mut by_sample = vec![[0.0; 8]; inputs.len() / n_in * vectors];
                for (b, out) in inputs.chunks(n_in).zip(by_sample.chunks_mut(vectors)) {
                    sample_major(b, out);
                }
                let mut grad = vec![0.0; n_in * n_out];
                weight_gradient(s, deltas, &by_sample, &mut grad, n_out);
                (output, grad)
            }
        }
        let args = || Run(&weights, &bias, &input, &deltas, &inputs);
        for (output, grad) in [args().run(Portable), dispatch(args())] {
            for o in 0..n_out {
                for l in 0..BLOCK {
                    let z: f64 = f64::from(bias[o])
                        + (0..n_in)
                            .map(|i| f64::from(weights[o * n_in + i] * input[i][l]))
                            .sum::<f64>();
                    assert!((f64::from(output[o][l]) - z.tanh()).abs() < 1e-5);
                }
                for i in 0..n_in {
                    let g: f64 = (0..blocks * BLOCK)
                        .map(|s| {
                            let (b, l) = (s / BLOCK, s % BLOCK);
                            f64::from(deltas[b * n_out + o][l] * inputs[b * n_in + i][l])
                        })
                        .sum();
                    assert!((f64::from(grad[o * n_in + i]) - g).abs() < 1e-4, "{o} {i}");
                }
            }
        }
    }
}
