"""Rectangle fitting: the material's quad on the plane (``fitter.*``).

``annealing`` is the reference implementation, ``annealing_opencl`` its OpenCL twin
(kernels in ``kernels/``)."""
