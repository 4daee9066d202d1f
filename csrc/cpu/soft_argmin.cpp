#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <limits>

#include "../checks.h"
#include "vector_math.h"

namespace msdc_ext {
namespace {

// Pixels are handled in tiles of contiguous columns: the loops over a tile vectorize, and a
// tile's D rows (D * 256 values) stay in L2 between the max pass and the exp pass, so the cost
// is read from memory once.
constexpr int64_t kTile = 256;

// Calls fn(b, p0, n) for every tile of n <= kTile pixels starting at pixel p0 of batch b.
template <typename Fn>
void for_each_tile(int64_t B, int64_t P, const Fn& fn) {
  const int64_t tiles = (P + kTile - 1) / kTile;
  at::parallel_for(0, B * tiles, 1, [&](int64_t begin, int64_t end) {
    for (int64_t tile = begin; tile < end; ++tile) {
      const int64_t p0 = (tile % tiles) * kTile;
      fn(tile / tiles, p0, std::min(kTile, P - p0));
    }
  });
}

// Scores are s = -cost (negate) or s = cost. A +inf score takes all the probability (shared
// among ties); a pixel whose scores are all -inf gets the uniform distribution; NaN propagates.
template <typename scalar_t>
void soft_argmin_tiles(
    const scalar_t* cost, at::opmath_type<scalar_t>* disparity, at::opmath_type<scalar_t>* logsumexp, int64_t B,
    int64_t D, int64_t P, bool negate) {
  using acc_t = at::opmath_type<scalar_t>;
  const acc_t sign = negate ? acc_t(-1) : acc_t(1);
  for_each_tile(B, P, [&](int64_t b, int64_t p0, int64_t n) {
    acc_t max_score[kTile], sum_exp[kTile], sum_d_exp[kTile];
    const scalar_t* base = cost + b * D * P + p0;
    std::fill(max_score, max_score + n, -std::numeric_limits<acc_t>::infinity());
    std::fill(sum_exp, sum_exp + n, acc_t(0));
    std::fill(sum_d_exp, sum_d_exp + n, acc_t(0));
    for (int64_t d = 0; d < D; ++d) {
      const scalar_t* row = base + d * P;
      for (int64_t i = 0; i < n; ++i) {
        const acc_t s = sign * acc_t(row[i]);
        max_score[i] = (s > max_score[i] || s != s) ? s : max_score[i];
      }
    }
    for (int64_t d = 0; d < D; ++d) {
      const scalar_t* row = base + d * P;
      for (int64_t i = 0; i < n; ++i) {
        const acc_t s = sign * acc_t(row[i]);
        const acc_t e = s == max_score[i] ? acc_t(1) : exp_vectorizable(s - max_score[i]);
        sum_exp[i] += e;
        sum_d_exp[i] += acc_t(d) * e;
      }
    }
    const int64_t out = b * P + p0;
    for (int64_t i = 0; i < n; ++i) {
      disparity[out + i] = sum_d_exp[i] / sum_exp[i];
      logsumexp[out + i] = max_score[i] + std::log(sum_exp[i]);
    }
  });
}

// d disparity / d cost_d = sign * p_d * (d - disparity), with p_d rebuilt from logsumexp.
template <typename scalar_t>
void soft_argmin_grad_tiles(
    const at::opmath_type<scalar_t>* grad_disparity, const scalar_t* cost, const at::opmath_type<scalar_t>* disparity,
    const at::opmath_type<scalar_t>* logsumexp, scalar_t* grad_cost, int64_t B, int64_t D, int64_t P, bool negate) {
  using acc_t = at::opmath_type<scalar_t>;
  const acc_t sign = negate ? acc_t(-1) : acc_t(1);
  for_each_tile(B, P, [&](int64_t b, int64_t p0, int64_t n) {
    acc_t coef[kTile], lse[kTile], disp[kTile];
    const int64_t pix = b * P + p0;
    for (int64_t i = 0; i < n; ++i) {
      // Where a score is infinite the output is locally constant: zero gradient.
      const bool infinite = std::isinf(logsumexp[pix + i]);
      coef[i] = infinite ? acc_t(0) : sign * grad_disparity[pix + i];
      lse[i] = infinite ? acc_t(0) : logsumexp[pix + i];
      disp[i] = disparity[pix + i];
    }
    for (int64_t d = 0; d < D; ++d) {
      const scalar_t* row = cost + b * D * P + d * P + p0;
      scalar_t* grad_row = grad_cost + b * D * P + d * P + p0;
      for (int64_t i = 0; i < n; ++i) {
        const acc_t p = exp_vectorizable(sign * acc_t(row[i]) - lse[i]);
        grad_row[i] = scalar_t(coef[i] * p * (acc_t(d) - disp[i]));
      }
    }
  });
}

std::tuple<at::Tensor, at::Tensor> soft_argmin_forward_kernel(const at::Tensor& cost_in, bool negate) {
  check_soft_argmin_input(cost_in);
  TORCH_CHECK(cost_in.is_cpu(), "cost must be a CPU tensor for the CPU kernel");
  const auto cost = cost_in.contiguous();
  const int64_t B = cost.size(0), D = cost.size(1), H = cost.size(2), W = cost.size(3);
  const auto stat_options = cost.options().dtype(soft_argmin_output_type(cost.scalar_type()));
  auto disparity = at::empty({B, H, W}, stat_options);
  auto logsumexp = at::empty({B, H, W}, stat_options);
  if (disparity.numel() == 0) return {disparity, logsumexp};
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, cost.scalar_type(), "soft_argmin_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    soft_argmin_tiles<scalar_t>(
        cost.const_data_ptr<scalar_t>(), disparity.data_ptr<acc_t>(), logsumexp.data_ptr<acc_t>(), B, D, H * W, negate);
  });
  return {disparity, logsumexp};
}

at::Tensor soft_argmin_backward_kernel(
    const at::Tensor& grad_in, const at::Tensor& cost_in, const at::Tensor& disparity_in,
    const at::Tensor& logsumexp_in, bool negate) {
  check_soft_argmin_backward_inputs(grad_in, cost_in, disparity_in, logsumexp_in);
  TORCH_CHECK(cost_in.is_cpu(), "cost must be a CPU tensor for the CPU kernel");
  const auto cost = cost_in.contiguous();
  const auto grad = grad_in.contiguous();
  const auto disparity = disparity_in.contiguous();
  const auto logsumexp = logsumexp_in.contiguous();
  const int64_t B = cost.size(0), D = cost.size(1), H = cost.size(2), W = cost.size(3);
  auto grad_cost = at::empty_like(cost);
  if (grad_cost.numel() == 0) return grad_cost;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, cost.scalar_type(), "soft_argmin_backward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    soft_argmin_grad_tiles<scalar_t>(
        grad.const_data_ptr<acc_t>(), cost.const_data_ptr<scalar_t>(), disparity.const_data_ptr<acc_t>(),
        logsumexp.const_data_ptr<acc_t>(), grad_cost.data_ptr<scalar_t>(), B, D, H * W, negate);
  });
  return grad_cost;
}

}  // namespace

TORCH_LIBRARY_IMPL(msdc_ext, CPU, m) {
  m.impl("soft_argmin", &soft_argmin_forward_kernel);
  m.impl("_soft_argmin_backward", &soft_argmin_backward_kernel);
}

}  // namespace msdc_ext
