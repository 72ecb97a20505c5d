//! Operations on a module's gradients before an optimiser step: the global-norm clip (one L2
//! norm over every tensor, torch's `clip_grad_norm_`; burn's own clipping is per tensor).

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::prelude::*;

/// Sums squared gradients over every float parameter.
struct SquaredNorm<'a> {
    grads: &'a GradientsParams,
    total: f32,
}

impl ModuleVisitor for SquaredNorm<'_> {
    fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(p.id) {
            let v = g.into_data().try_to_vec::<f32>().unwrap_or_default();
            self.total += v.iter().map(|x| x * x).sum::<f32>();
        }
    }
}

/// Multiplies every parameter's gradient by `scale`.
struct ScaleGrads<'a> {
    grads: &'a mut GradientsParams,
    scale: f32,
}

impl ModuleMapper for ScaleGrads<'_> {
    fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
        if let Some(g) = self.grads.remove::<D>(p.id) {
            self.grads.register::<D>(p.id, g.mul_scalar(self.scale));
        }
        p
    }
}

/// The L2 norm over all of `module`'s gradients in `grads`.
pub fn global_norm<M: Module>(module: &M, grads: &GradientsParams) -> f32 {
    let mut norm = SquaredNorm { grads, total: 0.0 };
    module.visit(&mut norm);
    norm.total.sqrt()
}

/// torch's `clip_grad_norm_`: one L2 norm over all gradients, scaled down to `max_norm`.
/// Returns the norm before clipping.
pub fn clip_global_norm<M: Module>(module: &M, grads: &mut GradientsParams, max_norm: f32) -> f32 {
    let total = global_norm(module, grads);
    let scale = max_norm / (total + 1e-6);
    if scale < 1.0 {
        let _ = module.clone().map(&mut ScaleGrads { grads, scale });
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Module, Debug)]
    struct Two {
        a: Param<Tensor<1>>,
        b: Param<Tensor<1>>,
    }

    fn two() -> Two {
        let device = crate::cpu_device().autodiff();
        Two {
            a: Param::from_tensor(Tensor::<1>::zeros([1], &device)),
            b: Param::from_tensor(Tensor::<1>::zeros([1], &device)),
        }
    }

    fn grad(g: &GradientsParams, p: &Param<Tensor<1>>) -> f32 {
        g.get::<1>(p.id).map_or(f32::NAN, |t| t.into_data().try_to_vec::<f32>().unwrap_or_default()[0])
    }

    #[test]
    fn global_norm_clipping_scales_all_gradients_together() {
        // Loss = 3·w₁ + 4·w₂ over two separate parameters: gradient norm 5, clipped to 1 gives
        // (0.6, 0.8): one norm over both tensors, not 1 each.
        let m = two();
        let loss = m.a.val().mul_scalar(3.0) + m.b.val().mul_scalar(4.0);
        let mut grads = loss.backward();
        let mut params = GradientsParams::from_module(&mut grads, &m);
        let norm = clip_global_norm(&m, &mut params, 1.0);
        assert!((norm - 5.0).abs() < 1e-5);
        let (ga, gb) = (grad(&params, &m.a), grad(&params, &m.b));
        assert!((ga - 0.6).abs() < 1e-5 && (gb - 0.8).abs() < 1e-5, "{ga} {gb}");
        // Below the bound nothing changes.
        let mut params = GradientsParams::from_module(&mut (m.a.val().mul_scalar(0.3)).backward(), &m);
        assert!((clip_global_norm(&m, &mut params, 1.0) - 0.3).abs() < 1e-6);
        assert!((grad(&params, &m.a) - 0.3).abs() < 1e-6);
    }
}
