"""The paper's Section 4 reproduced: :mod:`~fcsjax.paper.job` computes every case (steps, margins,
frequency responses, the EHSV, the force fight, a hydraulic failure) and checks it against the
published figures; :mod:`~fcsjax.paper.figures` draws them, :mod:`~fcsjax.paper.report` writes the
Markdown report, :mod:`~fcsjax.paper.format` holds what both share. ``fcsjax paper`` runs it."""
