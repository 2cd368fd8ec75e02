//! Fused, multi-threaded CPU kernels with hand-written backward passes, as candle custom
//! ops: GELU (tanh), GeGLU, RMSNorm, LayerNorm, convex upsampling, im2col and a
//! blocked attention that never holds more than one block of query rows' scores.
//!
//! Why: candle's CPU composition of these (one pass and one new tensor per elementary
//! op, most of them on one thread) cost more than the matmuls of the small presets. Each
//! kernel falls back to that composition off the CPU or outside f32 (CUDA, bf16), and a
//! test compares values and gradients with it (each family's file has its reference
//! composition beside it, in a `reference` module). Backward passes are first-order only:
//! their results carry no graph.

use crate::parallel::{GRAIN, chunk, for_each_chunk, for_each_row_block, map_chunks};
use crate::simd;
use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Shape, Storage, Tensor, bail,
};

type CResult<T> = candle_core::Result<T>;

/// What a custom op's CPU forward pass returns: its output and the output's shape.
type Forward = CResult<(CpuStorage, Shape)>;

mod activations;
mod attention;
mod bias;
mod losses;
mod norms;
mod upsampling;

pub use activations::{geglu, gelu_tanh};
pub use attention::{AttentionInputs, attention};
pub use bias::add_bias;
pub use losses::soft_cross_entropy;
pub use norms::{layer_norm, rms_norm};
pub use upsampling::{convex_upsample, im2col};

/// Every kernel's reference composition, by name (for the tests that span families).
#[cfg(test)]
mod reference {
    pub use super::activations::reference::*;
    pub use super::attention::reference::*;
    pub use super::norms::reference::*;
    pub use super::upsampling::reference::*;
}

fn fused(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == DType::F32
}

/// The f32 elements of a contiguous CPU storage; an error naming `op` otherwise.
pub fn cpu_slice<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> CResult<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        bail!("{op}: expected f32 data")
    };
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => bail!("{op}: expected a contiguous tensor"),
    }
}

/// [`cpu_slice`] for writing (an in-place op's destination).
pub fn cpu_slice_mut<'a>(
    storage: &'a mut CpuStorage,
    layout: &Layout,
    op: &str,
) -> CResult<&'a mut [f32]> {
    let CpuStorage::F32(data) = storage else {
        bail!("{op}: expected f32 data")
    };
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&mut data[start..end]),
        None => bail!("{op}: expected a contiguous tensor"),
    }
}

/// Runs `f` on the f32 data of a CPU tensor (made contiguous first).
pub fn with_data<R>(t: &Tensor, op: &str, f: impl FnOnce(&[f32]) -> CResult<R>) -> CResult<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(s) => f(cpu_slice(s, layout, op)?),
        _ => bail!("{op}: expected a CPU tensor"),
    }
}

/// [`with_data`] on three tensors at once (a two-input op's inputs and its gradient).
fn with_data3<R>(
    a: &Tensor,
    b: &Tensor,
    c: &Tensor,
    op: &str,
    f: impl FnOnce(&[f32], &[f32], &[f32]) -> CResult<R>,
) -> CResult<R> {
    with_data(a, op, |a| {
        with_data(b, op, |b| with_data(c, op, |c| f(a, b, c)))
    })
}

/// A two-input op's gradients, shaped as its inputs `a` and `b`.
fn two_grads(
    a: &Tensor,
    da: Vec<f32>,
    b: &Tensor,
    db: Vec<f32>,
) -> CResult<(Option<Tensor>, Option<Tensor>)> {
    Ok((
        Some(Tensor::from_vec(da, a.shape(), a.device())?),
        Some(Tensor::from_vec(db, b.shape(), b.device())?),
    ))
}

/// A fused op over three f32 tensors. [`Ternary`] makes it one of candle's `CustomOp3`s,
/// so that the storage plumbing (and the trait's long signatures) is written once.
trait TernaryOp {
    fn name(&self) -> &'static str;
    /// The output and its shape, from the inputs' contiguous data and their layouts.
    fn fwd(&self, inputs: [(&[f32], &Layout); 3]) -> Forward;
    /// The inputs' gradients, from the output's.
    fn bwd(&self, inputs: [&Tensor; 3], grad: &Tensor) -> CResult<[Vec<f32>; 3]>;
}

/// A [`TernaryOp`] as a candle custom op.
struct Ternary<T>(T);

impl<T: TernaryOp + Send + Sync> CustomOp3 for Ternary<T> {
    fn name(&self) -> &'static str {
        self.0.name()
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Forward {
        let name = self.0.name();
        self.0.fwd([
            (cpu_slice(s1, l1, name)?, l1),
            (cpu_slice(s2, l2, name)?, l2),
            (cpu_slice(s3, l3, name)?, l3),
        ])
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        c: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let [da, db, dc] = self.0.bwd([a, b, c], grad)?;
        let shaped = |d, t: &Tensor| Tensor::from_vec(d, t.shape(), t.device()).map(Some);
        Ok((shaped(da, a)?, shaped(db, b)?, shaped(dc, c)?))
    }
}

/// Rows of `width` per parallel task.
fn rows_per_task(width: usize) -> usize {
    (GRAIN / width.max(1)).max(1)
}

fn last_dim(layout: &Layout) -> CResult<usize> {
    match layout.dims().last() {
        Some(&d) if d > 0 => Ok(d),
        _ => bail!(
            "expected a non-empty last dimension, got {:?}",
            layout.dims()
        ),
    }
}

/// Row-wise map over `rows` of `width`: `f(row index within task start, input rows, output rows)`.
fn map_rows(x: &[f32], width: usize, f: impl Fn(&[f32], &mut [f32]) + Sync) -> Vec<f32> {
    let mut out = vec![0f32; x.len()];
    let size = rows_per_task(width) * width;
    for_each_chunk([&mut out], [size], |i, [o]| {
        for (o, x) in o.chunks_mut(width).zip(chunk(x, size, i).chunks(width)) {
            f(x, o)
        }
    });
    out
}

/// Sums per-task partial column sums of `width` into one vector.
fn sum_partials(partials: Vec<Vec<f32>>, width: usize) -> Vec<f32> {
    partials.into_iter().fold(vec![0f32; width], |mut acc, p| {
        acc.iter_mut().zip(&p).for_each(|(a, b)| *a += b);
        acc
    })
}

/// What the kernels' tests share: the comparison of a kernel with its composition.
#[cfg(test)]
pub(crate) mod testing {
    use super::CResult;
    use candle_core::{Device, Tensor, Var};

    /// max |a - b| / max |b| over all elements.
    pub(crate) fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
        assert_eq!(a.dims(), b.dims());
        let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
        let scale = b.iter().fold(1e-12f32, |m, v| m.max(v.abs()));
        a.iter()
            .zip(&b)
            .fold(0f32, |m, (x, y)| m.max((x - y).abs()))
            / scale
    }

    /// Runs `fused` and `reference` on the same inputs and compares values and the
    /// gradients of a random projection of the output with respect to every input.
    pub(crate) fn compare(
        shapes: &[&[usize]],
        seed: u64,
        fused: impl Fn(&[Tensor]) -> CResult<Tensor>,
        reference: impl Fn(&[Tensor]) -> CResult<Tensor>,
    ) {
        let dev = Device::Cpu;
        let rng_tensor = |shape: &[usize], salt: u64| {
            let n: usize = shape.iter().product();
            let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(salt);
            let v: Vec<f32> = (0..n)
                .map(|_| {
                    state = state
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    ((state >> 40) as f32 / (1u64 << 24) as f32) * 4.0 - 2.0
                })
                .collect();
            Tensor::from_vec(v, shape, &dev).unwrap()
        };
        let vars: Vec<Var> = shapes
            .iter()
            .enumerate()
            .map(|(i, s)| Var::from_tensor(&rng_tensor(s, i as u64 + 1)).unwrap())
            .collect();
        let inputs: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let ours = fused(&inputs).unwrap();
        let theirs = reference(&inputs).unwrap();
        let err = rel_err(&ours, &theirs);
        assert!(err <= 1e-5, "values differ: {err} for {shapes:?}");
        let r = rng_tensor(ours.dims(), 99);
        let g_ours = (&ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g_theirs = (&theirs * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for (i, v) in vars.iter().enumerate() {
            let a = g_ours.get(v.as_tensor()).expect("fused gradient");
            let b = g_theirs.get(v.as_tensor()).expect("reference gradient");
            let err = rel_err(a, b);
            assert!(err <= 1e-5, "gradient {i} differs: {err} for {shapes:?}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::testing::compare;
    use super::*;
    use candle_core::{DType, Device};

    // Random shapes, odd sizes likely, for every kernel against its composition (the
    // fixed cases above pin the corner cases; these search between them). A fixed seed,
    // so that CI runs the same 256 cases every time (3000 random ones passed).
    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig {
            cases: 256,
            rng_seed: proptest::test_runner::RngSeed::Fixed(20261216),
            ..proptest::prelude::ProptestConfig::default()
        })]

        #[test]
        fn random_shapes_match_composition(
            seed in 0u64..1000,
            lead in proptest::collection::vec(1usize..5, 1..3),
            last in 1usize..300,
            // Norms at least 3 wide: a LayerNorm of 1 or 2 elements (an RMSNorm of 1) has a
            // constant output up to sign, and its input gradient is rounding noise in any
            // f32 arithmetic (candle's composition is itself 1e-4 off f64 there).
            (rows, width) in (1usize..40, 3usize..70),
            (n, m, d, e, biased) in (1usize..140, 1usize..80, 1usize..17, 1usize..17, proptest::bool::ANY),
            (s, k) in (1usize..30, 1usize..10),
            (h, w, c, half, pad) in (1usize..9, 1usize..9, 1usize..4, 0usize..3, 0usize..3),
        ) {
            let x = [&lead[..], &[last]].concat();
            compare(&[&x], seed, |t| gelu_tanh(&t[0]), |t| reference::gelu_tanh(&t[0]));
            compare(&[&x, &x], seed, |t| geglu(&t[0], &t[1]), |t| reference::geglu(&t[0], &t[1]));
            compare(&[&x, &[last]], seed, |t| add_bias(&t[0], &t[1]), |t| t[0].broadcast_add(&t[1]));

            let (y, g) = (&[rows, width][..], &[width][..]);
            compare(&[y, g], seed, |t| rms_norm(&t[0], &t[1], 1e-6), |t| reference::rms_norm(&t[0], &t[1], 1e-6));
            compare(
                &[y, g, g],
                seed,
                |t| layer_norm(&t[0], &t[1], &t[2], 1e-6),
                |t| reference::layer_norm(&t[0], &t[1], &t[2], 1e-6),
            );

            let shape = |r: usize, c: usize| [&lead[..], &[r, c]].concat();
            let (q, kk, v) = (shape(n, d), shape(m, d), shape(m, e));
            let scale = 1.0 / (d as f64).sqrt();
            let b = lead[0];
            let bias = biased.then(|| {
                let values: Vec<f32> = (0..b * m).map(|i| ((i * 7 % 5) as f32 - 2.0) * 0.5).collect();
                let mut dims = vec![b];
                dims.extend(std::iter::repeat_n(1, lead.len()));
                dims.push(m);
                Tensor::from_vec(values, dims, &Device::Cpu).unwrap()
            });
            compare(
                &[&q, &kk, &v],
                seed,
                |t| attention(AttentionInputs::new(&t[0], &t[1], &t[2], scale).with_key_bias(bias.as_ref())),
                |t| reference::attention(AttentionInputs::new(&t[0], &t[1], &t[2], scale).with_key_bias(bias.as_ref())),
            );

            let (l, nb) = ([&lead[..], &[s, k]].concat(), [&lead[..], &[k]].concat());
            compare(
                &[&l, &nb],
                seed,
                |t| convex_upsample(&t[0], &t[1], 0.1),
                |t| reference::convex_upsample(&t[0], &t[1], 0.1),
            );

            let kernel = 2 * half + 1;
            let pad = pad.min(half);
            let image = [lead[0], h + kernel, w + kernel, c];
            compare(&[&image], seed, |t| im2col(&t[0], kernel, pad), |t| reference::im2col(&t[0], kernel, pad));
        }
    }

    #[test]
    fn bad_shapes_are_errors() {
        let dev = Device::Cpu;
        let q = Tensor::zeros((2, 3, 4), DType::F32, &dev).unwrap();
        let k = Tensor::zeros((2, 5, 3), DType::F32, &dev).unwrap();
        let e = attention(AttentionInputs::new(&q, &k, &k, 1.0))
            .unwrap_err()
            .to_string();
        assert!(e.contains("do not fit"), "{e}");
        let w = Tensor::zeros(3, DType::F32, &dev).unwrap();
        let e = rms_norm(&q, &w, 1e-6).unwrap_err().to_string();
        assert!(e.contains("weight"), "{e}");
        let x = Tensor::zeros((1, 2, 2, 1), DType::F32, &dev).unwrap();
        let e = im2col(&x, 5, 0).unwrap_err().to_string();
        assert!(e.contains("does not fit"), "{e}");
    }
}
