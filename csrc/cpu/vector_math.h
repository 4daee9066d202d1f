// exp() written so that the compiler can vectorize the loops that call it: std::exp is an
// opaque libm call, which keeps the soft-argmin loops scalar and several times slower.
#pragma once
#include <cmath>
#include <cstdint>
#include <cstring>

namespace msdc_ext {

// exp(x) to about 1 ulp for x <= 88; 0 below -87.3, where float would go denormal. NaN in,
// NaN out. exp(x) = 2^n * exp(r) with n = round(x / ln2) and |r| <= ln2 / 2.
inline float exp_vectorizable(float x) {
  const float clamped = x > 88.0f ? 88.0f : (x < -87.3f ? -87.3f : x);
  const float round_magic = 12582912.0f;  // 1.5 * 2^23: adding it rounds to an integer
  const float shifted = clamped * 1.44269504f + round_magic;
  const float n = shifted - round_magic;
  // Cody-Waite split of ln2 keeps r accurate.
  const float r = (clamped - n * 0.693359375f) + n * 2.12194440e-4f;
  float p = 1.0f / 720.0f;
  p = p * r + 1.0f / 120.0f;
  p = p * r + 1.0f / 24.0f;
  p = p * r + 1.0f / 6.0f;
  p = p * r + 0.5f;
  p = p * r + 1.0f;
  p = p * r + 1.0f;
  uint32_t shifted_bits, magic_bits;
  std::memcpy(&shifted_bits, &shifted, sizeof(float));
  std::memcpy(&magic_bits, &round_magic, sizeof(float));
  const uint32_t scale_bits = (shifted_bits - magic_bits + 127u) << 23;  // 2^n
  float scale;
  std::memcpy(&scale, &scale_bits, sizeof(float));
  return x < -87.3f ? 0.0f : p * scale;
}

inline double exp_vectorizable(double x) {
  return std::exp(x);
}

}  // namespace msdc_ext
