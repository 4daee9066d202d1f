#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cmath>
#include <limits>
#include <vector>

#include "../corr_lookup.h"
#include "lookup_gradients.h"

namespace msdc_ext {
namespace {

// The window taps of one (pixel, level): TapValue(tap) for each tap inside [0, width), zero outside.
template <typename acc_t, typename TapValue>
void window_taps(const LookupWindow<acc_t>& window, int64_t count, int64_t width, TapValue value, acc_t* taps) {
  for (int64_t j = 0; j < count; ++j) {
    const int64_t tap = window.start + j;
    taps[j] = tap >= 0 && tap < width ? value(tap) : acc_t(0);
  }
}

// One pixel per work item. Taps(pixel (b, h, x), level, window, taps) fills the 2r + 2 window taps; the forward
// writes the 2r + 1 samples of every level, the disparity gradient sums grad * d sample / d disparity over them.
template <typename scalar_t, typename Taps>
void lookup_pixels(
    const LookupShape& s, const at::opmath_type<scalar_t>* disparity, const int64_t* widths, Taps taps_of,
    scalar_t* out, const scalar_t* grad, at::opmath_type<scalar_t>* grad_disparity) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t samples = s.samples(), plane = s.H * s.W1;
  const acc_t nan = std::numeric_limits<acc_t>::quiet_NaN();
  at::parallel_for(0, s.B * plane, 64, [&](int64_t begin, int64_t end) {
    std::vector<acc_t> taps(samples + 1);
    for (int64_t pixel = begin; pixel < end; ++pixel) {
      const int64_t x = pixel % s.W1, b = pixel / plane, in_plane = pixel % plane;
      acc_t slope = 0;  // the disparity gradient
      for (int64_t l = 0; l < s.levels; ++l) {
        const auto window = lookup_window<acc_t>(x, disparity[pixel], l, s.radius, widths[l]);
        taps_of(pixel, l, window, taps.data());
        const int64_t channel = (b * s.levels + l) * samples;
        acc_t sum = 0;
        for (int64_t k = 0; k < samples; ++k) {
          const int64_t at = (channel + k) * plane + in_plane;
          if (out != nullptr) {
            out[at] =
                window.nan ? scalar_t(nan) : scalar_t((acc_t(1) - window.frac) * taps[k] + window.frac * taps[k + 1]);
          } else {
            sum += acc_t(grad[at]) * (taps[k + 1] - taps[k]);
          }
        }
        slope = window.nan ? nan : slope - sum / acc_t(int64_t(1) << l);  // d center / d disparity = -1 / 2^l
      }
      if (grad_disparity != nullptr) grad_disparity[pixel] = slope;
    }
  });
}

// The taps of the stored pyramid: a contiguous row of each level per pixel.
template <typename scalar_t>
struct StoredTaps {
  const scalar_t* const* levels;
  const int64_t* widths;
  int64_t radius;
  template <typename acc_t>
  void operator()(int64_t pixel, int64_t l, const LookupWindow<acc_t>& window, acc_t* taps) const {
    const scalar_t* row = levels[l] + pixel * widths[l];
    window_taps<acc_t>(window, 2 * radius + 2, widths[l], [&](int64_t tap) { return acc_t(row[tap]); }, taps);
  }
};

// The taps computed from the features: scale * sum_c left[c, x] * right_l[c, tap].
template <typename scalar_t>
struct FeatureTaps {
  const scalar_t* left;
  const scalar_t* const* levels;
  const int64_t* widths;
  int64_t C, H, W1, radius;
  at::opmath_type<scalar_t> scale;
  template <typename acc_t>
  void operator()(int64_t pixel, int64_t l, const LookupWindow<acc_t>& window, acc_t* taps) const {
    const int64_t x = pixel % W1, h = (pixel / W1) % H, b = pixel / (H * W1), width = widths[l];
    const scalar_t* left_column = left + b * C * H * W1 + h * W1 + x;
    const scalar_t* right_row = levels[l] + b * C * H * width + h * width;
    window_taps<acc_t>(
        window, 2 * radius + 2, width,
        [&](int64_t tap) {
          acc_t dot = 0;
          for (int64_t c = 0; c < C; ++c) dot += acc_t(left_column[c * H * W1]) * acc_t(right_row[c * H * width + tap]);
          return scale * dot;
        },
        taps);
  }
};

template <typename scalar_t>
std::vector<const scalar_t*> level_pointers(const std::vector<at::Tensor>& levels) {
  std::vector<const scalar_t*> pointers;
  for (const auto& level : levels) pointers.push_back(level.const_data_ptr<scalar_t>());
  return pointers;
}

// Runs the stored (left undefined) or on-the-fly lookup: the samples (grad undefined) or the disparity gradient.
at::Tensor run_lookup(
    const LookupShape& s, const at::Tensor& left_in, const at::TensorList levels_in, const at::Tensor& disparity_in,
    const at::Tensor& grad_in) {
  TORCH_CHECK(levels_in[0].is_cpu(), "the correlations or features must be CPU tensors for the CPU kernel");
  const auto levels = contiguous_levels(levels_in);
  std::vector<int64_t> widths;
  for (const auto& level : levels) widths.push_back(level.size(3));
  const at::Tensor disparity = disparity_in.contiguous();
  const bool forward = !grad_in.defined();
  const at::Tensor grad = forward ? grad_in : grad_in.contiguous();
  const at::Tensor left = left_in.defined() ? left_in.contiguous() : left_in;
  at::Tensor result =
      forward ? at::empty({s.B, s.levels * s.samples(), s.H, s.W1}, levels[0].options()) : at::empty_like(disparity);
  if (result.numel() == 0) return result;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, levels[0].scalar_type(), "corr_lookup_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const auto pointers = level_pointers<scalar_t>(levels);
    scalar_t* out = forward ? result.data_ptr<scalar_t>() : nullptr;
    const scalar_t* g = forward ? nullptr : grad.const_data_ptr<scalar_t>();
    acc_t* grad_disparity = forward ? nullptr : result.data_ptr<acc_t>();
    const acc_t* d = disparity.const_data_ptr<acc_t>();
    if (left.defined()) {
      const int64_t C = left.size(1);
      const FeatureTaps<scalar_t> taps{
          left.const_data_ptr<scalar_t>(), pointers.data(), widths.data(), C, s.H, s.W1, s.radius,
          acc_t(1) / std::sqrt(acc_t(C))};
      lookup_pixels<scalar_t>(s, d, widths.data(), taps, out, g, grad_disparity);
    } else {
      const StoredTaps<scalar_t> taps{pointers.data(), widths.data(), s.radius};
      lookup_pixels<scalar_t>(s, d, widths.data(), taps, out, g, grad_disparity);
    }
  });
  return result;
}

std::vector<at::Tensor> corr_pyramid_lookup_backward_kernel(
    const at::Tensor& grad_in, const at::Tensor& disparity_in, at::IntArrayRef widths, int64_t radius) {
  const auto s = check_lookup_levels_backward(grad_in, disparity_in, widths, radius);
  TORCH_CHECK(grad_in.is_cpu(), "grad must be on the CPU for the CPU kernel");
  auto grads = lookup_level_gradients(grad_in, s, widths);
  const at::Tensor grad = grad_in.contiguous(), disparity = disparity_in.contiguous();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, grad.scalar_type(), "corr_lookup_backward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    for (int64_t l = 0; l < s.levels; ++l) {
      if (grads[l].numel() == 0) continue;
      corr_level_gradient<scalar_t>(
          grad.const_data_ptr<scalar_t>(), disparity.const_data_ptr<acc_t>(), grads[l].data_ptr<scalar_t>(), s, l,
          widths[l], s.levels * s.samples(), l * s.samples());
    }
  });
  return grads;
}

}  // namespace

TORCH_LIBRARY_IMPL(msdc_ext, CPU, m) {
  using Kernels = LookupKernels<run_lookup>;
  m.impl("corr_pyramid_lookup", &Kernels::stored);
  m.impl("_corr_pyramid_lookup_backward", &corr_pyramid_lookup_backward_kernel);
  m.impl("_corr_pyramid_lookup_disparity_backward", &Kernels::stored_disparity_grad);
  m.impl("corr_lookup_on_the_fly", &Kernels::on_the_fly);
  m.impl("_corr_lookup_on_the_fly_disparity_backward", &Kernels::on_the_fly_disparity_grad);
}

}  // namespace msdc_ext
