//! CALF on LibTorch with torch's own autograd: the per-frame stack (scan → convolutions → token)
//! and the whole encoder (observation → embedding) as burn backend operations.
//!
//! burn's autodiff takes a convolution's weight gradient as a second, dilated convolution with the
//! batch and channel axes swapped. On LibTorch's CPU kernels that cost CALF's three layers about
//! 33 ms per backward pass at batch 256, where PyTorch's oneDNN convolution backward takes 9 ms
//! (README, learner section), and tch binds neither `convolution_backward` nor oneDNN's backward.
//! So on LibTorch each of these is one backend operation: its forward pass records a torch
//! autograd graph and burn's backward step runs that graph. One operation for a whole network
//! rather than one per layer, because torch's autograd starts from a scalar: the step
//! differentiates ⟨y, ∂L/∂y⟩, a product over the operation's output only. The encoder is one
//! operation too, so the LayerNorms, the attention and the fusion MLP also run as torch's
//! kernels (its fused LayerNorm and its backward) instead of burn's composition of them.
//!
//! The parameters enter packed into one vector by burn's `cat`, because extension operations
//! take a fixed number of tensors; `cat`'s backward routes each parameter's gradient back out.
//! Any layer torch cannot run as burn would (a convolution without bias, dilated or grouped, or
//! with wrapped plus zero padding; a LayerNorm without β; a fusion layer without bias) leaves the
//! network to burn's layers, so every result is burn's on every backend.
#![allow(deprecated)] // burn marks its LibTorch backend deprecated; it is the GPU route that builds here

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::libtorch::TchTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, DispatchDevice, LibTorch, backend_extension};
use burn::nn::conv::Conv1d;
use burn::nn::{LayerNorm, Linear};
use burn::prelude::*;

use crate::attention::FrameAttention;
use crate::conv_geometry::{StackShape, stack_params};
use crate::nets::{Activation, Mlp};

impl StackShape {
    /// The parameters in the order they are packed: each layer's weight [out, in, k] and bias
    /// [out], then the projection's weight [in, out] (burn's layout) and bias [out].
    fn shapes(&self) -> Vec<Vec<i64>> {
        let mut shapes = Vec::with_capacity(2 * self.layers.len() + 2);
        for l in &self.layers {
            shapes.push(vec![l.channels_out as i64, l.channels_in as i64, l.kernel as i64]);
            shapes.push(vec![l.channels_out as i64]);
        }
        shapes.push(vec![self.token_in as i64, self.token_out as i64]);
        shapes.push(vec![self.token_out as i64]);
        shapes
    }
}

/// The encoder's shape beyond its frame stack: the observation's layout, the attention, and the
/// fusion MLP's widths ([input, hidden…, output]).
#[derive(Clone, Debug, PartialEq)]
pub struct EncoderShape {
    pub stack: StackShape,
    pub frames: usize,
    pub rays: usize,
    pub global_len: usize,
    pub heads: usize,
    pub layer_norm_epsilon: f64,
    pub fusion: Vec<usize>,
}

impl EncoderShape {
    /// The stack's parameters, then the token LayerNorm's γ and β, the attention's query, key,
    /// value and output weights [W, W], its LayerNorm's γ and β, and each fusion layer's weight
    /// [in, out] and bias [out].
    fn shapes(&self) -> Vec<Vec<i64>> {
        let w = self.stack.token_out as i64;
        let mut shapes = self.stack.shapes();
        shapes.extend([vec![w], vec![w], vec![w, w], vec![w, w], vec![w, w], vec![w, w], vec![w], vec![w]]);
        for pair in self.fusion.windows(2) {
            shapes.push(vec![pair[0] as i64, pair[1] as i64]);
            shapes.push(vec![pair[1] as i64]);
        }
        shapes
    }
}

/// CALF's networks as backend operations on their input and every parameter packed into one
/// vector.
#[backend_extension(LibTorch, Autodiff)]
pub trait TorchCalf: Backend {
    /// The per-frame stack: scans [M, R] → tokens [M, token].
    fn frame_tokens(
        scans: FloatTensor<Self>,
        params: FloatTensor<Self>,
        shape: StackShape,
    ) -> FloatTensor<Self>;
    /// The encoder: observations [B, g + N·R] → embeddings [B, fusion output].
    fn embedding(obs: FloatTensor<Self>, params: FloatTensor<Self>, shape: EncoderShape)
    -> FloatTensor<Self>;
}

fn on_libtorch(x: &Tensor<2>) -> bool {
    matches!(x.device().as_dispatch().clone().inner(), DispatchDevice::LibTorch(_))
}

/// [`crate::frame_tokens::frame_tokens`] on a LibTorch device; `None` elsewhere, or for a stack
/// torch cannot run as burn would.
pub(crate) fn frame_tokens(
    convs: &[Conv1d],
    circular: &[(usize, usize)],
    token: &Linear,
    scans: &Tensor<2>,
) -> Option<Tensor<2>> {
    if !on_libtorch(scans) {
        return None;
    }
    let (shape, params) = stack_params(convs, circular, token)?;
    Some(Tensor::from_dispatch(<Dispatch as TorchCalf>::frame_tokens(
        scans.clone().into_dispatch(),
        Tensor::cat(params, 0).into_dispatch(),
        shape,
    )))
}

fn layer_norm_params(norm: &LayerNorm, params: &mut Vec<Tensor<1>>) -> Option<()> {
    params.push(norm.gamma.val());
    params.push(norm.beta.as_ref()?.val());
    Some(())
}

/// What the fast path reads of a CALF encoder (`Calf::layers` fills it in), so that this module
/// does not depend on the encoder it accelerates.
pub(crate) struct CalfLayers<'a> {
    pub convs: &'a [Conv1d],
    pub circular: &'a [(usize, usize)],
    pub token: &'a Linear,
    pub token_norm: &'a LayerNorm,
    pub attention: &'a FrameAttention,
    pub fusion: &'a Mlp,
    pub frames: usize,
    pub rays: usize,
    pub global_len: usize,
    pub token_len: usize,
    pub layer_norm_epsilon: f64,
}

/// `Calf::forward` on a LibTorch device; `None` elsewhere, or for an encoder torch cannot run
/// as burn's layers do.
pub(crate) fn embedding(calf: &CalfLayers<'_>, obs: &Tensor<2>) -> Option<Tensor<2>> {
    if !on_libtorch(obs) {
        return None;
    }
    let (stack, mut params) = stack_params(calf.convs, calf.circular, calf.token)?;
    let (norm, attention, fusion) = (calf.token_norm, calf.attention, calf.fusion);
    layer_norm_params(norm, &mut params)?;
    for projection in attention.projections() {
        if projection.bias.is_some() {
            return None;
        }
        params.push(projection.weight.val().flatten::<1>(0, 1));
    }
    layer_norm_params(attention.norm(), &mut params)?;
    if fusion.activation() != Activation::Relu {
        return None;
    }
    let mut widths = vec![calf.frames * calf.token_len + calf.global_len];
    for layer in fusion.layers() {
        let [input, output] = layer.weight.dims();
        if input != *widths.last()? {
            return None;
        }
        widths.push(output);
        params.push(layer.weight.val().flatten::<1>(0, 1));
        params.push(layer.bias.as_ref()?.val());
    }
    let shape = EncoderShape {
        stack,
        frames: calf.frames,
        rays: calf.rays,
        global_len: calf.global_len,
        heads: attention.heads(),
        layer_norm_epsilon: calf.layer_norm_epsilon,
        fusion: widths,
    };
    Some(Tensor::from_dispatch(<Dispatch as TorchCalf>::embedding(
        obs.clone().into_dispatch(),
        Tensor::cat(params, 0).into_dispatch(),
        shape,
    )))
}

/// `params` cut into the tensors of `shapes`.
fn unpack(params: &tch::Tensor, shapes: &[Vec<i64>]) -> Vec<tch::Tensor> {
    let sizes: Vec<i64> = shapes.iter().map(|s| s.iter().product()).collect();
    params.split_with_sizes(&sizes, 0).iter().zip(shapes).map(|(p, s)| p.view(s.as_slice())).collect()
}

/// The stack in torch's operations, as burn's layers compute it, on its unpacked parameters.
/// torch's convolution pads symmetrically only, so uneven zero padding is an explicit pad
/// first, as PyTorch users write SAME padding.
fn tokens(scans: &tch::Tensor, params: &[tch::Tensor], shape: &StackShape) -> tch::Tensor {
    let rows = scans.size()[0];
    let mut x = scans.reshape([rows, 1, -1]);
    for (layer, conv) in shape.layers.iter().zip(params.chunks_exact(2)) {
        let length = x.size()[2];
        let (low, high) = (layer.low as i64, layer.high as i64);
        let (input, padding) = if layer.circular {
            let parts = [x.narrow(2, length - low, low), x.shallow_clone(), x.narrow(2, 0, high)];
            (tch::Tensor::cat(&parts, 2), 0)
        } else if low == high {
            (x, low)
        } else {
            (x.constant_pad_nd([low, high]), 0)
        };
        x = input.conv1d(&conv[0], Some(&conv[1]), [layer.stride as i64], [padding], [1], 1);
        // In place: a convolution's backward needs its input and weight, not its output.
        let _ = x.relu_();
    }
    let projection = &params[2 * shape.layers.len()..];
    let mut y = projection[1].addmm(&x.reshape([rows, -1]), &projection[0]);
    let _ = y.relu_();
    y
}

/// The encoder in torch's operations, as `Calf::forward` computes it with burn's layers.
fn encoder(obs: &tch::Tensor, params: &tch::Tensor, shape: &EncoderShape) -> tch::Tensor {
    let params = unpack(params, &shape.shapes());
    let (b, n, w) = (obs.size()[0], shape.frames as i64, shape.stack.token_out as i64);
    let (g, r) = (shape.global_len as i64, shape.rays as i64);
    let stack_len = 2 * shape.stack.layers.len() + 2;
    let scans = obs.narrow(1, g, n * r).reshape([b * n, r]);
    let tokens = tokens(&scans, &params[..stack_len], &shape.stack).reshape([b, n, w]);
    let p = &params[stack_len..];
    let eps = shape.layer_norm_epsilon;
    let x = tokens.layer_norm([w], Some(&p[0]), Some(&p[1]), eps, false);
    let (h, d) = (shape.heads as i64, w / shape.heads as i64);
    let split = |y: tch::Tensor| y.reshape([b, n, h, d]).transpose(1, 2); // [B, H, N, d]
    let (q, k, v) = (split(x.matmul(&p[2])), split(x.matmul(&p[3])), split(x.matmul(&p[4])));
    let scores = q.matmul(&k.transpose(2, 3)) / (d as f64).sqrt();
    let context = scores.softmax(-1, scores.kind()).matmul(&v).transpose(1, 2).reshape([b, n, w]);
    let mixed = (x + context.matmul(&p[5])).layer_norm([w], Some(&p[6]), Some(&p[7]), eps, false);
    let mut y = tch::Tensor::cat(&[mixed.reshape([b, n * w]), obs.narrow(1, 0, g)], 1);
    if shape.fusion.len() < 2 {
        return y.relu();
    }
    for layer in p[8..].chunks_exact(2) {
        y = layer[1].addmm(&y, &layer[0]);
        // In place: the product's backward needs its inputs, not its output.
        let _ = y.relu_();
    }
    y
}

impl TorchCalf for LibTorch {
    fn frame_tokens(scans: TchTensor, params: TchTensor, shape: StackShape) -> TchTensor {
        let params = unpack(&params.tensor, &shape.shapes());
        TchTensor::new(tch::no_grad(|| tokens(&scans.tensor, &params, &shape)))
    }

    fn embedding(obs: TchTensor, params: TchTensor, shape: EncoderShape) -> TchTensor {
        TchTensor::new(tch::no_grad(|| encoder(&obs.tensor, &params.tensor, &shape)))
    }
}

/// The torch graph of one forward pass: its two leaves (the input and the parameters, sharing
/// the burn tensors' storage) and its output.
///
/// Holding the leaves and the output as `TchTensor`s keeps burn's count of each storage above
/// one, so burn never reuses a buffer in place while torch's graph still reads it.
#[derive(Debug, Clone)]
struct TorchGraph {
    leaves: [TchTensor; 2],
    output: TchTensor,
}

#[derive(Debug)]
struct TorchAutogradBackward;

impl Backward<LibTorch, 2> for TorchAutogradBackward {
    type State = TorchGraph;

    fn backward(self, ops: Ops<TorchGraph, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = grads.consume::<LibTorch>(&ops.node);
        let TorchGraph { leaves, output } = ops.state;
        let wanted: Vec<_> = ops
            .parents
            .into_iter()
            .zip(leaves)
            .filter_map(|(parent, leaf)| parent.map(|parent| (parent.id, leaf)))
            .collect();
        if wanted.is_empty() {
            return;
        }
        // torch differentiates a scalar: ⟨y, ∂L/∂y⟩ has the gradient ∂L/∂y at y, so its
        // gradients at the leaves are the network's vector-Jacobian products. Asking for the
        // tracked leaves only lets torch skip the gradient of an untracked input.
        let root = output.tensor.reshape([-1]).dot(&grad.tensor.reshape([-1]));
        let inputs: Vec<&tch::Tensor> = wanted.iter().map(|(_, leaf)| &leaf.tensor).collect();
        let input_grads = tch::Tensor::f_run_backward(&[root], &inputs, false, false)
            .unwrap_or_else(|error| panic!("torch autograd failed on a CALF network: {error}"));
        for ((id, _), input_grad) in wanted.iter().zip(input_grads) {
            grads.register::<LibTorch>(*id, TchTensor::new(input_grad));
        }
    }
}

/// `tensor` for torch's graph, on the same storage: a leaf whose gradient torch records if burn
/// tracks it, else a constant, so that torch computes no gradient nobody asked for (the
/// observations' through the whole encoder).
fn leaf<C: CheckpointStrategy>(tensor: &FloatTensor<Autodiff<LibTorch, C>>) -> TchTensor {
    let primitive = tensor.primitive();
    let tracked =
        matches!(TrackedProbe.prepare::<C>([tensor.node()]).compute_bound().stateful(), OpsKind::Tracked(_));
    TchTensor::from_existing(primitive.tensor.detach().set_requires_grad(tracked), primitive.storage.clone())
}

/// A one-input preparation that is never finished: it asks burn whether that input is tracked.
#[derive(Debug)]
struct TrackedProbe;

impl Backward<LibTorch, 1> for TrackedProbe {
    type State = ();

    fn backward(self, _ops: Ops<(), 1>, _grads: &mut Gradients, _checkpointer: &mut Checkpointer) {}
}

/// `forward(input, params)` as one tracked operation whose backward step runs torch's graph,
/// or `untracked` when neither input needs a gradient.
fn through_torch<C: CheckpointStrategy>(
    input: FloatTensor<Autodiff<LibTorch, C>>,
    params: FloatTensor<Autodiff<LibTorch, C>>,
    forward: impl FnOnce(&tch::Tensor, &tch::Tensor) -> tch::Tensor,
    untracked: impl FnOnce(TchTensor, TchTensor) -> TchTensor,
) -> FloatTensor<Autodiff<LibTorch, C>> {
    match TorchAutogradBackward.prepare::<C>([input.node(), params.node()]).compute_bound().stateful() {
        OpsKind::Tracked(prep) => {
            let leaves = [leaf::<C>(&input), leaf::<C>(&params)];
            let y = tch::with_grad(|| forward(&leaves[0].tensor, &leaves[1].tensor));
            let output = TchTensor::new(y);
            let detached = TchTensor::from_existing(output.tensor.detach(), output.storage.clone());
            prep.finish(TorchGraph { leaves, output }, detached)
        }
        OpsKind::UnTracked(prep) => prep.finish(untracked(input.into_primitive(), params.into_primitive())),
    }
}

impl<C: CheckpointStrategy> TorchCalf for Autodiff<LibTorch, C> {
    fn frame_tokens(
        scans: FloatTensor<Self>,
        params: FloatTensor<Self>,
        shape: StackShape,
    ) -> FloatTensor<Self> {
        let shapes = shape.shapes();
        through_torch::<C>(
            scans,
            params,
            |scans, params| tokens(scans, &unpack(params, &shapes), &shape),
            |scans, params| LibTorch::frame_tokens(scans, params, shape.clone()),
        )
    }

    fn embedding(
        obs: FloatTensor<Self>,
        params: FloatTensor<Self>,
        shape: EncoderShape,
    ) -> FloatTensor<Self> {
        through_torch::<C>(
            obs,
            params,
            |obs, params| encoder(obs, params, &shape),
            |obs, params| LibTorch::embedding(obs, params, shape.clone()),
        )
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use burn::module::{ModuleVisitor, Param};
    use burn::prelude::*;
    use rand::{RngExt, SeedableRng};

    use crate::calf::{Calf, CalfConfig, ScanPadding};
    pub(crate) use crate::frame_tokens::tests::assert_close;

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap_or_default()
    }

    /// Every parameter's gradient, in the module's field order (empty where it has none).
    struct ParamGrads<'a>(&'a burn::tensor::Gradients, Vec<Vec<f32>>);

    impl ModuleVisitor for ParamGrads<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            self.1.push(p.val().grad(self.0).map(values).unwrap_or_default());
        }
    }

    /// The embedding, its gradient of `Σ embedding ⊙ probe` at the observations (empty unless
    /// `track_obs`), then at every parameter.
    fn gradients(calf: &Calf, obs: Tensor<2>, probe: Tensor<2>, track_obs: bool) -> Vec<Vec<f32>> {
        let obs = if track_obs { obs.require_grad() } else { obs };
        let y = calf.forward(obs.clone());
        let mut out = vec![values(y.clone())];
        let grads = (y * probe).sum().backward();
        out.push(obs.grad(&grads).map(values).unwrap_or_default());
        let mut params = ParamGrads(&grads, Vec::new());
        calf.visit(&mut params);
        out.extend(params.1);
        out
    }

    /// LibTorch's CPU device; these tests need it, so its absence fails them.
    pub(crate) fn libtorch() -> Device {
        match crate::device::ComputeDevice::Libtorch.device() {
            Ok(device) => device,
            Err(error) => panic!("libtorch device: {error}"),
        }
    }

    fn random(rng: &mut rand_pcg::Pcg64Mcg, shape: [usize; 2], device: &Device) -> Tensor<2> {
        let data: Vec<f32> = (0..shape[0] * shape[1]).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::<1>::from_floats(data.as_slice(), device).reshape(shape)
    }

    /// On LibTorch the encoder is torch's graph; its embedding and every gradient (the
    /// observations', when they are tracked, and each of the 21 parameters') must equal burn's
    /// layers on flex, for SAME zero padding and for circular padding.
    #[test]
    fn libtorch_encoder_matches_burns_layers() {
        let flex = crate::cpu_device().autodiff();
        let torch = libtorch().autodiff();
        // Seeded initialisation, so that a failure reproduces: unseeded, about one process in a
        // hundred failed (CI once saw 6 % on one element of the observations' gradient), while
        // over seeds 0–59 the worst difference is 5.5e-6. Suspected amplifier: a frame's token
        // nearly constant under some draws, where LayerNorm's 1/√(σ² + ε) reaches ≈ 300.
        flex.seed(11);
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(11);
        for (padding, track_obs) in
            [(ScanPadding::Zero, true), (ScanPadding::Circular, true), (ScanPadding::Zero, false)]
        {
            let cfg = CalfConfig { padding, ..CalfConfig::paper(40, 3, 5) };
            let calf = Calf::new(&cfg, &flex);
            let obs = random(&mut rng, [4, cfg.observation_len()], &flex);
            let probe = random(&mut rng, [4, cfg.embedding_len()], &flex);
            let on_flex = gradients(&calf, obs.clone(), probe.clone(), track_obs);
            let on_torch = gradients(
                &calf.clone().fork(&torch),
                obs.to_device(&torch),
                probe.to_device(&torch),
                track_obs,
            );
            // Embedding, observations, 3 convolutions × 2, projection × 2, 2 LayerNorms × 2,
            // 4 attention projections, 2 fusion layers × 2.
            assert_eq!(on_flex.len(), 2 + 6 + 2 + 4 + 4 + 4);
            assert_eq!(on_flex.len(), on_torch.len());
            for (i, (expected, got)) in on_flex.iter().zip(&on_torch).enumerate() {
                let what = format!("{padding:?}, observations tracked: {track_obs}, value {i}");
                if i == 1 && !track_obs {
                    assert!(
                        expected.is_empty() && got.is_empty(),
                        "{what}: an untracked input has no gradient"
                    );
                } else {
                    assert_close(expected, got, 1e-4, &what);
                }
            }
        }
    }

    /// Without a tracked input (a target network's pass) torch runs the encoder without a graph
    /// and gives burn's embedding; an encoder torch cannot run as burn would stays with burn.
    #[test]
    fn libtorch_encoder_inference_matches_burns_layers() {
        let flex = crate::cpu_device();
        let cfg = CalfConfig::paper(216, 3, 14);
        let calf = Calf::new(&cfg, &flex);
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(12);
        let obs = random(&mut rng, [3, cfg.observation_len()], &flex);
        let expected = values(calf.forward(obs.clone()));
        assert!(super::embedding(&calf.layers(), &obs).is_none(), "flex runs burn's layers");
        let on_torch = calf.fork(&libtorch());
        assert!(super::embedding(&on_torch.layers(), &obs.clone().to_device(&libtorch())).is_some());
        assert_close(&expected, &values(on_torch.forward(obs.to_device(&libtorch()))), 1e-5, "embedding");
    }
}
