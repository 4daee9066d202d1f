#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <limits>
#include <optional>
#include <vector>

#include "../volume_lookup.h"
#include "lookup_gradients.cuh"

namespace msdc_ext {
namespace {

constexpr int kThreads = kLookupThreads;

struct Dims {
  int64_t C, H, W, channels, level_channels;
  int levels, radius;
};

Dims device_dims(const VolumeLookupShape& s) {
  return {s.C, s.H, s.W, s.channels(), s.level_channels(), int(s.levels), int(s.radius)};
}

// The 2r + 1 samples of one window: taps are read as the window slides, one kept in a register. Stores (forward) go
// to out[k * plane]; for the disparity gradient, sum_k grad[k * plane] * d sample_k / d center is returned.
template <typename scalar_t, bool kGrad, typename Tap>
__device__ __forceinline__ at::opmath_type<scalar_t> window_samples(
    const LookupWindow<at::opmath_type<scalar_t>>& w, int samples, int64_t plane, Tap tap, scalar_t* out,
    const scalar_t* grad) {
  using acc_t = at::opmath_type<scalar_t>;
  const acc_t nan = std::numeric_limits<acc_t>::quiet_NaN();
  acc_t previous = tap(0), sum = 0;
  for (int k = 0; k < samples; ++k) {
    const acc_t next = tap(k + 1);
    if constexpr (kGrad) {
      sum += acc_t(grad[k * plane]) * (next - previous);
    } else {
      out[k * plane] = static_cast<scalar_t>(w.nan ? nan : (acc_t(1) - w.frac) * previous + w.frac * next);
    }
    previous = next;
  }
  return w.nan ? nan : sum;
}

// The samples of geometry channel c (< C) at d / 2^l + k, or (c == C) of the correlation row at
// (x - d_corr) / 2^l + k, for level l of pixel (b, h, x): both land on channel l * level_channels + c * (2r + 1) + k.
template <typename scalar_t, bool kGrad>
__device__ __forceinline__ at::opmath_type<scalar_t> channel_samples(
    const LevelPointers<const scalar_t>& volume, const LevelPointers<const scalar_t>& corr, const Dims& s, int l,
    int64_t b, int64_t c, int64_t in_plane, int64_t x, at::opmath_type<scalar_t> d, at::opmath_type<scalar_t> d_corr,
    scalar_t* out, const scalar_t* grad) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t plane = s.H * s.W, samples = 2 * s.radius + 1;
  const int64_t at = (b * s.channels + l * s.level_channels + c * samples) * plane + in_plane;
  scalar_t* o = kGrad ? nullptr : out + at;
  const scalar_t* g = kGrad ? grad + at : nullptr;
  if (c < s.C) {
    const int64_t depth = volume.width[l];
    const auto w = window_at<acc_t>(d / acc_t(1 << l), s.radius, depth);
    const scalar_t* signal = volume.data[l] + (b * s.C + c) * depth * plane + in_plane;
    const auto tap = [&](int j) -> acc_t {
      const int64_t t = w.start + j;
      return t >= 0 && t < depth ? acc_t(signal[t * plane]) : acc_t(0);
    };
    return window_samples<scalar_t, kGrad>(w, int(samples), plane, tap, o, g);
  }
  const int64_t width = corr.width[l];
  const auto w = lookup_window<acc_t>(x, d_corr, l, s.radius, width);
  const scalar_t* row = corr.data[l] + (b * plane + in_plane) * width;
  const auto tap = [&](int j) -> acc_t {
    const int64_t u = w.start + j;
    return u >= 0 && u < width ? acc_t(row[u]) : acc_t(0);
  };
  return window_samples<scalar_t, kGrad>(w, int(samples), plane, tap, o, g);
}

// Forward: one thread per (b, channel c of C geometry channels + the correlation, h, x), x fastest, so that the
// reads of each geometry tap and the stores of each output channel coalesce across the warp.
template <typename scalar_t>
__global__ void __launch_bounds__(kThreads) lookup_kernel(
    LevelPointers<const scalar_t> volume, LevelPointers<const scalar_t> corr,
    const at::opmath_type<scalar_t>* __restrict__ disparity,
    const at::opmath_type<scalar_t>* __restrict__ corr_disparity, scalar_t* __restrict__ out, Dims s, int64_t threads) {
  const int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (index >= threads) return;
  const int64_t plane = s.H * s.W, per_batch = (s.C + (corr_disparity != nullptr)) * plane;
  const int64_t b = index / per_batch, c = (index - b * per_batch) / plane, in_plane = index % plane;
  const int64_t pixel = b * plane + in_plane;
  const auto d = disparity[pixel];
  const auto d_corr = corr_disparity != nullptr ? corr_disparity[pixel] : d;
  for (int l = 0; l < s.levels; ++l) {
    channel_samples<scalar_t, false>(volume, corr, s, l, b, c, in_plane, in_plane % s.W, d, d_corr, out, nullptr);
  }
}

// The disparities' gradients: one thread per pixel, summing over every channel and level.
template <typename scalar_t>
__global__ void __launch_bounds__(kThreads) disparity_gradient_kernel(
    LevelPointers<const scalar_t> volume, LevelPointers<const scalar_t> corr,
    const at::opmath_type<scalar_t>* __restrict__ disparity,
    const at::opmath_type<scalar_t>* __restrict__ corr_disparity, const scalar_t* __restrict__ grad,
    at::opmath_type<scalar_t>* __restrict__ grad_disparity, at::opmath_type<scalar_t>* __restrict__ grad_corr_disparity,
    Dims s, int64_t pixels) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t pixel = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (pixel >= pixels) return;
  const int64_t plane = s.H * s.W, b = pixel / plane, in_plane = pixel - b * plane;
  const acc_t d = disparity[pixel], d_corr = corr_disparity != nullptr ? corr_disparity[pixel] : d;
  acc_t slope = 0, corr_slope = 0;
  for (int l = 0; l < s.levels; ++l) {
    const acc_t scale = acc_t(1 << l);
    for (int64_t c = 0; c < s.C; ++c) {
      slope += channel_samples<scalar_t, true>(
                   volume, corr, s, l, b, c, in_plane, in_plane % s.W, d, d_corr, nullptr,
                   grad) /
               scale;  // d center / d disparity = 1 / 2^l
    }
    if (corr_disparity != nullptr) {
      corr_slope -= channel_samples<scalar_t, true>(
                        volume, corr, s, l, b, s.C, in_plane, in_plane % s.W, d, d_corr, nullptr, grad) /
                    scale;  // d center / d corr_disparity = -1 / 2^l
    }
  }
  grad_disparity[pixel] = slope;
  if (grad_corr_disparity != nullptr) grad_corr_disparity[pixel] = corr_slope;
}

std::vector<at::Tensor> run_lookup(
    const VolumeLookupShape& s, const at::TensorList pyramid_in, const at::TensorList corr_in,
    const at::Tensor& disparity_in, const at::Tensor& corr_disparity_in, const at::Tensor& grad_in) {
  TORCH_CHECK(pyramid_in[0].is_cuda(), "pyramid must be CUDA tensors for the CUDA kernel");
  const c10::cuda::CUDAGuard device_guard(pyramid_in[0].device());
  auto pyramid = contiguous_levels(pyramid_in), corr = contiguous_levels(corr_in);
  const at::Tensor disparity = disparity_in.contiguous();
  const at::Tensor corr_disparity = s.corr ? corr_disparity_in.contiguous() : corr_disparity_in;
  const bool forward = !grad_in.defined();
  const at::Tensor grad = forward ? grad_in : grad_in.contiguous();
  std::vector<at::Tensor> results;
  if (forward) {
    results.push_back(at::empty({s.B, s.channels(), s.H, s.W}, pyramid[0].options()));
  } else {
    results.push_back(at::empty_like(disparity));
    if (s.corr) results.push_back(at::empty_like(corr_disparity));
  }
  if (results[0].numel() == 0) return results;
  const int64_t pixels = s.B * s.H * s.W;
  const int64_t threads = forward ? pixels * (s.C + s.corr) : pixels;
  const int64_t blocks = (threads + kThreads - 1) / kThreads;
  TORCH_CHECK(blocks <= std::numeric_limits<int>::max(), "volume_pyramid_lookup supports up to 2^31 - 1 blocks");
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, pyramid[0].scalar_type(), "volume_lookup_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const auto volume_pointers = level_pointers<const scalar_t>(pyramid, 2);
    const auto corr_pointers = level_pointers<const scalar_t>(corr, 3);
    const acc_t* d_corr = s.corr ? corr_disparity.const_data_ptr<acc_t>() : nullptr;
    if (forward) {
      lookup_kernel<scalar_t><<<int(blocks), kThreads, 0, stream>>>(
          volume_pointers, corr_pointers, disparity.const_data_ptr<acc_t>(), d_corr, results[0].data_ptr<scalar_t>(),
          device_dims(s), threads);
    } else {
      disparity_gradient_kernel<scalar_t><<<int(blocks), kThreads, 0, stream>>>(
          volume_pointers, corr_pointers, disparity.const_data_ptr<acc_t>(), d_corr, grad.const_data_ptr<scalar_t>(),
          results[0].data_ptr<acc_t>(), s.corr ? results[1].data_ptr<acc_t>() : nullptr, device_dims(s), pixels);
    }
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return results;
}

// The geometry levels' gradients [B, C, D_l, H, W]: one thread per (b, c, h, x), x fastest, every level in turn.
// Tap t gathers the gradients of the pixel's own samples that read it (each signal is read by its pixel alone), so
// no atomics, and each tap's store coalesces across the warp.
template <typename scalar_t>
__global__ void __launch_bounds__(kThreads) volume_level_gradient_kernel(
    LevelPointers<scalar_t> grads, const scalar_t* __restrict__ grad,
    const at::opmath_type<scalar_t>* __restrict__ disparity, Dims s, int64_t threads) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (index >= threads) return;
  const int64_t plane = s.H * s.W, b = index / (s.C * plane), c = (index / plane) % s.C, in_plane = index % plane;
  const int samples = 2 * s.radius + 1;
  const acc_t d = disparity[b * plane + in_plane];
  for (int l = 0; l < s.levels; ++l) {
    const int64_t depth = grads.width[l];
    if (depth == 0) continue;
    const auto w = window_at<acc_t>(d / acc_t(1 << l), s.radius, depth);
    const scalar_t* g = grad + (b * s.channels + l * s.level_channels + c * samples) * plane + in_plane;
    scalar_t* out = grads.data[l] + (b * s.C + c) * depth * plane + in_plane;
    for (int64_t t = 0; t < depth; ++t) {
      const int64_t j = t - w.start;
      acc_t value = 0;
      if (!w.nan && j >= 0 && j <= samples) {
        value = lookup_tap_gradient<acc_t>(j, samples, w.frac, [&](int64_t k) { return acc_t(g[k * plane]); });
      }
      out[t * plane] = static_cast<scalar_t>(value);
    }
  }
}

std::vector<at::Tensor> volume_pyramid_lookup_backward_kernel(
    const at::Tensor& grad_in, const at::Tensor& disparity_in, const std::optional<at::Tensor>& corr_disparity_in,
    at::IntArrayRef depths, at::IntArrayRef corr_widths, int64_t radius) {
  const auto s =
      check_volume_lookup_levels_backward(grad_in, disparity_in, corr_disparity_in, depths, corr_widths, radius);
  TORCH_CHECK(grad_in.is_cuda(), "grad must be a CUDA tensor for the CUDA kernel");
  const c10::cuda::CUDAGuard device_guard(grad_in.device());
  auto grads = volume_lookup_level_gradients(grad_in, s, depths, corr_widths);
  const int64_t pixels = s.B * s.H * s.W;
  if (pixels == 0) return grads;
  const at::Tensor grad = grad_in.contiguous(), disparity = disparity_in.contiguous();
  const auto stream = c10::cuda::getCurrentCUDAStream();
  std::vector<at::Tensor> volume_grads(grads.begin(), grads.begin() + s.levels);
  std::vector<at::Tensor> corr_grads(grads.begin() + s.levels, grads.end());
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, grad.scalar_type(), "volume_lookup_backward_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const int64_t threads = pixels * s.C, blocks = (threads + kThreads - 1) / kThreads;
    TORCH_CHECK(blocks <= std::numeric_limits<int>::max(), "volume_pyramid_lookup supports up to 2^31 - 1 blocks");
    if (threads > 0) {
      volume_level_gradient_kernel<scalar_t><<<int(blocks), kThreads, 0, stream>>>(
          level_pointers<scalar_t>(volume_grads, 2), grad.const_data_ptr<scalar_t>(), disparity.const_data_ptr<acc_t>(),
          device_dims(s), threads);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
    if (s.corr) {
      launch_corr_level_gradients<scalar_t>(
          level_pointers<scalar_t>(corr_grads, 3), s.levels, grad, corr_disparity_in->contiguous(), s.pixels(),
          {s.channels(), s.level_channels(), s.C * s.samples()}, stream);
    }
  });
  return grads;
}

}  // namespace

TORCH_LIBRARY_IMPL(msdc_ext, CUDA, m) {
  using Kernels = VolumeLookupKernels<run_lookup>;
  m.impl("volume_pyramid_lookup", &Kernels::forward);
  m.impl("_volume_pyramid_lookup_backward", &volume_pyramid_lookup_backward_kernel);
  m.impl("_volume_pyramid_lookup_disparity_backward", &Kernels::disparity_grad);
}

}  // namespace msdc_ext
