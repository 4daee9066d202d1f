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

// One thread per 16-byte pack of an input row (grid.y: 0 for left, 1 for right); it writes
// that pack's D output packs, so the index arithmetic and the input load happen once per D
// stores. The right half keeps a register window right[w0 - d .. w0 - d + N): moving to d + 1
// shifts it by one column and costs one new load.
template <typename scalar_t, int N>
__global__ void cost_volume_forward_cuda_kernel(
    const scalar_t* __restrict__ left, const scalar_t* __restrict__ right, scalar_t* __restrict__ out, int C, int D,
    int H, int W, int64_t packs, bool mask_left) {
  const int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (index >= packs) return;
  const bool is_right = blockIdx.y == 1;
  const auto at = row_position<N>(index, C, H, W);  // (b * C + c) * H + h
  const int w0 = at.w0, h = at.h, c = at.channel;
  const int64_t row = at.row, b = at.batch;
  const int64_t plane_size = int64_t(H) * W;
  const scalar_t* src = (is_right ? right : left) + row * W;
  scalar_t* dst = out + (b * 2 * C + (is_right ? C + c : c)) * D * plane_size + int64_t(h) * W + w0;
  const bool masked = is_right || mask_left;
  auto window = load_pack<scalar_t, N>(src + w0);
#pragma unroll 4
  for (int d = 0; d < D; ++d) {
    Pack<scalar_t, N> pack;
#pragma unroll
    for (int i = 0; i < N; ++i) pack.v[i] = masked && w0 + i < d ? scalar_t(0) : window.v[i];
    store_pack<scalar_t, N>(dst + d * plane_size, pack);
    if (is_right) {
#pragma unroll
      for (int i = N - 1; i > 0; --i) window.v[i] = window.v[i - 1];
      window.v[0] = w0 - d - 1 >= 0 ? src[w0 - d - 1] : scalar_t(0);
    }
  }
}

// Gather form of the adjoint; every sum over d runs in a fixed order: deterministic, no atomics.
// Left: one thread per 16-byte pack of grad_left, reading aligned packs of the left half.
template <typename scalar_t, int N>
__global__ void cost_volume_backward_left_cuda_kernel(
    const scalar_t* __restrict__ grad, scalar_t* __restrict__ grad_left, int C, int D, int H, int W, int64_t packs,
    bool mask_left) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (index >= packs) return;
  const auto at = row_position<N>(index, C, H, W);  // (b * C + c) * H + h
  const int w0 = at.w0, h = at.h, c = at.channel;
  const int64_t b = at.batch;
  const int64_t plane_size = int64_t(H) * W;
  const scalar_t* g = grad + (b * 2 * C + c) * D * plane_size + int64_t(h) * W + w0;
  acc_t acc[N];
#pragma unroll
  for (int i = 0; i < N; ++i) acc[i] = acc_t(0);
  // With mask_left no lane of this pack has w >= d once d > w0 + N - 1.
  const int d_end = mask_left ? min(D, w0 + N) : D;
#pragma unroll 4
  for (int d = 0; d < d_end; ++d) {
    const auto pack = load_pack<scalar_t, N>(g + d * plane_size);
#pragma unroll
    for (int i = 0; i < N; ++i) acc[i] += (!mask_left || w0 + i >= d) ? acc_t(pack.v[i]) : acc_t(0);
  }
  Pack<scalar_t, N> pack;
#pragma unroll
  for (int i = 0; i < N; ++i) pack.v[i] = scalar_t(acc[i]);
  store_pack<scalar_t, N>(grad_left + index * N, pack);
}

// Right: grad_right[.., x] = sum_d grad[.., C + c, d, h, x + d]. One thread per pixel, so for
// every d a warp reads 32 consecutive elements (the shift by d breaks 16-byte alignment).
template <typename scalar_t>
__global__ void cost_volume_backward_right_cuda_kernel(
    const scalar_t* __restrict__ grad, scalar_t* __restrict__ grad_right, int C, int D, int H, int W, int64_t pixels) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (index >= pixels) return;
  const auto at = row_position<1>(index, C, H, W);  // (b * C + c) * H + h
  const int x = at.w0, h = at.h, c = at.channel;
  const int64_t b = at.batch;
  const int64_t plane_size = int64_t(H) * W;
  const scalar_t* g = grad + (b * 2 * C + C + c) * D * plane_size + int64_t(h) * W + x;
  acc_t acc = acc_t(0);
  const int d_end = min(D, W - x);
#pragma unroll 4
  for (int d = 0; d < d_end; ++d) acc += acc_t(g[d * plane_size + d]);
  grad_right[index] = scalar_t(acc);
}

void check_cuda_sizes(int64_t H, int64_t W, int64_t C, int64_t D) {
  constexpr int64_t int_max = std::numeric_limits<int>::max();
  TORCH_CHECK(
      H * W <= int_max && C * 2 <= int_max && D <= int_max,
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
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, left.scalar_type(), "cost_volume_cuda", [&] {
    const auto* l = left.const_data_ptr<scalar_t>();
    const auto* r = right.const_data_ptr<scalar_t>();
    auto* o = out.data_ptr<scalar_t>();
    with_pack_size<scalar_t>(W, {l, r, o}, [&](auto pack_size) {
      constexpr int N = decltype(pack_size)::value;
      const int64_t packs = B * C * H * (W / N);
      const dim3 grid((packs + kThreads - 1) / kThreads, 2);
      cost_volume_forward_cuda_kernel<scalar_t, N>
          <<<grid, kThreads, 0, stream>>>(l, r, o, C, max_disp, H, W, packs, mask_left);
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
    with_pack_size<scalar_t>(W, {g, gl}, [&](auto pack_size) {
      constexpr int N = decltype(pack_size)::value;
      const int64_t packs = B * C * H * (W / N);
      cost_volume_backward_left_cuda_kernel<scalar_t, N>
          <<<(packs + kThreads - 1) / kThreads, kThreads, 0, stream>>>(g, gl, C, D, H, W, packs, mask_left);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
    const int64_t pixels = B * C * H * W;
    cost_volume_backward_right_cuda_kernel<scalar_t>
        <<<(pixels + kThreads - 1) / kThreads, kThreads, 0, stream>>>(g, gr, C, D, H, W, pixels);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {grad_left, grad_right};
}

}  // namespace

TORCH_LIBRARY_IMPL(msdc_ext, CUDA, m) {
  m.impl("cost_volume", &cost_volume_forward_kernel);
  m.impl("_cost_volume_backward", &cost_volume_backward_kernel);
}

}  // namespace msdc_ext
