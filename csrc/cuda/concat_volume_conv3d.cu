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

constexpr int kThreads = 128;

struct Dims {  // ConcatConvShape and a pass's ConcatConvChunk in int: every dimension is checked to fit
  int F, D, stride, D_out, H_out, W_out, W, f0, count, column_tiles;
};

// A block per (b, f of the pass, yo) row and kThreads columns of it: columns_of_row is W_out (forward) or W.
Dims device_dims(const ConcatConvShape& s, const ConcatConvChunk& chunk, int64_t columns_of_row) {
  const int64_t int_max = std::numeric_limits<int>::max();
  const int64_t column_tiles = (columns_of_row + kThreads - 1) / kThreads;
  TORCH_CHECK(
      s.F <= int_max && s.D <= int_max && s.W <= int_max && s.B * chunk.count * s.H_out * column_tiles <= int_max,
      "concat_volume_conv3d on CUDA supports up to 2^31 - 1 rows of ", kThreads, " columns");
  return {int(s.F),     int(s.D), int(s.stride), int(s.D_out),     int(s.H_out),
          int(s.W_out), int(s.W), int(chunk.f0), int(chunk.count), int(column_tiles)};
}

// The block's row (b, f of the pass, yo) and the thread's column.
struct RowColumn {
  int64_t b;
  int f, yo, column;
};

__device__ __forceinline__ RowColumn row_column(const Dims& s) {
  const int row = blockIdx.x / s.column_tiles;
  const int column = (blockIdx.x - row * s.column_tiles) * kThreads + threadIdx.x;
  const int bf = row / s.H_out;
  return {bf / s.count, bf % s.count, row - bf * s.H_out, column};
}

__device__ __forceinline__ int64_t tap_row(int64_t b, int half, int kd, int kx, int f, int yo, const Dims& s) {
  return concat_tap_row(b, half, kd, kx, f, yo, s.count, s.H_out, s.W);
}

// The volume's disparity that output plane dout reads through kd, or -1 where it reads the zero padding.
__device__ __forceinline__ int tap_disparity(int dout, int kd, const Dims& s) {
  const int d = s.stride * dout + kd - 1;
  return d >= 0 && d < s.D ? d : -1;
}

// One thread per output column xo of a (b, f, yo) row, every do in turn: its nine left taps do not depend on do,
// so they are read once; the right taps move by one column per disparity and are read from L1 by neighbouring
// threads at neighbouring columns, and every store of a do plane coalesces.
template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kThreads)
    gather_taps_kernel(const acc_t* __restrict__ taps, scalar_t* __restrict__ out, Dims s, bool mask_left) {
  const RowColumn at = row_column(s);
  const int xo = at.column;
  if (xo >= s.W_out) return;
  int columns[3];
  acc_t left[3][3];
  const acc_t* right[3][3];
#pragma unroll
  for (int kx = 0; kx < 3; ++kx) {
    const int x = s.stride * xo + kx - 1;
    columns[kx] = x >= 0 && x < s.W ? x : -1;
#pragma unroll
    for (int kd = 0; kd < 3; ++kd) {
      left[kd][kx] = columns[kx] >= 0 ? taps[tap_row(at.b, 0, kd, kx, at.f, at.yo, s) + x] : acc_t(0);
      right[kd][kx] = taps + tap_row(at.b, 1, kd, kx, at.f, at.yo, s);
    }
  }
  const int64_t out_plane = int64_t(s.H_out) * s.W_out;
  scalar_t* out_column = out + (at.b * s.F + s.f0 + at.f) * s.D_out * out_plane + int64_t(at.yo) * s.W_out + xo;
  for (int dout = 0; dout < s.D_out; ++dout) {
    acc_t acc = 0;
#pragma unroll
    for (int kd = 0; kd < 3; ++kd) {
      const int d = tap_disparity(dout, kd, s);
      if (d < 0) continue;
#pragma unroll
      for (int kx = 0; kx < 3; ++kx) {
        const int x = columns[kx];
        if (x < 0) continue;
        if (x >= d) {
          acc += left[kd][kx] + right[kd][kx][x - d];
        } else if (!mask_left) {
          acc += left[kd][kx];
        }
      }
    }
    out_column[dout * out_plane] = static_cast<scalar_t>(acc);
  }
}

// Output disparities per shared-memory stage of the stride-1 kernels: their shared memory is the same for every D.
constexpr int kChunk = 16;

// Stride 1, MSDC-Net's stem: the right taps of one kd summed over kx are one row, sum_kx right(kd, kx)[v + kx - 1],
// which output (do, xo) reads at v = xo - do - kd + 1. Staged in shared memory a chunk of do at a time, they make an
// output three reads of shared memory instead of nine. The last column's kx = 2 tap is the padding, so that column
// reads the sum over kx = 0 and 1.
template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kThreads)
    gather_taps_stride1_kernel(const acc_t* __restrict__ taps, scalar_t* __restrict__ out, Dims s, bool mask_left) {
  constexpr int kSpan = kThreads + kChunk + 1;  // v from x0 - do1 to x0 + kThreads - do0
  __shared__ acc_t right_sums[2][3][kSpan];     // [over kx 0-2 | over kx 0-1][kd][v - v0]
  const RowColumn at = row_column(s);
  const int xo = at.column, x0 = xo - int(threadIdx.x);
  const bool in_row = xo < s.W;
  acc_t left[3][3];
  const acc_t* right[3][3];
#pragma unroll
  for (int kd = 0; kd < 3; ++kd) {
#pragma unroll
    for (int kx = 0; kx < 3; ++kx) {
      const int x = xo + kx - 1;
      left[kd][kx] = in_row && x >= 0 && x < s.W ? taps[tap_row(at.b, 0, kd, kx, at.f, at.yo, s) + x] : acc_t(0);
      right[kd][kx] = taps + tap_row(at.b, 1, kd, kx, at.f, at.yo, s);
    }
  }
  const int sums = xo == s.W - 1 ? 1 : 0;
  const int64_t out_plane = int64_t(s.H_out) * s.W_out;
  scalar_t* out_column = out + (at.b * s.F + s.f0 + at.f) * s.D_out * out_plane + int64_t(at.yo) * s.W_out + xo;
  for (int do0 = 0; do0 < s.D; do0 += kChunk) {
    const int do1 = min(do0 + kChunk, s.D), v0 = x0 - do1;
    __syncthreads();  // the chunk before is read
    for (int i = threadIdx.x; i < kSpan; i += kThreads) {
      const int v = v0 + i;
#pragma unroll
      for (int kd = 0; kd < 3; ++kd) {
        acc_t first_two = 0, third = 0;
#pragma unroll
        for (int kx = 0; kx < 3; ++kx) {
          const int u = v + kx - 1;  // the right tap's column x' - d: zero where x' < d
          if (u < 0 || u >= s.W) continue;
          if (kx < 2) {
            first_two += right[kd][kx][u];
          } else {
            third = right[kd][kx][u];
          }
        }
        right_sums[0][kd][i] = first_two + third;
        right_sums[1][kd][i] = first_two;
      }
    }
    __syncthreads();
    if (!in_row) continue;
    for (int dout = do0; dout < do1; ++dout) {
      acc_t acc = 0;
#pragma unroll
      for (int kd = 0; kd < 3; ++kd) {
        const int d = dout + kd - 1;
        if (d < 0 || d >= s.D) continue;
        acc += right_sums[sums][kd][xo - dout - kd + 1 - v0];
#pragma unroll
        for (int kx = 0; kx < 3; ++kx) {
          if (!mask_left || xo + kx >= dout + kd) acc += left[kd][kx];  // x' >= d
        }
      }
      out_column[int64_t(dout) * out_plane] = static_cast<scalar_t>(acc);
    }
  }
}

// The nine left and nine right tap gradients of tap column x of the block's row.
template <typename acc_t>
__device__ __forceinline__ void store_tap_gradients(
    acc_t* grad_taps, const acc_t (&left)[3][3], const acc_t (&right)[3][3], const RowColumn& at, int x,
    const Dims& s) {
#pragma unroll
  for (int kd = 0; kd < 3; ++kd) {
#pragma unroll
    for (int kx = 0; kx < 3; ++kx) {
      grad_taps[tap_row(at.b, 0, kd, kx, at.f, at.yo, s) + x] = left[kd][kx];
      grad_taps[tap_row(at.b, 1, kd, kx, at.f, at.yo, s) + x] = right[kd][kx];
    }
  }
}

// The output column that reads tap column x through kx: stride * xo + kx - 1 = x, or -1.
__device__ __forceinline__ int reading_column(int x, int kx, const Dims& s) {
  const int shifted = x - kx + 1;
  if (shifted < 0 || shifted % s.stride) return -1;
  const int xo = shifted / s.stride;
  return xo < s.W_out ? xo : -1;
}

// One thread per tap column x of a (b, f, yo) row: the nine left and nine right tap gradients at x, each a sum over
// do of the output gradient elements that read it (a gather, no atomics). The left taps are read at x, the right
// taps at u = x - d, so one pass over do fills both.
template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kThreads)
    gather_grad_kernel(const scalar_t* __restrict__ grad, acc_t* __restrict__ grad_taps, Dims s, bool mask_left) {
  const RowColumn at = row_column(s);
  const int x = at.column;
  if (x >= s.W) return;
  const int64_t out_plane = int64_t(s.H_out) * s.W_out;
  const scalar_t* g = grad + (at.b * s.F + s.f0 + at.f) * s.D_out * out_plane + int64_t(at.yo) * s.W_out;
  int left_column[3];
#pragma unroll
  for (int kx = 0; kx < 3; ++kx) left_column[kx] = reading_column(x, kx, s);
  acc_t left[3][3] = {}, right[3][3] = {};
  for (int dout = 0; dout < s.D_out; ++dout) {
    const scalar_t* g_plane = g + dout * out_plane;
#pragma unroll
    for (int kd = 0; kd < 3; ++kd) {
      const int d = tap_disparity(dout, kd, s);
      if (d < 0) continue;
#pragma unroll
      for (int kx = 0; kx < 3; ++kx) {
        if ((!mask_left || x >= d) && left_column[kx] >= 0) left[kd][kx] += acc_t(g_plane[left_column[kx]]);
        if (x + d < s.W) {  // right column x is read at x + d
          const int xo = reading_column(x + d, kx, s);
          if (xo >= 0) right[kd][kx] += acc_t(g_plane[xo]);
        }
      }
    }
  }
  store_tap_gradients(grad_taps, left, right, at, x, s);
}

// Stride 1: a chunk of rows of the output gradient is staged in shared memory twice, as the columns x - 1 .. x + 1
// that the left taps at x read at every do, and along the diagonal x + do - 2 .. x + do + 2 that the right taps
// read, so that the sums read eight values of shared memory a do instead of eighteen of global memory.
template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kThreads) gather_grad_stride1_kernel(
    const scalar_t* __restrict__ grad, acc_t* __restrict__ grad_taps, Dims s, bool mask_left) {
  constexpr int kColumnSpan = kThreads + 2;    // columns x0 - 1 .. x0 + kThreads
  constexpr int kDiagonalSpan = kThreads + 4;  // columns x0 + do - 2 .. x0 + kThreads + do + 1 of row do
  __shared__ acc_t columns[kChunk][kColumnSpan];
  __shared__ acc_t diagonal[kChunk][kDiagonalSpan];
  const RowColumn at = row_column(s);
  const int x = at.column, x0 = x - int(threadIdx.x);
  const int64_t out_plane = int64_t(s.H_out) * s.W_out;
  const scalar_t* g = grad + (at.b * s.F + s.f0 + at.f) * s.D_out * out_plane + int64_t(at.yo) * s.W_out;
  acc_t left[3][3] = {}, right[3][3] = {};
  for (int do0 = 0; do0 < s.D; do0 += kChunk) {
    const int rows = min(kChunk, s.D - do0);
    __syncthreads();  // the chunk before is read
    for (int i = threadIdx.x; i < rows * kColumnSpan; i += kThreads) {
      const int r = i / kColumnSpan, c = x0 - 1 + i % kColumnSpan;
      columns[r][c - x0 + 1] = c >= 0 && c < s.W ? acc_t(g[(do0 + r) * out_plane + c]) : acc_t(0);
    }
    for (int i = threadIdx.x; i < rows * kDiagonalSpan; i += kThreads) {
      const int r = i / kDiagonalSpan, c = x0 + do0 + r - 2 + i % kDiagonalSpan;
      diagonal[r][c - x0 - do0 - r + 2] = c >= 0 && c < s.W ? acc_t(g[(do0 + r) * out_plane + c]) : acc_t(0);
    }
    __syncthreads();
    if (x >= s.W) continue;
    for (int r = 0; r < rows; ++r) {
      const int dout = do0 + r;
      acc_t column[3], along[5];  // column x - kx + 1; column x + d - kx + 1 = x + do + (kd - kx)
#pragma unroll
      for (int kx = 0; kx < 3; ++kx) column[kx] = columns[r][x - x0 - kx + 2];
#pragma unroll
      for (int e = 0; e < 5; ++e) along[e] = diagonal[r][x - x0 + e];
#pragma unroll
      for (int kd = 0; kd < 3; ++kd) {
        const int d = tap_disparity(dout, kd, s);
        if (d < 0) continue;
        const bool reads_left = !mask_left || x >= d, reads_right = x + d < s.W;
#pragma unroll
        for (int kx = 0; kx < 3; ++kx) {
          if (reads_left) left[kd][kx] += column[kx];
          if (reads_right) right[kd][kx] += along[kd - kx + 2];
        }
      }
    }
  }
  if (x >= s.W) return;
  store_tap_gradients(grad_taps, left, right, at, x, s);
}

at::Tensor concat_volume_conv3d_forward_kernel(
    const at::Tensor& left, const at::Tensor& right, const at::Tensor& weight, int64_t max_disp, int64_t stride,
    bool mask_left) {
  return concat_volume_conv3d_forward(
      left, right, weight, max_disp, stride, mask_left, c10::DeviceType::CUDA,
      [](const at::Tensor& taps, at::Tensor& out, const ConcatConvShape& shape, const ConcatConvChunk& chunk,
         bool mask) {
        const c10::cuda::CUDAGuard device_guard(out.device());  // set after the checks, which name a CPU tensor
        const Dims s = device_dims(shape, chunk, shape.W_out);
        const int blocks = int(shape.B * chunk.count * shape.H_out * s.column_tiles);
        const auto stream = c10::cuda::getCurrentCUDAStream();
        AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, out.scalar_type(), "concat_volume_conv3d_cuda", [&] {
          using acc_t = at::opmath_type<scalar_t>;
          const auto kernel =
              s.stride == 1 ? gather_taps_stride1_kernel<scalar_t, acc_t> : gather_taps_kernel<scalar_t, acc_t>;
          kernel<<<blocks, kThreads, 0, stream>>>(taps.const_data_ptr<acc_t>(), out.data_ptr<scalar_t>(), s, mask);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        });
      });
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> concat_volume_conv3d_backward_kernel(
    const at::Tensor& grad, const at::Tensor& left, const at::Tensor& right, const at::Tensor& weight, int64_t max_disp,
    int64_t stride, bool mask_left) {
  return concat_volume_conv3d_backward(
      grad, left, right, weight, max_disp, stride, mask_left, c10::DeviceType::CUDA,
      [](const at::Tensor& g, at::Tensor& grad_taps, const ConcatConvShape& shape, const ConcatConvChunk& chunk,
         bool mask) {
        const c10::cuda::CUDAGuard device_guard(g.device());
        const Dims s = device_dims(shape, chunk, shape.W);
        const int blocks = int(shape.B * chunk.count * shape.H_out * s.column_tiles);
        const auto stream = c10::cuda::getCurrentCUDAStream();
        AT_DISPATCH_FLOATING_TYPES_AND2(
            at::kHalf, at::kBFloat16, g.scalar_type(), "concat_volume_conv3d_backward_cuda", [&] {
              using acc_t = at::opmath_type<scalar_t>;
              const auto kernel =
                  s.stride == 1 ? gather_grad_stride1_kernel<scalar_t, acc_t> : gather_grad_kernel<scalar_t, acc_t>;
              kernel<<<blocks, kThreads, 0, stream>>>(
                  g.const_data_ptr<scalar_t>(), grad_taps.data_ptr<acc_t>(), s, mask);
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
