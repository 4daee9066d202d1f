#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <algorithm>
#include <limits>
#include <vector>

#include "../corr_lookup.h"
#include "lookup_gradients.cuh"

namespace msdc_ext {
namespace {

constexpr int kThreads = kLookupThreads;

// One thread per pixel, x fastest, every level in turn. A pixel's window of 2r + 2 taps is a short run of its own
// correlation row (or, on the fly, of the right features' rows), which the thread reads as it slides along it,
// keeping one tap in a register; the reads of the disparity, of the output gradient and of the left features and
// the stores of each output channel coalesce across the warp.
template <typename scalar_t, bool kOnTheFly, bool kDisparityGrad>
__global__ void __launch_bounds__(kThreads) lookup_kernel(
    LevelPointers<const scalar_t> levels, const scalar_t* __restrict__ left,
    const at::opmath_type<scalar_t>* __restrict__ disparity, const scalar_t* __restrict__ grad,
    scalar_t* __restrict__ out, at::opmath_type<scalar_t>* __restrict__ grad_disparity, int64_t C, int64_t H,
    int64_t W1, int level_count, int radius, at::opmath_type<scalar_t> scale, int64_t pixels) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t pixel = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (pixel >= pixels) return;
  const int64_t plane = H * W1, b = pixel / plane, in_plane = pixel - b * plane, h = in_plane / W1;
  const int64_t x = in_plane - h * W1;
  const int samples = 2 * radius + 1;
  const acc_t d = disparity[pixel];
  const acc_t nan = std::numeric_limits<acc_t>::quiet_NaN();
  acc_t slope = 0;
  bool any_nan = false;
  for (int l = 0; l < level_count; ++l) {
    const int64_t width = levels.width[l];
    const auto w = lookup_window<acc_t>(x, d, l, radius, width);
    if constexpr (kDisparityGrad) any_nan |= w.nan;
    const auto tap = [&](int64_t j) -> acc_t {
      const int64_t u = w.start + j;
      if (u < 0 || u >= width) return acc_t(0);
      if constexpr (kOnTheFly) {
        const scalar_t* left_column = left + b * C * plane + in_plane;
        const scalar_t* right_column = levels.data[l] + (b * C * H + h) * width + u;
        acc_t dot = 0;
        for (int64_t c = 0; c < C; ++c) dot += acc_t(left_column[c * plane]) * acc_t(right_column[c * H * width]);
        return scale * dot;
      } else {
        return acc_t(levels.data[l][pixel * width + u]);
      }
    };
    const int64_t channel = (b * level_count + l) * samples;
    acc_t previous = tap(0);
    if constexpr (kDisparityGrad) {
      const scalar_t* g = grad + channel * plane + in_plane;
      acc_t sum = 0;
      for (int k = 0; k < samples; ++k) {
        const acc_t next = tap(k + 1);
        sum += acc_t(g[k * plane]) * (next - previous);
        previous = next;
      }
      slope -= sum / acc_t(int64_t(1) << l);  // d center / d disparity = -1 / 2^l
    } else {
      scalar_t* o = out + channel * plane + in_plane;
      for (int k = 0; k < samples; ++k) {
        const acc_t next = tap(k + 1);
        o[k * plane] = static_cast<scalar_t>(w.nan ? nan : (acc_t(1) - w.frac) * previous + w.frac * next);
        previous = next;
      }
    }
  }
  if constexpr (kDisparityGrad) grad_disparity[pixel] = any_nan ? nan : slope;
}

// The stored (left undefined) or on-the-fly lookup: the samples (grad undefined) or the disparity gradient.
at::Tensor run_lookup(
    const LookupShape& s, const at::Tensor& left_in, const at::TensorList levels_in, const at::Tensor& disparity_in,
    const at::Tensor& grad_in) {
  TORCH_CHECK(levels_in[0].is_cuda(), "the correlations or features must be CUDA tensors for the CUDA kernel");
  const c10::cuda::CUDAGuard device_guard(levels_in[0].device());
  auto levels = contiguous_levels(levels_in);
  const at::Tensor disparity = disparity_in.contiguous();
  const bool forward = !grad_in.defined();
  const at::Tensor grad = forward ? grad_in : grad_in.contiguous();
  const at::Tensor left = left_in.defined() ? left_in.contiguous() : left_in;
  at::Tensor result =
      forward ? at::empty({s.B, s.levels * s.samples(), s.H, s.W1}, levels[0].options()) : at::empty_like(disparity);
  if (result.numel() == 0) return result;
  const int64_t pixels = s.B * s.H * s.W1, blocks = (pixels + kThreads - 1) / kThreads;
  TORCH_CHECK(blocks <= std::numeric_limits<int>::max(), "the lookup supports up to 2^31 - 1 blocks of pixels");
  const int64_t C = left.defined() ? left.size(1) : 1;
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, levels[0].scalar_type(), "corr_lookup_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const auto pointers = level_pointers<const scalar_t>(levels, 3);
    const acc_t scale = acc_t(1) / std::sqrt(acc_t(C));
    const scalar_t* left_data = left.defined() ? left.const_data_ptr<scalar_t>() : nullptr;
    const acc_t* d = disparity.const_data_ptr<acc_t>();
    const auto launch = [&](auto kernel) {
      kernel<<<int(blocks), kThreads, 0, stream>>>(
          pointers, left_data, d, forward ? nullptr : grad.const_data_ptr<scalar_t>(),
          forward ? result.data_ptr<scalar_t>() : nullptr, forward ? nullptr : result.data_ptr<acc_t>(), C, s.H, s.W1,
          int(s.levels), int(s.radius), scale, pixels);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    };
    if (left.defined() && forward) {
      launch(lookup_kernel<scalar_t, true, false>);
    } else if (left.defined()) {
      launch(lookup_kernel<scalar_t, true, true>);
    } else if (forward) {
      launch(lookup_kernel<scalar_t, false, false>);
    } else {
      launch(lookup_kernel<scalar_t, false, true>);
    }
  });
  return result;
}

std::vector<at::Tensor> corr_pyramid_lookup_backward_kernel(
    const at::Tensor& grad_in, const at::Tensor& disparity_in, at::IntArrayRef widths, int64_t radius) {
  const auto s = check_lookup_levels_backward(grad_in, disparity_in, widths, radius);
  TORCH_CHECK(grad_in.is_cuda(), "grad must be a CUDA tensor for the CUDA kernel");
  const c10::cuda::CUDAGuard device_guard(grad_in.device());
  auto grads = lookup_level_gradients(grad_in, s, widths);
  const int64_t widest = *std::max_element(widths.begin(), widths.end());
  if (widest == 0 || s.B * s.H * s.W1 == 0) return grads;
  const at::Tensor grad = grad_in.contiguous(), disparity = disparity_in.contiguous();
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, grad.scalar_type(), "corr_lookup_backward_cuda", [&] {
    launch_corr_level_gradients<scalar_t>(
        level_pointers<scalar_t>(grads, 3), s.levels, grad, disparity, s, {s.levels * s.samples(), s.samples(), 0},
        stream);
  });
  return grads;
}

}  // namespace

TORCH_LIBRARY_IMPL(msdc_ext, CUDA, m) {
  using Kernels = LookupKernels<run_lookup>;
  m.impl("corr_pyramid_lookup", &Kernels::stored);
  m.impl("_corr_pyramid_lookup_backward", &corr_pyramid_lookup_backward_kernel);
  m.impl("_corr_pyramid_lookup_disparity_backward", &Kernels::stored_disparity_grad);
  m.impl("corr_lookup_on_the_fly", &Kernels::on_the_fly);
  m.impl("_corr_lookup_on_the_fly_disparity_backward", &Kernels::on_the_fly_disparity_grad);
}

}  // namespace msdc_ext
