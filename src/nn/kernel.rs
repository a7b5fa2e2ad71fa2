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
    assert!(weights.len() >= output.len() * n_in && bias.len() >= output.len());
    // SAFETY: `tiled` asks for `o < output.len()` and `i < n_in` only, within the bounds
    // just checked. Checked indexing put a compare and a branch beside every multiply-add
    // of the innermost loop (seen in a profile; its cost alone was not measured).
    let weight = |o: usize, i: usize| unsafe { *weights.get_unchecked(o * n_in + i) };
    let bias = |o: usize| unsafe { *bias.get_unchecked(o) };
    tiled(s, weight, bias, tanh_activation, input, output);
}

/// A layer's deltas carried back to its inputs, `delta_in[i] = Σ_o weights[o·n_in + i]·delta[o]`,
/// with `weights` as [`dense`] takes them: the transposed product, without a transposed copy.
#[inline(always)]
pub fn dense_back<S: Simd>(s: S, weights: &[f32], delta: &[Lanes], delta_in: &mut [Lanes]) {
    let n_in = delta_in.len();
    assert!(weights.len() >= delta.len() * n_in);
    // SAFETY: as in `dense`: `i < delta_in.len()` and `o < delta.len()`, checked just above.
    let weight = |i: usize, o: usize| unsafe { *weights.get_unchecked(o * n_in + i) };
    tiled(s, weight, |_| 0.0, false, delta, delta_in);
}

/// `output[o] = act(Σ_i weight(o, i)·input[i] + bias(o))` in tiles of outputs.
#[inline(always)]
fn tiled<S: Simd>(
    s: S,
    weight: impl Fn(usize, usize) -> f32 + Copy,
    bias: impl Fn(usize) -> f32 + Copy,
    tanh_activation: bool,
    input: &[Lanes],
    output: &mut [Lanes],
) {
    let mut o = 0;
    while o + TILE <= output.len() {
        dense_tile::<TILE, S>(s, o, weight, bias, tanh_activation, input, &mut output[o..]);
        o += TILE;
    }
    // The narrow layers (three outputs) keep their outputs in registers together too.
    let out = &mut output[o..];
    match out.len() {
        3 => dense_tile::<3, S>(s, o, weight, bias, tanh_activation, input, out),
        2 => dense_tile::<2, S>(s, o, weight, bias, tanh_activation, input, out),
        1 => dense_tile::<1, S>(s, o, weight, bias, tanh_activation, input, out),
        _ => {}
    }
}

/// Output neurons `first..first + R`, accumulated in registers.
#[inline(always)]
fn dense_tile<const R: usize, S: Simd>(
    s: S,
    first: usize,
    weight: impl Fn(usize, usize) -> f32,
    bias: impl Fn(usize) -> f32,
    tanh_activation: bool,
    input: &[Lanes],
    output: &mut [Lanes],
) {
    let mut acc: [[S::V; 2]; R] = std::array::from_fn(|r| [s.splat(bias(first + r)); 2]);
    for (i, x) in input.iter().enumerate() {
        let x = halves(x);
        let x = [s.load(&x[0]), s.load(&x[1])];
        for (r, acc) in acc.iter_mut().enumerate() {
            let w = s.splat(weight(first + r, i));
            acc[0] = s.mul_add(w, x[0], acc[0]);
            acc[1] = s.mul_add(w, x[1], acc[1]);
        }
    }
    // Constant indices only: a loop bounded by `output.len()` would index `acc` at run time
    // and so keep it in memory, a store per multiply-add in the loop above.
    let output: &mut [Lanes; R] = (&mut output[..R]).try_into().expect("R outputs");
    for r in 0..R {
        for (h, out) in halves_mut(&mut output[r]).iter_mut().enumerate() {
            let v = acc[r][h];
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
/// (zero past `n_in`). A tile of outputs × sixteen inputs stays in registers for the whole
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
    let vectors = n_in.div_ceil(8);
    let at = Tile {
        deltas,
        inputs,
        n_out,
        vectors,
    };
    let mut chunk = 0;
    while chunk < vectors {
        let pair = chunk + 2 <= vectors;
        let mut o = 0;
        while o + TILE <= n_out {
            if pair {
                at.gradient::<TILE, 2, S>(s, o, chunk, grad);
            } else {
                at.gradient::<TILE, 1, S>(s, o, chunk, grad);
            }
            o += TILE;
        }
        while o < n_out {
            if pair {
                at.gradient::<1, 2, S>(s, o, chunk, grad);
            } else {
                at.gradient::<1, 1, S>(s, o, chunk, grad);
            }
            o += 1;
        }
        chunk += if pair { 2 } else { 1 };
    }
}

/// What every tile of [`weight_gradient`] reads.
#[derive(Clone, Copy)]
struct Tile<'a> {
    deltas: &'a [Lanes],
    inputs: &'a [[f32; 8]],
    n_out: usize,
    /// Vectors of eight inputs per sample.
    vectors: usize,
}

impl Tile<'_> {
    /// Outputs `o..o + R` × `C` vectors of eight inputs from vector `chunk` on, into `grad`.
    #[inline(always)]
    fn gradient<const R: usize, const C: usize, S: Simd>(
        self,
        s: S,
        o: usize,
        chunk: usize,
        grad: &mut [f32],
    ) {
        let mut acc = [[s.splat(0.0); C]; R];
        for (sample, x) in self.inputs.chunks_exact(self.vectors).enumerate() {
            let x: [S::V; C] = std::array::from_fn(|c| s.load(&x[chunk + c]));
            let block = &self.deltas[(sample / BLOCK) * self.n_out + o..][..R];
            for (acc, d) in acc.iter_mut().zip(block) {
                let d = s.splat(d[sample % BLOCK]);
                for (acc, &x) in acc.iter_mut().zip(&x) {
                    *acc = s.mul_add(d, x, *acc);
                }
            }
        }
        let n_in = grad.len() / self.n_out;
        for (r, acc) in acc.iter().enumerate() {
            let row = &mut grad[(o + r) * n_in..(o + r + 1) * n_in];
            for (c, &v) in acc.iter().enumerate() {
                let start = (chunk + c) * 8;
                match row.get_mut(start..start + 8) {
                    Some(whole) => s.store(v, whole.try_into().expect("eight")),
                    None => {
                        // The last vector of a layer whose width is no multiple of eight.
                        let mut values = [0.0; 8];
                        s.store(v, &mut values);
                        for (g, v) in row[start..].iter_mut().zip(values) {
                            *g = v;
                        }
                    }
                }
            }
        }
    }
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
        let (n_in, n_out, blocks) = (19, 7, 3);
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
            type Output = (Vec<Lanes>, Vec<f32>, Vec<Lanes>);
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
                let mut back = vec![[0.0; BLOCK]; n_in];
                dense_back(s, weights, &deltas[..n_out], &mut back);
                (output, grad, back)
            }
        }
        let args = || Run(&weights, &bias, &input, &deltas, &inputs);
        for (output, grad, back) in [args().run(Portable), dispatch(args())] {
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
            for i in 0..n_in {
                for l in 0..BLOCK {
                    let b: f64 = (0..n_out)
                        .map(|o| f64::from(weights[o * n_in + i] * deltas[o][l]))
                        .sum();
                    assert!((f64::from(back[i][l]) - b).abs() < 1e-5, "back {i} {l}");
                }
            }
        }
    }
}
