#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include "../checks.h"
#include "../linear_taps.h"
#include "vector_math.h"

namespace msdc_ext {
namespace {

// The trilinear upsample factors: first bilinear in (h, w) per low-res disparity j, giving
// V[j][ow] for one output row, then linear in d, S(k) = wd0(k) V[j0(k)] + wd1(k) V[j1(k)]; the
// same nesting as PyTorch's kernel, so S(k) equals F.interpolate's value.
template <typename scalar_t>
struct UpsampleGeometry {
  using acc_t = at::opmath_type<scalar_t>;
  int64_t D, H, W, scale, OD, OH, OW;
  std::vector<LinearTaps<acc_t>> d_taps, w_taps;

  UpsampleGeometry(int64_t D_, int64_t H_, int64_t W_, int64_t scale_)
      : D(D_), H(H_), W(W_), scale(scale_), OD(D_ * scale_), OH(H_ * scale_), OW(W_ * scale_) {
    for (int64_t k = 0; k < OD; ++k) d_taps.push_back(linear_taps<acc_t>(k, D, OD));
    for (int64_t ow = 0; ow < OW; ++ow) w_taps.push_back(linear_taps<acc_t>(ow, W, OW));
  }

  // Calls visit(k, taps of k, ow, sign * S(k)) over one output row's scores, k outermost so
  // the inner loop runs along contiguous ow.
  template <typename Visit>
  void for_each_score(const acc_t* V, acc_t sign, Visit&& visit) const {
    for (int64_t k = 0; k < OD; ++k) {
      const auto& t = d_taps[k];
      const acc_t* v0 = V + t.i0 * OW;
      const acc_t* v1 = V + t.i1 * OW;
      for (int64_t ow = 0; ow < OW; ++ow) visit(k, t, ow, sign * (t.w0 * v0[ow] + t.w1 * v1[ow]));
    }
  }

  // V[j * OW + ow] for output row oh of batch item `cost` ([D, H, W]).
  void spatial_row(const scalar_t* cost, int64_t oh, acc_t* V) const {
    const auto h = linear_taps<acc_t>(oh, H, OH);
    for (int64_t j = 0; j < D; ++j) {
      const scalar_t* r0 = cost + (j * H + h.i0) * W;
      const scalar_t* r1 = cost + (j * H + h.i1) * W;
      acc_t* out = V + j * OW;
      for (int64_t ow = 0; ow < OW; ++ow) {
        const auto& t = w_taps[ow];
        out[ow] = h.w0 * (t.w0 * acc_t(r0[t.i0]) + t.w1 * acc_t(r0[t.i1])) +
                  h.w1 * (t.w0 * acc_t(r1[t.i0]) + t.w1 * acc_t(r1[t.i1]));
      }
    }
  }
};

template <typename scalar_t>
void upsample_soft_argmin_rows(
    const scalar_t* cost, at::opmath_type<scalar_t>* disparity, at::opmath_type<scalar_t>* logsumexp,
    const UpsampleGeometry<scalar_t>& geo, int64_t B, bool negate) {
  using acc_t = at::opmath_type<scalar_t>;
  const acc_t sign = negate ? acc_t(-1) : acc_t(1);
  const int64_t OW = geo.OW;
  at::parallel_for(0, B * geo.OH, 1, [&](int64_t begin, int64_t end) {
    std::vector<acc_t> V(geo.D * OW), max_score(OW), sum_exp(OW), sum_k_exp(OW);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / geo.OH, oh = row % geo.OH;
      geo.spatial_row(cost + b * geo.D * geo.H * geo.W, oh, V.data());
      std::fill(max_score.begin(), max_score.end(), -std::numeric_limits<acc_t>::infinity());
      std::fill(sum_exp.begin(), sum_exp.end(), acc_t(0));
      std::fill(sum_k_exp.begin(), sum_k_exp.end(), acc_t(0));
      geo.for_each_score(V.data(), sign, [&](int64_t, const LinearTaps<acc_t>&, int64_t ow, acc_t s) {
        max_score[ow] = (s > max_score[ow] || s != s) ? s : max_score[ow];
      });
      geo.for_each_score(V.data(), sign, [&](int64_t k, const LinearTaps<acc_t>&, int64_t ow, acc_t s) {
        const acc_t e = s == max_score[ow] ? acc_t(1) : exp_vectorizable(s - max_score[ow]);
        sum_exp[ow] += e;
        sum_k_exp[ow] += acc_t(k) * e;
      });
      for (int64_t ow = 0; ow < OW; ++ow) {
        disparity[row * OW + ow] = sum_k_exp[ow] / sum_exp[ow];
        logsumexp[row * OW + ow] = max_score[ow] + std::log(sum_exp[ow]);
      }
    }
  });
}

// Gather-form backward, one low-res row (b, h) per work item. For every output row that reads
// row h, rebuild the per-pixel gradient with respect to V[j] (grad_V[j] = sum_k wd(k, j) *
// sign * g * p_k * (k - disparity)) and fold it into row h through the bilinear weights.
// Output rows are recomputed for each of the (at most two) low-res rows they read, in a fixed
// order: deterministic, no atomics, and no [sD', sH', sW'] volume.
template <typename scalar_t>
void upsample_soft_argmin_grad_rows(
    const at::opmath_type<scalar_t>* grad_disparity, const scalar_t* cost, const at::opmath_type<scalar_t>* disparity,
    const at::opmath_type<scalar_t>* logsumexp, scalar_t* grad_cost, const UpsampleGeometry<scalar_t>& geo, int64_t B,
    bool negate) {
  using acc_t = at::opmath_type<scalar_t>;
  const acc_t sign = negate ? acc_t(-1) : acc_t(1);
  const int64_t D = geo.D, H = geo.H, W = geo.W, OW = geo.OW, s = geo.scale;
  at::parallel_for(0, B * H, 1, [&](int64_t begin, int64_t end) {
    std::vector<acc_t> V(D * OW), grad_V(D * OW), acc(D * W), coef(OW), lse(OW), disp(OW);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, h = row % H;
      const scalar_t* cost_b = cost + b * D * H * W;
      std::fill(acc.begin(), acc.end(), acc_t(0));
      // Output rows oh with a tap on h lie within [(h - 1) * s, (h + 2) * s).
      for (int64_t oh = std::max<int64_t>(0, (h - 1) * s); oh < std::min(geo.OH, (h + 2) * s); ++oh) {
        const auto taps = linear_taps<acc_t>(oh, H, geo.OH);
        const acc_t row_weight = (taps.i0 == h ? taps.w0 : acc_t(0)) + (taps.i1 == h ? taps.w1 : acc_t(0));
        if (taps.i0 != h && taps.i1 != h) continue;
        const int64_t pixel = (b * geo.OH + oh) * OW;
        for (int64_t ow = 0; ow < OW; ++ow) {
          const bool infinite = std::isinf(logsumexp[pixel + ow]);  // locally constant: zero gradient
          coef[ow] = infinite ? acc_t(0) : sign * grad_disparity[pixel + ow];
          lse[ow] = infinite ? acc_t(0) : logsumexp[pixel + ow];
          disp[ow] = disparity[pixel + ow];
        }
        geo.spatial_row(cost_b, oh, V.data());
        std::fill(grad_V.begin(), grad_V.end(), acc_t(0));
        geo.for_each_score(V.data(), sign, [&](int64_t k, const LinearTaps<acc_t>& t, int64_t ow, acc_t score) {
          const acc_t g = coef[ow] * exp_vectorizable(score - lse[ow]) * (acc_t(k) - disp[ow]);
          grad_V[t.i0 * OW + ow] += t.w0 * g;
          grad_V[t.i1 * OW + ow] += t.w1 * g;
        });
        for (int64_t j = 0; j < D; ++j) {
          const acc_t* gv = grad_V.data() + j * OW;
          acc_t* a = acc.data() + j * W;
          for (int64_t ow = 0; ow < OW; ++ow) {
            const auto& t = geo.w_taps[ow];
            a[t.i0] += row_weight * t.w0 * gv[ow];
            a[t.i1] += row_weight * t.w1 * gv[ow];
          }
        }
      }
      for (int64_t j = 0; j < D; ++j) {
        scalar_t* out = grad_cost + ((b * D + j) * H + h) * W;
        for (int64_t w = 0; w < W; ++w) out[w] = scalar_t(acc[j * W + w]);
      }
    }
  });
}

std::tuple<at::Tensor, at::Tensor> upsample_soft_argmin_forward_kernel(
    const at::Tensor& cost_in, int64_t scale, bool negate) {
  check_upsample_soft_argmin_inputs(cost_in, scale);
  TORCH_CHECK(cost_in.is_cpu(), "cost must be a CPU tensor for the CPU kernel");
  const auto cost = cost_in.contiguous();
  const int64_t B = cost.size(0), D = cost.size(1), H = cost.size(2), W = cost.size(3);
  const auto options = cost.options().dtype(soft_argmin_output_type(cost.scalar_type()));
  auto disparity = at::empty({B, scale * H, scale * W}, options);
  auto logsumexp = at::empty({B, scale * H, scale * W}, options);
  if (disparity.numel() == 0) return {disparity, logsumexp};
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, cost.scalar_type(), "upsample_soft_argmin_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const UpsampleGeometry<scalar_t> geo(D, H, W, scale);
    upsample_soft_argmin_rows<scalar_t>(
        cost.const_data_ptr<scalar_t>(), disparity.data_ptr<acc_t>(), logsumexp.data_ptr<acc_t>(), geo, B, negate);
  });
  return {disparity, logsumexp};
}

at::Tensor upsample_soft_argmin_backward_kernel(
    const at::Tensor& grad_in, const at::Tensor& cost_in, const at::Tensor& disparity_in,
    const at::Tensor& logsumexp_in, int64_t scale, bool negate) {
  check_upsample_soft_argmin_backward_inputs(grad_in, cost_in, disparity_in, logsumexp_in, scale);
  TORCH_CHECK(cost_in.is_cpu(), "cost must be a CPU tensor for the CPU kernel");
  const auto cost = cost_in.contiguous();
  const auto grad = grad_in.contiguous();
  const auto disparity = disparity_in.contiguous();
  const auto logsumexp = logsumexp_in.contiguous();
  const int64_t B = cost.size(0), D = cost.size(1), H = cost.size(2), W = cost.size(3);
  auto grad_cost = at::empty_like(cost);
  if (grad_cost.numel() == 0) return grad_cost;
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::kHalf, at::kBFloat16, cost.scalar_type(), "upsample_soft_argmin_backward_cpu", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        const UpsampleGeometry<scalar_t> geo(D, H, W, scale);
        upsample_soft_argmin_grad_rows<scalar_t>(
            grad.const_data_ptr<acc_t>(), cost.const_data_ptr<scalar_t>(), disparity.const_data_ptr<acc_t>(),
            logsumexp.const_data_ptr<acc_t>(), grad_cost.data_ptr<scalar_t>(), geo, B, negate);
      });
  return grad_cost;
}

}  // namespace

TORCH_LIBRARY_IMPL(msdc_ext, CPU, m) {
  m.impl("upsample_soft_argmin", &upsample_soft_argmin_forward_kernel);
  m.impl("_upsample_soft_argmin_backward", &upsample_soft_argmin_backward_kernel);
}

}  // namespace msdc_ext
