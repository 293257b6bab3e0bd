//! A plain linear layer in PyTorch layout (`weight: (out, in)`), so checkpoints and PEFT
//! exports need no transposition.

use burn::module::{Module, Param, ParamId};
use burn::tensor::{DType, Device, Tensor};

use crate::init;

#[derive(Module, Debug)]
pub struct Dense {
    /// `(d_out, d_in)`.
    pub weight: Param<Tensor<2>>,
    /// `(d_out)`.
    pub bias: Option<Param<Tensor<1>>>,
}

impl Dense {
    /// `nn.Linear`'s default initialisation: weight and bias uniform in `±1/√d_in`.
    pub fn new(d_in: usize, d_out: usize, bias: bool, seed: u64, device: &Device) -> Self {
        let bound = init::kaiming_uniform_bound(d_in);
        let weight = init::tensor(init::uniform(d_in * d_out, bound, seed), [d_out, d_in], device);
        let bias = bias.then(|| {
            Param::from_tensor(init::tensor(init::uniform(d_out, bound, seed ^ 0xb1a5), [d_out], device))
        });
        Dense { weight: Param::from_tensor(weight), bias }
    }

    /// Zero weights and bias for layers a checkpoint overwrites, allocated only if read
    /// before then: a 3B model neither draws 3·10⁹ values it then discards nor holds an f32
    /// placeholder beside each tensor it loads.
    pub fn zeros(d_in: usize, d_out: usize, bias: bool, device: &Device) -> Self {
        Dense { weight: lazy_zeros([d_out, d_in], device), bias: bias.then(|| lazy_zeros([d_out], device)) }
    }

    pub fn d_in(&self) -> usize {
        self.weight.lazy_shape()[1]
    }

    pub fn d_out(&self) -> usize {
        self.weight.lazy_shape()[0]
    }

    /// The weight in `dtype`: a base stored narrower than it computes (bf16 checkpoints
    /// kept as read) is widened for each product, never rounded the other way.
    pub fn weight_as(&self, dtype: DType) -> Tensor<2> {
        let weight = self.weight.val();
        if weight.dtype() == dtype {
            weight
        } else {
            weight.cast(dtype)
        }
    }

    /// `x W^T + b` over the last axis of `x`.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let dtype = x.dtype();
        let mut dims = x.dims();
        let d_in = dims[D - 1];
        let rows = x.shape().num_elements() / d_in;
        let y = x.reshape([rows, d_in]).matmul(self.weight_as(dtype).transpose());
        let y = match &self.bias {
            Some(b) => y + b.val().unsqueeze::<2>(),
            None => y,
        };
        dims[D - 1] = self.d_out();
        y.reshape(dims)
    }
}

/// A trainable zero parameter that allocates on first use; loading over it
/// ([`crate::tensor_store::apply`]) never does.
pub fn lazy_zeros<const D: usize>(shape: [usize; D], device: &Device) -> Param<Tensor<D>> {
    Param::uninitialized(
        ParamId::new(),
        move |device, require_grad| Tensor::zeros(shape, device).set_require_grad(require_grad),
        device.clone(),
        true,
        shape.into(),
    )
}
