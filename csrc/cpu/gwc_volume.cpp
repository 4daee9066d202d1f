#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <vector>

#include "../checks.h"

namespace msdc_ext {
namespace {

// out[b, g, d, h, w] = mean over the group's channels of left[c, h, w] * right[c, h, w - d]; one
// output plane (b, g, d) per work item, accumulated in opmath over the channels.
template <typename scalar_t>
void gwc_planes(
    const scalar_t* left, const scalar_t* right, scalar_t* out, int64_t B, int64_t C, int64_t G, int64_t D, int64_t H,
    int64_t W) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t group_channels = C / G, plane = H * W;
  const acc_t inv = acc_t(1) / acc_t(group_channels);
  at::parallel_for(0, B * G * D, 1, [&](int64_t begin, int64_t end) {
    std::vector<acc_t> acc(W);
    for (int64_t index = begin; index < end; ++index) {
      const int64_t d = index % D, g = (index / D) % G, b = index / (D * G);
      const int64_t shift = std::min(d, W);
      for (int64_t h = 0; h < H; ++h) {
        std::fill(acc.begin(), acc.end(), acc_t(0));
        for (int64_t c = g * group_channels; c < (g + 1) * group_channels; ++c) {
          const scalar_t* l = left + (b * C + c) * plane + h * W;
          const scalar_t* r = right + (b * C + c) * plane + h * W;
          for (int64_t w = shift; w < W; ++w) acc[w] += acc_t(l[w]) * acc_t(r[w - d]);
        }
        scalar_t* row = out + index * plane + h * W;
        for (int64_t w = 0; w < W; ++w) row[w] = scalar_t(acc[w] * inv);
      }
    }
  });
}

// Gather form of the backward, one feature row (b, c, h) per work item, summing over d in order:
//   grad_left[c, h, w]  = sum_d grad[g, d, h, w]     * right[c, h, w - d] / (C / G)
//   grad_right[c, h, x] = sum_d grad[g, d, h, x + d] * left[c, h, x + d]  / (C / G)
template <typename scalar_t>
void gwc_grad_rows(
    const scalar_t* grad, const scalar_t* left, const scalar_t* right, scalar_t* grad_left, scalar_t* grad_right,
    int64_t B, int64_t C, int64_t G, int64_t D, int64_t H, int64_t W) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t group_channels = C / G, plane = H * W;
  const acc_t inv = acc_t(1) / acc_t(group_channels);
  at::parallel_for(0, B * C * H, 16, [&](int64_t begin, int64_t end) {
    std::vector<acc_t> acc_left(W), acc_right(W);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t h = row % H, c = (row / H) % C, b = row / (H * C), g = c / group_channels;
      const scalar_t* l = left + row * W;
      const scalar_t* r = right + row * W;
      std::fill(acc_left.begin(), acc_left.end(), acc_t(0));
      std::fill(acc_right.begin(), acc_right.end(), acc_t(0));
      for (int64_t d = 0; d < std::min(D, W); ++d) {
        const scalar_t* gr = grad + ((b * G + g) * D + d) * plane + h * W;
        for (int64_t w = d; w < W; ++w) acc_left[w] += acc_t(gr[w]) * acc_t(r[w - d]);
        for (int64_t x = 0; x < W - d; ++x) acc_right[x] += acc_t(gr[x + d]) * acc_t(l[x + d]);
      }
      for (int64_t w = 0; w < W; ++w) {
        grad_left[row * W + w] = scalar_t(acc_left[w] * inv);
        grad_right[row * W + w] = scalar_t(acc_right[w] * inv);
      }
    }
  });
}

at::Tensor gwc_volume_forward_kernel(
    const at::Tensor& left_in, const at::Tensor& right_in, int64_t max_disp, int64_t groups) {
  check_gwc_volume_inputs(left_in, right_in, max_disp, groups);
  TORCH_CHECK(left_in.is_cpu(), "left must be a CPU tensor for the CPU kernel");
  const auto left = left_in.contiguous();
  const auto right = right_in.contiguous();
  const int64_t B = left.size(0), C = left.size(1), H = left.size(2), W = left.size(3);
  auto out = at::empty({B, groups, max_disp, H, W}, left.options());
  if (out.numel() == 0) return out;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, left.scalar_type(), "gwc_volume_cpu", [&] {
    gwc_planes<scalar_t>(
        left.const_data_ptr<scalar_t>(), right.const_data_ptr<scalar_t>(), out.data_ptr<scalar_t>(), B, C, groups,
        max_disp, H, W);
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> gwc_volume_backward_kernel(
    const at::Tensor& grad_in, const at::Tensor& left_in, const at::Tensor& right_in) {
  check_gwc_volume_grad(grad_in, left_in, right_in);
  TORCH_CHECK(grad_in.is_cpu(), "grad_volume must be a CPU tensor for the CPU kernel");
  const auto grad = grad_in.contiguous();
  const auto left = left_in.contiguous();
  const auto right = right_in.contiguous();
  const int64_t B = left.size(0), C = left.size(1), H = left.size(2), W = left.size(3);
  const int64_t G = grad.size(1), D = grad.size(2);
  auto grad_left = at::empty_like(left);
  auto grad_right = at::empty_like(right);
  if (grad_left.numel() == 0) return {grad_left, grad_right};
  if (D == 0) return {grad_left.zero_(), grad_right.zero_()};
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, left.scalar_type(), "gwc_volume_backward_cpu", [&] {
    gwc_grad_rows<scalar_t>(
        grad.const_data_ptr<scalar_t>(), left.const_data_ptr<scalar_t>(), right.const_data_ptr<scalar_t>(),
        grad_left.data_ptr<scalar_t>(), grad_right.data_ptr<scalar_t>(), B, C, G, D, H, W);
  });
  return {grad_left, grad_right};
}

}  // namespace

TORCH_LIBRARY_IMPL(msdc_ext, CPU, m) {
  m.impl("gwc_volume", &gwc_volume_forward_kernel);
  m.impl("_gwc_volume_backward", &gwc_volume_backward_kernel);
}

}  // namespace msdc_ext
