"""Figures of plans and runs (matplotlib, Agg backend: files only, no display).

Observers of the run, never code inside it: every function here takes finished
results (a mission, a plan, a tube, recorded states) and draws them.  Importing a
module of this package selects the non-interactive Agg backend, so figures can be
written on a headless machine.

* :mod:`columba.gcs.figures.tube` -- the tube and its obstacles (the paper's Figure 14).
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
