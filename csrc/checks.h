// Argument checks shared by the CPU and CUDA kernels, so both backends reject bad input
// with the same message.
#pragma once
#include <ATen/ATen.h>
#include <ATen/OpMathType.h>

#include <vector>

namespace msdc_ext {

inline void check_floating(const at::Tensor& t, const char* name) {
  TORCH_CHECK(
      at::isFloatingType(t.scalar_type()), name,
      " must be a floating-point tensor (float32, float64, float16 or bfloat16), got ", t.scalar_type());
}

inline void check_cost_volume_inputs(const at::Tensor& left, const at::Tensor& right, int64_t max_disp) {
  TORCH_CHECK(left.dim() == 4, "left must be a 4-D tensor [B, C, H, W], got ", left.dim(), "-D");
  TORCH_CHECK(right.dim() == 4, "right must be a 4-D tensor [B, C, H, W], got ", right.dim(), "-D");
  TORCH_CHECK(
      left.sizes() == right.sizes(), "left and right must have the same shape, got ", left.sizes(), " and ",
      right.sizes());
  TORCH_CHECK(
      left.device() == right.device(), "left and right must be on the same device, got ", left.device(), " and ",
      right.device());
  TORCH_CHECK(
      left.scalar_type() == right.scalar_type(), "left and right must have the same dtype, got ", left.scalar_type(),
      " and ", right.scalar_type());
  check_floating(left, "left");
  TORCH_CHECK(max_disp > 0, "max_disp must be a positive integer, got ", max_disp);
}

inline void check_gwc_volume_inputs(const at::Tensor& left, const at::Tensor& right, int64_t max_disp, int64_t groups) {
  check_cost_volume_inputs(left, right, max_disp);
  TORCH_CHECK(groups > 0, "groups must be a positive integer, got ", groups);
  TORCH_CHECK(
      left.size(1) % groups == 0, "groups must divide the channels: ", left.size(1), " channels, ", groups, " groups");
}

inline void check_gwc_volume_grad(const at::Tensor& grad, const at::Tensor& left, const at::Tensor& right) {
  check_cost_volume_inputs(left, right, 1);
  TORCH_CHECK(
      grad.dim() == 5 && grad.size(0) == left.size(0) && grad.size(3) == left.size(2) && grad.size(4) == left.size(3) &&
          grad.size(1) > 0 && left.size(1) % grad.size(1) == 0,
      "grad_volume must be [B, G, D, H, W] with G dividing C for features ", left.sizes(), ", got ", grad.sizes());
  TORCH_CHECK(
      grad.scalar_type() == left.scalar_type() && grad.device() == left.device(),
      "grad_volume must match the features' dtype and device");
}

inline void check_cost_volume_grad(const at::Tensor& grad) {
  TORCH_CHECK(
      grad.dim() == 5 && grad.size(1) % 2 == 0, "grad_volume must be a 5-D tensor [B, 2C, D, H, W], got ",
      grad.sizes());
  check_floating(grad, "grad_volume");
}

// fp16 cannot hold 130.3 px to 0.1 px, so reduced-precision costs give a float32 disparity.
inline at::ScalarType soft_argmin_output_type(at::ScalarType cost_type) {
  return at::toOpMathType(cost_type);
}

inline void check_soft_argmin_input(const at::Tensor& cost) {
  TORCH_CHECK(cost.dim() == 4, "cost must be a 4-D tensor [B, D, H, W], got ", cost.dim(), "-D");
  TORCH_CHECK(cost.size(1) > 0, "cost must have at least one disparity (dim 1), got shape ", cost.sizes());
  check_floating(cost, "cost");
}

inline void check_soft_argmin_backward_inputs(
    const at::Tensor& grad, const at::Tensor& cost, const at::Tensor& disparity, const at::Tensor& logsumexp) {
  check_soft_argmin_input(cost);
  const std::vector<int64_t> pixel_sizes{cost.size(0), cost.size(2), cost.size(3)};
  const at::IntArrayRef pixels(pixel_sizes);  // printed as [B, H, W]
  TORCH_CHECK(grad.sizes() == pixels, "grad_disparity must have shape ", pixels, ", got ", grad.sizes());
  TORCH_CHECK(disparity.sizes() == pixels, "disparity must have shape ", pixels, ", got ", disparity.sizes());
  TORCH_CHECK(logsumexp.sizes() == pixels, "logsumexp must have shape ", pixels, ", got ", logsumexp.sizes());
  const auto stat_type = soft_argmin_output_type(cost.scalar_type());
  for (const at::Tensor* t : {&grad, &disparity, &logsumexp}) {
    TORCH_CHECK(t->device() == cost.device(), "soft_argmin backward tensors must be on ", cost.device());
    TORCH_CHECK(
        t->scalar_type() == stat_type, "grad_disparity, disparity and logsumexp must be ", stat_type, " for a ",
        cost.scalar_type(), " cost, got ", t->scalar_type());
  }
}

inline void check_upsample_soft_argmin_inputs(const at::Tensor& cost, int64_t scale) {
  check_soft_argmin_input(cost);
  TORCH_CHECK(scale >= 1, "scale must be a positive integer, got ", scale);
}

inline void check_upsample_soft_argmin_backward_inputs(
    const at::Tensor& grad, const at::Tensor& cost, const at::Tensor& disparity, const at::Tensor& logsumexp,
    int64_t scale) {
  check_upsample_soft_argmin_inputs(cost, scale);
  const std::vector<int64_t> pixel_sizes{cost.size(0), scale * cost.size(2), scale * cost.size(3)};
  const at::IntArrayRef pixels(pixel_sizes);
  const auto stat_type = soft_argmin_output_type(cost.scalar_type());
  for (const at::Tensor* t : {&grad, &disparity, &logsumexp}) {
    TORCH_CHECK(
        t->sizes() == pixels, "grad_disparity, disparity and logsumexp must have shape ", pixels, ", got ", t->sizes());
    TORCH_CHECK(t->device() == cost.device(), "upsample_soft_argmin backward tensors must be on ", cost.device());
    TORCH_CHECK(
        t->scalar_type() == stat_type, "grad_disparity, disparity and logsumexp must be ", stat_type, " for a ",
        cost.scalar_type(), " cost, got ", t->scalar_type());
  }
}

}  // namespace msdc_ext
