//! CALF's per-frame stack, scan → convolutions → token: on flex one operation with its own
//! channels-last kernels (`flex_calf.rs`, `stack_kernels.rs`, which say why), on a LibTorch device
//! one operation whose gradient comes from torch's own autograd (`torch_calf.rs`), elsewhere
//! (and for stacks neither fast path runs exactly) burn's layers.

use burn::nn::Linear;
use burn::nn::conv::Conv1d;
use burn::prelude::*;
use burn::tensor::activation::relu;

/// The per-frame token of each scan: [M, R] → [M, token], `relu(token(flatten(relu(conv_L(…
/// relu(conv_1(pad(x))))))))`. `circular[i]` is layer i's wrap-around padding (valid convolutions
/// then); an empty `circular` means the convolutions' own zero padding.
pub fn frame_tokens(
    convs: &[Conv1d],
    circular: &[(usize, usize)],
    token: &Linear,
    scans: Tensor<2>,
) -> Tensor<2> {
    if scans.dims()[0] >= crate::flex_calf::MIN_SCANS
        && let Some(tokens) = crate::flex_calf::frame_tokens(convs, circular, token, &scans)
    {
        return tokens;
    }
    #[cfg(feature = "tch")]
    if let Some(tokens) = crate::torch_calf::frame_tokens(convs, circular, token, &scans) {
        return tokens;
    }
    burn_layers(convs, circular, token, scans)
}

/// The stack as burn's layers compute it, on any device: the reference the fast paths are
/// tested against.
pub fn burn_layers(
    convs: &[Conv1d],
    circular: &[(usize, usize)],
    token: &Linear,
    scans: Tensor<2>,
) -> Tensor<2> {
    let [m, r] = scans.dims();
    let mut x = scans.reshape([m, 1, r]);
    for (i, conv) in convs.iter().enumerate() {
        if let Some(&(low, high)) = circular.get(i) {
            x = wrap(x, low, high);
        }
        x = relu(conv.forward(x));
    }
    let [_, c, l] = x.dims();
    relu(token.forward(x.reshape([m, c * l])))
}

/// Pads [M, C, L] with `low` values from the end and `high` values from the start.
pub fn wrap(x: Tensor<3>, low: usize, high: usize) -> Tensor<3> {
    let l = x.dims()[2];
    let mut parts = Vec::with_capacity(3);
    if low > 0 {
        parts.push(x.clone().narrow(2, l - low, low));
    }
    parts.push(x.clone());
    if high > 0 {
        parts.push(x.narrow(2, 0, high));
    }
    Tensor::cat(parts, 2)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::calf::{CalfConfig, ScanPadding};
    #[cfg(feature = "tch")]
    use crate::torch_calf::tests::libtorch;
    use burn::module::Param;
    use burn::nn::PaddingConfig1d;
    use burn::nn::conv::Conv1dConfig;
    use rand::{RngExt, SeedableRng};

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap_or_default()
    }

    fn tensor<const D: usize>(data: &[f32], shape: [usize; D], device: &Device) -> Tensor<D> {
        Tensor::<1>::from_floats(data, device).reshape(shape)
    }

    /// `got` equals `expected` value by value, to `tolerance` relative to 1 + |e|.
    pub(crate) fn assert_close(expected: &[f32], got: &[f32], tolerance: f32, what: &str) {
        assert_eq!(expected.len(), got.len(), "{what}: lengths");
        assert!(!expected.is_empty(), "{what}: empty");
        for (j, (e, g)) in expected.iter().zip(got).enumerate() {
            assert!((e - g).abs() <= tolerance * (1.0 + e.abs()), "{what}[{j}]: expected {e}, got {g}");
        }
    }

    type Stack = fn(&[Conv1d], &[(usize, usize)], &Linear, Tensor<2>) -> Tensor<2>;

    /// The stack's output and the gradients of `Σ tokens ⊙ probe` at the scans, then at each
    /// parameter (layer by layer, then the projection), computed by `stack`.
    fn gradients(
        stack: Stack,
        convs: &[Conv1d],
        circular: &[(usize, usize)],
        token: &Linear,
        scans: Tensor<2>,
        probe: Tensor<2>,
    ) -> Vec<Vec<f32>> {
        let scans = scans.require_grad();
        let y = stack(convs, circular, token, scans.clone());
        let mut out = vec![values(y.clone())];
        let grads = (y * probe).sum().backward();
        out.push(scans.grad(&grads).map(values).unwrap_or_default());
        let grad = |p: Option<Vec<f32>>| p.unwrap_or_default();
        for conv in convs {
            out.push(grad(conv.weight.val().grad(&grads).map(values)));
            out.push(grad(conv.bias.as_ref().and_then(|b| b.val().grad(&grads)).map(values)));
        }
        out.push(grad(token.weight.val().grad(&grads).map(values)));
        out.push(grad(token.bias.as_ref().and_then(|b| b.val().grad(&grads)).map(values)));
        out
    }

    /// The devices this build runs the stack on: flex (burn's layers), and LibTorch's CPU (torch's
    /// graph) where it is compiled in.
    fn devices() -> Vec<Device> {
        #[cfg_attr(not(feature = "tch"), allow(unused_mut))]
        let mut devices = vec![crate::cpu_device().autodiff()];
        #[cfg(feature = "tch")]
        devices.push(libtorch().autodiff());
        devices
    }

    /// The stack by hand, one layer: scan [1, −2, 3, 4, −5], kernel [1, 1, 1], bias −1, stride 2,
    /// SAME padding (1, 1): windows [0, 1, −2], [−2, 3, 4], [4, −5, 0] → relu([−2, 4, −2]) =
    /// [0, 4, 0]; projection [2, 3, 5], bias 1 → token relu(12 + 1) = 13. With ∂L/∂token = 1:
    /// ∂/∂projection = [0, 4, 0], ∂/∂its bias = 1; the feature map's gradient [2, 3, 5] passes
    /// the middle window only: ∂/∂kernel = 3·[−2, 3, 4], ∂/∂bias = 3, ∂/∂scan = [0, 3, 3, 3, 0].
    /// The flex kernels whatever the batch (the dispatch leaves batches below
    /// `flex_calf::MIN_SCANS` to burn's layers).
    fn flex_kernels(
        convs: &[Conv1d],
        circular: &[(usize, usize)],
        token: &Linear,
        scans: Tensor<2>,
    ) -> Tensor<2> {
        crate::flex_calf::frame_tokens(convs, circular, token, &scans).expect("flex runs CALF's stack")
    }

    #[test]
    fn stack_by_hand_on_every_device() {
        let flex = crate::cpu_device().autodiff();
        let paths =
            devices().into_iter().map(|d| (d, frame_tokens as Stack)).chain([(flex, flex_kernels as Stack)]);
        for (device, stack) in paths {
            let conv =
                Conv1dConfig::new(1, 1, 3).with_stride(2).with_padding(PaddingConfig1d::Explicit(1, 1));
            let conv = Conv1d {
                weight: Param::from_tensor(tensor(&[1.0, 1.0, 1.0], [1, 1, 3], &device)),
                bias: Some(Param::from_tensor(tensor(&[-1.0], [1], &device))),
                ..conv.init(&device)
            };
            let token = Linear {
                weight: Param::from_tensor(tensor(&[2.0, 3.0, 5.0], [3, 1], &device)),
                bias: Some(Param::from_tensor(tensor(&[1.0], [1], &device))),
            };
            let scans = tensor(&[1.0, -2.0, 3.0, 4.0, -5.0], [1, 5], &device);
            let probe = tensor(&[1.0], [1, 1], &device);
            let got = gradients(stack, &[conv], &[], &token, scans, probe);
            let expected: [&[f32]; 6] =
                [&[13.0], &[0.0, 3.0, 3.0, 3.0, 0.0], &[-6.0, 9.0, 12.0], &[3.0], &[0.0, 4.0, 0.0], &[1.0]];
            assert_eq!(got.len(), expected.len());
            for (i, (g, e)) in got.iter().zip(expected).enumerate() {
                assert_eq!(g.as_slice(), e, "{device:?}: value {i}");
            }
        }
    }

    /// On LibTorch the stack is torch's graph; its tokens and every gradient must equal burn's
    /// layers on flex, for CALF's SAME zero padding and for circular padding.
    #[cfg(feature = "tch")]
    #[test]
    fn libtorch_autograd_matches_burns_layers() {
        let flex = crate::cpu_device().autodiff();
        let torch = libtorch().autodiff();
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(9);
        let mut random = |shape: [usize; 2]| {
            let data: Vec<f32> = (0..shape[0] * shape[1]).map(|_| rng.random_range(-1.0..1.0)).collect();
            tensor(&data, shape, &flex)
        };
        for padding in [ScanPadding::Zero, ScanPadding::Circular] {
            let cfg = CalfConfig { padding, ..CalfConfig::paper(40, 1, 0) };
            let (convs, circular, token) = stack(&cfg, &flex);
            let scans = random([6, 40]);
            let probe = random([6, cfg.token]);
            let on_flex = gradients(burn_layers, &convs, &circular, &token, scans.clone(), probe.clone());
            let convs_torch: Vec<Conv1d> = convs.iter().map(|c| c.clone().fork(&torch)).collect();
            let token_torch = token.clone().fork(&torch);
            let on_torch = gradients(
                frame_tokens,
                &convs_torch,
                &circular,
                &token_torch,
                scans.to_device(&torch),
                probe.to_device(&torch),
            );
            assert_eq!(on_flex.len(), on_torch.len());
            for (i, (expected, got)) in on_flex.iter().zip(&on_torch).enumerate() {
                assert_close(expected, got, 1e-4, &format!("{padding:?} value {i}"));
            }
        }
    }

    /// Without a tracked input (a target network's or an actor's pass) torch runs the stack
    /// without a graph and gives burn's tokens.
    #[cfg(feature = "tch")]
    #[test]
    fn libtorch_inference_matches_burns_layers() {
        let flex = crate::cpu_device();
        let torch = libtorch();
        let cfg = CalfConfig::paper(216, 1, 0);
        let (convs, circular, token) = stack(&cfg, &flex);
        let data: Vec<f32> = (0..4 * 216).map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0).collect();
        let scans = tensor(&data, [4, 216], &flex);
        let expected = values(burn_layers(&convs, &circular, &token, scans.clone()));
        let convs: Vec<Conv1d> = convs.into_iter().map(|c| c.fork(&torch)).collect();
        let got = values(frame_tokens(&convs, &circular, &token.fork(&torch), scans.to_device(&torch)));
        assert_close(&expected, &got, 1e-5, "tokens");
    }

    /// CALF's convolutions, wrap pads and token projection for `cfg`, as `Calf::new` builds them.
    fn stack(cfg: &CalfConfig, device: &Device) -> (Vec<Conv1d>, Vec<(usize, usize)>, Linear) {
        let calf = crate::calf::Calf::new(cfg, device);
        let (convs, circular, token) = calf.frame_stack();
        (convs.to_vec(), circular.to_vec(), token.clone())
    }

    fn random(rng: &mut rand_pcg::Pcg64Mcg, shape: [usize; 2], device: &Device) -> Tensor<2> {
        let data: Vec<f32> = (0..shape[0] * shape[1]).map(|_| rng.random_range(-1.0..1.0)).collect();
        tensor(&data, shape, device)
    }

    /// On flex the stack is the channels-last kernels; their tokens and every gradient (the
    /// scans', each convolution's weight and bias, the projection's) must equal burn's layers,
    /// for CALF's SAME zero padding and for circular padding, at batch 1 and at a learner batch
    /// (256 steps × 3 frames = 768 scans of 216 rays).
    ///
    /// Seeded: a ReLU whose input rounds to the other side of zero in one of the two sums
    /// (about one in a few million units) sends the whole upstream gradient the other way, which
    /// moves the sums below it past any tolerance; some unseeded draws of the weights hit one.
    #[test]
    fn flex_kernels_match_burns_layers() {
        let flex = crate::cpu_device().autodiff();
        flex.seed(21);
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(21);
        for padding in [ScanPadding::Zero, ScanPadding::Circular] {
            let cfg = CalfConfig { padding, ..CalfConfig::paper(216, 1, 0) };
            let (convs, circular, token) = stack(&cfg, &flex);
            for rows in [1, 768] {
                let scans = random(&mut rng, [rows, 216], &flex);
                let probe = random(&mut rng, [rows, cfg.token], &flex);
                let expected =
                    gradients(burn_layers, &convs, &circular, &token, scans.clone(), probe.clone());
                let got = gradients(flex_kernels, &convs, &circular, &token, scans, probe);
                assert_eq!(expected.len(), 2 + 2 * convs.len() + 2);
                for (i, (e, g)) in expected.iter().zip(&got).enumerate() {
                    assert_close(e, g, 1e-4, &format!("{padding:?}, {rows} scans, value {i}"));
                }
            }
        }
    }

    /// Without a tracked input (a target network's or an actor's pass) the kernels give burn's
    /// tokens too.
    #[test]
    fn flex_inference_matches_burns_layers() {
        let flex = crate::cpu_device();
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(22);
        let (convs, circular, token) = stack(&CalfConfig::paper(216, 1, 0), &flex);
        let scans = random(&mut rng, [5, 216], &flex);
        let expected = values(burn_layers(&convs, &circular, &token, scans.clone()));
        let got = values(flex_kernels(&convs, &circular, &token, scans));
        assert_close(&expected, &got, 1e-5, "tokens");
    }

    /// The same bits on one thread as on the pool: tokens and every gradient.
    #[test]
    fn flex_kernels_give_the_same_bits_on_any_thread_count() {
        let flex = crate::cpu_device().autodiff();
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(23);
        let (convs, circular, token) = stack(&CalfConfig::paper(216, 1, 0), &flex);
        let scans = random(&mut rng, [300, 216], &flex);
        let probe = random(&mut rng, [300, 64], &flex);
        let run = || gradients(flex_kernels, &convs, &circular, &token, scans.clone(), probe.clone());
        let pooled = run();
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("a one-thread pool");
        let single = one.install(run);
        for (i, (a, b)) in pooled.iter().zip(&single).enumerate() {
            assert!(a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()), "value {i} differs");
        }
    }
}
