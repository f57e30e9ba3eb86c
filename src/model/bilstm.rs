//! A clip descriptor from per-frame features: the IROS 2018 seed's temporal model, one
//! bidirectional LSTM layer whose descriptor is the last time step's hidden state of both
//! directions, concatenated (the paper's choice, not the outputs averaged): the forward
//! LSTM's state after the clip's last frame beside the backward LSTM's state after its
//! first. A Siamese pair runs the same network on both clips.
//!
//! Each direction is candle-nn's `LSTM` in its parameters (PyTorch's gate order i, f, g, o
//! and names, `weight_ih_l0` / `weight_ih_l0_reverse`, so `torch.nn.LSTM(bidirectional=True)`
//! weights load as they are, and candle-nn's initialisation) and in its function, run as
//! one matrix product of every frame's input projection and the fused recurrence
//! [`crate::model::fused::lstm`] with its hand-written backward (checked against candle-nn's
//! step-by-step composition there, and against hand-computed states and finite differences
//! here).

use super::fused::{linear, lstm};
use super::temporal::ClipEncoder;
use candle_core::{IndexOp, Tensor};
use candle_nn::VarBuilder;

/// One direction's parameters, as candle-nn's `LSTM` names and initialises them.
#[derive(Debug, Clone)]
struct Direction {
    /// W_ih (4H, F).
    w_ih: Tensor,
    /// W_hh (4H, H).
    w_hh: Tensor,
    /// b_ih (4H), added to every frame's projection (PyTorch keeps two biases).
    b_ih: Tensor,
    /// b_hh (4H), added likewise.
    b_hh: Tensor,
}

impl Direction {
    fn new(vb: &VarBuilder, features: usize, hidden: usize, suffix: &str) -> candle_core::Result<Self> {
        let weight = |shape: (usize, usize), name: &str| vb.get_with_hints(shape, &format!("{name}_l0{suffix}"), candle_nn::init::DEFAULT_KAIMING_UNIFORM);
        let bias = |name: &str| vb.get_with_hints(4 * hidden, &format!("{name}_l0{suffix}"), candle_nn::Init::Const(0.0));
        Ok(Direction { w_ih: weight((4 * hidden, features), "weight_ih")?, w_hh: weight((4 * hidden, hidden), "weight_hh")?, b_ih: bias("bias_ih")?, b_hh: bias("bias_hh")? })
    }

    /// The hidden states (B, T, H) over clips (B, T, F), from t = T−1 down when `reverse`.
    fn states(&self, clips: &Tensor, reverse: bool) -> candle_core::Result<Tensor> {
        let gx = linear::linear(clips, &self.w_ih, Some(&(&self.b_ih + &self.b_hh)?))?;
        lstm::lstm(&gx, &self.w_hh, reverse)
    }
}

/// One bidirectional LSTM layer over clips of frame features.
#[derive(Debug, Clone)]
pub struct BiLstm {
    forward: Direction,
    backward: Direction,
    hidden: usize,
}

impl BiLstm {
    /// A layer reading `features`-wide frames into `hidden` units per direction (the paper:
    /// 250), its parameters under `vb` with PyTorch's names.
    pub fn new(vb: VarBuilder, features: usize, hidden: usize) -> candle_core::Result<Self> {
        Ok(BiLstm { forward: Direction::new(&vb, features, hidden, "")?, backward: Direction::new(&vb, features, hidden, "_reverse")?, hidden })
    }
}

impl ClipEncoder for BiLstm {
    /// The descriptor (B, 2·hidden) of clips (B, T, features): the forward state after
    /// frame T−1 beside the backward state after frame 0. Clips of one batch share T.
    fn descriptor(&self, clips: &Tensor) -> candle_core::Result<Tensor> {
        let t = clips.dim(1)?;
        if t == 0 {
            candle_core::bail!("a clip needs at least one frame");
        }
        let forward = self.forward.states(clips, false)?.i((.., t - 1, ..))?;
        let backward = self.backward.states(clips, true)?.i((.., 0, ..))?;
        Tensor::cat(&[forward, backward], 1)
    }

    /// Both directions' hidden states.
    fn width(&self) -> usize {
        2 * self.hidden
    }
}

/// Euclidean distances (B) between paired descriptors `a` and `b` (B, D), with a small
/// floor inside the square root so that identical descriptors still have a gradient.
pub fn pair_distance(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    ((a - b)?.sqr()?.sum(1)? + 1e-12)?.sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, IndexOp};
    use candle_nn::VarMap;

    /// A plain f64 LSTM step in PyTorch's gate order, written independently of candle.
    fn step(w_ih: &[Vec<f64>], w_hh: &[Vec<f64>], b: &[f64], x: &[f64], h: &[f64], c: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let n = h.len();
        let gate = |r: usize| b[r] + w_ih[r].iter().zip(x).map(|(w, v)| w * v).sum::<f64>() + w_hh[r].iter().zip(h).map(|(w, v)| w * v).sum::<f64>();
        let sig = |v: f64| 1.0 / (1.0 + (-v).exp());
        let (mut h2, mut c2) = (vec![0.0; n], vec![0.0; n]);
        for k in 0..n {
            let (i, f, g, o) = (sig(gate(k)), sig(gate(n + k)), gate(2 * n + k).tanh(), sig(gate(3 * n + k)));
            c2[k] = f * c[k] + i * g;
            h2[k] = o * c2[k].tanh();
        }
        (h2, c2)
    }

    fn rows(t: &Tensor) -> Vec<Vec<f64>> {
        t.to_dtype(DType::F64).unwrap().to_vec2::<f64>().unwrap()
    }

    #[test]
    fn the_descriptor_is_both_directions_last_states() {
        let (features, hidden, frames) = (3, 4, 5);
        let map = VarMap::new();
        let net = BiLstm::new(VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu), features, hidden).unwrap();
        // Non-zero biases so that they are exercised too.
        for (name, var) in map.data().lock().unwrap().iter() {
            if name.starts_with("bias") {
                let n = var.dim(0).unwrap();
                var.set(&Tensor::from_vec((0..n).map(|k| 0.05 * (k as f32 - 3.0) + if name.contains("reverse") { 0.1 } else { 0.0 }).collect::<Vec<_>>(), n, &Device::Cpu).unwrap()).unwrap();
            }
        }
        let clip: Vec<f32> = (0..frames * features).map(|k| ((k * 7 % 11) as f32 - 5.0) / 4.0).collect();
        let x = Tensor::from_vec(clip.clone(), (1, frames, features), &Device::Cpu).unwrap();
        let d = net.descriptor(&x).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(d[0].len(), net.width());
        let data = map.data().lock().unwrap();
        let get = |n: &str| data.get(n).unwrap_or_else(|| panic!("no parameter {n}")).as_tensor().clone();
        let run = |suffix: &str, order: Vec<usize>| {
            let (w_ih, w_hh) = (rows(&get(&format!("weight_ih_l0{suffix}"))), rows(&get(&format!("weight_hh_l0{suffix}"))));
            let b: Vec<f64> = (get(&format!("bias_ih_l0{suffix}")) + get(&format!("bias_hh_l0{suffix}"))).unwrap().to_dtype(DType::F64).unwrap().to_vec1().unwrap();
            let (mut h, mut c) = (vec![0.0; hidden], vec![0.0; hidden]);
            for t in order {
                let xt: Vec<f64> = clip[t * features..(t + 1) * features].iter().map(|v| f64::from(*v)).collect();
                (h, c) = step(&w_ih, &w_hh, &b, &xt, &h, &c);
            }
            h
        };
        let want: Vec<f64> = run("", (0..frames).collect()).into_iter().chain(run("_reverse", (0..frames).rev().collect())).collect();
        for (k, (got, want)) in d[0].iter().zip(&want).enumerate() {
            assert!((f64::from(*got) - want).abs() < 1e-5, "unit {k}: {got} vs {want}");
        }
    }

    #[test]
    fn gradients_match_finite_differences() {
        let map = VarMap::new();
        let net = BiLstm::new(VarBuilder::from_varmap(&map, DType::F64, &Device::Cpu), 2, 3).unwrap();
        let x = Tensor::from_vec((0..2 * 4 * 2).map(|k| ((k * 5 % 7) as f64 - 3.0) / 3.0).collect::<Vec<f64>>(), (2, 4, 2), &Device::Cpu).unwrap();
        // A Siamese-style scalar: the distance between the two clips' descriptors.
        let loss = |net: &BiLstm| {
            let d = net.descriptor(&x).unwrap();
            pair_distance(&d.i(0..1).unwrap(), &d.i(1..2).unwrap()).unwrap().sum_all().unwrap()
        };
        let grads = loss(&net).backward().unwrap();
        for name in ["weight_ih_l0", "weight_hh_l0_reverse", "bias_hh_l0"] {
            let var = map.data().lock().unwrap().get(name).unwrap().clone();
            let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}")).flatten_all().unwrap().to_vec1::<f64>().unwrap();
            let base = var.as_tensor().flatten_all().unwrap().to_vec1::<f64>().unwrap();
            for k in [0, base.len() / 2, base.len() - 1] {
                let at = |delta: f64| {
                    let mut v = base.clone();
                    v[k] += delta;
                    var.set(&Tensor::from_vec(v, var.shape(), &Device::Cpu).unwrap()).unwrap();
                    loss(&net).to_scalar::<f64>().unwrap()
                };
                let numeric = (at(1e-6) - at(-1e-6)) / 2e-6;
                var.set(&Tensor::from_vec(base.clone(), var.shape(), &Device::Cpu).unwrap()).unwrap();
                assert!((numeric - g[k]).abs() <= 1e-6 + 1e-4 * numeric.abs(), "{name}[{k}]: autograd {} vs numeric {numeric}", g[k]);
            }
        }
    }
}
