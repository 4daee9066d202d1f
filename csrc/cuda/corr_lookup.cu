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

namespace msdc_ext {
namespace {

constexpr int kThreads = 256;
constexpr int kTile = 32;  // pixels of one image row per block

template <typename T>
struct LevelPointers {  // passed by value: one launch serves every level
  T* data[kMaxLookupLevels];
  int64_t width[kMaxLookupLevels];
};

// One block per tile of kTile pixels of one row (b, h), every level in turn:
//   1. the window taps of each (pixel, level), tap fastest, so that neighbouring threads read neighbouring
//      elements of a correlation row (or of a right-feature row, on the fly) into shared memory;
//   2. the samples, pixel fastest, so that the stores of each output channel coalesce; or, for the disparity
//      gradient, each pixel's sum of grad * d sample / d disparity over its samples.
template <typename scalar_t, bool kOnTheFly, bool kDisparityGrad>
__global__ void __launch_bounds__(kThreads) lookup_kernel(
    LevelPointers<const scalar_t> levels, const scalar_t* __restrict__ left,
    const at::opmath_type<scalar_t>* __restrict__ disparity, const scalar_t* __restrict__ grad,
    scalar_t* __restrict__ out, at::opmath_type<scalar_t>* __restrict__ grad_disparity, int64_t C, int64_t H,
    int64_t W1, int level_count, int radius, at::opmath_type<scalar_t> scale, int64_t tiles_per_row) {
  using acc_t = at::opmath_type<scalar_t>;
  extern __shared__ __align__(sizeof(double)) unsigned char shared_bytes[];
  acc_t* taps = reinterpret_cast<acc_t*>(shared_bytes);  // [kTile][stride], the first 2r + 2 of each row used
  __shared__ int64_t window_start[kTile];
  __shared__ acc_t window_frac[kTile];
  __shared__ bool window_nan[kTile];
  const int64_t row = blockIdx.x / tiles_per_row;  // b * H + h
  const int64_t x0 = (blockIdx.x % tiles_per_row) * kTile;
  const int64_t b = row / H, h = row % H, plane = H * W1;
  const int pixels = int(min(int64_t(kTile), W1 - x0));
  const int window = 2 * radius + 2, samples = 2 * radius + 1;
  const int stride = window | 1;  // an odd row stride: the pixels of a warp read taps in different banks
  const acc_t nan = std::numeric_limits<acc_t>::quiet_NaN();
  acc_t slope = 0;  // thread p < pixels: the disparity gradient of pixel x0 + p
  for (int l = 0; l < level_count; ++l) {
    const int64_t width = levels.width[l];
    if (threadIdx.x < pixels) {
      const int64_t x = x0 + threadIdx.x;
      const auto w = lookup_window<acc_t>(x, disparity[row * W1 + x], l, radius, width);
      window_start[threadIdx.x] = w.start;
      window_frac[threadIdx.x] = w.frac;
      window_nan[threadIdx.x] = w.nan;
    }
    __syncthreads();
    for (int item = threadIdx.x; item < pixels * window; item += blockDim.x) {
      const int p = item / window, j = item % window;
      const int64_t tap = window_start[p] + j;
      acc_t value = 0;
      if (tap >= 0 && tap < width) {
        if constexpr (kOnTheFly) {
          const scalar_t* left_column = left + b * C * plane + h * W1 + x0 + p;
          const scalar_t* right_column = levels.data[l] + (b * C * H + h) * width + tap;
          acc_t dot = 0;
          for (int64_t c = 0; c < C; ++c) dot += acc_t(left_column[c * plane]) * acc_t(right_column[c * H * width]);
          value = scale * dot;
        } else {
          value = acc_t(levels.data[l][(row * W1 + x0 + p) * width + tap]);
        }
      }
      taps[p * stride + j] = value;
    }
    __syncthreads();
    const int64_t channel = (b * level_count + l) * samples;
    if constexpr (kDisparityGrad) {
      if (threadIdx.x < pixels) {
        const int p = threadIdx.x;
        const acc_t* t = taps + p * stride;
        const scalar_t* g = grad + channel * plane + h * W1 + x0 + p;
        acc_t sum = 0;
        for (int k = 0; k < samples; ++k) sum += acc_t(g[k * plane]) * (t[k + 1] - t[k]);
        slope = window_nan[p] ? nan : slope - sum / acc_t(int64_t(1) << l);  // d center / d disparity = -1 / 2^l
      }
    } else {
      for (int item = threadIdx.x; item < pixels * samples; item += blockDim.x) {
        const int p = item % pixels, k = item / pixels;
        const acc_t* t = taps + p * stride;
        const acc_t f = window_frac[p];
        const acc_t value = window_nan[p] ? nan : (acc_t(1) - f) * t[k] + f * t[k + 1];
        out[(channel + k) * plane + h * W1 + x0 + p] = static_cast<scalar_t>(value);
      }
    }
    __syncthreads();
  }
  if constexpr (kDisparityGrad) {
    if (threadIdx.x < pixels) grad_disparity[row * W1 + x0 + threadIdx.x] = slope;
  }
}

// Level l's gradient [B, H, W1, W_l], one thread per element, u fastest: element u of a pixel's row gathers the
// gradients of the pixel's own samples that read it (each row is read by its pixel alone), so no atomics; the
// threads of a row read the same few gradients.
template <typename scalar_t>
__global__ void __launch_bounds__(kThreads) level_gradient_kernel(
    LevelPointers<scalar_t> grads, const scalar_t* __restrict__ grad,
    const at::opmath_type<scalar_t>* __restrict__ disparity, int64_t H, int64_t W1, int64_t pixels, int level_count,
    int radius) {
  using acc_t = at::opmath_type<scalar_t>;
  const int l = blockIdx.y;
  const int64_t width = grads.width[l], total = pixels * width, plane = H * W1;
  const int samples = 2 * radius + 1;
  for (int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; index < total;
       index += int64_t(gridDim.x) * blockDim.x) {
    const int64_t pixel = index / width, u = index % width;
    const int64_t x = pixel % W1, b = pixel / plane, in_plane = pixel % plane;
    const auto w = lookup_window<acc_t>(x, disparity[pixel], l, radius, width);
    const int64_t j = u - w.start;
    acc_t value = 0;
    if (!w.nan && j >= 0 && j <= samples) {
      const scalar_t* g = grad + (b * level_count + l) * samples * plane + in_plane;
      value = lookup_tap_gradient<acc_t>(j, samples, w.frac, [&](int64_t k) { return acc_t(g[k * plane]); });
    }
    grads.data[l][index] = static_cast<scalar_t>(value);
  }
}

template <typename T>
LevelPointers<T> level_pointers(std::vector<at::Tensor>& levels) {
  LevelPointers<T> pointers{};
  for (size_t l = 0; l < levels.size(); ++l) {
    pointers.data[l] = levels[l].numel() ? static_cast<T*>(levels[l].data_ptr()) : nullptr;
    pointers.width[l] = levels[l].size(3);
  }
  return pointers;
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
  const int64_t tiles_per_row = (s.W1 + kTile - 1) / kTile, blocks = s.B * s.H * tiles_per_row;
  TORCH_CHECK(blocks <= std::numeric_limits<int>::max(), "the lookup supports up to 2^31 - 1 tiles of 32 pixels");
  const int64_t C = left.defined() ? left.size(1) : 1;
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, levels[0].scalar_type(), "corr_lookup_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const auto pointers = level_pointers<const scalar_t>(levels);
    const size_t shared = size_t(kTile) * ((2 * s.radius + 2) | 1) * sizeof(acc_t);
    const acc_t scale = acc_t(1) / std::sqrt(acc_t(C));
    const scalar_t* left_data = left.defined() ? left.const_data_ptr<scalar_t>() : nullptr;
    const acc_t* d = disparity.const_data_ptr<acc_t>();
    const auto launch = [&](auto kernel) {
      kernel<<<int(blocks), kThreads, shared, stream>>>(
          pointers, left_data, d, forward ? nullptr : grad.const_data_ptr<scalar_t>(),
          forward ? result.data_ptr<scalar_t>() : nullptr, forward ? nullptr : result.data_ptr<acc_t>(), C, s.H, s.W1,
          int(s.levels), int(s.radius), scale, tiles_per_row);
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
  const int64_t widest = *std::max_element(widths.begin(), widths.end()), pixels = s.B * s.H * s.W1;
  if (widest == 0 || pixels == 0) return grads;
  const at::Tensor grad = grad_in.contiguous(), disparity = disparity_in.contiguous();
  const int64_t blocks = std::min<int64_t>((pixels * widest + kThreads - 1) / kThreads, int64_t(1) << 20);
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, grad.scalar_type(), "corr_lookup_backward_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    level_gradient_kernel<scalar_t><<<dim3(unsigned(blocks), unsigned(s.levels)), kThreads, 0, stream>>>(
        level_pointers<scalar_t>(grads), grad.const_data_ptr<scalar_t>(), disparity.const_data_ptr<acc_t>(), s.H, s.W1,
        pixels, int(s.levels), int(s.radius));
    C10_CUDA_KERNEL_LAUNCH_CHECK();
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
