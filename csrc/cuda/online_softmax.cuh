// The online softmax of the soft-argmin heads: one pass over the disparities, no stored
// probabilities.
#pragma once
#include <limits>

#include "pack.cuh"

namespace msdc_ext {

// Running softmax statistics of one pixel over some disparities: max score, sum of exp(s - max),
// sum of d * exp(s - max). Semantics match the CPU kernels: +inf scores share the probability,
// all -inf gives the uniform distribution, NaN propagates (through the sums).
template <typename acc_t>
struct SoftmaxState {  // no default member initializers: it lives in __shared__ memory too
  acc_t max_score, sum_exp, sum_d_exp;

  static __device__ __forceinline__ SoftmaxState empty() {
    return {-std::numeric_limits<acc_t>::infinity(), acc_t(0), acc_t(0)};
  }

  __device__ __forceinline__ void add(acc_t s, acc_t d) {
    if (s > max_score) {  // rescale the running sums to the new maximum
      const acc_t scale = fast_exp(max_score - s);
      sum_exp = sum_exp * scale + acc_t(1);
      sum_d_exp = sum_d_exp * scale + d;
      max_score = s;
    } else {
      const acc_t e = s == max_score ? acc_t(1) : fast_exp(s - max_score);
      sum_exp += e;
      sum_d_exp += d * e;
    }
  }

  // Folds in the state of other disparities; equal maxima (+inf or -inf too) weigh 1, not exp(NaN).
  __device__ __forceinline__ void merge(const SoftmaxState& other) {
    const acc_t top = max(max_score, other.max_score);
    const acc_t mine = max_score == top ? acc_t(1) : fast_exp(max_score - top);
    const acc_t theirs = other.max_score == top ? acc_t(1) : fast_exp(other.max_score - top);
    sum_exp = sum_exp * mine + other.sum_exp * theirs;
    sum_d_exp = sum_d_exp * mine + other.sum_d_exp * theirs;
    max_score = top;
  }

  // the soft-argmin's output and the statistic its backward needs
  __device__ __forceinline__ acc_t expected_disparity() const { return sum_d_exp / sum_exp; }
  __device__ __forceinline__ acc_t logsumexp() const { return max_score + log(sum_exp); }
};

}  // namespace msdc_ext
