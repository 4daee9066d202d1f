// volume_pyramid_lookup: IGEV's geometry-encoding lookup (Combined_Geo_Encoding_Volume), shared by the CPU and CUDA
// kernels.
//
// Level l of the geometry pyramid is [B, C, D_l, H, W]: one signal of D_l taps per (b, c, h, x), IGEV's geometry
// encoding volume average-pooled l times by 2 along D. Pixel (b, h, x) with disparity d samples every channel's
// signal at u = d / 2^l + k, k = -r..r, linearly between floor(u) and floor(u) + 1 and zero outside [0, D_l)
// (grid_sample with zero padding and align_corners=True): output channel l * level_channels + c * (2r + 1) + k + r.
// With a correlation pyramid (IGEV's init_corr: levels [B, H, W, W_l], as corr_pyramid_lookup reads them) each level
// also samples its correlation row at (x - corr_disparity) / 2^l + k, into the 2r + 1 channels after the level's
// geometry channels: IGEV's output order, so that one kernel writes the whole lookup.
#pragma once
#include <ATen/ATen.h>

#include <optional>
#include <vector>

#include "corr_lookup.h"

namespace msdc_ext {

struct VolumeLookupShape {
  int64_t B, C, H, W, levels, radius;
  bool corr;
  int64_t samples() const { return 2 * radius + 1; }
  // the geometry channels of a level, then its correlation samples
  int64_t level_channels() const { return C * samples() + (corr ? samples() : 0); }
  int64_t channels() const { return levels * level_channels(); }
  LookupShape pixels() const { return {B, H, W, levels, radius}; }
};

inline void check_volume_levels(const at::TensorList pyramid) {
  const at::Tensor& first = pyramid[0];
  TORCH_CHECK(first.dim() == 5, "pyramid[0] must be a 5-D tensor [B, C, D, H, W], got ", first.dim(), "-D");
  for (size_t l = 0; l < pyramid.size(); ++l) {
    const at::Tensor& level = pyramid[l];
    TORCH_CHECK(
        level.dim() == 5 && level.size(0) == first.size(0) && level.size(1) == first.size(1) &&
            level.size(3) == first.size(3) && level.size(4) == first.size(4),
        "pyramid[", l, "] must be [", first.size(0), ", ", first.size(1), ", D_l, ", first.size(3), ", ", first.size(4),
        "], got ", level.sizes());
    TORCH_CHECK(
        level.scalar_type() == first.scalar_type() && level.device() == first.device(),
        "pyramid's levels must share one dtype and device, got ", level.scalar_type(), " on ", level.device(),
        " at level ", l, " and ", first.scalar_type(), " on ", first.device(), " at level 0");
    check_floating(level, "pyramid");
  }
}

inline void check_corr_levels(const at::TensorList corr_pyramid, const at::Tensor& like, const VolumeLookupShape& s) {
  TORCH_CHECK(
      int64_t(corr_pyramid.size()) == s.levels, "corr_pyramid must have pyramid's ", s.levels, " levels, got ",
      corr_pyramid.size());
  for (size_t l = 0; l < corr_pyramid.size(); ++l) {
    const at::Tensor& level = corr_pyramid[l];
    TORCH_CHECK(
        level.dim() == 4 && level.size(0) == s.B && level.size(1) == s.H && level.size(2) == s.W, "corr_pyramid[", l,
        "] must be [", s.B, ", ", s.H, ", ", s.W, ", W_l], got ", level.sizes());
    TORCH_CHECK(
        level.scalar_type() == like.scalar_type() && level.device() == like.device(),
        "corr_pyramid must have pyramid's dtype and device (", like.scalar_type(), " on ", like.device(), "), got ",
        level.scalar_type(), " on ", level.device(), " at level ", l);
  }
}

// The two disparities: the geometry's [B, 1, H, W], and the correlation's exactly when there is a correlation.
inline void check_volume_lookup_disparities(
    const at::Tensor& disparity, const std::optional<at::Tensor>& corr_disparity, const at::Tensor& like,
    const VolumeLookupShape& s) {
  check_lookup_disparity(disparity, like, s.pixels(), "disparity", "W");
  if (s.corr) {
    TORCH_CHECK(corr_disparity.has_value(), "corr_disparity must be given with a correlation pyramid");
    check_lookup_disparity(*corr_disparity, like, s.pixels(), "corr_disparity", "W");
  } else {
    TORCH_CHECK(!corr_disparity.has_value(), "corr_disparity is given without a correlation pyramid");
  }
}

inline VolumeLookupShape check_volume_pyramid_lookup(
    const at::TensorList pyramid, const at::Tensor& disparity, int64_t radius, const at::TensorList corr_pyramid,
    const std::optional<at::Tensor>& corr_disparity) {
  check_lookup_radius_and_levels(radius, int64_t(pyramid.size()), "pyramid");
  check_volume_levels(pyramid);
  const at::Tensor& first = pyramid[0];
  const VolumeLookupShape shape{first.size(0),           first.size(1), first.size(3),        first.size(4),
                                int64_t(pyramid.size()), radius,        !corr_pyramid.empty()};
  if (shape.corr) check_corr_levels(corr_pyramid, first, shape);
  check_volume_lookup_disparities(disparity, corr_disparity, first, shape);
  return shape;
}

inline void check_volume_lookup_grad(const at::Tensor& grad, const at::Tensor& disparity, const VolumeLookupShape& s) {
  TORCH_CHECK(
      grad.dim() == 4 && grad.size(0) == s.B && grad.size(1) == s.channels() && grad.size(2) == s.H &&
          grad.size(3) == s.W,
      "grad must be [B, levels * (C + ", s.corr ? "1" : "0", ") * (2 * radius + 1), H, W] = [", s.B, ", ", s.channels(),
      ", ", s.H, ", ", s.W, "], got ", grad.sizes());
  TORCH_CHECK(grad.device() == disparity.device(), "grad must be on ", disparity.device(), ", got ", grad.device());
  check_floating(grad, "grad");
}

// _volume_pyramid_lookup_backward: the levels' gradients from the output's, given only the levels' depths and the
// correlation's widths (a depth or width of 0 skips a level). The geometry's channel count C follows from grad's.
inline VolumeLookupShape check_volume_lookup_levels_backward(
    const at::Tensor& grad, const at::Tensor& disparity, const std::optional<at::Tensor>& corr_disparity,
    at::IntArrayRef depths, at::IntArrayRef corr_widths, int64_t radius) {
  check_lookup_radius_and_levels(radius, int64_t(depths.size()), "depths");
  for (const int64_t depth : depths) TORCH_CHECK(depth >= 0, "depths must be >= 0, got ", depths);
  for (const int64_t width : corr_widths) TORCH_CHECK(width >= 0, "corr_widths must be >= 0, got ", corr_widths);
  TORCH_CHECK(
      corr_widths.empty() || corr_widths.size() == depths.size(), "corr_widths must be empty or have one width per ",
      "level (", depths.size(), "), got ", corr_widths);
  TORCH_CHECK(disparity.dim() == 4, "disparity must be a 4-D tensor [B, 1, H, W], got ", disparity.dim(), "-D");
  TORCH_CHECK(grad.dim() == 4, "grad must be a 4-D tensor [B, channels, H, W], got ", grad.dim(), "-D");
  const int64_t levels = int64_t(depths.size()), samples = 2 * radius + 1;
  const bool corr = !corr_widths.empty();
  const int64_t per_level = grad.size(1) / levels - (corr ? samples : 0);
  TORCH_CHECK(
      grad.size(1) % levels == 0 && per_level >= 0 && per_level % samples == 0, "grad must have levels * (C + ",
      corr ? "1" : "0", ") * (2 * radius + 1) channels for ", levels, " levels and radius ", radius, ", got ",
      grad.sizes());
  const VolumeLookupShape shape{
      disparity.size(0), per_level / samples, disparity.size(2), disparity.size(3), levels, radius, corr};
  check_volume_lookup_grad(grad, disparity, shape);
  check_volume_lookup_disparities(disparity, corr_disparity, grad, shape);
  return shape;
}

inline std::vector<at::Tensor> volume_lookup_level_gradients(
    const at::Tensor& grad, const VolumeLookupShape& s, at::IntArrayRef depths, at::IntArrayRef corr_widths) {
  std::vector<at::Tensor> grads;
  for (const int64_t depth : depths) grads.push_back(at::empty({s.B, s.C, depth, s.H, s.W}, grad.options()));
  for (const int64_t width : corr_widths) grads.push_back(at::empty({s.B, s.H, s.W, width}, grad.options()));
  return grads;
}

// The entry points of the forward and the disparity gradient, around a backend's
// Run(shape, geometry levels, correlation levels, disparity, corr_disparity or undefined, grad or undefined (forward)),
// which returns the samples, or the disparities' gradients (the correlation's second, when there is one).
using RunVolumeLookup = std::vector<at::Tensor> (*)(
    const VolumeLookupShape&, const at::TensorList, const at::TensorList, const at::Tensor&, const at::Tensor&,
    const at::Tensor&);

template <RunVolumeLookup Run>
struct VolumeLookupKernels {
  static at::Tensor forward(
      const at::TensorList pyramid, const at::Tensor& disparity, int64_t radius, const at::TensorList corr_pyramid,
      const std::optional<at::Tensor>& corr_disparity) {
    const auto s = check_volume_pyramid_lookup(pyramid, disparity, radius, corr_pyramid, corr_disparity);
    return Run(s, pyramid, corr_pyramid, disparity, corr_disparity.value_or(at::Tensor()), at::Tensor())[0];
  }
  static std::vector<at::Tensor> disparity_grad(
      const at::Tensor& grad, const at::TensorList pyramid, const at::Tensor& disparity, int64_t radius,
      const at::TensorList corr_pyramid, const std::optional<at::Tensor>& corr_disparity) {
    const auto s = check_volume_pyramid_lookup(pyramid, disparity, radius, corr_pyramid, corr_disparity);
    check_volume_lookup_grad(grad, disparity, s);
    TORCH_CHECK(grad.scalar_type() == pyramid[0].scalar_type(), "grad must have the pyramid's dtype");
    return Run(s, pyramid, corr_pyramid, disparity, corr_disparity.value_or(at::Tensor()), grad);
  }
};

}  // namespace msdc_ext
