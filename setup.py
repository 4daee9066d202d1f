"""Build msdc_ext._C against the torch that is already installed.

Install with `pip install --no-build-isolation -e .`: build isolation would fetch a different
(multi-GB CUDA) torch to build against.

Environment:
  FORCE_CUDA=1            compile csrc/cuda/*.cu even when no GPU is visible (needs a CUDA torch)
  TORCH_CUDA_ARCH_LIST    GPU architectures, e.g. "9.0" for H100/H200 (read by torch.utils.cpp_extension)
  MAX_JOBS                parallel compile jobs (read by ninja through torch.utils.cpp_extension)
  DEBUG=1                 -O0 -g (and -G for device code)
"""
import glob
import os
import re
import sys

from setuptools import find_packages, setup

try:
    import torch
    from torch.utils.cpp_extension import CUDA_HOME, BuildExtension, CppExtension, CUDAExtension
except ImportError:  # pragma: no cover - only hit on a broken install
    sys.exit("msdc_ext builds against an installed torch: `pip install torch` first, then "
             "`pip install --no-build-isolation -e .`")

ROOT = os.path.dirname(os.path.abspath(__file__))


def extension():
    debug = os.getenv("DEBUG", "0") == "1"
    force_cuda = os.getenv("FORCE_CUDA", "0") == "1"
    use_cuda = force_cuda or (torch.cuda.is_available() and CUDA_HOME is not None)
    if use_cuda and torch.version.cuda is None:
        sys.exit(f"FORCE_CUDA=1 needs a CUDA build of torch; this one is {torch.__version__}")

    sources = [os.path.join("csrc", "msdc_ext.cpp")] + sorted(glob.glob(os.path.join("csrc", "cpu", "*.cpp")))
    # -fno-trapping-math lets GCC if-convert the float selects in the soft-argmin loops and
    # vectorize them; the results are unchanged (we never read floating-point exception flags).
    cxx_flags = (["-O0", "-g"] if debug else ["-O3"]) + ["-fno-trapping-math"]
    link_flags = []
    if torch.backends.openmp.is_available() and sys.platform.startswith("linux"):
        # at::parallel_for is inlined into our code: without -fopenmp it runs on one thread.
        cxx_flags.append("-fopenmp")
        link_flags.append("-fopenmp")
    extra = {"cxx": cxx_flags}
    if use_cuda:
        sources += sorted(glob.glob(os.path.join("csrc", "cuda", "*.cu")))
        extra["nvcc"] = (["-O0", "-g", "-G"] if debug else ["-O3", "-lineinfo"]) + ["--expt-relaxed-constexpr"]

    print(
        f"msdc_ext: torch {torch.__version__}, CUDA kernels {'on' if use_cuda else 'off'}"
        f" (FORCE_CUDA={int(force_cuda)}, cuda available={torch.cuda.is_available()}, CUDA_HOME={CUDA_HOME}),"
        f" TORCH_CUDA_ARCH_LIST={os.getenv('TORCH_CUDA_ARCH_LIST', '<auto>')},"
        f" MAX_JOBS={os.getenv('MAX_JOBS', '<auto>')}, DEBUG={int(debug)}, OpenMP={'-fopenmp' in cxx_flags},"
        f" {len(sources)} sources",
        flush=True,
    )
    make = CUDAExtension if use_cuda else CppExtension
    return make("msdc_ext._C", sources, extra_compile_args=extra, extra_link_args=link_flags)


def version():
    """msdc_ext.__version__, read from the source: the package can't be imported before it is built."""
    with open(os.path.join(ROOT, "msdc_ext", "__init__.py")) as f:
        return re.search(r'^__version__ = "([^"]+)"', f.read(), re.MULTILINE).group(1)


setup(
    name="msdc_ext",
    version=version(),
    description="Fused C++/CUDA stereo-matching ops (cost volumes, soft-argmin) and the MSDC-Net model",
    packages=find_packages(include=["msdc_ext", "msdc_ext.*"]),
    package_data={"msdc_ext": ["weights/*.pt", "weights/*.md"]},
    python_requires=">=3.9",
    license="BSD-3-Clause",
    install_requires=["torch>=2.8", "numpy"],  # at::bmm with out_dtype (concat_volume_conv3d)
    extras_require={
        "data": ["opencv-python-headless", "scikit-image"],  # image files, the synthetic textures, the demo pair
        "train": ["pyyaml", "tqdm", "tensorboard"],  # config files, progress bars, logging (with [data])
        "test": ["pytest", "expecttest"],
        "onnx": ["onnx", "onnxscript", "onnxruntime"],  # msdc_ext.onnx and `export`: standard-operator ONNX files
    },
    ext_modules=[extension()],
    cmdclass={"build_ext": BuildExtension},
    zip_safe=False,
)
