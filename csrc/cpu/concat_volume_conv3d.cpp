#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "../concat_volume_conv3d.h"

namespace msdc_ext {
namespace {

// One output row out[b, f, do, yo, :] of the chunk's channels per work item: 18 tap planes summed per element.
template <typename scalar_t, typename acc_t>
void gather_taps_rows(
    const acc_t* taps, scalar_t* out, const ConcatConvShape& s, const ConcatConvChunk& chunk, bool mask_left) {
  const int64_t rows = s.B * chunk.count * s.D_out * s.H_out;
  at::parallel_for(0, rows, 1, [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) {
      const int64_t yo = row % s.H_out;
      const int64_t dout = (row / s.H_out) % s.D_out;
      const int64_t f = (row / (s.H_out * s.D_out)) % chunk.count;
      const int64_t b = row / (s.H_out * s.D_out * chunk.count);
      scalar_t* out_row = out + (((b * s.F + chunk.f0 + f) * s.D_out + dout) * s.H_out + yo) * s.W_out;
      for (int64_t xo = 0; xo < s.W_out; ++xo) {
        acc_t acc = 0;
        for (int64_t kd = 0; kd < 3; ++kd) {
          const int64_t d = s.stride * dout + kd - 1;
          if (d < 0 || d >= s.D) continue;
          for (int64_t kx = 0; kx < 3; ++kx) {
            const int64_t x = s.stride * xo + kx - 1;
            if (x < 0 || x >= s.W) continue;
            const acc_t* left = taps + concat_tap_row(b, 0, kd, kx, f, yo, chunk.count, s.H_out, s.W);
            const acc_t* right = taps + concat_tap_row(b, 1, kd, kx, f, yo, chunk.count, s.H_out, s.W);
            if (x >= d) {
              acc += left[x] + right[x - d];
            } else if (!mask_left) {
              acc += left[x];
            }
          }
        }
        out_row[xo] = static_cast<scalar_t>(acc);
      }
    }
  });
}

// The adjoint: each tap element of the chunk gathers the output gradient of every do that read it.
template <typename scalar_t, typename acc_t>
void gather_grad_rows(
    const scalar_t* grad, acc_t* grad_taps, const ConcatConvShape& s, const ConcatConvChunk& chunk, bool mask_left) {
  const int64_t rows = s.B * 9 * chunk.count * s.H_out;
  const int64_t out_plane = s.H_out * s.W_out;
  at::parallel_for(0, rows, 1, [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) {  // row = ((b * 9 + tap) * count + f) * H_out + yo
      const int64_t yo = row % s.H_out;
      const int64_t f = (row / s.H_out) % chunk.count;
      const int64_t tap = (row / (s.H_out * chunk.count)) % 9;
      const int64_t b = row / (s.H_out * chunk.count * 9);
      const int64_t kd = tap / 3, kx = tap % 3;
      // + dout * out_plane + xo
      const scalar_t* g = grad + (b * s.F + chunk.f0 + f) * s.D_out * out_plane + yo * s.W_out;
      // the output column that reads tap column x: s * xo + kx - 1 = x, or -1
      const auto column = [&](int64_t x) {
        const int64_t shifted = x - kx + 1;
        if (shifted < 0 || shifted % s.stride) return int64_t(-1);
        const int64_t xo = shifted / s.stride;
        return xo < s.W_out ? xo : int64_t(-1);
      };
      acc_t* out_left = grad_taps + concat_tap_row(b, 0, int(kd), int(kx), f, yo, chunk.count, s.H_out, s.W);
      acc_t* out_right = grad_taps + concat_tap_row(b, 1, int(kd), int(kx), f, yo, chunk.count, s.H_out, s.W);
      for (int64_t x = 0; x < s.W; ++x) {
        acc_t acc = 0;
        const int64_t xo = column(x);
        if (xo >= 0) {
          for (int64_t dout = 0; dout < s.D_out; ++dout) {
            const int64_t d = s.stride * dout + kd - 1;
            if (d < 0 || d >= s.D) continue;
            if (mask_left && x < d) break;  // d grows with dout
            acc += acc_t(g[dout * out_plane + xo]);
          }
        }
        out_left[x] = acc;
      }
      for (int64_t u = 0; u < s.W; ++u) {  // right column u is read at x = u + d
        acc_t acc = 0;
        for (int64_t dout = 0; dout < s.D_out; ++dout) {
          const int64_t d = s.stride * dout + kd - 1;
          if (d < 0 || d >= s.D) continue;
          if (u + d >= s.W) break;
          const int64_t xo = column(u + d);
          if (xo >= 0) acc += acc_t(g[dout * out_plane + xo]);
        }
        out_right[u] = acc;
      }
    }
  });
}

at::Tensor concat_volume_conv3d_forward_kernel(
    const at::Tensor& left, const at::Tensor& right, const at::Tensor& weight, int64_t max_disp, int64_t stride,
    bool mask_left) {
  return concat_volume_conv3d_forward(
      left, right, weight, max_disp, stride, mask_left, c10::DeviceType::CPU,
      [](const at::Tensor& taps, at::Tensor& out, const ConcatConvShape& s, const ConcatConvChunk& chunk, bool mask) {
        AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, out.scalar_type(), "concat_volume_conv3d_cpu", [&] {
          using acc_t = at::opmath_type<scalar_t>;
          gather_taps_rows<scalar_t, acc_t>(taps.const_data_ptr<acc_t>(), out.data_ptr<scalar_t>(), s, chunk, mask);
        });
      });
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> concat_volume_conv3d_backward_kernel(
    const at::Tensor& grad, const at::Tensor& left, const at::Tensor& right, const at::Tensor& weight, int64_t max_disp,
    int64_t stride, bool mask_left) {
  return concat_volume_conv3d_backward(
      grad, left, right, weight, max_disp, stride, mask_left, c10::DeviceType::CPU,
      [](const at::Tensor& g, at::Tensor& grad_taps, const ConcatConvShape& s, const ConcatConvChunk& chunk,
         bool mask) {
        AT_DISPATCH_FLOATING_TYPES_AND2(
            at::kHalf, at::kBFloat16, g.scalar_type(), "concat_volume_conv3d_backward_cpu", [&] {
              using acc_t = at::opmath_type<scalar_t>;
              gather_grad_rows<scalar_t, acc_t>(
                  g.const_data_ptr<scalar_t>(), grad_taps.data_ptr<acc_t>(), s, chunk, mask);
            });
      });
}

}  // namespace

TORCH_LIBRARY_IMPL(msdc_ext, CPU, m) {
  m.impl("concat_volume_conv3d", &concat_volume_conv3d_forward_kernel);
  m.impl("_concat_volume_conv3d_backward", &concat_volume_conv3d_backward_kernel);
}

}  // namespace msdc_ext
