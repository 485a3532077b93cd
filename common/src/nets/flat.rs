//! Flat `f32` rows, as buffers and chunks hold them, to tensors and back.

use tch::{Device, Tensor};

/// `v` as a `[rows, v.len() / rows]` tensor on `device`.
pub fn rows(v: &[f32], rows: usize, device: Device) -> Tensor {
    Tensor::from_slice(v).view([rows as i64, -1]).to_device(device)
}

/// A float tensor's values, flattened, on the CPU.
pub fn to_vec(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.to_device(Device::Cpu).flatten(0, -1)).expect("f32 tensor")
}
