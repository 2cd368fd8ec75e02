//! Which instruction set the CPU kernels run with: the renderer's, the model's own
//! and (through the vendored gemm-common) the matmuls'. Each is compiled for AVX-512,
//! AVX2 and the x86-64 baseline and picks one at run time; [`KERNELS_ENV`] can hold an
//! AVX-512 machine to the AVX2 paths, so that one machine can reproduce the other
//! path's rounding.

use std::sync::OnceLock;

/// The environment variable that picks the kernels' instruction set: `avx2` runs the
/// AVX2 paths on a CPU with AVX-512; unset or `native`, the widest the CPU has. The
/// vendored gemm-common reads the same name (its `PATCHED.md`).
pub const KERNELS_ENV: &str = "BRIDGEVLA_KERNELS";

/// The instruction set the kernels run with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KernelPath {
    Avx512,
    Avx2,
    Scalar,
}

impl KernelPath {
    pub fn name(self) -> &'static str {
        match self {
            Self::Avx512 => "avx512",
            Self::Avx2 => "avx2",
            Self::Scalar => "scalar",
        }
    }

    /// The path for a [`KERNELS_ENV`] value on a CPU with (or without) AVX2+FMA and
    /// AVX-512; an unknown value is an error naming it.
    pub fn choose(env: Option<&str>, avx2: bool, avx512: bool) -> Result<Self, String> {
        let widest = Self::widest(avx2, avx512);
        match env {
            None | Some("") | Some("native") => Ok(widest),
            Some("avx2") if widest == Self::Avx512 => Ok(Self::Avx2),
            Some("avx2") => Ok(widest),
            Some(other) => Err(format!(
                "{KERNELS_ENV}={other:?}: the kernels are `native` (the widest this CPU has) or `avx2`"
            )),
        }
    }

    /// The widest path of a CPU with (or without) AVX2+FMA and AVX-512.
    fn widest(avx2: bool, avx512: bool) -> Self {
        match (avx2, avx512) {
            (true, true) => Self::Avx512,
            (true, false) => Self::Avx2,
            _ => Self::Scalar,
        }
    }

    /// This CPU's path under the environment (read once; an unknown value runs natively,
    /// and [`KernelPath::from_env`] reports it).
    pub fn current() -> Self {
        static PATH: OnceLock<KernelPath> = OnceLock::new();
        *PATH.get_or_init(|| {
            Self::from_env().unwrap_or_else(|_| Self::widest(cpu_avx2(), cpu_avx512()))
        })
    }

    /// [`KernelPath::choose`] for this CPU and the environment's [`KERNELS_ENV`].
    pub fn from_env() -> Result<Self, String> {
        let env = std::env::var(KERNELS_ENV).ok();
        Self::choose(env.as_deref(), cpu_avx2(), cpu_avx512())
    }
}

fn cpu_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

fn cpu_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx512dq")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_kernel_path_follows_the_cpu_and_the_environment() {
        use KernelPath::*;
        let choose = |env, avx2, avx512| KernelPath::choose(env, avx2, avx512);
        assert_eq!(choose(None, true, true), Ok(Avx512));
        assert_eq!(choose(Some("native"), true, false), Ok(Avx2));
        assert_eq!(choose(Some("avx2"), true, true), Ok(Avx2));
        // Asking for AVX2 never asks for more than the CPU has.
        assert_eq!(choose(Some("avx2"), false, false), Ok(Scalar));
        assert_eq!(choose(None, false, false), Ok(Scalar));
        let err = choose(Some("avx3"), true, true).unwrap_err();
        assert!(
            err.contains("BRIDGEVLA_KERNELS") && err.contains("avx3"),
            "{err}"
        );
    }
}
