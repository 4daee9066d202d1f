// corr_pyramid_lookup and corr_lookup_on_the_fly: the correlation-pyramid lookup of RAFT-Stereo, IGEV and their
// successors, shared by the CPU and CUDA kernels.
//
// Pixel (b, h, x) with disparity d reads level l of its correlation row at u = (x - d) / 2^l + k for
// k = -r..r, linearly interpolated between floor(u) and floor(u) + 1; positions outside [0, W_l) read as zero
// (grid_sample with zero padding and align_corners=True). Output channel l * (2r + 1) + k + r, RAFT-Stereo's order.
// The 2r + 1 samples of one (pixel, level) share their fraction, so they read a window of 2r + 2 consecutive taps
// starting at floor(center) - r, center = (x - d) / 2^l:
//   sample k = (1 - frac) * tap[k] + frac * tap[k + 1]           (k = 0..2r, taps counted from the window's start)
// Stored pyramid: tap[j] = level_l[b, h, x, start + j], the levels [B, H, W1, W_l] of corr_pyramid_1d.
// On the fly: tap[j] = scale * sum_c left[b, c, h, x] * right_l[b, c, h, start + j], with right_l the right features
// average-pooled l times along W (pooling is linear, so this is the stored level's value) and scale = 1 / sqrt(C).
// A NaN disparity gives NaN samples, as grid_sample does.
#pragma once
#include <ATen/ATen.h>
#include <c10/macros/Macros.h>

#include <cmath>
#include <vector>

#include "checks.h"

namespace msdc_ext {

constexpr int64_t kMaxLookupLevels = 8;
constexpr int64_t kMaxLookupRadius = 64;

template <typename acc_t>
struct LookupWindow {
  int64_t start;  // the window's first tap
  acc_t frac;     // the weight of each sample's second tap
  bool nan;       // a NaN disparity
};

// The window of the samples center + k, k = -r..r, in a signal of `width` taps. Beyond [-(r + 2), width + r + 1]
// every sample reads zero padding only, so the center is clamped there: floor() then fits an int64 for any finite
// center, and the samples are unchanged.
template <typename acc_t>
C10_HOST_DEVICE inline LookupWindow<acc_t> window_at(acc_t center, int64_t radius, int64_t width) {
  if (center != center) return {0, acc_t(0), true};
  const acc_t low = -acc_t(radius + 2), high = acc_t(width + radius + 1);
  center = center < low ? low : (center > high ? high : center);
  const acc_t base = ::floor(center);
  return {int64_t(base) - radius, center - base, false};
}

// The correlation lookup's window: center (x - d) / 2^l.
template <typename acc_t>
C10_HOST_DEVICE inline LookupWindow<acc_t> lookup_window(
    int64_t x, acc_t disparity, int64_t level, int64_t radius, int64_t width) {
  return window_at<acc_t>((acc_t(x) - disparity) / acc_t(int64_t(1) << level), radius, width);
}

// The gradient of window tap j (counted from the window's start) from the samples' gradients g(k): tap j is the
// first tap of sample j and the second of sample j - 1.
template <typename acc_t, typename Gradient>
C10_HOST_DEVICE inline acc_t lookup_tap_gradient(int64_t j, int64_t samples, acc_t frac, Gradient g) {
  acc_t value = 0;
  if (j < samples) value += (acc_t(1) - frac) * g(j);
  if (j >= 1 && j - 1 < samples) value += frac * g(j - 1);
  return value;
}

struct LookupShape {
  int64_t B, H, W1, levels, radius;
  int64_t samples() const { return 2 * radius + 1; }
};

inline void check_lookup_radius_and_levels(int64_t radius, int64_t levels, const char* name) {
  TORCH_CHECK(
      radius >= 0 && radius <= kMaxLookupRadius, "radius must be an integer in [0, ", kMaxLookupRadius, "], got ",
      radius);
  TORCH_CHECK(
      levels >= 1 && levels <= kMaxLookupLevels, name, " must have 1 to ", kMaxLookupLevels, " levels, got ", levels);
}

// disparity [B, 1, H, W1] in the levels' accumulation type (float32 for float16/bfloat16/float32, float64 for
// float64), on their device.
inline void check_lookup_disparity(
    const at::Tensor& disparity, const at::Tensor& like, const LookupShape& s, const char* name = "disparity",
    const char* width = "W1") {
  TORCH_CHECK(
      disparity.dim() == 4 && disparity.size(0) == s.B && disparity.size(1) == 1 && disparity.size(2) == s.H &&
          disparity.size(3) == s.W1,
      name, " must be [B, 1, H, ", width, "] = [", s.B, ", 1, ", s.H, ", ", s.W1, "], got ", disparity.sizes());
  TORCH_CHECK(disparity.device() == like.device(), name, " must be on ", like.device(), ", got ", disparity.device());
  const auto acc = at::toOpMathType(like.scalar_type());
  TORCH_CHECK(
      disparity.scalar_type() == acc, name, " must be ", acc, " for ", like.scalar_type(), " levels, got ",
      disparity.scalar_type(), " (the msdc_ext functions convert it)");
}

// Levels [B, H, W1, W_l] (stored) or [B, C, H, W_l] (on the fly: fixed C, H), all of one dtype and device.
inline void check_lookup_levels(const at::TensorList levels, const char* name, int64_t fixed_1, int64_t fixed_2) {
  for (size_t l = 0; l < levels.size(); ++l) {
    const at::Tensor& level = levels[l];
    TORCH_CHECK(level.dim() == 4, name, "[", l, "] must be a 4-D tensor, got ", level.dim(), "-D");
    TORCH_CHECK(
        level.size(0) == levels[0].size(0) && level.size(1) == fixed_1 && level.size(2) == fixed_2, name, "[", l,
        "] must be [", levels[0].size(0), ", ", fixed_1, ", ", fixed_2, ", W_l], got ", level.sizes());
    TORCH_CHECK(
        level.scalar_type() == levels[0].scalar_type() && level.device() == levels[0].device(), name,
        "'s levels must share one dtype and device, got ", level.scalar_type(), " on ", level.device(), " at level ", l,
        " and ", levels[0].scalar_type(), " on ", levels[0].device(), " at level 0");
    check_floating(level, name);
  }
}

inline LookupShape check_corr_pyramid_lookup(
    const at::TensorList pyramid, const at::Tensor& disparity, int64_t radius) {
  check_lookup_radius_and_levels(radius, int64_t(pyramid.size()), "pyramid");
  const at::Tensor& first = pyramid[0];
  TORCH_CHECK(first.dim() == 4, "pyramid[0] must be a 4-D tensor [B, H, W1, W2], got ", first.dim(), "-D");
  check_lookup_levels(pyramid, "pyramid", first.size(1), first.size(2));
  const LookupShape shape{first.size(0), first.size(1), first.size(2), int64_t(pyramid.size()), radius};
  check_lookup_disparity(disparity, first, shape);
  return shape;
}

inline LookupShape check_corr_lookup_on_the_fly(
    const at::Tensor& left, const at::TensorList right_pyramid, const at::Tensor& disparity, int64_t radius) {
  TORCH_CHECK(left.dim() == 4, "left must be a 4-D tensor [B, C, H, W1], got ", left.dim(), "-D");
  check_floating(left, "left");
  TORCH_CHECK(left.size(1) > 0, "left must have at least one channel, got ", left.sizes());
  check_lookup_radius_and_levels(radius, int64_t(right_pyramid.size()), "right_pyramid");
  check_lookup_levels(right_pyramid, "right_pyramid", left.size(1), left.size(2));
  TORCH_CHECK(
      right_pyramid[0].size(0) == left.size(0), "right_pyramid[0] must have left's batch ", left.size(0), ", got ",
      right_pyramid[0].sizes());
  TORCH_CHECK(
      right_pyramid[0].scalar_type() == left.scalar_type() && right_pyramid[0].device() == left.device(),
      "right_pyramid must have left's dtype and device (", left.scalar_type(), " on ", left.device(), "), got ",
      right_pyramid[0].scalar_type(), " on ", right_pyramid[0].device());
  const LookupShape shape{left.size(0), left.size(2), left.size(3), int64_t(right_pyramid.size()), radius};
  check_lookup_disparity(disparity, left, shape);
  return shape;
}

inline void check_lookup_grad(const at::Tensor& grad, const at::Tensor& disparity, const LookupShape& s) {
  TORCH_CHECK(
      grad.dim() == 4 && grad.size(0) == s.B && grad.size(1) == s.levels * s.samples() && grad.size(2) == s.H &&
          grad.size(3) == s.W1,
      "grad must be [B, levels * (2 * radius + 1), H, W1] = [", s.B, ", ", s.levels * s.samples(), ", ", s.H, ", ",
      s.W1, "], got ", grad.sizes());
  TORCH_CHECK(grad.device() == disparity.device(), "grad must be on ", disparity.device(), ", got ", grad.device());
  check_floating(grad, "grad");
}

// _corr_pyramid_lookup_backward: the levels' gradients from the output's, given only the levels' widths (a width
// of 0 skips a level).
inline LookupShape check_lookup_levels_backward(
    const at::Tensor& grad, const at::Tensor& disparity, at::IntArrayRef widths, int64_t radius) {
  check_lookup_radius_and_levels(radius, int64_t(widths.size()), "widths");
  for (const int64_t width : widths) TORCH_CHECK(width >= 0, "widths must be >= 0, got ", widths);
  TORCH_CHECK(disparity.dim() == 4, "disparity must be a 4-D tensor [B, 1, H, W1], got ", disparity.dim(), "-D");
  const LookupShape shape{disparity.size(0), disparity.size(2), disparity.size(3), int64_t(widths.size()), radius};
  check_lookup_grad(grad, disparity, shape);
  check_lookup_disparity(disparity, grad, shape);
  return shape;
}

// The entry points of both lookups, forward and disparity gradient, around a backend's
// Run(shape, left or undefined (stored), levels, disparity, grad or undefined (forward)).
using RunLookup =
    at::Tensor (*)(const LookupShape&, const at::Tensor&, const at::TensorList, const at::Tensor&, const at::Tensor&);

template <RunLookup Run>
struct LookupKernels {
  static at::Tensor stored(const at::TensorList pyramid, const at::Tensor& disparity, int64_t radius) {
    return Run(check_corr_pyramid_lookup(pyramid, disparity, radius), at::Tensor(), pyramid, disparity, at::Tensor());
  }
  static at::Tensor stored_disparity_grad(
      const at::Tensor& grad, const at::TensorList pyramid, const at::Tensor& disparity, int64_t radius) {
    const auto s = check_corr_pyramid_lookup(pyramid, disparity, radius);
    check_lookup_grad(grad, disparity, s);
    TORCH_CHECK(grad.scalar_type() == pyramid[0].scalar_type(), "grad must have the pyramid's dtype");
    return Run(s, at::Tensor(), pyramid, disparity, grad);
  }
  static at::Tensor on_the_fly(
      const at::Tensor& left, const at::TensorList right_pyramid, const at::Tensor& disparity, int64_t radius) {
    return Run(
        check_corr_lookup_on_the_fly(left, right_pyramid, disparity, radius), left, right_pyramid, disparity,
        at::Tensor());
  }
  static at::Tensor on_the_fly_disparity_grad(
      const at::Tensor& grad, const at::Tensor& left, const at::TensorList right_pyramid, const at::Tensor& disparity,
      int64_t radius) {
    const auto s = check_corr_lookup_on_the_fly(left, right_pyramid, disparity, radius);
    check_lookup_grad(grad, disparity, s);
    TORCH_CHECK(grad.scalar_type() == left.scalar_type(), "grad must have left's dtype");
    return Run(s, left, right_pyramid, disparity, grad);
  }
};

inline std::vector<at::Tensor> contiguous_levels(const at::TensorList levels) {
  std::vector<at::Tensor> result;
  for (const auto& level : levels) result.push_back(level.contiguous());
  return result;
}

inline std::vector<at::Tensor> lookup_level_gradients(
    const at::Tensor& grad, const LookupShape& s, at::IntArrayRef widths) {
  std::vector<at::Tensor> grads;
  for (const int64_t width : widths) grads.push_back(at::empty({s.B, s.H, s.W1, width}, grad.options()));
  return grads;
}

}  // namespace msdc_ext
