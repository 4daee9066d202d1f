// Every msdc_ext schema lives here; each backend registers its kernels in its own file
// (csrc/cpu/<op>.cpp, csrc/cuda/<op>.cu), as torchvision and pytorch/extension-cpp do.
#include <Python.h>
#include <torch/library.h>

// An empty module: `import msdc_ext._C` only has to load this library so that the
// static TORCH_LIBRARY registrations below run.
extern "C" PyObject* PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
  return PyModule_Create(&module_def);
}

TORCH_LIBRARY(msdc_ext, m) {
  // Concatenation volume [B, 2C, D, H, W]: left features, then right features shifted by d.
  m.def("cost_volume(Tensor left, Tensor right, int max_disp, *, bool mask_left=True) -> Tensor");
  // Adjoint of cost_volume: (grad_left, grad_right), each [B, C, H, W].
  m.def("_cost_volume_backward(Tensor grad_volume, bool mask_left) -> (Tensor, Tensor)");
  // Group-wise correlation [B, G, D, H, W]: the mean over each group's C/G channels of
  // left * right shifted by d (GwcNet); G = 1 is the correlation volume.
  m.def("gwc_volume(Tensor left, Tensor right, int max_disp, int groups) -> Tensor");
  m.def("_gwc_volume_backward(Tensor grad_volume, Tensor left, Tensor right) -> (Tensor, Tensor)");
  // Returns (disparity [B, H, W], logsumexp [B, H, W]). The second output is the per-pixel
  // statistic autograd keeps instead of the probability volume (as torchvision's roi_pool
  // returns its argmax); the Python wrapper returns only the disparity.
  m.def("soft_argmin(Tensor cost, *, bool negate=True) -> (Tensor, Tensor)");
  m.def(
      "_soft_argmin_backward(Tensor grad_disparity, Tensor cost, Tensor disparity, "
      "Tensor logsumexp, bool negate) -> Tensor");
  // soft_argmin(trilinear upsample by `scale` of cost [B, D', H', W']) -> [B, sH', sW'], without
  // the [B, sD', sH', sW'] volume. Returns (disparity, logsumexp) like soft_argmin.
  m.def("upsample_soft_argmin(Tensor cost, int scale=4, *, bool negate=True) -> (Tensor, Tensor)");
  m.def(
      "_upsample_soft_argmin_backward(Tensor grad_disparity, Tensor cost, Tensor disparity, "
      "Tensor logsumexp, int scale, bool negate) -> Tensor");
  // conv3d(cost_volume(left, right, max_disp, mask_left), weight [F, 2C, 3, 3, 3], padding=1, stride)
  // -> [B, F, D_out, H_out, W_out], without the [B, 2C, D, H, W] volume (csrc/concat_volume_conv3d.h).
  m.def(
      "concat_volume_conv3d(Tensor left, Tensor right, Tensor weight, int max_disp, *, int stride=1, "
      "bool mask_left=True) -> Tensor");
  // (grad_left, grad_right, grad_weight)
  m.def(
      "_concat_volume_conv3d_backward(Tensor grad, Tensor left, Tensor right, Tensor weight, int max_disp, "
      "int stride, bool mask_left) -> (Tensor, Tensor, Tensor)");
  // RAFT-Stereo's correlation-pyramid lookup (csrc/corr_lookup.h): levels [B, H, W1, W_l] and disparity
  // [B, 1, H, W1] -> [B, levels * (2 * radius + 1), H, W1].
  m.def("corr_pyramid_lookup(Tensor[] pyramid, Tensor disparity, int radius) -> Tensor");
  // The levels' gradients [B, H, W1, widths[l]] (a width of 0 skips a level); they need no level's values.
  m.def("_corr_pyramid_lookup_backward(Tensor grad, Tensor disparity, SymInt[] widths, int radius) -> Tensor[]");
  m.def(
      "_corr_pyramid_lookup_disparity_backward(Tensor grad, Tensor[] pyramid, Tensor disparity, int radius) -> "
      "Tensor");
  // The same lookup from the left features [B, C, H, W1] and the pooled right features [B, C, H, W_l], without the
  // W1 x W_l correlation.
  m.def("corr_lookup_on_the_fly(Tensor left, Tensor[] right_pyramid, Tensor disparity, int radius) -> Tensor");
  m.def(
      "_corr_lookup_on_the_fly_disparity_backward(Tensor grad, Tensor left, Tensor[] right_pyramid, "
      "Tensor disparity, int radius) -> Tensor");
  // IGEV's geometry lookup (csrc/volume_lookup.h): geometry levels [B, C, D_l, H, W] sampled at disparity / 2^l + k,
  // and, with a non-empty corr_pyramid (levels [B, H, W, W_l]), the correlation at (x - corr_disparity) / 2^l + k after
  // each level's geometry channels -> [B, levels * (C + [1 with corr]) * (2 * radius + 1), H, W].
  m.def(
      "volume_pyramid_lookup(Tensor[] pyramid, Tensor disparity, int radius, Tensor[] corr_pyramid, "
      "Tensor? corr_disparity) -> Tensor");
  // The levels' gradients: the geometry's [B, C, depths[l], H, W], then the correlation's [B, H, W, corr_widths[l]]
  // (a depth or width of 0 skips a level); they need no level's values.
  m.def(
      "_volume_pyramid_lookup_backward(Tensor grad, Tensor disparity, Tensor? corr_disparity, SymInt[] depths, "
      "SymInt[] corr_widths, int radius) -> Tensor[]");
  // [grad_disparity] or [grad_disparity, grad_corr_disparity]
  m.def(
      "_volume_pyramid_lookup_disparity_backward(Tensor grad, Tensor[] pyramid, Tensor disparity, int radius, "
      "Tensor[] corr_pyramid, Tensor? corr_disparity) -> Tensor[]");
}
