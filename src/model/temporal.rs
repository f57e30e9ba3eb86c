//! Temporal models: a clip of per-frame features (B, T, F) in, one descriptor per clip
//! out, so pairs of clips can be compared by distance. Two: the IROS 2018 seed's
//! bidirectional LSTM ([`super::bilstm::BiLstm`]) and, beyond the paper, the Vision-LSTM
//! cell run over time ([`MlstmClip`]).

use super::mlstm::parallel;
use candle_core::{IndexOp, Tensor};
use candle_nn::{linear, Linear, Module, VarBuilder};

/// A model that turns clips into descriptors.
pub trait ClipEncoder {
    /// The descriptors (B, width) of clips (B, T, F); the clips of a batch share T.
    fn descriptor(&self, clips: &Tensor) -> candle_core::Result<Tensor>;
    /// Width of a descriptor.
    fn width(&self) -> usize;
}

/// Clips read backwards in time (B, T, F).
pub fn reversed(clips: &Tensor) -> candle_core::Result<Tensor> {
    let t = clips.dim(1)?;
    Tensor::cat(&(0..t).rev().map(|i| clips.i((.., i..i + 1, ..))).collect::<candle_core::Result<Vec<_>>>()?, 1)
}

/// A form of the mLSTM cell: (q, k, v, ĩ, f̃) → h, shapes as in [`super::mlstm`].
type Cell = fn(&Tensor, &Tensor, &Tensor, &Tensor, &Tensor) -> candle_core::Result<Tensor>;

/// One direction of [`MlstmClip`]: projections of each frame to the cell's query, key,
/// value, input and forget pre-activations and an output gate.
#[derive(Debug, Clone)]
struct Direction {
    q: Linear,
    k: Linear,
    v: Linear,
    gates: Linear,
    out: Linear,
    hidden: usize,
}

impl Direction {
    fn new(vb: VarBuilder, features: usize, hidden: usize) -> candle_core::Result<Self> {
        Ok(Direction {
            q: linear(features, hidden, vb.pp("q"))?,
            k: linear(features, hidden, vb.pp("k"))?,
            v: linear(features, hidden, vb.pp("v"))?,
            gates: linear(features, 2, vb.pp("gates"))?,
            out: linear(features, hidden, vb.pp("out"))?,
            hidden,
        })
    }

    /// The output-gated mLSTM state after the last frame (B, hidden), the cell evaluated
    /// by `cell` ([`parallel`]; the tests pass the recurrent form).
    fn last(&self, clips: &Tensor, cell: Cell) -> candle_core::Result<Tensor> {
        let (b, t, _) = clips.dims3()?;
        let heads = |l: &Linear| l.forward(clips)?.reshape((b, 1, t, self.hidden));
        let gates = self.gates.forward(clips)?; // (B, T, 2)
        let gate = |k: usize| gates.i((.., .., k))?.contiguous()?.reshape((b, 1, t));
        let h = cell(&heads(&self.q)?, &heads(&self.k)?, &heads(&self.v)?, &gate(0)?, &gate(1)?)?;
        let last = h.i((.., 0, t - 1, ..))?;
        let o = candle_nn::ops::sigmoid(&self.out.forward(&clips.i((.., t - 1, ..))?)?)?;
        last * o
    }
}

/// The mLSTM cell of Vision-LSTM over the frames of a clip, in both directions (as ViL
/// alternates its blocks' directions): one head of `hidden` units, the descriptor the
/// output-gated state after the last frame of the forward pass beside that after the
/// first frame of the backward pass.
#[derive(Debug, Clone)]
pub struct MlstmClip {
    forward: Direction,
    backward: Direction,
}

impl MlstmClip {
    /// A model reading `features`-wide frames into `hidden` units per direction, its
    /// parameters under `vb` (`forward.*`, `backward.*`).
    pub fn new(vb: VarBuilder, features: usize, hidden: usize) -> candle_core::Result<Self> {
        Ok(MlstmClip { forward: Direction::new(vb.pp("forward"), features, hidden)?, backward: Direction::new(vb.pp("backward"), features, hidden)? })
    }
}

impl ClipEncoder for MlstmClip {
    fn descriptor(&self, clips: &Tensor) -> candle_core::Result<Tensor> {
        if clips.dim(1)? == 0 {
            candle_core::bail!("a clip needs at least one frame");
        }
        Tensor::cat(&[self.forward.last(clips, parallel)?, self.backward.last(&reversed(clips)?, parallel)?], 1)
    }

    fn width(&self) -> usize {
        2 * self.forward.hidden
    }
}

/// The Siamese-CNN baseline's head: single frames (B, 1, F) of the frozen frame encoder
/// through a two-layer perceptron (ReLU between) to a `width`-wide descriptor. Trained as
/// a Siamese network on frame pairs; a clip pair is then scored by its n·m frame pairs
/// ([`crate::eval::pairs::frame_vote_distance`]). No temporal modelling, by design.
#[derive(Debug, Clone)]
pub struct FrameHead {
    hidden: Linear,
    out: Linear,
    width: usize,
}

impl FrameHead {
    /// A head reading `features`-wide frames through `hidden` units into `width`, its
    /// parameters under `vb` (`hidden.*`, `out.*`).
    pub fn new(vb: VarBuilder, features: usize, hidden: usize, width: usize) -> candle_core::Result<Self> {
        Ok(FrameHead { hidden: linear(features, hidden, vb.pp("hidden"))?, out: linear(hidden, width, vb.pp("out"))?, width })
    }
}

impl ClipEncoder for FrameHead {
    fn descriptor(&self, clips: &Tensor) -> candle_core::Result<Tensor> {
        if clips.dim(1)? != 1 {
            candle_core::bail!("the frame head reads single frames (B, 1, F), not clips of {} frames", clips.dim(1)?);
        }
        self.out.forward(&self.hidden.forward(&clips.i((.., 0, ..))?)?.relu()?)
    }

    fn width(&self) -> usize {
        self.width
    }
}

/// A frame encoder and a clip model as one clip model, so both can be trained together
/// (the seed's end-to-end option, after its greedy training): clips of images
/// (B, T, 3, H, W) in; each frame's pooled embedding, scaled to unit length as the cached
/// per-frame features are ([`crate::eval::unit_embeddings`]), goes through `clip`.
pub struct EndToEnd<'a> {
    /// The frame encoder (its pooled embedding is the frame's feature).
    pub encoder: &'a dyn super::ImageModel,
    /// The clip model over the frames' features.
    pub clip: &'a dyn ClipEncoder,
}

impl ClipEncoder for EndToEnd<'_> {
    fn descriptor(&self, clips: &Tensor) -> candle_core::Result<Tensor> {
        let (b, t, c, h, w) = clips.dims5()?;
        let e = self.encoder.forward(&clips.reshape((b * t, c, h, w))?).map_err(candle_core::Error::wrap)?.embedding;
        let unit = e.broadcast_div(&e.sqr()?.sum_keepdim(1)?.sqrt()?.maximum(1e-12)?)?;
        self.clip.descriptor(&unit.reshape((b, t, ()))?)
    }

    fn width(&self) -> usize {
        self.clip.width()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::mlstm::recurrent;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn the_mlstm_descriptor_is_the_recurrent_cells_last_state() {
        let map = VarMap::new();
        let net = MlstmClip::new(VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu), 3, 4).unwrap();
        let x = Tensor::from_vec((0..2 * 5 * 3).map(|k| ((k * 7 % 13) as f32 - 6.0) / 5.0).collect::<Vec<_>>(), (2, 5, 3), &Device::Cpu).unwrap();
        let d = net.descriptor(&x).unwrap();
        assert_eq!(d.dims(), &[2, 8]);
        // The same projections through the step-by-step recurrent form of the cell (the
        // oracle `model::mlstm`'s own tests hold the parallel form to).
        let want = Tensor::cat(&[net.forward.last(&x, recurrent).unwrap(), net.backward.last(&reversed(&x).unwrap(), recurrent).unwrap()], 1).unwrap();
        let diff = (d - want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff < 1e-5, "parallel vs recurrent: {diff}");
    }

    #[test]
    fn the_frame_head_is_a_two_layer_perceptron_of_one_frame() {
        let map = VarMap::new();
        let head = FrameHead::new(VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu), 3, 4, 2).unwrap();
        let x = Tensor::from_vec(vec![0.5f32, -1.0, 2.0, 1.5, 0.25, -0.75], (2, 1, 3), &Device::Cpu).unwrap();
        let got = head.descriptor(&x).unwrap().to_vec2::<f32>().unwrap();
        // By hand from the parameters: out · relu(hidden · x + b) + b.
        let data = map.data().lock().unwrap();
        let p = |k: &str| data[k].as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let (w1, b1, w2, b2) = (p("hidden.weight"), p("hidden.bias"), p("out.weight"), p("out.bias"));
        for (row, frame) in got.iter().zip(x.flatten_to(1).unwrap().to_vec2::<f32>().unwrap()) {
            let h: Vec<f32> = (0..4).map(|j| ((0..3).map(|i| w1[j * 3 + i] * frame[i]).sum::<f32>() + b1[j]).max(0.0)).collect();
            for (o, v) in row.iter().enumerate() {
                let want = (0..4).map(|j| w2[o * 4 + j] * h[j]).sum::<f32>() + b2[o];
                assert!((v - want).abs() < 1e-5, "{v} vs {want}");
            }
        }
        assert!(head.descriptor(&Tensor::zeros((1, 2, 3), DType::F32, &Device::Cpu).unwrap()).is_err());
    }

    #[test]
    fn end_to_end_is_the_clip_model_on_unit_encoder_features_and_trains_the_encoder() {
        let encoder = crate::model::build("resnet-micro", 3, 32, 4, &Device::Cpu).unwrap();
        let map = VarMap::new();
        let clip = MlstmClip::new(VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu), encoder.forward(&Tensor::zeros((1, 3, 32, 32), DType::F32, &Device::Cpu).unwrap()).unwrap().embedding.dim(1).unwrap(), 4).unwrap();
        let images = Tensor::from_vec((0..2 * 3 * 3 * 32 * 32).map(|k| ((k * 37 % 101) as f32 - 50.0) / 40.0).collect::<Vec<_>>(), (2, 3, 3, 32, 32), &Device::Cpu).unwrap();
        let e2e = EndToEnd { encoder: encoder.as_ref(), clip: &clip };
        let got = e2e.descriptor(&images).unwrap();
        // By hand: the encoder on the six frames, each embedding divided by its length,
        // then the clip model on (2, 3, F).
        let emb = encoder.forward(&images.reshape((6, 3, 32, 32)).unwrap()).unwrap().embedding.to_vec2::<f32>().unwrap();
        let unit: Vec<f32> = emb.iter().flat_map(|r| { let n = r.iter().map(|x| x * x).sum::<f32>().sqrt(); r.iter().map(move |x| x / n) }).collect();
        let f = emb[0].len();
        let want = clip.descriptor(&Tensor::from_vec(unit, (2, 3, f), &Device::Cpu).unwrap()).unwrap();
        let diff = (&got - want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff < 1e-5, "end to end vs by hand: {diff}");
        assert_eq!(e2e.width(), clip.width());
        // Gradients reach the encoder's parameters through the clip model.
        let grads = got.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let body: Vec<(String, candle_core::Var)> = encoder.params().trainable().into_iter().filter(|(n, _)| !crate::model::params::is_buffer(n) && !n.starts_with(encoder.head_prefix())).collect();
        let reached = body.iter().filter(|(_, v)| grads.get(v.as_tensor()).is_some_and(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0)).count();
        assert!(!body.is_empty() && reached == body.len(), "{reached} of {} encoder parameters got a gradient", body.len());
    }
}
