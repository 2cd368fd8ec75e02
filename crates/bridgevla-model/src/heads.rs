//! BridgeVLA's heads on the backbone's image tokens: the convex-upsampling heatmap
//! head, the global and local features per view, and the gripper, collision and
//! autoregressive rotation heads.

use crate::nn::Linear;
use crate::weights::Init;
use crate::{ModelError, Result, Weights};
use bridgevla_geom::PixelCoord;
use candle_core::{D, DType, Tensor, Var};

/// A 2D convolution with bias, `padding` on each side, stride 1.
#[derive(Debug, Clone)]
struct Conv {
    weight: Tensor,
    bias: Tensor,
    padding: usize,
}

impl Conv {
    fn load(
        w: &mut Weights,
        name: &str,
        out: usize,
        inp: usize,
        k: usize,
        seed: u64,
    ) -> Result<Self> {
        let std = (1.0 / (inp * k * k) as f32).sqrt();
        Ok(Self {
            weight: w.take_new(
                &format!("{name}.weight"),
                &[out, inp, k, k],
                Init::Normal(std),
                seed,
            )?,
            bias: w.take_new(&format!("{name}.bias"), &[out], Init::Zeros, seed)?,
            padding: k / 2,
        })
    }

    /// Channels-last convolution, `x [N, H, W, C]` -> `[N, H, W, out]`, as one matmul
    /// over the k x k neighbourhoods (im2col): candle's CPU convolution and its backward
    /// pass are several times slower than its matmul on these small maps.
    fn forward_nhwc(&self, x: &Tensor) -> Result<Tensor> {
        let (n, h, wd, c) = x.dims4()?;
        let (out, _, k, _) = self.weight.dims4()?;
        let p = self.padding;
        let cols = if k == 1 {
            x.clone()
        } else {
            crate::kernels::im2col(x, k, p)?
        };
        // Weight [out, C, k, k] -> [out, (dy, dx, C)], the order of the columns above.
        let w = self
            .weight
            .permute((0, 2, 3, 1))?
            .reshape((out, k * k * c))?;
        let y = cols.reshape((n * h * wd, k * k * c))?.matmul(&w.t()?)?;
        let y = crate::kernels::add_bias(&y, &self.bias)?;
        Ok(y.reshape((n, h, wd, out))?)
    }

    /// `x [N, C, H, W]` -> `[N, out, H, W]` (PyTorch's layout).
    #[cfg(test)]
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.forward_nhwc(&x.permute((0, 2, 3, 1))?.contiguous()?)?;
        Ok(y.permute((0, 3, 1, 2))?.contiguous()?)
    }
}

fn new_linear(w: &mut Weights, name: &str, out: usize, inp: usize, seed: u64) -> Result<Linear> {
    let std = (1.0 / inp as f32).sqrt();
    Ok(Linear {
        weight: w.take_new(
            &format!("{name}.weight"),
            &[out, inp],
            Init::Normal(std),
            seed,
        )?,
        bias: Some(w.take_new(&format!("{name}.bias"), &[out], Init::Zeros, seed)?),
    })
}

/// RAFT-style convex upsampling: a low-resolution map plus, for every output pixel, a
/// softmax over the 3x3 low-resolution neighbours that it blends.
#[derive(Debug, Clone)]
pub struct HeatmapHead {
    low: [Conv; 3],
    mask: [Conv; 2],
    factor: usize,
}

impl HeatmapHead {
    pub fn load(w: &mut Weights, width: usize, factor: usize, seed: u64) -> Result<Self> {
        let p = "bridgevla.heatmap";
        let d2 = 2 * width;
        Ok(Self {
            low: [
                Conv::load(w, &format!("{p}.low.0"), d2, width, 3, seed)?,
                Conv::load(w, &format!("{p}.low.1"), d2, d2, 3, seed)?,
                Conv::load(w, &format!("{p}.low.2"), 1, d2, 3, seed)?,
            ],
            mask: [
                Conv::load(w, &format!("{p}.mask.0"), d2, width, 3, seed)?,
                Conv::load(w, &format!("{p}.mask.1"), factor * factor * 9, d2, 1, seed)?,
            ],
            factor,
        })
    }

    /// Token maps `[N, D, g, g]` -> heatmap logits `[N, g * factor, g * factor]` (f32).
    pub fn forward(&self, tokens: &Tensor) -> Result<Tensor> {
        self.forward_nhwc(&tokens.permute((0, 2, 3, 1))?.contiguous()?)
    }

    /// Channels-last token maps `[N, g, g, D]` -> heatmap logits `[N, g * f, g * f]` (f32).
    pub fn forward_nhwc(&self, tokens: &Tensor) -> Result<Tensor> {
        let (n, g, _, _) = tokens.dims4()?;
        let f = self.factor;
        let x = tokens.to_dtype(DType::F32)?;
        let low = self.low[0].forward_nhwc(&x)?.relu()?;
        let low = self.low[1].forward_nhwc(&low)?.relu()?;
        let low = self.low[2].forward_nhwc(&low)?; // [N, g, g, 1]
        // Channel k * f^2 + (fy * f + fx) weighs neighbour k for sub-pixel (fy, fx).
        // Reordering the 1x1 convolution's rows to (fy, fx, k) puts the 9 neighbours
        // last, so the softmax and the blend reduce a contiguous axis with no copy.
        let m = &self.mask[1];
        let inp = m.weight.dim(1)?;
        let by_subpixel = Conv {
            weight: m
                .weight
                .reshape((9, f * f, inp))?
                .transpose(0, 1)?
                .reshape((f * f * 9, inp, 1, 1))?,
            bias: m.bias.reshape((9, f * f))?.t()?.flatten_all()?,
            padding: 0,
        };
        let mask = by_subpixel.forward_nhwc(&self.mask[0].forward_nhwc(&x)?.relu()?)?;
        let mask = mask.reshape((n, g * g, f * f, 9))?;
        // The 3x3 neighbourhood of every low-resolution cell: [N, g*g, 9].
        let neighbours = crate::kernels::im2col(&low, 3, 1)?.reshape((n, g * g, 9))?;
        let up =
            crate::kernels::convex_upsample(&mask, &neighbours, 0.1)?.reshape((n, g, g, f, f))?;
        Ok(up.permute((0, 1, 3, 2, 4))?.reshape((n, g * f, g * f))?)
    }
}

/// `Linear relu Linear relu Linear`, the shape of every action head.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: [Linear; 3],
}

impl Mlp {
    /// The MLP `name` of `widths`: input, the two hidden layers, output.
    pub fn load(w: &mut Weights, name: &str, widths: [usize; 4], seed: u64) -> Result<Self> {
        let layer = |w: &mut Weights, k: usize| {
            new_linear(w, &format!("{name}.{k}"), widths[k + 1], widths[k], seed)
        };
        Ok(Self {
            layers: [layer(w, 0)?, layer(w, 1)?, layer(w, 2)?],
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = self.layers[0].forward(x)?.relu()?;
        let x = self.layers[1].forward(&x)?.relu()?;
        self.layers[2].forward(&x)
    }
}

/// BatchNorm over feature vectors `[B, F]`: batch statistics in training (updating
/// running averages with momentum 0.1), running statistics at test time.
#[derive(Debug, Clone)]
pub struct BatchNorm {
    weight: Tensor,
    bias: Tensor,
    running_mean: Var,
    running_var: Var,
}

impl BatchNorm {
    const EPS: f64 = 1e-5;
    const MOMENTUM: f64 = 0.1;

    pub fn load(w: &mut Weights, name: &str, dim: usize, seed: u64) -> Result<Self> {
        let weight = w.take_new(&format!("{name}.weight"), &[dim], Init::Ones, seed)?;
        let bias = w.take_new(&format!("{name}.bias"), &[dim], Init::Zeros, seed)?;
        // Running statistics are state, not parameters: updated in place, never by the optimiser.
        Ok(Self {
            weight,
            bias,
            running_mean: w.take_state(&format!("{name}.running_mean"), &[dim], Init::Zeros)?,
            running_var: w.take_state(&format!("{name}.running_var"), &[dim], Init::Ones)?,
        })
    }

    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (mean, var) = if train && x.dim(0)? > 1 {
            let mean = x.mean_keepdim(0)?;
            let var = x.broadcast_sub(&mean)?.sqr()?.mean_keepdim(0)?;
            let m = Self::MOMENTUM;
            let new_mean =
                ((self.running_mean.as_tensor() * (1.0 - m))? + (mean.detach().squeeze(0)? * m)?)?;
            let new_var =
                ((self.running_var.as_tensor() * (1.0 - m))? + (var.detach().squeeze(0)? * m)?)?;
            self.running_mean.set(&new_mean)?;
            self.running_var.set(&new_var)?;
            (mean, var)
        } else {
            // Detached: the statistics are `Var`s (training updates them), and an op on a
            // `Var` would make inference record a backward graph through the heads.
            (
                self.running_mean.as_tensor().detach().unsqueeze(0)?,
                self.running_var.as_tensor().detach().unsqueeze(0)?,
            )
        };
        let normed = x
            .broadcast_sub(&mean)?
            .broadcast_div(&(var + Self::EPS)?.sqrt()?)?;
        Ok(normed
            .broadcast_mul(&self.weight)?
            .broadcast_add(&self.bias)?)
    }
}

/// The fixed sin/cos encoding of a rotation bin, `[B, dim]`.
fn bin_encoding(bins: &[usize], dim: usize, device: &candle_core::Device) -> Result<Tensor> {
    let mut v = vec![0f32; bins.len() * dim];
    for (r, &b) in bins.iter().enumerate() {
        for i in 0..dim / 2 {
            let freq = 1.0 / 10000f32.powf(2.0 * i as f32 / dim as f32);
            v[r * dim + 2 * i] = (b as f32 * freq).sin();
            v[r * dim + 2 * i + 1] = (b as f32 * freq).cos();
        }
    }
    Ok(Tensor::from_vec(v, (bins.len(), dim), device)?)
}

/// Autoregressive Euler-bin head: x from the features, y from features + PE(x),
/// z from features + PE(x) + PE(y).
#[derive(Debug, Clone)]
pub struct RotationHead {
    norm: BatchNorm,
    axes: [Mlp; 3],
    dim: usize,
}

impl RotationHead {
    pub const NORM: &'static str = "bridgevla.rotation.norm";

    pub fn load(
        w: &mut Weights,
        dim: usize,
        hidden: [usize; 2],
        bins: usize,
        seed: u64,
    ) -> Result<Self> {
        Ok(Self {
            norm: BatchNorm::load(w, Self::NORM, dim, seed)?,
            axes: [
                Mlp::load(
                    w,
                    "bridgevla.rotation.x",
                    [dim, hidden[0], hidden[1], bins],
                    seed,
                )?,
                Mlp::load(
                    w,
                    "bridgevla.rotation.y",
                    [dim, hidden[0], hidden[1], bins],
                    seed,
                )?,
                Mlp::load(
                    w,
                    "bridgevla.rotation.z",
                    [dim, hidden[0], hidden[1], bins],
                    seed,
                )?,
            ],
            dim,
        })
    }

    /// Logits `[B, bins]` per axis. `teacher` gives the bins fed to later axes
    /// (training: ground truth plus noise); without it each axis feeds its argmax.
    pub fn forward(
        &self,
        features: &Tensor,
        teacher: Option<&[[usize; 3]]>,
        train: bool,
    ) -> Result<[Tensor; 3]> {
        let f = self.norm.forward(features, train)?;
        let device = features.device();
        let b = f.dim(0)?;
        let mut logits: Vec<Tensor> = Vec::with_capacity(3);
        let mut input = f.clone();
        for axis in 0..3 {
            let l = self.axes[axis].forward(&input)?;
            if axis < 2 {
                let bins: Vec<usize> = match teacher {
                    Some(t) => t.iter().map(|b| b[axis]).collect(),
                    None => l
                        .argmax(D::Minus1)?
                        .to_vec1::<u32>()?
                        .into_iter()
                        .map(|v| v as usize)
                        .collect(),
                };
                if bins.len() != b {
                    return Err(ModelError::Input(format!(
                        "{} teacher bins for a batch of {b}",
                        bins.len()
                    )));
                }
                input = (input + bin_encoding(&bins, self.dim, device)?)?;
            }
            logits.push(l);
        }
        logits.try_into().map_err(|_: Vec<Tensor>| {
            ModelError::Input("rotation head produced fewer than three axes".into())
        })
    }
}

/// Per-view features for the action heads, concatenated over views: the max over the
/// token grid (global) and the token map sampled at a heatmap location (local), with
/// the reference's 4-neighbour inverse-distance weights. `tokens [B, V, D, g, g]`,
/// `points[b][v]` in heatmap pixels of a `g * factor` map. Returns `[B, V * 2 * D]`.
pub fn view_features(tokens: &Tensor, points: &[Vec<PixelCoord>], factor: usize) -> Result<Tensor> {
    let (b, v, d, g, _) = tokens.dims5()?;
    if points.len() != b || points.iter().any(|p| p.len() != v) {
        return Err(ModelError::Input(format!(
            "need {v} feature locations for each of {b} samples"
        )));
    }
    let flat = tokens.reshape((b * v, d, g * g))?;
    let global = flat.max(D::Minus1)?; // [B*V, D]
    let mut weights = vec![0f32; b * v * g * g];
    for (s, pts) in points.iter().enumerate() {
        for (view, p) in pts.iter().enumerate() {
            if !(p.u.is_finite() && p.v.is_finite()) {
                return Err(ModelError::Input(format!(
                    "feature location {p:?} is not finite"
                )));
            }
            // Token cell c covers pixels [c f, (c + 1) f); its centre is at c + 0.5 in cell units.
            let x = (p.u / factor as f32 - 0.5).clamp(0.0, (g - 1) as f32);
            let y = (p.v / factor as f32 - 0.5).clamp(0.0, (g - 1) as f32);
            let row = &mut weights[(s * v + view) * g * g..(s * v + view + 1) * g * g];
            let corners = [
                (x.floor(), y.floor()),
                (x.floor(), y.ceil()),
                (x.ceil(), y.floor()),
                (x.ceil(), y.ceil()),
            ];
            let inv: Vec<f32> = corners
                .iter()
                .map(|(cx, cy)| 1.0 / (((x - cx).powi(2) + (y - cy).powi(2)).sqrt() + 1e-10))
                .collect();
            let total: f32 = inv.iter().sum();
            for ((cx, cy), w) in corners.iter().zip(inv) {
                row[*cy as usize * g + *cx as usize] += w / total;
            }
        }
    }
    let w =
        Tensor::from_vec(weights, (b * v, g * g, 1), tokens.device())?.to_dtype(tokens.dtype())?;
    let local = flat.matmul(&w)?.squeeze(D::Minus1)?; // [B*V, D]
    let per_view = Tensor::cat(&[&global, &local], D::Minus1)?; // [B*V, 2D]
    Ok(per_view.reshape((b, v * 2 * d))?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn convex_upsampling_of_a_constant_map_is_constant() {
        // Softmax weights sum to 1: a constant low-resolution map upsamples to the same constant
        // away from the zero-padded border.
        let dev = Device::Cpu;
        let mut w = Weights::random(1, &dev);
        let head = HeatmapHead::load(&mut w, 4, 3, 1).unwrap();
        let tokens = Tensor::randn(0f32, 1.0, (2, 4, 5, 5), &dev).unwrap();
        let out = head.forward(&tokens).unwrap();
        assert_eq!(out.dims(), &[2, 15, 15]);
        // Each output pixel is a convex combination of its cell's 3x3 low-res neighbours.
        let low = head.low[2]
            .forward(
                &head.low[1]
                    .forward(&head.low[0].forward(&tokens).unwrap().relu().unwrap())
                    .unwrap()
                    .relu()
                    .unwrap(),
            )
            .unwrap();
        let first = |t: &Tensor| -> Vec<f32> {
            t.get(0).unwrap().flatten_all().unwrap().to_vec1().unwrap()
        };
        let (lo, up) = (first(&low), first(&out));
        let (cy, cx) = (2usize, 2usize);
        let neigh: Vec<f32> = (0..3)
            .flat_map(|dy| (0..3).map(move |dx| (dy, dx)))
            .map(|(dy, dx)| lo[(cy + dy - 1) * 5 + cx + dx - 1])
            .collect();
        let (mn, mx) = neigh
            .iter()
            .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        for fy in 0..3 {
            for fx in 0..3 {
                let v = up[(cy * 3 + fy) * 15 + cx * 3 + fx];
                assert!(v >= mn - 1e-5 && v <= mx + 1e-5, "{v} not in [{mn}, {mx}]");
            }
        }
    }

    /// Convex upsampling by explicit loops over output pixels, from the head's own branches.
    #[test]
    fn convex_upsampling_matches_explicit_loops() {
        let dev = Device::Cpu;
        let mut w = Weights::random(4, &dev);
        let (d, f, g) = (4, 3, 4);
        let head = HeatmapHead::load(&mut w, d, f, 4).unwrap();
        let tokens = Tensor::randn(0f32, 1.0, (1, d, g, g), &dev).unwrap();
        let got: Vec<f32> = head
            .forward(&tokens)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let relu = |t: Tensor| t.relu().unwrap();
        let low = head.low[2]
            .forward(&relu(
                head.low[1]
                    .forward(&relu(head.low[0].forward(&tokens).unwrap()))
                    .unwrap(),
            ))
            .unwrap();
        let low: Vec<f32> = low.flatten_all().unwrap().to_vec1().unwrap();
        let mask = head.mask[1]
            .forward(&relu(head.mask[0].forward(&tokens).unwrap()))
            .unwrap();
        let mask: Vec<f32> = mask.flatten_all().unwrap().to_vec1().unwrap();
        let low_at = |y: isize, x: isize| {
            if y < 0 || x < 0 || y >= g as isize || x >= g as isize {
                0.0
            } else {
                low[y as usize * g + x as usize]
            }
        };
        for gy in 0..g {
            for gx in 0..g {
                for fy in 0..f {
                    for fx in 0..f {
                        let logits: Vec<f32> = (0..9)
                            .map(|k| 0.1 * mask[((k * f * f + fy * f + fx) * g + gy) * g + gx])
                            .collect();
                        let m = logits.iter().cloned().fold(f32::MIN, f32::max);
                        let e: Vec<f32> = logits.iter().map(|l| (l - m).exp()).collect();
                        let z: f32 = e.iter().sum();
                        let want: f32 = (0..9)
                            .map(|k| {
                                e[k] / z
                                    * low_at(
                                        gy as isize + k as isize / 3 - 1,
                                        gx as isize + k as isize % 3 - 1,
                                    )
                            })
                            .sum();
                        let have = got[(gy * f + fy) * g * f + gx * f + fx];
                        assert!(
                            (have - want).abs() < 1e-5,
                            "({gy},{gx},{fy},{fx}): {have} vs {want}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn local_features_at_a_cell_centre_are_that_token() {
        let dev = Device::Cpu;
        let tokens = Tensor::randn(0f32, 1.0, (1, 3, 4, 2, 2), &dev).unwrap();
        // Cell (col 1, row 0) of a 2x2 grid with factor 14: centre at pixel (21, 7).
        let p = PixelCoord { u: 21.0, v: 7.0 };
        let f = view_features(&tokens, &[vec![p; 3]], 14).unwrap();
        assert_eq!(f.dims(), &[1, 3 * 8]);
        let local: Vec<f32> = f
            .narrow(1, 4, 4)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let want: Vec<f32> = tokens
            .get(0)
            .unwrap()
            .get(0)
            .unwrap()
            .flatten_from(1)
            .unwrap()
            .narrow(1, 1, 1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for (a, b) in local.iter().zip(&want) {
            assert!((a - b).abs() < 1e-5);
        }
        assert!(view_features(&tokens, &[vec![p; 2]], 14).is_err());
    }
}
