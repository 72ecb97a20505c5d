//! Moving values between `Vec<f32>` and tensors: the two conversions every module that feeds or
//! reads a network uses.

use burn::prelude::*;

pub(crate) fn matrix(values: &[f32], rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    Tensor::<2>::from_data(TensorData::new(values.to_vec(), [rows, cols]), device)
}

pub(crate) fn to_vec(t: Tensor<2>) -> Vec<f32> {
    let n = t.shape().num_elements();
    t.into_data().try_to_vec::<f32>().unwrap_or_else(|_| vec![f32::NAN; n])
}
