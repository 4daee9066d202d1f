// 16-byte vector access for the memory-bound kernels: one load or store instruction moves a
// pack of 16 / sizeof(T) elements, which is what reaches full bandwidth on Hopper.
#pragma once
#include <ATen/ATen.h>

#include <cstdint>
#include <initializer_list>
#include <type_traits>

namespace msdc_ext {

template <typename T, int N>
struct alignas(sizeof(T) * N) Pack {
  T v[N];
};

template <typename T>
constexpr int kPackSize = 16 / sizeof(T);

template <typename T, int N>
__device__ __forceinline__ Pack<T, N> load_pack(const T* p) {
  return *reinterpret_cast<const Pack<T, N>*>(p);
}

template <typename T, int N>
__device__ __forceinline__ void store_pack(T* p, const Pack<T, N>& pack) {
  *reinterpret_cast<Pack<T, N>*>(p) = pack;
}

// Packs need every row start aligned: the row length a multiple of the pack and the base
// pointers 16-byte aligned (a contiguous tensor can still start at an odd storage offset).
template <typename T>
inline bool can_use_packs(int64_t row_length, std::initializer_list<const void*> pointers) {
  if (row_length % kPackSize<T> != 0) return false;
  for (const void* p : pointers) {
    if (reinterpret_cast<uintptr_t>(p) % 16 != 0) return false;
  }
  return true;
}

// Calls launch(std::integral_constant<int, N>) with the widest pack the layout allows.
template <typename scalar_t, typename Launch>
inline void with_pack_size(int64_t P, std::initializer_list<const void*> pointers, const Launch& launch) {
  if (can_use_packs<scalar_t>(P, pointers)) {
    launch(std::integral_constant<int, kPackSize<scalar_t>>{});
  } else {
    launch(std::integral_constant<int, 1>{});
  }
}

// Where thread `index` lies in a [batch, channels, H, W / N] grid of N-wide packs of rows
// (N = 1: one thread per pixel). plane = batch * channels + channel, row = plane * H + h.
struct RowPosition {
  int w0, h, channel;
  int64_t row, plane, batch;
};

template <int N>
__device__ __forceinline__ RowPosition row_position(int64_t index, int channels, int H, int W) {
  RowPosition p;
  const int packs_per_row = W / N;
  p.w0 = int(index % packs_per_row) * N;
  p.row = index / packs_per_row;
  p.h = p.row % H;
  p.plane = p.row / H;
  p.channel = p.plane % channels;
  p.batch = p.plane / channels;
  return p;
}

__device__ __forceinline__ float fast_exp(float x) {
  return __expf(x);
}
__device__ __forceinline__ double fast_exp(double x) {
  return exp(x);
}

constexpr int kThreads = 256;

}  // namespace msdc_ext
