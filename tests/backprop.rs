//! The vendored candle-core's backward pass (vendor/README.md): it stores a node's first
//! input gradient as it is instead of adding it to a zero tensor. These tests hold the
//! gradients to hand-computed values where that change could go wrong: a tensor with several
//! consumers (the sum must still be a sum), a gradient that arrives as a strided view (a
//! broadcast or a transpose, stored contiguous, as the rules that scatter need), and the
//! gather → scatter-add rule of cross-entropy that failed before the stored gradients were
//! made contiguous.

use candle_core::{DType, Device, Tensor, Var};

fn grad_of(var: &Var, loss: &Tensor) -> Vec<Vec<f32>> {
    let grads = loss.backward().unwrap();
    let g = grads.get(var).expect("the variable has a gradient");
    assert_eq!(g.dims(), var.dims());
    g.to_vec2().unwrap()
}

fn x() -> Var {
    Var::from_tensor(&Tensor::new(&[[1f32, -2., 3.], [0.5, 4., -1.]], &Device::Cpu).unwrap()).unwrap()
}

#[test]
fn several_consumers_sum_their_gradients() {
    // loss = Σ x² + Σ 3x + Σ xᵀ·c (c = [[1, 2], [3, 4], [5, 6]]): ∂/∂x = 2x + 3 + cᵀ.
    let x = x();
    let c = Tensor::new(&[[1f32, 2.], [3., 4.], [5., 6.]], &Device::Cpu).unwrap();
    let loss = (x.sqr().unwrap().sum_all().unwrap() + (x.as_tensor() * 3.).unwrap().sum_all().unwrap()).unwrap();
    let loss = (loss + x.t().unwrap().mul(&c).unwrap().sum_all().unwrap()).unwrap();
    let g = grad_of(&x, &loss);
    let want = [[2. + 3. + 1., -4. + 3. + 3., 6. + 3. + 5.], [1. + 3. + 2., 8. + 3. + 4., -2. + 3. + 6.]];
    assert_eq!(g, want.map(|r| r.to_vec()).to_vec());
}

#[test]
fn a_strided_first_gradient_is_stored_contiguous_and_right() {
    // y = xᵀ alone: the first (and only) gradient reaching x is a transposed view of ∂y.
    let x = x();
    let w = Tensor::new(&[[1f32, 10.], [2., 20.], [3., 30.]], &Device::Cpu).unwrap();
    let loss = x.t().unwrap().mul(&w).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    let g = grads.get(&x).unwrap();
    assert!(g.is_contiguous(), "a stored gradient is contiguous");
    assert_eq!(g.to_vec2::<f32>().unwrap(), vec![vec![1., 2., 3.], vec![10., 20., 30.]]);
}

#[test]
fn gather_after_a_broadcast_gradient_scatters_right() {
    // loss = Σ gather(x, idx, 1): the gradient of the gathered values is Σ's broadcast view,
    // and gather's rule scatter-adds it; ∂/∂x counts how often each element was picked.
    let x = x();
    let idx = Tensor::new(&[[0u32, 0, 2], [1, 1, 1]], &Device::Cpu).unwrap();
    let loss = x.gather(&idx, 1).unwrap().sum_all().unwrap();
    assert_eq!(grad_of(&x, &loss), vec![vec![2., 0., 1.], vec![0., 3., 0.]]);
}

#[test]
fn cross_entropy_gradient_is_softmax_minus_one_hot() {
    // mean cross-entropy over two rows: ∂/∂logits = (softmax − one-hot) / 2.
    let x = x();
    let targets = Tensor::new(&[2u32, 0], &Device::Cpu).unwrap();
    let loss = candle_nn::loss::cross_entropy(x.as_tensor(), &targets).unwrap();
    let g = grad_of(&x, &loss);
    let rows = x.to_dtype(DType::F64).unwrap().to_vec2::<f64>().unwrap();
    for (r, (row, t)) in rows.iter().zip([2usize, 0]).enumerate() {
        let z: f64 = row.iter().map(|v| v.exp()).sum();
        for (c, v) in row.iter().enumerate() {
            let want = (v.exp() / z - if c == t { 1. } else { 0. }) / 2.;
            assert!((g[r][c] as f64 - want).abs() < 1e-6, "row {r} column {c}: {} against {want}", g[r][c]);
        }
    }
}
