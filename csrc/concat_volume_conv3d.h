// concat_volume_conv3d: conv3d(cost_volume(left, right, D), weight, padding=1, stride=s) without the volume.
//
// The volume's left half is left[c, y, x'] at every disparity d' (masked where x' < d'), and its right half
// is right[c, y, x' - d']. So each 3x3x3 tap (kd, ky, kx) of the conv reads the same 2-D plane at every
// d', shifted by d' in the right half. Summing over c and ky first gives, per (kd, kx), a 3x1 conv of each
// view, the "taps" [B, 2, 9F, H_out, W], which cost a factor D fewer operations than the conv3d: per view one
// batched matrix product of the weight [9F, 3C] and the view's rows s*yo + ky - 1 [3C, H_out * W], which writes
// the taps in the layout the gathers read. The output is then a gather of 18 tap planes per element (9 left, 9 right
// shifted by d'), with the volume's zero padding in d and x and its mask applied exactly:
//   out[b, f, do, yo, xo] = sum over kd, kx with d' = s*do + kd - 1 in [0, D) and x' = s*xo + kx - 1 in [0, W) of
//       taps_left[b, kd, kx, f, yo, x']        where x' >= d' (or everywhere if !mask_left)
//     + taps_right[b, kd, kx, f, yo, x' - d']  where x' >= d'.
// The backward gathers the output gradient back onto the taps (a sum over do per tap element, no atomics)
// and takes the gradients of left, right and weight from them through the products' transposes.
// Both run over the output channels in passes (concat_conv_channels_per_pass), so that the taps held at once
// take at most half the output's bytes (on CUDA the backward's copy of them in float16/bfloat16, made before its
// products, a quarter more while both are held).
// The taps are computed and gathered in float32 for float16/bfloat16 inputs (float64 for float64); on CUDA their
// products take float16/bfloat16 operands and accumulate and write float32, so the backward's gathered tap
// gradients are rounded to the inputs' type before its products.
#pragma once
#include <ATen/ATen.h>
#include <c10/macros/Macros.h>

#include <algorithm>
#include <limits>
#include <tuple>
#include <vector>

#include "checks.h"

namespace msdc_ext {

struct ConcatConvShape {
  int64_t B, C, H, W, F, D, stride, D_out, H_out, W_out;
};

// output size of a 3-tap, padding-1 conv over n >= 1 positions
inline int64_t conv3_out(int64_t n, int64_t stride) {
  return (n - 1) / stride + 1;
}

inline ConcatConvShape check_concat_volume_conv3d(
    const at::Tensor& left, const at::Tensor& right, const at::Tensor& weight, int64_t max_disp, int64_t stride) {
  check_cost_volume_inputs(left, right, max_disp);
  TORCH_CHECK(
      weight.dim() == 5, "weight must be a 5-D tensor [F, 2C, 3, 3, 3] (nn.Conv3d's layout), got ", weight.dim(), "-D");
  TORCH_CHECK(
      weight.size(1) == 2 * left.size(1) && weight.size(2) == 3 && weight.size(3) == 3 && weight.size(4) == 3,
      "weight must be [F, 2C, 3, 3, 3] with 2C = ", 2 * left.size(1), " for features of ", left.size(1),
      " channels, got ", weight.sizes());
  TORCH_CHECK(
      weight.scalar_type() == left.scalar_type() && weight.device() == left.device(),
      "weight must have the features' dtype and device (", left.scalar_type(), " on ", left.device(), "), got ",
      weight.scalar_type(), " on ", weight.device());
  // the CUDA kernels index in int
  TORCH_CHECK(
      stride > 0 && stride <= std::numeric_limits<int>::max(), "stride must be an integer in [1, 2^31 - 1], got ",
      stride);
  TORCH_CHECK(left.size(1) > 0 && weight.size(0) > 0, "the features and the weight need at least one channel");
  TORCH_CHECK(
      left.size(2) > 0 && left.size(3) > 0, "left and right must have a height and width of at least 1, got ",
      left.sizes());
  const int64_t H = left.size(2), W = left.size(3);
  return {
      left.size(0),         left.size(1),        H, W, weight.size(0), max_disp, stride, conv3_out(max_disp, stride),
      conv3_out(H, stride), conv3_out(W, stride)};
}

inline at::ScalarType concat_conv_compute_type(at::ScalarType type) {
  return type == at::kDouble ? at::kDouble : at::kFloat;
}

// An nn.Conv3d weight [F, 2C, kd, ky, kx] as the taps' matrices, left then right: [2, 9F, 3C], rows (kd, kx, f),
// columns (c, ky).
inline at::Tensor taps_matrices(const at::Tensor& weight, int64_t C) {
  const int64_t F = weight.size(0);
  return weight.reshape({F, 2, C, 3, 3, 3}).permute({1, 3, 5, 0, 2, 4}).reshape({2, 9 * F, 3 * C});
}

// The taps matrices' gradient [2, 9F, 3C] back in nn.Conv3d's layout [F, 2C, kd, ky, kx].
inline at::Tensor conv3d_weight(const at::Tensor& matrices_grad, int64_t F, int64_t C) {
  return matrices_grad.reshape({2, 3, 3, F, C, 3}).permute({3, 0, 4, 1, 5, 2}).reshape({F, 2 * C, 3, 3, 3});
}

// Rows s*yo + ky - 1 of the views stacked [B, 2C, H, W], zero outside: [B, 2, 3C, H_out * W], rows (c, ky).
inline at::Tensor view_rows(const at::Tensor& views, int64_t stride, int64_t H_out) {
  const int64_t B = views.size(0), C = views.size(1) / 2, W = views.size(3);
  const auto padded = at::constant_pad_nd(views, {0, 0, 1, 1});
  std::vector<at::Tensor> rows;
  for (int64_t ky = 0; ky < 3; ++ky) rows.push_back(padded.slice(2, ky, ky + (H_out - 1) * stride + 1, stride));
  return at::stack(rows, 2).reshape({B, 2, 3 * C, H_out * W});
}

// view_rows' adjoint: the rows' gradient [B, 2, 3C, H_out * W] summed back onto the views [B, 2C, H, W].
inline at::Tensor view_rows_backward(const at::Tensor& grad_rows, int64_t stride, int64_t H, int64_t H_out, int64_t W) {
  const int64_t B = grad_rows.size(0), C = grad_rows.size(2) / 3;
  const auto grad = grad_rows.view({B, 2 * C, 3, H_out, W});
  auto padded = at::zeros({B, 2 * C, H + 2, W}, grad_rows.options());
  for (int64_t ky = 0; ky < 3; ++ky) {
    padded.slice(2, ky, ky + (H_out - 1) * stride + 1, stride).add_(grad.select(2, ky));
  }
  return padded.narrow(2, 1, H);
}

// The type the taps' products take their operands in: the inputs' on CUDA, whose float16/bfloat16 products
// accumulate in float32 (bmm's out_dtype); else the compute type.
inline at::ScalarType concat_conv_operand_type(const at::Tensor& left) {
  const auto type = left.scalar_type();
  return left.is_cuda() && (type == at::kHalf || type == at::kBFloat16) ? type : concat_conv_compute_type(type);
}

// a [B2, M, K] times b [B2, K, N], accumulated and written in type `out`.
inline at::Tensor product_in(const at::Tensor& a, const at::Tensor& b, at::ScalarType out) {
  return a.scalar_type() == out ? at::bmm(a, b) : at::bmm(a, b, out);
}

// matrices [2, M, K], one a view, times each batch's operands [B, 2, K, N]: [B, 2, M, N] of type `out`.
inline at::Tensor per_view_product(const at::Tensor& matrices, const at::Tensor& operands, at::ScalarType out) {
  const int64_t B = operands.size(0), M = matrices.size(1), K = matrices.size(2), N = operands.size(3);
  const auto a = matrices.unsqueeze(0).expand({B, 2, M, K}).reshape({B * 2, M, K});
  return product_in(a, operands.reshape({B * 2, K, N}), out).view({B, 2, M, N});
}

// The offset of row yo of view `half`'s tap (kd, kx) for (b, f) in a pass's taps [B, 2, 3, 3, count, H_out, W].
C10_HOST_DEVICE inline int64_t concat_tap_row(
    int64_t b, int half, int kd, int kx, int64_t f, int64_t yo, int64_t count, int64_t H_out, int64_t W) {
  return ((((b * 2 + half) * 3 + kd) * 3 + kx) * count + f) * H_out * W + yo * W;
}

// Output channels [f0, f0 + count): the taps of one pass.
struct ConcatConvChunk {
  int64_t f0, count;
};

// Output channels per pass: both views' taps of one pass take at most half the output's bytes (and hold at least
// one channel), so that they add little to the output's own memory. Passes are near equal in size.
inline int64_t concat_conv_channels_per_pass(
    const ConcatConvShape& s, int64_t out_element_size, int64_t tap_element_size) {
  const int64_t taps_per_channel = 2 * s.B * 9 * s.H_out * s.W * tap_element_size;
  const int64_t out_bytes = s.B * s.F * s.D_out * s.H_out * s.W_out * out_element_size;
  const int64_t fit = std::max<int64_t>(1, out_bytes / 2 / std::max<int64_t>(1, taps_per_channel));
  const int64_t passes = (s.F + fit - 1) / fit;
  return (s.F + passes - 1) / passes;
}

// After the shared checks, so that a tensor on the wrong device is named by them.
inline void check_concat_conv_backend(const at::Tensor& left, c10::DeviceType backend) {
  TORCH_CHECK(
      left.device().type() == backend, "left, right and weight must be ", c10::DeviceTypeName(backend),
      " tensors for the ", c10::DeviceTypeName(backend), " kernel, got ", left.device());
}

// Forward: GatherForward(taps, out, shape, chunk, mask_left) fills the chunk's channels of out
// [B, F, D_out, H_out, W_out] from both views' taps [B, 2, 3, 3, chunk.count, H_out, W] of the compute type.
template <typename GatherForward>
at::Tensor concat_volume_conv3d_forward(
    const at::Tensor& left, const at::Tensor& right, const at::Tensor& weight, int64_t max_disp, int64_t stride,
    bool mask_left, c10::DeviceType backend, GatherForward gather) {
  const auto shape = check_concat_volume_conv3d(left, right, weight, max_disp, stride);
  check_concat_conv_backend(left, backend);
  auto out = at::empty({shape.B, shape.F, shape.D_out, shape.H_out, shape.W_out}, left.options());
  if (out.numel() == 0) return out;
  const auto compute = concat_conv_compute_type(left.scalar_type());
  const auto operand = concat_conv_operand_type(left);
  const auto rows = view_rows(at::cat({left, right}, 1).to(operand), stride, shape.H_out);
  const auto weight_o = weight.to(operand);
  const int64_t per_pass = concat_conv_channels_per_pass(shape, out.element_size(), int64_t(c10::elementSize(compute)));
  for (int64_t f0 = 0; f0 < shape.F; f0 += per_pass) {
    const ConcatConvChunk chunk{f0, std::min(per_pass, shape.F - f0)};
    const auto matrices = taps_matrices(weight_o.narrow(0, chunk.f0, chunk.count), shape.C);
    gather(per_view_product(matrices, rows, compute), out, shape, chunk, mask_left);
  }
  return out;
}

// Backward: GatherBackward(grad, grad_taps, shape, chunk, mask_left) fills both views' tap gradients
// [B, 2, 3, 3, chunk.count, H_out, W] of the compute type from the chunk's channels of grad
// [B, F, D_out, H_out, W_out] (contiguous). The passes' feature gradients are summed in a fixed order.
template <typename GatherBackward>
std::tuple<at::Tensor, at::Tensor, at::Tensor> concat_volume_conv3d_backward(
    const at::Tensor& grad_in, const at::Tensor& left, const at::Tensor& right, const at::Tensor& weight,
    int64_t max_disp, int64_t stride, bool mask_left, c10::DeviceType backend, GatherBackward gather) {
  const auto shape = check_concat_volume_conv3d(left, right, weight, max_disp, stride);
  check_concat_conv_backend(left, backend);
  TORCH_CHECK(
      grad_in.dim() == 5 && grad_in.size(0) == shape.B && grad_in.size(1) == shape.F &&
          grad_in.size(2) == shape.D_out && grad_in.size(3) == shape.H_out && grad_in.size(4) == shape.W_out,
      "grad must be [B, F, D_out, H_out, W_out] = [", shape.B, ", ", shape.F, ", ", shape.D_out, ", ", shape.H_out,
      ", ", shape.W_out, "], got ", grad_in.sizes());
  TORCH_CHECK(
      grad_in.scalar_type() == left.scalar_type() && grad_in.device() == left.device(),
      "grad must have the features' dtype and device (", left.scalar_type(), " on ", left.device(), "), got ",
      grad_in.scalar_type(), " on ", grad_in.device());
  if (shape.B == 0) return {at::zeros_like(left), at::zeros_like(right), at::zeros_like(weight)};
  const auto compute = concat_conv_compute_type(left.scalar_type());
  const auto operand = concat_conv_operand_type(left);
  const auto grad = grad_in.contiguous();
  const auto rows = view_rows(at::cat({left, right}, 1).to(operand), stride, shape.H_out);
  const auto weight_o = weight.to(operand);
  const int64_t matrix_columns = 3 * shape.C, N = shape.H_out * shape.W;
  const auto rows_transposed = rows.reshape({shape.B * 2, matrix_columns, N}).transpose(1, 2);  // [B2, N, 3C]
  at::Tensor grad_rows;
  std::vector<at::Tensor> weight_grads;
  const int64_t per_pass =
      concat_conv_channels_per_pass(shape, grad.element_size(), int64_t(c10::elementSize(compute)));
  for (int64_t f0 = 0; f0 < shape.F; f0 += per_pass) {
    const ConcatConvChunk chunk{f0, std::min(per_pass, shape.F - f0)};
    auto grad_taps = at::empty({shape.B, 18 * chunk.count, shape.H_out, shape.W}, grad.options().dtype(compute));
    gather(grad, grad_taps, shape, chunk, mask_left);
    const int64_t M = 9 * chunk.count;
    const auto grad_products = grad_taps.view({shape.B, 2, M, N}).to(operand);
    grad_taps.reset();  // copied into the operand type: the float32 gather is not held through the products
    const auto matrices = taps_matrices(weight_o.narrow(0, chunk.f0, chunk.count), shape.C);
    const auto grad_pass = per_view_product(matrices.transpose(1, 2), grad_products, compute);
    grad_rows = grad_rows.defined() ? grad_rows.add_(grad_pass) : grad_pass;
    const auto grad_matrices = product_in(grad_products.reshape({shape.B * 2, M, N}), rows_transposed, compute);
    weight_grads.push_back(
        conv3d_weight(grad_matrices.view({shape.B, 2, M, matrix_columns}).sum(0), chunk.count, shape.C));
  }
  const auto grad_views = view_rows_backward(grad_rows, stride, shape.H, shape.H_out, shape.W);
  return {
      grad_views.narrow(1, 0, shape.C).to(left.scalar_type()).contiguous(),
      grad_views.narrow(1, shape.C, shape.C).to(right.scalar_type()).contiguous(),
      at::cat(weight_grads, 0).to(weight.scalar_type()).contiguous()};
}

}  // namespace msdc_ext
