"""mhe.batch: many rigs and logs at once, on this machine or a Dask cluster.

* :func:`batch` (``_run``, ``pendulum-mhe batch``): every rig identified and
  all its logs estimated as tasks (``_tasks``) run one after the other or on
  Dask (``_runner``), resumable from the task store (``_store``), into one
  results table (:data:`COLUMNS`) and an HTML report (:func:`write_batch_report`,
  ``_report``).
* :func:`study` (``pendulum-mhe study``): a simulation study of accuracy
  against the rig's and the cameras' settings; its pure parts (``_study``):
  :func:`parse_vary`, :func:`study_rigs`, :func:`simulate_study_rig`,
  :func:`truth_angle`, :func:`plot_planning`.

The modules behind this surface are private; ``mhe.study`` and
``mhe.batch_report``, their paths before this package, still import (:mod:`mhe`).
"""

from ._report import ACCURACY_COLUMNS, PARAMETER_NAMES, REQUIRED_COLUMNS, write_batch_report
from ._run import COLUMNS, PARAMETER_COLUMNS, BatchOptions, BatchResult, batch, study
from ._study import (
    STUDY_MANIFEST,
    VARY_KEYS,
    StudyRig,
    parse_vary,
    plot_planning,
    simulate_study_rig,
    study_rigs,
    truth_angle,
)

__all__ = [
    "batch", "study", "BatchOptions", "BatchResult", "COLUMNS", "PARAMETER_COLUMNS",
    "write_batch_report", "ACCURACY_COLUMNS", "PARAMETER_NAMES", "REQUIRED_COLUMNS",
    "STUDY_MANIFEST", "VARY_KEYS", "StudyRig", "parse_vary", "plot_planning", "simulate_study_rig",
    "study_rigs", "truth_angle",
]
