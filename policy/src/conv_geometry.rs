//! Which of CALF's convolutions a fast path can run exactly as burn's layers do, their geometry,
//! and the stack's parameters packed into one vector, as the LibTorch path (`torch_calf.rs`) and
//! the flex kernels (`flex_calf.rs`) take them.

use burn::nn::Linear;
use burn::nn::PaddingConfig1d;
use burn::nn::conv::Conv1d;
use burn::prelude::*;

/// One convolution as a fast path runs it: its shape, its stride, and `(low, high)` padding, of zeros
/// or (`circular`) wrapped from the other end of the scan.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvGeometry {
    pub channels_in: usize,
    pub channels_out: usize,
    pub kernel: usize,
    pub stride: usize,
    pub low: usize,
    pub high: usize,
    pub circular: bool,
}

/// Each layer's geometry, if a fast path can run every one of them as burn would: a bias, unit
/// dilation, one group, and explicit or valid padding.
pub(crate) fn geometry(convs: &[Conv1d], circular: &[(usize, usize)]) -> Option<Vec<ConvGeometry>> {
    convs
        .iter()
        .enumerate()
        .map(|(i, conv)| {
            let (low, high) = match (circular.get(i), &conv.padding) {
                (Some(&wrapped), PaddingConfig1d::Valid) => wrapped,
                (None, PaddingConfig1d::Valid) => (0, 0),
                (None, PaddingConfig1d::Explicit(low, high)) => (*low, *high),
                _ => return None,
            };
            let plain = conv.bias.is_some() && conv.dilation == 1 && conv.groups == 1;
            let [channels_out, channels_in, kernel] = conv.weight.dims();
            plain.then_some(ConvGeometry {
                channels_in,
                channels_out,
                kernel,
                stride: conv.stride,
                low,
                high,
                circular: circular.get(i).is_some(),
            })
        })
        .collect()
}

/// The stack's shape: its convolutions, then the token projection's input and output widths.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StackShape {
    pub layers: Vec<ConvGeometry>,
    pub token_in: usize,
    pub token_out: usize,
}

/// The stack's shape and its parameters in packing order (each layer's weight [out, in, k] and
/// bias [out], then the projection's weight [in, out] and bias [out], each flattened), if a fast
/// path can run every layer as burn's layers do.
pub(crate) fn stack_params(
    convs: &[Conv1d],
    circular: &[(usize, usize)],
    token: &Linear,
) -> Option<(StackShape, Vec<Tensor<1>>)> {
    let layers = geometry(convs, circular)?;
    let [token_in, token_out] = token.weight.dims();
    let mut params = Vec::with_capacity(2 * convs.len() + 2);
    for conv in convs {
        params.push(conv.weight.val().flatten::<1>(0, 2));
        params.push(conv.bias.as_ref()?.val());
    }
    params.push(token.weight.val().flatten::<1>(0, 1));
    params.push(token.bias.as_ref()?.val());
    Some((StackShape { layers, token_in, token_out }, params))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::conv::Conv1dConfig;

    #[test]
    fn only_plain_convolutions_run_in_torch() {
        let device = crate::cpu_device();
        let conv = |padding| Conv1dConfig::new(2, 3, 3).with_stride(2).with_padding(padding).init(&device);
        let zero = conv(PaddingConfig1d::Explicit(1, 2));
        assert_eq!(
            geometry(std::slice::from_ref(&zero), &[]),
            Some(vec![ConvGeometry {
                channels_in: 2,
                channels_out: 3,
                kernel: 3,
                stride: 2,
                low: 1,
                high: 2,
                circular: false
            }])
        );
        let valid = conv(PaddingConfig1d::Valid);
        assert_eq!(
            geometry(std::slice::from_ref(&valid), &[(3, 1)]),
            Some(vec![ConvGeometry {
                channels_in: 2,
                channels_out: 3,
                kernel: 3,
                stride: 2,
                low: 3,
                high: 1,
                circular: true
            }])
        );
        // Wrapped padding on top of the convolution's own zeros, and no bias, stay with burn.
        assert_eq!(geometry(std::slice::from_ref(&zero), &[(1, 1)]), None);
        let unbiased = Conv1d { bias: None, ..valid };
        assert_eq!(geometry(&[unbiased], &[]), None);
    }
}
