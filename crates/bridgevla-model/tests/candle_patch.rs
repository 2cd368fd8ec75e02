//! Checks of the workspace's patched candle-core (vendor/candle-core, see its PATCHED.md):
//! matrix products split over candle's thread pool against a plain triple loop, and the
//! backward pass that stores first gradients as they are against hand-derived gradients.

use candle_core::{DType, Device, IndexOp, Tensor, Var};

/// `a [b, m, k] @ c [b, k, n]` by the definition, in f64.
fn naive(a: &[f32], c: &[f32], (b, m, n, k): (usize, usize, usize, usize)) -> Vec<f64> {
    let mut out = vec![0f64; b * m * n];
    for s in 0..b {
        for i in 0..m {
            for j in 0..n {
                out[(s * m + i) * n + j] = (0..k)
                    .map(|t| a[(s * m + i) * k + t] as f64 * c[(s * k + t) * n + j] as f64)
                    .sum();
            }
        }
    }
    out
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

fn assert_close(got: &[f32], want: &[f64], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(1f64, |m, v| m.max(v.abs()));
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            ((*g as f64) - w).abs() <= 1e-5 * scale,
            "{what}: element {i} is {g}, want {w}"
        );
    }
}

#[test]
fn matmul_matches_the_definition_on_split_and_odd_shapes() {
    let dev = Device::Cpu;
    // Small (inline), one batch split into row blocks, many batches, tall and thin.
    for (b, m, n, k) in [
        (1, 1, 1, 1),
        (1, 17, 5, 3),
        (1, 300, 130, 70),
        (3, 37, 19, 23),
        (5, 64, 64, 64),
        (1, 2001, 33, 129),
        (2, 129, 257, 65),
    ] {
        let a = Tensor::randn(0f32, 1.0, (b, m, k), &dev).unwrap();
        let c = Tensor::randn(0f32, 1.0, (b, k, n), &dev).unwrap();
        let want = naive(&values(&a), &values(&c), (b, m, n, k));
        let what = format!("{b}x{m}x{n}x{k}");
        assert_close(&values(&a.matmul(&c).unwrap()), &want, &what);
        // Transposed operands (column-major strides) give the same product.
        let at = a.transpose(1, 2).unwrap().contiguous().unwrap();
        let ct = c.transpose(1, 2).unwrap().contiguous().unwrap();
        let p = at
            .transpose(1, 2)
            .unwrap()
            .matmul(&ct.transpose(1, 2).unwrap());
        assert_close(&values(&p.unwrap()), &want, &format!("{what} transposed"));
        // A right-hand side shared by every batch (stride 0) folds the batches into rows.
        let c0 = c.i(0).unwrap();
        let shared = c0.unsqueeze(0).unwrap().broadcast_as((b, k, n)).unwrap();
        let rep = Tensor::cat(&vec![c0.unsqueeze(0).unwrap(); b], 0).unwrap();
        let want = naive(&values(&a), &values(&rep), (b, m, n, k));
        let p = a.matmul(&shared).unwrap();
        assert_close(&values(&p), &want, &format!("{what} shared rhs"));
    }
    let empty = Tensor::zeros((4, 0), DType::F32, &dev).unwrap();
    let p = empty.matmul(&Tensor::zeros((0, 3), DType::F32, &dev).unwrap());
    assert_eq!(values(&p.unwrap()), vec![0f32; 12], "k = 0 gives zeros");
}

#[test]
fn gradients_accumulate_over_every_use() {
    let dev = Device::Cpu;
    let (m, k, n) = (7, 5, 3);
    let x = Var::randn(0f32, 1.0, (m, k), &dev).unwrap();
    let w = Tensor::randn(0f32, 1.0, (k, n), &dev).unwrap();
    let c = Tensor::randn(0f32, 1.0, (m, n), &dev).unwrap();
    // x feeds two products, a transposed sum and itself: d/dx = 2 c w^T + 1 + 2 x.
    let y = (x.matmul(&w).unwrap() + x.as_tensor().matmul(&w).unwrap()).unwrap();
    let loss = ((y * &c).unwrap().sum_all().unwrap()
        + x.t().unwrap().sum_all().unwrap()
        + (x.as_tensor() * x.as_tensor()).unwrap().sum_all().unwrap())
    .unwrap();
    let grads = loss.backward().unwrap();
    let got = values(grads.get(x.as_tensor()).expect("a gradient for x"));
    let (xv, wv, cv) = (values(x.as_tensor()), values(&w), values(&c));
    let want: Vec<f64> = (0..m * k)
        .map(|idx| {
            let (i, t) = (idx / k, idx % k);
            let cw: f64 = (0..n)
                .map(|j| cv[i * n + j] as f64 * wv[t * n + j] as f64)
                .sum();
            2.0 * cw + 1.0 + 2.0 * xv[idx] as f64
        })
        .collect();
    assert_close(&got, &want, "dx");
}

#[test]
fn a_first_gradient_that_is_a_strided_view_is_stored_contiguous() {
    // Cross-entropy on a transposed view: the gather's backward scatters into the
    // gradient, which needs a contiguous tensor.
    let dev = Device::Cpu;
    let logits = Var::randn(0f32, 1.0, (4, 3), &dev).unwrap();
    let labels = Tensor::new(&[0u32, 3, 1], &dev).unwrap();
    let loss = candle_nn::loss::cross_entropy(&logits.t().unwrap(), &labels).unwrap();
    let grads = loss.backward().unwrap();
    let got = values(grads.get(logits.as_tensor()).expect("a gradient"));
    // d/dlogits[c, r] = (softmax(column r)_c - [c == label_r]) / 3.
    let l = values(logits.as_tensor());
    let mut want = vec![0f64; 12];
    for r in 0..3 {
        let col: Vec<f64> = (0..4).map(|c| l[c * 3 + r] as f64).collect();
        let max = col.iter().cloned().fold(f64::MIN, f64::max);
        let z: f64 = col.iter().map(|v| (v - max).exp()).sum();
        for c in 0..4 {
            let hot = if c as u32 == [0u32, 3, 1][r] {
                1.0
            } else {
                0.0
            };
            want[c * 3 + r] = (((col[c] - max).exp() / z) - hot) / 3.0;
        }
    }
    assert_close(&got, &want, "d logits");
}
