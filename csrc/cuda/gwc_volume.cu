#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <cuda_pipeline_primitives.h>
#include <torch/library.h>

#include <algorithm>
#include <limits>
#include <type_traits>

#include "../checks.h"
#include "pack.cuh"

namespace msdc_ext {
namespace {

// Shared tiles are stored quad by quad: column u of row r at (u / 4) * stride + 4 * r + u % 4.
// All lanes of a warp read the same row and offset of consecutive quads, and each address is a
// per-thread base plus a compile-time offset (a runtime row stride would cost a register per
// address). Two strides:
//  - kOddQuadStride = 4 * rows + 1, for tiles read one column at a time: the stride is odd, so
//    32 lanes hit 32 distinct banks;
//  - kAlignedQuadStride = 4 * rows + 4, for tiles read a quad at a time (QuadRow::quad): quads
//    are 16-byte aligned in fp32, so one 128-bit access moves four columns, and the stride is an
//    odd number of 16-byte bank groups, so the eight lanes of each phase of that access hit
//    distinct banks. Those tiles are also staged a pack, not an element, per copy.
template <int rows>
constexpr int kOddQuadStride = 4 * rows + 1;
template <int rows>
constexpr int kAlignedQuadStride = 4 * rows + 4;

template <typename T, int kStride>
struct QuadRow {
  static constexpr bool kAligned = kStride % 4 == 0;
  T* values;  // the tile + 4 * row
  __device__ __forceinline__ T& at(int quad, int k) const {
    return values[quad * kStride + ((k >> 2) * kStride + (k & 3))];
  }
  __device__ __forceinline__ T& operator[](int u) const { return at(u >> 2, u & 3); }
  // columns 4 * q .. 4 * q + 3 in one access
  __device__ __forceinline__ Pack<T, 4> quad(int q) const {
    static_assert(kAligned, "quad access needs the aligned layout");
    return *reinterpret_cast<const Pack<T, 4>*>(values + q * kStride);
  }
  __device__ __forceinline__ void store_quad(int q, const Pack<T, 4>& pack) const {
    static_assert(kAligned, "quad access needs the aligned layout");
    *reinterpret_cast<Pack<T, 4>*>(values + q * kStride) = pack;
  }
  // columns 4 * q + offset .. 4 * q + offset + 3 (offset >= 0, a constant once unrolled): one
  // access where they are a quad, two otherwise
  __device__ __forceinline__ Pack<T, 4> columns(int q, int offset) const {
    const Pack<T, 4> first = quad(q + offset / 4);
    if (offset % 4 == 0) return first;
    const Pack<T, 4> second = quad(q + offset / 4 + 1);
    Pack<T, 4> out;
#pragma unroll
    for (int i = 0; i < 4; ++i) out.v[i] = i + offset % 4 < 4 ? first.v[i + offset % 4] : second.v[i + offset % 4 - 4];
    return out;
  }
};

// Copies columns [first, first + length) of `rows` global rows into shared rows, 0 outside
// [0, W) and in rows whose source is null. first, length and W are multiples of N, so a pack
// lies wholly inside or outside a row. Each thread loads a batch of packs before it stores
// any: one round trip to DRAM per batch, not per pack.
template <typename scalar_t, int N, int kBatch, typename acc_t, typename Source, typename Destination>
__device__ __forceinline__ void stage_rows(
    int rows, int first, int length, int W, const Source& source, const Destination& destination) {
  const int packs_per_row = length / N, packs = rows * packs_per_row;
  for (int base = threadIdx.x; base < packs; base += kBatch * blockDim.x) {
    Pack<scalar_t, N> batch[kBatch];
#pragma unroll
    for (int j = 0; j < kBatch; ++j) {
      const int e = base + j * blockDim.x;
      const int column = first + e % packs_per_row * N;
      const scalar_t* row = e < packs ? source(e / packs_per_row) : nullptr;
      if (row != nullptr && column >= 0 && column < W) {
        batch[j] = load_pack<scalar_t, N>(row + column);
      } else {
#pragma unroll
        for (int i = 0; i < N; ++i) batch[j].v[i] = scalar_t(0);
      }
    }
#pragma unroll
    for (int j = 0; j < kBatch; ++j) {
      const int e = base + j * blockDim.x;
      if (e >= packs) break;
      const auto dst = destination(e / packs_per_row);
      const int u = e % packs_per_row * N;
      if constexpr (decltype(dst)::kAligned && N % 4 == 0) {
#pragma unroll
        for (int i0 = 0; i0 < N; i0 += 4) {
          Pack<acc_t, 4> quad;
#pragma unroll
          for (int i = 0; i < 4; ++i) quad.v[i] = acc_t(batch[j].v[i0 + i]);
          dst.store_quad((u + i0) / 4, quad);
        }
      } else {
#pragma unroll
        for (int i = 0; i < N; ++i) dst[u + i] = acc_t(batch[j].v[i]);
      }
    }
  }
}

// The same copy without a round trip through registers, for tiles kept in the input type:
// cp.async (sm_80+) moves each element straight to shared memory and the thread goes on, so a
// block can have a whole chunk in flight while it sums the previous one. A pack (16 bytes at most)
// is one copy into an aligned tile; in the odd-stride layout its destination is 16-byte aligned in
// one quad of four only, hence element-wise copies there. Only the columns inside [0, W) are
// copied; zero_tile_margins zeroes the others once per tile. Null rows get zeros. The caller
// commits the group and waits for it (commit_staged, wait_staged).
template <typename scalar_t, int N, typename Source, typename Destination>
__device__ __forceinline__ void stage_rows_async(
    int rows, int first, int length, int W, const Source& source, const Destination& destination) {
  static_assert(N <= 4, "a pack must lie within one quad of the tile");
  const int begin = max(first, 0), end = min(first + length, W);
  if (begin >= end) return;
  // (row, pack) of this thread's packs, stepped without a division per pack
  const int packs_per_row = (end - begin) / N;
  const int row_step = blockDim.x / packs_per_row, pack_step = blockDim.x % packs_per_row;
  int row = threadIdx.x / packs_per_row, pack = threadIdx.x % packs_per_row;
  while (row < rows) {
    const scalar_t* src = source(row);
    const int column = begin + pack * N;
    scalar_t* const dst = &destination(row)[column - first];
    if (src != nullptr) {
      if constexpr (decltype(destination(row))::kAligned) {
        __pipeline_memcpy_async(dst, src + column, N * sizeof(scalar_t));
      } else {
#pragma unroll
        for (int i = 0; i < N; ++i) __pipeline_memcpy_async(dst + i, src + column + i, sizeof(scalar_t));
      }
    } else {
#pragma unroll
      for (int i = 0; i < N; ++i) dst[i] = scalar_t(0);
    }
    pack += pack_step;
    row += row_step;
    if (pack >= packs_per_row) {
      pack -= packs_per_row;
      ++row;
    }
  }
}

// Tiles of fp32 and fp64 inputs stage asynchronously; 16-bit inputs are widened to fp32 on the
// way, which cp.async cannot do, so they stage through registers and complete at once.
template <typename scalar_t>
constexpr bool kStagesAsync = std::is_same_v<scalar_t, at::opmath_type<scalar_t>>;

template <typename scalar_t, int N, typename Source, typename Destination>
__device__ __forceinline__ void stage_rows_any(
    int rows, int first, int length, int W, const Source& source, const Destination& destination) {
  if constexpr (kStagesAsync<scalar_t>) {
    stage_rows_async<scalar_t, N>(rows, first, length, W, source, destination);
  } else {
    stage_rows<scalar_t, N, 4, at::opmath_type<scalar_t>>(rows, first, length, W, source, destination);
  }
}

// Before a tile's first stage_rows_any: zeroes its columns outside [0, W), which the asynchronous
// copy leaves alone (stage_rows writes them itself). Those are the packs before column 0 and
// those from column W on.
template <typename scalar_t, int N, typename Destination>
__device__ __forceinline__ void zero_tile_margins(
    int rows, int first, int length, int W, const Destination& destination) {
  if constexpr (kStagesAsync<scalar_t>) {
    const int packs = length / N;
    const int before = min(packs, max(0, -first) / N);
    const int after = min(packs - before, max(0, first + length - W) / N);
    const int per_row = before + after;
    for (int e = threadIdx.x; e < rows * per_row; e += blockDim.x) {
      const int j = e % per_row;
      const int pack = j < before ? j : packs - after + (j - before);
      const auto dst = destination(e / per_row);
#pragma unroll
      for (int i = 0; i < N; ++i) dst[pack * N + i] = scalar_t(0);
    }
  }
}

// Ends a group of asynchronous stagings; wait_staged waits until this thread's groups have landed,
// all but the last one if keep_last_pending (the prefetch of the next chunk).
template <typename scalar_t>
__device__ __forceinline__ void commit_staged() {
  if constexpr (kStagesAsync<scalar_t>) __pipeline_commit();
}

template <typename scalar_t>
__device__ __forceinline__ void wait_staged(bool keep_last_pending) {
  if constexpr (kStagesAsync<scalar_t>) {
    if (keep_last_pending) {
      __pipeline_wait_prior(1);
    } else {
      __pipeline_wait_prior(0);
    }
  }
}

// Where block (or warp) `index` lies in a [B, G, H, tiles_per_row, inner] grid (inner: disparity
// blocks in the forward, channel chunks in the backward). The blocks of one row (b, g, h) are
// adjacent, so the rows they share are re-read from L2. Index stays blockIdx.x's unsigned int
// where it can: 64-bit division made the forward 6-8 % slower at GwcNet's shape (H200).
struct GridPosition {
  int inner, tile, h, g;
  int64_t bg, b;  // bg = b * G + g
};

template <typename Index>
__device__ __forceinline__ GridPosition grid_position(Index index, int inner_blocks, int tiles_per_row, int G, int H) {
  GridPosition p;
  p.inner = index % inner_blocks;
  p.tile = index / inner_blocks % tiles_per_row;
  const int64_t row = index / (int64_t(inner_blocks) * tiles_per_row);  // (b * G + g) * H + h
  p.h = row % H;
  p.bg = row / H;
  p.g = p.bg % G;
  p.b = p.bg / G;
  return p;
}

// Staged forward. A block owns 128 columns of one output row (b, g, h) and up to 64
// disparities; it stages 8 channels of left[w] and right[w - d] at a time in shared memory, and
// each thread sums 4 pixels x 8 disparities over the group's channels, so the volume (the
// dominant traffic) is written once in whole packs.
constexpr int kForwardTile = 32 * 4;
constexpr int kForwardDisparities = 8;        // per thread
constexpr int kForwardBlockDisparities = 64;  // per block: 8 warps of threads
constexpr int kForwardChannels = 8;           // staged at a time

template <typename scalar_t, int N>
__global__ void gwc_volume_forward_cuda_kernel(
    const scalar_t* __restrict__ left, const scalar_t* __restrict__ right, scalar_t* __restrict__ out, int C, int G,
    int D, int H, int W, int tiles_per_row, int disparity_blocks) {
  using acc_t = at::opmath_type<scalar_t>;
  constexpr int P = 4, J = kForwardDisparities, T = kForwardTile;
  constexpr int right_span = T + kForwardBlockDisparities;  // right[w0 - d_first - 64 ..) to w0 - d_first + T
  const auto block = grid_position(blockIdx.x, disparity_blocks, tiles_per_row, G, H);
  const int d_first = block.inner * kForwardBlockDisparities, w0 = block.tile * T, h = block.h, g = block.g;
  const int64_t bg = block.bg, b = block.b;
  const int group_channels = C / G;
  const int64_t plane_size = int64_t(H) * W;
  const int64_t feature_row = ((b * C + int64_t(g) * group_channels) * H + h) * W;

  constexpr int stride = kAlignedQuadStride<kForwardChannels>;
  __shared__ alignas(Pack<acc_t, 4>) acc_t staged_left_values[T / 4 * stride];
  __shared__ alignas(Pack<acc_t, 4>) acc_t staged_right_values[right_span / 4 * stride];
  auto staged_left = [&](int k) { return QuadRow<acc_t, stride>{staged_left_values + 4 * k}; };  // left[w0 + u]
  auto staged_right = [&](int k) {  // right[w0 - d_first - 64 + v]
    return QuadRow<acc_t, stride>{staged_right_values + 4 * k};
  };
  const int quad = threadIdx.x % 32;                  // pixels w0 + 4 * quad + i
  const int d_tile = d_first + threadIdx.x / 32 * J;  // disparities d_tile + j
  // right[w - d] with w = w0 + 4q + i, d = d_tile + j sits at v = 4 * right_quad + i - j
  const int right_quad = quad + (kForwardBlockDisparities - (d_tile - d_first)) / 4;
  static_assert(J % 4 == 0, "the right window is whole quads");
  acc_t acc[J][P];
#pragma unroll
  for (int j = 0; j < J; ++j)
#pragma unroll
    for (int i = 0; i < P; ++i) acc[j][i] = acc_t(0);

  zero_tile_margins<scalar_t, N>(kForwardChannels, w0, T, W, staged_left);
  zero_tile_margins<scalar_t, N>(
      kForwardChannels, w0 - d_first - kForwardBlockDisparities, right_span, W, staged_right);
  for (int c0 = 0; c0 < group_channels; c0 += kForwardChannels) {
    __syncthreads();  // everyone is done with the previous channels
    const auto channel_row = [&](const scalar_t* features) {
      return [=](int k) { return c0 + k < group_channels ? features + feature_row + (c0 + k) * plane_size : nullptr; };
    };
    stage_rows_any<scalar_t, N>(kForwardChannels, w0, T, W, channel_row(left), staged_left);
    stage_rows_any<scalar_t, N>(
        kForwardChannels, w0 - d_first - kForwardBlockDisparities, right_span, W, channel_row(right), staged_right);
    commit_staged<scalar_t>();
    wait_staged<scalar_t>(false);
    __syncthreads();
    // one channel at a time: two in flight take 72 registers in fp32, and 3 blocks per SM instead of 4
#pragma unroll 1
    for (int k = 0; k < kForwardChannels; ++k) {
      // right_quads[n / 4].v[n % 4] = right[w0 + 4q + n - J - d_tile]: v = 4 * right_quad + n - J
      const Pack<acc_t, 4> left_quad = staged_left(k).quad(quad);
      Pack<acc_t, 4> right_quads[(P + J) / 4];
#pragma unroll
      for (int n = 0; n < (P + J) / 4; ++n) right_quads[n] = staged_right(k).quad(right_quad - J / 4 + n);
#pragma unroll
      for (int j = 0; j < J; ++j)
#pragma unroll
        for (int i = 0; i < P; ++i) acc[j][i] += left_quad.v[i] * right_quads[(i - j + J) / 4].v[(i - j + J) % 4];
    }
  }

  const acc_t inv = acc_t(1) / acc_t(group_channels);
  const int w = w0 + P * quad;
  constexpr int S = N < P ? N : P;  // store width: a pack of S lies wholly inside or outside the row
  scalar_t* dst = out + bg * D * plane_size + int64_t(h) * W;
#pragma unroll
  for (int j = 0; j < J; ++j) {
    const int d = d_tile + j;
    if (d >= D) break;
#pragma unroll
    for (int i0 = 0; i0 < P; i0 += S) {
      if (w + i0 >= W) break;
      Pack<scalar_t, S> pack;
      // w < d is 0 by definition, also where left is inf or NaN.
#pragma unroll
      for (int i = 0; i < S; ++i) pack.v[i] = w + i0 + i >= d ? scalar_t(acc[j][i0 + i] * inv) : scalar_t(0);
      store_pack<scalar_t, S>(dst + d * plane_size + w + i0, pack);
    }
  }
}

// Channels per thread in the backward: 2 x kChannelTile<N> x N accumulators and as many windows,
// kept near 64 registers of them so the kernel still runs 2 blocks per SM.
template <int N>
constexpr int kChannelTile = N >= 8 ? 2 : 4;

// The backward is the gather form of the adjoint; every sum over d runs in order: deterministic,
// no atomics.
//   grad_left[c, h, w]  = sum_d grad[g, d, h, w]     * right[c, h, w - d] / (C / G)
//   grad_right[c, h, x] = sum_d grad[g, d, h, x + d] * left[c, h, x + d]  / (C / G)
// The kernels keep, per thread, a register window per channel that slides with d: right[w - d]
// to the left, and left[x + d] to the right (the unstaged and staged kernels) or the partial sums
// of grad_right (the warp-row kernel), so each d costs one new value per channel and side.

// Unstaged backward, for rows wider than kWarpRowWidth whose staged tile would not fit in shared
// memory (max_disp above 1,008 in fp32 on sm_90): one thread per pack of N pixels and
// kChannelTile<N> channels, reading global memory.
template <typename scalar_t, int N>
__global__ void gwc_volume_backward_unstaged_kernel(
    const scalar_t* __restrict__ grad, const scalar_t* __restrict__ left, const scalar_t* __restrict__ right,
    scalar_t* __restrict__ grad_left, scalar_t* __restrict__ grad_right, int C, int G, int D, int H, int W,
    int64_t packs) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t index = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (index >= packs) return;
  const int group_channels = C / G;
  const int tiles_per_group = (group_channels + kChannelTile<N> - 1) / kChannelTile<N>;
  const auto at = row_position<N>(index, tiles_per_group, H, W);  // ((b * G + g) * tiles + tile) * H + h
  const int w0 = at.w0, h = at.h, tile = at.channel;
  const int64_t bg = at.batch;  // b * G + g
  const int g = bg % G;
  const int64_t b = bg / G;
  const int c0 = g * group_channels + tile * kChannelTile<N>;
  const int channels = min(kChannelTile<N>, g * group_channels + group_channels - c0);
  const int64_t plane_size = int64_t(H) * W;
  const scalar_t* grad_row = grad + bg * D * plane_size + int64_t(h) * W;
  const int64_t feature_row = ((b * C + c0) * H + h) * W;

  acc_t acc_left[kChannelTile<N>][N], acc_right[kChannelTile<N>][N];
  acc_t right_window[kChannelTile<N>][N];  // right[c, w0 + i - d]
  acc_t left_window[kChannelTile<N>][N];   // left[c, w0 + i + d]
#pragma unroll
  for (int k = 0; k < kChannelTile<N>; ++k) {
    const int64_t offset = feature_row + (k < channels ? k : 0) * plane_size;
#pragma unroll
    for (int i = 0; i < N; ++i) {
      acc_left[k][i] = acc_t(0);
      acc_right[k][i] = acc_t(0);
      right_window[k][i] = acc_t(right[offset + w0 + i]);
      left_window[k][i] = acc_t(left[offset + w0 + i]);
    }
  }
  for (int d = 0; d < D; ++d) {
    const scalar_t* g_d = grad_row + d * plane_size;
    const auto grad_pack = load_pack<scalar_t, N>(g_d + w0);
    acc_t grad_shifted[N];  // grad[g, d, h, w0 + i + d]
#pragma unroll
    for (int i = 0; i < N; ++i) grad_shifted[i] = w0 + i + d < W ? acc_t(g_d[w0 + i + d]) : acc_t(0);
#pragma unroll
    for (int k = 0; k < kChannelTile<N>; ++k) {
      if (k >= channels) break;
#pragma unroll
      for (int i = 0; i < N; ++i) {
        if (w0 + i >= d) acc_left[k][i] += acc_t(grad_pack.v[i]) * right_window[k][i];
        if (w0 + i + d < W) acc_right[k][i] += grad_shifted[i] * left_window[k][i];
      }
      const int64_t offset = feature_row + k * plane_size;
#pragma unroll
      for (int i = N - 1; i > 0; --i) right_window[k][i] = right_window[k][i - 1];
      right_window[k][0] = w0 - d - 1 >= 0 ? acc_t(right[offset + w0 - d - 1]) : acc_t(0);
#pragma unroll
      for (int i = 0; i < N - 1; ++i) left_window[k][i] = left_window[k][i + 1];
      left_window[k][N - 1] = w0 + N + d < W ? acc_t(left[offset + w0 + N + d]) : acc_t(0);
    }
  }
  const acc_t inv = acc_t(1) / acc_t(group_channels);
#pragma unroll
  for (int k = 0; k < kChannelTile<N>; ++k) {
    if (k >= channels) break;
    Pack<scalar_t, N> out_left, out_right;
#pragma unroll
    for (int i = 0; i < N; ++i) {
      out_left.v[i] = scalar_t(acc_left[k][i] * inv);
      out_right.v[i] = scalar_t(acc_right[k][i] * inv);
    }
    const int64_t offset = feature_row + k * plane_size + w0;
    store_pack<scalar_t, N>(grad_left + offset, out_left);
    store_pack<scalar_t, N>(grad_right + offset, out_right);
  }
}

// Backward for rows of at most kWarpRowWidth columns: one warp covers the row, a quad of pixels
// per lane, so each lane reads its quad of grad[d] once and feeds both sums with it, and no
// gradient tile is shared between lanes. d runs from D - 1 down to 0.
//  - grad_left: right[w - d] slides through a per-lane window, one shared-memory load per
//    channel and step, as in the other kernels;
//  - grad_right: the partial sums slide instead. The sum of x collects grad[d, x + d] * left[x + d]
//    in the lane that holds pixel x + d, then moves one pixel to the left (one shuffle per channel
//    and step), so that after d = 0 every lane holds the sums of its own pixels. The sums leaving
//    lane 0 are of x < 0, which do not exist; those lane 31 takes in are of pixels from 128 on,
//    which have no gradient.
// A warp takes kWarpRowChannels channels of one row (b, g, h). The warps of a block take the
// channel chunks of adjacent rows, so a gradient row that two of them read comes from cache the
// second time.
// The kernel is bound by memory latency, so the gradient rows come ahead of use through cp.async
// into a per-lane ring in shared memory: many rows in flight without a register each. At
// GwcNet's shape on an H200 that took the backward from 70 % of copy bandwidth (four rows in
// registers) to 82 %.
constexpr int kWarpRowPixels = 4;
constexpr int kWarpRowWidth = 32 * kWarpRowPixels;
constexpr int kWarpRowWarps = 4;     // per block
constexpr int kWarpRowPrefetch = 8;  // gradient rows in flight per lane
// __pipeline_wait_prior(n) waits for at most _CUDA_PIPELINE_MAX_STAGES pending groups, whatever n
static_assert(kWarpRowPrefetch - 1 <= _CUDA_PIPELINE_MAX_STAGES, "the ring is deeper than the wait allows");
template <typename acc_t>
constexpr int kWarpRowChannels = sizeof(acc_t) == 8 ? 2 : 4;  // fp64 takes twice the registers

// Pixels w .. w + 3 of a row in the accumulation type, 0 from column W on. W and w are multiples
// of N, so a pack lies wholly inside or outside the row.
template <typename scalar_t, int N>
__device__ __forceinline__ Pack<at::opmath_type<scalar_t>, kWarpRowPixels> load_pixel_quad(
    const scalar_t* row, int w, int W) {
  constexpr int P = kWarpRowPixels, S = N < P ? N : P;
  Pack<at::opmath_type<scalar_t>, P> quad;
#pragma unroll
  for (int i0 = 0; i0 < P; i0 += S) {
    Pack<scalar_t, S> pack;
#pragma unroll
    for (int i = 0; i < S; ++i) pack.v[i] = scalar_t(0);
    if (w + i0 < W) pack = load_pack<scalar_t, S>(row + w + i0);
#pragma unroll
    for (int i = 0; i < S; ++i) quad.v[i0 + i] = pack.v[i];
  }
  return quad;
}

// Starts the copy of S elements from global to shared memory. cp.async moves 4, 8 or 16 bytes;
// a 2-byte piece (16-bit rows with odd alignment) goes through a register and lands at once.
template <typename scalar_t, int S>
__device__ __forceinline__ void copy_async(scalar_t* dst, const scalar_t* src) {
  if constexpr (S * sizeof(scalar_t) >= 4) {
    __pipeline_memcpy_async(dst, src, S * sizeof(scalar_t));
  } else {
    store_pack<scalar_t, S>(dst, load_pack<scalar_t, S>(src));
  }
}

template <typename scalar_t, int N>
__global__ void __launch_bounds__(32 * kWarpRowWarps, 5) gwc_volume_backward_warp_row_kernel(
    const scalar_t* __restrict__ grad, const scalar_t* __restrict__ left, const scalar_t* __restrict__ right,
    scalar_t* __restrict__ grad_left, scalar_t* __restrict__ grad_right, int C, int G, int D, int H, int W,
    int chunks_per_group, int64_t warps) {
  using acc_t = at::opmath_type<scalar_t>;
  constexpr int P = kWarpRowPixels, K = kWarpRowChannels<acc_t>, stride = kOddQuadStride<K>;
  constexpr int R = kWarpRowPrefetch;
  __shared__ acc_t staged_right_values[kWarpRowWarps][kWarpRowWidth / 4 * stride];
  __shared__ alignas(sizeof(scalar_t) * P) scalar_t grad_ring_values[kWarpRowWarps][R][kWarpRowWidth];
  const int warp_in_block = threadIdx.x / 32, lane = threadIdx.x % 32;
  const int64_t warp = int64_t(blockIdx.x) * kWarpRowWarps + warp_in_block;
  if (warp >= warps) return;  // the whole warp: nothing below syncs more than a warp
  const auto at = grid_position(warp, chunks_per_group, 1, G, H);
  const int group_channels = C / G;
  const int c0 = at.g * group_channels + at.inner * K;
  const int channels = min(K, group_channels - at.inner * K);
  const int64_t plane_size = int64_t(H) * W;
  const int64_t feature_row = ((at.b * C + c0) * H + at.h) * W;
  const scalar_t* grad_row = grad + at.bg * D * plane_size + int64_t(at.h) * W;
  const int w = P * lane;           // this lane's pixels: w + i
  auto staged_right = [&](int k) {  // right[c0 + k, h, u]
    return QuadRow<acc_t, stride>{staged_right_values[warp_in_block] + 4 * k};
  };

  acc_t left_own[K][P], window[K][P], acc_left[K][P], acc_right[K][P];
#pragma unroll
  for (int k = 0; k < K; ++k) {
    Pack<acc_t, P> left_quad{}, right_quad{};
    if (k < channels) {
      left_quad = load_pixel_quad<scalar_t, N>(left + feature_row + k * plane_size, w, W);
      right_quad = load_pixel_quad<scalar_t, N>(right + feature_row + k * plane_size, w, W);
    }
#pragma unroll
    for (int i = 0; i < P; ++i) {
      left_own[k][i] = left_quad.v[i];
      staged_right(k).at(lane, i) = right_quad.v[i];
      acc_left[k][i] = acc_t(0);
      acc_right[k][i] = acc_t(0);
    }
  }
  __syncwarp();
  // d = D - 1: window[k][i] = right[w + i - d], 0 left of the row (w < d)
#pragma unroll
  for (int k = 0; k < K; ++k)
#pragma unroll
    for (int i = 0; i < P; ++i) {
      const int column = w + i - (D - 1);
      window[k][i] = column >= 0 ? staged_right(k)[column] : acc_t(0);
    }

  const auto accumulate = [&](const Pack<acc_t, P>& gradient) {
#pragma unroll
    for (int k = 0; k < K; ++k)
#pragma unroll
      for (int i = 0; i < P; ++i) {
        acc_left[k][i] += gradient.v[i] * window[k][i];
        acc_right[k][i] += gradient.v[i] * left_own[k][i];
      }
  };
  // from step d + 1 to step d: acc_right[k][i] becomes the sum of x = w + i - d, window[k][i] right[w + i - d]
  const auto slide = [&](int d) {
    const int column = w + P - 1 - d;
#pragma unroll
    for (int k = 0; k < K; ++k) {
      const acc_t incoming = __shfl_down_sync(0xffffffffu, acc_right[k][0], 1);
#pragma unroll
      for (int i = 0; i < P - 1; ++i) {
        acc_right[k][i] = acc_right[k][i + 1];
        window[k][i] = window[k][i + 1];
      }
      acc_right[k][P - 1] = lane < 31 ? incoming : acc_t(0);
      window[k][P - 1] = column >= 0 ? staged_right(k)[column] : acc_t(0);
    }
  };
  // Slot s % R of the ring holds this lane's quad of grad[D - 1 - s] for step s. Only this lane
  // writes and reads its quads, so waiting for its own copies is enough. Columns from W on are
  // never copied and stay 0.
  constexpr int S = N < P ? N : P;  // copy and store width: a pack of S lies wholly inside or outside the row
  scalar_t* const ring = &grad_ring_values[warp_in_block][0][w];
#pragma unroll
  for (int j = 0; j < R; ++j)
#pragma unroll
    for (int i = 0; i < P; ++i)
      if (w + i >= W) ring[j * kWarpRowWidth + i] = scalar_t(0);
  const scalar_t* next_source = grad_row + int64_t(D - 1) * plane_size + w;  // grad[d] of the next fetch
  const auto fetch = [&](int s) {  // one commit group per step, empty past the last one
    if (s < D) {
      scalar_t* const slot = ring + (s % R) * kWarpRowWidth;
#pragma unroll
      for (int i0 = 0; i0 < P; i0 += S)
        if (w + i0 < W) copy_async<scalar_t, S>(slot + i0, next_source + i0);
      next_source -= plane_size;
    }
    __pipeline_commit();
  };
#pragma unroll
  for (int s = 0; s < R; ++s) fetch(s);
  const auto consume = [&](int s) {
    __pipeline_wait_prior(R - 1);  // the group of step s has landed
    const auto quad = load_pack<scalar_t, P>(ring + (s % R) * kWarpRowWidth);
    Pack<acc_t, P> gradient;
#pragma unroll
    for (int i = 0; i < P; ++i) gradient.v[i] = quad.v[i];
    accumulate(gradient);
    fetch(s + R);  // into the slot just read
  };
  // step 0 (d = D - 1) starts the window and the sums; every later step slides first
  consume(0);
  const auto step = [&](int s) {
    slide(D - 1 - s);
    consume(s);
  };
  // groups of P steps, then the rest: after P slides the window and the sums are back in the
  // same registers, so a group needs no moves (a break inside the group would cost ~40 more)
  int s0 = 1;
  for (; s0 + P <= D; s0 += P) {
#pragma unroll
    for (int j = 0; j < P; ++j) step(s0 + j);
  }
#pragma unroll
  for (int j = 0; j < P - 1; ++j) {
    if (s0 + j < D) step(s0 + j);
  }

  const acc_t inv = acc_t(1) / acc_t(group_channels);
#pragma unroll
  for (int k = 0; k < K; ++k) {
    if (k >= channels) break;
#pragma unroll
    for (int i0 = 0; i0 < P; i0 += S) {
      if (w + i0 >= W) break;
      Pack<scalar_t, S> out_left, out_right;
#pragma unroll
      for (int i = 0; i < S; ++i) {
        out_left.v[i] = scalar_t(acc_left[k][i0 + i] * inv);
        out_right.v[i] = scalar_t(acc_right[k][i0 + i] * inv);
      }
      const int64_t offset = feature_row + k * plane_size + w + i0;
      store_pack<scalar_t, S>(grad_left + offset, out_left);
      store_pack<scalar_t, S>(grad_right + offset, out_right);
    }
  }
}

// Staged backward. A block owns a tile of T columns of one row (b, g, h) and kStagedChannels
// channels of group g. It stages in shared memory those channels' right[w - d] and left[x + d]
// once, and the gradient rows kStagedRows disparities at a time into two buffers: the next chunk
// is on its way while the current one is summed. Each gradient value comes from DRAM once and
// feeds both sums. The first half of the threads sums grad_left, the second grad_right; each
// thread takes 4 pixels x kThreadChannels channels.
constexpr int kStagedRows = 16;
constexpr int kStagedChannels = 8;
constexpr int kThreadChannels = 4;  // two warps share a quad of pixels: fewer registers, more warps
constexpr int kStagedPixels = 4;
constexpr int kStagedTileStep = 32 * kStagedPixels;  // tile widths are whole warps of pixels
constexpr int kStagedThreadsPerQuad = 2 * kStagedChannels / kThreadChannels;
constexpr int kStagedMaxWidth = 256;
constexpr int kStagedMaxThreads = kStagedMaxWidth / kStagedPixels * kStagedThreadsPerQuad;

// At most 128 registers (2 blocks of the widest tile per SM). ptxas takes 80 in fp32 and 111 in
// bf16 (nvcc 13.0); with register staging a cap of 80 (3 blocks) made it spill in every dtype.
template <typename scalar_t, int N>
__global__ void __launch_bounds__(kStagedMaxThreads, 2) gwc_volume_backward_staged_kernel(
    const scalar_t* __restrict__ grad, const scalar_t* __restrict__ left, const scalar_t* __restrict__ right,
    scalar_t* __restrict__ grad_left, scalar_t* __restrict__ grad_right, int C, int G, int D, int H, int W,
    int tile_width, int tiles_per_row, int chunks_per_group) {
  using acc_t = at::opmath_type<scalar_t>;
  constexpr int P = kStagedPixels, K = kThreadChannels;
  const auto block = grid_position(blockIdx.x, chunks_per_group, tiles_per_row, G, H);
  const int chunk = block.inner, tile = block.tile, h = block.h, g = block.g;
  const int64_t bg = block.bg, b = block.b;
  const int group_channels = C / G;
  const int c0 = g * group_channels + chunk * kStagedChannels;
  const int channels = min(kStagedChannels, group_channels - chunk * kStagedChannels);
  const int w0 = tile * tile_width;
  // halo = D rounded up to whole chunks: right[w - d] reaches back, left[x + d] and
  // grad[d, x + d] forward, by up to that many columns.
  const int halo = (D + kStagedRows - 1) / kStagedRows * kStagedRows;
  const int span = tile_width + halo;
  // the gradient rows are read a quad at a time, the feature rows one column at a time
  constexpr int feature_stride = kOddQuadStride<kStagedChannels>, grad_stride = kAlignedQuadStride<kStagedRows>;

  extern __shared__ __align__(32) unsigned char staged_bytes[];      // 32: a quad of fp64
  acc_t* const grad_tiles = reinterpret_cast<acc_t*>(staged_bytes);  // two buffers, chunk parity
  const int grad_tile_size = span / 4 * grad_stride;
  acc_t* const right_tile = grad_tiles + 2 * grad_tile_size;
  acc_t* const left_tile = right_tile + span / 4 * feature_stride;
  // channel k's staged rows: right[w0 - halo + v] and left[w0 + u]
  auto staged_right = [&](int k) { return QuadRow<acc_t, feature_stride>{right_tile + 4 * k}; };
  auto staged_left = [&](int k) { return QuadRow<acc_t, feature_stride>{left_tile + 4 * k}; };

  const int64_t plane_size = int64_t(H) * W;
  const int64_t feature_row = ((b * C + c0) * H + h) * W;
  const scalar_t* grad_row = grad + bg * D * plane_size + int64_t(h) * W;
  const auto channel_row = [&](const scalar_t* features) {
    return [=](int k) { return k < channels ? features + feature_row + k * plane_size : nullptr; };
  };
  // grad[d0 + t, w0 + u] into the buffer of chunk d0 / kStagedRows
  const auto stage_grad_chunk = [&](int d0) {
    acc_t* const buffer = grad_tiles + (d0 / kStagedRows % 2) * grad_tile_size;
    stage_rows_any<scalar_t, N>(
        kStagedRows, w0, span, W, [&](int t) { return d0 + t < D ? grad_row + int64_t(d0 + t) * plane_size : nullptr; },
        [&](int t) { return QuadRow<acc_t, grad_stride>{buffer + 4 * t}; });
  };
  zero_tile_margins<scalar_t, N>(kStagedChannels, w0 - halo, span, W, staged_right);
  zero_tile_margins<scalar_t, N>(kStagedChannels, w0, span, W, staged_left);
  for (int buffer = 0; buffer < 2; ++buffer) {
    zero_tile_margins<scalar_t, N>(kStagedRows, w0, span, W, [&](int t) {
      return QuadRow<acc_t, grad_stride>{grad_tiles + buffer * grad_tile_size + 4 * t};
    });
  }
  stage_rows_any<scalar_t, N>(kStagedChannels, w0 - halo, span, W, channel_row(right), staged_right);
  stage_rows_any<scalar_t, N>(kStagedChannels, w0, span, W, channel_row(left), staged_left);
  stage_grad_chunk(0);
  commit_staged<scalar_t>();

  const int side_threads = tile_width / P;  // threads per side and channel group
  const bool sums_left = int(threadIdx.x) < side_threads * (kStagedThreadsPerQuad / 2);
  const int k0 = threadIdx.x / side_threads % (kStagedThreadsPerQuad / 2) * K;  // channels k0 .. k0 + K
  const int quad = threadIdx.x % side_threads;  // this thread's pixels: w0 + 4 * quad + i
  acc_t acc[K][P], window[K][P];

  for (int d0 = 0; d0 < D; d0 += kStagedRows) {
    // The buffer of chunk d0 + kStagedRows last held chunk d0 - kStagedRows, which everyone is
    // done with (the barrier at the end of the previous iteration).
    const bool prefetch = d0 + kStagedRows < D;
    if (prefetch) {
      stage_grad_chunk(d0 + kStagedRows);
      commit_staged<scalar_t>();
    }
    wait_staged<scalar_t>(prefetch);
    __syncthreads();
    if (d0 == 0) {
#pragma unroll
      for (int k = 0; k < K; ++k) {
#pragma unroll
        for (int i = 0; i < P; ++i) {
          acc[k][i] = acc_t(0);
          // d = 0: right[w0 + 4q + i] sits at v = halo + 4q + i, left[w0 + 4q + i] at u = 4q + i
          window[k][i] = sums_left ? staged_right(k0 + k).at(quad + halo / 4, i) : staged_left(k0 + k).at(quad, i);
        }
      }
    }
    acc_t* const grad_tile = grad_tiles + (d0 / kStagedRows % 2) * grad_tile_size;
    auto staged_grad = [&](int t) { return QuadRow<acc_t, grad_stride>{grad_tile + 4 * t}; };  // grad[d0 + t, w0 + u]
    if (sums_left) {
      // d = d0 + t: grad[d, w] at u = 4q + i; the next right[w - d - 1] at v = halo + 4q - d - 1
      const int right_quad = quad + (halo - d0) / 4;
#pragma unroll
      for (int t = 0; t < kStagedRows; ++t) {
        const Pack<acc_t, P> gradient = staged_grad(t).quad(quad);
#pragma unroll
        for (int k = 0; k < K; ++k) {
#pragma unroll
          for (int i = 0; i < P; ++i) acc[k][i] += gradient.v[i] * window[k][i];
#pragma unroll
          for (int i = P - 1; i > 0; --i) window[k][i] = window[k][i - 1];
          window[k][0] = staged_right(k0 + k).at(right_quad, -t - 1);
        }
      }
    } else {
      // d = d0 + t: grad[d, x + d] at u = 4q + i + d; the next left[x + 4 + d] at u = 4q + 4 + d
      const int grad_quad = quad + d0 / 4;
#pragma unroll
      for (int t = 0; t < kStagedRows; ++t) {
        const Pack<acc_t, P> gradient = staged_grad(t).columns(grad_quad, t);
#pragma unroll
        for (int k = 0; k < K; ++k) {
#pragma unroll
          for (int i = 0; i < P; ++i) acc[k][i] += gradient.v[i] * window[k][i];
#pragma unroll
          for (int i = 0; i < P - 1; ++i) window[k][i] = window[k][i + 1];
          window[k][P - 1] = staged_left(k0 + k).at(grad_quad, P + t);
        }
      }
    }
    __syncthreads();  // everyone is done with this chunk's buffer before it is staged again
  }

  const acc_t inv = acc_t(1) / acc_t(group_channels);
  scalar_t* out = sums_left ? grad_left : grad_right;
  const int w = w0 + P * quad;
  constexpr int S = N < P ? N : P;  // store width: a pack of S lies wholly inside or outside the row
#pragma unroll
  for (int k = 0; k < K; ++k) {
    if (k0 + k >= channels) break;
#pragma unroll
    for (int i0 = 0; i0 < P; i0 += S) {
      if (w + i0 >= W) break;
      Pack<scalar_t, S> pack;
#pragma unroll
      for (int i = 0; i < S; ++i) pack.v[i] = scalar_t(acc[k][i0 + i] * inv);
      store_pack<scalar_t, S>(out + feature_row + (k0 + k) * plane_size + w + i0, pack);
    }
  }
}

void check_cuda_sizes(int64_t H, int64_t W, int64_t C, int64_t D) {
  constexpr int64_t int_max = std::numeric_limits<int>::max();
  TORCH_CHECK(
      H * W <= int_max && C <= int_max && D <= int_max,
      "gwc_volume on CUDA supports H * W, C and max_disp up to 2^31 - 1");
}

at::Tensor gwc_volume_forward_kernel(
    const at::Tensor& left_in, const at::Tensor& right_in, int64_t max_disp, int64_t groups) {
  check_gwc_volume_inputs(left_in, right_in, max_disp, groups);
  TORCH_CHECK(left_in.is_cuda(), "left must be a CUDA tensor for the CUDA kernel");
  const c10::cuda::CUDAGuard device_guard(left_in.device());
  const auto left = left_in.contiguous();
  const auto right = right_in.contiguous();
  const int64_t B = left.size(0), C = left.size(1), H = left.size(2), W = left.size(3);
  auto out = at::empty({B, groups, max_disp, H, W}, left.options());
  if (out.numel() == 0) return out;
  check_cuda_sizes(H, W, C, max_disp);
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, left.scalar_type(), "gwc_volume_cuda", [&] {
    const auto* l = left.const_data_ptr<scalar_t>();
    const auto* r = right.const_data_ptr<scalar_t>();
    auto* o = out.data_ptr<scalar_t>();
    with_pack_size<scalar_t>(W, {l, r, o}, [&](auto pack_size) {
      constexpr int N = decltype(pack_size)::value;
      const int64_t tiles_per_row = (W + kForwardTile - 1) / kForwardTile;
      const int64_t disparity_blocks = (max_disp + kForwardBlockDisparities - 1) / kForwardBlockDisparities;
      const int64_t blocks = B * groups * H * tiles_per_row * disparity_blocks;
      TORCH_CHECK(
          blocks <= std::numeric_limits<int>::max(), "gwc_volume on CUDA supports up to 2^31 - 1 rows x ",
          "tiles x disparity blocks, got ", blocks);
      // a single disparity block needs only the warps that have disparities
      const int64_t warps = std::min<int64_t>(
          (max_disp + kForwardDisparities - 1) / kForwardDisparities, kForwardBlockDisparities / kForwardDisparities);
      gwc_volume_forward_cuda_kernel<scalar_t, N>
          <<<blocks, warps * 32, 0, stream>>>(l, r, o, C, groups, max_disp, H, W, tiles_per_row, disparity_blocks);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return out;
}

constexpr int64_t kDefaultSharedBytes = 48 * 1024;  // above this a kernel must opt in

struct StagedTile {
  int width;  // 0: the staged kernel does not fit, use the unstaged one
  int64_t shared_bytes;
};

// The widest tile, up to the whole row and kStagedMaxWidth columns, whose staging fits in 48 KB;
// failing that the narrowest tile, if the device lets a block opt in to enough shared memory.
StagedTile staged_backward_tile(int64_t W, int64_t D, int64_t element_size, int device) {
  const int64_t halo = (D + kStagedRows - 1) / kStagedRows * kStagedRows;
  const auto bytes = [&](int64_t width) {
    return (width + halo) / 4 *
           (2 * kAlignedQuadStride<kStagedRows> + 2 * kOddQuadStride<kStagedChannels>)*element_size;
  };
  int64_t width = std::min<int64_t>((W + kStagedTileStep - 1) / kStagedTileStep, kStagedMaxWidth / kStagedTileStep) *
                  kStagedTileStep;
  while (width > kStagedTileStep && bytes(width) > kDefaultSharedBytes) width -= kStagedTileStep;
  if (bytes(width) > kDefaultSharedBytes) {
    int opt_in_bytes = 0;
    C10_CUDA_CHECK(cudaDeviceGetAttribute(&opt_in_bytes, cudaDevAttrMaxSharedMemoryPerBlockOptin, device));
    if (bytes(width) > opt_in_bytes) return {0, 0};
  }
  return {int(width), bytes(width)};
}

std::tuple<at::Tensor, at::Tensor> gwc_volume_backward_kernel(
    const at::Tensor& grad_in, const at::Tensor& left_in, const at::Tensor& right_in) {
  check_gwc_volume_grad(grad_in, left_in, right_in);
  TORCH_CHECK(grad_in.is_cuda(), "grad_volume must be a CUDA tensor for the CUDA kernel");
  const c10::cuda::CUDAGuard device_guard(grad_in.device());
  const auto grad = grad_in.contiguous();
  const auto left = left_in.contiguous();
  const auto right = right_in.contiguous();
  const int64_t B = left.size(0), C = left.size(1), H = left.size(2), W = left.size(3);
  const int64_t G = grad.size(1), D = grad.size(2);
  auto grad_left = at::empty_like(left, at::MemoryFormat::Contiguous);
  auto grad_right = at::empty_like(right, at::MemoryFormat::Contiguous);
  if (grad_left.numel() == 0) return {grad_left, grad_right};
  if (D == 0) return {grad_left.zero_(), grad_right.zero_()};
  check_cuda_sizes(H, W, C, D);
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, left.scalar_type(), "gwc_volume_backward_cuda", [&] {
    const auto* g = grad.const_data_ptr<scalar_t>();
    const auto* l = left.const_data_ptr<scalar_t>();
    const auto* r = right.const_data_ptr<scalar_t>();
    auto* gl = grad_left.data_ptr<scalar_t>();
    auto* gr = grad_right.data_ptr<scalar_t>();
    with_pack_size<scalar_t>(W, {g, l, r, gl, gr}, [&](auto pack_size) {
      constexpr int N = decltype(pack_size)::value;
      if (W <= kWarpRowWidth) {
        constexpr int K = kWarpRowChannels<at::opmath_type<scalar_t>>;
        const int64_t chunks_per_group = (C / G + K - 1) / K;
        const int64_t warps = B * G * H * chunks_per_group;
        const int64_t blocks = (warps + kWarpRowWarps - 1) / kWarpRowWarps;
        TORCH_CHECK(
            blocks <= std::numeric_limits<int>::max(), "gwc_volume backward on CUDA supports up to 2^31 - 1 ",
            "blocks of ", kWarpRowWarps, " rows x channel chunks, got ", blocks);
        gwc_volume_backward_warp_row_kernel<scalar_t, N>
            <<<blocks, 32 * kWarpRowWarps, 0, stream>>>(g, l, r, gl, gr, C, G, D, H, W, chunks_per_group, warps);
      } else if (
          const auto staged = staged_backward_tile(W, D, sizeof(at::opmath_type<scalar_t>), grad.get_device());
          staged.width > 0) {
        const auto kernel = gwc_volume_backward_staged_kernel<scalar_t, N>;
        if (staged.shared_bytes > kDefaultSharedBytes) {
          C10_CUDA_CHECK(
              cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, int(staged.shared_bytes)));
        }
        const int64_t tiles_per_row = (W + staged.width - 1) / staged.width;
        const int64_t chunks_per_group = (C / G + kStagedChannels - 1) / kStagedChannels;
        const int64_t blocks = B * G * H * tiles_per_row * chunks_per_group;
        TORCH_CHECK(
            blocks <= std::numeric_limits<int>::max(), "gwc_volume backward on CUDA supports up to 2^31 - 1 ",
            "rows x tiles x channel chunks, got ", blocks);
        kernel<<<blocks, staged.width / kStagedPixels * kStagedThreadsPerQuad, staged.shared_bytes, stream>>>(
            g, l, r, gl, gr, C, G, D, H, W, staged.width, tiles_per_row, chunks_per_group);
      } else {
        const int64_t tiles_per_group = (C / G + kChannelTile<N> - 1) / kChannelTile<N>;
        const int64_t packs = B * G * tiles_per_group * H * (W / N);
        gwc_volume_backward_unstaged_kernel<scalar_t, N>
            <<<(packs + kThreads - 1) / kThreads, kThreads, 0, stream>>>(g, l, r, gl, gr, C, G, D, H, W, packs);
      }
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return {grad_left, grad_right};
}

}  // namespace

TORCH_LIBRARY_IMPL(msdc_ext, CUDA, m) {
  m.impl("gwc_volume", &gwc_volume_forward_kernel);
  m.impl("_gwc_volume_backward", &gwc_volume_backward_kernel);
}

}  // namespace msdc_ext
