//! The network on a CUDA GPU against the CPU, on the transformers fixture
//! ([`bridgevla_model::parity`]): within 1e-4 relative L2 in f32 and 1e-2 in bf16. On a GPU
//! machine: `cargo test --release -p bridgevla-model --features cuda --test cuda_parity`,
//! or `bridgevla bench --parity --device cuda` (`scripts/gpu_checks.sh`).

use bridgevla_model::parity::{differences, outputs};
use candle_core::{DType, Device};
use std::path::PathBuf;

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-paligemma")
}

/// The comparison itself, on the CPU twice: the computation repeats bit for bit.
#[test]
fn the_cpu_repeats_the_comparison_exactly() {
    let run = || outputs(&fixture(), &Device::Cpu, DType::F32).unwrap();
    assert_eq!(differences(&run(), &run()).unwrap(), [0.0; 3]);
    // In bf16 the frozen parts are bf16 and the trained ones f32 (mixed precision).
    let half = outputs(&fixture(), &Device::Cpu, DType::BF16).unwrap();
    let d = differences(&run(), &half).unwrap();
    assert!(
        d.iter().all(|&x| x > 0.0 && x < 0.1),
        "bf16 against f32: {d:?}"
    );
}

#[cfg(feature = "cuda")]
#[test]
fn the_gpu_matches_the_cpu_kernels() {
    use bridgevla_model::parity::tolerance;
    let gpu = Device::new_cuda(0).expect("this test needs a CUDA GPU (device 0)");
    for dtype in [DType::F32, DType::BF16] {
        let cpu = outputs(&fixture(), &Device::Cpu, dtype).unwrap();
        let d = differences(&cpu, &outputs(&fixture(), &gpu, dtype).unwrap()).unwrap();
        println!(
            "{dtype:?}: hidden {:.3e}, heatmaps {:.3e}, gradients {:.3e}",
            d[0], d[1], d[2]
        );
        assert!(d.iter().all(|&x| x <= tolerance(dtype)), "{dtype:?}: {d:?}");
    }
}
