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

// One thread per pack of N neighbouring pixels; it walks the D costs of its pixels (stride
// H*W, so a warp reads contiguous 16-byte packs) with an online softmax: one read of the
// cost, one exp per element, no probability volume. Semantics match the CPU kernel: +inf
// scores share the probability, all -inf gives the uniform distribution, NaN propagates.
template <typename scalar_t, int N>
__global__ void soft_argmin_forward_cuda_kernel(
    const scalar_t* __restrict__ cost, at::opmath_type<scalar_t>* __restrict__ disparity,
    at::opmath_type<scalar_t>* __restrict__ logsumexp, int D, int64_t P, int64_t packs, bool negate) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (index >= packs) return;
  const int64_t b = index / (P / N);
  const int64_t p0 = (index - b * (P / N)) * N;  // first of this thread's N pixels in batch b
  const scalar_t* base = cost + b * D * P + p0;
  const acc_t sign = negate ? acc_t(-1) : acc_t(1);
  acc_t max_score[N], sum_exp[N], sum_d_exp[N];
#pragma unroll
  for (int i = 0; i < N; ++i) {
    max_score[i] = -std::numeric_limits<acc_t>::infinity();
    sum_exp[i] = acc_t(0);
    sum_d_exp[i] = acc_t(0);
  }
#pragma unroll 4
  for (int d = 0; d < D; ++d) {
    const auto pack = load_pack<scalar_t, N>(base + d * P);
#pragma unroll
    for (int i = 0; i < N; ++i) {
      const acc_t s = sign * acc_t(pack.v[i]);
      if (s > max_score[i]) {  // rescale the running sums to the new maximum
        const acc_t scale = fast_exp(max_score[i] - s);
        sum_exp[i] = sum_exp[i] * scale + acc_t(1);
        sum_d_exp[i] = sum_d_exp[i] * scale + acc_t(d);
        max_score[i] = s;
      } else {
        const acc_t e = s == max_score[i] ? acc_t(1) : fast_exp(s - max_score[i]);
        sum_exp[i] += e;
        sum_d_exp[i] += acc_t(d) * e;
      }
    }
  }
  const int64_t out = b * P + p0;
#pragma unroll
  for (int i = 0; i < N; ++i) {
    disparity[out + i] = sum_d_exp[i] / sum_exp[i];
    logsumexp[out + i] = max_score[i] + log(sum_exp[i]);
  }
}

// grad_cost_d = sign * g * p_d * (d - disparity), p_d = exp(s_d - logsumexp): one read of the
// cost, one write of the gradient. Elementwise once the per-pixel statistics are known, so
// grid.y splits the disparities into chunks: many short threads instead of one long loop per
// pixel, which left the last wave of the grid half empty.
constexpr int kBackwardDisparityChunk = 16;

template <typename scalar_t, int N>
__global__ void soft_argmin_backward_cuda_kernel(
    const at::opmath_type<scalar_t>* __restrict__ grad_disparity, const scalar_t* __restrict__ cost,
    const at::opmath_type<scalar_t>* __restrict__ disparity,
    const at::opmath_type<scalar_t>* __restrict__ logsumexp, scalar_t* __restrict__ grad_cost, int D,
    int64_t P, int64_t packs, bool negate) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (index >= packs) return;
  const int64_t b = index / (P / N);
  const int64_t p0 = (index - b * (P / N)) * N;  // first of this thread's N pixels in batch b
  const acc_t sign = negate ? acc_t(-1) : acc_t(1);
  acc_t coef[N], lse[N], disp[N];
#pragma unroll
  for (int i = 0; i < N; ++i) {
    const int64_t pixel = b * P + p0 + i;
    // Where a score is infinite the output is locally constant: zero gradient.
    const bool infinite = isinf(logsumexp[pixel]);
    coef[i] = infinite ? acc_t(0) : sign * grad_disparity[pixel];
    lse[i] = infinite ? acc_t(0) : logsumexp[pixel];
    disp[i] = disparity[pixel];
  }
  const int64_t offset = b * D * P + p0;
  const int d_begin = blockIdx.y * kBackwardDisparityChunk;
  const int d_end = min(D, d_begin + kBackwardDisparityChunk);
#pragma unroll 4
  for (int d = d_begin; d < d_end; ++d) {
    const auto pack = load_pack<scalar_t, N>(cost + offset + d * P);
    Pack<scalar_t, N> out;
#pragma unroll
    for (int i = 0; i < N; ++i) {
      const acc_t log_p = sign * acc_t(pack.v[i]) - lse[i];
      const acc_t p = fast_exp(log_p > acc_t(0) ? acc_t(0) : log_p);  // p <= 1; keeps 0 * inf out
      out.v[i] = scalar_t(coef[i] * p * (acc_t(d) - disp[i]));
    }
    store_pack<scalar_t, N>(grad_cost + offset + d * P, out);
  }
}

std::tuple<at::Tensor, at::Tensor> soft_argmin_forward_kernel(const at::Tensor& cost_in, bool negate) {
  check_soft_argmin_input(cost_in);
  TORCH_CHECK(cost_in.is_cuda(), "cost must be a CUDA tensor for the CUDA kernel");
  TORCH_CHECK(cost_in.size(1) <= std::numeric_limits<int>::max(), "cost: at most 2^31 - 1 disparities");
  const c10::cuda::CUDAGuard device_guard(cost_in.device());
  const auto cost = cost_in.contiguous();
  const int64_t B = cost.size(0), D = cost.size(1), H = cost.size(2), W = cost.size(3), P = H * W;
  const auto stat_options = cost.options().dtype(soft_argmin_output_type(cost.scalar_type()));
  auto disparity = at::empty({B, H, W}, stat_options);
  auto logsumexp = at::empty({B, H, W}, stat_options);
  if (disparity.numel() == 0) return {disparity, logsumexp};
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, cost.scalar_type(), "soft_argmin_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const auto* c = cost.const_data_ptr<scalar_t>();
    auto* disp = disparity.data_ptr<acc_t>();
    auto* lse = logsumexp.data_ptr<acc_t>();
    with_pack_size<scalar_t>(P, {c}, [&](auto pack_size) {
      constexpr int N = decltype(pack_size)::value;
      const int64_t packs = B * P / N;
      soft_argmin_forward_cuda_kernel<scalar_t, N><<<(packs + kThreads - 1) / kThreads, kThreads, 0, stream>>>(
          c, disp, lse, D, P, packs, negate);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return {disparity, logsumexp};
}

at::Tensor soft_argmin_backward_kernel(
    const at::Tensor& grad_in, const at::Tensor& cost_in, const at::Tensor& disparity_in,
    const at::Tensor& logsumexp_in, bool negate) {
  check_soft_argmin_backward_inputs(grad_in, cost_in, disparity_in, logsumexp_in);
  TORCH_CHECK(cost_in.is_cuda(), "cost must be a CUDA tensor for the CUDA kernel");
  TORCH_CHECK(cost_in.size(1) <= int64_t(65535) * kBackwardDisparityChunk, "cost: too many disparities for CUDA");
  const c10::cuda::CUDAGuard device_guard(cost_in.device());
  const auto cost = cost_in.contiguous();
  const auto grad = grad_in.contiguous();
  const auto disparity = disparity_in.contiguous();
  const auto logsumexp = logsumexp_in.contiguous();
  const int64_t B = cost.size(0), D = cost.size(1), P = cost.size(2) * cost.size(3);
  auto grad_cost = at::empty_like(cost);
  if (grad_cost.numel() == 0) return grad_cost;
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, cost.scalar_type(), "soft_argmin_backward_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const auto* c = cost.const_data_ptr<scalar_t>();
    auto* gc = grad_cost.data_ptr<scalar_t>();
    with_pack_size<scalar_t>(P, {c, gc}, [&](auto pack_size) {
      constexpr int N = decltype(pack_size)::value;
      const int64_t packs = B * P / N;
      const dim3 grid((packs + kThreads - 1) / kThreads, (D + kBackwardDisparityChunk - 1) / kBackwardDisparityChunk);
      soft_argmin_backward_cuda_kernel<scalar_t, N><<<grid, kThreads, 0, stream>>>(
          grad.const_data_ptr<acc_t>(), c, disparity.const_data_ptr<acc_t>(), logsumexp.const_data_ptr<acc_t>(),
          gc, D, P, packs, negate);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return grad_cost;
}

}  // namespace

TORCH_LIBRARY_IMPL(msdc_ext, CUDA, m) {
  m.impl("soft_argmin", &soft_argmin_forward_kernel);
  m.impl("_soft_argmin_backward", &soft_argmin_backward_kernel);
}

}  // namespace msdc_ext
