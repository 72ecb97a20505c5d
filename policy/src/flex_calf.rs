//! CALF's per-frame stack on the flex backend as one burn operation whose forward and backward
//! passes are the channels-last kernels of `stack_kernels.rs` (which say why), in place of
//! burn's convolution layers. The LibTorch device has its own (`torch_calf.rs`).
//!
//! The parameters enter packed into one vector by burn's `cat` (extension operations take a fixed
//! number of tensors); `cat`'s backward routes each parameter's gradient back out. A stack the
//! kernels cannot run as burn would (see `conv_geometry::geometry`) stays with burn's layers.

use std::borrow::Cow;
use std::fmt;
use std::sync::Arc;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, DispatchDevice, Flex, backend_extension};
use burn::nn::Linear;
use burn::nn::conv::Conv1d;
use burn::prelude::*;
use burn::tensor::DType;

use crate::conv_geometry::{StackShape, stack_params};
use crate::stack_kernels::{Activations, Plan, Weights};

/// Scans below which the stack stays with burn's layers: packing and rearranging the parameters
/// (some 130 k values) costs more than burn's convolutions of a handful of scans, and an actor
/// with the token cache encodes one scan per step (`legnav bench learner --act-batch 1`:
/// 4 815 observations/s with burn's layers, 3 805 with the kernels).
pub(crate) const MIN_SCANS: usize = 8;

/// The per-frame stack as a backend operation: scans [M, R] and the packed parameters →
/// tokens [M, token].
#[backend_extension(Flex, Autodiff)]
pub trait FlexCalf: Backend {
    fn frame_tokens(scans: FloatTensor<Self>, params: FloatTensor<Self>, plan: Plan) -> FloatTensor<Self>;
}

/// [`crate::frame_tokens::frame_tokens`] on a flex device; `None` elsewhere, for a float type
/// other than f32, or for a stack the kernels cannot run as burn would.
pub(crate) fn frame_tokens(
    convs: &[Conv1d],
    circular: &[(usize, usize)],
    token: &Linear,
    scans: &Tensor<2>,
) -> Option<Tensor<2>> {
    let on_flex = matches!(scans.device().as_dispatch().clone().inner(), DispatchDevice::Flex(_));
    if !on_flex || scans.dtype() != DType::F32 {
        return None;
    }
    let (shape, params): (StackShape, _) = stack_params(convs, circular, token)?;
    let plan = Plan::new(&shape, scans.dims()[1])?;
    Some(Tensor::from_dispatch(<Dispatch as FlexCalf>::frame_tokens(
        scans.clone().into_dispatch(),
        Tensor::cat(params, 0).into_dispatch(),
        plan,
    )))
}

/// A flex tensor's values in row-major order, borrowed when it is already laid out so.
fn values(tensor: &FlexTensor) -> Cow<'_, [f32]> {
    match tensor.as_slice::<f32>() {
        Some(values) => Cow::Borrowed(values),
        None => Cow::Owned(tensor.to_contiguous().as_slice::<f32>().map(<[f32]>::to_vec).unwrap_or_default()),
    }
}

fn tensor(values: Vec<f32>, shape: impl Into<burn::tensor::Shape>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape.into()))
}

/// The plan's weights from the packed parameter tensor. The packing is ours (`stack_params`),
/// so a count that is not the plan's is a bug, not an input error.
fn weights(plan: &Plan, params: &FlexTensor) -> Weights {
    match plan.weights(&values(params)) {
        Some(weights) => weights,
        None => panic!(
            "flex CALF stack: {} packed parameters for a plan of {}",
            params.layout().num_elements(),
            plan.param_count()
        ),
    }
}

impl FlexCalf for Flex {
    fn frame_tokens(scans: FlexTensor, params: FlexTensor, plan: Plan) -> FlexTensor {
        let m = scans.layout().shape()[0];
        let tokens = plan.forward(&values(&scans), &weights(&plan, &params)).tokens;
        tensor(tokens, [m, plan.token_out()])
    }
}

/// What the backward pass reads: the scans, the rearranged weights and the activations. Shared,
/// because burn may clone an operation's state and these are tens of megabytes at batch 256.
#[derive(Clone)]
struct StackState {
    plan: Plan,
    scans: Arc<Vec<f32>>,
    weights: Arc<Weights>,
    activations: Arc<Activations>,
}

impl fmt::Debug for StackState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("StackState")
            .field("plan", &self.plan)
            .field("scans", &self.scans.len())
            .field("activations", &self.activations.values.len())
            .finish()
    }
}

#[derive(Debug)]
struct StackBackward;

impl Backward<Flex, 2> for StackBackward {
    type State = StackState;

    fn backward(self, ops: Ops<StackState, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let d_tokens = grads.consume::<Flex>(&ops.node);
        let StackState { plan, scans, weights, activations } = ops.state;
        let [scans_parent, params_parent] = ops.parents;
        let gradients =
            plan.backward(&scans, &weights, &activations, &values(&d_tokens), scans_parent.is_some());
        if let Some(parent) = scans_parent {
            // One row of tokens per scan.
            let rows = d_tokens.layout().shape()[0].max(1);
            grads.register::<Flex>(parent.id, tensor(gradients.scans, [rows, scans.len() / rows]));
        }
        if let Some(parent) = params_parent {
            let n = gradients.params.len();
            grads.register::<Flex>(parent.id, tensor(gradients.params, [n]));
        }
    }
}

impl<C: CheckpointStrategy> FlexCalf for Autodiff<Flex, C> {
    fn frame_tokens(scans: FloatTensor<Self>, params: FloatTensor<Self>, plan: Plan) -> FloatTensor<Self> {
        match StackBackward.prepare::<C>([scans.node(), params.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let m = scans.primitive().layout().shape()[0];
                let input = values(scans.primitive()).into_owned();
                let weights = weights(&plan, params.primitive());
                let activations = plan.forward(&input, &weights);
                let tokens = tensor(activations.tokens.clone(), [m, plan.token_out()]);
                let state = StackState {
                    plan,
                    scans: Arc::new(input),
                    weights: Arc::new(weights),
                    activations: Arc::new(activations),
                };
                prep.finish(state, tokens)
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(Flex::frame_tokens(scans.into_primitive(), params.into_primitive(), plan))
            }
        }
    }
}
