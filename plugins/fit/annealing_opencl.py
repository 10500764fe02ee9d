"""``fitter.annealing_opencl``: the annealing fitter with its chains on an OpenCL device.

The same problem, parameters and seed semantics as ``fitter.annealing`` (plugins/fitter.py):
the starting rectangles are the reference's candidates, drawn from ``ctx.rng`` exactly as the
reference draws them (:func:`~difftex.plugins.fitter.start_candidates`), made feasible on the
device in one launch (the reference's shrink and push, in float32); each restart then runs
``population`` independent chains of ``iterations`` steps on the device (one work-item per chain,
``restarts x population`` in all), with the reference's moves, schedule and outline test in
float32 (plugins/kernels/anneal.cl) and a Philox4x32-10 counter-based random stream keyed by
``ctx.stage_seed()`` and the chain's (restart, member) numbers, so a device gives the same result
for the same seed, and member m of a restart follows the same path whatever the population (a
larger population never finds less). The best member of each restart is that restart's result;
the winner is checked in float64 on the host (a float32 rounding at a pixel boundary is shrunk
away: :func:`host_feasible`), polished on the device (the reference's
:func:`~difftex.plugins.fitter.polish_state`: pushes and turns, about a thousand outline tests,
in one work-item), checked in float64 again, and ordered and refined by the shared numpy code
(:func:`~difftex.plugins.fitter.refine_corners` with ``crop``: the same numbers, gradients only
round the edges). The host evaluates a handful of candidates in float64; the reference
evaluates a few thousand.

With ``population: 1`` the device runs the reference's search (with other random numbers). The
default (null) is 32 chains per restart on a GPU, where they run side by side for about the price
of one, and on a CPU ``max(4, compute units // restarts)`` (a CPU device runs only as many chains
at once as it has cores, and one chain per restart too often ends in a local optimum). Without an
OpenCL device the stage warns once and runs the
reference (``strict: true`` makes that an error); :mod:`difftex.opencl` chooses the device and
caches the program. benchmarks/bench_fitter.py measures both stages.
"""

from __future__ import annotations

import numpy as np

from difftex import opencl
from difftex.params import Param, check_product

from .annealing import POLISH_TURNS_DEG, _shrink_to_fit, start_candidates
from .edges import refine_corners
from .rectangle import MIN_HALF_SIZE, ROTATION_SCALE, RectangleProblem
from .stage import FITTER_PARAMS, AnnealingFitter, check_fitter_params, schedule_from

KERNEL_FILE = "anneal.cl"
KERNEL_NAMES = ("evaluate_states", "shrink_states", "anneal_chains", "polish_state")
#: bisections of the scale factor that makes a start fit (the reference's _shrink_to_fit)
SHRINK_BISECTIONS = 16
_KERNELS: dict[int, tuple] = {}


def _kernels(program) -> dict:
    """The program's kernels, retrieved once per program (pyopencl makes a new kernel object,
    at some cost, on every attribute access)."""
    entry = _KERNELS.get(id(program))
    if entry is None or entry[0] is not program:
        import pyopencl as cl

        entry = (program, {name: cl.Kernel(program, name) for name in KERNEL_NAMES})
        _KERNELS[id(program)] = entry
    return entry[1]


#: fewest chains per restart on a CPU device when ``population`` is null
MIN_CPU_POPULATION = 4
#: most chain steps of a run, restarts x population x iterations (a CPU device takes about a
#: microsecond a chain step)
MAX_CHAIN_STEPS = 1 << 24


def check_opencl_fitter_params(params: dict) -> None:
    """Load-time bounds: the reference's restarts x iterations, and the device's chain steps
    restarts x population x iterations (population null: at most 32 chains a restart)."""
    check_fitter_params(params)
    check_product(params, ("restarts", "population", "iterations"), MAX_CHAIN_STEPS, "chain steps")


def auto_population(ocl: opencl.OpenCLContext, restarts: int) -> int:
    """Chains per restart when ``population`` is null: 32 on a GPU or accelerator (hundreds of
    chains cost about as much as one there); on a CPU enough to give each compute unit a chain
    (a CPU runs chains side by side only as far as it has cores), and at least
    ``MIN_CPU_POPULATION``: one chain per restart is a lottery where the mask's outline has
    bays (docs/plugins.md, fitter.annealing_opencl, has the measurement)."""
    if not ocl.is_cpu:
        return 32
    return max(MIN_CPU_POPULATION, int(ocl.device.max_compute_units) // max(int(restarts), 1))


class DeviceProblem:
    """A :class:`RectangleProblem` uploaded to a device: the mask and the homography stay
    there for the starts, the annealing, the polish and :meth:`evaluate` calls."""

    def __init__(self, ocl: opencl.OpenCLContext, problem: RectangleProblem):
        import pyopencl as cl

        self.cl = cl
        self.ocl = ocl
        self.problem = problem
        self.kernels = _kernels(
            opencl.build_program(ocl, opencl.kernel_source(__package__, KERNEL_FILE))
        )
        mf = cl.mem_flags
        mask8 = np.ascontiguousarray(problem.mask, dtype=bool).view(np.uint8)
        self.mask = cl.Buffer(ocl.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=mask8)
        H = problem.H / np.abs(problem.H).max()  # a positive scale keeps depth's sign
        self.H = cl.Buffer(
            ocl.context,
            mf.READ_ONLY | mf.COPY_HOST_PTR,
            hostbuf=np.ascontiguousarray(H, dtype=np.float32).ravel(),
        )
        self.width = np.int32(problem.width)
        self.height = np.int32(problem.height)

    def _buffer(self, array, write=False):
        mf = self.cl.mem_flags
        flags = (mf.READ_WRITE if write else mf.READ_ONLY) | mf.COPY_HOST_PTR
        return self.cl.Buffer(self.ocl.context, flags, hostbuf=np.ascontiguousarray(array))

    def _out(self, shape, dtype):
        host = np.empty(shape, dtype=dtype)
        return host, self.cl.Buffer(self.ocl.context, self.cl.mem_flags.WRITE_ONLY, host.nbytes)

    def _problem_args(self):
        return self.mask, self.width, self.height, self.H

    def evaluate(self, states) -> np.ndarray:
        """Projected areas (float32, -1 where infeasible) of (N, 5) states, on the device."""
        states = np.asarray(states, dtype=np.float32).reshape(-1, 5)
        areas, areas_buf = self._out(len(states), np.float32)
        self.kernels["evaluate_states"](
            self.ocl.queue,
            (len(states),),
            None,
            *self._problem_args(),
            self._buffer(states),
            np.int32(len(states)),
            areas_buf,
        )
        self.cl.enqueue_copy(self.ocl.queue, areas, areas_buf)
        return areas

    def shrink(self, states, push) -> np.ndarray:
        """(N, 5) states made feasible (the reference's shrink, then one push of the edges
        where ``push``), float64 copies of the device's float32; NaN rows where none fits."""
        states = np.asarray(states, dtype=np.float32).reshape(-1, 5)
        out, out_buf = self._out(states.shape, np.float32)
        self.kernels["shrink_states"](
            self.ocl.queue,
            (len(states),),
            None,
            *self._problem_args(),
            self._buffer(states),
            self._buffer(np.asarray(push, dtype=np.int32)),
            np.int32(len(states)),
            np.int32(SHRINK_BISECTIONS),
            out_buf,
        )
        self.cl.enqueue_copy(self.ocl.queue, out, out_buf)
        out = out.astype(np.float64)
        out[out[:, 2] <= 0] = np.nan
        return out

    def anneal(self, starts, population: int, schedule, seed: int):
        """Run ``len(starts) x population`` chains: (best states (R, P, 5) float64, best areas
        (R, P), accepted counts (R, P))."""
        starts = np.asarray(starts, dtype=np.float32).reshape(-1, 5)
        n = len(starts) * population
        states, states_buf = self._out((n, 5), np.float32)
        areas, areas_buf = self._out(n, np.float32)
        accepted, accepted_buf = self._out(n, np.uint32)
        self.kernels["anneal_chains"](
            self.ocl.queue,
            (n,),
            None,
            *self._problem_args(),
            self._buffer(starts),
            np.int32(len(starts)),
            np.int32(population),
            np.int32(schedule.iterations),
            np.float32(schedule.amplitude_start),
            np.float32(schedule.amplitude_end),
            np.float32(schedule.temperature_start),
            np.float32(schedule.temperature_end),
            np.float32(ROTATION_SCALE),
            np.uint32(seed),
            states_buf,
            areas_buf,
            accepted_buf,
        )
        for host, buf in ((states, states_buf), (areas, areas_buf), (accepted, accepted_buf)):
            self.cl.enqueue_copy(self.ocl.queue, host, buf)
        shape = (len(starts), population)
        return (
            states.astype(np.float64).reshape(shape + (5,)),
            areas.reshape(shape),
            accepted.reshape(shape),
        )

    def polish(self, state) -> np.ndarray:
        """The reference's polish (edges pushed out, then small turns), on the device."""
        io = np.asarray(state, dtype=np.float32).reshape(5).copy()
        io_buf = self._buffer(io, write=True)
        turns = np.radians(np.asarray(POLISH_TURNS_DEG, dtype=np.float64)).astype(np.float32)
        self.kernels["polish_state"](
            self.ocl.queue,
            (1,),
            None,
            *self._problem_args(),
            io_buf,
            self._buffer(turns),
            np.int32(len(turns)),
        )
        self.cl.enqueue_copy(self.ocl.queue, io, io_buf)
        return io.astype(np.float64)


def host_feasible(problem: RectangleProblem, state) -> np.ndarray | None:
    """``state`` if the float64 reference finds it feasible, else the largest feasible copy
    shrunk about its centre (float32 rounding can put an outline sample on the other side of a
    pixel boundary), or None."""
    state = np.asarray(state, dtype=np.float64)
    if problem.evaluate(state) > 0:
        return state
    for shrink in (1e-5, 1e-4, 1e-3):
        trial = state.copy()
        trial[2:4] = np.maximum(trial[2:4] * (1 - shrink), MIN_HALF_SIZE)
        if problem.evaluate(trial) > 0:
            return trial
    return _shrink_to_fit(problem, state)


def device_starts(device: DeviceProblem, restarts: int, rng) -> tuple[list, list]:
    """(starts, their float32 areas): the reference's candidates (same draws from ``rng``)
    made feasible on the device."""
    candidates = start_candidates(device.problem, restarts, rng)
    rows = [i for i, s in enumerate(candidates.states) if s is not None]
    starts, areas = [None] * restarts, [None] * restarts
    if not rows:
        return starts, areas
    shrunk = device.shrink(
        [candidates.states[i] for i in rows], [i in candidates.push for i in rows]
    )
    fit = np.all(np.isfinite(shrunk), axis=1)
    dev_areas = device.evaluate(np.where(fit[:, None], shrunk, 0.0))
    for row, i in enumerate(rows):
        if fit[row] and dev_areas[row] > 0:
            starts[i], areas[i] = shrunk[row], float(dev_areas[row])
    return starts, areas


def anneal_on_device(device: DeviceProblem, starts, population: int, schedule, seed: int):
    """Per restart (best state, area, acceptance) or None, like the reference's chains: the
    best member of each restart's population. Only the winner needs float64: restarts are
    checked on the host (:func:`host_feasible`) best first until the best checked one beats
    every unchecked one, whose areas stay the device's (float32, for the record)."""
    problem = device.problem
    valid = [i for i, s in enumerate(starts) if s is not None]
    results = [None] * len(starts)
    if not valid:
        return results
    states, areas, accepted = device.anneal([starts[i] for i in valid], population, schedule, seed)
    candidates = {}
    for row, restart in enumerate(valid):
        rate = float(accepted[row].mean()) / max(schedule.iterations, 1)
        member = int(np.argmax(areas[row]))
        if areas[row, member] > 0:
            candidates[restart] = (states[row, member], float(areas[row, member]), rate)
        else:
            candidates[restart] = (np.asarray(starts[restart], np.float64), -1.0, 0.0)
    unchecked = dict(candidates)
    best_checked = -np.inf
    while unchecked:
        restart = max(unchecked, key=lambda r: (unchecked[r][1], -r))
        if unchecked[restart][1] < best_checked:
            break
        state, _, rate = unchecked.pop(restart)
        state = host_feasible(problem, state)
        if state is None:
            state = host_feasible(problem, starts[restart])
            rate = 0.0
        if state is not None:
            area = float(problem.evaluate(state))
            best_checked = max(best_checked, area)
            results[restart] = (state, area, rate)
    for restart, (state, area, rate) in unchecked.items():
        results[restart] = (state, area, rate) if area > 0 else None
    return results


class AnnealingOpenclFitter(AnnealingFitter):
    """``fitter.annealing_opencl``: :class:`AnnealingFitter` with the starts, the chains and
    the polish on an OpenCL device; see the module doc."""

    name = "fitter.annealing_opencl"
    summary = (
        "largest projected rectangle inside the mask: restarts x population annealing "
        "chains on an OpenCL device, edges refined"
    )
    params = (
        FITTER_PARAMS
        + (
            Param(
                "population",
                "int",
                None,
                "annealing chains per restart on the device; null = "
                "32 on a GPU, on a CPU one per compute unit and restart (at least 1)",
                minimum=1,
                maximum=4096,
                nullable=True,
            ),
        )
        + opencl.OPENCL_PARAMS
    )
    version = "3"
    check_params = staticmethod(check_opencl_fitter_params)

    def run(self, ctx, capture, diffuse, mask):
        self._ocl = opencl.context_for_stage(ctx, capture.yaml_path)
        self._device = None
        self._start_areas = None
        return super().run(ctx, capture, diffuse, mask)

    def initial_states(self, ctx, problem):
        if self._ocl is None:
            return super().initial_states(ctx, problem)
        self._device = DeviceProblem(self._ocl, problem)
        starts, self._start_areas = device_starts(
            self._device, int(ctx.params["restarts"]), ctx.rng
        )
        return starts

    def start_areas(self, problem, starts):
        return self._start_areas

    def anneal(self, ctx, problem, starts):
        if self._device is None:
            ctx.record["device_chains"] = 0
            return super().anneal(ctx, problem, starts)
        population = ctx.params["population"] or auto_population(self._ocl, len(starts))
        ctx.record["population"] = population
        ctx.record["device_chains"] = population * sum(s is not None for s in starts)
        return anneal_on_device(
            self._device, starts, population, schedule_from(ctx.params), ctx.stage_seed()
        )

    def polish(self, ctx, problem, state):
        if self._device is None:
            return super().polish(ctx, problem, state)
        state = np.asarray(state, dtype=np.float64)
        polished = host_feasible(problem, self._device.polish(state))
        if polished is None or problem.evaluate(polished) < problem.evaluate(state):
            return state
        return polished

    def refine(self, image, problem, corners, search, **options):
        if self._device is None:
            return super().refine(image, problem, corners, search, **options)
        return refine_corners(image, problem.mask, corners, search, crop=True, **options)
