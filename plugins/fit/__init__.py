"""Rectangle fitting: the material's quad on the plane (``fitter.*``).

``rectangle`` is the model (a rectangle on the plane, its projection, outline and moves),
``annealing`` the search (the reference implementation), ``edges`` the sub-pixel edge
refinement, ``stage`` the ``fitter.annealing`` stage; ``annealing_opencl`` is the OpenCL twin
(``fitter.annealing_opencl``, kernels in ``kernels/``)."""
