"""Reprojection: the texture, rectified from the fitted quad (``reprojector.*``).

``warp`` is the reference implementation, ``warp_opencl`` its OpenCL twin (kernels in
``kernels/``)."""
