// Source taps of 1-D linear upsampling with align_corners=False, exactly as PyTorch's
// upsample_{bi,tri}linear computes them (same ratio, clamping and lambdas), so the fused
// kernels reproduce F.interpolate. Host and device code share it.
#pragma once
#include <c10/macros/Macros.h>

#include <cstdint>

namespace msdc_ext {

template <typename acc_t>
struct LinearTaps {
  int64_t i0, i1;
  acc_t w0, w1;
};

template <typename acc_t>
C10_HOST_DEVICE inline LinearTaps<acc_t> linear_taps(int64_t out_index, int64_t in_size, int64_t out_size) {
  const acc_t ratio = acc_t(in_size) / acc_t(out_size);
  acc_t src = ratio * (acc_t(out_index) + acc_t(0.5)) - acc_t(0.5);
  src = src < acc_t(0) ? acc_t(0) : src;
  LinearTaps<acc_t> taps;
  taps.i0 = static_cast<int64_t>(src);
  taps.i1 = taps.i0 + (taps.i0 < in_size - 1 ? 1 : 0);
  acc_t w1 = src - acc_t(taps.i0);
  w1 = w1 < acc_t(0) ? acc_t(0) : (w1 > acc_t(1) ? acc_t(1) : w1);
  taps.w1 = w1;
  taps.w0 = acc_t(1) - w1;
  return taps;
}

}  // namespace msdc_ext
