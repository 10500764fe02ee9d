"""Compositing: one specular-free image from the aligned frames (``compositor.*``).

``minimum`` is the per-pixel minimum and its variants, ``minimum_opencl`` its OpenCL twin;
``robust`` the noise-aware robust minimum, ``robust_opencl`` its OpenCL envelope; ``exposure``
the tone curve, gains and vignetting shared with the fitter. Kernels are in ``kernels/``."""
