//! Where a learner's networks run: a runtime choice among the burn backends compiled in.
//!
//! `flex` (pure Rust) is always there and is what actors use. The cargo feature `tch` adds
//! burn's LibTorch backend (CPU and CUDA devices; it builds offline against the PyPI `torch`
//! wheel, see the README); `cuda` is the GPU build of the learner and, because burn's own CubeCL
//! CUDA backend cannot be built where its build script cannot download LLVM, it means LibTorch's
//! CUDA device. `cubecl-cuda` switches on burn's CubeCL CUDA backend for build hosts that can.
//! Devices are named explicitly, never through `Device::default()`, so that compiling in another
//! backend never moves a run silently.

use std::fmt;
use std::str::FromStr;

pub use burn::prelude::Device;
use serde::{Deserialize, Serialize};

/// Whether `device` computes on the CPU (flex, LibTorch's CPU device), where the learner
/// takes its fused CPU kernels instead of the tensor forms GPUs want.
pub fn is_cpu(device: &Device) -> bool {
    #[cfg(feature = "tch")]
    {
        if *device == libtorch::cpu() {
            return true;
        }
    }
    *device == Device::flex()
}

/// A compute device by name: `flex`, `libtorch`, `cuda[:N]` (LibTorch's CUDA) or
/// `cubecl-cuda[:N]`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum ComputeDevice {
    #[default]
    Flex,
    Libtorch,
    LibtorchCuda(usize),
    CubeclCuda(usize),
}

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum DeviceError {
    #[error("unknown device {0:?}: expected flex, libtorch, cuda[:N] or cubecl-cuda[:N]")]
    Unknown(String),
    #[error(
        "device {device} needs the `{feature}` cargo feature, which this legnav was built without \
         (its devices: {available}; rebuild with `cargo build --release --features {feature}`, \
         the README says what it needs)"
    )]
    NotCompiled { device: ComputeDevice, feature: &'static str, available: String },
    #[error("device {device} is not available: {why}")]
    Unavailable { device: ComputeDevice, why: String },
}

impl ComputeDevice {
    /// The cargo feature that compiles this device's backend in (none for `flex`).
    pub fn feature(self) -> Option<&'static str> {
        match self {
            Self::Flex => None,
            Self::Libtorch => Some("tch"),
            Self::LibtorchCuda(_) => Some("cuda"),
            Self::CubeclCuda(_) => Some("cubecl-cuda"),
        }
    }

    /// The burn device, after checking that the backend is compiled in and, for LibTorch's CUDA,
    /// that libtorch sees that GPU (burn would otherwise panic on the first tensor).
    pub fn device(self) -> Result<Device, DeviceError> {
        match self {
            Self::Flex => Ok(Device::flex()),
            #[cfg(feature = "tch")]
            Self::Libtorch => Ok(libtorch::cpu()),
            #[cfg(feature = "tch")]
            Self::LibtorchCuda(index) => {
                libtorch::cuda(index).map_err(|why| DeviceError::Unavailable { device: self, why })
            }
            #[cfg(feature = "cubecl-cuda")]
            Self::CubeclCuda(index) => Ok(Device::cuda(index)),
            // Only the devices whose backend is compiled in have an arm above.
            #[allow(unreachable_patterns)]
            _ => Err(DeviceError::NotCompiled {
                device: self,
                feature: self.feature().unwrap_or("flex"),
                available: Self::compiled_names().join(", "),
            }),
        }
    }

    /// The CPU threads the backend's kernels use (flex: rayon's pool; LibTorch: its intra-op
    /// pool, `OMP_NUM_THREADS` or `torch.set_num_threads`).
    pub fn threads(self) -> usize {
        match self {
            #[cfg(feature = "tch")]
            Self::Libtorch | Self::LibtorchCuda(_) => usize::try_from(tch::get_num_threads()).unwrap_or(0),
            _ => rayon::current_num_threads(),
        }
    }

    /// Every device name this binary can run, as the errors list them.
    pub fn compiled_names() -> Vec<&'static str> {
        let mut names = vec!["flex"];
        if cfg!(feature = "tch") {
            names.extend(["libtorch", "cuda[:N]"]);
        }
        if cfg!(feature = "cubecl-cuda") {
            names.push("cubecl-cuda[:N]");
        }
        names
    }
}

#[cfg(feature = "tch")]
#[allow(deprecated)] // burn marks its LibTorch backend deprecated; it is the GPU route that builds here
mod libtorch {
    use burn::prelude::Device;

    pub fn cpu() -> Device {
        Device::libtorch()
    }

    pub fn cuda(index: usize) -> Result<Device, String> {
        let visible = usize::try_from(tch::Cuda::device_count()).unwrap_or(0);
        if index >= visible {
            return Err(format!(
                "libtorch sees {visible} CUDA device(s){}",
                if visible == 0 { " (no NVIDIA GPU or driver here, or a CPU-only libtorch)" } else { "" }
            ));
        }
        Ok(Device::libtorch_cuda(index))
    }
}

fn split_index(rest: &str, text: &str) -> Result<usize, DeviceError> {
    match rest {
        "" => Ok(0),
        _ => rest
            .strip_prefix(':')
            .and_then(|n| n.parse().ok())
            .ok_or_else(|| DeviceError::Unknown(text.to_owned())),
    }
}

impl FromStr for ComputeDevice {
    type Err = DeviceError;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let lower = text.trim().to_ascii_lowercase();
        match lower.as_str() {
            "flex" | "cpu" => Ok(Self::Flex),
            "libtorch" => Ok(Self::Libtorch),
            _ => {
                if let Some(rest) = lower.strip_prefix("cubecl-cuda") {
                    split_index(rest, text).map(Self::CubeclCuda)
                } else if let Some(rest) = lower.strip_prefix("cuda") {
                    split_index(rest, text).map(Self::LibtorchCuda)
                } else {
                    Err(DeviceError::Unknown(text.to_owned()))
                }
            }
        }
    }
}

impl fmt::Display for ComputeDevice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Flex => f.write_str("flex"),
            Self::Libtorch => f.write_str("libtorch"),
            Self::LibtorchCuda(i) => write!(f, "cuda:{i}"),
            Self::CubeclCuda(i) => write!(f, "cubecl-cuda:{i}"),
        }
    }
}

impl TryFrom<String> for ComputeDevice {
    type Error = DeviceError;
    fn try_from(text: String) -> Result<Self, Self::Error> {
        text.parse()
    }
}

impl From<ComputeDevice> for String {
    fn from(device: ComputeDevice) -> Self {
        device.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_print_back() {
        for (text, device) in [
            ("flex", ComputeDevice::Flex),
            ("CPU", ComputeDevice::Flex),
            ("libtorch", ComputeDevice::Libtorch),
            ("cuda", ComputeDevice::LibtorchCuda(0)),
            ("cuda:3", ComputeDevice::LibtorchCuda(3)),
            ("cubecl-cuda:1", ComputeDevice::CubeclCuda(1)),
        ] {
            assert_eq!(text.parse::<ComputeDevice>(), Ok(device), "{text}");
            assert_eq!(device.to_string().parse::<ComputeDevice>(), Ok(device));
        }
        for bad in ["gpu", "cuda:", "cuda:x", "cuda1", "libtorch:0", ""] {
            assert_eq!(bad.parse::<ComputeDevice>(), Err(DeviceError::Unknown(bad.into())), "{bad}");
        }
    }

    #[test]
    fn a_backend_not_compiled_in_is_an_error_that_names_the_feature() {
        assert!(ComputeDevice::Flex.device().is_ok());
        if !cfg!(feature = "cubecl-cuda") {
            let err = ComputeDevice::CubeclCuda(0).device().unwrap_err();
            assert!(err.to_string().contains("--features cubecl-cuda"), "{err}");
        }
        if !cfg!(feature = "tch") {
            let err = ComputeDevice::Libtorch.device().unwrap_err();
            assert!(err.to_string().contains("--features tch"), "{err}");
            assert_eq!(ComputeDevice::compiled_names(), vec!["flex"]);
        }
    }

    #[cfg(feature = "tch")]
    #[test]
    fn libtorch_runs_and_a_missing_gpu_is_reported() {
        use burn::prelude::*;
        let device = ComputeDevice::Libtorch.device().unwrap();
        let x = Tensor::<1>::from_data(TensorData::new(vec![1.0f32, 2.0, 3.0], [3]), &device);
        assert_eq!(x.sum().into_data().try_to_vec::<f32>().unwrap(), vec![6.0]);
        if tch::Cuda::device_count() == 0 {
            let err = ComputeDevice::LibtorchCuda(0).device().unwrap_err();
            assert!(err.to_string().contains("sees 0 CUDA device"), "{err}");
        }
    }
}
