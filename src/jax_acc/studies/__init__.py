"""Studies built on the simulator: scenario families, Monte-Carlo sweeps and their reports,
gradient tuning, figures.

``families`` (``sweeps/*.toml``), ``sweep`` (the chunked, sharded, resumable runner),
``report`` (summaries, Wilson intervals, plots), ``params`` (tuning parameters), ``tuning``
(``jax-acc tune``) and ``plots`` (the paper's figures). Imports ``jax_acc.sim``,
``jax_acc.core`` and ``jax_acc.kernels`` only.
"""

from jax_acc.studies import families, params, report, sweep, tuning
from jax_acc.studies.families import Family, load_family
from jax_acc.studies.params import TuneConfig, TuneObjective
from jax_acc.studies.sweep import load_results, run_sweep

__all__ = [
  "families",
  "params",
  "report",
  "sweep",
  "tuning",
  "Family",
  "TuneConfig",
  "TuneObjective",
  "load_family",
  "load_results",
  "run_sweep",
]
