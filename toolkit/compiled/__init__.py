"""The compiled closed loop: one control period as one CasADi Function, compiled to C.

* :mod:`toolkit.compiled.loop`: the period and chunk Functions, built and compiled once per law
  (:class:`CompiledLoop`; what one period does is in its module docstring);
* :mod:`toolkit.compiled.native`: calling the compiled artifact (ctypes, GIL released);
* :mod:`toolkit.compiled.replay`: the first stop and the record, as the reference loop gives them;
* :mod:`toolkit.compiled.rollout`: single runs (:func:`rollout`);
* :mod:`toolkit.compiled.batch`: batches of rollouts with per-sample summaries (:func:`rollout_batch`,
  :class:`BatchRunner` for process pools and Dask).

See docs/compiled.md for the API.
"""

from toolkit.compiled.batch import BatchResult, BatchRunner, SampleSummaries, rollout_batch, worst_order
from toolkit.compiled.loop import CHUNK_PERIODS, CompiledLoop, get_loop, monitor_labels
from toolkit.compiled.replay import Rollout, StopScan, record_rows, valid_periods
from toolkit.compiled.rollout import (
    compilable,
    disturbance_table,
    horizon_of,
    law_controller,
    reference_table,
    rollout,
    run_sample,
    run_sample_rows,
)

__all__ = ["CHUNK_PERIODS", "BatchResult", "BatchRunner", "CompiledLoop", "Rollout", "SampleSummaries", "StopScan", "compilable",
           "disturbance_table", "get_loop", "horizon_of", "law_controller", "monitor_labels", "record_rows", "reference_table",
           "rollout", "rollout_batch", "run_sample", "run_sample_rows", "valid_periods", "worst_order"]
