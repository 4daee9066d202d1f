// The gradient of a stored correlation level, shared by corr_pyramid_lookup and volume_pyramid_lookup.
#pragma once
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>

#include "../corr_lookup.h"

namespace msdc_ext {

// Level l's gradient [B, H, W1, width], one row (b, h, x) per work item: a gather of the pixel's own 2r + 1 sample
// gradients, at channels b * batch_channels + first_channel + k of grad [B, batch_channels, H, W1] (each level row
// is read by its pixel alone), so no two items write one element.
template <typename scalar_t>
void corr_level_gradient(
    const scalar_t* grad, const at::opmath_type<scalar_t>* disparity, scalar_t* out, const LookupShape& s, int64_t l,
    int64_t width, int64_t batch_channels, int64_t first_channel) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t samples = s.samples(), plane = s.H * s.W1;
  at::parallel_for(0, s.B * plane, 16, [&](int64_t begin, int64_t end) {
    for (int64_t pixel = begin; pixel < end; ++pixel) {
      const int64_t x = pixel % s.W1, b = pixel / plane, in_plane = pixel % plane;
      const auto window = lookup_window<acc_t>(x, disparity[pixel], l, s.radius, width);
      const scalar_t* g_pixel = grad + (b * batch_channels + first_channel) * plane + in_plane;
      const auto sample_grad = [&](int64_t k) { return acc_t(g_pixel[k * plane]); };
      scalar_t* row = out + pixel * width;
      for (int64_t u = 0; u < width; ++u) {
        const int64_t j = u - window.start;
        row[u] = window.nan || j < 0 || j > samples
                     ? scalar_t(0)
                     : scalar_t(lookup_tap_gradient(j, samples, window.frac, sample_grad));
      }
    }
  });
}

}  // namespace msdc_ext
