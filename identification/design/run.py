""":func:`design_test`: the stages in turn, the state an interrupted run leaves, the result."""

from __future__ import annotations

import dataclasses
import time

import jax.numpy as jnp
import numpy as np

from identification.design.criteria import criterion
from identification.design.small_signal import small_signal_search
from identification.design.solver import TestReport, design_signal, evaluate, noise_free_record, refine, within_limits
from identification.design.space import DesignError, DesignStopped, Space
from identification.design.waves import input_wave, peak_grid


@dataclasses.dataclass
class DesignResult:
    space: Space
    sigma: dict  # sensed channel -> SI noise std (absolute)
    amplitudes: np.ndarray  # A
    phases: np.ndarray  # rad
    frequencies: np.ndarray  # Hz
    levels: np.ndarray  # A, the step sequence's level from each of ``space.step_times`` (none: a multisine)
    designed: TestReport
    baseline: TestReport
    small_signal_value: float
    small_signal_values: list
    refinement: list  # criterion per refinement iteration
    scaled_down: float  # the factor the limits' check applied to the amplitudes (1: none)
    wall_s: float

    @property
    def signal(self):
        return design_signal(jnp.asarray(self.amplitudes), jnp.asarray(self.phases), jnp.asarray(self.frequencies),
                              jnp.asarray(self.levels), self.space.step_times, self.space.start)


def noise_sigmas(space: Space, baseline_outputs: dict) -> dict:
    """Each sensor's absolute noise (SI): a relative one taken of the baseline record's peak-to-peak,
    so that both tests are judged with the same sensors."""
    out = {}
    for c, (s, relative) in space.noise.items():
        out[c] = s * float(np.ptp(baseline_outputs[c])) if relative else s
        if not out[c] > 0:
            raise DesignError(f"{space.source}: noise.{c}: the baseline record's {c} is constant, so a relative noise "
                              "is zero; give it in the channel's unit")
    return out


STAGES = ("small-signal search", "refinement through the solver", "limits check through the solver")
"""The stages after which :class:`DesignState` holds a design (its ``best``), in order."""


@dataclasses.dataclass
class DesignState:
    """What :func:`design_test` has reached, filled in as it goes, for a run that is interrupted
    (:func:`write_interrupted_outputs`): the sensors' noise, the baseline test's report, and ``best``,
    the best design so far as ``(stage, amplitudes, phases, frequencies, levels, criterion value)``
    (replaced whole, so that another thread reads a consistent one; the peak current at the limit),
    the criterion the small-signal model's in the first stage, the solver's after."""

    sigma: dict | None = None
    baseline: TestReport | None = None
    best: tuple | None = None
    t0: float = dataclasses.field(default_factory=time.perf_counter)

    def reached(self, space: Space, stage: str, a, ph, freqs, levels, value: float) -> None:
        a, levels = _at_current_limit(space, a, ph, freqs, levels)
        self.best = (stage, np.asarray(a), np.asarray(ph), np.asarray(freqs), np.asarray(levels), float(value))


def _at_current_limit(space: Space, a, ph, freqs, levels):
    """The amplitudes and levels scaled down (never up) so that the sampled current's peak is the limit."""
    grid = peak_grid(space.scenario.ts, space.start)
    peak = float(jnp.max(jnp.abs(input_wave(jnp.asarray(a), jnp.asarray(ph), jnp.asarray(freqs), jnp.asarray(levels),
                                             space.step_times, grid, space.start))))
    to_limit = min(1.0, space.limits.current / peak) if peak > 0 else 1.0
    return np.asarray(a) * to_limit, np.asarray(levels) * to_limit


def design_test(space: Space, progress=None, stop=None, state: DesignState | None = None) -> DesignResult:
    """Design the test of ``space``: the small-signal search, the refinement through the solver, then
    the designed and the baseline test evaluated alike (:func:`evaluate`). ``state`` (a
    :class:`DesignState`) is kept up to date with the best design so far; once ``stop`` is set the
    refinement ends at its best point and no further stage starts (:class:`DesignStopped`)."""
    t0 = time.perf_counter()
    say = progress or (lambda msg: None)
    state = DesignState() if state is None else state

    def check():
        if stop is not None and stop.is_set():
            raise DesignStopped

    record = noise_free_record(space, space.scenario.inputs)
    sigma = noise_sigmas(space, record)
    state.sigma = sigma
    say("the baseline test through the solver")
    baseline = evaluate(space, space.scenario.inputs, sigma, outputs=record)
    weights = baseline.relative_std_errors if space.relative_to == "baseline" else np.ones(len(space.paths))
    if not np.all(np.isfinite(weights)):
        raise RuntimeError("the baseline test does not determine every parameter (infinite standard error): "
                           "relative_to = \"baseline\" needs one that does")
    wm = baseline.information * np.outer(weights, weights)
    baseline.criterion_value = float(criterion(jnp.asarray(wm), space.criterion))
    say(f"small-signal search over {len(space.frequencies)} tones and {len(space.step_times)} levels, "
        f"{space.starts} starts")
    state.baseline = baseline
    check()
    a, ph, lv, lin_value, lin_values = small_signal_search(space, sigma, weights, progress=say)
    state.reached(space, STAGES[0], a, ph, space.frequencies, lv, lin_value)
    check()
    if space.refine_iterations:
        say(f"the small-signal design: criterion {lin_value:.6g}; the refinement through the solver (its first "
            "evaluation compiles)")
    a, ph, freqs, lv, history = refine(space, sigma, a, ph, lv, weights, progress=say, stop=stop,
                                       on_best=lambda *best: state.reached(space, STAGES[1], *best))
    check()
    # the limits on the simulated record: the peak current exactly, then the rest by scaling down
    a, lv = _at_current_limit(space, a, ph, freqs, lv)
    if state.best is None or state.best[0] != STAGES[1]:  # no refinement (refine_iterations = 0)
        state.reached(space, STAGES[1], a, ph, freqs, lv, lin_value)
    state.best = (STAGES[2], *state.best[1:])
    factor, designed, why = 1.0, None, ""
    while factor >= 0.05:
        check()
        inputs = space.inputs(design_signal(jnp.asarray(a * factor), jnp.asarray(ph), jnp.asarray(freqs),
                                             jnp.asarray(lv * factor), space.step_times, space.start))
        try:
            designed = evaluate(space, inputs, sigma, weights)
        except RuntimeError as e:  # the solver failed on the designed record: treated as leaving a limit
            designed, why = None, str(e)
        if designed is not None and within_limits(designed.limits):
            break
        factor *= 0.9
        state.best = (STAGES[2], a * factor, ph, np.asarray(freqs), lv * factor, state.best[5])
        say(f"the designed record {'leaves a limit' if designed is not None else 'fails to solve'}; amplitudes "
            f"scaled to {factor:.3g}")
    if designed is None or not within_limits(designed.limits):
        raise RuntimeError("no designed test within the limits (even at 5 % of its amplitude): check the limits "
                           f"against the rig's equilibrium{': ' + why if designed is None else ''}")
    return DesignResult(space=space, sigma=sigma, amplitudes=a * factor, phases=ph, frequencies=freqs,
                        levels=lv * factor, designed=designed,
                        baseline=baseline, small_signal_value=lin_value, small_signal_values=lin_values,
                        refinement=history, scaled_down=factor, wall_s=time.perf_counter() - t0)
