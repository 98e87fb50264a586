"""Analyses of results, simulated or measured (plain numpy unless said otherwise).

- :mod:`~fcsjax.analysis.response`: step-response figures, sine fits, Bode data, margins, bandwidth.
- :mod:`~fcsjax.analysis.fatigue`: rainflow counting (ASTM E1049-85) and Miner damage on an S-N curve.
- :mod:`~fcsjax.analysis.valve_static`: steady states of the servovalve under its static acceptance
  tests (JAX, differentiable).
"""

from fcsjax.analysis.response import (
                                      Margins,
                                      SineFit,
                                      StepMetrics,
                                      bandwidth,
                                      bode,
                                      frequency_response_from_sines,
                                      margins,
                                      resonance,
                                      sine_fit,
                                      step_metrics,
)

__all__ = ["Margins", "SineFit", "StepMetrics", "bandwidth", "bode", "frequency_response_from_sines", "margins",
           "resonance", "sine_fit", "step_metrics"]
