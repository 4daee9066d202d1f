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
#include "online_softmax.cuh"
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

// linear_taps' source coordinate of output index o (o_value = acc_t(o)) and its weight clamp,
// for the loops below that track the floor in floats instead of converting.
template <typename acc_t>
__device__ __forceinline__ acc_t source_coordinate(acc_t ratio, acc_t o_value) {
  const acc_t src = ratio * (o_value + acc_t(0.5)) - acc_t(0.5);
  return src < acc_t(0) ? acc_t(0) : src;
}

template <typename acc_t>
__device__ __forceinline__ acc_t clamp01(acc_t x) {
  return x < acc_t(0) ? acc_t(0) : (x > acc_t(1) ? acc_t(1) : x);
}

// Walks the upsampled disparities k = 0, 1, ... of one pixel in order: S(k) = w0 V(i0) + w1 V(i1).
// It is linear_taps' arithmetic with the floor i0 tracked by comparing floats instead of
// converting: int <-> float conversions run on Hopper's quarter-rate pipe, and four of them per
// k bounded these loops. The source coordinate moves by at most one tap per k (scale >= 1), so
// i0 moves by at most one, and each V(j) is evaluated once per pixel.
template <typename scalar_t>
struct DisparityWalk {
  using acc_t = at::opmath_type<scalar_t>;
  const PixelTaps<scalar_t>& V;
  int D;
  acc_t ratio;
  int j = 0;                 // the lower tap i0 of the current k
  acc_t j_value = acc_t(0);  // acc_t(j), kept alongside j
  acc_t v_lo, v_hi;          // V(j), V(min(j + 1, D - 1))
  acc_t w0 = acc_t(1), w1 = acc_t(0);

  __device__ DisparityWalk(const PixelTaps<scalar_t>& taps, int D_, int OD)
      : V(taps), D(D_), ratio(acc_t(D_) / acc_t(OD)) {
    v_lo = V(0);
    v_hi = D > 1 ? V(1) : v_lo;
  }

  // Moves to disparity k (given as a float, k_value = acc_t(k)); returns whether i0 moved.
  __device__ bool move_to(acc_t k_value) {
    const acc_t src = source_coordinate(ratio, k_value);
    const bool moved = src >= j_value + acc_t(1);
    if (moved) {
      ++j;
      j_value += acc_t(1);
      v_lo = v_hi;
      v_hi = j + 1 < D ? V(j + 1) : v_lo;
    }
    w1 = clamp01(src - j_value);
    w0 = acc_t(1) - w1;
    return moved;
  }

  // S(k) at the current k. At j = D - 1 both taps are V(D - 1), and v_hi holds it.
  __device__ acc_t score() const { return w0 * v_lo + w1 * v_hi; }
};

// One thread per output pixel: an online softmax over the sD' upsampled disparities, the
// upsampled cost computed on the fly and never stored.
template <typename scalar_t>
__global__ void upsample_soft_argmin_forward_cuda_kernel(
    const scalar_t* __restrict__ cost, at::opmath_type<scalar_t>* __restrict__ disparity,
    at::opmath_type<scalar_t>* __restrict__ logsumexp, int D, int H, int W, int scale, int64_t pixels, bool negate) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (index >= pixels) return;
  const int OH = H * scale, OW = W * scale, OD = D * scale;
  const int ow = index % OW;
  const int oh = (index / OW) % OH;
  const int64_t b = index / (int64_t(OW) * OH);
  const PixelTaps<scalar_t> taps(cost + b * D * int64_t(H) * W, H, W, oh, ow, OH, OW);
  DisparityWalk<scalar_t> walk(taps, D, OD);
  const acc_t sign = negate ? acc_t(-1) : acc_t(1);
  auto state = SoftmaxState<acc_t>::empty();
  acc_t k_value = acc_t(0);
  for (int k = 0; k < OD; ++k, k_value += acc_t(1)) {
    walk.move_to(k_value);
    state.add(sign * walk.score(), k_value);
  }
  disparity[index] = state.expected_disparity();
  logsumexp[index] = state.logsumexp();
}

// Backward, stage 1, one thread per output pixel: grad_V[j] = sum_k wd(k, j) q_k with
// q_k = sign * g * p_k * (k - disparity), the gradient with respect to the pixel's bilinear
// values V(j). Every j is the lower tap i0 of a run of consecutive k, so each grad_V[j] is
// complete (and written once) when the walk leaves it.
template <typename scalar_t>
__global__ void upsample_soft_argmin_grad_values_cuda_kernel(
    const at::opmath_type<scalar_t>* __restrict__ grad_disparity, const scalar_t* __restrict__ cost,
    const at::opmath_type<scalar_t>* __restrict__ disparity, const at::opmath_type<scalar_t>* __restrict__ logsumexp,
    at::opmath_type<scalar_t>* __restrict__ grad_values, int D, int H, int W, int scale, int64_t pixels, bool negate) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (index >= pixels) return;
  const int OH = H * scale, OW = W * scale, OD = D * scale;
  const int64_t plane = int64_t(OH) * OW;
  const int64_t pixel = index % plane;
  const int64_t b = index / plane;
  const PixelTaps<scalar_t> taps(cost + b * D * int64_t(H) * W, H, W, pixel / OW, pixel % OW, OH, OW);
  DisparityWalk<scalar_t> walk(taps, D, OD);
  const acc_t sign = negate ? acc_t(-1) : acc_t(1);
  // Where a score is infinite the output is locally constant: zero gradient.
  const bool infinite = isinf(logsumexp[index]);
  const acc_t coef = infinite ? acc_t(0) : sign * grad_disparity[index];
  const acc_t lse = infinite ? acc_t(0) : logsumexp[index];
  const acc_t disp = disparity[index];
  acc_t* out = grad_values + b * D * plane + pixel;
  acc_t grad_lo = acc_t(0), grad_hi = acc_t(0);  // grad_V[j], grad_V[j + 1]
  acc_t k_value = acc_t(0);
  for (int k = 0; k < OD; ++k, k_value += acc_t(1)) {
    if (walk.move_to(k_value)) {
      out[(walk.j - 1) * plane] = grad_lo;
      grad_lo = grad_hi;
      grad_hi = acc_t(0);
    }
    const acc_t log_p = sign * walk.score() - lse;
    const acc_t q = coef * fast_exp(log_p > acc_t(0) ? acc_t(0) : log_p) * (k_value - disp);
    if (walk.j == D - 1) {  // i1 == i0: both weights land on V(D - 1)
      grad_lo += (walk.w0 + walk.w1) * q;
    } else {
      grad_lo += walk.w0 * q;
      grad_hi += walk.w1 * q;
    }
  }
  out[walk.j * plane] = grad_lo;
}

// Whether the linear taps of output index o (o_value = acc_t(o), source ratio `ratio`) include
// the low-res index i (i_value = acc_t(i); last: i is the axis' last index), and with what
// weight.
template <typename acc_t>
struct TapWeight {
  bool hit;
  acc_t weight;
};

template <typename acc_t>
__device__ __forceinline__ TapWeight<acc_t> tap_weight(acc_t ratio, acc_t o_value, acc_t i_value, bool last) {
  const acc_t src = source_coordinate(ratio, o_value);
  if (src >= i_value && src < i_value + acc_t(1)) {  // i0 == i; i1 == i too at the last index
    const acc_t w1 = clamp01(src - i_value);
    return {true, (acc_t(1) - w1) + (last ? w1 : acc_t(0))};
  }
  if (src >= i_value - acc_t(1) && src < i_value) {  // i0 == i - 1, i1 == i
    return {true, clamp01(src - (i_value - acc_t(1)))};
  }
  return {false, acc_t(0)};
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
  const acc_t ratio_h = acc_t(H) / acc_t(OH), ratio_w = acc_t(W) / acc_t(OW);
  const acc_t h_value = acc_t(h), w_value = acc_t(w);
  // Output rows (columns) with a tap on h (w) lie within [(h - 1) s, (h + 2) s).
  const int oh_begin = max(0, (h - 1) * scale), oh_end = min(OH, (h + 2) * scale);
  const int ow_begin = max(0, (w - 1) * scale), ow_end = min(OW, (w + 2) * scale);
  const acc_t ow_begin_value = acc_t(ow_begin);
  acc_t acc = acc_t(0);
  acc_t oh_value = acc_t(oh_begin);
  for (int oh = oh_begin; oh < oh_end; ++oh, oh_value += acc_t(1)) {
    const auto row = tap_weight(ratio_h, oh_value, h_value, h == H - 1);
    if (!row.hit) continue;
    const acc_t* row_values = values + int64_t(oh) * OW;
    acc_t row_sum = acc_t(0);
    acc_t ow_value = ow_begin_value;
    for (int ow = ow_begin; ow < ow_end; ++ow, ow_value += acc_t(1)) {
      const auto column = tap_weight(ratio_w, ow_value, w_value, w == W - 1);
      if (column.hit) row_sum += column.weight * row_values[ow];
    }
    acc += row.weight * row_sum;
  }
  grad_cost[index] = scalar_t(acc);
}

void check_cuda_sizes(const at::Tensor& cost, int64_t scale) {
  constexpr int64_t int_max = std::numeric_limits<int>::max();
  TORCH_CHECK(
      cost.size(1) * scale <= int_max && cost.size(2) * scale <= int_max && cost.size(3) * scale <= int_max,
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
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::kHalf, at::kBFloat16, cost.scalar_type(), "upsample_soft_argmin_backward_cuda", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        auto grad_values = at::empty({chunk * item_values}, cost.options().dtype(disparity.scalar_type()));
        const int64_t out_plane = H * W * scale * scale, cost_item = D * H * W;
        for (int64_t b0 = 0; b0 < B; b0 += chunk) {
          const int64_t items = std::min(chunk, B - b0);
          const int64_t pixels = items * out_plane, elements = items * cost_item;
          upsample_soft_argmin_grad_values_cuda_kernel<scalar_t>
              <<<(pixels + kThreads - 1) / kThreads, kThreads, 0, stream>>>(
                  grad.const_data_ptr<acc_t>() + b0 * out_plane, cost.const_data_ptr<scalar_t>() + b0 * cost_item,
                  disparity.const_data_ptr<acc_t>() + b0 * out_plane,
                  logsumexp.const_data_ptr<acc_t>() + b0 * out_plane, grad_values.data_ptr<acc_t>(), D, H, W, scale,
                  pixels, negate);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
          upsample_soft_argmin_grad_cost_cuda_kernel<acc_t, scalar_t>
              <<<(elements + kThreads - 1) / kThreads, kThreads, 0, stream>>>(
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
