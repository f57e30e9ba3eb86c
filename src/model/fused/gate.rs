//! The SiLU gate a ∘ SiLU(z) (ViL's output gate, the xLSTM block's z branch) as one op with
//! a hand-written, threaded backward.
//!
//! **Backward.** ∂a = ∂y ∘ SiLU(z), ∂z = ∂y ∘ a ∘ SiLU′(z), both from a and z: the graph
//! keeps the two inputs only, not SiLU(z) as a third activation-sized tensor, and the
//! product's backward is one pass instead of two multiplications.

use super::activation::{Kind, BLOCK};
use super::math::vectorised;
use super::{fusable, values, with_values, written, written_pair};
use candle_core::{bail, CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// a ∘ SiLU(z) for a and z of one shape. f32 on the CPU runs the fused op; other devices
/// and dtypes the composed form.
pub fn silu_gate(a: &Tensor, z: &Tensor) -> Result<Tensor> {
    if a.dims() != z.dims() {
        bail!("silu_gate: a {:?} and z {:?} must have one shape", a.dims(), z.dims());
    }
    if !fusable(&[a, z]) {
        return composed(a, z);
    }
    a.contiguous()?.apply_op2(&z.contiguous()?, SiluGate)
}

/// The same function from candle's ops (the fallback and the tests' reference).
pub fn composed(a: &Tensor, z: &Tensor) -> Result<Tensor> {
    a * z.silu()?
}

vectorised! {
    /// y = a · SiLU(z) over y's length, at the CPU's vector width.
    fn gated(a: &[f32], z: &[f32], y: &mut [MaybeUninit<f32>]) {
        y.iter_mut().zip(a).zip(z).for_each(|((o, av), zv)| {
            o.write(av * Kind::Silu.value(*zv));
        });
    }
}

vectorised! {
    /// ∂a = ∂y · SiLU(z) and ∂z = ∂y · a · SiLU′(z) over ∂a's length, at the CPU's vector width.
    fn gate_gradients(a: &[f32], z: &[f32], dy: &[f32], da: &mut [MaybeUninit<f32>], dz: &mut [MaybeUninit<f32>]) {
        for ((((oa, oz), &av), &zv), &d) in da.iter_mut().zip(dz.iter_mut()).zip(a).zip(z).zip(dy) {
            oa.write(d * Kind::Silu.value(zv));
            oz.write(d * av * Kind::Silu.derivative(zv));
        }
    }
}

/// The fused op.
struct SiluGate;

impl CustomOp2 for SiluGate {
    fn name(&self) -> &'static str {
        "silu-gate"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (a, z) = (values(s1, l1)?, values(s2, l2)?);
        // SAFETY: every block of y is written in full: a and z (of y's length) run past it.
        let y = unsafe {
            written(a.len(), |y| {
                y.par_chunks_mut(BLOCK).enumerate().for_each(|(t, yc)| {
                    let at = t * BLOCK;
                    gated(&a[at..], &z[at..], yc);
                })
            })
        };
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(&self, a: &Tensor, z: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let (da, dz) = with_values(a, |a| {
            with_values(z, |z| {
                with_values(&grad, |dy| {
                    // SAFETY: every block of both is written in full: the two blocks have one
                    // length, and a, z and ∂y (of that length) run past them.
                    Ok(unsafe {
                        written_pair(a.len(), a.len(), |da, dz| {
                            da.par_chunks_mut(BLOCK).zip(dz.par_chunks_mut(BLOCK)).enumerate().for_each(|(t, (dac, dzc))| {
                                let at = t * BLOCK;
                                gate_gradients(&a[at..], &z[at..], &dy[at..], dac, dzc);
                            })
                        })
                    })
                })
            })
        })?;
        let dev = a.device();
        Ok((Some(Tensor::from_vec(da, a.shape(), dev)?), Some(Tensor::from_vec(dz, a.shape(), dev)?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::check;
    use crate::model::mlstm::tests::normal;

    #[test]
    fn equals_the_composed_gate_with_its_gradients() {
        for (n, dims) in [&[5usize][..], &[2, 3, BLOCK / 3 + 1], &[1, 1]].into_iter().enumerate() {
            let (a, z, w) = (normal(dims, 1.0, 0.0, 120 + n as u64), normal(dims, 3.0, 0.0, 130 + n as u64), normal(dims, 1.0, 0.0, 140 + n as u64));
            check::against_composed(&|t| silu_gate(&t[0], &t[1]).unwrap(), &|t| composed(&t[0], &t[1]).unwrap(), &[a, z], &w, 12, &format!("{dims:?}"));
        }
        let dev = candle_core::Device::Cpu;
        let y = silu_gate(&Tensor::new(&[2f32, 3.0], &dev).unwrap(), &Tensor::new(&[0f32, 1.0], &dev).unwrap()).unwrap().to_vec1::<f32>().unwrap();
        assert!(y[0] == 0.0 && (y[1] - 3.0 / (1.0 + (-1f32).exp())).abs() < 1e-6, "{y:?}");
        assert!(silu_gate(&Tensor::new(&[1f32], &dev).unwrap(), &Tensor::new(&[1f32, 2.0], &dev).unwrap()).is_err());
    }
}
