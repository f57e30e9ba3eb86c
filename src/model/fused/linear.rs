//! A linear layer y = x·Wᵀ + b over the last dimension of x (…, in) as one op with a
//! hand-written backward.
//!
//! **Why.** Composed from candle's ops a linear layer is five nodes of the autograd graph:
//! x reshaped to rows, the product with the transposed weight, the bias, the rows reshaped
//! back — four over x's rows — and W's transpose. In candle's backward pass every node's
//! input gradient is accumulated into a fresh zero tensor (`GradStore::or_insert` then
//! `add`), so each node costs a zero fill and an add over its whole input: in a ViT-Tiny
//! training step those were 16 % of the time (`memset` 7 %, candle's binary add 9 %,
//! BENCHMARKS.md). As one node, the layer's products go straight to `gemm` on the row-major
//! slices (the bias as the product's starting value, no copy of a transposed view), and its
//! graph keeps x, W and b (and, with the GELU, the pre-activation).
//!
//! [`linear_gelu`] folds the GELU that follows the first linear layer of ViT's MLP and of
//! ConvNeXt's block into the same node (the op keeps the pre-activation for its backward,
//! as the GELU node kept its input): one node, one zero fill and one add fewer per block.
//!
//! **Backward.** ∂x = ∂y·W, ∂W = ∂yᵀ·x (both one threaded product, each only where the
//! input takes part in the graph), ∂b = Σ_rows ∂y summed threaded over row blocks; with the
//! GELU, ∂y is first ∂y · GELU′(z) of the saved pre-activation z.

use super::activation::{map_gradients, map_values, Kind};
use super::packed::{matmul_threaded, matmul_threaded_new, View};
use super::{bias_gradient, fusable, values, with_values};
use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, D};
use std::sync::OnceLock;

/// x (…, in) · Wᵀ (W: (out, in)) + b (out), the bias optional. f32 on the CPU runs the fused
/// op; other devices and dtypes the composed form.
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    apply(x, w, b, false)
}

/// GELU(x (…, in) · Wᵀ + b) (exact GELU, as [`super::activation::gelu`]) as one op.
pub fn linear_gelu(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    apply(x, w, b, true)
}

fn apply(x: &Tensor, w: &Tensor, b: Option<&Tensor>, gelu: bool) -> Result<Tensor> {
    let inp = x.dim(D::Minus1)?;
    let (out, w_in) = w.dims2()?;
    if w_in != inp || b.is_some_and(|b| b.dims() != [out]) {
        bail!("linear: x {:?} needs W (out, {inp}) and b (out), got W {:?}, b {:?}", x.dims(), w.dims(), b.map(|b| b.dims().to_vec()));
    }
    let mut ts = vec![x, w];
    ts.extend(b);
    if !fusable(&ts) {
        let y = composed(x, w, b)?;
        return if gelu { super::activation::gelu(&y) } else { Ok(y) };
    }
    let op = Linear { layer: Rows { rows: rows(x), inp, out }, gelu: gelu.then(OnceLock::new) };
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    match b {
        Some(b) => x.apply_op3(&w, &b.contiguous()?, op),
        None => x.apply_op2(&w, op),
    }
}

/// The same function from candle's ops (the fallback and the tests' reference).
pub fn composed(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    if x.rank() == 0 {
        bail!("linear: x must have a last dimension, got a scalar");
    }
    let dims = x.dims().to_vec();
    let y = x.reshape((rows(x), dims[dims.len() - 1]))?.matmul(&w.t()?)?;
    let y = match b {
        Some(b) => y.broadcast_add(b)?,
        None => y,
    };
    let mut shape = dims;
    let last = shape.len() - 1;
    shape[last] = w.dim(0)?;
    y.reshape(shape)
}

/// The rows of x (…, in): the product of its leading dimensions.
fn rows(x: &Tensor) -> usize {
    x.dims()[..x.rank() - 1].iter().product()
}

/// A linear layer's products on raw row-major values: `rows` rows of `inp` in, of `out` out,
/// W (out, in). The fused layer's own, and those of ops that fold a linear layer into
/// theirs (the mLSTM cell's gate projection), so both compute the same bits.
#[derive(Debug, Clone, Copy)]
pub(super) struct Rows {
    /// Rows of x and y (the product of x's leading dimensions).
    pub(super) rows: usize,
    /// Inputs per row.
    pub(super) inp: usize,
    /// Outputs per row.
    pub(super) out: usize,
}

impl Rows {
    /// y = x·Wᵀ (+ b), threaded: each thread's block of rows starts as the bias and gets the
    /// product added to it.
    pub(super) fn forward(&self, x: &[f32], w: &[f32], b: Option<&[f32]>) -> Vec<f32> {
        matmul_threaded_new(b, 1.0, View::new(x, self.rows, self.inp), View::new(w, self.out, self.inp).t())
    }

    /// ∂x = ∂y·W as a new matrix.
    pub(super) fn input_gradient(&self, dy: &[f32], w: &[f32]) -> Vec<f32> {
        matmul_threaded_new(None, 1.0, View::new(dy, self.rows, self.out), View::new(w, self.out, self.inp))
    }

    /// dx += ∂y·W, into a gradient x already has from elsewhere: each element the same sum
    /// as [`Rows::input_gradient`]'s, added once, as candle's accumulation of two gradients
    /// would add it, without a second gradient tensor of x's size.
    pub(super) fn add_input_gradient(&self, dx: &mut [f32], dy: &[f32], w: &[f32]) {
        matmul_threaded(dx, 1.0, 1.0, View::new(dy, self.rows, self.out), View::new(w, self.out, self.inp));
    }

    /// ∂W = ∂yᵀ·x.
    pub(super) fn weight_gradient(&self, dy: &[f32], x: &[f32]) -> Vec<f32> {
        matmul_threaded_new(None, 1.0, View::new(dy, self.rows, self.out).t(), View::new(x, self.rows, self.inp))
    }

    /// ∂b = Σ_rows ∂y.
    pub(super) fn bias_gradient(&self, dy: &[f32]) -> Vec<f32> {
        bias_gradient(dy, self.rows, self.out)
    }
}

/// The fused op: the layer's products; with a GELU after the layer, the forward pass leaves
/// the pre-activation in `gelu`.
struct Linear {
    layer: Rows,
    gelu: Option<OnceLock<Vec<f32>>>,
}

impl Linear {
    fn shape(&self, x: &Layout) -> Shape {
        let mut dims = x.dims().to_vec();
        let last = dims.len() - 1;
        dims[last] = self.layer.out;
        Shape::from(dims)
    }

    /// y = x·Wᵀ (+ b), then the GELU where there is one.
    fn forward(&self, x: &[f32], w: &[f32], b: Option<&[f32]>) -> Vec<f32> {
        let y = self.layer.forward(x, w, b);
        let Some(saved) = &self.gelu else { return y };
        let a = map_values(Kind::Gelu, &y);
        let _ = saved.set(y);
        a
    }

    /// (∂x, ∂W, ∂b), each only where asked for.
    fn backward(&self, x: &Tensor, w: &Tensor, grad: &Tensor, [need_dx, need_dw, need_db]: [bool; 3]) -> Result<[Option<Tensor>; 3]> {
        let grad = grad.contiguous()?;
        let (dx, dw, db) = with_values(x, |x| {
            with_values(w, |w| {
                with_values(&grad, |dy| {
                    // Through the GELU first: ∂z = ∂y · GELU′(z).
                    let dz = match &self.gelu {
                        Some(saved) => {
                            let Some(z) = saved.get() else { bail!("linear: backward before forward") };
                            Some(map_gradients(Kind::Gelu, z, dy))
                        }
                        None => None,
                    };
                    let dy = dz.as_deref().unwrap_or(dy);
                    let dx = need_dx.then(|| self.layer.input_gradient(dy, w));
                    let dw = need_dw.then(|| self.layer.weight_gradient(dy, x));
                    let db = need_db.then(|| self.layer.bias_gradient(dy));
                    Ok((dx, dw, db))
                })
            })
        })?;
        let dev = x.device();
        Ok([
            dx.map(|v| Tensor::from_vec(v, x.shape(), dev)).transpose()?,
            dw.map(|v| Tensor::from_vec(v, w.shape(), dev)).transpose()?,
            db.map(|v| Tensor::from_vec(v, self.layer.out, dev)).transpose()?,
        ])
    }
}

impl CustomOp2 for Linear {
    fn name(&self) -> &'static str {
        "linear"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        Ok((CpuStorage::F32(self.forward(values(s1, l1)?, values(s2, l2)?, None)), self.shape(l1)))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let [dx, dw, _] = self.backward(x, w, grad, [x.track_op(), w.track_op(), false])?;
        Ok((dx, dw))
    }
}

impl CustomOp3 for Linear {
    fn name(&self) -> &'static str {
        "linear"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        Ok((CpuStorage::F32(self.forward(values(s1, l1)?, values(s2, l2)?, Some(values(s3, l3)?))), self.shape(l1)))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, b: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let [dx, dw, db] = self.backward(x, w, grad, [x.track_op(), w.track_op(), b.track_op()])?;
        Ok((dx, dw, db))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::check;
    use crate::model::mlstm::tests::normal;

    /// Shapes (x's dims, out): one row, one input, leading dims folded into rows, and sizes
    /// not multiples of any vector width.
    const CASES: [(&[usize], usize); 5] = [(&[3, 8], 5), (&[2, 5, 12], 7), (&[1, 1], 1), (&[1, 3, 4, 9], 3), (&[97, 24], 33)];

    #[test]
    fn equals_the_composed_layer_with_its_gradients() {
        for (n, &(dims, out)) in CASES.iter().enumerate() {
            let inp = dims[dims.len() - 1];
            let seed = 300 + 10 * n as u64;
            let (x, w, b) = (normal(dims, 1.0, 0.3, seed), normal(&[out, inp], 0.5, 0.0, seed + 1), normal(&[out], 1.0, 0.2, seed + 2));
            let mut y_dims = dims.to_vec();
            *y_dims.last_mut().unwrap() = out;
            let weights = normal(&y_dims, 1.0, 0.0, seed + 3);
            let with_bias = [x.clone(), w.clone(), b];
            check::against_composed(&|t| linear(&t[0], &t[1], Some(&t[2])).unwrap(), &|t| composed(&t[0], &t[1], Some(&t[2])).unwrap(), &with_bias, &weights, 12, &format!("{dims:?} → {out} with bias"));
            check::against_composed(&|t| linear(&t[0], &t[1], None).unwrap(), &|t| composed(&t[0], &t[1], None).unwrap(), &[x.clone(), w.clone()], &weights, 12, &format!("{dims:?} → {out}"));
            let gelu_after = |t: &[Tensor]| composed(&t[0], &t[1], t.get(2)).unwrap().gelu_erf().unwrap();
            check::against_composed(&|t| linear_gelu(&t[0], &t[1], Some(&t[2])).unwrap(), &gelu_after, &with_bias, &weights, 12, &format!("GELU of {dims:?} → {out} with bias"));
            check::against_composed(&|t| linear_gelu(&t[0], &t[1], None).unwrap(), &gelu_after, &[x, w], &weights, 12, &format!("GELU of {dims:?} → {out}"));
        }
    }

    #[test]
    fn computes_a_layer_by_hand_and_skips_untracked_inputs() {
        // y = x·Wᵀ + b for x = [[1, 2], [3, 4]], W = [[1, 0], [1, −1], [0, 2]], b = [1, 2, 3].
        let dev = candle_core::Device::Cpu;
        let x = Tensor::new(&[[1f32, 2.0], [3.0, 4.0]], &dev).unwrap();
        let w = candle_core::Var::new(&[[1f32, 0.0], [1.0, -1.0], [0.0, 2.0]], &dev).unwrap();
        let b = candle_core::Var::new(&[1f32, 2.0, 3.0], &dev).unwrap();
        let y = linear(&x, w.as_tensor(), Some(b.as_tensor())).unwrap();
        assert_eq!(y.to_vec2::<f32>().unwrap(), [[2.0, 1.0, 7.0], [4.0, 1.0, 11.0]]);
        // Σ y: ∂W = column sums of x in every row, ∂b = the row count; x (a constant) gets none.
        let g = y.sum_all().unwrap().backward().unwrap();
        assert_eq!(g.get(w.as_tensor()).unwrap().to_vec2::<f32>().unwrap(), [[4.0, 6.0]; 3]);
        assert_eq!(g.get(b.as_tensor()).unwrap().to_vec1::<f32>().unwrap(), [2.0; 3]);
        assert!(g.get(&x).is_none());
        assert!(linear(&x, w.as_tensor(), Some(&Tensor::new(&[1f32, 2.0], &dev).unwrap())).is_err());
        assert!(linear(&x, &Tensor::zeros((3, 3), candle_core::DType::F32, &dev).unwrap(), None).is_err());
    }
}
