//! `--device`: where the model runs, for every command that runs it.

use anyhow::{Context, Result, bail};
use bridgevla_model::Precision;
use candle_core::Device;

/// A device named on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceSpec {
    Cpu,
    /// A CUDA GPU by ordinal.
    Cuda(usize),
}

impl std::str::FromStr for DeviceSpec {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda(0)),
            other => other
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(Self::Cuda)
                .ok_or_else(|| format!("{other:?} is not cpu, cuda or cuda:N")),
        }
    }
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Cpu => f.write_str("cpu"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

#[derive(Debug, Clone, clap::Args)]
pub struct DeviceArgs {
    /// Where the model runs: cpu, cuda (the first GPU) or cuda:N. CUDA needs a binary
    /// built with `--features cuda`; off the CPU each fused kernel falls back to
    /// candle's composition.
    #[arg(long, default_value = "cpu", value_name = "cpu|cuda|cuda:N")]
    pub device: DeviceSpec,
}

/// `--dtype`: the backbone's type, for every command that runs the model.
#[derive(Debug, Clone, clap::Args)]
pub struct DtypeArgs {
    /// The backbone's weights and activations: f32, or bf16 (half the memory; the GPU
    /// configuration). The heads stay f32; in training only the frozen parts turn bf16,
    /// the trained ones keep f32 master weights (mixed precision).
    #[arg(long, default_value_t = Precision::default(), value_name = "f32|bf16")]
    pub dtype: Precision,
}

/// `--view-fusion`: how the policy decodes its heatmaps, for every command that acts.
#[derive(Debug, Clone, clap::Args)]
pub struct DecodeArgs {
    /// How each pass's three heatmaps become one 3D point: `product` (the default) scores
    /// a point by the product of the three views' probabilities (the point they agree
    /// on), `mean` by their mean (the reference's, to reproduce its numbers).
    #[arg(long, value_name = "product|mean")]
    pub view_fusion: Option<bridgevla_geom::ViewFusion>,
}

impl DecodeArgs {
    /// The fusion asked for, else the default.
    pub fn view_fusion(&self) -> bridgevla_geom::ViewFusion {
        self.view_fusion.unwrap_or_default()
    }
}

impl DtypeArgs {
    pub fn dtype(&self) -> candle_core::DType {
        self.dtype.dtype()
    }
}

impl DeviceArgs {
    /// The candle device, or an error naming the flag.
    pub fn open(&self) -> Result<Device> {
        match self.device {
            DeviceSpec::Cpu => Ok(Device::Cpu),
            DeviceSpec::Cuda(n) if !cfg!(feature = "cuda") => bail!(
                "--device cuda:{n}: this bridgevla was built without CUDA; build it with \
                 `cargo build --release --features cuda` (README, GPUs)"
            ),
            DeviceSpec::Cuda(n) => match quietly(|| Device::new_cuda(n)) {
                Ok(device) => {
                    device.with_context(|| format!("--device cuda:{n}: the GPU cannot be opened"))
                }
                // cudarc opens the CUDA libraries on first use and panics without them.
                Err(why) => bail!("--device cuda:{n}: the CUDA libraries cannot be loaded: {why}"),
            },
        }
    }
}

/// Runs `f`, turning a panic into its message (without printing it).
fn quietly<T>(f: impl FnOnce() -> T + std::panic::UnwindSafe) -> std::result::Result<T, String> {
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let outcome = std::panic::catch_unwind(f);
    std::panic::set_hook(hook);
    outcome.map_err(|payload| {
        let text = payload.downcast_ref::<String>().cloned();
        text.or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "a panic without a message".into())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_names_parse_or_say_what_is_accepted() {
        assert_eq!("cpu".parse(), Ok(DeviceSpec::Cpu));
        assert_eq!("cuda".parse(), Ok(DeviceSpec::Cuda(0)));
        assert_eq!("cuda:3".parse(), Ok(DeviceSpec::Cuda(3)));
        for bad in ["gpu", "cuda:", "cuda:x", "CPU"] {
            let err = bad.parse::<DeviceSpec>().unwrap_err();
            assert!(err.contains("cpu, cuda or cuda:N"), "{bad}: {err}");
        }
    }

    #[test]
    fn a_panic_becomes_its_message() {
        assert_eq!(quietly(|| 3), Ok(3));
        assert_eq!(
            quietly(|| -> u8 { panic!("no libcuda") }),
            Err("no libcuda".into())
        );
    }

    #[test]
    fn a_build_without_cuda_says_so_for_a_gpu() {
        let args = DeviceArgs {
            device: DeviceSpec::Cuda(1),
        };
        if let Err(e) = args.open() {
            assert!(e.to_string().contains("--device cuda:1"), "{e}");
        }
        if !cfg!(feature = "cuda") {
            assert!(args.open().is_err());
        }
        let cpu = DeviceArgs {
            device: DeviceSpec::Cpu,
        };
        assert!(cpu.open().unwrap().is_cpu());
    }
}
