#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cstring>
#include <vector>

#include "../checks.h"

namespace msdc_ext {
namespace {

// One output plane out[b, c, d] per work item, so the index arithmetic is paid per plane:
// the left half copies left[b, c] (zeroed where w < d if mask_left), the right half copies
// right[b, c, :, :W-d] into columns w >= d.
template <typename scalar_t>
void cost_volume_planes(
    const scalar_t* left, const scalar_t* right, scalar_t* out, int64_t B, int64_t C, int64_t D, int64_t H, int64_t W,
    bool mask_left) {
  const int64_t plane = H * W;
  at::parallel_for(0, B * 2 * C * D, 1, [&](int64_t begin, int64_t end) {
    for (int64_t index = begin; index < end; ++index) {
      const int64_t d = index % D;
      const int64_t cc = (index / D) % (2 * C);
      const int64_t b = index / (D * 2 * C);
      const bool is_right = cc >= C;
      const int64_t c = is_right ? cc - C : cc;
      const scalar_t* src = (is_right ? right : left) + (b * C + c) * plane;
      scalar_t* dst = out + index * plane;
      if (!is_right && !mask_left) {
        std::memcpy(dst, src, sizeof(scalar_t) * plane);
        continue;
      }
      const int64_t shift = std::min(d, W);  // columns with no match
      const int64_t src_offset = is_right ? 0 : shift;
      for (int64_t h = 0; h < H; ++h, src += W, dst += W) {
        std::fill(dst, dst + shift, scalar_t(0));
        std::memcpy(dst + shift, src + src_offset, sizeof(scalar_t) * (W - shift));
      }
    }
  });
}

// Gather form of the adjoint: every grad element is a sum over d in a fixed order, so the
// result is deterministic and needs no atomics.
template <typename scalar_t>
void cost_volume_grad_rows(
    const scalar_t* grad, scalar_t* grad_left, scalar_t* grad_right, int64_t B, int64_t C, int64_t D, int64_t H,
    int64_t W, bool mask_left) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t rows = B * C * H;
  const int64_t plane = H * W;  // stride between consecutive d
  at::parallel_for(0, rows, 16, [&](int64_t begin, int64_t end) {
    std::vector<acc_t> acc_left(W), acc_right(W);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t h = row % H;
      const int64_t c = (row / H) % C;
      const int64_t b = row / (H * C);
      const scalar_t* g_left = grad + (((b * 2 * C + c) * D) * H + h) * W;
      const scalar_t* g_right = grad + (((b * 2 * C + C + c) * D) * H + h) * W;
      std::fill(acc_left.begin(), acc_left.end(), acc_t(0));
      std::fill(acc_right.begin(), acc_right.end(), acc_t(0));
      for (int64_t d = 0; d < std::min(D, W); ++d) {
        const scalar_t* gl = g_left + d * plane;
        const scalar_t* gr = g_right + d * plane;
        for (int64_t w = mask_left ? d : 0; w < W; ++w) acc_left[w] += acc_t(gl[w]);
        // out[.., C + c, d, h, w] = right[.., c, h, w - d]
        for (int64_t x = 0; x < W - d; ++x) acc_right[x] += acc_t(gr[x + d]);
      }
      if (!mask_left) {  // left gradients where w < d, for disparities beyond the row
        for (int64_t d = W; d < D; ++d) {
          const scalar_t* gl = g_left + d * plane;
          for (int64_t w = 0; w < W; ++w) acc_left[w] += acc_t(gl[w]);
        }
      }
      scalar_t* out_left = grad_left + row * W;
      scalar_t* out_right = grad_right + row * W;
      for (int64_t w = 0; w < W; ++w) {
        out_left[w] = scalar_t(acc_left[w]);
        out_right[w] = scalar_t(acc_right[w]);
      }
    }
  });
}

at::Tensor cost_volume_forward_kernel(
    const at::Tensor& left_in, const at::Tensor& right_in, int64_t max_disp, bool mask_left) {
  check_cost_volume_inputs(left_in, right_in, max_disp);
  TORCH_CHECK(left_in.is_cpu(), "left must be a CPU tensor for the CPU kernel");
  const auto left = left_in.contiguous();
  const auto right = right_in.contiguous();
  const int64_t B = left.size(0), C = left.size(1), H = left.size(2), W = left.size(3);
  auto out = at::empty({B, 2 * C, max_disp, H, W}, left.options());
  if (out.numel() == 0) return out;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, left.scalar_type(), "cost_volume_cpu", [&] {
    cost_volume_planes<scalar_t>(
        left.const_data_ptr<scalar_t>(), right.const_data_ptr<scalar_t>(), out.data_ptr<scalar_t>(), B, C, max_disp, H,
        W, mask_left);
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> cost_volume_backward_kernel(const at::Tensor& grad_in, bool mask_left) {
  check_cost_volume_grad(grad_in);
  TORCH_CHECK(grad_in.is_cpu(), "grad_volume must be a CPU tensor for the CPU kernel");
  const auto grad = grad_in.contiguous();
  const int64_t B = grad.size(0), C = grad.size(1) / 2, D = grad.size(2), H = grad.size(3), W = grad.size(4);
  auto grad_left = at::empty({B, C, H, W}, grad.options());
  auto grad_right = at::empty({B, C, H, W}, grad.options());
  if (grad_left.numel() == 0) return {grad_left, grad_right};
  if (D == 0) return {grad_left.zero_(), grad_right.zero_()};
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, grad.scalar_type(), "cost_volume_backward_cpu", [&] {
    cost_volume_grad_rows<scalar_t>(
        grad.const_data_ptr<scalar_t>(), grad_left.data_ptr<scalar_t>(), grad_right.data_ptr<scalar_t>(), B, C, D, H, W,
        mask_left);
  });
  return {grad_left, grad_right};
}

}  // namespace

TORCH_LIBRARY_IMPL(msdc_ext, CPU, m) {
  m.impl("cost_volume", &cost_volume_forward_kernel);
  m.impl("_cost_volume_backward", &cost_volume_backward_kernel);
}

}  // namespace msdc_ext
