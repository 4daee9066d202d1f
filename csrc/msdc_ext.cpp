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
  // Returns (disparity [B, H, W], logsumexp [B, H, W]). The second output is the per-pixel
  // statistic autograd keeps instead of the probability volume (as torchvision's roi_pool
  // returns its argmax); the Python wrapper returns only the disparity.
  m.def("soft_argmin(Tensor cost, *, bool negate=True) -> (Tensor, Tensor)");
  m.def(
      "_soft_argmin_backward(Tensor grad_disparity, Tensor cost, Tensor disparity, "
      "Tensor logsumexp, bool negate) -> Tensor");
}
