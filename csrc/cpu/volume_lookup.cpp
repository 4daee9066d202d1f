#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <limits>
#include <optional>
#include <vector>

#include "../volume_lookup.h"
#include "lookup_gradients.h"

namespace msdc_ext {
namespace {

template <typename scalar_t>
struct Levels {
  std::vector<const scalar_t*> data;
  std::vector<int64_t> size;  // D_l of a geometry level, W_l of a correlation level
};

template <typename scalar_t>
Levels<scalar_t> levels_of(const std::vector<at::Tensor>& levels, int64_t size_dim) {
  Levels<scalar_t> result;
  for (const auto& level : levels) {
    result.data.push_back(level.const_data_ptr<scalar_t>());
    result.size.push_back(level.size(size_dim));
  }
  return result;
}

// The 2r + 1 samples of a window whose taps are tap(0..2r+1): written to out (channel stride `plane`), or, for the
// disparity gradient, sum_k grad_k * d sample_k / d center returned.
template <typename acc_t, typename scalar_t, typename Tap>
acc_t window_samples(
    const LookupWindow<acc_t>& window, int64_t samples, int64_t plane, Tap tap, scalar_t* out, const scalar_t* grad) {
  const acc_t nan = std::numeric_limits<acc_t>::quiet_NaN();
  acc_t previous = tap(0), sum = 0;
  for (int64_t k = 0; k < samples; ++k) {
    const acc_t next = tap(k + 1);
    if (out != nullptr) {
      out[k * plane] = window.nan ? scalar_t(nan) : scalar_t((acc_t(1) - window.frac) * previous + window.frac * next);
    } else {
      sum += acc_t(grad[k * plane]) * (next - previous);
    }
    previous = next;
  }
  return window.nan ? nan : sum;
}

// One pixel per work item, every level in turn: the geometry channels' samples at d / 2^l + k, then the correlation
// row's at (x - d_corr) / 2^l + k; or the gradients of both disparities.
template <typename scalar_t>
void lookup_pixels(
    const VolumeLookupShape& s, const Levels<scalar_t>& volume, const Levels<scalar_t>& corr,
    const at::opmath_type<scalar_t>* disparity, const at::opmath_type<scalar_t>* corr_disparity, scalar_t* out,
    const scalar_t* grad, at::opmath_type<scalar_t>* grad_disparity, at::opmath_type<scalar_t>* grad_corr_disparity) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t samples = s.samples(), plane = s.H * s.W;
  at::parallel_for(0, s.B * plane, 64, [&](int64_t begin, int64_t end) {
    for (int64_t pixel = begin; pixel < end; ++pixel) {
      const int64_t x = pixel % s.W, b = pixel / plane, in_plane = pixel % plane;
      acc_t slope = 0, corr_slope = 0;
      for (int64_t l = 0; l < s.levels; ++l) {
        const acc_t scale = acc_t(int64_t(1) << l);
        const int64_t channel = b * s.channels() + l * s.level_channels();
        const int64_t depth = volume.size[l];
        const auto window = window_at<acc_t>(disparity[pixel] / scale, s.radius, depth);
        for (int64_t c = 0; c < s.C; ++c) {
          const scalar_t* signal = volume.data[l] + (b * s.C + c) * depth * plane + in_plane;
          const auto tap = [&](int64_t j) {
            const int64_t t = window.start + j;
            return t >= 0 && t < depth ? acc_t(signal[t * plane]) : acc_t(0);
          };
          const int64_t at = (channel + c * samples) * plane + in_plane;
          const acc_t sum = window_samples<acc_t, scalar_t>(
              window, samples, plane, tap, out ? out + at : nullptr, grad ? grad + at : nullptr);
          slope += sum / scale;  // d center / d disparity = 1 / 2^l
        }
        if (!s.corr) continue;
        const int64_t width = corr.size[l];
        const auto corr_window = lookup_window<acc_t>(x, corr_disparity[pixel], l, s.radius, width);
        const scalar_t* row = corr.data[l] + pixel * width;
        const auto tap = [&](int64_t j) {
          const int64_t u = corr_window.start + j;
          return u >= 0 && u < width ? acc_t(row[u]) : acc_t(0);
        };
        const int64_t at = (channel + s.C * samples) * plane + in_plane;
        const acc_t sum = window_samples<acc_t, scalar_t>(
            corr_window, samples, plane, tap, out ? out + at : nullptr, grad ? grad + at : nullptr);
        corr_slope -= sum / scale;  // d center / d corr_disparity = -1 / 2^l
      }
      if (grad_disparity != nullptr) grad_disparity[pixel] = slope;
      if (grad_corr_disparity != nullptr) grad_corr_disparity[pixel] = corr_slope;
    }
  });
}

std::vector<at::Tensor> run_lookup(
    const VolumeLookupShape& s, const at::TensorList pyramid_in, const at::TensorList corr_in,
    const at::Tensor& disparity_in, const at::Tensor& corr_disparity_in, const at::Tensor& grad_in) {
  TORCH_CHECK(pyramid_in[0].is_cpu(), "pyramid must be on the CPU for the CPU kernel");
  const auto pyramid = contiguous_levels(pyramid_in), corr = contiguous_levels(corr_in);
  const at::Tensor disparity = disparity_in.contiguous();
  const at::Tensor corr_disparity = s.corr ? corr_disparity_in.contiguous() : corr_disparity_in;
  const bool forward = !grad_in.defined();
  const at::Tensor grad = forward ? grad_in : grad_in.contiguous();
  std::vector<at::Tensor> results;
  if (forward) {
    results.push_back(at::empty({s.B, s.channels(), s.H, s.W}, pyramid[0].options()));
  } else {
    results.push_back(at::empty_like(disparity));
    if (s.corr) results.push_back(at::empty_like(corr_disparity));
  }
  if (results[0].numel() == 0) return results;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, pyramid[0].scalar_type(), "volume_lookup_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    lookup_pixels<scalar_t>(
        s, levels_of<scalar_t>(pyramid, 2), levels_of<scalar_t>(corr, 3), disparity.const_data_ptr<acc_t>(),
        s.corr ? corr_disparity.const_data_ptr<acc_t>() : nullptr, forward ? results[0].data_ptr<scalar_t>() : nullptr,
        forward ? nullptr : grad.const_data_ptr<scalar_t>(), forward ? nullptr : results[0].data_ptr<acc_t>(),
        forward || !s.corr ? nullptr : results[1].data_ptr<acc_t>());
  });
  return results;
}

// Geometry level l's gradient [B, C, D_l, H, W], one row (b, c, h) per work item: element (t, x) gathers the
// gradients of pixel x's own samples that read tap t, so no two items write one element. Each row writes D_l runs
// of W contiguous elements.
template <typename scalar_t>
void volume_level_gradient(
    const VolumeLookupShape& s, const scalar_t* grad, const at::opmath_type<scalar_t>* disparity, scalar_t* out,
    int64_t l, int64_t depth) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t samples = s.samples(), plane = s.H * s.W;
  const acc_t scale = acc_t(int64_t(1) << l);
  at::parallel_for(0, s.B * s.C * s.H, 1, [&](int64_t begin, int64_t end) {
    std::vector<LookupWindow<acc_t>> windows(s.W);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t h = row % s.H, c = (row / s.H) % s.C, b = row / (s.H * s.C);
      for (int64_t x = 0; x < s.W; ++x) {
        windows[x] = window_at<acc_t>(disparity[b * plane + h * s.W + x] / scale, s.radius, depth);
      }
      const scalar_t* g = grad + (b * s.channels() + l * s.level_channels() + c * samples) * plane + h * s.W;
      scalar_t* o = out + (b * s.C + c) * depth * plane + h * s.W;
      for (int64_t t = 0; t < depth; ++t) {
        for (int64_t x = 0; x < s.W; ++x) {
          const auto& window = windows[x];
          const int64_t j = t - window.start;
          o[t * plane + x] = window.nan || j < 0 || j > samples
                                 ? scalar_t(0)
                                 : scalar_t(lookup_tap_gradient<acc_t>(j, samples, window.frac, [&](int64_t k) {
                                     return acc_t(g[k * plane + x]);
                                   }));
        }
      }
    }
  });
}

std::vector<at::Tensor> volume_pyramid_lookup_backward_kernel(
    const at::Tensor& grad_in, const at::Tensor& disparity_in, const std::optional<at::Tensor>& corr_disparity_in,
    at::IntArrayRef depths, at::IntArrayRef corr_widths, int64_t radius) {
  const auto s =
      check_volume_lookup_levels_backward(grad_in, disparity_in, corr_disparity_in, depths, corr_widths, radius);
  TORCH_CHECK(grad_in.is_cpu(), "grad must be on the CPU for the CPU kernel");
  auto grads = volume_lookup_level_gradients(grad_in, s, depths, corr_widths);
  const at::Tensor grad = grad_in.contiguous(), disparity = disparity_in.contiguous();
  const at::Tensor corr_disparity = s.corr ? corr_disparity_in->contiguous() : at::Tensor();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, grad.scalar_type(), "volume_lookup_backward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const scalar_t* g = grad.const_data_ptr<scalar_t>();
    for (int64_t l = 0; l < s.levels; ++l) {
      if (grads[l].numel() > 0) {
        volume_level_gradient<scalar_t>(
            s, g, disparity.const_data_ptr<acc_t>(), grads[l].data_ptr<scalar_t>(), l, depths[l]);
      }
      if (s.corr && grads[s.levels + l].numel() > 0) {
        corr_level_gradient<scalar_t>(
            g, corr_disparity.const_data_ptr<acc_t>(), grads[s.levels + l].data_ptr<scalar_t>(), s.pixels(), l,
            corr_widths[l], s.channels(), l * s.level_channels() + s.C * s.samples());
      }
    }
  });
  return grads;
}

}  // namespace

TORCH_LIBRARY_IMPL(msdc_ext, CPU, m) {
  using Kernels = VolumeLookupKernels<run_lookup>;
  m.impl("volume_pyramid_lookup", &Kernels::forward);
  m.impl("_volume_pyramid_lookup_backward", &volume_pyramid_lookup_backward_kernel);
  m.impl("_volume_pyramid_lookup_disparity_backward", &Kernels::disparity_grad);
}

}  // namespace msdc_ext
