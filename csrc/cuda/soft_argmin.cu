#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAFunctions.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <algorithm>
#include <limits>

#include "../checks.h"
#include "online_softmax.cuh"
#include "pack.cuh"

namespace msdc_ext {
namespace {

// At most this many disparity chunks per pixel in the forward.
constexpr int kMaxForwardChunks = 8;

// threadIdx.x: a pack of N neighbouring pixels; threadIdx.y: one of blockDim.y chunks of the D
// costs, walked with an online softmax (stride H*W, so a warp reads contiguous 16-byte packs).
// The chunks' states merge in shared memory in chunk order, so the result is deterministic.
// Splitting D only pays where the grid is short of threads (one batch of KITTI-sized images:
// 120k packs of 192 serial loads each left the H100 with 28 warps per SM); otherwise
// blockDim.y is 1 and this is one thread per pack over all of D.
template <typename scalar_t, int N>
__global__ void soft_argmin_forward_cuda_kernel(
    const scalar_t* __restrict__ cost, at::opmath_type<scalar_t>* __restrict__ disparity,
    at::opmath_type<scalar_t>* __restrict__ logsumexp, int D, int64_t P, int64_t packs, bool negate) {
  using acc_t = at::opmath_type<scalar_t>;
  using state_t = SoftmaxState<acc_t>;
  // chunks 1.. of the block's packs: (blockDim.y - 1) * blockDim.x < kThreads of them
  __shared__ state_t partial[kThreads][N];
  const int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  const bool active = index < packs;  // no early return: every thread reaches the barrier
  const int64_t b = active ? index / (P / N) : 0;
  const int64_t p0 = active ? (index - b * (P / N)) * N : 0;  // first of this thread's N pixels in batch b
  const scalar_t* base = cost + b * D * P + p0;
  const acc_t sign = negate ? acc_t(-1) : acc_t(1);
  const int chunk_length = (D + blockDim.y - 1) / blockDim.y;
  const int d_begin = threadIdx.y * chunk_length;
  const int d_end = active ? min(D, d_begin + chunk_length) : d_begin;
  state_t state[N];
#pragma unroll
  for (int i = 0; i < N; ++i) state[i] = state_t::empty();
#pragma unroll 4
  for (int d = d_begin; d < d_end; ++d) {
    const auto pack = load_pack<scalar_t, N>(base + d * P);
#pragma unroll
    for (int i = 0; i < N; ++i) state[i].add(sign * acc_t(pack.v[i]), acc_t(d));
  }
  if (blockDim.y > 1) {
    if (threadIdx.y > 0) {
#pragma unroll
      for (int i = 0; i < N; ++i) partial[(threadIdx.y - 1) * blockDim.x + threadIdx.x][i] = state[i];
    }
    __syncthreads();
    if (threadIdx.y > 0) return;
    for (int chunk = 1; chunk < blockDim.y; ++chunk) {
#pragma unroll
      for (int i = 0; i < N; ++i) state[i].merge(partial[(chunk - 1) * blockDim.x + threadIdx.x][i]);
    }
  }
  if (!active) return;
  const int64_t out = b * P + p0;
#pragma unroll
  for (int i = 0; i < N; ++i) {
    disparity[out + i] = state[i].expected_disparity();
    logsumexp[out + i] = state[i].logsumexp();
  }
}

// Disparity chunks per pixel for the forward: 1 while the packs alone give the GPU at least half
// of its resident threads, else enough to reach about two waves, each chunk 16+ disparities long.
int forward_chunks(int64_t packs, int64_t D) {
  const int device = c10::cuda::current_device();
  int multiprocessors = 0, threads_per_multiprocessor = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&multiprocessors, cudaDevAttrMultiProcessorCount, device));
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&threads_per_multiprocessor, cudaDevAttrMaxThreadsPerMultiProcessor, device));
  const int64_t resident = int64_t(multiprocessors) * threads_per_multiprocessor;
  if (2 * packs >= resident) return 1;
  const int64_t wanted =
      std::min<int64_t>({kMaxForwardChunks, (2 * resident + packs - 1) / packs, std::max<int64_t>(1, D / 16)});
  int chunks = 1;
  while (2 * chunks <= wanted) chunks *= 2;  // a power of two divides the block evenly
  return chunks;
}

// grad_cost_d = sign * g * p_d * (d - disparity), p_d = exp(s_d - logsumexp): one read of the
// cost, one write of the gradient. Elementwise once the per-pixel statistics are known, so
// grid.y splits the disparities into chunks: many short threads instead of one long loop per
// pixel, which left the last wave of the grid half empty.
constexpr int kBackwardDisparityChunk = 16;

template <typename scalar_t, int N>
__global__ void soft_argmin_backward_cuda_kernel(
    const at::opmath_type<scalar_t>* __restrict__ grad_disparity, const scalar_t* __restrict__ cost,
    const at::opmath_type<scalar_t>* __restrict__ disparity, const at::opmath_type<scalar_t>* __restrict__ logsumexp,
    scalar_t* __restrict__ grad_cost, int D, int64_t P, int64_t packs, bool negate) {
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
      const int chunks = forward_chunks(packs, D);
      const dim3 block(kThreads / chunks, chunks);
      soft_argmin_forward_cuda_kernel<scalar_t, N>
          <<<(packs + block.x - 1) / block.x, block, 0, stream>>>(c, disp, lse, D, P, packs, negate);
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
          grad.const_data_ptr<acc_t>(), c, disparity.const_data_ptr<acc_t>(), logsumexp.const_data_ptr<acc_t>(), gc, D,
          P, packs, negate);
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
