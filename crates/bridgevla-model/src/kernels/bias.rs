//! A layer's bias (or a position embedding) added to its output, with a backward pass
//! that sums the gradient's rows in parallel.

use super::*;

/// `y + b` where `b`'s shape is the trailing part of `y`'s (a layer's bias, a position
/// embedding): `y` as rows of `b.len()`.
struct AddBias;

impl AddBias {
    /// The row width (`b`'s element count), when `b`'s dims end `y`'s.
    fn width(y: &[usize], b: &[usize]) -> CResult<usize> {
        let c: usize = b.iter().product();
        if b.len() > y.len() || y[y.len() - b.len()..] != *b || c == 0 {
            bail!("add_bias: bias {b:?} is not the trailing part of {y:?}")
        }
        Ok(c)
    }
}

impl CustomOp2 for AddBias {
    fn name(&self) -> &'static str {
        "bridgevla-add-bias"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Forward {
        let c = Self::width(l1.dims(), l2.dims())?;
        let y = cpu_slice(s1, l1, self.name())?;
        let b = cpu_slice(s2, l2, self.name())?;
        let mut out = vec![0f32; y.len()];
        let size = rows_per_task(c) * c;
        for_each_chunk([&mut out], [size], |i, [o]| {
            for (o, y) in o.chunks_mut(c).zip(chunk(y, size, i).chunks(c)) {
                for ((o, &y), &b) in o.iter_mut().zip(y).zip(b) {
                    *o = y + b;
                }
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    /// `dy = g` as is; `db` = the column sums of `g`, as per-task partial sums (candle
    /// reduces a broadcast's gradient on one thread while the other core waits).
    fn bwd(
        &self,
        _y: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let c = b.elem_count();
        let db = with_data(grad, self.name(), |g| {
            let rows = g.len() / c;
            let per_task = rows_per_task(c);
            let mut partial = vec![0f32; rows.div_ceil(per_task) * c];
            for_each_chunk([&mut partial], [c], |i, [p]| {
                for row in chunk(g, per_task * c, i).chunks(c) {
                    p.iter_mut().zip(row).for_each(|(p, &g)| *p += g);
                }
            });
            let mut db = vec![0f32; c];
            for p in partial.chunks(c) {
                db.iter_mut().zip(p).for_each(|(d, &p)| *d += p);
            }
            Ok(db)
        })?;
        Ok((
            Some(grad.clone()),
            Some(Tensor::from_vec(db, b.shape(), b.device())?),
        ))
    }
}

/// `y + b` for a `b` whose shape ends `y`'s (e.g. `[.., C]` + `[C]`), with a parallel
/// backward pass for `b`.
pub fn add_bias(y: &Tensor, b: &Tensor) -> CResult<Tensor> {
    if fused(y) && fused(b) {
        AddBias::width(y.dims(), b.dims())?;
        y.contiguous()?.apply_op2(&b.contiguous()?, AddBias)
    } else {
        y.broadcast_add(b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::testing::compare;
    use candle_core::{DType, Device};

    #[test]
    fn add_bias_matches_the_broadcast() {
        let shapes: [(&[usize], &[usize]); 5] = [
            (&[1, 1], &[1]),
            (&[3, 7], &[7]),
            (&[2, 5, 17], &[17]),
            (&[4099, 3], &[3]),
            (&[2, 3, 4], &[3, 4]),
        ];
        for (seed, (y, b)) in shapes.into_iter().enumerate() {
            compare(
                &[y, b],
                seed as u64,
                |t| add_bias(&t[0], &t[1]),
                |t| t[0].broadcast_add(&t[1]),
            );
        }
        let dev = Device::Cpu;
        let y = Tensor::zeros((2, 5), DType::F32, &dev).unwrap();
        let b = Tensor::zeros(4, DType::F32, &dev).unwrap();
        let err = add_bias(&y, &b).unwrap_err().to_string();
        assert!(err.contains("[4]") && err.contains("[2, 5]"), "{err}");
    }
}
