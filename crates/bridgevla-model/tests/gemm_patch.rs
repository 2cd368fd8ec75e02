//! The workspace's patched gemm-common (vendor/gemm-common, see its PATCHED.md): a
//! product's rounding does not depend on the CPU's L1 cache. gemm sums over k in blocks
//! of kc, each block a chain of fused multiply-adds, the blocks added in order; upstream
//! derives kc from the detected L1 and the kernel's tile (with the AVX2 kernels: 512 on
//! an 8-way 32 KiB L1, 1024 on a 12-way 48 KiB one), so the same product rounded
//! differently on different machines. Patched, kc is at most 512 everywhere.

use candle_core::{Device, Tensor};

/// `a [m, k] @ b [k, n]` as gemm computes it for a block depth of at most `kc_max`: k cut
/// into equal blocks, each summed by fused multiply-adds in order, the blocks added.
fn blocked(a: &[f32], b: &[f32], (m, n, k): (usize, usize, usize), kc_max: usize) -> Vec<f32> {
    let kc = k.div_ceil(k.div_ceil(kc_max));
    let mut out = vec![0f32; m * n];
    for i in 0..m {
        for j in 0..n {
            let block = |t0: usize| {
                let ts = t0..(t0 + kc).min(k);
                ts.fold(0f32, |acc, t| a[i * k + t].mul_add(b[t * n + j], acc))
            };
            let mut starts = (0..k).step_by(kc);
            let first = starts.next().map_or(0.0, block);
            out[i * n + j] = starts.fold(first, |sum, t0| sum + block(t0));
        }
    }
    out
}

fn random(len: usize, seed: u32) -> Vec<f32> {
    let mut state = seed;
    (0..len)
        .map(|_| {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (state >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        })
        .collect()
}

#[test]
fn products_round_as_the_reference_l1_blocks_them_on_every_cpu() {
    let dev = Device::Cpu;
    // n > 64: gemm's general path, whose kc the patch fixes: k in equal blocks of at
    // most 512 (upstream, a 12-way L1 with the AVX2 kernels made them up to 1024).
    for (m, n, k) in [(128, 96, 1500), (96, 128, 1024), (128, 80, 3000)] {
        let (a, b) = (random(m * k, 1), random(k * n, 2));
        let ta = Tensor::from_vec(a.clone(), (m, k), &dev).unwrap();
        let tb = Tensor::from_vec(b.clone(), (k, n), &dev).unwrap();
        let product = ta.matmul(&tb).unwrap();
        let got: Vec<f32> = product.flatten_all().unwrap().to_vec1().unwrap();
        let want = blocked(&a, &b, (m, n, k), 512);
        let same = (got.iter().zip(&want)).filter(|(g, w)| g.to_bits() == w.to_bits());
        let what = format!("{m}x{k} @ {k}x{n}: not blocked as kc <= 512");
        assert_eq!(same.count(), m * n, "{what}");
        // The model is not trivially met: blocks of 1024 round otherwise.
        let other = blocked(&a, &b, (m, n, k), 1024);
        assert!(other.iter().zip(&want).any(|(o, w)| o != w), "{m}x{k}x{n}");
    }
}

#[test]
fn block_depth_follows_the_reference_l1_not_the_detected_one() {
    // Upstream has no REFERENCE_L1: without the patch this does not build.
    let l1 = gemm_common::cache::REFERENCE_L1;
    let l1 = (l1.cache_bytes, l1.associativity, l1.cache_line_bytes);
    assert_eq!(l1, (32 * 1024, 8, 64));
    for k in [300, 600, 1024, 1500, 3000, 10_000] {
        for (mr, nr) in [(16, 4), (32, 4), (24, 8)] {
            let params = gemm_common::cache::kernel_params(512, 512, k, mr, nr, 4);
            assert_eq!(
                params.kc,
                k.div_ceil(k.div_ceil(512)),
                "k {k}, tile {mr}x{nr}"
            );
        }
    }
}
