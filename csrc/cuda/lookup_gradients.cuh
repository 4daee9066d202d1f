// The gradient of stored correlation levels, shared by corr_pyramid_lookup and volume_pyramid_lookup.
#pragma once
#include <ATen/ATen.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>

#include <algorithm>
#include <vector>

#include "../corr_lookup.h"

namespace msdc_ext {

constexpr int kLookupThreads = 256;

template <typename T>
struct LevelPointers {  // passed by value: one launch serves every level
  T* data[kMaxLookupLevels];
  int64_t width[kMaxLookupLevels];
};

// The pointers of levels whose size `size_dim` is the signal's length.
template <typename T>
LevelPointers<T> level_pointers(std::vector<at::Tensor>& levels, int64_t size_dim) {
  LevelPointers<T> pointers{};
  for (size_t l = 0; l < levels.size(); ++l) {
    pointers.data[l] = levels[l].numel() ? static_cast<T*>(levels[l].data_ptr()) : nullptr;
    pointers.width[l] = levels[l].size(size_dim);
  }
  return pointers;
}

// Where a level's samples sit in grad [B, batch_channels, H, W1]: pixel (b, .) of level l reads its 2r + 1 sample
// gradients from channel b * batch_channels + l * level_channels + offset on.
struct SampleChannels {
  int64_t batch_channels, level_channels, offset;
};

// Level l's gradient [B, H, W1, W_l]: one warp per (pixel, level) row, lanes along u, so that each warp's stores
// are one coalesced row. Element u gathers the gradients of the pixel's own samples that read it (each row is
// read by its pixel alone), so no atomics; the window is found once per row, not per element.
template <typename scalar_t>
__global__ void __launch_bounds__(kLookupThreads) corr_level_gradient_kernel(
    LevelPointers<scalar_t> grads, const scalar_t* __restrict__ grad,
    const at::opmath_type<scalar_t>* __restrict__ disparity, int64_t H, int64_t W1, int64_t pixels,
    SampleChannels channels, int radius) {
  using acc_t = at::opmath_type<scalar_t>;
  constexpr int kWarp = 32;
  const int l = blockIdx.y, lane = threadIdx.x % kWarp;
  const int64_t width = grads.width[l], plane = H * W1;
  if (width == 0) return;
  const int samples = 2 * radius + 1;
  const int64_t warps = int64_t(gridDim.x) * (blockDim.x / kWarp);
  for (int64_t pixel = int64_t(blockIdx.x) * (blockDim.x / kWarp) + threadIdx.x / kWarp; pixel < pixels;
       pixel += warps) {
    const int64_t b = pixel / plane, in_plane = pixel - b * plane, x = in_plane % W1;
    const auto w = lookup_window<acc_t>(x, disparity[pixel], l, radius, width);
    const scalar_t* g =
        grad + (b * channels.batch_channels + l * channels.level_channels + channels.offset) * plane + in_plane;
    scalar_t* row = grads.data[l] + pixel * width;
    for (int64_t u = lane; u < width; u += kWarp) {
      const int64_t j = u - w.start;
      acc_t value = 0;
      if (!w.nan && j >= 0 && j <= samples) {
        value = lookup_tap_gradient<acc_t>(j, samples, w.frac, [&](int64_t k) { return acc_t(g[k * plane]); });
      }
      row[u] = static_cast<scalar_t>(value);
    }
  }
}

// Launches corr_level_gradient_kernel over `levels` levels: a few resident blocks per SM, each warp striding over
// many rows (a row is a few stores, too little work to pay for a block of its own).
template <typename scalar_t>
void launch_corr_level_gradients(
    LevelPointers<scalar_t> grads, int64_t levels, const at::Tensor& grad, const at::Tensor& disparity,
    const LookupShape& s, SampleChannels channels, cudaStream_t stream) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t warps_per_block = kLookupThreads / 32, pixels = s.B * s.H * s.W1;
  int sm_count = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&sm_count, cudaDevAttrMultiProcessorCount, grad.get_device()));
  const int64_t blocks = std::min<int64_t>((pixels + warps_per_block - 1) / warps_per_block, int64_t(sm_count) * 8);
  corr_level_gradient_kernel<scalar_t><<<dim3(unsigned(blocks), unsigned(levels)), kLookupThreads, 0, stream>>>(
      grads, grad.const_data_ptr<scalar_t>(), disparity.const_data_ptr<acc_t>(), s.H, s.W1, pixels, channels,
      int(s.radius));
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

}  // namespace msdc_ext
