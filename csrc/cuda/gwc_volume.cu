#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <limits>

#include "../checks.h"
#include "pack.cuh"

namespace msdc_ext {
namespace {

// Disparities per register tile: the forward keeps kDisparityTile x N accumulators.
constexpr int kDisparityTile = 8;
// Channels per thread in the backward: 2 x kChannelTile<N> x N accumulators and as many windows,
// kept near 64 registers of them so the kernel still runs 2 blocks per SM.
template <int N>
constexpr int kChannelTile = N >= 8 ? 2 : 4;

// One thread per pack of N pixels of an output row (b, g, h). For a tile of disparities it
// walks the group's channels with a register window right[w0 - d .. w0 - d + N): moving to
// d + 1 shifts it by one column and costs one load, so the output (the dominant traffic) is
// written once in 16-byte packs and the features are re-read only once per tile, from cache.
template <typename scalar_t, int N>
__global__ void gwc_volume_forward_cuda_kernel(
    const scalar_t* __restrict__ left, const scalar_t* __restrict__ right, scalar_t* __restrict__ out,
    int C, int G, int D, int H, int W, int64_t packs) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (index >= packs) return;
  const auto at = row_position<N>(index, G, H, W);  // (b * G + g) * H + h
  const int w0 = at.w0, h = at.h, g = at.channel;
  const int64_t bg = at.plane, b = at.batch;
  const int group_channels = C / G;
  const acc_t inv = acc_t(1) / acc_t(group_channels);
  const int64_t plane_size = int64_t(H) * W;
  const int64_t feature_row = ((b * C + int64_t(g) * group_channels) * H + h) * W;
  scalar_t* dst = out + bg * D * plane_size + int64_t(h) * W + w0;
  for (int d0 = 0; d0 < D; d0 += kDisparityTile) {
    acc_t acc[kDisparityTile][N];
#pragma unroll
    for (int t = 0; t < kDisparityTile; ++t)
#pragma unroll
      for (int i = 0; i < N; ++i) acc[t][i] = acc_t(0);
    for (int c = 0; c < group_channels; ++c) {
      const scalar_t* l = left + feature_row + c * plane_size;
      const scalar_t* r = right + feature_row + c * plane_size;
      const auto left_pack = load_pack<scalar_t, N>(l + w0);
      acc_t window[N];  // window[i] = right[w0 + i - d], 0 left of the image
#pragma unroll
      for (int i = 0; i < N; ++i) window[i] = w0 + i - d0 >= 0 ? acc_t(r[w0 + i - d0]) : acc_t(0);
#pragma unroll
      for (int t = 0; t < kDisparityTile; ++t) {
#pragma unroll
        for (int i = 0; i < N; ++i) acc[t][i] += acc_t(left_pack.v[i]) * window[i];
#pragma unroll
        for (int i = N - 1; i > 0; --i) window[i] = window[i - 1];
        const int x = w0 - d0 - t - 1;
        window[0] = x >= 0 ? acc_t(r[x]) : acc_t(0);
      }
    }
#pragma unroll
    for (int t = 0; t < kDisparityTile; ++t) {
      const int d = d0 + t;
      if (d >= D) break;
      Pack<scalar_t, N> pack;
      // w < d is 0 by definition, also where left is inf or NaN.
#pragma unroll
      for (int i = 0; i < N; ++i) pack.v[i] = w0 + i >= d ? scalar_t(acc[t][i] * inv) : scalar_t(0);
      store_pack<scalar_t, N>(dst + d * plane_size, pack);
    }
  }
}

// Gather form of the adjoint, one thread per pack of N pixels and kChannelTile<N> channels of a
// group; every sum over d runs in order: deterministic, no atomics.
//   grad_left[c, h, w]  = sum_d grad[g, d, h, w]     * right[c, h, w - d] / (C / G)
//   grad_right[c, h, x] = sum_d grad[g, d, h, x + d] * left[c, h, x + d]  / (C / G)
// right[w - d] slides left and left[x + d] slides right as d grows: one load per channel per d.
template <typename scalar_t, int N>
__global__ void gwc_volume_backward_cuda_kernel(
    const scalar_t* __restrict__ grad, const scalar_t* __restrict__ left, const scalar_t* __restrict__ right,
    scalar_t* __restrict__ grad_left, scalar_t* __restrict__ grad_right, int C, int G, int D, int H, int W,
    int64_t packs) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (index >= packs) return;
  const int group_channels = C / G;
  const int tiles_per_group = (group_channels + kChannelTile<N> - 1) / kChannelTile<N>;
  const auto at = row_position<N>(index, tiles_per_group, H, W);  // ((b * G + g) * tiles + tile) * H + h
  const int w0 = at.w0, h = at.h, tile = at.channel;
  const int64_t bg = at.batch;  // b * G + g
  const int g = bg % G;
  const int64_t b = bg / G;
  const int c0 = g * group_channels + tile * kChannelTile<N>;
  const int channels = min(kChannelTile<N>, g * group_channels + group_channels - c0);
  const int64_t plane_size = int64_t(H) * W;
  const scalar_t* grad_row = grad + bg * D * plane_size + int64_t(h) * W;
  const int64_t feature_row = ((b * C + c0) * H + h) * W;

  acc_t acc_left[kChannelTile<N>][N], acc_right[kChannelTile<N>][N];
  acc_t right_window[kChannelTile<N>][N];  // right[c, w0 + i - d]
  acc_t left_window[kChannelTile<N>][N];   // left[c, w0 + i + d]
#pragma unroll
  for (int k = 0; k < kChannelTile<N>; ++k) {
    const int64_t offset = feature_row + (k < channels ? k : 0) * plane_size;
#pragma unroll
    for (int i = 0; i < N; ++i) {
      acc_left[k][i] = acc_t(0);
      acc_right[k][i] = acc_t(0);
      right_window[k][i] = acc_t(right[offset + w0 + i]);
      left_window[k][i] = acc_t(left[offset + w0 + i]);
    }
  }
  for (int d = 0; d < D; ++d) {
    const scalar_t* g_d = grad_row + d * plane_size;
    const auto grad_pack = load_pack<scalar_t, N>(g_d + w0);
    acc_t grad_shifted[N];  // grad[g, d, h, w0 + i + d]
#pragma unroll
    for (int i = 0; i < N; ++i) grad_shifted[i] = w0 + i + d < W ? acc_t(g_d[w0 + i + d]) : acc_t(0);
#pragma unroll
    for (int k = 0; k < kChannelTile<N>; ++k) {
      if (k >= channels) break;
#pragma unroll
      for (int i = 0; i < N; ++i) {
        if (w0 + i >= d) acc_left[k][i] += acc_t(grad_pack.v[i]) * right_window[k][i];
        if (w0 + i + d < W) acc_right[k][i] += grad_shifted[i] * left_window[k][i];
      }
      const int64_t offset = feature_row + k * plane_size;
#pragma unroll
      for (int i = N - 1; i > 0; --i) right_window[k][i] = right_window[k][i - 1];
      right_window[k][0] = w0 - d - 1 >= 0 ? acc_t(right[offset + w0 - d - 1]) : acc_t(0);
#pragma unroll
      for (int i = 0; i < N - 1; ++i) left_window[k][i] = left_window[k][i + 1];
      left_window[k][N - 1] = w0 + N + d < W ? acc_t(left[offset + w0 + N + d]) : acc_t(0);
    }
  }
  const acc_t inv = acc_t(1) / acc_t(group_channels);
#pragma unroll
  for (int k = 0; k < kChannelTile<N>; ++k) {
    if (k >= channels) break;
    Pack<scalar_t, N> out_left, out_right;
#pragma unroll
    for (int i = 0; i < N; ++i) {
      out_left.v[i] = scalar_t(acc_left[k][i] * inv);
      out_right.v[i] = scalar_t(acc_right[k][i] * inv);
    }
    const int64_t offset = feature_row + k * plane_size + w0;
    store_pack<scalar_t, N>(grad_left + offset, out_left);
    store_pack<scalar_t, N>(grad_right + offset, out_right);
  }
}

void check_cuda_sizes(int64_t H, int64_t W, int64_t C, int64_t D) {
  constexpr int64_t int_max = std::numeric_limits<int>::max();
  TORCH_CHECK(H * W <= int_max && C <= int_max && D <= int_max,
              "gwc_volume on CUDA supports H * W, C and max_disp up to 2^31 - 1");
}

at::Tensor gwc_volume_forward_kernel(
    const at::Tensor& left_in, const at::Tensor& right_in, int64_t max_disp, int64_t groups) {
  check_gwc_volume_inputs(left_in, right_in, max_disp, groups);
  TORCH_CHECK(left_in.is_cuda(), "left must be a CUDA tensor for the CUDA kernel");
  const c10::cuda::CUDAGuard device_guard(left_in.device());
  const auto left = left_in.contiguous();
  const auto right = right_in.contiguous();
  const int64_t B = left.size(0), C = left.size(1), H = left.size(2), W = left.size(3);
  auto out = at::empty({B, groups, max_disp, H, W}, left.options());
  if (out.numel() == 0) return out;
  check_cuda_sizes(H, W, C, max_disp);
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, left.scalar_type(), "gwc_volume_cuda", [&] {
    const auto* l = left.const_data_ptr<scalar_t>();
    const auto* r = right.const_data_ptr<scalar_t>();
    auto* o = out.data_ptr<scalar_t>();
    with_pack_size<scalar_t>(W, {l, r, o}, [&](auto pack_size) {
      constexpr int N = decltype(pack_size)::value;
      const int64_t packs = B * groups * H * (W / N);
      gwc_volume_forward_cuda_kernel<scalar_t, N><<<(packs + kThreads - 1) / kThreads, kThreads, 0, stream>>>(
          l, r, o, C, groups, max_disp, H, W, packs);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> gwc_volume_backward_kernel(
    const at::Tensor& grad_in, const at::Tensor& left_in, const at::Tensor& right_in) {
  check_gwc_volume_grad(grad_in, left_in, right_in);
  TORCH_CHECK(grad_in.is_cuda(), "grad_volume must be a CUDA tensor for the CUDA kernel");
  const c10::cuda::CUDAGuard device_guard(grad_in.device());
  const auto grad = grad_in.contiguous();
  const auto left = left_in.contiguous();
  const auto right = right_in.contiguous();
  const int64_t B = left.size(0), C = left.size(1), H = left.size(2), W = left.size(3);
  const int64_t G = grad.size(1), D = grad.size(2);
  auto grad_left = at::empty_like(left, at::MemoryFormat::Contiguous);
  auto grad_right = at::empty_like(right, at::MemoryFormat::Contiguous);
  if (grad_left.numel() == 0) return {grad_left, grad_right};
  if (D == 0) return {grad_left.zero_(), grad_right.zero_()};
  check_cuda_sizes(H, W, C, D);
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, left.scalar_type(), "gwc_volume_backward_cuda", [&] {
    const auto* g = grad.const_data_ptr<scalar_t>();
    const auto* l = left.const_data_ptr<scalar_t>();
    const auto* r = right.const_data_ptr<scalar_t>();
    auto* gl = grad_left.data_ptr<scalar_t>();
    auto* gr = grad_right.data_ptr<scalar_t>();
    with_pack_size<scalar_t>(W, {g, l, r, gl, gr}, [&](auto pack_size) {
      constexpr int N = decltype(pack_size)::value;
      const int64_t tiles_per_group = (C / G + kChannelTile<N> - 1) / kChannelTile<N>;
      const int64_t packs = B * G * tiles_per_group * H * (W / N);
      gwc_volume_backward_cuda_kernel<scalar_t, N><<<(packs + kThreads - 1) / kThreads, kThreads, 0, stream>>>(
          g, l, r, gl, gr, C, G, D, H, W, packs);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return {grad_left, grad_right};
}

}  // namespace

TORCH_LIBRARY_IMPL(msdc_ext, CUDA, m) {
  m.impl("gwc_volume", &gwc_volume_forward_kernel);
  m.impl("_gwc_volume_backward", &gwc_volume_backward_kernel);
}

}  // namespace msdc_ext
