#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <limits>

#include "../concat_volume_conv3d.h"

namespace msdc_ext {
namespace {

constexpr int kThreads = 256;

struct Dims {  // ConcatConvShape in int: every dimension is checked to fit
  int F, D, stride, D_out, H_out, W_out, W;
};

Dims device_dims(const ConcatConvShape& s) {
  const int64_t int_max = std::numeric_limits<int>::max();
  TORCH_CHECK(
      s.F <= int_max && s.D <= int_max && s.H_out * s.W <= int_max && s.D_out * s.H_out * s.W_out <= int_max,
      "concat_volume_conv3d on CUDA supports planes and volumes of up to 2^31 - 1 elements");
  return {int(s.F), int(s.D), int(s.stride), int(s.D_out), int(s.H_out), int(s.W_out), int(s.W)};
}

int blocks_for(int64_t threads) {
  return int((threads + kThreads - 1) / kThreads);
}

// The offset of row yo of tap (kd, kx)'s plane for (b, f) in a taps tensor [B, 3, 3, F, H_out, W].
__device__ __forceinline__ int64_t tap_row(int64_t b, int kd, int kx, int64_t f, int yo, const Dims& s) {
  return (((b * 3 + kd) * 3 + kx) * s.F + f) * (int64_t(s.H_out) * s.W) + int64_t(yo) * s.W;
}

// The volume's disparity that output plane dout reads through kd, or -1 where it reads the zero padding.
__device__ __forceinline__ int tap_disparity(int dout, int kd, const Dims& s) {
  const int d = s.stride * dout + kd - 1;
  return d >= 0 && d < s.D ? d : -1;
}

// The next (fastest-varying) coordinate of size n off a linear index.
__device__ __forceinline__ int next_coordinate(int64_t& rest, int n) {
  const int coordinate = int(rest % n);
  rest /= n;
  return coordinate;
}

// One thread per output element, x fastest, so that neighbouring threads read neighbouring tap columns.
// Each tap plane of a (b, f) slab is read by every do, from L2.
template <typename scalar_t, typename acc_t>
__global__ void gather_taps_kernel(
    const acc_t* __restrict__ taps_left, const acc_t* __restrict__ taps_right, scalar_t* __restrict__ out, Dims s,
    int64_t total, bool mask_left) {
  const int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (index >= total) return;
  int64_t bf = index;  // -> b * F + f
  const int xo = next_coordinate(bf, s.W_out), yo = next_coordinate(bf, s.H_out), dout = next_coordinate(bf, s.D_out);
  const int64_t b = bf / s.F, f = bf % s.F;
  acc_t acc = 0;
#pragma unroll
  for (int kd = 0; kd < 3; ++kd) {
    const int d = tap_disparity(dout, kd, s);
    if (d < 0) continue;
#pragma unroll
    for (int kx = 0; kx < 3; ++kx) {
      const int x = s.stride * xo + kx - 1;
      if (x < 0 || x >= s.W) continue;
      const int64_t offset = tap_row(b, kd, kx, f, yo, s);
      if (x >= d) {
        acc += taps_left[offset + x] + taps_right[offset + x - d];
      } else if (!mask_left) {
        acc += taps_left[offset + x];
      }
    }
  }
  out[index] = static_cast<scalar_t>(acc);
}

// The output column that reads tap column x through kx: s * xo + kx - 1 = x, or -1.
__device__ __forceinline__ int reading_column(int x, int kx, const Dims& s) {
  const int shifted = x - kx + 1;
  if (shifted < 0 || shifted % s.stride) return -1;
  const int xo = shifted / s.stride;
  return xo < s.W_out ? xo : -1;
}

// One thread per (b, f, yo, x): the nine tap gradients at column x, each a sum over do of the output
// gradient elements that read it (a gather, no atomics). The left taps are read at x, the right taps
// at u = x - d, so one launch fills both for the same (b, f, yo) and column.
template <typename scalar_t, typename acc_t>
__global__ void gather_grad_kernel(
    const scalar_t* __restrict__ grad, acc_t* __restrict__ grad_left, acc_t* __restrict__ grad_right, Dims s,
    int64_t total, bool mask_left) {
  const int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (index >= total) return;
  int64_t bf = index;  // -> b * F + f
  const int x = next_coordinate(bf, s.W), yo = next_coordinate(bf, s.H_out);
  const int64_t b = bf / s.F, f = bf % s.F;
  const int64_t out_plane = int64_t(s.H_out) * s.W_out;
  const scalar_t* g = grad + bf * s.D_out * out_plane + int64_t(yo) * s.W_out;
  int left_column[3];
#pragma unroll
  for (int kx = 0; kx < 3; ++kx) left_column[kx] = reading_column(x, kx, s);
  acc_t left[3][3] = {}, right[3][3] = {};
  for (int dout = 0; dout < s.D_out; ++dout) {  // nvcc unrolls the 3 x 3 taps by itself
    const scalar_t* g_plane = g + dout * out_plane;
    for (int kd = 0; kd < 3; ++kd) {
      const int d = tap_disparity(dout, kd, s);
      if (d < 0) continue;
      for (int kx = 0; kx < 3; ++kx) {
        if ((!mask_left || x >= d) && left_column[kx] >= 0) left[kd][kx] += acc_t(g_plane[left_column[kx]]);
        if (x + d < s.W) {  // right column x is read at x + d
          const int xo = reading_column(x + d, kx, s);
          if (xo >= 0) right[kd][kx] += acc_t(g_plane[xo]);
        }
      }
    }
  }
#pragma unroll
  for (int kd = 0; kd < 3; ++kd) {
#pragma unroll
    for (int kx = 0; kx < 3; ++kx) {
      const int64_t at = tap_row(b, kd, kx, f, yo, s) + x;
      grad_left[at] = left[kd][kx];
      grad_right[at] = right[kd][kx];
    }
  }
}

at::Tensor concat_volume_conv3d_forward_kernel(
    const at::Tensor& left, const at::Tensor& right, const at::Tensor& weight, int64_t max_disp, int64_t stride,
    bool mask_left) {
  TORCH_CHECK(left.is_cuda(), "left must be a CUDA tensor for the CUDA kernel");
  const c10::cuda::CUDAGuard device_guard(left.device());
  return concat_volume_conv3d_forward(
      left, right, weight, max_disp, stride, mask_left,
      [](const at::Tensor& taps_left, const at::Tensor& taps_right, at::Tensor& out, const ConcatConvShape& shape,
         bool mask) {
        const Dims s = device_dims(shape);
        const int64_t total = out.numel();
        const auto stream = c10::cuda::getCurrentCUDAStream();
        AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, out.scalar_type(), "concat_volume_conv3d_cuda", [&] {
          using acc_t = at::opmath_type<scalar_t>;
          gather_taps_kernel<scalar_t, acc_t><<<blocks_for(total), kThreads, 0, stream>>>(
              taps_left.const_data_ptr<acc_t>(), taps_right.const_data_ptr<acc_t>(), out.data_ptr<scalar_t>(), s, total,
              mask);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        });
      });
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> concat_volume_conv3d_backward_kernel(
    const at::Tensor& grad, const at::Tensor& left, const at::Tensor& right, const at::Tensor& weight, int64_t max_disp,
    int64_t stride, bool mask_left) {
  TORCH_CHECK(grad.is_cuda(), "grad must be a CUDA tensor for the CUDA kernel");
  const c10::cuda::CUDAGuard device_guard(grad.device());
  return concat_volume_conv3d_backward(
      grad, left, right, weight, max_disp, stride, mask_left,
      [](const at::Tensor& g, at::Tensor& grad_left, at::Tensor& grad_right, const ConcatConvShape& shape, bool mask) {
        const Dims s = device_dims(shape);
        const int64_t total = shape.B * shape.F * shape.H_out * shape.W;
        const auto stream = c10::cuda::getCurrentCUDAStream();
        AT_DISPATCH_FLOATING_TYPES_AND2(
            at::kHalf, at::kBFloat16, g.scalar_type(), "concat_volume_conv3d_backward_cuda", [&] {
              using acc_t = at::opmath_type<scalar_t>;
              gather_grad_kernel<scalar_t, acc_t><<<blocks_for(total), kThreads, 0, stream>>>(
                  g.const_data_ptr<scalar_t>(), grad_left.data_ptr<acc_t>(), grad_right.data_ptr<acc_t>(), s, total,
                  mask);
              C10_CUDA_KERNEL_LAUNCH_CHECK();
            });
      });
}

}  // namespace

TORCH_LIBRARY_IMPL(msdc_ext, CUDA, m) {
  m.impl("concat_volume_conv3d", &concat_volume_conv3d_forward_kernel);
  m.impl("_concat_volume_conv3d_backward", &concat_volume_conv3d_backward_kernel);
}

}  // namespace msdc_ext
