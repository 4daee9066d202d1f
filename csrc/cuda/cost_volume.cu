#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <algorithm>
#include <limits>

#include "../checks.h"
#include "pack.cuh"

namespace msdc_ext {
namespace {

// grid.x covers the packs of one [H, W] output plane, grid.y strides over the B*2C*D planes.
// Each thread writes one 16-byte pack per plane; the inputs (1/D of the bytes) come from L2.
template <typename scalar_t, int N>
__global__ void cost_volume_forward_cuda_kernel(
    const scalar_t* __restrict__ left, const scalar_t* __restrict__ right, scalar_t* __restrict__ out,
    int C, int D, int H, int W, int64_t planes, bool mask_left) {
  const int packs_per_row = W / N;
  const int p = blockIdx.x * blockDim.x + threadIdx.x;
  if (p >= H * packs_per_row) return;
  const int h = p / packs_per_row;
  const int w0 = (p - h * packs_per_row) * N;
  const int64_t plane_size = int64_t(H) * W;
  for (int64_t plane = blockIdx.y; plane < planes; plane += gridDim.y) {
    const int d = plane % D;
    const int cc = (plane / D) % (2 * C);
    const int64_t b = plane / (int64_t(D) * 2 * C);
    const bool is_right = cc >= C;
    const int c = is_right ? cc - C : cc;
    const scalar_t* src = (is_right ? right : left) + ((b * C + c) * H + h) * int64_t(W);
    Pack<scalar_t, N> pack;
    if (is_right) {
#pragma unroll
      for (int i = 0; i < N; ++i) pack.v[i] = w0 + i >= d ? src[w0 + i - d] : scalar_t(0);
    } else {
      pack = load_pack<scalar_t, N>(src + w0);
      if (mask_left) {
#pragma unroll
        for (int i = 0; i < N; ++i) pack.v[i] = w0 + i >= d ? pack.v[i] : scalar_t(0);
      }
    }
    store_pack<scalar_t, N>(out + plane * plane_size + int64_t(h) * W + w0, pack);
  }
}

// Gather form of the adjoint, one thread per pack of a [B, C, H, W] gradient (grid.y: 0 for left,
// 1 for right). The sum over d runs in a fixed order: deterministic, no atomics.
template <typename scalar_t, int N>
__global__ void cost_volume_backward_cuda_kernel(
    const scalar_t* __restrict__ grad, scalar_t* __restrict__ grad_left, scalar_t* __restrict__ grad_right,
    int C, int D, int H, int W, int64_t packs, bool mask_left) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (index >= packs) return;
  const bool is_right = blockIdx.y == 1;
  const int packs_per_row = W / N;
  const int w0 = int(index % packs_per_row) * N;
  const int64_t row = index / packs_per_row;  // (b * C + c) * H + h
  const int h = row % H;
  const int64_t bc = row / H;
  const int c = bc % C;
  const int64_t b = bc / C;
  const int64_t plane_size = int64_t(H) * W;
  const scalar_t* g = grad + ((b * 2 * C + (is_right ? C + c : c)) * D) * plane_size + int64_t(h) * W;
  acc_t acc[N];
#pragma unroll
  for (int i = 0; i < N; ++i) acc[i] = acc_t(0);
  if (!is_right) {
    // With mask_left no lane of this pack has w >= d once d > w0 + N - 1.
    const int d_end = mask_left ? min(D, w0 + N) : D;
#pragma unroll 4
    for (int d = 0; d < d_end; ++d) {
      const auto pack = load_pack<scalar_t, N>(g + d * plane_size + w0);
#pragma unroll
      for (int i = 0; i < N; ++i) acc[i] += (!mask_left || w0 + i >= d) ? acc_t(pack.v[i]) : acc_t(0);
    }
  } else {
    // out[.., C + c, d, h, x + d] = right[.., c, h, x]: lane i gathers while x + d < W.
    const int d_end = min(D, W - w0);
#pragma unroll 4
    for (int d = 0; d < d_end; ++d) {
      const scalar_t* g_d = g + d * plane_size + d;
#pragma unroll
      for (int i = 0; i < N; ++i) acc[i] += w0 + i + d < W ? acc_t(g_d[w0 + i]) : acc_t(0);
    }
  }
  Pack<scalar_t, N> pack;
#pragma unroll
  for (int i = 0; i < N; ++i) pack.v[i] = scalar_t(acc[i]);
  store_pack<scalar_t, N>((is_right ? grad_right : grad_left) + index * N, pack);
}

void check_cuda_sizes(int64_t H, int64_t W, int64_t C, int64_t D) {
  constexpr int64_t int_max = std::numeric_limits<int>::max();
  TORCH_CHECK(H * W <= int_max && C * 2 <= int_max && D <= int_max,
              "cost_volume on CUDA supports H * W, 2C and max_disp up to 2^31 - 1");
}

at::Tensor cost_volume_forward_kernel(
    const at::Tensor& left_in, const at::Tensor& right_in, int64_t max_disp, bool mask_left) {
  check_cost_volume_inputs(left_in, right_in, max_disp);
  TORCH_CHECK(left_in.is_cuda(), "left must be a CUDA tensor for the CUDA kernel");
  const c10::cuda::CUDAGuard device_guard(left_in.device());
  const auto left = left_in.contiguous();
  const auto right = right_in.contiguous();
  const int64_t B = left.size(0), C = left.size(1), H = left.size(2), W = left.size(3);
  auto out = at::empty({B, 2 * C, max_disp, H, W}, left.options());
  if (out.numel() == 0) return out;
  check_cuda_sizes(H, W, C, max_disp);
  const int64_t planes = B * 2 * C * max_disp;
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, left.scalar_type(), "cost_volume_cuda", [&] {
    const auto* l = left.const_data_ptr<scalar_t>();
    const auto* r = right.const_data_ptr<scalar_t>();
    auto* o = out.data_ptr<scalar_t>();
    with_pack_size<scalar_t>(W, {l, o}, [&](auto pack_size) {
      constexpr int N = decltype(pack_size)::value;
      const dim3 grid((H * (W / N) + kThreads - 1) / kThreads, std::min<int64_t>(planes, 65535));
      cost_volume_forward_cuda_kernel<scalar_t, N><<<grid, kThreads, 0, stream>>>(
          l, r, o, C, max_disp, H, W, planes, mask_left);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> cost_volume_backward_kernel(const at::Tensor& grad_in, bool mask_left) {
  check_cost_volume_grad(grad_in);
  TORCH_CHECK(grad_in.is_cuda(), "grad_volume must be a CUDA tensor for the CUDA kernel");
  const c10::cuda::CUDAGuard device_guard(grad_in.device());
  const auto grad = grad_in.contiguous();
  const int64_t B = grad.size(0), C = grad.size(1) / 2, D = grad.size(2), H = grad.size(3), W = grad.size(4);
  auto grad_left = at::empty({B, C, H, W}, grad.options());
  auto grad_right = at::empty({B, C, H, W}, grad.options());
  if (grad_left.numel() == 0) return {grad_left, grad_right};
  if (D == 0) return {grad_left.zero_(), grad_right.zero_()};
  check_cuda_sizes(H, W, C, D);
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, grad.scalar_type(), "cost_volume_backward_cuda", [&] {
    const auto* g = grad.const_data_ptr<scalar_t>();
    auto* gl = grad_left.data_ptr<scalar_t>();
    auto* gr = grad_right.data_ptr<scalar_t>();
    with_pack_size<scalar_t>(W, {g, gl, gr}, [&](auto pack_size) {
      constexpr int N = decltype(pack_size)::value;
      const int64_t packs = B * C * H * (W / N);
      const dim3 grid((packs + kThreads - 1) / kThreads, 2);
      cost_volume_backward_cuda_kernel<scalar_t, N><<<grid, kThreads, 0, stream>>>(
          g, gl, gr, C, D, H, W, packs, mask_left);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return {grad_left, grad_right};
}

}  // namespace

TORCH_LIBRARY_IMPL(msdc_ext, CUDA, m) {
  m.impl("cost_volume", &cost_volume_forward_kernel);
  m.impl("_cost_volume_backward", &cost_volume_backward_kernel);
}

}  // namespace msdc_ext
