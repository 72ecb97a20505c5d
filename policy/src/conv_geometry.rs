//! Which of CALF's convolutions torch can run exactly as burn's layers do, and their geometry
//! as torch's fast path (`torch_calf.rs`) needs it.

use burn::nn::PaddingConfig1d;
use burn::nn::conv::Conv1d;

/// One convolution as torch runs it: its shape, its stride, and `(low, high)` padding, of zeros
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

/// Each layer's geometry, if torch can run every one of them as burn would: a bias, unit
/// dilation, one group, and explicit or valid padding.
#[cfg_attr(not(feature = "tch"), allow(dead_code))]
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
