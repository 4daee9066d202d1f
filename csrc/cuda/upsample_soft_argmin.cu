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
#include "../linear_taps.h"
#include "pack.cuh"

namespace msdc_ext {
namespace {

// The bilinear (h, w) interpolation of one output pixel, evaluated per low-res disparity j:
// V(j) = hw0 (ww0 c[j, h0, w0] + ww1 c[j, h0, w1]) + hw1 (...), the CPU kernel's nesting.
template <typename scalar_t>
struct PixelTaps {
  using acc_t = at::opmath_type<scalar_t>;
  const scalar_t* cost;  // batch item, [D, H, W]
  int64_t plane, r0, r1, c0, c1;
  acc_t hw0, hw1, ww0, ww1;

  __device__ PixelTaps(const scalar_t* cost_b, int H, int W, int oh, int ow, int OH, int OW) : cost(cost_b) {
    const auto h = linear_taps<acc_t>(oh, H, OH);
    const auto w = linear_taps<acc_t>(ow, W, OW);
    plane = int64_t(H) * W;
    r0 = h.i0 * W;
    r1 = h.i1 * W;
    c0 = w.i0;
    c1 = w.i1;
    hw0 = h.w0;
    hw1 = h.w1;
    ww0 = w.w0;
    ww1 = w.w1;
  }

  __device__ acc_t operator()(int j) const {
    const scalar_t* p = cost + j * plane;
    return hw0 * (ww0 * acc_t(p[r0 + c0]) + ww1 * acc_t(p[r0 + c1])) +
           hw1 * (ww0 * acc_t(p[r1 + c0]) + ww1 * acc_t(p[r1 + c1]));
  }
};

// Walks the upsampled disparities k of one pixel, S(k) = wd0 V(i0) + wd1 V(i1). The taps i0
// never move by more than one per k (scale >= 1), so V is evaluated once per j.
template <typename scalar_t>
struct DisparityWalk {
  using acc_t = at::opmath_type<scalar_t>;
  const PixelTaps<scalar_t>& V;
  int D;
  int j = -1;
  acc_t v_lo = acc_t(0), v_hi = acc_t(0);  // V(j), V(min(j + 1, D - 1))

  __device__ DisparityWalk(const PixelTaps<scalar_t>& taps, int D_) : V(taps), D(D_) {}

  // Moves to the taps of k and returns S(k).
  __device__ acc_t score(const LinearTaps<acc_t>& t) {
    if (t.i0 != j) {
      v_lo = t.i0 == j + 1 && j >= 0 ? v_hi : V(t.i0);
      j = t.i0;
      v_hi = j + 1 < D ? V(j + 1) : v_lo;
    }
    return t.w0 * v_lo + t.w1 * (t.i1 == t.i0 ? v_lo : v_hi);
  }
};

// One thread per output pixel: an online softmax over the sD' upsampled disparities, the
// upsampled cost computed on the fly and never stored.
template <typename scalar_t>
__global__ void upsample_soft_argmin_forward_cuda_kernel(
    const scalar_t* __restrict__ cost, at::opmath_type<scalar_t>* __restrict__ disparity,
    at::opmath_type<scalar_t>* __restrict__ logsumexp, int D, int H, int W, int scale, int64_t pixels,
    bool negate) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (index >= pixels) return;
  const int OH = H * scale, OW = W * scale, OD = D * scale;
  const int ow = index % OW;
  const int oh = (index / OW) % OH;
  const int64_t b = index / (int64_t(OW) * OH);
  const PixelTaps<scalar_t> taps(cost + b * D * int64_t(H) * W, H, W, oh, ow, OH, OW);
  DisparityWalk<scalar_t> walk(taps, D);
  const acc_t sign = negate ? acc_t(-1) : acc_t(1);
  acc_t max_score = -std::numeric_limits<acc_t>::infinity(), sum_exp = acc_t(0), sum_k_exp = acc_t(0);
  for (int k = 0; k < OD; ++k) {
    const acc_t s = sign * walk.score(linear_taps<acc_t>(k, D, OD));
    if (s > max_score || s != s) {  // rescale the running sums to the new maximum; NaN propagates
      const acc_t rescale = fast_exp(max_score - s);
      sum_exp = sum_exp * rescale + acc_t(1);
      sum_k_exp = sum_k_exp * rescale + acc_t(k);
      max_score = s;
    } else {
      const acc_t e = s == max_score ? acc_t(1) : fast_exp(s - max_score);
      sum_exp += e;
      sum_k_exp += acc_t(k) * e;
    }
  }
  disparity[index] = sum_k_exp / sum_exp;
  logsumexp[index] = max_score + log(sum_exp);
}

// Backward, stage 1, one thread per output pixel: grad_V[j] = sum_k wd(k, j) q_k with
// q_k = sign * g * p_k * (k - disparity), the gradient with respect to the pixel's bilinear
// values V(j). Every j is the lower tap i0 of a run of consecutive k, so each grad_V[j] is
// complete (and written once) when the walk leaves it.
template <typename scalar_t>
__global__ void upsample_soft_argmin_grad_values_cuda_kernel(
    const at::opmath_type<scalar_t>* __restrict__ grad_disparity, const scalar_t* __restrict__ cost,
    const at::opmath_type<scalar_t>* __restrict__ disparity, const at::opmath_type<scalar_t>* __restrict__ logsumexp,
    at::opmath_type<scalar_t>* __restrict__ grad_values, int D, int H, int W, int scale, int64_t pixels,
    bool negate) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (index >= pixels) return;
  const int OH = H * scale, OW = W * scale, OD = D * scale;
  const int64_t plane = int64_t(OH) * OW;
  const int64_t pixel = index % plane;
  const int64_t b = index / plane;
  const PixelTaps<scalar_t> taps(cost + b * D * int64_t(H) * W, H, W, pixel / OW, pixel % OW, OH, OW);
  DisparityWalk<scalar_t> walk(taps, D);
  const acc_t sign = negate ? acc_t(-1) : acc_t(1);
  // Where a score is infinite the output is locally constant: zero gradient.
  const bool infinite = isinf(logsumexp[index]);
  const acc_t coef = infinite ? acc_t(0) : sign * grad_disparity[index];
  const acc_t lse = infinite ? acc_t(0) : logsumexp[index];
  const acc_t disp = disparity[index];
  acc_t* out = grad_values + b * D * plane + pixel;
  acc_t grad_lo = acc_t(0), grad_hi = acc_t(0);  // grad_V[j], grad_V[j + 1]
  for (int k = 0; k < OD; ++k) {
    const auto t = linear_taps<acc_t>(k, D, OD);
    if (walk.j >= 0 && t.i0 != walk.j) {
      out[walk.j * plane] = grad_lo;
      grad_lo = grad_hi;
      grad_hi = acc_t(0);
    }
    const acc_t log_p = sign * walk.score(t) - lse;
    const acc_t q = coef * fast_exp(log_p > acc_t(0) ? acc_t(0) : log_p) * (acc_t(k) - disp);
    if (t.i1 == t.i0) {
      grad_lo += (t.w0 + t.w1) * q;
    } else {
      grad_lo += t.w0 * q;
      grad_hi += t.w1 * q;
    }
  }
  out[walk.j * plane] = grad_lo;
}

// Stage 2, one thread per low-res cost element (b, j, h, w): the adjoint of the bilinear
// interpolation as a gather over the output pixels whose taps include (h, w), in a fixed order.
template <typename acc_t, typename scalar_t>
__global__ void upsample_soft_argmin_grad_cost_cuda_kernel(
    const acc_t* __restrict__ grad_values, scalar_t* __restrict__ grad_cost, int D, int H, int W, int scale,
    int64_t elements) {
  const int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (index >= elements) return;
  const int OH = H * scale, OW = W * scale;
  const int w = index % W;
  const int h = (index / W) % H;
  const int64_t bj = index / (int64_t(W) * H);  // b * D + j
  const acc_t* values = grad_values + bj * OH * int64_t(OW);
  acc_t acc = acc_t(0);
  // Output rows (columns) with a tap on h (w) lie within [(h - 1) s, (h + 2) s).
  for (int oh = max(0, (h - 1) * scale); oh < min(OH, (h + 2) * scale); ++oh) {
    const auto th = linear_taps<acc_t>(oh, H, OH);
    if (th.i0 != h && th.i1 != h) continue;
    const acc_t row_weight = (th.i0 == h ? th.w0 : acc_t(0)) + (th.i1 == h ? th.w1 : acc_t(0));
    acc_t row_sum = acc_t(0);
    for (int ow = max(0, (w - 1) * scale); ow < min(OW, (w + 2) * scale); ++ow) {
      const auto tw = linear_taps<acc_t>(ow, W, OW);
      if (tw.i0 != w && tw.i1 != w) continue;
      const acc_t col_weight = (tw.i0 == w ? tw.w0 : acc_t(0)) + (tw.i1 == w ? tw.w1 : acc_t(0));
      row_sum += col_weight * values[int64_t(oh) * OW + ow];
    }
    acc += row_weight * row_sum;
  }
  grad_cost[index] = scalar_t(acc);
}

void check_cuda_sizes(const at::Tensor& cost, int64_t scale) {
  constexpr int64_t int_max = std::numeric_limits<int>::max();
  TORCH_CHECK(cost.size(1) * scale <= int_max && cost.size(2) * scale <= int_max &&
                  cost.size(3) * scale <= int_max,
              "upsample_soft_argmin on CUDA supports upsampled sizes up to 2^31 - 1");
}

std::tuple<at::Tensor, at::Tensor> upsample_soft_argmin_forward_kernel(
    const at::Tensor& cost_in, int64_t scale, bool negate) {
  check_upsample_soft_argmin_inputs(cost_in, scale);
  TORCH_CHECK(cost_in.is_cuda(), "cost must be a CUDA tensor for the CUDA kernel");
  check_cuda_sizes(cost_in, scale);
  const c10::cuda::CUDAGuard device_guard(cost_in.device());
  const auto cost = cost_in.contiguous();
  const int64_t B = cost.size(0), D = cost.size(1), H = cost.size(2), W = cost.size(3);
  const auto options = cost.options().dtype(soft_argmin_output_type(cost.scalar_type()));
  auto disparity = at::empty({B, scale * H, scale * W}, options);
  auto logsumexp = at::empty({B, scale * H, scale * W}, options);
  if (disparity.numel() == 0) return {disparity, logsumexp};
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, cost.scalar_type(), "upsample_soft_argmin_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const int64_t pixels = disparity.numel();
    upsample_soft_argmin_forward_cuda_kernel<scalar_t><<<(pixels + kThreads - 1) / kThreads, kThreads, 0, stream>>>(
        cost.const_data_ptr<scalar_t>(), disparity.data_ptr<acc_t>(), logsumexp.data_ptr<acc_t>(), D, H, W, scale,
        pixels, negate);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {disparity, logsumexp};
}

// The staged backward holds grad_V ([batch chunk, D', sH', sW'] in opmath) between its two
// kernels: capped at about this many elements by chunking the batch, which keeps the peak
// extra memory near one low-res-depth plane set, never the [sD', sH', sW'] volume.
constexpr int64_t kGradValuesBudget = int64_t(1) << 24;

at::Tensor upsample_soft_argmin_backward_kernel(
    const at::Tensor& grad_in, const at::Tensor& cost_in, const at::Tensor& disparity_in,
    const at::Tensor& logsumexp_in, int64_t scale, bool negate) {
  check_upsample_soft_argmin_backward_inputs(grad_in, cost_in, disparity_in, logsumexp_in, scale);
  TORCH_CHECK(cost_in.is_cuda(), "cost must be a CUDA tensor for the CUDA kernel");
  check_cuda_sizes(cost_in, scale);
  const c10::cuda::CUDAGuard device_guard(cost_in.device());
  const auto cost = cost_in.contiguous();
  const auto grad = grad_in.contiguous();
  const auto disparity = disparity_in.contiguous();
  const auto logsumexp = logsumexp_in.contiguous();
  const int64_t B = cost.size(0), D = cost.size(1), H = cost.size(2), W = cost.size(3);
  auto grad_cost = at::empty_like(cost, at::MemoryFormat::Contiguous);
  if (grad_cost.numel() == 0) return grad_cost;
  const int64_t item_values = D * H * W * scale * scale;
  const int64_t chunk = std::max<int64_t>(1, std::min(B, kGradValuesBudget / item_values));
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, cost.scalar_type(), "upsample_soft_argmin_backward_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    auto grad_values = at::empty({chunk * item_values}, cost.options().dtype(disparity.scalar_type()));
    const int64_t out_plane = H * W * scale * scale, cost_item = D * H * W;
    for (int64_t b0 = 0; b0 < B; b0 += chunk) {
      const int64_t items = std::min(chunk, B - b0);
      const int64_t pixels = items * out_plane, elements = items * cost_item;
      upsample_soft_argmin_grad_values_cuda_kernel<scalar_t><<<(pixels + kThreads - 1) / kThreads, kThreads, 0, stream>>>(
          grad.const_data_ptr<acc_t>() + b0 * out_plane, cost.const_data_ptr<scalar_t>() + b0 * cost_item,
          disparity.const_data_ptr<acc_t>() + b0 * out_plane, logsumexp.const_data_ptr<acc_t>() + b0 * out_plane,
          grad_values.data_ptr<acc_t>(), D, H, W, scale, pixels, negate);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
      upsample_soft_argmin_grad_cost_cuda_kernel<acc_t, scalar_t><<<(elements + kThreads - 1) / kThreads, kThreads, 0, stream>>>(
          grad_values.const_data_ptr<acc_t>(), grad_cost.data_ptr<scalar_t>() + b0 * cost_item, D, H, W, scale,
          elements);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
  });
  return grad_cost;
}

}  // namespace

TORCH_LIBRARY_IMPL(msdc_ext, CUDA, m) {
  m.impl("upsample_soft_argmin", &upsample_soft_argmin_forward_kernel);
  m.impl("_upsample_soft_argmin_backward", &upsample_soft_argmin_backward_kernel);
}

}  // namespace msdc_ext
